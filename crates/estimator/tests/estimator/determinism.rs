//! The estimate is bit-identical whatever the number of threads (every
//! parallel reduction sums fixed chunks in a fixed order) and whether an
//! observer watches it.

use hw_sim::synthetic::{self, DatasetConfig, Field, Renderer};
use scatterscan_estimator as estimator;
use scatterscan_estimator::{ChannelData, Estimate, EstimatorConfig, HeldOut};
use scatterscan_types::image::{Plane, Rect};

fn planes(v: &[Field]) -> Vec<Plane<f32>> {
    v.iter()
        .map(|f| Plane {
            width: f.width,
            height: f.height,
            data: f.data.clone(),
        })
        .collect()
}

fn estimate_with(threads: usize, data: &ChannelData, cfg: &EstimatorConfig) -> Estimate {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("thread pool");
    pool.install(|| estimator::estimate(data, Rect::new(0, 0, 64, 48), cfg))
        .expect("valid input")
}

/// A 64x48 synthetic scene of three widths, one invalid pixel.
fn scene() -> (Vec<Plane<f32>>, Vec<Plane<f32>>, Plane<bool>) {
    let mut dc = DatasetConfig::square(64, vec![6.0, 2.0, 0.7], Renderer::Fft);
    dc.height = 48;
    dc.region.height = 48;
    dc.observed_noise = 0.003;
    let ds = synthetic::generate(&dc).expect("synthetic data");
    let (e, i) = (planes(&ds.irradiance), planes(&ds.observed));
    let mut valid = Plane::filled(64, 48, true);
    valid.set(10, 10, false);
    (e, i, valid)
}

fn config() -> EstimatorConfig {
    EstimatorConfig {
        gaussians: 3,
        heldout: HeldOut::Spread(2),
        max_outer_iterations: 6,
        ..EstimatorConfig::default()
    }
}

#[test]
fn one_and_two_threads_give_bit_identical_estimates() {
    // Large enough that every parallel loop has several chunks.
    let (e, i, valid) = scene();
    let data = ChannelData {
        irradiance: &e,
        observed: &i,
        valid: Some(&valid),
    };
    let cfg = config();
    let a = estimate_with(1, &data, &cfg);
    let b = estimate_with(2, &data, &cfg);
    assert!(a.weight_steps > 0);
    let bits = |e: &Estimate| -> Vec<u32> {
        e.weights
            .iter()
            .flat_map(|p| p.data.iter().map(|v| v.to_bits()))
            .collect()
    };
    assert!(bits(&a) == bits(&b), "weights differ between thread counts");
    let sig = |e: &Estimate| -> Vec<u64> { e.sigmas_px.iter().map(|v| v.to_bits()).collect() };
    assert_eq!(sig(&a), sig(&b));
    assert_eq!(a.rel_residual.to_bits(), b.rel_residual.to_bits());
    assert_eq!(a.iterations, b.iterations);
    assert_eq!(a.stop, b.stop);
    let objectives =
        |e: &Estimate| -> Vec<u64> { e.trace.iter().map(|t| t.objective.to_bits()).collect() };
    assert_eq!(objectives(&a), objectives(&b));
}

/// The settings of [`config`] with and without the refit on every pattern.
fn both_ways() -> [EstimatorConfig; 2] {
    [false, true].map(|refit_with_held_out| EstimatorConfig {
        refit_with_held_out,
        ..config()
    })
}

/// An observer sees every trace point as the fit reaches it, in order, and
/// watching changes nothing of the estimate.
#[test]
fn an_observer_sees_the_trace_as_it_forms_and_changes_nothing() {
    for cfg in both_ways() {
        observed_and_unobserved_agree(&cfg);
    }
}

fn observed_and_unobserved_agree(cfg: &EstimatorConfig) {
    let (e, i, valid) = scene();
    let data = ChannelData {
        irradiance: &e,
        observed: &i,
        valid: Some(&valid),
    };
    let roi = Rect::new(0, 0, 64, 48);
    let mut seen = Vec::new();
    let watched = estimator::estimate_observed(&data, roi, cfg, &mut |p| seen.push(p.clone()))
        .expect("valid input");
    let unwatched = estimator::estimate(&data, roi, cfg).expect("valid input");
    // Every fit reports (the held-out one, then the refit where asked), the
    // first point of each the starting guess.
    assert_eq!(seen[0].stage, estimator::Stage::HeldOut);
    let last = if cfg.refit_with_held_out {
        estimator::Stage::Final
    } else {
        estimator::Stage::HeldOut
    };
    assert_eq!(seen.last().map(|p| p.stage), Some(last));
    assert_eq!(seen[0].iteration, 0);
    let deterministic = |t: &[estimator::TracePoint]| -> Vec<(u64, usize)> {
        t.iter()
            .map(|p| (p.objective.to_bits(), p.iteration))
            .collect()
    };
    assert_eq!(deterministic(&seen), deterministic(&watched.trace));
    assert_eq!(
        deterministic(&watched.trace),
        deterministic(&unwatched.trace)
    );
    let bits = |e: &Estimate| -> Vec<u32> {
        e.weights
            .iter()
            .flat_map(|p| p.data.iter().map(|v| v.to_bits()))
            .collect()
    };
    assert!(
        bits(&watched) == bits(&unwatched),
        "watching changed the weights"
    );
}

