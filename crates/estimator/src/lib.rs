//! Estimation of heterogeneous subsurface scattering with separable
//! Gaussian kernels (method.md §§2-3): from irradiance images `Ê_l`
//! (reference plate / albedo) and subsurface images `I_l` (separated global
//! light) under the same patterns, per-pixel weights `W_h ≥ 0` and shared
//! widths `σ_1 > … > σ_NG`.
//!
//! Pure math: no I/O, no async. The method, its discretisation and its
//! figures are in `docs/estimator.md`.
//!
//! - [`estimate`] / [`estimate_channels`]: the whole fit, with held-out
//!   check, margin and validity mask; [`estimate_observed`] and
//!   `estimate_channels` tell an observer each trace point as it is reached.
//! - [`fit_held_out`] then [`finish_estimate`] (and their `_channels`
//!   forms): the same estimate in two halves, the first before the
//!   held-out patterns exist (a scan fits while it captures them).
//! - [`relight`]: predict the subsurface image under any light; [`relight_as`]
//!   the total appearance too (surface reflection included).
//! - [`sss`]: LinSSS `.sss` export and import.
//! - [`objective`]: the objective and its analytic gradients, generic over
//!   `f32`/`f64`, for checking and for callers that want their own solver.

mod conv;
mod direct;
mod fit;
pub mod gaussian;
mod linalg;
pub mod memory;
mod model;
pub mod objective;
mod optimise;
mod precond;
mod prepare;
mod prior;
pub mod real;
pub mod relight;
pub mod sss;

pub use fit::{
    estimate, estimate_channels, estimate_observed, finish_channels, finish_estimate, fit_held_out,
    fit_held_out_channels, HeldOutFit,
};
pub use optimise::StopReason;
pub use prepare::pattern_rank;
pub use relight::{relight, relight_as, relight_planes, Appearance, ScatteringModel};

use rayon::prelude::*;
use scatterscan_types::image::{Plane, Rect};
use serde::{Deserialize, Serialize};

/// One colour channel's measurement. All planes are full camera frames of
/// the same size; the fit uses the ROI (plus margin) of each.
#[derive(Clone, Copy, Debug)]
pub struct ChannelData<'a> {
    /// `Ê_l`: irradiance per estimation pattern (reference plate HDR divided
    /// by the plate albedo). Any global constant is absorbed by the weights.
    pub irradiance: &'a [Plane<f32>],
    /// `I_l`: the subsurface (global) image under the same pattern.
    pub observed: &'a [Plane<f32>],
    /// Pixels that count (`true`); saturated, unlit or flagged pixels are
    /// `false`. `None`: all pixels count.
    pub valid: Option<&'a Plane<bool>>,
}

/// Which patterns the held-out check leaves out of its first fit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HeldOut {
    /// No check: one fit on all patterns.
    None,
    /// `n` patterns spread evenly over the list: indices
    /// `⌊(k + ½)·NL/n⌋`, `k = 0..n`.
    Spread(usize),
    /// These pattern indices.
    Indices(Vec<usize>),
}

impl HeldOut {
    /// The held-out indices for `count` patterns (sorted, unique).
    pub fn indices(&self, count: usize) -> Vec<usize> {
        let mut v = match self {
            HeldOut::None => vec![],
            HeldOut::Spread(n) => {
                let n = (*n).min(count);
                (0..n).map(|k| ((2 * k + 1) * count) / (2 * n)).collect()
            }
            HeldOut::Indices(v) => v.clone(),
        };
        v.sort_unstable();
        v.dedup();
        v
    }
}

/// Quadratic priors on the weights. They trade a slightly higher data
/// residual for a well-posed problem and profiles that extrapolate better
/// to lights the patterns do not probe (see `docs/estimator.md`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Priors {
    /// Weight of `‖W‖²`, relative to the data term's mean curvature per
    /// weight. The patterns leave directions of `W` undetermined; this small
    /// ridge picks the smallest weights among equally good fits, keeps
    /// them away from zero and makes the solve well conditioned.
    pub ridge: f64,
    /// Weight of `Σ_h ‖∇W_h‖²` (spatial smoothness), relative like `ridge`.
    pub spatial: f64,
    /// Weight of `Σ_h ‖W_h - W_{h+1}‖²` (smooth profiles across scales).
    pub across_scales: f64,
}

