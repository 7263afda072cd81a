//! The forward model (method.md eq. 8) on one fit region, its adjoint and
//! its derivative with respect to the widths.
//!
//! `L_l = ½ Σ_h G_h ∗ (W_h ⊙ Ê_l) + ½ Σ_h W_h ⊙ (G_h ∗ Ê_l)`, with zero light
//! and zero material outside the region (see `conv`; the grid's padding
//! lets through only the kernel tails that `gaussian`'s "Grid" bounds). The residual of
//! pattern `l` is `D_l = M ⊙ (L_l - I_l)` for the validity mask `M`, and
//! the objective `F = ½ Σ_l ‖D_l‖²`.
//!
//! Layout: a stack of planes is one flat `Vec`, plane `i` at
//! `[i·n, (i+1)·n)` (`n` pixels, row-major). Weights: `ng` planes. Pattern
//! data: `r` planes. Gathered irradiance `C_hl = G_h ∗ Ê_l`: plane `h·r + l`.
//! Spectra: `spec_len` complex values per plane.
//!
//! Parallelism: over patterns (forward) or over Gaussians (adjoint,
//! gradients), each output plane computed by exactly one task in a fixed
//! order, and every reduction summed per plane then in index order, so
//! results are bit-identical whatever the number of threads.

use super::conv::{Band, Conv2, Workspace};
use super::direct;
use super::gaussian::{self, WidthBound};
use super::real::Real;
use rayon::prelude::*;
use rustfft::num_complex::Complex;
use std::ops::{Deref, DerefMut};
use std::sync::Mutex;

/// Kernel spectra for one set of widths, on the problem's FFT grid.
#[derive(Clone, Debug)]
pub struct Kernels<T> {
    pub sigmas: Vec<f64>,
    /// Per Gaussian: x and y spectra of `g`, and of `∂g/∂σ`.
    pub gx: Vec<Vec<T>>,
    pub gy: Vec<Vec<T>>,
    pub dgx: Vec<Vec<T>>,
    pub dgy: Vec<Vec<T>>,
    /// Per Gaussian: the bins where `g` or `σ ∂g/∂σ` is not negligible.
    pub band: Vec<Band>,
    /// Per Gaussian: the centre tap `G(0, 0)` and `Σ G²` of the 2-D kernel.
    pub centre: Vec<f64>,
    pub energy: Vec<f64>,
    /// Per Gaussian: its one-sided taps where it is narrow enough to
    /// convolve in space (`direct`); `None`: by FFT.
    pub direct: Vec<Option<Vec<T>>>,
}

impl<T> Kernels<T> {
    /// Whether kernel `h` is the unit impulse (width 0: the surface
    /// reflection), whose convolutions are the identity and cost nothing.
    pub fn is_impulse(&self, h: usize) -> bool {
        self.sigmas[h] == 0.0
    }
}

/// The pattern data of one fit, after compression and scaling.
pub struct Problem<T: Real> {
    pub w: usize,
    pub h: usize,
    pub n: usize,
    pub ng: usize,
    /// Kernel support radius (fixed for the problem, from the σ bound).
    pub radius: usize,
    pub conv: Conv2<T>,
    /// Irradiance planes Ê_l (r of them).
    pub e: Vec<T>,
    /// Their spectra.
    pub e_hat: Vec<Complex<T>>,
    /// Observed planes I_l, already multiplied by the mask.
    pub target: Vec<T>,
    /// Validity mask, 1 or 0 per pixel.
    pub mask: Vec<T>,
    /// Number of pattern planes.
    pub r: usize,
    pool: Mutex<Vec<Scratch<T>>>,
}

/// Splits a flat stack into planes of `n`.
fn plane<T>(v: &[T], i: usize, n: usize) -> &[T] {
    &v[i * n..(i + 1) * n]
}

