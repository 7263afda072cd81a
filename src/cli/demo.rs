//! `scatterscan demo`: a reference capture and a material scan on the
//! simulated rig (virtual clock), through the same service and engine as
//! `serve`, at the paper's settings (256x256 ROI, 8 Gaussians) with the
//! default margin around the ROI; then the estimate relit and compared with
//! the simulation's ground truth over the ROI.
//!
//! The last output line is one JSON object: `seconds`, `frames`,
//! `relit_rel_rmse` (uniform light over the ROI), `session` (the material session's
//! directory), and the other figures printed above it.

use crate::cli::render::Light;
use crate::config::{ClockKind, Config, EstimatorInput};
use crate::engine::job::{JobState, JobStatus};
use crate::engine::process;
use crate::engine::request::{EstimatorSettings, ReferenceRequest, ScanRequest};
use crate::engine::Service;
use crate::estimator::{relight, ScatteringModel};
use crate::image::{Plane, Rect};
use crate::patterns;
use crate::session::Session;
use anyhow::{bail, Context};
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
}

/// Relative RMSE of `pred` against `truth`: RMS of the difference over the
/// RMS of the truth.
pub fn rel_rmse(pred: &[f32], truth: &[f32]) -> f64 {
    let (mut d2, mut t2) = (0.0f64, 0.0f64);
    for (&p, &t) in pred.iter().zip(truth) {
        let (p, t) = (f64::from(p), f64::from(t));
        d2 += (p - t) * (p - t);
        t2 += t * t;
    }
    if t2 > 0.0 {
        (d2 / t2).sqrt()
    } else {
        f64::INFINITY
    }
}

/// The first band of hw-sim's `truth` (which covers the camera's
/// configured region: the captured region, ROI and margin) over `roi`
/// (sensor pixels), the region an estimate reports.
pub fn truth_over(truth: &hw_sim::Truth, roi: Rect) -> anyhow::Result<Vec<f32>> {
    let t = truth.roi;
    let band = truth.bands.first().context("hw-sim's truth has no band")?;
    let inside = roi.x >= t.x
        && roi.y >= t.y
        && roi.x + roi.width <= t.x + t.width
        && roi.y + roi.height <= t.y + t.height;
    if !inside || band.len() != t.width * t.height {
        bail!(
            "the reported ROI {roi:?} does not lie inside hw-sim's truth region {:?}",
            t
        );
    }
    let mut out = Vec::with_capacity(roi.width * roi.height);
    for y in roi.y..roi.y + roi.height {
        let row = (y - t.y) * t.width + (roi.x - t.x);
        out.extend_from_slice(&band[row..row + roi.width]);
    }
    Ok(out)
}

/// Relit error of `model` (reporting the sensor region `roi`) against the
/// simulation over `roi`, under lights that lie inside the ROI, `render`'s
/// defaults ([`Light`]): `uniform` (1 over the whole ROI), `line` (a
/// vertical line through its centre), `disc` (radius ROI/8 at its centre);
/// and `uniform_everywhere`: unit light also beyond the ROI, where the
/// model knows neither weights nor light, so light scattering in from
/// outside is missing from its prediction near the border.
pub fn relit_errors(
    model: &ScatteringModel,
    sim: &hw_sim::Rig,
    roi: Rect,
) -> anyhow::Result<Value> {
    let (w, h) = (roi.width, roi.height);
    let mut out = serde_json::Map::new();
    let everywhere = truth_over(&sim.truth_uniform(), roi)?;
    let pred = relight(model, &Plane::filled(w, h, 1.0f32))?;
    out.insert(
        "uniform_everywhere".into(),
        json!(rel_rmse(&pred.data, &everywhere)),
    );
    for (name, light) in [
        ("uniform", Light::Uniform),
        ("line", Light::Line { x: None, y: None }),
        (
            "disc",
            Light::Disc {
                r: None,
                cx: None,
                cy: None,
            },
        ),
    ] {
        let light = light.planes(w, h)?.remove(0);
        let e = |x: f64, y: f64| {
            let (i, j) = (
                x.floor() as i64 - roi.x as i64,
                y.floor() as i64 - roi.y as i64,
            );
            if i >= 0 && j >= 0 && (i as usize) < w && (j as usize) < h {
                f64::from(light.get(i as usize, j as usize))
            } else {
                0.0
            }
        };
        let truth = truth_over(&sim.truth_under(&e), roi)?;
        let pred = relight(model, &light)?;
        out.insert(name.into(), json!(rel_rmse(&pred.data, &truth)));
    }
    Ok(Value::Object(out))
}