impl Default for Priors {
    fn default() -> Self {
        Priors {
            ridge: 1e-3,
            spatial: 1e-2,
            across_scales: 0.0,
        }
    }
}

/// Settings of one estimation. Defaults suit a 256x256 ROI of the paper's
/// protocol (32 patterns, 8 Gaussians).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct EstimatorConfig {
    /// Number of Gaussians `NG`.
    pub gaussians: usize,
    /// Bounds on every width, in pixels.
    pub sigma_min_px: f64,
    pub sigma_max_px: f64,
    /// Consecutive widths keep `σ_h ≥ min_sigma_ratio · σ_{h+1}`: strictly
    /// descending, never merging.
    pub min_sigma_ratio: f64,
    /// Starting widths (descending, in bounds); `None`: geometric from
    /// `0.6` px to a quarter of the ROI's smaller side (at most
    /// `sigma_max_px / 2`).
    pub sigma_init_px: Option<Vec<f64>>,
    /// Pixels fitted around the ROI (clipped to the frame): irradiance and
    /// observations there are used, weights there are estimated and not
    /// reported. Removes the border bias from light scattering in from
    /// outside the ROI.
    pub margin_px: usize,
    pub heldout: HeldOut,
    /// After the held-out check, fit again on every pattern, the held-out
    /// ones included, from where the held-out fit ended (the paper fits
    /// every pattern). Off, the estimate is the held-out fit itself: the
    /// held-out check then measures the delivered estimate on patterns it
    /// never saw, and the estimate takes about a third less time. The
    /// refit helps a fit of few patterns (the benchmark's 32: relit errors
    /// 1-2 % lower on average) and not the joint fit of a scan's 128
    /// products (disc 3 % higher with it), which the engine therefore runs
    /// without it (`docs/estimator.md`, "Held-out check").
    pub refit_with_held_out: bool,
    /// Stop when the relative residual of the fit falls to this.
    pub target_rel_residual: f64,
    /// Stop when one outer iteration lowers the data misfit `½ Σ D²` by
    /// less than this fraction (with noisy data the residual levels off at
    /// the noise and the target is never reached).
    pub min_progress: f64,
    /// Cap on outer iterations (each: a few weight steps and a width step).
    pub max_outer_iterations: usize,
    /// End the unconstrained phase one outer iteration early when the gain
    /// of that iteration, extrapolated from the last two (`gain² / last`),
    /// would be under `min_progress`. On the joint fit of a scan's 128
    /// products it saves a sixth of the fit and moves the relit errors both
    /// ways, so the engine turns it on there. On the benchmark's 32
    /// patterns the iteration it skips lowers the relit errors by 1-5 % on
    /// two seeds of three, so it is off by default (`docs/estimator.md`,
    /// "Optimiser").
    pub foresee_stall: bool,
    /// Pattern-space directions whose irradiance singular value is below
    /// this fraction of the largest are dropped (they carry no light; see
    /// `docs/estimator.md`, compression).
    pub rank_tolerance: f64,
    /// Pattern-space directions whose irradiance singular value is below
    /// this multiple of the noise floor (estimated from the smallest
    /// quarter of the spectrum) are dropped as noise; 0 keeps them. At 12
    /// a kept direction's irradiance is at most 8 % noise (in amplitude);
    /// on the simulated rig the protocol's directions stand 24x and more
    /// above the floor, the projector gamma's faint harmonics 4-10x (see
    /// `docs/estimator.md`, "Pattern space").
    pub noise_floor_factor: f64,
    pub priors: Priors,
    /// Fit a surface reflectance `ρ ≥ 0` beside the Gaussians: a kernel of
    /// zero width, `ρ ⊙ Ê_l`, regularised like the weights. For total
    /// images (surface plus subsurface light), where no separation step
    /// removed the surface reflection (`docs/estimator.md`, "Total
    /// images"). Keep `sigma_min_px` well above zero then, or the
    /// narrowest Gaussian and `ρ` cannot be told apart.
    pub surface_reflection: bool,
    /// The most heap bytes one channel's estimate may allocate: an
    /// estimate whose predicted peak ([`memory::peak_bytes`]) is higher
    /// fails with [`EstimateError::Memory`] before its big buffers are
    /// allocated, instead of running the process out of memory. `None`: no
    /// limit.
    pub memory_limit_bytes: Option<u64>,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        EstimatorConfig {
            gaussians: 8,
            sigma_min_px: 0.3,
            sigma_max_px: 64.0,
            min_sigma_ratio: 1.05,
            sigma_init_px: None,
            margin_px: 0,
            heldout: HeldOut::Spread(4),
            refit_with_held_out: true,
            target_rel_residual: 2e-4,
            min_progress: 1e-2,
            max_outer_iterations: 60,
            foresee_stall: false,
            rank_tolerance: 1e-5,
            noise_floor_factor: 12.0,
            priors: Priors::default(),
            surface_reflection: false,
            memory_limit_bytes: None,
        }
    }
}

