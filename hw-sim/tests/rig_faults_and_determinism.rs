//! Seeded determinism, the virtual clock's bookkeeping, fault injection,
//! and the projector view contract.

mod common;

use std::sync::{Arc, Mutex};
use std::time::Duration;

use common::*;
use hw_sim::{BufferStatus, FaultPlan, FrameSelect, GreyRaster, Rect, RigError, Target};

fn small() -> hw_sim::Rig {
    let r = rig(plain_config());
    r.configure(settings(Rect::new(16, 16, 48, 32), 12, 1.0, 64.0))
        .unwrap();
    r
}

fn stripes(phase: usize) -> GreyRaster {
    GreyRaster::from_fn(PW, PH, |x, _| if (x + phase) % 8 < 4 { 230 } else { 20 })
}

#[test]
fn same_seed_same_frames_different_seed_different_frames() {
    let a = small();
    let b = small();
    for exp in [0.01, 0.02] {
        assert_eq!(
            a.capture(&stripes(0), exp, 10.0).unwrap().pixels,
            b.capture(&stripes(0), exp, 10.0).unwrap().pixels
        );
    }
    let mut c = plain_config();
    c.seed = 43;
    let c = rig(c);
    c.configure(settings(Rect::new(16, 16, 48, 32), 12, 1.0, 64.0))
        .unwrap();
    assert_ne!(
        small().capture(&stripes(0), 0.01, 10.0).unwrap().pixels,
        c.capture(&stripes(0), 0.01, 10.0).unwrap().pixels
    );
}

#[test]
fn repeated_frames_have_fresh_noise_but_capture_order_does_not_matter() {
    let a = small();
    let f1 = a.capture(&stripes(0), 0.01, 10.0).unwrap();
    let f2 = a.capture(&stripes(0), 0.01, 10.0).unwrap();
    assert_ne!(f1.pixels, f2.pixels);
    // A fresh rig (a resumed scan) that needs only the second pattern gets
    // the noise an uninterrupted run gave it.
    let g1 = a.capture(&stripes(3), 0.01, 10.0).unwrap();
    let b = small();
    let h1 = b.capture(&stripes(3), 0.01, 10.0).unwrap();
    assert_eq!(g1.pixels, h1.pixels);
    assert!(h1.frame_id < g1.frame_id);
}

#[test]
fn virtual_clock_advances_by_exposure_and_readout() {
    let r = small();
    let t0 = r.clock().now();
    let f = r.capture(&white(), 1.5, 10.0).unwrap();
    assert_eq!(r.clock().now() - t0, Duration::from_secs_f64(1.5 + 0.02));
    assert_eq!(f.timestamp_ns, t0.as_nanos() as u64);
}

#[test]
fn the_frame_shows_the_screen_at_exposure_start() {
    let r = small();
    r.set_target(Target::Plate);
    let screen = Arc::new(Mutex::new(GreyRaster::filled(PW, PH, 255)));
    let s = screen.clone();
    let view = move || Ok(s.lock().unwrap().clone());
    let bright = r.capture(&view, 0.02, 10.0).unwrap();
    *screen.lock().unwrap() = GreyRaster::filled(PW, PH, 0);
    let dark = r.capture(&view, 0.02, 10.0).unwrap();
    let (mb, _) = mean_var(&bright.pixels);
    let (md, _) = mean_var(&dark.pixels);
    assert!(mb > 300.0 && md < 70.0, "{mb} {md}");
    assert!(dark.frame_id > bright.frame_id);
}

#[test]
fn disconnect_after_n_then_reconnect() {
    let r = small();
    r.set_faults(FaultPlan {
        disconnect_after: Some(3),
        disconnect_detect_s: 2.0,
        ..FaultPlan::none()
    })
    .unwrap();
    for _ in 0..3 {
        r.capture(&white(), 0.01, 10.0).unwrap();
    }
    let t0 = r.clock().now();
    let e = r.capture(&white(), 0.01, 10.0).unwrap_err();
    assert!(matches!(e, RigError::Disconnected { after: 3, .. }), "{e}");
    assert_eq!(r.clock().now() - t0, Duration::from_secs(2));
    assert!(!r.is_connected());
    assert!(matches!(
        r.capture(&white(), 0.01, 10.0),
        Err(RigError::Disconnected { .. })
    ));
    r.reconnect();
    assert!(r.capture(&white(), 0.01, 10.0).is_ok());
    assert!(r.capture(&white(), 0.01, 10.0).is_ok());
}

