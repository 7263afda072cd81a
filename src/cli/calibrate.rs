//! `scatterscan calibrate [--config FILE] [--out FILE]`: measure the
//! projector's latency and response through the camera and recommend the
//! settle time (`capture.settle_s`). With no config it runs on the
//! simulated rig (hw-sim's camera and a memory projector, virtual clock).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context};

use crate::camera::sim::{RigClock, SimCamera};
use crate::camera::{self, Camera, CameraSettings};
use crate::clock::{Clock, SystemClock};
use crate::config::{CameraBackendKind, Config, ProjectorBackendKind};
use crate::projector::calibrate::{
    measure_latency, measure_response, LatencyOptions, ProjectorCalibration, ResponseOptions,
};
use crate::projector::memory::{MemoryProjector, MemoryTiming};
use crate::projector::monitor::MonitorChoice;
use crate::projector::offscreen::OffscreenProjector;
use crate::projector::window::{WindowConfig, WindowProjector};
use crate::projector::Projector;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Service configuration (camera and projector sections); default: the
    /// simulated rig.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Write the calibration as JSON here (default: print it).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Exposure for the response ramp, seconds.
    #[arg(long, default_value_t = 0.05)]
    pub exposure: f64,
    /// Exposure for the latency captures, seconds (short: it sets the
    /// resolution).
    #[arg(long, default_value_t = 0.005)]
    pub latency_exposure: f64,
    /// Black-to-white switches timed.
    #[arg(long, default_value_t = 5)]
    pub trials: u32,
    /// Added to the worst latency measured for the recommended settle time.
    #[arg(long, default_value_t = 20)]
    pub margin_ms: u64,
    /// Simulated rig only: the memory projector's display latency.
    #[arg(long, default_value_t = 0)]
    pub sim_latency_ms: u64,
}

struct Bench {
    projector: Box<dyn Projector>,
    camera: Box<dyn Camera>,
    clock: Arc<dyn Clock>,
    black_level_dn: f64,
}

fn simulated(latency: Duration) -> anyhow::Result<Bench> {
    let sim_clock = hw_sim::SimClock::virtual_time();
    let clock: Arc<dyn Clock> = Arc::new(RigClock::new(sim_clock.clone()));
    let rig = hw_sim::Rig::new(hw_sim::RigConfig::default(), sim_clock)
        .context("building the simulated rig")?;
    rig.set_target(hw_sim::Target::Plate);
    let (w, h) = (rig.config().projector.width, rig.config().projector.height);
    let timing = MemoryTiming {
        settle: Duration::ZERO,
        latency,
    };
    let projector = MemoryProjector::with_timing(w, h, timing, clock.clone());
    let black_level_dn = rig.settings().black_level_dn;
    let camera = SimCamera::new("sim:0", rig, projector.screen());
    Ok(Bench {
        projector: Box::new(projector),
        camera: Box::new(camera),
        clock,
        black_level_dn,
    })
}

fn real(config: &Config) -> anyhow::Result<Bench> {
    let wanted = match config.camera.backend {
        CameraBackendKind::Sim => "sim",
        CameraBackendKind::Aravis => "aravis",
        CameraBackendKind::V4l2 => "v4l2",
    };
    let backend = camera::backends()
        .into_iter()
        .find(|b| b.name() == wanted)
        .with_context(|| {
            format!("camera backend {wanted} is not compiled in (`scatterscan cameras` lists them)")
        })?;
    let id = if config.camera.id.is_empty() {
        backend
            .enumerate()?
            .first()
            .map(|l| l.id.clone())
            .with_context(|| format!("no {wanted} camera found"))?
    } else {
        config.camera.id.clone()
    };
    let mut camera = backend
        .open(&id)
        .with_context(|| format!("opening camera {id}"))?;
    let info = camera.info().clone();
    let format = info
        .pixel_formats
        .iter()
        .copied()
        .filter(|f| f.bits() <= config.camera.bits)
        .max_by_key(|f| f.bits())
        .or_else(|| info.pixel_formats.first().copied())
        .with_context(|| format!("camera {} offers no pixel format", info.id))?;
    camera.configure(&CameraSettings {
        roi: config.capture.roi,
        binning: 1,
        pixel_format: format,
        gain: config.camera.gain,
        black_level: config.camera.black_level_dn,
    })?;
    let clock: Arc<dyn Clock> = Arc::new(SystemClock::new());
    let p = &config.projector;
    // Settle zero: the latency measured is then all the projector's.
    let projector: Box<dyn Projector> = match p.backend {
        ProjectorBackendKind::Memory => Box::new(MemoryProjector::new(p.width, p.height)),
        ProjectorBackendKind::Offscreen => Box::new(OffscreenProjector::new(p.width, p.height)?),
        ProjectorBackendKind::Window => {
            let monitor: MonitorChoice = p.monitor.parse()?;
            let wc = WindowConfig {
                monitor,
                settle: Duration::ZERO,
                ..WindowConfig::default()
            };
            Box::new(
                WindowProjector::open(wc, clock.clone()).context("opening the projector window")?,
            )
        }
    };
    Ok(Bench {
        projector,
        camera,
        clock,
        black_level_dn: config.camera.black_level_dn.unwrap_or(0.0),
    })
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.trials == 0 {
        bail!("--trials must be at least 1");
    }
    let mut bench = match &args.config {
        Some(path) => {
            let config =
                Config::load(path).with_context(|| format!("loading {}", path.display()))?;
            if config.camera.backend == CameraBackendKind::Sim {
                eprintln!("calibrating the simulated rig (camera backend \"sim\")");
                simulated(Duration::from_millis(args.sim_latency_ms))?
            } else {
                real(&config)?
            }
        }
        None => {
            eprintln!("no --config: calibrating the simulated rig");
            simulated(Duration::from_millis(args.sim_latency_ms))?
        }
    };
    let latency = measure_latency(
        bench.projector.as_mut(),
        bench.camera.as_mut(),
        bench.clock.as_ref(),
        &LatencyOptions {
            exposure_s: args.latency_exposure,
            trials: args.trials,
            black_level_dn: bench.black_level_dn,
            ..LatencyOptions::default()
        },
    )
    .context("measuring the projector latency")?;
    let settle = latency.recommended_settle(Duration::from_millis(args.margin_ms));
    let response = measure_response(
        bench.projector.as_mut(),
        bench.camera.as_mut(),
        bench.clock.as_ref(),
        &ResponseOptions {
            exposure_s: args.exposure,
            black_level_dn: bench.black_level_dn,
            settle,
            ..ResponseOptions::default()
        },
    )
    .context("measuring the projector response")?;
    let calibration = ProjectorCalibration {
        projector: bench.projector.info().clone(),
        camera: bench.camera.info().id.clone(),
        taken_at: chrono::Utc::now(),
        latency,
        response,
        recommended_settle_s: settle.as_secs_f64(),
    };
    eprintln!(
        "latency <= {:.1} ms over {} trials; response gamma {:.3}, black leakage {:.4} (power-law fit error {:.3}); recommended capture.settle_s = {:.3}",
        calibration.latency.latency_s * 1e3,
        calibration.latency.trials.len(),
        calibration.response.gamma,
        calibration.response.black_leakage,
        calibration.response.max_fit_error,
        calibration.recommended_settle_s
    );
    let json = serde_json::to_string_pretty(&calibration)?;
    match &args.out {
        Some(path) => crate::session::atomic::write_atomic(path, (json + "\n").as_bytes())
            .with_context(|| format!("writing {}", path.display()))?,
        None => println!("{json}"),
    }
    Ok(())
}
