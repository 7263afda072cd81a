//! The simulated camera through the same abstractions the scan uses: the
//! backend, the camera worker thread, a screen, the rig clock. No stale
//! frames, strictly increasing frame ids, retries and lost cameras.

use std::sync::Arc;
use std::time::{Duration, Instant};

use scatterscan::camera::sim::{RigClock, SharedScreen, SimBackend, SimCameraOptions};
use scatterscan::camera::worker::{CameraWorker, WorkerOptions};
use scatterscan::camera::{CameraBackend, CameraError, CameraSettings, FrameStatus, PixelFormat};
use scatterscan::clock::Clock;
use scatterscan::image::Rect;
use scatterscan::projector::ProjectorImage;

const PW: usize = 1280;
const PH: usize = 800;

fn rig() -> hw_sim::Rig {
    hw_sim::Rig::new(
        hw_sim::RigConfig::default(),
        hw_sim::SimClock::virtual_time(),
    )
    .expect("default rig")
}

fn settings() -> CameraSettings {
    CameraSettings {
        roi: Some(Rect::new(224, 144, 64, 64)),
        binning: 1,
        pixel_format: PixelFormat::Mono { bits: 12 },
        gain: 1.0,
        black_level: Some(64.0),
    }
}

fn mean(p: &[u16]) -> f64 {
    p.iter().map(|&v| v as f64).sum::<f64>() / p.len() as f64
}

fn setup(rig: &hw_sim::Rig, options: SimCameraOptions) -> (CameraWorker, SharedScreen) {
    let screen = SharedScreen::new(PW, PH);
    let backend = SimBackend::empty().with_camera(rig.clone(), Arc::new(screen.clone()), options);
    let cam = backend.open("sim:0").expect("opens");
    (
        CameraWorker::spawn_with(cam, WorkerOptions::default()).expect("worker"),
        screen,
    )
}

#[tokio::test]
async fn a_capture_shows_the_screen_as_it_was_when_requested() {
    let rig = rig();
    rig.set_target(hw_sim::Target::Plate);
    let (w, screen) = setup(&rig, SimCameraOptions::default());
    w.configure(settings()).await.unwrap();
    let mut last_id = 0;
    for round in 0..4 {
        let level = if round % 2 == 0 { 255 } else { 0 };
        screen.show(ProjectorImage {
            width: PW,
            height: PH,
            data: vec![level; PW * PH],
        });
        let f = w.capture(0.05).await.unwrap();
        let m = mean(&f.pixels);
        // Plate under white: ~0.95 x 45000 e/s x 0.05 s x 0.41 DN/e above
        // black; under black only the 1 % leakage.
        if level == 255 {
            assert!(m > 800.0, "round {round}: {m}");
        } else {
            assert!(m < 100.0, "round {round}: {m}");
        }
        assert!(f.meta.frame_id > last_id, "ids must increase");
        last_id = f.meta.frame_id;
    }
}

#[tokio::test]
async fn exposure_change_is_applied_to_the_next_frame() {
    let rig = rig();
    rig.set_target(hw_sim::Target::Plate);
    let (w, screen) = setup(&rig, SimCameraOptions::default());
    w.configure(settings()).await.unwrap();
    screen.show(ProjectorImage {
        width: PW,
        height: PH,
        data: vec![255; PW * PH],
    });
    let short = w.capture(0.02).await.unwrap();
    let long = w.capture(0.08).await.unwrap();
    let ratio = (mean(&long.pixels) - 64.0) / (mean(&short.pixels) - 64.0);
    assert!((ratio - 4.0).abs() < 0.05, "{ratio}");
    assert!((long.meta.exposure_s - 0.08).abs() < 1e-9);
}

