//! Linear (not circular) 2-D convolution of a `w x h` region by FFT.
//!
//! The region is zero-padded to `px x py` with `px ≥ w + rx`, `py ≥ h + ry`:
//! for kernels of radius up to `rx`, `ry` a circular convolution on that
//! grid equals the linear one on every region pixel, i.e. the model sees
//! zero light and zero material outside the region, never a wrapped-around
//! copy (the model pads by less than its taps reach; `gaussian`'s "Grid").
//! The cost does not depend on σ.
//!
//! Real-to-complex transforms pack two real rows into one complex FFT and
//! skip the rows that are known to be zero (forward) or not needed
//! (inverse). A spectrum holds bins `kx = 0..=px/2` (the rest follow from
//! Hermitian symmetry), stored column-major: `spec[kx·py + ky]`. Transforms
//! are unnormalised (`inverse(forward(x)) = px·py·x`); callers fold `1/(px·py)`
//! into their kernel spectra.
//!
//! Every call is single-threaded on caller-owned scratch, so callers can run
//! many in parallel and the result never depends on the thread count.

use super::real::Real;
use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};
use std::sync::Arc;

/// The smallest even size `≥ need` of the form `2^a`, `3·2^a` or `9·2^a`
/// (fast in rustfft, and never more than 1.34x the minimum). `9·2^a` fills
/// the widest gap, between `3·2^a` and `2^(a+2)`: a 336 px region with a
/// 240 px padding transforms on 576², not 768² (1.8x fewer bins).
pub fn fast_size(need: usize) -> usize {
    let need = need.max(2);
    let mut best = usize::MAX;
    let mut p = 2usize;
    while p / 2 < need {
        for size in [p, 3 * p, 9 * p] {
            if size >= need {
                best = best.min(size);
            }
        }
        p *= 2;
    }
    best
}

pub struct Conv2<T: Real> {
    pub w: usize,
    pub h: usize,
    pub px: usize,
    pub py: usize,
    /// Stored bins along x: `px/2 + 1`.
    pub nkx: usize,
    row_fwd: Arc<dyn Fft<T>>,
    row_inv: Arc<dyn Fft<T>>,
    col_fwd: Arc<dyn Fft<T>>,
    col_inv: Arc<dyn Fft<T>>,
    scratch_len: usize,
}

/// Per-call scratch of one worker.
pub struct Workspace<T: Real> {
    rows: Vec<Complex<T>>,
    cols: Vec<Complex<T>>,
    scratch: Vec<Complex<T>>,
}

/// Columns transformed together: a block of `BLOCK` columns stays in cache
/// between the transform and what consumes it.
const BLOCK: usize = 8;

/// Padding of row and column strides in the work buffers: power-of-two
/// strides (4 KiB for 512 complex f32) would map every row of a column to
/// the same cache set.
const PAD: usize = 8;

/// Where a kernel spectrum is not negligible: bins `kx < cols`, and within
/// column `kx` the bins `|ky| < rows[kx]` (`ky` taken modulo `py`). Outside
/// it the spectrum is treated as exactly zero: transforms skip those
/// columns and bins. Wide Gaussians keep only a small corner of the
/// spectrum, so this saves most of their column transforms; it also keeps
/// the products of tiny spectral values out of the subnormal range, where
/// floating-point arithmetic is many times slower.
#[derive(Clone, Debug, PartialEq)]
pub struct Band {
    pub cols: usize,
    pub rows: Vec<usize>,
}

impl Band {
    /// The whole half spectrum.
    #[cfg(test)]
    pub fn full(nkx: usize, py: usize) -> Band {
        Band {
            cols: nkx,
            rows: vec![py / 2 + 1; nkx],
        }
    }

    /// The bins where the separable envelope `ex[kx]·ey[ky]` reaches
    /// `floor` (`ex`: `nkx` values; `ey`: `py` values, symmetric).
    pub fn of(ex: &[f64], ey: &[f64], floor: f64) -> Band {
        let py = ey.len();
        let half = py / 2;
        // Largest |ky| with ey at least v, as a function of v: scan once.
        let ymax = ey.iter().take(half + 1).fold(0.0f64, |m, v| m.max(v.abs()));
        let rows: Vec<usize> = ex
            .iter()
            .map(|&e| {
                let e = e.abs();
                if e * ymax < floor {
                    return 0;
                }
                let mut b = 0;
                for (m, &v) in ey.iter().enumerate().take(half + 1) {
                    if e * v.abs() >= floor {
                        b = m + 1;
                    }
                }
                b
            })
            .collect();
        let cols = rows.iter().rposition(|&b| b > 0).map_or(0, |k| k + 1);
        Band {
            cols,
            rows: rows[..cols].to_vec(),
        }
    }

