//! Whether an estimate fits in memory, judged before anything is captured
//! or claimed: a scan of a large ROI would otherwise capture for many
//! minutes and then be killed for memory in its fit. The need is the
//! estimator's own prediction ([`estimator::memory`]) for the fit region,
//! the fitted patterns and the rank the reference's irradiance gives, plus
//! the input images the engine holds while it fits.

use super::process;
use super::request::EstimatorParams;
use super::ServiceError;
use crate::config::{Config, EstimatorInput};
use crate::estimator::memory::{held_out_fit_bytes, peak_bytes, FitShape};
use crate::estimator::{self, HeldOut};
use crate::image::{Plane, Rect};
use crate::session::{self, Session};

/// Share of the machine's physical memory an estimate may use where
/// `estimator.memory_limit_mib` is not set: the rest is the daemon's own
/// (frames in flight, previews) and the system's.
const DEFAULT_SHARE_OF_MEMORY: f64 = 0.8;

/// Pixels the rank is estimated on, about: a Gram matrix of 128 patterns
/// on 2^16 pixels takes a fraction of a second.
const RANK_SAMPLE_PIXELS: usize = 1 << 16;

/// The memory estimates may use: `estimator.memory_limit_mib`, else
/// [`DEFAULT_SHARE_OF_MEMORY`] of `MemTotal` in `/proc/meminfo`; `None`
/// (no limit, with a warning) where neither is known.
pub fn limit_bytes(config: &Config) -> Option<u64> {
    if let Some(mib) = config.estimator.memory_limit_mib {
        return Some(mib.saturating_mul(1 << 20));
    }
    let total = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|text| mem_total_bytes(&text));
    match total {
        Some(total) => Some((total as f64 * DEFAULT_SHARE_OF_MEMORY) as u64),
        None => {
            tracing::warn!(
                "/proc/meminfo gives no MemTotal: estimates have no memory limit \
                 (set estimator.memory_limit_mib)"
            );
            None
        }
    }
}

/// `MemTotal` of a `/proc/meminfo` text, in bytes.
pub fn mem_total_bytes(meminfo: &str) -> Option<u64> {
    let line = meminfo.lines().find(|l| l.starts_with("MemTotal:"))?;
    let mut fields = line["MemTotal:".len()..].split_whitespace();
    let value: u64 = fields.next()?.parse().ok()?;
    match fields.next() {
        Some("kB") => value.checked_mul(1024),
        _ => None,
    }
}

/// What an estimate of one material would need.
#[derive(Clone, Debug, PartialEq)]
pub struct Need {
    /// The reported ROI (sensor coordinates).
    pub roi: Rect,
    pub input: EstimatorInput,
    pub patterns: usize,
    /// Pattern directions kept, as estimated from the reference.
    pub directions: usize,
    pub channels: usize,
    pub bytes: u64,
}

/// How [`need`] counts the pattern directions an estimate keeps.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Directions {
    /// As many as patterns: an upper bound that reads one image only.
    AtMost,
    /// The rank the reference's irradiance gives: reads every fitted
    /// pattern's image.
    Measured,
}

