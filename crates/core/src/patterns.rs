//! The projector pattern set of the capture protocol (method.md §4): the 32
//! sinusoidal estimation patterns, the 4 binary separation patterns, their
//! 128 products, black and white.
//!
//! Pure: ids, analytic values and rasters; no I/O. Ids, formulas, the 8-bit
//! quantisation and the orderings are specified in `docs/patterns.md`; keep
//! the two in step, because sessions on disk name frames by these ids.
//!
//! Every pattern is separable, `value(x, y) = f_x(x) · f_y(y)`, which is what
//! lets [`render`] evaluate two 1-D profiles instead of a sine per
//! projector pixel.

use crate::image::Rect;
use scatterscan_types::projector_image::ProjectorImage;
use std::f64::consts::TAU;

pub use scatterscan_types::pattern::{
    Axis, EstimationPattern, PatternId, PatternIdError, PatternKind, SeparationPattern,
};

/// Cycles across the region of the estimation sinusoids.
pub const ESTIMATION_CYCLES: [u32; 4] = [4, 8, 16, 32];
/// Phases (degrees) of the estimation sinusoids.
pub const ESTIMATION_PHASES_DEG: [u32; 4] = [0, 45, 90, 135];
/// Cycles across the region of the binary separation square wave.
pub const SEPARATION_CYCLES: u32 = 64;
/// Shifts (degrees of the square wave's period) of the separation patterns.
pub const SEPARATION_SHIFTS_DEG: [u32; 4] = [0, 90, 180, 270];
/// Orientation of the 4 standalone separation patterns in [`all_patterns`].
/// Products do not use it: their square wave is always perpendicular to
/// their sinusoid.
pub const STANDALONE_SEPARATION_AXIS: Axis = Axis::X;

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum PatternError {
    #[error("pattern region {region:?} does not fit in the {width}x{height} projector raster (or is empty)")]
    RegionOutside {
        region: Rect,
        width: usize,
        height: usize,
    },
}

/// The sinusoid of `e` at normalised coordinate `u` (0..1 across the region).
pub fn sinusoid(e: &EstimationPattern, u: f64) -> f64 {
    0.5 + 0.5 * (TAU * f64::from(e.cycles) * u + f64::from(e.phase_deg).to_radians()).sin()
}

/// Whether pixel `i` of `s`'s `extent` pixels along the axis is lit: lit iff
/// `frac(64·(i + 0.5)/extent + shift/360) < 1/2`.
///
/// Evaluated in integers (everything scaled by `720·extent`) so the duty
/// cycle is exact and shifts 0/180 (90/270) are exact complements: with
/// the four shifts every pixel is lit in exactly two of them, whatever
/// the region size, which the separation's max/min relies on.
pub fn is_lit(s: &SeparationPattern, i: usize, extent: usize) -> bool {
    let extent = extent as u128;
    let period = 720 * extent;
    let phase = 360 * u128::from(SEPARATION_CYCLES) * (2 * i as u128 + 1)
        + 2 * extent * u128::from(s.shift_deg);
    phase % period < period / 2
}

/// The factor of pattern `id` along `axis` at pixel `i` of `extent`.
fn factor(id: &PatternId, axis: Axis, i: usize, extent: usize) -> f64 {
    let u = (i as f64 + 0.5) / extent as f64;
    match id {
        PatternId::Black => 0.0,
        PatternId::White => 1.0,
        _ => {
            let mut f = 1.0;
            if let Some(e) = id.estimation().filter(|e| e.axis == axis) {
                f *= sinusoid(&e, u);
            }
            if let Some(s) = id.separation().filter(|s| s.axis == axis) {
                f *= if is_lit(&s, i, extent) { 1.0 } else { 0.0 };
            }
            f
        }
    }
}

/// Analytic value in [0, 1] at the centre of pixel (`x`, `y`) of a
/// `region_width` x `region_height` pattern region (region-local pixel
/// indices; 0 outside the region).
pub fn value(id: &PatternId, x: usize, y: usize, region_width: usize, region_height: usize) -> f64 {
    if x >= region_width || y >= region_height {
        return 0.0;
    }
    factor(id, Axis::X, x, region_width) * factor(id, Axis::Y, y, region_height)
}

/// `Ok` when `region` is non-empty and lies inside a `projector_width` x
/// `projector_height` raster.
pub fn check_region(
    region: Rect,
    projector_width: usize,
    projector_height: usize,
) -> Result<(), PatternError> {
    if region.fits_in(projector_width, projector_height) {
        Ok(())
    } else {
        Err(PatternError::RegionOutside {
            region,
            width: projector_width,
            height: projector_height,
        })
    }
}

