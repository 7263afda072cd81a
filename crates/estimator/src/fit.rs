//! The whole estimation of one channel: validation, held-out fit and check,
//! where asked a refit on all patterns (warm-started), evaluation on the ROI.

use super::gaussian::WidthBound;
use super::memory::{pattern_space_peak_bytes, peak_bytes, FitShape};
use super::optimise::{Settings, Solution, Solver, StopReason};
use super::precond::Precond;
use super::prepare::{mask_of, prepare};
use super::relight::predict;
use super::{
    default_sigma_init, fit_rect, validate, ChannelData, Estimate, EstimateError, EstimatorConfig,
    HeldOutCheck, Stage, TracePoint,
};
use rayon::prelude::*;
use scatterscan_types::image::{Plane, Rect};
use std::time::Instant;

/// Weight steps per outer iteration (between two width steps).
const WEIGHT_STEPS: usize = 5;

/// Ridge of the weight step's preconditioner, relative to its mean
/// diagonal: only for the directions neither data nor prior determine.
const PRECOND_RIDGE: f64 = 1e-6;

/// Estimates weights and widths for one channel on `roi` (frame
/// coordinates). See [`EstimatorConfig`] for the settings and
/// `docs/estimator.md` for the method.
pub fn estimate(
    data: &ChannelData,
    roi: Rect,
    cfg: &EstimatorConfig,
) -> Result<Estimate, EstimateError> {
    estimate_observed(data, roi, cfg, &mut |_| ())
}

/// [`estimate`], telling `observe` each point of the trace as it is
/// reached (after each outer iteration of each fit), so a caller can show
/// a fit of minutes while it runs. One call per outer iteration: nothing
/// the fit's time would notice.
pub fn estimate_observed(
    data: &ChannelData,
    roi: Rect,
    cfg: &EstimatorConfig,
    observe: &mut dyn FnMut(&TracePoint),
) -> Result<Estimate, EstimateError> {
    validate(data, roi, cfg)?;
    let _span = estimate_span(data, roi, cfg).entered();
    let nl = data.irradiance.len();
    let held = cfg.heldout.indices(nl);
    let first = (!held.is_empty()).then(|| {
        let used: Vec<usize> = (0..nl).filter(|i| !held.contains(i)).collect();
        held_out_fit(data, &used, nl, roi, cfg, observe)
    });
    deliver(data, roi, cfg, first.transpose()?, observe)
}

/// The fit without the held-out patterns ([`EstimatorConfig::heldout`]),
/// made before those patterns exist: the estimate itself, or the start of
/// a refit ([`EstimatorConfig::refit_with_held_out`]). A scan that captures
/// them last fits the rest while it captures them, and [`finish_estimate`]
/// then does what is left once they arrive.
/// `fit_held_out` and then `finish_estimate` give what [`estimate_observed`]
/// gives on the same data, bit for bit.
pub struct HeldOutFit {
    /// The whole pattern list's length, held-out patterns included.
    patterns: usize,
    roi: Rect,
    cfg: EstimatorConfig,
    bound: WidthBound,
    /// Weights in camera units (fit region), widths and preconditioner
    /// where the fit ended: the estimate, or the refit's start.
    w: Vec<f32>,
    sigmas: Vec<f64>,
    precond: Precond<f32>,
    done: Done,
    trace: Vec<TracePoint>,
    /// [`HeldOutCheck::fit_rel_residual`] where a refit follows, computed
    /// with the patterns it is of. Without a refit the evaluation of every
    /// pattern after the last frame gives it.
    fit_rel_residual: Option<f64>,
}

/// How a fit ended, as the estimate reports it.
#[derive(Clone, Copy, Debug)]
struct Done {
    iterations: usize,
    weight_steps: usize,
    stop: StopReason,
    rank: usize,
}

impl Done {
    fn of(sol: &Solution<f32>, rank: usize) -> Done {
        Done {
            iterations: sol.iterations,
            weight_steps: sol.weight_steps,
            stop: sol.stop,
            rank,
        }
    }
}

