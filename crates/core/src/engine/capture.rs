//! Running a capture plan on the rig.
//!
//! Three stages, joined by bounded queues so a slow stage holds back the
//! one before it (back-pressure) instead of piling frames up in memory;
//! data flows one way, capture → record → process → store:
//!
//! 1. **capture** (async): show each pattern, wait the settle time, take its
//!    bracket through the camera worker; a failed frame is taken again up
//!    to `capture.frame_retries` times, then the scan fails naming it.
//! 2. **record** (one blocking thread owning the [`SessionWriter`]): each
//!    frame's image and metadata go into the session as it arrives; a
//!    pattern's finished bracket goes on to processing.
//! 3. **process** (one blocking thread owning the [`Processor`]): HDR merge
//!    and, once the four shifts of an estimation pattern are in, separation
//!    (see [`super::process`]), while stage 1 already exposes the next
//!    pattern.
//!
//! A stop request (cancel, shutdown) is honoured between frames; the stages
//! drain what they hold, so the session ends consistent: every recorded
//! frame complete, its manifest marked cancelled or interrupted. The
//! capture sees the service only through a [`CaptureContext`].

use super::job::{JobEvent, JobHandle, JobState, StopReason};
use super::overlap;
use super::plan::{Bracketing, Plan, Step};
use super::process::{self, ProcessError, Processor};
use super::request::EstimatorParams;
use crate::camera::{CameraError, RawFrame};
use crate::metrics::Metrics;
use crate::notify::{Notifier, Watchdog};
use crate::patterns::PatternId;
use crate::rig::Rig;
use crate::session::{
    self, CaptureRecord, PlaneCompression, RawCompression, ReplayFrom, Session, SessionError,
    SessionKind, SessionStart, SessionWriter, Status,
};
use chrono::Utc;
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;
use tracing::Instrument;

/// What to capture, fully resolved.
#[derive(Clone, Debug)]
pub struct CaptureSpec {
    pub kind: SessionKind,
    pub session_id: String,
    pub reference: Option<String>,
    /// The bracket, or the candidate ladder of an adaptive capture.
    pub exposures_s: Vec<f64>,
    pub bracketing: Bracketing,
    pub settle_s: f64,
    /// `None`: the rig's own plate albedo.
    pub plate_albedo: Option<f64>,
    pub label: Option<String>,
    /// Estimate after a material scan with these settings.
    pub estimate: Option<EstimatorParams>,
    /// The patterns in the order the session recorded (a resume). `None`:
    /// the protocol's order, a material scan that estimates taking the
    /// held-out check's separation groups last (`engine::overlap`).
    pub recorded_order: Option<Vec<String>>,
    /// Resume the existing session `session_id` (take only its missing
    /// frames) instead of creating one.
    pub resume: bool,
}

/// What a capture needs of the service around it: where sessions go, what
/// it counts, who it tells it is alive, and the config's capture limits.
#[derive(Clone)]
pub struct CaptureContext {
    pub state_dir: PathBuf,
    pub metrics: Arc<Metrics>,
    pub watchdog: Watchdog,
    pub notifier: Notifier,
    /// Brackets that may wait between the stages (`capture.queue_depth`).
    pub queue_depth: usize,
    /// Extra attempts at a failed frame (`capture.frame_retries`).
    pub frame_retries: u32,
    /// How raw frames are stored (`capture.raw_compression`).
    pub raw_compression: RawCompression,
    /// How HDR and separated planes are stored (`capture.plane_compression`).
    pub plane_compression: PlaneCompression,
    /// The most memory an estimate may use (`engine::memory::limit_bytes`).
    pub estimate_memory_limit: Option<u64>,
}

