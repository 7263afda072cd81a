//! The real `scatterscan serve` binary under a service manager's notify
//! socket, as systemd runs it with `Type=notify` and `WatchdogSec=`: it must
//! say READY=1 once it listens, feed the watchdog while idle and while it
//! captures, and report the capture's progress as STATUS lines.

use crate::service_support::{listening_url, QUICK_RIG};
use std::io::{BufRead, BufReader};
use std::os::unix::net::UnixDatagram;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A short watchdog so the test sees many pings quickly: the service pings
/// at most every quarter of it and should every half; a gap of a whole
/// period is what would make systemd restart it.
const WATCHDOG: Duration = Duration::from_secs(2);

struct Server {
    child: Child,
    base: String,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `serve` with its sessions in `dir`, and `config` (TOML) if given.
fn start_server(dir: &Path, socket: &Path, config: Option<&str>) -> Server {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_scatterscan"));
    cmd.args(["serve", "--listen", "127.0.0.1:0", "--state-dir"])
        .arg(dir.join("sessions"));
    if let Some(text) = config {
        let path = dir.join("scatterscan.toml");
        std::fs::write(&path, text).expect("write the config");
        cmd.arg("--config").arg(path);
    }
    let mut child = cmd
        .env("NOTIFY_SOCKET", socket)
        .env("WATCHDOG_USEC", WATCHDOG.as_micros().to_string())
        .env_remove("WATCHDOG_PID")
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start scatterscan serve");
    let base = listening_url(&mut child).unwrap_or_else(|why| panic!("serve: {why}"));
    Server { child, base }
}

/// Every datagram received (with its arrival time) until `deadline`, or
/// until `stop` says enough.
fn collect(
    sock: &UnixDatagram,
    deadline: Instant,
    mut stop: impl FnMut(&[String]) -> bool,
) -> Vec<(Instant, String)> {
    let mut got: Vec<(Instant, String)> = Vec::new();
    let mut texts: Vec<String> = Vec::new();
    let mut buf = vec![0u8; 4096];
    while Instant::now() < deadline && !stop(&texts) {
        let left = deadline
            .saturating_duration_since(Instant::now())
            .max(Duration::from_millis(1));
        sock.set_read_timeout(Some(left)).unwrap();
        match sock.recv(&mut buf) {
            Ok(n) => {
                let text = String::from_utf8_lossy(&buf[..n]).into_owned();
                texts.push(text.clone());
                got.push((Instant::now(), text));
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                break
            }
            Err(e) => panic!("recv on the notify socket: {e}"),
        }
    }
    got
}

/// The longest time between watchdog pings over `msgs`, counting from
/// `since` (the last ping before them).
fn longest_silence(since: Instant, msgs: &[(Instant, String)]) -> Duration {
    let mut last = since;
    let mut longest = Duration::ZERO;
    for (at, m) in msgs {
        if is_watchdog(m) {
            longest = longest.max(*at - last);
            last = *at;
        }
    }
    longest
}

fn is_watchdog(msg: &str) -> bool {
    msg.lines().any(|l| l == "WATCHDOG=1")
}

fn statuses<S: AsRef<str>>(msgs: &[S]) -> Vec<String> {
    msgs.iter()
        .flat_map(|m| m.as_ref().lines())
        .filter_map(|l| l.strip_prefix("STATUS="))
        .map(str::to_string)
        .collect()
}

async fn json(resp: reqwest::Response) -> serde_json::Value {
    let status = resp.status();
    let text = resp.text().await.expect("response body");
    assert!(status.is_success(), "HTTP {status}: {text}");
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("not JSON ({e}): {text}"))
}

