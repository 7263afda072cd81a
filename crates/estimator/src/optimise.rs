//! The solver: alternating weight and width steps (as the paper found
//! best), each exploiting its structure.
//!
//! Weight phase (σ fixed): `F(W) + ½ Wᵀ Q W` (data misfit plus quadratic
//! prior) is a convex quadratic, to be minimised under `W ≥ 0`: a
//! non-negative least-squares problem with ~10⁶ unknowns. Linear
//! preconditioned conjugate gradients on a face of the constraints: the
//! weights in the binding set (at zero, gradient pushing down) stay fixed,
//! the others are free. On a face the objective is an exact quadratic, so
//! each step length is exact (one model evaluation gives the curvature) and
//! conjugacy holds; nothing restarts when a weight crosses zero. After the
//! phase, negative weights are set to zero and the binding set is updated
//! (a primal-dual active-set iteration). The first phases run with every
//! weight free: the least-squares iterate crosses zero in many places on
//! its way and comes back, and clamping it early loses most of the progress.
//! The preconditioner is the block-circulant model of the Hessian
//! (`precond`).
//!
//! Width step (W fixed): a projected quasi-Newton (BFGS) step on `t = ln σ`
//! from the analytic gradient. Between width steps the weights are nearly
//! re-converged, so successive gradients sample the reduced objective
//! `min_W F(W, σ)` and BFGS models its curvature (variable projection in
//! spirit). A parabolic line search on the true objective accepts a step
//! only if it lowers `F`. Widths are projected onto `σ_min ≤ σ_NG`,
//! `σ_h ≥ ρ σ_{h+1}`, `σ_1 ≤ σ_max` (ρ = `min_sigma_ratio` > 1): strictly
//! descending, never merging.
//!
//! Everything is deterministic: a fixed iteration structure, no timing in
//! any decision, and thread-count independent reductions (see `model`).

use super::linalg::nnls;
use super::model::{dot, Kernels, Problem};
use super::precond::Precond;
use super::prior::Prior;
use super::real::Real;
use rayon::prelude::*;
use rustfft::num_complex::Complex;
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Why a fit stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// The relative residual reached `target_rel_residual`.
    Target,
    /// An outer iteration improved the objective by less than
    /// `min_progress`, or the projected phase came back to within
    /// `min_progress` of the unconstrained phase's level.
    Stalled,
    /// `max_outer_iterations` ran out.
    MaxIterations,
}

