//! The image sensor: from radiance to digital numbers.
//!
//! Pixel value pipeline, for one output pixel (binning `b`, `n = b²`):
//!
//! 1. Mean charge rate `q = κ · V(x) · L(x)` electrons/s per unbinned pixel,
//!    `κ` = `electrons_per_s_per_radiance`, `V` the lens vignetting
//!    `1 - v (r / r_corner)²` about the sensor centre, `L` the radiance the
//!    pixel's colour filter passes (see `rig`); binned pixels average `q`.
//! 2. Expected charge `λ = (q + dark_current) · t`, with `t` the exposure
//!    read back (quantised to `exposure_step_s`).
//! 3. Shot noise: `N_e ~ Poisson(n λ)` (exact below 16 electrons, else the
//!    normal approximation `N(nλ, nλ)`, which has the same mean and
//!    variance), clipped to `[0, n · full_well]`.
//! 4. Read noise: `N_e += N(0, n σ_r²)`; then `e = N_e / n` (digital binning
//!    averages the `n` pixels).
//! 5. Conversion: `DN = round(black + g · k · e)`, `k = (2^bits - 1) / full_well`
//!    (unity gain maps a full well to full scale), clamped to
//!    `[0, 2^bits - 1]`. With a black level above zero the ADC therefore
//!    saturates slightly before the well does, as on most cameras.
//!
//! So for an unsaturated pixel `E[DN] ≈ black + g k λ` and
//! `Var[DN] ≈ (g k)² (λ + σ_r²) / n + 1/12`.

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::geometry::Rect;

/// Colour filter layout, named by the top-left 2x2 block.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Cfa {
    Rggb,
    Bggr,
    Grbg,
    Gbrg,
}

impl Cfa {
    /// Colour (0 red, 1 green, 2 blue) of sensor pixel `(x, y)`.
    pub fn colour_at(&self, x: usize, y: usize) -> usize {
        let block: [usize; 4] = match self {
            Cfa::Rggb => [0, 1, 1, 2],
            Cfa::Bggr => [2, 1, 1, 0],
            Cfa::Grbg => [1, 0, 2, 1],
            Cfa::Gbrg => [1, 2, 0, 1],
        };
        block[(y % 2) * 2 + (x % 2)]
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorConfig {
    pub width: usize,
    pub height: usize,
    /// `None`: monochrome. `Some`: Bayer mosaic in sensor coordinates.
    pub cfa: Option<Cfa>,
    /// Relative response of the red, green and blue filters.
    pub cfa_response: [f64; 3],
    /// Output bit depths the sensor offers (from 8, 12, 16).
    pub bit_depths: Vec<u8>,
    pub full_well_e: f64,
    /// σ_r, electrons rms.
    pub read_noise_e: f64,
    pub dark_current_e_per_s: f64,
    /// κ: electrons per second per unit radiance (quantum efficiency, lens,
    /// pixel area folded together).
    pub electrons_per_s_per_radiance: f64,
    /// v: fractional loss at the sensor's corner.
    pub vignetting: f64,
    pub exposure_range_s: (f64, f64),
    pub exposure_step_s: f64,
    pub gain_range: (f64, f64),
    /// Time from the end of the exposure to the frame's arrival.
    pub readout_s: f64,
}

/// Settings the camera side applies.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorSettings {
    /// Read-out region, sensor coordinates (before binning).
    pub roi: Rect,
    pub binning: usize,
    pub bits: u8,
    /// Linear gain factor.
    pub gain: f64,
    /// DN at the chosen bit depth.
    pub black_level_dn: f64,
}

impl SensorConfig {
    pub fn max_dn(bits: u8) -> u16 {
        ((1u32 << bits) - 1) as u16
    }

    /// Full sensor, no binning, the deepest offered bit depth (12 if
    /// offered), unity gain, black level at 1/64 of full scale.
    pub fn default_settings(&self) -> SensorSettings {
        let bits = if self.bit_depths.contains(&12) {
            12
        } else {
            self.bit_depths.iter().copied().max().unwrap_or(12)
        };
        SensorSettings {
            roi: Rect::new(0, 0, self.width, self.height),
            binning: 1,
            bits,
            gain: 1.0f64.clamp(self.gain_range.0, self.gain_range.1),
            black_level_dn: ((1u32 << bits) / 64) as f64,
        }
    }