/// Which fit a trace point belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// The fit without the held-out patterns.
    HeldOut,
    /// The refit on all patterns ([`EstimatorConfig::refit_with_held_out`]).
    Final,
}

/// One point of the convergence trace (after each outer iteration).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TracePoint {
    pub stage: Stage,
    /// Outer iteration within the stage (0: the initial guess).
    pub iteration: usize,
    /// Weight steps so far within the stage.
    pub weight_steps: usize,
    /// `½ Σ D²` in the fit's scaled units.
    pub objective: f64,
    /// `sqrt(Σ D² / Σ I²)` over the fit region's valid pixels.
    pub rel_residual: f64,
    pub sigmas_px: Vec<f64>,
    /// Wall time since the stage started (not part of the deterministic
    /// output).
    pub seconds: f64,
}

/// The held-out check: prediction error on patterns left out of a fit.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HeldOutCheck {
    pub indices: Vec<usize>,
    /// `sqrt(Σ D² / Σ I²)` over the held-out patterns (ROI, valid pixels).
    pub rel_rmse: f64,
    /// The same per held-out pattern.
    pub per_pattern: Vec<f64>,
    /// The held-out fit's own relative residual on the patterns it used:
    /// over the estimate's validity mask where that fit is the estimate,
    /// over its own (made without the held-out images) before a refit.
    pub fit_rel_residual: f64,
}

/// The result for one channel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    /// The ROI in frame coordinates; `weights` cover exactly this.
    pub roi: Rect,
    /// The region actually fitted (ROI plus margin, clipped to the frame).
    pub fit_rect: Rect,
    /// Widths in pixels, descending.
    pub sigmas_px: Vec<f64>,
    /// One weight map per width, ROI-sized.
    pub weights: Vec<Plane<f32>>,
    /// The surface reflectance `ρ`, ROI-sized, when it was fitted
    /// ([`EstimatorConfig::surface_reflection`]).
    pub surface: Option<Plane<f32>>,
    /// `sqrt(Σ D² / Σ I²)` of the estimate, all patterns, ROI valid pixels.
    pub rel_residual: f64,
    /// The same per input pattern (index as given).
    pub per_pattern_rel_residual: Vec<f64>,
    /// Where the estimate misses, ROI-sized: per pixel, the RMS over all
    /// patterns of the residual `D`, relative to the RMS observation over
    /// all patterns and the ROI's valid pixels, so the map's RMS over those
    /// pixels is `rel_residual`. NaN where a pixel is invalid.
    pub residual: Plane<f32>,
    pub heldout: Option<HeldOutCheck>,
    pub trace: Vec<TracePoint>,
    /// Outer iterations and weight steps of the fit delivered (the refit
    /// where there is one, else the held-out fit or the only fit).
    pub iterations: usize,
    pub weight_steps: usize,
    pub stop: StopReason,
    /// Dimension of the pattern space the delivered fit worked in.
    pub pattern_rank: usize,
}

impl Estimate {
    /// The estimate as a model that can be relit.
    pub fn model(&self) -> ScatteringModel {
        ScatteringModel {
            sigmas_px: self.sigmas_px.clone(),
            weights: self.weights.clone(),
            surface: self.surface.clone(),
        }
    }
}

