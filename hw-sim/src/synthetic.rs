//! Synthetic subsurface-scattering data with a known truth, for testing and
//! benchmarking the estimator.
//!
//! The scene is a flat heterogeneous slab on a pixel grid. Every pixel `x`
//! has a radial profile `P_x(r) = Σ_h w_{x,h} G_{σ_h(x)}(r)` (method.md eq. 6)
//! and light travels from `xi` to `xo` with `Rd = ½ (P_xi + P_xo)` (eq. 7);
//! the observed subsurface image is `L(xo) = Σ_xi Rd(xi, xo) Ê(xi)` (eq. 4).
//!
//! `G_σ(dx, dy) = g_σ(dx) g_σ(dy)` with `g_σ(k) = exp(-k²/2σ²) / Σ_j
//! exp(-j²/2σ²)`: the Gaussian sampled at integer offsets and normalised to
//! unit sum on the lattice (the convention of the LinSSS renderer).
//!
//! Two renderers, neither sharing code with the estimator:
//! - [`render_direct`]: builds the dense `Rd` matrix from eqs. 6-7 and
//!   multiplies (eq. 4). Any truth, including widths that vary across the
//!   image; `O(pixels²)`, for small scenes.
//! - [`render_fft`]: the same sum rewritten as convolutions, done with full
//!   complex 2-D FFTs in `f64` on a zero-padded power-of-two grid. Truth
//!   with constant widths only; for benchmark sizes.
//!
//! Irradiance: the 32 estimation sinusoids `0.5 + 0.5 sin(2π c u + φ)`
//! (c = 4, 8, 16, 32 cycles across the region of interest, φ = 0, 45, 90,
//! 135°, along x then y; `u` the normalised coordinate across the region)
//! times a smooth vignetting, optionally with Gaussian noise.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};
use std::f64::consts::TAU;
use std::sync::Arc;

/// Errors of the synthetic generator.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SynthError {
    #[error("scene size {width}x{height} must be non-zero")]
    EmptyScene { width: usize, height: usize },
    #[error(
        "region {x},{y} {width}x{height} does not fit in the {scene_width}x{scene_height} scene"
    )]
    RegionOutside {
        x: usize,
        y: usize,
        width: usize,
        height: usize,
        scene_width: usize,
        scene_height: usize,
    },
    #[error("{what}: field is {got_width}x{got_height}, expected {width}x{height}")]
    SizeMismatch {
        what: &'static str,
        got_width: usize,
        got_height: usize,
        width: usize,
        height: usize,
    },
    #[error("width σ_{index} = {sigma} must be finite and positive")]
    BadSigma { index: usize, sigma: f64 },
    #[error("truth has {weights} weight maps for {sigmas} widths")]
    WeightCount { weights: usize, sigmas: usize },
    #[error("render_fft needs widths constant across the image (sigma_scale is set)")]
    VaryingWidths,
    #[error("render_direct on {pixels} pixels would need a {bytes} byte matrix; use render_fft")]
    TooLargeForDirect { pixels: usize, bytes: usize },
}

/// One image channel, row-major, `f32` samples (like camera data).
#[derive(Clone, Debug, PartialEq)]
pub struct Field {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

impl Field {
    pub fn filled(width: usize, height: usize, value: f32) -> Field {
        Field {
            width,
            height,
            data: vec![value; width * height],
        }
    }

    pub fn from_fn(width: usize, height: usize, mut f: impl FnMut(usize, usize) -> f64) -> Field {
        let mut data = Vec::with_capacity(width * height);
        for y in 0..height {
            for x in 0..width {
                data.push(f(x, y) as f32);
            }
        }
        Field {
            width,
            height,
            data,
        }
    }

    pub fn get(&self, x: usize, y: usize) -> f32 {
        self.data[y * self.width + x]
    }

    /// The sub-rectangle at `(x0, y0)` of size `w x h` (must lie inside).
    pub fn crop(&self, x0: usize, y0: usize, w: usize, h: usize) -> Field {
        Field::from_fn(w, h, |x, y| f64::from(self.get(x0 + x, y0 + y)))
    }

    fn check(&self, what: &'static str, width: usize, height: usize) -> Result<(), SynthError> {
        if self.width != width || self.height != height || self.data.len() != width * height {
            return Err(SynthError::SizeMismatch {
                what,
                got_width: self.width,
                got_height: self.height,
                width,
                height,
            });
        }
        Ok(())
    }
}

/// An axis-aligned rectangle inside the scene.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Region {
    pub x: usize,
    pub y: usize,
    pub width: usize,
    pub height: usize,
}