#[derive(Clone, Debug)]
pub struct Settings {
    pub sigma_min: f64,
    pub sigma_max: f64,
    pub min_ratio: f64,
    pub target_rel_residual: f64,
    pub min_progress: f64,
    pub max_outer: usize,
    /// [`crate::EstimatorConfig::foresee_stall`].
    pub foresee_stall: bool,
    /// Weight steps per outer iteration.
    pub weight_steps: usize,
    /// Ridge of the preconditioner, relative to its mean diagonal.
    pub precond_ridge: f64,
    /// Priors on the weights, relative to the mean curvature per weight of
    /// the data term at the starting widths.
    pub prior: Prior,
    /// `Σ M I²` and the constant from dropped pattern directions.
    pub target_energy: f64,
    pub dropped_energy: f64,
    /// Trailing kernels whose width the width step leaves alone (the
    /// surface reflection's zero-width kernel).
    pub fixed_widths: usize,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Progress {
    pub iteration: usize,
    pub weight_steps: usize,
    pub objective: f64,
    pub rel_residual: f64,
    pub sigmas: Vec<f64>,
    pub seconds: f64,
}

/// A preconditioner for nearby widths is still a good one: rebuilt only
/// when a width moved by more than ~10%.
fn near(a: &[f64], b: &[f64]) -> bool {
    a.len() == b.len()
        && a.iter()
            .zip(b)
            .all(|(x, y)| x == y || (x / y).ln().abs() <= 0.1)
}

pub struct Solution<T: Real> {
    pub w: Vec<T>,
    pub sigmas: Vec<f64>,
    pub iterations: usize,
    pub weight_steps: usize,
    pub stop: StopReason,
    /// For a later fit of the same region.
    pub precond: Precond<T>,
}

/// Projects `s` (any order) onto `{lo ≤ s_NG, s_h ≥ ρ s_{h+1}, s_1 ≤ hi}` in
/// log space: with `u_h = ln s_h + h ln ρ` the constraint is `u`
/// non-increasing within box bounds, whose Euclidean projection is the
/// isotonic regression (pool adjacent violators) clipped to the box.
pub fn project_sigmas(s: &mut [f64], lo: f64, hi: f64, ratio: f64) {
    let n = s.len();
    if n == 0 {
        return;
    }
    let lr = ratio.ln();
    // u_h = ln s_h + h·ln ρ must be non-increasing in h... reversed: index
    // h = 0 is the widest. Use v_k = ln s_k - (n-1-k)·ln ρ: then
    // s_k ≥ ρ s_{k+1} ⇔ v_k ≥ v_{k+1}.
    let v: Vec<f64> = s
        .iter()
        .enumerate()
        .map(|(k, &x)| x.max(f64::MIN_POSITIVE).ln() - (n - 1 - k) as f64 * lr)
        .collect();
    // Pool adjacent violators for a non-increasing fit.
    let mut blocks: Vec<(f64, usize)> = Vec::with_capacity(n);
    for &x in &v {
        blocks.push((x, 1));
        while blocks.len() > 1 {
            let (b, nb) = blocks[blocks.len() - 1];
            let (a, na) = blocks[blocks.len() - 2];
            if a >= b {
                break;
            }
            blocks.pop();
            blocks.pop();
            blocks.push(((a * na as f64 + b * nb as f64) / (na + nb) as f64, na + nb));
        }
    }
    // Box: v_{n-1} ≥ ln lo, v_0 ≤ ln hi - (n-1) ln ρ; with v monotone both
    // bounds apply to every element.
    let vlo = lo.ln();
    let vhi = hi.ln() - (n - 1) as f64 * lr;
    let mut k = 0;
    for (val, count) in blocks {
        for _ in 0..count {
            let c = val.clamp(vlo, vhi.max(vlo));
            s[k] = (c + (n - 1 - k) as f64 * lr).exp();
            k += 1;
        }
    }
}

const PIXEL_CHUNK: usize = 256;

/// Ridge of the local initialisation, relative to the mean diagonal of the
/// local normal matrix: the local problem is rank deficient.
const INIT_RIDGE: f64 = 1e-3;

/// Conjugate-gradient state between weight steps.
struct Cg<T> {
    p: Vec<T>,
    rz: f64,
}

/// Largest change of a width in one width step, in `ln σ`: within the
/// range over which the preconditioner is kept (see [`near`]).
const MAX_SIGMA_STEP: f64 = 0.09;

/// The first width step's trust radius, in `ln σ`; it doubles with each
/// accepted step up to [`MAX_SIGMA_STEP`]. A first step of the full
/// radius, taken along the bare gradient before the weights have settled,
/// was rejected in both fits of the demo's data, and every rejection costs
/// a trial evaluation and a re-fit.
const FIRST_SIGMA_STEP: f64 = 0.005;

/// Weight steps that re-fit the weights at trial widths.
const REFIT_STEPS: usize = 2;

/// The state a rejected width step returns to. Its gathered irradiance is
/// not kept: the fit's largest buffer (`ng·r` planes, 2.3 GB at 2048²)
/// would be held twice across every width step, and a rejected step is
/// rare enough to recompute it from the restored widths (bit for bit).
struct Saved<T: Real> {
    w: Vec<T>,
    grad: Vec<T>,
    kern: Kernels<T>,
    d: Vec<T>,
    d_hat: Vec<Complex<T>>,
    f: f64,
}

/// A feasible state of the fit, kept while later phases try to improve on
/// it.
struct Snapshot<T> {
    /// Its data misfit ([`Solver::objective`]).
    f: f64,
    w: Vec<T>,
    sigmas: Vec<f64>,
}

/// Buffers of a replaced state, empty when none; contents meaningless.
#[derive(Default)]
struct Spare<T: Real> {
    c: Vec<T>,
    d: Vec<T>,
    d_hat: Vec<Complex<T>>,
}

/// The model evaluated at trial widths (kept to install on acceptance).
struct Trial<T: Real> {
    kern: Kernels<T>,
    c: Vec<T>,
    d: Vec<T>,
    d_hat: Vec<Complex<T>>,
    f: f64,
}

pub struct Solver<'a, T: Real> {
    p: &'a Problem<T>,
    set: Settings,
    kern: Kernels<T>,
    c: Vec<T>,
    precond: Precond<T>,
    target_hat: Vec<Complex<T>>,
    pub w: Vec<T>,
    d: Vec<T>,
    d_hat: Vec<Complex<T>>,
    grad: Vec<T>,
    pub f: f64,
    cg: Option<Cg<T>>,
    /// The model of a search direction and its spectra, reused by every
    /// conjugate-gradient step and evaluation: ~100 MB at 336² with 59
    /// pattern directions, whose allocation (page faults, zeroing) cost a
    /// tenth of the step.
    step_model: (Vec<T>, Vec<Complex<T>>),
    /// Storage of replaced model states (gathered irradiance, residual and
    /// its spectra: ~350 MB at 336²), for the next evaluation to fill
    /// instead of allocating: fresh pages cost a tenth of the fit.
    spare: Spare<T>,
    /// Weights the current weight phase may move (see `update_free`).
    free: Vec<bool>,
    /// Started from an earlier fit's (non-negative, converged) weights.
    warm: bool,
    /// The prior in absolute units (fixed for the fit).
    prior: Prior,
    weight_steps: usize,
    // BFGS inverse Hessian in t = ln σ, and the last (t, ∇_t F).
    hinv: Option<Vec<f64>>,
    /// Trust radius of the width step, in ln σ.
    sigma_radius: f64,
    last_t: Option<(Vec<f64>, Vec<f64>)>,
}