/// `Σ a·b` in f64 over fixed chunks, summed in order (thread-count
/// independent).
pub fn dot<T: Real>(a: &[T], b: &[T]) -> f64 {
    const CHUNK: usize = 1 << 14;
    let parts: Vec<f64> = a
        .par_chunks(CHUNK)
        .zip(b.par_chunks(CHUNK))
        .map(|(x, y)| x.iter().zip(y).map(|(&p, &q)| (p * q).f64()).sum::<f64>())
        .collect();
    parts.iter().sum()
}

impl<T: Real> Problem<T> {
    /// `e`, `target`: `r` planes of `w·h`; `mask`: `w·h`, 1 = valid. Taps
    /// reach `bound.radius`; the grid pads the region by `bound.pad`.
    pub fn new(
        w: usize,
        h: usize,
        ng: usize,
        bound: WidthBound,
        e: Vec<T>,
        target: Vec<T>,
        mask: Vec<T>,
    ) -> Problem<T> {
        let n = w * h;
        let r = e.len() / n.max(1);
        let conv = Conv2::new(
            w,
            h,
            bound.pad.min(w.saturating_sub(1)),
            bound.pad.min(h.saturating_sub(1)),
        );
        let radius = bound.radius;
        let spec = conv.spec_len();
        let mut e_hat = vec![Complex::default(); r * spec];
        e_hat
            .par_chunks_mut(spec)
            .zip(e.par_chunks(n))
            .for_each_init(|| conv.workspace(), |ws, (s, x)| conv.forward(x, s, ws));
        let target: Vec<T> = target
            .par_chunks(n)
            .flat_map_iter(|t| t.iter().zip(&mask).map(|(&a, &m)| a * m))
            .collect();
        Problem {
            w,
            h,
            n,
            ng,
            radius,
            conv,
            e,
            e_hat,
            target,
            mask,
            r,
            pool: Mutex::new(Vec::new()),
        }
    }

    pub fn spec_len(&self) -> usize {
        self.conv.spec_len()
    }

    /// Kernel spectra for `sigmas`, with the inverse transform's `1/(px·py)`
    /// folded into the x spectra (of `g` and of `∂g/∂σ`). Bins where the
    /// spectra fall below `ε/100` of their peak (`ε` the precision of `T`)
    /// are dropped: they change no result beyond rounding.
    pub fn kernels(&self, sigmas: &[f64]) -> Kernels<T> {
        let c = &self.conv;
        let rx = self.radius.min(self.w.saturating_sub(1));
        let ry = self.radius.min(self.h.saturating_sub(1));
        let inv = 1.0 / (c.px * c.py) as f64;
        let mut k = Kernels {
            sigmas: sigmas.to_vec(),
            gx: vec![],
            gy: vec![],
            dgx: vec![],
            dgy: vec![],
            band: vec![],
            centre: vec![],
            energy: vec![],
            direct: vec![],
        };
        let floor = T::epsilon().f64() * 1e-2;
        for &s in sigmas {
            let tx = gaussian::taps(s, rx);
            let ty = gaussian::taps(s, ry);
            let sq = |g: &[f64]| g[0] * g[0] + 2.0 * g[1..].iter().map(|v| v * v).sum::<f64>();
            k.centre.push(tx.g[0] * ty.g[0]);
            k.energy.push(sq(&tx.g) * sq(&ty.g));
            let cv = |v: &[f64], f: f64| v.iter().map(|&x| T::of(x * f)).collect::<Vec<T>>();
            let (sx, dsx) = (
                gaussian::spectrum(&tx.g, c.px, c.nkx),
                gaussian::spectrum(&tx.dg, c.px, c.nkx),
            );
            let (sy, dsy) = (
                gaussian::spectrum(&ty.g, c.py, c.py),
                gaussian::spectrum(&ty.dg, c.py, c.py),
            );
            let env = |g: &[f64], dg: &[f64]| -> Vec<f64> {
                g.iter()
                    .zip(dg)
                    .map(|(a, b)| a.abs().max((s * b).abs()))
                    .collect()
            };
            k.band
                .push(Band::of(&env(&sx, &dsx), &env(&sy, &dsy), floor));
            k.gx.push(cv(&sx, inv));
            k.dgx.push(cv(&dsx, inv));
            k.gy.push(cv(&sy, 1.0));
            k.dgy.push(cv(&dsy, 1.0));
            k.direct
                .push(direct_taps(s, &tx.g, &ty.g, floor).map(|g| cv(g, 1.0)));
        }
        k
    }

