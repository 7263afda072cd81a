//! From validated camera frames to the compressed, scaled problem a fit
//! works on.
//!
//! Compression: the model is linear in the irradiance, so for any
//! orthogonal `NL x NL` matrix `V` the objective `Σ_l ‖M(I_l - L(Ê_l))‖²`
//! equals the same sum over the "virtual patterns" `Ê V_k`, `I V_k`.
//! Taking `V` from the eigenvectors of the irradiance Gram matrix
//! `Ê_lᵀ Ê_l'`, the directions with (near) zero eigenvalue carry no light:
//! their model term vanishes and they only add the constant `‖M I V_k‖²`.
//! The 32 protocol sinusoids span 17 dimensions (DC plus a sine and a
//! cosine per frequency and axis), so a noise-free fit works on 17 planes
//! instead of 32, exactly. Measured irradiance is full rank: its noise
//! fills every direction. Directions whose energy is within
//! `noise_floor_factor` (in amplitude) of the noise floor carry no light
//! the patterns put there, only noise, and their observations only the
//! material's noise: they are dropped like the empty ones, which is what
//! makes the 128-image fit of total images affordable (56 directions kept
//! on the simulated rig).
//!
//! Scaling: irradiance and observations are divided by their RMS so that
//! the solver works with weights of order one whatever the camera units;
//! weights are scaled back on output.

use super::linalg::symmetric_eigen;
use super::model::Problem;
use super::real::Real;
use super::ChannelData;
use rayon::prelude::*;
use scatterscan_types::image::Rect;

pub struct Prepared<T: Real> {
    pub problem: Problem<T>,
    /// Weights in camera units = solver weights × `weight_scale`.
    pub weight_scale: f64,
    /// `Σ M I²` over the used patterns, in solver units.
    pub target_energy: f64,
    /// `Σ ‖M I V_k‖²` over the dropped directions, in solver units.
    pub dropped_energy: f64,
    pub rank: usize,
}

/// The Gram eigenvalue of a direction that holds only measurement noise:
/// the median of the smallest quarter of the spectrum (descending
/// `lambda`). The protocol's patterns span far fewer directions than there
/// are patterns (17 of the 32 sinusoids, 53 of the 128 products, plus a few
/// harmonics of the projector's gamma), so that quarter is noise; a
/// noise-free spectrum ends near zero and drops nothing.
fn noise_floor(lambda: &[f64]) -> f64 {
    let quarter = (lambda.len() / 4).max(1);
    let tail = &lambda[lambda.len() - quarter..];
    tail[tail.len() / 2].max(0.0)
}

/// Crops the fit region of plane `p` into f64.
fn crop64(p: &scatterscan_types::image::Plane<f32>, rect: Rect) -> Vec<f64> {
    let mut out = Vec::with_capacity(rect.width * rect.height);
    for y in rect.y..rect.y + rect.height {
        let row = &p.data[y * p.width + rect.x..y * p.width + rect.x + rect.width];
        out.extend(row.iter().map(|&v| f64::from(v)));
    }
    out
}

/// The validity mask of the fit region as 0/1.
pub fn mask_of(data: &ChannelData, rect: Rect) -> Vec<f64> {
    let mut out = Vec::with_capacity(rect.width * rect.height);
    for y in rect.y..rect.y + rect.height {
        for x in rect.x..rect.x + rect.width {
            let ok = data.valid.is_none_or(|m| m.get(x, y));
            out.push(if ok { 1.0 } else { 0.0 });
        }
    }
    out
}

