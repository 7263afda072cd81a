//! The discrete Gaussian kernels of the model and their spectra.
//!
//! Normalisation (method.md leaves it open): `G_σ(dx, dy) = g_σ(dx) g_σ(dy)`
//! with `g_σ(k) = exp(-k²/2σ²) / Z(σ)`, `Z(σ) = Σ_{j∈ℤ} exp(-j²/2σ²)`: the
//! Gaussian sampled at integer pixel offsets and normalised to unit sum on
//! the whole lattice, so a homogeneous infinite slab returns exactly its
//! albedo `Σ_h w_h`. This is also the convention of the LinSSS renderer,
//! which makes the `.sss` export exact. `Z` is summed out to `12σ`, beyond
//! which terms are below `f64` resolution.
//!
//! Support: taps are kept up to a radius `R` fixed for a problem (from the
//! upper bound on σ, see [`support_radius`]), so the model is a smooth
//! function of σ; offsets beyond `R` weigh less than `exp(-6.5²/2) ≈ 7e-10`
//! of the centre tap for any admissible σ. Along an axis of `n` pixels only
//! offsets below `n` can connect two pixels of the region, so taps are
//! kept to `min(R, n-1)` and nothing is lost.
//!
//! Grid: the FFT grid pads the region by `5σ_max` ([`GRID_WIDTHS`]), not
//! by `R`. Light a kernel carries further than the padding along an axis
//! wraps around the grid onto the region's far side instead of leaving it;
//! that is the Gaussian's one-sided tail beyond 5 widths, `Q(5) ≈ 2.9e-7`
//! of the widest kernel's light at most (`Q(5.6) ≈ 1e-8` at the 31.5 px
//! the demo's fit ends at), below the rounding of the `f32` sums it
//! enters. Padding by `R` instead cost a 576² grid for the demo's 336²
//! region where 512² holds it.

/// Kernel support in widths: taps beyond it are below `f32`'s ε/100 of the
/// centre, so the band-limited spectra stay exact (see `conv::Band`).
const SUPPORT_WIDTHS: f64 = 6.5;

/// Zero padding of the FFT grid in widths (see the module's "Grid").
const GRID_WIDTHS: f64 = 5.0;

/// Radius beyond which the kernel of the widest admissible σ is dropped.
pub fn support_radius(sigma_max: f64, width: usize, height: usize) -> usize {
    widths_to_px(SUPPORT_WIDTHS, sigma_max, width, height)
}

/// `widths · σ` in whole pixels, at least 1 and no more than the longer
/// side's `n - 1` offsets that connect region pixels.
fn widths_to_px(widths: f64, sigma: f64, width: usize, height: usize) -> usize {
    let r = (widths * sigma).ceil().max(1.0) as usize;
    r.min(width.max(height).saturating_sub(1)).max(1)
}

/// An upper bound on the widths, the support radius that holds them and
/// the grid padding they need.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WidthBound {
    pub sigma_max: f64,
    pub radius: usize,
    pub pad: usize,
}

impl WidthBound {
    /// The admissible bound: `sigma_max`, its radius and padding clipped to
    /// the region.
    pub fn full(sigma_max: f64, width: usize, height: usize) -> WidthBound {
        WidthBound {
            sigma_max,
            radius: support_radius(sigma_max, width, height),
            pad: widths_to_px(GRID_WIDTHS, sigma_max, width, height),
        }
    }

    /// The bound a fit whose widths start at most at `start` works under
    /// first: the widest σ that the smallest fast FFT grid holding `start`
    /// holds too (never above `full`). A transform costs what its grid
    /// costs, whatever σ: on a 336 px region the full bound of 64 px
    /// (padding clipped to 335) needs a 768² grid, while widths up to
    /// 35.2 px fit on 512². A fit whose widest width ends pressed against
    /// this bound goes on under the full one (`fit`).
    pub fn first(start: f64, full: WidthBound, width: usize, height: usize) -> WidthBound {
        let p0 = widths_to_px(GRID_WIDTHS, start, width, height);
        let room =
            |side: usize| super::conv::fast_size(side + p0.min(side.saturating_sub(1))) - side;
        let pad = room(width).min(room(height)).max(p0);
        if pad >= full.pad {
            return full;
        }
        let sigma_max = (pad as f64 / GRID_WIDTHS).min(full.sigma_max);
        WidthBound {
            sigma_max,
            radius: support_radius(sigma_max, width, height),
            pad,
        }
    }

    /// Whether a fit ending with widest width `sigma` was held back by this
    /// bound (within the last 2 % below it).
    pub fn presses(&self, sigma: f64) -> bool {
        sigma * 1.02 >= self.sigma_max
    }
}

/// The one-sided taps `g_σ(k)`, `k = 0..=radius`, and `∂g_σ(k)/∂σ`.
#[derive(Clone, Debug, PartialEq)]
pub struct Taps {
    pub g: Vec<f64>,
    pub dg: Vec<f64>,
}

