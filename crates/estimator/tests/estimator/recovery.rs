//! Recovery of a known truth at small sizes. The data come from hw-sim's
//! direct summation of eqs. 4 and 7 (a dense transport matrix: no FFT, no
//! code shared with the estimator), so a pass is not by construction.
//!
//! - In the model family (the truth has as many Gaussians as the fit, at
//!   widths the fit does not start from): the fit reaches its target, the
//!   held-out patterns and a uniform light are predicted within 2e-3.
//! - Outside it (more Gaussians than the fit, widths varying across the
//!   image): relaxed targets.
//! - With 1% noise: the residual settles at the noise level.
//! - Light from outside the ROI: fitting a margin removes the border bias.

use hw_sim::synthetic::{self, DatasetConfig, Field, Light, Region, Renderer};
use scatterscan_estimator as estimator;
use scatterscan_estimator::{ChannelData, Estimate, EstimatorConfig, HeldOut, StopReason};
use scatterscan_types::image::{Plane, Rect};

fn plane(f: &Field) -> Plane<f32> {
    Plane {
        width: f.width,
        height: f.height,
        data: f.data.clone(),
    }
}

fn planes(v: &[Field]) -> Vec<Plane<f32>> {
    v.iter().map(plane).collect()
}

/// `sqrt(Σ (a-b)² / Σ b²)` over the rectangle `r` of two same-size images.
fn rel_rmse(a: &[f32], b: &[f32], width: usize, r: Rect) -> f64 {
    let (mut num, mut den) = (0.0, 0.0);
    for y in r.y..r.y + r.height {
        for x in r.x..r.x + r.width {
            let (p, t) = (f64::from(a[y * width + x]), f64::from(b[y * width + x]));
            num += (p - t).powi(2);
            den += t * t;
        }
    }
    (num / den).sqrt()
}

struct Outcome {
    est: Estimate,
    heldout: f64,
    uniform: f64,
}

/// Fits `ds` on its whole scene and relights the estimate and the truth
/// under uniform light.
fn fit_whole(ds: &synthetic::Dataset, cfg: &EstimatorConfig) -> Outcome {
    let (e, i) = (planes(&ds.irradiance), planes(&ds.observed));
    let data = ChannelData {
        irradiance: &e,
        observed: &i,
        valid: None,
    };
    let (w, h) = (ds.config.width, ds.config.height);
    let est = estimator::estimate(&data, Rect::new(0, 0, w, h), cfg).expect("valid input");
    let truth = synthetic::relight_truth(&ds.truth, Light::Uniform, ds.config.renderer)
        .expect("truth relit");
    let pred = estimator::relight(&est.model(), &Plane::filled(w, h, 1.0f32)).expect("relit");
    let uniform = rel_rmse(&pred.data, &truth.data, w, Rect::new(0, 0, w, h));
    let heldout = est.heldout.as_ref().expect("held-out check").rel_rmse;
    eprintln!(
        "rel_residual {:.2e} held-out {heldout:.2e} uniform {uniform:.2e} stop {:?} iterations {} σ {:?} (truth {:?})",
        est.rel_residual, est.stop, est.iterations, est.sigmas_px, ds.truth.sigmas
    );
    for p in &est.weights {
        assert!(p.data.iter().all(|v| v.is_finite() && *v >= 0.0));
    }
    for s in est.sigmas_px.windows(2) {
        assert!(s[0] > s[1], "widths not descending: {:?}", est.sigmas_px);
    }
    check_residual_map(&est, &e, &i);
    Outcome {
        est,
        heldout,
        uniform,
    }
}

