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
//! the patterns put there, or so little that their irradiance is mostly
//! noise, and their observations mostly the material's noise: they are
//! dropped like the empty ones, which is what makes the 128-image fit of
//! total images affordable (53 of 124 directions kept on the simulated
//! rig).
//!
//! Scaling: irradiance and observations are divided by their RMS so that
//! the solver works with weights of order one whatever the camera units;
//! weights are scaled back on output.

use super::gaussian::WidthBound;
use super::linalg::symmetric_eigen;
use super::model::Problem;
use super::real::Real;
use super::{ChannelData, EstimateError, EstimatorConfig};
use rayon::prelude::*;
use scatterscan_types::image::{Plane, Rect};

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
fn crop64(p: &Plane<f32>, rect: Rect) -> Vec<f64> {
    let mut out = Vec::with_capacity(rect.width * rect.height);
    for y in rect.y..rect.y + rect.height {
        let row = &p.data[y * p.width + rect.x..y * p.width + rect.x + rect.width];
        out.extend(row.iter().map(|&v| f64::from(v)));
    }
    out
}

/// The irradiance's pattern space: the Gram matrix's eigenvalues
/// (descending) and eigenvectors (columns, row-major `NL x NL`), and how
/// many directions the compression keeps.
struct PatternSpace {
    lambda: Vec<f64>,
    vecs: Vec<f64>,
    rank: usize,
}

/// The pattern space of the irradiance crops `e` (`n` pixels each): the
/// directions whose eigenvalue stands above `rank_tolerance²` of the
/// largest and above `noise_floor_factor²` times the noise floor are kept
/// (at least one).
fn pattern_space(
    e: &[Vec<f64>],
    n: usize,
    rank_tolerance: f64,
    noise_floor_factor: f64,
) -> PatternSpace {
    let gram = gram(e, n);
    let (lambda, vecs) = symmetric_eigen(&gram, e.len());
    let top = lambda
        .first()
        .copied()
        .unwrap_or(0.0)
        .max(f64::MIN_POSITIVE);
    let floor = noise_floor_factor * noise_floor_factor * noise_floor(&lambda);
    let keep = (rank_tolerance * rank_tolerance * top).max(floor);
    let rank = lambda.iter().take_while(|&&l| l > keep).count().max(1);
    PatternSpace { lambda, vecs, rank }
}

