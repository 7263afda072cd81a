//! Circular 2D convolution by FFT (rustfft, f32), the simulator's own code
//! path for subsurface transport.
//!
//! The grid is the scene's input region (ROI grown by the kernel radius R on
//! every side), so output pixels within the ROI never see wrapped-around
//! input: no padding is needed. Two real images travel through one complex
//! FFT (one in the real part, one in the imaginary part) and are separated
//! by Hermitian symmetry; the same trick packs two real outputs into one
//! inverse FFT. Spectra are stored transposed (`kx * ny + ky`) so that each
//! 2D transform needs a single transpose.

use rustfft::num_complex::Complex32;
use rustfft::{Fft, FftPlanner};
use std::sync::Arc;

pub(crate) struct Convolver {
    nx: usize,
    ny: usize,
    fwd_x: Arc<dyn Fft<f32>>,
    fwd_y: Arc<dyn Fft<f32>>,
    inv_x: Arc<dyn Fft<f32>>,
    inv_y: Arc<dyn Fft<f32>>,
}

fn transpose(src: &[Complex32], rows: usize, cols: usize, dst: &mut [Complex32]) {
    const B: usize = 32;
    for r0 in (0..rows).step_by(B) {
        for c0 in (0..cols).step_by(B) {
            for r in r0..(r0 + B).min(rows) {
                for c in c0..(c0 + B).min(cols) {
                    dst[c * rows + r] = src[r * cols + c];
                }
            }
        }
    }
}

impl Convolver {
    pub(crate) fn new(nx: usize, ny: usize) -> Self {
        let mut planner = FftPlanner::<f32>::new();
        Convolver {
            nx,
            ny,
            fwd_x: planner.plan_fft_forward(nx),
            fwd_y: planner.plan_fft_forward(ny),
            inv_x: planner.plan_fft_inverse(nx),
            inv_y: planner.plan_fft_inverse(ny),
        }
    }

    pub(crate) fn len(&self) -> usize {
        self.nx * self.ny
    }

    fn process(fft: &Arc<dyn Fft<f32>>, buf: &mut [Complex32]) {
        let mut scratch = vec![Complex32::new(0.0, 0.0); fft.get_inplace_scratch_len()];
        fft.process_with_scratch(buf, &mut scratch);
    }

    /// Row-major `[y][x]` in, transposed spectrum `[kx][ky]` out.
    fn forward(&self, mut buf: Vec<Complex32>) -> Vec<Complex32> {
        Self::process(&self.fwd_x, &mut buf);
        let mut t = vec![Complex32::new(0.0, 0.0); buf.len()];
        transpose(&buf, self.ny, self.nx, &mut t);
        Self::process(&self.fwd_y, &mut t);
        t
    }

    /// Transposed spectrum in, row-major image out (unnormalised).
    fn inverse(&self, mut spec: Vec<Complex32>) -> Vec<Complex32> {
        Self::process(&self.inv_y, &mut spec);
        let mut t = vec![Complex32::new(0.0, 0.0); spec.len()];
        transpose(&spec, self.nx, self.ny, &mut t);
        Self::process(&self.inv_x, &mut t);
        t
    }

    fn neg_index(&self, i: usize) -> usize {
        let kx = i / self.ny;
        let ky = i % self.ny;
        ((self.nx - kx) % self.nx) * self.ny + (self.ny - ky) % self.ny
    }

    /// Spectra of one or two real images (row-major, `len()` samples each).
    pub(crate) fn forward_real_pair(
        &self,
        a: &[f32],
        b: Option<&[f32]>,
    ) -> (Vec<Complex32>, Option<Vec<Complex32>>) {
        let buf: Vec<Complex32> = match b {
            Some(b) => a
                .iter()
                .zip(b)
                .map(|(&re, &im)| Complex32::new(re, im))
                .collect(),
            None => a.iter().map(|&re| Complex32::new(re, 0.0)).collect(),
        };
        let z = self.forward(buf);
        if b.is_none() {
            return (z, None);
        }
        let n = z.len();
        let mut sa = Vec::with_capacity(n);
        let mut sb = Vec::with_capacity(n);
        for (i, &zk) in z.iter().enumerate() {
            let zc = z[self.neg_index(i)].conj();
            sa.push((zk + zc) * 0.5);
            // (zk - zc) / 2i
            let d = zk - zc;
            sb.push(Complex32::new(d.im * 0.5, -d.re * 0.5));
        }
        (sa, Some(sb))
    }

