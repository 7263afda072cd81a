//! What a client sees of a capture or estimation job: its state, progress and
//! the events it emits. Pure data and bookkeeping: the engine drives it, the
//! HTTP layer serialises it.

use crate::camera::RawFrame;
use crate::session::{Manifest, SessionKind, Status};
use chrono::{DateTime, Utc};
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Arc, Mutex};
use tokio::sync::broadcast;

/// Events kept for a subscriber that falls behind before it must resync from
/// a status snapshot.
const EVENT_BUFFER: usize = 1024;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobKind {
    /// White plate under the 32 estimation patterns.
    Reference,
    /// Material under the 128 products, then separation and estimation.
    Material,
    /// Estimation again on a recorded session.
    Estimate,
}

impl JobKind {
    /// Whether the job needs the rig (one such job at a time).
    pub fn captures(self) -> bool {
        matches!(self, JobKind::Reference | JobKind::Material)
    }

    /// The name clients and metrics see (as serialised).
    pub fn name(self) -> &'static str {
        match self {
            JobKind::Reference => "reference",
            JobKind::Material => "material",
            JobKind::Estimate => "estimate",
        }
    }
}

/// A capture job captures the kind of session it writes.
impl From<SessionKind> for JobKind {
    fn from(kind: SessionKind) -> JobKind {
        match kind {
            SessionKind::Reference => JobKind::Reference,
            SessionKind::Material => JobKind::Material,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    Queued,
    /// An adaptive capture's metering pass: one short frame per lit
    /// pattern, before its plan (and its session) exists.
    Metering,
    Capturing,
    /// Capture is over; the last HDR merges and separations are finishing.
    Processing,
    Estimating,
    Completed,
    Failed,
    /// Stopped on request (`POST .../cancel`).
    Cancelled,
    /// Stopped because the service shut down (SIGTERM); resumable.
    Interrupted,
}

impl JobState {
    pub fn is_terminal(self) -> bool {
        matches!(
            self,
            JobState::Completed | JobState::Failed | JobState::Cancelled | JobState::Interrupted
        )
    }

    /// The name clients and metrics see (as serialised).
    pub fn name(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Metering => "metering",
            JobState::Capturing => "capturing",
            JobState::Processing => "processing",
            JobState::Estimating => "estimating",
            JobState::Completed => "completed",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
            JobState::Interrupted => "interrupted",
        }
    }

    /// How a session's recorded status reads as a job state.
    pub fn of_session(status: &Status) -> JobState {
        match status {
            Status::Running => JobState::Capturing,
            Status::Completed => JobState::Completed,
            Status::Cancelled => JobState::Cancelled,
            Status::Failed { .. } => JobState::Failed,
            Status::Interrupted { .. } => JobState::Interrupted,
        }
    }

    /// The terminal state and error a job ends with, from what its work
    /// returned: the state it reached, or why it failed.
    pub fn ending(outcome: Result<JobState, String>) -> (JobState, Option<String>) {
        match outcome {
            Ok(JobState::Cancelled) => (JobState::Cancelled, Some("cancelled on request".into())),
            Ok(JobState::Interrupted) => (
                JobState::Interrupted,
                Some("the service shut down during the capture".into()),
            ),
            Ok(state) if state.is_terminal() => (state, None),
            Ok(state) => (
                JobState::Failed,
                Some(format!("the job stopped while {}", state.name())),
            ),
            Err(why) => (JobState::Failed, Some(why)),
        }
    }
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Progress {
    pub frames_done: usize,
    pub frames_total: usize,
    /// Patterns whose whole bracket is captured (the dark bracket counts).
    pub patterns_done: usize,
    pub patterns_total: usize,
    pub current_pattern: Option<String>,
    pub current_exposure_s: Option<f64>,
    pub frames_retried: usize,
    /// Estimated seconds of capture left, from the rig's timing so far.
    pub eta_s: Option<f64>,
    /// The estimator's latest outer iteration, once it runs.
    pub estimation: Option<EstimationProgress>,
    /// How far an adaptive capture's metering pass got.
    pub metering: Option<MeteringProgress>,
}

/// The metering pass of an adaptive capture: lit patterns metered so far.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct MeteringProgress {
    pub patterns_done: usize,
    pub patterns_total: usize,
}

/// Which of the estimator's two fits an iteration belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum FitStage {
    /// The fit without the held-out patterns (its check comes from them).
    HeldOut,
    /// The refit on all patterns, started where the first ended
    /// (`[estimator] refit_with_held_out`).
    Final,
}