/// Why an estimation could not run. Messages name the offending input.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EstimateError {
    #[error("{what}: {got} images given, expected {expected}")]
    Count {
        what: &'static str,
        got: usize,
        expected: usize,
    },
    #[error("{what} {index} is {got_w}x{got_h}, expected {want_w}x{want_h} like the first irradiance image")]
    Size {
        what: &'static str,
        index: usize,
        got_w: usize,
        got_h: usize,
        want_w: usize,
        want_h: usize,
    },
    #[error("{what} {index} has a non-finite sample ({value}) at pixel ({x}, {y})")]
    NonFinite {
        what: &'static str,
        index: usize,
        x: usize,
        y: usize,
        value: f32,
    },
    #[error("irradiance image {index} is zero everywhere in the fit region {rect:?}: no light was measured")]
    ZeroIrradiance { index: usize, rect: Rect },
    #[error("{got} patterns left for the fit, at least {needed} needed ({gaussians} Gaussians; held out: {heldout})")]
    TooFewPatterns {
        got: usize,
        needed: usize,
        gaussians: usize,
        heldout: usize,
    },
    #[error("held-out pattern index {index} is out of range (0..{count})")]
    HeldOutIndex { index: usize, count: usize },
    #[error("the number of Gaussians must be at least 1 (got 0)")]
    NoGaussians,
    #[error("ROI {roi:?} is empty or outside the {width}x{height} frame")]
    RoiOutside {
        roi: Rect,
        width: usize,
        height: usize,
    },
    #[error("no valid pixel in the fit region {rect:?}")]
    NoValidPixels { rect: Rect },
    #[error("config {field} = {value}: {reason}")]
    Config {
        field: &'static str,
        value: String,
        reason: &'static str,
    },
    #[error("the held-out fit was made for another {what} than the estimate it is to finish")]
    HeldOutFitMismatch { what: &'static str },
    #[error(
        "the fit of region {fit:?} ({}) needs about {} of memory, over the limit of {}; \
         fit a smaller region",
        directions_phrase(*patterns, *directions),
        gib(*needed_bytes),
        gib(*limit_bytes)
    )]
    Memory {
        /// The fit region (ROI plus margin).
        fit: Rect,
        patterns: usize,
        /// Pattern directions kept; `None` before the compression (the
        /// bytes are then those it needs to find them).
        directions: Option<usize>,
        needed_bytes: u64,
        limit_bytes: u64,
    },
    #[error("channel {channel}: {source}")]
    Channel {
        channel: usize,
        #[source]
        source: Box<EstimateError>,
    },
}

/// Bytes in GiB, for messages.
fn gib(bytes: u64) -> String {
    format!("{:.2} GiB", bytes as f64 / f64::from(1u32 << 30))
}

fn directions_phrase(patterns: usize, directions: Option<usize>) -> String {
    match directions {
        Some(d) => format!("{patterns} patterns, {d} pattern directions kept"),
        None => format!("{patterns} patterns, before their compression"),
    }
}

/// Validated view of a channel's input.
pub(crate) fn validate(
    data: &ChannelData,
    roi: Rect,
    cfg: &EstimatorConfig,
) -> Result<(), EstimateError> {
    validate_config(cfg)?;
    let nl = data.irradiance.len();
    if data.observed.len() != nl {
        return Err(EstimateError::Count {
            what: "observed",
            got: data.observed.len(),
            expected: nl,
        });
    }
    let Some(first) = data.irradiance.first() else {
        return Err(EstimateError::TooFewPatterns {
            got: 0,
            needed: min_patterns(kernel_count(cfg)),
            gaussians: cfg.gaussians,
            heldout: 0,
        });
    };
    let (fw, fh) = (first.width, first.height);
    let check = |what: &'static str, index: usize, w: usize, h: usize, len: usize| {
        if w != fw || h != fh || len != w * h {
            Err(EstimateError::Size {
                what,
                index,
                got_w: w,
                got_h: h,
                want_w: fw,
                want_h: fh,
            })
        } else {
            Ok(())
        }
    };
    for (i, p) in data.irradiance.iter().enumerate() {
        check("irradiance", i, p.width, p.height, p.data.len())?;
    }
    for (i, p) in data.observed.iter().enumerate() {
        check("observed", i, p.width, p.height, p.data.len())?;
    }
    if let Some(m) = data.valid {
        check("validity mask", 0, m.width, m.height, m.data.len())?;
    }
    if !roi.fits_in(fw, fh) {
        return Err(EstimateError::RoiOutside {
            roi,
            width: fw,
            height: fh,
        });
    }
    for &i in &cfg.heldout.indices(nl) {
        if i >= nl {
            return Err(EstimateError::HeldOutIndex {
                index: i,
                count: nl,
            });
        }
    }
    let held = cfg.heldout.indices(nl).len();
    let needed = min_patterns(kernel_count(cfg));
    if nl < needed || nl - held < needed {
        return Err(EstimateError::TooFewPatterns {
            got: nl - held.min(nl),
            needed,
            gaussians: cfg.gaussians,
            heldout: held,
        });
    }
    check_samples(data, fit_rect(roi, cfg.margin_px, fw, fh))
}

