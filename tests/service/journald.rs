//! Under systemd the service logs to journald natively, keeping the scan,
//! pattern and frame as journal fields (docs/observability.md). The test
//! plays journald: in a private mount namespace (`unshare -m`, root only)
//! it binds a directory holding its own datagram socket over /run, so
//! /run/systemd/journal/socket is ours, and points `JOURNAL_STREAM` at the
//! service's stderr as systemd does. A simulated fault makes one frame
//! fail once, so a warning is logged inside a frame span.

use crate::service_support::listening_url;
use crate::skip_support;

use std::collections::BTreeMap;
use std::os::unix::fs::MetadataExt;
use std::os::unix::net::UnixDatagram;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// One journal entry: field name to its values (a field may repeat).
type Entry = BTreeMap<String, Vec<String>>;

/// Parse the native journal protocol: `KEY=value\n`, or `KEY\n` + a
/// little-endian u64 length + the bytes + `\n` for values that may hold
/// newlines.
fn parse_entry(mut data: &[u8]) -> Entry {
    let mut entry = Entry::new();
    while !data.is_empty() {
        let nl = data
            .iter()
            .position(|&b| b == b'\n')
            .expect("a field ends with a newline");
        let line = &data[..nl];
        if let Some(eq) = line.iter().position(|&b| b == b'=') {
            let key = String::from_utf8_lossy(&line[..eq]).into_owned();
            let value = String::from_utf8_lossy(&line[eq + 1..]).into_owned();
            entry.entry(key).or_default().push(value);
            data = &data[nl + 1..];
        } else {
            let key = String::from_utf8_lossy(line).into_owned();
            let rest = &data[nl + 1..];
            let len = u64::from_le_bytes(rest[..8].try_into().unwrap()) as usize;
            let value = String::from_utf8_lossy(&rest[8..8 + len]).into_owned();
            assert_eq!(
                rest[8 + len],
                b'\n',
                "length-framed value of {key} ends with a newline"
            );
            entry.entry(key).or_default().push(value);
            data = &rest[8 + len + 1..];
        }
    }
    entry
}

fn field<'a>(e: &'a Entry, key: &str) -> Option<&'a str> {
    e.get(key).and_then(|v| v.first()).map(String::as_str)
}

