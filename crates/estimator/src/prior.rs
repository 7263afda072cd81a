//! Optional quadratic priors on the weights, `½ Wᵀ Q W`.
//!
//! - ridge `λ_r ‖W‖²`: the patterns leave directions of `W` undetermined
//!   (mixtures of widths with the same response at the probed frequencies);
//!   a small ridge picks the smallest weights among equally good fits,
//!   which keeps the solution away from `W = 0` and makes the weight step
//!   well conditioned;
//! - spatial `λ_s Σ_h ‖∇W_h‖²` (forward differences, no term across the
//!   region's border);
//! - across scales `λ_a Σ_h ‖W_h - W_{h+1}‖²` (smooth profiles).
//!
//! All three are translation invariant, so the preconditioner includes them
//! exactly (`symbol`). Weights here are absolute (solver units).

use super::real::Real;
use rayon::prelude::*;

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Prior {
    pub ridge: f64,
    pub spatial: f64,
    pub across: f64,
}

impl Prior {
    pub fn is_zero(&self) -> bool {
        self.ridge == 0.0 && self.spatial == 0.0 && self.across == 0.0
    }

    /// `out += Q w` for `ng` planes of `width x height`.
    pub fn apply_add<T: Real>(
        &self,
        w: &[T],
        out: &mut [T],
        ng: usize,
        width: usize,
        height: usize,
    ) {
        if self.is_zero() {
            return;
        }
        let n = width * height;
        let (lr, ls, la) = (T::of(self.ridge), T::of(self.spatial), T::of(self.across));
        out.par_chunks_mut(n).enumerate().for_each(|(h, o)| {
            let wh = &w[h * n..(h + 1) * n];
            for y in 0..height {
                for x in 0..width {
                    let i = y * width + x;
                    let v = wh[i];
                    let mut acc = lr * v;
                    if self.spatial != 0.0 {
                        let mut lap = T::zero();
                        if x > 0 {
                            lap += v - wh[i - 1];
                        }
                        if x + 1 < width {
                            lap += v - wh[i + 1];
                        }
                        if y > 0 {
                            lap += v - wh[i - width];
                        }
                        if y + 1 < height {
                            lap += v - wh[i + width];
                        }
                        acc += ls * lap;
                    }
                    if self.across != 0.0 {
                        let mut chain = T::zero();
                        if h > 0 {
                            chain += v - w[(h - 1) * n + i];
                        }
                        if h + 1 < ng {
                            chain += v - w[(h + 1) * n + i];
                        }
                        acc += la * chain;
                    }
                    o[i] += acc;
                }
            }
        });
    }

    /// `wᵀ Q w` (f64 accumulation, thread-count independent).
    pub fn quad<T: Real>(&self, w: &[T], ng: usize, width: usize, height: usize) -> f64 {
        if self.is_zero() {
            return 0.0;
        }
        let mut qw = vec![T::zero(); w.len()];
        self.apply_add(w, &mut qw, ng, width, height);
        super::model::dot(w, &qw)
    }

    /// The prior's `NG x NG` symbol at spatial frequency `(ωx, ωy)`
    /// (radians per pixel), row-major: what it adds to the Hessian symbol.
    pub fn symbol(&self, ng: usize, wx: f64, wy: f64) -> Vec<f64> {
        let mut m = vec![0.0; ng * ng];
        let lap = 4.0 - 2.0 * wx.cos() - 2.0 * wy.cos();
        for h in 0..ng {
            m[h * ng + h] += self.ridge + self.spatial * lap;
            if self.across != 0.0 {
                let deg = (h > 0) as usize + (h + 1 < ng) as usize;
                m[h * ng + h] += self.across * deg as f64;
                if h + 1 < ng {
                    m[h * ng + h + 1] -= self.across;
                    m[(h + 1) * ng + h] -= self.across;
                }
            }
        }
        m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quadratic_form_matches_its_definition() {
        let (w, h, ng) = (5usize, 4usize, 3usize);
        let n = w * h;
        let v: Vec<f64> = (0..ng * n).map(|i| ((i * 37) % 11) as f64 - 5.0).collect();
        let p = Prior {
            ridge: 0.3,
            spatial: 0.7,
            across: 1.1,
        };
        let mut direct = 0.0;
        for g in 0..ng {
            for y in 0..h {
                for x in 0..w {
                    let i = g * n + y * w + x;
                    direct += 0.3 * v[i] * v[i];
                    if x + 1 < w {
                        direct += 0.7 * (v[i] - v[i + 1]).powi(2);
                    }
                    if y + 1 < h {
                        direct += 0.7 * (v[i] - v[i + w]).powi(2);
                    }
                    if g + 1 < ng {
                        direct += 1.1 * (v[i] - v[i + n]).powi(2);
                    }
                }
            }
        }
        assert!((p.quad(&v, ng, w, h) - direct).abs() < 1e-9 * direct.abs());
    }
}
