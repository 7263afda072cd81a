//! The rig the service drives, built from the configuration: a camera
//! (driven from a thread of its own), a projector and the clock they share.
//! With the default configuration it is the simulated rig (hw-sim): a
//! simulated camera looking, through hw-sim's optics, at whatever the
//! in-memory projector shows, on a virtual clock. The simulated camera can
//! also watch the offscreen projector or the real projector window (what
//! the X server shows on its monitor), so the whole chain runs on a real
//! display.

use crate::alignment::{self, AlignmentAid};
use crate::camera::sim::{RigClock, SimCamera, SimCameraOptions};
use crate::camera::worker::CameraWorker;
use crate::camera::{Camera, CameraBackend, CameraError, CameraSettings, PixelFormat, RawFrame};
use crate::clock::{Clock, SystemClock};
use crate::config::{CameraBackendKind, ClockKind, Config, ProjectorBackendKind, SimScene};
use crate::hdr::SensorModel;
use crate::image::Rect;
use crate::patterns::{self, PatternId};
use crate::projector::memory::{MemoryProjector, MemoryTiming};
use crate::projector::monitor::MonitorChoice;
use crate::projector::offscreen::OffscreenProjector;
use crate::projector::window::{WindowConfig, WindowProjector};
use crate::projector::{Projector, ProjectorImage, Screen};
use crate::session::{self, CameraRecord, ProjectorRecord, SessionKind};
use serde_json::{json, Value};
use std::sync::{Arc, Mutex};
use std::time::Duration;

