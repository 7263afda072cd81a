//! `scatterscan demo`: a reference capture and a material scan on the
//! simulated rig (virtual clock), through the same service and engine as
//! `serve`, at the paper's settings (256x256 ROI, 8 Gaussians) with the
//! default margin around the ROI; then the estimate relit and compared with
//! the simulation's ground truth over the ROI.
//!
//! The last output line is one JSON object: `seconds`, `frames`,
//! `relit_rel_rmse` (uniform light over the ROI), `exposure_seconds_total`
//! (the material scan's exposures, metering included), `hdr_rel_rmse` (its
//! HDR images against hw-sim's radiance, median over patterns), `session`
//! (the material session's directory), `estimator_seconds` (the fits of
//! the estimate and its evaluation), `estimate_seconds_after_last_frame`
//! (the material's last frame to its stored estimate: the fit without the
//! held-out patterns runs while they are captured), and the other figures
//! printed above it, among them `reference_exposure_seconds_total` and
//! `reference_hdr_rel_rmse`, the same two figures for the reference plate.
//! `--bracket fixed` captures both with the paper's bracket.

use anyhow::{bail, Context};
use scatterscan::config::{BracketMode, ClockKind, Config, EstimatorInput};
use scatterscan::engine::job::{JobState, JobStatus};
use scatterscan::engine::process;
use scatterscan::engine::request::{EstimatorSettings, ReferenceRequest, ScanRequest};
use scatterscan::engine::Service;
use scatterscan::estimator::ScatteringModel;
use scatterscan::session::{PlaneCompression, RawCompression, Session};
use scatterscan::truth::{self, RelitErrors};
use serde_json::{json, Value};
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Sessions directory the demo writes.
    #[arg(long, default_value = "demo-sessions")]
    pub out: PathBuf,
    /// Side of the square ROI, pixels (the paper: 256).
    #[arg(long, default_value_t = 256)]
    pub roi: usize,
    /// Gaussians per profile (the paper: 8).
    #[arg(long, default_value_t = 8)]
    pub gaussians: usize,
    /// Seed of the simulated rig.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Margin captured and fitted around the ROI, mm (`capture.margin_mm`;
    /// default: the config's).
    #[arg(long)]
    pub margin_mm: Option<f64>,
    /// How the reference and the material scan choose their exposures:
    /// `adaptive` (metered, noise-optimal per pattern; the reference's no
    /// noisier than the fixed bracket) or `fixed` (the paper's bracket for
    /// every pattern).
    #[arg(long, value_enum, default_value_t = Bracket::Adaptive)]
    pub bracket: Bracket,
    /// How raw frames are stored (`capture.raw_compression`: `auto`, `zip`,
    /// `piz` or `none`; default: the config's). All are lossless, so the
    /// figures do not depend on it; `none` saves the encoding's CPU time
    /// for about twice the disk.
    #[arg(long)]
    pub raw_compression: Option<RawCompression>,
    /// How HDR and separated planes are stored (`capture.plane_compression`:
    /// `zip` or `none`; default: the config's). Lossless either way.
    #[arg(long)]
    pub plane_compression: Option<PlaneCompression>,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Bracket {
    Adaptive,
    Fixed,
}

async fn wait_ok(service: &Shared, status: JobStatus, what: &str) -> anyhow::Result<JobStatus> {
    let job = service.job(&status.id).await?;
    let done = job.wait().await;
    if done.state != JobState::Completed {
        bail!(
            "{what} {} ended {:?}: {}",
            done.id,
            done.state,
            done.error.as_deref().unwrap_or("no reason given")
        );
    }
    Ok(done)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    crate::cli::serve::init_logging(false);
    let mut config = Config::default();
    config.sim.clock = ClockKind::Virtual;
    config.sim.seed = args.seed;
    config.capture.default_roi_size = args.roi;
    if let Some(m) = args.margin_mm {
        config.capture.margin_mm = m;
    }
    if let Some(c) = args.raw_compression {
        config.capture.raw_compression = c;
    }
    if let Some(c) = args.plane_compression {
        config.capture.plane_compression = c;
    }
    config.estimator.gaussians = args.gaussians;
    config.capture.bracket = match args.bracket {
        Bracket::Adaptive => BracketMode::Adaptive,
        Bracket::Fixed => BracketMode::Fixed,
    };
    config.server.state_dir = args.out.clone();
    config.validate()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    rt.block_on(demo(config))
}

type Shared = std::sync::Arc<Service>;