/// The estimate's residual map against one recomputed from its relit
/// predictions of every pattern (the whole scene is the ROI, so there is no
/// margin): each pixel's RMS miss over the RMS observation.
fn check_residual_map(est: &Estimate, irradiance: &[Plane<f32>], observed: &[Plane<f32>]) {
    let pred = estimator::relight_planes(&est.model(), irradiance).expect("relit");
    let n = observed[0].data.len();
    let target: f64 = observed
        .iter()
        .flat_map(|o| o.data.iter().map(|&v| f64::from(v).powi(2)))
        .sum();
    let mean_target = target / n as f64;
    assert_eq!(
        (est.residual.width, est.residual.height),
        (observed[0].width, observed[0].height)
    );
    for (x, &got) in est.residual.data.iter().enumerate() {
        let miss: f64 = pred
            .iter()
            .zip(observed)
            .map(|(p, o)| (f64::from(p.data[x]) - f64::from(o.data[x])).powi(2))
            .sum();
        let want = (miss / mean_target).sqrt();
        assert!(
            (f64::from(got) - want).abs() <= 1e-4 * want.max(1e-3),
            "residual map at pixel {x}: {got}, recomputed {want}"
        );
    }
    let rms = (est
        .residual
        .data
        .iter()
        .map(|&v| f64::from(v).powi(2))
        .sum::<f64>()
        / n as f64)
        .sqrt();
    assert!(
        (rms - est.rel_residual).abs() <= 1e-4 * est.rel_residual,
        "the map's RMS {rms} is not rel_residual {}",
        est.rel_residual
    );
}

fn config(gaussians: usize) -> EstimatorConfig {
    EstimatorConfig {
        gaussians,
        target_rel_residual: 1e-3,
        heldout: HeldOut::Spread(4),
        ..EstimatorConfig::default()
    }
}

/// Four widths spread like the benchmark's (0.5 to 12 px on 64 px).
const TRUTH: [f64; 4] = [12.0, 4.0, 1.4, 0.5];

#[test]
fn in_family_truth_is_recovered() {
    let ds = synthetic::generate(&DatasetConfig::square(64, TRUTH.to_vec(), Renderer::Direct))
        .expect("synthetic data");
    // The held-out fit as the estimate (a scan's joint fit runs so).
    let cfg = EstimatorConfig {
        refit_with_held_out: false,
        ..config(4)
    };
    let start = estimator::default_sigma_init(&cfg, Rect::new(0, 0, 64, 64));
    assert!(
        start
            .iter()
            .zip(&TRUTH)
            .all(|(a, b)| (a / b).ln().abs() > 0.15),
        "the fit must not start at the truth: {start:?}"
    );
    let out = fit_whole(&ds, &cfg);
    // The fit reaches its target on the patterns it fits; the estimate's
    // residual over all of them includes the held-out ones' prediction.
    let fitted = out.est.heldout.as_ref().map(|h| h.fit_rel_residual);
    assert_eq!(out.est.stop, StopReason::Target);
    assert!(
        fitted.is_some_and(|r| r <= 1e-3),
        "fit_rel_residual {fitted:?}"
    );
    assert!(
        out.est.rel_residual <= out.heldout,
        "rel_residual {} above the held-out error {}",
        out.est.rel_residual,
        out.heldout
    );
    assert!(out.heldout <= 2e-3, "held-out {}", out.heldout);
    assert!(out.uniform <= 2e-3, "uniform {}", out.uniform);
}

/// The refit on every pattern (`refit_with_held_out`) reaches the target on
/// all of them, the held-out ones included.
#[test]
fn a_refit_reaches_the_target_on_every_pattern() {
    let ds = synthetic::generate(&DatasetConfig::square(64, TRUTH.to_vec(), Renderer::Direct))
        .expect("synthetic data");
    let cfg = EstimatorConfig {
        refit_with_held_out: true,
        ..config(4)
    };
    let out = fit_whole(&ds, &cfg);
    assert!(
        out.est.rel_residual <= 1e-3,
        "rel_residual {}",
        out.est.rel_residual
    );
    assert!(out.heldout <= 2e-3, "held-out {}", out.heldout);
    assert!(out.uniform <= 2e-3, "uniform {}", out.uniform);
}

