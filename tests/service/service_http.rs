//! The HTTP surface: every bad input is a 4xx JSON error naming what is
//! wrong, never a 5xx; the service documents, reports health and metrics;
//! a configured bearer token is enforced; listening beyond loopback without
//! one is refused.

use crate::service_support;

use crate::service_support::{run_cli, Server};
use serde_json::Value;

const CONFIG: &str = r#"
[capture]
default_roi_size = 32
# The ROI alone (no margin): the quickest rig, frames of 32x32.
margin_mm = 0.0
exposures_s = [0.5]
# Frame counts below are the fixed bracket's (the adaptive default is
# tests/service/exposures.rs's and the console's).
bracket = "fixed"

[sim]
clock = "virtual"
"#;

fn assert_json_error(status: u16, body: &Value, want: u16, code: &str, what: &str) {
    assert_eq!(status, want, "{what}: {body}");
    assert_eq!(body["error"]["code"], code, "{what}: {body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .is_some_and(|m| !m.is_empty()),
        "{what}: no message in {body}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_is_a_4xx_json_error_naming_the_problem() {
    let _running = crate::beside_others();
    let server = Server::start(CONFIG);
    let cases: &[(&str, &str, u16, &str, &str)] = &[
        ("/v1/references", "{", 400, "invalid_json", "line"),
        ("/v1/references", "[1,2", 400, "invalid_json", "JSON"),
        (
            "/v1/references",
            r#"{"exposures_s": "long"}"#,
            422,
            "invalid_field",
            "invalid type",
        ),
        (
            "/v1/references",
            r#"{"exposures_s": [-0.1]}"#,
            422,
            "invalid_field",
            "exposures_s",
        ),
        (
            "/v1/references",
            r#"{"exposures_s": [1e9]}"#,
            422,
            "invalid_field",
            "exposures_s",
        ),
        (
            "/v1/references",
            r#"{"exposures_s": [1e-9, 0.5]}"#,
            422,
            "invalid_field",
            "the camera exposes",
        ),
        (
            "/v1/references",
            r#"{"exposures_s": []}"#,
            422,
            "invalid_field",
            "exposures_s",
        ),
        (
            "/v1/references",
            r#"{"exposures_s": [2.0, 1.0]}"#,
            422,
            "invalid_field",
            "increasing",
        ),
        (
            "/v1/references",
            r#"{"bracket": "auto"}"#,
            422,
            "invalid_field",
            "unknown variant",
        ),
        (
            "/v1/scans",
            r#"{"bracket": "adaptive", "exposures_s": [0.5]}"#,
            422,
            "invalid_field",
            "bracket",
        ),
        (
            "/v1/references",
            r#"{"settle_s": -1}"#,
            422,
            "invalid_field",
            "settle_s",
        ),
        (
            "/v1/references",
            r#"{"plate_albedo": 1.5}"#,
            422,
            "invalid_field",
            "plate_albedo",
        ),
        (
            "/v1/references",
            r#"{"patterns": 1000000000}"#,
            422,
            "invalid_field",
            "unknown field",
        ),
        (
            "/v1/references",
            r#"{"label": "a\nb"}"#,
            422,
            "invalid_field",
            "label",
        ),
        (
            "/v1/scans",
            r#"{"estimator": {"gaussians": 1000000000}}"#,
            422,
            "invalid_field",
            "gaussians",
        ),
        (
            "/v1/scans",
            r#"{"estimator": {"gaussians": -3}}"#,
            422,
            "invalid_field",
            "invalid value",
        ),
        (
            "/v1/scans",
            r#"{"reference": "../../etc"}"#,
            422,
            "invalid_field",
            "reference",
        ),
        (
            "/v1/scans",
            r#"{"reference": "ref-nope"}"#,
            404,
            "not_found",
            "ref-nope",
        ),
        (
            "/v1/scans",
            r#"{"estimate": "yes"}"#,
            422,
            "invalid_field",
            "invalid type",
        ),
        (
            "/v1/sessions/ref-nope/estimate",
            "{}",
            404,
            "not_found",
            "ref-nope",
        ),
        (
            "/v1/sessions/ref-x/estimate",
            r#"{"heldout": 99}"#,
            422,
            "invalid_field",
            "heldout",
        ),
        (
            "/v1/scans/ref-nope/cancel",
            "{}",
            404,
            "not_found",
            "ref-nope",
        ),
        (
            "/v1/scans/ref-nope/resume",
            "{}",
            404,
            "not_found",
            "ref-nope",
        ),
        (
            "/v1/references",
            "[0.16, 3.0]",
            422,
            "invalid_field",
            "JSON object",
        ),
    ];
    for &(path, body, want, code, mention) in cases {
        let (s, v) = server.post(path, body).await;
        assert_json_error(s, &v, want, code, &format!("POST {path} {body}"));
        let msg = v["error"]["message"].as_str().unwrap();
        assert!(
            msg.contains(mention),
            "POST {path} {body}: message {msg:?} should mention {mention:?}"
        );
    }

    // Wrong content type, oversized body. Each on a connection of its own:
    // the server answers 413 without reading the rest of the body and then
    // closes the connection, which a pooled client could pick again.
    let raw = |content_type: &'static str, body: String| {
        let url = server.url("/v1/references");
        async move {
            let r = reqwest::Client::new()
                .post(url)
                .header("content-type", content_type)
                .body(body)
                .send()
                .await
                .unwrap();
            (r.status().as_u16(), r.json::<Value>().await.unwrap())
        }
    };
    let (s, v) = raw("text/plain", "{}".into()).await;
    assert_json_error(s, &v, 415, "unsupported_media_type", "text/plain");
    let big = format!(r#"{{"label": "{}"}}"#, "x".repeat(200_000));
    let (s, v) = raw("application/json", big).await;
    assert_json_error(s, &v, 413, "body_too_large", "200 kB body");

    // Unknown ids, crafted names, unknown routes, wrong methods.
    for path in [
        "/v1/scans/nope",
        "/v1/scans/nope/events",
        "/v1/sessions/nope",
        "/v1/sessions/..%2F..%2Fetc/files/passwd",
        "/v1/sessions/nope/files/manifest.json",
        "/v1/nothing",
    ] {
        let (s, v) = server.get(path).await;
        assert_json_error(s, &v, 404, "not_found", path);
    }
    let r = server
        .client
        .delete(server.url("/v1/scans"))
        .send()
        .await
        .unwrap();
    let s = r.status().as_u16();
    assert_json_error(
        s,
        &r.json().await.unwrap(),
        405,
        "method_not_allowed",
        "DELETE /v1/scans",
    );
    let (s, v) = server.get("/v1/references").await;
    assert_json_error(s, &v, 405, "method_not_allowed", "GET /v1/references");

    // A real session's files: served, and traversal out of it refused.
    let (s, job) = server.post("/v1/references", "").await;
    assert_eq!(s, 202, "an empty body is {{}}: {job}");
    let id = job["id"].as_str().unwrap().to_string();
    let ev = server.follow(&id, |_, _| true).await;
    assert_eq!(service_support::final_status(&ev)["state"], "completed");
    let (s, m) = server
        .get(&format!("/v1/sessions/{id}/files/manifest.json"))
        .await;
    assert_eq!((s, m["id"].as_str()), (200, Some(id.as_str())));
    for name in [
        "../../../etc/passwd",
        "..%2F..%2Fetc%2Fpasswd",
        "%2Fetc%2Fpasswd",
        ".lock",
        "raw/..%2F..%2Fmanifest.json",
    ] {
        let (s, v) = server.get(&format!("/v1/sessions/{id}/files/{name}")).await;
        assert!(s == 404 || s == 400, "{name}: {s} {v}");
        assert!(v["error"]["code"].is_string(), "{name}: {v}");
    }
    let (s, v) = server.get(&format!("/v1/sessions/{id}")).await;
    assert_eq!(s, 200);
    assert!(
        v["files"]
            .as_array()
            .unwrap()
            .iter()
            .any(|f| f == "manifest.json"),
        "{v}"
    );
    // Estimating a reference session is refused with a reason.
    let (s, v) = server
        .post(&format!("/v1/sessions/{id}/estimate"), "{}")
        .await;
    assert_json_error(s, &v, 409, "not_finished", "estimate of a reference");

    // Health, metrics, OpenAPI.
    let (s, h) = server.get("/healthz").await;
    assert_eq!((s, h["status"].as_str()), (200, Some("ok")));
    assert_eq!(h["rig"]["simulated"], true);
    // hw-sim's sensor: 10 µs to 10 s.
    assert_eq!(
        h["rig"]["exposure_range_s"],
        serde_json::json!([1e-5, 10.0])
    );
    let (s, text) = server.get_bytes("/metrics").await;
    let text = String::from_utf8(text).unwrap();
    assert_eq!(s, 200);
    assert!(
        text.contains("scatterscan_frames_captured_total 161\n"),
        "{text}"
    );
    assert!(
        text.contains("scatterscan_http_server_errors_total 0\n"),
        "no 5xx was sent: {text}"
    );
    let (s, doc) = server.get("/openapi.json").await;
    assert_eq!((s, doc["openapi"].as_str()), (200, Some("3.1.0")));
    assert!(doc["paths"]["/v1/scans/{id}/events"].is_object());
}

/// The keys of the example entry `docs/http-api.md` gives for `GET /v1/sessions`.
fn documented_session_entry_keys() -> Vec<String> {
    let doc = include_str!("../../docs/http-api.md");
    let section = &doc[doc.find("### `GET /v1/sessions`").expect("section")..];
    let start = section.find("```json\n").expect("example") + "```json\n".len();
    let example: Value =
        serde_json::from_str(&section[start..][..section[start..].find("```").unwrap()])
            .expect("the example entry is JSON");
    let mut keys: Vec<String> = example.as_object().unwrap().keys().cloned().collect();
    keys.sort();
    keys
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn session_list_entries_carry_the_documented_fields() {
    let _running = crate::beside_others();
    let server = Server::start(CONFIG);
    let (s, job) = server
        .post("/v1/references", r#"{"label": "plate A"}"#)
        .await;
    assert_eq!(s, 202, "{job}");
    let ref_id = job["id"].as_str().unwrap().to_string();
    let ev = server.follow(&ref_id, |_, _| true).await;
    assert_eq!(service_support::final_status(&ev)["state"], "completed");

    // A scan cancelled part-way shows how far it got.
    let (s, job) = server.post("/v1/scans", r#"{"estimate": false}"#).await;
    assert_eq!(s, 202, "{job}");
    let mat_id = job["id"].as_str().unwrap().to_string();
    let client = server.client.clone();
    let cancel_url = server.url(&format!("/v1/scans/{mat_id}/cancel"));
    let mut cancelled = false;
    let ev = server
        .follow(&mat_id, |e, _| {
            if e == "frame" && !cancelled {
                cancelled = true;
                let (c, url) = (client.clone(), cancel_url.clone());
                tokio::spawn(async move { c.post(url).json(&serde_json::json!({})).send().await });
            }
            true
        })
        .await;
    assert_eq!(service_support::final_status(&ev)["state"], "cancelled");

    let (s, list) = server.get("/v1/sessions").await;
    assert_eq!(s, 200, "{list}");
    let entries = list["sessions"].as_array().unwrap();
    assert_eq!(entries.len(), 2, "{list}");
    let want_keys = documented_session_entry_keys();
    for e in entries {
        let mut keys: Vec<String> = e.as_object().unwrap().keys().cloned().collect();
        keys.sort();
        assert_eq!(keys, want_keys, "entry {e} against docs/http-api.md");
        assert!(e["created"].is_string() && e["finished"].is_string(), "{e}");
    }
    let (mat, reference) = (&entries[0], &entries[1]);
    assert_eq!(mat["id"], mat_id.as_str(), "newest first: {list}");
    assert_eq!(mat["kind"], "material");
    assert_eq!(mat["status"]["state"], "cancelled");
    assert_eq!(mat["reference"], ref_id.as_str());
    assert!(mat["label"].is_null());
    // A dark bracket and 128 products at one exposure.
    assert_eq!(mat["frames_planned"], 129);
    let recorded = mat["frames_recorded"].as_u64().unwrap();
    assert!((1..129).contains(&recorded), "{mat}");

    assert_eq!(reference["id"], ref_id.as_str());
    assert_eq!(reference["kind"], "reference");
    assert_eq!(
        reference["status"],
        serde_json::json!({"state": "completed"})
    );
    assert!(reference["reference"].is_null());
    assert_eq!(reference["label"], "plate A");
    assert_eq!(reference["frames_planned"], 161);
    assert_eq!(reference["frames_recorded"], 161);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_configured_token_is_required_and_wrong_ones_refused() {
    let _running = crate::beside_others();
    let token = "correct-horse-battery-staple";
    let dir = tempfile::tempdir().unwrap();
    let token_file = dir.path().join("token");
    std::fs::write(&token_file, format!("{token}\n")).unwrap();
    let server = Server::start_with_server_table(
        &format!(
            "bearer_token_file = {:?}\n",
            token_file.display().to_string()
        ),
        CONFIG,
    );
    let (s, v) = server.get("/v1/sessions").await;
    assert_json_error(s, &v, 401, "unauthorized", "no token");
    let r = server
        .client
        .get(server.url("/v1/sessions"))
        .bearer_auth("correct-horse-battery-stapl3")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 401);
    let r = server
        .client
        .get(server.url("/v1/sessions"))
        .bearer_auth(token)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    // No CORS: a page from another origin gets no permission to read.
    let r = server
        .client
        .get(server.url("/healthz"))
        .header("origin", "http://evil.example")
        .send()
        .await
        .unwrap();
    assert!(
        r.headers().get("access-control-allow-origin").is_none(),
        "{:?}",
        r.headers()
    );
    // Health and the API description stay open (monitoring, fuzzers).
    assert_eq!(server.get("/healthz").await.0, 200);
    assert_eq!(server.get("/openapi.json").await.0, 200);
}

#[test]
fn listening_beyond_loopback_without_a_token_is_refused() {
    let _running = crate::beside_others();
    let dir = tempfile::tempdir().unwrap();
    let (ok, stdout, stderr) = run_cli(
        &["serve", "--listen", "0.0.0.0:0", "--state-dir", "s"],
        dir.path(),
    );
    assert!(!ok, "serve must refuse: {stdout}");
    assert!(
        stderr.contains("bearer_token"),
        "the refusal names the fix: {stderr}"
    );
}