#[derive(Debug, thiserror::Error)]
pub enum RigError {
    #[error("camera: {0}")]
    Camera(#[from] CameraError),
    #[error("projector: {0}")]
    Projector(#[from] crate::projector::ProjectorError),
    #[error("simulated rig: {0}")]
    Sim(String),
    #[error("config: {0}")]
    Config(String),
    #[error("config field `{field}` = {value}: {why}")]
    Field {
        field: &'static str,
        value: String,
        why: String,
    },
    #[error("the {0} camera backend is not compiled in (build with --features {0})")]
    NotCompiled(&'static str),
}

#[cfg(feature = "aravis")]
fn aravis_backend() -> Result<Box<dyn CameraBackend>, RigError> {
    Ok(Box::new(crate::camera::aravis::AravisBackend::new()))
}

#[cfg(not(feature = "aravis"))]
fn aravis_backend() -> Result<Box<dyn CameraBackend>, RigError> {
    Err(RigError::NotCompiled("aravis"))
}

#[cfg(feature = "v4l")]
fn v4l2_backend() -> Result<Box<dyn CameraBackend>, RigError> {
    Ok(Box::new(crate::camera::v4l2::V4l2Backend::new()))
}

#[cfg(not(feature = "v4l"))]
fn v4l2_backend() -> Result<Box<dyn CameraBackend>, RigError> {
    Err(RigError::NotCompiled("v4l"))
}

/// The rig in use.
pub struct Rig {
    /// `None` only while a lost camera is being reopened.
    camera: Option<CameraWorker>,
    /// How to open a real camera again after it was lost.
    reopen: Option<CameraReopen>,
    /// The camera settings the configuration asks for: what every capture
    /// is taken with.
    settings: CameraSettings,
    /// The gain the camera applies now: the configured one, or the live
    /// view's choice (NaN while a change failed half way: unknown).
    gain: f64,
    projector: Arc<Mutex<Box<dyn Projector>>>,
    clock: Arc<dyn Clock>,
    template: session::Rig,
    description: String,
    sim: Option<(hw_sim::Rig, SimScene)>,
}

/// A real camera's backend and id, kept to reopen it.
struct CameraReopen {
    backend: Box<dyn CameraBackend>,
    id: String,
}

/// Open camera `id` on `backend` and apply `settings`.
fn open_configured(
    backend: &dyn CameraBackend,
    id: &str,
    settings: &CameraSettings,
) -> Result<Box<dyn Camera>, CameraError> {
    let mut camera = backend.open(id)?;
    camera.configure(settings)?;
    Ok(camera)
}

/// Bits per sample the simulated camera uses for a configured depth (it
/// offers 8, 12 and 16).
fn sim_bits(bits: u8) -> u8 {
    match bits {
        0..=8 => 8,
        9..=12 => 12,
        _ => 16,
    }
}

/// The centred `size` square of a `w x h` sensor (clipped to it).
fn centred(size: usize, w: usize, h: usize) -> Rect {
    let s = size.min(w).min(h);
    Rect::new((w - s) / 2, (h - s) / 2, s, s)
}

/// The captured region for the reported `roi` on a `w x h` sensor: `roi`
/// grown by `margin` pixels on every side, clipped to the sensor (an ROI
/// near an edge keeps a narrower margin there, and the session records
/// both regions). An error names the field when the ROI does not fit the
/// sensor, or the ROI with its margin is wider or taller than the sensor.
pub fn captured_region(roi: Rect, margin: usize, w: usize, h: usize) -> Result<Rect, RigError> {
    if !roi.fits_in(w, h) {
        return Err(RigError::Field {
            field: "capture.roi",
            value: format!("{roi:?}"),
            why: format!("does not fit the {w}x{h} sensor"),
        });
    }
    let (gw, gh) = (
        roi.width.saturating_add(margin.saturating_mul(2)),
        roi.height.saturating_add(margin.saturating_mul(2)),
    );
    if gw > w || gh > h {
        return Err(RigError::Field {
            field: "capture.margin_mm",
            value: format!("{margin} px"),
            why: format!(
                "the {}x{} ROI with {margin} px on every side is {gw}x{gh}, larger than the {w}x{h} sensor: lower capture.margin_mm or the ROI",
                roi.width, roi.height
            ),
        });
    }
    let captured = crate::estimator::fit_rect(roi, margin, w, h);
    if captured.width != gw || captured.height != gh {
        tracing::warn!(
            roi = ?roi,
            captured = ?captured,
            margin_px = margin,
            "the ROI lies near the sensor's edge: its margin is clipped there"
        );
    }
    Ok(captured)
}

/// The projector `projector.backend` names, opened on the rig's clock.
enum OpenedProjector {
    Memory(MemoryProjector),
    Offscreen(Box<OffscreenProjector>),
    Window(Box<WindowProjector>),
}

impl OpenedProjector {
    fn open(
        config: &Config,
        clock: Arc<dyn Clock>,
        options: &RigOptions,
    ) -> Result<Self, RigError> {
        let p = &config.projector;
        Ok(match p.backend {
            ProjectorBackendKind::Memory => OpenedProjector::Memory(MemoryProjector::with_timing(
                p.width,
                p.height,
                MemoryTiming {
                    latency: options.memory_latency,
                    ..MemoryTiming::default()
                },
                clock,
            )),
            ProjectorBackendKind::Offscreen => {
                OpenedProjector::Offscreen(Box::new(OffscreenProjector::new(p.width, p.height)?))
            }
            ProjectorBackendKind::Window => {
                let monitor = if p.monitor.is_empty() {
                    MonitorChoice::default()
                } else {
                    p.monitor.parse()?
                };
                // The engine waits the settle time itself, on the rig's clock.
                let wc = WindowConfig {
                    monitor,
                    settle: Duration::ZERO,
                    ..Default::default()
                };
                OpenedProjector::Window(Box::new(WindowProjector::open(wc, clock)?))
            }
        })
    }

    fn info(&self) -> &crate::projector::ProjectorInfo {
        match self {
            OpenedProjector::Memory(p) => p.info(),
            OpenedProjector::Offscreen(p) => p.info(),
            OpenedProjector::Window(p) => p.info(),
        }
    }

    /// What a simulated camera sees of the projector: the in-memory
    /// raster, the offscreen target read back, or the X server's pixels
    /// where the window is.
    fn screen(&self) -> Result<Arc<dyn Screen>, RigError> {
        match self {
            OpenedProjector::Memory(p) => Ok(p.screen()),
            OpenedProjector::Offscreen(p) => Ok(p.screen()),
            OpenedProjector::Window(p) if p.confirms_on_screen() => Ok(Arc::new(p.screen()?)),
            OpenedProjector::Window(p) => Err(RigError::Config(format!(
                "the simulated camera watches the projector window on {} by reading the X server's screen, which this display does not allow (not X11: Wayland?); run the window on X11, or use projector.backend = \"memory\"",
                p.monitor()
            ))),
        }
    }

    fn into_projector(self) -> Box<dyn Projector> {
        match self {
            OpenedProjector::Memory(p) => Box::new(p),
            OpenedProjector::Offscreen(p) => p,
            OpenedProjector::Window(p) => p,
        }
    }
}

/// What a caller of [`RigParts::open_with`] changes from what the
/// configuration says (the defaults change nothing).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RigOptions {
    /// The memory projector's display latency (`projector.backend =
    /// "memory"`): a simulated projector latency, what `calibrate`
    /// measures.
    pub memory_latency: Duration,
}

/// The rig `config` describes, opened, before its camera is put on a
/// thread of its own ([`Rig::from_parts`]): what the service drives, and
/// what `calibrate` measures through the blocking traits.
pub struct RigParts {
    pub camera: Box<dyn Camera>,
    pub projector: Box<dyn Projector>,
    pub clock: Arc<dyn Clock>,
    /// What every session taken on this rig records about it.
    pub template: session::Rig,
    pub description: String,
    /// The simulator behind a simulated rig, and the scene it shows.
    pub sim: Option<(hw_sim::Rig, SimScene)>,
    /// How to open a real camera again after it was lost.
    reopen: Option<CameraReopen>,
    /// The settings the camera was configured with.
    settings: CameraSettings,
}

/// What a session records of the rig, apart from what the config says.
struct Recorded<'a> {
    camera: CameraRecord,
    projector: &'a crate::projector::ProjectorInfo,
    pattern_region: Rect,
    captured: Rect,
    roi: Rect,
    plate_albedo: f64,
    black_leakage: f64,
    sensor_model: &'a SensorModel,
}

/// The session record of a rig: `r` and the config's capture settings.
fn rig_template(config: &Config, r: Recorded) -> session::Rig {
    session::Rig {
        camera: r.camera,
        projector: ProjectorRecord {
            output: r.projector.name.clone(),
            width: r.projector.width,
            height: r.projector.height,
        },
        pattern_region: r.pattern_region,
        roi: r.captured,
        reported_roi: Some(r.roi),
        exposure_bracket_s: config.capture.exposures_s.clone(),
        gain: config.camera.gain,
        plate_albedo: r.plate_albedo,
        pixel_pitch_mm: config.capture.pixel_pitch_mm,
        projector_black_leakage: r.black_leakage,
        sensor_model: serde_json::to_value(r.sensor_model).unwrap_or(Value::Null),
        software_version: format!("scatterscan {}", env!("CARGO_PKG_VERSION")),
        projector_calibration: config.calibration_record(),
    }
}

/// The simulator's clock `sim.clock` names.
fn sim_clock(config: &Config) -> hw_sim::SimClock {
    match config.sim.clock {
        ClockKind::Virtual => hw_sim::SimClock::virtual_time(),
        ClockKind::Realtime => hw_sim::SimClock::real_time(),
    }
}

/// The projector region that lights the captured region (ROI and margin)
/// on a `pw x ph` projector: `projector.pattern_rect`, else centred, its
/// sides the captured region's rounded up to a multiple of 256 projector
/// pixels, so the 64-cycle separation stripes have whole-pixel periods
/// divisible by 4 (see `patterns::default_region`); a 256x256 captured
/// region sees them at 4 camera pixels per period, the finest a camera
/// resolves.
fn sim_pattern_region(
    config: &Config,
    captured: Rect,
    projector: &crate::projector::ProjectorInfo,
) -> Result<Rect, RigError> {
    let (pw, ph) = (projector.width, projector.height);
    let region = config.projector.pattern_rect.unwrap_or_else(|| {
        let side = |n: usize, max: usize| (n.div_ceil(256) * 256).max(256).min(max);
        let (w, h) = (side(captured.width, pw), side(captured.height, ph));
        Rect::new((pw - w) / 2, (ph - h) / 2, w, h)
    });
    if !region.fits_in(pw, ph) {
        return Err(RigError::Config(format!(
            "projector.pattern_rect {region:?} does not fit the {pw}x{ph} projector {}",
            projector.name
        )));
    }
    Ok(region)
}

/// The noise model of the simulated sensor at `bits` per sample.
fn sim_sensor_model(sim: &hw_sim::Rig, bits: u8) -> SensorModel {
    let sc = &sim.config().sensor;
    let black = f64::from((1u32 << bits) / 64);
    let max = f64::from(hw_sim::SensorConfig::max_dn(bits));
    SensorModel {
        black_level_dn: black,
        saturation_dn: max,
        conversion_gain_e_per_dn: sc.full_well_e / max,
        read_noise_e: sc.read_noise_e,
    }
}

/// The simulated camera looking at `screen`, reading out `captured`.
fn sim_camera(
    sim: &hw_sim::Rig,
    screen: Arc<dyn Screen>,
    settings: &CameraSettings,
) -> Result<SimCamera, RigError> {
    // One trigger per capture: retries are the engine's, so they are
    // counted, reported and bounded by `capture.frame_retries`.
    let mut camera = SimCamera::new(format!("sim:{}", sim.config().serial), sim.clone(), screen)
        .with_options(SimCameraOptions {
            max_attempts: 1,
            ..SimCameraOptions::default()
        });
    camera.configure(settings)?;
    Ok(camera)
}

/// The camera `config.camera.id` names on `backend`, else the first it finds.
fn open_named(config: &Config, backend: &dyn CameraBackend) -> Result<Box<dyn Camera>, RigError> {
    let id = if config.camera.id.is_empty() {
        backend
            .enumerate()?
            .first()
            .map(|l| l.id.clone())
            .ok_or_else(|| CameraError::NotFound("(any)".into()))?
    } else {
        config.camera.id.clone()
    };
    Ok(backend.open(&id)?)
}

/// The deepest pixel format of `info` within `camera.bits`, else its first.
fn pixel_format(
    config: &Config,
    info: &crate::camera::CameraInfo,
) -> Result<PixelFormat, RigError> {
    info.pixel_formats
        .iter()
        .copied()
        .filter(|f| f.bits() <= config.camera.bits)
        .max_by_key(|f| f.bits())
        .or_else(|| info.pixel_formats.first().copied())
        .ok_or_else(|| RigError::Config(format!("camera {} offers no pixel format", info.id)))
}

impl RigParts {
    /// Open the rig `config` describes (blocking: cameras take a while to
    /// open).
    pub fn open(config: &Config) -> Result<RigParts, RigError> {
        Self::open_with(config, &RigOptions::default())
    }

