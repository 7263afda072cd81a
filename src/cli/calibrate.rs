//! `scatterscan calibrate [--config FILE] [--out FILE]`: measure the
//! projector's latency and response through the camera and recommend the
//! settle time (`capture.settle_s`). With no config it runs on the
//! simulated rig (hw-sim's camera and a memory projector, virtual clock).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context};

use scatterscan::config::{CameraBackendKind, Config};
use scatterscan::projector::calibrate::{
    measure_latency, measure_response, LatencyOptions, ProjectorCalibration, ResponseOptions,
};
use scatterscan::rig::{RigOptions, RigParts};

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

/// The rig `config` describes, through the builder the service uses
/// ([`RigParts`]), with the memory projector showing each image
/// `sim_latency` after it is asked to (a simulated projector latency) and
/// no settle time, so the latency measured is all the projector's. On the
/// simulated rig the plate is put in front of the camera.
fn open_rig(config: &Config, sim_latency: Duration) -> anyhow::Result<RigParts> {
    let options = RigOptions {
        memory_latency: sim_latency,
    };
    let parts = RigParts::open_with(config, &options).context("opening the rig")?;
    if let Some((sim, _)) = &parts.sim {
        sim.set_target(hw_sim::Target::Plate);
    }
    Ok(parts)
}

/// The rig to calibrate: the one `--config` names, else the simulated rig.
fn rig_of(args: &Args) -> anyhow::Result<RigParts> {
    let config = match &args.config {
        Some(path) => {
            let config =
                Config::load(path).with_context(|| format!("loading {}", path.display()))?;
            if config.camera.backend == CameraBackendKind::Sim {
                eprintln!("calibrating the simulated rig (camera backend \"sim\")");
            }
            config
        }
        None => {
            eprintln!("no --config: calibrating the simulated rig");
            Config::default()
        }
    };
    open_rig(&config, Duration::from_millis(args.sim_latency_ms))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if args.trials == 0 {
        bail!("--trials must be at least 1");
    }
    let mut bench = rig_of(&args)?;
    let black_level_dn = bench.template.camera.black_level.unwrap_or(0.0);
    let latency = measure_latency(
        bench.projector.as_mut(),
        bench.camera.as_mut(),
        bench.clock.as_ref(),
        &LatencyOptions {
            exposure_s: args.latency_exposure,
            trials: args.trials,
            black_level_dn,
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
            black_level_dn,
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
        Some(path) => scatterscan::session::atomic::write_atomic(path, (json + "\n").as_bytes())
            .with_context(|| format!("writing {}", path.display()))?,
        None => println!("{json}"),
    }
    Ok(())
}
