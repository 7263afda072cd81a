//! Bad input to the estimator is a clear error, never a panic or a NaN:
//! mismatched image sizes, non-finite samples, an all-zero irradiance image,
//! too few patterns, no Gaussians, an ROI outside the frame. Degenerate but
//! valid input (a black material, masked NaNs) gives finite weights.

use scatterscan_estimator as estimator;
use scatterscan_estimator::{
    relight, ChannelData, EstimateError, EstimatorConfig, HeldOut, ScatteringModel,
};
use scatterscan_types::image::{Plane, Rect};

const W: usize = 20;
const H: usize = 16;

/// 8 sinusoidal irradiance images and a blurred copy as "observations":
/// enough for valid input; the tests then break one thing at a time.
fn stacks() -> (Vec<Plane<f32>>, Vec<Plane<f32>>) {
    let e: Vec<Plane<f32>> = (0..8)
        .map(|k| {
            let f = 1.0 + (k / 2) as f32;
            let ph = (k % 2) as f32 * 1.3;
            Plane::from_fn(W, H, |x, y| {
                let u = if k < 4 { x } else { y } as f32;
                0.5 + 0.5 * (f * u * 0.4 + ph).sin()
            })
        })
        .collect();
    let i = e
        .iter()
        .map(|p| Plane::from_fn(W, H, |x, y| 0.6 * p.get(x, y)))
        .collect();
    (e, i)
}

fn cfg(gaussians: usize) -> EstimatorConfig {
    EstimatorConfig {
        gaussians,
        heldout: HeldOut::None,
        max_outer_iterations: 3,
        sigma_max_px: 8.0,
        ..EstimatorConfig::default()
    }
}

fn roi() -> Rect {
    Rect::new(2, 2, 16, 12)
}

fn run(
    e: &[Plane<f32>],
    i: &[Plane<f32>],
    valid: Option<&Plane<bool>>,
    roi: Rect,
    cfg: &EstimatorConfig,
) -> Result<estimator::Estimate, EstimateError> {
    let data = ChannelData {
        irradiance: e,
        observed: i,
        valid,
    };
    estimator::estimate(&data, roi, cfg)
}

fn all_finite(est: &estimator::Estimate) -> bool {
    est.weights
        .iter()
        .all(|p| p.data.iter().all(|v| v.is_finite() && *v >= 0.0))
        && est.sigmas_px.iter().all(|s| s.is_finite() && *s > 0.0)
        && est.rel_residual.is_finite()
}

#[test]
fn valid_input_gives_finite_non_negative_weights() {
    let (e, i) = stacks();
    let est = run(&e, &i, None, roi(), &cfg(2)).expect("valid input");
    assert!(all_finite(&est));
    assert_eq!(est.weights.len(), 2);
    assert_eq!((est.weights[0].width, est.weights[0].height), (16, 12));
}

#[test]
fn mismatched_image_sizes_are_named() {
    let (mut e, i) = stacks();
    e[3] = Plane::filled(W + 1, H, 0.5);
    let err = run(&e, &i, None, roi(), &cfg(2)).unwrap_err();
    assert!(
        matches!(
            err,
            EstimateError::Size {
                what: "irradiance",
                index: 3,
                got_w: 21,
                ..
            }
        ),
        "{err:?}"
    );
    assert!(err.to_string().contains("irradiance 3 is 21x16"), "{err}");

    let (e, mut i) = stacks();
    i[5] = Plane::filled(W, H - 2, 0.5);
    let err = run(&e, &i, None, roi(), &cfg(2)).unwrap_err();
    assert!(
        matches!(
            err,
            EstimateError::Size {
                what: "observed",
                index: 5,
                ..
            }
        ),
        "{err:?}"
    );

    let (e, i) = stacks();
    let mask = Plane::filled(W, H + 1, true);
    let err = run(&e, &i, Some(&mask), roi(), &cfg(2)).unwrap_err();
    assert!(
        matches!(
            err,
            EstimateError::Size {
                what: "validity mask",
                ..
            }
        ),
        "{err:?}"
    );

    let (e, i) = stacks();
    let err = run(&e, &i[..7], None, roi(), &cfg(2)).unwrap_err();
    assert_eq!(
        err,
        EstimateError::Count {
            what: "observed",
            got: 7,
            expected: 8
        }
    );
}

