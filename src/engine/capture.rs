//! Running a capture plan on the rig.
//!
//! Three stages, joined by bounded queues so a slow stage holds back the
//! one before it (back-pressure) instead of piling frames up in memory:
//!
//! 1. **capture** (async): show each pattern, wait the settle time, take its
//!    bracket through the camera worker; a failed frame is taken again up
//!    to `capture.frame_retries` times, then the scan fails naming it.
//! 2. **record** (one blocking thread owning the [`SessionWriter`]): each
//!    frame's image and metadata go into the session as it arrives; a
//!    pattern's finished bracket goes on to processing.
//! 3. **process** (blocking work, one bracket at a time): HDR merge and,
//!    once the four shifts of an estimation pattern are in, separation
//!    (see [`super::process`]), while stage 1 already exposes the next
//!    pattern.
//!
//! A stop request (cancel, shutdown) is honoured between frames; the stages
//! drain what they hold, so the session ends consistent: every recorded
//! frame complete, its manifest marked cancelled or interrupted.

use super::job::{JobEvent, JobHandle, JobKind, JobState, StopReason};
use super::plan::{Plan, SeparationGroup, Step};
use super::process::{self, ProcessError, Processor};
use super::request::EstimatorParams;
use super::Service;
use crate::camera::{CameraError, RawFrame};
use crate::config::EstimatorInput;
use crate::notify::Watchdog;
use crate::patterns::{self, PatternId};
use crate::rig::Rig;
use crate::session::{
    self, ReplayFrom, Session, SessionError, SessionKind, SessionStart, SessionWriter, Status,
};
use chrono::Utc;
use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;
use tracing::Instrument;

/// What to capture, fully resolved.
#[derive(Clone, Debug)]
pub struct CaptureSpec {
    pub kind: JobKind,
    pub session_id: String,
    pub reference: Option<String>,
    pub exposures_s: Vec<f64>,
    pub settle_s: f64,
    /// `None`: the rig's own plate albedo.
    pub plate_albedo: Option<f64>,
    pub label: Option<String>,
    /// Estimate after a material scan with these settings.
    pub estimate: Option<EstimatorParams>,
    /// Resume the existing session `session_id` (take only its missing
    /// frames) instead of creating one.
    pub resume: bool,
}

/// Key of the manifest's `extra` under which a material scan records the
/// estimator settings it was started with (`null`: no estimate), so a
/// resume finishes it the same way.
pub const EXTRA_ESTIMATE: &str = "estimate";
/// Key of the manifest's `extra` holding the settle time, seconds.
pub const EXTRA_SETTLE: &str = "settle_s";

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

/// The plan of a reference capture (dark + 32 estimation patterns + 128
/// products) or a material scan (dark + 128 products, grouped for
/// separation).
pub fn plan_for(
    kind: JobKind,
    exposures_s: Vec<f64>,
    settle_s: f64,
) -> Result<Plan, super::plan::PlanError> {
    let dark = PatternId::Black.to_string();
    match kind {
        JobKind::Material => {
            let patterns = patterns::material_sequence()
                .iter()
                .map(|p| p.to_string())
                .collect();
            let groups = patterns::estimation_patterns()
                .into_iter()
                .map(|e| SeparationGroup {
                    estimation: PatternId::Estimation(e).to_string(),
                    shifts: patterns::separation_group(e).map(|p| p.to_string()),
                })
                .collect();
            Plan::new(exposures_s, settle_s, dark, patterns, groups)
        }
        JobKind::Reference | JobKind::Estimate => {
            let patterns = patterns::reference_sequence()
                .iter()
                .map(|p| p.to_string())
                .collect();
            Plan::new(exposures_s, settle_s, dark, patterns, Vec::new())
        }
    }
}

