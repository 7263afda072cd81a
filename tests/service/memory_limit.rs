//! An estimate predicted to need more memory than estimates may use
//! (`estimator.memory_limit_mib`) is refused when it is asked for, before
//! the scan (or the resume) captures or claims anything, and a re-estimate
//! is refused the same way; a limit under what a direction per pattern
//! would need, but over what the reference's rank needs, lets the scan
//! start; with a limit that suffices the same scan and estimate run; a
//! reference whose images cannot be read is refused before the capture.
//! In-process, on the simulated rig: a 1 MiB limit makes a small ROI too
//! large, so no large memory is needed to see the refusal.

use crate::engine_support;
use scatterscan::config::{BracketMode, Config};
use scatterscan::engine::job::{JobEvent, JobState};
use scatterscan::engine::memory::{self, Directions};
use scatterscan::engine::request::{EstimateRequest, ReferenceRequest, ResumeRequest, ScanRequest};
use scatterscan::engine::{Service, ServiceError};
use scatterscan::image::Rect;
use scatterscan::session::Session;
use std::sync::Arc;
use tokio::sync::broadcast::error::RecvError;

fn config(memory_limit_mib: Option<u64>) -> Config {
    let mut config = Config::default();
    config.capture.default_roi_size = 32;
    config.capture.margin_mm = 0.5;
    config.capture.bracket = BracketMode::Fixed;
    config.capture.exposures_s = vec![0.69];
    config.estimator.gaussians = 2;
    config.estimator.heldout = 0;
    config.estimator.max_outer_iterations = 3;
    config.estimator.memory_limit_mib = memory_limit_mib;
    config
}

async fn completed(service: &Arc<Service>, job: &str, what: &str) -> String {
    let status = service.job(job).await.unwrap().wait().await;
    assert_eq!(
        status.state,
        JobState::Completed,
        "{what}: {:?}",
        status.error
    );
    status.session
}

/// The refusal's ROI (the reference's, `roi`) and GiB, checked against the
/// limit; its message.
fn refusal(err: ServiceError, expected_roi: Rect) -> String {
    let message = err.to_string();
    let ServiceError::TooLarge {
        roi,
        needed_gib,
        limit_gib,
        ..
    } = err
    else {
        panic!("not a memory refusal: {message}");
    };
    assert_eq!(roi, expected_roi, "{message}");
    assert_eq!((roi.width, roi.height), (32, 32), "{message}");
    assert_eq!(limit_gib, 1.0 / 1024.0, "{message}");
    assert!(needed_gib > limit_gib, "{message}");
    for part in ["the 32x32 ROI at", "GiB", "estimator.memory_limit_mib"] {
        assert!(message.contains(part), "{part:?} not in {message}");
    }
    message
}

