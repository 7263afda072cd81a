//! HDR merge of one exposure bracket from a linear machine-vision sensor.
//!
//! Pure: frames in, radiance out, no I/O. The model, the weights, the flags
//! and the Bayer handling are specified in `docs/hdr-and-separation.md`.
//!
//! Why not a hat-function merge (Debevec): a linear 12/16-bit sensor's noise
//! is known (shot + read), so inverse-variance weights are optimal, and the
//! variances must come from the model evaluated at the *merged* radiance,
//! never from the sample itself: weighting a sample by its own value makes
//! low draws count more than high ones and biases the mean.

use crate::frame::{BayerPattern, PixelFormat, RawFrame};
use crate::image::Plane;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Noise and range of a linear sensor; part of the rig configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SensorModel {
    /// Sample value (DN) of zero light.
    pub black_level_dn: f64,
    /// Samples at or above this value (DN) are clipped.
    pub saturation_dn: f64,
    /// Electrons per DN at unit gain (at gain g it is this / g).
    pub conversion_gain_e_per_dn: f64,
    /// Read noise, electrons RMS, referred to the input.
    pub read_noise_e: f64,
}

/// An exposure whose mean is predicted within this many standard deviations
/// of saturation gets no weight: its unsaturated draws are a truncated
/// distribution, biased low.
pub const SATURATION_MARGIN_SIGMAS: f64 = 3.0;

/// Reweighting passes after the shot-noise-only start (converges in 2).
const ITERATIONS: usize = 3;

/// Relative tolerance for a dark frame's exposure and gain to count as the
/// same as its bracket frame's.
const DARK_MATCH_TOLERANCE: f64 = 1e-3;

/// The default bracket: 5 exposures, log-spaced from 0.16 s to 3.0 s
/// (method.md §4).
pub fn default_bracket() -> Vec<f64> {
    log_bracket(0.16, 3.0, 5)
}

/// `count` exposures from `shortest_s` to `longest_s` with a constant ratio.
pub fn log_bracket(shortest_s: f64, longest_s: f64, count: usize) -> Vec<f64> {
    match count {
        0 => Vec::new(),
        1 => vec![shortest_s],
        _ => {
            let ratio = (longest_s / shortest_s).ln() / (count - 1) as f64;
            (0..count)
                .map(|i| match i {
                    0 => shortest_s,
                    i if i == count - 1 => longest_s,
                    i => shortest_s * (ratio * i as f64).exp(),
                })
                .collect()
        }
    }
}

/// Which colour an HDR channel holds. EXR-style names: `Y` for mono.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Channel {
    Y,
    R,
    G,
    B,
}

impl Channel {
    pub fn name(self) -> &'static str {
        match self {
            Channel::Y => "Y",
            Channel::R => "R",
            Channel::G => "G",
            Channel::B => "B",
        }
    }
}

/// What the merge could say about a pixel.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PixelState {
    /// At least one usable exposure; radiance is the merged estimate.
    Ok,
    /// Saturated even at the shortest exposure. Invalid; radiance holds the
    /// lower bound `(saturation - black) / (t·g)` of that exposure.
    Saturated,
    /// Every sample clipped at the ADC floor (raw 0): a black level set too
    /// low. Invalid; radiance 0.
    NoSignal,
}

/// One channel of an HDR image.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HdrChannel {
    pub channel: Channel,
    /// Linear radiance, DN per second at unit gain (dark-subtracted when a
    /// dark bracket was given).
    pub radiance: Plane<f32>,
    /// Model variance of `radiance`, (DN/s)²; infinite where invalid.
    pub variance: Plane<f32>,
    /// Exposures that got weight.
    pub usable: Plane<u8>,
    pub state: Plane<PixelState>,
}

impl HdrChannel {
    pub fn is_valid(&self, x: usize, y: usize) -> bool {
        self.state.get(x, y) == PixelState::Ok
    }
}

/// Merged bracket: one channel for mono sensors, R, G, B (half resolution)
/// for Bayer sensors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HdrImage {
    pub width: usize,
    pub height: usize,
    pub channels: Vec<HdrChannel>,
}

