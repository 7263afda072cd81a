//! One capture at a time, and cancel: a second capture while one runs is
//! refused with 409 naming the running job; a scan cancelled mid-way leaves
//! a consistent session marked cancelled, every recorded frame intact.

use crate::service_support::{final_status, run_cli_code, Server, QUICK_RIG};
use scatterscan::session::{Session, Status};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn second_capture_is_409_and_cancel_leaves_a_consistent_cancelled_session() {
    let _running = crate::beside_others();
    let server = Server::start(QUICK_RIG);

    let (s, body) = server.post("/v1/scans", "{}").await;
    assert_eq!(s, 409, "a scan without any reference: {body}");
    assert_eq!(body["error"]["code"], "no_reference");

    let (s, job) = server.post("/v1/references", "{}").await;
    assert_eq!(s, 202);
    let ref_id = job["id"].as_str().unwrap().to_string();
    // While it runs, both kinds of capture are refused, naming it, and so
    // is its own resume, asked at once: its session may not be on disk
    // yet, but it is running, not missing.
    let resume = format!("/v1/scans/{ref_id}/resume");
    for path in [resume.as_str(), "/v1/references", "/v1/scans"] {
        let (s, body) = server.post(path, "{}").await;
        assert_eq!(s, 409, "{path}: {body}");
        assert_eq!(body["error"]["code"], "busy");
        assert!(
            body["error"]["message"].as_str().unwrap().contains(&ref_id),
            "{body}"
        );
    }
    let events = server.follow(&ref_id, |_, _| true).await;
    assert_eq!(final_status(&events)["state"], "completed");

    let (s, job) = server.post("/v1/scans", r#"{"estimate": false}"#).await;
    assert_eq!(s, 202, "{job}");
    let id = job["id"].as_str().unwrap().to_string();
    let mut seen = 0;
    let mut cancelled_at = None;
    let client = server.client.clone();
    let cancel_url = server.url(&format!("/v1/scans/{id}/cancel"));
    let events = server
        .follow(&id, |e, v| {
            if e == "frame" {
                seen += 1;
                if seen == 20 && cancelled_at.is_none() {
                    cancelled_at = v["frames_done"].as_u64();
                    let (c, url) = (client.clone(), cancel_url.clone());
                    tokio::spawn(
                        async move { c.post(url).json(&serde_json::json!({})).send().await },
                    );
                }
            }
            true
        })
        .await;
    let end = final_status(&events);
    assert_eq!(end["state"], "cancelled", "{end}");
    let done = end["progress"]["frames_done"].as_u64().unwrap();
    assert!(done < 258, "the scan stopped early: {done} frames");
    assert!(
        done >= cancelled_at.unwrap(),
        "frames recorded before the cancel are kept"
    );

    // The session on disk: status cancelled, every journalled frame readable,
    // exactly as many as the job reported.
    let session = Session::open(&server.state_dir().join(&id)).expect("session opens");
    assert_eq!(session.status(), &Status::Cancelled);
    assert_eq!(session.journal().len() as u64, done);
    for r in session.journal() {
        let f = session.read_raw_frame(r).expect("frame readable");
        assert_eq!(f.pixels.len(), 32 * 32);
    }
    let (s, st) = server.get(&format!("/v1/scans/{id}")).await;
    assert_eq!((s, st["state"].as_str()), (200, Some("cancelled")));

    // The rig is free again.
    let (s, job) = server.post("/v1/references", "{}").await;
    assert_eq!(s, 202, "{job}");
    let events = server
        .follow(job["id"].as_str().unwrap(), |_, _| true)
        .await;
    assert_eq!(final_status(&events)["state"], "completed");
}

/// `scatterscan scan` against the real daemon: exit status 4 while a
/// capture runs, 5 for a job that ended without completing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scan_exits_4_while_busy_and_5_for_a_job_that_did_not_complete() {
    let _running = crate::beside_others();
    let server = Server::start(QUICK_RIG);
    let (s, job) = server.post("/v1/references", "{}").await;
    assert_eq!(s, 202, "{job}");
    let id = job["id"].as_str().unwrap().to_string();
    let scan = |extra: Vec<String>| {
        let base = server.base.clone();
        tokio::task::spawn_blocking(move || {
            let dir = tempfile::tempdir().unwrap();
            let mut args = vec!["scan".to_string(), "--server".into(), base];
            args.extend(extra);
            let args: Vec<&str> = args.iter().map(String::as_str).collect();
            run_cli_code(&args, dir.path())
        })
    };
    let (code, stdout, stderr) = scan(vec!["--reference-capture".into()]).await.unwrap();
    assert_eq!(code, Some(4), "{stdout}\n{stderr}");
    assert!(stderr.contains(&id), "names the running job: {stderr}");

    let (s, _) = server.post(&format!("/v1/scans/{id}/cancel"), "").await;
    assert_eq!(s, 202);
    let events = server.follow(&id, |_, _| true).await;
    assert_eq!(final_status(&events)["state"], "cancelled");
    let (code, stdout, stderr) = scan(vec!["--follow".into(), id.clone()]).await.unwrap();
    assert_eq!(code, Some(5), "{stdout}\n{stderr}");
    assert!(stderr.contains("ended cancelled"), "{stderr}");
}