/// Builds the problem for the patterns `use_patterns` of `data` on `rect`.
pub fn prepare<T: Real>(
    data: &ChannelData,
    use_patterns: &[usize],
    rect: Rect,
    ng: usize,
    radius: usize,
    rank_tolerance: f64,
    noise_floor_factor: f64,
) -> Prepared<T> {
    let n = rect.width * rect.height;
    let nl = use_patterns.len();
    let e: Vec<Vec<f64>> = use_patterns
        .par_iter()
        .map(|&l| crop64(&data.irradiance[l], rect))
        .collect();
    let mask = mask_of(data, rect);
    let obs: Vec<Vec<f64>> = use_patterns
        .par_iter()
        .map(|&l| {
            let mut v = crop64(&data.observed[l], rect);
            for (x, &m) in v.iter_mut().zip(&mask) {
                // Invalid pixels may hold anything, NaN included.
                if m == 0.0 {
                    *x = 0.0;
                }
            }
            v
        })
        .collect();
    // Gram matrix of the irradiance over the whole fit region (it enters
    // the model everywhere, masked or not).
    let pairs: Vec<(usize, usize)> = (0..nl).flat_map(|i| (i..nl).map(move |j| (i, j))).collect();
    let vals: Vec<f64> = pairs
        .par_iter()
        .map(|&(i, j)| e[i].iter().zip(&e[j]).map(|(a, b)| a * b).sum())
        .collect();
    let mut gram = vec![0.0; nl * nl];
    for (&(i, j), &v) in pairs.iter().zip(&vals) {
        gram[i * nl + j] = v;
        gram[j * nl + i] = v;
    }
    let (lambda, vecs) = symmetric_eigen(&gram, nl);
    let top = lambda
        .first()
        .copied()
        .unwrap_or(0.0)
        .max(f64::MIN_POSITIVE);
    let floor = noise_floor_factor * noise_floor_factor * noise_floor(&lambda);
    let keep = (rank_tolerance * rank_tolerance * top).max(floor);
    let rank = lambda.iter().take_while(|&&l| l > keep).count().max(1);
    let s_e = (lambda.iter().map(|l| l.max(0.0)).sum::<f64>() / (n * nl) as f64)
        .sqrt()
        .max(f64::MIN_POSITIVE);
    let valid = mask.iter().filter(|&&m| m > 0.0).count().max(1);
    let obs_energy: f64 = obs
        .iter()
        .map(|v| v.iter().map(|x| x * x).sum::<f64>())
        .sum();
    let s_i = (obs_energy / (valid * nl) as f64)
        .sqrt()
        .max(f64::MIN_POSITIVE);
    let combine = |stack: &[Vec<f64>], k: usize, scale: f64| -> Vec<f64> {
        let mut out = vec![0.0; n];
        for (l, plane) in stack.iter().enumerate() {
            let c = vecs[l * nl + k] / scale;
            for (o, &v) in out.iter_mut().zip(plane) {
                *o += c * v;
            }
        }
        out
    };
    let virt_e: Vec<Vec<f64>> = (0..rank)
        .into_par_iter()
        .map(|k| combine(&e, k, s_e))
        .collect();
    let virt_i: Vec<Vec<f64>> = (0..rank)
        .into_par_iter()
        .map(|k| combine(&obs, k, s_i))
        .collect();
    let target_energy = obs_energy / (s_i * s_i);
    // `V` is orthogonal, so the dropped directions hold what the kept ones
    // do not (no need to form them).
    let kept_energy: f64 = virt_i
        .iter()
        .map(|v| v.iter().map(|x| x * x).sum::<f64>())
        .sum();
    let dropped_energy = (target_energy - kept_energy).max(0.0);
    let to_t = |stack: &[Vec<f64>]| -> Vec<T> {
        stack
            .iter()
            .flat_map(|v| v.iter().map(|&x| T::of(x)))
            .collect()
    };
    let problem = Problem::new(
        rect.width,
        rect.height,
        ng,
        radius,
        to_t(&virt_e),
        to_t(&virt_i),
        mask.iter().map(|&m| T::of(m)).collect(),
    );
    Prepared {
        problem,
        weight_scale: s_i / s_e,
        target_energy,
        dropped_energy,
        rank,
    }
}