#[test]
fn out_of_family_truth_is_approximated() {
    // Six Gaussians in the truth, four in the fit; every width varies by
    // ±25% across the image.
    let mut dc = DatasetConfig::square(64, vec![16.0, 8.0, 4.0, 2.0, 1.0, 0.5], Renderer::Direct);
    dc.sigma_variation = 0.25;
    let ds = synthetic::generate(&dc).expect("synthetic data");
    let out = fit_whole(&ds, &config(4));
    assert!(
        out.est.rel_residual <= 1e-2,
        "rel_residual {}",
        out.est.rel_residual
    );
    assert!(out.heldout <= 1.5e-2, "held-out {}", out.heldout);
    assert!(out.uniform <= 5e-3, "uniform {}", out.uniform);
}

fn noisy_dataset() -> synthetic::Dataset {
    let mut dc = DatasetConfig::square(64, TRUTH.to_vec(), Renderer::Direct);
    dc.irradiance_noise = 0.01;
    dc.observed_noise = 0.01;
    synthetic::generate(&dc).expect("synthetic data")
}

#[test]
fn noisy_data_fit_to_the_noise_level() {
    let out = fit_whole(&noisy_dataset(), &config(4));
    // 1% noise on each observation: the residual can go a little below
    // (the fit follows part of the noise) and must not stay far above.
    assert!(
        out.est.rel_residual <= 1.2e-2 && out.est.rel_residual >= 0.5e-2,
        "rel_residual {}",
        out.est.rel_residual
    );
    assert!(out.heldout <= 2e-2, "held-out {}", out.heldout);
    assert!(out.uniform <= 5e-3, "uniform {}", out.uniform);
}

/// With `foresee_stall` the unconstrained phase ends when the gain of its
/// next outer iteration, extrapolated, would be under `min_progress`;
/// without it that iteration runs. On noisy data, whose gains fall
/// geometrically, the foreseen stall saves outer iterations and both fits
/// still reach the noise. (Without a refit, so that the iterations counted
/// are those of the one fit.)
#[test]
fn a_foreseen_stall_saves_the_iteration_that_confirms_it() {
    let ds = noisy_dataset();
    let [without, with] = [false, true].map(|foresee_stall| {
        fit_whole(
            &ds,
            &EstimatorConfig {
                foresee_stall,
                refit_with_held_out: false,
                ..config(4)
            },
        )
    });
    assert!(
        with.est.iterations < without.est.iterations,
        "outer iterations with the foreseen stall {}, without {}",
        with.est.iterations,
        without.est.iterations
    );
    for out in [&with, &without] {
        assert!(
            out.est.rel_residual <= 1.2e-2,
            "rel_residual {}",
            out.est.rel_residual
        );
        assert!(out.heldout <= 2e-2, "held-out {}", out.heldout);
    }
}

/// Mean absolute error of the total albedo `Σ_h W_h` against the truth's,
/// over ROI pixels within `band` of the ROI's border (`inner` false) or
/// farther (`inner` true).
fn albedo_error(
    est: &Estimate,
    truth: &synthetic::Truth,
    roi: Rect,
    band: usize,
    inner: bool,
) -> f64 {
    let (mut sum, mut count) = (0.0, 0usize);
    for y in 0..roi.height {
        for x in 0..roi.width {
            let d = x.min(y).min(roi.width - 1 - x).min(roi.height - 1 - y);
            if (d >= band) != inner {
                continue;
            }
            let got: f64 = est.weights.iter().map(|p| f64::from(p.get(x, y))).sum();
            let want: f64 = truth
                .weights
                .iter()
                .map(|f| f64::from(f.get(roi.x + x, roi.y + y)))
                .sum();
            sum += (got - want).abs();
            count += 1;
        }
    }
    sum / count as f64
}