/// Every bit of an estimate that a caller keeps. The residual map is NaN
/// at invalid pixels, so planes compare as bits.
fn fingerprint(e: &Estimate) -> Vec<u64> {
    let plane = |p: &Plane<f32>| {
        p.data
            .iter()
            .map(|v| u64::from(v.to_bits()))
            .collect::<Vec<_>>()
    };
    let mut out: Vec<u64> = e.weights.iter().flat_map(plane).collect();
    out.extend(e.surface.iter().flat_map(plane));
    out.extend(plane(&e.residual));
    out.extend(e.sigmas_px.iter().map(|v| v.to_bits()));
    out.extend(e.per_pattern_rel_residual.iter().map(|v| v.to_bits()));
    out.extend(e.trace.iter().map(|t| t.objective.to_bits()));
    let h = e.heldout.as_ref().expect("a held-out check");
    out.extend(h.per_pattern.iter().map(|v| v.to_bits()));
    out.extend([h.rel_rmse.to_bits(), h.fit_rel_residual.to_bits()]);
    out.extend([
        e.rel_residual.to_bits(),
        e.iterations as u64,
        e.weight_steps as u64,
    ]);
    out
}

/// The estimate in two halves (the held-out fit from the patterns it
/// uses alone, as a scan has them before it captures the held-out ones,
/// then the rest once they are there) is the whole estimate, bit for bit,
/// and without a refit nothing is fitted after the held-out patterns came.
#[test]
fn a_held_out_fit_finished_later_is_the_whole_estimate() {
    for cfg in both_ways() {
        finished_later_is_whole(&cfg);
    }
}

fn finished_later_is_whole(cfg: &EstimatorConfig) {
    let (e, i, valid) = scene();
    let roi = Rect::new(0, 0, 64, 48);
    let data = ChannelData {
        irradiance: &e,
        observed: &i,
        valid: Some(&valid),
    };
    let whole = estimator::estimate(&data, roi, cfg).expect("valid input");

    let held = cfg.heldout.indices(e.len());
    assert_eq!(held.len(), 2);
    let keep = |v: &[Plane<f32>]| -> Vec<Plane<f32>> {
        (0..v.len())
            .filter(|k| !held.contains(k))
            .map(|k| v[k].clone())
            .collect()
    };
    let (e_used, i_used) = (keep(&e), keep(&i));
    let used = ChannelData {
        irradiance: &e_used,
        observed: &i_used,
        valid: Some(&valid),
    };
    let mut first_points = Vec::new();
    let first = estimator::fit_held_out(&used, e.len(), roi, cfg, &mut |p| {
        first_points.push(p.stage)
    })
    .expect("valid input");
    assert!(!first_points.is_empty());
    assert!(first_points.iter().all(|s| *s == estimator::Stage::HeldOut));
    let mut rest_points = Vec::new();
    let split =
        estimator::finish_estimate(first, &data, roi, cfg, &mut |p| rest_points.push(p.stage))
            .expect("valid input");
    if cfg.refit_with_held_out {
        assert!(!rest_points.is_empty());
        assert!(rest_points.iter().all(|s| *s == estimator::Stage::Final));
    } else {
        assert_eq!(rest_points, []);
    }
    assert!(
        fingerprint(&split) == fingerprint(&whole),
        "the estimate in two halves differs from the whole one"
    );
    assert_eq!(split.heldout, whole.heldout);
}

/// Without a refit the estimate is the held-out fit, so its held-out check
/// is the delivered estimate's own error on the patterns it never saw: the
/// estimate's residual on each held-out pattern, to the bit. The refit
/// fits those patterns too, so it predicts them better than its check
/// says, and it moves the weights.
#[test]
fn without_a_refit_the_held_out_check_measures_the_estimate_itself() {
    let (e, i, valid) = scene();
    let data = ChannelData {
        irradiance: &e,
        observed: &i,
        valid: Some(&valid),
    };
    let [held_out_fit, refit] = both_ways().map(|cfg| estimate_with(2, &data, &cfg));
    // Each estimate's residual on the patterns its check held out.
    let own = |est: &Estimate| -> Vec<f64> {
        let check = est.heldout.as_ref().expect("a held-out check");
        let residual = |&k: &usize| est.per_pattern_rel_residual[k];
        check.indices.iter().map(residual).collect()
    };
    let check = |est: &Estimate| {
        est.heldout
            .as_ref()
            .expect("a held-out check")
            .per_pattern
            .clone()
    };
    let bits = |v: Vec<f64>| -> Vec<u64> { v.into_iter().map(f64::to_bits).collect() };
    assert_eq!(bits(own(&held_out_fit)), bits(check(&held_out_fit)));
    let stages =
        |est: &Estimate| -> Vec<estimator::Stage> { est.trace.iter().map(|t| t.stage).collect() };
    assert!(!stages(&held_out_fit).contains(&estimator::Stage::Final));

    assert!(stages(&refit).contains(&estimator::Stage::Final));
    for (seen, unseen) in own(&refit).iter().zip(&check(&refit)) {
        assert!(seen < unseen, "refitted {seen} against held out {unseen}");
    }
    // The same held-out fit's residual on its own patterns, whether the
    // held-out fit evaluated it or the estimate's evaluation of every
    // pattern did (one validity mask for all images here).
    let fitted = |est: &Estimate| est.heldout.as_ref().map(|h| h.fit_rel_residual.to_bits());
    assert_eq!(fitted(&held_out_fit), fitted(&refit));
    assert_ne!(held_out_fit.weights, refit.weights);
}
