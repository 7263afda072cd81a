//! `scatterscan bench estimator`: the estimator on synthetic data with a
//! known truth (hw-sim), timed. The defaults are the realistic case: RGB,
//! 1 % noise, a truth of 16 Gaussians fitted with 8 (outside the model
//! family); `--channels 1 --noise 0 --truth-gaussians 0` is the in-family
//! case of the first benchmarks. The last output line is one JSON object
//! (fields in docs/performance.md); earlier lines are for people.

use anyhow::{bail, Context};
use hw_sim::synthetic::{self, DatasetConfig, Field, MaterialConfig, Renderer};
use scatterscan::estimator::{
    self, ChannelData, EstimatorConfig, HeldOut, Priors, ScatteringModel,
};
use scatterscan::image::{Plane, Rect};
use serde::Serialize;
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(subcommand)]
    pub what: What,
}

#[derive(clap::Subcommand, Debug)]
pub enum What {
    /// Time the estimator on a synthetic measurement with known truth.
    Estimator(EstimatorArgs),
}

#[derive(clap::Args, Debug, Clone)]
pub struct EstimatorArgs {
    /// Side of the square region, in pixels.
    #[arg(long, default_value_t = 256)]
    pub size: usize,
    /// Number of estimation patterns (evenly chosen among the 32 sinusoids).
    #[arg(long, default_value_t = 32)]
    pub patterns: usize,
    /// Number of Gaussians of the fit (and of the truth, unless
    /// `--truth-gaussians` says otherwise).
    #[arg(long, default_value_t = 8)]
    pub gaussians: usize,
    /// Number of Gaussians of the truth, over the same range of widths
    /// (0: as many as the fit). More than `--gaussians` puts the truth
    /// outside the model family: a denser profile than the fit can
    /// represent, as a real material's is.
    #[arg(long, default_value_t = 16)]
    pub truth_gaussians: usize,
    /// 1 (mono) or 3 (RGB, each channel its own truth and fit).
    #[arg(long, default_value_t = 3)]
    pub channels: usize,
    /// Gaussian noise on irradiance and observations, relative to each
    /// image's RMS (0.01 = 1%).
    #[arg(long, default_value_t = 0.01)]
    pub noise: f64,
    /// Patterns held out for the check (0: none).
    #[arg(long, default_value_t = 4)]
    pub heldout: usize,
    /// Stop when the relative residual reaches this.
    #[arg(long, default_value_t = 1e-3)]
    pub target: f64,
    /// Ridge prior weight (see docs/estimator.md).
    #[arg(long, default_value_t = Priors::default().ridge)]
    pub ridge: f64,
    /// Spatial smoothness prior weight (see docs/estimator.md).
    #[arg(long, default_value_t = Priors::default().spatial)]
    pub spatial_prior: f64,
    /// Across-scales smoothness prior weight.
    #[arg(long, default_value_t = Priors::default().across_scales)]
    pub scale_prior: f64,
    /// Seed of the synthetic material.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Widest truth width in pixels (the truth's widths are geometric
    /// from this down to 0.5 px).
    #[arg(long, default_value_t = 28.0)]
    pub sigma_hi: f64,
    /// Cap on outer iterations of each fit.
    #[arg(long, default_value_t = EstimatorConfig::default().max_outer_iterations)]
    pub max_outer: usize,
    /// Fit again on every pattern after the held-out check (the estimator's
    /// `refit_with_held_out`, on by default for these 32 patterns; a scan's
    /// joint fit of 128 products runs without it).
    #[arg(long, default_value_t = EstimatorConfig::default().refit_with_held_out, action = clap::ArgAction::Set)]
    pub refit_with_held_out: bool,
    /// Print the convergence trace.
    #[arg(long)]
    pub trace: bool,
}

/// One channel's irradiance and observed images.
type Stacks = (Vec<Plane<f32>>, Vec<Plane<f32>>);