/// The fit without the held-out patterns, from `used`: the patterns of a
/// list of `patterns` that [`EstimatorConfig::heldout`] keeps in the fit,
/// in list order. The validity mask is `used.valid` (the held-out images'
/// validity is not known yet).
pub fn fit_held_out(
    used: &ChannelData,
    patterns: usize,
    roi: Rect,
    cfg: &EstimatorConfig,
    observe: &mut dyn FnMut(&TracePoint),
) -> Result<HeldOutFit, EstimateError> {
    let held = cfg.heldout.indices(patterns);
    if let Some(&index) = held.iter().find(|&&i| i >= patterns) {
        return Err(EstimateError::HeldOutIndex {
            index,
            count: patterns,
        });
    }
    if held.is_empty() {
        return Err(EstimateError::Config {
            field: "heldout",
            value: format!("{:?}", cfg.heldout),
            reason: "a held-out fit needs held-out patterns",
        });
    }
    let expected = patterns - held.len();
    if used.irradiance.len() != expected {
        return Err(EstimateError::Count {
            what: "irradiance (patterns not held out)",
            got: used.irradiance.len(),
            expected,
        });
    }
    let without_check = EstimatorConfig {
        heldout: super::HeldOut::None,
        ..cfg.clone()
    };
    validate(used, roi, &without_check)?;
    let _span = estimate_span(used, roi, cfg).entered();
    let all: Vec<usize> = (0..expected).collect();
    held_out_fit(used, &all, patterns, roi, cfg, observe)
}

/// The rest of the estimate `first` began: the held-out check, any refit
/// and the evaluation on all of `data`'s patterns, which must be the list `first`
/// was made for (the held-out patterns now included), with the same `roi`
/// and settings.
pub fn finish_estimate(
    first: HeldOutFit,
    data: &ChannelData,
    roi: Rect,
    cfg: &EstimatorConfig,
    observe: &mut dyn FnMut(&TracePoint),
) -> Result<Estimate, EstimateError> {
    validate(data, roi, cfg)?;
    let nl = data.irradiance.len();
    let mismatch = if first.patterns != nl {
        Some("pattern count")
    } else if first.roi != roi {
        Some("ROI")
    } else if first.cfg != *cfg {
        Some("settings")
    } else {
        None
    };
    if let Some(what) = mismatch {
        return Err(EstimateError::HeldOutFitMismatch { what });
    }
    let _span = estimate_span(data, roi, cfg).entered();
    deliver(data, roi, cfg, Some(first), observe)
}

fn estimate_span(data: &ChannelData, roi: Rect, cfg: &EstimatorConfig) -> tracing::Span {
    let (fw, fh) = (data.irradiance[0].width, data.irradiance[0].height);
    let fit = fit_rect(roi, cfg.margin_px, fw, fh);
    tracing::info_span!("estimate", roi = ?roi, fit = ?fit, gaussians = cfg.gaussians)
}

impl std::fmt::Debug for HeldOutFit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HeldOutFit")
            .field("patterns", &self.patterns)
            .field("roi", &self.roi)
            .field("sigmas", &self.sigmas)
            .field("trace_points", &self.trace.len())
            .finish_non_exhaustive()
    }
}

/// The widths a fit starts from, the surface reflection's zero last.
fn initial_widths(cfg: &EstimatorConfig, roi: Rect) -> Vec<f64> {
    let mut sigma0 = cfg
        .sigma_init_px
        .clone()
        .unwrap_or_else(|| default_sigma_init(cfg, roi));
    if cfg.surface_reflection {
        // The surface reflection is the last kernel, of width zero.
        sigma0.push(0.0);
    }
    sigma0
}

/// The width bound the first fit of an estimate of `roi` on `fit` works
/// under: the smallest grid that holds its starting widths.
pub(crate) fn first_bound(cfg: &EstimatorConfig, roi: Rect, fit: Rect) -> WidthBound {
    let full = WidthBound::full(cfg.sigma_max_px, fit.width, fit.height);
    let sigma0 = initial_widths(cfg, roi);
    WidthBound::first(sigma0[0], full, fit.width, fit.height)
}

