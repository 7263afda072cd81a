//! A frequency-domain block preconditioner for the weight step.
//!
//! Why: the Hessian `AᵀA` couples the `NG` weights of a pixel differently at
//! each spatial frequency `ω` of a weight perturbation. Two wide Gaussians
//! look alike pixel by pixel (both gather almost only the DC of the
//! patterns) and differ only for perturbations at frequencies near `1/σ`,
//! so no per-pixel block approximates the Hessian (condition numbers
//! ~10⁴ remain). For stationary irradiance the Hessian is block-circulant:
//! a mode `e^{iωx}` of Gaussian `h` produces, for pattern `l` with spectrum
//! `Ê_l`, `½ Σ_f Ê_l(f) (Ĝ_h(ω+f) + Ĝ_h(f)) e^{i(ω+f)x}`, so
//!
//! `H̃(ω)_{hh'} = ¼ Σ_f S(f) (Ĝ_h(ω+f) + Ĝ_h(f)) (Ĝ_h'(ω+f) + Ĝ_h'(f))`,
//! `S(f) = Σ_l |Ê_l(f)|²` (up to the DFT's normalisation).
//!
//! The sum over `f` is a sum of convolutions of functions of frequency, so
//! all `NG(NG+1)/2` symbols cost one FFT each (products in space). The
//! preconditioner is `D^{-½} F⁻¹ H̃(ω)⁻¹ F D^{-½}`, with `D` the local
//! irradiance energy (vignetting) relative to its mean, and a small ridge on
//! `H̃(ω)` for the directions the data do not determine.

use super::gaussian;
use super::model::Problem;
use super::prior::Prior;
use super::real::Real;
use rayon::prelude::*;
use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};
use std::sync::Arc;

pub struct Precond<T: Real> {
    ng: usize,
    /// The widths it was built for.
    sigmas: Vec<f64>,
    /// Packed upper triangle of `H̃(ω)⁻¹` per half-spectrum bin.
    inv: Vec<T>,
    /// `D^{-½}` per pixel.
    scale: Vec<T>,
}

fn tri(i: usize, j: usize, ng: usize) -> usize {
    let (i, j) = if i <= j { (i, j) } else { (j, i) };
    i * ng - i * (i + 1) / 2 + j
}

/// Plans for full-grid complex 2-D transforms of `px x py` (row-major, x
/// fastest), unnormalised.
struct Fft2 {
    px: usize,
    py: usize,
    fx: Arc<dyn Fft<f64>>,
    fy: Arc<dyn Fft<f64>>,
    ix: Arc<dyn Fft<f64>>,
    iy: Arc<dyn Fft<f64>>,
}

impl Fft2 {
    fn new(px: usize, py: usize) -> Fft2 {
        let mut planner = FftPlanner::<f64>::new();
        Fft2 {
            px,
            py,
            fx: planner.plan_fft_forward(px),
            fy: planner.plan_fft_forward(py),
            ix: planner.plan_fft_inverse(px),
            iy: planner.plan_fft_inverse(py),
        }
    }

    /// Transforms of two real even functions at once: `f(i)` and `g(i)` on
    /// the grid go in as the real and imaginary parts; as the transform of
    /// a real even function is real (and even), the real and imaginary
    /// parts of the result are the two transforms. With `half`, only bins
    /// `kx < nkx` come back, laid out `[kx·py + ky]` (the half spectrum);
    /// otherwise the whole grid, row-major. Single-threaded (callers run
    /// several in parallel).
    fn even_pair(
        &self,
        f: impl Fn(usize) -> f64,
        g: impl Fn(usize) -> f64,
        inverse: bool,
        half: Option<usize>,
    ) -> (Vec<f64>, Vec<f64>) {
        let (px, py) = (self.px, self.py);
        let (rows, cols) = if inverse {
            (&self.ix, &self.iy)
        } else {
            (&self.fx, &self.fy)
        };
        let mut buf: Vec<Complex<f64>> = (0..px * py).map(|i| Complex::new(f(i), g(i))).collect();
        for row in buf.chunks_mut(px) {
            rows.process(row);
        }
        let ncols = half.unwrap_or(px);
        // Column-major from here: t[x·py + y].
        let mut t = vec![Complex::default(); ncols * py];
        for (x, col) in t.chunks_mut(py).enumerate() {
            for (y, c) in col.iter_mut().enumerate() {
                *c = buf[y * px + x];
            }
            cols.process(col);
        }
        drop(buf);
        if half.is_some() {
            return (
                t.iter().map(|c| c.re).collect(),
                t.iter().map(|c| c.im).collect(),
            );
        }
        let mut a = vec![0.0; px * py];
        let mut b = vec![0.0; px * py];
        for (x, col) in t.chunks(py).enumerate() {
            for (y, c) in col.iter().enumerate() {
                a[y * px + x] = c.re;
                b[y * px + x] = c.im;
            }
        }
        (a, b)
    }
}