/// `sigma == 0` is the unit impulse (the surface reflection's kernel: it
/// reflects light where it lands), with zero derivative.
pub fn taps(sigma: f64, radius: usize) -> Taps {
    if sigma == 0.0 {
        let mut g = vec![0.0; radius + 1];
        g[0] = 1.0;
        return Taps {
            g,
            dg: vec![0.0; radius + 1],
        };
    }
    let s2 = sigma * sigma;
    let s3 = s2 * sigma;
    let e = |k: f64| (-0.5 * k * k / s2).exp();
    let norm_radius = ((12.0 * sigma).ceil() as usize).max(radius).max(1);
    let mut z = 1.0;
    let mut dz = 0.0;
    for j in 1..=norm_radius {
        let jf = j as f64;
        let ej = e(jf);
        z += 2.0 * ej;
        dz += 2.0 * ej * jf * jf / s3;
    }
    let mut g = Vec::with_capacity(radius + 1);
    let mut dg = Vec::with_capacity(radius + 1);
    for k in 0..=radius {
        let kf = k as f64;
        let ek = e(kf);
        g.push(ek / z);
        dg.push(ek * (kf * kf / s3) / z - ek * dz / (z * z));
    }
    Taps { g, dg }
}

/// The DFT on a grid of `p` points of the symmetric kernel with one-sided
/// taps `t` (`t[k] = t[-k]`, periodised with period `p`), at bins
/// `0..bins`: `ĝ(m) = t_0 + 2 Σ_k t_k cos(2π k m / p)`, real because the
/// kernel is symmetric. `p` must exceed `2·(t.len()-1)` so taps do not
/// overlap themselves.
pub fn spectrum(t: &[f64], p: usize, bins: usize) -> Vec<f64> {
    let cos: Vec<f64> = (0..p)
        .map(|i| (std::f64::consts::TAU * i as f64 / p as f64).cos())
        .collect();
    (0..bins)
        .map(|m| {
            let mut acc = t[0];
            let mut idx = 0usize;
            for &tk in &t[1..] {
                idx += m;
                if idx >= p {
                    idx -= p;
                }
                acc += 2.0 * tk * cos[idx];
            }
            acc
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn taps_sum_to_one_and_derivative_sums_to_zero() {
        for sigma in [0.3, 0.5, 1.0, 4.0, 30.0] {
            let t = taps(sigma, (10.0 * sigma).ceil() as usize + 2);
            let sum: f64 = t.g[0] + 2.0 * t.g[1..].iter().sum::<f64>();
            let dsum: f64 = t.dg[0] + 2.0 * t.dg[1..].iter().sum::<f64>();
            assert!((sum - 1.0).abs() < 1e-12, "σ={sigma} sum={sum}");
            assert!(dsum.abs() < 1e-12, "σ={sigma} dsum={dsum}");
        }
    }

    #[test]
    fn derivative_matches_central_difference() {
        let h = 1e-6;
        for sigma in [0.4, 2.5, 11.0] {
            let t = taps(sigma, 40);
            let a = taps(sigma + h, 40);
            let b = taps(sigma - h, 40);
            for k in 0..=40 {
                let fd = (a.g[k] - b.g[k]) / (2.0 * h);
                assert!(
                    (fd - t.dg[k]).abs() <= 1e-7 * (1.0 + t.dg[k].abs()),
                    "σ={sigma} k={k}"
                );
            }
        }
    }

    #[test]
    fn variance_is_close_to_sigma_squared() {
        // A sampled Gaussian on the unit lattice has variance σ² to within
        // exponentially small terms once σ is above about 0.7 px.
        let sigma = 3.0;
        let t = taps(sigma, 60);
        let var: f64 = 2.0
            * t.g
                .iter()
                .enumerate()
                .map(|(k, g)| (k * k) as f64 * g)
                .sum::<f64>();
        assert!((var - sigma * sigma).abs() < 1e-9);
    }

    #[test]
    fn spectrum_matches_direct_dft() {
        // Radius 15 = 7.5σ: the dropped tail is below 1e-13, so the DC bin
        // is the unit sum (and p = 32 > 2·15 keeps taps from overlapping).
        let t = taps(2.0, 15).g;
        let p = 32;
        let s = spectrum(&t, p, p / 2 + 1);
        for (m, &sm) in s.iter().enumerate() {
            let mut re = 0.0;
            for k in -15i64..=15 {
                let x = k.rem_euclid(p as i64) as f64;
                re += t[k.unsigned_abs() as usize]
                    * (std::f64::consts::TAU * x * m as f64 / p as f64).cos();
            }
            assert!((re - sm).abs() < 1e-12);
        }
        assert!((s[0] - 1.0).abs() < 1e-9);
    }

    #[test]
    fn first_bound_is_what_the_smallest_grid_holds() {
        let full = WidthBound::full(64.0, 336, 336);
        assert_eq!((full.radius, full.pad), (335, 320));
        // 336 + 5·32 = 496 needs a 512 grid, which pads by 176 = 5·35.2.
        let first = WidthBound::first(32.0, full, 336, 336);
        assert_eq!(first.pad, 176);
        assert!((first.sigma_max - 176.0 / 5.0).abs() < 1e-12);
        assert_eq!(super::super::conv::fast_size(336 + first.pad), 512);
        assert_eq!(first.radius, (6.5f64 * 35.2).ceil() as usize);
        // Where the smallest grid already holds the whole region, nothing
        // is gained by a lower bound.
        let f256 = WidthBound::full(64.0, 256, 256);
        assert_eq!(WidthBound::first(32.0, f256, 256, 256), f256);
        assert!(first.presses(first.sigma_max * 0.99));
        assert!(!first.presses(first.sigma_max * 0.9));
    }

    #[test]
    fn support_radius_is_clipped_to_the_region() {
        assert_eq!(support_radius(64.0, 256, 256), 255);
        assert_eq!(support_radius(10.0, 256, 256), 65);
        assert_eq!(support_radius(64.0, 1024, 1024), 416);
    }
}