    /// [`RigParts::open`], with `options` over the configuration.
    pub fn open_with(config: &Config, options: &RigOptions) -> Result<RigParts, RigError> {
        match config.camera.backend {
            CameraBackendKind::Sim => Self::open_sim(config, options),
            CameraBackendKind::Aravis => Self::open_real(config, options, aravis_backend()?),
            CameraBackendKind::V4l2 => Self::open_real(config, options, v4l2_backend()?),
        }
    }

    fn open_sim(config: &Config, options: &RigOptions) -> Result<RigParts, RigError> {
        let sim_clock = sim_clock(config);
        let clock: Arc<dyn Clock> = Arc::new(RigClock::new(sim_clock.clone()));
        let mut cfg = hw_sim::RigConfig {
            seed: config.sim.seed,
            ..hw_sim::RigConfig::default()
        };
        if let Some(f) = &config.sim.faults {
            cfg.faults = f.clone();
        }
        let (sw, sh) = (cfg.sensor.width, cfg.sensor.height);
        let roi = config
            .capture
            .roi
            .unwrap_or_else(|| centred(config.capture.default_roi_size, sw, sh));
        // The camera reads out the ROI and its margin; results cover the ROI.
        let captured = captured_region(roi, config.capture.margin_px(), sw, sh)?;
        // hw-sim's projector is the configured one: the memory or offscreen
        // raster, or the window on its monitor (at the monitor's size).
        let projector = OpenedProjector::open(config, clock.clone(), options)?;
        let pinfo = projector.info().clone();
        cfg.projector.width = pinfo.width;
        cfg.projector.height = pinfo.height;
        let region = sim_pattern_region(config, captured, &pinfo)?;
        // Mapped onto the captured region: the whole of it is lit.
        cfg.map_pattern_region(
            hw_sim::Rect::new(captured.x, captured.y, captured.width, captured.height),
            hw_sim::Rect::new(region.x, region.y, region.width, region.height),
            0.4,
        );
        let sim = hw_sim::Rig::new(cfg, sim_clock).map_err(|e| RigError::Sim(e.to_string()))?;
        let screen = projector.screen()?;
        let bits = sim_bits(config.camera.bits);
        let sensor_model = sim_sensor_model(&sim, bits);
        let black = sensor_model.black_level_dn;
        let settings = CameraSettings {
            roi: Some(captured),
            binning: 1,
            pixel_format: PixelFormat::Mono { bits },
            gain: config.camera.gain,
            black_level: Some(black),
        };
        let camera = sim_camera(&sim, screen, &settings)?;
        let info = camera.info();
        let recorded = Recorded {
            camera: CameraRecord {
                vendor: info.vendor.clone(),
                model: info.model.clone(),
                serial: info.serial.clone(),
                backend: info.backend.clone(),
                sensor_width: sw,
                sensor_height: sh,
                pixel_format: Some(PixelFormat::Mono { bits }),
                black_level: Some(black),
            },
            projector: &pinfo,
            pattern_region: region,
            captured,
            roi,
            plate_albedo: config
                .capture
                .plate_albedo
                .unwrap_or(sim.config().scene.plate.albedo),
            black_leakage: sim.config().projector.black_leakage,
            sensor_model: &sensor_model,
        };
        let template = rig_template(config, recorded);
        let description = sim_description(config, &sim, roi, captured, &pinfo.name);
        Ok(RigParts {
            camera: Box::new(camera),
            projector: projector.into_projector(),
            clock,
            template,
            description,
            sim: Some((sim, config.sim.scene)),
            reopen: None,
            settings,
        })
    }