/// A material scan with its estimate, cancelled once its first frame is
/// recorded: a session to resume. Its id.
async fn cancelled_scan(service: &Arc<Service>) -> String {
    let scan = service
        .start_scan(ScanRequest::default())
        .await
        .expect("a scan within the limit");
    let job = service.job(&scan.id).await.unwrap();
    let (mut events, _) = job.follow();
    loop {
        match events.recv().await {
            Ok(JobEvent::Frame { .. }) => break,
            Ok(_) | Err(RecvError::Lagged(_)) => {}
            Err(RecvError::Closed) => panic!("the scan ended before its first frame"),
        }
    }
    service.cancel(&scan.id).await.expect("cancel");
    let status = job.wait().await;
    assert_eq!(status.state, JobState::Cancelled, "{:?}", status.error);
    status.session
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_estimate_over_the_memory_limit_is_refused_before_anything_is_captured() {
    let _running = crate::beside_others();
    let dir = tempfile::tempdir().unwrap();
    // The machine's default limit suffices: a scan with its estimate starts.
    let service = engine_support::start(config(None), dir.path()).await;
    assert!(service.estimate_memory_limit().is_some_and(|l| l > 1 << 20));
    let reference = service
        .start_reference(ReferenceRequest::default())
        .expect("start the reference");
    let reference = completed(&service, &reference.id, "reference").await;
    let roi = Session::open_in(service.state_dir(), &reference)
        .unwrap()
        .rig()
        .reported();
    let cancelled = cancelled_scan(&service).await;
    service.shutdown().await;
    drop(service);

    let service = engine_support::start(config(Some(1)), dir.path()).await;
    let sessions = service.list_sessions().await.unwrap().len();
    let err = service
        .start_scan(ScanRequest::default())
        .await
        .expect_err("over the limit");
    let message = refusal(err, roi);
    assert!(message.contains("\"estimate\": false"), "{message}");
    let err = service
        .resume(&cancelled, ResumeRequest::default())
        .await
        .expect_err("over the limit");
    let message = refusal(err, roi);
    assert!(message.contains("resume with"), "{message}");
    // Nothing was captured or claimed: no session, no capture, and the
    // resume without an estimate runs to the end.
    assert_eq!(service.running_capture(), None);
    assert_eq!(service.list_sessions().await.unwrap().len(), sessions);
    let without = ResumeRequest {
        estimate: Some(false),
    };
    let resumed = service.resume(&cancelled, without).await.expect("resume");
    let material = completed(&service, &resumed.id, "resume without estimate").await;

    let err = service
        .start_estimate(&material, EstimateRequest::default())
        .await
        .expect_err("over the limit");
    let message = refusal(err, roi);
    assert!(message.contains("ROI is fixed"), "{message}");
    assert_eq!(service.running_capture(), None);

    // The pattern count only bounds the directions an estimate keeps: a
    // limit under that bound's need but above the need with the rank the
    // reference gives lets the scan start.
    let plate = Session::open_in(service.state_dir(), &reference).unwrap();
    let params = ScanRequest::default()
        .estimator
        .resolve(&config(None))
        .unwrap();
    let mib = |d| memory::need(&plate, plate.rig(), &params, d).unwrap().bytes >> 20;
    let (ranked, bound) = (mib(Directions::Measured), mib(Directions::AtMost));
    assert!(
        ranked + 1 < bound,
        "{ranked} MiB with the rank, {bound} MiB at most"
    );
    service.shutdown().await;
    drop(service);
    let service = engine_support::start(config(Some(ranked + 1)), dir.path()).await;
    let _ = cancelled_scan(&service).await;
    service.shutdown().await;
    drop(service);

    // With the default limit again the scan and the estimate run.
    let service = engine_support::start(config(None), dir.path()).await;
    let scan = service
        .start_scan(ScanRequest::default())
        .await
        .expect("within the limit");
    completed(&service, &scan.id, "scan with estimate").await;
    let estimate = service
        .start_estimate(&material, EstimateRequest::default())
        .await
        .expect("within the limit");
    completed(&service, &estimate.id, "re-estimate").await;

    // A reference whose images cannot be read is refused before the
    // capture, naming the image, instead of failing the estimate after it.
    for file in std::fs::read_dir(plate.dir().join("hdr")).unwrap() {
        std::fs::write(file.unwrap().path(), b"not an EXR").unwrap();
    }
    let sessions = service.list_sessions().await.unwrap().len();
    let err = service
        .start_scan(ScanRequest::default())
        .await
        .expect_err("a damaged reference");
    let message = err.to_string();
    let ServiceError::Incompatible {
        reference: refused,
        why,
    } = err
    else {
        panic!("not a refusal of the reference: {message}");
    };
    assert_eq!(refused, reference, "{message}");
    for part in ["HDR image of est-", "capture a new reference"] {
        assert!(why.contains(part), "{part:?} in {message}");
    }
    assert_eq!(service.running_capture(), None);
    assert_eq!(service.list_sessions().await.unwrap().len(), sessions);
    service.shutdown().await;
}