impl Region {
    pub fn new(x: usize, y: usize, width: usize, height: usize) -> Region {
        Region {
            x,
            y,
            width,
            height,
        }
    }

    fn check(&self, scene_width: usize, scene_height: usize) -> Result<(), SynthError> {
        let fits = self.width > 0
            && self.height > 0
            && self.x + self.width <= scene_width
            && self.y + self.height <= scene_height;
        if !fits {
            return Err(SynthError::RegionOutside {
                x: self.x,
                y: self.y,
                width: self.width,
                height: self.height,
                scene_width,
                scene_height,
            });
        }
        Ok(())
    }
}

/// The image axis a sinusoid varies along.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Axis {
    X,
    Y,
}

/// `0.5 + 0.5 sin(2π cycles u + phase)` along `axis`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sinusoid {
    pub axis: Axis,
    pub cycles: f64,
    pub phase_deg: f64,
}

impl Sinusoid {
    /// Value at pixel `(x, y)` of a scene whose pattern region is `region`:
    /// `u` runs 0..1 across the region, pixel centres at `+0.5`, and the
    /// sinusoid continues beyond the region (a projector lights the margin).
    pub fn value(&self, x: usize, y: usize, region: Region) -> f64 {
        let u = match self.axis {
            Axis::X => (x as f64 + 0.5 - region.x as f64) / region.width as f64,
            Axis::Y => (y as f64 + 0.5 - region.y as f64) / region.height as f64,
        };
        0.5 + 0.5 * (TAU * self.cycles * u + self.phase_deg.to_radians()).sin()
    }
}

/// The 32 estimation patterns of the capture protocol, in the order: axis
/// (x, y), then cycles (4, 8, 16, 32), then phase (0, 45, 90, 135°); index
/// `16·axis + 4·cycle_index + phase_index`.
pub fn estimation_sinusoids() -> Vec<Sinusoid> {
    let mut out = Vec::with_capacity(32);
    for axis in [Axis::X, Axis::Y] {
        for cycles in [4.0, 8.0, 16.0, 32.0] {
            for phase_deg in [0.0, 45.0, 90.0, 135.0] {
                out.push(Sinusoid {
                    axis,
                    cycles,
                    phase_deg,
                });
            }
        }
    }
    out
}

/// A smooth vignetting `1 - strength·(d/d_max)²`, centred slightly off the
/// scene centre so that it has no symmetry the estimator could lean on.
pub fn vignetting(width: usize, height: usize, strength: f64) -> Field {
    let cx = 0.55 * width as f64;
    let cy = 0.45 * height as f64;
    let d2max = (cx.max(width as f64 - cx)).powi(2) + (cy.max(height as f64 - cy)).powi(2);
    Field::from_fn(width, height, |x, y| {
        let dx = x as f64 + 0.5 - cx;
        let dy = y as f64 + 0.5 - cy;
        1.0 - strength * (dx * dx + dy * dy) / d2max
    })
}

/// The known scattering truth of a scene.
#[derive(Clone, Debug, PartialEq)]
pub struct Truth {
    pub width: usize,
    pub height: usize,
    /// Widths in pixels, one per weight map.
    pub sigmas: Vec<f64>,
    /// One non-negative weight map per width.
    pub weights: Vec<Field>,
    /// Optional per-pixel multiplier of every width (`σ_h(x) = σ_h s(x)`):
    /// a truth outside the estimator's model family.
    pub sigma_scale: Option<Field>,
}

impl Truth {
    fn check(&self) -> Result<(), SynthError> {
        if self.width == 0 || self.height == 0 {
            return Err(SynthError::EmptyScene {
                width: self.width,
                height: self.height,
            });
        }
        if self.weights.len() != self.sigmas.len() {
            return Err(SynthError::WeightCount {
                weights: self.weights.len(),
                sigmas: self.sigmas.len(),
            });
        }
        for (index, &sigma) in self.sigmas.iter().enumerate() {
            if !(sigma.is_finite() && sigma > 0.0) {
                return Err(SynthError::BadSigma { index, sigma });
            }
        }
        for w in &self.weights {
            w.check("weight map", self.width, self.height)?;
        }
        if let Some(s) = &self.sigma_scale {
            s.check("sigma_scale", self.width, self.height)?;
        }
        Ok(())
    }
}