/// Why `reference` cannot serve a scan on a rig described by `template`
/// (with `bracket`, if the scan names one) whose estimate fits `input`
/// (`None`: no estimate).
pub fn check_reference(
    reference: &Session,
    template: &session::Rig,
    bracket: Option<&[f64]>,
    input: Option<EstimatorInput>,
) -> Result<(), String> {
    let m = reference.manifest();
    if m.kind != SessionKind::Reference {
        return Err("it is not a reference session".into());
    }
    if m.status != Status::Completed {
        return Err(format!(
            "its capture is not completed (status {:?})",
            m.status
        ));
    }
    check_rig(&m.rig, template)?;
    if let Some(b) = bracket {
        let r = &m.rig;
        if b != r.exposure_bracket_s.as_slice() {
            return Err(format!(
                "its exposure bracket {:?} differs from the requested {:?}",
                r.exposure_bracket_s, b
            ));
        }
    }
    for p in process::reference_patterns(input.unwrap_or(EstimatorInput::Separated)) {
        if !reference.has_hdr(&p) {
            return Err(format!(
                "its HDR image of {p} is missing{}",
                if input == Some(EstimatorInput::Total) {
                    " (a fit of total images needs the plate under every product pattern:                      capture a new reference, or estimate with input = \"separated\")"
                } else {
                    ""
                }
            ));
        }
    }
    Ok(())
}

/// Why images taken on the rig `r` records cannot be combined with images
/// from the rig `template` describes: camera, pixel format, ROI, pattern
/// region, gain (the bracket and the plate albedo are per capture).
pub fn check_rig(r: &session::Rig, template: &session::Rig) -> Result<(), String> {
    let cam = |c: &session::CameraRecord| {
        format!("{} {} {} ({})", c.vendor, c.model, c.serial, c.backend)
    };
    if cam(&r.camera) != cam(&template.camera) {
        return Err(format!(
            "it was taken with camera {}, this rig has {}",
            cam(&r.camera),
            cam(&template.camera)
        ));
    }
    if r.camera.pixel_format != template.camera.pixel_format {
        return Err(format!(
            "its pixel format {:?} differs from this rig's {:?}",
            r.camera.pixel_format, template.camera.pixel_format
        ));
    }
    // The captured region (ROI and margin): what the frames cover.
    if r.roi != template.roi {
        return Err(format!(
            "its captured region (rig.roi: ROI and margin) {:?} differs from this rig's {:?}",
            r.roi, template.roi
        ));
    }
    if r.pattern_region != template.pattern_region
        || (r.projector.width, r.projector.height)
            != (template.projector.width, template.projector.height)
    {
        return Err(format!(
            "its pattern region {:?} on a {}x{} projector differs from this rig's {:?} on {}x{}",
            r.pattern_region,
            r.projector.width,
            r.projector.height,
            template.pattern_region,
            template.projector.width,
            template.projector.height
        ));
    }
    if r.gain != template.gain {
        return Err(format!(
            "its gain {} differs from this rig's {}",
            r.gain, template.gain
        ));
    }
    Ok(())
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
    service: &Arc<Service>,
    rig: &mut Rig,
    job: &Arc<JobHandle>,
    spec: CaptureSpec,
) -> Result<JobState, EngineError> {
    let span = tracing::info_span!("scan", scan = %spec.session_id, kind = ?spec.kind);
    run_inner(service, rig, job, spec).instrument(span).await
}

async fn run_inner(
    service: &Arc<Service>,
    rig: &mut Rig,
    job: &Arc<JobHandle>,
    spec: CaptureSpec,
) -> Result<JobState, EngineError> {
    let plan = plan_for(spec.kind, spec.exposures_s.clone(), spec.settle_s)?;
    let mut record = rig.template().clone();
    record.exposure_bracket_s = spec.exposures_s.clone();
    if let Some(a) = spec.plate_albedo {
        record.plate_albedo = a;
    }
    let mut extra = serde_json::Map::new();
    if let Some(l) = &spec.label {
        extra.insert("label".into(), l.clone().into());
    }
    extra.insert(EXTRA_SETTLE.into(), spec.settle_s.into());
    if spec.kind == JobKind::Material {
        extra.insert(
            EXTRA_ESTIMATE.into(),
            serde_json::to_value(&spec.estimate).unwrap_or(serde_json::Value::Null),
        );
    }
    let start = SessionStart {
        id: spec.session_id.clone(),
        kind: match spec.kind {
            JobKind::Material => SessionKind::Material,
            _ => SessionKind::Reference,
        },
        reference: spec.reference.clone(),
        created: Utc::now(),
        rig: record,
        plan: plan.all_patterns().cloned().collect(),
        replay_from: ReplayFrom::Raw,
        extra,
    };
    let root = service.state_dir().to_path_buf();
    let writer = if spec.resume {
        let dir = root.join(&spec.session_id);
        blocking(move || {
            let mut w = SessionWriter::reopen(&dir)?;
            w.start_run(Utc::now())?;
            Ok::<_, SessionError>(w)
        })
        .await??
    } else {
        blocking(move || SessionWriter::create(&root, start)).await??
    };
    let dir = writer.session().dir().to_path_buf();
    let outcome = capture_and_estimate(service, rig, job, spec, &plan, writer).await;
    if let Err(e) = &outcome {
        fail_unfinished_run(dir, e.to_string()).await;
    }
    outcome
}