#[test]
fn serve_reports_ready_watchdog_and_scan_progress() {
    let _running = crate::beside_others();
    let dir = tempfile::tempdir().unwrap();
    let socket_path = dir.path().join("notify.sock");
    let sock = UnixDatagram::bind(&socket_path).expect("bind the notify socket");
    // The quickest rig (the default one, 336x336 frames and 5 exposures,
    // took 99 s here): its 161 patterns still give many STATUS lines and a
    // capture of several watchdog periods.
    let server = start_server(dir.path(), &socket_path, Some(QUICK_RIG));

    // READY=1 comes once the listener is bound, which it is: we read the
    // address it printed after binding.
    let before_ready = collect(&sock, Instant::now() + Duration::from_secs(60), |got| {
        got.iter().any(|m| m.lines().any(|l| l == "READY=1"))
    });
    let ready = before_ready
        .iter()
        .map(|(_, m)| m)
        .find(|m| m.lines().any(|l| l == "READY=1"))
        .unwrap_or_else(|| panic!("no READY=1; got {before_ready:?}"));
    assert!(
        ready.lines().any(|l| l.starts_with("STATUS=")),
        "READY carries a status: {ready:?}"
    );

    // Idle: the idle loop feeds the watchdog, never leaving a whole period
    // without a ping (that is when systemd would restart the service).
    let idle_start = Instant::now();
    let idle = collect(&sock, idle_start + WATCHDOG * 3, |_| false);
    let idle_pings: Vec<Instant> = idle
        .iter()
        .filter(|(_, m)| is_watchdog(m))
        .map(|(at, _)| *at)
        .collect();
    assert!(
        idle_pings.len() >= 4,
        "only {} idle pings in {:?}: {idle:?}",
        idle_pings.len(),
        WATCHDOG * 3
    );
    let idle_silence = longest_silence(idle_start, &idle);
    assert!(
        idle_silence < WATCHDOG,
        "idle pings {idle_silence:?} apart, watchdog is {WATCHDOG:?}"
    );

    // A reference capture on the simulated rig: STATUS follows its patterns
    // and the watchdog keeps being fed through the capture.
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let client = reqwest::Client::new();
    let job = rt.block_on(async {
        json(
            client
                .post(format!("{}/v1/references", server.base))
                .json(&serde_json::json!({}))
                .send()
                .await
                .unwrap(),
        )
        .await
    });
    let id = job["id"].as_str().expect("job id").to_string();
    let during = collect(&sock, Instant::now() + Duration::from_secs(300), |got| {
        statuses(got).iter().any(|s| s == "idle")
    });
    let texts: Vec<&str> = during.iter().map(|(_, m)| m.as_str()).collect();
    let status_lines = statuses(&texts);
    let progress: Vec<&String> = status_lines
        .iter()
        .filter(|s| s.starts_with(&format!("{id}: pattern ")))
        .collect();
    assert!(
        progress.len() >= 10,
        "expected per-pattern STATUS lines for {id}, got {status_lines:?}"
    );
    let last = progress.last().unwrap();
    let (done, total) = last
        .rsplit(' ')
        .next()
        .and_then(|f| f.split_once('/'))
        .expect("k/N");
    assert_eq!(
        done, total,
        "the last progress line is the last pattern: {last}"
    );
    assert_eq!(
        status_lines.last().map(String::as_str),
        Some("idle"),
        "{status_lines:?}"
    );
    // The idle loop stands aside during a capture: these pings come from
    // the frame loop, and they too never leave a whole period silent.
    let last_idle_ping = idle_pings.last().copied().unwrap_or(idle_start);
    let capture_silence = longest_silence(last_idle_ping, &during);
    assert!(
        capture_silence < WATCHDOG,
        "{capture_silence:?} without a ping around the capture"
    );

    let status = rt.block_on(async {
        json(
            client
                .get(format!("{}/v1/scans/{id}", server.base))
                .send()
                .await
                .unwrap(),
        )
        .await
    });
    assert_eq!(status["state"], "completed", "{status}");
}

