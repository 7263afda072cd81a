//! Shared by the tests that drive the engine in-process on the simulated
//! rig (no HTTP, no binary): start a `Service` and capture a reference and
//! a material scan, each checked to have completed.
#![allow(dead_code)] // each test file uses its own subset

use scatterscan::config::{ClockKind, Config};
use scatterscan::engine::job::JobState;
use scatterscan::engine::request::{ReferenceRequest, ScanRequest};
use scatterscan::engine::Service;
use scatterscan::session::Session;
use std::path::Path;
use std::sync::Arc;

/// `config` on the virtual clock with its state in `dir`, validated and
/// started.
pub async fn start(mut config: Config, dir: &Path) -> Arc<Service> {
    config.sim.clock = ClockKind::Virtual;
    config.server.state_dir = dir.to_path_buf();
    config.validate().expect("a valid config");
    Service::start(config)
        .await
        .expect("start the simulated rig")
}

/// A reference capture, then the material scan `scan`, both completed:
/// their sessions (plate, material).
pub async fn reference_and_scan(service: &Arc<Service>, scan: ScanRequest) -> (Session, Session) {
    let reference = service
        .start_reference(ReferenceRequest::default())
        .expect("start the reference");
    let reference = service.job(&reference.id).await.unwrap().wait().await;
    assert_eq!(
        reference.state,
        JobState::Completed,
        "reference: {:?}",
        reference.error
    );
    let material = service.start_scan(scan).await.expect("start the scan");
    let material = service.job(&material.id).await.unwrap().wait().await;
    assert_eq!(
        material.state,
        JobState::Completed,
        "scan: {:?}",
        material.error
    );
    (
        Session::open_in(service.state_dir(), &reference.session).unwrap(),
        Session::open_in(service.state_dir(), &material.session).unwrap(),
    )
}