#[test]
fn non_finite_samples_are_located() {
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let (mut e, i) = stacks();
        e[2].set(5, 7, bad);
        let err = run(&e, &i, None, roi(), &cfg(2)).unwrap_err();
        assert!(
            matches!(
                err,
                EstimateError::NonFinite {
                    what: "irradiance",
                    index: 2,
                    x: 5,
                    y: 7,
                    ..
                }
            ),
            "{bad}: {err:?}"
        );
        let (e, mut i) = stacks();
        i[6].set(9, 3, bad);
        let err = run(&e, &i, None, roi(), &cfg(2)).unwrap_err();
        assert!(
            matches!(
                err,
                EstimateError::NonFinite {
                    what: "observed",
                    index: 6,
                    x: 9,
                    y: 3,
                    ..
                }
            ),
            "{bad}: {err:?}"
        );
        assert!(err.to_string().contains("(9, 3)"), "{err}");
    }
}

/// Planes are checked in parallel; the error is still the first bad sample
/// in plane order, then row order, and a dark plane the first of them.
#[test]
fn of_several_bad_samples_the_first_in_order_is_named() {
    let (mut e, i) = stacks();
    e[6].set(1, 1, f32::NAN);
    e[3].set(9, 4, f32::NAN);
    e[3].set(2, 5, f32::INFINITY);
    let first = match run(&e, &i, None, roi(), &cfg(2)).unwrap_err() {
        EstimateError::NonFinite {
            what, index, x, y, ..
        } => (what, index, x, y),
        other => panic!("{other:?}"),
    };
    assert_eq!(first, ("irradiance", 3, 9, 4));
    let (mut e, i) = stacks();
    e[5] = Plane::filled(W, H, 0.0);
    e[2] = Plane::filled(W, H, 0.0);
    let err = run(&e, &i, None, roi(), &cfg(2)).unwrap_err();
    assert!(
        matches!(err, EstimateError::ZeroIrradiance { index: 2, .. }),
        "{err:?}"
    );
}

#[test]
fn non_finite_samples_outside_the_fit_or_masked_out_do_not_matter() {
    // Outside the ROI (no margin): never read.
    let (mut e, mut i) = stacks();
    e[0].set(0, 0, f32::NAN);
    i[1].set(W - 1, H - 1, f32::INFINITY);
    let est = run(&e, &i, None, roi(), &cfg(2)).expect("outside the fit region");
    assert!(all_finite(&est));
    // An invalid (saturated) observation inside the ROI: masked out.
    let (e, mut i) = stacks();
    i[4].set(8, 8, f32::NAN);
    let mut mask = Plane::filled(W, H, true);
    mask.set(8, 8, false);
    let est = run(&e, &i, Some(&mask), roi(), &cfg(2)).expect("masked NaN");
    assert!(all_finite(&est));
}

#[test]
fn an_all_zero_irradiance_image_is_rejected() {
    let (mut e, i) = stacks();
    e[4] = Plane::filled(W, H, 0.0);
    let err = run(&e, &i, None, roi(), &cfg(2)).unwrap_err();
    assert!(
        matches!(err, EstimateError::ZeroIrradiance { index: 4, .. }),
        "{err:?}"
    );
    assert!(err.to_string().contains("no light"), "{err}");
}

#[test]
fn too_few_patterns_are_rejected() {
    let (e, i) = stacks();
    // Four Gaussians need four patterns; three given.
    let err = run(&e[..3], &i[..3], None, roi(), &cfg(4)).unwrap_err();
    assert!(
        matches!(
            err,
            EstimateError::TooFewPatterns {
                got: 3,
                needed: 4,
                ..
            }
        ),
        "{err:?}"
    );
    // Enough in all, too few once the held-out patterns are removed.
    let mut c = cfg(4);
    c.heldout = HeldOut::Spread(3);
    let err = run(&e[..6], &i[..6], None, roi(), &c).unwrap_err();
    assert!(
        matches!(
            err,
            EstimateError::TooFewPatterns {
                got: 3,
                heldout: 3,
                ..
            }
        ),
        "{err:?}"
    );
    let err = run(&[], &[], None, roi(), &cfg(2)).unwrap_err();
    assert!(
        matches!(err, EstimateError::TooFewPatterns { got: 0, .. }),
        "{err:?}"
    );
    // A held-out index that does not exist.
    let mut c = cfg(2);
    c.heldout = HeldOut::Indices(vec![1, 8]);
    let err = run(&e, &i, None, roi(), &c).unwrap_err();
    assert_eq!(err, EstimateError::HeldOutIndex { index: 8, count: 8 });
}

