//! Small dense linear algebra in f64: symmetric eigendecomposition (for the
//! pattern-space compression), Cholesky solves and non-negative least
//! squares on a few variables (per-pixel problems). All deterministic.

/// Eigen-decomposition of the symmetric `n x n` matrix `a` (row-major) by
/// cyclic Jacobi rotations. Returns eigenvalues in descending order and
/// the matching eigenvectors as columns of a row-major `n x n` matrix.
pub fn symmetric_eigen(a: &[f64], n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut m = a.to_vec();
    let mut v = vec![0.0; n * n];
    for i in 0..n {
        v[i * n + i] = 1.0;
    }
    for _sweep in 0..100 {
        let off: f64 = (0..n)
            .flat_map(|i| (0..n).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| m[i * n + j] * m[i * n + j])
            .sum();
        let diag: f64 = (0..n).map(|i| m[i * n + i] * m[i * n + i]).sum();
        if off <= 1e-30 * diag.max(f64::MIN_POSITIVE) {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = m[p * n + q];
                if apq == 0.0 {
                    continue;
                }
                let app = m[p * n + p];
                let aqq = m[q * n + q];
                let theta = (aqq - app) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..n {
                    let mkp = m[k * n + p];
                    let mkq = m[k * n + q];
                    m[k * n + p] = c * mkp - s * mkq;
                    m[k * n + q] = s * mkp + c * mkq;
                }
                for k in 0..n {
                    let mpk = m[p * n + k];
                    let mqk = m[q * n + k];
                    m[p * n + k] = c * mpk - s * mqk;
                    m[q * n + k] = s * mpk + c * mqk;
                }
                for k in 0..n {
                    let vkp = v[k * n + p];
                    let vkq = v[k * n + q];
                    v[k * n + p] = c * vkp - s * vkq;
                    v[k * n + q] = s * vkp + c * vkq;
                }
            }
        }
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&i, &j| m[j * n + j].total_cmp(&m[i * n + i]));
    let values = order.iter().map(|&i| m[i * n + i]).collect();
    let mut vectors = vec![0.0; n * n];
    for (col, &i) in order.iter().enumerate() {
        for k in 0..n {
            vectors[k * n + col] = v[k * n + i];
        }
    }
    (values, vectors)
}

/// In-place Cholesky factorisation of the `k x k` principal submatrix of
/// `a` (stride `n`) on indices `idx`, into `l` (`k x k`, lower). Returns
/// false when it is not positive definite.
fn cholesky_sub(a: &[f64], n: usize, idx: &[usize], l: &mut [f64]) -> bool {
    let k = idx.len();
    for i in 0..k {
        for j in 0..=i {
            let mut s = a[idx[i] * n + idx[j]];
            for p in 0..j {
                s -= l[i * k + p] * l[j * k + p];
            }
            if i == j {
                if s <= 0.0 || !s.is_finite() {
                    return false;
                }
                l[i * k + i] = s.sqrt();
            } else {
                l[i * k + j] = s / l[j * k + j];
            }
        }
    }
    true
}

fn cholesky_solve(l: &[f64], k: usize, b: &mut [f64]) {
    for i in 0..k {
        let mut s = b[i];
        for p in 0..i {
            s -= l[i * k + p] * b[p];
        }
        b[i] = s / l[i * k + i];
    }
    for i in (0..k).rev() {
        let mut s = b[i];
        for p in i + 1..k {
            s -= l[p * k + i] * b[p];
        }
        b[i] = s / l[i * k + i];
    }
}

