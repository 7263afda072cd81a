//! The estimation objective (method.md §3) and its analytic gradients on
//! raw patterns (no compression, no scaling), generic over `f32`/`f64`.
//!
//! `F(W, σ) = ½ Σ_l Σ_x M(x) (L_l(x; W, σ) - I_l(x))²`
//!
//! `∂F/∂W_h = Σ_l ½ Ê_l ⊙ (G_h ∗ D_l) + ½ D_l ⊙ (G_h ∗ Ê_l)` and
//! `∂F/∂σ_h = Σ_l ½ ⟨D_l, ∂G_h/∂σ ∗ (W_h Ê_l)⟩ + ½ ⟨D_l W_h, ∂G_h/∂σ ∗ Ê_l⟩`
//! with `D_l = M ⊙ (L_l - I_l)`. The solver uses the same code on
//! compressed patterns; this type exists to check it (finite differences in
//! `f64`) and for callers that want to drive their own optimiser.

use super::gaussian::WidthBound;
use super::model::{dot, Problem};
use super::real::Real;
use super::EstimateError;
use rustfft::num_complex::Complex;

pub struct Objective<T: Real> {
    problem: Problem<T>,
}

/// Value and gradients at one point.
#[derive(Clone, Debug)]
pub struct Evaluation<T> {
    pub value: f64,
    /// `∂F/∂W`, `NG` planes.
    pub grad_w: Vec<T>,
    /// `∂F/∂σ_h`.
    pub grad_sigma: Vec<f64>,
}

impl<T: Real> Objective<T> {
    /// A `width x height` region with `gaussians` Gaussians; `irradiance`
    /// and `observed` hold one plane per pattern (row-major), `mask` one
    /// flag per pixel (`None`: all valid); `sigma_max` bounds the widths
    /// that will be evaluated (it fixes the kernel support).
    pub fn new(
        width: usize,
        height: usize,
        gaussians: usize,
        irradiance: &[Vec<T>],
        observed: &[Vec<T>],
        mask: Option<&[bool]>,
        sigma_max: f64,
    ) -> Result<Objective<T>, EstimateError> {
        let n = width * height;
        if gaussians == 0 {
            return Err(EstimateError::NoGaussians);
        }
        if observed.len() != irradiance.len() {
            return Err(EstimateError::Count {
                what: "observed",
                got: observed.len(),
                expected: irradiance.len(),
            });
        }
        let sizes = irradiance
            .iter()
            .map(|p| ("irradiance", p.len()))
            .chain(observed.iter().map(|p| ("observed", p.len())))
            .chain(mask.map(|m| ("validity mask", m.len())));
        for (index, (what, len)) in sizes.enumerate() {
            if len != n {
                return Err(EstimateError::Size {
                    what,
                    index: index % irradiance.len().max(1),
                    got_w: len,
                    got_h: 1,
                    want_w: width,
                    want_h: height,
                });
            }
        }
        let m: Vec<T> = match mask {
            Some(m) => m
                .iter()
                .map(|&b| if b { T::one() } else { T::zero() })
                .collect(),
            None => vec![T::one(); n],
        };
        let flat = |s: &[Vec<T>]| s.iter().flat_map(|p| p.iter().copied()).collect::<Vec<T>>();
        let bound = WidthBound::full(sigma_max, width, height);
        Ok(Objective {
            problem: Problem::new(
                width,
                height,
                gaussians,
                bound,
                flat(irradiance),
                flat(observed),
                m,
            ),
        })
    }

    /// The model `M ⊙ L_l` for every pattern (one flat stack).
    pub fn predict(&self, w: &[T], sigmas: &[f64]) -> Vec<T> {
        let p = &self.problem;
        let k = p.kernels(sigmas);
        let c = p.gathered(&k);
        let mut out = vec![T::zero(); p.r * p.n];
        let mut out_hat = vec![Complex::default(); p.r * p.spec_len()];
        p.apply(&k, &c, w, &mut out, Some(&mut out_hat));
        out
    }

    pub fn value(&self, w: &[T], sigmas: &[f64]) -> f64 {
        let l = self.predict(w, sigmas);
        let d: Vec<T> = l
            .iter()
            .zip(&self.problem.target)
            .map(|(&a, &b)| a - b)
            .collect();
        0.5 * dot(&d, &d)
    }

    pub fn evaluate(&self, w: &[T], sigmas: &[f64]) -> Evaluation<T> {
        let p = &self.problem;
        let k = p.kernels(sigmas);
        let c = p.gathered(&k);
        let mut aw = vec![T::zero(); p.r * p.n];
        let mut aw_hat = vec![Complex::default(); p.r * p.spec_len()];
        p.apply(&k, &c, w, &mut aw, Some(&mut aw_hat));
        let mut d = vec![T::zero(); p.r * p.n];
        let mut d_hat = vec![Complex::default(); p.r * p.spec_len()];
        p.residual_from(&aw, &aw_hat, &mut d, &mut d_hat, &p.target_spectra());
        let mut grad_w = vec![T::zero(); p.ng * p.n];
        p.adjoint(&k, &c, &d, &d_hat, &mut grad_w);
        Evaluation {
            value: 0.5 * dot(&d, &d),
            grad_w,
            grad_sigma: p.sigma_gradient(&k, w, &d, &d_hat),
        }
    }
}