/// The run `writer` has started: prepare the rig, capture, record how the
/// capture ended, then estimate. An error before the capture ended leaves
/// the run open for the caller to close.
async fn capture_and_estimate(
    service: &Arc<Service>,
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
    let (mut writer, result) = execute(service, rig, job, plan, steps, writer).await?;
    let (final_status, state) = match &result {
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
    };
    let writer = blocking(move || {
        writer.finish(final_status, Utc::now())?;
        Ok::<_, SessionError>(writer)
    })
    .await??;
    result?;
    tracing::info!(state = ?state, "capture ended");
    if state != JobState::Completed {
        return Ok(state);
    }
    if let (JobKind::Material, Some(params)) = (spec.kind, spec.estimate) {
        job.set_state(JobState::Estimating);
        let reference_id = spec.reference.clone().unwrap_or_default();
        let material_dir = writer.session().dir().to_path_buf();
        drop(writer);
        let root = service.state_dir().to_path_buf();
        let metrics = service.metrics_arc();
        let summary = blocking(move || {
            let reference = Session::open_in(&root, &reference_id)?;
            let material = Session::open(&material_dir)?;
            let started = std::time::Instant::now();
            let out = process::estimate_into(&reference, &material, &params);
            metrics.estimator_finished(started.elapsed().as_secs_f64());
            out.map_err(EngineError::from)
        })
        .await??;
        job.update(|s| s.result = Some(summary), None);
    }
    Ok(state)
}

/// Ends the run of the session in `dir` as failed with `reason`, unless it
/// recorded its end already. Whatever stopped the engine before it could
/// (the rig not ready, processing unable to start, a stage's thread dying
/// with the writer), the manifest must not say `running` until the next
/// service start calls the run interrupted.
async fn fail_unfinished_run(dir: std::path::PathBuf, reason: String) {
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
    let missing: std::collections::HashSet<(String, usize)> = session
        .missing_frames()
        .into_iter()
        .map(|f| (f.pattern, f.exposure_index))
        .collect();
    plan.steps()
        .into_iter()
        .filter(|s| missing.contains(&(s.pattern.clone(), s.exposure_index)))
        .collect()
}

