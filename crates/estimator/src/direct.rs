//! Linear 2-D convolution of a `w x h` region by a separable, symmetric
//! kernel with few taps, in space: for the narrow Gaussians, whose spectra
//! fill the whole FFT grid (no band to skip), a row pass and a column pass
//! of `2R + 1` taps cost a fraction of a forward and an inverse transform
//! on the padded grid. Zero outside the region, as in `conv`: the two give
//! the same operator, up to the taps below `f32`'s resolution that are
//! dropped here.
//!
//! Single-threaded on caller-owned scratch; every sum is taken in a fixed
//! order, so results do not depend on the thread count.

use super::real::Real;

/// `out = G ∗ x` for one-sided taps `g` (`g[0]` the centre tap), `t` scratch
/// of `w·h`.
pub fn convolve<T: Real>(x: &[T], out: &mut [T], w: usize, h: usize, g: &[T], t: &mut [T]) {
    // The default x86-64 target has 4-lane vectors; these loops are all
    // vector work, so use 8 lanes where the CPU has them. Each sum is the
    // same sequence of IEEE operations either way (no contraction into
    // FMA), so the result does not depend on which path ran.
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, checked just above.
        unsafe { convolve_avx2(x, out, w, h, g, t) };
        return;
    }
    convolve_any(x, out, w, h, g, t);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn convolve_avx2<T: Real>(x: &[T], out: &mut [T], w: usize, h: usize, g: &[T], t: &mut [T]) {
    convolve_any(x, out, w, h, g, t);
}

#[inline(always)]
fn convolve_any<T: Real>(x: &[T], out: &mut [T], w: usize, h: usize, g: &[T], t: &mut [T]) {
    debug_assert_eq!(x.len(), w * h);
    let r = g.len() - 1;
    // The kernel is symmetric: each tap multiplies the sum of the two
    // pixels it reaches (`g_k (x_{-k} + x_k)`), half the products and one
    // pass over the output per tap instead of two. A pixel outside the
    // region is zero, and `g_k (x + 0)` is exactly `g_k x`.
    let mut padded = vec![T::zero(); w + 2 * r];
    for (src, dst) in x.chunks_exact(w).zip(t.chunks_exact_mut(w)) {
        padded[r..r + w].copy_from_slice(src);
        for (d, &s) in dst.iter_mut().zip(src) {
            *d = g[0] * s;
        }
        for (k, &gk) in g.iter().enumerate().skip(1) {
            let (before, after) = (&padded[r - k..r - k + w], &padded[r + k..r + k + w]);
            for ((d, &a), &b) in dst.iter_mut().zip(before).zip(after) {
                *d += gk * (a + b);
            }
        }
    }
    let row = |y: usize| &t[y * w..(y + 1) * w];
    for y in 0..h {
        let dst = &mut out[y * w..(y + 1) * w];
        for (d, &s) in dst.iter_mut().zip(row(y)) {
            *d = g[0] * s;
        }
        for (k, &gk) in g.iter().enumerate().skip(1) {
            match (y.checked_sub(k), (y + k < h).then_some(y + k)) {
                (Some(a), Some(b)) => {
                    for ((d, &u), &v) in dst.iter_mut().zip(row(a)).zip(row(b)) {
                        *d += gk * (u + v);
                    }
                }
                (Some(one), None) | (None, Some(one)) => {
                    for (d, &u) in dst.iter_mut().zip(row(one)) {
                        *d += gk * u;
                    }
                }
                (None, None) => {}
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::{Band, Conv2};

    #[test]
    fn equals_the_zero_padded_fft_convolution() {
        for (w, h) in [(23, 17), (5, 3), (2, 9)] {
            equals_the_definition_and_the_fft_on(w, h);
        }
    }

    /// On a `w x h` region, which may be narrower than the kernel.
    fn equals_the_definition_and_the_fft_on(w: usize, h: usize) {
        let g = [0.4f64, 0.2, 0.08, 0.02];
        let x: Vec<f64> = (0..w * h)
            .map(|i| ((i * 7919) % 101) as f64 / 101.0)
            .collect();
        let mut direct = vec![0.0; w * h];
        let mut t = vec![0.0; w * h];
        convolve(&x, &mut direct, w, h, &g, &mut t);
        // By definition, pixel by pixel.
        let tap = |k: isize| g.get(k.unsigned_abs()).copied().unwrap_or(0.0);
        for y in 0..h as isize {
            for x0 in 0..w as isize {
                let mut s = 0.0;
                for yy in 0..h as isize {
                    for xx in 0..w as isize {
                        s += tap(xx - x0) * tap(yy - y) * x[(yy * w as isize + xx) as usize];
                    }
                }
                let d = direct[(y * w as isize + x0) as usize];
                assert!((d - s).abs() < 1e-12, "({x0}, {y}): {d} vs {s}");
            }
        }
        // And as the FFT path computes it, where the region holds the
        // kernel (the problem clips the taps to the region otherwise).
        if w <= 3 || h <= 3 {
            return;
        }
        let conv = Conv2::<f64>::new(w, h, 3, 3);
        let spec = |n: usize, len: usize| crate::gaussian::spectrum(&g, n, len);
        let inv = 1.0 / (conv.px * conv.py) as f64;
        let gx: Vec<f64> = spec(conv.px, conv.nkx).iter().map(|v| v * inv).collect();
        let gy = spec(conv.py, conv.py);
        let mut s = conv.zero_spectrum();
        let mut ws = conv.workspace();
        conv.forward(&x, &mut s, &mut ws);
        let mut fft = vec![0.0; w * h];
        conv.inverse_mul(
            &s,
            &gx,
            &gy,
            &Band::full(conv.nkx, conv.py),
            &mut fft,
            &mut ws,
        );
        for (a, b) in direct.iter().zip(&fft) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
    }
}
