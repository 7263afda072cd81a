//! The simulated camera: hw-sim's rig behind the [`Camera`] trait.
//!
//! The camera looks at the projector through any [`Screen`] (the in-memory
//! projector, the offscreen wgpu render, a read-back of the real X screen),
//! sampled when each exposure starts, so the frame shows what the screen
//! showed after the capture call began (no stale frames by construction;
//! frame ids are the rig's trigger counter and strictly increase).
//!
//! Like a real driver it retries incomplete or missing buffers a bounded
//! number of times and reports the retries in `FrameMeta::status`; a lost
//! camera is `CameraError::Disconnected`.
//!
//! Also here: [`RigClock`], hw-sim's clock as the engine's [`Clock`] (so
//! settle waits advance virtual time), and [`SharedScreen`], a minimal
//! in-memory [`Screen`].

use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::{
    BayerPattern, Camera, CameraBackend, CameraError, CameraInfo, CameraListing, CameraSettings,
    FrameMeta, FrameStatus, PixelFormat, RawFrame,
};
use crate::clock::Clock;
use crate::projector::{ProjectorError, ProjectorImage, Screen};

pub const BACKEND: &str = "sim";

/// hw-sim's clock (real or virtual) as the engine's clock.
#[derive(Clone, Debug)]
pub struct RigClock(pub hw_sim::SimClock);

impl RigClock {
    pub fn new(clock: hw_sim::SimClock) -> Self {
        RigClock(clock)
    }

    pub fn sim_clock(&self) -> &hw_sim::SimClock {
        &self.0
    }
}

impl Clock for RigClock {
    fn now(&self) -> Duration {
        self.0.now()
    }

    fn sleep(&self, d: Duration) {
        self.0.sleep(d)
    }
}

/// The last image put on it; clones share it. An in-memory projector can
/// `show` into it and a simulated camera look at it.
#[derive(Clone, Debug)]
pub struct SharedScreen {
    image: Arc<Mutex<ProjectorImage>>,
}

impl SharedScreen {
    /// A `width` x `height` screen showing black.
    pub fn new(width: usize, height: usize) -> Self {
        SharedScreen {
            image: Arc::new(Mutex::new(ProjectorImage {
                width,
                height,
                data: vec![0; width * height],
            })),
        }
    }

    pub fn show(&self, image: ProjectorImage) {
        // The data is a plain image; a panic elsewhere cannot leave it torn.
        *self.image.lock().unwrap_or_else(|e| e.into_inner()) = image;
    }
}

impl Screen for SharedScreen {
    fn capture_screen(&self) -> Result<ProjectorImage, ProjectorError> {
        Ok(self.image.lock().unwrap_or_else(|e| e.into_inner()).clone())
    }
}

/// A [`Screen`] as hw-sim's view of the projector.
pub struct ScreenView(pub Arc<dyn Screen>);

impl hw_sim::ProjectorView for ScreenView {
    fn projector_image(&self) -> Result<hw_sim::GreyRaster, String> {
        self.0
            .capture_screen()
            .map(|img| hw_sim::GreyRaster {
                width: img.width,
                height: img.height,
                data: img.data,
            })
            .map_err(|e| e.to_string())
    }
}

/// How the simulated driver waits and retries.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SimCameraOptions {
    /// A buffer not arrived this long after the exposure ended is missing.
    pub frame_timeout_s: f64,
    /// Triggers per capture before giving up on incomplete/missing buffers.
    pub max_attempts: u32,
}

impl Default for SimCameraOptions {
    fn default() -> Self {
        SimCameraOptions {
            frame_timeout_s: 2.0,
            max_attempts: 3,
        }
    }
}

pub struct SimCamera {
    rig: hw_sim::Rig,
    screen: ScreenView,
    info: CameraInfo,
    format: PixelFormat,
    options: SimCameraOptions,
    last_frame_id: Option<u64>,
}

fn cfa_to_bayer(c: hw_sim::Cfa) -> BayerPattern {
    match c {
        hw_sim::Cfa::Rggb => BayerPattern::Rggb,
        hw_sim::Cfa::Bggr => BayerPattern::Bggr,
        hw_sim::Cfa::Grbg => BayerPattern::Grbg,
        hw_sim::Cfa::Gbrg => BayerPattern::Gbrg,
    }
}