impl<'a, T: Real> Solver<'a, T> {
    /// A solver at widths `sigmas`; weights `w0` (or, if `None`, the
    /// per-pixel local initialisation, see [`Solver::local_init`]); a
    /// preconditioner from an earlier fit of the same region, if any.
    pub fn new(
        p: &'a Problem<T>,
        set: Settings,
        sigmas: &[f64],
        w0: Option<Vec<T>>,
        precond: Option<Precond<T>>,
    ) -> Solver<'a, T> {
        let kern = p.kernels(sigmas);
        let c = p.gathered(&kern);
        let rel = set.prior;
        let md = p.mean_curvature(&kern, &c);
        let prior = Prior {
            ridge: rel.ridge * md,
            spatial: rel.spatial * md,
            across: rel.across * md,
        };
        let precond = match precond {
            Some(pc) if near(pc.sigmas(), sigmas) && pc.fits(p) => pc,
            _ => Precond::new(p, sigmas, set.precond_ridge, prior),
        };
        let mut s = Solver {
            p,
            set,
            kern,
            c,
            precond,
            target_hat: p.target_spectra(),
            w: vec![],
            d: vec![T::zero(); p.r * p.n],
            d_hat: vec![Complex::default(); p.r * p.spec_len()],
            grad: vec![T::zero(); p.ng * p.n],
            f: 0.0,
            cg: None,
            step_model: (
                vec![T::zero(); p.r * p.n],
                vec![Complex::default(); p.r * p.spec_len()],
            ),
            spare: Spare::default(),
            free: vec![true; p.ng * p.n],
            warm: w0.is_some(),
            prior,
            weight_steps: 0,
            hinv: None,
            sigma_radius: FIRST_SIGMA_STEP,
            last_t: None,
        };
        s.w = match w0 {
            Some(w) => w,
            None => s.local_init(),
        };
        let c = std::mem::take(&mut s.c);
        let trial = s.evaluate(s.kern.clone(), c);
        s.install(trial);
        s
    }

    fn snapshot(&self) -> Snapshot<T> {
        Snapshot {
            f: self.objective(),
            w: self.w.clone(),
            sigmas: self.kern.sigmas.clone(),
        }
    }

    /// Makes a snapshot the current state again.
    fn restore(&mut self, b: Snapshot<T>) {
        self.w = b.w;
        let t = if b.sigmas == self.kern.sigmas {
            let c = std::mem::take(&mut self.c);
            self.evaluate(self.kern.clone(), c)
        } else {
            self.trial(&b.sigmas)
        };
        self.install(t);
    }

    /// The data misfit `½ Σ_l ‖D_l‖²` over all patterns, dropped
    /// directions included.
    pub fn objective(&self) -> f64 {
        self.f + 0.5 * self.set.dropped_energy
    }

    pub fn rel_residual(&self) -> f64 {
        ((2.0 * self.f + self.set.dropped_energy).max(0.0)
            / self.set.target_energy.max(f64::MIN_POSITIVE))
        .sqrt()
    }

    /// Per-pixel NNLS on the local model `I_l(x) ≈ Σ_h w_h(x) C_hl(x)`: the
    /// two halves of eq. 8 agree where weights are smooth at the kernel's
    /// scale, so this is close away from material boundaries, for the cost
    /// of one pass. A small ridge spreads the weights over the widths the
    /// local data cannot tell apart, so few start at zero. Pixels without
    /// data (masked) start at the mean of the others.
    pub fn local_init(&self) -> Vec<T> {
        let (n, r, ng) = (self.p.n, self.p.r, self.p.ng);
        let c = &self.c;
        let t = &self.p.target;
        let mask = &self.p.mask;
        let per_pixel: Vec<Vec<f64>> = (0..n.div_ceil(PIXEL_CHUNK))
            .into_par_iter()
            .map(|chunk| {
                let x0 = chunk * PIXEL_CHUNK;
                let x1 = (x0 + PIXEL_CHUNK).min(n);
                let len = x1 - x0;
                // The normal equations of every pixel of the chunk, each
                // entry summed over the patterns as a loop over contiguous
                // pixels (one pattern plane after the other, as stored).
                let pairs = ng * (ng + 1) / 2;
                let mut normal = vec![0.0f64; pairs * len];
                let mut rhs = vec![0.0f64; ng * len];
                let at = |h: usize, l: usize| &c[(h * r + l) * n + x0..(h * r + l) * n + x1];
                let mut pair = 0;
                for i in 0..ng {
                    for j in i..ng {
                        let acc = &mut normal[pair * len..(pair + 1) * len];
                        for l in 0..r {
                            for ((s, &u), &v) in acc.iter_mut().zip(at(i, l)).zip(at(j, l)) {
                                *s += u.f64() * v.f64();
                            }
                        }
                        pair += 1;
                    }
                    let acc = &mut rhs[i * len..(i + 1) * len];
                    for l in 0..r {
                        for ((s, &u), &v) in
                            acc.iter_mut().zip(at(i, l)).zip(&t[l * n + x0..l * n + x1])
                        {
                            *s += u.f64() * v.f64();
                        }
                    }
                }
                let mut out = vec![0.0; len * ng];
                let mut a = vec![0.0; ng * ng];
                let mut b = vec![0.0; ng];
                for (k, m) in mask[x0..x1].iter().enumerate() {
                    if m.f64() == 0.0 {
                        continue;
                    }
                    let mut pair = 0;
                    for i in 0..ng {
                        for j in i..ng {
                            a[i * ng + j] = normal[pair * len + k];
                            a[j * ng + i] = normal[pair * len + k];
                            pair += 1;
                        }
                        b[i] = rhs[i * len + k];
                    }
                    let tr = (0..ng).map(|i| a[i * ng + i]).sum::<f64>() / ng as f64;
                    for i in 0..ng {
                        a[i * ng + i] += INIT_RIDGE * tr + f64::MIN_POSITIVE;
                    }
                    let v = &mut out[k * ng..(k + 1) * ng];
                    if nnls(&a, &b, ng, v).is_none() {
                        v.fill(0.0);
                    }
                }
                out
            })
            .collect();
        let mut w = vec![T::zero(); ng * n];
        let mut sum = vec![0.0; ng];
        let mut count = 0usize;
        for (chunk, vals) in per_pixel.iter().enumerate() {
            for (k, v) in vals.chunks(ng).enumerate() {
                let x = chunk * PIXEL_CHUNK + k;
                if mask[x].f64() != 0.0 {
                    count += 1;
                    for h in 0..ng {
                        sum[h] += v[h];
                        w[h * n + x] = T::of(v[h]);
                    }
                }
            }
        }
        for x in 0..n {
            if mask[x].f64() == 0.0 {
                for h in 0..ng {
                    w[h * n + x] = T::of(sum[h] / count.max(1) as f64);
                }
            }
        }
        w
    }

    /// The model at the current weights with kernels `kern` and their
    /// gathered irradiance `c`. Its buffers are written whole, so they come
    /// from the step model's and the spare's storage.
    fn evaluate(&mut self, kern: Kernels<T>, c: Vec<T>) -> Trial<T> {
        let (r, n, spec) = (self.p.r, self.p.n, self.p.spec_len());
        let (mut aw, mut aw_hat) = std::mem::take(&mut self.step_model);
        aw.resize(r * n, T::zero());
        aw_hat.resize(r * spec, Complex::default());
        self.p.apply(&kern, &c, &self.w, &mut aw, Some(&mut aw_hat));
        let mut d = std::mem::take(&mut self.spare.d);
        let mut d_hat = std::mem::take(&mut self.spare.d_hat);
        d.resize(r * n, T::zero());
        d_hat.resize(r * spec, Complex::default());
        self.p
            .residual_from(&aw, &aw_hat, &mut d, &mut d_hat, &self.target_hat);
        self.step_model = (aw, aw_hat);
        let f = 0.5 * dot(&d, &d);
        Trial {
            kern,
            c,
            d,
            d_hat,
            f,
        }
    }

    /// Makes `t` the current state and recomputes the gradient.
    fn install(&mut self, t: Trial<T>) {
        self.kern = t.kern;
        self.spare = Spare {
            c: std::mem::replace(&mut self.c, t.c),
            d: std::mem::replace(&mut self.d, t.d),
            d_hat: std::mem::replace(&mut self.d_hat, t.d_hat),
        };
        self.f = t.f;
        self.p
            .adjoint(&self.kern, &self.c, &self.d, &self.d_hat, &mut self.grad);
        self.add_prior_gradient();
        self.cg = None;
        if !near(self.precond.sigmas(), &self.kern.sigmas) {
            self.precond = Precond::new(
                self.p,
                &self.kern.sigmas,
                self.set.precond_ridge,
                self.prior,
            );
        }
    }

    /// Adds the prior's gradient `Q w` to `self.grad`.
    fn add_prior_gradient(&mut self) {
        let (ng, w, h) = (self.p.ng, self.p.w, self.p.h);
        self.prior.apply_add(&self.w, &mut self.grad, ng, w, h);
    }

    /// What the weight phase minimises: data misfit plus prior.
    fn total(&self) -> f64 {
        self.f + 0.5 * self.prior.quad(&self.w, self.p.ng, self.p.w, self.p.h)
    }

    /// The binding set of `w ≥ 0`: weights at zero whose gradient pushes
    /// them further down. They stay fixed during a weight phase; the others
    /// form the face the conjugate gradients work on.
    fn update_free(&mut self) {
        let zero = T::zero();
        self.free
            .par_iter_mut()
            .zip(self.w.par_iter().zip(self.grad.par_iter()))
            .for_each(|(f, (&w, &g))| *f = w > zero || g < zero);
    }

    /// One weight phase: `steps` preconditioned conjugate-gradient steps
    /// on the face of the free weights (the quadratic is exact there, so
    /// conjugacy holds and no line search is needed), then the weights
    /// that went negative are set to zero and the model re-evaluated.
    pub fn weight_phase(&mut self, steps: usize, projected: bool) {
        if projected {
            self.update_free();
        } else {
            self.free.par_iter_mut().for_each(|f| *f = true);
        }
        self.cg = None;
        for _ in 0..steps {
            if !self.cg_step() {
                break;
            }
        }
        if projected {
            self.clamp();
        }
    }

    /// Sets negative weights to zero; recomputes residual and gradient if
    /// any changed.
    fn clamp(&mut self) {
        let zero = T::zero();
        if !self.w.par_iter().any(|&w| w < zero) {
            return;
        }
        self.w.par_iter_mut().for_each(|w| *w = w.max(zero));
        let c = std::mem::take(&mut self.c);
        let t = self.evaluate(self.kern.clone(), c);
        self.install(t);
    }

    /// One preconditioned conjugate-gradient step on the free face; false
    /// when no descent direction is left.
    fn cg_step(&mut self) -> bool {
        let (n, ng) = (self.p.n, self.p.ng);
        let zero = T::zero();
        let free = &self.free;
        let res: Vec<T> = self
            .grad
            .par_iter()
            .zip(free.par_iter())
            .map(|(&g, &f)| if f { -g } else { zero })
            .collect();
        let mut z = vec![zero; ng * n];
        self.precond.apply(self.p, &res, &mut z);
        z.par_iter_mut().zip(free.par_iter()).for_each(|(z, &f)| {
            if !f {
                *z = zero;
            }
        });
        let rz = dot(&res, &z);
        if rz.is_nan() || rz <= 0.0 {
            self.cg = None;
            return false;
        }
        let p = match self.cg.take() {
            Some(Cg {
                mut p, rz: rz_old, ..
            }) => {
                let tb = T::of(rz / rz_old);
                p.par_iter_mut()
                    .zip(z.par_iter())
                    .for_each(|(p, &z)| *p = z + tb * *p);
                p
            }
            None => z,
        };
        // `apply` overwrites both.
        let (mut q, mut q_hat) = std::mem::take(&mut self.step_model);
        self.p
            .apply(&self.kern, &self.c, &p, &mut q, Some(&mut q_hat));
        let gp = -dot(&res, &p);
        let curv = dot(&q, &q) + self.prior.quad(&p, ng, self.p.w, self.p.h);
        let descends = !(gp.is_nan() || curv.is_nan() || gp >= 0.0 || curv <= 0.0);
        if descends {
            let ta = T::of(-gp / curv);
            axpy(&mut self.w, ta, &p);
            axpy(&mut self.d, ta, &q);
            axpy_c(&mut self.d_hat, ta, &q_hat);
        }
        self.step_model = (q, q_hat);
        if !descends {
            self.cg = None;
            return false;
        }
        self.f = 0.5 * dot(&self.d, &self.d);
        self.p
            .adjoint(&self.kern, &self.c, &self.d, &self.d_hat, &mut self.grad);
        self.add_prior_gradient();
        self.cg = Some(Cg { p, rz });
        self.weight_steps += 1;
        true
    }

    /// `∂F/∂σ` at the current state.
    pub fn sigma_gradient(&self) -> Vec<f64> {
        self.p
            .sigma_gradient(&self.kern, &self.w, &self.d, &self.d_hat)
    }

    /// The model at widths `sigmas` with the current weights.
    fn trial(&mut self, sigmas: &[f64]) -> Trial<T> {
        let kern = self.p.kernels(sigmas);
        let mut c = std::mem::take(&mut self.spare.c);
        self.p.gathered_into(&kern, &mut c);
        self.evaluate(kern, c)
    }

    /// One width step: a projected quasi-Newton (BFGS) step on `t = ln σ`
    /// from the analytic gradient, judged on the reduced objective
    /// `min_W F(W, σ)`: the weights are re-fitted with [`REFIT_STEPS`]
    /// conjugate-gradient steps at the new widths before the comparison.
    /// (With the weights held fixed almost any change of width looks worse,
    /// as the weights compensate for the widths.) A rejected step restores
    /// the state and forgets the curvature. Returns whether the widths
    /// changed.
    pub fn sigma_step(&mut self, projected: bool) -> bool {
        let ng = self.p.ng - self.set.fixed_widths;
        let fixed = self.kern.sigmas[ng..].to_vec();
        let sig = self.kern.sigmas[..ng].to_vec();
        let t: Vec<f64> = sig.iter().map(|s| s.ln()).collect();
        let mut gs = self.sigma_gradient();
        gs.truncate(ng);
        let g: Vec<f64> = gs.iter().zip(&sig).map(|(g, s)| g * s).collect();
        let gnorm = g.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        if gnorm == 0.0 || !gnorm.is_finite() {
            return false;
        }
        if let Some((t0, g0)) = &self.last_t {
            let s: Vec<f64> = t.iter().zip(t0).map(|(a, b)| a - b).collect();
            let y: Vec<f64> = g.iter().zip(g0).map(|(a, b)| a - b).collect();
            let sy: f64 = s.iter().zip(&y).map(|(a, b)| a * b).sum();
            let yy: f64 = y.iter().map(|a| a * a).sum();
            if sy > 1e-12 * yy.sqrt() * s.iter().map(|a| a * a).sum::<f64>().sqrt() && yy > 0.0 {
                let h = self.hinv.get_or_insert_with(|| {
                    // Shanno's scaling of the first inverse Hessian.
                    let mut m = vec![0.0; ng * ng];
                    for i in 0..ng {
                        m[i * ng + i] = sy / yy;
                    }
                    m
                });
                bfgs_update(h, &s, &y, ng);
            }
        }
        let mut p: Vec<f64> = match &self.hinv {
            Some(h) => (0..ng)
                .map(|i| -(0..ng).map(|j| h[i * ng + j] * g[j]).sum::<f64>())
                .collect(),
            // No curvature yet: steepest descent.
            None => g.iter().map(|v| -v / gnorm).collect(),
        };
        // Trust region: at most `sigma_radius` in ln σ, and a first-order
        // decrease of at most half the misfit (the widths are strongly
        // coupled to the weights, so the linear model holds only close by).
        let pmax = p.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let lin: f64 = -p.iter().zip(&g).map(|(a, b)| a * b).sum::<f64>();
        let scale = (self.sigma_radius / pmax)
            .min(if lin > 0.0 { 0.5 * self.f / lin } else { 1.0 })
            .min(1.0);
        for v in &mut p {
            *v *= scale;
        }
        let mut s1: Vec<f64> = t.iter().zip(&p).map(|(a, b)| (a + b).exp()).collect();
        project_sigmas(
            &mut s1,
            self.set.sigma_min,
            self.set.sigma_max,
            self.set.min_ratio,
        );
        let pred: f64 = s1
            .iter()
            .zip(&t)
            .zip(&g)
            .map(|((a, b), gg)| (a.ln() - b) * gg)
            .sum();
        s1.extend_from_slice(&fixed);
        if pred.is_nan() || pred >= 0.0 {
            self.hinv = None;
            self.last_t = None;
            return false;
        }
        let before = self.total();
        let saved = Saved {
            w: self.w.clone(),
            grad: self.grad.clone(),
            kern: self.kern.clone(),
            d: std::mem::take(&mut self.d),
            d_hat: std::mem::take(&mut self.d_hat),
            f: self.f,
        };
        // The trial's gathered irradiance goes into the current one's storage.
        self.spare.c = std::mem::take(&mut self.c);
        let trial = self.trial(&s1);
        self.install(trial);
        for _ in 0..REFIT_STEPS {
            if !self.cg_step() {
                break;
            }
        }
        if projected {
            self.clamp();
        }
        if self.total() < before {
            self.last_t = Some((t, g));
            self.sigma_radius = (2.0 * self.sigma_radius).min(MAX_SIGMA_STEP);
            self.spare.d = saved.d;
            self.spare.d_hat = saved.d_hat;
            return true;
        }
        self.sigma_radius *= 0.25;
        self.w = saved.w;
        self.grad = saved.grad;
        self.kern = saved.kern;
        self.p.gathered_into(&self.kern, &mut self.c);
        self.spare = Spare {
            c: Vec::new(),
            d: std::mem::replace(&mut self.d, saved.d),
            d_hat: std::mem::replace(&mut self.d_hat, saved.d_hat),
        };
        self.f = saved.f;
        self.cg = None;
        self.hinv = None;
        self.last_t = None;
        false
    }

    /// Runs the alternating scheme until a stopping rule fires.
    pub fn run(mut self, start: Instant, mut on_progress: impl FnMut(&Progress)) -> Solution<T> {
        let mut record = |s: &Self, it: usize| {
            let pr = Progress {
                iteration: it,
                weight_steps: s.weight_steps,
                objective: s.objective(),
                rel_residual: s.rel_residual(),
                sigmas: s.kern.sigmas.clone(),
                seconds: start.elapsed().as_secs_f64(),
            };
            on_progress(&pr);
        };
        record(&self, 0);
        // Unconstrained phases first (the least-squares iterate crosses
        // w = 0 in many places on its way and comes back), then projected
        // phases (active set) until the stopping rule holds for
        // non-negative weights. A warm start that is feasible and good
        // enough stops at once.
        let mut projected = self.warm;
        // Projected phases need not lower the misfit (setting weights to
        // zero can raise it): the best feasible state is kept, and the fit
        // stalls at the first phase that does not improve on it by
        // `min_progress` (a second such phase gained under 0.3 % of the
        // misfit on the demo's data, for a fifth of the fit's time).
        let mut best = projected.then(|| self.snapshot());
        // The unconstrained phase's last objective. The projected phase
        // starts above it (the clamp) and its optimum cannot lie far below
        // it (the constraints only add), so once a projected phase is back
        // within `min_progress` of it, little is left to gain: on the demo's
        // data the phase after that one gained nothing, for 4 s.
        let mut unconstrained = None;
        // The unconstrained phase's last relative gain.
        let mut last_gain = None;
        let mut stop = StopReason::MaxIterations;
        let mut it = 0;
        while it < self.set.max_outer {
            if projected && self.rel_residual() <= self.set.target_rel_residual {
                stop = StopReason::Target;
                break;
            }
            it += 1;
            let before = self.objective();
            self.weight_phase(self.set.weight_steps, projected);
            // A projected phase back within `min_progress` of the
            // unconstrained phase's objective stops below whatever a width
            // step would add (it could only lower the objective further), so
            // that step is not taken: on the demo's data it was rejected,
            // a tenth of the held-out fit for nothing.
            if !(projected && recovered(self.objective(), unconstrained, self.set.min_progress)) {
                self.sigma_step(projected);
            }
            record(&self, it);
            let after = self.objective();
            if !projected {
                let gain = (before - after) / before;
                let foreseen = last_gain.filter(|_| self.set.foresee_stall);
                let stalled = unconstrained_stalled(gain, foreseen, self.set.min_progress);
                last_gain = Some(gain);
                if stalled
                    || self.rel_residual() <= self.set.target_rel_residual
                    || 2 * it >= self.set.max_outer
                {
                    projected = true;
                    unconstrained = Some(after);
                    self.clamp();
                    best = Some(self.snapshot());
                }
                continue;
            }
            let best_f = best.as_ref().map_or(f64::INFINITY, |b| b.f);
            let improved = after < (1.0 - self.set.min_progress) * best_f;
            if after < best_f {
                best = Some(self.snapshot());
            }
            if !improved || recovered(after, unconstrained, self.set.min_progress) {
                stop = StopReason::Stalled;
                break;
            }
        }
        // Ends feasible whatever stopped the loop, at the best state seen.
        self.clamp();
        if let Some(b) = best {
            if b.f < self.objective() {
                self.restore(b);
            }
        }
        if self.rel_residual() <= self.set.target_rel_residual {
            stop = StopReason::Target;
        }
        Solution {
            sigmas: self.kern.sigmas.clone(),
            iterations: it,
            weight_steps: self.weight_steps,
            stop,
            w: self.w,
            precond: self.precond,
        }
    }
}

