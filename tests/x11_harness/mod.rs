//! Test harness for the projector's X11 tests: private X servers (Xvfb, or
//! Xorg with the dummy driver for real RandR outputs) on a free display
//! number, and child processes that run one window session each (winit
//! allows one event loop per process, and a loop binds to one display).
//! Everything started here is stopped by PID when its guard drops.

#![allow(dead_code)] // each test binary uses part of the harness

use std::io::{BufRead, BufReader, Read, Write};
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use crate::skip_support;

/// Set by `.ci/run`, or by hand on a lab machine: a missing X server or
/// Xorg's dummy driver fails the test instead of skipping it (as it does
/// anyway wherever `CI` is set).
pub const REQUIRE_ENV: &str = "SCATTERSCAN_REQUIRE_X11_TESTS";

/// Skip (return `None` after saying why) or, under [`REQUIRE_ENV`] or CI, fail.
pub fn prerequisite<T>(what: &str, found: Result<T, String>) -> Option<T> {
    match found {
        Ok(v) => Some(v),
        Err(why) => {
            if std::env::var_os(REQUIRE_ENV).is_some() {
                panic!("{what} is required ({REQUIRE_ENV} is set) but unavailable: {why}");
            }
            skip_support::skip(
                &format!("{what} unavailable"),
                &format!("{why} (set {REQUIRE_ENV}=1 to make this a failure)"),
            );
            None
        }
    }
}

fn find_program(name: &str) -> Result<PathBuf, String> {
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .map(|dir| dir.join(name))
        .find(|p| p.is_file())
        .ok_or_else(|| format!("`{name}` is not on PATH"))
}

/// A private X server; killed (SIGTERM, then SIGKILL) on drop.
pub struct XServer {
    child: Child,
    display: u32,
    dir: tempfile::TempDir,
    kind: &'static str,
}

impl XServer {
    /// Xvfb with one `width`x`height` 24-bit screen.
    pub fn xvfb(width: u32, height: u32) -> Result<XServer, String> {
        let program = find_program("Xvfb")?;
        let dir = tempfile::tempdir().map_err(|e| e.to_string())?;
        let mut cmd = Command::new(program);
        cmd.args([
            "-screen",
            "0",
            &format!("{width}x{height}x24"),
            "-nolisten",
            "tcp",
            "-noreset",
        ]);
        Self::start(cmd, dir, "Xvfb")
    }

    /// Xorg with the dummy video driver and two RandR outputs: DUMMY0
    /// 1920x1080 at (0, 0), primary, and DUMMY1 1280x800 right of it.
    /// Xorg accepts `-config` with an absolute path only from root.
    pub fn xorg_dummy_two_outputs() -> Result<XServer, String> {
        let program = find_program("Xorg")?;
        find_program("xrandr")?;
        let driver = Path::new("/usr/lib/xorg/modules/drivers/dummy_drv.so");
        if !driver.exists() {
            return Err(format!(
                "{} is missing (package xserver-xorg-video-dummy)",
                driver.display()
            ));
        }
        // SAFETY: geteuid has no preconditions.
        if unsafe { libc::geteuid() } != 0 {
            return Err("Xorg with a private -config and -logfile must run as root".into());
        }
        let dir = tempfile::tempdir().map_err(|e| e.to_string())?;
        let conf = dir.path().join("xorg.conf");
        std::fs::write(&conf, XORG_DUMMY_CONF).map_err(|e| e.to_string())?;
        let mut cmd = Command::new(program);
        cmd.arg("-config")
            .arg(&conf)
            .arg("-logfile")
            .arg(dir.path().join("Xorg.log"))
            .args(["-nolisten", "tcp", "-noreset", "-novtswitch", "-sharevts"]);
        let server = Self::start(cmd, dir, "Xorg")?;
        let d = server.display();
        let xrandr = |args: &[&str]| -> Result<(), String> {
            let out = Command::new("xrandr")
                .env("DISPLAY", &d)
                .args(args)
                .output()
                .map_err(|e| format!("xrandr: {e}"))?;
            if out.status.success() {
                Ok(())
            } else {
                Err(format!(
                    "xrandr {args:?}: {}",
                    String::from_utf8_lossy(&out.stderr)
                ))
            }
        };
        xrandr(&[
            "--output",
            "DUMMY0",
            "--mode",
            "1920x1080",
            "--pos",
            "0x0",
            "--primary",
        ])?;
        xrandr(&[
            "--newmode",
            "scatterscan-1280x800",
            "83.50",
            "1280",
            "1352",
            "1480",
            "1680",
            "800",
            "803",
            "809",
            "831",
            "-hsync",
            "+vsync",
        ])?;
        xrandr(&["--addmode", "DUMMY1", "scatterscan-1280x800"])?;
        xrandr(&[
            "--output",
            "DUMMY1",
            "--mode",
            "scatterscan-1280x800",
            "--pos",
            "1920x0",
        ])?;
        Ok(server)
    }

