//! docs/lab-setup.md, followed step by step on the simulated rig, as a new
//! lab member would on a fresh machine: install (staged into a DESTDIR, as
//! a package build would), start the installed binary the way the unit
//! does (installed example config, `$STATE_DIRECTORY` from systemd), check
//! health, capture a reference and a material scan with the documented
//! `scatterscan scan` commands, inspect the session over HTTP and on disk,
//! read the metrics, stop the service, and uninstall.

use crate::service_support::listening_url;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

const REPO: &str = env!("CARGO_MANIFEST_DIR");

struct Service {
    child: Option<Child>,
    base: String,
}

impl Drop for Service {
    fn drop(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

/// Run `script` with the install scripts' variables set to `envs` only:
/// one inherited from the caller's shell would move the staged files
/// (`perf` exports `PREFIX=/usr` to what it runs, for one).
fn sh(script: &str, args: &[&str], envs: &[(&str, &Path)]) -> Output {
    let mut cmd = Command::new("bash");
    cmd.arg(Path::new(REPO).join(script)).args(args);
    for variable in ["DESTDIR", "PREFIX", "SYSCONFDIR", "FEATURES", "BINARY"] {
        cmd.env_remove(variable);
    }
    for (k, v) in envs {
        cmd.env(k, v);
    }
    let out = cmd
        .output()
        .unwrap_or_else(|e| panic!("running {script}: {e}"));
    assert!(
        out.status.success(),
        "{script} {args:?}: {}\nstdout:\n{}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// The `ExecStart=` command line of a unit, split into words.
fn exec_start(unit: &str) -> Vec<String> {
    let line = unit
        .lines()
        .find_map(|l| l.strip_prefix("ExecStart="))
        .expect("an ExecStart= line");
    line.split_whitespace().map(str::to_string).collect()
}

fn start_like_the_unit(stage: &Path, state: &Path) -> Service {
    let unit =
        std::fs::read_to_string(stage.join("usr/local/lib/systemd/system/scatterscan.service"))
            .unwrap();
    let argv = exec_start(&unit);
    assert_eq!(
        argv[0], "/usr/local/bin/scatterscan",
        "the unit runs the installed binary"
    );
    assert_eq!(
        argv[1..],
        ["serve", "--config", "/etc/scatterscan/scatterscan.toml"]
    );
    // The same command, with the staged paths; only the port differs (an
    // ephemeral one, so tests can run side by side), and systemd's
    // StateDirectory= is played by $STATE_DIRECTORY.
    let mut child = Command::new(stage.join(argv[0].trim_start_matches('/')))
        .arg(&argv[1])
        .arg(&argv[2])
        .arg(stage.join(argv[3].trim_start_matches('/')))
        .args(["--listen", "127.0.0.1:0"])
        .env("STATE_DIRECTORY", state)
        .env_remove("NOTIFY_SOCKET")
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start the installed scatterscan");
    let base =
        listening_url(&mut child).unwrap_or_else(|why| panic!("the installed service: {why}"));
    Service {
        child: Some(child),
        base,
    }
}

fn get(rt: &tokio::runtime::Runtime, url: &str) -> (u16, String) {
    rt.block_on(async {
        let resp = reqwest::get(url)
            .await
            .unwrap_or_else(|e| panic!("GET {url}: {e}"));
        let status = resp.status().as_u16();
        (status, resp.text().await.unwrap())
    })
}

fn get_json(rt: &tokio::runtime::Runtime, url: &str) -> serde_json::Value {
    let (status, body) = get(rt, url);
    assert_eq!(status, 200, "GET {url}: {body}");
    serde_json::from_str(&body).unwrap_or_else(|e| panic!("GET {url}: not JSON ({e}): {body}"))
}

/// `scatterscan scan ...` as section 11 has it; returns its final status.
fn scan_cli(bin: &Path, base: &str, args: &[&str]) -> serde_json::Value {
    let out = Command::new(bin)
        .args(["scan", "--server", base])
        .args(args)
        .env_remove("SCATTERSCAN_TOKEN")
        .stdin(Stdio::null())
        .output()
        .expect("run scatterscan scan");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "scatterscan scan {args:?}: {}\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(stdout.trim())
        .unwrap_or_else(|e| panic!("scan's output is not its final status ({e}): {stdout}"))
}

fn metric(text: &str, name: &str) -> f64 {
    text.lines()
        .find_map(|l| l.strip_prefix(name).and_then(|rest| rest.strip_prefix(' ')))
        .and_then(|v| v.trim().parse().ok())
        .unwrap_or_else(|| panic!("no {name} in /metrics:\n{text}"))
}

fn files_under(root: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else {
                out.push(path);
            }
        }
    }
    out.sort();
    out
}

/// The example config with the edits docs/lab-setup.md gives for a quick
/// first look at the simulated rig.
fn quick_first_look(example: &str) -> String {
    let mut edited = String::new();
    for line in example.lines() {
        let line = match line.split('=').next().map(str::trim) {
            Some("default_roi_size") => "default_roi_size = 64",
            Some("exposures_s") => "exposures_s = [0.16, 3.0]",
            Some("bracket") => "bracket = \"fixed\"",
            Some("gaussians") => "gaussians = 4",
            Some("max_outer_iterations") => "max_outer_iterations = 10",
            _ => line,
        };
        edited.push_str(line);
        edited.push('\n');
    }
    for setting in [
        "default_roi_size = 64",
        "exposures_s = [0.16, 3.0]",
        "bracket = \"fixed\"",
        "gaussians = 4",
        "max_outer_iterations = 10",
    ] {
        assert!(
            edited.contains(setting),
            "the example config has no {setting:?} line to edit"
        );
    }
    edited
}

#[test]
fn lab_setup_walkthrough_on_the_simulated_rig() {
    let _running = crate::beside_others();
    let tmp = tempfile::tempdir().unwrap();
    let stage = tmp.path().join("stage");
    let state = tmp.path().join("var-lib-scatterscan");

    // Section 2: install (staged), with the binary cargo built.
    let bin = Path::new(env!("CARGO_BIN_EXE_scatterscan"));
    sh(
        "scripts/install.sh",
        &["--binary", bin.to_str().unwrap()],
        &[("DESTDIR", &stage)],
    );
    let installed_bin = stage.join("usr/local/bin/scatterscan");
    for path in [
        "usr/local/bin/scatterscan",
        "usr/local/lib/systemd/system/scatterscan.service",
        "usr/local/lib/systemd/user/scatterscan.service",
        "usr/local/lib/sysusers.d/scatterscan.conf",
        "usr/local/share/doc/scatterscan/lab-setup.md",
        "usr/local/share/doc/scatterscan/img/console/live-grid.png",
        "usr/local/share/doc/scatterscan/scatterscan.toml.example",
        "etc/scatterscan/scatterscan.toml",
    ] {
        assert!(
            stage.join(path).is_file(),
            "install.sh did not place {path}"
        );
    }
    let config = stage.join("etc/scatterscan/scatterscan.toml");
    let example =
        std::fs::read_to_string(Path::new(REPO).join("systemd/scatterscan.toml")).unwrap();
    assert_eq!(std::fs::read_to_string(&config).unwrap(), example);
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(&config).unwrap().permissions().mode() & 0o777;
    assert_eq!(
        mode, 0o640,
        "the config may hold a token: not world-readable"
    );

    // An edited config survives a reinstall (the new example goes beside it).
    // The edit is the quick first look "Trying it all on the simulated rig"
    // suggests: a small ROI and a short fit.
    let edited = quick_first_look(&example);
    std::fs::write(&config, &edited).unwrap();
    sh(
        "scripts/install.sh",
        &["--binary", bin.to_str().unwrap()],
        &[("DESTDIR", &stage)],
    );
    assert_eq!(
        std::fs::read_to_string(&config).unwrap(),
        edited,
        "reinstall overwrote the config"
    );
    assert!(stage.join("etc/scatterscan/scatterscan.toml.new").is_file());

    // Section 10: start it as the unit does; check health.
    let mut service = start_like_the_unit(&stage, &state);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let health = get_json(&rt, &format!("{}/healthz", service.base));
    assert_eq!(health["status"], "ok", "{health}");

    // Section 11: reference with the plate, then a material scan.
    let reference = scan_cli(&installed_bin, &service.base, &["--reference-capture"]);
    assert_eq!(reference["state"], "completed", "{reference}");
    let reference_id = reference["session"]
        .as_str()
        .expect("reference session")
        .to_string();
    let scan = scan_cli(&installed_bin, &service.base, &["--label", "walkthrough"]);
    assert_eq!(scan["state"], "completed", "{scan}");
    assert_eq!(
        scan["reference"],
        reference_id.as_str(),
        "the scan took the newest compatible reference"
    );
    let scan_id = scan["session"].as_str().expect("scan session").to_string();

    // The session over HTTP: complete, nothing missing, results there.
    let session = get_json(&rt, &format!("{}/v1/sessions/{scan_id}", service.base));
    let planned = session["frames_planned"].as_u64().expect("frames_planned");
    assert_eq!(
        session["frames_recorded"].as_u64(),
        Some(planned),
        "{session}"
    );
    // A material scan: a dark bracket plus 128 patterns, each over the
    // quick first look's 2-exposure bracket.
    assert_eq!(planned, (1 + 128) * 2, "{session}");
    let reference_session = get_json(&rt, &format!("{}/v1/sessions/{reference_id}", service.base));
    // A reference: the dark bracket, the 32 estimation patterns and the
    // 128 products (the joint fit's irradiance).
    assert_eq!(
        reference_session["frames_planned"].as_u64(),
        Some((1 + 32 + 128) * 2),
        "{reference_session}"
    );
    assert!(
        scan["result"].is_object(),
        "estimation ran and reported: {scan}"
    );

    // ... and on disk, in the state directory systemd would have given.
    let on_disk = files_under(&state);
    assert!(
        on_disk.iter().any(|p| p.starts_with(state.join(&scan_id))),
        "no files for {scan_id} under {}",
        state.display()
    );
    assert!(on_disk
        .iter()
        .any(|p| p.starts_with(state.join(&reference_id))));

    // Section 12: metrics count every frame of both captures.
    let (status, metrics) = get(&rt, &format!("{}/metrics", service.base));
    assert_eq!(status, 200);
    let frames = metric(&metrics, "scatterscan_frames_captured_total");
    assert_eq!(frames as u64, planned + (1 + 32 + 128) * 2, "{metrics}");
    assert_eq!(metric(&metrics, "scatterscan_frames_failed_total"), 0.0);

    // `systemctl stop`: SIGTERM, and it exits promptly and cleanly.
    let mut child = service.child.take().unwrap();
    let pid = i32::try_from(child.id()).unwrap();
    // SAFETY: plain kill(2) on the child this test started and still owns.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGTERM) }, 0);
    let deadline = Instant::now() + Duration::from_secs(20);
    let exit = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        assert!(
            Instant::now() < deadline,
            "the service did not stop within 20 s of SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(exit.success(), "stopped with {exit}");
    let after_stop = files_under(&state);

    // Uninstall: everything but the configuration and the sessions goes.
    sh("scripts/uninstall.sh", &[], &[("DESTDIR", &stage)]);
    let left: Vec<PathBuf> = files_under(&stage)
        .into_iter()
        .map(|p| p.strip_prefix(&stage).unwrap().to_path_buf())
        .collect();
    assert_eq!(
        left,
        [
            PathBuf::from("etc/scatterscan/scatterscan.toml"),
            PathBuf::from("etc/scatterscan/scatterscan.toml.new")
        ],
        "uninstall left {left:?}"
    );
    assert_eq!(
        files_under(&state),
        after_stop,
        "uninstall must not touch the sessions"
    );
    sh("scripts/uninstall.sh", &["--purge"], &[("DESTDIR", &stage)]);
    assert!(!stage.join("etc/scatterscan").exists());
}