    pub(crate) fn validate(&self) -> Result<(), String> {
        if self.width == 0 || self.height == 0 {
            return Err("sensor.width and sensor.height must be positive".into());
        }
        if self.bit_depths.is_empty() || self.bit_depths.iter().any(|b| ![8, 12, 16].contains(b)) {
            return Err(format!(
                "sensor.bit_depths = {:?}: choose from 8, 12, 16",
                self.bit_depths
            ));
        }
        let pos = |v: f64| v.is_finite() && v > 0.0;
        let nonneg = |v: f64| v.is_finite() && v >= 0.0;
        for (name, ok) in [
            ("sensor.full_well_e", pos(self.full_well_e)),
            ("sensor.read_noise_e", nonneg(self.read_noise_e)),
            (
                "sensor.dark_current_e_per_s",
                nonneg(self.dark_current_e_per_s),
            ),
            (
                "sensor.electrons_per_s_per_radiance",
                pos(self.electrons_per_s_per_radiance),
            ),
            (
                "sensor.vignetting",
                nonneg(self.vignetting) && self.vignetting < 1.0,
            ),
            ("sensor.exposure_step_s", pos(self.exposure_step_s)),
            ("sensor.readout_s", nonneg(self.readout_s)),
            (
                "sensor.cfa_response",
                self.cfa_response.iter().all(|&v| nonneg(v)),
            ),
            (
                "sensor.exposure_range_s",
                pos(self.exposure_range_s.0) && self.exposure_range_s.1 >= self.exposure_range_s.0,
            ),
            (
                "sensor.gain_range",
                pos(self.gain_range.0)
                    && self.gain_range.1 >= self.gain_range.0
                    && self.gain_range.1.is_finite(),
            ),
        ] {
            if !ok {
                return Err(format!(
                    "{name} is out of range in the sensor configuration"
                ));
            }
        }
        Ok(())
    }

    pub(crate) fn validate_settings(&self, s: &SensorSettings) -> Result<(), String> {
        if !s.roi.fits_in(self.width, self.height) {
            return Err(format!(
                "roi {}x{}+{}+{} does not fit the {}x{} sensor",
                s.roi.width, s.roi.height, s.roi.x, s.roi.y, self.width, self.height
            ));
        }
        if !(1..=8).contains(&s.binning)
            || !s.roi.width.is_multiple_of(s.binning)
            || !s.roi.height.is_multiple_of(s.binning)
        {
            return Err(format!(
                "binning = {} must be in 1..=8 and divide the roi {}x{}",
                s.binning, s.roi.width, s.roi.height
            ));
        }
        if self.cfa.is_some()
            && (s.binning != 1 || !s.roi.x.is_multiple_of(2) || !s.roi.y.is_multiple_of(2))
        {
            return Err("a Bayer sensor needs binning = 1 and an even roi origin".into());
        }
        if !self.bit_depths.contains(&s.bits) {
            return Err(format!(
                "bits = {} is not offered (offered: {:?})",
                s.bits, self.bit_depths
            ));
        }
        if !(s.gain.is_finite() && s.gain >= self.gain_range.0 && s.gain <= self.gain_range.1) {
            return Err(format!(
                "gain = {} is outside {}..={}",
                s.gain, self.gain_range.0, self.gain_range.1
            ));
        }
        let max_black = (Self::max_dn(s.bits) / 4) as f64;
        if !(s.black_level_dn.is_finite() && (0.0..=max_black).contains(&s.black_level_dn)) {
            return Err(format!(
                "black_level_dn = {} is outside 0..={max_black} at {} bits",
                s.black_level_dn, s.bits
            ));
        }
        Ok(())
    }

    /// The exposure the sensor actually applies for a request, `None` if the
    /// request is outside the range.
    pub fn quantise_exposure(&self, requested_s: f64) -> Option<f64> {
        let (lo, hi) = self.exposure_range_s;
        if !(requested_s.is_finite() && requested_s >= lo && requested_s <= hi) {
            return None;
        }
        let steps = (requested_s / self.exposure_step_s).round().max(1.0);
        Some((steps * self.exposure_step_s).clamp(lo, hi))
    }