/// A finished capture job and the wall time it took, seconds.
struct Timed {
    job: JobStatus,
    seconds: f64,
}

async fn demo(config: Config) -> anyhow::Result<()> {
    let t0 = Instant::now();
    let service = Service::start(config)
        .await
        .context("starting the simulated rig")?;
    println!(
        "rig: {}",
        service.health()["rig"]["description"]
            .as_str()
            .unwrap_or("?")
    );
    let sim = service.sim_rig().context("the demo rig is not simulated")?;
    let reference = capture_reference(&service).await?;
    let reference_session = Session::open_in(service.state_dir(), &reference.job.session)?;
    // Against the plate's truth: the rig is still on the plate.
    let reference_hdr_rel_rmse = {
        let (plate, sim) = (reference_session.clone(), sim.clone());
        tokio::task::spawn_blocking(move || truth::hdr_rel_rmse(&plate, &sim)).await??
    };
    let reference_exposure_s = reference_session.planned_exposure_s();
    println!("the reference's exposures: {reference_exposure_s:.1} s in all; its HDR images against hw-sim's radiance (median over patterns): {reference_hdr_rel_rmse:.3e}");
    let scan = scan_material(&service).await?;
    let material = Session::open_in(service.state_dir(), &scan.job.session)?;
    // The estimate covers the reported ROI; hw-sim's truth the captured
    // region around it.
    let roi = material.rig().reported();
    let model = process::read_estimate(&material)?.models.remove(0);
    let relit = truth::relit_errors(&model, &sim, roi)?;
    print_relit(&format!("{} input", config_input(&service)), &relit);
    let noise = {
        let material = material.clone();
        tokio::task::spawn_blocking(move || truth::noise_rel_rmse(&material)).await??
    };
    println!("the material images' own noise (HDR model variance) over the ROI: {noise:.3e} of the signal");
    let hdr_rel_rmse = {
        let (material, sim) = (material.clone(), sim.clone());
        tokio::task::spawn_blocking(move || truth::hdr_rel_rmse(&material, &sim)).await??
    };
    let exposure_s = material.planned_exposure_s();
    println!("the material scan's exposures: {exposure_s:.1} s in all; its HDR images against hw-sim's radiance (median over patterns): {hdr_rel_rmse:.3e}");
    let (sep_out, sep_model) = separated_estimate(&service, &reference_session, &material).await?;
    let sep_relit = truth::relit_errors(&sep_model, &sim, roi)?;
    print_relit("separated input (the paper's)", &sep_relit);
    let figures = Figures {
        seconds: t0.elapsed().as_secs_f64(),
        frames: service.metrics().frames_captured.load(Ordering::Relaxed),
        input: config_input(&service),
        relit,
        noise,
        hdr_rel_rmse,
        exposure_s,
        reference_hdr_rel_rmse,
        reference_exposure_s,
        sep_relit,
        sep_out: &sep_out,
        reference: &reference,
        scan: &scan,
        material: &material,
        reference_session: &reference_session,
    };
    println!("{}", figures.json());
    Ok(())
}

/// The reference capture, waited for and reported.
async fn capture_reference(service: &Shared) -> anyhow::Result<Timed> {
    let t = Instant::now();
    let reference = service.start_reference(ReferenceRequest::default())?;
    let job = wait_ok(service, reference, "reference capture").await?;
    let seconds = t.elapsed().as_secs_f64();
    println!(
        "reference {}: {} frames in {:.1} s (the rig's clock: {:.0} s)",
        job.session,
        job.progress.frames_done,
        seconds,
        service.rig_seconds()
    );
    Ok(Timed { job, seconds })
}

/// The material scan and its estimate, waited for and reported.
async fn scan_material(service: &Shared) -> anyhow::Result<Timed> {
    let t = Instant::now();
    let rig_before = service.rig_seconds();
    let scan = service.start_scan(ScanRequest::default()).await?;
    let job = wait_ok(service, scan, "material scan").await?;
    let seconds = t.elapsed().as_secs_f64();
    let rig_scan = service.rig_seconds() - rig_before;
    let timed = Timed { job, seconds };
    let result = timed.result();
    let chan = &result["channels"][0];
    println!(
        "material {}: {} frames, capture and estimation in {:.1} s (the rig's clock: {:.0} s; estimator {:.1} s)",
        timed.job.session, timed.job.progress.frames_done, seconds, rig_scan, timed.estimator_seconds()
    );
    println!(
        "fit: rel. residual {:.3e}, held-out rel. RMSE {}, {} iterations ({}), sigmas (px) {}",
        chan["rel_residual"].as_f64().unwrap_or(f64::NAN),
        chan["heldout_rel_rmse"]
            .as_f64()
            .map_or("-".into(), |v| format!("{v:.3e}")),
        chan["iterations"],
        chan["stop"].as_str().unwrap_or("?"),
        chan["sigmas_px"]
    );
    Ok(timed)
}

