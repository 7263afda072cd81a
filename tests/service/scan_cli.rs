//! `scatterscan scan` as an SSE client, against a small HTTP server in the
//! test that sends its events in chosen pieces: a character split across
//! two chunks arrives whole, a stream that drops before `end` is
//! reopened, and the estimator's iterations are followed to the last.

use crate::service_support::{run_cli, run_cli_code};
use axum::body::{Body, Bytes};
use axum::extract::{Path, State};
use axum::response::Response;
use futures::StreamExt;
use serde_json::json;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// A label with two- and three-byte characters.
const LABEL: &str = "Marmor grün, 材料";

fn event(name: &str, data: &serde_json::Value) -> Vec<u8> {
    format!("event: {name}\ndata: {data}\n\n").into_bytes()
}

/// Connections made to each job's event stream so far.
type Opened = Arc<Mutex<HashMap<String, usize>>>;

/// `GET /v1/scans/{id}/events`. Job `split`: a `status`, then an `end`
/// whose label is cut inside `ü` and inside `材`, each piece its own chunk.
/// Job `drop`: the first connection sends a `status` and breaks off; the
/// next sends the `end`. Job `estimating`: two `estimation` events, then
/// the `end`.
async fn events(State(opened): State<Opened>, Path(id): Path<String>) -> Response {
    let n = {
        let mut opened = opened.lock().unwrap();
        let n = opened.entry(id.clone()).or_default();
        *n += 1;
        *n
    };
    let status = event(
        "status",
        &json!({"id": id, "state": "capturing", "progress": {"frames_done": 3, "frames_total": 9}}),
    );
    let end = event(
        "end",
        &json!({"id": id, "state": "completed", "label": LABEL, "error": null}),
    );
    let mut chunks: Vec<Result<Bytes, std::io::Error>> = vec![Ok(status.into())];
    if id == "estimating" {
        for (stage, iteration, objective) in [("held_out", 0, 2.5e3), ("final", 3, 1.25e2)] {
            let p = json!({"type": "estimation", "channel": "Y", "channel_index": 1,
                           "channels": 1, "stage": stage, "iteration": iteration,
                           "max_iterations": 40, "objective": objective,
                           "rel_residual": 0.0125, "seconds": 1.0});
            chunks.push(Ok(event("estimation", &p).into()));
        }
        chunks.push(Ok(end.into()));
    } else if id == "drop" && n == 1 {
        chunks.push(Err(std::io::Error::other("connection lost")));
    } else {
        let text = std::str::from_utf8(&end).unwrap();
        let cuts = [text.find('ü').unwrap() + 1, text.find('材').unwrap() + 2];
        assert!(cuts.iter().all(|&c| !text.is_char_boundary(c)));
        chunks.push(Ok(Bytes::copy_from_slice(&end[..cuts[0]])));
        chunks.push(Ok(Bytes::copy_from_slice(&end[cuts[0]..cuts[1]])));
        chunks.push(Ok(Bytes::copy_from_slice(&end[cuts[1]..])));
    }
    // A pause before each chunk, so each is its own write and read.
    let body = futures::stream::iter(chunks).then(|c| async move {
        tokio::time::sleep(Duration::from_millis(100)).await;
        c
    });
    Response::builder()
        .header("content-type", "text/event-stream")
        .body(Body::from_stream(body))
        .unwrap()
}

async fn start_server() -> (String, Opened) {
    let opened = Opened::default();
    let app = axum::Router::new()
        .route("/v1/scans/{id}/events", axum::routing::get(events))
        .with_state(opened.clone());
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let base = format!("http://{}", listener.local_addr().unwrap());
    tokio::spawn(async move { axum::serve(listener, app).await });
    (base, opened)
}

async fn follow(base: &str, id: &str) -> (bool, String, String) {
    let (base, id) = (base.to_string(), id.to_string());
    tokio::task::spawn_blocking(move || {
        let dir = tempfile::tempdir().unwrap();
        run_cli(&["scan", "--server", &base, "--follow", &id], dir.path())
    })
    .await
    .unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_character_split_across_chunks_arrives_whole() {
    let _running = crate::beside_others();
    let (base, opened) = start_server().await;
    let (ok, stdout, stderr) = follow(&base, "split").await;
    assert!(ok, "{stdout}\n{stderr}");
    let end: serde_json::Value = serde_json::from_str(&stdout).expect("the final status");
    assert_eq!(end["label"], LABEL, "{stdout}");
    assert_eq!(opened.lock().unwrap()["split"], 1);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dropped_event_stream_is_reopened_to_its_end() {
    let _running = crate::beside_others();
    let (base, opened) = start_server().await;
    let (ok, stdout, stderr) = follow(&base, "drop").await;
    assert!(ok, "{stdout}\n{stderr}");
    let end: serde_json::Value = serde_json::from_str(&stdout).expect("the final status");
    assert_eq!(end["state"], "completed", "{stdout}");
    assert_eq!(end["label"], LABEL, "{stdout}");
    assert!(stderr.contains("reconnecting"), "{stderr}");
    assert_eq!(opened.lock().unwrap()["drop"], 2, "one reconnection");
}

/// The estimator's progress has its own bar while it runs, and the line
/// left after the bars says where the estimator stopped: the last event's
/// fit, iteration and objective.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_estimators_last_iteration_is_left_on_the_terminal() {
    let _running = crate::beside_others();
    let (base, _) = start_server().await;
    let (ok, stdout, stderr) = follow(&base, "estimating").await;
    assert!(ok, "{stdout}\n{stderr}");
    assert!(
        stderr.contains(
            "estimation: iteration 3 of at most 40, channel Y (1/1), refit: \
             objective 1.2500e2, residual 1.25 %"
        ),
        "{stderr}"
    );
}

/// A service that is not there: exit status 3, whether starting a scan or
/// following one.
#[test]
fn an_unreachable_service_exits_3() {
    let _running = crate::beside_others();
    let closed = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let base = format!("http://{}", closed.local_addr().unwrap());
    drop(closed);
    let dir = tempfile::tempdir().unwrap();
    for extra in [&[][..], &["--follow", "job-1"][..]] {
        let mut args = vec!["scan", "--server", &base];
        args.extend_from_slice(extra);
        let (code, stdout, stderr) = run_cli_code(&args, dir.path());
        assert_eq!(code, Some(3), "{args:?}: {stdout}\n{stderr}");
        assert!(stderr.contains("cannot reach the service"), "{stderr}");
    }
}