/// How many pattern directions an estimate with `cfg` would keep for the
/// irradiance planes `irradiance` on `rect` (frame coordinates): the same
/// compression [`prepare`] applies. The spectrum's shape, not its scale,
/// decides the rank, so planes subsampled on a grid that does not alias
/// the patterns (a caller's cheap view of large frames) give the full
/// region's rank.
pub fn pattern_rank(
    irradiance: &[Plane<f32>],
    rect: Rect,
    cfg: &EstimatorConfig,
) -> Result<usize, EstimateError> {
    if let Some(p) = irradiance
        .iter()
        .find(|p| !rect.fits_in(p.width, p.height) || p.data.len() != p.width * p.height)
    {
        return Err(EstimateError::RoiOutside {
            roi: rect,
            width: p.width,
            height: p.height,
        });
    }
    if irradiance.is_empty() || rect.width == 0 || rect.height == 0 {
        return Ok(0);
    }
    let e: Vec<Vec<f64>> = irradiance.par_iter().map(|p| crop64(p, rect)).collect();
    let n = e[0].len();
    Ok(pattern_space(&e, n, cfg.rank_tolerance, cfg.noise_floor_factor).rank)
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

/// Pixels per block of [`gram`] and [`combine`]: every pattern's slice of
/// one block (124 patterns x 512 f64: 0.5 MB) stays in cache while all
/// pairs or all directions use it, instead of every plane being streamed
/// from memory once per pair or per direction.
const BLOCK: usize = 512;

/// `Σ_x a_i(x) a_j(x)` for every pair of `planes` (`n` pixels each),
/// row-major. Partial sums per block are added in block order, so the
/// result does not depend on the thread count.
fn gram(planes: &[Vec<f64>], n: usize) -> Vec<f64> {
    let nl = planes.len();
    let partials: Vec<Vec<f64>> = (0..n.div_ceil(BLOCK))
        .into_par_iter()
        .map(|b| {
            let r = b * BLOCK..((b + 1) * BLOCK).min(n);
            let src: Vec<&[f64]> = planes.iter().map(|p| &p[r.clone()]).collect();
            let mut g = vec![0.0; nl * nl];
            gram_block(&src, &mut g);
            g
        })
        .collect();
    let mut gram = vec![0.0; nl * nl];
    for p in &partials {
        for (a, b) in gram.iter_mut().zip(p) {
            *a += b;
        }
    }
    for i in 0..nl {
        for j in 0..i {
            gram[j * nl + i] = gram[i * nl + j];
        }
    }
    gram
}

/// `g[i·nl + j] = dot(src[i], src[j])` for every `j ≤ i` (`nl` planes of
/// one block).
fn gram_block(src: &[&[f64]], g: &mut [f64]) {
    let nl = src.len();
    #[cfg(target_arch = "x86_64")]
    let vector = std::arch::is_x86_feature_detected!("avx512f");
    #[cfg(not(target_arch = "x86_64"))]
    let vector = false;
    #[cfg(target_arch = "x86_64")]
    if vector {
        // SAFETY: the CPU supports AVX-512F, checked just above.
        unsafe { gram_fours_avx512(src, g) };
    }
    for i in 0..nl {
        let from = if vector { fours(i) } else { 0 };
        for j in from..=i {
            g[i * nl + j] = dot(src[i], src[j]);
        }
    }
}

/// Where row `i`'s pairs `j ≤ i` stop filling whole groups of four.
fn fours(i: usize) -> usize {
    (i + 1) / 4 * 4
}

/// The pairs `j < fours(i)` of every row `i` of [`gram_block`], four at a
/// time: plane `i` is loaded once for four sums, each sum's eight lanes
/// those of [`dot`] in one register, so every sum is [`dot`]'s to the bit.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn gram_fours_avx512(src: &[&[f64]], g: &mut [f64]) {
    use std::arch::x86_64::*;
    let nl = src.len();
    let len = src.first().map_or(0, |s| s.len());
    let whole = len - len % LANES;
    for (i, a) in src.iter().enumerate() {
        for j in (0..fours(i)).step_by(4) {
            let mut acc = [_mm512_setzero_pd(); 4];
            for c in (0..whole).step_by(LANES) {
                // SAFETY: every plane holds `len ≥ c + 8` values.
                let av = unsafe { _mm512_loadu_pd(a[c..c + LANES].as_ptr()) };
                for (q, acc) in acc.iter_mut().enumerate() {
                    let bv = unsafe { _mm512_loadu_pd(src[j + q][c..c + LANES].as_ptr()) };
                    *acc = _mm512_add_pd(*acc, _mm512_mul_pd(av, bv));
                }
            }
            for (q, acc) in acc.into_iter().enumerate() {
                let mut lanes = [0.0f64; LANES];
                // SAFETY: `lanes` holds 8 f64.
                unsafe { _mm512_storeu_pd(lanes.as_mut_ptr(), acc) };
                g[i * nl + j + q] = dot_sum(&lanes, &a[whole..], &src[j + q][whole..]);
            }
        }
    }
}

/// Independent sums of [`dot`].
const LANES: usize = 8;

/// `Σ a·b` with eight independent sums (vectorisable, not latency-bound).
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0f64; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ta, tb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..LANES {
            acc[k] += x[k] * y[k];
        }
    }
    dot_sum(&acc, ta, tb)
}

/// [`dot`]'s lanes and the pixels no whole lane group covers, summed.
fn dot_sum(acc: &[f64; LANES], ta: &[f64], tb: &[f64]) -> f64 {
    let tail: f64 = ta.iter().zip(tb).map(|(x, y)| x * y).sum();
    acc.iter().sum::<f64>() + tail
}