/// How to make a heterogeneous material: several materials, each with its
/// own profile over the widths, blended smoothly across the image.
#[derive(Clone, Debug, PartialEq)]
pub struct MaterialConfig {
    pub materials: usize,
    /// Typical size of one material's patches, in pixels.
    pub feature_px: f64,
    /// Width of the blend between two materials, in pixels.
    pub blend_px: f64,
    pub seed: u64,
}

impl Default for MaterialConfig {
    fn default() -> Self {
        MaterialConfig {
            materials: 4,
            feature_px: 64.0,
            blend_px: 12.0,
            seed: 1,
        }
    }
}

/// Per-material profiles: each material puts its mass on a random band of
/// scales (a broad bump over the width index) with a random total albedo,
/// so materials differ both in brightness and in scattering distance.
fn material_profiles(n_sigmas: usize, cfg: &MaterialConfig, rng: &mut ChaCha8Rng) -> Vec<Vec<f64>> {
    (0..cfg.materials)
        .map(|_| {
            let centre = rng.random_range(0.0..n_sigmas.max(1) as f64);
            let spread = rng.random_range(1.0..2.5);
            let albedo = rng.random_range(0.3..0.9);
            let raw: Vec<f64> = (0..n_sigmas)
                .map(|h| {
                    let d = (h as f64 - centre) / spread;
                    (-0.5 * d * d).exp() + 0.05
                })
                .collect();
            let sum: f64 = raw.iter().sum();
            raw.iter().map(|v| albedo * v / sum).collect()
        })
        .collect()
}

/// Heterogeneous weight maps: a soft partition of the scene into
/// `cfg.materials` materials (smooth random fields through a softmax) and
/// each material's profile over `sigmas.len()` widths.
pub fn heterogeneous_weights(
    width: usize,
    height: usize,
    n_sigmas: usize,
    cfg: &MaterialConfig,
) -> Vec<Field> {
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let profiles = material_profiles(n_sigmas, cfg, &mut rng);
    // Each material's "presence" field: a sum of random low-frequency
    // cosines with wavelength ~ feature_px; softmax over materials with a
    // temperature that turns field differences into blends of ~blend_px.
    let waves: Vec<Vec<(f64, f64, f64, f64)>> = (0..cfg.materials)
        .map(|_| {
            (0..4)
                .map(|_| {
                    let angle = rng.random_range(0.0..TAU);
                    let k = TAU / (cfg.feature_px * rng.random_range(0.7..1.5));
                    let phase = rng.random_range(0.0..TAU);
                    let amp = rng.random_range(0.5..1.0);
                    (k * angle.cos(), k * angle.sin(), phase, amp)
                })
                .collect()
        })
        .collect();
    // A field of unit amplitude changes by ~k per pixel; a blend over
    // blend_px pixels needs a softmax gain of ~1/(k·blend_px).
    let gain = cfg.feature_px / (TAU * cfg.blend_px.max(0.5));
    let mut maps = vec![vec![0.0f64; width * height]; n_sigmas];
    let mut presence = vec![0.0f64; cfg.materials];
    for y in 0..height {
        for x in 0..width {
            for (m, p) in presence.iter_mut().enumerate() {
                *p = waves[m]
                    .iter()
                    .map(|&(kx, ky, ph, a)| a * (kx * x as f64 + ky * y as f64 + ph).cos())
                    .sum::<f64>()
                    * gain;
            }
            let top = presence.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let norm: f64 = presence.iter().map(|p| (p - top).exp()).sum();
            for (m, p) in presence.iter().enumerate() {
                let alpha = (p - top).exp() / norm;
                for (h, map) in maps.iter_mut().enumerate() {
                    map[y * width + x] += alpha * profiles[m][h];
                }
            }
        }
    }
    maps.into_iter()
        .map(|m| Field {
            width,
            height,
            data: m.into_iter().map(|v| v as f32).collect(),
        })
        .collect()
}

/// The 1-D sampled Gaussian normalised to unit sum on the lattice, at
/// offsets `-radius..=radius` (index `k + radius`).
pub fn gaussian_1d(sigma: f64, radius: usize) -> Vec<f64> {
    // Normalise over a support wide enough that the neglected tail is below
    // f64 resolution, independent of how far the caller evaluates it.
    let norm_radius = ((12.0 * sigma).ceil() as usize).max(radius).max(1);
    let e = |k: f64| (-0.5 * k * k / (sigma * sigma)).exp();
    let z: f64 = (1..=norm_radius).map(|k| 2.0 * e(k as f64)).sum::<f64>() + 1.0;
    (0..=2 * radius)
        .map(|i| e(i as f64 - radius as f64) / z)
        .collect()
}