/// The fit on the patterns `used` of `data`, which holds `patterns` of the
/// whole list or only those `used` names (validated).
fn held_out_fit(
    data: &ChannelData,
    used: &[usize],
    patterns: usize,
    roi: Rect,
    cfg: &EstimatorConfig,
    observe: &mut dyn FnMut(&TracePoint),
) -> Result<HeldOutFit, EstimateError> {
    let (fw, fh) = (data.irradiance[0].width, data.irradiance[0].height);
    let fit = fit_rect(roi, cfg.margin_px, fw, fh);
    let sigma0 = initial_widths(cfg, roi);
    let full = WidthBound::full(cfg.sigma_max_px, fit.width, fit.height);
    let mut bound = first_bound(cfg, roi, fit);
    let mut trace = Vec::new();
    let _s = tracing::info_span!("heldout_fit", patterns = used.len()).entered();
    let (w, sol, rank) = run_fit_bounded(
        data,
        (used, patterns),
        fit,
        (&mut bound, full),
        cfg,
        Start {
            sigmas: sigma0,
            w: None,
            precond: None,
        },
        Stage::HeldOut,
        (&mut trace, observe),
    )?;
    let fit_rel_residual = cfg.refit_with_held_out.then(|| {
        let mask = mask_of(data, fit);
        let roi_in_fit = Rect::new(roi.x - fit.x, roi.y - fit.y, roi.width, roi.height);
        pooled(&evaluate(data, used, fit, roi_in_fit, &mask, &w, &sol.sigmas).energies)
    });
    Ok(HeldOutFit {
        patterns,
        roi,
        cfg: cfg.clone(),
        fit_rel_residual,
        bound,
        w,
        done: Done::of(&sol, rank),
        sigmas: sol.sigmas,
        precond: sol.precond,
        trace,
    })
}

/// The estimate from `first`, the held-out fit (if any), on all of `data`
/// (validated): its held-out check, then the held-out fit itself or, where
/// [`EstimatorConfig::refit_with_held_out`] asks, a refit on every pattern
/// from where it ended. Without `first`, one fit on every pattern.
fn deliver(
    data: &ChannelData,
    roi: Rect,
    cfg: &EstimatorConfig,
    first: Option<HeldOutFit>,
    observe: &mut dyn FnMut(&TracePoint),
) -> Result<Estimate, EstimateError> {
    let nl = data.irradiance.len();
    let (fw, fh) = (data.irradiance[0].width, data.irradiance[0].height);
    let fit = fit_rect(roi, cfg.margin_px, fw, fh);
    let full = WidthBound::full(cfg.sigma_max_px, fit.width, fit.height);
    let mask = mask_of(data, fit);
    let roi_in_fit = Rect::new(roi.x - fit.x, roi.y - fit.y, roi.width, roi.height);
    let all: Vec<usize> = (0..nl).collect();
    let evaluate_all =
        |w: &[f32], sigmas: &[f64]| evaluate(data, &all, fit, roi_in_fit, &mask, w, sigmas);
    let (mut bound, start, mut trace, heldout) = match first {
        Some(first) if !cfg.refit_with_held_out => {
            let evaluation = evaluate_all(&first.w, &first.sigmas);
            let held = cfg.heldout.indices(nl);
            return Ok(as_estimate(first, evaluation, held).estimate(roi, fit, roi_in_fit, cfg));
        }
        Some(first) => {
            let held = cfg.heldout.indices(nl);
            let per =
                evaluate(data, &held, fit, roi_in_fit, &mask, &first.w, &first.sigmas).energies;
            // Made with these settings (`finish_estimate` checks), so with
            // its own residual.
            let fitted = first.fit_rel_residual.unwrap_or(f64::NAN);
            let check = held_out_check(held, &per, fitted);
            let from = Start {
                sigmas: first.sigmas,
                w: Some(first.w),
                precond: Some(first.precond),
            };
            (first.bound, from, first.trace, Some(check))
        }
        None => {
            let sigmas = initial_widths(cfg, roi);
            let bound = first_bound(cfg, roi, fit);
            let cold = Start {
                sigmas,
                w: None,
                precond: None,
            };
            (bound, cold, Vec::new(), None)
        }
    };
    let _s = tracing::info_span!("final_fit", patterns = nl).entered();
    let (w, sol, rank) = run_fit_bounded(
        data,
        (&all, nl),
        fit,
        (&mut bound, full),
        cfg,
        start,
        Stage::Final,
        (&mut trace, observe),
    )?;
    let delivered = Delivered {
        evaluation: evaluate_all(&w, &sol.sigmas),
        done: Done::of(&sol, rank),
        w,
        sigmas: sol.sigmas,
        heldout,
        trace,
    };
    Ok(delivered.estimate(roi, fit, roi_in_fit, cfg))
}