/// Virtual patterns, block by block: block `b` holds, for each direction
/// `k`, its pixels `b·BLOCK..`, directions one after the other.
struct Blocked {
    blocks: Vec<Vec<f64>>,
}

impl Blocked {
    fn energy(&self) -> f64 {
        self.blocks
            .iter()
            .map(|b| b.iter().map(|x| x * x).sum::<f64>())
            .sum()
    }

    /// The `rank` planes of `n` pixels, one after the other.
    fn planes<T: Real>(&self, rank: usize, n: usize) -> Vec<T> {
        let mut out = vec![T::zero(); rank * n];
        out.par_chunks_mut(n).enumerate().for_each(|(k, plane)| {
            for (dst, blk) in plane.chunks_mut(BLOCK).zip(&self.blocks) {
                let len = dst.len();
                for (d, &v) in dst.iter_mut().zip(&blk[k * len..(k + 1) * len]) {
                    *d = T::of(v);
                }
            }
        });
        out
    }
}

/// The first `rank` virtual patterns `Σ_l V[l, k] · stack_l / scale`
/// (`vecs`: the eigenvectors as columns).
fn combine(stack: &[Vec<f64>], vecs: &[f64], rank: usize, scale: f64, n: usize) -> Blocked {
    let nl = stack.len();
    // coef[l·rank + k]: pattern l's share of direction k.
    let coef: Vec<f64> = (0..nl)
        .flat_map(|l| (0..rank).map(move |k| vecs[l * nl + k] / scale))
        .collect();
    let blocks = (0..n.div_ceil(BLOCK))
        .into_par_iter()
        .map(|b| {
            let r = b * BLOCK..((b + 1) * BLOCK).min(n);
            let src: Vec<&[f64]> = stack.iter().map(|p| &p[r.clone()]).collect();
            let mut out = vec![0.0; rank * r.len()];
            combine_block(&src, &coef, &mut out);
            out
        })
        .collect();
    Blocked { blocks }
}

/// One block of [`combine`]: `out[k·len + x] = Σ_l coef[l·rank + k] ·
/// src[l][x]` (`src`: every pattern's `len` pixels of the block; `out`
/// zeros), each sum taken over `l` in order from zero, so the result is the
/// same whichever path below computed it.
fn combine_block(src: &[&[f64]], coef: &[f64], out: &mut [f64]) {
    let tiles = Tiles::of(src, coef, out);
    // The sums are independent across directions and pixels: a tile of
    // them is held in registers over all patterns, so each pattern's
    // pixels are loaded once per tile instead of every partial sum being
    // loaded and stored once per pattern. Products and sums are separate
    // IEEE operations on every path (no FMA), so every path rounds alike.
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F, checked just above.
            unsafe { combine_avx512(&tiles, src, coef, out) };
            return tiles.rest(src, coef, out, Tiles::AVX512);
        }
    }
    tiles.rest(src, coef, out, (usize::MAX, usize::MAX));
}

/// The shape of one [`combine_block`].
struct Tiles {
    rank: usize,
    len: usize,
}

impl Tiles {
    /// Directions by pixels of a tile: 16 accumulators of 8 f64.
    #[cfg(target_arch = "x86_64")]
    const AVX512: (usize, usize) = (8, 16);

    fn of(src: &[&[f64]], coef: &[f64], out: &[f64]) -> Tiles {
        let rank = coef.len() / src.len().max(1);
        Tiles {
            rank,
            len: out.len() / rank.max(1),
        }
    }

    /// The directions and pixels that whole `(kt, xt)` tiles cover.
    fn whole(&self, (kt, xt): (usize, usize)) -> (usize, usize) {
        let cover = |n: usize, t: usize| if t > n { 0 } else { n - n % t };
        (cover(self.rank, kt), cover(self.len, xt))
    }