fn formats(sensor: &hw_sim::SensorConfig) -> Vec<PixelFormat> {
    sensor
        .bit_depths
        .iter()
        .map(|&bits| match sensor.cfa {
            None => PixelFormat::Mono { bits },
            Some(c) => PixelFormat::Bayer {
                pattern: cfa_to_bayer(c),
                bits,
            },
        })
        .collect()
}

fn listing(id: &str, cfg: &hw_sim::RigConfig) -> CameraListing {
    CameraListing {
        id: id.to_string(),
        vendor: "hw-sim".into(),
        model: cfg.model.clone(),
        serial: cfg.serial.clone(),
        backend: BACKEND.into(),
    }
}

impl SimCamera {
    /// A camera with id `id` on `rig`, looking at `screen`. The rig keeps
    /// whatever settings it has until `configure`.
    pub fn new(id: impl Into<String>, rig: hw_sim::Rig, screen: Arc<dyn Screen>) -> Self {
        let cfg = rig.config();
        let s = &cfg.sensor;
        let l = listing(&id.into(), cfg);
        let current = rig.settings();
        let format = match s.cfa {
            None => PixelFormat::Mono { bits: current.bits },
            Some(c) => PixelFormat::Bayer {
                pattern: cfa_to_bayer(c),
                bits: current.bits,
            },
        };
        let info = CameraInfo {
            id: l.id,
            vendor: l.vendor,
            model: l.model,
            serial: l.serial,
            backend: l.backend,
            sensor_width: s.width,
            sensor_height: s.height,
            pixel_formats: formats(s),
            exposure_range: s.exposure_range_s,
            gain_range: s.gain_range,
        };
        SimCamera {
            rig,
            screen: ScreenView(screen),
            info,
            format,
            options: SimCameraOptions::default(),
            last_frame_id: None,
        }
    }

    pub fn with_options(mut self, options: SimCameraOptions) -> Self {
        self.options = options;
        self
    }

    /// The rig, to swap plate and material, inject faults or read the truth.
    pub fn rig(&self) -> &hw_sim::Rig {
        &self.rig
    }

    fn out_of_range(&self, what: &'static str, value: String, range: String) -> CameraError {
        CameraError::OutOfRange {
            camera: self.info.id.clone(),
            what,
            value,
            range,
        }
    }
}

impl Camera for SimCamera {
    fn info(&self) -> &CameraInfo {
        &self.info
    }

    fn configure(&mut self, settings: &CameraSettings) -> Result<(), CameraError> {
        let s = &self.rig.config().sensor;
        if !self.info.pixel_formats.contains(&settings.pixel_format) {
            return Err(CameraError::UnsupportedFormat {
                camera: self.info.id.clone(),
                format: format!("{:?}", settings.pixel_format),
                why: format!("this camera offers {:?}", self.info.pixel_formats),
            });
        }
        let (glo, ghi) = s.gain_range;
        if !(settings.gain.is_finite() && settings.gain >= glo && settings.gain <= ghi) {
            return Err(self.out_of_range(
                "gain",
                settings.gain.to_string(),
                format!("{glo}..={ghi}"),
            ));
        }
        let roi = settings
            .roi
            .unwrap_or(crate::image::Rect::new(0, 0, s.width, s.height));
        if !roi.fits_in(s.width, s.height) {
            return Err(self.out_of_range(
                "roi",
                format!("{}x{}+{}+{}", roi.width, roi.height, roi.x, roi.y),
                format!("inside the {}x{} sensor", s.width, s.height),
            ));
        }
        let bits = settings.pixel_format.bits();
        let black_level_dn = settings
            .black_level
            .unwrap_or(f64::from((1u32 << bits) / 64));
        let max_black = f64::from(hw_sim::SensorConfig::max_dn(bits) / 4);
        if !(black_level_dn.is_finite() && (0.0..=max_black).contains(&black_level_dn)) {
            return Err(self.out_of_range(
                "black_level",
                black_level_dn.to_string(),
                format!("0..={max_black} DN at {bits} bits"),
            ));
        }
        let binning = settings.binning.max(1) as usize;
        self.rig
            .configure(hw_sim::SensorSettings {
                roi: hw_sim::Rect::new(roi.x, roi.y, roi.width, roi.height),
                binning,
                bits,
                gain: settings.gain,
                black_level_dn,
            })
            .map_err(|e| CameraError::Device {
                camera: self.info.id.clone(),
                why: e.to_string(),
            })?;
        self.format = settings.pixel_format;
        Ok(())
    }

