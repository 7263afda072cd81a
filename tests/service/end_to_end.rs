//! The service end to end: the real `serve` binary on the simulated rig
//! (virtual clock, small ROI), driven over HTTP. A reference capture and a
//! material scan are followed over SSE to the end, their images downloaded
//! and compared with hw-sim's own ground truth, and the session replayed
//! offline to identical results.

use crate::service_support;

use crate::service_support::{final_status, last_json, run_cli, Server};
use scatterscan::estimator::sss::read_sss;
use scatterscan::patterns::{self, PatternId};
use scatterscan::session::exr_io::decode_planes;
use scatterscan::session::Manifest;
use serde_json::Value;
use std::path::Path;

const CONFIG: &str = r#"
[capture]
default_roi_size = 64
exposures_s = [0.16, 0.69, 3.0]
settle_s = 0.05
# Frame counts below are the fixed bracket's (the adaptive default is
# tests/service/exposures.rs's and the console's).
bracket = "fixed"

[estimator]
gaussians = 4
heldout = 4
max_outer_iterations = 8

[sim]
clock = "virtual"
seed = 11
"#;

/// What the capture took through the camera, dark-subtracted, against the
/// scene's radiance under the same projector image (hw-sim's truth,
/// computed here independently of the service): the ratio must be the same
/// everywhere, the sensor's DN per second per unit radiance.
fn check_against_truth(hdr: &[f32], valid: &[f32], truth: &[f32], expect_gain: f64, what: &str) {
    let peak = truth.iter().cloned().fold(0.0f32, f32::max);
    let ratios: Vec<f64> = hdr
        .iter()
        .zip(truth)
        .zip(valid)
        .filter(|((_, &t), &v)| v == 1.0 && t > 0.2 * peak)
        .map(|((&h, &t), _)| f64::from(h) / f64::from(t))
        .collect();
    assert!(
        ratios.len() > 500,
        "{what}: only {} well-lit valid pixels",
        ratios.len()
    );
    let mean = ratios.iter().sum::<f64>() / ratios.len() as f64;
    let sd = (ratios.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / ratios.len() as f64).sqrt();
    assert!(
        sd / mean < 0.03,
        "{what}: HDR / truth varies by {:.2}% across the ROI",
        100.0 * sd / mean
    );
    assert!(
        (mean / expect_gain - 1.0).abs() < 0.03,
        "{what}: HDR / truth = {mean:.1} DN/s per unit radiance, the sensor's is {expect_gain:.1}"
    );
}

/// The simulated rig the service built, rebuilt from the session's own
/// record of where the patterns land (the service aims hw-sim's default rig
/// that way, turned by 0.4 degrees).
fn sim_rig(manifest: &Manifest, seed: u64) -> hw_sim::Rig {
    let mut cfg = hw_sim::RigConfig {
        seed,
        ..hw_sim::RigConfig::default()
    };
    let r = manifest.rig.roi;
    let p = manifest.rig.pattern_region;
    cfg.map_pattern_region(
        hw_sim::Rect::new(r.x, r.y, r.width, r.height),
        hw_sim::Rect::new(p.x, p.y, p.width, p.height),
        0.4,
    );
    let rig = hw_sim::Rig::new(cfg, hw_sim::SimClock::virtual_time()).expect("sim rig");
    let mut s = rig.settings();
    s.roi = hw_sim::Rect::new(r.x, r.y, r.width, r.height);
    rig.configure(s).expect("configure");
    rig
}

fn raster(manifest: &Manifest, id: &str) -> hw_sim::GreyRaster {
    let pattern: PatternId = id.parse().expect("pattern id");
    let img = patterns::render(
        &pattern,
        manifest.rig.projector.width,
        manifest.rig.projector.height,
        manifest.rig.pattern_region,
    )
    .expect("render");
    hw_sim::GreyRaster {
        width: img.width,
        height: img.height,
        data: img.data,
    }
}

async fn download_planes(
    server: &Server,
    session: &str,
    name: &str,
) -> scatterscan::session::Planes {
    let (status, bytes) = server
        .get_bytes(&format!("/v1/sessions/{session}/files/{name}"))
        .await;
    assert_eq!(status, 200, "download {session}/{name}");
    decode_planes(Path::new(name), &bytes, None).expect("decode EXR")
}

