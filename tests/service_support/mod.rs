//! Shared by the integration tests that run the real `scatterscan` binary:
//! `serve` on an ephemeral port, talked to over HTTP, and the commands,
//! with the files they read and write (EXR through the `exr` crate, not
//! scatterscan's own code).
#![allow(dead_code)] // each test file uses its own subset

use eventsource_stream::Eventsource;
use serde_json::Value;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::RecvTimeoutError;
use std::time::{Duration, Instant};

/// The simulated rig at its quickest: a 32-pixel ROI without a margin, a
/// 2-exposure bracket,
/// the virtual clock.
pub const QUICK_RIG: &str = r#"
[capture]
default_roi_size = 32
# The ROI alone (no margin): the quickest rig, frames of 32x32.
margin_mm = 0.0
exposures_s = [0.16, 3.0]

[sim]
clock = "virtual"
"#;

pub struct Server {
    child: Child,
    pub base: String,
    /// Holds the config and `sessions/`.
    root: PathBuf,
    /// The temporary directory `root` is, when the server made it.
    _temp: Option<tempfile::TempDir>,
    pub client: reqwest::Client,
}

impl Server {
    /// Start `serve` with `config` (TOML) plus a `[server] state_dir` in a
    /// fresh temporary directory.
    pub fn start(config: &str) -> Server {
        Self::start_with_server_table("", config)
    }

    /// As [`Server::start`], with `server_lines` added to the `[server]` table.
    pub fn start_with_server_table(server_lines: &str, config: &str) -> Server {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut server = Self::start_at(dir.path(), server_lines, config);
        server._temp = Some(dir);
        server
    }