/// The held-out fit delivered as the estimate: its evaluation on every
/// pattern gives the estimate's residual, the held-out check (the patterns
/// `held`) and the fit's own residual (the others).
fn as_estimate(first: HeldOutFit, evaluation: Evaluation, held: Vec<usize>) -> Delivered {
    let energies = |keep: bool| -> Vec<Energy> {
        let e = &evaluation.energies;
        (0..e.len())
            .filter(|i| held.contains(i) == keep)
            .map(|i| e[i])
            .collect()
    };
    let (unseen, fitted) = (energies(true), energies(false));
    Delivered {
        heldout: Some(held_out_check(held, &unseen, pooled(&fitted))),
        w: first.w,
        sigmas: first.sigmas,
        evaluation,
        trace: first.trace,
        done: first.done,
    }
}

fn held_out_check(indices: Vec<usize>, per: &[Energy], fit_rel_residual: f64) -> HeldOutCheck {
    let check = HeldOutCheck {
        indices,
        rel_rmse: pooled(per),
        per_pattern: per.iter().map(|p| p.rel()).collect(),
        fit_rel_residual,
    };
    tracing::info!(rel_rmse = check.rel_rmse, "held-out check");
    check
}

/// The fit an estimate reports, with its evaluation on every pattern.
struct Delivered {
    w: Vec<f32>,
    sigmas: Vec<f64>,
    evaluation: Evaluation,
    heldout: Option<HeldOutCheck>,
    trace: Vec<TracePoint>,
    done: Done,
}

impl Delivered {
    fn estimate(self, roi: Rect, fit: Rect, roi_in_fit: Rect, cfg: &EstimatorConfig) -> Estimate {
        let per = &self.evaluation.energies;
        let n = fit.width * fit.height;
        let report = |h: usize| {
            let plane = &self.w[h * n..(h + 1) * n];
            Plane::from_fn(roi.width, roi.height, |x, y| {
                plane[(y + roi_in_fit.y) * fit.width + x + roi_in_fit.x]
            })
        };
        Estimate {
            roi,
            fit_rect: fit,
            sigmas_px: self.sigmas[..cfg.gaussians].to_vec(),
            weights: (0..cfg.gaussians).map(report).collect(),
            surface: cfg.surface_reflection.then(|| report(cfg.gaussians)),
            rel_residual: pooled(per),
            per_pattern_rel_residual: per.iter().map(|p| p.rel()).collect(),
            residual: self.evaluation.residual_map(),
            heldout: self.heldout,
            trace: self.trace,
            iterations: self.done.iterations,
            weight_steps: self.done.weight_steps,
            stop: self.done.stop,
            pattern_rank: self.done.rank,
        }
    }
}

/// Estimates every channel independently (its own weights and widths),
/// one after the other, telling `observe` each channel's trace points as
/// [`estimate_observed`] does, with the channel's index.
pub fn estimate_channels(
    channels: &[ChannelData],
    roi: Rect,
    cfg: &EstimatorConfig,
    observe: &mut dyn FnMut(usize, &TracePoint),
) -> Result<Vec<Estimate>, EstimateError> {
    per_channel(channels.iter(), |channel, data| {
        estimate_observed(data, roi, cfg, &mut |p| observe(channel, p))
    })
}

