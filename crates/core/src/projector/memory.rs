//! A projector that only keeps the image in memory: for machines with no
//! wgpu adapter at all, and for tests that need a projector whose display
//! latency is known exactly (the screen changes `latency` after `show`, on
//! the given clock).

use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::{Projector, ProjectorError, ProjectorImage, ProjectorInfo, Screen};
use crate::clock::{Clock, SystemClock};

pub struct MemoryProjector {
    info: ProjectorInfo,
    screen: Arc<MemoryScreen>,
    settle: Duration,
}

/// Display timing of a [`MemoryProjector`].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MemoryTiming {
    /// Waited at the end of every `show`, like a real projector's settle time.
    pub settle: Duration,
    /// Time from `show` until the screen shows the new image: a simulated
    /// projector latency, what calibration measures.
    pub latency: Duration,
}

/// What a [`MemoryProjector`] shows at the clock's current time.
pub struct MemoryScreen {
    clock: Arc<dyn Clock>,
    latency: Duration,
    /// Frames by the time they were shown, oldest first; the first entry is
    /// on screen from the start.
    frames: Mutex<Vec<(Duration, ProjectorImage)>>,
}

impl MemoryScreen {
    fn visible(&self, frames: &mut Vec<(Duration, ProjectorImage)>) -> ProjectorImage {
        let now = self.clock.now();
        // The newest frame whose latency has passed is on screen; older
        // ones can never be again.
        let on_screen = frames
            .iter()
            .rposition(|(shown, _)| *shown + self.latency <= now)
            .unwrap_or(0);
        frames.drain(..on_screen);
        frames[0].1.clone()
    }
}

impl Screen for MemoryScreen {
    fn capture_screen(&self) -> Result<ProjectorImage, ProjectorError> {
        let mut frames = self
            .frames
            .lock()
            .map_err(|_| ProjectorError::Backend("memory projector lock poisoned".into()))?;
        Ok(self.visible(&mut frames))
    }
}

impl MemoryProjector {
    /// A `width` x `height` projector showing black, with no settle time or
    /// latency.
    pub fn new(width: usize, height: usize) -> Self {
        Self::with_timing(
            width,
            height,
            MemoryTiming::default(),
            Arc::new(SystemClock::new()),
        )
    }

    pub fn with_timing(
        width: usize,
        height: usize,
        timing: MemoryTiming,
        clock: Arc<dyn Clock>,
    ) -> Self {
        MemoryProjector {
            info: ProjectorInfo {
                name: "memory".into(),
                width,
                height,
            },
            screen: Arc::new(MemoryScreen {
                latency: timing.latency,
                frames: Mutex::new(vec![(
                    clock.now(),
                    ProjectorImage::filled(width, height, 0),
                )]),
                clock,
            }),
            settle: timing.settle,
        }
    }

    pub fn screen(&self) -> Arc<dyn Screen> {
        self.screen.clone()
    }
}

impl Projector for MemoryProjector {
    fn info(&self) -> &ProjectorInfo {
        &self.info
    }

    fn show(&mut self, image: &ProjectorImage) -> Result<(), ProjectorError> {
        self.info.check_image(image)?;
        {
            let mut frames =
                self.screen.frames.lock().map_err(|_| {
                    ProjectorError::Backend("memory projector lock poisoned".into())
                })?;
            // Drop what can no longer be seen before queueing the new frame.
            self.screen.visible(&mut frames);
            frames.push((self.screen.clock.now(), image.clone()));
        }
        self.screen.clock.sleep(self.settle);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicU64, Ordering};

    /// A clock that only moves when slept on, in nanoseconds.
    struct StepClock(AtomicU64);

    impl Clock for StepClock {
        fn now(&self) -> Duration {
            Duration::from_nanos(self.0.load(Ordering::SeqCst))
        }
        fn sleep(&self, d: Duration) {
            self.0.fetch_add(d.as_nanos() as u64, Ordering::SeqCst);
        }
    }

    fn grey(v: u8) -> ProjectorImage {
        ProjectorImage::filled(4, 3, v)
    }

    #[test]
    fn shows_image_at_once_without_latency() {
        let mut p = MemoryProjector::new(4, 3);
        let screen = p.screen();
        assert_eq!(screen.capture_screen().unwrap(), grey(0));
        let img = ProjectorImage {
            width: 4,
            height: 3,
            data: (0..12).collect(),
        };
        p.show(&img).unwrap();
        assert_eq!(screen.capture_screen().unwrap(), img);
    }

    #[test]
    fn latency_delays_the_screen_and_settle_advances_the_clock() {
        let clock = Arc::new(StepClock(AtomicU64::new(0)));
        let timing = MemoryTiming {
            settle: Duration::from_millis(10),
            latency: Duration::from_millis(50),
        };
        let mut p = MemoryProjector::with_timing(4, 3, timing, clock.clone());
        let screen = p.screen();
        p.show(&grey(200)).unwrap();
        assert_eq!(
            clock.now(),
            Duration::from_millis(10),
            "show waits its settle time"
        );
        assert_eq!(
            screen.capture_screen().unwrap(),
            grey(0),
            "10 ms < 50 ms latency"
        );
        clock.sleep(Duration::from_millis(39));
        assert_eq!(
            screen.capture_screen().unwrap(),
            grey(0),
            "49 ms after show"
        );
        clock.sleep(Duration::from_millis(1));
        assert_eq!(
            screen.capture_screen().unwrap(),
            grey(200),
            "50 ms after show"
        );
    }

    #[test]
    fn frames_shown_within_the_latency_appear_in_order() {
        let clock = Arc::new(StepClock(AtomicU64::new(0)));
        let timing = MemoryTiming {
            settle: Duration::ZERO,
            latency: Duration::from_millis(30),
        };
        let mut p = MemoryProjector::with_timing(4, 3, timing, clock.clone());
        let screen = p.screen();
        p.show(&grey(1)).unwrap();
        clock.sleep(Duration::from_millis(20));
        p.show(&grey(2)).unwrap();
        clock.sleep(Duration::from_millis(15)); // t = 35: first frame visible
        assert_eq!(screen.capture_screen().unwrap(), grey(1));
        clock.sleep(Duration::from_millis(15)); // t = 50: second frame visible
        assert_eq!(screen.capture_screen().unwrap(), grey(2));
    }

    #[test]
    fn wrong_size_is_refused_with_both_sizes() {
        let mut p = MemoryProjector::new(4, 3);
        let err = p.show(&ProjectorImage::filled(3, 4, 9)).unwrap_err();
        assert!(matches!(
            err,
            ProjectorError::SizeMismatch {
                got_w: 3,
                got_h: 4,
                want_w: 4,
                want_h: 3
            }
        ));
        let bad = ProjectorImage {
            width: 4,
            height: 3,
            data: vec![0; 5],
        };
        assert!(p.show(&bad).unwrap_err().to_string().contains("5 bytes"));
    }
}