    /// `V(x)` at the centre of sensor pixel `(x, y)`.
    pub fn vignette(&self, x: usize, y: usize) -> f64 {
        let cx = self.width as f64 / 2.0;
        let cy = self.height as f64 / 2.0;
        let d2 = (x as f64 + 0.5 - cx).powi(2) + (y as f64 + 0.5 - cy).powi(2);
        1.0 - self.vignetting * d2 / (cx * cx + cy * cy)
    }
}

/// Below this many expected electrons shot noise is drawn exactly.
const EXACT_POISSON_BELOW: f64 = 16.0;

/// Poisson sample by inversion of the CDF: one uniform, about `λ + 1` steps.
fn poisson_small(lambda: f64, rng: &mut impl Rng) -> f64 {
    let u: f64 = rng.random();
    let mut p = (-lambda).exp();
    let mut cdf = p;
    let mut k = 0u32;
    while u > cdf && k < 1000 {
        k += 1;
        p *= lambda / k as f64;
        cdf += p;
    }
    k as f64
}

/// Digitise one frame. `rate` holds `q` (electrons/s per unbinned pixel,
/// already binned and vignetted) for every output pixel.
pub(crate) fn digitise(
    cfg: &SensorConfig,
    s: &SensorSettings,
    rate: &[f32],
    exposure_s: f64,
    rng: &mut impl Rng,
) -> Vec<u16> {
    let n = (s.binning * s.binning) as f64;
    let max = SensorConfig::max_dn(s.bits) as f64;
    let k = s.gain * max / cfg.full_well_e;
    let well = n * cfg.full_well_e;
    let read_var = n * cfg.read_noise_e * cfg.read_noise_e;
    let read_sd = read_var.sqrt();
    rate.iter()
        .map(|&q| {
            let lambda = n * (q as f64 + cfg.dark_current_e_per_s) * exposure_s;
            let e = if lambda < EXACT_POISSON_BELOW {
                let shot = if lambda > 0.0 {
                    poisson_small(lambda, rng).min(well)
                } else {
                    0.0
                };
                if read_sd > 0.0 {
                    let z: f64 = StandardNormal.sample(rng);
                    shot + read_sd * z
                } else {
                    shot
                }
            } else if lambda + 6.0 * lambda.sqrt() < well {
                // The well cannot clip: shot and read noise in one draw.
                let z: f64 = StandardNormal.sample(rng);
                lambda + (lambda + read_var).sqrt() * z
            } else {
                let z: f64 = StandardNormal.sample(rng);
                let shot = (lambda + lambda.sqrt() * z).clamp(0.0, well);
                let z: f64 = StandardNormal.sample(rng);
                shot + read_sd * z
            };
            let dn = (s.black_level_dn + k * e / n).round();
            dn.clamp(0.0, max) as u16
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn small_poisson_has_its_moments() {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let lambda = 11.5;
        let n = 200_000;
        let v: Vec<f64> = (0..n).map(|_| poisson_small(lambda, &mut rng)).collect();
        let m = v.iter().sum::<f64>() / n as f64;
        let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n as f64;
        assert!((m - lambda).abs() < 0.05, "{m}");
        assert!((var / lambda - 1.0).abs() < 0.02, "{var}");
        let p0 = v.iter().filter(|&&x| x == 0.0).count() as f64 / n as f64;
        assert!(p0 < 1e-4);
    }

    #[test]
    fn cfa_layouts() {
        assert_eq!(Cfa::Rggb.colour_at(0, 0), 0);
        assert_eq!(Cfa::Rggb.colour_at(1, 1), 2);
        assert_eq!(Cfa::Bggr.colour_at(0, 0), 2);
        assert_eq!(Cfa::Grbg.colour_at(1, 0), 0);
        assert_eq!(Cfa::Gbrg.colour_at(0, 1), 0);
        assert_eq!(Cfa::Gbrg.colour_at(3, 2), 2);
    }
}