/// Every sample the fit of region `fit` reads is finite, every irradiance
/// image has light there, and some pixel there is valid.
fn check_samples(data: &ChannelData, fit: Rect) -> Result<(), EstimateError> {
    let valid = |x: usize, y: usize| data.valid.is_none_or(|m| m.get(x, y));
    let pixels =
        (fit.y..fit.y + fit.height).flat_map(|y| (fit.x..fit.x + fit.width).map(move |x| (x, y)));
    // Planes are checked in parallel (a serial pass over the 128 planes was
    // a twentieth of what is left after the last frame); the error is the
    // first in plane order, as a serial pass would report.
    for (what, stack) in [("irradiance", data.irradiance), ("observed", data.observed)] {
        let bad = stack.par_iter().enumerate().find_map_first(|(index, p)| {
            // Irradiance enters the model at every pixel (light spreads from
            // masked pixels too); observations only where valid.
            pixels
                .clone()
                .map(|(x, y)| (x, y, p.get(x, y)))
                .find(|&(x, y, v)| !v.is_finite() && (what == "irradiance" || valid(x, y)))
                .map(|(x, y, value)| EstimateError::NonFinite {
                    what,
                    index,
                    x,
                    y,
                    value,
                })
        });
        if let Some(e) = bad {
            return Err(e);
        }
    }
    let dark = data
        .irradiance
        .par_iter()
        .position_first(|p| !pixels.clone().any(|(x, y)| p.get(x, y) != 0.0));
    if let Some(index) = dark {
        return Err(EstimateError::ZeroIrradiance { index, rect: fit });
    }
    if !pixels.clone().any(|(x, y)| valid(x, y)) {
        return Err(EstimateError::NoValidPixels { rect: fit });
    }
    Ok(())
}

/// Kernels the fit has per pixel: the Gaussians, and the surface
/// reflection's zero-width one when it is fitted.
pub(crate) fn kernel_count(cfg: &EstimatorConfig) -> usize {
    cfg.gaussians + usize::from(cfg.surface_reflection)
}

/// The fewest patterns a fit accepts: as many as Gaussians (each pixel has
/// `NG` unknowns) and at least two (weights and widths).
pub fn min_patterns(gaussians: usize) -> usize {
    gaussians.max(2)
}

fn config_err(
    field: &'static str,
    value: impl std::fmt::Debug,
    reason: &'static str,
) -> EstimateError {
    EstimateError::Config {
        field,
        value: format!("{value:?}"),
        reason,
    }
}

fn validate_config(cfg: &EstimatorConfig) -> Result<(), EstimateError> {
    if cfg.gaussians == 0 {
        return Err(EstimateError::NoGaussians);
    }
    if cfg.gaussians > linalg::NNLS_MAX {
        return Err(config_err(
            "gaussians",
            cfg.gaussians,
            "at most 32 Gaussians are supported",
        ));
    }
    validate_widths(cfg)?;
    for (field, v) in [
        ("target_rel_residual", cfg.target_rel_residual),
        ("min_progress", cfg.min_progress),
        ("rank_tolerance", cfg.rank_tolerance),
        ("noise_floor_factor", cfg.noise_floor_factor),
        ("priors.ridge", cfg.priors.ridge),
        ("priors.spatial", cfg.priors.spatial),
        ("priors.across_scales", cfg.priors.across_scales),
    ] {
        if !(v.is_finite() && v >= 0.0) {
            return Err(config_err(field, v, "must be finite and >= 0"));
        }
    }
    if cfg.surface_reflection && cfg.priors.across_scales != 0.0 {
        return Err(config_err(
            "priors.across_scales",
            cfg.priors.across_scales,
            "links neighbouring Gaussians only; it cannot be combined with surface_reflection",
        ));
    }
    if cfg.rank_tolerance >= 1.0 {
        return Err(config_err(
            "rank_tolerance",
            cfg.rank_tolerance,
            "must be < 1",
        ));
    }
    Ok(())
}