    /// Start `cmd` with `-displayfd`: the server picks a free display
    /// number itself (no race between parallel tests) and writes it to the
    /// pipe once it accepts connections.
    fn start(
        mut cmd: Command,
        dir: tempfile::TempDir,
        kind: &'static str,
    ) -> Result<XServer, String> {
        let mut fds = [0; 2];
        // SAFETY: `fds` has room for the two descriptors pipe2 writes.
        if unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) } != 0 {
            return Err(format!("pipe2: {}", std::io::Error::last_os_error()));
        }
        // SAFETY: pipe2 just returned these descriptors; each is owned once.
        let (read_end, write_end) =
            unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) };
        let write_fd = write_end.as_raw_fd();
        cmd.arg("-displayfd")
            .arg(write_fd.to_string())
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::from(
                std::fs::File::create(dir.path().join("stderr.log")).map_err(|e| e.to_string())?,
            ));
        // SAFETY: between fork and exec only async-signal-safe fcntl runs;
        // it lets the server (and nothing else) inherit the write end.
        unsafe {
            cmd.pre_exec(move || {
                if libc::fcntl(write_fd, libc::F_SETFD, 0) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let child = cmd.spawn().map_err(|e| format!("starting {kind}: {e}"))?;
        drop(write_end);
        let mut server = XServer {
            child,
            display: 0,
            dir,
            kind,
        };
        let mut reader = BufReader::new(std::fs::File::from(read_end));
        let mut line = String::new();
        // read_line ends at the newline, or at EOF if the server died.
        let read = reader
            .read_line(&mut line)
            .map_err(|e| format!("reading {kind}'s display number: {e}"))?;
        match line.trim().parse() {
            Ok(n) if read > 0 => server.display = n,
            _ => {
                let log = server.log();
                return Err(format!(
                    "{kind} did not start (no display number); its stderr:\n{log}"
                ));
            }
        }
        Ok(server)
    }

    /// ":N".
    pub fn display(&self) -> String {
        format!(":{}", self.display)
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// The server's stderr (and Xorg's log), for failure messages.
    pub fn log(&self) -> String {
        let mut s = std::fs::read_to_string(self.dir.path().join("stderr.log")).unwrap_or_default();
        if let Ok(xorg) = std::fs::read_to_string(self.dir.path().join("Xorg.log")) {
            s.push_str(&xorg);
        }
        s
    }

    /// Stop the server now (SIGTERM, then SIGKILL after 5 s) and reap it.
    pub fn kill(&mut self) {
        stop_child(&mut self.child, self.kind);
    }
}

impl Drop for XServer {
    fn drop(&mut self) {
        self.kill();
    }
}

fn stop_child(child: &mut Child, what: &str) {
    if let Ok(Some(_)) = child.try_wait() {
        return;
    }
    let pid = child.id() as libc::pid_t;
    // SAFETY: kill(2) on the PID of our own unreaped child.
    unsafe { libc::kill(pid, libc::SIGTERM) };
    let deadline = Instant::now() + Duration::from_secs(5);
    while Instant::now() < deadline {
        if let Ok(Some(_)) = child.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    eprintln!("{what} (pid {pid}) ignored SIGTERM; killing it");
    let _ = child.kill();
    let _ = child.wait();
}

const XORG_DUMMY_CONF: &str = r#"
Section "ServerFlags"
  Option "AutoAddDevices" "false"
  Option "AutoEnableDevices" "false"
  Option "DontVTSwitch" "true"
EndSection
Section "Device"
  Identifier "dummy"
  Driver "dummy"
  VideoRam 256000
EndSection
Section "Monitor"
  Identifier "monitor"
  HorizSync 5.0 - 1000.0
  VertRefresh 5.0 - 200.0
  Modeline "1920x1080" 148.50 1920 2008 2052 2200 1080 1084 1089 1125 +hsync +vsync
EndSection
Section "Screen"
  Identifier "screen"
  Device "dummy"
  Monitor "monitor"
  DefaultDepth 24
  SubSection "Display"
    Depth 24
    Virtual 3200 1080
  EndSubSection
EndSection
"#;

/// The environment variable that tells a child entry point it was started
/// by [`ChildSession::start`], and what to do.
pub const CHILD_ENV: &str = "SCATTERSCAN_X11_CHILD";

/// A child process running one `#[ignore]`d entry test of the current test
/// binary on `display`; killed by PID on drop. It talks over stdin/stdout
/// lines (see [`ChildIo`]).
///
/// `entry` is the test's full name in the binary, module path included
/// (`projector_x11::child_show_sequence`): the child runs it with `--exact`,
/// and a name that matches no test would run nothing.
pub struct ChildSession {
    child: Child,
    stdin: Option<ChildStdin>,
    stdout: BufReader<ChildStdout>,
    transcript: String,
}

impl ChildSession {
    pub fn start(entry: &str, display: &str, args: &str) -> ChildSession {
        let exe = std::env::current_exe().expect("the test binary knows its path");
        let child = Command::new(exe)
            .args([
                entry,
                "--exact",
                "--ignored",
                "--nocapture",
                "--test-threads=1",
            ])
            .env("DISPLAY", display)
            .env_remove("WAYLAND_DISPLAY")
            .env(CHILD_ENV, args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("the test binary can start itself");
        let mut child = child;
        let stdin = child.stdin.take();
        let stdout = BufReader::new(child.stdout.take().expect("piped stdout"));
        ChildSession {
            child,
            stdin,
            stdout,
            transcript: String::new(),
        }
    }

    /// Read the child's output until a line `@KEY value`; returns value.
    /// Panics (with the transcript) if the child ends first or `timeout`
    /// passes.
    pub fn expect(&mut self, key: &str, timeout: Duration) -> String {
        let deadline = Instant::now() + timeout;
        loop {
            let mut line = String::new();
            // libtest's own lines and the child's output share the pipe;
            // only "@" lines are protocol.
            match self.stdout.read_line(&mut line) {
                Ok(0) | Err(_) => panic!(
                    "child ended before @{key}; status {:?}; output:\n{}",
                    self.child.wait().ok(),
                    self.transcript
                ),
                Ok(_) => {}
            }
            self.transcript.push_str(&line);
            if let Some(rest) = line.trim_end().strip_prefix('@') {
                let (k, v) = rest.split_once(' ').unwrap_or((rest, ""));
                if k == key {
                    return v.to_owned();
                }
                if k == "FAIL" {
                    panic!("child failed: {v}\noutput:\n{}", self.transcript);
                }
            }
            assert!(
                Instant::now() < deadline,
                "no @{key} within {timeout:?}; output:\n{}",
                self.transcript
            );
        }
    }

    pub fn send(&mut self, line: &str) {
        let stdin = self.stdin.as_mut().expect("child stdin open");
        writeln!(stdin, "{line}").expect("child reads its stdin");
        stdin.flush().expect("flush child stdin");
    }

    /// Wait for the child to exit; panics with the transcript unless it
    /// succeeded.
    pub fn finish(mut self, timeout: Duration) -> String {
        self.stdin.take();
        let mut rest = String::new();
        let deadline = Instant::now() + timeout;
        let status: ExitStatus = loop {
            if let Some(status) = self.child.try_wait().expect("wait for child") {
                break status;
            }
            if Instant::now() > deadline {
                stop_child(&mut self.child, "child");
                panic!(
                    "child did not exit within {timeout:?}; output:\n{}",
                    self.transcript
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let _ = self.stdout.read_to_string(&mut rest);
        self.transcript.push_str(&rest);
        assert!(
            status.success(),
            "child exited with {status}; output:\n{}",
            self.transcript
        );
        std::mem::take(&mut self.transcript)
    }
}

impl Drop for ChildSession {
    fn drop(&mut self) {
        stop_child(&mut self.child, "child");
    }
}

/// The child's side: its arguments and its protocol lines.
pub struct ChildIo {
    pub args: String,
}

impl ChildIo {
    /// `Some` when this process was started by [`ChildSession::start`].
    pub fn get() -> Option<ChildIo> {
        std::env::var(CHILD_ENV).ok().map(|args| ChildIo { args })
    }

    pub fn say(&self, key: &str, value: impl std::fmt::Display) {
        let mut out = std::io::stdout().lock();
        // libtest has printed "test NAME ... " without a newline: start a
        // line of our own.
        writeln!(out, "\n@{key} {value}").expect("stdout");
        out.flush().expect("stdout");
    }

    /// Block until the parent sends a line.
    pub fn wait_line(&self) -> String {
        let mut line = String::new();
        std::io::stdin().read_line(&mut line).expect("stdin");
        line.trim().to_owned()
    }
}