#[test]
fn fitting_a_margin_removes_the_border_bias() {
    // The projector lights a 64x64 scene; the ROI is its central 40x40.
    // Light entering outside the ROI scatters into it.
    let roi = Rect::new(12, 12, 40, 40);
    let mut dc = DatasetConfig::square(64, vec![4.0, 1.5, 0.6], Renderer::Direct);
    dc.region = Region::new(roi.x, roi.y, roi.width, roi.height);
    let ds = synthetic::generate(&dc).expect("synthetic data");
    let (e, i) = (planes(&ds.irradiance), planes(&ds.observed));
    let data = ChannelData {
        irradiance: &e,
        observed: &i,
        valid: None,
    };
    let fit = |margin: usize| {
        let cfg = EstimatorConfig {
            margin_px: margin,
            ..config(3)
        };
        estimator::estimate(&data, roi, &cfg).expect("valid input")
    };
    let plain = fit(0);
    let margin = fit(12);
    assert_eq!(margin.fit_rect, Rect::new(0, 0, 64, 64));
    assert_eq!(margin.roi, roi);
    assert_eq!(
        (margin.weights[0].width, margin.weights[0].height),
        (40, 40),
        "weights are reported on the ROI only"
    );
    // Border band: within 2σ_1 of the ROI's edge.
    let band = 8;
    let border_plain = albedo_error(&plain, &ds.truth, roi, band, false);
    let border_margin = albedo_error(&margin, &ds.truth, roi, band, false);
    let inner_plain = albedo_error(&plain, &ds.truth, roi, band, true);
    let inner_margin = albedo_error(&margin, &ds.truth, roi, band, true);
    eprintln!(
        "albedo error: border {border_plain:.2e} -> {border_margin:.2e}, interior {inner_plain:.2e} -> {inner_margin:.2e}; rel_residual {:.2e} / {:.2e}",
        plain.rel_residual, margin.rel_residual
    );
    // Without a margin the border absorbs the light from outside.
    assert!(
        border_plain > 2.0 * inner_plain,
        "no border effect to remove: border {border_plain} interior {inner_plain}"
    );
    assert!(
        border_margin < 0.5 * border_plain,
        "margin did not reduce the border error: {border_plain} -> {border_margin}"
    );
}