/// The radiance truth minus the truth under the black pattern (what the
/// dark bracket takes away: projector leakage), in band 0.
fn lit_truth(rig: &hw_sim::Rig, manifest: &Manifest, id: &str, subsurface_only: bool) -> Vec<f32> {
    let total = |t: &hw_sim::SceneTruth| -> Vec<f32> {
        t.direct[0]
            .iter()
            .zip(&t.subsurface[0])
            .map(|(d, s)| if subsurface_only { *s } else { d + s })
            .collect()
    };
    let lit = total(&rig.truth_for_raster(&raster(manifest, id)).expect("truth"));
    let dark = total(
        &rig.truth_for_raster(&raster(manifest, "black"))
            .expect("truth"),
    );
    lit.iter().zip(&dark).map(|(a, b)| a - b).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reference_and_scan_over_http_match_the_simulation_and_replay_identically() {
    let _running = crate::beside_others();
    let server = Server::start(CONFIG);

    // Reference: 161 patterns x 3 exposures, followed to the end.
    let (status, job) = server.post("/v1/references", "{}").await;
    assert_eq!(status, 202, "{job}");
    let ref_id = job["id"].as_str().unwrap().to_string();
    let events = server.follow(&ref_id, |_, _| true).await;
    let end = final_status(&events);
    assert_eq!(end["state"], "completed", "{end}");
    let frames: Vec<&Value> = events
        .iter()
        .filter(|(e, _)| e == "frame")
        .map(|(_, v)| v)
        .collect();
    assert_eq!(frames.len(), 483, "one frame event per frame");
    assert!(frames
        .windows(2)
        .all(|w| w[1]["frames_done"].as_u64() > w[0]["frames_done"].as_u64()));
    assert_eq!(
        frames[0]["pattern"], "black",
        "the dark bracket comes first"
    );
    assert_eq!(end["progress"]["frames_done"], 483);

    // Material scan against that reference, with estimation.
    let (status, job) = server.post("/v1/scans", "{}").await;
    assert_eq!(status, 202, "{job}");
    assert_eq!(
        job["reference"],
        ref_id.as_str(),
        "the latest compatible reference is taken"
    );
    let mat_id = job["id"].as_str().unwrap().to_string();
    let events = server.follow(&mat_id, |_, _| true).await;
    let end = final_status(&events);
    assert_eq!(end["state"], "completed", "{end}");
    assert_eq!(end["progress"]["frames_done"], 387);
    let separations = events
        .iter()
        .filter(|(e, v)| e == "processed" && v["stage"] == "separation")
        .count();
    assert_eq!(
        separations, 32,
        "one separated image per estimation pattern"
    );
    let chan = &end["result"]["channels"][0];
    let sigmas: Vec<f64> = serde_json::from_value(chan["sigmas_px"].clone()).unwrap();
    assert_eq!(sigmas.len(), 4);
    assert!(
        sigmas.windows(2).all(|w| w[0] > w[1]),
        "widths descending: {sigmas:?}"
    );
    assert!(chan["rel_residual"].as_f64().unwrap().is_finite());
    assert!(chan["heldout_rel_rmse"].as_f64().unwrap().is_finite());

    // The held-out check's patterns are captured last, and the fit without
    // them begins as soon as every other image is stored: after the first
    // 113 patterns' 339 frames (dark included), before the last frame (the
    // queues between the stages hold a few patterns, not 16).
    let held: Vec<String> = serde_json::from_value(chan["heldout_patterns"].clone()).unwrap();
    assert_eq!(held.len(), 16, "4 estimation patterns x 4 shifts");
    let material_manifest: Manifest = serde_json::from_slice(
        &std::fs::read(server.state_dir().join(&mat_id).join("manifest.json")).unwrap(),
    )
    .unwrap();
    let mut last: Vec<String> = material_manifest.plan[129 - 16..].to_vec();
    last.sort();
    let mut expected = held.clone();
    expected.sort();
    assert_eq!(last, expected, "the held-out patterns are the plan's last");
    let captured_last: Vec<&str> = events
        .iter()
        .filter(|(e, _)| e == "frame")
        .map(|(_, v)| v["pattern"].as_str().unwrap())
        .skip(387 - 48)
        .collect();
    assert!(captured_last.iter().all(|p| held.iter().any(|h| h == p)));
    let began = end["result"]["held_out_fit_began_at_frame"]
        .as_u64()
        .unwrap_or_else(|| panic!("the fit began during the capture: {}", end["result"]));
    assert!((339..387).contains(&began), "began at frame {began}");
    let stages: Vec<&str> = events
        .iter()
        .filter(|(e, _)| e == "estimation")
        .map(|(_, v)| v["stage"].as_str().unwrap())
        .collect();
    // The held-out fit is the estimate (no refit by default): every
    // iteration reported is its own.
    assert!(
        !stages.is_empty() && stages.iter().all(|s| *s == "held_out"),
        "{stages:?}"
    );
    let after = end["result"]["seconds_after_last_frame"].as_f64().unwrap();
    assert!(after > 0.0 && after.is_finite(), "{after}");

    // Status and listing agree.
    let (s, st) = server.get(&format!("/v1/scans/{mat_id}")).await;
    assert_eq!((s, st["state"].as_str()), (200, Some("completed")));
    let (s, list) = server.get("/v1/sessions").await;
    assert_eq!(s, 200);
    let ids: Vec<&str> = list["sessions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, vec![mat_id.as_str(), ref_id.as_str()], "newest first");

    // Downloads, checked against hw-sim's truth for the same projector images.
    let (s, bytes) = server
        .get_bytes(&format!("/v1/sessions/{ref_id}/files/manifest.json"))
        .await;
    assert_eq!(s, 200);
    let manifest: Manifest = serde_json::from_slice(&bytes).unwrap();
    let rig = sim_rig(&manifest, 11);
    let sc = &rig.config().sensor;
    // DN per second per unit radiance at unit gain (full well maps to full scale).
    let gain = sc.electrons_per_s_per_radiance * f64::from(hw_sim::SensorConfig::max_dn(12))
        / sc.full_well_e;
    rig.set_target(hw_sim::Target::Plate);
    for id in ["est-x-c04-p000", "est-y-c16-p090"] {
        let hdr = download_planes(&server, &ref_id, &format!("hdr/{id}.exr")).await;
        let truth = lit_truth(&rig, &manifest, id, false);
        check_against_truth(
            &hdr.get("Y").unwrap().data,
            &hdr.get("valid").unwrap().data,
            &truth,
            gain,
            id,
        );
    }
    rig.set_target(hw_sim::Target::Material);
    for id in ["est-x-c04-p000+sep-y-s000", "est-y-c08-p045+sep-x-s180"] {
        let hdr = download_planes(&server, &mat_id, &format!("hdr/{id}.exr")).await;
        let truth = lit_truth(&rig, &manifest, id, false);
        check_against_truth(
            &hdr.get("Y").unwrap().data,
            &hdr.get("valid").unwrap().data,
            &truth,
            gain,
            id,
        );
    }
    let weights = download_planes(&server, &mat_id, "results/weights.exr").await;
    for h in 0..4 {
        let w = weights.get(&format!("w{h}.Y")).expect("weight map");
        assert_eq!((w.width, w.height), (64, 64));
        assert!(
            w.data.iter().all(|v| v.is_finite() && *v >= 0.0),
            "weights are finite and non-negative"
        );
    }

    // The LinSSS export is stored beside the weights, listed and served:
    // the stored widths (as β = 1/σ²) and weights, mono in all of R, G, B.
    let (s, session) = server.get(&format!("/v1/sessions/{mat_id}")).await;
    assert_eq!(s, 200);
    assert!(
        session["files"]
            .as_array()
            .unwrap()
            .iter()
            .any(|f| f == "results/estimate.sss"),
        "{session}"
    );
    let (s, sss_bytes) = server
        .get_bytes(&format!("/v1/sessions/{mat_id}/files/results/estimate.sss"))
        .await;
    assert_eq!(s, 200, "download results/estimate.sss");
    let sss = read_sss(&sss_bytes[..]).expect("a valid .sss file");
    assert_eq!(sss.channels.len(), 3);
    for c in &sss.channels {
        assert_eq!((c.width(), c.height()), (64, 64));
        for (got, want) in c.sigmas_px.iter().zip(&sigmas) {
            assert!((got - want).abs() <= 1e-12 * want, "σ {got}, stored {want}");
        }
        for (h, w) in c.weights.iter().enumerate() {
            assert_eq!(Some(w), weights.get(&format!("w{h}.Y")), "weight map {h}");
        }
    }

    // Relit from the stored estimate by the `render` command.
    let src = server.state_dir().join(&mat_id);
    let relit = server.root().join("relit.exr");
    let (ok, stdout, stderr) = run_cli(
        &[
            "render",
            src.to_str().unwrap(),
            "--light",
            "disc",
            "--out",
            relit.to_str().unwrap(),
        ],
        server.root(),
    );
    assert!(ok, "render failed:\n{stdout}\n{stderr}");
    let relit = scatterscan::session::read_planes_file(&relit).expect("relit EXR");
    let y = relit.get("Y").expect("channel Y");
    assert!(y.data.iter().all(|v| v.is_finite()) && y.get(32, 32) > 0.0);
    assert!(server.root().join("relit.png").is_file());

    // Replay offline: identical HDR, separated images and results. The
    // replay estimates after the fact, so its identical results are the
    // proof that the estimate begun during the capture lost nothing.
    let out = server.root().join("replay");
    let (ok, stdout, stderr) = run_cli(
        &[
            "replay",
            src.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        server.root(),
    );
    assert!(ok, "replay failed:\n{stdout}\n{stderr}");
    let last = last_json(&stdout);
    assert_eq!(last["identical"], true, "{stdout}");
    // 160 reference HDR (32 estimation patterns, 128 products) + 128
    // material HDR + 32 separated + summary + weights.
    assert_eq!(last["compared"], 160 + 128 + 32 + 2, "{stdout}");
    // The replay stores the same LinSSS export.
    let replayed = std::fs::read(out.join(&mat_id).join("results/estimate.sss"))
        .expect("the replay has results/estimate.sss");
    assert!(replayed == sss_bytes, "the replayed .sss differs");
}

/// SSE announces a frame only once it is recorded: whatever the queues
/// between capture and recorder hold, a client told of a frame finds it in
/// the session's journal.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_frame_is_announced_only_once_the_journal_holds_it() {
    let _running = crate::beside_others();
    let server = Server::start(service_support::QUICK_RIG);
    let (s, job) = server.post("/v1/references", "{}").await;
    assert_eq!(s, 202, "{job}");
    let id = job["id"].as_str().unwrap().to_string();
    let journal = server
        .state_dir()
        .join(&id)
        .join(scatterscan::session::JOURNAL_FILE);
    let mut announced = 0;
    let mut unrecorded = Vec::new();
    let events = server
        .follow(&id, |event, v| {
            if event == "frame" {
                announced += 1;
                let pattern = v["pattern"].as_str().unwrap();
                // By the exposure asked for: the event's index counts the
                // pattern's own exposures (an adaptive plan's subset), the
                // journal's the bracket's.
                let exposure = &v["exposure_s"];
                let text = std::fs::read_to_string(&journal).unwrap_or_default();
                let recorded = text
                    .lines()
                    .filter_map(|l| serde_json::from_str::<Value>(l).ok())
                    .any(|r| {
                        r["pattern"] == pattern && r["meta"]["exposure_requested_s"] == *exposure
                    });
                if !recorded {
                    unrecorded.push(format!("{pattern} at {exposure} s"));
                }
            }
            true
        })
        .await;
    assert_eq!(final_status(&events)["state"], "completed", "{events:?}");
    assert!(announced > 100, "only {announced} frame events");
    assert!(
        unrecorded.is_empty(),
        "{} of {announced} frames announced before the journal held them: {unrecorded:?}",
        unrecorded.len()
    );
}