/// The light transport matrix `Rd` (eqs. 6-7), row `xo`, column `xi`.
fn transport_matrix(truth: &Truth) -> Vec<f64> {
    let (w, h) = (truth.width, truth.height);
    let n = w * h;
    let reach = w.max(h);
    // Per pixel and width, the 1-D kernel at that pixel's own width.
    let kernels: Vec<Vec<Vec<f64>>> = (0..n)
        .map(|p| {
            let s = truth
                .sigma_scale
                .as_ref()
                .map_or(1.0, |f| f64::from(f.data[p]));
            truth
                .sigmas
                .iter()
                .map(|&sg| gaussian_1d(sg * s, reach))
                .collect()
        })
        .collect();
    let profile = |p: usize, dx: usize, dy: usize| -> f64 {
        truth
            .weights
            .iter()
            .zip(&kernels[p])
            .map(|(wm, g)| f64::from(wm.data[p]) * g[reach + dx] * g[reach + dy])
            .sum()
    };
    let mut rd = vec![0.0; n * n];
    for yo in 0..h {
        for xo in 0..w {
            let o = yo * w + xo;
            for yi in 0..h {
                for xi in 0..w {
                    let i = yi * w + xi;
                    let dx = xo.abs_diff(xi);
                    let dy = yo.abs_diff(yi);
                    rd[o * n + i] = 0.5 * (profile(i, dx, dy) + profile(o, dx, dy));
                }
            }
        }
    }
    rd
}

/// Largest scene `render_direct` accepts (its matrix is `pixels²` f64).
pub const DIRECT_MAX_PIXELS: usize = 64 * 64;

/// Subsurface images for each irradiance by direct summation of eqs. 4
/// and 7: `L(xo) = Σ_xi ½ (P_xi(|xo-xi|) + P_xo(|xo-xi|)) Ê(xi)`. Light and
/// material outside the scene do not exist.
pub fn render_direct(truth: &Truth, irradiance: &[Field]) -> Result<Vec<Field>, SynthError> {
    truth.check()?;
    let n = truth.width * truth.height;
    if n > DIRECT_MAX_PIXELS {
        return Err(SynthError::TooLargeForDirect {
            pixels: n,
            bytes: n * n * 8,
        });
    }
    for e in irradiance {
        e.check("irradiance", truth.width, truth.height)?;
    }
    let rd = transport_matrix(truth);
    Ok(irradiance
        .iter()
        .map(|e| {
            let data = (0..n)
                .map(|o| {
                    let row = &rd[o * n..(o + 1) * n];
                    row.iter()
                        .zip(&e.data)
                        .map(|(r, &v)| r * f64::from(v))
                        .sum::<f64>() as f32
                })
                .collect();
            Field {
                width: truth.width,
                height: truth.height,
                data,
            }
        })
        .collect())
}

/// A zero-padded complex 2-D FFT grid: `nx x ny` complex samples, row-major.
struct Grid {
    nx: usize,
    ny: usize,
    fx: Arc<dyn Fft<f64>>,
    fy: Arc<dyn Fft<f64>>,
    ix: Arc<dyn Fft<f64>>,
    iy: Arc<dyn Fft<f64>>,
}

impl Grid {
    fn new(nx: usize, ny: usize) -> Grid {
        let mut planner = FftPlanner::new();
        Grid {
            nx,
            ny,
            fx: planner.plan_fft_forward(nx),
            fy: planner.plan_fft_forward(ny),
            ix: planner.plan_fft_inverse(nx),
            iy: planner.plan_fft_inverse(ny),
        }
    }

    /// In-place 2-D transform: rows, transpose, rows, transpose back.
    fn transform(&self, buf: &mut [Complex<f64>], inverse: bool) {
        let (rows, cols) = if inverse {
            (&self.ix, &self.iy)
        } else {
            (&self.fx, &self.fy)
        };
        rows.process(buf);
        let mut t = vec![Complex::new(0.0, 0.0); buf.len()];
        for y in 0..self.ny {
            for x in 0..self.nx {
                t[x * self.ny + y] = buf[y * self.nx + x];
            }
        }
        cols.process(&mut t);
        let scale = if inverse {
            1.0 / (self.nx * self.ny) as f64
        } else {
            1.0
        };
        for y in 0..self.ny {
            for x in 0..self.nx {
                buf[y * self.nx + x] = t[x * self.ny + y] * scale;
            }
        }
    }

