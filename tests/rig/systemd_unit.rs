//! The shipped systemd units and sysusers entry, checked by systemd's own
//! tools: `systemd-analyze verify` (syntax, directive values, ExecStart
//! executable), `systemd-analyze security --offline=yes` (exposure score),
//! and `systemd-sysusers --root` (the user and group memberships it creates).
//!
//! The tools run offline: no running systemd is needed. Where they are not
//! installed (a developer machine without systemd), the tests say so and
//! pass, except under CI (`CI` set), where they fail;
//! scripts/install-deps.sh installs them.

use crate::skip_support;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const SYSTEM_UNIT: &str = include_str!("../../systemd/scatterscan.service");
const USER_UNIT: &str = include_str!("../../systemd/scatterscan-user.service");
const SYSUSERS: &str = include_str!("../../systemd/scatterscan.sysusers");
/// The goal from issue 7; docs/lab-setup.md records the measured score.
const MAX_EXPOSURE: f64 = 3.0;

fn tool(name: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path)
        .chain([PathBuf::from("/usr/bin"), PathBuf::from("/bin")])
        .map(|dir| dir.join(name))
        .find(|p| p.is_file())
}

fn require(name: &str) -> Option<PathBuf> {
    let found = tool(name);
    if found.is_none() {
        skip_support::skip(
            "the unit files were not checked",
            &format!("`{name}` is not installed (apt-get install systemd)"),
        );
    }
    found
}

/// The unit with `ExecStart=` pointed at the binary cargo just built, since
/// verify insists the program exists; the arguments stay as shipped.
fn with_built_binary(unit: &str) -> String {
    let bin = env!("CARGO_BIN_EXE_scatterscan");
    let mut replaced = 0;
    let text: Vec<String> = unit
        .lines()
        .map(|line| match line.strip_prefix("ExecStart=") {
            Some(cmd) => {
                replaced += 1;
                let args = cmd.split_once(' ').map(|(_, a)| a).unwrap_or("");
                format!("ExecStart={bin} {args}")
            }
            None => line.to_string(),
        })
        .collect();
    assert_eq!(replaced, 1, "exactly one ExecStart= expected");
    text.join("\n") + "\n"
}

fn write_unit(dir: &Path, name: &str, text: &str) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, text).expect("write unit copy");
    path
}

fn run(cmd: &mut Command) -> Output {
    cmd.output()
        .unwrap_or_else(|e| panic!("running {cmd:?}: {e}"))
}

/// A private runtime directory so `--user` works without a user session.
fn user_mode(cmd: &mut Command, dir: &Path) {
    let runtime = dir.join("runtime");
    std::fs::create_dir_all(&runtime).unwrap();
    cmd.env("XDG_RUNTIME_DIR", &runtime).arg("--user");
}

/// verify exits 0 on warnings such as unknown keys or bad values, so any
/// diagnostic that names our unit counts as a failure.
fn assert_verified(out: &Output, unit: &Path) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    let name = unit.file_name().unwrap().to_string_lossy();
    let complaints: Vec<&str> = stderr
        .lines()
        .filter(|l| l.contains(name.as_ref()))
        .collect();
    assert!(
        out.status.success() && complaints.is_empty(),
        "systemd-analyze verify {}: {}\n{stderr}",
        unit.display(),
        out.status
    );
}

fn directive_values<'a>(unit: &'a str, key: &str) -> Vec<&'a str> {
    unit.lines()
        .filter_map(|l| l.strip_prefix(key).and_then(|rest| rest.strip_prefix('=')))
        .map(str::trim)
        .collect()
}

#[test]
fn system_unit_verifies() {
    let Some(analyze) = require("systemd-analyze") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let unit = write_unit(
        dir.path(),
        "scatterscan.service",
        &with_built_binary(SYSTEM_UNIT),
    );
    let out = run(Command::new(&analyze)
        .args(["verify", "--man=no"])
        .arg(&unit));
    assert_verified(&out, &unit);
}

#[test]
fn user_unit_verifies() {
    let Some(analyze) = require("systemd-analyze") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let unit = write_unit(
        dir.path(),
        "scatterscan.service",
        &with_built_binary(USER_UNIT),
    );
    let mut cmd = Command::new(&analyze);
    user_mode(&mut cmd, dir.path());
    let out = run(cmd.args(["verify", "--man=no"]).arg(&unit));
    assert_verified(&out, &unit);
}