    fn open_real(
        config: &Config,
        options: &RigOptions,
        backend: Box<dyn CameraBackend>,
    ) -> Result<RigParts, RigError> {
        let mut camera = open_named(config, backend.as_ref())?;
        let info = camera.info().clone();
        let format = pixel_format(config, &info)?;
        let (sw, sh) = (info.sensor_width, info.sensor_height);
        let roi = config
            .capture
            .roi
            .unwrap_or_else(|| centred(config.capture.default_roi_size, sw, sh));
        let captured = captured_region(roi, config.capture.margin_px(), sw, sh)?;
        let settings = CameraSettings {
            roi: Some(captured),
            binning: 1,
            pixel_format: format,
            gain: config.camera.gain,
            black_level: config.camera.black_level_dn,
        };
        camera.configure(&settings)?;
        let clock: Arc<dyn Clock> = Arc::new(SystemClock::new());
        let projector = OpenedProjector::open(config, clock.clone(), options)?.into_projector();
        let pinfo = projector.info().clone();
        let sensor_model = SensorModel {
            black_level_dn: config.camera.black_level_dn.unwrap_or(0.0),
            saturation_dn: f64::from(format.max_value()),
            conversion_gain_e_per_dn: config.camera.conversion_gain_e_per_dn,
            read_noise_e: config.camera.read_noise_e,
        };
        let recorded = Recorded {
            camera: CameraRecord {
                vendor: info.vendor.clone(),
                model: info.model.clone(),
                serial: info.serial.clone(),
                backend: info.backend.clone(),
                sensor_width: sw,
                sensor_height: sh,
                pixel_format: Some(format),
                black_level: config.camera.black_level_dn,
            },
            projector: &pinfo,
            pattern_region: config
                .projector
                .pattern_rect
                .unwrap_or_else(|| patterns::default_region(pinfo.width, pinfo.height)),
            captured,
            roi,
            plate_albedo: config.capture.plate_albedo.unwrap_or(0.99),
            black_leakage: config.projector.black_leakage,
            sensor_model: &sensor_model,
        };
        let template = rig_template(config, recorded);
        let description = format!(
            "{} {} ({}) with projector {}",
            info.vendor, info.model, info.backend, pinfo.name
        );
        Ok(RigParts {
            camera,
            projector,
            clock,
            template,
            description,
            sim: None,
            reopen: Some(CameraReopen {
                backend,
                id: info.id.clone(),
            }),
            settings,
        })
    }
}

/// How a simulated rig describes itself.
fn sim_description(
    config: &Config,
    sim: &hw_sim::Rig,
    roi: Rect,
    captured: Rect,
    projector: &str,
) -> String {
    format!(
        "simulated (hw-sim {}, {} clock, seed {}, ROI {}x{}, captured {}x{}) with projector {}",
        sim.config().serial,
        match config.sim.clock {
            ClockKind::Virtual => "virtual",
            ClockKind::Realtime => "real-time",
        },
        config.sim.seed,
        roi.width,
        roi.height,
        captured.width,
        captured.height,
        projector
    )
}

impl Rig {
    /// Build the rig `config` describes (blocking: cameras take a while to open).
    pub fn open(config: &Config) -> Result<Rig, RigError> {
        Self::from_parts(RigParts::open(config)?)
    }