impl CaptureContext {
    fn status(&self, status: &str) {
        if let Err(e) = self.notifier.status(status) {
            tracing::debug!(error = %e, "status notification failed");
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    #[error("frame {pattern:?} at exposure {exposure_index} ({exposure_s} s) failed after {attempts} attempt(s): {why}")]
    Frame {
        pattern: String,
        exposure_index: usize,
        exposure_s: f64,
        attempts: u32,
        why: String,
    },
    #[error("projector could not show {pattern:?}: {why}")]
    Projector { pattern: String, why: String },
    #[error("session: {0}")]
    Session(#[from] SessionError),
    #[error(transparent)]
    Process(#[from] ProcessError),
    #[error("plan: {0}")]
    Plan(#[from] super::plan::PlanError),
    #[error("preparing the rig: {0}")]
    Rig(#[from] crate::rig::RigError),
    #[error("{0}")]
    Internal(String),
}

/// Whether a camera error is worth another attempt.
fn retryable(e: &CameraError) -> bool {
    matches!(e, CameraError::NoFrame { .. } | CameraError::Device { .. })
}

/// One frame on its way from capture to the recorder.
struct Taken {
    step: Step,
    frame: RawFrame,
    /// Last exposure of its pattern in this run: the bracket can go on.
    closes_pattern: bool,
    /// Frames of the plan the session holds once this one is recorded.
    frames_done: usize,
    eta_s: Option<f64>,
}

/// Capture `spec` on `rig`, keeping `job` up to date. Returns the state the
/// job ends in (`completed`, `cancelled`, `interrupted`); an error fails it.
pub async fn run(
    ctx: &CaptureContext,
    rig: &mut Rig,
    job: &Arc<JobHandle>,
    spec: CaptureSpec,
) -> Result<JobState, EngineError> {
    let span = tracing::info_span!("scan", scan = %spec.session_id, kind = ?spec.kind);
    run_inner(ctx, rig, job, spec).instrument(span).await
}

async fn run_inner(
    ctx: &CaptureContext,
    rig: &mut Rig,
    job: &Arc<JobHandle>,
    spec: CaptureSpec,
) -> Result<JobState, EngineError> {
    let plan = Plan::for_capture(spec.kind, spec.exposures_s.clone(), spec.settle_s)?;
    let plan = match &spec.recorded_order {
        Some(names) => plan.in_recorded_order(names)?,
        None => plan.taking_last(&overlap::captured_last(&spec)),
    };
    let (plan, metering_s) = match &spec.bracketing {
        Bracketing::Fixed => (plan, None),
        Bracketing::Recorded(brackets) => (plan.with_brackets(brackets.clone())?, None),
        Bracketing::Adaptive(target) => {
            rig.prepare(spec.kind).await?;
            match super::meter::adaptive_plan(ctx, rig, job, plan, target).await? {
                Some(metered) => (metered.plan, Some(metered.exposure_s)),
                None => return Ok(stopped_before_the_session(job)),
            }
        }
    };
    let writer = open_run(ctx, &spec, &plan, metering_s, rig.template()).await?;
    let dir = writer.session().dir().to_path_buf();
    let outcome = capture_and_estimate(ctx, rig, job, spec, &plan, writer).await;
    if let Err(e) = &outcome {
        fail_unfinished_run(dir, e.to_string()).await;
    }
    outcome
}

/// How a capture asked to stop before it had a session ends.
fn stopped_before_the_session(job: &JobHandle) -> JobState {
    match job.stop_requested() {
        Some(StopReason::Shutdown) => JobState::Interrupted,
        _ => JobState::Cancelled,
    }
}

/// The session's start record: the rig as this capture uses it, the plan,
/// and how the capture was started (what a resume reads back).
fn session_start(
    spec: &CaptureSpec,
    plan: &Plan,
    metering_s: Option<f64>,
    template: &session::Rig,
) -> SessionStart {
    let mut rig = template.clone();
    rig.exposure_bracket_s = plan.exposures_s.clone();
    if let Some(a) = spec.plate_albedo {
        rig.plate_albedo = a;
    }
    SessionStart {
        id: spec.session_id.clone(),
        kind: spec.kind,
        reference: spec.reference.clone(),
        created: Utc::now(),
        rig,
        plan: plan.all_patterns().map(PatternId::to_string).collect(),
        plan_exposures: plan.recorded_brackets(),
        replay_from: ReplayFrom::Raw,
        label: spec.label.clone(),
        capture: Some(CaptureRecord {
            settle_s: spec.settle_s,
            estimate: spec.estimate.is_some(),
            metering_exposure_s: metering_s,
            bracket: Some(spec.bracketing.mode()),
        }),
        estimator: spec.estimate.clone(),
        replayed_from: None,
        extra: serde_json::Map::new(),
    }
}

/// A new session, or (a resume) the next run of the existing one.
async fn open_run(
    ctx: &CaptureContext,
    spec: &CaptureSpec,
    plan: &Plan,
    metering_s: Option<f64>,
    template: &session::Rig,
) -> Result<SessionWriter, EngineError> {
    let root = ctx.state_dir.clone();
    let mut writer = if spec.resume {
        let dir = root.join(&spec.session_id);
        blocking(move || {
            let mut w = SessionWriter::reopen(&dir)?;
            w.start_run(Utc::now())?;
            Ok::<_, SessionError>(w)
        })
        .await??
    } else {
        let start = session_start(spec, plan, metering_s, template);
        blocking(move || SessionWriter::create(&root, start)).await??
    };
    writer.set_raw_compression(ctx.raw_compression);
    writer.set_plane_compression(ctx.plane_compression);
    Ok(writer)
}

/// How the capture stage's result is recorded in the session and reported.
fn capture_ending(result: &StageResult) -> (Status, JobState) {
    match result {
        Ok(None) => (Status::Completed, JobState::Completed),
        Ok(Some(StopReason::Cancel)) => (Status::Cancelled, JobState::Cancelled),
        Ok(Some(StopReason::Shutdown)) => (
            Status::Interrupted {
                reason: "the service shut down during the capture".into(),
            },
            JobState::Interrupted,
        ),
        Err(e) => (
            Status::Failed {
                reason: e.to_string(),
            },
            JobState::Failed,
        ),
    }
}

/// The run `writer` has started: prepare the rig, capture, record how the
/// capture ended, then estimate. An error before the capture ended leaves
/// the run open for the caller to close.
async fn capture_and_estimate(
    ctx: &CaptureContext,
    rig: &mut Rig,
    job: &Arc<JobHandle>,
    spec: CaptureSpec,
    plan: &Plan,
    writer: SessionWriter,
) -> Result<JobState, EngineError> {
    if spec.resume {
        rig.reconnect_camera().await?;
    }
    rig.prepare(spec.kind).await?;
    let steps = if spec.resume {
        missing_steps(plan, writer.session())
    } else {
        plan.steps()
    };
    let (ready, first_fit) = overlap::begin(ctx, job, &spec, writer.session()).unzip();
    let captured = execute(ctx, rig, job, plan, steps, writer, ready).await?;
    let (status, state) = capture_ending(&captured.result);
    let mut writer = captured.writer;
    let writer = blocking(move || {
        writer.finish(status, Utc::now())?;
        Ok::<_, SessionError>(writer)
    })
    .await??;
    captured.result?;
    tracing::info!(state = ?state, "capture ended");
    if let (JobState::Completed, Some(params), Some(reference)) =
        (state, spec.estimate, spec.reference)
    {
        let after = AfterCapture {
            reference_id: reference,
            params,
            first_fit,
            last_frame: captured.last_frame,
        };
        estimate_after_capture(ctx, job, writer, after).await?;
    }
    Ok(state)
}

/// What the estimate after a capture starts from.
struct AfterCapture {
    reference_id: String,
    params: EstimatorParams,
    /// The fit without the held-out patterns, begun during the capture.
    first_fit: Option<overlap::PendingFit>,
    last_frame: Instant,
}

/// Estimate the material `writer` has just captured and store the results
/// in it, finishing the fit begun during the capture where there is one.
async fn estimate_after_capture(
    ctx: &CaptureContext,
    job: &Arc<JobHandle>,
    writer: SessionWriter,
    after: AfterCapture,
) -> Result<(), EngineError> {
    job.set_state(JobState::Estimating);
    let begun = match after.first_fit {
        Some(task) => task.await.map_err(|e| {
            EngineError::Internal(format!("the held-out fit stopped abnormally: {e}"))
        })?,
        None => None,
    };
    let root = ctx.state_dir.clone();
    let metrics = ctx.metrics.clone();
    let progress = job.clone();
    let (params, reference_id) = (after.params, after.reference_id);
    let limit = ctx.estimate_memory_limit;
    let began_at_frame = begun.as_ref().map(|b| b.at_frame);
    let mut summary = blocking(move || {
        let reference = Session::open_in(&root, &reference_id)?;
        let mut observe = |p| progress.estimation_progress(p);
        let first = match begun {
            Some(begun) => begun.fit?,
            None => {
                process::fit_held_out(&reference, writer.session(), &params, limit, &mut observe)?
            }
        };
        let out = process::estimate_from(
            first,
            &reference,
            writer.session(),
            &params,
            limit,
            &mut observe,
        )?;
        metrics.estimator_finished(out.seconds);
        process::store_output(&writer, &out).map_err(EngineError::from)
    })
    .await??;
    summary["seconds_after_last_frame"] =
        serde_json::json!(after.last_frame.elapsed().as_secs_f64());
    // `null`: no fit began during the capture (no held-out check).
    summary["held_out_fit_began_at_frame"] = serde_json::json!(began_at_frame);
    job.update(|s| s.result = Some(summary), None);
    Ok(())
}

/// Ends the run of the session in `dir` as failed with `reason`, unless it
/// recorded its end already. Whatever stopped the engine before it could
/// (the rig not ready, processing unable to start, a stage's thread dying
/// with the writer), the manifest must not say `running` until the next
/// service start calls the run interrupted.
async fn fail_unfinished_run(dir: PathBuf, reason: String) {
    let ended = blocking(move || {
        let mut writer = SessionWriter::reopen(&dir)?;
        if writer.session().status().is_running() {
            writer.finish(Status::Failed { reason }, Utc::now())?;
        }
        Ok::<_, SessionError>(())
    })
    .await;
    let error = match ended {
        Ok(Ok(())) => return,
        Ok(Err(e)) => e.to_string(),
        Err(e) => e.to_string(),
    };
    tracing::error!(error = %error, "could not record that the run failed; the next service start marks it interrupted");
}

/// The steps of `plan` whose frames `session` has not recorded, in plan order.
fn missing_steps(plan: &Plan, session: &Session) -> Vec<Step> {
    plan.missing(|pattern, exposure_index| {
        session
            .frame(&pattern.to_string(), exposure_index)
            .is_some()
    })
}

/// Run blocking work off the async threads.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> T + Send + 'static,
) -> Result<T, EngineError> {
    spawn_blocking_in_span(f)
        .await
        .map_err(|e| EngineError::Internal(format!("a worker thread stopped abnormally: {e}")))
}

/// `spawn_blocking` inside the caller's span. A span is entered per thread,
/// so without this what the recorder, the processing stage and the
/// estimator log on their threads would lose the scan's fields (`SCAN=` in
/// the journal).
pub(crate) fn spawn_blocking_in_span<T: Send + 'static>(
    f: impl FnOnce() -> T + Send + 'static,
) -> tokio::task::JoinHandle<T> {
    let span = tracing::Span::current();
    tokio::task::spawn_blocking(move || span.in_scope(f))
}

type StageResult = Result<Option<StopReason>, EngineError>;

/// A pattern's whole bracket, on its way from the recorder to processing.
type Bracket = (PatternId, Vec<RawFrame>);

/// How [`execute`] went: the writer (so the caller records how the run
/// ended), the stages' outcome, and when the capture stage took its last
/// frame.
pub struct Captured {
    pub writer: SessionWriter,
    pub result: StageResult,
    pub last_frame: Instant,
}

/// Take `steps` (a subset of `plan`, in plan order) into `writer`'s
/// session, telling `ready` (where given) what processing stores.
pub async fn execute(
    ctx: &CaptureContext,
    rig: &mut Rig,
    job: &Arc<JobHandle>,
    plan: &Plan,
    steps: Vec<Step>,
    writer: SessionWriter,
    ready: Option<overlap::Readiness>,
) -> Result<Captured, EngineError> {
    let exposures = plan.longest_bracket();
    let already = plan.frame_count() - steps.len();
    job.update(
        |s| {
            s.progress.frames_total = plan.frame_count();
            s.progress.frames_done = already;
            s.progress.patterns_total = plan.pattern_count();
        },
        None,
    );
    job.set_state(JobState::Capturing);

    let processor = Processor::new(plan.clone(), writer.images(), writer.session())?;
    let (bracket_tx, bracket_rx) = mpsc::channel::<Bracket>(ctx.queue_depth);
    let process_task = spawn_processing(
        processor,
        bracket_rx,
        (job.clone(), ctx.metrics.clone()),
        ready,
    );
    let (frame_tx, frame_rx) = mpsc::channel::<Taken>(ctx.queue_depth * exposures.max(1));
    let recorder = Recorder {
        writer,
        job: job.clone(),
        metrics: ctx.metrics.clone(),
        plan: plan.clone(),
        patterns_total: plan.pattern_count(),
        frames_total: plan.frame_count(),
        pending: HashMap::new(),
    };
    let record_task = spawn_blocking_in_span(move || recorder.run(frame_rx, bracket_tx));

    let capture_result = capture_steps(ctx, rig, job, plan, &steps, frame_tx).await;
    let last_frame = Instant::now();
    let (writer, record_result) = record_task
        .await
        .map_err(|e| EngineError::Internal(format!("recording thread stopped: {e}")))?;
    let process_result = process_task
        .await
        .map_err(|e| EngineError::Internal(format!("processing thread stopped: {e}")))?;
    if job.stop_requested().is_none() {
        job.set_state(JobState::Processing);
    }
    // The first real cause wins: a capture error, else a processing one,
    // else a storage one (a recorder error may just echo processing
    // stopping).
    let result = match (capture_result, record_result, process_result) {
        (Err(e), _, _) => Err(e),
        (Ok(_), _, Err(e)) => Err(e),
        (Ok(_), Err(e), _) => Err(e),
        (Ok(stop), Ok(()), Ok(())) => Ok(stop),
    };
    Ok(Captured {
        writer,
        result,
        last_frame,
    })
}

/// The processing stage: its own thread, owning `processor`, first
/// processing what an earlier run recorded but did not get to, then each
/// bracket as the recorder hands it on, telling `ready` what it stored.
/// An error stops it; the recorder then finds the queue closed.
fn spawn_processing(
    mut processor: Processor,
    mut brackets: mpsc::Receiver<Bracket>,
    (job, metrics): (Arc<JobHandle>, Arc<Metrics>),
    mut ready: Option<overlap::Readiness>,
) -> tokio::task::JoinHandle<Result<(), EngineError>> {
    spawn_blocking_in_span(move || {
        let mut stored = |done: Vec<(String, &'static str)>| {
            if let Some(r) = ready.as_mut() {
                r.stored(&done);
            }
            for (pattern, stage) in done {
                job.emit(JobEvent::Processed {
                    pattern,
                    stage: stage.to_string(),
                });
            }
        };
        stored(processor.catch_up()?);
        while let Some((pattern, frames)) = brackets.blocking_recv() {
            metrics.queue_leave();
            stored(processor.add(&pattern, frames)?);
        }
        Ok(())
    })
}

/// The recording stage: owns the session writer on its own thread.
struct Recorder {
    writer: SessionWriter,
    job: Arc<JobHandle>,
    metrics: Arc<Metrics>,
    plan: Plan,
    patterns_total: usize,
    frames_total: usize,
    /// Exposures recorded in this run of patterns whose bracket is not
    /// complete yet.
    pending: HashMap<PatternId, Vec<(usize, RawFrame)>>,
}

impl Recorder {
    /// Record every frame `frames` brings; hand each complete bracket on to
    /// processing. After an error it drains the queue (so capture is not
    /// blocked) and keeps the first error.
    fn run(
        mut self,
        mut frames: mpsc::Receiver<Taken>,
        brackets: mpsc::Sender<Bracket>,
    ) -> (SessionWriter, Result<(), EngineError>) {
        let mut result = Ok(());
        while let Some(taken) = frames.blocking_recv() {
            if result.is_ok() {
                result = self.record(taken, &brackets);
            }
        }
        (self.writer, result)
    }

    fn record(&mut self, t: Taken, brackets: &mpsc::Sender<Bracket>) -> Result<(), EngineError> {
        let step = &t.step;
        self.writer
            .record_frame(&step.pattern.to_string(), step.exposure_index, &t.frame)?;
        // Announced only now: a client told of a frame finds it in the
        // session's journal.
        self.announce(&t);
        let pattern = step.pattern;
        self.pending
            .entry(pattern)
            .or_default()
            .push((step.exposure_index, t.frame));
        if !t.closes_pattern {
            return Ok(());
        }
        let bracket = self.bracket(&pattern)?;
        self.metrics.queue_enter();
        if brackets.blocking_send((pattern, bracket)).is_err() {
            self.metrics.queue_leave();
            // Processing stopped; its error is reported by its task.
            return Err(EngineError::Internal("processing stopped".into()));
        }
        Ok(())
    }

    fn announce(&self, t: &Taken) {
        let step = &t.step;
        // Which of its pattern's exposures this is (the adaptive plan
        // takes a subset of the bracket).
        let bracket = self.plan.bracket_of(&step.pattern);
        let position = bracket
            .iter()
            .position(|&k| k == step.exposure_index)
            .unwrap_or(step.exposure_index);
        self.job.keep_frame(Arc::new(t.frame.clone()));
        self.job.update(
            |s| {
                let p = &mut s.progress;
                p.frames_done = t.frames_done;
                p.current_exposure_s = Some(step.exposure_s);
                p.eta_s = t.eta_s;
                if t.closes_pattern {
                    p.patterns_done += 1;
                }
            },
            Some(JobEvent::Frame {
                pattern: step.pattern.to_string(),
                pattern_index: step.pattern_index + 1,
                patterns_total: self.patterns_total,
                exposure_index: position + 1,
                exposures: bracket.len(),
                exposure_s: step.exposure_s,
                frames_done: t.frames_done,
                frames_total: self.frames_total,
                eta_s: t.eta_s,
            }),
        );
    }

    /// The whole bracket of `pattern`: what this run took, and what an
    /// earlier run took, read from the session.
    fn bracket(&mut self, pattern: &PatternId) -> Result<Vec<RawFrame>, EngineError> {
        let mut got = self.pending.remove(pattern).unwrap_or_default();
        let name = pattern.to_string();
        self.plan
            .bracket_of(pattern)
            .iter()
            .map(|&k| match got.iter().position(|(e, _)| *e == k) {
                Some(i) => Ok(got.swap_remove(i).1),
                None => Ok(self.writer.session().read_raw(&name, k)?),
            })
            .collect()
    }
}

/// How far a capture has come, in frames and in the rig's nominal time,
/// for the estimate of the time left.
struct Pace {
    clock: Arc<dyn crate::clock::Clock>,
    started: Duration,
    nominal_total_s: f64,
    nominal_done_s: f64,
    frames_done: usize,
}

impl Pace {
    fn new(rig: &Rig, plan: &Plan, steps: &[Step]) -> Pace {
        let clock = rig.clock();
        Pace {
            started: clock.now(),
            clock,
            nominal_total_s: plan.nominal_seconds(steps),
            nominal_done_s: 0.0,
            frames_done: plan.frame_count() - steps.len(),
        }
    }

    /// One more frame of `exposure_s` taken: the frames done and the
    /// seconds left, at the pace so far.
    fn took(&mut self, exposure_s: f64) -> (usize, Option<f64>) {
        self.frames_done += 1;
        self.nominal_done_s += exposure_s;
        let elapsed = (self.clock.now() - self.started).as_secs_f64();
        let eta = (self.nominal_done_s > 0.0).then(|| {
            (self.nominal_total_s - self.nominal_done_s).max(0.0) * elapsed / self.nominal_done_s
        });
        (self.frames_done, eta)
    }
}

async fn capture_steps(
    ctx: &CaptureContext,
    rig: &mut Rig,
    job: &Arc<JobHandle>,
    plan: &Plan,
    steps: &[Step],
    frame_tx: mpsc::Sender<Taken>,
) -> StageResult {
    let mut pace = Pace::new(rig, plan, steps);
    for group in steps.chunk_by(|a, b| a.pattern_index == b.pattern_index) {
        if let Some(stop) = job.stop_requested() {
            return Ok(Some(stop));
        }
        let span = tracing::info_span!(
            "pattern",
            pattern = %group[0].pattern,
            index = group[0].pattern_index + 1,
            of = plan.pattern_count()
        );
        let stop = capture_pattern(ctx, rig, job, plan, group, &mut pace, &frame_tx)
            .instrument(span)
            .await?;
        if stop.is_some() {
            return Ok(stop);
        }
    }
    Ok(job.stop_requested())
}

/// Show the pattern of `group` (steps of one pattern) and take its frames.
async fn capture_pattern(
    ctx: &CaptureContext,
    rig: &mut Rig,
    job: &Arc<JobHandle>,
    plan: &Plan,
    group: &[Step],
    pace: &mut Pace,
    frame_tx: &mpsc::Sender<Taken>,
) -> StageResult {
    let pattern = group[0].pattern;
    ctx.watchdog
        .alive_for(Duration::from_secs_f64(plan.settle_s));
    show_pattern(rig, pattern, plan.settle_s).await?;
    pace.nominal_done_s += plan.settle_s;
    job.update(
        |s| s.progress.current_pattern = Some(pattern.to_string()),
        None,
    );
    for (k, step) in group.iter().enumerate() {
        if k > 0 {
            if let Some(stop) = job.stop_requested() {
                return Ok(Some(stop));
            }
        }
        let span = tracing::info_span!(
            "frame",
            exposure = step.exposure_index,
            exposure_s = step.exposure_s
        );
        let frame = take_frame(ctx, rig, job, step).instrument(span).await?;
        ctx.watchdog.alive();
        ctx.metrics.frames_captured.fetch_add(1, Ordering::Relaxed);
        let (frames_done, eta_s) = pace.took(step.exposure_s);
        let taken = Taken {
            step: step.clone(),
            frame,
            closes_pattern: k + 1 == group.len(),
            frames_done,
            eta_s,
        };
        if frame_tx.send(taken).await.is_err() {
            return Err(EngineError::Internal("the recorder stopped".into()));
        }
    }
    ctx.status(&format!(
        "{}: pattern {}/{}",
        job.id(),
        group[0].pattern_index + 1,
        plan.pattern_count()
    ));
    Ok(None)
}

/// Shows `pattern` and waits `settle_s`; a projector failure names the
/// pattern.
pub(super) async fn show_pattern(
    rig: &mut Rig,
    pattern: PatternId,
    settle_s: f64,
) -> Result<(), EngineError> {
    rig.show(pattern, settle_s)
        .await
        .map_err(|why| EngineError::Projector {
            pattern: pattern.to_string(),
            why,
        })
}

pub(super) async fn take_frame(
    ctx: &CaptureContext,
    rig: &mut Rig,
    job: &Arc<JobHandle>,
    step: &Step,
) -> Result<RawFrame, EngineError> {
    let mut attempt = 0u32;
    loop {
        attempt += 1;
        ctx.watchdog
            .alive_for(Duration::from_secs_f64(step.exposure_s));
        match rig.capture(step.exposure_s).await {
            Ok(frame) => return Ok(frame),
            Err(e) if retryable(&e) && attempt <= ctx.frame_retries => {
                ctx.metrics.frames_retried.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(attempt, error = %e, "frame failed; taking it again");
                job.update(
                    |s| s.progress.frames_retried += 1,
                    Some(JobEvent::Retry {
                        pattern: step.pattern.to_string(),
                        exposure_s: step.exposure_s,
                        attempt,
                        why: e.to_string(),
                    }),
                );
            }
            Err(e) => {
                ctx.metrics.frames_failed.fetch_add(1, Ordering::Relaxed);
                return Err(EngineError::Frame {
                    pattern: step.pattern.to_string(),
                    exposure_index: step.exposure_index,
                    exposure_s: step.exposure_s,
                    attempts: attempt,
                    why: e.to_string(),
                });
            }
        }
    }
}
