//! A V4L2 camera, live. Runs only where a capable `/dev/video*` node exists
//! (a lab machine with a UVC camera); elsewhere it reports why it skipped.
//! CI machines have no V4L2 devices and no kernel media support, so the
//! V4L2 code is covered there only by the unit tests (`cargo test --features
//! v4l --lib v4l2`). Under CI (`CI` set) every skip fails but one: no camera
//! on a machine that declares it has none (`SCATTERSCAN_NO_V4L2_CAMERA`, as
//! `.ci/run` does); a build without `--features v4l` fails there too.

use std::io::Write;

/// Written straight to stderr, not through `eprintln!`: the test harness
/// captures `eprintln!` output of passing tests, and a skip must be seen.
fn say(msg: &str) {
    let _ = writeln!(std::io::stderr(), "v4l2_live: {msg}");
}

/// Set where the machine is known to have no V4L2 camera (`.ci/run` on the
/// CI machines, which have no kernel media support): there, and only there,
/// a missing camera is not a failure under CI.
#[cfg(feature = "v4l")]
const NO_CAMERA_ENV: &str = "SCATTERSCAN_NO_V4L2_CAMERA";

/// No camera to test with: a skip where the machine says it has none
/// ([`NO_CAMERA_ENV`]) or outside CI, a failure under CI otherwise.
#[cfg(feature = "v4l")]
fn no_camera(why: &str) {
    if std::env::var_os(NO_CAMERA_ENV).is_some() {
        say(&format!("SKIPPED: {why} ({NO_CAMERA_ENV} is set)"));
    } else {
        crate::skip_support::skip(
            "the live V4L2 camera",
            &format!("{why}; set {NO_CAMERA_ENV}=1 where the machine has none by design"),
        );
        say(&format!("SKIPPED: {why}"));
    }
}

/// A camera this test cannot drive: a skip outside CI, a failure under it.
#[cfg(feature = "v4l")]
fn unusable(why: &str) {
    crate::skip_support::skip("the live V4L2 camera", why);
    say(&format!("SKIPPED: {why}"));
}

#[cfg(not(feature = "v4l"))]
#[test]
fn live_v4l2_camera() {
    // Under CI the V4L2 backend must have been built: a build without it
    // tests none of it.
    crate::skip_support::skip(
        "the live V4L2 camera",
        "built without `--features v4l` (needs libclang1-14 to build)",
    );
    say("SKIPPED: built without `--features v4l` (needs libclang1-14 to build)");
}

#[cfg(feature = "v4l")]
#[test]
fn live_v4l2_camera() {
    use scatterscan::camera::v4l2::V4l2Backend;
    use scatterscan::camera::{Camera, CameraSettings, PixelFormat};

    let backend = V4l2Backend::new();
    let probes = backend.probe();
    if probes.is_empty() {
        no_camera("no /dev/video* nodes on this machine (no camera or no kernel media support)");
        return;
    }
    for p in &probes {
        match &p.result {
            Ok(l) => say(&format!("{}: {} ({})", p.path.display(), l.model, l.vendor)),
            Err(why) => say(&format!("{}: not usable: {why}", p.path.display())),
        }
    }
    let Some(listing) = probes.iter().find_map(|p| p.result.as_ref().ok()) else {
        no_camera("/dev/video* nodes exist but none is a streaming capture camera");
        return;
    };
    let mut cam = backend.open_camera(&listing.id).expect("open");
    let info = cam.info().clone();
    say(&format!("using {info:?}"));
    let Some(&format) = [
        PixelFormat::Mono { bits: 16 },
        PixelFormat::Mono { bits: 8 },
    ]
    .iter()
    .find(|f| info.pixel_formats.contains(f)) else {
        unusable(&format!(
            "{} offers no GREY/Y16/YUYV format ({:?})",
            info.id, info.pixel_formats
        ));
        return;
    };
    let (lo, hi) = info.exposure_range;
    if hi <= 0.0 {
        unusable(&format!("{} has no exposure_absolute control", info.id));
        return;
    }
    cam.configure(&CameraSettings {
        roi: None,
        binning: 1,
        pixel_format: format,
        gain: 1.0,
        black_level: None,
    })
    .expect("configure");

    // Two exposures inside the range, at least 100 µs apart.
    let e1 = (lo * 2.0).max(0.002).min(hi);
    let e2 = (e1 * 4.0).min(hi);
    let mut last = None;
    for exposure in [e1, e2, e2, e1] {
        let frame = cam.capture(exposure).expect("capture");
        assert_eq!(frame.pixels.len(), frame.width * frame.height);
        assert_eq!(
            (frame.width, frame.height),
            (info.sensor_width, info.sensor_height)
        );
        assert!(frame.pixels.iter().all(|&p| p <= frame.format.max_value()));
        // Read back in 100 µs units.
        assert!(
            (frame.meta.exposure_s - exposure).abs() <= 50e-6 + 1e-9,
            "asked {exposure} s, device reports {} s",
            frame.meta.exposure_s
        );
        if let Some(prev) = last {
            assert!(
                frame.meta.frame_id > prev,
                "sequence {} after {prev}",
                frame.meta.frame_id
            );
        }
        last = Some(frame.meta.frame_id);
        say(&format!(
            "frame {} at {exposure} s: mean {:.1}",
            frame.meta.frame_id,
            frame.pixels.iter().map(|&p| f64::from(p)).sum::<f64>() / frame.pixels.len() as f64
        ));
    }
}