/// Periodised symmetric 1-D taps on a grid of `p`.
fn periodise(taps: &[f64], p: usize) -> Vec<f64> {
    let mut v = vec![0.0; p];
    v[0] += taps[0];
    for (k, &t) in taps.iter().enumerate().skip(1) {
        v[k % p] += t;
        v[(p - k % p) % p] += t;
    }
    v
}

/// Circular convolution of two length-`p` sequences (small p, direct).
fn circ_conv(a: &[f64], b: &[f64]) -> Vec<f64> {
    let p = a.len();
    let mut planner = FftPlanner::<f64>::new();
    let f = planner.plan_fft_forward(p);
    let i = planner.plan_fft_inverse(p);
    let mut x: Vec<Complex<f64>> = a.iter().map(|&v| Complex::new(v, 0.0)).collect();
    let mut y: Vec<Complex<f64>> = b.iter().map(|&v| Complex::new(v, 0.0)).collect();
    f.process(&mut x);
    f.process(&mut y);
    let mut z: Vec<Complex<f64>> = x.iter().zip(&y).map(|(a, b)| a * b).collect();
    i.process(&mut z);
    z.iter().map(|c| c.re / p as f64).collect()
}

impl<T: Real> Precond<T> {
    /// Builds the preconditioner for `problem` at widths `sigmas`. The
    /// symbol of `prior` (absolute) is added; `ridge` is a further ridge
    /// relative to the mean curvature, for directions neither data nor
    /// prior determine.
    pub fn new(problem: &Problem<T>, sigmas: &[f64], ridge: f64, prior: Prior) -> Precond<T> {
        let conv = &problem.conv;
        let (px, py, nkx) = (conv.px, conv.py, conv.nkx);
        let np = (px * py) as f64;
        let ng = sigmas.len();
        let (n, r) = (problem.n, problem.r);
        let spec = conv.spec_len();
        // S on the full grid from the half spectra of the patterns. The
        // weights live on the region only, a fraction w·h/(px·py) of the
        // periodic grid the symbol averages over: scale S back up so the
        // symbol is the curvature per weight of the region.
        let area = np / n as f64;
        let mut s_half = vec![0.0f64; spec];
        for l in 0..r {
            let eh = &problem.e_hat[l * spec..(l + 1) * spec];
            for (acc, v) in s_half.iter_mut().zip(eh) {
                *acc += (v.re.f64().powi(2) + v.im.f64().powi(2)) * area;
            }
        }
        let s_at = |kx: usize, ky: usize| -> f64 {
            if kx < nkx {
                s_half[kx * py + ky]
            } else {
                s_half[(px - kx) * py + (py - ky) % py]
            }
        };
        let rx = problem.radius.min(problem.w.saturating_sub(1));
        let ry = problem.radius.min(problem.h.saturating_sub(1));
        let taps_x: Vec<Vec<f64>> = sigmas.iter().map(|&s| gaussian::taps(s, rx).g).collect();
        let taps_y: Vec<Vec<f64>> = sigmas.iter().map(|&s| gaussian::taps(s, ry).g).collect();
        let spx: Vec<Vec<f64>> = taps_x
            .iter()
            .map(|t| gaussian::spectrum(t, px, px))
            .collect();
        let spy: Vec<Vec<f64>> = taps_y
            .iter()
            .map(|t| gaussian::spectrum(t, py, py))
            .collect();
        let gx: Vec<Vec<f64>> = taps_x.iter().map(|t| periodise(t, px)).collect();
        let gy: Vec<Vec<f64>> = taps_y.iter().map(|t| periodise(t, py)).collect();
        // Buffers are row-major px (x fastest) by py.
        let plans = Fft2::new(px, py);
        let s_full: Vec<f64> = (0..px * py).map(|i| s_at(i % px, i / px)).collect();
        // In space: S and S·Ĝ_h (all real and even), two per transform.
        let spectral = |k: usize, i: usize| -> f64 {
            let (kx, ky) = (i % px, i / px);
            match k {
                0 => s_full[i],
                h if h <= ng => s_full[i] * spx[h - 1][kx] * spy[h - 1][ky],
                _ => 0.0,
            }
        };
        let spaces: Vec<(Vec<f64>, Vec<f64>)> = (0..(ng + 1).div_ceil(2))
            .into_par_iter()
            .map(|j| {
                plans.even_pair(
                    |i| spectral(2 * j, i) / np,
                    |i| spectral(2 * j + 1, i) / np,
                    true,
                    None,
                )
            })
            .collect();
        let space = |k: usize| -> &[f64] {
            if k.is_multiple_of(2) {
                &spaces[k / 2].0
            } else {
                &spaces[k / 2].1
            }
        };
        let s_space = space(0);
        let u = |h: usize| space(h + 1);
        let nt = ng * (ng + 1) / 2;
        let pairs: Vec<(usize, usize)> = (0..ng)
            .flat_map(|h| (h..ng).map(move |h2| (h, h2)))
            .collect();
        let t4: Vec<f64> = pairs
            .par_iter()
            .map(|&(h, h2)| {
                let mut acc = 0.0;
                for (ky, (&a, &b)) in spy[h].iter().zip(&spy[h2]).enumerate() {
                    let row = &s_full[ky * px..(ky + 1) * px];
                    for ((&sv, &c), &d) in row.iter().zip(&spx[h]).zip(&spx[h2]) {
                        acc += sv * c * d * a * b;
                    }
                }
                acc
            })
            .collect();
        // Symbols on the half grid, two pairs per transform.
        let kx1: Vec<Vec<f64>> = pairs
            .iter()
            .map(|&(h, h2)| circ_conv(&gx[h], &gx[h2]))
            .collect();
        let ky1: Vec<Vec<f64>> = pairs
            .iter()
            .map(|&(h, h2)| circ_conv(&gy[h], &gy[h2]))
            .collect();
        let in_space = |k: usize, i: usize| -> f64 {
            let Some(&(h, h2)) = pairs.get(k) else {
                return 0.0;
            };
            let (x, y) = (i % px, i / px);
            s_space[i] * kx1[k][x] * ky1[k][y]
                + u(h)[i] * gx[h2][x] * gy[h2][y]
                + u(h2)[i] * gx[h][x] * gy[h][y]
        };
        let c = 0.25 / (np * np);
        // The half spectrum of pair k, from its transform.
        let finish = |k: usize, mut b: Vec<f64>| -> Vec<f64> {
            for v in &mut b {
                *v = c * (np * *v + t4[k]);
            }
            b
        };
        let mut symbols: Vec<Vec<f64>> = Vec::with_capacity(nt);
        let transformed: Vec<(Vec<f64>, Option<Vec<f64>>)> = (0..nt.div_ceil(2))
            .into_par_iter()
            .map(|j| {
                let (a, b) = plans.even_pair(
                    |i| in_space(2 * j, i),
                    |i| in_space(2 * j + 1, i),
                    false,
                    Some(nkx),
                );
                (
                    finish(2 * j, a),
                    (2 * j + 1 < nt).then(|| finish(2 * j + 1, b)),
                )
            })
            .collect();
        for (a, b) in transformed {
            symbols.push(a);
            symbols.extend(b);
        }
        // Invert per bin.
        let mean_diag: f64 = (0..ng)
            .map(|h| symbols[tri(h, h, ng)].iter().sum::<f64>() / spec as f64)
            .sum::<f64>()
            / ng as f64;
        let mut inv = vec![T::zero(); spec * nt];
        inv.par_chunks_mut(nt).enumerate().for_each_init(
            || vec![0.0; ng * ng],
            |a, (bin, out)| {
                let (kx, ky) = (bin / py, bin % py);
                let wx = std::f64::consts::TAU * kx as f64 / px as f64;
                let wy = std::f64::consts::TAU * ky as f64 / py as f64;
                let q = prior.symbol(ng, wx, wy);
                for i in 0..ng {
                    for j in 0..ng {
                        a[i * ng + j] = symbols[tri(i, j, ng)][bin] + q[i * ng + j];
                    }
                    a[i * ng + i] += ridge * mean_diag;
                }
                let ainv = super::linalg::spd_inverse(a, ng);
                for i in 0..ng {
                    for j in i..ng {
                        out[tri(i, j, ng)] = T::of(ainv[i * ng + j]);
                    }
                }
            },
        );
        // Local energy relative to the mean: irradiance squared.
        let mut energy = vec![0.0f64; n];
        for l in 0..r {
            for (acc, &v) in energy.iter_mut().zip(&problem.e[l * n..(l + 1) * n]) {
                *acc += v.f64().powi(2);
            }
        }
        let mean = energy.iter().sum::<f64>() / n as f64;
        let scale = energy
            .iter()
            .map(|&e| T::of((mean / e.max(1e-6 * mean)).sqrt()))
            .collect();
        Precond {
            ng,
            sigmas: sigmas.to_vec(),
            inv,
            scale,
        }
    }