/// Inverse of a symmetric positive (semi)definite `n x n` matrix; when
/// rounding makes it indefinite, a growing ridge is added until the
/// factorisation succeeds.
pub fn spd_inverse(a: &[f64], n: usize) -> Vec<f64> {
    let idx: Vec<usize> = (0..n).collect();
    let mut l = vec![0.0; n * n];
    let trace = (0..n).map(|i| a[i * n + i].abs()).sum::<f64>() / n.max(1) as f64;
    let mut m = a.to_vec();
    let mut ridge = 0.0;
    while !cholesky_sub(&m, n, &idx, &mut l) {
        ridge = if ridge == 0.0 {
            1e-12 * trace.max(f64::MIN_POSITIVE)
        } else {
            ridge * 10.0
        };
        m.copy_from_slice(a);
        for i in 0..n {
            m[i * n + i] += ridge;
        }
    }
    let mut inv = vec![0.0; n * n];
    let mut col = vec![0.0; n];
    for j in 0..n {
        col.fill(0.0);
        col[j] = 1.0;
        cholesky_solve(&l, n, &mut col);
        for i in 0..n {
            inv[i * n + j] = col[i];
        }
    }
    inv
}

/// Maximum number of variables of [`nnls`].
pub const NNLS_MAX: usize = 32;