    /// The sums whole `tile`s leave (all of them where there are none),
    /// pattern by pattern into `out`'s zeros, each pattern's share added
    /// to every one of those sums before the next pattern's.
    fn rest(&self, src: &[&[f64]], coef: &[f64], out: &mut [f64], tile: (usize, usize)) {
        let (rank, len) = (self.rank, self.len);
        let (kw, xw) = self.whole(tile);
        for (l, s) in src.iter().enumerate() {
            for (k, dst) in out.chunks_mut(len).enumerate() {
                let pixels = if k < kw { xw..len } else { 0..len };
                let c = coef[l * rank + k];
                for (o, &v) in dst[pixels.clone()].iter_mut().zip(&s[pixels]) {
                    *o += c * v;
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn combine_avx512(tiles: &Tiles, src: &[&[f64]], coef: &[f64], out: &mut [f64]) {
    use std::arch::x86_64::*;
    const KT: usize = Tiles::AVX512.0;
    let (rank, len) = (tiles.rank, tiles.len);
    let (kw, xw) = tiles.whole(Tiles::AVX512);
    for k0 in (0..kw).step_by(KT) {
        for x0 in (0..xw).step_by(16) {
            let mut lo = [_mm512_setzero_pd(); KT];
            let mut hi = [_mm512_setzero_pd(); KT];
            for (l, s) in src.iter().enumerate() {
                let v = &s[x0..x0 + 16];
                let c = &coef[l * rank + k0..l * rank + k0 + KT];
                // SAFETY: `v` holds 16 f64.
                let (v0, v1) = unsafe {
                    (
                        _mm512_loadu_pd(v.as_ptr()),
                        _mm512_loadu_pd(v.as_ptr().add(8)),
                    )
                };
                for t in 0..KT {
                    let ct = _mm512_set1_pd(c[t]);
                    lo[t] = _mm512_add_pd(lo[t], _mm512_mul_pd(ct, v0));
                    hi[t] = _mm512_add_pd(hi[t], _mm512_mul_pd(ct, v1));
                }
            }
            for t in 0..KT {
                let o = &mut out[(k0 + t) * len + x0..(k0 + t) * len + x0 + 16];
                // SAFETY: `o` holds 16 f64.
                unsafe {
                    _mm512_storeu_pd(o.as_mut_ptr(), lo[t]);
                    _mm512_storeu_pd(o.as_mut_ptr().add(8), hi[t]);
                }
            }
        }
    }
}

/// Builds the problem for the patterns `use_patterns` of `data` on `rect`,
/// once `afford(rank)` agrees to the rank the compression keeps (it is
/// asked before the virtual patterns and the problem are allocated).
#[allow(clippy::too_many_arguments)]
pub fn prepare<T: Real>(
    data: &ChannelData,
    use_patterns: &[usize],
    rect: Rect,
    ng: usize,
    bound: WidthBound,
    rank_tolerance: f64,
    noise_floor_factor: f64,
    afford: impl FnOnce(usize) -> Result<(), EstimateError>,
) -> Result<Prepared<T>, EstimateError> {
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
    let PatternSpace { lambda, vecs, rank } =
        pattern_space(&e, n, rank_tolerance, noise_floor_factor);
    afford(rank)?;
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
    let virt_e = combine(&e, &vecs, rank, s_e, n);
    let virt_i = combine(&obs, &vecs, rank, s_i, n);
    let target_energy = obs_energy / (s_i * s_i);
    // `V` is orthogonal, so the dropped directions hold what the kept ones
    // do not (no need to form them).
    let kept_energy = virt_i.energy();
    let dropped_energy = (target_energy - kept_energy).max(0.0);
    let problem = Problem::new(
        rect.width,
        rect.height,
        ng,
        bound,
        virt_e.planes(rank, n),
        virt_i.planes(rank, n),
        mask.iter().map(|&m| T::of(m)).collect(),
    );
    Ok(Prepared {
        problem,
        weight_scale: s_i / s_e,
        target_energy,
        dropped_energy,
        rank,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Planes of `len` pixels with values of mixed sign and scale.
    fn planes(count: usize, len: usize) -> Vec<Vec<f64>> {
        (0..count)
            .map(|l| {
                (0..len)
                    .map(|x| {
                        (((l * 131 + x * 7919) % 1009) as f64 / 97.0 - 5.0)
                            * 1.5f64.powi((l % 7) as i32)
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn the_gram_and_the_virtual_patterns_are_the_plain_sums_to_the_bit() {
        // Counts and lengths around the tiles (8 directions by 16 pixels,
        // four pairs) and the lane groups of `dot`.
        for (count, len, rank) in [
            (13, 512, 13),
            (9, 37, 5),
            (4, 16, 4),
            (1, 3, 1),
            (20, 256, 11),
        ] {
            let stack = planes(count, len);
            let src: Vec<&[f64]> = stack.iter().map(|p| &p[..]).collect();
            let mut g = vec![f64::NAN; count * count];
            gram_block(&src, &mut g);
            for i in 0..count {
                for j in 0..=i {
                    assert_eq!(
                        g[i * count + j].to_bits(),
                        dot(&stack[i], &stack[j]).to_bits(),
                        "gram ({i}, {j}) of {count}x{len}"
                    );
                }
            }
            let coef: Vec<f64> = (0..count * rank)
                .map(|i| ((i * 37 % 17) as f64 - 8.0) / 3.0)
                .collect();
            let mut out = vec![0.0; rank * len];
            combine_block(&src, &coef, &mut out);
            // And the path of a CPU without AVX-512F.
            let mut portable = vec![0.0; rank * len];
            Tiles::of(&src, &coef, &portable).rest(
                &src,
                &coef,
                &mut portable,
                (usize::MAX, usize::MAX),
            );
            assert!(out
                .iter()
                .zip(&portable)
                .all(|(a, b)| a.to_bits() == b.to_bits()));
            for k in 0..rank {
                for x in 0..len {
                    let mut want = 0.0;
                    for (l, p) in stack.iter().enumerate() {
                        want += coef[l * rank + k] * p[x];
                    }
                    assert_eq!(
                        out[k * len + x].to_bits(),
                        want.to_bits(),
                        "direction {k}, pixel {x} of {count}x{len}"
                    );
                }
            }
        }
    }

    #[test]
    fn directions_within_the_factor_of_the_noise_floor_are_dropped() {
        // Eight patterns lighting disjoint 16-pixel blocks: the Gram matrix
        // is diagonal, each direction's amplitude its pattern's. The two
        // weakest (amplitude 1) are the noise floor by definition (the
        // median of the smallest quarter of the spectrum).
        let amplitudes = [200.0f32, 100.0, 30.0, 13.0, 11.0, 5.0, 1.0, 1.0];
        let (w, h) = (16, 8);
        let irradiance: Vec<Plane<f32>> = amplitudes
            .iter()
            .enumerate()
            .map(|(l, &a)| Plane::from_fn(w, h, |_, y| if y == l { a } else { 0.0 }))
            .collect();
        let observed = irradiance.clone();
        let data = ChannelData {
            irradiance: &irradiance,
            observed: &observed,
            valid: None,
        };
        let all: Vec<usize> = (0..amplitudes.len()).collect();
        let bound = WidthBound::full(0.2, w, h);
        let rank = |factor: f64| {
            let rect = Rect::new(0, 0, w, h);
            let prepared = prepare::<f64>(&data, &all, rect, 1, bound, 1e-5, factor, |_| Ok(()));
            let rank = prepared.map(|p| p.rank);
            // The engine's estimate of the rank, on every pixel.
            let cfg = EstimatorConfig {
                noise_floor_factor: factor,
                ..EstimatorConfig::default()
            };
            assert_eq!(rank, pattern_rank(&irradiance, rect, &cfg));
            rank.unwrap_or(0)
        };
        let above = |factor: f32| amplitudes.iter().filter(|&&a| a > factor).count();
        for factor in [3.0, 12.0, 50.0] {
            assert_eq!(rank(factor), above(factor as f32), "factor {factor}");
        }
        // The default keeps what stands 12x above the noise, no less.
        let default = EstimatorConfig::default().noise_floor_factor;
        assert_eq!(rank(default), 4);
    }
}