async fn wait_ok(
    service: &std::sync::Arc<Service>,
    status: JobStatus,
    what: &str,
) -> anyhow::Result<JobStatus> {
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
    config.estimator.gaussians = args.gaussians;
    config.server.state_dir = args.out.clone();
    config.validate()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?;
    rt.block_on(demo(config))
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

    let t = Instant::now();
    let reference = service.start_reference(ReferenceRequest::default())?;
    let reference = wait_ok(&service, reference, "reference capture").await?;
    let reference_s = t.elapsed().as_secs_f64();
    println!(
        "reference {}: {} frames in {:.1} s (the rig's clock: {:.0} s)",
        reference.session,
        reference.progress.frames_done,
        reference_s,
        service.rig_seconds()
    );

    let t = Instant::now();
    let rig_before = service.rig_seconds();
    let scan = service.start_scan(ScanRequest::default()).await?;
    let scan = wait_ok(&service, scan, "material scan").await?;
    let scan_s = t.elapsed().as_secs_f64();
    let rig_scan = service.rig_seconds() - rig_before;
    let result = scan.result.clone().unwrap_or(Value::Null);
    let chan = &result["channels"][0];
    let estimator_s = result["estimator_seconds"].as_f64().unwrap_or(f64::NAN);
    println!(
        "material {}: {} frames, capture and estimation in {:.1} s (the rig's clock: {:.0} s; estimator {:.1} s)",
        scan.session, scan.progress.frames_done, scan_s, rig_scan, estimator_s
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

    let material = Session::open_in(service.state_dir(), &scan.session)?;
    let reference = Session::open_in(service.state_dir(), &reference.session)?;
    let model = process::read_estimate(&material)?.models.remove(0);
    let sim = service.sim_rig().context("the demo rig is not simulated")?;
    // The estimate covers the reported ROI; hw-sim's truth the captured
    // region around it.
    let roi = material.rig().reported();
    let relit = relit_errors(&model, &sim, roi)?;
    print_relit(&format!("{} input", config_input(&service)), &relit);
    let noise = {
        let material = material.clone();
        tokio::task::spawn_blocking(move || noise_rel_rmse(&material)).await??
    };
    println!("the material images' own noise (HDR model variance) over the ROI: {noise:.3e} of the signal");

    // The paper's path on the same scan, for comparison (not stored: the
    // session keeps the default path's estimate).
    let separated = EstimatorSettings {
        input: Some(EstimatorInput::Separated),
        ..EstimatorSettings::default()
    }
    .resolve(service.config())?;
    let (sep_out, sep_model) = {
        let (reference, material) = (reference.clone(), material.clone());
        tokio::task::spawn_blocking(move || -> anyhow::Result<_> {
            let mut out = process::estimate(&reference, &material, &separated)?;
            let model = out.estimates.remove(0).model();
            Ok((out, model))
        })
        .await??
    };
    let sep_relit = relit_errors(&sep_model, &sim, roi)?;
    print_relit("separated input (the paper's)", &sep_relit);
    let sep_chan = &sep_out.summary["channels"][0];

    let frames = service.metrics().frames_captured.load(Ordering::Relaxed);
    let seconds = t0.elapsed().as_secs_f64();
    println!(
        "{}",
        json!({
            "seconds": seconds,
            "frames": frames,
            "input": config_input(&service),
            "relit_rel_rmse": relit["uniform"],
            "relit_line_rel_rmse": relit["line"],
            "relit_disc_rel_rmse": relit["disc"],
            "relit_everywhere_rel_rmse": relit["uniform_everywhere"],
            "rel_residual": chan["rel_residual"],
            "heldout_rel_rmse": chan["heldout_rel_rmse"],
            "noise_rel_rmse": noise,
            "separated_relit_rel_rmse": sep_relit["uniform"],
            "separated_relit_line_rel_rmse": sep_relit["line"],
            "separated_relit_disc_rel_rmse": sep_relit["disc"],
            "separated_relit_everywhere_rel_rmse": sep_relit["uniform_everywhere"],
            "separated_rel_residual": sep_chan["rel_residual"],
            "separated_heldout_rel_rmse": sep_chan["heldout_rel_rmse"],
            "separated_estimator_seconds": sep_out.seconds,
            "reference_seconds": reference_s,
            "scan_seconds": scan_s,
            "estimator_seconds": estimator_s,
            "session": material.dir(),
            "reference": reference.dir(),
        })
    );
    Ok(())
}

/// The HDR merge's own noise estimate (its model variance) relative to the
/// signal, over the reported ROI of the material's images of the 128
/// products: the relative residual of a fit of the total images that
/// reaches the data's noise (the reference's noise enters the model
/// smoothed by the scattering kernels).
fn noise_rel_rmse(material: &Session) -> anyhow::Result<f64> {
    let (mut variance, mut signal) = (0.0f64, 0.0f64);
    for id in patterns::material_sequence() {
        let id = id.to_string();
        let hdr = material.read_hdr(&id)?;
        let (y, var) = hdr
            .get("Y")
            .zip(hdr.get("variance.Y"))
            .with_context(|| format!("hdr/{id}.exr lacks Y or variance.Y"))?;
        let (roi, _) = process::reported_in_image(material.rig(), y.width, y.height)
            .map_err(anyhow::Error::msg)?;
        for py in roi.y..roi.y + roi.height {
            for px in roi.x..roi.x + roi.width {
                let v = f64::from(var.get(px, py));
                if v.is_finite() {
                    variance += v;
                    signal += f64::from(y.get(px, py)).powi(2);
                }
            }
        }
    }
    Ok((variance / signal.max(f64::MIN_POSITIVE)).sqrt())
}

fn config_input(service: &Service) -> String {
    service.config().estimator.input.to_string()
}

fn print_relit(what: &str, relit: &Value) {
    println!(
        "relit vs ground truth, {what} (rel. RMSE): uniform {:.3e}, line {:.3e}, disc {:.3e}; uniform also beyond the ROI {:.3e}",
        relit["uniform"].as_f64().unwrap_or(f64::NAN),
        relit["line"].as_f64().unwrap_or(f64::NAN),
        relit["disc"].as_f64().unwrap_or(f64::NAN),
        relit["uniform_everywhere"].as_f64().unwrap_or(f64::NAN)
    );
}
