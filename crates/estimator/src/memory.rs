//! The heap one channel's estimate allocates, predicted from the shape of
//! its fit, so that a caller (and the estimate itself, with
//! [`EstimatorConfig::memory_limit_bytes`]) can refuse a fit that would
//! not fit in memory before its big buffers exist.
//!
//! Every term below is one allocation (or one kind of allocation) of
//! `prepare`, `model::Problem`, `optimise::Solver`, `precond::Precond` and
//! the evaluation in `fit`, sized as that code sizes it; the phases are the
//! points where the most of them are alive at once. The prediction is an
//! upper bound for a fit on the FFT grid of a given width bound: the
//! first, smaller one a fit starts on ([`FitShape::of`]; a fit whose
//! widest width presses its bound goes
//! on there, see `gaussian::WidthBound::first`, and the estimate checks
//! again before it does), that every thread holds its scratch at once, and
//! that a width step rebuilds the preconditioner.
//! `tests/memory.rs` checks it against a counting allocator.

use super::conv::fast_size;
use super::fit::first_bound;
use super::gaussian::WidthBound;
use super::{kernel_count, EstimatorConfig};
use scatterscan_types::image::Rect;

/// Bytes of the element types the fit stores: `f32` planes, `Complex<f32>`
/// spectra and the `f64` of `prepare`'s crops and the preconditioner's
/// construction.
const F32: u64 = 4;
const C32: u64 = 8;
const F64: u64 = 8;

/// Pixels per block of `prepare`'s Gram matrix (its `BLOCK`).
const GRAM_BLOCK: u64 = 512;

/// Patterns predicted per batch by `relight::predict` (its `BATCH`).
const PREDICT_BATCH: u64 = 8;

/// What one channel's estimate is sized by.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FitShape {
    /// The fit region (ROI plus margin), in pixels.
    pub width: usize,
    pub height: usize,
    /// Every pattern, held-out ones included: the refit's, and the
    /// evaluation's after a held-out fit, which itself fits fewer (so the
    /// prediction bounds an estimate with or without a refit).
    pub patterns: usize,
    /// Pattern directions kept after the compression (at most `patterns`;
    /// see [`pattern_rank`](super::pattern_rank)).
    pub rank: usize,
    /// Kernels per pixel: the Gaussians, plus one for the surface
    /// reflection.
    pub kernels: usize,
    /// The bound on the widths the fit works under: its padding sets the
    /// FFT grid.
    pub bound: WidthBound,
    /// Threads of the rayon pool the estimate runs on: every thread keeps
    /// its own scratch.
    pub threads: usize,
}

impl FitShape {
    /// The shape of an estimate with `cfg` of `roi` on the fit region
    /// `fit` of `patterns` images keeping `rank` directions, on the current
    /// rayon pool, under the width bound its fits start with (the one they
    /// keep unless the widest width presses it).
    pub fn of(
        cfg: &EstimatorConfig,
        roi: Rect,
        fit: Rect,
        patterns: usize,
        rank: usize,
    ) -> FitShape {
        FitShape::under(cfg, first_bound(cfg, roi, fit), fit, patterns, rank)
    }

    /// [`FitShape::of`] under the width bound `bound`.
    pub fn under(
        cfg: &EstimatorConfig,
        bound: WidthBound,
        fit: Rect,
        patterns: usize,
        rank: usize,
    ) -> FitShape {
        FitShape {
            width: fit.width,
            height: fit.height,
            patterns,
            rank,
            kernels: kernel_count(cfg),
            bound,
            threads: rayon::current_num_threads(),
        }
    }
}

/// The sizes the terms are made of, as `u64` bytes or counts.
struct Dims {
    /// Pixels of the fit region, and its height.
    n: u64,
    h: u64,
    /// The FFT grid, its half spectrum's bins and its full grid's.
    px: u64,
    py: u64,
    spec: u64,
    grid: u64,
    patterns: u64,
    rank: u64,
    kernels: u64,
    /// Entries of a packed `kernels x kernels` symmetric matrix.
    pairs: u64,
    threads: u64,
}