    /// The two index ranges of column `kx` inside the band.
    fn ranges(&self, kx: usize, py: usize) -> (std::ops::Range<usize>, std::ops::Range<usize>) {
        let b = self.rows[kx].min(py / 2 + 1);
        if b == 0 {
            return (0..0, 0..0);
        }
        // |ky| < b: 0..b and py-b+1..py, without overlap when b covers all.
        let lo = 0..b;
        let hi_start = (py + 1 - b).max(b);
        (lo, hi_start..py)
    }
}

impl<T: Real> Conv2<T> {
    /// An engine for a `w x h` region and kernels of radius up to `rx`, `ry`.
    pub fn new(w: usize, h: usize, rx: usize, ry: usize) -> Conv2<T> {
        let px = fast_size(w + rx);
        let py = fast_size(h + ry);
        let mut planner = FftPlanner::<T>::new();
        let row_fwd = planner.plan_fft_forward(px);
        let row_inv = planner.plan_fft_inverse(px);
        let col_fwd = planner.plan_fft_forward(py);
        let col_inv = planner.plan_fft_inverse(py);
        let scratch_len = [
            row_fwd.get_inplace_scratch_len(),
            row_inv.get_inplace_scratch_len(),
            col_fwd.get_inplace_scratch_len(),
            col_inv.get_inplace_scratch_len(),
        ]
        .into_iter()
        .max()
        .unwrap_or(0);
        Conv2 {
            w,
            h,
            px,
            py,
            nkx: px / 2 + 1,
            row_fwd,
            row_inv,
            col_fwd,
            col_inv,
            scratch_len,
        }
    }

    pub fn spec_len(&self) -> usize {
        self.nkx * self.py
    }

    pub fn workspace(&self) -> Workspace<T> {
        Workspace {
            rows: vec![Complex::default(); self.h.div_ceil(2) * (self.px + PAD)],
            cols: vec![Complex::default(); BLOCK * (self.py + PAD)],
            scratch: vec![Complex::default(); self.scratch_len],
        }
    }

    pub fn zero_spectrum(&self) -> Vec<Complex<T>> {
        vec![Complex::default(); self.spec_len()]
    }

    /// Row pass of the forward transform: two real rows per complex FFT.
    fn rows_forward(&self, x: &[T], ws: &mut Workspace<T>) {
        let (w, h, px) = (self.w, self.h, self.px);
        debug_assert_eq!(x.len(), w * h);
        let pairs = h.div_ceil(2);
        let zero = T::zero();
        let rs = px + PAD;
        for p in 0..pairs {
            let row = &mut ws.rows[p * rs..p * rs + px];
            let y0 = 2 * p;
            let r0 = &x[y0 * w..(y0 + 1) * w];
            if y0 + 1 < h {
                let r1 = &x[(y0 + 1) * w..(y0 + 2) * w];
                for ((o, &a), &b) in row.iter_mut().zip(r0).zip(r1) {
                    *o = Complex::new(a, b);
                }
            } else {
                for (o, &a) in row.iter_mut().zip(r0) {
                    *o = Complex::new(a, zero);
                }
            }
            row[w..].fill(Complex::default());
            self.row_fwd.process_with_scratch(row, &mut ws.scratch);
        }
    }