/// Where the estimator is: one outer iteration (a weight phase and a width
/// step, seconds on a real scan) of one fit of one colour channel.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct EstimationProgress {
    /// The colour channel fitted: `Y`, or `R`, `G`, `B` one after the other.
    pub channel: String,
    /// 1-based, of `channels`.
    pub channel_index: usize,
    pub channels: usize,
    pub stage: FitStage,
    /// Outer iteration within this fit (0: the starting guess), of at most
    /// `max_iterations`; a fit usually stops earlier, when it stalls or
    /// reaches its target.
    pub iteration: usize,
    pub max_iterations: usize,
    /// `½ Σ D²` in the fit's scaled units: comparable within one fit only.
    pub objective: f64,
    /// `sqrt(Σ D² / Σ I²)` over the fitted pixels.
    pub rel_residual: f64,
    /// Seconds since this fit started.
    pub seconds: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct JobStatus {
    pub id: String,
    pub kind: JobKind,
    pub state: JobState,
    /// The session the job writes (for `estimate`: the one it reads).
    pub session: String,
    /// The reference session a material scan or estimate uses.
    pub reference: Option<String>,
    pub created_at: DateTime<Utc>,
    pub finished_at: Option<DateTime<Utc>>,
    pub progress: Progress,
    /// Why the job failed or was cancelled.
    pub error: Option<String>,
    /// Estimation summary once there is one (figures as the estimator reports them).
    #[schema(value_type = Option<Object>)]
    pub result: Option<serde_json::Value>,
}

impl JobStatus {
    /// A job just registered: nothing done yet.
    pub fn queued(
        id: String,
        kind: JobKind,
        session: String,
        reference: Option<String>,
    ) -> JobStatus {
        JobStatus {
            id,
            kind,
            state: JobState::Queued,
            session,
            reference,
            created_at: Utc::now(),
            finished_at: None,
            progress: Progress::default(),
            error: None,
            result: None,
        }
    }

    /// The capture job that wrote the session `m` (a job of an earlier
    /// process, rebuilt from its record): `frames_done` of `frames_total`
    /// recorded, `result` its stored estimation summary.
    pub fn of_session(
        m: &Manifest,
        frames_done: usize,
        frames_total: usize,
        result: Option<serde_json::Value>,
    ) -> JobStatus {
        JobStatus {
            id: m.id.clone(),
            kind: m.kind.into(),
            state: JobState::of_session(&m.status),
            session: m.id.clone(),
            reference: m.reference.clone(),
            created_at: m.created,
            finished_at: m.finished,
            progress: Progress {
                frames_done,
                frames_total,
                patterns_total: m.plan.len(),
                ..Progress::default()
            },
            error: match &m.status {
                Status::Failed { reason } | Status::Interrupted { reason } => Some(reason.clone()),
                _ => None,
            },
            result,
        }
    }
}

/// One thing that happened in a job, as sent over Server-Sent Events (the
/// SSE event name is `type`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum JobEvent {
    State {
        state: JobState,
        at: DateTime<Utc>,
    },
    /// A frame was taken and recorded.
    Frame {
        pattern: String,
        /// 1-based, of `patterns_total`.
        pattern_index: usize,
        patterns_total: usize,
        /// 1-based, of `exposures`.
        exposure_index: usize,
        exposures: usize,
        exposure_s: f64,
        frames_done: usize,
        frames_total: usize,
        eta_s: Option<f64>,
    },
    /// A metering frame of an adaptive capture was taken (not kept) and
    /// its pattern's exposures chosen.
    Metering {
        pattern: String,
        /// 1-based, of `patterns_total` (the lit patterns).
        pattern_index: usize,
        patterns_total: usize,
        exposure_s: f64,
        /// Exposures chosen for the pattern, seconds.
        chosen_s: Vec<f64>,
    },
    /// A frame failed and is taken again.
    Retry {
        pattern: String,
        exposure_s: f64,
        attempt: u32,
        why: String,
    },
    /// A pattern's HDR image (and, when its four shifts are in, its
    /// separated image) is in the session.
    Processed {
        pattern: String,
        stage: String,
    },
    /// The estimator finished an outer iteration.
    Estimation(EstimationProgress),
    /// The last event of every job: its final status.
    End {
        status: Box<JobStatus>,
    },
}

/// A live job: its status, its event stream and its cancel flag.
pub struct JobHandle {
    status: Mutex<JobStatus>,
    events: broadcast::Sender<JobEvent>,
    /// 0: run on; otherwise the [`StopReason`] asked for.
    stop: AtomicU8,
    /// The capture's latest recorded frame, for the console's thumbnail;
    /// dropped when the job ends, so finished jobs hold no pixels.
    latest_frame: Mutex<Option<Arc<RawFrame>>>,
}

