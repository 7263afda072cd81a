//! The Aravis backend against real GigE Vision traffic: Aravis's fake
//! camera process (`arv-fake-gv-camera-0.8`, package `aravis-tools`) on
//! 127.0.0.1, started and killed by PID, plus the in-process Fake interface.
//!
//! The fake camera is for protocol behaviour only (features, triggers,
//! buffers, faults): it ignores exposure photometrically and ticks at 25 Hz.
//!
//! Only one fake GigE camera can serve 127.0.0.1: each binds UDP port 3956
//! there and a second one silently loses the control channel to the first.
//! The tests (threads of this binary, and any other process following the
//! same convention) therefore take an exclusive `flock` on
//! `$TMPDIR/scatterscan-arv-fake-gv-127.0.0.1.lock` for the camera's
//! lifetime.

use std::fs::{File, OpenOptions};
use std::io::Read;
use std::os::fd::AsRawFd;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use scatterscan::camera::aravis::{AravisBackend, AravisCamera, AravisOptions, GainRawScale};
use scatterscan::camera::{
    Camera, CameraBackend, CameraError, CameraSettings, FrameStatus, PixelFormat,
};
use scatterscan::image::Rect;

const FAKE_BIN: &str = "arv-fake-gv-camera-0.8";
const GVCP_PORT: u16 = 3956;
/// Generous for a loaded 2-core machine; discovery itself takes ~1 s.
const DISCOVERY_TIMEOUT: Duration = Duration::from_secs(40);
const LOCK_TIMEOUT: Duration = Duration::from_secs(600);

static NEXT: AtomicU32 = AtomicU32::new(0);

/// A serial no other test, and no other run, uses (GigE serials are at most
/// 16 characters).
fn unique_serial(tag: &str) -> String {
    let n = NEXT.fetch_add(1, Ordering::SeqCst);
    format!("S{}{n}{tag}", std::process::id() % 100_000)
}

/// Holds the `flock` until dropped (closing the file releases it).
struct LoopbackLock {
    _file: File,
}

impl LoopbackLock {
    fn acquire() -> LoopbackLock {
        let path = std::env::temp_dir().join("scatterscan-arv-fake-gv-127.0.0.1.lock");
        let file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .unwrap_or_else(|e| panic!("cannot open lock file {}: {e}", path.display()));
        let start = Instant::now();
        // SAFETY: flock on a descriptor we own; released when `file` closes.
        while unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            assert!(
                start.elapsed() < LOCK_TIMEOUT,
                "{} still locked after {LOCK_TIMEOUT:?}: another fake GigE camera test is stuck",
                path.display()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        LoopbackLock { _file: file }
    }
}

/// `arv-fake-gv-camera-0.8` as a child process, killed (by PID) on drop,
/// including when a test panics.
struct FakeGv {
    child: Child,
    serial: String,
    id: String,
    _lock: LoopbackLock,
}

impl FakeGv {
    fn start(tag: &str) -> FakeGv {
        let lock = LoopbackLock::acquire();
        // Under the lock the port must be free; if it is not, a fake camera
        // outside this convention is running and would answer for ours.
        if let Err(e) = std::net::UdpSocket::bind(("127.0.0.1", GVCP_PORT)) {
            panic!(
                "UDP 127.0.0.1:{GVCP_PORT} is taken ({e}): another GigE Vision (fake) camera \
                 is serving loopback; stop it (e.g. `pkill -f {FAKE_BIN}` if it is yours)"
            );
        }
        let serial = unique_serial(tag);
        let mut fake = FakeGv {
            child: Self::spawn(&serial),
            id: format!("Aravis-Fake-{serial}"),
            serial,
            _lock: lock,
        };
        fake.wait_discoverable();
        fake
    }

    fn spawn(serial: &str) -> Child {
        Command::new(FAKE_BIN)
            .args(["-i", "127.0.0.1", "-s", serial])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| {
                panic!("cannot start {FAKE_BIN} (Debian package aravis-tools): {e}")
            })
    }