/// [`fit_held_out`] for every channel, `used[c]` holding channel `c`'s
/// patterns not held out.
pub fn fit_held_out_channels(
    used: &[ChannelData],
    patterns: usize,
    roi: Rect,
    cfg: &EstimatorConfig,
    observe: &mut dyn FnMut(usize, &TracePoint),
) -> Result<Vec<HeldOutFit>, EstimateError> {
    per_channel(used.iter(), |channel, data| {
        fit_held_out(data, patterns, roi, cfg, &mut |p| observe(channel, p))
    })
}

/// [`finish_estimate`] for every channel of [`fit_held_out_channels`].
pub fn finish_channels(
    first: Vec<HeldOutFit>,
    channels: &[ChannelData],
    roi: Rect,
    cfg: &EstimatorConfig,
    observe: &mut dyn FnMut(usize, &TracePoint),
) -> Result<Vec<Estimate>, EstimateError> {
    if first.len() != channels.len() {
        return Err(EstimateError::Count {
            what: "held-out fits (one per channel)",
            got: first.len(),
            expected: channels.len(),
        });
    }
    per_channel(first.into_iter().zip(channels), |channel, (f, data)| {
        finish_estimate(f, data, roi, cfg, &mut |p| observe(channel, p))
    })
}

/// `run` on each item in turn, in its channel's span, naming the channel
/// in an error.
fn per_channel<I: Iterator, T>(
    items: I,
    mut run: impl FnMut(usize, I::Item) -> Result<T, EstimateError>,
) -> Result<Vec<T>, EstimateError> {
    items
        .enumerate()
        .map(|(channel, item)| {
            let _s = tracing::info_span!("channel", channel).entered();
            run(channel, item).map_err(|e| EstimateError::Channel {
                channel,
                source: Box::new(e),
            })
        })
        .collect()
}

/// Where a fit's trace points go: the estimate's trace, and the caller's
/// observer as each is reached.
type Trace<'a> = (&'a mut Vec<TracePoint>, &'a mut dyn FnMut(&TracePoint));

/// Where a fit starts: widths, and optionally weights (camera units, fit
/// region) and a preconditioner from an earlier fit of the same region.
struct Start {
    sigmas: Vec<f64>,
    w: Option<Vec<f32>>,
    precond: Option<Precond<f32>>,
}

/// [`run_fit`] under `bound`. If the widest width ends pressed against it
/// (below the full bound), the fit is run again from the same start under
/// the full bound, which then holds for later fits too: continuing from the
/// pressed state instead stalls at once (its weights have adapted to the
/// bound and the width step's curvature memory is gone), so the rare fit
/// that needs the larger grid pays for both.
#[allow(clippy::too_many_arguments)]
fn run_fit_bounded(
    data: &ChannelData,
    used: (&[usize], usize),
    fit: Rect,
    (bound, full): (&mut WidthBound, WidthBound),
    cfg: &EstimatorConfig,
    from: Start,
    stage: Stage,
    trace: Trace<'_>,
) -> Result<(Vec<f32>, Solution<f32>, usize), EstimateError> {
    let (trace, observe) = trace;
    if *bound == full {
        return run_fit(data, used, fit, full, cfg, from, stage, (trace, observe));
    }
    let again = Start {
        sigmas: from.sigmas.clone(),
        w: from.w.clone(),
        precond: None,
    };
    let (w, sol, rank) = run_fit(
        data,
        used,
        fit,
        *bound,
        cfg,
        from,
        stage,
        (trace, &mut *observe),
    )?;
    if !bound.presses(sol.sigmas[0]) {
        return Ok((w, sol, rank));
    }
    tracing::info!(
        bound_px = bound.sigma_max,
        "the widest width reached the first grid's bound: fitting again under the full bound"
    );
    *bound = full;
    let (w, mut full_fit, rank) =
        run_fit(data, used, fit, full, cfg, again, stage, (trace, observe))?;
    full_fit.iterations += sol.iterations;
    full_fit.weight_steps += sol.weight_steps;
    Ok((w, full_fit, rank))
}