    /// The rig of `parts`, its camera driven from a thread of its own.
    pub fn from_parts(parts: RigParts) -> Result<Rig, RigError> {
        Ok(Rig {
            camera: Some(CameraWorker::spawn(parts.camera)?),
            reopen: parts.reopen,
            gain: parts.settings.gain,
            settings: parts.settings,
            projector: Arc::new(Mutex::new(parts.projector)),
            clock: parts.clock,
            template: parts.template,
            description: parts.description,
            sim: parts.sim,
        })
    }

    /// What every session taken on this rig records about it (the bracket
    /// and the plate albedo are set per capture).
    pub fn template(&self) -> &session::Rig {
        &self.template
    }

    pub fn description(&self) -> &str {
        &self.description
    }

    pub fn summary(&self) -> Value {
        json!({
            "description": self.description,
            "simulated": self.sim.is_some(),
            "camera": self.template.camera,
            "projector": self.template.projector,
            "roi": self.template.reported(),
            "captured_region": self.template.roi,
            "pattern_region": self.template.pattern_region,
            "exposure_range_s": self.exposure_range(),
            "gain_range": self.gain_range(),
            "pattern_region_in_frame": self.pattern_region_in_frame(),
            "gain": self.configured_gain(),
        })
    }

    pub fn clock(&self) -> Arc<dyn Clock> {
        self.clock.clone()
    }

