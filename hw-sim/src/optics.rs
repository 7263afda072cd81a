//! Projector optics: from the 8-bit raster the projector shows to the
//! irradiance on the surface, sampled on the camera's pixel grid.
//!
//! For a camera pixel `p` (sensor coordinates):
//!
//! 1. `s x s` sub-samples of the pixel's footprint are mapped through the
//!    camera-to-projector homography; each lands in one projector pixel
//!    (projector pixels are uniformly lit squares) or outside the raster
//!    (no light). Their mean of `response(v)` is the sharp image.
//! 2. `response(v) = β + (1 - β) (v / 255)^γ`: black is not black (leakage β),
//!    and the drive-to-light curve is a power law (γ ≈ 2.2 on real
//!    projectors, which rarely let it be set to 1).
//! 3. Falloff: `1 - f · (d / d_corner)^2`, with `d` the distance of `H(p)`
//!    from the projector raster's centre, `d_corner` that of its corner.
//! 4. Defocus: a normalised, truncated (3σ) Gaussian blur of σ camera pixels.
//! 5. Times `peak_irradiance` (irradiance of full white at the centre).
//!
//! Light outside the camera's ROI is computed the same way, so the material
//! really is lit beyond the region the estimator looks at.

use crate::geometry::Homography;
use crate::raster::GreyRaster;
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProjectorOptics {
    /// Raster size the projector expects.
    pub width: usize,
    pub height: usize,
    /// Exponent of the drive-to-light curve.
    pub gamma: f64,
    /// Light emitted for drive 0, as a fraction of drive 255 (β).
    pub black_leakage: f64,
    /// Irradiance of drive 255 at the projector's centre (scene units).
    pub peak_irradiance: f64,
    /// Fractional irradiance loss at the projector's corner.
    pub falloff: f64,
    /// Defocus blur, σ in camera pixels on the surface.
    pub defocus_sigma_px: f64,
    /// Sub-samples per camera pixel along each axis.
    pub supersampling: usize,
    /// Maps camera sensor coordinates to projector raster coordinates.
    pub camera_to_projector: Homography,
}

impl ProjectorOptics {
    /// Relative emitted light for each drive level 0..=255.
    pub fn response_table(&self) -> [f32; 256] {
        let mut t = [0f32; 256];
        for (v, out) in t.iter_mut().enumerate() {
            let x = v as f64 / 255.0;
            *out = (self.black_leakage + (1.0 - self.black_leakage) * x.powf(self.gamma)) as f32;
        }
        t
    }

    pub(crate) fn validate(&self) -> Result<(), String> {
        if self.width == 0 || self.height == 0 {
            return Err(format!(
                "projector.width x height = {}x{} must be positive",
                self.width, self.height
            ));
        }
        if !(self.gamma.is_finite() && self.gamma > 0.0) {
            return Err(format!("projector.gamma = {} must be positive", self.gamma));
        }
        if !(0.0..1.0).contains(&self.black_leakage) {
            return Err(format!(
                "projector.black_leakage = {} must be in [0, 1)",
                self.black_leakage
            ));
        }
        if !(self.peak_irradiance.is_finite() && self.peak_irradiance > 0.0) {
            return Err(format!(
                "projector.peak_irradiance = {} must be positive",
                self.peak_irradiance
            ));
        }
        if !(0.0..1.0).contains(&self.falloff) {
            return Err(format!(
                "projector.falloff = {} must be in [0, 1)",
                self.falloff
            ));
        }
        if !(self.defocus_sigma_px.is_finite() && (0.0..=20.0).contains(&self.defocus_sigma_px)) {
            return Err(format!(
                "projector.defocus_sigma_px = {} must be in [0, 20]",
                self.defocus_sigma_px
            ));
        }
        if !(1..=16).contains(&self.supersampling) {
            return Err(format!(
                "projector.supersampling = {} must be in 1..=16",
                self.supersampling
            ));
        }
        if !self.camera_to_projector.is_finite() || self.camera_to_projector.inverse().is_none() {
            return Err(
                "projector.camera_to_projector is not an invertible finite homography".into(),
            );
        }
        Ok(())
    }
}

/// A region of the surface in camera sensor coordinates; may reach beyond
/// the sensor (negative origin) since the material does.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Region {
    pub x0: i64,
    pub y0: i64,
    pub width: usize,
    pub height: usize,
}

impl Region {
    pub(crate) fn len(&self) -> usize {
        self.width * self.height
    }

    pub(crate) fn grow(&self, by: usize) -> Region {
        Region {
            x0: self.x0 - by as i64,
            y0: self.y0 - by as i64,
            width: self.width + 2 * by,
            height: self.height + 2 * by,
        }
    }