impl HdrImage {
    pub fn channel(&self, channel: Channel) -> Option<&HdrChannel> {
        self.channels.iter().find(|c| c.channel == channel)
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum HdrError {
    #[error("HDR merge needs at least one frame: the bracket is empty")]
    EmptyBracket,
    #[error("a bracket holds at most 255 frames, got {0}")]
    TooManyFrames(usize),
    #[error(
        "{bracket} frame {index} (frame id {frame_id}) is {got}, but bracket frame 0 is {expected}"
    )]
    FrameMismatch {
        bracket: &'static str,
        index: usize,
        frame_id: u64,
        got: String,
        expected: String,
    },
    #[error(
        "{bracket} frame {index} (frame id {frame_id}) has {len} samples for {width}x{height}"
    )]
    SampleCount {
        bracket: &'static str,
        index: usize,
        frame_id: u64,
        len: usize,
        width: usize,
        height: usize,
    },
    #[error("{bracket} frame {index} (frame id {frame_id}): {field} = {value} must be finite and positive")]
    BadMeta {
        bracket: &'static str,
        index: usize,
        frame_id: u64,
        field: &'static str,
        value: f64,
    },
    #[error("the dark bracket has {got} frames but the bracket has {expected}: it needs one dark frame per exposure, in the same order")]
    DarkLength { expected: usize, got: usize },
    #[error("dark frame {index} was exposed {dark_exposure_s} s at gain {dark_gain}, bracket frame {index} {exposure_s} s at gain {gain}: they must match within 0.1%")]
    DarkMismatch {
        index: usize,
        exposure_s: f64,
        gain: f64,
        dark_exposure_s: f64,
        dark_gain: f64,
    },
    #[error("sensor model: {field} = {value}: {why}")]
    InvalidSensor {
        field: &'static str,
        value: f64,
        why: String,
    },
    #[error("a Bayer frame needs at least 2x2 pixels, got {width}x{height}")]
    BayerTooSmall { width: usize, height: usize },
}

impl SensorModel {
    /// Checks the model against the frames' pixel format.
    pub fn validate(&self, format: PixelFormat) -> Result<(), HdrError> {
        let bad = |field, value, why: String| Err(HdrError::InvalidSensor { field, value, why });
        if !(self.black_level_dn.is_finite() && self.black_level_dn >= 0.0) {
            return bad(
                "black_level_dn",
                self.black_level_dn,
                "must be finite and >= 0".into(),
            );
        }
        if !(self.saturation_dn.is_finite() && self.saturation_dn > self.black_level_dn) {
            return bad(
                "saturation_dn",
                self.saturation_dn,
                format!("must be above black_level_dn {}", self.black_level_dn),
            );
        }
        let max = f64::from(format.max_value());
        if self.saturation_dn > max {
            // Samples clip at the format's maximum: a higher threshold would
            // never see them as saturated.
            return bad(
                "saturation_dn",
                self.saturation_dn,
                format!("exceeds the largest {}-bit sample {max}", format.bits()),
            );
        }
        if !(self.conversion_gain_e_per_dn.is_finite() && self.conversion_gain_e_per_dn > 0.0) {
            return bad(
                "conversion_gain_e_per_dn",
                self.conversion_gain_e_per_dn,
                "must be finite and positive".into(),
            );
        }
        if !(self.read_noise_e.is_finite() && self.read_noise_e >= 0.0) {
            return bad(
                "read_noise_e",
                self.read_noise_e,
                "must be finite and >= 0".into(),
            );
        }
        Ok(())
    }

    /// Variance (DN²) of one sample whose light rate is `rate` DN/s at unit
    /// gain, exposed `t` s at gain `g`: shot + read noise, amplified by the
    /// gain, plus uniform quantisation (1/12 DN²).
    pub fn sample_variance(&self, rate: f64, t: f64, g: f64) -> f64 {
        self.variance_at_gain_ratio(rate, t, g / self.conversion_gain_e_per_dn)
    }

    /// [`Self::sample_variance`] with the gain over the conversion gain,
    /// `g / k`, given: the merge divides once per exposure, not per sample.
    fn variance_at_gain_ratio(&self, rate: f64, t: f64, g_over_k: f64) -> f64 {
        let k = self.conversion_gain_e_per_dn;
        let electrons = rate.max(0.0) * t * k;
        (electrons + self.read_noise_e * self.read_noise_e) * g_over_k * g_over_k + 1.0 / 12.0
    }

    /// Whether a sample of light rate `rate` (DN/s at unit gain, dark
    /// included), exposed `t` s at gain `g`, is predicted within
    /// [`SATURATION_MARGIN_SIGMAS`] of saturation: the merge gives it no
    /// weight, and an exposure plan must not count on it.
    pub fn near_saturation(&self, rate: f64, t: f64, g: f64) -> bool {
        self.near_saturation_at(rate, t, g, self.sample_variance(rate, t, g))
    }

    /// [`Self::near_saturation`] for a sample whose variance `variance`
    /// ([`Self::sample_variance`] of the same arguments) is known.
    fn near_saturation_at(&self, rate: f64, t: f64, g: f64, variance: f64) -> bool {
        let mean = self.black_level_dn + rate * t * g;
        mean + SATURATION_MARGIN_SIGMAS * variance.sqrt() >= self.saturation_dn
    }
}

