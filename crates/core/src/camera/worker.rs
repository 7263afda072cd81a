//! A camera on a thread of its own, driven from async code.
//!
//! Camera SDK calls block (an exposure of seconds, a register write that
//! times out), so the [`Camera`] lives on a dedicated std thread and the
//! async side sends it requests over a channel and awaits a oneshot reply:
//! a tokio worker thread is never blocked.
//!
//! Guarantees:
//! * every call is bounded in time: `capture` by its exposure plus
//!   `capture_slack`, the others by `call_timeout`. A camera that does not
//!   answer in time is declared lost; later calls fail at once instead of
//!   queueing behind the stuck one.
//! * a camera that panics becomes an error (`Device`, then `Disconnected`
//!   for every later call), never a hang or a crashed process.
//! * frame ids strictly increase between `configure` calls (some backends
//!   restart ids when the stream restarts); a frame that does not is
//!   refused as stale. Together with the [`Camera::capture`] contract this
//!   means a capture never returns a frame exposed before it was requested.
//! * dropping the worker closes the channel; the thread finishes the call in
//!   progress, drops the camera and exits. `shutdown` does the same and
//!   waits (bounded) for it.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::Duration;

use tokio::sync::oneshot;

use super::{Camera, CameraError, CameraInfo, CameraSettings, RawFrame};

/// Time limits of a [`CameraWorker`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WorkerOptions {
    /// Limit for `info` and `configure`.
    pub call_timeout: Duration,
    /// A capture may take its exposure plus this long.
    pub capture_slack: Duration,
    /// How long `shutdown` waits for the thread to let go of the camera.
    pub shutdown_timeout: Duration,
}

impl Default for WorkerOptions {
    fn default() -> Self {
        WorkerOptions {
            call_timeout: Duration::from_secs(10),
            capture_slack: Duration::from_secs(10),
            shutdown_timeout: Duration::from_secs(5),
        }
    }
}

enum Request {
    Info(oneshot::Sender<Result<CameraInfo, CameraError>>),
    Configure(CameraSettings, oneshot::Sender<Result<(), CameraError>>),
    Capture(f64, oneshot::Sender<Result<RawFrame, CameraError>>),
}

pub struct CameraWorker {
    id: String,
    info: CameraInfo,
    tx: Option<mpsc::Sender<Request>>,
    done: Option<oneshot::Receiver<()>>,
    lost: AtomicBool,
    options: WorkerOptions,
}

fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

/// The worker thread: serve requests until the channel closes.
fn serve(
    mut camera: Option<Box<dyn Camera>>,
    id: String,
    rx: mpsc::Receiver<Request>,
    done: oneshot::Sender<()>,
) {
    let mut last_frame_id: Option<u64> = None;
    let mut lost_why = String::new();
    while let Ok(req) = rx.recv() {
        let Some(cam) = camera.as_mut() else {
            let e = CameraError::Disconnected {
                camera: id.clone(),
                why: lost_why.clone(),
            };
            match req {
                Request::Info(r) => drop(r.send(Err(e))),
                Request::Configure(_, r) => drop(r.send(Err(e))),
                Request::Capture(_, r) => drop(r.send(Err(e))),
            }
            continue;
        };
        let panicked = |p: Box<dyn std::any::Any + Send>| CameraError::Device {
            camera: id.clone(),
            why: format!("camera driver panicked: {}", panic_message(p.as_ref())),
        };
        let failed = match req {
            Request::Info(reply) => {
                let r = catch_unwind(AssertUnwindSafe(|| cam.info().clone())).map_err(panicked);
                let failed = r.is_err();
                let _ = reply.send(r);
                failed
            }
            Request::Configure(settings, reply) => {
                let r = catch_unwind(AssertUnwindSafe(|| cam.configure(&settings)));
                let failed = r.is_err();
                if matches!(r, Ok(Ok(()))) {
                    last_frame_id = None;
                }
                let _ = reply.send(r.unwrap_or_else(|p| Err(panicked(p))));
                failed
            }
            Request::Capture(exposure_s, reply) => {
                let _span = tracing::debug_span!("frame", camera = %id, exposure_s).entered();
                let r = catch_unwind(AssertUnwindSafe(|| cam.capture(exposure_s)));
                let failed = r.is_err();
                let r = match r {
                    Ok(Ok(frame)) => {
                        if last_frame_id.is_some_and(|prev| {
                            !super::frame_id_is_newer(frame.meta.frame_id, prev)
                        }) {
                            Err(CameraError::Device {
                                camera: id.clone(),
                                why: format!(
                                    "stale frame: id {} is not newer than the last frame returned ({})",
                                    frame.meta.frame_id,
                                    last_frame_id.unwrap_or_default()
                                ),
                            })
                        } else {
                            last_frame_id = Some(frame.meta.frame_id);
                            Ok(frame)
                        }
                    }
                    Ok(Err(e)) => Err(e),
                    Err(p) => Err(panicked(p)),
                };
                let _ = reply.send(r);
                failed
            }
        };
        if failed {
            lost_why = "the camera driver panicked earlier; reopen the camera".into();
            tracing::error!(camera = %id, "camera driver panicked; camera dropped");
            // Dropping a driver that just panicked may panic again.
            if let Some(c) = camera.take() {
                let _ = catch_unwind(AssertUnwindSafe(move || drop(c)));
            }
        }
    }
    if let Some(c) = camera.take() {
        let _ = catch_unwind(AssertUnwindSafe(move || drop(c)));
    }
    let _ = done.send(());
}