    /// Centre of pixel `i` (row-major) in sensor coordinates.
    pub(crate) fn centre(&self, i: usize) -> (f64, f64) {
        (
            (self.x0 + (i % self.width) as i64) as f64 + 0.5,
            (self.y0 + (i / self.width) as i64) as f64 + 0.5,
        )
    }

    /// Copy the sub-region `inner` (which must lie inside) out of `data`.
    pub(crate) fn crop(&self, data: &[f32], inner: &Region) -> Vec<f32> {
        let ox = (inner.x0 - self.x0) as usize;
        let oy = (inner.y0 - self.y0) as usize;
        let mut out = Vec::with_capacity(inner.len());
        for y in 0..inner.height {
            let row = (oy + y) * self.width + ox;
            out.extend_from_slice(&data[row..row + inner.width]);
        }
        out
    }
}

/// Precomputed projector sampling for one region: for every pixel the
/// projector pixels its sub-samples land in, each with its share of the
/// sub-samples times falloff and peak irradiance (sub-samples outside the
/// raster get no light), and the blur kernel.
pub(crate) struct IrradianceMap {
    /// Region the irradiance is delivered on.
    region: Region,
    /// Region sampled before the blur (`region` grown by the blur radius).
    sampled: Region,
    /// Pixel `i`'s entries are `entries[offsets[i]..offsets[i + 1]]`.
    offsets: Vec<u32>,
    entries: Vec<(u32, f32)>,
    blur: Vec<f32>,
    table: [f32; 256],
}

impl IrradianceMap {
    pub(crate) fn new(optics: &ProjectorOptics, region: Region) -> Self {
        let sigma = optics.defocus_sigma_px;
        let radius = if sigma > 0.0 {
            (3.0 * sigma).ceil() as usize
        } else {
            0
        };
        let blur: Vec<f32> = if radius == 0 {
            vec![1.0]
        } else {
            let w: Vec<f64> = (0..=2 * radius)
                .map(|i| {
                    let d = i as f64 - radius as f64;
                    (-d * d / (2.0 * sigma * sigma)).exp()
                })
                .collect();
            let s: f64 = w.iter().sum();
            w.iter().map(|v| (v / s) as f32).collect()
        };
        let sampled = region.grow(radius);
        let s = optics.supersampling;
        let h = &optics.camera_to_projector;
        let (pw, ph) = (optics.width, optics.height);
        let (cx, cy) = (pw as f64 / 2.0, ph as f64 / 2.0);
        let corner2 = cx * cx + cy * cy;
        let mut offsets = Vec::with_capacity(sampled.len() + 1);
        let mut entries = Vec::with_capacity(sampled.len() * 4);
        let mut hits: Vec<u32> = Vec::with_capacity(s * s);
        offsets.push(0u32);
        for i in 0..sampled.len() {
            let (px, py) = sampled.centre(i);
            hits.clear();
            for b in 0..s {
                for a in 0..s {
                    let x = px - 0.5 + (a as f64 + 0.5) / s as f64;
                    let y = py - 0.5 + (b as f64 + 0.5) / s as f64;
                    if let Some((u, v)) = h.apply(x, y) {
                        if u >= 0.0 && v >= 0.0 && u < pw as f64 && v < ph as f64 {
                            hits.push((v as usize * pw + u as usize) as u32);
                        }
                    }
                }
            }
            let f = match h.apply(px, py) {
                Some((u, v)) => {
                    let d2 = (u - cx).powi(2) + (v - cy).powi(2);
                    (1.0 - optics.falloff * d2 / corner2).max(0.0)
                }
                None => 0.0,
            };
            let per_hit = optics.peak_irradiance * f / (s * s) as f64;
            hits.sort_unstable();
            let mut j = 0;
            while j < hits.len() {
                let k = hits[j];
                let run = hits[j..].iter().take_while(|&&h| h == k).count();
                entries.push((k, (per_hit * run as f64) as f32));
                j += run;
            }
            offsets.push(entries.len() as u32);
        }
        IrradianceMap {
            region,
            sampled,
            offsets,
            entries,
            blur,
            table: optics.response_table(),
        }
    }

    /// Irradiance over `region`, row-major. The raster must have the
    /// projector's size (checked by the caller).
    pub(crate) fn irradiance(&self, raster: &GreyRaster) -> Vec<f32> {
        let sharp: Vec<f32> = self
            .offsets
            .windows(2)
            .map(|w| {
                self.entries[w[0] as usize..w[1] as usize]
                    .iter()
                    .map(|&(k, wt)| wt * self.table[raster.data[k as usize] as usize])
                    .sum()
            })
            .collect();
        self.blurred(&sharp)
    }