/// Merges one bracket (any order) into linear radiance, optionally
/// subtracting a dark bracket taken with the same exposures and gains, in
/// the same order.
pub fn merge(
    bracket: &[RawFrame],
    dark: Option<&[RawFrame]>,
    sensor: &SensorModel,
) -> Result<HdrImage, HdrError> {
    let first = bracket.first().ok_or(HdrError::EmptyBracket)?;
    if bracket.len() > usize::from(u8::MAX) {
        return Err(HdrError::TooManyFrames(bracket.len()));
    }
    sensor.validate(first.format)?;
    check_frames("bracket", bracket, first)?;
    if let Some(dark) = dark {
        if dark.len() != bracket.len() {
            return Err(HdrError::DarkLength {
                expected: bracket.len(),
                got: dark.len(),
            });
        }
        check_frames("dark", dark, first)?;
        for (index, (f, d)) in bracket.iter().zip(dark).enumerate() {
            let close =
                |a: f64, b: f64| (a - b).abs() <= DARK_MATCH_TOLERANCE * a.abs().max(b.abs());
            if !close(f.meta.exposure_s, d.meta.exposure_s) || !close(f.meta.gain, d.meta.gain) {
                return Err(HdrError::DarkMismatch {
                    index,
                    exposure_s: f.meta.exposure_s,
                    gain: f.meta.gain,
                    dark_exposure_s: d.meta.exposure_s,
                    dark_gain: d.meta.gain,
                });
            }
        }
    }

    // Shortest first: the saturation test and the fallback look at it.
    let mut order: Vec<usize> = (0..bracket.len()).collect();
    order.sort_by(|&a, &b| {
        let s = |i: usize| bracket[i].meta.exposure_s * bracket[i].meta.gain;
        s(a).total_cmp(&s(b))
    });
    let shots: Vec<Shot> = order
        .iter()
        .map(|&i| Shot::new(bracket[i].meta.exposure_s, bracket[i].meta.gain, sensor))
        .collect();
    let frames: Vec<&[u16]> = order
        .iter()
        .map(|&i| bracket[i].pixels.as_slice())
        .collect();
    let darks: Option<Vec<&[u16]>> =
        dark.map(|d| order.iter().map(|&i| d[i].pixels.as_slice()).collect());

    let (width, height) = (first.width, first.height);
    let merge_site =
        |site: Site| merge_site(&frames, darks.as_deref(), &shots, sensor, width, site);
    match first.format {
        PixelFormat::Mono { .. } => {
            let y = merge_site(Site::full(width, height));
            Ok(HdrImage {
                width,
                height,
                channels: vec![y.into_channel(Channel::Y)],
            })
        }
        PixelFormat::Bayer { pattern, .. } => {
            if width < 2 || height < 2 {
                return Err(HdrError::BayerTooSmall { width, height });
            }
            let (w, h) = (width / 2, height / 2);
            let [r, g1, g2, b] = bayer_offsets(pattern).map(|(dx, dy)| Site {
                width: w,
                height: h,
                dx,
                dy,
                step: 2,
            });
            let r = merge_site(r).into_channel(Channel::R);
            let g = average_greens(merge_site(g1), merge_site(g2));
            let b = merge_site(b).into_channel(Channel::B);
            Ok(HdrImage {
                width: w,
                height: h,
                channels: vec![r, g, b],
            })
        }
    }
}

fn check_frames(
    bracket: &'static str,
    frames: &[RawFrame],
    first: &RawFrame,
) -> Result<(), HdrError> {
    for (index, f) in frames.iter().enumerate() {
        let frame_id = f.meta.frame_id;
        if (f.width, f.height, f.format) != (first.width, first.height, first.format) {
            return Err(HdrError::FrameMismatch {
                bracket,
                index,
                frame_id,
                got: format!("{}x{} {:?}", f.width, f.height, f.format),
                expected: format!("{}x{} {:?}", first.width, first.height, first.format),
            });
        }
        if f.pixels.len() != f.width * f.height {
            return Err(HdrError::SampleCount {
                bracket,
                index,
                frame_id,
                len: f.pixels.len(),
                width: f.width,
                height: f.height,
            });
        }
        for (field, value) in [("exposure_s", f.meta.exposure_s), ("gain", f.meta.gain)] {
            if !(value.is_finite() && value > 0.0) {
                return Err(HdrError::BadMeta {
                    bracket,
                    index,
                    frame_id,
                    field,
                    value,
                });
            }
        }
    }
    Ok(())
}

/// Offsets in the 2x2 tile of R, G (first), G (second), B.
fn bayer_offsets(pattern: BayerPattern) -> [(usize, usize); 4] {
    match pattern {
        BayerPattern::Rggb => [(0, 0), (1, 0), (0, 1), (1, 1)],
        BayerPattern::Bggr => [(1, 1), (1, 0), (0, 1), (0, 0)],
        BayerPattern::Grbg => [(1, 0), (0, 0), (1, 1), (0, 1)],
        BayerPattern::Gbrg => [(0, 1), (0, 0), (1, 1), (1, 0)],
    }
}

/// One exposure of the bracket, with what the merge derives from it for
/// every sample.
#[derive(Clone, Copy)]
struct Shot {
    t: f64,
    g: f64,
    /// `t·g`: a sample's light per DN/s of radiance.
    tg: f64,
    /// `g / k`: DN per electron.
    g_over_k: f64,
}

impl Shot {
    fn new(t: f64, g: f64, sensor: &SensorModel) -> Shot {
        Shot {
            t,
            g,
            tg: t * g,
            g_over_k: g / sensor.conversion_gain_e_per_dn,
        }
    }
}