    /// Real images from one or two spectra of real images. Normalisation is
    /// expected to be folded into the spectra (see `kernel_spectrum`).
    pub(crate) fn inverse_real_pair(
        &self,
        sa: Vec<Complex32>,
        sb: Option<Vec<Complex32>>,
    ) -> (Vec<f32>, Option<Vec<f32>>) {
        match sb {
            None => {
                let z = self.inverse(sa);
                (z.iter().map(|c| c.re).collect(), None)
            }
            Some(sb) => {
                let packed: Vec<Complex32> = sa
                    .iter()
                    .zip(&sb)
                    .map(|(a, b)| Complex32::new(a.re - b.im, a.im + b.re))
                    .collect();
                let z = self.inverse(packed);
                (
                    z.iter().map(|c| c.re).collect(),
                    Some(z.iter().map(|c| c.im).collect()),
                )
            }
        }
    }

    /// The spectrum of a centred, point-symmetric kernel of `(2r+1)^2`
    /// samples (row-major, offset `(dx, dy)` at `(dy + r) * (2r+1) + dx + r`).
    /// Such a kernel has a real spectrum; it is returned real, scaled by
    /// `1 / (nx ny)` so that the inverse transform needs no extra pass.
    pub(crate) fn kernel_spectrum(&self, kernel: &[f64], r: usize) -> Vec<f32> {
        let side = 2 * r + 1;
        debug_assert_eq!(kernel.len(), side * side);
        debug_assert!(side <= self.nx && side <= self.ny);
        let mut buf = vec![Complex32::new(0.0, 0.0); self.len()];
        for dy in 0..side {
            let y = (dy + self.ny - r) % self.ny;
            for dx in 0..side {
                let x = (dx + self.nx - r) % self.nx;
                buf[y * self.nx + x] = Complex32::new(kernel[dy * side + dx] as f32, 0.0);
            }
        }
        let scale = 1.0 / self.len() as f32;
        self.forward(buf).iter().map(|c| c.re * scale).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direct circular convolution, the reference the FFT path must match.
    fn direct(img: &[f32], nx: usize, ny: usize, k: &[f64], r: usize) -> Vec<f64> {
        let side = 2 * r + 1;
        let mut out = vec![0.0; nx * ny];
        for y in 0..ny {
            for x in 0..nx {
                let mut s = 0.0;
                for dy in 0..side {
                    for dx in 0..side {
                        let sx = (x + nx + r - dx) % nx;
                        let sy = (y + ny + r - dy) % ny;
                        s += img[sy * nx + sx] as f64 * k[dy * side + dx];
                    }
                }
                out[y * nx + x] = s;
            }
        }
        out
    }

    #[test]
    fn packed_pairs_match_direct_convolution() {
        let (nx, ny, r) = (23, 17, 4);
        let side = 2 * r + 1;
        let k: Vec<f64> = (0..side * side)
            .map(|i| {
                let dx = (i % side) as f64 - r as f64;
                let dy = (i / side) as f64 - r as f64;
                (-(dx * dx + 0.5 * dy * dy) / 6.0).exp() + if dx == 0.0 { 0.3 } else { 0.0 }
            })
            .collect();
        let a: Vec<f32> = (0..nx * ny).map(|i| ((i * 37) % 11) as f32).collect();
        let b: Vec<f32> = (0..nx * ny).map(|i| ((i * 13) % 7) as f32 - 2.0).collect();
        let c = Convolver::new(nx, ny);
        let ks = c.kernel_spectrum(&k, r);
        let (sa, sb) = c.forward_real_pair(&a, Some(&b));
        let mul = |s: &[Complex32]| -> Vec<Complex32> {
            s.iter().zip(&ks).map(|(z, &g)| z * g).collect()
        };
        let (oa, ob) = c.inverse_real_pair(mul(&sa), sb.as_deref().map(mul));
        let ob = ob.expect("pair");
        let da = direct(&a, nx, ny, &k, r);
        let db = direct(&b, nx, ny, &k, r);
        for i in 0..nx * ny {
            assert!(
                (oa[i] as f64 - da[i]).abs() < 1e-3 * (1.0 + da[i].abs()),
                "a[{i}]"
            );
            assert!(
                (ob[i] as f64 - db[i]).abs() < 1e-3 * (1.0 + db[i].abs()),
                "b[{i}]"
            );
        }
        // The single-image path agrees with the packed one.
        let (s1, _) = c.forward_real_pair(&a, None);
        let (o1, _) = c.inverse_real_pair(mul(&s1), None);
        for i in 0..nx * ny {
            assert!((o1[i] - oa[i]).abs() < 1e-3);
        }
    }
}
