//! How a capture chooses its exposures, through the service's HTTP API: a
//! request's `bracket`, an adaptive capture's metering pass on the event
//! stream (the job says it meters, pattern by pattern, before its first
//! frame; a cancel stops it there), and an adaptive reference serving scans
//! of any bracket.

use crate::service_support::{final_status, Server, QUICK_RIG};
use serde_json::Value;

/// Lit patterns of a reference capture: the 32 estimation patterns and the
/// 128 products (`docs/http-api.md`), each metered once.
const REFERENCE_LIT: u64 = 32 + 128;

/// The default ladder's shortest exposure (`[capture.adaptive]
/// shortest_s`, docs/configuration.md): the metering frames'.
const METERING_S: f64 = 0.02;

/// What session `id`'s manifest records.
fn manifest(server: &Server, id: &str) -> Value {
    let text = std::fs::read_to_string(server.state_dir().join(id).join("manifest.json"))
        .expect("the session's manifest");
    serde_json::from_str(&text).expect("manifest JSON")
}

/// A server on the real-time clock, so the metering pass (160 frames of
/// 20 ms) lasts past the moment a stream is opened, and the id of the
/// adaptive reference it was just asked for.
async fn metering_reference() -> (Server, String) {
    let server = Server::start(&QUICK_RIG.replace("clock = \"virtual\"", "clock = \"realtime\""));
    let (s, job) = server
        .post(
            "/v1/references",
            r#"{"bracket": "adaptive", "settle_s": 0}"#,
        )
        .await;
    assert_eq!(s, 202, "{job}");
    let id = job["id"].as_str().unwrap().to_string();
    (server, id)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_adaptive_capture_reports_its_metering_before_its_first_frame() {
    let _running = crate::beside_others();
    let (server, id) = metering_reference().await;
    // Up to the first frame of the plan, then cancelled: what follows is
    // an ordinary capture.
    let events = server.follow(&id, |e, _| e != "frame").await;
    let (s, _) = server.post(&format!("/v1/scans/{id}/cancel"), "").await;
    assert_eq!(s, 202);

    let (first, status) = &events[0];
    assert_eq!(first, "status");
    let already = status["progress"]["metering"]["patterns_done"]
        .as_u64()
        .unwrap_or(0);
    let names: Vec<&str> = events.iter().map(|(e, _)| e.as_str()).collect();
    let state_at = |state: &str| {
        events
            .iter()
            .position(|(e, v)| e == "state" && v["state"] == state)
    };
    // An event sent between the stream's subscription and its status may
    // come twice, in both.
    let metering: Vec<&Value> = events
        .iter()
        .filter(|(e, v)| e == "metering" && v["pattern_index"].as_u64() > Some(already))
        .map(|(_, v)| v)
        .collect();
    // The metering events, one per lit pattern not yet metered when the
    // stream opened, in order, each at the shortest candidate, then the
    // capture.
    assert_eq!(metering.len() as u64 + already, REFERENCE_LIT, "{names:?}");
    for (k, m) in metering.iter().enumerate() {
        assert_eq!(
            m["pattern_index"].as_u64(),
            Some(already + k as u64 + 1),
            "{m}"
        );
        assert_eq!(m["patterns_total"].as_u64(), Some(REFERENCE_LIT), "{m}");
        assert_eq!(m["exposure_s"].as_f64(), Some(METERING_S), "{m}");
        assert!(!m["chosen_s"].as_array().unwrap().is_empty(), "{m}");
    }
    let capturing = state_at("capturing").expect("the capture starts");
    let last_metering = names.iter().rposition(|e| *e == "metering").unwrap();
    assert!(last_metering < capturing, "{names:?}");
    // The job said it was metering: in the status the stream opened
    // with, or in a state event before the capture's.
    assert!(
        status["state"] == "metering" || state_at("metering").is_some_and(|m| m < capturing),
        "{status} {names:?}"
    );
    assert_eq!(names.last(), Some(&"frame"));

    // The session records the plan the metering events announced, and how
    // the capture was started.
    let end = final_status(&server.follow(&id, |_, _| true).await).clone();
    assert_eq!(end["state"], "cancelled", "{end}");
    let m = manifest(&server, &id);
    assert_eq!(m["capture"]["bracket"], "adaptive", "{m}");
    let ladder: Vec<f64> = serde_json::from_value(m["rig"]["exposure_bracket_s"].clone()).unwrap();
    // Absent where every pattern took the whole ladder.
    let plan = m["plan_exposures"].as_array();
    for e in &metering {
        let pattern = e["pattern_index"].as_u64().unwrap() as usize;
        let chosen: Vec<f64> = match plan {
            Some(plan) => plan[pattern]
                .as_array()
                .unwrap()
                .iter()
                .map(|k| ladder[k.as_u64().unwrap() as usize])
                .collect(),
            None => ladder.clone(),
        };
        assert_eq!(e["chosen_s"], serde_json::json!(chosen), "{e}");
        assert_eq!(m["plan"][pattern], e["pattern"], "{e}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_capture_cancelled_while_it_meters_stops_before_its_session_exists() {
    let _running = crate::beside_others();
    let (server, id) = metering_reference().await;
    server.follow(&id, |e, _| e != "metering").await;
    let (s, _) = server.post(&format!("/v1/scans/{id}/cancel"), "").await;
    assert_eq!(s, 202);
    let events = server.follow(&id, |_, _| true).await;
    let end = final_status(&events);
    assert_eq!(end["state"], "cancelled", "{end}");
    // Stopped within the metering pass (160 frames of 20 ms, seconds on
    // this clock), not after it.
    let metered = end["progress"]["metering"]["patterns_done"]
        .as_u64()
        .unwrap();
    assert!(metered < REFERENCE_LIT, "{end}");
    assert!(events.iter().all(|(e, _)| e != "frame"), "{events:?}");
    assert!(
        !server.state_dir().join(&id).exists(),
        "no plan, no session"
    );
    let (_, sessions) = server.get("/v1/sessions").await;
    assert_eq!(sessions["sessions"], serde_json::json!([]), "{sessions}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_adaptive_reference_serves_a_fixed_scan_of_the_configured_bracket() {
    let _running = crate::beside_others();
    let server = Server::start(QUICK_RIG);
    let (s, job) = server
        .post("/v1/references", r#"{"bracket": "adaptive"}"#)
        .await;
    assert_eq!(s, 202, "{job}");
    let reference = job["id"].as_str().unwrap().to_string();
    let end = final_status(&server.follow(&reference, |_, _| true).await).clone();
    assert_eq!(end["state"], "completed", "{end}");
    assert_eq!(
        manifest(&server, &reference)["capture"]["bracket"],
        "adaptive"
    );

    // No bracket can ride on an adaptive request.
    let (s, body) = server
        .post(
            "/v1/scans",
            r#"{"bracket": "adaptive", "exposures_s": [0.16, 3.0]}"#,
        )
        .await;
    assert_eq!(
        (s, body["error"]["code"].as_str()),
        (422, Some("invalid_field"))
    );
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("bracket"),
        "{body}"
    );

    // A fixed scan against the adaptive reference takes the configured
    // bracket (QUICK_RIG's), every pattern all of it.
    let (s, job) = server
        .post("/v1/scans", r#"{"bracket": "fixed", "estimate": false}"#)
        .await;
    assert_eq!(s, 202, "{job}");
    let scan = job["id"].as_str().unwrap().to_string();
    let end = final_status(&server.follow(&scan, |_, _| true).await).clone();
    assert_eq!(end["state"], "completed", "{end}");
    assert_eq!(end["reference"].as_str(), Some(reference.as_str()));
    assert_eq!(end["progress"]["frames_done"], 129 * 2, "{end}");
    let m = manifest(&server, &scan);
    assert_eq!(m["capture"]["bracket"], "fixed", "{m}");
    assert_eq!(
        m["rig"]["exposure_bracket_s"],
        serde_json::json!([0.16, 3.0])
    );
    assert!(m.get("plan_exposures").is_none(), "{m}");
}