    /// The simulator behind a simulated rig (its ground truth, its faults).
    pub fn sim(&self) -> Option<&hw_sim::Rig> {
        self.sim.as_ref().map(|(r, _)| r)
    }

    /// Get the rig ready for a capture of `kind`: on the simulated rig the
    /// operator puts the plate or the material in place.
    pub async fn prepare(&mut self, kind: SessionKind) -> Result<(), RigError> {
        if let Some((sim, scene)) = &self.sim {
            let target = match (scene, kind) {
                (SimScene::Plate, _) => hw_sim::Target::Plate,
                (SimScene::Material, _) => hw_sim::Target::Material,
                (SimScene::Auto, SessionKind::Reference) => hw_sim::Target::Plate,
                (SimScene::Auto, SessionKind::Material) => hw_sim::Target::Material,
            };
            sim.set_target(target);
        }
        // The live view may have left another gain set.
        self.set_gain(self.settings.gain).await?;
        Ok(())
    }

    /// Put pattern `id` on the projector, then wait `settle_s` on the rig's clock.
    pub async fn show(&mut self, id: PatternId, settle_s: f64) -> Result<(), String> {
        self.display(
            move |w, h, region| patterns::render(&id, w, h, region).map_err(|e| e.to_string()),
            settle_s,
        )
        .await
    }

    /// Put alignment aid `aid` on the projector (no settle: a person looks).
    pub async fn show_aid(&mut self, aid: AlignmentAid) -> Result<(), String> {
        self.display(
            move |w, h, region| alignment::render(aid, w, h, region).map_err(|e| e.to_string()),
            0.0,
        )
        .await
    }

    /// Show what `render` draws for the projector's raster and pattern
    /// region, then wait `settle_s` on the rig's clock; both on the
    /// blocking pool (a full raster takes a while to draw and to upload).
    async fn display(
        &mut self,
        render: impl FnOnce(usize, usize, Rect) -> Result<ProjectorImage, String> + Send + 'static,
        settle_s: f64,
    ) -> Result<(), String> {
        let (w, h) = (
            self.template.projector.width,
            self.template.projector.height,
        );
        let region = self.template.pattern_region;
        let projector = self.projector.clone();
        let clock = self.clock.clone();
        tokio::task::spawn_blocking(move || {
            let image = render(w, h, region)?;
            let mut p = projector
                .lock()
                .map_err(|_| "projector lock poisoned".to_string())?;
            p.show(&image).map_err(|e| e.to_string())?;
            drop(p);
            clock.sleep(Duration::from_secs_f64(settle_s));
            Ok::<(), String>(())
        })
        .await
        .map_err(|e| format!("projector thread stopped: {e}"))?
    }

    /// The camera's shortest and longest exposure, seconds, where it says.
    pub fn exposure_range(&self) -> Option<(f64, f64)> {
        let (lo, hi) = self.camera.as_ref()?.cached_info().exposure_range;
        (hi > 0.0 && hi >= lo).then_some((lo, hi))
    }