impl Timed {
    /// The job's result (the estimate's summary of a scan), or null.
    fn result(&self) -> Value {
        self.job.result.clone().unwrap_or(Value::Null)
    }

    fn estimator_seconds(&self) -> f64 {
        self.result()["estimator_seconds"]
            .as_f64()
            .unwrap_or(f64::NAN)
    }
}

/// The paper's path on the same scan, for comparison (not stored: the
/// session keeps the default path's estimate).
async fn separated_estimate(
    service: &Shared,
    reference: &Session,
    material: &Session,
) -> anyhow::Result<(process::EstimationOutput, ScatteringModel)> {
    let separated = EstimatorSettings {
        input: Some(EstimatorInput::Separated),
        ..EstimatorSettings::default()
    }
    .resolve(service.config())?;
    let (reference, material) = (reference.clone(), material.clone());
    let limit = service.estimate_memory_limit();
    tokio::task::spawn_blocking(move || -> anyhow::Result<_> {
        let mut out = process::estimate(&reference, &material, &separated, limit, &mut |_| ())?;
        let model = out.estimates.remove(0).model();
        Ok((out, model))
    })
    .await?
}

/// What the demo's last line reports.
struct Figures<'a> {
    seconds: f64,
    frames: u64,
    input: String,
    relit: RelitErrors,
    noise: f64,
    hdr_rel_rmse: f64,
    exposure_s: f64,
    reference_hdr_rel_rmse: f64,
    reference_exposure_s: f64,
    sep_relit: RelitErrors,
    sep_out: &'a process::EstimationOutput,
    reference: &'a Timed,
    scan: &'a Timed,
    material: &'a Session,
    reference_session: &'a Session,
}

impl Figures<'_> {
    /// The last output line (`README.md`, `tests/truth/` read its keys).
    fn json(&self) -> Value {
        let result = self.scan.result();
        let chan = &result["channels"][0];
        let sep_chan = &self.sep_out.summary["channels"][0];
        let (relit, sep_relit) = (&self.relit, &self.sep_relit);
        json!({
            "seconds": self.seconds,
            "frames": self.frames,
            "input": self.input,
            "relit_rel_rmse": relit.uniform,
            "relit_line_rel_rmse": relit.line,
            "relit_disc_rel_rmse": relit.disc,
            "relit_everywhere_rel_rmse": relit.uniform_everywhere,
            "rel_residual": chan["rel_residual"],
            "heldout_rel_rmse": chan["heldout_rel_rmse"],
            "noise_rel_rmse": self.noise,
            "hdr_rel_rmse": self.hdr_rel_rmse,
            "exposure_seconds_total": self.exposure_s,
            "reference_hdr_rel_rmse": self.reference_hdr_rel_rmse,
            "reference_exposure_seconds_total": self.reference_exposure_s,
            "separated_relit_rel_rmse": sep_relit.uniform,
            "separated_relit_line_rel_rmse": sep_relit.line,
            "separated_relit_disc_rel_rmse": sep_relit.disc,
            "separated_relit_everywhere_rel_rmse": sep_relit.uniform_everywhere,
            "separated_rel_residual": sep_chan["rel_residual"],
            "separated_heldout_rel_rmse": sep_chan["heldout_rel_rmse"],
            "separated_estimator_seconds": self.sep_out.seconds,
            "reference_seconds": self.reference.seconds,
            "scan_seconds": self.scan.seconds,
            "estimator_seconds": self.scan.estimator_seconds(),
            "estimate_seconds_after_last_frame": result["seconds_after_last_frame"],
            "held_out_fit_began_at_frame": result["held_out_fit_began_at_frame"],
            "session": self.material.dir(),
            "reference": self.reference_session.dir(),
        })
    }
}

fn config_input(service: &Service) -> String {
    service.config().estimator.input.to_string()
}

fn print_relit(what: &str, relit: &RelitErrors) {
    println!(
        "relit vs ground truth, {what} (rel. RMSE): uniform {:.3e}, line {:.3e}, disc {:.3e}; uniform also beyond the ROI {:.3e}",
        relit.uniform, relit.line, relit.disc, relit.uniform_everywhere
    );
}