/// Why a job is asked to stop before it is done.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StopReason {
    /// A client asked (`POST .../cancel`): the job ends `cancelled`.
    Cancel,
    /// The service is shutting down: the job ends `interrupted`.
    Shutdown,
}

impl JobHandle {
    pub fn new(status: JobStatus) -> JobHandle {
        let (events, _) = broadcast::channel(EVENT_BUFFER);
        JobHandle {
            status: Mutex::new(status),
            events,
            stop: AtomicU8::new(0),
            latest_frame: Mutex::new(None),
        }
    }

    /// Keep `frame` as the capture's latest, replacing the one before.
    pub fn keep_frame(&self, frame: Arc<RawFrame>) {
        *self.frame_slot() = Some(frame);
    }

    /// The capture's latest frame, while the job runs.
    pub fn latest_frame(&self) -> Option<Arc<RawFrame>> {
        self.frame_slot().clone()
    }

    fn frame_slot(&self) -> std::sync::MutexGuard<'_, Option<Arc<RawFrame>>> {
        // A frame is replaced whole: a panic elsewhere leaves it usable.
        self.latest_frame.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn id(&self) -> String {
        self.lock().id.clone()
    }

    pub fn snapshot(&self) -> JobStatus {
        self.lock().clone()
    }

    /// Subscribe, then take a snapshot: every change after the snapshot
    /// reaches the receiver (some may be older than it; they are idempotent).
    pub fn follow(&self) -> (broadcast::Receiver<JobEvent>, JobStatus) {
        let rx = self.events.subscribe();
        (rx, self.snapshot())
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, JobStatus> {
        // A panic while holding the lock only ever happens between whole
        // field updates, so the status stays meaningful: keep serving it.
        self.status.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Apply `f` to the status, then emit `event` (if any) to subscribers.
    pub fn update(&self, f: impl FnOnce(&mut JobStatus), event: Option<JobEvent>) {
        f(&mut self.lock());
        if let Some(e) = event {
            // No subscriber is not an error.
            let _ = self.events.send(e);
        }
    }

    pub fn set_state(&self, state: JobState) {
        self.update(
            |s| s.state = state,
            Some(JobEvent::State {
                state,
                at: Utc::now(),
            }),
        );
    }

    /// Record the estimator's latest iteration and tell subscribers.
    pub fn estimation_progress(&self, p: EstimationProgress) {
        let kept = p.clone();
        self.update(
            |s| s.progress.estimation = Some(kept),
            Some(JobEvent::Estimation(p)),
        );
    }

    pub fn emit(&self, event: JobEvent) {
        let _ = self.events.send(event);
    }

    /// Enter a terminal state and send the `end` event.
    pub fn finish(&self, state: JobState, error: Option<String>) {
        debug_assert!(state.is_terminal());
        let status = {
            let mut s = self.lock();
            s.state = state;
            s.error = error;
            s.finished_at = Some(Utc::now());
            s.progress.current_pattern = None;
            s.progress.current_exposure_s = None;
            s.progress.eta_s = None;
            s.clone()
        };
        self.frame_slot().take();
        let _ = self.events.send(JobEvent::State {
            state,
            at: Utc::now(),
        });
        let _ = self.events.send(JobEvent::End {
            status: Box::new(status),
        });
    }

    /// Ask the job to stop after the frame in progress. The first reason
    /// asked for sticks.
    pub fn request_stop(&self, reason: StopReason) {
        let code = match reason {
            StopReason::Cancel => 1,
            StopReason::Shutdown => 2,
        };
        let _ = self
            .stop
            .compare_exchange(0, code, Ordering::SeqCst, Ordering::SeqCst);
    }

    pub fn stop_requested(&self) -> Option<StopReason> {
        match self.stop.load(Ordering::SeqCst) {
            1 => Some(StopReason::Cancel),
            2 => Some(StopReason::Shutdown),
            _ => None,
        }
    }

    /// Wait until the job is in a terminal state; returns its final status.
    pub async fn wait(&self) -> JobStatus {
        let (mut rx, snap) = self.follow();
        if snap.state.is_terminal() {
            return snap;
        }
        loop {
            match rx.recv().await {
                Ok(JobEvent::End { status }) => return *status,
                Ok(_) => {}
                Err(broadcast::error::RecvError::Lagged(_)) => {
                    let snap = self.snapshot();
                    if snap.state.is_terminal() {
                        return snap;
                    }
                }
                Err(broadcast::error::RecvError::Closed) => return self.snapshot(),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn status() -> JobStatus {
        JobStatus::queued("s1".into(), JobKind::Reference, "s1".into(), None)
    }

    #[test]
    fn a_job_ends_in_a_terminal_state_with_the_reason_a_client_reads() {
        assert_eq!(
            JobState::ending(Ok(JobState::Completed)),
            (JobState::Completed, None)
        );
        assert_eq!(
            JobState::ending(Ok(JobState::Cancelled)),
            (JobState::Cancelled, Some("cancelled on request".into()))
        );
        let (state, why) = JobState::ending(Ok(JobState::Interrupted));
        assert_eq!(state, JobState::Interrupted);
        assert!(why.unwrap().contains("shut down"));
        assert_eq!(
            JobState::ending(Err("frame x failed".into())),
            (JobState::Failed, Some("frame x failed".into()))
        );
        // Work that returns before reaching an end is a failure, named.
        let (state, why) = JobState::ending(Ok(JobState::Capturing));
        assert_eq!(state, JobState::Failed);
        assert!(why.unwrap().contains("capturing"));
    }

    #[test]
    fn names_are_the_serialised_names() {
        for k in [JobKind::Reference, JobKind::Material, JobKind::Estimate] {
            assert_eq!(serde_json::to_value(k).unwrap(), k.name());
        }
        for s in [
            JobState::Queued,
            JobState::Capturing,
            JobState::Processing,
            JobState::Estimating,
            JobState::Completed,
            JobState::Failed,
            JobState::Cancelled,
            JobState::Interrupted,
        ] {
            assert_eq!(serde_json::to_value(s).unwrap(), s.name());
        }
    }

    #[test]
    fn a_recorded_session_reads_as_the_job_that_wrote_it() {
        let m = crate::engine::fixtures::manifest(
            "mat-1",
            SessionKind::Material,
            Status::Interrupted {
                reason: "power cut".into(),
            },
        );
        let s = JobStatus::of_session(&m, 1, 2, None);
        assert_eq!(s.kind, JobKind::Material);
        assert_eq!(s.state, JobState::Interrupted);
        assert_eq!(s.error.as_deref(), Some("power cut"));
        assert_eq!(s.reference.as_deref(), Some("ref-a"));
        // The dark bracket and the 128 products.
        assert_eq!(
            (
                s.progress.frames_done,
                s.progress.frames_total,
                s.progress.patterns_total
            ),
            (1, 2, 129)
        );
    }

    #[test]
    fn a_follower_sees_every_change_after_its_snapshot_and_the_end() {
        let job = JobHandle::new(status());
        job.set_state(JobState::Capturing);
        let (mut rx, snap) = job.follow();
        assert_eq!(snap.state, JobState::Capturing);
        job.finish(JobState::Cancelled, Some("asked".into()));
        let first = rx.try_recv().unwrap();
        assert!(matches!(
            first,
            JobEvent::State {
                state: JobState::Cancelled,
                ..
            }
        ));
        match rx.try_recv().unwrap() {
            JobEvent::End { status } => {
                assert_eq!(status.state, JobState::Cancelled);
                assert_eq!(status.error.as_deref(), Some("asked"));
                assert!(status.finished_at.is_some());
            }
            other => panic!("expected end, got {other:?}"),
        }
    }

    #[test]
    fn events_serialise_with_a_type_tag() {
        let e = JobEvent::Processed {
            pattern: "est-x-04-000".into(),
            stage: "hdr".into(),
        };
        let v = serde_json::to_value(&e).unwrap();
        assert_eq!(v["type"], "processed");
        assert_eq!(v["stage"], "hdr");
    }

    #[test]
    fn an_estimation_iteration_is_an_event_and_the_status_keeps_the_latest() {
        let job = JobHandle::new(status());
        let (mut rx, _) = job.follow();
        let p = EstimationProgress {
            channel: "Y".into(),
            channel_index: 1,
            channels: 1,
            stage: FitStage::HeldOut,
            iteration: 2,
            max_iterations: 40,
            objective: 0.5,
            rel_residual: 0.02,
            seconds: 1.5,
        };
        job.estimation_progress(p.clone());
        let event = rx.try_recv().unwrap();
        let v = serde_json::to_value(&event).unwrap();
        assert_eq!(v["type"], "estimation");
        assert_eq!(v["stage"], "held_out");
        assert_eq!(v["iteration"], 2);
        assert_eq!(v["objective"], 0.5);
        assert_eq!(job.snapshot().progress.estimation, Some(p));
    }
}