/// Fails with [`EstimateError::Memory`] where an estimate with `cfg` on
/// `fit` with `patterns` under `bound` would need more than
/// `cfg.memory_limit_bytes`: before the compression (`rank` unknown) its
/// pattern-space analysis, after it the whole estimate's peak.
fn afford(
    cfg: &EstimatorConfig,
    (fit, bound): (Rect, WidthBound),
    patterns: usize,
    rank: Option<usize>,
) -> Result<(), EstimateError> {
    let Some(limit) = cfg.memory_limit_bytes else {
        return Ok(());
    };
    let shape = FitShape::under(cfg, bound, fit, patterns, rank.unwrap_or(patterns));
    let needed = match rank {
        Some(_) => peak_bytes(&shape),
        None => pattern_space_peak_bytes(&shape),
    };
    if needed > limit {
        return Err(EstimateError::Memory {
            fit,
            patterns,
            directions: rank,
            needed_bytes: needed,
            limit_bytes: limit,
        });
    }
    Ok(())
}

/// One fit on the patterns `used.0` of an estimate of `used.1` patterns;
/// returns weights in camera units (fit region, `NG` planes), the solver's
/// solution and the pattern rank.
#[allow(clippy::too_many_arguments)]
fn run_fit(
    data: &ChannelData,
    (used, patterns): (&[usize], usize),
    fit: Rect,
    bound: WidthBound,
    cfg: &EstimatorConfig,
    from: Start,
    stage: Stage,
    (trace, observe): Trace<'_>,
) -> Result<(Vec<f32>, Solution<f32>, usize), EstimateError> {
    let start = Instant::now();
    // The whole estimate's need, from the first fit on: a refusal after a
    // held-out fit of minutes would waste them.
    afford(cfg, (fit, bound), patterns, None)?;
    let prep = prepare::<f32>(
        data,
        used,
        fit,
        super::kernel_count(cfg),
        bound,
        cfg.rank_tolerance,
        cfg.noise_floor_factor,
        |rank| afford(cfg, (fit, bound), patterns, Some(rank)),
    )?;
    let settings = Settings {
        sigma_min: cfg.sigma_min_px,
        sigma_max: bound.sigma_max,
        min_ratio: cfg.min_sigma_ratio,
        target_rel_residual: cfg.target_rel_residual,
        min_progress: cfg.min_progress,
        max_outer: cfg.max_outer_iterations,
        foresee_stall: cfg.foresee_stall,
        weight_steps: WEIGHT_STEPS,
        precond_ridge: PRECOND_RIDGE,
        prior: super::prior::Prior {
            ridge: cfg.priors.ridge,
            spatial: cfg.priors.spatial,
            across: cfg.priors.across_scales,
        },
        target_energy: prep.target_energy,
        dropped_energy: prep.dropped_energy,
        fixed_widths: usize::from(cfg.surface_reflection),
    };
    let scale = prep.weight_scale as f32;
    let w0 = from.w.map(|w| w.into_iter().map(|v| v / scale).collect());
    let solver = Solver::new(&prep.problem, settings, &from.sigmas, w0, from.precond);
    let sol = solver.run(start, |p| {
        tracing::debug!(
            ?stage,
            iteration = p.iteration,
            rel_residual = p.rel_residual,
            seconds = p.seconds,
            "fit progress"
        );
        let point = TracePoint {
            stage,
            iteration: p.iteration,
            weight_steps: p.weight_steps,
            objective: p.objective,
            rel_residual: p.rel_residual,
            sigmas_px: p.sigmas[..cfg.gaussians].to_vec(),
            seconds: p.seconds,
        };
        observe(&point);
        trace.push(point);
    });
    let w = sol.w.iter().map(|&v| v * scale).collect();
    Ok((w, sol, prep.rank))
}