/// Whether a projected phase's objective `f` is back within `min_progress`
/// of the unconstrained phase's last one, if there was one: then little is
/// left to gain (see [`Solver::run`]).
fn recovered(f: f64, unconstrained: Option<f64>, min_progress: f64) -> bool {
    unconstrained.is_some_and(|u| f < (1.0 + min_progress) * u)
}

/// Whether the unconstrained phase should end after an outer iteration
/// that lowered the objective by the fraction `gain`: when it gained under
/// `min_progress`, or, given the gain `last` of the iteration before it
/// (`None` where the stall is not foreseen), when the next one would,
/// extrapolating the gains geometrically (`gain² / last`). The gains of
/// these phases fall by a roughly constant factor (on the demo's data 38 %,
/// 2.0 %, 0.33 %), so waiting for the small gain to happen costs a whole
/// outer iteration that fits little but noise: a sixth of the demo's fit.
fn unconstrained_stalled(gain: f64, last: Option<f64>, min_progress: f64) -> bool {
    let next = last.map_or(f64::INFINITY, |l| gain * gain / l);
    gain < min_progress || next < min_progress
}

fn axpy<T: Real>(y: &mut [T], a: T, x: &[T]) {
    y.par_iter_mut()
        .zip(x.par_iter())
        .for_each(|(y, &x)| *y += a * x);
}