    /// Column pass of the forward transform for columns `0..ncols`:
    /// unpacks the row pairs into blocks of columns, transforms them and
    /// hands each block to `sink` as `(k0, buffer, stride, count)`: column
    /// `k0 + c` is `buffer[c·stride..c·stride + py]`.
    fn columns_forward(
        &self,
        ws: &mut Workspace<T>,
        ncols: usize,
        mut sink: impl FnMut(usize, &[Complex<T>], usize, usize),
    ) {
        let (h, px, py) = (self.h, self.px, self.py);
        let nkx = ncols.min(self.nkx);
        let pairs = h.div_ceil(2);
        let half = T::of(0.5);
        let Workspace {
            rows,
            cols,
            scratch,
        } = ws;
        let (rs, cs) = (px + PAD, py + PAD);
        for k0 in (0..nkx).step_by(BLOCK) {
            let count = BLOCK.min(nkx - k0);
            for p in 0..pairs {
                let row = &rows[p * rs..p * rs + px];
                let second = 2 * p + 1 < h;
                for c in 0..count {
                    let k = k0 + c;
                    let mirror = if k == 0 { 0 } else { px - k };
                    let z = row[k];
                    let zc = row[mirror].conj();
                    let col = &mut cols[c * cs..c * cs + py];
                    col[2 * p] = Complex::new((z.re + zc.re) * half, (z.im + zc.im) * half);
                    if second {
                        // (z - zc) / 2i
                        col[2 * p + 1] = Complex::new((z.im - zc.im) * half, (zc.re - z.re) * half);
                    }
                }
            }
            for c in 0..count {
                let col = &mut cols[c * cs..c * cs + py];
                col[h..].fill(Complex::default());
                self.col_fwd.process_with_scratch(col, scratch);
            }
            sink(k0, &cols[..], cs, count);
        }
    }

    /// Spectrum of the region image `x` (`w·h` samples, row-major).
    pub fn forward(&self, x: &[T], out: &mut [Complex<T>], ws: &mut Workspace<T>) {
        debug_assert_eq!(out.len(), self.spec_len());
        let py = self.py;
        self.rows_forward(x, ws);
        self.columns_forward(ws, self.nkx, |k0, buf, cs, count| {
            for c in 0..count {
                out[(k0 + c) * py..(k0 + c + 1) * py].copy_from_slice(&buf[c * cs..c * cs + py]);
            }
        });
    }

    /// `acc += F(x) · (gx ⊗ gy)` on `band`: the transform of `x` times a
    /// separable real kernel spectrum, accumulated without storing the
    /// transform.
    pub fn forward_mul_add(
        &self,
        x: &[T],
        acc: &mut [Complex<T>],
        gx: &[T],
        gy: &[T],
        band: &Band,
        ws: &mut Workspace<T>,
    ) {
        let py = self.py;
        self.rows_forward(x, ws);
        self.columns_forward(ws, band.cols, |k0, buf, cs, count| {
            for c in 0..count {
                let col = &buf[c * cs..c * cs + py];
                let k = k0 + c;
                let gk = gx[k];
                let a = &mut acc[k * py..(k + 1) * py];
                let (r0, r1) = band.ranges(k, py);
                for r in [r0, r1] {
                    for ((av, bv), &g) in a[r.clone()].iter_mut().zip(&col[r.clone()]).zip(&gy[r]) {
                        let f = gk * g;
                        av.re += bv.re * f;
                        av.im += bv.im * f;
                    }
                }
            }
        });
    }

    /// `Σ_k f(k) Re(F(x)_k conj(b_k))` with `f = dgx⊗gy + gx⊗dgy` (the
    /// σ-derivative of a separable kernel spectrum), fused with the forward
    /// transform of `x`. Bins `1..px/2` stand for themselves and their
    /// mirror image; by Parseval the sum is `px·py · <F⁻¹(f) ∗ x, B>` for
    /// the region image `B` of `b`. Accumulates in f64.
    pub fn forward_inner_deriv(
        &self,
        x: &[T],
        b: &[Complex<T>],
        k: [&[T]; 4],
        band: &Band,
        ws: &mut Workspace<T>,
    ) -> f64 {
        let [gx, gy, dgx, dgy] = k;
        let (py, px) = (self.py, self.px);
        let mut total = 0.0f64;
        self.rows_forward(x, ws);
        self.columns_forward(ws, band.cols, |k0, buf, cs, count| {
            for c in 0..count {
                let col = &buf[c * cs..c * cs + py];
                let kx = k0 + c;
                let mult = if kx == 0 || 2 * kx == px { 1.0 } else { 2.0 };
                let bv = &b[kx * py..(kx + 1) * py];
                let mut sg = T::zero();
                let mut sd = T::zero();
                let (r0, r1) = band.ranges(kx, py);
                for r in [r0, r1] {
                    for (((u, v), &g), &dg) in col[r.clone()]
                        .iter()
                        .zip(&bv[r.clone()])
                        .zip(&gy[r.clone()])
                        .zip(&dgy[r])
                    {
                        let re = u.re * v.re + u.im * v.im;
                        sg += re * g;
                        sd += re * dg;
                    }
                }
                total += mult * (dgx[kx].f64() * sg.f64() + gx[kx].f64() * sd.f64());
            }
        });
        total
    }