/// The 8-bit raster the projector shows: [`quantize`] of [`value`]
/// inside `region`, 0 (black) outside it.
pub fn render(
    id: &PatternId,
    projector_width: usize,
    projector_height: usize,
    region: Rect,
) -> Result<ProjectorImage, PatternError> {
    check_region(region, projector_width, projector_height)?;
    let fx: Vec<f64> = (0..region.width)
        .map(|i| factor(id, Axis::X, i, region.width))
        .collect();
    let fy: Vec<f64> = (0..region.height)
        .map(|i| factor(id, Axis::Y, i, region.height))
        .collect();
    let mut data = vec![0u8; projector_width * projector_height];
    for (j, &vy) in fy.iter().enumerate() {
        let start = (region.y + j) * projector_width + region.x;
        for (px, &vx) in data[start..start + region.width].iter_mut().zip(&fx) {
            *px = quantize(vx * vy);
        }
    }
    Ok(ProjectorImage {
        width: projector_width,
        height: projector_height,
        data,
    })
}

/// 8-bit projector level of a value in [0, 1]: `round(255·v)` (halves away
/// from zero), values outside [0, 1] clamped first.
pub fn quantize(v: f64) -> u8 {
    (255.0 * v.clamp(0.0, 1.0)).round() as u8
}

/// The 32 estimation patterns: axis x then y; within an axis cycles 4, 8,
/// 16, 32; within those phases 0, 45, 90, 135.
pub fn estimation_patterns() -> Vec<EstimationPattern> {
    let mut out = Vec::with_capacity(32);
    for axis in [Axis::X, Axis::Y] {
        for cycles in ESTIMATION_CYCLES {
            for phase_deg in ESTIMATION_PHASES_DEG {
                out.push(EstimationPattern {
                    axis,
                    cycles,
                    phase_deg,
                });
            }
        }
    }
    out
}

/// What the white reference plate is imaged under: the 32 estimation
/// patterns in [`estimation_patterns`] order (the irradiance of the
/// separated path), then the 128 products in [`material_sequence`] order
/// (the irradiance of every image the joint fit of total images models).
pub fn reference_sequence() -> Vec<PatternId> {
    let mut out = estimation_sequence();
    out.extend(material_sequence());
    out
}

/// The 32 estimation patterns as ids, in [`estimation_patterns`] order.
pub fn estimation_sequence() -> Vec<PatternId> {
    estimation_patterns()
        .into_iter()
        .map(PatternId::Estimation)
        .collect()
}

/// The 4 products of one estimation pattern, shifts 0, 90, 180, 270: the
/// images one separation combines.
pub fn separation_group(estimation: EstimationPattern) -> [PatternId; 4] {
    SEPARATION_SHIFTS_DEG.map(|shift_deg| PatternId::Product {
        estimation,
        shift_deg,
    })
}

/// What the material is imaged under: the 128 products, grouped by
/// estimation pattern ([`estimation_patterns`] order), each group being
/// [`separation_group`].
pub fn material_sequence() -> Vec<PatternId> {
    estimation_patterns()
        .into_iter()
        .flat_map(separation_group)
        .collect()
}

/// Every pattern (166): black, white, the 32 estimation patterns, the 4
/// standalone separation patterns, the 128 products.
pub fn all_patterns() -> Vec<PatternId> {
    let mut out = vec![PatternId::Black, PatternId::White];
    out.extend(estimation_sequence());
    out.extend(SEPARATION_SHIFTS_DEG.map(|shift_deg| {
        PatternId::Separation(SeparationPattern {
            axis: STANDALONE_SEPARATION_AXIS,
            shift_deg,
        })
    }));
    out.extend(material_sequence());
    out
}