#[tokio::test]
async fn the_rig_clock_advances_with_exposures_and_settle_waits() {
    let rig = rig();
    let clock = RigClock::new(rig.clock().clone());
    let (w, _screen) = setup(&rig, SimCameraOptions::default());
    w.configure(settings()).await.unwrap();
    let wall = Instant::now();
    let t0 = clock.now();
    for _ in 0..5 {
        w.capture(3.0).await.unwrap();
        clock.sleep(Duration::from_millis(100));
    }
    // 5 x (3 s exposure + 20 ms read-out + 100 ms settle), virtually.
    assert_eq!(clock.now() - t0, Duration::from_millis(5 * 3120));
    assert!(wall.elapsed() < Duration::from_secs(5));
}

#[tokio::test]
async fn incomplete_buffers_are_retried_and_recorded() {
    let rig = rig();
    let (w, _screen) = setup(&rig, SimCameraOptions::default());
    w.configure(settings()).await.unwrap();
    rig.set_faults(hw_sim::FaultPlan {
        corrupt: hw_sim::FrameSelect::at([0]),
        missing: hw_sim::FrameSelect::at([1]),
        ..hw_sim::FaultPlan::none()
    })
    .unwrap();
    let f = w.capture(0.01).await.unwrap();
    assert_eq!(f.meta.status, FrameStatus::Retried { failed_attempts: 2 });
    let g = w.capture(0.01).await.unwrap();
    assert_eq!(g.meta.status, FrameStatus::Ok);
}

#[tokio::test]
async fn a_camera_that_never_delivers_gives_up_after_bounded_attempts() {
    let rig = rig();
    let (w, _screen) = setup(
        &rig,
        SimCameraOptions {
            frame_timeout_s: 0.5,
            max_attempts: 3,
        },
    );
    w.configure(settings()).await.unwrap();
    rig.set_faults(hw_sim::FaultPlan {
        missing: hw_sim::FrameSelect {
            probability: 1.0,
            ..Default::default()
        },
        ..hw_sim::FaultPlan::none()
    })
    .unwrap();
    let e = w.capture(0.01).await.unwrap_err();
    assert!(matches!(e, CameraError::NoFrame { attempts: 3, .. }), "{e}");
}

#[tokio::test]
async fn a_lost_camera_is_an_error_and_comes_back_after_reconnecting() {
    let rig = rig();
    let (w, _screen) = setup(&rig, SimCameraOptions::default());
    w.configure(settings()).await.unwrap();
    rig.set_faults(hw_sim::FaultPlan {
        disconnect_after: Some(2),
        ..hw_sim::FaultPlan::none()
    })
    .unwrap();
    w.capture(0.01).await.unwrap();
    w.capture(0.01).await.unwrap();
    let e = w.capture(0.01).await.unwrap_err();
    assert!(matches!(e, CameraError::Disconnected { .. }), "{e}");
    assert!(e.to_string().contains("sim:0"), "{e}");
    rig.reconnect();
    assert!(w.capture(0.01).await.is_ok());
}

#[test]
fn backend_lists_opens_by_id_or_serial_and_refuses_unknown_ids() {
    let rig = rig();
    let backend = SimBackend::empty().with_camera(
        rig,
        Arc::new(SharedScreen::new(PW, PH)),
        SimCameraOptions::default(),
    );
    let list = backend.enumerate().unwrap();
    assert_eq!(list.len(), 1);
    assert_eq!(
        (
            list[0].id.as_str(),
            list[0].serial.as_str(),
            list[0].backend.as_str()
        ),
        ("sim:0", "SIM0001", "sim")
    );
    assert_eq!(backend.open("SIM0001").unwrap().info().id, "sim:0");
    let e = backend.open("sim:7").err().expect("unknown id");
    assert!(
        matches!(&e, CameraError::NotFound(id) if id == "sim:7"),
        "{e}"
    );
    assert!(e.to_string().contains("scatterscan cameras"), "{e}");
    // The default backend opens a working camera on its own.
    let mut cam = SimBackend::default().open("sim:0").unwrap();
    cam.configure(&settings()).unwrap();
    assert_eq!(cam.capture(0.01).unwrap().pixels.len(), 64 * 64);
}