    /// Scratch for one task, from the problem's pool (allocating big
    /// buffers per call costs page faults comparable to the FFTs).
    pub(crate) fn ws(&self) -> Pooled<'_, T> {
        let s = self.pool.lock().ok().and_then(|mut p| p.pop());
        Pooled {
            pool: &self.pool,
            s: Some(s.unwrap_or_else(|| Scratch {
                ws: self.conv.workspace(),
                a: self.conv.zero_spectrum(),
                x: vec![T::zero(); self.n],
                y: vec![T::zero(); self.n],
                t: vec![T::zero(); self.n],
            })),
        }
    }

    /// `C_hl = G_h ∗ Ê_l` for every Gaussian and pattern (`ng·r` planes).
    pub fn gathered(&self, k: &Kernels<T>) -> Vec<T> {
        let mut c = Vec::new();
        self.gathered_into(k, &mut c);
        c
    }

    /// [`Self::gathered`] into `c`, whose storage is reused: every plane is
    /// written whole, so what it held does not matter.
    pub fn gathered_into(&self, k: &Kernels<T>, c: &mut Vec<T>) {
        let (n, r) = (self.n, self.r);
        let spec = self.spec_len();
        c.resize(self.ng * r * n, T::zero());
        c.par_chunks_mut(n).enumerate().for_each_init(
            || self.ws(),
            |s, (i, out)| {
                let (h, l) = (i / r, i % r);
                if k.is_impulse(h) {
                    out.copy_from_slice(plane(&self.e, l, n));
                    return;
                }
                if let Some(g) = &k.direct[h] {
                    direct::convolve(plane(&self.e, l, n), out, self.w, self.h, g, &mut s.t);
                    return;
                }
                self.conv.inverse_mul(
                    plane(&self.e_hat, l, spec),
                    &k.gx[h],
                    &k.gy[h],
                    &k.band[h],
                    out,
                    &mut s.ws,
                );
            },
        );
    }

    /// The mean over weights of the diagonal of the data term's Hessian
    /// `AᵀA`: for weight `(h, x)`, `Σ_l ¼ Ê_l(x)² ΣG_h² + ½ M(x) G_h(0)
    /// Ê_l(x) C_hl(x) + ¼ M(x) C_hl(x)²` (the region's border ignored).
    /// The scale priors are measured in.
    pub fn mean_curvature(&self, k: &Kernels<T>, c: &[T]) -> f64 {
        let (n, r, ng) = (self.n, self.r, self.ng);
        let per: Vec<f64> = (0..ng * r)
            .into_par_iter()
            .map(|i| {
                let (h, l) = (i / r, i % r);
                let e = plane(&self.e, l, n);
                let ch = plane(c, i, n);
                let (mut ee, mut ec, mut cc) = (0.0, 0.0, 0.0);
                for ((&ev, &cv), &m) in e.iter().zip(ch).zip(&self.mask) {
                    let (ev, cv, m) = (ev.f64(), cv.f64(), m.f64());
                    ee += ev * ev;
                    ec += m * ev * cv;
                    cc += m * cv * cv;
                }
                0.25 * ee * k.energy[h] + 0.5 * k.centre[h] * ec + 0.25 * cc
            })
            .collect();
        per.iter().sum::<f64>() / (ng * n) as f64
    }

    /// `out = M ⊙ A(w)` (the masked model, linear in `w`) and, where
    /// `out_hat` is given, its spectra (a prediction needs only the
    /// images).
    pub fn apply(
        &self,
        k: &Kernels<T>,
        c: &[T],
        w: &[T],
        out: &mut [T],
        out_hat: Option<&mut [Complex<T>]>,
    ) {
        let (n, spec) = (self.n, self.spec_len());
        match out_hat {
            Some(out_hat) => out
                .par_chunks_mut(n)
                .zip(out_hat.par_chunks_mut(spec))
                .enumerate()
                .for_each_init(
                    || self.ws(),
                    |s, (l, (o, oh))| {
                        self.model_of(k, c, w, l, s, o);
                        self.conv.forward(o, oh, &mut s.ws);
                    },
                ),
            None => out
                .par_chunks_mut(n)
                .enumerate()
                .for_each_init(|| self.ws(), |s, (l, o)| self.model_of(k, c, w, l, s, o)),
        }
    }

    /// Pattern `l`'s plane of [`Self::apply`] into `o`, on scratch `s`.
    fn model_of(
        &self,
        k: &Kernels<T>,
        c: &[T],
        w: &[T],
        l: usize,
        s: &mut Scratch<T>,
        o: &mut [T],
    ) {
        let (n, r, ng) = (self.n, self.r, self.ng);
        let half = T::of(0.5);
        let el = plane(&self.e, l, n);
        let Scratch { ws, a, x, y, t } = s;
        // The spectral kernels' sum is zero beyond their widest band (the
        // narrowest of them): neither cleared nor transformed there.
        let cols = spectral_cols(k);
        a[..cols * self.conv.py].fill(Complex::default());
        let spectral = |hh: usize| !k.is_impulse(hh) && k.direct[hh].is_none();
        // x = W_h ⊙ Ê_l
        let weighted = |x: &mut [T], hh: usize| {
            for ((xv, &p), &q) in x.iter_mut().zip(plane(w, hh, n)).zip(el) {
                *xv = p * q;
            }
        };
        for hh in (0..ng).filter(|&hh| spectral(hh)) {
            weighted(x, hh);
            self.conv
                .forward_mul_add(x, a, &k.gx[hh], &k.gy[hh], &k.band[hh], ws);
        }
        if cols > 0 {
            self.conv.inverse(a, cols, o, ws);
        } else {
            o.fill(T::zero());
        }
        for hh in 0..ng {
            let Some(g) = &k.direct[hh] else { continue };
            weighted(x, hh);
            direct::convolve(x, y, self.w, self.h, g, t);
            for (v, &c) in o.iter_mut().zip(y.iter()) {
                *v += c;
            }
        }
        for v in o.iter_mut() {
            *v *= half;
        }
        // The impulse's `G ∗ (W ⊙ Ê)` is `W ⊙ Ê`: no transform.
        for hh in (0..ng).filter(|&hh| k.is_impulse(hh)) {
            let wh = plane(w, hh, n);
            for ((v, &a), &b) in o.iter_mut().zip(wh).zip(el) {
                *v += half * a * b;
            }
        }
        for hh in 0..ng {
            let wh = plane(w, hh, n);
            let ch = plane(c, hh * r + l, n);
            for ((v, &a), &b) in o.iter_mut().zip(wh).zip(ch) {
                *v += half * a * b;
            }
        }
        for (v, &m) in o.iter_mut().zip(&self.mask) {
            *v *= m;
        }
    }

    /// `grad = Aᵀ d` for a masked data-space stack `d` with spectra `d_hat`.
    pub fn adjoint(&self, k: &Kernels<T>, c: &[T], d: &[T], d_hat: &[Complex<T>], grad: &mut [T]) {
        let (n, r) = (self.n, self.r);
        let spec = self.spec_len();
        let half = T::of(0.5);
        grad.par_chunks_mut(n).enumerate().for_each_init(
            || self.ws(),
            |s, (hh, g)| {
                g.fill(T::zero());
                let Scratch { ws, x, t, .. } = &mut **s;
                for l in 0..r {
                    let dl = plane(d, l, n);
                    // The impulse's `G ∗ D` is `D` itself.
                    let blurred: &[T] = if k.is_impulse(hh) {
                        dl
                    } else {
                        if let Some(g) = &k.direct[hh] {
                            direct::convolve(dl, x, self.w, self.h, g, t);
                        } else {
                            self.conv.inverse_mul(
                                plane(d_hat, l, spec),
                                &k.gx[hh],
                                &k.gy[hh],
                                &k.band[hh],
                                x,
                                ws,
                            );
                        }
                        x
                    };
                    let el = plane(&self.e, l, n);
                    let ch = plane(c, hh * r + l, n);
                    for ((((gv, &ev), &xv), &dv), &cv) in
                        g.iter_mut().zip(el).zip(blurred).zip(dl).zip(ch)
                    {
                        *gv += half * (ev * xv + dv * cv);
                    }
                }
            },
        );
    }

    /// `∂F/∂σ_h` at weights `w` for the masked residual `d` (spectra
    /// `d_hat`): `Σ_l ½⟨D_l, G'_h ∗ (W_h Ê_l)⟩ + ½⟨D_l W_h, G'_h ∗ Ê_l⟩`,
    /// both evaluated in the frequency domain (Parseval).
    pub fn sigma_gradient(
        &self,
        k: &Kernels<T>,
        w: &[T],
        d: &[T],
        d_hat: &[Complex<T>],
    ) -> Vec<f64> {
        let (n, r, ng) = (self.n, self.r, self.ng);
        let spec = self.spec_len();
        (0..ng)
            .into_par_iter()
            .map_init(
                || self.ws(),
                |s, hh| {
                    if k.is_impulse(hh) {
                        return 0.0;
                    }
                    let wh = plane(w, hh, n);
                    let mut total = 0.0;
                    let kd = [&k.gx[hh][..], &k.gy[hh][..], &k.dgx[hh][..], &k.dgy[hh][..]];
                    let Scratch { ws, x, .. } = &mut **s;
                    for l in 0..r {
                        let el = plane(&self.e, l, n);
                        let dl = plane(d, l, n);
                        for ((xv, &a), &b) in x.iter_mut().zip(wh).zip(el) {
                            *xv = a * b;
                        }
                        let blur = self.conv.forward_inner_deriv(
                            x,
                            plane(d_hat, l, spec),
                            kd,
                            &k.band[hh],
                            ws,
                        );
                        for ((xv, &a), &b) in x.iter_mut().zip(wh).zip(dl) {
                            *xv = a * b;
                        }
                        let local = self.conv.forward_inner_deriv(
                            x,
                            plane(&self.e_hat, l, spec),
                            kd,
                            &k.band[hh],
                            ws,
                        );
                        // The kernels carry 1/(px·py), which is exactly
                        // Parseval's factor for an unnormalised DFT.
                        total += 0.5 * (blur + local);
                    }
                    total
                },
            )
            .collect()
    }

    /// Residual `d = M ⊙ (A w) - M ⊙ I` from `aw = M ⊙ A w`, with spectra.
    pub fn residual_from(
        &self,
        aw: &[T],
        aw_hat: &[Complex<T>],
        d: &mut [T],
        d_hat: &mut [Complex<T>],
        target_hat: &[Complex<T>],
    ) {
        d.par_iter_mut()
            .zip(aw.par_iter().zip(self.target.par_iter()))
            .for_each(|(o, (&a, &t))| *o = a - t);
        d_hat
            .par_iter_mut()
            .zip(aw_hat.par_iter().zip(target_hat.par_iter()))
            .for_each(|(o, (&a, &t))| *o = a - t);
    }

    /// Spectra of the (masked) target planes.
    pub fn target_spectra(&self) -> Vec<Complex<T>> {
        let (n, spec) = (self.n, self.spec_len());
        let mut out = vec![Complex::default(); self.r * spec];
        out.par_chunks_mut(spec)
            .zip(self.target.par_chunks(n))
            .for_each_init(
                || self.conv.workspace(),
                |ws, (s, x)| self.conv.forward(x, s, ws),
            );
        out
    }
}