impl CameraWorker {
    /// Move `camera` onto a new thread.
    pub fn spawn(camera: Box<dyn Camera>) -> Result<CameraWorker, CameraError> {
        Self::spawn_with(camera, WorkerOptions::default())
    }

    pub fn spawn_with(
        camera: Box<dyn Camera>,
        options: WorkerOptions,
    ) -> Result<CameraWorker, CameraError> {
        let info = camera.info().clone();
        let id = info.id.clone();
        let (tx, rx) = mpsc::channel();
        let (done_tx, done_rx) = oneshot::channel();
        let thread_id = id.clone();
        std::thread::Builder::new()
            .name(format!("camera {id}"))
            .spawn(move || serve(Some(camera), thread_id, rx, done_tx))
            .map_err(|e| CameraError::Device {
                camera: id.clone(),
                why: format!("cannot start the camera thread: {e}"),
            })?;
        Ok(CameraWorker {
            id,
            info,
            tx: Some(tx),
            done: Some(done_rx),
            lost: AtomicBool::new(false),
            options,
        })
    }

    /// The description read when the worker started (no round trip).
    pub fn cached_info(&self) -> &CameraInfo {
        &self.info
    }

    fn lost(&self, why: String) -> CameraError {
        CameraError::Disconnected {
            camera: self.id.clone(),
            why,
        }
    }

    async fn call<T>(
        &self,
        what: &str,
        limit: Duration,
        make: impl FnOnce(oneshot::Sender<Result<T, CameraError>>) -> Request,
    ) -> Result<T, CameraError> {
        if self.lost.load(Ordering::SeqCst) {
            return Err(self.lost(
                "an earlier call got no answer in time; the camera thread is considered stuck"
                    .into(),
            ));
        }
        let (reply, answer) = oneshot::channel();
        let tx = self
            .tx
            .as_ref()
            .ok_or_else(|| self.lost("the camera worker was shut down".into()))?;
        tx.send(make(reply))
            .map_err(|_| self.lost("the camera thread has stopped".into()))?;
        match tokio::time::timeout(limit, answer).await {
            Ok(Ok(r)) => r,
            Ok(Err(_)) => Err(self.lost(format!("the camera thread ended during {what}"))),
            Err(_) => {
                self.lost.store(true, Ordering::SeqCst);
                tracing::error!(camera = %self.id, what, limit_s = limit.as_secs_f64(), "camera call timed out");
                Err(self.lost(format!(
                    "no answer to {what} within {:.1} s",
                    limit.as_secs_f64()
                )))
            }
        }
    }

    pub async fn info(&self) -> Result<CameraInfo, CameraError> {
        self.call("info", self.options.call_timeout, Request::Info)
            .await
    }

    pub async fn configure(&self, settings: CameraSettings) -> Result<(), CameraError> {
        self.call("configure", self.options.call_timeout, |r| {
            Request::Configure(settings, r)
        })
        .await
    }

    /// One frame exposed for `exposure_s`, exposed after this call was made.
    pub async fn capture(&self, exposure_s: f64) -> Result<RawFrame, CameraError> {
        let exposure = if exposure_s.is_finite() && exposure_s > 0.0 {
            Duration::from_secs_f64(exposure_s.min(86_400.0))
        } else {
            Duration::ZERO
        };
        self.call("capture", exposure + self.options.capture_slack, |r| {
            Request::Capture(exposure_s, r)
        })
        .await
    }