type Processed = Result<Vec<(String, &'static str)>, ProcessError>;

/// Run `work` on `processor` on a blocking thread; hands the processor back.
async fn on_worker(
    mut processor: Processor,
    work: impl FnOnce(&mut Processor) -> Processed + Send + 'static,
) -> Result<(Processor, Processed), EngineError> {
    blocking(move || {
        let done = work(&mut processor);
        (processor, done)
    })
    .await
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

/// Take `steps` (a subset of `plan`, in plan order) into `writer`'s session.
/// Returns the writer (so the caller records how the run ended) and how the
/// capture went.
pub async fn execute(
    service: &Arc<Service>,
    rig: &mut Rig,
    job: &Arc<JobHandle>,
    plan: &Plan,
    steps: Vec<Step>,
    writer: SessionWriter,
) -> Result<(SessionWriter, StageResult), EngineError> {
    let metrics = service.metrics_arc();
    let depth = service.config().capture.queue_depth;
    let retries = service.config().capture.frame_retries;
    let exposures = plan.exposures_s.len();
    let patterns_total = plan.pattern_count();
    let frames_total = plan.frame_count();
    let already = frames_total - steps.len();
    job.update(
        |s| {
            s.progress.frames_total = frames_total;
            s.progress.frames_done = already;
            s.progress.patterns_total = patterns_total;
        },
        None,
    );
    job.set_state(JobState::Capturing);

    // Stage 3: processing.
    let processor = Processor::new(plan.clone(), writer.images(), writer.session())?;
    let (bracket_tx, mut bracket_rx) = mpsc::channel::<(String, Vec<RawFrame>)>(depth);
    let proc_job = job.clone();
    let proc_metrics = metrics.clone();
    let process_task = tokio::spawn(
        async move {
            let emit = |done: Vec<(String, &'static str)>| {
                for (pattern, stage) in done {
                    proc_job.emit(JobEvent::Processed {
                        pattern,
                        stage: stage.to_string(),
                    });
                }
            };
            // First what an earlier run recorded but did not get to process.
            let (mut processor, done) = on_worker(processor, Processor::catch_up).await?;
            emit(done?);
            while let Some((pattern, frames)) = bracket_rx.recv().await {
                proc_metrics.queue_leave();
                let (p, done) = on_worker(processor, move |p| p.add(&pattern, frames)).await?;
                processor = p;
                emit(done?);
            }
            Ok::<(), EngineError>(())
        }
        .in_current_span(),
    );

    // Stage 2: recording.
    let (frame_tx, mut frame_rx) = mpsc::channel::<Taken>(depth * exposures.max(1));
    let rec_metrics = metrics.clone();
    let rec_job = job.clone();
    let record_task = spawn_blocking_in_span(move || {
        let mut writer = writer;
        let mut pending: HashMap<String, Vec<(usize, RawFrame)>> = HashMap::new();
        let mut result: Result<(), EngineError> = Ok(());
        while let Some(t) = frame_rx.blocking_recv() {
            if result.is_err() {
                continue; // drain so capture is not blocked, keep the first error
            }
            if let Err(e) = writer.record_frame(&t.step.pattern, t.step.exposure_index, &t.frame) {
                result = Err(e.into());
                continue;
            }
            // Announced only now: a client told of a frame finds it in the
            // session's journal.
            rec_job.update(
                |s| {
                    let p = &mut s.progress;
                    p.frames_done = t.frames_done;
                    p.current_exposure_s = Some(t.step.exposure_s);
                    p.eta_s = t.eta_s;
                    if t.closes_pattern {
                        p.patterns_done += 1;
                    }
                },
                Some(JobEvent::Frame {
                    pattern: t.step.pattern.clone(),
                    pattern_index: t.step.pattern_index + 1,
                    patterns_total,
                    exposure_index: t.step.exposure_index + 1,
                    exposures,
                    exposure_s: t.step.exposure_s,
                    frames_done: t.frames_done,
                    frames_total,
                    eta_s: t.eta_s,
                }),
            );
            let list = pending.entry(t.step.pattern.clone()).or_default();
            list.push((t.step.exposure_index, t.frame));
            if t.closes_pattern {
                let mut got = pending.remove(&t.step.pattern).unwrap_or_default();
                // Exposures taken in an earlier run come from the session.
                let mut frames = Vec::with_capacity(exposures);
                for k in 0..exposures {
                    match got.iter().position(|(e, _)| *e == k) {
                        Some(i) => frames.push(got.swap_remove(i).1),
                        None => match writer.session().read_raw(&t.step.pattern, k) {
                            Ok(f) => frames.push(f),
                            Err(e) => {
                                result = Err(e.into());
                                break;
                            }
                        },
                    }
                }
                if result.is_err() {
                    continue;
                }
                rec_metrics.queue_enter();
                if bracket_tx
                    .blocking_send((t.step.pattern.clone(), frames))
                    .is_err()
                {
                    rec_metrics.queue_leave();
                    // Processing stopped; its error is reported by its task.
                    result = Err(EngineError::Internal("processing stopped".into()));
                }
            }
        }
        drop(bracket_tx);
        (writer, result)
    });

    // Stage 1: capture.
    let capture_result = capture_steps(service, rig, job, plan, &steps, retries, frame_tx).await;
    let (writer, record_result) = record_task
        .await
        .map_err(|e| EngineError::Internal(format!("recording thread stopped: {e}")))?;
    let process_result = process_task
        .await
        .map_err(|e| EngineError::Internal(format!("processing task stopped: {e}")))?;
    if job.stop_requested().is_none() {
        job.set_state(JobState::Processing);
    }
    // The first real cause wins: a capture error, else a storage error, else
    // a processing one (a recorder error may just echo processing stopping).
    let result = match (capture_result, record_result, process_result) {
        (Err(e), _, _) => Err(e),
        (Ok(_), _, Err(e)) => Err(e),
        (Ok(_), Err(e), _) => Err(e),
        (Ok(stop), Ok(()), Ok(())) => Ok(stop),
    };
    Ok((writer, result))
}

async fn capture_steps(
    service: &Arc<Service>,
    rig: &mut Rig,
    job: &Arc<JobHandle>,
    plan: &Plan,
    steps: &[Step],
    retries: u32,
    frame_tx: mpsc::Sender<Taken>,
) -> StageResult {
    let metrics = service.metrics_arc();
    let clock = rig.clock();
    let patterns_total = plan.pattern_count();
    let frames_total = plan.frame_count();
    let nominal_total = plan.nominal_seconds(steps);
    let t0 = clock.now();
    let mut nominal_done = 0.0;
    let mut done = frames_total - steps.len();
    let mut i = 0;
    while i < steps.len() {
        let pattern_index = steps[i].pattern_index;
        let end = steps[i..]
            .iter()
            .position(|s| s.pattern_index != pattern_index)
            .map_or(steps.len(), |n| i + n);
        let group = &steps[i..end];
        let pattern = group[0].pattern.clone();
        if let Some(stop) = job.stop_requested() {
            return Ok(Some(stop));
        }
        let span = tracing::info_span!("pattern", pattern = %pattern, index = pattern_index + 1, of = patterns_total);
        let stop = async {
            service
                .watchdog()
                .alive_for(Duration::from_secs_f64(plan.settle_s));
            rig.show(&pattern, plan.settle_s)
                .await
                .map_err(|why| EngineError::Projector {
                    pattern: pattern.clone(),
                    why,
                })?;
            nominal_done += plan.settle_s;
            job.update(|s| s.progress.current_pattern = Some(pattern.clone()), None);
            for (k, step) in group.iter().enumerate() {
                if k > 0 {
                    if let Some(stop) = job.stop_requested() {
                        return Ok(Some(stop));
                    }
                }
                let frame = take_frame(rig, job, step, retries, &metrics, service.watchdog())
                    .instrument(tracing::info_span!(
                        "frame",
                        exposure = step.exposure_index,
                        exposure_s = step.exposure_s
                    ))
                    .await?;
                service.watchdog().alive();
                metrics.frames_captured.fetch_add(1, Ordering::Relaxed);
                done += 1;
                nominal_done += step.exposure_s;
                let elapsed = (clock.now() - t0).as_secs_f64();
                let eta = if nominal_done > 0.0 {
                    Some((nominal_total - nominal_done).max(0.0) * elapsed / nominal_done)
                } else {
                    None
                };
                if frame_tx
                    .send(Taken {
                        step: step.clone(),
                        frame,
                        closes_pattern: k + 1 == group.len(),
                        frames_done: done,
                        eta_s: eta,
                    })
                    .await
                    .is_err()
                {
                    return Err(EngineError::Internal("the recorder stopped".into()));
                }
            }
            service.notify_status(&format!(
                "{}: pattern {}/{}",
                job.id(),
                pattern_index + 1,
                patterns_total
            ));
            Ok(None)
        }
        .instrument(span)
        .await?;
        if stop.is_some() {
            return Ok(stop);
        }
        i = end;
    }
    Ok(job.stop_requested())
}

async fn take_frame(
    rig: &mut Rig,
    job: &Arc<JobHandle>,
    step: &Step,
    retries: u32,
    metrics: &crate::metrics::Metrics,
    watchdog: &Watchdog,
) -> Result<RawFrame, EngineError> {
    let mut attempt = 0u32;
    loop {
        attempt += 1;
        watchdog.alive_for(Duration::from_secs_f64(step.exposure_s));
        match rig.capture(step.exposure_s).await {
            Ok(frame) => return Ok(frame),
            Err(e) if retryable(&e) && attempt <= retries => {
                metrics.frames_retried.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(attempt, error = %e, "frame failed; taking it again");
                job.update(
                    |s| s.progress.frames_retried += 1,
                    Some(JobEvent::Retry {
                        pattern: step.pattern.clone(),
                        exposure_s: step.exposure_s,
                        attempt,
                        why: e.to_string(),
                    }),
                );
            }
            Err(e) => {
                metrics.frames_failed.fetch_add(1, Ordering::Relaxed);
                return Err(EngineError::Frame {
                    pattern: step.pattern.clone(),
                    exposure_index: step.exposure_index,
                    exposure_s: step.exposure_s,
                    attempts: attempt,
                    why: e.to_string(),
                });
            }
        }
    }
}