fn namespaces_available() -> bool {
    let ok = Command::new("unshare")
        .args(["-m", "sh", "-c", "mount -t tmpfs none /mnt"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .map(|s| s.success())
        .unwrap_or(false);
    if !ok {
        skip_support::skip(
            "journald output not checked",
            "`unshare -m` with mount is not permitted here (needs root)",
        );
    }
    ok
}

/// `serve` with `config` in a mount namespace whose /run holds our fake
/// journal socket, its stderr the journal stream as systemd sets it up.
struct Journaled {
    child: std::process::Child,
    base: String,
    /// Entries as the reader thread receives them: an unread socket would
    /// fill up and block the service's logging.
    entries: std::sync::Arc<std::sync::Mutex<Vec<Entry>>>,
    stderr_path: std::path::PathBuf,
    rt: tokio::runtime::Runtime,
    client: reqwest::Client,
    _tmp: tempfile::TempDir,
}

impl Drop for Journaled {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Journaled {
    fn start(config: &str, rust_log: &str) -> Journaled {
        let tmp = tempfile::tempdir().unwrap();
        let run = tmp.path().join("run");
        std::fs::create_dir_all(run.join("systemd/journal")).unwrap();
        let journal =
            UnixDatagram::bind(run.join("systemd/journal/socket")).expect("bind the fake journal");
        let stderr_path = tmp.path().join("stderr.log");
        let stderr = std::fs::File::create(&stderr_path).unwrap();
        let meta = stderr.metadata().unwrap();
        let config_path = tmp.path().join("scatterscan.toml");
        std::fs::write(&config_path, config).unwrap();

        let mut child = Command::new("unshare")
            .args([
                "-m",
                "sh",
                "-c",
                r#"mount --bind "$1" /run && shift && exec "$@""#,
                "sh",
            ])
            .arg(&run)
            .arg(env!("CARGO_BIN_EXE_scatterscan"))
            .args(["serve", "--listen", "127.0.0.1:0", "--config"])
            .arg(&config_path)
            .arg("--state-dir")
            .arg(tmp.path().join("sessions"))
            .env("JOURNAL_STREAM", format!("{}:{}", meta.dev(), meta.ino()))
            .env("RUST_LOG", rust_log)
            .env_remove("NOTIFY_SOCKET")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(stderr)
            .spawn()
            .expect("start serve in a mount namespace");
        let base = listening_url(&mut child).unwrap_or_else(|why| {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "serve: {why}: {}",
                std::fs::read_to_string(&stderr_path).unwrap_or_default()
            );
        });
        let entries = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let sink = entries.clone();
        std::thread::spawn(move || {
            let mut buf = vec![0u8; 1 << 20];
            while let Ok(n) = journal.recv(&mut buf) {
                if n > 0 {
                    sink.lock().unwrap().push(parse_entry(&buf[..n]));
                }
            }
        });
        Journaled {
            child,
            base,
            entries,
            stderr_path,
            rt: tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .unwrap(),
            client: reqwest::Client::new(),
            _tmp: tmp,
        }
    }

    /// POST `path` (a capture), wait for the job to end; its id and state.
    fn run_job(&self, path: &str) -> (String, String) {
        let (base, client) = (&self.base, &self.client);
        let id = self.rt.block_on(async {
            let resp = client
                .post(format!("{base}{path}"))
                .json(&serde_json::json!({}))
                .send()
                .await
                .unwrap();
            let body: serde_json::Value = resp.json().await.unwrap();
            body["id"]
                .as_str()
                .unwrap_or_else(|| panic!("job id: {body}"))
                .to_string()
        });
        let deadline = Instant::now() + Duration::from_secs(300);
        loop {
            let status: serde_json::Value = self.rt.block_on(async {
                client
                    .get(format!("{base}/v1/scans/{id}"))
                    .send()
                    .await
                    .unwrap()
                    .json()
                    .await
                    .unwrap()
            });
            let state = status["state"].as_str().unwrap_or("").to_string();
            if ["completed", "failed", "cancelled", "interrupted"].contains(&state.as_str()) {
                return (id, state);
            }
            assert!(
                Instant::now() < deadline,
                "job {id} did not finish: {status}"
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    /// Stop the service; every journal entry it sent.
    fn stop(&mut self) -> Vec<Entry> {
        let _ = self.child.kill();
        let _ = self.child.wait();
        // What the service sent before it died is in the socket's queue.
        std::thread::sleep(Duration::from_millis(500));
        std::mem::take(&mut *self.entries.lock().unwrap())
    }
}

fn show(entries: &[Entry]) -> String {
    entries
        .iter()
        .map(|e| format!("{e:?}"))
        .collect::<Vec<_>>()
        .join("\n")
}

#[test]
fn serve_logs_scan_pattern_and_frame_as_journal_fields() {
    let _running = crate::beside_others();
    if !namespaces_available() {
        return;
    }
    // Trigger 7 (a frame of the third pattern, after the 2-exposure dark
    // bracket: the fixed one, no metering frames first) arrives incomplete once; the camera takes it again and says
    // so. The quickest rig: what is checked is where the warning is
    // logged, not the images (the default rig, 336x336 frames and 5
    // exposures, took 147 s here for the same entries).
    let mut service = Journaled::start(
        "[capture]\ndefault_roi_size = 32\nmargin_mm = 0.0\nexposures_s = [0.16, 3.0]\nbracket = \"fixed\"\n\n\
         [sim]\nclock = \"virtual\"\n\
         faults = { seed = 1, disconnect_detect_s = 1.0, slow_delay_s = 0.0, corrupt = { triggers = [7] } }\n",
        "info",
    );
    let (id, state) = service.run_job("/v1/references");
    let entries = service.stop();
    assert_eq!(
        state, "completed",
        "one corrupt buffer is retried, not fatal"
    );
    let text = std::fs::read_to_string(&service.stderr_path).unwrap();

    for e in &entries {
        assert_eq!(field(e, "SYSLOG_IDENTIFIER"), Some("scatterscan"), "{e:?}");
        assert!(
            field(e, "MESSAGE").is_some() && field(e, "PRIORITY").is_some(),
            "{e:?}"
        );
    }
    // The retried frame's warning carries scan, pattern and frame fields.
    let retried = entries
        .iter()
        .find(|e| {
            field(e, "PRIORITY") == Some("4")
                && e.get("SPAN_NAME")
                    .is_some_and(|s| s.iter().any(|n| n == "frame"))
        })
        .unwrap_or_else(|| {
            panic!(
                "no warning inside a frame span; entries:\n{}",
                show(&entries)
            )
        });
    assert_eq!(field(retried, "SCAN"), Some(id.as_str()), "{retried:?}");
    assert!(
        field(retried, "PATTERN").is_some_and(|p| !p.is_empty()),
        "{retried:?}"
    );
    assert!(
        field(retried, "EXPOSURE_S").is_some_and(|x| x.parse::<f64>().is_ok()),
        "{retried:?}"
    );
    let spans = &retried["SPAN_NAME"];
    assert_eq!(
        spans.iter().map(String::as_str).collect::<Vec<_>>(),
        ["scan", "pattern", "frame"],
        "{retried:?}"
    );
    // Scan-level events carry the scan id too.
    assert!(
        entries.iter().any(|e| field(e, "SCAN") == Some(id.as_str())
            && !e
                .get("SPAN_NAME")
                .is_some_and(|s| s.iter().any(|n| n == "frame"))),
        "no scan-level entry for {id}:\n{}",
        show(&entries)
    );
    // And none of it went to stderr as text.
    assert!(!text.contains(&id), "log lines leaked to stderr:\n{text}");
}

#[test]
fn estimator_logs_carry_the_scan_they_estimate() {
    let _running = crate::beside_others();
    if !namespaces_available() {
        return;
    }
    // The estimator runs on another thread than the capture; its events
    // must still sit in the scan's span.
    let mut service = Journaled::start(
        "[capture]\ndefault_roi_size = 32\nmargin_mm = 0.0\nexposures_s = [0.16, 3.0]\n\n[estimator]\ngaussians = 2\nheldout = 4\nmax_outer_iterations = 2\n",
        "info,scatterscan_estimator=debug",
    );
    let (_, state) = service.run_job("/v1/references");
    assert_eq!(state, "completed");
    let (id, state) = service.run_job("/v1/scans");
    let entries = service.stop();
    assert_eq!(state, "completed");
    let estimator: Vec<&Entry> = entries
        .iter()
        .filter(|e| field(e, "TARGET").is_some_and(|t| t.starts_with("scatterscan_estimator")))
        .collect();
    assert!(
        !estimator.is_empty(),
        "no estimator entries:\n{}",
        show(&entries)
    );
    for e in estimator {
        assert_eq!(field(e, "SCAN"), Some(id.as_str()), "{e:?}");
    }
}
