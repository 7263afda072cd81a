//! Telling the service manager how the daemon is doing: the `sd_notify`
//! datagram protocol (READY, STATUS, STOPPING) and the watchdog.
//!
//! Hand-written rather than through the `sd-notify` crate because that crate
//! cannot reach abstract-namespace sockets (`NOTIFY_SOCKET=@name`, which
//! containers and some service managers hand out) and refuses the watchdog
//! unless `WATCHDOG_PID` is set, while `sd_watchdog_enabled(3)` treats an
//! absent `WATCHDOG_PID` as "this process".
//!
//! The watchdog is only worth having if a wedged capture stops the pings, so
//! nothing here pings on a timer of its own: the capture engine calls
//! [`Watchdog::alive`] once per frame, and the engine's idle loop calls it on
//! every [`Watchdog::idle_tick`] while no capture runs. An exposure may be
//! longer than `WatchdogSec=`, so before each step (settle, exposure) the
//! engine says how long it should take ([`Watchdog::alive_for`]) and the idle
//! loop keeps pinging ([`Watchdog::pulse`]) only until that has passed. If
//! either loop hangs, or a step overruns its own length, the pings stop and
//! systemd restarts the service after `WatchdogSec=`.
//!
//! Logs: under systemd, stderr is a stream to the journal, which keeps each
//! line as one opaque MESSAGE. [`journald_layer`] instead sends every event
//! natively, with its fields and those of the spans around it (scan id,
//! pattern, frame) as journal fields, so `journalctl SCAN=...` finds them.

use std::ffi::{OsStr, OsString};
use std::os::fd::AsFd;
use std::os::linux::net::SocketAddrExt;
use std::os::unix::ffi::OsStrExt;
use std::os::unix::fs::MetadataExt;
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// The idle tick used when no watchdog is configured: the idle loop still
/// wakes up now and then (cheaply), it just has no one to tell.
const IDLE_TICK_WITHOUT_WATCHDOG: Duration = Duration::from_secs(5);

#[derive(Debug, thiserror::Error)]
pub enum NotifyError {
    #[error("NOTIFY_SOCKET={0:?} is neither an absolute socket path nor an abstract name starting with '@'")]
    UnsupportedAddress(OsString),
    #[error("NOTIFY_SOCKET={value:?}: {source}")]
    BadAddress {
        value: OsString,
        source: std::io::Error,
    },
    #[error("cannot create a datagram socket for NOTIFY_SOCKET: {0}")]
    Socket(std::io::Error),
    #[error("sending {message:?} to NOTIFY_SOCKET={socket:?}: {source}")]
    Send {
        message: String,
        socket: OsString,
        source: std::io::Error,
    },
    #[error("WATCHDOG_USEC={0:?} is not a positive whole number of microseconds")]
    BadWatchdogUsec(String),
    #[error("WATCHDOG_PID={0:?} is not a process id")]
    BadWatchdogPid(String),
}

/// Sends notifications to the service manager, or does nothing when the
/// process was not started with `NOTIFY_SOCKET` (run by hand, in tests).
/// Cheap to clone; safe to use from any thread.
#[derive(Clone, Debug)]
pub struct Notifier {
    target: Option<Arc<Target>>,
}

#[derive(Debug)]
struct Target {
    socket: UnixDatagram,
    addr: SocketAddr,
    /// As given, for error messages.
    name: OsString,
}

impl Notifier {
    /// From `NOTIFY_SOCKET`. Unset or empty means "not supervised".
    pub fn from_env() -> Result<Self, NotifyError> {
        match std::env::var_os("NOTIFY_SOCKET") {
            Some(value) if !value.is_empty() => Self::to_socket(&value),
            _ => Ok(Self::disabled()),
        }
    }

    /// A notifier that sends nothing.
    pub fn disabled() -> Self {
        Notifier { target: None }
    }

    /// A notifier for the socket named as `NOTIFY_SOCKET` names it: an
    /// absolute path, or `@name` for the abstract namespace.
    pub fn to_socket(value: &OsStr) -> Result<Self, NotifyError> {
        let bytes = value.as_bytes();
        let addr = match bytes.first() {
            Some(b'@') => SocketAddr::from_abstract_name(&bytes[1..]),
            Some(b'/') => SocketAddr::from_pathname(value),
            _ => return Err(NotifyError::UnsupportedAddress(value.to_owned())),
        }
        .map_err(|source| NotifyError::BadAddress {
            value: value.to_owned(),
            source,
        })?;
        let socket = UnixDatagram::unbound().map_err(NotifyError::Socket)?;
        Ok(Notifier {
            target: Some(Arc::new(Target {
                socket,
                addr,
                name: value.to_owned(),
            })),
        })
    }

