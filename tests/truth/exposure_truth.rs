//! Adaptive exposures against hw-sim's truth: the same material scanned with
//! the paper's fixed bracket and with the adaptive plan (`capture.bracket`),
//! each on a fresh rig of the same seed, and each scan's HDR images
//! compared with the radiance hw-sim computes itself for every product
//! (`truth::hdr_rel_rmse`, through `hw_sim::Rig::truth_for_raster`: the
//! simulator's own transport, not the merge under test).
//!
//! At a 64 px ROI without margin (a quarter of the paper's side), so it
//! costs two captures of 64x64 frames and no estimate.

use crate::engine_support;
use scatterscan::config::{BracketMode, Config};
use scatterscan::engine::request::ScanRequest;
use scatterscan::truth;

/// (exposure seconds of the material scan, its HDR images' relative RMSE
/// against the truth, median over the products).
async fn scan(bracket: BracketMode) -> (f64, f64) {
    let dir = tempfile::tempdir().unwrap();
    let mut config = Config::default();
    config.capture.default_roi_size = 64;
    config.capture.margin_mm = 0.0;
    config.capture.bracket = bracket;
    let service = engine_support::start(config, dir.path()).await;
    let (_, material) = engine_support::reference_and_scan(
        &service,
        ScanRequest {
            estimate: Some(false),
            ..ScanRequest::default()
        },
    )
    .await;
    let sim = service.sim_rig().expect("a simulated rig");
    let error = tokio::task::spawn_blocking(move || {
        truth::hdr_rel_rmse(&material, &sim).map(|e| (material.planned_exposure_s(), e))
    })
    .await
    .unwrap()
    .expect("the HDR images against the truth");
    service.shutdown().await;
    error
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn adaptive_exposures_take_less_time_for_no_more_hdr_noise() {
    let (fixed_s, fixed_error) = scan(BracketMode::Fixed).await;
    let (adaptive_s, adaptive_error) = scan(BracketMode::Adaptive).await;
    println!(
        "{}",
        serde_json::json!({
            "fixed": { "exposure_seconds_total": fixed_s, "hdr_rel_rmse": fixed_error },
            "adaptive": { "exposure_seconds_total": adaptive_s, "hdr_rel_rmse": adaptive_error },
        })
    );
    // The fixed bracket: 129 patterns x the paper's 5 exposures (5.63 s),
    // counted by hand.
    let paper: f64 = scatterscan::config::paper_bracket().iter().sum();
    assert!((fixed_s - 129.0 * paper).abs() < 1e-9, "fixed: {fixed_s} s");
    // Measured here 454.5 s against 725.9 s (0.63); at the paper's ROI
    // (256 px and the 2 mm margin, the demo) 0.43, the target of
    // half (docs/performance.md, "Adaptive exposures"). The bound is on
    // this rig's figure with room, not the target.
    assert!(
        adaptive_s <= 0.7 * fixed_s,
        "adaptive {adaptive_s:.1} s is more than 0.7 of fixed {fixed_s:.1} s"
    );
    assert!(
        adaptive_error <= fixed_error,
        "adaptive HDR error {adaptive_error:.4e} exceeds fixed {fixed_error:.4e}"
    );
}