    /// Kill the camera process (it drops off the network).
    fn kill_process(&mut self) {
        FakeGv::kill(self.pid());
        let _ = self.child.wait();
    }

    /// Power the camera back on: a new process with the same serial, still
    /// under this camera's lock.
    fn restart(&mut self) {
        self.kill_process();
        self.child = Self::spawn(&self.serial);
        self.wait_discoverable();
    }

    fn pid(&self) -> i32 {
        self.child.id() as i32
    }

    fn wait_discoverable(&mut self) {
        let start = Instant::now();
        let backend = AravisBackend::new();
        loop {
            if let Ok(Some(status)) = self.child.try_wait() {
                let mut err = String::new();
                if let Some(mut s) = self.child.stderr.take() {
                    let _ = s.read_to_string(&mut err);
                }
                panic!("{FAKE_BIN} exited early ({status}): {err}");
            }
            let listed = backend
                .enumerate()
                .expect("enumerate")
                .iter()
                .any(|l| l.id == self.id && l.serial == self.serial);
            if listed {
                return;
            }
            assert!(
                start.elapsed() < DISCOVERY_TIMEOUT,
                "{} not discovered within {DISCOVERY_TIMEOUT:?}",
                self.id
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    /// Open and prove the control channel reaches this process's camera.
    fn open(&self, backend: &AravisBackend) -> AravisCamera {
        let cam = backend
            .open_camera(&self.id)
            .unwrap_or_else(|e| panic!("open {}: {e}", self.id));
        assert_eq!(cam.feature_value("DeviceID").unwrap(), self.serial);
        cam
    }

    fn kill(pid: i32) {
        // SAFETY: plain kill(2); the PID is our unreaped child, so it cannot
        // have been reused by another process.
        unsafe { libc::kill(pid, libc::SIGKILL) };
    }
}

impl Drop for FakeGv {
    fn drop(&mut self) {
        self.kill_process();
    }
}

/// Frames from `from` to `to`, counting GigE Vision 1.x block ids, which
/// wrap from 65535 to 1 (the fake camera starts near 65400, so every run
/// crosses the wrap).
fn frames_between(from: u64, to: u64) -> u64 {
    if to >= from {
        to - from
    } else {
        to + 65535 - from
    }
}

fn settings(format: PixelFormat, roi: Rect) -> CameraSettings {
    CameraSettings {
        roi: Some(roi),
        binning: 1,
        pixel_format: format,
        gain: 1.0,
        black_level: None,
    }
}

#[test]
fn open_describe_configure_and_capture_mono8_and_mono16() {
    let fake = FakeGv::start("C");
    let backend = AravisBackend::new();
    let mut cam = fake.open(&backend);

    let info = cam.info().clone();
    assert_eq!(info.id, fake.id);
    assert_eq!(info.serial, fake.serial);
    assert_eq!(
        (info.vendor.as_str(), info.model.as_str()),
        ("Aravis", "Fake")
    );
    assert_eq!((info.sensor_width, info.sensor_height), (2048, 2048));
    assert!(info.pixel_formats.contains(&PixelFormat::Mono { bits: 8 }));
    assert!(info.pixel_formats.contains(&PixelFormat::Mono { bits: 16 }));
    // ExposureTimeAbs 10 µs ..= 10 s on the fake.
    assert!((info.exposure_range.0 - 10e-6).abs() < 1e-12, "{info:?}");
    assert!((info.exposure_range.1 - 10.0).abs() < 1e-9, "{info:?}");
    // GainRaw without a known scale: only unity.
    assert_eq!(info.gain_range, (1.0, 1.0));
    assert_eq!(cam.feature_value("TriggerMode").unwrap(), "On");
    assert_eq!(cam.feature_value("TriggerSource").unwrap(), "Software");

    let roi = Rect::new(16, 8, 64, 48);
    let mut last_id = None;
    for (format, exposures) in [
        (PixelFormat::Mono { bits: 8 }, [0.001, 0.005, 0.02]),
        (PixelFormat::Mono { bits: 16 }, [0.002, 0.0125, 0.04]),
    ] {
        cam.configure(&settings(format, roi)).unwrap();
        assert_eq!(cam.feature_value("Width").unwrap(), "64");
        assert_eq!(cam.feature_value("Height").unwrap(), "48");
        assert_eq!(cam.feature_value("OffsetX").unwrap(), "16");
        let mut ids = Vec::new();
        for exposure in exposures {
            let frame = cam.capture(exposure).unwrap();
            assert_eq!((frame.width, frame.height), (64, 48));
            assert_eq!(frame.pixels.len(), 64 * 48);
            assert_eq!(frame.format, format);
            assert!(frame.pixels.iter().all(|&p| p <= format.max_value()));
            assert_eq!(frame.meta.exposure_requested_s, exposure);
            // Read back from the device, in µs.
            let device_us: f64 = cam
                .feature_value("ExposureTimeAbs")
                .unwrap()
                .parse()
                .unwrap();
            assert!((device_us - exposure * 1e6).abs() < 0.5, "{device_us} µs");
            assert!((frame.meta.exposure_s - device_us * 1e-6).abs() < 1e-12);
            assert_eq!(frame.meta.gain, 1.0);
            assert!(frame.meta.device_timestamp_ns > 0);
            ids.push(frame.meta.frame_id);
        }
        // One trigger, one frame; a retried trigger (bounded at 3) may use up
        // an id.
        assert!(
            ids.windows(2)
                .all(|w| (1..=3).contains(&frames_between(w[0], w[1]))),
            "frame ids {ids:?}"
        );
        // The fake keeps counting across stream restarts.
        if let Some(last) = last_id {
            let n = frames_between(last, ids[0]);
            assert!((1..=3).contains(&n), "frame ids {ids:?} after {last}");
        }
        last_id = Some(ids[2]);
    }
    // The ramp pattern in Mono16 spans more than one byte: proves the
    // samples are decoded as 16-bit words, not bytes.
    let frame = cam.capture(0.04).unwrap();
    assert!(
        frame.pixels.iter().any(|&p| p > 255),
        "Mono16 max {:?}",
        frame.pixels.iter().max()
    );

    // Registers persist in the fake between connections; opening by serial
    // finds the same camera and `prepare` re-applies the trigger setup.
    drop(cam);
    let cam = backend.open_camera(&fake.serial).unwrap();
    assert_eq!(cam.info().id, fake.id);
    assert_eq!(cam.feature_value("PixelFormat").unwrap(), "Mono16");
}

#[test]
fn values_outside_the_device_range_are_refused_clearly() {
    let fake = FakeGv::start("R");
    let roi = Rect::new(0, 0, 32, 32);
    let mono8 = PixelFormat::Mono { bits: 8 };

    let backend = AravisBackend::new();
    let mut cam = fake.open(&backend);
    cam.configure(&settings(mono8, roi)).unwrap();

    let err = cam.capture(20.0).unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(
            err,
            CameraError::OutOfRange {
                what: "exposure",
                ..
            }
        ),
        "{msg}"
    );
    assert!(
        msg.contains("20 s") && msg.contains("10 s") && msg.contains("ExposureTimeAbs"),
        "{msg}"
    );

    let err = cam
        .configure(&CameraSettings {
            gain: 2.0,
            ..settings(mono8, roi)
        })
        .unwrap_err();
    assert!(
        matches!(err, CameraError::OutOfRange { what: "gain", .. }),
        "{err}"
    );
    assert!(err.to_string().contains("GainRaw"), "{err}");

    let err = cam
        .configure(&settings(mono8, Rect::new(2040, 0, 16, 16)))
        .unwrap_err();
    assert!(
        matches!(err, CameraError::OutOfRange { what: "roi", .. }),
        "{err}"
    );
    assert!(err.to_string().contains("16x16+2040+0"), "{err}");

    let err = cam
        .configure(&settings(PixelFormat::Mono { bits: 12 }, roi))
        .unwrap_err();
    assert!(
        matches!(err, CameraError::UnsupportedFormat { .. }),
        "{err}"
    );
    assert!(
        err.to_string().contains("Mono16"),
        "lists offered formats: {err}"
    );

    let err = cam
        .configure(&CameraSettings {
            black_level: Some(10.0),
            ..settings(mono8, roi)
        })
        .unwrap_err();
    assert!(err.to_string().contains("BlackLevel"), "{err}");

    let err = cam
        .configure(&CameraSettings {
            binning: 32,
            ..settings(mono8, roi)
        })
        .unwrap_err();
    assert!(
        matches!(
            err,
            CameraError::OutOfRange {
                what: "binning",
                ..
            }
        ),
        "{err}"
    );
    drop(cam);

    // With a declared GainRaw scale (1 dB per step on this fake, unity at
    // raw 0), linear gains map to raw steps and back.
    let scaled = AravisBackend::new().with_options(AravisOptions {
        gain_raw_scale: GainRawScale::DbPerStep {
            db_per_step: 1.0,
            raw_at_unity: 0,
        },
        ..AravisOptions::default()
    });
    let mut cam = fake.open(&scaled);
    let (lo, hi) = cam.info().gain_range;
    assert!(
        (lo - 1.0).abs() < 1e-12 && (hi - 10f64.powf(0.5)).abs() < 1e-9,
        "{lo}..{hi}"
    );
    let gain = 10f64.powf(3.0 / 20.0);
    cam.configure(&CameraSettings {
        gain,
        ..settings(mono8, roi)
    })
    .unwrap();
    assert_eq!(cam.feature_value("GainRaw").unwrap(), "3");
    let frame = cam.capture(0.01).unwrap();
    assert!((frame.meta.gain - gain).abs() < 1e-9, "{}", frame.meta.gain);
    let err = cam
        .configure(&CameraSettings {
            gain: 4.0,
            ..settings(mono8, roi)
        })
        .unwrap_err();
    assert!(
        matches!(err, CameraError::OutOfRange { what: "gain", .. }),
        "{err}"
    );
}

#[test]
fn stale_frames_are_never_returned() {
    let fake = FakeGv::start("S");
    let roi = Rect::new(0, 0, 64, 64);
    let backend = AravisBackend::new().with_options(AravisOptions {
        dummy_frames_after_exposure_change: 2,
        ..AravisOptions::default()
    });
    let mut cam = fake.open(&backend);
    cam.configure(&settings(PixelFormat::Mono { bits: 8 }, roi))
        .unwrap();

    let a = cam.capture(0.01).unwrap().meta.frame_id;
    // Same exposure: no dummy frames, the next trigger's frame.
    let b = cam.capture(0.01).unwrap();
    let n = frames_between(a, b.meta.frame_id);
    assert!((1..=3).contains(&n), "{} after {a}", b.meta.frame_id);
    // Exposure change: two dummy frames are triggered and dropped first.
    let c = cam.capture(0.02).unwrap().meta.frame_id;
    let n = frames_between(b.meta.frame_id, c);
    assert!((3..=9).contains(&n), "{c} after {}", b.meta.frame_id);

    // Let the camera free-run so the stream queue fills with frames exposed
    // before the next capture starts, then re-arm the trigger.
    cam.set_feature_value("TriggerMode", "Off").unwrap();
    std::thread::sleep(Duration::from_millis(600));
    cam.set_feature_value("TriggerMode", "On").unwrap();
    std::thread::sleep(Duration::from_millis(200));
    let started = chrono::Utc::now();
    let d = cam.capture(0.02).unwrap();
    assert!(
        d.meta.host_time >= started,
        "frame arrived {} before the capture began {started}",
        d.meta.host_time
    );
    // About 15 free-run frames went by: the returned one is newer than all
    // queued ones, not the first free-run frame after `c`.
    let n = frames_between(c, d.meta.frame_id);
    assert!((6..1000).contains(&n), "{} after {c}", d.meta.frame_id);
}

#[test]
fn killing_the_camera_mid_capture_is_a_clean_error() {
    let fake = FakeGv::start("K");
    let pid = fake.pid();
    let mut cam = fake.open(&AravisBackend::new());
    cam.configure(&settings(
        PixelFormat::Mono { bits: 8 },
        Rect::new(0, 0, 128, 128),
    ))
    .unwrap();
    cam.capture(0.005).unwrap();

    // Capture in a loop on the camera's own thread while the fake is killed;
    // the bounded `recv_timeout` turns a hang into a failure.
    let (tx, rx) = mpsc::channel();
    let worker = std::thread::spawn(move || {
        let mut ok = 0u32;
        let err = loop {
            match cam.capture(0.005) {
                Ok(_) => ok += 1,
                Err(e) => break e,
            }
        };
        let failed_at = Instant::now();
        let again = Instant::now();
        let second = cam.capture(0.005).unwrap_err();
        let second_took = again.elapsed();
        let dropped = Instant::now();
        drop(cam);
        let _ = tx.send((err, failed_at, ok, second, second_took, dropped.elapsed()));
    });
    std::thread::sleep(Duration::from_millis(500));
    let killed_at = Instant::now();
    FakeGv::kill(pid);

    let (err, failed_at, ok, second, second_took, drop_took) = rx
        .recv_timeout(Duration::from_secs(40))
        .expect("capture hung after the camera was killed");
    worker.join().unwrap();
    let latency = failed_at.saturating_duration_since(killed_at);
    eprintln!(
        "disconnect reported {latency:?} after the kill ({ok} frames before), \
         next capture {second_took:?}, drop {drop_took:?}: {err}"
    );
    assert!(ok > 0, "captures before the kill succeeded");
    assert!(
        matches!(err, CameraError::Disconnected { .. }),
        "expected Disconnected, got {err}"
    );
    assert!(
        latency < Duration::from_secs(10),
        "error {latency:?} after the kill"
    );
    assert!(
        matches!(second, CameraError::Disconnected { .. }),
        "{second}"
    );
    assert!(second_took < Duration::from_secs(1), "{second_took:?}");
    assert!(drop_took < Duration::from_secs(1), "{drop_took:?}");
    drop(fake);
}

#[test]
fn unknown_id_is_not_found_quickly() {
    let id = format!("Aravis-Fake-NOSUCH{}", std::process::id());
    let start = Instant::now();
    let err = AravisBackend::new()
        .open(&id)
        .err()
        .expect("opened a camera that does not exist");
    let took = start.elapsed();
    assert!(
        matches!(&err, CameraError::NotFound(x) if *x == id),
        "{err}"
    );
    let msg = err.to_string();
    assert!(
        msg.contains(&id) && msg.contains("scatterscan cameras"),
        "{msg}"
    );
    assert!(took < Duration::from_secs(10), "{took:?}");
}

#[test]
fn in_process_fake_interface() {
    let backend = AravisBackend::with_fake_interface();
    let listing = backend.enumerate().unwrap();
    assert!(listing.iter().any(|l| l.id == "Fake_1"), "{listing:?}");

    let mut cam = backend.open_camera("Fake_1").unwrap();
    assert_eq!(cam.info().backend, "aravis");
    cam.configure(&settings(
        PixelFormat::Mono { bits: 8 },
        Rect::new(0, 0, 48, 32),
    ))
    .unwrap();
    let mut ids = Vec::new();
    for exposure in [0.001, 0.003, 0.003] {
        let frame = cam.capture(exposure).unwrap();
        assert_eq!(
            (frame.width, frame.height, frame.pixels.len()),
            (48, 32, 48 * 32)
        );
        assert!((frame.meta.exposure_s - exposure).abs() < 1e-6);
        assert!(matches!(
            frame.meta.status,
            FrameStatus::Ok | FrameStatus::Retried { .. }
        ));
        ids.push(frame.meta.frame_id);
    }
    assert!(
        ids.windows(2)
            .all(|w| (1..=3).contains(&frames_between(w[0], w[1]))),
        "{ids:?}"
    );
}

/// `scatterscan cameras --json`, the binary a lab runs, finds the fake GigE
/// camera through Aravis beside the simulated one, and names the backends.
#[test]
fn cameras_command_lists_the_fake_gige_camera() {
    let fake = FakeGv::start("cli");
    let out = Command::new(env!("CARGO_BIN_EXE_scatterscan"))
        .args(["cameras", "--json"])
        .output()
        .expect("run scatterscan cameras");
    assert!(out.status.success(), "{out:?}");
    let report: serde_json::Value =
        serde_json::from_slice(&out.stdout).expect("cameras --json prints JSON");
    let cameras = report["cameras"].as_array().expect("a cameras list");
    let ours = cameras
        .iter()
        .find(|c| c["id"] == fake.id.as_str())
        .unwrap_or_else(|| panic!("{} not listed: {report}", fake.id));
    assert_eq!(ours["backend"], "aravis", "{ours}");
    assert_eq!(ours["serial"], fake.serial.as_str(), "{ours}");
    assert!(
        cameras.iter().any(|c| c["backend"] == "sim"),
        "the simulated camera is always listed: {report}"
    );
    assert!(
        report["not_compiled"]
            .as_array()
            .is_some_and(|v| v.is_empty()),
        "this build has every backend: {report}"
    );
}

/// The fake camera's process killed mid-capture under the service: the
/// capture fails within 10 s naming the frame and the lost camera, every
/// frame taken so far is intact, and once the camera is back
/// `POST /v1/scans/{id}/resume` reopens it and takes only what is missing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn camera_killed_mid_scan_fails_it_and_resume_completes_it() {
    use crate::service_support::{assert_resumes_after, final_status, Server};
    use scatterscan::session::{Session, Status};

    let mut fake = FakeGv::start("svc");
    let server = Server::start(&format!(
        r#"
[capture]
default_roi_size = 64
# The ROI alone (no margin): frames of 64x64.
margin_mm = 0.0
exposures_s = [0.001, 0.002]
settle_s = 0.0
# The camera protocol is tested, not the exposures: the fixed bracket.
bracket = "fixed"

[camera]
backend = "aravis"
id = "{}"
bits = 8
"#,
        fake.id
    ));
    let (s, job) = server.post("/v1/references", "{}").await;
    assert_eq!(s, 202, "{job}");
    let id = job["id"].as_str().unwrap().to_string();
    let mut killed_at = None;
    let mut done_at_kill = 0;
    let events = server
        .follow(&id, |e, v| {
            if e == "frame" && killed_at.is_none() && v["frames_done"].as_u64() >= Some(20) {
                done_at_kill = v["frames_done"].as_u64().unwrap();
                FakeGv::kill(fake.pid());
                killed_at = Some(Instant::now());
            }
            true
        })
        .await;
    let latency = killed_at.expect("the camera was killed").elapsed();
    eprintln!("capture failed {latency:?} after the camera process was killed");
    let end = final_status(&events);
    assert_eq!(end["state"], "failed", "{end}");
    assert!(
        latency < Duration::from_secs(10),
        "failed {latency:?} after the kill"
    );
    let error = end["error"].as_str().unwrap();
    assert!(
        error.contains("exposure") && error.contains(&fake.id),
        "{error}"
    );

    let dir = server.state_dir().join(&id);
    let session = Session::open(&dir).unwrap();
    assert!(matches!(session.status(), Status::Failed { .. }));
    let taken = session.journal().len();
    assert!(
        taken as u64 >= done_at_kill,
        "{taken} recorded, {done_at_kill} reported before the kill"
    );
    for r in session.journal() {
        assert_eq!(session.read_raw_frame(r).unwrap().pixels.len(), 64 * 64);
    }

    fake.restart();
    let (s, job) = server.post(&format!("/v1/scans/{id}/resume"), "{}").await;
    assert_eq!(s, 202, "{job}");
    let events = server.follow(&id, |_, _| true).await;
    let end = final_status(&events);
    assert_eq!(end["state"], "completed", "{end}");
    assert_resumes_after(&events, taken as u64, 161 * 2);
    let session = Session::open(&dir).unwrap();
    assert_eq!(session.status(), &Status::Completed);
    assert_eq!(
        session.journal().len(),
        161 * 2,
        "dark, 32 estimation patterns, 128 products"
    );
    assert_eq!(session.manifest().runs.len(), 2);
}