    /// Where the pattern region lands in the captured frame: its corners
    /// (top left, top right, bottom right, bottom left of the projector's
    /// region) in frame pixels, where the rig knows how the projector maps
    /// onto the camera. The simulated rig does (its aim: the region mapped
    /// onto the captured region, turned by 0.4°, `docs/configuration.md`
    /// "[sim]"); a real rig has no calibration of it, the operator aims the
    /// projector by eye (`docs/lab-setup.md`, step 6): `None`.
    pub fn pattern_region_in_frame(&self) -> Option<[[f64; 2]; 4]> {
        let (sim, _) = self.sim.as_ref()?;
        let to_camera = sim.config().projector.camera_to_projector.inverse()?;
        let r = self.template.pattern_region;
        let (x0, y0) = (r.x as f64, r.y as f64);
        let (x1, y1) = (x0 + r.width as f64, y0 + r.height as f64);
        let captured = self.template.roi;
        let mut corners = [[0.0; 2]; 4];
        for (corner, (x, y)) in corners
            .iter_mut()
            .zip([(x0, y0), (x1, y0), (x1, y1), (x0, y1)])
        {
            let (cx, cy) = to_camera.apply(x, y)?;
            *corner = [cx - captured.x as f64, cy - captured.y as f64];
        }
        Some(corners)
    }

    /// The camera's lowest and highest gain, where it says.
    pub fn gain_range(&self) -> Option<(f64, f64)> {
        let (lo, hi) = self.camera.as_ref()?.cached_info().gain_range;
        (lo > 0.0 && hi >= lo).then_some((lo, hi))
    }

    /// The gain every capture is taken with (`camera.gain`).
    pub fn configured_gain(&self) -> f64 {
        self.settings.gain
    }

    /// Have the camera apply `gain` from its next frame on: the live
    /// view's choice. A capture sets the configured gain again
    /// ([`Rig::prepare`]), so no session records the live view's.
    pub async fn set_gain(&mut self, gain: f64) -> Result<(), CameraError> {
        if gain == self.gain {
            return Ok(());
        }
        let settings = CameraSettings {
            gain,
            ..self.settings.clone()
        };
        let camera = self.camera.as_ref().ok_or_else(|| self.camera_lost())?;
        self.gain = f64::NAN;
        camera.configure(settings).await?;
        self.gain = gain;
        Ok(())
    }

    /// One frame at `exposure_s`.
    pub async fn capture(&mut self, exposure_s: f64) -> Result<RawFrame, CameraError> {
        match &self.camera {
            Some(c) => c.capture(exposure_s).await,
            None => Err(self.camera_lost()),
        }
    }

    fn camera_lost(&self) -> CameraError {
        CameraError::Disconnected {
            camera: self.template.camera.serial.clone(),
            why: "the camera was lost and could not be opened again".into(),
        }
    }

    /// Before a resumed capture: plug the simulated camera back in, or close
    /// the real camera and open it again (it may have been lost, e.g. the
    /// cable pulled or the device power-cycled), with the same settings.
    pub async fn reconnect_camera(&mut self) -> Result<(), RigError> {
        if let Some((sim, _)) = &self.sim {
            sim.reconnect();
            return Ok(());
        }
        let Some(reopen) = self.reopen.take() else {
            return Ok(());
        };
        if let Some(old) = self.camera.take() {
            if let Err(e) = old.shutdown().await {
                tracing::warn!(error = %e, "the lost camera did not close cleanly");
            }
        }
        let id = reopen.id.clone();
        let settings = self.settings.clone();
        let (reopen, opened) = tokio::task::spawn_blocking(move || {
            let opened = open_configured(reopen.backend.as_ref(), &reopen.id, &settings);
            (reopen, opened)
        })
        .await
        .map_err(|e| CameraError::Device {
            camera: id.clone(),
            why: format!("the thread opening it stopped: {e}"),
        })?;
        self.reopen = Some(reopen);
        let camera = opened?;
        let serial = &camera.info().serial;
        if *serial != self.template.camera.serial {
            return Err(RigError::Config(format!(
                "camera {id} now reports serial {serial:?}, the rig was opened with {:?}",
                self.template.camera.serial
            )));
        }
        self.camera = Some(CameraWorker::spawn(camera)?);
        self.gain = self.settings.gain;
        tracing::info!(camera = %id, "camera opened again");
        Ok(())
    }
}