#[derive(Serialize)]
struct Report {
    size: usize,
    patterns: usize,
    gaussians: usize,
    truth_gaussians: usize,
    channels: usize,
    noise: f64,
    threads: usize,
    seconds: f64,
    seconds_heldout_fit: f64,
    seconds_to_1e3: Option<f64>,
    iterations: usize,
    weight_steps: usize,
    rel_residual: f64,
    heldout_rel_rmse: Option<f64>,
    uniform_rel_rmse: f64,
    line_rel_rmse: f64,
    disc_rel_rmse: f64,
    peak_rss_mib: Option<f64>,
    /// The machine's 1-minute load average when the fit started: other
    /// work on a shared machine slows the fit down.
    load_average: Option<f64>,
    pattern_rank: usize,
    stop: estimator::StopReason,
    sigmas_px: Vec<Vec<f64>>,
    truth_sigmas_px: Vec<Vec<f64>>,
}

pub fn run(args: Args) -> anyhow::Result<()> {
    match args.what {
        What::Estimator(a) => run_estimator(&a),
    }
}

/// Truth widths: geometric from 28 px down to 0.5 px (the spread of the
/// issue), scaled per channel so colours differ.
fn truth_sigmas(gaussians: usize, channel: usize, hi: f64) -> Vec<f64> {
    let scale = [1.0, 0.8, 0.6][channel % 3];
    let lo = 0.5f64;
    (0..gaussians)
        .map(|i| {
            let t = if gaussians == 1 {
                0.5
            } else {
                i as f64 / (gaussians - 1) as f64
            };
            scale * hi * (lo / hi).powf(t)
        })
        .collect()
}

fn to_plane(f: &Field) -> Plane<f32> {
    Plane {
        width: f.width,
        height: f.height,
        data: f.data.clone(),
    }
}

fn rel_rmse(pred: &Plane<f32>, truth: &Field) -> f64 {
    let mut num = 0.0;
    let mut den = 0.0;
    for (&p, &t) in pred.data.iter().zip(&truth.data) {
        num += (f64::from(p) - f64::from(t)).powi(2);
        den += f64::from(t).powi(2);
    }
    (num / den.max(f64::MIN_POSITIVE)).sqrt()
}

/// The 1-minute load average, from /proc (Linux).
fn load_average() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/loadavg").ok()?;
    s.split_whitespace().next()?.parse().ok()
}