    fn load(&self, f: &[f64], width: usize, height: usize) -> Vec<Complex<f64>> {
        let mut buf = vec![Complex::new(0.0, 0.0); self.nx * self.ny];
        for y in 0..height {
            for x in 0..width {
                buf[y * self.nx + x] = Complex::new(f[y * width + x], 0.0);
            }
        }
        buf
    }

    /// The 2-D spectrum of the kernel `g(dx) g(dy)`, laid out with wrap-around.
    /// Offsets up to `rx`, `ry` (the scene size less one: farther ones
    /// never connect two scene pixels).
    fn kernel_spectrum(&self, sigma: f64, rx: usize, ry: usize) -> Vec<Complex<f64>> {
        let gx_taps = gaussian_1d(sigma, rx);
        let gy_taps = gaussian_1d(sigma, ry);
        let mut buf = vec![Complex::new(0.0, 0.0); self.nx * self.ny];
        for (j, gy) in gy_taps.iter().enumerate() {
            let dy = j as isize - ry as isize;
            let yy = dy.rem_euclid(self.ny as isize) as usize;
            for (i, gx) in gx_taps.iter().enumerate() {
                let dx = i as isize - rx as isize;
                let xx = dx.rem_euclid(self.nx as isize) as usize;
                buf[yy * self.nx + xx] += Complex::new(gx * gy, 0.0);
            }
        }
        self.transform(&mut buf, false);
        buf
    }
}

/// Subsurface images for each irradiance through FFT convolutions:
/// `L = ½ Σ_h G_h*(W_h Ê) + ½ Σ_h W_h (G_h*Ê)`, zero outside the scene.
/// Linear convolution is exact: the grid is at least `2·size` so nothing
/// wraps, and the kernel is not truncated within the scene.
pub fn render_fft(truth: &Truth, irradiance: &[Field]) -> Result<Vec<Field>, SynthError> {
    truth.check()?;
    if truth.sigma_scale.is_some() {
        return Err(SynthError::VaryingWidths);
    }
    for e in irradiance {
        e.check("irradiance", truth.width, truth.height)?;
    }
    let (w, h) = (truth.width, truth.height);
    let grid = Grid::new((2 * w).next_power_of_two(), (2 * h).next_power_of_two());
    let spectra: Vec<Vec<Complex<f64>>> = truth
        .sigmas
        .iter()
        .map(|&s| grid.kernel_spectrum(s, w - 1, h - 1))
        .collect();
    let weights: Vec<Vec<f64>> = truth
        .weights
        .iter()
        .map(|f| f.data.iter().map(|&v| f64::from(v)).collect())
        .collect();
    let render_one = |e: &Field| -> Field {
        let ev: Vec<f64> = e.data.iter().map(|&v| f64::from(v)).collect();
        let e_hat = {
            let mut b = grid.load(&ev, w, h);
            grid.transform(&mut b, false);
            b
        };
        let mut out = vec![0.0f64; w * h];
        let mut scattered = vec![Complex::new(0.0, 0.0); grid.nx * grid.ny];
        for (wm, gs) in weights.iter().zip(&spectra) {
            // Light entering at xi spreads with xi's profile.
            let we: Vec<f64> = wm.iter().zip(&ev).map(|(a, b)| a * b).collect();
            let mut b = grid.load(&we, w, h);
            grid.transform(&mut b, false);
            for ((acc, v), g) in scattered.iter_mut().zip(&b).zip(gs) {
                *acc += v * g;
            }
            // Light leaving at xo gathers with xo's profile.
            let mut c: Vec<Complex<f64>> = e_hat.iter().zip(gs).map(|(a, g)| a * g).collect();
            grid.transform(&mut c, true);
            for y in 0..h {
                for x in 0..w {
                    out[y * w + x] += 0.5 * wm[y * w + x] * c[y * grid.nx + x].re;
                }
            }
        }
        grid.transform(&mut scattered, true);
        for y in 0..h {
            for x in 0..w {
                out[y * w + x] += 0.5 * scattered[y * grid.nx + x].re;
            }
        }
        Field {
            width: w,
            height: h,
            data: out.into_iter().map(|v| v as f32).collect(),
        }
    };
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(irradiance.len().max(1));
    let chunk = irradiance.len().div_ceil(threads.max(1)).max(1);
    let mut out = Vec::with_capacity(irradiance.len());
    std::thread::scope(|scope| {
        let handles: Vec<_> = irradiance
            .chunks(chunk)
            .map(|part| scope.spawn(move || part.iter().map(render_one).collect::<Vec<_>>()))
            .collect();
        for handle in handles {
            // A panic in a worker is a bug in this module; re-raise it.
            out.extend(
                handle
                    .join()
                    .unwrap_or_else(|p| std::panic::resume_unwind(p)),
            );
        }
    });
    Ok(out)
}

