//! An estimate predicted to need more memory than estimates may use
//! (`estimator.memory_limit_mib`) is refused when it is asked for, before
//! the scan captures or claims anything, and a re-estimate is refused the
//! same way; with a limit that suffices the same scan and estimate run.
//! In-process, on the simulated rig: a 1 MiB limit makes a small ROI too
//! large, so no large memory is needed to see the refusal.

use crate::engine_support;
use scatterscan::config::{BracketMode, Config};
use scatterscan::engine::job::JobState;
use scatterscan::engine::request::{EstimateRequest, ReferenceRequest, ScanRequest};
use scatterscan::engine::{Service, ServiceError};
use scatterscan::image::Rect;
use scatterscan::session::Session;
use std::sync::Arc;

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
    for part in ["ROI", "GiB", "estimator.memory_limit_mib"] {
        assert!(message.contains(part), "{part:?} not in {message}");
    }
    message
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_estimate_over_the_memory_limit_is_refused_before_anything_is_captured() {
    let _running = crate::beside_others();
    let dir = tempfile::tempdir().unwrap();
    let service = engine_support::start(config(Some(1)), dir.path()).await;
    let reference = service
        .start_reference(ReferenceRequest::default())
        .expect("start the reference");
    let reference = completed(&service, &reference.id, "reference").await;
    let roi = Session::open_in(service.state_dir(), &reference)
        .unwrap()
        .rig()
        .reported();
    let sessions = service.list_sessions().await.unwrap().len();

    let err = service
        .start_scan(ScanRequest::default())
        .await
        .expect_err("over the limit");
    let message = refusal(err, roi);
    assert!(message.contains("\"estimate\": false"), "{message}");
    // Nothing was captured or claimed: no session, no capture, and a scan
    // without an estimate starts and completes.
    assert_eq!(service.running_capture(), None);
    assert_eq!(service.list_sessions().await.unwrap().len(), sessions);
    let scan = ScanRequest {
        estimate: Some(false),
        ..ScanRequest::default()
    };
    let scan = service
        .start_scan(scan)
        .await
        .expect("a scan without estimate");
    let material = completed(&service, &scan.id, "scan without estimate").await;

    let err = service
        .start_estimate(&material, EstimateRequest::default())
        .await
        .expect_err("over the limit");
    let message = refusal(err, roi);
    assert!(message.contains("ROI is fixed"), "{message}");
    assert_eq!(service.running_capture(), None);
    service.shutdown().await;
    drop(service);

    // The machine's default limit suffices: the scan with its estimate runs.
    let service = engine_support::start(config(None), dir.path()).await;
    assert!(service.estimate_memory_limit().is_some_and(|l| l > 1 << 20));
    let scan = service
        .start_scan(ScanRequest::default())
        .await
        .expect("within the limit");
    completed(&service, &scan.id, "scan with estimate").await;
    service.shutdown().await;
}
