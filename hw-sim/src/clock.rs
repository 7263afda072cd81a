//! The rig's time: real (the host's monotonic clock) or virtual.
//!
//! One clock is shared by everything in a simulated rig (camera exposures,
//! projector settle waits, the capture engine), so it is a cheap `Clone`
//! handle and thread-safe.
//!
//! Virtual time advances only when someone waits: `sleep(d)` returns at once
//! and moves the clock to `max(now, start + d)`, where `start` is the time at
//! which that sleep began. Waits that overlap (a projector settling while a
//! camera thread waits for a frame) therefore overlap in virtual time as they
//! would in real time, instead of adding up.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Clone, Debug)]
pub struct SimClock {
    inner: Arc<Inner>,
}

#[derive(Debug)]
enum Inner {
    RealTime { origin: Instant },
    Virtual { now_ns: AtomicU64 },
}

fn to_ns(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

impl SimClock {
    /// The host's monotonic clock; `sleep` really sleeps.
    pub fn real_time() -> Self {
        SimClock {
            inner: Arc::new(Inner::RealTime {
                origin: Instant::now(),
            }),
        }
    }

    /// A virtual clock starting at zero; `sleep` returns immediately.
    pub fn virtual_time() -> Self {
        SimClock {
            inner: Arc::new(Inner::Virtual {
                now_ns: AtomicU64::new(0),
            }),
        }
    }

    pub fn is_virtual(&self) -> bool {
        matches!(*self.inner, Inner::Virtual { .. })
    }

    /// Time since the clock's origin.
    pub fn now(&self) -> Duration {
        match &*self.inner {
            Inner::RealTime { origin } => origin.elapsed(),
            Inner::Virtual { now_ns } => Duration::from_nanos(now_ns.load(Ordering::SeqCst)),
        }
    }

    /// Let `d` pass: really, or by advancing virtual time (see module docs).
    pub fn sleep(&self, d: Duration) {
        match &*self.inner {
            Inner::RealTime { .. } => std::thread::sleep(d),
            Inner::Virtual { now_ns } => {
                let start = now_ns.load(Ordering::SeqCst);
                now_ns.fetch_max(start.saturating_add(to_ns(d)), Ordering::SeqCst);
            }
        }
    }

    /// `sleep` for a duration in seconds; negative or NaN waits nothing.
    pub fn sleep_s(&self, seconds: f64) {
        if seconds.is_finite() && seconds > 0.0 {
            self.sleep(Duration::from_secs_f64(seconds.min(1e9)));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn virtual_sleep_advances_instantly() {
        let c = SimClock::virtual_time();
        let wall = Instant::now();
        c.sleep(Duration::from_secs(3600));
        assert_eq!(c.now(), Duration::from_secs(3600));
        c.sleep_s(0.5);
        assert_eq!(c.now(), Duration::from_millis(3_600_500));
        assert!(wall.elapsed() < Duration::from_secs(1));
    }

    #[test]
    fn clones_share_time() {
        let a = SimClock::virtual_time();
        let b = a.clone();
        b.sleep(Duration::from_millis(7));
        assert_eq!(a.now(), Duration::from_millis(7));
    }

    #[test]
    fn bad_durations_wait_nothing() {
        let c = SimClock::virtual_time();
        c.sleep_s(-1.0);
        c.sleep_s(f64::NAN);
        assert_eq!(c.now(), Duration::ZERO);
    }

    #[test]
    fn real_time_really_sleeps() {
        let c = SimClock::real_time();
        let t0 = c.now();
        c.sleep(Duration::from_millis(20));
        assert!(c.now() - t0 >= Duration::from_millis(20));
        assert!(!c.is_virtual());
    }
}