#[test]
fn zero_gaussians_is_rejected() {
    let (e, i) = stacks();
    let err = run(&e, &i, None, roi(), &cfg(0)).unwrap_err();
    assert_eq!(err, EstimateError::NoGaussians);
}

#[test]
fn an_roi_outside_the_frame_is_rejected() {
    let (e, i) = stacks();
    for bad in [
        Rect::new(10, 2, 16, 12),
        Rect::new(0, 0, 0, 5),
        Rect::new(usize::MAX, 0, 4, 4),
    ] {
        let err = run(&e, &i, None, bad, &cfg(2)).unwrap_err();
        assert!(
            matches!(err, EstimateError::RoiOutside { roi, .. } if roi == bad),
            "{bad:?}: {err:?}"
        );
    }
}

#[test]
fn bad_settings_are_named() {
    let (e, i) = stacks();
    let cases: Vec<(EstimatorConfig, &str)> = vec![
        (
            EstimatorConfig {
                sigma_min_px: 0.0,
                ..cfg(2)
            },
            "sigma_min_px",
        ),
        (
            EstimatorConfig {
                sigma_max_px: f64::NAN,
                ..cfg(2)
            },
            "sigma_max_px",
        ),
        (
            EstimatorConfig {
                sigma_init_px: Some(vec![1.0, 2.0]),
                ..cfg(2)
            },
            "sigma_init_px",
        ),
        (
            EstimatorConfig {
                min_progress: -1.0,
                ..cfg(2)
            },
            "min_progress",
        ),
    ];
    for (c, field) in cases {
        let err = run(&e, &i, None, roi(), &c).unwrap_err();
        assert!(
            matches!(err, EstimateError::Config { field: f, .. } if f == field),
            "{field}: {err:?}"
        );
    }
}

#[test]
fn no_valid_pixel_is_rejected() {
    let (e, i) = stacks();
    let mask = Plane::filled(W, H, false);
    let err = run(&e, &i, Some(&mask), roi(), &cfg(2)).unwrap_err();
    assert!(
        matches!(err, EstimateError::NoValidPixels { .. }),
        "{err:?}"
    );
}

#[test]
fn a_black_material_gives_zero_weights_not_nan() {
    let (e, _) = stacks();
    let black: Vec<Plane<f32>> = (0..8).map(|_| Plane::filled(W, H, 0.0)).collect();
    let est = run(&e, &black, None, roi(), &cfg(2)).expect("black material");
    assert!(all_finite(&est));
    assert!(est.weights.iter().all(|p| p.data.iter().all(|&v| v == 0.0)));
}

#[test]
fn channel_errors_name_the_channel() {
    let (e, i) = stacks();
    let (mut e2, i2) = stacks();
    e2[1].set(4, 4, f32::NAN);
    let chans = [
        ChannelData {
            irradiance: &e,
            observed: &i,
            valid: None,
        },
        ChannelData {
            irradiance: &e2,
            observed: &i2,
            valid: None,
        },
    ];
    let err = estimator::estimate_channels(&chans, roi(), &cfg(2), &mut |_, _| ()).unwrap_err();
    assert!(
        matches!(err, EstimateError::Channel { channel: 1, .. }),
        "{err:?}"
    );
    assert!(
        err.to_string().starts_with("channel 1: irradiance 1"),
        "{err}"
    );
}

#[test]
fn relighting_checks_its_input() {
    let model = ScatteringModel {
        surface: None,
        sigmas_px: vec![2.0, 0.7],
        weights: vec![Plane::filled(8, 6, 0.2), Plane::filled(8, 6, 0.1)],
    };
    assert!(relight(&model, &Plane::filled(8, 6, 1.0)).is_ok());
    assert!(relight(&model, &Plane::filled(6, 8, 1.0)).is_err());
    let mut light = Plane::filled(8, 6, 1.0);
    light.set(1, 1, f32::NAN);
    assert!(relight(&model, &light).is_err());
    let bad = ScatteringModel {
        surface: None,
        sigmas_px: vec![2.0, -1.0],
        ..model.clone()
    };
    assert!(relight(&bad, &Plane::filled(8, 6, 1.0)).is_err());
    let bad = ScatteringModel {
        surface: None,
        sigmas_px: vec![2.0],
        ..model
    };
    assert!(relight(&bad, &Plane::filled(8, 6, 1.0)).is_err());
}