    pub fn is_enabled(&self) -> bool {
        self.target.is_some()
    }

    /// Startup is finished: the listener is bound and requests are served.
    /// With `Type=notify`, systemd holds dependent units until this arrives.
    pub fn ready(&self, status: &str) -> Result<(), NotifyError> {
        self.send(&format!("READY=1\nSTATUS={}\n", one_line(status)))
    }

    /// A one-line human status, shown by `systemctl status scatterscan`.
    pub fn status(&self, status: &str) -> Result<(), NotifyError> {
        self.send(&format!("STATUS={}\n", one_line(status)))
    }

    /// Shutdown has begun (so systemd does not mistake a slow, orderly stop
    /// for a hang).
    pub fn stopping(&self, status: &str) -> Result<(), NotifyError> {
        self.send(&format!("STOPPING=1\nSTATUS={}\n", one_line(status)))
    }

    fn send(&self, message: &str) -> Result<(), NotifyError> {
        let Some(target) = &self.target else {
            return Ok(());
        };
        target
            .socket
            .send_to_addr(message.as_bytes(), &target.addr)
            .map(|_| ())
            .map_err(|source| NotifyError::Send {
                message: message.trim_end().to_owned(),
                socket: target.name.clone(),
                source,
            })
    }
}

/// systemd reads one `KEY=value` per line, so a status with a line break in
/// it (an error chain, say) would turn its tail into bogus assignments.
fn one_line(status: &str) -> String {
    status
        .chars()
        .map(|c| if c == '\n' || c == '\r' { ' ' } else { c })
        .collect()
}

/// The service watchdog. Cheap to clone; every clone feeds the same dog.
#[derive(Clone, Debug)]
pub struct Watchdog {
    inner: Option<Arc<Dog>>,
}

#[derive(Debug)]
struct Dog {
    notifier: Notifier,
    timeout: Duration,
    /// At most one ping per this interval, so `alive()` per frame stays a
    /// clock read and an atomic load.
    min_gap: Duration,
    origin: Instant,
    /// Microseconds since `origin` of the last ping sent; `u64::MAX` = none.
    last_ping_us: AtomicU64,
    /// Microseconds since `origin` until which [`Watchdog::pulse`] pings:
    /// the end of the step announced last by [`Watchdog::alive_for`].
    busy_until_us: AtomicU64,
    warned: AtomicBool,
}

impl Watchdog {
    /// From `WATCHDOG_USEC` (and `WATCHDOG_PID`, which, when set, must be
    /// this process: otherwise the watchdog is someone else's and stays off).
    pub fn from_env(notifier: &Notifier) -> Result<Self, NotifyError> {
        let usec = std::env::var("WATCHDOG_USEC").ok();
        let pid = std::env::var("WATCHDOG_PID").ok();
        Self::from_values(notifier, usec.as_deref(), pid.as_deref())
    }

    /// As [`Watchdog::from_env`], with the variables' values passed in.
    pub fn from_values(
        notifier: &Notifier,
        watchdog_usec: Option<&str>,
        watchdog_pid: Option<&str>,
    ) -> Result<Self, NotifyError> {
        let Some(usec) = watchdog_usec.filter(|s| !s.is_empty()) else {
            return Ok(Self::disabled());
        };
        let usec: u64 = match usec.trim().parse() {
            Ok(n) if n > 0 => n,
            _ => return Err(NotifyError::BadWatchdogUsec(usec.to_owned())),
        };
        if let Some(pid) = watchdog_pid.filter(|s| !s.is_empty()) {
            let pid: u32 = pid
                .trim()
                .parse()
                .map_err(|_| NotifyError::BadWatchdogPid(pid.to_owned()))?;
            if pid != std::process::id() {
                return Ok(Self::disabled());
            }
        }
        if !notifier.is_enabled() {
            return Ok(Self::disabled());
        }
        Ok(Self::with_timeout(notifier, Duration::from_micros(usec)))
    }

