//! Interrupted captures and `POST /v1/scans/{id}/resume`: a scan stopped by
//! a lost camera, SIGKILL (again and again), SIGTERM or a full disk keeps
//! every frame it took, says why it stopped, and resumed on the same
//! simulated rig ends with exactly the result of a scan that was never
//! interrupted.

use crate::skip_support;

use crate::service_support::{assert_resumes_after, final_status, Server};
use scatterscan::engine::process;
use scatterscan::session::{Session, Status};
use serde_json::Value;
use std::path::Path;
use std::time::{Duration, Instant};

/// Frames of a reference capture (dark + 32 estimation patterns + 128
/// products) and of a material scan (dark + 128) with a 2-exposure bracket.
const REFERENCE_FRAMES: u64 = 161 * 2;
const SCAN_FRAMES: u64 = 129 * 2;

fn config(clock: &str, exposures: &str, extra: &str) -> String {
    format!(
        r#"
[capture]
default_roi_size = 32
# The ROI alone (no margin): the quickest rig, frames of 32x32.
margin_mm = 0.0
exposures_s = {exposures}
settle_s = 0.0
# Frame counts below are the fixed bracket's (the adaptive default is
# tests/service/exposures.rs's and the console's).
bracket = "fixed"

[estimator]
gaussians = 2
max_outer_iterations = 3

[sim]
clock = "{clock}"
seed = 7
{extra}
"#
    )
}

const VIRTUAL: &str = "[0.16, 3.0]";

async fn completed(server: &Server, path: &str, body: &str) -> String {
    let (s, job) = server.post(path, body).await;
    assert_eq!(s, 202, "{path}: {job}");
    let id = job["id"].as_str().unwrap().to_string();
    let events = server.follow(&id, |_, _| true).await;
    assert_eq!(
        final_status(&events)["state"],
        "completed",
        "{id}: {events:?}"
    );
    id
}

async fn resume(server: &Server, id: &str) -> Vec<(String, Value)> {
    let (s, job) = server.post(&format!("/v1/scans/{id}/resume"), "{}").await;
    assert_eq!(s, 202, "resume {id}: {job}");
    assert_eq!(job["id"], id);
    server.follow(id, |_, _| true).await
}

/// Every frame the journal lists reads back whole, every HDR, separated and
/// result image decodes, and no temporary file is left beside them.
fn assert_consistent(dir: &Path) -> Session {
    let s = Session::open(dir).unwrap_or_else(|e| panic!("{} opens: {e}", dir.display()));
    for r in s.journal() {
        let f = s
            .read_raw_frame(r)
            .unwrap_or_else(|e| panic!("frame {} of {}: {e}", r.seq, dir.display()));
        assert_eq!(f.pixels.len(), 32 * 32);
    }
    for name in s.files().expect("file list") {
        if name.ends_with(".exr") && !name.starts_with("raw/") {
            s.read_planes(&name)
                .unwrap_or_else(|e| panic!("{name} of {}: {e}", dir.display()));
        }
    }
    s
}

/// Every plane of a session's image `name`, as bits.
type Planes = Vec<(String, Vec<u32>)>;

/// What a scan holds, bit for bit: its HDR and separated images by name,
/// and its estimate's weights and summary channels where it has one.
struct Results {
    id: String,
    images: Vec<(String, Planes)>,
    estimate: Option<(Planes, Value)>,
}

impl Results {
    fn of(s: &Session) -> Results {
        let mut names: Vec<String> = s
            .files()
            .unwrap()
            .into_iter()
            .filter(|n| n.starts_with("hdr/") || n.starts_with("separated/"))
            .collect();
        names.sort();
        let images = names
            .into_iter()
            .map(|n| (n.clone(), bits(s, &n)))
            .collect();
        let estimate = s
            .file_path(process::WEIGHTS_FILE)
            .is_ok_and(|p| p.exists())
            .then(|| {
                let summary: Value = s.read_json(process::SUMMARY_FILE).unwrap();
                (bits(s, process::WEIGHTS_FILE), summary["channels"].clone())
            });
        Results {
            id: s.id().to_string(),
            images,
            estimate,
        }
    }
}