pub(crate) struct Scratch<T: Real> {
    pub ws: Workspace<T>,
    pub a: Vec<Complex<T>>,
    pub x: Vec<T>,
    pub y: Vec<T>,
    pub t: Vec<T>,
}

/// The spectrum columns that some kernel convolved by FFT reaches: the
/// widest of their bands.
fn spectral_cols<T>(k: &Kernels<T>) -> usize {
    (0..k.sigmas.len())
        .filter(|&h| !k.is_impulse(h) && k.direct[h].is_none())
        .map(|h| k.band[h].cols)
        .max()
        .unwrap_or(0)
}

/// Widest one-sided support convolved in space: beyond it (σ above about
/// 2.5 px) the band-limited transforms cost less.
const DIRECT_MAX_RADIUS: usize = 16;

/// The taps of a kernel to convolve in space, cut where they fall below
/// `floor` of the centre (the same precision as the spectra's band), if
/// that leaves at most [`DIRECT_MAX_RADIUS`] on both axes. `tx`, `ty`: its
/// one-sided taps to the problem's radius along x and y.
fn direct_taps<'a>(sigma: f64, tx: &'a [f64], ty: &[f64], floor: f64) -> Option<&'a [f64]> {
    if sigma == 0.0 {
        return None;
    }
    let cut = tx.iter().rposition(|&v| v >= floor * tx[0]).unwrap_or(0);
    if cut > DIRECT_MAX_RADIUS || cut >= ty.len() {
        return None;
    }
    Some(&tx[..=cut])
}

