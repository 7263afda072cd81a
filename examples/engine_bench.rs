//! Capture-engine benchmark (not a test): `cargo run --release --example
//! engine_bench [-- ROI]`.
//!
//! 1. Virtual clock: a reference capture and a material scan without
//!    estimation (810 frames at the paper's bracket) through the service,
//!    against the same frames taken straight from hw-sim's rig (same ROI,
//!    same projector rasters): the difference per frame is what the engine
//!    adds (projector, recording with fsync, HDR merge, separation,
//!    events), less whatever of it runs in parallel with the simulation.
//! 2. Real-time clock, short exposures: a material scan's wall time against
//!    the nominal `sum of exposures + patterns x settle` (and that plus the
//!    simulated sensor's read-out time per frame).
//!
//! Prints one JSON object per part.

use scatterscan::config::{BracketMode, ClockKind, Config};
use scatterscan::engine::job::{JobState, JobStatus};
use scatterscan::engine::request::{ReferenceRequest, ScanRequest};
use scatterscan::engine::Service;
use scatterscan::patterns::{self, PatternId};
use serde_json::json;
use std::sync::Arc;
use std::time::Instant;

async fn wait(service: &Arc<Service>, s: JobStatus) -> JobStatus {
    let done = service.job(&s.id).await.expect("job").wait().await;
    assert_eq!(done.state, JobState::Completed, "{:?}", done.error);
    done
}

fn config(roi: usize, clock: ClockKind, dir: &std::path::Path) -> Config {
    let mut c = Config::default();
    // The same exposures for every pattern, which the direct simulation
    // below repeats and the real-time part's nominal time counts: the
    // paper's fixed bracket, not the adaptive default.
    c.capture.bracket = BracketMode::Fixed;
    c.capture.default_roi_size = roi;
    c.sim.clock = clock;
    c.server.state_dir = dir.to_path_buf();
    c
}

/// The same frames straight from hw-sim: the simulation's own cost.
fn direct_sim_seconds(service: &Service, bracket: &[f64]) -> (f64, usize) {
    let rig = service.sim_rig().expect("simulated rig");
    let template = service.health()["rig"].clone();
    let region: scatterscan::image::Rect =
        serde_json::from_value(template["pattern_region"].clone()).unwrap();
    let (pw, ph) = (1280, 800);
    let t = Instant::now();
    let mut n = 0;
    for (target, seq) in [
        (hw_sim::Target::Plate, patterns::reference_sequence()),
        (hw_sim::Target::Material, patterns::material_sequence()),
    ] {
        rig.set_target(target);
        for p in std::iter::once(PatternId::Black).chain(seq) {
            let img = patterns::render(&p, pw, ph, region).unwrap();
            let raster = hw_sim::GreyRaster {
                width: img.width,
                height: img.height,
                data: img.data,
            };
            for &e in bracket {
                rig.capture(&raster, e, e + 5.0).expect("sim frame");
                n += 1;
            }
        }
    }
    (t.elapsed().as_secs_f64(), n)
}

fn main() {
    let roi: usize = std::env::args()
        .nth(1)
        .and_then(|a| a.parse().ok())
        .unwrap_or(256);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        // 1. Virtual clock.
        let dir = tempfile::tempdir().unwrap();
        let service = Service::start(config(roi, ClockKind::Virtual, dir.path())).await.unwrap();
        let t = Instant::now();
        let r = service.start_reference(ReferenceRequest::default()).unwrap();
        wait(&service, r).await;
        let s = service
            .start_scan(ScanRequest {
                estimate: Some(false),
                ..ScanRequest::default()
            })
            .await
            .unwrap();
        wait(&service, s).await;
        let engine_s = t.elapsed().as_secs_f64();
        let frames = service.metrics().frames_captured.load(std::sync::atomic::Ordering::Relaxed) as usize;
        let bracket = service.config().capture.exposures_s.clone();
        let (sim_s, sim_frames) = direct_sim_seconds(&service, &bracket);
        assert_eq!(sim_frames, frames);
        println!(
            "{}",
            json!({
                "part": "virtual_clock",
                "roi": roi,
                "frames": frames,
                "engine_seconds": engine_s,
                "engine_ms_per_frame": 1e3 * engine_s / frames as f64,
                "sim_only_ms_per_frame": 1e3 * sim_s / frames as f64,
                "overhead_ms_per_frame": 1e3 * (engine_s - sim_s) / frames as f64,
                "max_processing_queue": service.metrics().processing_queue_max.load(std::sync::atomic::Ordering::Relaxed),
            })
        );

        // 2. Real-time clock, short exposures, small ROI.
        let dir = tempfile::tempdir().unwrap();
        let mut c = config(64, ClockKind::Realtime, dir.path());
        c.capture.exposures_s = vec![0.02, 0.05, 0.1];
        c.capture.settle_s = 0.05;
        let service = Service::start(c.clone()).await.unwrap();
        let r = service.start_reference(ReferenceRequest::default()).unwrap();
        wait(&service, r).await;
        let t = Instant::now();
        let s = service
            .start_scan(ScanRequest {
                estimate: Some(false),
                ..ScanRequest::default()
            })
            .await
            .unwrap();
        wait(&service, s).await;
        let wall = t.elapsed().as_secs_f64();
        let patterns = 129.0;
        let nominal = patterns * (c.capture.exposures_s.iter().sum::<f64>() + c.capture.settle_s);
        let readout = service.sim_rig().unwrap().config().sensor.readout_s;
        let with_readout = nominal + patterns * c.capture.exposures_s.len() as f64 * readout;
        println!(
            "{}",
            json!({
                "part": "realtime_clock",
                "wall_seconds": wall,
                "nominal_seconds": nominal,
                "wall_over_nominal": wall / nominal,
                "nominal_with_readout_seconds": with_readout,
                "wall_over_nominal_with_readout": wall / with_readout,
            })
        );
    });
}