#[test]
fn verify_catches_a_broken_unit() {
    // Guards the premise of the two tests above: verify does read the copy
    // and its complaints are seen, both for a bad value and a missing binary.
    let Some(analyze) = require("systemd-analyze") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let broken =
        with_built_binary(SYSTEM_UNIT).replace("ProtectSystem=strict", "ProtectSystem=strickt");
    let unit = write_unit(dir.path(), "scatterscan.service", &broken);
    let out = run(Command::new(&analyze)
        .args(["verify", "--man=no"])
        .arg(&unit));
    assert!(String::from_utf8_lossy(&out.stderr).contains("strickt"));

    let unit = write_unit(dir.path(), "scatterscan.service", SYSTEM_UNIT);
    if !Path::new("/usr/local/bin/scatterscan").exists() {
        let out = run(Command::new(&analyze)
            .args(["verify", "--man=no"])
            .arg(&unit));
        assert!(
            !out.status.success(),
            "an ExecStart binary that does not exist must fail verify"
        );
    }
}

fn exposure(analyze: &Path, unit: &Path, user: Option<&Path>) -> f64 {
    let mut cmd = Command::new(analyze);
    if let Some(dir) = user {
        user_mode(&mut cmd, dir);
    }
    let out = run(cmd
        .args(["security", "--offline=yes", "--no-pager"])
        .arg(unit));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "systemd-analyze security: {}\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    // "→ Overall exposure level for scatterscan.service: 1.5 OK 🙂"
    let line = stdout
        .lines()
        .find(|l| l.contains("Overall exposure level"))
        .unwrap_or_else(|| panic!("no overall exposure line in:\n{stdout}"));
    let score = line
        .rsplit(':')
        .next()
        .and_then(|tail| tail.split_whitespace().next());
    score
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("cannot read the score from {line:?}"))
}

#[test]
fn system_unit_exposure_is_below_three() {
    let Some(analyze) = require("systemd-analyze") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let unit = write_unit(
        dir.path(),
        "scatterscan.service",
        &with_built_binary(SYSTEM_UNIT),
    );
    let score = exposure(&analyze, &unit, None);
    eprintln!("systemd-analyze security exposure, system unit: {score}");
    assert!(
        score < MAX_EXPOSURE,
        "exposure {score} is not below {MAX_EXPOSURE}"
    );

    // The score reacts to the unit (so the number above is about this file):
    // without the filesystem and privilege sandboxing it gets much worse.
    let loose: String = SYSTEM_UNIT
        .lines()
        .filter(|l| {
            !l.starts_with("Protect")
                && !l.starts_with("CapabilityBoundingSet")
                && !l.starts_with("NoNewPrivileges")
        })
        .map(|l| format!("{l}\n"))
        .collect();
    let loose = write_unit(
        dir.path(),
        "scatterscan-loose.service",
        &with_built_binary(&loose),
    );
    let loose_score = exposure(&analyze, &loose, None);
    assert!(loose_score > score + 2.0, "{loose_score} vs {score}");
}

#[test]
fn user_unit_security_report_runs() {
    // A user unit cannot have the mount-namespace sandboxing (see the unit's
    // header); the score is recorded in docs/lab-setup.md, and only checked
    // here to stay below "UNSAFE" so the seccomp knobs do not silently go.
    let Some(analyze) = require("systemd-analyze") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let unit = write_unit(
        dir.path(),
        "scatterscan.service",
        &with_built_binary(USER_UNIT),
    );
    let score = exposure(&analyze, &unit, Some(dir.path()));
    eprintln!("systemd-analyze security exposure, user unit: {score}");
    assert!(score < 7.0, "user unit exposure {score}");
}