/// Which raw samples make up one output plane: output (x, y) reads raw
/// column `x·step + dx`, row `y·step + dy`.
#[derive(Clone, Copy)]
struct Site {
    width: usize,
    height: usize,
    dx: usize,
    dy: usize,
    step: usize,
}

impl Site {
    fn full(width: usize, height: usize) -> Site {
        Site {
            width,
            height,
            dx: 0,
            dy: 0,
            step: 1,
        }
    }
}

#[derive(Clone, Copy)]
struct PixelOut {
    radiance: f64,
    variance: f64,
    usable: u8,
    state: PixelState,
}

struct Merged {
    width: usize,
    height: usize,
    pixels: Vec<PixelOut>,
}

impl Merged {
    fn into_channel(self, channel: Channel) -> HdrChannel {
        let plane = |f: &dyn Fn(&PixelOut) -> f32| Plane {
            width: self.width,
            height: self.height,
            data: self.pixels.iter().map(f).collect(),
        };
        HdrChannel {
            channel,
            radiance: plane(&|p| p.radiance as f32),
            variance: plane(&|p| p.variance as f32),
            usable: Plane {
                width: self.width,
                height: self.height,
                data: self.pixels.iter().map(|p| p.usable).collect(),
            },
            state: Plane {
                width: self.width,
                height: self.height,
                data: self.pixels.iter().map(|p| p.state).collect(),
            },
        }
    }
}

/// G = mean of the two greens of each tile; valid only where both are.
fn average_greens(a: Merged, b: Merged) -> HdrChannel {
    let pixels = a
        .pixels
        .iter()
        .zip(&b.pixels)
        .map(|(p, q)| PixelOut {
            radiance: 0.5 * (p.radiance + q.radiance),
            variance: 0.25 * (p.variance + q.variance),
            usable: p.usable.min(q.usable),
            state: match (p.state, q.state) {
                (PixelState::Ok, PixelState::Ok) => PixelState::Ok,
                (PixelState::Saturated, _) | (_, PixelState::Saturated) => PixelState::Saturated,
                _ => PixelState::NoSignal,
            },
        })
        .collect();
    Merged {
        width: a.width,
        height: a.height,
        pixels,
    }
    .into_channel(Channel::G)
}

fn merge_site(
    frames: &[&[u16]],
    darks: Option<&[&[u16]]>,
    shots: &[Shot],
    sensor: &SensorModel,
    raw_width: usize,
    site: Site,
) -> Merged {
    // Rows in parallel, each written in place; a worker keeps its buffers
    // from row to row.
    let unset = PixelOut {
        radiance: 0.0,
        variance: f64::INFINITY,
        usable: 0,
        state: PixelState::NoSignal,
    };
    let mut pixels = vec![unset; site.width * site.height];
    let buffers = || {
        (
            vec![0u16; shots.len()],
            vec![0u16; shots.len()],
            PixelScratch::default(),
        )
    };
    pixels
        .par_chunks_mut(site.width.max(1))
        .enumerate()
        .for_each_init(buffers, |(samples, dark_samples, scratch), (y, row)| {
            for (x, out) in row.iter_mut().enumerate() {
                let at = (y * site.step + site.dy) * raw_width + x * site.step + site.dx;
                for (s, f) in samples.iter_mut().zip(frames) {
                    *s = f[at];
                }
                *out = match darks {
                    Some(darks) => {
                        for (s, f) in dark_samples.iter_mut().zip(darks) {
                            *s = f[at];
                        }
                        let dark = merge_pixel(dark_samples, None, shots, sensor, scratch);
                        // The dark's own noise enters the variance; its
                        // light rate is at least 0 and, where it is not
                        // measurable, its lower bound is enough.
                        let dark_rate = dark.radiance.max(0.0);
                        let dark = Some((&dark_samples[..], dark_rate));
                        merge_pixel(samples, dark, shots, sensor, scratch)
                    }
                    None => merge_pixel(samples, None, shots, sensor, scratch),
                };
            }
        });
    Merged {
        width: site.width,
        height: site.height,
        pixels,
    }
}

/// What one worker reuses from pixel to pixel: a pixel merges only a few
/// samples, so allocating these per pixel cost about as much as the
/// arithmetic.
#[derive(Default)]
struct PixelScratch {
    /// Samples neither clipped nor zero, in bracket order.
    candidates: Vec<usize>,
    /// Of those, the ones a pass weighs, with their variance (DN²) at the
    /// pass's radiance.
    usable: Vec<(usize, f64)>,
    /// With a dark, each sample's dark variance (DN²), by bracket index:
    /// the dark's light rate is the pixel's, the same in every pass.
    dark_variance: Vec<f64>,
    /// Each sample's own radiance estimate `(s - b) / t·g`, by bracket
    /// index: the passes change a candidate's weight, not its value.
    estimates: Vec<f64>,
}