fn axpy_c<T: Real>(y: &mut [Complex<T>], a: T, x: &[Complex<T>]) {
    y.par_iter_mut()
        .zip(x.par_iter())
        .for_each(|(y, &x)| *y = Complex::new(y.re + a * x.re, y.im + a * x.im));
}

/// BFGS update of the inverse Hessian `h` (row-major `n x n`).
fn bfgs_update(h: &mut [f64], s: &[f64], y: &[f64], n: usize) {
    let sy: f64 = s.iter().zip(y).map(|(a, b)| a * b).sum();
    let rho = 1.0 / sy;
    let hy: Vec<f64> = (0..n)
        .map(|i| (0..n).map(|j| h[i * n + j] * y[j]).sum())
        .collect();
    let yhy: f64 = y.iter().zip(&hy).map(|(a, b)| a * b).sum();
    for i in 0..n {
        for j in 0..n {
            h[i * n + j] +=
                -rho * (hy[i] * s[j] + s[i] * hy[j]) + (rho * rho * yhy + rho) * s[i] * s[j];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_unconstrained_phase_ends_when_the_next_gain_would_be_small() {
        // Too little gained now.
        assert!(unconstrained_stalled(0.005, None, 0.01));
        assert!(!unconstrained_stalled(0.3, None, 0.01));
        // 2 % after 38 %: the next would be about 0.1 %.
        assert!(unconstrained_stalled(0.02, Some(0.38), 0.01));
        // 5 % after 10 %: about 2.5 % is still to come.
        assert!(!unconstrained_stalled(0.05, Some(0.10), 0.01));
        // Gains that grow never look stalled.
        assert!(!unconstrained_stalled(0.2, Some(0.1), 0.01));
    }

    #[test]
    fn a_projected_phase_has_recovered_within_min_progress_of_the_unconstrained_one() {
        assert!(!recovered(1.0, None, 0.01), "no unconstrained phase");
        assert!(recovered(1.0, Some(1.0), 0.01));
        assert!(recovered(1.0099, Some(1.0), 0.01));
        assert!(!recovered(1.0101, Some(1.0), 0.01));
    }

    #[test]
    fn projection_orders_and_bounds() {
        let mut s = vec![1.0, 5.0, 0.1, 2.0];
        project_sigmas(&mut s, 0.3, 40.0, 1.1);
        for p in s.windows(2) {
            assert!(p[0] >= 1.1 * p[1] * (1.0 - 1e-12), "{s:?}");
        }
        assert!(s[3] >= 0.3 - 1e-12 && s[0] <= 40.0 + 1e-9);
        // Feasible points are fixed points.
        let mut f = vec![20.0, 5.0, 1.0, 0.5];
        let g = f.clone();
        project_sigmas(&mut f, 0.3, 40.0, 1.1);
        for (a, b) in f.iter().zip(&g) {
            assert!((a - b).abs() < 1e-12);
        }
        // Upper bound pushes the whole chain down.
        let mut u = vec![100.0, 99.0];
        project_sigmas(&mut u, 0.3, 10.0, 2.0);
        assert!(
            (u[0] - 10.0).abs() < 1e-9 && (u[1] - 5.0).abs() < 1e-9,
            "{u:?}"
        );
    }
}