#[test]
fn system_unit_has_the_required_service_settings() {
    // What the daemon's behaviour depends on; verify only checks syntax.
    let want = [
        ("Type", "notify"),
        ("NotifyAccess", "main"),
        ("Restart", "on-failure"),
        ("User", "scatterscan"),
        ("StateDirectory", "scatterscan"),
        ("ConfigurationDirectory", "scatterscan"),
        ("ProtectSystem", "strict"),
        ("ProtectHome", "yes"),
        ("PrivateTmp", "yes"),
        ("NoNewPrivileges", "yes"),
        ("CapabilityBoundingSet", ""),
        ("DevicePolicy", "closed"),
        (
            "RestrictAddressFamilies",
            "AF_UNIX AF_INET AF_INET6 AF_NETLINK",
        ),
    ];
    for (key, value) in want {
        assert_eq!(directive_values(SYSTEM_UNIT, key), [value], "{key}=");
    }
    let devices = directive_values(SYSTEM_UNIT, "DeviceAllow");
    for class in ["char-video4linux rw", "char-usb_device rw"] {
        assert!(
            devices.contains(&class),
            "DeviceAllow={class} missing: {devices:?}"
        );
    }
    let exec = directive_values(SYSTEM_UNIT, "ExecStart");
    assert_eq!(exec.len(), 1);
    assert!(
        exec[0].ends_with(" serve --config /etc/scatterscan/scatterscan.toml"),
        "{}",
        exec[0]
    );
    // The watchdog must outlast the work loop's longest legitimate silence
    // (one frame: 3 s at the default bracket's longest exposure, plus settle
    // time and retries) and still restart a wedged capture within minutes.
    let watchdog = directive_values(SYSTEM_UNIT, "WatchdogSec");
    assert_eq!(watchdog.len(), 1);
    let secs: f64 = watchdog[0]
        .trim_end_matches('s')
        .parse()
        .expect("WatchdogSec in seconds");
    assert!((10.0..=300.0).contains(&secs), "WatchdogSec={secs}");

    for (key, value) in [
        ("Type", "notify"),
        ("NotifyAccess", "main"),
        ("Restart", "on-failure"),
    ] {
        assert_eq!(
            directive_values(USER_UNIT, key),
            [value],
            "user unit {key}="
        );
    }
    assert_eq!(
        directive_values(USER_UNIT, "WatchdogSec"),
        watchdog,
        "both units share one watchdog period"
    );
}

#[test]
fn sysusers_entry_creates_the_user_and_its_device_groups() {
    let Some(sysusers) = require("systemd-sysusers") else {
        return;
    };
    let root = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(root.path().join("etc")).unwrap();
    // A distribution that already has `video` (Debian: GID 44) but no plugdev.
    std::fs::write(root.path().join("etc/group"), "root:x:0:\nvideo:x:44:\n").unwrap();
    std::fs::write(
        root.path().join("etc/passwd"),
        "root:x:0:0:root:/root:/bin/sh\n",
    )
    .unwrap();
    let conf = root.path().join("scatterscan.conf");
    std::fs::write(&conf, SYSUSERS).unwrap();
    let out = run(Command::new(&sysusers)
        .arg(format!("--root={}", root.path().display()))
        .arg(&conf));
    assert!(
        out.status.success(),
        "systemd-sysusers: {}",
        String::from_utf8_lossy(&out.stderr)
    );

    let passwd = std::fs::read_to_string(root.path().join("etc/passwd")).unwrap();
    let user = passwd
        .lines()
        .find(|l| l.starts_with("scatterscan:"))
        .unwrap_or_else(|| panic!("no scatterscan user in\n{passwd}"));
    let fields: Vec<&str> = user.split(':').collect();
    assert_eq!(
        fields[5], "/var/lib/scatterscan",
        "home is the StateDirectory"
    );
    assert!(fields[6].ends_with("nologin"), "no login shell: {user}");
    let uid: u32 = fields[2].parse().unwrap();
    assert!(uid > 0 && uid < 1000, "a system uid: {uid}");

    let group = std::fs::read_to_string(root.path().join("etc/group")).unwrap();
    for name in ["video", "render", "plugdev"] {
        let line = group
            .lines()
            .find(|l| l.starts_with(&format!("{name}:")))
            .unwrap_or_else(|| panic!("no {name} group in\n{group}"));
        let members = line.rsplit(':').next().unwrap();
        assert!(members.split(',').any(|m| m == "scatterscan"), "{line}");
    }
    assert!(
        group.contains("video:x:44:"),
        "the existing video group keeps its GID:\n{group}"
    );
}
