//! The analytic gradients of the estimation objective (method.md eqs. 9-11)
//! against central finite differences, in f64 on a small region with a
//! heterogeneous truth, a validity mask and widths that are not the truth.

use hw_sim::synthetic::{self, DatasetConfig, Renderer};
use scatterscan_estimator::objective::Objective;

fn setup() -> (Objective<f64>, Vec<f64>, Vec<f64>) {
    let (w, h) = (14usize, 11usize);
    let mut cfg = DatasetConfig::square(14, vec![3.0, 1.4, 0.6], Renderer::Direct);
    cfg.height = h;
    cfg.region.height = h;
    let ds = synthetic::generate(&cfg).expect("synthetic data");
    let to64 = |f: &synthetic::Field| f.data.iter().map(|&v| f64::from(v)).collect::<Vec<f64>>();
    let e: Vec<Vec<f64>> = ds.irradiance.iter().step_by(3).map(to64).collect();
    let i: Vec<Vec<f64>> = ds.observed.iter().step_by(3).map(to64).collect();
    // A few invalid pixels, including one on the border.
    let mask: Vec<bool> = (0..w * h).map(|p| p % 17 != 3 && p != 0).collect();
    let obj = Objective::new(w, h, 3, &e, &i, Some(&mask), 8.0).expect("consistent sizes");
    // Weights away from the truth (and from zero) so the residual is large.
    let weights: Vec<f64> = (0..3 * w * h)
        .map(|k| 0.1 + 0.05 * ((k * 7919) % 13) as f64 / 13.0)
        .collect();
    let sigmas = vec![4.1, 1.9, 0.8];
    (obj, weights, sigmas)
}

fn rel_err(a: f64, b: f64) -> f64 {
    (a - b).abs() / a.abs().max(b.abs()).max(1e-300)
}

#[test]
fn weight_gradient_matches_central_differences() {
    let (obj, w, s) = setup();
    let ev = obj.evaluate(&w, &s);
    assert!(ev.value > 1e-3, "objective {} too small to test", ev.value);
    let h = 1e-6;
    let mut worst = 0.0f64;
    for k in (0..w.len()).step_by(7) {
        let mut wp = w.clone();
        let mut wm = w.clone();
        wp[k] += h;
        wm[k] -= h;
        let fd = (obj.value(&wp, &s) - obj.value(&wm, &s)) / (2.0 * h);
        let e = rel_err(fd, ev.grad_w[k]);
        worst = worst.max(e);
        assert!(
            e <= 1e-4,
            "weight {k}: analytic {} vs fd {fd} (rel {e:.2e})",
            ev.grad_w[k]
        );
    }
    eprintln!("worst weight-gradient relative error {worst:.2e}");
}

#[test]
fn sigma_gradient_matches_central_differences() {
    let (obj, w, s) = setup();
    let ev = obj.evaluate(&w, &s);
    for k in 0..s.len() {
        let h = 1e-5 * s[k];
        let mut sp = s.clone();
        let mut sm = s.clone();
        sp[k] += h;
        sm[k] -= h;
        let fd = (obj.value(&w, &sp) - obj.value(&w, &sm)) / (2.0 * h);
        let e = rel_err(fd, ev.grad_sigma[k]);
        assert!(
            e <= 1e-4,
            "σ_{k}: analytic {} vs fd {fd} (rel {e:.2e})",
            ev.grad_sigma[k]
        );
    }
}

#[test]
fn objective_is_zero_at_the_truth_inside_the_model_family() {
    // The independent direct-summation renderer and the estimator's FFT
    // model agree: the truth fits its own data.
    let cfg = DatasetConfig::square(12, vec![2.5, 0.7], Renderer::Direct);
    let ds = synthetic::generate(&cfg).expect("synthetic data");
    let to64 = |f: &synthetic::Field| f.data.iter().map(|&v| f64::from(v)).collect::<Vec<f64>>();
    let e: Vec<Vec<f64>> = ds.irradiance.iter().map(to64).collect();
    let i: Vec<Vec<f64>> = ds.observed.iter().map(to64).collect();
    let obj = Objective::new(12, 12, 2, &e, &i, None, 4.0).expect("consistent sizes");
    let w: Vec<f64> = ds.truth.weights.iter().flat_map(to64).collect();
    let energy: f64 = i.iter().flatten().map(|v| v * v).sum();
    let f = obj.value(&w, &ds.truth.sigmas);
    // f32 storage of the synthetic images limits agreement to ~1e-7.
    assert!(
        (2.0 * f / energy).sqrt() < 1e-6,
        "relative residual {}",
        (2.0 * f / energy).sqrt()
    );
}