/// The bounds, spacing and starting values of the Gaussians' widths.
fn validate_widths(cfg: &EstimatorConfig) -> Result<(), EstimateError> {
    if !(cfg.sigma_min_px.is_finite() && cfg.sigma_min_px > 0.0) {
        return Err(config_err(
            "sigma_min_px",
            cfg.sigma_min_px,
            "must be finite and > 0",
        ));
    }
    if !(cfg.sigma_max_px.is_finite() && cfg.sigma_max_px > cfg.sigma_min_px) {
        return Err(config_err(
            "sigma_max_px",
            cfg.sigma_max_px,
            "must be finite and > sigma_min_px",
        ));
    }
    if !(cfg.min_sigma_ratio.is_finite() && cfg.min_sigma_ratio > 1.0) {
        return Err(config_err(
            "min_sigma_ratio",
            cfg.min_sigma_ratio,
            "must be finite and > 1",
        ));
    }
    let span = cfg.min_sigma_ratio.powi(cfg.gaussians as i32 - 1);
    if cfg.sigma_min_px * span > cfg.sigma_max_px {
        return Err(config_err(
            "min_sigma_ratio",
            cfg.min_sigma_ratio,
            "the widths cannot all fit between sigma_min_px and sigma_max_px",
        ));
    }
    if let Some(s) = &cfg.sigma_init_px {
        if s.len() != cfg.gaussians {
            return Err(config_err(
                "sigma_init_px",
                s,
                "needs one width per Gaussian",
            ));
        }
        let ok_bounds = s
            .iter()
            .all(|&v| v.is_finite() && v >= cfg.sigma_min_px && v <= cfg.sigma_max_px);
        let ok_order = s
            .windows(2)
            .all(|p| p[0] >= cfg.min_sigma_ratio * p[1] * (1.0 - 1e-12));
        if !ok_bounds || !ok_order {
            return Err(config_err(
                "sigma_init_px",
                s,
                "must lie within the bounds, descending by at least min_sigma_ratio",
            ));
        }
    }
    Ok(())
}

/// ROI grown by `margin` on every side, clipped to the frame.
pub fn fit_rect(roi: Rect, margin: usize, width: usize, height: usize) -> Rect {
    let x0 = roi.x.saturating_sub(margin);
    let y0 = roi.y.saturating_sub(margin);
    let x1 = (roi.x + roi.width).saturating_add(margin).min(width);
    let y1 = (roi.y + roi.height).saturating_add(margin).min(height);
    Rect::new(x0, y0, x1 - x0, y1 - y0)
}

/// Default starting widths: geometric from 0.6 px to a quarter of the ROI's
/// smaller side (capped at half the upper bound), pulled into the bounds.
pub fn default_sigma_init(cfg: &EstimatorConfig, roi: Rect) -> Vec<f64> {
    let ng = cfg.gaussians;
    let hi = (roi.width.min(roi.height) as f64 / 4.0)
        .min(cfg.sigma_max_px / 2.0)
        .max(cfg.sigma_min_px);
    let lo = 0.6f64.clamp(cfg.sigma_min_px, hi);
    let mut s: Vec<f64> = if ng == 1 {
        vec![(lo * hi).sqrt()]
    } else {
        (0..ng)
            .map(|i| hi * (lo / hi).powf(i as f64 / (ng - 1) as f64))
            .collect()
    };
    optimise::project_sigmas(
        &mut s,
        cfg.sigma_min_px,
        cfg.sigma_max_px,
        cfg.min_sigma_ratio,
    );
    s
}