    /// A watchdog that must hear from the work loop at least every `timeout`.
    pub fn with_timeout(notifier: &Notifier, timeout: Duration) -> Self {
        Watchdog {
            inner: Some(Arc::new(Dog {
                notifier: notifier.clone(),
                timeout,
                // sd_watchdog_enabled(3) asks for pings at half the timeout;
                // a quarter leaves a frame that long to arrive before the
                // half is missed.
                min_gap: timeout / 4,
                origin: Instant::now(),
                last_ping_us: AtomicU64::new(u64::MAX),
                busy_until_us: AtomicU64::new(0),
                warned: AtomicBool::new(false),
            })),
        }
    }

    /// A watchdog that never pings (no service manager asked for one).
    pub fn disabled() -> Self {
        Watchdog { inner: None }
    }

    /// The service manager's deadline, when there is one.
    pub fn timeout(&self) -> Option<Duration> {
        self.inner.as_ref().map(|dog| dog.timeout)
    }

    /// How often an idle work loop should wake up and call [`Watchdog::alive`].
    pub fn idle_tick(&self) -> Duration {
        match &self.inner {
            Some(dog) => dog.min_gap.max(Duration::from_millis(1)),
            None => IDLE_TICK_WITHOUT_WATCHDOG,
        }
    }

    /// The work loop made progress (a frame arrived, or the idle loop woke
    /// up). Sends `WATCHDOG=1` unless one went out in the last quarter of
    /// the timeout. Never blocks and never fails the caller: a lost ping is
    /// the service manager's to judge, and it is logged once.
    pub fn alive(&self) {
        let Some(dog) = &self.inner else {
            return;
        };
        let now_us = micros(dog.origin.elapsed());
        let last = dog.last_ping_us.load(Ordering::Relaxed);
        if last != u64::MAX && now_us.saturating_sub(last) < micros(dog.min_gap) {
            return;
        }
        // Only one of several racing callers sends.
        if dog
            .last_ping_us
            .compare_exchange(last, now_us, Ordering::Relaxed, Ordering::Relaxed)
            .is_err()
        {
            return;
        }
        if let Err(err) = dog.notifier.send("WATCHDOG=1\n") {
            if !dog.warned.swap(true, Ordering::Relaxed) {
                tracing::warn!(error = %err, "watchdog ping failed; systemd may restart the service");
            }
        }
    }

    /// The work loop is alive and starts a step that should take up to
    /// `expected` (an exposure, a settle time) without a chance to call
    /// [`Watchdog::alive`]: pings as `alive` does, and lets
    /// [`Watchdog::pulse`] go on pinging until `expected` has passed. A step
    /// that overruns falls silent like a wedged loop, and the service
    /// manager steps in one timeout later.
    pub fn alive_for(&self, expected: Duration) {
        let Some(dog) = &self.inner else {
            return;
        };
        let until = micros(dog.origin.elapsed()).saturating_add(micros(expected));
        dog.busy_until_us.store(until, Ordering::Relaxed);
        self.alive();
    }

    /// From a loop that runs beside the work (the idle loop during a
    /// capture): pings only while the step announced by
    /// [`Watchdog::alive_for`] is within its expected length.
    pub fn pulse(&self) {
        let Some(dog) = &self.inner else {
            return;
        };
        if micros(dog.origin.elapsed()) < dog.busy_until_us.load(Ordering::Relaxed) {
            self.alive();
        }
    }
}

fn micros(d: Duration) -> u64 {
    u64::try_from(d.as_micros()).unwrap_or(u64::MAX - 1)
}

/// Whether stderr is the service manager's journal stream: systemd sets
/// `JOURNAL_STREAM=DEVICE:INODE` for it, and a child that inherited the
/// variable but has its stderr elsewhere must not log to the journal.
pub fn stderr_is_journal() -> bool {
    match std::env::var("JOURNAL_STREAM") {
        Ok(value) => is_same_stream(&value, &std::io::stderr()),
        Err(_) => false,
    }
}