/// Adds independent Gaussian noise of standard deviation `relative · RMS`
/// (the RMS of the field's own samples) to every sample.
pub fn add_noise(field: &mut Field, relative: f64, rng: &mut ChaCha8Rng) {
    if relative <= 0.0 || field.data.is_empty() {
        return;
    }
    let rms = (field
        .data
        .iter()
        .map(|&v| f64::from(v).powi(2))
        .sum::<f64>()
        / field.data.len() as f64)
        .sqrt();
    let sd = relative * rms;
    if let Ok(normal) = Normal::new(0.0, sd) {
        for v in &mut field.data {
            *v = (f64::from(*v) + normal.sample(rng)) as f32;
        }
    }
}

/// Illuminations to relight a truth (or an estimate) under.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Light {
    /// Unit irradiance everywhere.
    Uniform,
    /// A vertical line of unit irradiance, `width` pixels wide, centred at
    /// column `x` (pixel-area coverage, so sub-pixel positions are smooth).
    VerticalLine { x: f64, width: f64 },
    /// A disc of unit irradiance (pixel-area coverage by 4x4 supersampling).
    Disc { cx: f64, cy: f64, radius: f64 },
    /// Unit irradiance on one pixel.
    Point { x: usize, y: usize },
}

impl Light {
    /// The light's irradiance image on a `width x height` grid.
    pub fn field(&self, width: usize, height: usize) -> Field {
        match *self {
            Light::Uniform => Field::filled(width, height, 1.0),
            Light::VerticalLine { x, width: lw } => Field::from_fn(width, height, |px, _| {
                let (a, b) = (px as f64, px as f64 + 1.0);
                let (l, r) = (x - 0.5 * lw, x + 0.5 * lw);
                (b.min(r) - a.max(l)).max(0.0)
            }),
            Light::Disc { cx, cy, radius } => Field::from_fn(width, height, |px, py| {
                let mut inside = 0;
                for sy in 0..4 {
                    for sx in 0..4 {
                        let x = px as f64 + (sx as f64 + 0.5) / 4.0;
                        let y = py as f64 + (sy as f64 + 0.5) / 4.0;
                        if (x - cx).powi(2) + (y - cy).powi(2) <= radius * radius {
                            inside += 1;
                        }
                    }
                }
                f64::from(inside) / 16.0
            }),
            Light::Point { x, y } => {
                Field::from_fn(
                    width,
                    height,
                    |px, py| if (px, py) == (x, y) { 1.0 } else { 0.0 },
                )
            }
        }
    }
}

/// The three test lights of the benchmark on a `width x height` region:
/// uniform, a 2-pixel vertical line through the centre, a disc of radius
/// `width/8` at the centre.
pub fn standard_lights(width: usize, height: usize) -> [(&'static str, Light); 3] {
    [
        ("uniform", Light::Uniform),
        (
            "line",
            Light::VerticalLine {
                x: 0.5 * width as f64,
                width: 2.0,
            },
        ),
        (
            "disc",
            Light::Disc {
                cx: 0.5 * width as f64,
                cy: 0.5 * height as f64,
                radius: width.min(height) as f64 / 8.0,
            },
        ),
    ]
}

/// Which renderer produces a dataset's observations.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Renderer {
    Direct,
    Fft,
}

/// Everything that defines a synthetic measurement.
#[derive(Clone, Debug, PartialEq)]
pub struct DatasetConfig {
    pub width: usize,
    pub height: usize,
    /// The region the patterns are scaled to (the estimator's ROI).
    pub region: Region,
    pub sigmas: Vec<f64>,
    pub materials: MaterialConfig,
    /// Spatial variation of the widths (`σ_h(x) = σ_h (1 + a·field)`,
    /// `field` in -1..1): 0 keeps the truth inside the model family.
    pub sigma_variation: f64,
    pub vignetting: f64,
    /// Noise on the irradiance (reference plate) images, relative to RMS.
    pub irradiance_noise: f64,
    /// Noise on the observed (subsurface) images, relative to RMS.
    pub observed_noise: f64,
    pub renderer: Renderer,
    pub noise_seed: u64,
}