    fn capture(&mut self, exposure_s: f64) -> Result<RawFrame, CameraError> {
        let camera = self.info.id.clone();
        let (lo, hi) = self.info.exposure_range;
        if !(exposure_s.is_finite() && exposure_s >= lo && exposure_s <= hi) {
            return Err(self.out_of_range(
                "exposure",
                format!("{exposure_s} s"),
                format!("{lo}..={hi} s"),
            ));
        }
        let _span = tracing::debug_span!("sim_capture", camera = %camera, exposure_s).entered();
        let timeout_s =
            exposure_s + self.rig.config().sensor.readout_s + self.options.frame_timeout_s;
        let attempts = self.options.max_attempts.max(1);
        let mut last_problem = String::new();
        for attempt in 0..attempts {
            match self.rig.capture(&self.screen, exposure_s, timeout_s) {
                Ok(f) if f.status == hw_sim::BufferStatus::Complete => {
                    if self.last_frame_id.is_some_and(|prev| f.frame_id <= prev) {
                        return Err(CameraError::Device {
                            camera,
                            why: format!(
                                "stale frame: id {} is not newer than {:?}",
                                f.frame_id, self.last_frame_id
                            ),
                        });
                    }
                    self.last_frame_id = Some(f.frame_id);
                    return Ok(RawFrame {
                        width: f.width,
                        height: f.height,
                        format: self.format,
                        pixels: f.pixels,
                        meta: FrameMeta {
                            frame_id: f.frame_id,
                            exposure_requested_s: exposure_s,
                            exposure_s: f.exposure_s,
                            gain: f.gain,
                            device_timestamp_ns: f.timestamp_ns,
                            host_time: chrono::Utc::now(),
                            status: if attempt == 0 {
                                FrameStatus::Ok
                            } else {
                                FrameStatus::Retried {
                                    failed_attempts: attempt,
                                }
                            },
                        },
                    });
                }
                Ok(f) => {
                    last_problem =
                        format!("frame {} arrived incomplete ({:?})", f.frame_id, f.status);
                    tracing::warn!(camera = %camera, frame_id = f.frame_id, "incomplete buffer, retrying");
                }
                Err(e @ hw_sim::RigError::Timeout { .. }) => {
                    last_problem = e.to_string();
                    tracing::warn!(camera = %camera, "buffer timeout, retrying");
                }
                Err(e @ hw_sim::RigError::Disconnected { .. }) => {
                    return Err(CameraError::Disconnected {
                        camera,
                        why: e.to_string(),
                    })
                }
                Err(e) => {
                    return Err(CameraError::Device {
                        camera,
                        why: e.to_string(),
                    })
                }
            }
        }
        Err(CameraError::NoFrame {
            camera,
            attempts,
            why: last_problem,
        })
    }
}

enum Source {
    /// `RigConfig::default()` on a virtual clock, looking at a black screen;
    /// built when opened.
    Default,
    Given {
        rig: hw_sim::Rig,
        screen: Arc<dyn Screen>,
        options: SimCameraOptions,
    },
}

/// Simulated cameras, ids `sim:0`, `sim:1`, ...
pub struct SimBackend {
    cameras: Vec<Source>,
}

impl Default for SimBackend {
    /// One camera: hw-sim's default rig (what `scatterscan cameras` lists).
    fn default() -> Self {
        SimBackend {
            cameras: vec![Source::Default],
        }
    }
}

impl SimBackend {
    /// No cameras yet; add them with [`SimBackend::with_camera`].
    pub fn empty() -> Self {
        SimBackend {
            cameras: Vec::new(),
        }
    }

    /// Add a camera on `rig` looking at `screen`; its id is
    /// `sim:<index>`, its serial the rig's.
    pub fn with_camera(
        mut self,
        rig: hw_sim::Rig,
        screen: Arc<dyn Screen>,
        options: SimCameraOptions,
    ) -> Self {
        self.cameras.push(Source::Given {
            rig,
            screen,
            options,
        });
        self
    }

    fn id(index: usize) -> String {
        format!("{BACKEND}:{index}")
    }
}

