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
    // vector work, so use 8 or 16 lanes where the CPU has them. Each sum
    // is the same sequence of IEEE operations on every path (no
    // contraction into FMA), so the result does not depend on which ran.
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            let f32s = (as_f32(x), as_f32(g), as_f32_mut(out), as_f32_mut(t));
            if let (Some(x), Some(g), Some(out), Some(t)) = f32s {
                // SAFETY: the CPU supports AVX-512F, checked just above.
                unsafe { avx512::convolve(x, out, w, h, g, t) };
                return;
            }
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2, checked just above.
            unsafe { convolve_avx2(x, out, w, h, g, t) };
            return;
        }
    }
    convolve_any(x, out, w, h, g, t);
}

/// `v` as `f32`s, where `T` is `f32` (the estimator's type; `f64` is for
/// tests, which take the portable path).
#[cfg(target_arch = "x86_64")]
fn as_f32<T: Real>(v: &[T]) -> Option<&[f32]> {
    // SAFETY: T is f32, so the slice is one of f32.
    (std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>())
        .then(|| unsafe { std::slice::from_raw_parts(v.as_ptr().cast::<f32>(), v.len()) })
}

#[cfg(target_arch = "x86_64")]
fn as_f32_mut<T: Real>(v: &mut [T]) -> Option<&mut [f32]> {
    // SAFETY: T is f32, so the slice is one of f32.
    (std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>())
        .then(|| unsafe { std::slice::from_raw_parts_mut(v.as_mut_ptr().cast::<f32>(), v.len()) })
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn convolve_avx2<T: Real>(x: &[T], out: &mut [T], w: usize, h: usize, g: &[T], t: &mut [T]) {
    convolve_any(x, out, w, h, g, t);
}

/// [`convolve_any`] on 16-lane `f32` vectors, with a group of [`GROUP`]
/// vectors of each output row held in registers over all taps: a tap
/// costs two loads per vector instead of three loads and a store, and the
/// groups' sums are independent, so they do not wait on each other.
/// Every output is `g₀·s`, then `+ g_k·(a + b)` (or `+ g_k·a` at the
/// region's edge) for `k = 1..`, as in [`convolve_any`].
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    const LANES: usize = 16;
    const GROUP: usize = 4;

    /// The lanes of each vector of the group at `x0` that lie inside a
    /// row of `w`.
    fn masks(x0: usize, w: usize) -> [__mmask16; GROUP] {
        std::array::from_fn(|j| {
            let start = x0 + j * LANES;
            match w.saturating_sub(start) {
                0 => 0,
                n if n >= LANES => 0xFFFF,
                n => ((1u32 << n) - 1) as __mmask16,
            }
        })
    }

    // The helpers below are `unsafe` for one reason: their callers must
    // run on a CPU with AVX-512F. `load` and `store` also need every
    // unmasked lane of the group at `p + i` to lie in the caller's buffer.

    /// The group at `p + i` (masked lanes read nothing).
    #[inline(always)]
    unsafe fn load(p: *const f32, i: usize, m: &[__mmask16; GROUP]) -> [__m512; GROUP] {
        std::array::from_fn(|j| unsafe {
            _mm512_maskz_loadu_ps(m[j], p.wrapping_add(i + j * LANES))
        })
    }

    #[inline(always)]
    unsafe fn store(p: *mut f32, i: usize, m: &[__mmask16; GROUP], acc: [__m512; GROUP]) {
        for (j, a) in acc.into_iter().enumerate() {
            unsafe { _mm512_mask_storeu_ps(p.wrapping_add(i + j * LANES), m[j], a) };
        }
    }

    /// `acc + g·v`: one product and one sum per lane.
    #[inline(always)]
    unsafe fn tap(acc: &mut [__m512; GROUP], g: __m512, v: [__m512; GROUP]) {
        for (a, v) in acc.iter_mut().zip(v) {
            *a = unsafe { _mm512_add_ps(*a, _mm512_mul_ps(g, v)) };
        }
    }

    #[inline(always)]
    unsafe fn sum(a: [__m512; GROUP], b: [__m512; GROUP]) -> [__m512; GROUP] {
        std::array::from_fn(|j| unsafe { _mm512_add_ps(a[j], b[j]) })
    }

    #[inline(always)]
    unsafe fn scale(g: __m512, v: [__m512; GROUP]) -> [__m512; GROUP] {
        std::array::from_fn(|j| unsafe { _mm512_mul_ps(g, v[j]) })
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn convolve(
        x: &[f32],
        out: &mut [f32],
        w: usize,
        h: usize,
        g: &[f32],
        t: &mut [f32],
    ) {
        debug_assert_eq!(x.len(), w * h);
        debug_assert!(out.len() >= w * h && t.len() >= w * h);
        let r = g.len() - 1;
        let gv: Vec<__m512> = g.iter().map(|&v| _mm512_set1_ps(v)).collect();
        let mut padded = vec![0.0f32; w + 2 * r];
        for (src, dst) in x.chunks_exact(w).zip(t.chunks_exact_mut(w)) {
            padded[r..r + w].copy_from_slice(src);
            let p = padded.as_ptr();
            for x0 in (0..w).step_by(LANES * GROUP) {
                let m = masks(x0, w);
                // SAFETY (loads and the store): unmasked lanes lie in the
                // padded row (`x0 + lane < w`, offsets up to `2r`) and in
                // `dst`.
                unsafe {
                    let mut acc = scale(gv[0], load(p, r + x0, &m));
                    for (k, &gk) in gv.iter().enumerate().skip(1) {
                        let v = sum(load(p, r - k + x0, &m), load(p, r + k + x0, &m));
                        tap(&mut acc, gk, v);
                    }
                    store(dst.as_mut_ptr(), x0, &m, acc);
                }
            }
        }
        let t = &t[..w * h];
        for y in 0..h {
            let d = out[y * w..(y + 1) * w].as_mut_ptr();
            for x0 in (0..w).step_by(LANES * GROUP) {
                let m = masks(x0, w);
                let row = |yy: usize| t[yy * w..].as_ptr();
                // SAFETY: unmasked lanes lie in rows of `t` and of `out`.
                unsafe {
                    let mut acc = scale(gv[0], load(row(y), x0, &m));
                    for (k, &gk) in gv.iter().enumerate().skip(1) {
                        match (y.checked_sub(k), (y + k < h).then_some(y + k)) {
                            (Some(a), Some(b)) => {
                                tap(
                                    &mut acc,
                                    gk,
                                    sum(load(row(a), x0, &m), load(row(b), x0, &m)),
                                );
                            }
                            (Some(one), None) | (None, Some(one)) => {
                                tap(&mut acc, gk, load(row(one), x0, &m));
                            }
                            (None, None) => {}
                        }
                    }
                    store(d, x0, &m, acc);
                }
            }
        }
    }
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
    fn every_path_gives_the_same_bits_as_the_portable_one() {
        // Row lengths around the vector width and its group, kernels
        // taller than the region, one-row regions.
        let g: Vec<f32> = (0..13)
            .map(|k| (-(k * k) as f32 / 18.0).exp() / 7.5)
            .collect();
        for (w, h, taps) in [
            (336, 40, 13),
            (17, 5, 13),
            (64, 3, 4),
            (65, 20, 7),
            (1, 9, 2),
            (100, 1, 13),
        ] {
            let x: Vec<f32> = (0..w * h)
                .map(|i| ((i * 7919) % 101) as f32 / 101.0 - 0.3)
                .collect();
            let (mut fast, mut plain) = (vec![0.0f32; w * h], vec![0.0f32; w * h]);
            let mut t = vec![0.0f32; w * h];
            convolve(&x, &mut fast, w, h, &g[..taps], &mut t);
            convolve_any(&x, &mut plain, w, h, &g[..taps], &mut t);
            let bits = |v: &[f32]| v.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&fast), bits(&plain), "{w}x{h}, {taps} taps");
        }
    }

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