impl DatasetConfig {
    /// A square scene equal to its region, in the model family, noise-free.
    pub fn square(size: usize, sigmas: Vec<f64>, renderer: Renderer) -> DatasetConfig {
        DatasetConfig {
            width: size,
            height: size,
            region: Region::new(0, 0, size, size),
            sigmas,
            materials: MaterialConfig {
                feature_px: size as f64 / 4.0,
                blend_px: size as f64 / 24.0,
                ..MaterialConfig::default()
            },
            sigma_variation: 0.0,
            vignetting: 0.25,
            irradiance_noise: 0.0,
            observed_noise: 0.0,
            renderer,
            noise_seed: 7,
        }
    }
}

/// A synthetic measurement: irradiance and observed images per pattern, and
/// the truth that produced them.
#[derive(Clone, Debug)]
pub struct Dataset {
    pub config: DatasetConfig,
    pub patterns: Vec<Sinusoid>,
    pub irradiance: Vec<Field>,
    pub observed: Vec<Field>,
    pub truth: Truth,
}

/// Builds the truth of `cfg` (weights, widths, optional width variation).
pub fn make_truth(cfg: &DatasetConfig) -> Truth {
    let weights = heterogeneous_weights(cfg.width, cfg.height, cfg.sigmas.len(), &cfg.materials);
    let sigma_scale = (cfg.sigma_variation != 0.0).then(|| {
        let (w, h) = (cfg.width as f64, cfg.height as f64);
        Field::from_fn(cfg.width, cfg.height, |x, y| {
            let f = (TAU * (x as f64 + 0.5) / w).sin() * (0.5 * TAU * (y as f64 + 0.5) / h).cos();
            1.0 + cfg.sigma_variation * f
        })
    });
    Truth {
        width: cfg.width,
        height: cfg.height,
        sigmas: cfg.sigmas.clone(),
        weights,
        sigma_scale,
    }
}

/// Renders `truth` under each irradiance with the chosen renderer.
pub fn render(
    truth: &Truth,
    irradiance: &[Field],
    renderer: Renderer,
) -> Result<Vec<Field>, SynthError> {
    match renderer {
        Renderer::Direct => render_direct(truth, irradiance),
        Renderer::Fft => render_fft(truth, irradiance),
    }
}

/// Generates the 32-pattern measurement of `cfg`: noise-free irradiance is
/// rendered through the truth, then noise (if any) is added to both stacks.
pub fn generate(cfg: &DatasetConfig) -> Result<Dataset, SynthError> {
    if cfg.width == 0 || cfg.height == 0 {
        return Err(SynthError::EmptyScene {
            width: cfg.width,
            height: cfg.height,
        });
    }
    cfg.region.check(cfg.width, cfg.height)?;
    let truth = make_truth(cfg);
    let vig = vignetting(cfg.width, cfg.height, cfg.vignetting);
    let patterns = estimation_sinusoids();
    let mut irradiance: Vec<Field> = patterns
        .iter()
        .map(|p| {
            Field::from_fn(cfg.width, cfg.height, |x, y| {
                f64::from(vig.get(x, y)) * p.value(x, y, cfg.region)
            })
        })
        .collect();
    let mut observed = render(&truth, &irradiance, cfg.renderer)?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.noise_seed);
    for f in &mut irradiance {
        add_noise(f, cfg.irradiance_noise, &mut rng);
    }
    for f in &mut observed {
        add_noise(f, cfg.observed_noise, &mut rng);
    }
    Ok(Dataset {
        config: cfg.clone(),
        patterns,
        irradiance,
        observed,
        truth,
    })
}

/// Ground-truth relighting: the truth's subsurface image under `light`.
pub fn relight_truth(truth: &Truth, light: Light, renderer: Renderer) -> Result<Field, SynthError> {
    let e = light.field(truth.width, truth.height);
    let mut out = render(truth, std::slice::from_ref(&e), renderer)?;
    Ok(out.remove(0))
}