/// Resets this process's peak resident memory (Linux: `clear_refs` 5).
fn reset_peak_rss() {
    // Without it (older kernels, other systems) the peak includes the
    // generator's; nothing else depends on it.
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// Peak resident memory of this process, from /proc (Linux).
pub fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Outer iterations (or weight steps) of the held-out fit and any refit
/// together: the last trace point of each stage.
fn stage_total(e: &estimator::Estimate, f: fn(&estimator::TracePoint) -> usize) -> usize {
    [estimator::Stage::HeldOut, estimator::Stage::Final]
        .iter()
        .map(|&s| {
            e.trace
                .iter()
                .filter(|t| t.stage == s)
                .map(f)
                .max()
                .unwrap_or(0)
        })
        .sum()
}

fn check_args(a: &EstimatorArgs) -> anyhow::Result<()> {
    if a.channels != 1 && a.channels != 3 {
        bail!("--channels must be 1 or 3, got {}", a.channels);
    }
    if a.size < 8 {
        bail!("--size must be at least 8, got {}", a.size);
    }
    if a.patterns == 0 || a.patterns > 32 {
        bail!("--patterns must be 1..=32, got {}", a.patterns);
    }
    Ok(())
}

/// How many Gaussians the truth has.
fn truth_gaussians(a: &EstimatorArgs) -> usize {
    if a.truth_gaussians == 0 {
        a.gaussians
    } else {
        a.truth_gaussians
    }
}

/// One synthetic measurement per channel, each its own truth.
fn generate(a: &EstimatorArgs) -> anyhow::Result<Vec<synthetic::Dataset>> {
    let mut datasets = Vec::new();
    for c in 0..a.channels {
        let mut cfg = DatasetConfig::square(
            a.size,
            truth_sigmas(truth_gaussians(a), c, a.sigma_hi),
            Renderer::Fft,
        );
        cfg.materials = MaterialConfig {
            seed: a.seed + c as u64,
            ..cfg.materials
        };
        cfg.irradiance_noise = a.noise;
        cfg.observed_noise = a.noise;
        cfg.noise_seed = 1000 + a.seed + c as u64;
        let ds = synthetic::generate(&cfg).context("generating synthetic data")?;
        datasets.push(ds);
    }
    Ok(datasets)
}

/// The estimator's settings the flags give.
fn estimator_config(a: &EstimatorArgs) -> EstimatorConfig {
    EstimatorConfig {
        gaussians: a.gaussians,
        heldout: if a.heldout == 0 {
            HeldOut::None
        } else {
            HeldOut::Spread(a.heldout)
        },
        target_rel_residual: a.target,
        max_outer_iterations: a.max_outer,
        refit_with_held_out: a.refit_with_held_out,
        priors: Priors {
            ridge: a.ridge,
            spatial: a.spatial_prior,
            across_scales: a.scale_prior,
        },
        ..EstimatorConfig::default()
    }
}

/// The relit error under hw-sim's standard lights (uniform, line, disc),
/// the worst channel's each.
fn relit_errors(
    estimates: &[estimator::Estimate],
    datasets: &[synthetic::Dataset],
    size: usize,
) -> anyhow::Result<[f64; 3]> {
    let lights = synthetic::standard_lights(size, size);
    let mut errs = [0.0f64; 3];
    for (est, ds) in estimates.iter().zip(datasets) {
        let model: ScatteringModel = est.model();
        for (k, (_, light)) in lights.iter().enumerate() {
            let truth = synthetic::relight_truth(&ds.truth, *light, Renderer::Fft)
                .context("relighting the truth")?;
            let pred = estimator::relight(&model, &to_plane(&light.field(size, size)))
                .context("relighting")?;
            // Worst channel.
            errs[k] = errs[k].max(rel_rmse(&pred, &truth));
        }
    }
    Ok(errs)
}

fn print_trace(estimates: &[estimator::Estimate]) {
    for (c, est) in estimates.iter().enumerate() {
        for t in &est.trace {
            println!(
                "ch{c} {:?} it {:3} steps {:4} t {:7.2}s rel {:.3e} σ {:?}",
                t.stage,
                t.iteration,
                t.weight_steps,
                t.seconds,
                t.rel_residual,
                t.sigmas_px
                    .iter()
                    .map(|s| (s * 100.0).round() / 100.0)
                    .collect::<Vec<_>>()
            );
        }
    }
}

/// Seconds of the held-out fits, and until every delivered fit (the refit
/// where there is one, after its held-out fit) reached a relative residual
/// of 1e-3, if all did.
fn stage_seconds(estimates: &[estimator::Estimate]) -> (f64, Option<f64>) {
    let held_out = |e: &estimator::Estimate| {
        e.trace
            .iter()
            .filter(|t| t.stage == estimator::Stage::HeldOut)
            .map(|t| t.seconds)
            .fold(0.0, f64::max)
    };
    let heldout_time: f64 = estimates.iter().map(held_out).sum();
    let to_target = estimates
        .iter()
        .map(|e| {
            let last = e.trace.last()?.stage;
            let before = if last == estimator::Stage::Final {
                held_out(e)
            } else {
                0.0
            };
            e.trace
                .iter()
                .find(|t| t.stage == last && t.rel_residual <= 1e-3)
                .map(|t| before + t.seconds)
        })
        .collect::<Option<Vec<f64>>>()
        .map(|v| v.iter().sum::<f64>());
    (heldout_time, to_target)
}

/// What a timed fit measured, beside the estimates.
struct Timing {
    threads: usize,
    seconds: f64,
    peak_rss: Option<f64>,
    load_average: Option<f64>,
}

fn report(
    a: &EstimatorArgs,
    estimates: &[estimator::Estimate],
    datasets: &[synthetic::Dataset],
    errs: [f64; 3],
    timing: Timing,
) -> Report {
    let worst = |f: fn(&estimator::Estimate) -> f64| estimates.iter().map(f).fold(0.0, f64::max);
    let (heldout_time, to_target) = stage_seconds(estimates);
    Report {
        size: a.size,
        patterns: a.patterns,
        gaussians: a.gaussians,
        truth_gaussians: truth_gaussians(a),
        channels: a.channels,
        noise: a.noise,
        threads: timing.threads,
        seconds: timing.seconds,
        seconds_heldout_fit: heldout_time,
        seconds_to_1e3: to_target,
        iterations: estimates
            .iter()
            .map(|e| stage_total(e, |t| t.iteration))
            .sum(),
        weight_steps: estimates
            .iter()
            .map(|e| stage_total(e, |t| t.weight_steps))
            .sum(),
        rel_residual: worst(|e| e.rel_residual),
        heldout_rel_rmse: estimates
            .iter()
            .map(|e| e.heldout.as_ref().map(|h| h.rel_rmse))
            .collect::<Option<Vec<f64>>>()
            .map(|v| v.into_iter().fold(0.0, f64::max)),
        uniform_rel_rmse: errs[0],
        line_rel_rmse: errs[1],
        disc_rel_rmse: errs[2],
        peak_rss_mib: timing.peak_rss,
        load_average: timing.load_average,
        pattern_rank: estimates.iter().map(|e| e.pattern_rank).max().unwrap_or(0),
        stop: estimates
            .last()
            .map_or(estimator::StopReason::MaxIterations, |e| e.stop),
        sigmas_px: estimates.iter().map(|e| e.sigmas_px.clone()).collect(),
        truth_sigmas_px: datasets.iter().map(|d| d.truth.sigmas.clone()).collect(),
    }
}

fn run_estimator(a: &EstimatorArgs) -> anyhow::Result<()> {
    check_args(a)?;
    let pick: Vec<usize> = (0..a.patterns).map(|k| k * 32 / a.patterns).collect();
    let threads = rayon::current_num_threads();
    println!(
        "synthetic {0}x{0}, {1} patterns, {2} Gaussians ({5} in the truth), {3} channel(s), noise {4}; {threads} threads",
        a.size,
        a.patterns,
        a.gaussians,
        a.channels,
        a.noise,
        truth_gaussians(a)
    );
    let gen_start = Instant::now();
    let datasets = generate(a)?;
    println!("generated in {:.1} s", gen_start.elapsed().as_secs_f64());
    let planes: Vec<Stacks> = datasets
        .iter()
        .map(|d| {
            (
                pick.iter().map(|&i| to_plane(&d.irradiance[i])).collect(),
                pick.iter().map(|&i| to_plane(&d.observed[i])).collect(),
            )
        })
        .collect();
    let inputs: Vec<ChannelData> = planes
        .iter()
        .map(|(e, i)| ChannelData {
            irradiance: e,
            observed: i,
            valid: None,
        })
        .collect();
    let cfg = estimator_config(a);
    let roi = Rect::new(0, 0, a.size, a.size);
    let load_average = load_average();
    // The peak should be the estimation's (inputs resident), not the
    // synthetic generator's: reset the high-water mark first.
    reset_peak_rss();
    let t0 = Instant::now();
    let estimates =
        estimator::estimate_channels(&inputs, roi, &cfg, &mut |_, _| ()).context("estimating")?;
    let seconds = t0.elapsed().as_secs_f64();
    let peak_rss = peak_rss_mib();
    let errs = relit_errors(&estimates, &datasets, a.size)?;
    if a.trace {
        print_trace(&estimates);
    }
    let timing = Timing {
        threads,
        seconds,
        peak_rss,
        load_average,
    };
    let report = report(a, &estimates, &datasets, errs, timing);
    println!(
        "estimated in {:.2} s: rel_residual {:.2e}, held-out {:?}, relit uniform {:.2e} line {:.2e} disc {:.2e}",
        report.seconds,
        report.rel_residual,
        report.heldout_rel_rmse,
        report.uniform_rel_rmse,
        report.line_rel_rmse,
        report.disc_rel_rmse
    );
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}
