//! Projector calibration through the camera: the response (drive level to
//! light, measured over a ramp of uniform grey levels) and the latency (from
//! `show` returning until the camera sees the change), and the settle time
//! chosen from them. Results are serde values stored with the rig.
//!
//! Run latency first with a projector whose own settle time is zero: the
//! latency measured is what comes on top of the projector's settle.

use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::{Projector, ProjectorError, ProjectorImage, ProjectorInfo};
use crate::camera::{Camera, CameraError, RawFrame};
use crate::clock::Clock;
use crate::image::Rect;

#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    #[error(transparent)]
    Projector(#[from] ProjectorError),
    #[error(transparent)]
    Camera(#[from] CameraError),
    #[error("calibration option {field} = {value}: {why}")]
    BadOption {
        field: &'static str,
        value: String,
        why: String,
    },
    #[error("{saturated} of {pixels} ROI pixels are saturated at drive level {level} with a {exposure_s} s exposure: use a shorter exposure or less gain")]
    Saturated {
        level: u8,
        saturated: usize,
        pixels: usize,
        exposure_s: f64,
    },
    #[error("white ({white_dn:.1} DN) is not brighter than black ({black_dn:.1} DN) by at least {min_dn} DN: is the camera looking at the projected area, and the exposure long enough?")]
    NoContrast {
        black_dn: f64,
        white_dn: f64,
        min_dn: f64,
    },
    #[error("the switch to white was not seen within {waited_s:.3} s (threshold {threshold_dn:.1} DN, last frame {last_dn:.1} DN)")]
    NotSeen {
        waited_s: f64,
        threshold_dn: f64,
        last_dn: f64,
    },
}

/// The mean of the ROI of one frame, minus the black level, and how many
/// of its pixels are saturated.
fn measure(
    frame: &RawFrame,
    roi: Rect,
    black_level_dn: f64,
) -> Result<(f64, usize), CalibrationError> {
    if !roi.fits_in(frame.width, frame.height) {
        return Err(CalibrationError::BadOption {
            field: "roi",
            value: format!("{}x{}+{}+{}", roi.width, roi.height, roi.x, roi.y),
            why: format!("outside the {}x{} frame", frame.width, frame.height),
        });
    }
    let max = frame.format.max_value();
    let mut sum = 0u64;
    let mut saturated = 0;
    for y in roi.y..roi.y + roi.height {
        for &v in &frame.pixels[y * frame.width + roi.x..y * frame.width + roi.x + roi.width] {
            sum += u64::from(v);
            saturated += usize::from(v >= max);
        }
    }
    let n = (roi.width * roi.height) as f64;
    Ok((sum as f64 / n - black_level_dn, saturated))
}

fn check_exposure(exposure_s: f64) -> Result<(), CalibrationError> {
    if exposure_s.is_finite() && exposure_s > 0.0 {
        Ok(())
    } else {
        Err(CalibrationError::BadOption {
            field: "exposure_s",
            value: exposure_s.to_string(),
            why: "must be a positive number of seconds".into(),
        })
    }
}

/// How to measure the response.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ResponseOptions {
    /// Drive levels shown, each as a uniform full-screen grey; must hold 0
    /// and 255.
    pub levels: Vec<u8>,
    pub exposure_s: f64,
    /// Camera pixels averaged; `None`: the whole frame.
    pub roi: Option<Rect>,
    /// Subtracted from every mean (the camera's black level, DN).
    pub black_level_dn: f64,
    /// Frames averaged per level.
    pub frames_per_level: u32,
    /// Waited after each `show` before capturing (the projector's latency).
    #[serde(with = "super::serde_secs")]
    pub settle: Duration,
}