/// Residual and target energy of one pattern over the ROI's valid pixels.
#[derive(Clone, Copy, Debug)]
struct Energy {
    residual: f64,
    target: f64,
}

impl Energy {
    fn rel(&self) -> f64 {
        (self.residual / self.target.max(f64::MIN_POSITIVE)).sqrt()
    }
}

fn pooled(v: &[Energy]) -> f64 {
    let r: f64 = v.iter().map(|e| e.residual).sum();
    let t: f64 = v.iter().map(|e| e.target).sum();
    (r / t.max(f64::MIN_POSITIVE)).sqrt()
}

/// How a fit predicts some patterns on the ROI's valid pixels.
struct Evaluation {
    /// Per pattern.
    energies: Vec<Energy>,
    /// Per ROI pixel (row-major), `Σ D²` over the patterns; `None` where
    /// the pixel is invalid.
    pixel_residual: Vec<Option<f64>>,
    roi: Rect,
}

impl Evaluation {
    /// [`Estimate::residual`]: each pixel's RMS residual over the RMS
    /// observation (both over the patterns; the latter over the valid
    /// pixels too).
    fn residual_map(&self) -> Plane<f32> {
        let target: f64 = self.energies.iter().map(|e| e.target).sum();
        let valid = self.pixel_residual.iter().flatten().count();
        let mean_target = (target / valid.max(1) as f64).max(f64::MIN_POSITIVE);
        let data = self
            .pixel_residual
            .iter()
            .map(|r| r.map_or(f32::NAN, |r| (r / mean_target).sqrt() as f32))
            .collect();
        Plane {
            width: self.roi.width,
            height: self.roi.height,
            data,
        }
    }
}

/// Predicts the patterns `which` with weights `w` (camera units, fit
/// region) and compares with the observations on the ROI.
fn evaluate(
    data: &ChannelData,
    which: &[usize],
    fit: Rect,
    roi: Rect,
    mask: &[f64],
    w: &[f32],
    sigmas: &[f64],
) -> Evaluation {
    let crop = |p: &Plane<f32>| -> Vec<f32> {
        let mut out = Vec::with_capacity(fit.width * fit.height);
        for y in fit.y..fit.y + fit.height {
            out.extend_from_slice(&p.data[y * p.width + fit.x..y * p.width + fit.x + fit.width]);
        }
        out
    };
    let lights: Vec<Vec<f32>> = which
        .par_iter()
        .map(|&l| crop(&data.irradiance[l]))
        .collect();
    let pred = predict(w, fit.width, fit.height, sigmas, &lights);
    drop(lights);
    // Region pixel `i` of pattern `which[k]`: its observation and the
    // squared residual there.
    let observed = |k: usize, i: usize| {
        let o = &data.observed[which[k]];
        let (x, y) = (fit.x + i % fit.width, fit.y + i / fit.width);
        f64::from(o.data[y * o.width + x])
    };
    let squared = |k: usize, i: usize| (f64::from(pred[k][i]) - observed(k, i)).powi(2);
    let roi_pixels = move |i: usize| (roi.y + i / roi.width) * fit.width + roi.x + i % roi.width;
    // Each sum adds its terms in the order of one pass over patterns and
    // pixels (patterns outer, pixels row by row): the same bits whatever
    // the threads.
    let energies = (0..which.len())
        .into_par_iter()
        .map(|k| {
            let mut e = Energy {
                residual: 0.0,
                target: 0.0,
            };
            for i in (0..roi.width * roi.height).map(roi_pixels) {
                if mask[i] > 0.0 {
                    let o = observed(k, i);
                    e.residual += squared(k, i);
                    e.target += o * o;
                }
            }
            e
        })
        .collect();
    let pixel_residual = (0..roi.width * roi.height)
        .into_par_iter()
        .map(|j| {
            let i = roi_pixels(j);
            (mask[i] > 0.0).then(|| (0..which.len()).fold(0.0, |r, k| r + squared(k, i)))
        })
        .collect();
    Evaluation {
        energies,
        pixel_residual,
        roi,
    }
}