/// A surface reflection beside the subsurface light, under the protocol's
/// products (each sinusoid times a 4-pixel square wave across it, 4
/// shifts): the fit with `surface_reflection` recovers `ρ` and the
/// subsurface light apart, while a fit without it takes the reflection
/// for short-range scattering.
#[test]
fn surface_reflection_is_told_apart_from_the_narrowest_gaussian() {
    let size = 64;
    let mut cfg = DatasetConfig::square(size, TRUTH.to_vec(), Renderer::Fft);
    cfg.sigmas = vec![12.0, 4.0, 1.4, 0.7];
    let truth = synthetic::make_truth(&cfg);
    let region = Region::new(0, 0, size, size);
    let vig = synthetic::vignetting(size, size, 0.25);
    let mut irradiance = Vec::new();
    for s in synthetic::estimation_sinusoids() {
        for shift in [0, 1, 2, 3] {
            irradiance.push(Field::from_fn(size, size, |x, y| {
                let k = match s.axis {
                    synthetic::Axis::X => y,
                    synthetic::Axis::Y => x,
                };
                let lit = (k + shift) % 4 < 2;
                f64::from(vig.get(x, y)) * s.value(x, y, region) * if lit { 1.0 } else { 0.0 }
            }));
        }
    }
    // ρ varies smoothly around 0.05, about a tenth of the subsurface albedo.
    let rho = Field::from_fn(size, size, |x, y| {
        0.05 + 0.02 * ((x as f64) / 9.0).sin() * ((y as f64) / 13.0).cos()
    });
    let subsurface = synthetic::render(&truth, &irradiance, Renderer::Fft).expect("render");
    let total: Vec<Field> = subsurface
        .iter()
        .zip(&irradiance)
        .map(|(s, e)| {
            Field::from_fn(size, size, |x, y| {
                f64::from(s.get(x, y)) + f64::from(rho.get(x, y)) * f64::from(e.get(x, y))
            })
        })
        .collect();
    let (e, i) = (planes(&irradiance), planes(&total));
    let data = ChannelData {
        irradiance: &e,
        observed: &i,
        valid: None,
    };
    let roi = Rect::new(0, 0, size, size);
    let uniform_truth =
        synthetic::relight_truth(&truth, Light::Uniform, Renderer::Fft).expect("truth relit");
    let uniform_error = |est: &Estimate| {
        let pred =
            estimator::relight(&est.model(), &Plane::filled(size, size, 1.0f32)).expect("relit");
        rel_rmse(&pred.data, &uniform_truth.data, size, roi)
    };
    let joint_cfg = EstimatorConfig {
        gaussians: 4,
        surface_reflection: true,
        sigma_min_px: 0.5,
        target_rel_residual: 1e-3,
        heldout: HeldOut::None,
        ..EstimatorConfig::default()
    };
    let joint = estimator::estimate(&data, roi, &joint_cfg).expect("valid input");
    let est_rho = joint
        .surface
        .as_ref()
        .expect("a surface reflectance is fitted");
    let rho_err = rel_rmse(&est_rho.data, &rho.data, size, roi);
    let joint_uniform = uniform_error(&joint);
    let plain = estimator::estimate(
        &data,
        roi,
        &EstimatorConfig {
            surface_reflection: false,
            ..joint_cfg.clone()
        },
    )
    .expect("valid input");
    assert!(plain.surface.is_none());
    let plain_uniform = uniform_error(&plain);
    eprintln!(
        "joint: rel_residual {:.2e}, ρ error {rho_err:.3}, uniform {joint_uniform:.2e}, σ {:?}; without ρ: rel_residual {:.2e}, uniform {plain_uniform:.2e}",
        joint.rel_residual, joint.sigmas_px, plain.rel_residual
    );
    assert_eq!(joint.sigmas_px.len(), 4, "ρ is not one of the widths");
    assert!(joint.sigmas_px.iter().all(|&s| s >= 0.5));
    assert!(est_rho.data.iter().all(|v| v.is_finite() && *v >= 0.0));
    // Measured (default priors): ρ within 0.20 (RMSE over RMS), the flood
    // within 1.6e-2; both limited by the widths, which the data constrain
    // weakly (docs/estimator.md, Figures), not by ρ and the narrowest
    // Gaussian trading places.
    assert!(rho_err < 0.25, "ρ recovered within {rho_err:.3}");
    assert!(joint_uniform < 0.02, "joint uniform {joint_uniform:.2e}");
    // Without ρ the reflection is read as subsurface light: the flood is
    // overestimated by about ρ / albedo.
    assert!(
        plain_uniform > 4.0 * joint_uniform && plain_uniform > 0.03,
        "without ρ: uniform {plain_uniform:.2e} (joint {joint_uniform:.2e})"
    );
}

#[test]
fn a_width_beyond_the_first_grids_bound_is_reached() {
    // Widths starting at 6 px on an 80 px region transform on a 128 grid,
    // which holds widths up to 48/5 = 9.6 px; the truth's widest is 20 px.
    // The fit must notice it is held back and go on under the full bound.
    let truth = vec![20.0, 2.0];
    let ds = synthetic::generate(&DatasetConfig::square(80, truth, Renderer::Fft))
        .expect("synthetic data");
    let start = vec![6.0, 1.0];
    let first = estimator::gaussian::WidthBound::first(
        start[0],
        estimator::gaussian::WidthBound::full(EstimatorConfig::default().sigma_max_px, 80, 80),
        80,
        80,
    );
    assert!(first.sigma_max < 10.0, "the first bound {first:?}");
    // Widths move at most 0.09 in ln σ per outer iteration: let it walk.
    let cfg = EstimatorConfig {
        sigma_init_px: Some(start),
        min_progress: 1e-4,
        ..config(2)
    };
    let out = fit_whole(&ds, &cfg);
    assert!(
        out.est.sigmas_px[0] > 1.2 * first.sigma_max,
        "the widest width {:?} stayed at the first bound {}",
        out.est.sigmas_px,
        first.sigma_max
    );
    assert!(out.uniform <= 5e-3, "uniform {}", out.uniform);
}