    /// The widths this preconditioner was built for.
    pub fn sigmas(&self) -> &[f64] {
        &self.sigmas
    }

    /// Whether it was built on `problem`'s FFT grid and region (a fit
    /// that changes its width bound changes its grid).
    pub fn fits(&self, problem: &Problem<T>) -> bool {
        let ng = problem.ng;
        self.ng == ng
            && self.scale.len() == problem.n
            && self.inv.len() == problem.spec_len() * ng * (ng + 1) / 2
    }

    /// `z = P⁻¹ g` (both `NG` planes of the region).
    pub fn apply(&self, problem: &Problem<T>, g: &[T], z: &mut [T]) {
        let conv = &problem.conv;
        let (n, ng) = (problem.n, self.ng);
        let spec = conv.spec_len();
        let nt = ng * (ng + 1) / 2;
        let mut hat = vec![Complex::<T>::default(); ng * spec];
        hat.par_chunks_mut(spec).enumerate().for_each_init(
            || (conv.workspace(), vec![T::zero(); n]),
            |(ws, x), (h, out)| {
                for ((xv, &gv), &s) in x.iter_mut().zip(&g[h * n..(h + 1) * n]).zip(&self.scale) {
                    *xv = gv * s;
                }
                conv.forward(x, out, ws);
            },
        );
        // Per bin: ẑ = H̃⁻¹ ĝ, in place through a transposed view.
        const BINS: usize = 512;
        let chunks: Vec<Vec<Complex<T>>> = (0..spec.div_ceil(BINS))
            .into_par_iter()
            .map(|c| {
                let b0 = c * BINS;
                let b1 = (b0 + BINS).min(spec);
                let mut out = vec![Complex::<T>::default(); (b1 - b0) * ng];
                for bin in b0..b1 {
                    let m = &self.inv[bin * nt..(bin + 1) * nt];
                    for i in 0..ng {
                        let mut acc = Complex::<T>::default();
                        for j in 0..ng {
                            let v = hat[j * spec + bin];
                            let a = m[tri(i, j, ng)];
                            acc = Complex::new(acc.re + a * v.re, acc.im + a * v.im);
                        }
                        out[(bin - b0) * ng + i] = acc;
                    }
                }
                out
            })
            .collect();
        for (c, vals) in chunks.iter().enumerate() {
            for (k, v) in vals.chunks(ng).enumerate() {
                let bin = c * BINS + k;
                for i in 0..ng {
                    hat[i * spec + bin] = v[i];
                }
            }
        }
        let inv_np = T::of(1.0 / (conv.px * conv.py) as f64);
        z.par_chunks_mut(n)
            .zip(hat.par_chunks_mut(spec))
            .for_each_init(
                || conv.workspace(),
                |ws, (zp, hp)| {
                    conv.inverse(hp, conv.nkx, zp, ws);
                    for (zv, &s) in zp.iter_mut().zip(&self.scale) {
                        *zv *= s * inv_np;
                    }
                },
            );
    }
}

#[cfg(test)]
mod tests {
    use super::super::gaussian::WidthBound;
    use super::*;

    /// A later fit of the same region reuses the preconditioner (the
    /// refit after the held-out fit); one on another grid must not.
    #[test]
    fn a_preconditioner_fits_its_own_grid_and_no_other() {
        let (w, h, ng) = (24, 20, 2);
        let e: Vec<f32> = (0..2 * w * h).map(|i| 1.0 + (i % 7) as f32 * 0.1).collect();
        let mask = vec![1.0f32; w * h];
        let problem = |sigma_max| {
            let bound = WidthBound::full(sigma_max, w, h);
            Problem::new(w, h, ng, bound, e.clone(), e.clone(), mask.clone())
        };
        let narrow = problem(1.0);
        let none = Prior {
            ridge: 0.0,
            spatial: 0.0,
            across: 0.0,
        };
        let pc = Precond::new(&narrow, &[3.0, 1.0], 1e-6, none);
        assert!(pc.fits(&narrow));
        let wide = problem(3.0);
        assert_ne!(wide.spec_len(), narrow.spec_len());
        assert!(!pc.fits(&wide));
    }
}