/// A reference and a material scan, never interrupted, on a fresh simulated
/// rig (`config("virtual", VIRTUAL, "")`): what a resumed scan must
/// reproduce. hw-sim draws each frame's noise from the seed, what the
/// camera sees and how often this rig delivered that before, so a fresh rig
/// with the same seed and history repeats it. Taken once for the tests
/// that compare with it (a reference, a scan and an estimate each time
/// before), on whichever of them asks first; the others wait for it.
async fn uninterrupted() -> &'static Results {
    static ONCE: tokio::sync::OnceCell<Results> = tokio::sync::OnceCell::const_new();
    ONCE.get_or_init(|| async {
        let server = Server::start(&config("virtual", VIRTUAL, ""));
        completed(&server, "/v1/references", "{}").await;
        let a = completed(&server, "/v1/scans", "{}").await;
        let s = Session::open(&server.state_dir().join(&a)).unwrap();
        Results::of(&s)
    })
    .await
}

fn bits(s: &Session, name: &str) -> Planes {
    s.read_planes(name)
        .unwrap_or_else(|e| panic!("{name}: {e}"))
        .channels
        .iter()
        .map(|(n, p)| (n.clone(), p.data.iter().map(|v| v.to_bits()).collect()))
        .collect()
}

/// `b` (resumed) holds exactly what `a` (never interrupted) holds: the same
/// HDR and separated images and the same estimate, bit for bit.
fn assert_same_results(a: &Results, b: &Session) {
    let b = Results::of(b);
    let names = |r: &Results| -> Vec<String> { r.images.iter().map(|(n, _)| n.clone()).collect() };
    assert_eq!(
        a.images.len(),
        128 + 32,
        "HDR and separated images of {}",
        a.id
    );
    assert_eq!(names(a), names(&b));
    for ((n, pa), (_, pb)) in a.images.iter().zip(&b.images) {
        assert!(pa == pb, "{n} differs after the resume");
    }
    if let Some((weights, channels)) = &a.estimate {
        let (resumed_weights, resumed_channels) = b
            .estimate
            .as_ref()
            .expect("the resumed scan has an estimate");
        assert!(
            weights == resumed_weights,
            "the weights differ after the resume"
        );
        assert_eq!(channels, resumed_channels);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn camera_lost_mid_scan_fails_clearly_and_resume_completes_it_identically() {
    let _running = crate::beside_others();
    const TAKEN: u64 = 101;
    let faults = format!(
        "[sim.faults]\nseed = 1\ndisconnect_after = {}\ndisconnect_detect_s = 1.0\nslow_delay_s = 0.5\n",
        REFERENCE_FRAMES + TAKEN
    );
    let server = Server::start(&config("virtual", VIRTUAL, &faults));
    completed(&server, "/v1/references", "{}").await;

    let (s, job) = server.post("/v1/scans", "{}").await;
    assert_eq!(s, 202, "{job}");
    let b = job["id"].as_str().unwrap().to_string();
    let mut last_frame = Instant::now();
    let events = server
        .follow(&b, |e, _| {
            if e == "frame" {
                last_frame = Instant::now();
            }
            true
        })
        .await;
    let detected = last_frame.elapsed();
    let end = final_status(&events);
    assert_eq!(end["state"], "failed", "{end}");
    assert!(
        detected < Duration::from_secs(10),
        "failed {detected:?} after the last frame"
    );
    let error = end["error"].as_str().unwrap();
    assert!(
        error.contains("exposure") && error.contains("disconnected"),
        "the reason names the frame and the cause: {error}"
    );
    assert_eq!(end["progress"]["frames_done"], TAKEN);

    let session = assert_consistent(&server.state_dir().join(&b));
    assert!(matches!(session.status(), Status::Failed { reason } if reason == error));
    assert_eq!(session.journal().len() as u64, TAKEN);

    let events = resume(&server, &b).await;
    let end = final_status(&events);
    assert_eq!(end["state"], "completed", "{end}");
    assert_resumes_after(&events, TAKEN, SCAN_FRAMES);

    let resumed = assert_consistent(&server.state_dir().join(&b));
    assert_eq!(resumed.status(), &Status::Completed);
    assert_eq!(resumed.journal().len() as u64, SCAN_FRAMES);
    let runs = &resumed.manifest().runs;
    assert_eq!(runs.len(), 2, "{runs:?}");
    assert!(matches!(&runs[0].exit, Some(Status::Failed { .. })));
    assert_eq!(runs[1].exit, Some(Status::Completed));
    assert_same_results(uninterrupted().await, &resumed);

    // Nothing left to resume; an unknown id is 404.
    let (s, body) = server.post(&format!("/v1/scans/{b}/resume"), "{}").await;
    assert_eq!(
        (s, body["error"]["code"].as_str()),
        (409, Some("not_resumable"))
    );
    let (s, _) = server.post("/v1/scans/mat-none/resume", "{}").await;
    assert_eq!(s, 404);
}

/// `config`'s quick rig with captures metered and given their exposures
/// from the default ladder (`capture.bracket = "adaptive"`); the reference
/// is asked for with its 2-exposure bracket ([`FIXED`]).
fn adaptive_config(extra: &str) -> String {
    config("virtual", VIRTUAL, extra).replace("bracket = \"fixed\"", "bracket = \"adaptive\"")
}

/// A reference request with the fixed bracket, its frames counted above.
const FIXED: &str = r#"{"bracket": "fixed"}"#;

/// Lit patterns a material scan meters, one frame each.
const METERING_FRAMES: u64 = 128;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_adaptive_scan_records_its_plan_first_resumes_to_the_same_result_and_replays() {
    let _running = crate::beside_others();
    // Never interrupted, on its own rig with the same seed.
    let (whole, whole_plan) = {
        let server = Server::start(&adaptive_config(""));
        completed(&server, "/v1/references", FIXED).await;
        let a = completed(&server, "/v1/scans", "{}").await;
        let s = Session::open(&server.state_dir().join(&a)).unwrap();
        (Results::of(&s), s.manifest().plan_exposures.clone())
    };
    let whole_plan = whole_plan.expect("an adaptive scan records its exposures");
    let ladder = scatterscan::config::AdaptiveConfig::default()
        .ladder(None)
        .len();
    assert!(
        whole_plan.iter().skip(1).any(|b| b.len() < ladder),
        "the products take subsets of the ladder: {whole_plan:?}"
    );

    // The camera drops off after the metering pass and 60 frames.
    const TAKEN: u64 = 60;
    let faults = format!(
        "[sim.faults]\nseed = 1\ndisconnect_after = {}\ndisconnect_detect_s = 1.0\nslow_delay_s = 0.5\n",
        REFERENCE_FRAMES + METERING_FRAMES + TAKEN
    );
    let server = Server::start(&adaptive_config(&faults));
    completed(&server, "/v1/references", FIXED).await;
    let (s, job) = server.post("/v1/scans", "{}").await;
    assert_eq!(s, 202, "{job}");
    let b = job["id"].as_str().unwrap().to_string();
    let end = final_status(&server.follow(&b, |_, _| true).await).clone();
    assert_eq!(end["state"], "failed", "{end}");
    assert_eq!(end["progress"]["frames_done"], TAKEN);
    let dir = server.state_dir().join(&b);
    let session = assert_consistent(&dir);
    // The plan was in the manifest before the first frame: what the
    // interrupted run recorded is what the uninterrupted one took.
    assert_eq!(
        session.manifest().plan_exposures.as_ref(),
        Some(&whole_plan)
    );
    assert_eq!(session.journal().len() as u64, TAKEN);

    let end = final_status(&resume(&server, &b).await).clone();
    assert_eq!(end["state"], "completed", "{end}");
    let resumed = assert_consistent(&dir);
    let planned: usize = whole_plan.iter().map(Vec::len).sum();
    assert_eq!(resumed.journal().len(), planned);
    for r in resumed.journal() {
        let i = resumed
            .manifest()
            .plan
            .iter()
            .position(|p| *p == r.pattern)
            .unwrap();
        assert!(
            whole_plan[i].contains(&r.exposure_index),
            "{} at exposure {} was not planned",
            r.pattern,
            r.exposure_index
        );
    }
    assert_same_results(&whole, &resumed);

    // A replay merges what the plan took and reproduces it bit for bit.
    let out = tempfile::tempdir().unwrap();
    let config = scatterscan::config::Config::default();
    let replay = scatterscan::engine::replay::Replay::prepare(&dir, out.path(), None, &config, &[])
        .expect("the adaptive session replays");
    // The service runs in its own process: blocking this thread holds up
    // nothing it needs.
    let report = replay.run().expect("replay");
    assert!(report.identical(), "{:?}", report.compared);
    assert!(report.compared.len() >= 128 + 32, "{:?}", report.compared);
}

/// A tiny deterministic generator for the kill delays.
fn next(state: &mut u64) -> u64 {
    *state = state
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    *state >> 33
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killed_again_and_again_the_scan_resumes_to_the_uninterrupted_result() {
    let _running = crate::beside_others();
    let root = tempfile::tempdir().unwrap();
    let cfg = config("virtual", VIRTUAL, "");
    let mut server = Server::start_at(root.path(), "", &cfg);
    completed(&server, "/v1/references", "{}").await;
    let (s, job) = server.post("/v1/scans", "{}").await;
    assert_eq!(s, 202, "{job}");
    let b = job["id"].as_str().unwrap().to_string();
    let dir = server.state_dir().join(&b);

    let mut rng = 0x5eed_u64;
    let mut kills = 0;
    let mut frames_seen = Vec::new();
    loop {
        // Kill at a random point: a random number of frames on while
        // capturing (the processing stage merging and separating beside
        // it), or a random moment after the last frame, while estimating.
        // Counted in frames, not time: the virtual clock captures the
        // whole scan in a few hundred milliseconds on a fast machine, and
        // a kill after a fixed delay then found the scan finished.
        let on_disk = frames_seen.last().copied().unwrap_or(0) as u64;
        let target = (on_disk + 1 + next(&mut rng) % 80).min(SCAN_FRAMES);
        server
            .follow(&b, |e, v| {
                !(e == "frame" && v["frames_done"].as_u64() >= Some(target))
            })
            .await;
        let after_ms = if target == SCAN_FRAMES { 400 } else { 20 };
        tokio::time::sleep(Duration::from_millis(next(&mut rng) % after_ms)).await;
        server.signal(libc::SIGKILL);
        assert!(server.wait_exit(Duration::from_secs(5)).is_some());
        kills += 1;

        let s = assert_consistent(&dir);
        frames_seen.push(s.journal().len());
        server = Server::start_at(root.path(), "", &cfg);
        let s = Session::open(&dir).unwrap();
        match s.status() {
            Status::Interrupted { .. } => {
                let (code, job) = server.post(&format!("/v1/scans/{b}/resume"), "{}").await;
                assert_eq!(code, 202, "resume after kill {kills}: {job}");
            }
            Status::Completed => {
                // Killed while estimating: the capture is complete and
                // resuming has nothing to take; estimate it again.
                let (code, body) = server.post(&format!("/v1/scans/{b}/resume"), "{}").await;
                assert_eq!(
                    (code, body["error"]["code"].as_str()),
                    (409, Some("not_resumable"))
                );
                if s.read_json::<Value>(process::SUMMARY_FILE).is_err() {
                    let (code, job) = server
                        .post(&format!("/v1/sessions/{b}/estimate"), "{}")
                        .await;
                    assert_eq!(code, 202, "{job}");
                    let id = job["id"].as_str().unwrap().to_string();
                    let events = server.follow(&id, |_, _| true).await;
                    assert_eq!(final_status(&events)["state"], "completed");
                }
                break;
            }
            other => panic!("after kill {kills} the session is {other:?}"),
        }
        if kills == 8 {
            let events = server.follow(&b, |_, _| true).await;
            assert_eq!(final_status(&events)["state"], "completed", "{events:?}");
            break;
        }
    }
    eprintln!("{kills} kills; frames on disk after each: {frames_seen:?}");
    assert!(
        frames_seen.windows(2).all(|w| w[0] <= w[1]),
        "frames are never lost between kills: {frames_seen:?}"
    );
    let resumed = assert_consistent(&dir);
    assert_eq!(resumed.status(), &Status::Completed);
    assert_eq!(resumed.journal().len() as u64, SCAN_FRAMES);
    assert!(resumed.manifest().runs.len() > 1, "the scan was resumed");
    assert_same_results(uninterrupted().await, &resumed);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sigterm_mid_capture_finishes_the_frame_marks_interrupted_and_exits_within_5_s() {
    let _running = crate::beside_others();
    let root = tempfile::tempdir().unwrap();
    let cfg = config("realtime", "[0.02, 0.4]", "");
    let mut server = Server::start_at(root.path(), "", &cfg);
    let (s, job) = server.post("/v1/references", "{}").await;
    assert_eq!(s, 202, "{job}");
    let id = job["id"].as_str().unwrap().to_string();
    // Stop right after a short exposure: the long one is then in progress.
    let mut done_at_signal = 0;
    server
        .follow(&id, |e, v| {
            let go_on =
                !(e == "frame" && v["frames_done"].as_u64() >= Some(9) && v["exposure_index"] == 1);
            if !go_on {
                done_at_signal = v["frames_done"].as_u64().unwrap();
            }
            go_on
        })
        .await;
    let signalled = Instant::now();
    server.signal(libc::SIGTERM);
    let status = server
        .wait_exit(Duration::from_secs(5))
        .expect("serve exits within 5 s of SIGTERM");
    eprintln!("exited {:?} after SIGTERM", signalled.elapsed());
    assert!(status.success(), "clean exit: {status:?}");

    let s = assert_consistent(&server.state_dir().join(&id));
    match s.status() {
        Status::Interrupted { reason } => assert!(reason.contains("shut down"), "{reason}"),
        other => panic!("after SIGTERM the session is {other:?}"),
    }
    let taken = s.journal().len() as u64;
    assert!(
        (done_at_signal..=done_at_signal + 1).contains(&taken),
        "{taken} frames recorded, {done_at_signal} done when signalled"
    );

    // The same rig on the virtual clock takes the rest: only the signal
    // needed real time (a long exposure in progress), and the resume's
    // ~310 frames took over a minute of it (the rig and bracket are the
    // same; the simulated clock is no part of the session).
    let server = Server::start_at(root.path(), "", &config("virtual", "[0.02, 0.4]", ""));
    let events = resume(&server, &id).await;
    assert_eq!(final_status(&events)["state"], "completed");
    let s = assert_consistent(&server.state_dir().join(&id));
    assert_eq!(s.journal().len() as u64, REFERENCE_FRAMES);
}

/// A small tmpfs mounted for the test, unmounted on drop.
struct Tmpfs(std::path::PathBuf);

impl Tmpfs {
    fn mount(at: &Path, size: &str) -> Result<Tmpfs, String> {
        std::fs::create_dir_all(at).unwrap();
        let out = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(at)
            .output()
            .map_err(|e| e.to_string())?;
        if !out.status.success() {
            return Err(String::from_utf8_lossy(&out.stderr).into_owned());
        }
        Ok(Tmpfs(at.to_path_buf()))
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg("-l")
            .arg(&self.0)
            .status();
    }
}

/// Fill the filesystem holding `dir` with one file, until it is full.
fn fill(dir: &Path) -> std::path::PathBuf {
    use std::io::Write;
    let path = dir.join("filler");
    let mut f = std::fs::File::create(&path).unwrap();
    let block = vec![0xa5u8; 64 * 1024];
    loop {
        if f.write_all(&block).is_err() {
            break;
        }
    }
    let small = [0u8; 512];
    while f.write_all(&small).is_ok() {}
    let _ = f.sync_all();
    path
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn disk_full_mid_scan_fails_clearly_keeps_the_session_and_resumes() {
    let _running = crate::beside_others();
    let root = tempfile::tempdir().unwrap();
    // Root's privilege (CI runs as root): a real small filesystem.
    let tmpfs = match Tmpfs::mount(&root.path().join("sessions"), "16m") {
        Ok(t) => t,
        Err(e) if unsafe { libc::geteuid() } != 0 => {
            skip_support::skip(
                "the full-disk scan",
                &format!("mounting a tmpfs needs root: {e}"),
            );
            return;
        }
        Err(e) => panic!("mount tmpfs: {e}"),
    };
    let cfg = config("virtual", VIRTUAL, "");
    let server = Server::start_at(root.path(), "", &cfg);
    completed(&server, "/v1/references", "{}").await;
    let (s, job) = server.post("/v1/scans", r#"{"estimate": false}"#).await;
    assert_eq!(s, 202, "{job}");
    let id = job["id"].as_str().unwrap().to_string();
    let mut filler = None;
    let state = server.state_dir();
    let events = server
        .follow(&id, |e, v| {
            if e == "frame" && v["frames_done"] == 40 && filler.is_none() {
                filler = Some(fill(&state));
            }
            true
        })
        .await;
    let end = final_status(&events);
    assert_eq!(end["state"], "failed", "{end}");
    let error = end["error"].as_str().unwrap();
    assert!(error.contains("disk full"), "{error}");
    let s = assert_consistent(&state.join(&id));
    assert!(
        matches!(s.status(), Status::Failed { .. }),
        "{:?}",
        s.status()
    );
    let stray: Vec<String> = walk(&state.join(&id))
        .into_iter()
        .filter(|n| n.contains(".tmp") || n.contains(".partial"))
        .collect();
    assert!(stray.is_empty(), "half-written files left: {stray:?}");

    std::fs::remove_file(filler.expect("the disk was filled")).unwrap();
    let events = resume(&server, &id).await;
    assert_eq!(final_status(&events)["state"], "completed");
    let s = assert_consistent(&state.join(&id));
    assert_eq!(s.journal().len() as u64, SCAN_FRAMES);
    assert_eq!(
        s.files()
            .unwrap()
            .iter()
            .filter(|n| n.starts_with("separated/"))
            .count(),
        32
    );
    drop(server);
    drop(tmpfs);
}

/// Every file under `dir`, relative to it.
fn walk(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().map_while(Result::ok) {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p.strip_prefix(dir).unwrap().display().to_string());
            }
        }
    }
    out
}

/// A run that fails before its first frame still ends its run in the
/// manifest, failed and with the reason, rather than staying `running`
/// until the next service start calls it interrupted. Here processing
/// cannot start: the session records a sensor model this version cannot
/// read (as a newer version might write it), found only once the resumed
/// run has begun.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_failing_before_its_first_frame_ends_failed_with_its_reason() {
    let _running = crate::beside_others();
    let faults = "[sim.faults]\nseed = 1\ndisconnect_after = 4\ndisconnect_detect_s = 1.0\nslow_delay_s = 0.5\n";
    let server = Server::start(&config("virtual", VIRTUAL, faults));
    let (s, job) = server.post("/v1/references", "{}").await;
    assert_eq!(s, 202, "{job}");
    let id = job["id"].as_str().unwrap().to_string();
    let events = server.follow(&id, |_, _| true).await;
    assert_eq!(final_status(&events)["state"], "failed", "{events:?}");

    let manifest = server
        .state_dir()
        .join(&id)
        .join(scatterscan::session::MANIFEST_FILE);
    let mut m: Value = serde_json::from_slice(&std::fs::read(&manifest).unwrap()).unwrap();
    m["rig"]["sensor_model"] = serde_json::json!({ "model": "from a later version" });
    std::fs::write(&manifest, serde_json::to_vec_pretty(&m).unwrap()).unwrap();

    let events = resume(&server, &id).await;
    let end = final_status(&events);
    assert_eq!(end["state"], "failed", "{end}");
    assert!(
        !events.iter().any(|(e, _)| e == "frame"),
        "it fails before its first frame: {events:?}"
    );
    let error = end["error"].as_str().unwrap();
    assert!(
        error.contains("rig.sensor_model"),
        "names the cause: {error}"
    );

    let session = Session::open(&server.state_dir().join(&id)).unwrap();
    assert!(
        matches!(session.status(), Status::Failed { reason } if reason == error),
        "{:?}",
        session.status()
    );
    let runs = &session.manifest().runs;
    assert_eq!(runs.len(), 2, "{runs:?}");
    assert!(
        matches!(&runs[1].exit, Some(Status::Failed { reason }) if reason == error),
        "{runs:?}"
    );
    assert!(runs[1].ended.is_some(), "{runs:?}");
    assert_eq!(session.manifest().finished, runs[1].ended);
}

/// The sessions of `tests/fixtures/format-1`: taken by scatterscan at
/// session format 1 on the rig of [`FORMAT_1_RIG`], a plate and a material
/// scan (2 Gaussians, at most 3 outer iterations, label `jade, format 1`)
/// stopped by SIGTERM after 61 of its 129 frames.
const FORMAT_1_MATERIAL: &str = "mat-20261223T135854Z-b5304c01";
const FORMAT_1_RIG: &str = r#"
[capture]
default_roi_size = 8
margin_mm = 0.0
exposures_s = [0.004]
settle_s = 0.02

[sim]
clock = "virtual"
"#;

fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let dest = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_tree(&entry.path(), &dest);
        } else {
            std::fs::copy(entry.path(), dest).unwrap();
        }
    }
}