/// A scratch set lent by a problem's pool; returned on drop.
pub(crate) struct Pooled<'a, T: Real> {
    pool: &'a Mutex<Vec<Scratch<T>>>,
    s: Option<Scratch<T>>,
}

impl<T: Real> Deref for Pooled<'_, T> {
    type Target = Scratch<T>;
    fn deref(&self) -> &Scratch<T> {
        // Present from construction until drop.
        self.s.as_ref().unwrap_or_else(|| unreachable!())
    }
}

impl<T: Real> DerefMut for Pooled<'_, T> {
    fn deref_mut(&mut self) -> &mut Scratch<T> {
        self.s.as_mut().unwrap_or_else(|| unreachable!())
    }
}

impl<T: Real> Drop for Pooled<'_, T> {
    fn drop(&mut self) {
        if let (Some(s), Ok(mut p)) = (self.s.take(), self.pool.lock()) {
            p.push(s);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The grid pads the region by 5 widths while the taps reach 6.5: the
    /// light a kernel carries further along an axis wraps onto the far
    /// side, and that is no more than the Gaussian's one-sided tail beyond
    /// 5 widths, `Q(5) = 2.87e-7` of what enters.
    #[test]
    fn a_grid_padded_by_five_widths_wraps_only_the_tail_beyond_them() {
        let (w, h, sigma) = (64usize, 48usize, 6.0);
        // A line of light along the left edge, uniform material: the model
        // is `G ∗ E`, and what wraps lands on the right edge.
        let e: Vec<f64> = (0..w * h).map(|i| f64::from(i % w == 0)).collect();
        let ones = vec![1.0; w * h];
        let padded = WidthBound::full(sigma, w, h);
        let exact = WidthBound {
            pad: w - 1,
            ..padded
        };
        assert!(padded.pad < padded.radius);
        let predict = |bound| {
            let p = Problem::new(w, h, 1, bound, e.clone(), e.clone(), ones.clone());
            let k = p.kernels(&[sigma]);
            let c = p.gathered(&k);
            let mut out = vec![0.0; w * h];
            let mut out_hat = vec![Complex::default(); p.spec_len()];
            p.apply(&k, &c, &ones, &mut out, Some(&mut out_hat));
            (out, p.conv.px)
        };
        let ((a, grid_a), (b, grid_b)) = (predict(padded), predict(exact));
        assert!(grid_a < grid_b, "{grid_a} vs {grid_b}");
        // One unit of light enters in each row; about half leaves the region
        // through the left edge.
        let entering = h as f64;
        let kept: f64 = b.iter().sum();
        assert!(kept > 0.4 * entering, "{kept}");
        let wrapped: f64 = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum();
        assert!(wrapped > 0.0);
        assert!(wrapped <= 2.87e-7 * entering, "{wrapped} of {entering}");
    }
}