impl Default for ResponseOptions {
    fn default() -> Self {
        ResponseOptions {
            levels: (0..=16).map(|k| (k * 255 / 16) as u8).collect(),
            exposure_s: 0.05,
            roi: None,
            black_level_dn: 0.0,
            frames_per_level: 2,
            settle: Duration::ZERO,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ResponsePoint {
    pub level: u8,
    /// ROI mean minus the black level, DN.
    pub mean_dn: f64,
}

/// The projector's measured response.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ResponseCalibration {
    pub exposure_s: f64,
    pub roi: Rect,
    pub black_level_dn: f64,
    pub points: Vec<ResponsePoint>,
    /// Light at drive 0 as a fraction of drive 255 (β of the separation).
    pub black_leakage: f64,
    /// Exponent of `(L(v) - L(0)) / (L(255) - L(0)) = (v / 255)^gamma`,
    /// least squares in log-log over the levels whose normalised response
    /// lies in [0.02, 0.98].
    pub gamma: f64,
    /// Largest |measured - fitted| normalised response over all levels: how
    /// well a power law describes this projector.
    pub max_fit_error: f64,
}

impl ResponseCalibration {
    /// Normalised response of `level` by the fitted model, in [0, 1].
    pub fn model(&self, level: u8) -> f64 {
        (f64::from(level) / 255.0).powf(self.gamma)
    }
}

/// Show each level of `options.levels` full screen and measure it.
pub fn measure_response(
    projector: &mut dyn Projector,
    camera: &mut dyn Camera,
    clock: &dyn Clock,
    options: &ResponseOptions,
) -> Result<ResponseCalibration, CalibrationError> {
    check_exposure(options.exposure_s)?;
    if !options.levels.contains(&0) || !options.levels.contains(&255) {
        return Err(CalibrationError::BadOption {
            field: "levels",
            value: format!("{:?}", options.levels),
            why: "must include 0 and 255 (black leakage and normalisation need both)".into(),
        });
    }
    let _span = tracing::info_span!("calibrate_response", levels = options.levels.len()).entered();
    let info: ProjectorInfo = projector.info().clone();
    let frames = options.frames_per_level.max(1);
    let mut roi = options.roi;
    let mut points = Vec::with_capacity(options.levels.len());
    for &level in &options.levels {
        projector.show(&ProjectorImage::filled(info.width, info.height, level))?;
        clock.sleep(options.settle);
        let mut total = 0.0;
        for _ in 0..frames {
            let frame = camera.capture(options.exposure_s)?;
            let r = *roi.get_or_insert(Rect::new(0, 0, frame.width, frame.height));
            let (mean, saturated) = measure(&frame, r, options.black_level_dn)?;
            if saturated > 0 {
                return Err(CalibrationError::Saturated {
                    level,
                    saturated,
                    pixels: r.width * r.height,
                    exposure_s: options.exposure_s,
                });
            }
            total += mean;
        }
        let mean_dn = total / f64::from(frames);
        tracing::debug!(level, mean_dn, "response point");
        points.push(ResponsePoint { level, mean_dn });
    }
    let at = |v: u8| {
        let pts: Vec<f64> = points
            .iter()
            .filter(|p| p.level == v)
            .map(|p| p.mean_dn)
            .collect();
        pts.iter().sum::<f64>() / pts.len() as f64
    };
    let (black, white) = (at(0), at(255));
    if white - black < 1.0 {
        return Err(CalibrationError::NoContrast {
            black_dn: black,
            white_dn: white,
            min_dn: 1.0,
        });
    }
    let normalised = |p: &ResponsePoint| (p.mean_dn - black) / (white - black);
    let (mut sxy, mut sxx) = (0.0, 0.0);
    for p in &points {
        let r = normalised(p);
        if (0.02..=0.98).contains(&r) {
            let x = (f64::from(p.level) / 255.0).ln();
            sxy += x * r.ln();
            sxx += x * x;
        }
    }
    let gamma = if sxx > 0.0 { sxy / sxx } else { 1.0 };
    let max_fit_error = points
        .iter()
        .map(|p| (normalised(p) - (f64::from(p.level) / 255.0).powf(gamma)).abs())
        .fold(0.0, f64::max);
    Ok(ResponseCalibration {
        exposure_s: options.exposure_s,
        roi: roi.unwrap_or(Rect::new(0, 0, 0, 0)),
        black_level_dn: options.black_level_dn,
        points,
        black_leakage: (black / white).max(0.0),
        gamma,
        max_fit_error,
    })
}

/// How to measure the latency.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LatencyOptions {
    /// Short, so consecutive captures are close together: the capture
    /// interval is the measurement's resolution.
    pub exposure_s: f64,
    pub trials: u32,
    /// Longest wait for the change to be seen, and the time each steady
    /// black or white is held before it is measured.
    #[serde(with = "super::serde_secs")]
    pub max_wait: Duration,
    pub roi: Option<Rect>,
    pub black_level_dn: f64,
}

impl Default for LatencyOptions {
    fn default() -> Self {
        LatencyOptions {
            exposure_s: 0.005,
            trials: 5,
            max_wait: Duration::from_secs(2),
            roi: None,
            black_level_dn: 0.0,
        }
    }
}

/// One capture after the switch to white.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LatencySample {
    /// Capture start, seconds after `show(white)` returned.
    pub start_s: f64,
    pub mean_dn: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LatencyTrial {
    pub samples: Vec<LatencySample>,
    /// The change happened after this (the last capture that did not see
    /// it started then; 0 if the first capture saw it).
    pub lower_s: f64,
    /// ... and no later than this: the first capture past the threshold
    /// started then, and a frame crosses the 50 % threshold only if the
    /// change came before the middle of its exposure.
    pub upper_s: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LatencyCalibration {
    pub exposure_s: f64,
    pub roi: Rect,
    /// Steady black and white, ROI means minus the black level, DN.
    pub black_dn: f64,
    pub white_dn: f64,
    pub threshold_dn: f64,
    pub trials: Vec<LatencyTrial>,
    /// Largest upper bound over the trials: the latency the settle time
    /// must cover.
    pub latency_s: f64,
}

impl LatencyCalibration {
    /// The settle time to configure: the worst latency measured plus
    /// `margin`.
    pub fn recommended_settle(&self, margin: Duration) -> Duration {
        Duration::from_secs_f64(self.latency_s.max(0.0)) + margin
    }
}

/// Switch black → white `options.trials` times and time when the camera
/// sees it, on `clock` (the rig's: virtual for the simulated rig).
pub fn measure_latency(
    projector: &mut dyn Projector,
    camera: &mut dyn Camera,
    clock: &dyn Clock,
    options: &LatencyOptions,
) -> Result<LatencyCalibration, CalibrationError> {
    check_exposure(options.exposure_s)?;
    if options.trials == 0 {
        return Err(CalibrationError::BadOption {
            field: "trials",
            value: "0".into(),
            why: "at least one trial".into(),
        });
    }
    let _span = tracing::info_span!("calibrate_latency", trials = options.trials).entered();
    let info = projector.info().clone();
    let black_img = ProjectorImage::filled(info.width, info.height, 0);
    let white_img = ProjectorImage::filled(info.width, info.height, 255);
    let mut roi = options.roi;
    let steady = |projector: &mut dyn Projector,
                  camera: &mut dyn Camera,
                  image: &ProjectorImage,
                  roi: &mut Option<Rect>|
     -> Result<f64, CalibrationError> {
        projector.show(image)?;
        clock.sleep(options.max_wait);
        let frame = camera.capture(options.exposure_s)?;
        let r = *roi.get_or_insert(Rect::new(0, 0, frame.width, frame.height));
        let (mean, saturated) = measure(&frame, r, options.black_level_dn)?;
        if saturated > 0 {
            return Err(CalibrationError::Saturated {
                level: image.data.first().copied().unwrap_or(0),
                saturated,
                pixels: r.width * r.height,
                exposure_s: options.exposure_s,
            });
        }
        Ok(mean)
    };
    let white_dn = steady(projector, camera, &white_img, &mut roi)?;
    let black_dn = steady(projector, camera, &black_img, &mut roi)?;
    // Noise must not pass for the change: demand a clear step.
    let min_dn = 5.0;
    if white_dn - black_dn < min_dn {
        return Err(CalibrationError::NoContrast {
            black_dn,
            white_dn,
            min_dn,
        });
    }
    let threshold_dn = black_dn + 0.5 * (white_dn - black_dn);
    let r = roi.unwrap_or(Rect::new(0, 0, 0, 0));
    let mut trials = Vec::new();
    for trial in 0..options.trials {
        if trial > 0 {
            projector.show(&black_img)?;
            clock.sleep(options.max_wait);
        }
        projector.show(&white_img)?;
        let t0 = clock.now();
        let mut samples = Vec::new();
        let seen = loop {
            let start = clock.now().saturating_sub(t0);
            let frame = camera.capture(options.exposure_s)?;
            let (mean_dn, _) = measure(&frame, r, options.black_level_dn)?;
            samples.push(LatencySample {
                start_s: start.as_secs_f64(),
                mean_dn,
            });
            if mean_dn >= threshold_dn {
                break true;
            }
            if start >= options.max_wait {
                break false;
            }
        };
        let last = samples.last().map_or(0.0, |s| s.mean_dn);
        if !seen {
            return Err(CalibrationError::NotSeen {
                waited_s: options.max_wait.as_secs_f64(),
                threshold_dn,
                last_dn: last,
            });
        }
        let n = samples.len();
        let lower_s = if n >= 2 { samples[n - 2].start_s } else { 0.0 };
        let upper_s = samples[n - 1].start_s + options.exposure_s / 2.0;
        tracing::debug!(trial, lower_s, upper_s, "latency trial");
        trials.push(LatencyTrial {
            samples,
            lower_s,
            upper_s,
        });
    }
    projector.show(&black_img)?;
    let latency_s = trials.iter().map(|t| t.upper_s).fold(0.0, f64::max);
    Ok(LatencyCalibration {
        exposure_s: options.exposure_s,
        roi: r,
        black_dn,
        white_dn,
        threshold_dn,
        trials,
        latency_s,
    })
}

/// Everything `scatterscan calibrate` measures, as stored with the rig.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProjectorCalibration {
    pub projector: ProjectorInfo,
    pub camera: String,
    pub taken_at: chrono::DateTime<chrono::Utc>,
    pub latency: LatencyCalibration,
    pub response: ResponseCalibration,
    /// `latency.recommended_settle(margin)`, seconds: the shortest settle
    /// time captures use once the config names this calibration
    /// (`projector.calibration`).
    pub recommended_settle_s: f64,
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::camera::sim::{RigClock, SimCamera};
    use crate::projector::memory::{MemoryProjector, MemoryTiming};

    /// hw-sim's default rig looking at the white plate through a memory
    /// projector with `latency`, on a virtual clock. The projector's
    /// response (gamma 2.2, leakage 0.01) lives in hw-sim's optics, not
    /// here.
    fn rig(latency: Duration) -> (MemoryProjector, SimCamera, Arc<RigClock>, f64) {
        let sim_clock = hw_sim::SimClock::virtual_time();
        let clock = Arc::new(RigClock::new(sim_clock.clone()));
        let rig = hw_sim::Rig::new(hw_sim::RigConfig::default(), sim_clock).unwrap();
        rig.set_target(hw_sim::Target::Plate);
        let (w, h) = (rig.config().projector.width, rig.config().projector.height);
        let timing = MemoryTiming {
            settle: Duration::ZERO,
            latency,
        };
        let projector = MemoryProjector::with_timing(w, h, timing, clock.clone());
        let black = rig.settings().black_level_dn;
        let camera = SimCamera::new("sim:0", rig, projector.screen());
        (projector, camera, clock, black)
    }

    #[test]
    fn response_recovers_the_simulated_gamma_and_leakage() {
        let (mut projector, mut camera, clock, black) = rig(Duration::ZERO);
        let options = ResponseOptions {
            black_level_dn: black,
            ..ResponseOptions::default()
        };
        let r = measure_response(&mut projector, &mut camera, clock.as_ref(), &options).unwrap();
        assert_eq!(r.points.len(), 17);
        assert!((r.gamma - 2.2).abs() < 0.05, "gamma {}", r.gamma);
        assert!(
            (r.black_leakage - 0.01).abs() < 0.002,
            "leakage {}",
            r.black_leakage
        );
        assert!(
            r.max_fit_error < 0.01,
            "a power law fits hw-sim's response: {}",
            r.max_fit_error
        );
        let means: Vec<f64> = r.points.iter().map(|p| p.mean_dn).collect();
        assert!(
            means.windows(2).all(|w| w[1] > w[0]),
            "monotonic: {means:?}"
        );
        let json = serde_json::to_string(&r).unwrap();
        assert_eq!(
            serde_json::from_str::<ResponseCalibration>(&json).unwrap(),
            r
        );
    }

    #[test]
    fn response_refuses_saturation_and_missing_end_points() {
        let (mut projector, mut camera, clock, black) = rig(Duration::ZERO);
        let long = ResponseOptions {
            exposure_s: 2.0,
            black_level_dn: black,
            ..ResponseOptions::default()
        };
        let err = measure_response(&mut projector, &mut camera, clock.as_ref(), &long).unwrap_err();
        assert!(matches!(err, CalibrationError::Saturated { .. }), "{err}");
        let no_white = ResponseOptions {
            levels: vec![0, 128],
            ..ResponseOptions::default()
        };
        let err =
            measure_response(&mut projector, &mut camera, clock.as_ref(), &no_white).unwrap_err();
        assert!(err.to_string().contains("levels"), "{err}");
    }

    #[test]
    fn latency_bounds_bracket_the_simulated_latency() {
        for latency_ms in [0u64, 70, 250] {
            let latency = Duration::from_millis(latency_ms);
            let (mut projector, mut camera, clock, black) = rig(latency);
            let options = LatencyOptions {
                black_level_dn: black,
                trials: 3,
                ..LatencyOptions::default()
            };
            let cal =
                measure_latency(&mut projector, &mut camera, clock.as_ref(), &options).unwrap();
            let true_s = latency.as_secs_f64();
            // Consecutive captures start one exposure plus one read-out
            // (hw-sim's 20 ms) apart; the upper bound adds half an
            // exposure: that is the resolution.
            let interval = options.exposure_s + 0.02 + options.exposure_s / 2.0;
            for t in &cal.trials {
                assert!(
                    t.lower_s <= true_s && true_s <= t.upper_s,
                    "{latency_ms} ms: {t:?}"
                );
                assert!(
                    t.upper_s - t.lower_s <= interval + 1e-9,
                    "{latency_ms} ms: bounds {t:?}"
                );
            }
            let settle = cal.recommended_settle(Duration::from_millis(10));
            assert!(settle >= latency + Duration::from_millis(10), "{settle:?}");
            assert!(
                settle <= latency + Duration::from_millis(10) + Duration::from_secs_f64(interval),
                "{settle:?}"
            );
        }
    }

    #[test]
    fn latency_longer_than_the_wait_is_not_seen() {
        let (mut projector, mut camera, clock, black) = rig(Duration::from_secs(5));
        let options = LatencyOptions {
            black_level_dn: black,
            trials: 1,
            max_wait: Duration::from_millis(500),
            ..LatencyOptions::default()
        };
        let err =
            measure_latency(&mut projector, &mut camera, clock.as_ref(), &options).unwrap_err();
        // The steady "white" is still black after 0.5 s: no contrast.
        assert!(matches!(err, CalibrationError::NoContrast { .. }), "{err}");
    }
}