/// Whether `stream` is the file `JOURNAL_STREAM` names (`DEVICE:INODE`).
pub fn is_same_stream(journal_stream: &str, stream: &impl AsFd) -> bool {
    let Some((dev, ino)) = journal_stream.trim().split_once(':') else {
        return false;
    };
    let (Ok(dev), Ok(ino)) = (dev.parse::<u64>(), ino.parse::<u64>()) else {
        return false;
    };
    let Ok(fd) = stream.as_fd().try_clone_to_owned() else {
        return false;
    };
    match std::fs::File::from(fd).metadata() {
        Ok(m) => m.dev() == dev && m.ino() == ino,
        Err(_) => false,
    }
}

/// A `tracing` layer that writes to journald natively, when stderr is the
/// journal stream (else `None`: log as text to stderr). Field names are
/// upper-cased and not prefixed: a `scan` span field becomes `SCAN=`,
/// `pattern` becomes `PATTERN=`; `SYSLOG_IDENTIFIER=scatterscan`.
pub fn journald_layer() -> Option<tracing_journald::Layer> {
    if !stderr_is_journal() {
        return None;
    }
    match tracing_journald::layer() {
        Ok(layer) => Some(
            layer
                .with_field_prefix(None)
                .with_syslog_identifier("scatterscan".to_string()),
        ),
        Err(e) => {
            // Logging is not up yet: say it the only way there is.
            eprintln!("journald socket unusable ({e}); logging to stderr as text");
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn listener() -> (tempfile::TempDir, UnixDatagram, Notifier) {
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("notify.sock");
        let sock = UnixDatagram::bind(&path).expect("bind");
        sock.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let notifier = Notifier::to_socket(path.as_os_str()).expect("notifier");
        (dir, sock, notifier)
    }

    fn recv(sock: &UnixDatagram) -> String {
        let mut buf = [0u8; 4096];
        let n = sock.recv(&mut buf).expect("a datagram");
        String::from_utf8(buf[..n].to_vec()).expect("utf-8")
    }

    #[test]
    fn ready_and_status_are_protocol_lines() {
        let (_dir, sock, notifier) = listener();
        notifier.ready("listening on 127.0.0.1:7878").unwrap();
        assert_eq!(recv(&sock), "READY=1\nSTATUS=listening on 127.0.0.1:7878\n");
        notifier
            .status("scan 3: pattern 2/128\nsecond line")
            .unwrap();
        assert_eq!(recv(&sock), "STATUS=scan 3: pattern 2/128 second line\n");
        notifier.stopping("shutting down").unwrap();
        assert_eq!(recv(&sock), "STOPPING=1\nSTATUS=shutting down\n");
    }

    #[test]
    fn abstract_socket_names_reach_the_abstract_namespace() {
        let name = format!("scatterscan-test-{}", std::process::id());
        let addr = SocketAddr::from_abstract_name(name.as_bytes()).unwrap();
        let sock = UnixDatagram::bind_addr(&addr).expect("bind abstract");
        sock.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let notifier = Notifier::to_socket(OsStr::new(&format!("@{name}"))).unwrap();
        notifier.status("hello").unwrap();
        assert_eq!(recv(&sock), "STATUS=hello\n");
    }

    #[test]
    fn relative_socket_names_are_refused() {
        let err = Notifier::to_socket(OsStr::new("notify.sock")).unwrap_err();
        assert!(err.to_string().contains("notify.sock"), "{err}");
    }

    #[test]
    fn a_missing_socket_is_an_error_naming_it() {
        let notifier = Notifier::to_socket(OsStr::new("/nonexistent/scatterscan.sock")).unwrap();
        let err = notifier.status("x").unwrap_err();
        assert!(
            err.to_string().contains("/nonexistent/scatterscan.sock"),
            "{err}"
        );
    }

    #[test]
    fn journal_stream_must_name_the_very_file() {
        let dir = tempfile::tempdir().unwrap();
        let file = std::fs::File::create(dir.path().join("stderr")).unwrap();
        let other = std::fs::File::create(dir.path().join("other")).unwrap();
        let m = file.metadata().unwrap();
        let value = format!("{}:{}", m.dev(), m.ino());
        assert!(is_same_stream(&value, &file));
        assert!(
            !is_same_stream(&value, &other),
            "an inherited JOURNAL_STREAM for another file"
        );
        assert!(!is_same_stream("garbage", &file));
        assert!(!is_same_stream(&format!("{}:x", m.dev()), &file));
    }

    #[test]
    fn disabled_notifier_sends_nothing_and_succeeds() {
        let notifier = Notifier::disabled();
        assert!(!notifier.is_enabled());
        notifier.ready("x").unwrap();
    }

    #[test]
    fn watchdog_values_are_validated() {
        let (_dir, _sock, notifier) = listener();
        assert!(Watchdog::from_values(&notifier, None, None)
            .unwrap()
            .timeout()
            .is_none());
        let own = std::process::id().to_string();
        let dog = Watchdog::from_values(&notifier, Some("2000000"), Some(&own)).unwrap();
        assert_eq!(dog.timeout(), Some(Duration::from_secs(2)));
        assert_eq!(dog.idle_tick(), Duration::from_millis(500));
        // WATCHDOG_PID may be absent: then the watchdog is ours.
        let dog = Watchdog::from_values(&notifier, Some("2000000"), None).unwrap();
        assert_eq!(dog.timeout(), Some(Duration::from_secs(2)));
        // Someone else's watchdog (inherited from a parent) stays off.
        let other = (std::process::id() + 1).to_string();
        let dog = Watchdog::from_values(&notifier, Some("2000000"), Some(&other)).unwrap();
        assert!(dog.timeout().is_none());
        for bad in ["0", "-5", "2s", "1e6"] {
            let err = Watchdog::from_values(&notifier, Some(bad), None).unwrap_err();
            assert!(err.to_string().contains(bad), "{err}");
        }
        let err = Watchdog::from_values(&notifier, Some("1000"), Some("me")).unwrap_err();
        assert!(err.to_string().contains("\"me\""), "{err}");
        // No socket to ping: nothing to do.
        let dog = Watchdog::from_values(&Notifier::disabled(), Some("2000000"), None).unwrap();
        assert!(dog.timeout().is_none());
    }

    #[test]
    fn alive_pings_at_most_once_per_quarter_timeout() {
        let (_dir, sock, notifier) = listener();
        let dog = Watchdog::with_timeout(&notifier, Duration::from_secs(2));
        // The first call always pings; a burst right after it does not.
        for _ in 0..1000 {
            dog.alive();
        }
        assert_eq!(recv(&sock), "WATCHDOG=1\n");
        sock.set_nonblocking(true).unwrap();
        let mut buf = [0u8; 64];
        assert!(sock.recv(&mut buf).is_err(), "burst must be rate limited");
        // After a quarter of the timeout, a clone (the idle loop's) pings.
        std::thread::sleep(Duration::from_millis(550));
        dog.clone().alive();
        sock.set_nonblocking(false).unwrap();
        assert_eq!(recv(&sock), "WATCHDOG=1\n");
    }

    #[test]
    fn pulse_covers_an_announced_step_and_no_longer() {
        let (_dir, sock, notifier) = listener();
        let dog = Watchdog::with_timeout(&notifier, Duration::from_millis(200));
        let quiet = |sock: &UnixDatagram| {
            sock.set_nonblocking(true).unwrap();
            let mut buf = [0u8; 64];
            let none = sock.recv(&mut buf).is_err();
            sock.set_nonblocking(false).unwrap();
            none
        };
        // No step announced: the loop beside the work has nothing to cover.
        dog.pulse();
        assert!(quiet(&sock));
        dog.alive_for(Duration::from_millis(300));
        assert_eq!(recv(&sock), "WATCHDOG=1\n");
        std::thread::sleep(Duration::from_millis(80));
        dog.clone().pulse();
        assert_eq!(recv(&sock), "WATCHDOG=1\n", "within the step");
        // The step overran (a wedged camera): the pulses stop.
        std::thread::sleep(Duration::from_millis(300));
        dog.pulse();
        assert!(quiet(&sock), "past the step");
    }

    #[test]
    fn a_silent_work_loop_sends_no_pings() {
        let (_dir, sock, notifier) = listener();
        let dog = Watchdog::with_timeout(&notifier, Duration::from_millis(40));
        dog.alive();
        assert_eq!(recv(&sock), "WATCHDOG=1\n");
        // Nobody calls alive(): nothing may arrive, however long we wait.
        std::thread::sleep(Duration::from_millis(200));
        sock.set_nonblocking(true).unwrap();
        let mut buf = [0u8; 64];
        assert!(sock.recv(&mut buf).is_err());
    }
}