    /// Close the camera and wait (at most `shutdown_timeout`) until the
    /// thread has dropped it.
    pub async fn shutdown(mut self) -> Result<(), CameraError> {
        self.tx.take();
        let limit = self.options.shutdown_timeout;
        match self.done.take() {
            Some(done) => match tokio::time::timeout(limit, done).await {
                Ok(_) => Ok(()),
                Err(_) => Err(self.lost(format!(
                    "the camera thread did not let go of the camera within {:.1} s",
                    limit.as_secs_f64()
                ))),
            },
            None => Ok(()),
        }
    }
}

impl Drop for CameraWorker {
    fn drop(&mut self) {
        // Closing the channel ends the thread after its current call; not
        // joined here, so dropping never blocks an async thread.
        self.tx.take();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{FrameMeta, FrameStatus, PixelFormat};
    use std::sync::atomic::AtomicU64;
    use std::sync::Arc;
    use std::time::Instant;

    #[derive(Clone, Copy)]
    enum Behaviour {
        Normal,
        Panic,
        Hang(Duration),
        RepeatId,
        /// GigE Vision 1.x: 16-bit block ids, 65535 then 1.
        Wrap16,
    }

    struct TestCamera {
        info: CameraInfo,
        behaviour: Behaviour,
        next_id: u64,
        dropped: Arc<AtomicBool>,
        captures: Arc<AtomicU64>,
    }

    impl Drop for TestCamera {
        fn drop(&mut self) {
            self.dropped.store(true, Ordering::SeqCst);
        }
    }

    impl Camera for TestCamera {
        fn info(&self) -> &CameraInfo {
            &self.info
        }
        fn configure(&mut self, _settings: &CameraSettings) -> Result<(), CameraError> {
            Ok(())
        }
        fn capture(&mut self, exposure_s: f64) -> Result<RawFrame, CameraError> {
            self.captures.fetch_add(1, Ordering::SeqCst);
            match self.behaviour {
                Behaviour::Panic => panic!("driver bug"),
                Behaviour::Hang(d) => std::thread::sleep(d),
                Behaviour::RepeatId => {}
                Behaviour::Normal => self.next_id += 1,
                Behaviour::Wrap16 => self.next_id = self.next_id % 0xFFFF + 1,
            }
            std::thread::sleep(Duration::from_secs_f64(exposure_s));
            Ok(RawFrame {
                width: 1,
                height: 1,
                format: PixelFormat::Mono { bits: 8 },
                pixels: vec![0],
                meta: FrameMeta {
                    frame_id: self.next_id,
                    exposure_requested_s: exposure_s,
                    exposure_s,
                    gain: 1.0,
                    device_timestamp_ns: 0,
                    host_time: chrono::Utc::now(),
                    status: FrameStatus::Ok,
                },
            })
        }
    }

    fn camera(b: Behaviour) -> (Box<dyn Camera>, Arc<AtomicBool>, Arc<AtomicU64>) {
        let dropped = Arc::new(AtomicBool::new(false));
        let captures = Arc::new(AtomicU64::new(0));
        let cam = TestCamera {
            info: CameraInfo {
                id: "test:0".into(),
                vendor: "test".into(),
                model: "test".into(),
                serial: "T0".into(),
                backend: "test".into(),
                sensor_width: 1,
                sensor_height: 1,
                pixel_formats: vec![PixelFormat::Mono { bits: 8 }],
                exposure_range: (0.0, 10.0),
                gain_range: (1.0, 1.0),
            },
            behaviour: b,
            next_id: if matches!(b, Behaviour::Wrap16) {
                0xFFFD
            } else {
                0
            },
            dropped: dropped.clone(),
            captures: captures.clone(),
        };
        (Box::new(cam), dropped, captures)
    }

    fn quick() -> WorkerOptions {
        WorkerOptions {
            call_timeout: Duration::from_millis(500),
            capture_slack: Duration::from_millis(200),
            shutdown_timeout: Duration::from_secs(2),
        }
    }

    async fn eventually(flag: &AtomicBool) -> bool {
        for _ in 0..200 {
            if flag.load(Ordering::SeqCst) {
                return true;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        false
    }

    #[tokio::test(flavor = "current_thread")]
    async fn a_blocking_capture_does_not_block_the_runtime() {
        let (cam, _, _) = camera(Behaviour::Normal);
        let w = CameraWorker::spawn_with(cam, quick()).unwrap();
        let ticks = Arc::new(AtomicU64::new(0));
        let t = ticks.clone();
        let ticker = tokio::spawn(async move {
            loop {
                t.fetch_add(1, Ordering::SeqCst);
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
        });
        let f = w.capture(0.3).await.unwrap();
        assert_eq!(f.meta.frame_id, 1);
        // On a single-threaded runtime the ticker only runs if the capture
        // await yielded while the camera thread slept for 300 ms.
        assert!(
            ticks.load(Ordering::SeqCst) >= 10,
            "{}",
            ticks.load(Ordering::SeqCst)
        );
        ticker.abort();
        assert_eq!(w.info().await.unwrap().id, "test:0");
        assert_eq!(w.cached_info().serial, "T0");
    }

    #[tokio::test]
    async fn a_panicking_camera_is_an_error_then_lost() {
        let (cam, dropped, _) = camera(Behaviour::Panic);
        // The panic hook may print a backtrace first, which takes a while.
        let options = WorkerOptions {
            capture_slack: Duration::from_secs(20),
            call_timeout: Duration::from_secs(20),
            ..quick()
        };
        let w = CameraWorker::spawn_with(cam, options).unwrap();
        let e = w.capture(0.0).await.unwrap_err();
        assert!(
            matches!(&e, CameraError::Device { why, .. } if why.contains("driver bug")),
            "{e}"
        );
        assert!(eventually(&dropped).await);
        let e = w.capture(0.0).await.unwrap_err();
        assert!(matches!(e, CameraError::Disconnected { .. }), "{e}");
        assert!(w.configure(settings()).await.is_err());
    }

    fn settings() -> CameraSettings {
        CameraSettings {
            roi: None,
            binning: 1,
            pixel_format: PixelFormat::Mono { bits: 8 },
            gain: 1.0,
            black_level: None,
        }
    }

    #[tokio::test]
    async fn a_hung_camera_times_out_and_later_calls_fail_fast() {
        let (cam, _, captures) = camera(Behaviour::Hang(Duration::from_secs(3)));
        let w = CameraWorker::spawn_with(cam, quick()).unwrap();
        let t0 = Instant::now();
        let e = w.capture(0.1).await.unwrap_err();
        assert!(
            e.to_string().contains("no answer to capture within 0.3 s"),
            "{e}"
        );
        assert!(t0.elapsed() < Duration::from_secs(1));
        let t1 = Instant::now();
        assert!(matches!(
            w.capture(0.1).await,
            Err(CameraError::Disconnected { .. })
        ));
        assert!(t1.elapsed() < Duration::from_millis(50));
        // The stuck call was the only one the camera ever saw.
        assert_eq!(captures.load(Ordering::SeqCst), 1);
    }

    #[tokio::test]
    async fn a_repeated_frame_id_is_refused_as_stale() {
        let (cam, _, _) = camera(Behaviour::RepeatId);
        let w = CameraWorker::spawn_with(cam, quick()).unwrap();
        assert!(w.capture(0.0).await.is_ok());
        let e = w.capture(0.0).await.unwrap_err();
        assert!(e.to_string().contains("stale frame"), "{e}");
        // A reconfiguration may restart ids.
        w.configure(settings()).await.unwrap();
        assert!(w.capture(0.0).await.is_ok());
    }

    /// A long capture on a GigE Vision 1.x camera passes its 16-bit ids'
    /// wrap (a reference of 161 patterns on the fake camera did).
    #[tokio::test]
    async fn sixteen_bit_frame_ids_wrap_without_being_called_stale() {
        let (cam, _, _) = camera(Behaviour::Wrap16);
        let w = CameraWorker::spawn_with(cam, quick()).unwrap();
        let ids = [
            w.capture(0.0).await.unwrap().meta.frame_id,
            w.capture(0.0).await.unwrap().meta.frame_id,
            w.capture(0.0).await.unwrap().meta.frame_id,
        ];
        assert_eq!(ids, [0xFFFE, 0xFFFF, 1]);
    }

    #[tokio::test]
    async fn dropping_or_shutting_down_releases_the_camera() {
        let (cam, dropped, _) = camera(Behaviour::Normal);
        let w = CameraWorker::spawn_with(cam, quick()).unwrap();
        w.capture(0.0).await.unwrap();
        drop(w);
        assert!(eventually(&dropped).await);

        let (cam, dropped, _) = camera(Behaviour::Normal);
        let w = CameraWorker::spawn_with(cam, quick()).unwrap();
        w.shutdown().await.unwrap();
        assert!(dropped.load(Ordering::SeqCst));
    }
}
