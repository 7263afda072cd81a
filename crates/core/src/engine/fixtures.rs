//! Session records for the engine core's unit tests: a rig, and manifests
//! as a capture on it writes them.

use super::plan::Plan;
use super::request::EstimatorSettings;
use crate::config::Config;
use crate::session::{self, Manifest, SessionKind, Status};
use serde_json::json;

/// A simulated rig with a 64 px captured region and a two-exposure bracket.
pub fn rig() -> session::Rig {
    serde_json::from_value(json!({
        "camera": { "vendor": "V", "model": "M", "serial": "1", "backend": "sim",
                    "sensor_width": 640, "sensor_height": 480 },
        "projector": { "width": 1280, "height": 800 },
        "pattern_region": { "x": 0, "y": 0, "width": 512, "height": 512 },
        "roi": { "x": 0, "y": 0, "width": 64, "height": 64 },
        "exposure_bracket_s": [0.01, 0.1], "plate_albedo": 0.9, "pixel_pitch_mm": 0.05,
        "software_version": "test"
    }))
    .unwrap()
}

/// The manifest a capture of `kind` on [`rig`], started with a 0.25 s
/// settle time and the label `jade` (a material with the config's estimator
/// settings), leaves when it ends with `status`
/// (a material names `ref-a`).
pub fn manifest(id: &str, kind: SessionKind, status: Status) -> Manifest {
    let plan = Plan::for_capture(kind, vec![0.01, 0.1], 0.25).unwrap();
    let finished = (!status.is_running()).then(|| json!("2026-12-21T10:00:00Z"));
    let mut v = json!({
        "format_version": session::FORMAT_VERSION, "id": id, "kind": kind,
        "created": "2026-12-21T09:00:00Z", "finished": finished, "status": status,
        "rig": rig(), "plan": plan.all_patterns().collect::<Vec<_>>(),
        "label": "jade", "capture": { "settle_s": 0.25, "estimate": false },
    });
    if kind == SessionKind::Material {
        v["reference"] = json!("ref-a");
        let params = EstimatorSettings::default()
            .resolve(&Config::default())
            .unwrap();
        v["capture"]["estimate"] = json!(true);
        v["estimator"] = json!(params);
    }
    serde_json::from_value(v).unwrap()
}

/// A session holding every HDR image.
pub fn all(_: &str) -> bool {
    true
}