/// Merges one pixel's samples (shortest exposure first). With a dark, its
/// samples replace the black level and `dark_rate` (DN/s) is the dark's
/// light for the noise model. See docs/hdr-and-separation.md.
fn merge_pixel(
    samples: &[u16],
    dark: Option<(&[u16], f64)>,
    shots: &[Shot],
    sensor: &SensorModel,
    scratch: &mut PixelScratch,
) -> PixelOut {
    let sat = sensor.saturation_dn;
    let clipped = |raw: u16| f64::from(raw) >= sat || raw == 0;
    let offset = |j: usize| dark.map_or(sensor.black_level_dn, |(d, _)| f64::from(d[j]));

    let shortest_saturated =
        f64::from(samples[0]) >= sat || dark.is_some_and(|(d, _)| f64::from(d[0]) >= sat);
    if shortest_saturated {
        return PixelOut {
            radiance: (sat - offset(0)) / shots[0].tg,
            variance: f64::INFINITY,
            usable: 0,
            state: PixelState::Saturated,
        };
    }
    let PixelScratch {
        candidates,
        usable,
        dark_variance,
        estimates,
    } = scratch;
    candidates.clear();
    candidates.extend(
        (0..samples.len())
            .filter(|&j| !clipped(samples[j]) && !dark.is_some_and(|(d, _)| clipped(d[j]))),
    );
    if candidates.is_empty() {
        return PixelOut {
            radiance: 0.0,
            variance: f64::INFINITY,
            usable: 0,
            state: PixelState::NoSignal,
        };
    }

    // Start: the shot-noise-limited estimate Σ(s - b) / Σ t·g, whose weights
    // do not depend on the samples.
    let mut radiance = candidates
        .iter()
        .map(|&j| f64::from(samples[j]) - offset(j))
        .sum::<f64>()
        / candidates.iter().map(|&j| shots[j].tg).sum::<f64>();
    estimates.clear();
    estimates.extend((0..samples.len()).map(|j| (f64::from(samples[j]) - offset(j)) / shots[j].tg));
    let dark_rate = dark.map_or(0.0, |(_, r)| r);
    if dark.is_some() {
        dark_variance.clear();
        dark_variance.extend(
            shots
                .iter()
                .map(|shot| sensor.variance_at_gain_ratio(dark_rate, shot.t, shot.g_over_k)),
        );
    }
    let mut variance = f64::INFINITY;
    for _ in 0..ITERATIONS {
        let gross = radiance.max(0.0) + dark_rate;
        usable.clear();
        usable.extend(candidates.iter().filter_map(|&j| {
            let Shot { t, g, g_over_k, .. } = shots[j];
            let var = sensor.variance_at_gain_ratio(gross, t, g_over_k);
            (!sensor.near_saturation_at(gross, t, g, var)).then_some((j, var))
        }));
        if usable.is_empty() {
            // Even the shortest unclipped exposure is near saturation: it is
            // still the best information there is.
            let j = candidates[0];
            let Shot { t, g_over_k, .. } = shots[j];
            usable.push((j, sensor.variance_at_gain_ratio(gross, t, g_over_k)));
        }
        // Near-black: below the read noise an exposure adds next to nothing
        // and is the most exposed to black-level error (which 1/t amplifies),
        // so it goes whenever a brighter exposure is usable.
        let signal_e = |j: usize| radiance * shots[j].t * sensor.conversion_gain_e_per_dn;
        if usable
            .iter()
            .any(|&(j, _)| signal_e(j) >= sensor.read_noise_e)
        {
            usable.retain(|&(j, _)| signal_e(j) >= sensor.read_noise_e);
        }
        let (mut sum_w, mut sum_wr) = (0.0, 0.0);
        for &(j, mut var_dn) in usable.iter() {
            if dark.is_some() {
                var_dn += dark_variance[j];
            }
            let w = shots[j].tg * shots[j].tg / var_dn;
            sum_w += w;
            sum_wr += w * estimates[j];
        }
        radiance = sum_wr / sum_w;
        variance = 1.0 / sum_w;
    }
    PixelOut {
        radiance,
        variance,
        usable: usable.len() as u8,
        state: PixelState::Ok,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{FrameMeta, FrameStatus};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal, Poisson};

    const BLACK: f64 = 64.0;
    const K: f64 = 2.5; // e-/DN
    const READ_E: f64 = 2.3;
    const MAX: f64 = 4095.0;

    fn sensor() -> SensorModel {
        SensorModel {
            black_level_dn: BLACK,
            saturation_dn: MAX,
            conversion_gain_e_per_dn: K,
            read_noise_e: READ_E,
        }
    }

    fn frame(
        width: usize,
        height: usize,
        format: PixelFormat,
        pixels: Vec<u16>,
        t: f64,
        gain: f64,
    ) -> RawFrame {
        RawFrame {
            width,
            height,
            format,
            pixels,
            meta: FrameMeta {
                frame_id: 7,
                exposure_requested_s: t,
                exposure_s: t,
                gain,
                device_timestamp_ns: 0,
                host_time: chrono::DateTime::UNIX_EPOCH,
                status: FrameStatus::Ok,
            },
        }
    }

    const MONO12: PixelFormat = PixelFormat::Mono { bits: 12 };

    /// The test's own sensor: Poisson electrons, Gaussian read noise, gain,
    /// black offset, rounding and clipping to 12 bits.
    struct Sim {
        rng: ChaCha8Rng,
        read: Normal<f64>,
    }

    impl Sim {
        fn new(seed: u64) -> Sim {
            Sim {
                rng: ChaCha8Rng::seed_from_u64(seed),
                read: Normal::new(0.0, READ_E).unwrap(),
            }
        }

        fn sample(&mut self, rate: f64, t: f64, gain: f64, black: f64) -> u16 {
            let lambda = rate * t * K;
            let electrons = if lambda > 0.0 {
                Poisson::new(lambda).unwrap().sample(&mut self.rng)
            } else {
                0.0
            };
            let dn = black + (electrons + self.read.sample(&mut self.rng)) * gain / K;
            dn.round().clamp(0.0, MAX) as u16
        }

        fn frame(
            &mut self,
            rates: &[f64],
            blacks: &[f64],
            w: usize,
            t: f64,
            gain: f64,
        ) -> RawFrame {
            let pixels = rates
                .iter()
                .zip(blacks)
                .map(|(&r, &b)| self.sample(r, t, gain, b))
                .collect();
            frame(w, rates.len() / w, MONO12, pixels, t, gain)
        }
    }

    fn mean_std(v: &[f64]) -> (f64, f64) {
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let var = v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / (n - 1.0);
        (mean, var.sqrt())
    }

    /// `levels` radiances over 3 decades, `per_level` pixels each, one level
    /// per block of rows of a 64-wide image.
    fn ladder(levels: usize, per_level: usize) -> (Vec<f64>, Vec<f64>) {
        let values: Vec<f64> = (0..levels)
            .map(|i| 20.0 * 1000f64.powf(i as f64 / (levels - 1) as f64))
            .collect();
        let rates = values
            .iter()
            .flat_map(|&v| std::iter::repeat_n(v, per_level))
            .collect();
        (values, rates)
    }

    #[test]
    fn default_bracket_is_five_log_spaced_exposures() {
        let b = default_bracket();
        assert_eq!(b.len(), 5);
        assert_eq!((b[0], b[4]), (0.16, 3.0));
        let want_ratio = (3.0f64 / 0.16).powf(0.25);
        for w in b.windows(2) {
            assert!((w[1] / w[0] - want_ratio).abs() < 1e-12);
        }
        assert_eq!(log_bracket(0.5, 2.0, 1), vec![0.5]);
        assert!(log_bracket(0.5, 2.0, 0).is_empty());
    }

    #[test]
    fn merge_is_unbiased_and_beats_the_best_single_exposure_over_3_decades() {
        const N: usize = 4096;
        let (values, rates) = ladder(13, N);
        let blacks = vec![BLACK; rates.len()];
        let mut sim = Sim::new(1);
        let bracket: Vec<RawFrame> = default_bracket()
            .iter()
            .map(|&t| sim.frame(&rates, &blacks, 64, t, 1.0))
            .collect();
        let hdr = merge(&bracket, None, &sensor()).unwrap();
        assert_eq!(
            (hdr.width, hdr.height, hdr.channels.len()),
            (64, rates.len() / 64, 1)
        );
        let y = &hdr.channels[0];
        assert_eq!(y.channel, Channel::Y);

        for (level, &truth) in values.iter().enumerate() {
            let range = level * N..(level + 1) * N;
            assert!(y.state.data[range.clone()]
                .iter()
                .all(|&s| s == PixelState::Ok));
            let merged: Vec<f64> = y.radiance.data[range.clone()]
                .iter()
                .map(|&v| v as f64)
                .collect();
            let (mean, std) = mean_std(&merged);
            assert!(
                (mean / truth - 1.0).abs() < 0.005,
                "radiance {truth}: merged mean {mean} is off by {:.3}%",
                100.0 * (mean / truth - 1.0)
            );

            // The best single exposure among those the test's own model says
            // are safely unsaturated.
            let mut best = f64::INFINITY;
            let mut clean = 0;
            for f in &bracket {
                let t = f.meta.exposure_s;
                let mean_dn = BLACK + truth * t;
                let sigma_dn = ((truth * t * K + READ_E * READ_E) / (K * K)).sqrt();
                if mean_dn + 4.0 * sigma_dn >= MAX {
                    continue;
                }
                clean += 1;
                let single: Vec<f64> = f.pixels[range.clone()]
                    .iter()
                    .map(|&s| (s as f64 - BLACK) / t)
                    .collect();
                best = best.min(mean_std(&single).1);
            }
            assert!(clean >= 1);
            // One clean exposure: the merge is that exposure (f32 output).
            let bound = if clean >= 2 { 0.95 } else { 1.0 + 1e-4 };
            assert!(
                std <= bound * best,
                "radiance {truth}: merged std {std} vs best single exposure {best} ({clean} clean)"
            );

            // The reported variance is the spread the estimates actually have.
            let reported = y.variance.data[range]
                .iter()
                .map(|&v| v as f64)
                .sum::<f64>()
                / N as f64;
            assert!(
                (reported.sqrt() / std - 1.0).abs() < 0.08,
                "radiance {truth}: reported sd {} vs empirical {std}",
                reported.sqrt()
            );
        }
    }

    #[test]
    fn gain_is_normalised_to_unit_gain() {
        const N: usize = 4096;
        let rates = vec![300.0; N];
        let blacks = vec![BLACK; N];
        let mut sim = Sim::new(2);
        let bracket: Vec<RawFrame> = default_bracket()
            .iter()
            .map(|&t| sim.frame(&rates, &blacks, 64, t, 2.0))
            .collect();
        let hdr = merge(&bracket, None, &sensor()).unwrap();
        let v: Vec<f64> = hdr.channels[0]
            .radiance
            .data
            .iter()
            .map(|&v| v as f64)
            .collect();
        let (mean, _) = mean_std(&v);
        assert!((mean / 300.0 - 1.0).abs() < 0.005, "{mean}");
        // At gain 2 the 3 s frame (1800 DN of signal) is still usable, the
        // 3 s frame at 1000 DN/s would not be.
        assert!(hdr.channels[0].usable.data.iter().all(|&u| u == 5));
    }

    #[test]
    fn pixels_saturated_at_the_shortest_exposure_are_flagged_not_clipped() {
        // 0.16 s x 50000 DN/s = 8000 DN: far past 4095.
        let rates: Vec<f64> = (0..256)
            .map(|i| if i < 128 { 50_000.0 } else { 4000.0 })
            .collect();
        let blacks = vec![BLACK; 256];
        let mut sim = Sim::new(3);
        let bracket: Vec<RawFrame> = default_bracket()
            .iter()
            .map(|&t| sim.frame(&rates, &blacks, 16, t, 1.0))
            .collect();
        let y = &merge(&bracket, None, &sensor()).unwrap().channels[0];
        for i in 0..256 {
            let (x, row) = (i % 16, i / 16);
            if i < 128 {
                assert_eq!(y.state.data[i], PixelState::Saturated);
                assert!(!y.is_valid(x, row));
                assert_eq!(y.usable.data[i], 0);
                assert!(y.variance.data[i].is_infinite());
                // A lower bound, not a value.
                let bound = (MAX - BLACK) / 0.16;
                assert!((y.radiance.data[i] as f64 - bound).abs() < 1e-2 * bound);
                assert!((y.radiance.data[i] as f64) < 50_000.0);
            } else {
                assert!(y.is_valid(x, row));
                // 4000 DN/s saturates from 1.44 s on: 3 usable exposures.
                assert_eq!(y.usable.data[i], 3, "pixel {i}");
            }
        }
    }

    #[test]
    fn samples_at_the_adc_floor_give_no_signal() {
        let pixels = vec![0u16; 4];
        let bracket: Vec<RawFrame> = default_bracket()
            .iter()
            .map(|&t| frame(2, 2, MONO12, pixels.clone(), t, 1.0))
            .collect();
        let y = &merge(&bracket, None, &sensor()).unwrap().channels[0];
        assert!(y.state.data.iter().all(|&s| s == PixelState::NoSignal));
        assert!(!y.is_valid(0, 0));
    }

    #[test]
    fn dark_bracket_removes_leakage_and_unknown_offsets() {
        const N: usize = 4096;
        let signal = [40.0, 400.0, 4000.0];
        let leak = 150.0;
        // Per-pixel black offsets the sensor model does not know.
        let blacks: Vec<f64> = (0..3 * N).map(|i| BLACK - 6.0 + (i % 23) as f64).collect();
        let rates: Vec<f64> = signal
            .iter()
            .flat_map(|&s| std::iter::repeat_n(s + leak, N))
            .collect();
        let dark_rates = vec![leak; 3 * N];
        let mut sim = Sim::new(4);
        let bracket: Vec<RawFrame> = default_bracket()
            .iter()
            .map(|&t| sim.frame(&rates, &blacks, 64, t, 1.0))
            .collect();
        let dark: Vec<RawFrame> = default_bracket()
            .iter()
            .map(|&t| sim.frame(&dark_rates, &blacks, 64, t, 1.0))
            .collect();
        let with_dark = merge(&bracket, Some(&dark), &sensor()).unwrap();
        let without = merge(&bracket, None, &sensor()).unwrap();
        for (level, &s) in signal.iter().enumerate() {
            let range = level * N..(level + 1) * N;
            let mean_of = |h: &HdrImage| {
                h.channels[0].radiance.data[range.clone()]
                    .iter()
                    .map(|&v| v as f64)
                    .sum::<f64>()
                    / N as f64
            };
            let m = mean_of(&with_dark);
            assert!((m / s - 1.0).abs() < 0.005, "signal {s}: {m}");
            // Without the dark the leakage stays in.
            assert!(mean_of(&without) > s + 0.9 * leak);
        }
    }

    #[test]
    fn bayer_gives_half_resolution_r_g_b() {
        // Noise-free 5x4 frame (odd width: the last column is dropped): every
        // CFA site has its own rate so a wrong mapping shows.
        let rates = |dx: usize, dy: usize| [100.0, 200.0, 300.0, 400.0][dy * 2 + dx];
        for (pattern, r_at, b_at) in [
            (BayerPattern::Rggb, (0, 0), (1, 1)),
            (BayerPattern::Bggr, (1, 1), (0, 0)),
            (BayerPattern::Grbg, (1, 0), (0, 1)),
            (BayerPattern::Gbrg, (0, 1), (1, 0)),
        ] {
            let format = PixelFormat::Bayer { pattern, bits: 12 };
            let bracket: Vec<RawFrame> = [0.5, 1.0]
                .iter()
                .map(|&t| {
                    let px = (0..4)
                        .flat_map(|y| (0..5).map(move |x| (x, y)))
                        .map(|(x, y)| (BLACK + rates(x % 2, y % 2) * t) as u16)
                        .collect();
                    frame(5, 4, format, px, t, 1.0)
                })
                .collect();
            let hdr = merge(&bracket, None, &sensor()).unwrap();
            assert_eq!((hdr.width, hdr.height), (2, 2));
            let names: Vec<&str> = hdr.channels.iter().map(|c| c.channel.name()).collect();
            assert_eq!(names, ["R", "G", "B"]);
            let at = |c: Channel| hdr.channel(c).unwrap().radiance.get(1, 1) as f64;
            let greens = 1000.0 - rates(r_at.0, r_at.1) - rates(b_at.0, b_at.1);
            assert!(
                (at(Channel::R) - rates(r_at.0, r_at.1)).abs() < 1e-3,
                "{pattern:?}"
            );
            assert!(
                (at(Channel::B) - rates(b_at.0, b_at.1)).abs() < 1e-3,
                "{pattern:?}"
            );
            assert!((at(Channel::G) - greens / 2.0).abs() < 1e-3, "{pattern:?}");
        }
    }

    #[test]
    fn bad_brackets_are_clear_errors() {
        let f = |w, h, t| frame(w, h, MONO12, vec![100; w * h], t, 1.0);
        let s = sensor();
        assert_eq!(merge(&[], None, &s), Err(HdrError::EmptyBracket));

        let err = merge(&[f(4, 4, 0.1), f(4, 3, 0.2)], None, &s).unwrap_err();
        assert!(matches!(err, HdrError::FrameMismatch { index: 1, .. }));
        assert!(
            err.to_string().contains("4x3") && err.to_string().contains("4x4"),
            "{err}"
        );

        let mut other = f(4, 4, 0.2);
        other.format = PixelFormat::Mono { bits: 16 };
        assert!(matches!(
            merge(&[f(4, 4, 0.1), other], None, &s),
            Err(HdrError::FrameMismatch { index: 1, .. })
        ));

        let mut short = f(4, 4, 0.2);
        short.pixels.pop();
        assert!(matches!(
            merge(&[short], None, &s),
            Err(HdrError::SampleCount { len: 15, .. })
        ));

        let err = merge(&[f(4, 4, 0.0)], None, &s).unwrap_err();
        assert!(err.to_string().contains("exposure_s = 0"), "{err}");

        let dark = [f(4, 4, 0.1)];
        assert_eq!(
            merge(&[f(4, 4, 0.1), f(4, 4, 0.2)], Some(&dark), &s),
            Err(HdrError::DarkLength {
                expected: 2,
                got: 1
            })
        );
        let err = merge(&[f(4, 4, 0.1)], Some(&[f(4, 4, 0.2)]), &s).unwrap_err();
        assert!(
            matches!(err, HdrError::DarkMismatch { index: 0, .. }),
            "{err}"
        );
        assert!(matches!(
            merge(&[f(4, 4, 0.1)], Some(&[f(3, 4, 0.1)]), &s),
            Err(HdrError::FrameMismatch {
                bracket: "dark",
                ..
            })
        ));

        let mut too_high = sensor();
        too_high.saturation_dn = 65535.0;
        let err = merge(&[f(4, 4, 0.1)], None, &too_high).unwrap_err();
        assert!(err.to_string().contains("saturation_dn = 65535"), "{err}");
        let mut no_gain = sensor();
        no_gain.conversion_gain_e_per_dn = 0.0;
        assert!(matches!(
            merge(&[f(4, 4, 0.1)], None, &no_gain),
            Err(HdrError::InvalidSensor {
                field: "conversion_gain_e_per_dn",
                ..
            })
        ));

        let bayer = frame(
            1,
            4,
            PixelFormat::Bayer {
                pattern: BayerPattern::Rggb,
                bits: 12,
            },
            vec![100; 4],
            0.1,
            1.0,
        );
        assert_eq!(
            merge(&[bayer], None, &s),
            Err(HdrError::BayerTooSmall {
                width: 1,
                height: 4
            })
        );
    }

    #[test]
    fn sensor_model_round_trips_through_json() {
        let s = sensor();
        let json = serde_json::to_string(&s).unwrap();
        assert!(json.contains("\"conversion_gain_e_per_dn\":2.5"));
        assert_eq!(serde_json::from_str::<SensorModel>(&json).unwrap(), s);
    }
}