impl Dims {
    fn of(s: &FitShape) -> Dims {
        let (w, h) = (s.width.max(1), s.height.max(1));
        // As `Problem::new` sizes its `Conv2`.
        let bound = s.bound;
        let px = fast_size(w + bound.pad.min(w - 1)) as u64;
        let py = fast_size(h + bound.pad.min(h - 1)) as u64;
        let k = s.kernels as u64;
        Dims {
            n: (w * h) as u64,
            h: h as u64,
            px,
            py,
            spec: (px / 2 + 1) * py,
            grid: px * py,
            patterns: s.patterns as u64,
            rank: s.rank.min(s.patterns).max(1) as u64,
            kernels: k,
            pairs: k * (k + 1) / 2,
            threads: s.threads.max(1) as u64,
        }
    }

    /// `conv::Workspace`: the row pairs, a block of 8 columns (both
    /// padded by 8) and the FFT's scratch (at most twice the longer
    /// transform).
    fn workspace(&self) -> u64 {
        C32 * (self.h.div_ceil(2) * (self.px + 8) + 8 * (self.py + 8) + 2 * self.px.max(self.py))
    }

    /// `model::Scratch`, one per thread in a problem's pool: a workspace,
    /// a spectrum and three planes.
    fn scratch(&self) -> u64 {
        self.workspace() + C32 * self.spec + 3 * F32 * self.n
    }

    /// The FFT plans' twiddles of a `Conv2` and of the preconditioner's
    /// `Fft2` (four plans each, at most a complex value per point, in f64
    /// for the latter).
    fn plans(&self) -> u64 {
        4 * (C32 + 2 * F64) * (self.px + self.py)
    }

    /// A `Precond`: the packed inverse symbols per half-spectrum bin and
    /// the per-pixel scale.
    fn precond(&self) -> u64 {
        F32 * (self.pairs * self.spec + self.n)
    }

    /// What `Precond::new` holds besides the result: `S` on the half and
    /// the full grid, `S` and `S·Ĝ_h` in space (two per transform), the
    /// 1-D circular products per pair, the symbols (f64, half spectrum),
    /// the local energy, and per thread a transform's buffer and its
    /// transposed copy (full grid, complex f64).
    fn precond_build(&self) -> u64 {
        let spaces = 2 * (self.kernels + 1).div_ceil(2) * self.grid;
        F64 * (self.spec + self.grid + spaces)
            + 2 * F64 * self.pairs * (self.px + self.py)
            + F64 * self.pairs * self.spec
            + F64 * self.n
            + self.threads * 2 * 2 * F64 * self.grid
    }

    /// Buffers `fit` keeps across a refit: the validity mask (f64),
    /// the held-out fit's weights and preconditioner it starts from, and
    /// the copy of those weights `run_fit_bounded` keeps to start again
    /// under the full bound.
    fn held(&self) -> u64 {
        F64 * self.n + 2 * F32 * self.kernels * self.n + self.precond()
    }
}

/// The most bytes one channel's estimate of `shape` has allocated at any
/// moment (beyond its input), an upper bound within a small factor: the
/// largest of its phases. A held-out fit works on fewer patterns than a
/// refit on all of them and starts from nothing, so a refit's phases bound
/// it, whether or not the estimate refits.
pub fn peak_bytes(shape: &FitShape) -> u64 {
    let d = Dims::of(shape);
    [
        pattern_space_bytes(&d),
        problem_bytes(&d),
        solver_bytes(&d),
        evaluation_bytes(&d),
    ]
    .into_iter()
    .max()
    .unwrap_or(0)
}

/// The peak of the part of the estimate that does not depend on the rank:
/// `prepare`'s crops and its Gram matrix, what the estimate has to
/// allocate before it knows how many directions it keeps.
pub fn pattern_space_peak_bytes(shape: &FitShape) -> u64 {
    pattern_space_bytes(&Dims::of(shape))
}

/// What a finished held-out fit keeps until the rest of its estimate runs
/// ([`HeldOutFit`](super::HeldOutFit)): its weights and preconditioner. A
/// caller holding one per colour channel while the channels' estimates
/// finish one after the other holds the others' on top of [`peak_bytes`].
pub fn held_out_fit_bytes(shape: &FitShape) -> u64 {
    let d = Dims::of(shape);
    F32 * d.kernels * d.n + d.precond()
}

