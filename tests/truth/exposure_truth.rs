//! Adaptive exposures against hw-sim's truth: the same plate and material
//! captured with the paper's fixed bracket and with the adaptive plan
//! (`capture.bracket`), each on a fresh rig of the same seed, and each
//! capture's HDR images compared with the radiance hw-sim computes itself
//! for every lit pattern
//! (`truth::hdr_rel_rmse`, through `hw_sim::Rig::truth_for_raster`: the
//! simulator's own transport, not the merge under test).
//!
//! At a 64 px ROI without margin (a quarter of the paper's side), so it
//! costs four captures of 64x64 frames and no estimate.

use crate::engine_support;
use scatterscan::config::{BracketMode, Config};
use scatterscan::engine::request::ScanRequest;
use scatterscan::truth;

/// Exposure seconds of a capture and its HDR images' relative RMSE
/// against the truth, median over its lit patterns.
#[derive(Clone, Copy, Debug)]
struct Figures {
    exposure_s: f64,
    hdr_rel_rmse: f64,
}

impl Figures {
    fn of(session: &scatterscan::session::Session, sim: &hw_sim::Rig) -> Figures {
        Figures {
            exposure_s: session.planned_exposure_s(),
            hdr_rel_rmse: truth::hdr_rel_rmse(session, sim)
                .expect("the HDR images against the truth"),
        }
    }

    fn json(self) -> serde_json::Value {
        serde_json::json!({ "exposure_seconds_total": self.exposure_s, "hdr_rel_rmse": self.hdr_rel_rmse })
    }
}

/// The reference's figures and the material scan's, both captures taking
/// `bracket` (`capture.bracket`).
async fn scan(bracket: BracketMode) -> (Figures, Figures) {
    let dir = tempfile::tempdir().unwrap();
    let mut config = Config::default();
    config.capture.default_roi_size = 64;
    config.capture.margin_mm = 0.0;
    config.capture.bracket = bracket;
    // This test is about the light, not how images are stored.
    config.capture.raw_compression = scatterscan::config::RawCompression::None;
    config.capture.plane_compression = scatterscan::config::PlaneCompression::None;
    let service = engine_support::start(config, dir.path()).await;
    let (plate, material) = engine_support::reference_and_scan(
        &service,
        ScanRequest {
            estimate: Some(false),
            ..ScanRequest::default()
        },
    )
    .await;
    let sim = service.sim_rig().expect("a simulated rig");
    let figures = tokio::task::spawn_blocking(move || {
        let material = Figures::of(&material, &sim);
        // The truth of the target in place: the plate for the reference.
        sim.set_target(hw_sim::Target::Plate);
        (Figures::of(&plate, &sim), material)
    })
    .await
    .unwrap();
    service.shutdown().await;
    figures
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn adaptive_exposures_take_less_time_for_no_more_hdr_noise() {
    let (fixed_plate, fixed) = scan(BracketMode::Fixed).await;
    let (adaptive_plate, adaptive) = scan(BracketMode::Adaptive).await;
    println!(
        "{}",
        serde_json::json!({
            "fixed": { "reference": fixed_plate.json(), "material": fixed.json() },
            "adaptive": { "reference": adaptive_plate.json(), "material": adaptive.json() },
        })
    );
    // The fixed bracket: 129 patterns x the paper's 5 exposures (5.63 s),
    // counted by hand; the plate's 161.
    let paper: f64 = scatterscan::config::paper_bracket().iter().sum();
    assert!(
        (fixed.exposure_s - 129.0 * paper).abs() < 1e-9,
        "fixed: {fixed:?}"
    );
    assert!(
        (fixed_plate.exposure_s - 161.0 * paper).abs() < 1e-9,
        "fixed: {fixed_plate:?}"
    );
    // Measured here 454.5 s against 725.9 s (0.63); at the paper's ROI
    // (256 px and the 2 mm margin, the demo) 0.43, the target of
    // half (docs/performance.md, "Adaptive exposures"). The bound is on
    // this rig's figure with room, not the target.
    assert!(
        adaptive.exposure_s <= 0.7 * fixed.exposure_s,
        "adaptive {adaptive:?} takes more than 0.7 of fixed {fixed:?}"
    );
    assert!(
        adaptive.hdr_rel_rmse <= fixed.hdr_rel_rmse,
        "adaptive {adaptive:?} is noisier than fixed {fixed:?}"
    );
    // The plate's plan is held to the fixed bracket's noise: no noisier
    // against the truth, and no longer.
    assert!(
        adaptive_plate.hdr_rel_rmse <= fixed_plate.hdr_rel_rmse,
        "the adaptive reference {adaptive_plate:?} is noisier than the fixed {fixed_plate:?}"
    );
    assert!(
        adaptive_plate.exposure_s <= fixed_plate.exposure_s,
        "the adaptive reference {adaptive_plate:?} takes longer than the fixed {fixed_plate:?}"
    );
}