    /// Start `serve` keeping its config and `sessions/` in `root` (which
    /// outlives it: a later server can start on the same sessions).
    pub fn start_at(root: &Path, server_lines: &str, config: &str) -> Server {
        let state = root.join("sessions");
        let cfg_path = root.join("scatterscan.toml");
        let text = format!(
            "[server]\nstate_dir = {:?}\n{server_lines}\n{config}",
            state.display().to_string()
        );
        std::fs::write(&cfg_path, text).expect("write config");
        let mut child = Command::new(env!("CARGO_BIN_EXE_scatterscan"))
            .args(["serve", "--listen", "127.0.0.1:0", "--config"])
            .arg(&cfg_path)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn scatterscan serve");
        let base = listening_url(&mut child).unwrap_or_else(|why| panic!("serve: {why}"));
        Server {
            child,
            base,
            root: root.to_path_buf(),
            _temp: None,
            client: reqwest::Client::new(),
        }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn state_dir(&self) -> PathBuf {
        self.root.join("sessions")
    }

    /// Send `signal` (e.g. `libc::SIGTERM`) to the server process.
    pub fn signal(&self, signal: i32) {
        // SAFETY: kill(2) on our own, not yet reaped child.
        let r = unsafe { libc::kill(self.child.id() as i32, signal) };
        assert_eq!(r, 0, "kill({}, {signal})", self.child.id());
    }

    /// Wait up to `limit` for the server to exit; its exit status, if it did.
    pub fn wait_exit(&mut self, limit: Duration) -> Option<std::process::ExitStatus> {
        let deadline = Instant::now() + limit;
        loop {
            if let Some(status) = self.child.try_wait().expect("try_wait") {
                return Some(status);
            }
            if Instant::now() >= deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    pub async fn post(&self, path: &str, body: &str) -> (u16, Value) {
        let r = self
            .client
            .post(self.url(path))
            .header("content-type", "application/json")
            .body(body.to_string())
            .send()
            .await
            .expect("POST");
        let status = r.status().as_u16();
        let text = r.text().await.expect("body");
        (
            status,
            serde_json::from_str(&text).unwrap_or(Value::String(text)),
        )
    }

    pub async fn get(&self, path: &str) -> (u16, Value) {
        let r = self.client.get(self.url(path)).send().await.expect("GET");
        let status = r.status().as_u16();
        let text = r.text().await.expect("body");
        (
            status,
            serde_json::from_str(&text).unwrap_or(Value::String(text)),
        )
    }

    pub async fn get_bytes(&self, path: &str) -> (u16, Vec<u8>) {
        let r = self.client.get(self.url(path)).send().await.expect("GET");
        let status = r.status().as_u16();
        (status, r.bytes().await.expect("body").to_vec())
    }

    /// Follow a job's event stream to its `end`, calling `on` for each event
    /// (return `false` to stop following early). Returns every event.
    pub async fn follow(
        &self,
        id: &str,
        mut on: impl FnMut(&str, &Value) -> bool,
    ) -> Vec<(String, Value)> {
        use futures::StreamExt;
        let r = self
            .client
            .get(self.url(&format!("/v1/scans/{id}/events")))
            .send()
            .await
            .expect("GET events");
        assert_eq!(r.status().as_u16(), 200, "events of {id}");
        let mut stream = r.bytes_stream().eventsource();
        let mut out = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(600);
        while let Some(ev) = stream.next().await {
            assert!(
                Instant::now() < deadline,
                "job {id} did not end within 10 minutes"
            );
            let ev = ev.expect("event stream");
            let v: Value = serde_json::from_str(&ev.data).expect("event data is JSON");
            let go_on = on(&ev.event, &v);
            let end = ev.event == "end";
            out.push((ev.event, v));
            if end || !go_on {
                return out;
            }
        }
        panic!("event stream of {id} closed without an end event");
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        // Only the child this test started.
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The address a just started `serve` prints once it listens (`listening
/// on URL`), read from `child`'s piped stdout; the rest of that stdout is
/// drained on a thread, so the server never blocks on a full pipe. The
/// error says why there is none: the server exited first, or said nothing
/// for 60 s.
pub fn listening_url(child: &mut Child) -> Result<String, String> {
    let stdout = child.stdout.take().expect("serve's stdout is piped");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if let Some(url) = line.strip_prefix("listening on ") {
                let _ = tx.send(url.trim().to_string());
            }
        }
    });
    rx.recv_timeout(Duration::from_secs(60))
        .map_err(|e| match e {
            RecvTimeoutError::Timeout => "it printed no address within 60 s".to_string(),
            RecvTimeoutError::Disconnected => "it exited before it listened".to_string(),
        })
}

/// A resumed job's events, followed once its resume was accepted, take
/// only the frames after the `kept` ones, one by one up to `total`. The
/// stream starts at the job's status when it is followed, which can be
/// after the resume's first frames (a job does not wait for a follower):
/// the frames it shows go on from there, and from `kept + 1` at the
/// earliest.
pub fn assert_resumes_after(events: &[(String, Value)], kept: u64, total: u64) {
    assert_eq!(events[0].0, "status", "{:?}", events[0]);
    let followed_at = events[0].1["progress"]["frames_done"].as_u64().unwrap_or(0);
    let frames: Vec<u64> = events
        .iter()
        .filter(|(e, _)| e == "frame")
        .map(|(_, v)| v["frames_done"].as_u64().expect("frames_done"))
        .collect();
    assert_eq!(
        frames.first(),
        Some(&(followed_at.max(kept) + 1)),
        "only the missing frames are taken"
    );
    assert!(frames.windows(2).all(|w| w[1] == w[0] + 1), "{frames:?}");
    assert_eq!(frames.last(), Some(&total));
}

/// The last `end` event's status.
pub fn final_status(events: &[(String, Value)]) -> &Value {
    &events.last().expect("events").1
}

/// Run the real binary with `args`, returning (exit ok, stdout, stderr).
pub fn run_cli(args: &[&str], cwd: &Path) -> (bool, String, String) {
    let (code, stdout, stderr) = run_cli_code(args, cwd);
    (code == Some(0), stdout, stderr)
}

/// Run the real binary with `args`, returning (exit code, stdout, stderr).
pub fn run_cli_code(args: &[&str], cwd: &Path) -> (Option<i32>, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_scatterscan"))
        .args(args)
        .current_dir(cwd)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run scatterscan");
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A command's last line of output, the JSON summary the commands print.
pub fn last_json(stdout: &str) -> Value {
    serde_json::from_str(stdout.lines().last().expect("output")).expect("last line is JSON")
}

/// A channel's name and samples.
pub type ExrChannel = (String, Vec<f32>);

/// An EXR's size and channels, read with the `exr` crate (not scatterscan's
/// reader, so a test of a file scatterscan wrote does not read it back with
/// the same code).
pub fn read_exr(path: &Path) -> ((usize, usize), Vec<ExrChannel>) {
    use exr::prelude::*;
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .from_file(path)
        .unwrap_or_else(|e| panic!("{} is not a readable EXR: {e}", path.display()));
    let layer = image.layer_data;
    let channels = layer
        .channel_data
        .list
        .iter()
        .map(|c| {
            let FlatSamples::F32(v) = &c.sample_data else {
                panic!("channel {} is not FLOAT", c.name);
            };
            (c.name.to_string(), v.clone())
        })
        .collect();
    ((layer.size.0, layer.size.1), channels)
}

/// Write an EXR of FLOAT `channels` with the `exr` crate, as a tool other
/// than scatterscan would, creating its directory.
pub fn write_exr(path: &Path, (w, h): (usize, usize), channels: Vec<ExrChannel>) {
    use exr::prelude::*;
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    let list = channels
        .into_iter()
        .map(|(name, data)| AnyChannel::new(name.as_str(), FlatSamples::F32(data)))
        .collect();
    Image::from_channels((w, h), AnyChannels::sort(list))
        .write()
        .to_file(path)
        .unwrap();
}
