//! The estimate is bit-identical whatever the number of threads: every
//! parallel reduction sums fixed chunks in a fixed order.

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

#[test]
fn one_and_two_threads_give_bit_identical_estimates() {
    // Large enough that every parallel loop has several chunks.
    let mut dc = DatasetConfig::square(64, vec![6.0, 2.0, 0.7], Renderer::Fft);
    dc.height = 48;
    dc.region.height = 48;
    dc.observed_noise = 0.003;
    let ds = synthetic::generate(&dc).expect("synthetic data");
    let (e, i) = (planes(&ds.irradiance), planes(&ds.observed));
    let mut valid = Plane::filled(64, 48, true);
    valid.set(10, 10, false);
    let data = ChannelData {
        irradiance: &e,
        observed: &i,
        valid: Some(&valid),
    };
    let cfg = EstimatorConfig {
        gaussians: 3,
        heldout: HeldOut::Spread(2),
        max_outer_iterations: 6,
        ..EstimatorConfig::default()
    };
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
