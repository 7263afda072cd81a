//! One capture at a time, and cancel: a second capture while one runs is
//! refused with 409 naming the running job; a scan cancelled mid-way leaves
//! a consistent session marked cancelled, every recorded frame intact.

mod service_support;

use scatterscan::session::{Session, Status};
use service_support::{final_status, Server, QUICK_RIG};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn second_capture_is_409_and_cancel_leaves_a_consistent_cancelled_session() {
    let server = Server::start(QUICK_RIG);

    let (s, body) = server.post("/v1/scans", "{}").await;
    assert_eq!(s, 409, "a scan without any reference: {body}");
    assert_eq!(body["error"]["code"], "no_reference");

    let (s, job) = server.post("/v1/references", "{}").await;
    assert_eq!(s, 202);
    let ref_id = job["id"].as_str().unwrap().to_string();
    // While it runs, both kinds of capture are refused, naming it.
    for path in ["/v1/references", "/v1/scans"] {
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
                    tokio::spawn(async move { c.post(url).send().await });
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