#[test]
fn serve_without_a_notify_socket_runs_and_sends_nothing() {
    let _running = crate::beside_others();
    // Run by hand (no NOTIFY_SOCKET): notification is off, not an error.
    let dir = tempfile::tempdir().unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_scatterscan"))
        .args(["serve", "--listen", "127.0.0.1:0", "--state-dir"])
        .arg(dir.path().join("sessions"))
        .env_remove("NOTIFY_SOCKET")
        .env("WATCHDOG_USEC", "1000000")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let first = BufReader::new(stdout).lines().next();
    let _ = child.kill();
    let out = child.wait_with_output().unwrap();
    let line = first.and_then(Result::ok).unwrap_or_default();
    assert!(
        line.starts_with("listening on http://127.0.0.1:"),
        "{line:?}; stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn a_bad_watchdog_value_is_reported_not_fatal() {
    let _running = crate::beside_others();
    let dir = tempfile::tempdir().unwrap();
    let socket_path = dir.path().join("notify.sock");
    let sock = UnixDatagram::bind(&socket_path).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_scatterscan"))
        .args(["serve", "--listen", "127.0.0.1:0", "--state-dir"])
        .arg(dir.path().join("sessions"))
        .env("NOTIFY_SOCKET", &socket_path)
        .env("WATCHDOG_USEC", "soon")
        .env("RUST_LOG", "warn")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut got = collect(&sock, Instant::now() + Duration::from_secs(60), |got| {
        got.iter().any(|m| m.contains("READY=1"))
    });
    // A valid watchdog would have pinged within this second.
    got.extend(collect(
        &sock,
        Instant::now() + Duration::from_secs(1),
        |_| false,
    ));
    let got: Vec<String> = got.into_iter().map(|(_, m)| m).collect();
    let _ = child.kill();
    let out = child.wait_with_output().unwrap();
    assert!(
        got.iter().any(|m| m.contains("READY=1")),
        "still starts: {got:?}"
    );
    assert!(
        !got.iter().any(|m| is_watchdog(m)),
        "no watchdog without a valid WATCHDOG_USEC: {got:?}"
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("WATCHDOG_USEC") && stderr.contains("soon"),
        "the warning names the variable and value: {stderr}"
    );
}

#[test]
fn exposures_longer_than_the_watchdog_keep_it_fed() {
    let _running = crate::beside_others();
    // The config allows exposures up to a minute, the shipped WatchdogSec;
    // here each frame's exposure is half as long again as the watchdog, in
    // real time, and the pings must go on through it.
    const EXPOSURE_S: f64 = 3.0;
    let dir = tempfile::tempdir().unwrap();
    let socket_path = dir.path().join("notify.sock");
    let sock = UnixDatagram::bind(&socket_path).expect("bind the notify socket");
    let config = format!(
        "[capture]\ndefault_roi_size = 32\nmargin_mm = 0.0\nexposures_s = [{EXPOSURE_S}]\nsettle_s = 0.0\nbracket = \"fixed\"\n\n[sim]\nclock = \"realtime\"\n"
    );
    let server = start_server(dir.path(), &socket_path, Some(&config));
    collect(&sock, Instant::now() + Duration::from_secs(60), |got| {
        got.iter().any(|m| m.lines().any(|l| l == "READY=1"))
    });

    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let client = reqwest::Client::new();
    let job = rt.block_on(async {
        json(
            client
                .post(format!("{}/v1/references", server.base))
                .json(&serde_json::json!({}))
                .send()
                .await
                .unwrap(),
        )
        .await
    });
    let id = job["id"].as_str().expect("job id").to_string();
    let started = Instant::now();
    let during = collect(
        &sock,
        started + Duration::from_secs_f64(EXPOSURE_S * 3.0),
        |_| false,
    );
    let status = rt.block_on(async {
        json(
            client
                .get(format!("{}/v1/scans/{id}", server.base))
                .send()
                .await
                .unwrap(),
        )
        .await
    });
    assert_eq!(status["state"], "capturing", "{status}");
    assert!(
        status["progress"]["frames_done"].as_u64() >= Some(2),
        "frames of {EXPOSURE_S} s were taken meanwhile: {status}"
    );
    let silence = longest_silence(started, &during);
    assert!(
        silence < WATCHDOG,
        "{silence:?} without a ping during {EXPOSURE_S} s exposures, watchdog is {WATCHDOG:?}: {during:?}"
    );
}