/// The default pattern region: the largest square whose side is a multiple
/// of 256 pixels (so a separation period, side/64, is a whole number of
/// pixels divisible by 4 and the 90° shifts move the stripes by whole
/// pixels), centred in the raster. Rasters under 256 pixels on their short
/// side get a centred square of that side. 1280x800 gives (256, 16, 768, 768).
pub fn default_region(projector_width: usize, projector_height: usize) -> Rect {
    let short = projector_width.min(projector_height);
    let side = if short >= 256 {
        short / 256 * 256
    } else {
        short
    };
    Rect::new(
        (projector_width - side) / 2,
        (projector_height - side) / 2,
        side,
        side,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    const W: usize = 1280;
    const H: usize = 800;

    // Independent restatements of docs/patterns.md, in floating point.
    fn sinus(cycles: f64, phase_deg: f64, i: usize, extent: usize) -> f64 {
        let u = (i as f64 + 0.5) / extent as f64;
        0.5 + 0.5
            * (2.0 * std::f64::consts::PI * cycles * u + phase_deg * std::f64::consts::PI / 180.0)
                .sin()
    }
    fn square(shift_deg: f64, i: usize, extent: usize) -> f64 {
        let t = 64.0 * (i as f64 + 0.5) / extent as f64 + shift_deg / 360.0;
        if t - t.floor() < 0.5 {
            1.0
        } else {
            0.0
        }
    }
    fn level(v: f64) -> u8 {
        (v * 255.0 + 0.5).floor() as u8
    }
    fn px(img: &ProjectorImage, x: usize, y: usize) -> u8 {
        img.data[y * img.width + x]
    }
    fn est(axis: Axis, cycles: u32, phase_deg: u32) -> EstimationPattern {
        EstimationPattern {
            axis,
            cycles,
            phase_deg,
        }
    }

    #[test]
    fn there_are_166_distinct_ids_that_round_trip() {
        let all = all_patterns();
        assert_eq!(all.len(), 166);
        let ids: HashSet<String> = all.iter().map(|p| p.to_string()).collect();
        assert_eq!(ids.len(), 166);
        for p in &all {
            assert_eq!(p.to_string().parse::<PatternId>().as_ref(), Ok(p));
        }
        let count = |k| all.iter().filter(|p| p.kind() == k).count();
        assert_eq!(count(PatternKind::Estimation), 32);
        assert_eq!(count(PatternKind::Separation), 4);
        assert_eq!(count(PatternKind::Product), 128);
        assert_eq!(count(PatternKind::Black), 1);
        assert_eq!(count(PatternKind::White), 1);
    }

    #[test]
    fn ids_read_as_documented() {
        assert_eq!(
            PatternId::Estimation(est(Axis::X, 4, 0)).to_string(),
            "est-x-c04-p000"
        );
        let product = PatternId::Product {
            estimation: est(Axis::Y, 32, 135),
            shift_deg: 90,
        };
        assert_eq!(product.to_string(), "est-y-c32-p135+sep-x-s090");
        assert_eq!(
            "sep-x-s270".parse(),
            Ok(PatternId::Separation(SeparationPattern {
                axis: Axis::X,
                shift_deg: 270
            }))
        );
        assert_eq!(
            serde_json::to_string(&product).unwrap(),
            "\"est-y-c32-p135+sep-x-s090\""
        );
        let back: PatternId = serde_json::from_str("\"est-y-c32-p135+sep-x-s090\"").unwrap();
        assert_eq!(back, product);
    }

    #[test]
    fn bad_ids_are_rejected_naming_the_id() {
        for bad in [
            "",
            "grey",
            "est-z-c04-p000",
            "est-x-c4-p000",
            "est-x-c04-p360",
            "est-x-c00-p000",
            "est-x-c04",
            "est-x-c04-p0a0",
            "sep-x-s090+est-x-c04-p000",
            "est-x-c04-p000+sep-x-s090",
            "est-x-c04-p000+sep-y-s400",
            "Black",
        ] {
            let err = bad.parse::<PatternId>().unwrap_err();
            assert_eq!(err.id, bad);
            assert!(err.to_string().contains(&format!("{bad:?}")), "{err}");
        }
        assert!(serde_json::from_str::<PatternId>("\"est-q\"").is_err());
    }

    #[test]
    fn estimation_rasters_equal_the_formula_everywhere() {
        let region = Rect::new(100, 37, 300, 200);
        for e in [
            est(Axis::X, 4, 0),
            est(Axis::Y, 32, 135),
            est(Axis::X, 16, 45),
        ] {
            let img = render(&PatternId::Estimation(e), W, H, region).unwrap();
            for y in 0..region.height {
                for x in 0..region.width {
                    let (i, n) = match e.axis {
                        Axis::X => (x, region.width),
                        Axis::Y => (y, region.height),
                    };
                    let want = level(sinus(e.cycles as f64, e.phase_deg as f64, i, n));
                    assert_eq!(px(&img, region.x + x, region.y + y), want, "{e} at {x},{y}");
                }
            }
        }
    }

    #[test]
    fn sinusoid_period_and_phase_are_in_pixels_as_documented() {
        // 256 px and 4 cycles: period 64 px, 45° = 8 px.
        let region = Rect::new(0, 0, 256, 256);
        let p0 = PatternId::Estimation(est(Axis::X, 4, 0));
        let p45 = PatternId::Estimation(est(Axis::X, 4, 45));
        for x in 0..256 - 64 {
            let v = value(&p0, x, 10, 256, 256);
            assert!((v - value(&p0, x + 64, 10, 256, 256)).abs() < 1e-12);
            if x >= 8 {
                // sin(2π·4·u + π/4) at x equals sin(2π·4·u') at x + 8.
                assert!(
                    (value(&p45, x, 3, 256, 256) - value(&p0, x + 8, 3, 256, 256)).abs() < 1e-12
                );
            }
        }
        let img = render(&p0, 256, 256, region).unwrap();
        // Peaks of the quantised raster: 4 per row, one per period.
        let row: Vec<u8> = (0..256).map(|x| px(&img, x, 0)).collect();
        let peaks = (1..255)
            .filter(|&x| row[x] > row[x - 1] && row[x] >= row[x + 1])
            .count();
        assert_eq!(peaks, 4);
        // Constant across the axis.
        for y in 0..256 {
            assert_eq!(px(&img, 17, y), row[17]);
        }
    }

    #[test]
    fn separation_square_wave_has_64_cycles_half_duty_and_exact_shifts() {
        for extent in [256usize, 300, 768, 801] {
            for shift in SEPARATION_SHIFTS_DEG {
                let s = SeparationPattern {
                    axis: Axis::X,
                    shift_deg: shift,
                };
                let lit: Vec<bool> = (0..extent).map(|i| is_lit(&s, i, extent)).collect();
                for (i, &l) in lit.iter().enumerate() {
                    assert_eq!(
                        l,
                        square(shift as f64, i, extent) == 1.0,
                        "{extent} {shift} {i}"
                    );
                }
                let rising = (1..extent).filter(|&i| lit[i] && !lit[i - 1]).count();
                assert!((63..=64).contains(&rising), "{extent} {shift}: {rising}");
                // 50% duty: exact when a period is a whole number of pixels,
                // within the 2 pixels of sampling the whole region otherwise.
                let on = lit.iter().filter(|&&l| l).count() as f64;
                let tolerance = if extent % 64 == 0 { 0.0 } else { 2.0 };
                assert!(
                    (on - extent as f64 / 2.0).abs() <= tolerance,
                    "{extent} {shift}: {on}"
                );
            }
            for i in 0..extent {
                let lit_in = SEPARATION_SHIFTS_DEG
                    .iter()
                    .filter(|&&shift_deg| {
                        let s = SeparationPattern {
                            axis: Axis::Y,
                            shift_deg,
                        };
                        is_lit(&s, i, extent)
                    })
                    .count();
                assert_eq!(lit_in, 2, "pixel {i} of {extent}");
            }
        }
        // A 256-pixel region: period 4 px, 90° = 1 px.
        let s0 = SeparationPattern {
            axis: Axis::X,
            shift_deg: 0,
        };
        let s90 = SeparationPattern {
            axis: Axis::X,
            shift_deg: 90,
        };
        for i in 0..255 {
            assert_eq!(is_lit(&s90, i, 256), is_lit(&s0, i + 1, 256));
            assert_eq!(is_lit(&s0, i, 256), i % 4 < 2);
        }
    }

    #[test]
    fn products_are_sinusoid_times_perpendicular_square_wave() {
        let region = Rect::new(256, 16, 768, 768);
        for e in [est(Axis::X, 8, 90), est(Axis::Y, 4, 45)] {
            let sin_img = render(&PatternId::Estimation(e), W, H, region).unwrap();
            for shift in SEPARATION_SHIFTS_DEG {
                let p = PatternId::Product {
                    estimation: e,
                    shift_deg: shift,
                };
                let img = render(&p, W, H, region).unwrap();
                for y in 0..region.height {
                    for x in 0..region.width {
                        // The square wave runs along the axis perpendicular to the sinusoid.
                        let (along, across, n_along, n_across) = match e.axis {
                            Axis::X => (x, y, region.width, region.height),
                            Axis::Y => (y, x, region.height, region.width),
                        };
                        let s = sinus(e.cycles as f64, e.phase_deg as f64, along, n_along);
                        let q = square(shift as f64, across, n_across);
                        let got = px(&img, region.x + x, region.y + y);
                        assert_eq!(got, level(s * q), "{p} at {x},{y}");
                        let sin_px = px(&sin_img, region.x + x, region.y + y);
                        assert_eq!(got, if q == 1.0 { sin_px } else { 0 });
                    }
                }
            }
        }
    }

    #[test]
    fn standalone_separation_patterns_vary_along_x_only() {
        let region = Rect::new(0, 0, 256, 128);
        for shift in SEPARATION_SHIFTS_DEG {
            let id = PatternId::Separation(SeparationPattern {
                axis: STANDALONE_SEPARATION_AXIS,
                shift_deg: shift,
            });
            let img = render(&id, 256, 128, region).unwrap();
            for y in 0..128 {
                for x in 0..256 {
                    assert_eq!(px(&img, x, y), level(square(shift as f64, x, 256)));
                }
            }
        }
    }

    #[test]
    fn every_pattern_is_black_outside_the_region_and_placed_in_it() {
        let region = Rect::new(300, 100, 512, 384);
        for p in all_patterns() {
            let img = render(&p, W, H, region).unwrap();
            assert_eq!((img.width, img.height, img.data.len()), (W, H, W * H));
            for y in 0..H {
                for x in 0..W {
                    let inside = (300..812).contains(&x) && (100..484).contains(&y);
                    let v = px(&img, x, y);
                    if !inside {
                        assert_eq!(v, 0, "{p} at {x},{y}");
                    } else if p == PatternId::White {
                        assert_eq!(v, 255);
                    }
                }
            }
        }
        // The region's first pixel is u = 0.5/512 of the sinusoid.
        let e = est(Axis::X, 32, 90);
        let img = render(&PatternId::Estimation(e), W, H, region).unwrap();
        assert_eq!(px(&img, 300, 100), level(sinus(32.0, 90.0, 0, 512)));
        assert_eq!(px(&img, 811, 483), level(sinus(32.0, 90.0, 511, 512)));
    }

    #[test]
    fn regions_outside_the_raster_are_errors() {
        for region in [
            Rect::new(1000, 0, 281, 10),
            Rect::new(0, 0, 0, 10),
            Rect::new(0, 700, 10, 101),
        ] {
            assert_eq!(
                render(&PatternId::White, W, H, region),
                Err(PatternError::RegionOutside {
                    region,
                    width: W,
                    height: H
                })
            );
        }
    }

    #[test]
    fn sequences_have_the_documented_order() {
        let est_list = estimation_patterns();
        assert_eq!(est_list.len(), 32);
        assert_eq!(est_list[0].to_string(), "est-x-c04-p000");
        assert_eq!(est_list[1].to_string(), "est-x-c04-p045");
        assert_eq!(est_list[4].to_string(), "est-x-c08-p000");
        assert_eq!(est_list[16].to_string(), "est-y-c04-p000");
        assert_eq!(est_list[31].to_string(), "est-y-c32-p135");
        let reference = reference_sequence();
        assert_eq!(reference.len(), 32 + 128);
        for (r, e) in reference.iter().zip(&est_list) {
            assert_eq!(r, &PatternId::Estimation(*e));
        }
        let material = material_sequence();
        assert_eq!(&reference[32..], &material[..]);
        assert_eq!(material.len(), 128);
        for (g, group) in material.chunks(4).enumerate() {
            for (k, p) in group.iter().enumerate() {
                assert_eq!(p.estimation(), Some(est_list[g]));
                let sep = p.separation().unwrap();
                assert_eq!(sep.shift_deg, [0, 90, 180, 270][k]);
                assert_eq!(sep.axis, est_list[g].axis.perpendicular());
            }
        }
        let all = all_patterns();
        assert_eq!(all[0], PatternId::Black);
        assert_eq!(all[1], PatternId::White);
        assert_eq!(all[2..34], reference[..32]);
        assert_eq!(all[38..], material[..]);
    }

    #[test]
    fn default_region_is_a_centred_multiple_of_256() {
        assert_eq!(default_region(1280, 800), Rect::new(256, 16, 768, 768));
        assert_eq!(default_region(1920, 1080), Rect::new(448, 28, 1024, 1024));
        assert_eq!(default_region(200, 100), Rect::new(50, 0, 100, 100));
    }

    #[test]
    fn quantisation_rounds_to_nearest_level() {
        assert_eq!(quantize(0.0), 0);
        assert_eq!(quantize(1.0), 255);
        assert_eq!(quantize(0.5), 128); // 127.5 rounds up
        assert_eq!(quantize(0.4 / 255.0), 0);
        assert_eq!(quantize(0.6 / 255.0), 1);
        assert_eq!(quantize(-0.2), 0);
        assert_eq!(quantize(1.7), 255);
    }
}