/// A session from format 1 lists with its label, resumes with the settle
/// time and estimator settings it was started with, and is rewritten as
/// the current format (3) with them in their typed fields.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_format_1_session_resumes_as_it_was_started_and_is_rewritten_as_the_current_format() {
    let _running = crate::beside_others();
    let root = tempfile::tempdir().unwrap();
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/format-1/sessions");
    copy_tree(&fixture, &root.path().join("sessions"));
    let server = Server::start_at(root.path(), "", FORMAT_1_RIG);

    let (s, list) = server.get("/v1/sessions").await;
    assert_eq!(s, 200, "{list}");
    let labels: Vec<&str> = list["sessions"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|s| s["label"].as_str())
        .collect();
    assert_eq!(labels.len(), 2, "{list}");
    assert!(labels.contains(&"jade, format 1") && labels.contains(&"plate, format 1"));

    let events = resume(&server, FORMAT_1_MATERIAL).await;
    assert_eq!(final_status(&events)["state"], "completed", "{events:?}");
    let dir = server.state_dir().join(FORMAT_1_MATERIAL);
    let session = Session::open(&dir).unwrap();
    assert_eq!(session.journal().len(), 129);
    let m = session.manifest();
    assert_eq!(m.format_version, scatterscan::session::FORMAT_VERSION);
    assert_eq!(m.label.as_deref(), Some("jade, format 1"));
    assert_eq!(m.capture.as_ref().map(|c| c.settle_s), Some(0.02));
    let recorded = m
        .estimator
        .as_ref()
        .expect("the settings it was started with");
    assert_eq!((recorded.gaussians, recorded.max_outer_iterations), (2, 3));
    assert!(m.extra.is_empty(), "{:?}", m.extra);
    let on_disk: Value =
        serde_json::from_slice(&std::fs::read(dir.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(
        on_disk["format_version"],
        scatterscan::session::FORMAT_VERSION
    );
    assert!(on_disk.get("extra").is_none(), "{on_disk}");
    // The estimate ran with them, not with the config's (8 Gaussians, 60 iterations).
    let summary: Value = session.read_json(process::SUMMARY_FILE).unwrap();
    assert_eq!(summary["settings"]["gaussians"], 2, "{summary}");
    assert_eq!(summary["settings"]["max_outer_iterations"], 3, "{summary}");
}