/// The peak memory of an estimate with `params` of a material captured on
/// `rig` against `reference`: one channel's fit at a time, the other
/// channels' held-out fits waiting, and every channel's irradiance and
/// observed images. Reads the reference's HDR images of the fitted
/// patterns (the first only for [`Directions::AtMost`]), each subsampled
/// as it is read.
pub fn need(
    reference: &Session,
    rig: &session::Rig,
    params: &EstimatorParams,
    directions: Directions,
) -> Result<Need, String> {
    let names = process::fitted_patterns(params.input);
    let mut frame = None;
    let mut channels = 1;
    // Per colour channel, its subsampled plane of every pattern read.
    let mut sampled: Vec<Vec<Plane<f32>>> = Vec::new();
    let read = match directions {
        Directions::AtMost => 1,
        Directions::Measured => names.len(),
    };
    for name in &names[..read] {
        let hdr = reference
            .read_hdr(name)
            .map_err(|e| format!("reading the reference's HDR image of {name}: {e}"))?;
        channels = if hdr.get("R").is_some() { 3 } else { 1 };
        let colours = if channels == 3 {
            &["R", "G", "B"][..]
        } else {
            &["Y"]
        };
        let planes = colours
            .iter()
            .map(|&c| {
                hdr.get(c)
                    .ok_or_else(|| format!("the reference's hdr/{name}.exr has no channel {c}"))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let (w, h) = (planes[0].width, planes[0].height);
        if frame.is_none() {
            let (roi, margin) = process::reported_in_image(rig, w, h)?;
            frame = Some((roi, margin, estimator::fit_rect(roi, margin, w, h)));
        }
        let fit = frame.map_or(Rect::new(0, 0, w, h), |f| f.2);
        if !fit.fits_in(w, h) {
            return Err(format!(
                "the reference's hdr/{name}.exr is {w}x{h}, unlike the others"
            ));
        }
        // The bound needs the image's size only, not its samples.
        if directions == Directions::Measured {
            sampled.resize_with(planes.len(), Vec::new);
            for (plane, of_colour) in planes.iter().zip(&mut sampled) {
                of_colour.push(subsample(plane, fit, sample_stride(fit)));
            }
        }
    }
    let (roi, margin, fit) = frame.ok_or("no fitted pattern")?;
    let cfg = estimator::EstimatorConfig {
        margin_px: margin,
        ..process::estimator_config(params, process::separation_period_px(rig))
    };
    let directions = match directions {
        Directions::AtMost => names.len(),
        Directions::Measured => most_directions(&sampled, &cfg)?,
    };
    let shape = FitShape::of(&cfg, roi, fit, names.len(), directions);
    let waiting = match cfg.heldout {
        HeldOut::None => 0,
        _ => (channels as u64 - 1) * held_out_fit_bytes(&shape),
    };
    // Per channel and pattern an irradiance and an observed f32 image,
    // and the validity mask.
    let pixels = (fit.width * fit.height) as u64;
    let images = (2 * 4 * (names.len() * channels) as u64 + 1) * pixels;
    Ok(Need {
        roi: rig.reported(),
        input: params.input,
        patterns: names.len(),
        directions,
        channels,
        bytes: peak_bytes(&shape) + waiting + images,
    })
}

/// The most pattern directions any colour channel keeps, of the planes
/// `sampled[c]` of channel `c`: each channel is fitted in its own pattern
/// space, and the largest sets the peak.
fn most_directions(
    sampled: &[Vec<Plane<f32>>],
    cfg: &estimator::EstimatorConfig,
) -> Result<usize, String> {
    sampled.iter().try_fold(0, |most, planes| {
        let (w, h) = (planes[0].width, planes[0].height);
        estimator::pattern_rank(planes, Rect::new(0, 0, w, h), cfg)
            .map(|rank| rank.max(most))
            .map_err(|e| e.to_string())
    })
}

/// What a refused scan can do instead.
pub const SCAN_INSTEAD: &str =
    "capture a smaller ROI (capture.roi or capture.default_roi_size), or scan with \"estimate\": false";
/// What a refused re-estimate can do instead.
pub const ESTIMATE_INSTEAD: &str =
    "the session's ROI is fixed: estimate it where more memory may be used (estimator.memory_limit_mib)";
/// What a refused resume can do instead.
pub const RESUME_INSTEAD: &str =
    "resume with \"estimate\": false and estimate where more memory may be used";

/// Refuses an estimate with `params` of a material on `rig` against
/// `reference` that would need more than `limit` bytes, naming what to do
/// instead (`instead`, and the separated input where that would fit). A
/// reference whose images the prediction cannot use (unreadable, or of
/// another size than the rig's) is refused as incompatible: the estimate
/// would fail on it after the whole capture. Most estimates fit even if
/// they kept a direction per pattern: only those that would not read the
/// whole reference for their rank.
pub fn check(
    reference: &Session,
    rig: &session::Rig,
    params: &EstimatorParams,
    limit: u64,
    instead: &str,
) -> Result<(), ServiceError> {
    let bounded = need(reference, rig, params, Directions::AtMost).map(|n| n.bytes <= limit);
    if bounded == Ok(true) {
        return Ok(());
    }
    let unusable = |why: String| ServiceError::Incompatible {
        reference: reference.manifest().id.clone(),
        why: format!("{why}; capture a new reference (POST /v1/references)"),
    };
    let predicted = need(reference, rig, params, Directions::Measured).map_err(unusable)?;
    tracing::info!(
        bytes = predicted.bytes,
        limit,
        directions = predicted.directions,
        "the estimate's predicted memory"
    );
    if predicted.bytes <= limit {
        return Ok(());
    }
    let mut advice = instead.to_string();
    if params.input == EstimatorInput::Total {
        let separated = EstimatorParams {
            input: EstimatorInput::Separated,
            ..params.clone()
        };
        if let Ok(s) = need(reference, rig, &separated, Directions::Measured) {
            if s.bytes <= limit {
                advice += &format!(
                    "; or fit the separated input (\"estimator\": {{\"input\": \"separated\"}}), \
                     which would need about {:.1} GiB",
                    gib(s.bytes)
                );
            }
        }
    }
    Err(ServiceError::TooLarge {
        roi: predicted.roi,
        input: predicted.input,
        patterns: predicted.patterns,
        directions: predicted.directions,
        channels: predicted.channels,
        needed_gib: gib(predicted.bytes),
        limit_gib: gib(limit),
        advice,
    })
}

fn gib(bytes: u64) -> f64 {
    bytes as f64 / f64::from(1u32 << 30)
}

/// The stride that leaves about [`RANK_SAMPLE_PIXELS`] of `fit` (or fewer):
/// an odd prime, so that it does not alias a pattern's period onto a few
/// phases (every phase of an integer period it does not divide is
/// sampled).
fn sample_stride(fit: Rect) -> usize {
    let pixels = (fit.width * fit.height) as f64;
    let mut s = (pixels / RANK_SAMPLE_PIXELS as f64).sqrt().ceil() as usize;
    if s <= 1 {
        return 1;
    }
    // Odd: an even stride would halve the phases of an even period.
    s = s.max(3);
    while !(2..s)
        .take_while(|d| d * d <= s)
        .all(|d| !s.is_multiple_of(d))
    {
        s += 1;
    }
    s
}

/// Every `stride`-th pixel of every `stride`-th row of `rect` in `p`.
fn subsample(p: &Plane<f32>, rect: Rect, stride: usize) -> Plane<f32> {
    let (w, h) = (rect.width.div_ceil(stride), rect.height.div_ceil(stride));
    Plane::from_fn(w, h, |x, y| p.get(rect.x + x * stride, rect.y + y * stride))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mem_total_is_read_in_kib() {
        let text = "MemFree:  100 kB\nMemTotal:       16318480 kB\nBuffers: 3 kB\n";
        assert_eq!(mem_total_bytes(text), Some(16318480 * 1024));
        assert_eq!(mem_total_bytes("MemFree: 100 kB\n"), None);
        assert_eq!(mem_total_bytes("MemTotal: lots\n"), None);
    }

    #[test]
    fn the_channel_with_the_most_directions_sets_them() {
        let wave = |k: usize| {
            move |x: usize, y: usize| {
                let t = std::f32::consts::TAU * (x + 3 * y) as f32 / 16.0;
                1.0 + 0.5 * [t.cos(), t.sin(), (2.0 * t).cos(), (2.0 * t).sin()][k]
            }
        };
        // Sixteen patterns: four independent ones four times in one
        // channel, one in all of the other. (With repeats the smallest
        // eigenvalues are zeros, so the noise floor cannot take a signal
        // direction for noise.)
        let rich: Vec<Plane<f32>> = (0..16)
            .map(|k| Plane::from_fn(32, 32, wave(k % 4)))
            .collect();
        let flat: Vec<Plane<f32>> = (0..16).map(|_| Plane::from_fn(32, 32, wave(0))).collect();
        let cfg = estimator::EstimatorConfig {
            margin_px: 0,
            ..Default::default()
        };
        assert_eq!(most_directions(std::slice::from_ref(&flat), &cfg), Ok(1));
        assert_eq!(most_directions(std::slice::from_ref(&rich), &cfg), Ok(4));
        assert_eq!(most_directions(&[flat.clone(), rich.clone()], &cfg), Ok(4));
        assert_eq!(most_directions(&[rich, flat], &cfg), Ok(4));
    }

    #[test]
    fn strides_are_primes_leaving_about_the_sample() {
        assert_eq!(sample_stride(Rect::new(0, 0, 256, 256)), 1);
        // 2048²/2^16 = 64: stride 8, the next prime 11.
        assert_eq!(sample_stride(Rect::new(0, 0, 2048, 2048)), 11);
        assert_eq!(sample_stride(Rect::new(0, 0, 300, 300)), 3);
        assert_eq!(sample_stride(Rect::new(0, 0, 700, 700)), 3);
    }
}