/// `argmin_{v ≥ 0} ½ vᵀ A v - bᵀ v` for a symmetric positive definite
/// `n x n` matrix `a` (row-major), by the Lawson–Hanson active-set method
/// on the normal equations. `v` holds a feasible warm start on entry
/// (zeros are fine) and the solution on exit. Returns the number of
/// passive-set solves, or `None` if a subproblem was not positive definite.
pub fn nnls(a: &[f64], b: &[f64], n: usize, v: &mut [f64]) -> Option<usize> {
    debug_assert!(n <= NNLS_MAX);
    let mut passive = [false; NNLS_MAX];
    let mut idx = [0usize; NNLS_MAX];
    let mut l = [0.0f64; NNLS_MAX * NNLS_MAX];
    let mut z = [0.0f64; NNLS_MAX];
    let mut grad = [0.0f64; NNLS_MAX];
    let scale = (0..n)
        .map(|i| a[i * n + i])
        .fold(0.0f64, f64::max)
        .max(f64::MIN_POSITIVE);
    let bscale = b[..n]
        .iter()
        .fold(0.0f64, |m, x| m.max(x.abs()))
        .max(f64::MIN_POSITIVE);
    let tol = 1e-12 * bscale.max(scale * v[..n].iter().fold(0.0f64, |m, x| m.max(x.abs())));
    for i in 0..n {
        v[i] = v[i].max(0.0);
        passive[i] = v[i] > 0.0;
    }
    let mut solves = 0;
    let mut need_inner = passive[..n].iter().any(|&p| p);
    for _outer in 0..4 * n + 4 {
        if !need_inner {
            // Gradient of the objective is A v - b; add the most promising
            // variable (most negative gradient).
            for i in 0..n {
                let mut s = -b[i];
                for j in 0..n {
                    s += a[i * n + j] * v[j];
                }
                grad[i] = s;
            }
            let mut best = None;
            let mut best_val = -tol;
            for i in 0..n {
                if !passive[i] && grad[i] < best_val {
                    best_val = grad[i];
                    best = Some(i);
                }
            }
            match best {
                Some(j) => passive[j] = true,
                None => return Some(solves),
            }
        }
        need_inner = false;
        // Inner loop: solve on the passive set, step back to feasibility.
        for _inner in 0..n + 1 {
            let k = (0..n).filter(|&i| passive[i]).fold(0, |k, i| {
                idx[k] = i;
                k + 1
            });
            if k == 0 {
                break;
            }
            if !cholesky_sub(a, n, &idx[..k], &mut l[..k * k]) {
                return None;
            }
            solves += 1;
            for (t, &i) in idx[..k].iter().enumerate() {
                z[t] = b[i];
            }
            cholesky_solve(&l[..k * k], k, &mut z[..k]);
            if z[..k].iter().all(|&x| x > 0.0) {
                v[..n].fill(0.0);
                for (t, &i) in idx[..k].iter().enumerate() {
                    v[i] = z[t];
                }
                break;
            }
            let mut alpha = 1.0f64;
            let mut limiting = None;
            for (t, &i) in idx[..k].iter().enumerate() {
                if z[t] <= 0.0 {
                    let den = v[i] - z[t];
                    if den > 0.0 && v[i] / den < alpha {
                        alpha = v[i] / den;
                        limiting = Some(i);
                    }
                }
            }
            for (t, &i) in idx[..k].iter().enumerate() {
                v[i] += alpha * (z[t] - v[i]);
            }
            // The variable that limited the step is at zero up to rounding.
            if let Some(i) = limiting {
                v[i] = 0.0;
            }
            for &i in &idx[..k] {
                if v[i] <= 0.0 {
                    v[i] = 0.0;
                    passive[i] = false;
                }
            }
        }
    }
    Some(solves)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eigen_reconstructs_the_matrix() {
        let n = 5;
        let mut a = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                a[i * n + j] =
                    1.0 / (1.0 + i as f64 + j as f64) + if i == j { 0.1 * i as f64 } else { 0.0 };
            }
        }
        let (vals, vecs) = symmetric_eigen(&a, n);
        for w in vals.windows(2) {
            assert!(w[0] >= w[1]);
        }
        for i in 0..n {
            for j in 0..n {
                let r: f64 = (0..n)
                    .map(|k| vecs[i * n + k] * vals[k] * vecs[j * n + k])
                    .sum();
                assert!((r - a[i * n + j]).abs() < 1e-12);
            }
        }
    }

    /// Brute force over all active sets: the best feasible stationary point.
    fn brute_nnls(a: &[f64], b: &[f64], n: usize) -> Vec<f64> {
        let mut best = vec![0.0; n];
        let mut best_f = 0.0;
        for mask in 1u32..(1 << n) {
            let idx: Vec<usize> = (0..n).filter(|&i| mask & (1 << i) != 0).collect();
            let k = idx.len();
            let mut l = vec![0.0; k * k];
            if !cholesky_sub(a, n, &idx, &mut l) {
                continue;
            }
            let mut z: Vec<f64> = idx.iter().map(|&i| b[i]).collect();
            cholesky_solve(&l, k, &mut z);
            if z.iter().any(|&x| x < 0.0) {
                continue;
            }
            let mut v = vec![0.0; n];
            for (t, &i) in idx.iter().enumerate() {
                v[i] = z[t];
            }
            let f: f64 = 0.5
                * (0..n)
                    .map(|i| (0..n).map(|j| v[i] * a[i * n + j] * v[j]).sum::<f64>())
                    .sum::<f64>()
                - (0..n).map(|i| b[i] * v[i]).sum::<f64>();
            if f < best_f {
                best_f = f;
                best = v;
            }
        }
        best
    }

    #[test]
    fn nnls_matches_brute_force() {
        let n = 6;
        for seed in 0..40u64 {
            // A = MᵀM + small ridge, b random: varied active sets.
            let mut s = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let mut rnd = || {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 11) as f64 / (1u64 << 53) as f64) - 0.5
            };
            let m: Vec<f64> = (0..n * n).map(|_| rnd()).collect();
            let mut a = vec![0.0; n * n];
            for i in 0..n {
                for j in 0..n {
                    a[i * n + j] = (0..n).map(|k| m[k * n + i] * m[k * n + j]).sum::<f64>()
                        + if i == j { 1e-3 } else { 0.0 };
                }
            }
            let b: Vec<f64> = (0..n).map(|_| rnd()).collect();
            let want = brute_nnls(&a, &b, n);
            for warm in [vec![0.0; n], vec![0.3; n]] {
                let mut v = warm;
                nnls(&a, &b, n, &mut v).expect("positive definite");
                for i in 0..n {
                    assert!(
                        (v[i] - want[i]).abs() < 1e-9,
                        "seed {seed}: {v:?} vs {want:?}"
                    );
                }
            }
        }
    }
}