    /// Inverse transform of a spectrum that is zero beyond column `ncols`:
    /// `source(k, column)` fills the `py` values of column `k < ncols`; the
    /// region image goes to `x`, unnormalised.
    fn inverse_with(
        &self,
        x: &mut [T],
        ws: &mut Workspace<T>,
        ncols: usize,
        mut source: impl FnMut(usize, &mut [Complex<T>]),
    ) {
        let (w, h, px, py) = (self.w, self.h, self.px, self.py);
        let nkx = self.nkx;
        let ncols = ncols.min(nkx);
        debug_assert_eq!(x.len(), w * h);
        let pairs = h.div_ceil(2);
        let Workspace {
            rows,
            cols,
            scratch,
        } = ws;
        let (rs, cs) = (px + PAD, py + PAD);
        if ncols < nkx {
            // Bins ncols..=px-ncols are zero (the unpacking below writes
            // only the others).
            for p in 0..pairs {
                rows[p * rs + ncols..p * rs + px + 1 - ncols.max(1)].fill(Complex::default());
            }
        }
        for k0 in (0..ncols).step_by(BLOCK) {
            let count = BLOCK.min(ncols - k0);
            for c in 0..count {
                let col = &mut cols[c * cs..c * cs + py];
                source(k0 + c, col);
                self.col_inv.process_with_scratch(col, scratch);
            }
            for p in 0..pairs {
                let row = &mut rows[p * rs..p * rs + px];
                let second = 2 * p + 1 < h;
                for c in 0..count {
                    let k = k0 + c;
                    let col = &cols[c * cs..c * cs + py];
                    let a = col[2 * p];
                    let b = if second {
                        col[2 * p + 1]
                    } else {
                        Complex::default()
                    };
                    // z = a + i b at bin k; at px-k the conjugates combine.
                    row[k] = Complex::new(a.re - b.im, a.im + b.re);
                    if k > 0 && px - k >= nkx {
                        row[px - k] = Complex::new(a.re + b.im, b.re - a.im);
                    }
                }
            }
        }
        for p in 0..pairs {
            let row = &mut rows[p * rs..p * rs + px];
            self.row_inv.process_with_scratch(row, scratch);
            let y0 = 2 * p;
            for (o, v) in x[y0 * w..(y0 + 1) * w].iter_mut().zip(row.iter()) {
                *o = v.re;
            }
            if y0 + 1 < h {
                for (o, v) in x[(y0 + 1) * w..(y0 + 2) * w].iter_mut().zip(row.iter()) {
                    *o = v.im;
                }
            }
        }
    }

    /// The region image of spectrum `s` into `x`, unnormalised; `s` is zero
    /// beyond its first `ncols` columns (which are not read).
    pub fn inverse(&self, s: &[Complex<T>], ncols: usize, x: &mut [T], ws: &mut Workspace<T>) {
        let py = self.py;
        self.inverse_with(x, ws, ncols, |k, col| {
            col.copy_from_slice(&s[k * py..(k + 1) * py]);
        });
    }