/// A held-out fit made for one problem does not finish another: the
/// pattern count, the ROI and the settings must be those it was made for,
/// and it needs held-out patterns and exactly the patterns not held out.
#[test]
fn a_held_out_fit_checks_what_it_is_given_and_finishes() {
    let (e, i) = stacks();
    let nl = e.len();
    let mut c = cfg(2);
    c.heldout = HeldOut::Indices(vec![1]);
    c.max_outer_iterations = 1;
    let used_e: Vec<Plane<f32>> = e.iter().skip(1).cloned().collect();
    let used_i: Vec<Plane<f32>> = i.iter().skip(1).cloned().collect();
    let used = ChannelData {
        irradiance: &used_e,
        observed: &used_i,
        valid: None,
    };
    let all = ChannelData {
        irradiance: &e,
        observed: &i,
        valid: None,
    };
    let first = || estimator::fit_held_out(&used, nl, roi(), &c, &mut |_| ()).expect("valid");

    let err = estimator::fit_held_out(&all, nl, roi(), &c, &mut |_| ()).unwrap_err();
    assert!(
        err.to_string().contains("patterns not held out")
            && err.to_string().contains(&format!("expected {}", nl - 1)),
        "{err}"
    );
    let mut none = c.clone();
    none.heldout = HeldOut::None;
    let err = estimator::fit_held_out(&used, nl, roi(), &none, &mut |_| ()).unwrap_err();
    assert!(err.to_string().contains("heldout"), "{err}");

    let mut other = c.clone();
    other.gaussians = 3;
    let err = estimator::finish_estimate(first(), &all, roi(), &other, &mut |_| ()).unwrap_err();
    assert_eq!(err, EstimateError::HeldOutFitMismatch { what: "settings" });
    let smaller = Rect::new(roi().x, roi().y, roi().width - 2, roi().height);
    let err = estimator::finish_estimate(first(), &all, smaller, &c, &mut |_| ()).unwrap_err();
    assert_eq!(err, EstimateError::HeldOutFitMismatch { what: "ROI" });
    let err = estimator::finish_estimate(first(), &used, roi(), &c, &mut |_| ()).unwrap_err();
    assert_eq!(
        err,
        EstimateError::HeldOutFitMismatch {
            what: "pattern count"
        }
    );

    let est = estimator::finish_estimate(first(), &all, roi(), &c, &mut |_| ()).expect("valid");
    assert_eq!(est.heldout.map(|h| h.indices), Some(vec![1]));
}

#[test]
fn an_estimate_over_its_memory_limit_is_refused_with_what_it_needs() {
    use estimator::memory::{pattern_space_peak_bytes, peak_bytes, FitShape};
    let (e, i) = stacks();
    let free = run(&e, &i, None, roi(), &cfg(2)).expect("no limit");
    let shape = FitShape::of(&cfg(2), roi(), free.fit_rect, e.len(), free.pattern_rank);
    let (space, peak) = (pattern_space_peak_bytes(&shape), peak_bytes(&shape));
    assert!(space < peak, "{space} vs {peak}");
    let limited = |limit| EstimatorConfig {
        memory_limit_bytes: Some(limit),
        ..cfg(2)
    };
    // Less than finding the pattern directions takes: refused before.
    let err = run(&e, &i, None, roi(), &limited(space - 1)).expect_err("over the limit");
    let want = EstimateError::Memory {
        fit: roi(),
        patterns: 8,
        directions: None,
        needed_bytes: space,
        limit_bytes: space - 1,
    };
    assert_eq!(err, want);
    // Enough for that, not for the fit: refused naming the directions.
    let err = run(&e, &i, None, roi(), &limited(peak - 1)).expect_err("over the limit");
    let want = EstimateError::Memory {
        fit: roi(),
        patterns: 8,
        directions: Some(free.pattern_rank),
        needed_bytes: peak,
        limit_bytes: peak - 1,
    };
    assert_eq!(err, want);
    let msg = err.to_string();
    for part in ["16, height: 12", "GiB", "limit", "pattern directions kept"] {
        assert!(msg.contains(part), "{part:?} not in {msg}");
    }
    // What is predicted is enough, and the limit changes nothing else.
    let fits = run(&e, &i, None, roi(), &limited(peak)).expect("within the limit");
    assert_eq!(fits.weights, free.weights);
}