/// `prepare` before the compression: the irradiance and observed crops
/// (f64, one plane per pattern) and the mask, with the Gram matrix's
/// per-block partial sums (all collected before they are added) or, after
/// them, the Gram matrix and the eigen-decomposition's copy and vectors.
fn pattern_space_bytes(d: &Dims) -> u64 {
    let l2 = d.patterns * d.patterns;
    let blocks = d.n.div_ceil(GRAM_BLOCK);
    d.held() + 2 * F64 * d.patterns * d.n + F64 * d.n + F64 * l2 * (blocks + 1).max(3)
}

/// `prepare` building the problem: the crops and mask still alive, the
/// eigenvectors, the virtual patterns block by block (f64, irradiance and
/// observations), their planes (f32) and the mask as `T`, then in
/// `Problem::new` the irradiance spectra, the masked target and a
/// workspace per thread.
fn problem_bytes(d: &Dims) -> u64 {
    let (n, r) = (d.n, d.rank);
    d.held()
        + 2 * F64 * d.patterns * n
        + F64 * n
        + F64 * d.patterns * (d.patterns + 1)
        + 2 * F64 * r * n
        + 2 * F32 * r * n
        + F32 * n
        + C32 * r * d.spec
        + F32 * r * n
        + d.threads * d.workspace()
        + d.plans()
}

/// The solver in a width step, its fullest moment: the problem, the
/// solver's state, the state a rejected step returns to, and the larger of
/// a conjugate-gradient step's temporaries and a preconditioner rebuild.
fn solver_bytes(d: &Dims) -> u64 {
    let (n, r, k, spec) = (d.n, d.rank, d.kernels, d.spec);
    let plane_stack = F32 * r * n;
    let spectra = C32 * r * spec;
    // `Problem`: irradiance planes and spectra, masked target, mask, one
    // scratch per thread in its pool, the FFT plans.
    let problem = 2 * plane_stack + spectra + F32 * n + d.threads * d.scratch() + d.plans();
    // `Solver`: the gathered irradiance (`k·r` planes), the
    // preconditioner, the target's spectra, weights, gradient, the free
    // set (a bool per weight), the best snapshot's weights, the residual
    // and its spectra twice (current and spare or saved), the step model
    // and its spectra.
    let solver = F32 * k * r * n
        + d.precond()
        + spectra
        + 3 * F32 * k * n
        + k * n
        + 2 * (plane_stack + spectra)
        + plane_stack
        + spectra;
    // `sigma_step`'s saved weights and gradient.
    let saved = 2 * F32 * k * n;
    // `cg_step`: the preconditioned residual, its image, the direction
    // and the prior's `Q p`; `Precond::apply`'s spectra and their
    // per-bin copy, a workspace and a plane per thread.
    let cg = 4 * F32 * k * n + 2 * C32 * k * spec + d.threads * (d.workspace() + F32 * n);
    // The old preconditioner stays until the new one replaces it.
    let rebuild = d.precond() + d.precond_build();
    // `fit`'s mask and the copy of the starting weights.
    let kept = F64 * n + F32 * k * n;
    kept + problem + solver + saved + cg.max(rebuild)
}

/// The evaluation of every pattern: the mask, the solution's weights
/// (solver units and camera units) and preconditioner, the irradiance
/// crops of every pattern and their predictions, and one batch of
/// `relight::predict`'s problem: its planes, irradiance spectra, gathered
/// irradiance, model and scratch pool; the per-pixel residual
/// (`Option<f64>`) and an observation crop.
fn evaluation_bytes(d: &Dims) -> u64 {
    let (n, k) = (d.n, d.kernels);
    let b = PREDICT_BATCH.min(d.patterns);
    let batch = 3 * F32 * b * n
        + F32 * n
        + C32 * b * d.spec
        + F32 * k * b * n
        + F32 * b * n
        + d.threads * d.scratch()
        + d.plans();
    F64 * n
        + 2 * F32 * k * n
        + d.precond()
        + 2 * F32 * d.patterns * n
        + batch
        + 2 * F64 * n
        + F32 * n
}