    /// The region image of `s · (gx ⊗ gy)` on `band` into `x`,
    /// unnormalised.
    #[allow(clippy::too_many_arguments)]
    pub fn inverse_mul(
        &self,
        s: &[Complex<T>],
        gx: &[T],
        gy: &[T],
        band: &Band,
        x: &mut [T],
        ws: &mut Workspace<T>,
    ) {
        let py = self.py;
        self.inverse_with(x, ws, band.cols, |k, col| {
            let gk = gx[k];
            let b = &s[k * py..(k + 1) * py];
            col.fill(Complex::default());
            let (r0, r1) = band.ranges(k, py);
            for r in [r0, r1] {
                for ((av, bv), &g) in col[r.clone()].iter_mut().zip(&b[r.clone()]).zip(&gy[r]) {
                    let f = gk * g;
                    *av = Complex::new(bv.re * f, bv.im * f);
                }
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn direct_conv(x: &[f64], w: usize, h: usize, g: &[f64]) -> Vec<f64> {
        let r = g.len() as isize - 1;
        let mut out = vec![0.0; w * h];
        for yo in 0..h as isize {
            for xo in 0..w as isize {
                let mut acc = 0.0;
                for dy in -r..=r {
                    for dx in -r..=r {
                        let (xi, yi) = (xo - dx, yo - dy);
                        if xi >= 0 && yi >= 0 && xi < w as isize && yi < h as isize {
                            acc += g[dx.unsigned_abs()]
                                * g[dy.unsigned_abs()]
                                * x[(yi * w as isize + xi) as usize];
                        }
                    }
                }
                out[(yo * w as isize + xo) as usize] = acc;
            }
        }
        out
    }

    #[test]
    fn fast_sizes() {
        assert_eq!(fast_size(511), 512);
        assert_eq!(fast_size(513), 576);
        assert_eq!(fast_size(577), 768);
        assert_eq!(fast_size(300), 384);
        assert_eq!(fast_size(260), 288);
        assert_eq!(fast_size(1440), 1536);
        assert_eq!(fast_size(5), 6);
        assert_eq!(fast_size(1), 2);
    }

    #[test]
    fn round_trip_is_scaled_identity() {
        for (w, h) in [(8usize, 8usize), (7, 5), (16, 3), (1, 1)] {
            let c = Conv2::<f64>::new(w, h, 3, 2);
            let x: Vec<f64> = (0..w * h).map(|i| ((i * 37 % 11) as f64) - 4.0).collect();
            let mut s = c.zero_spectrum();
            let mut ws = c.workspace();
            c.forward(&x, &mut s, &mut ws);
            let mut y = vec![0.0; w * h];
            c.inverse(&s, c.nkx, &mut y, &mut ws);
            let n = (c.px * c.py) as f64;
            for (a, b) in x.iter().zip(&y) {
                assert!((a - b / n).abs() < 1e-12, "{w}x{h}: {a} vs {}", b / n);
            }
        }
    }

    #[test]
    fn convolution_is_linear_with_zero_outside_the_region() {
        // Odd sizes and a kernel reaching past the region: no wrap-around.
        let (w, h) = (13usize, 9usize);
        let g = super::super::gaussian::taps(3.0, 12).g;
        let c = Conv2::<f64>::new(w, h, (g.len() - 1).min(w - 1), (g.len() - 1).min(h - 1));
        let gx: Vec<f64> = super::super::gaussian::spectrum(&g[..w.min(g.len())], c.px, c.nkx);
        let gy: Vec<f64> = super::super::gaussian::spectrum(&g[..h.min(g.len())], c.py, c.py);
        let x: Vec<f64> = (0..w * h)
            .map(|i| ((i * 7919 % 23) as f64) / 23.0)
            .collect();
        let mut acc = c.zero_spectrum();
        let mut ws = c.workspace();
        c.forward_mul_add(&x, &mut acc, &gx, &gy, &Band::full(c.nkx, c.py), &mut ws);
        let mut y = vec![0.0; w * h];
        c.inverse(&acc, c.nkx, &mut y, &mut ws);
        let n = (c.px * c.py) as f64;
        let want = direct_conv(&x, w, h, &g);
        for (a, b) in want.iter().zip(&y) {
            assert!((a - b / n).abs() < 1e-12, "{a} vs {}", b / n);
        }
    }

    #[test]
    fn fused_inner_product_is_parseval() {
        let (w, h) = (10usize, 7usize);
        let g = super::super::gaussian::taps(1.5, 6).g;
        let c = Conv2::<f64>::new(w, h, 6, 6);
        let gx = super::super::gaussian::spectrum(&g, c.px, c.nkx);
        let gy = super::super::gaussian::spectrum(&g, c.py, c.py);
        let a: Vec<f64> = (0..w * h).map(|i| (i as f64 * 0.37).sin()).collect();
        let b: Vec<f64> = (0..w * h).map(|i| (i as f64 * 0.11).cos()).collect();
        let mut ws = c.workspace();
        let mut sb = c.zero_spectrum();
        c.forward(&b, &mut sb, &mut ws);
        // With dg = g in x and dg = 0 in y the weight is exactly gx ⊗ gy.
        let zero = vec![0.0; gy.len()];
        let k = [&gx[..], &gy[..], &gx[..], &zero[..]];
        let band = Band::full(c.nkx, c.py);
        let got = c.forward_inner_deriv(&a, &sb, k, &band, &mut ws) / (c.px * c.py) as f64;
        let ga = direct_conv(&a, w, h, &g);
        let want: f64 = ga.iter().zip(&b).map(|(x, y)| x * y).sum();
        assert!((got - want).abs() < 1e-10, "{got} vs {want}");
    }
}