#[test]
fn corrupt_missing_and_slow_buffers() {
    let r = small();
    r.set_faults(FaultPlan {
        corrupt: FrameSelect::at([1]),
        missing: FrameSelect::at([2]),
        slow: FrameSelect::at([3, 4]),
        slow_delay_s: 0.7,
        ..FaultPlan::none()
    })
    .unwrap();
    let ok = r.capture(&white(), 0.01, 1.0).unwrap();
    assert_eq!(ok.status, BufferStatus::Complete);
    let bad = r.capture(&white(), 0.01, 1.0).unwrap();
    assert_eq!(bad.status, BufferStatus::MissingPackets);
    let zero_rows = bad
        .pixels
        .chunks(bad.width)
        .filter(|row| row.iter().all(|&v| v == 0))
        .count();
    assert!(zero_rows >= 1);
    assert!(ok.pixels.iter().all(|&v| v > 0));
    let t0 = r.clock().now();
    let e = r.capture(&white(), 0.01, 1.0).unwrap_err();
    assert!(matches!(e, RigError::Timeout { .. }), "{e}");
    assert_eq!(r.clock().now() - t0, Duration::from_secs(1));
    // Slow but inside the timeout: delivered late.
    let t0 = r.clock().now();
    let slow = r.capture(&white(), 0.01, 1.0).unwrap();
    assert_eq!(slow.status, BufferStatus::Complete);
    assert_eq!(
        r.clock().now() - t0,
        Duration::from_secs_f64(0.01 + 0.02 + 0.7)
    );
    // Slow past a short timeout: a timeout.
    assert!(matches!(
        r.capture(&white(), 0.01, 0.5),
        Err(RigError::Timeout { .. })
    ));
    let next = r.capture(&white(), 0.01, 1.0).unwrap();
    // Frame ids count every trigger, failed or not.
    assert_eq!(next.frame_id, ok.frame_id + 5);
}

#[test]
fn a_retry_after_corruption_gets_the_fault_free_noise() {
    let faulty = small();
    faulty
        .set_faults(FaultPlan {
            corrupt: FrameSelect::at([0]),
            ..FaultPlan::none()
        })
        .unwrap();
    assert_eq!(
        faulty.capture(&stripes(1), 0.01, 1.0).unwrap().status,
        BufferStatus::MissingPackets
    );
    let retried = faulty.capture(&stripes(1), 0.01, 1.0).unwrap();
    let clean = small().capture(&stripes(1), 0.01, 1.0).unwrap();
    assert_eq!(retried.pixels, clean.pixels);
}

#[test]
fn random_faults_replay_with_their_seed() {
    let plan = FaultPlan {
        seed: 9,
        corrupt: FrameSelect {
            probability: 0.3,
            ..Default::default()
        },
        ..FaultPlan::none()
    };
    let run = || {
        let r = small();
        r.set_faults(plan.clone()).unwrap();
        (0..30)
            .map(|_| r.capture(&white(), 1e-3, 1.0).unwrap().status)
            .collect::<Vec<_>>()
    };
    let a = run();
    assert_eq!(a, run());
    let bad = a
        .iter()
        .filter(|s| **s == BufferStatus::MissingPackets)
        .count();
    assert!((3..=18).contains(&bad), "{bad}");
}

#[test]
fn projector_view_errors_and_sizes() {
    let r = small();
    let gone = || Err::<GreyRaster, String>("X server went away".into());
    let e = r.capture(&gone, 0.01, 1.0).unwrap_err();
    assert!(e.to_string().contains("X server went away"), "{e}");
    let e = r
        .capture(&GreyRaster::filled(100, 100, 0), 0.01, 1.0)
        .unwrap_err();
    assert!(
        matches!(
            e,
            RigError::ProjectorSize {
                got_w: 100,
                want_w: PW,
                ..
            }
        ),
        "{e}"
    );
}

#[test]
fn bad_fault_plans_are_refused() {
    let r = small();
    let e = r
        .set_faults(FaultPlan {
            missing: FrameSelect {
                probability: 1.5,
                ..Default::default()
            },
            ..FaultPlan::none()
        })
        .unwrap_err();
    assert!(e.to_string().contains("faults.missing.probability"), "{e}");
}