impl CameraBackend for SimBackend {
    fn name(&self) -> &'static str {
        BACKEND
    }

    fn enumerate(&self) -> Result<Vec<CameraListing>, CameraError> {
        let default = hw_sim::RigConfig::default();
        Ok(self
            .cameras
            .iter()
            .enumerate()
            .map(|(i, c)| match c {
                Source::Default => listing(&Self::id(i), &default),
                Source::Given { rig, .. } => listing(&Self::id(i), rig.config()),
            })
            .collect())
    }

    fn open(&self, id_or_serial: &str) -> Result<Box<dyn Camera>, CameraError> {
        let default = hw_sim::RigConfig::default();
        for (i, c) in self.cameras.iter().enumerate() {
            let id = Self::id(i);
            let serial = match c {
                Source::Default => default.serial.as_str(),
                Source::Given { rig, .. } => rig.config().serial.as_str(),
            };
            if id_or_serial != id && id_or_serial != serial {
                continue;
            }
            return match c {
                Source::Default => {
                    let (w, h) = (default.projector.width, default.projector.height);
                    let rig = hw_sim::Rig::new(default, hw_sim::SimClock::virtual_time()).map_err(
                        |e| CameraError::Device {
                            camera: id.clone(),
                            why: e.to_string(),
                        },
                    )?;
                    Ok(Box::new(SimCamera::new(
                        id,
                        rig,
                        Arc::new(SharedScreen::new(w, h)),
                    )))
                }
                Source::Given {
                    rig,
                    screen,
                    options,
                } => Ok(Box::new(
                    SimCamera::new(id, rig.clone(), screen.clone()).with_options(*options),
                )),
            };
        }
        Err(CameraError::NotFound(id_or_serial.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::Rect;

    fn small_rig() -> hw_sim::Rig {
        hw_sim::Rig::new(
            hw_sim::RigConfig::default(),
            hw_sim::SimClock::virtual_time(),
        )
        .expect("default rig")
    }

    fn settings(bits: u8, gain: f64) -> CameraSettings {
        CameraSettings {
            roi: Some(Rect::new(256, 176, 64, 64)),
            binning: 1,
            pixel_format: PixelFormat::Mono { bits },
            gain,
            black_level: None,
        }
    }

    #[test]
    fn configure_checks_and_names_the_field() {
        let rig = small_rig();
        let mut cam = SimCamera::new("sim:0", rig, Arc::new(SharedScreen::new(1280, 800)));
        assert!(cam.configure(&settings(12, 1.0)).is_ok());
        let e = cam.configure(&settings(10, 1.0)).unwrap_err();
        assert!(matches!(e, CameraError::UnsupportedFormat { .. }), "{e}");
        let e = cam.configure(&settings(12, 99.0)).unwrap_err();
        assert!(e.to_string().contains("gain = 99"), "{e}");
        let mut s = settings(12, 1.0);
        s.roi = Some(Rect::new(600, 0, 64, 64));
        assert!(cam.configure(&s).unwrap_err().to_string().contains("roi"));
        let e = cam.capture(-1.0).unwrap_err();
        assert!(e.to_string().contains("exposure = -1 s"), "{e}");
    }

    #[test]
    fn frames_carry_their_metadata() {
        let rig = small_rig();
        let mut cam = SimCamera::new("sim:0", rig.clone(), Arc::new(SharedScreen::new(1280, 800)));
        cam.configure(&settings(16, 2.0)).unwrap();
        let t0 = rig.clock().now();
        let f = cam.capture(0.25).unwrap();
        assert_eq!(
            (f.width, f.height, f.format),
            (64, 64, PixelFormat::Mono { bits: 16 })
        );
        assert_eq!(f.pixels.len(), 64 * 64);
        assert_eq!(f.meta.exposure_requested_s, 0.25);
        assert!((f.meta.exposure_s - 0.25).abs() < 1e-9);
        assert_eq!(f.meta.gain, 2.0);
        assert_eq!(f.meta.status, FrameStatus::Ok);
        assert_eq!(f.meta.device_timestamp_ns, t0.as_nanos() as u64);
        // Virtual time moved by exposure plus read-out.
        assert_eq!(rig.clock().now() - t0, Duration::from_secs_f64(0.25 + 0.02));
    }

    #[test]
    fn rig_clock_is_the_rigs_time() {
        let c = hw_sim::SimClock::virtual_time();
        let rc = RigClock::new(c.clone());
        rc.sleep(Duration::from_secs(5));
        assert_eq!(c.now(), Duration::from_secs(5));
        assert_eq!(rc.now(), Duration::from_secs(5));
    }
}