/// A random number generator for callers that add their own noise.
pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small_truth(varying: bool) -> Truth {
        let mut cfg = DatasetConfig::square(20, vec![3.0, 1.2, 0.6], Renderer::Direct);
        cfg.sigma_variation = if varying { 0.3 } else { 0.0 };
        make_truth(&cfg)
    }

    #[test]
    fn kernel_is_normalised_and_symmetric() {
        for sigma in [0.3, 0.5, 2.0, 17.0] {
            let g = gaussian_1d(sigma, (14.0 * sigma).ceil() as usize);
            let sum: f64 = g.iter().sum();
            assert!((sum - 1.0).abs() < 1e-12, "σ={sigma}: sum {sum}");
            let n = g.len();
            for i in 0..n / 2 {
                assert_eq!(g[i], g[n - 1 - i]);
            }
        }
    }

    #[test]
    fn fft_renderer_matches_direct_summation() {
        let truth = small_truth(false);
        let region = Region::new(0, 0, 20, 20);
        let vig = vignetting(20, 20, 0.2);
        let e: Vec<Field> = estimation_sinusoids()
            .iter()
            .step_by(5)
            .map(|p| {
                Field::from_fn(20, 20, |x, y| {
                    f64::from(vig.get(x, y)) * p.value(x, y, region)
                })
            })
            .collect();
        let a = render_direct(&truth, &e).unwrap();
        let b = render_fft(&truth, &e).unwrap();
        for (fa, fb) in a.iter().zip(&b) {
            let scale = fa.data.iter().map(|v| v.abs()).fold(0.0f32, f32::max);
            for (va, vb) in fa.data.iter().zip(&fb.data) {
                assert!((va - vb).abs() <= 1e-5 * scale, "{va} vs {vb}");
            }
        }
    }

    #[test]
    fn uniform_light_on_a_homogeneous_slab_conserves_energy_in_the_interior() {
        // One material, one narrow width: far from the border the slab
        // returns its albedo times the incident light.
        let truth = Truth {
            width: 24,
            height: 24,
            sigmas: vec![1.0],
            weights: vec![Field::filled(24, 24, 0.6)],
            sigma_scale: None,
        };
        let out = relight_truth(&truth, Light::Uniform, Renderer::Direct).unwrap();
        assert!((out.get(12, 12) - 0.6).abs() < 1e-6);
        // At the border half the neighbourhood is missing.
        assert!(out.get(0, 12) < 0.5);
    }

    #[test]
    fn varying_widths_change_the_image_and_only_direct_renders_them() {
        let fixed = small_truth(false);
        let varying = small_truth(true);
        let e = vec![Field::filled(20, 20, 1.0)];
        assert_eq!(render_fft(&varying, &e), Err(SynthError::VaryingWidths));
        let a = render_direct(&fixed, &e).unwrap();
        let b = render_direct(&varying, &e).unwrap();
        let diff: f32 = a[0]
            .data
            .iter()
            .zip(&b[0].data)
            .map(|(x, y)| (x - y).abs())
            .sum();
        assert!(diff > 1e-3);
    }

    #[test]
    fn weights_are_heterogeneous_and_non_negative() {
        let w = heterogeneous_weights(64, 64, 6, &MaterialConfig::default());
        assert_eq!(w.len(), 6);
        for m in &w {
            assert!(m.data.iter().all(|&v| v >= 0.0 && v.is_finite()));
        }
        // Total albedo varies across the image (several materials).
        let total: Vec<f32> = (0..64 * 64)
            .map(|i| w.iter().map(|m| m.data[i]).sum())
            .collect();
        let lo = total.iter().cloned().fold(f32::INFINITY, f32::min);
        let hi = total.iter().cloned().fold(0.0f32, f32::max);
        assert!(hi - lo > 0.1, "albedo range {lo}..{hi}");
    }

    #[test]
    fn bad_input_is_an_error() {
        let mut cfg = DatasetConfig::square(16, vec![1.0], Renderer::Direct);
        cfg.region = Region::new(8, 8, 16, 16);
        assert!(matches!(
            generate(&cfg),
            Err(SynthError::RegionOutside { .. })
        ));
        let mut t = small_truth(false);
        t.sigmas[1] = -1.0;
        assert!(matches!(
            render_direct(&t, &[]),
            Err(SynthError::BadSigma { index: 1, .. })
        ));
        let t = small_truth(false);
        let e = vec![Field::filled(10, 20, 1.0)];
        assert!(matches!(
            render_fft(&t, &e),
            Err(SynthError::SizeMismatch { .. })
        ));
    }

    #[test]
    fn noise_has_the_requested_level() {
        let mut f = Field::filled(200, 200, 2.0);
        let clean = f.clone();
        add_noise(&mut f, 0.01, &mut rng(3));
        let var: f64 = f
            .data
            .iter()
            .zip(&clean.data)
            .map(|(a, b)| f64::from(a - b).powi(2))
            .sum::<f64>()
            / 40000.0;
        let sd = var.sqrt();
        assert!((sd - 0.02).abs() < 0.001, "sd {sd}");
    }
}