    /// Separable blur of the sampled region, cropped to `region`.
    fn blurred(&self, sharp: &[f32]) -> Vec<f32> {
        let r = self.blur.len() / 2;
        if r == 0 {
            return sharp.to_vec();
        }
        let sw = self.sampled.width;
        let (w, h) = (self.region.width, self.region.height);
        // Horizontal pass over all sampled rows, only output columns.
        let mut tmp = vec![0f32; self.sampled.height * w];
        for y in 0..self.sampled.height {
            let row = &sharp[y * sw..(y + 1) * sw];
            for x in 0..w {
                tmp[y * w + x] = self
                    .blur
                    .iter()
                    .zip(&row[x..x + 2 * r + 1])
                    .map(|(k, v)| k * v)
                    .sum();
            }
        }
        let mut out = vec![0f32; w * h];
        for y in 0..h {
            for (k, &wk) in self.blur.iter().enumerate() {
                let src = &tmp[(y + k) * w..(y + k + 1) * w];
                for (o, &v) in out[y * w..(y + 1) * w].iter_mut().zip(src) {
                    *o += wk * v;
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn optics() -> ProjectorOptics {
        ProjectorOptics {
            width: 40,
            height: 30,
            gamma: 2.0,
            black_leakage: 0.01,
            peak_irradiance: 2.0,
            falloff: 0.0,
            defocus_sigma_px: 0.0,
            supersampling: 2,
            camera_to_projector: Homography::identity(),
        }
    }

    #[test]
    fn response_has_leakage_and_power_law() {
        let t = optics().response_table();
        assert!((t[0] - 0.01).abs() < 1e-7);
        assert!((t[255] - 1.0).abs() < 1e-7);
        let want = 0.01 + 0.99 * (128.0f64 / 255.0).powi(2);
        assert!((t[128] as f64 - want).abs() < 1e-6);
    }

    #[test]
    fn identity_mapping_reproduces_raster_and_outside_is_dark() {
        let o = optics();
        let region = Region {
            x0: -2,
            y0: 0,
            width: 10,
            height: 3,
        };
        let m = IrradianceMap::new(&o, region);
        let r = GreyRaster::from_fn(40, 30, |x, _| if x % 2 == 0 { 255 } else { 0 });
        let e = m.irradiance(&r);
        // x = -2, -1 lie left of the raster: no light at all (not even β).
        assert_eq!(e[0], 0.0);
        assert_eq!(e[1], 0.0);
        assert!((e[2] - 2.0).abs() < 1e-6); // x = 0, white
        assert!((e[3] - 0.02).abs() < 1e-6); // x = 1, black leaks β
    }

    #[test]
    fn blur_conserves_light_and_spreads_an_edge() {
        let mut o = optics();
        o.defocus_sigma_px = 1.0;
        let region = Region {
            x0: 5,
            y0: 5,
            width: 20,
            height: 10,
        };
        let m = IrradianceMap::new(&o, region);
        let r = GreyRaster::from_fn(40, 30, |x, _| if x < 15 { 255 } else { 0 });
        let e = m.irradiance(&r);
        let row = &e[5 * 20..6 * 20];
        // Far from the edge the level is the sharp one.
        assert!((row[0] - 2.0).abs() < 1e-5 && (row[19] - 0.02).abs() < 1e-5);
        // At the edge (between x = 14 and 15) light is halfway on both sides.
        let mid = (2.0 + 0.02) / 2.0;
        assert!(row[9] > mid && row[9] < 2.0 && row[10] < mid && row[10] > 0.02);
        assert!(((row[9] + row[10]) / 2.0 - mid).abs() < 1e-4);
    }

    #[test]
    fn magnified_mapping_averages_projector_pixels() {
        let mut o = optics();
        // Each camera pixel covers 2x2 projector pixels.
        o.camera_to_projector =
            Homography::rect_to_rect((0.0, 0.0, 1.0, 1.0), (0.0, 0.0, 2.0, 2.0));
        let m = IrradianceMap::new(
            &o,
            Region {
                x0: 0,
                y0: 0,
                width: 4,
                height: 4,
            },
        );
        let r = GreyRaster::from_fn(40, 30, |x, _| if x % 2 == 0 { 255 } else { 0 });
        let e = m.irradiance(&r);
        for v in e {
            assert!((v - (2.0 + 0.02) / 2.0).abs() < 1e-6);
        }
    }

    #[test]
    fn falloff_darkens_the_corners() {
        let mut o = optics();
        o.falloff = 0.2;
        let m = IrradianceMap::new(
            &o,
            Region {
                x0: 0,
                y0: 0,
                width: 40,
                height: 30,
            },
        );
        let e = m.irradiance(&GreyRaster::filled(40, 30, 255));
        let centre = e[15 * 40 + 20];
        let corner = e[0];
        assert!((centre - 2.0).abs() < 0.01);
        // Pixel (0,0)'s centre is at (0.5, 0.5), near the corner (20, 15) away.
        let d2 = 19.5f32 * 19.5 + 14.5 * 14.5;
        assert!((corner - 2.0 * (1.0 - 0.2 * d2 / 625.0)).abs() < 1e-5);
    }
}
