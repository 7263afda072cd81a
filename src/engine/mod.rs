//! The capture engine and the service around it.
//!
//! - `plan`: the (pattern, exposure) steps of a scan, computed up front (pure).
//! - `job`: job status, events and stop requests (pure bookkeeping).
//! - `request`: what clients may ask for, resolved against the config.
//! - `settings`: estimator settings from session records, files and flags,
//!   layered over the config (`replay`).
//! - `capture`: running a plan on the rig, pipelined through bounded queues.
//! - `process`: HDR merge, separation and estimation of recorded data; the
//!   live pipeline and `replay` both call it, so they agree bit for bit.
//! - [`Service`]: the jobs, the one-capture-at-a-time rule, references,
//!   sessions; what the HTTP layer and the `demo` command drive.

pub mod capture;
pub mod job;
pub mod plan;
pub mod process;
pub mod replay;
pub mod request;
pub mod settings;

use crate::config::{Config, ConfigError, EstimatorInput};
use crate::metrics::Metrics;
use crate::notify::{Notifier, Watchdog};
use crate::rig::{Rig, RigError};
use crate::session::{self, Session, SessionError, SessionKind, Status};
use chrono::Utc;
use job::{JobHandle, JobKind, JobState, JobStatus, Progress, StopReason};
use request::{EstimateRequest, ReferenceRequest, ResumeRequest, ScanRequest};
use serde_json::{json, Value};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    #[error("a capture is already running: {kind:?} job {running} (cancel it with POST /v1/scans/{running}/cancel or wait for it)")]
    Busy { running: String, kind: JobKind },
    #[error("no completed reference capture compatible with this rig: capture one first (POST /v1/references)")]
    NoReference,
    #[error("session {id:?} cannot be resumed: {why}")]
    NotResumable { id: String, why: String },
    #[error("{what} {id:?} does not exist")]
    NotFound { what: &'static str, id: String },
    #[error("session {id:?} cannot be used yet: {why}")]
    NotFinished { id: String, why: String },
    #[error("reference {reference:?} does not fit this scan: {why}")]
    Incompatible { reference: String, why: String },
    #[error(transparent)]
    Invalid(#[from] ConfigError),
    #[error("{0}")]
    Internal(String),
}

impl From<SessionError> for ServiceError {
    fn from(e: SessionError) -> Self {
        ServiceError::Internal(e.to_string())
    }
}

#[derive(Default)]
struct Table {
    jobs: HashMap<String, Arc<JobHandle>>,
    /// The capture job that holds the rig, if any.
    capture: Option<String>,
    /// Material sessions being re-estimated.
    estimating: Vec<String>,
}

/// The running service: one per process.
pub struct Service {
    config: Config,
    state_dir: PathBuf,
    rig: tokio::sync::Mutex<Rig>,
    rig_summary: Value,
    /// What the rig records in every session (the bracket and albedo are
    /// filled per capture); fixed while the service runs.
    template: session::Rig,
    /// The camera's exposure range, seconds, where it says.
    exposure_range: Option<(f64, f64)>,
    clock: Arc<dyn crate::clock::Clock>,
    sim: Option<hw_sim::Rig>,
    table: Mutex<Table>,
    metrics: Arc<Metrics>,
    notifier: Notifier,
    watchdog: Watchdog,
    shutting_down: AtomicBool,
    estimate_seq: AtomicU64,
}

fn lock(t: &Mutex<Table>) -> std::sync::MutexGuard<'_, Table> {
    t.lock().unwrap_or_else(|p| p.into_inner())
}

/// How a session's recorded status reads as a job state.
pub fn state_of(status: &Status) -> JobState {
    match status {
        Status::Running => JobState::Capturing,
        Status::Completed => JobState::Completed,
        Status::Cancelled => JobState::Cancelled,
        Status::Failed { .. } => JobState::Failed,
        Status::Interrupted { .. } => JobState::Interrupted,
    }
}

impl Service {
    /// Open the rig, create the state directory, mark runs a previous
    /// process left unfinished as interrupted.
    pub async fn start(config: Config) -> Result<Arc<Service>, ServiceError> {
        let state_dir = config.state_dir();
        session::atomic::create_dir_durable(&state_dir)?;
        let marked = {
            let dir = state_dir.clone();
            tokio::task::spawn_blocking(move || {
                session::interrupt_orphaned_runs(
                    &dir,
                    "the service stopped during the capture",
                    Utc::now(),
                )
            })
            .await
            .map_err(|e| {
                ServiceError::Internal(format!("scanning {}: {e}", state_dir.display()))
            })??
        };
        for id in &marked {
            tracing::warn!(session = %id, "session left running by a previous process marked interrupted");
        }
        let rig = {
            let config = config.clone();
            tokio::task::spawn_blocking(move || Rig::open(&config))
                .await
                .map_err(|e| ServiceError::Internal(format!("opening the rig: {e}")))?
                .map_err(|e: RigError| ServiceError::Internal(e.to_string()))?
        };
        let rig_summary = rig.summary();
        let template = rig.template().clone();
        let exposure_range = rig.exposure_range();
        let clock = rig.clock();
        let sim = rig.sim().cloned();
        tracing::info!(rig = %rig.description(), sessions = %state_dir.display(), "rig ready");
        let notifier = Notifier::from_env().unwrap_or_else(|e| {
            tracing::warn!(error = %e, "service-manager notification disabled");
            Notifier::disabled()
        });
        let watchdog = Watchdog::from_env(&notifier).unwrap_or_else(|e| {
            tracing::warn!(error = %e, "watchdog disabled");
            Watchdog::disabled()
        });
        let service = Arc::new(Service {
            config,
            state_dir,
            rig: tokio::sync::Mutex::new(rig),
            rig_summary,
            template,
            exposure_range,
            clock,
            sim,
            table: Mutex::new(Table::default()),
            metrics: Arc::new(Metrics::default()),
            notifier,
            watchdog,
            shutting_down: AtomicBool::new(false),
            estimate_seq: AtomicU64::new(0),
        });
        service.spawn_idle_watchdog();
        Ok(service)
    }

    /// While no capture runs, the watchdog is fed from this loop; during a
    /// capture the engine feeds it once per frame, and this loop only covers
    /// the step (settle, exposure) the engine announced, for as long as that
    /// step should take: a wedged capture starves it, a long exposure does
    /// not.
    fn spawn_idle_watchdog(self: &Arc<Self>) {
        let weak = Arc::downgrade(self);
        let tick = self.watchdog.idle_tick();
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(tick).await;
                let Some(s) = weak.upgrade() else { return };
                // Only a capture taking frames feeds the dog itself; its
                // processing and estimation tails take no frames (the
                // estimator is bounded by its iteration cap), so they are
                // fed from here like idle time.
                let job = {
                    let t = lock(&s.table);
                    t.capture.as_ref().and_then(|id| t.jobs.get(id)).cloned()
                };
                let taking_frames = job.is_some_and(|j| {
                    matches!(j.snapshot().state, JobState::Queued | JobState::Capturing)
                });
                if taking_frames {
                    s.watchdog.pulse();
                } else {
                    s.watchdog.alive();
                }
            }
        });
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    pub fn state_dir(&self) -> &Path {
        &self.state_dir
    }

    pub fn metrics(&self) -> &Metrics {
        &self.metrics
    }

    /// The rig's clock, seconds (virtual on a simulated rig).
    pub fn rig_seconds(&self) -> f64 {
        self.clock.now().as_secs_f64()
    }

    /// The simulator behind a simulated rig: its ground truth and faults.
    pub fn sim_rig(&self) -> Option<hw_sim::Rig> {
        self.sim.clone()
    }

    pub fn metrics_arc(&self) -> Arc<Metrics> {
        self.metrics.clone()
    }

    pub fn watchdog(&self) -> &Watchdog {
        &self.watchdog
    }

    pub fn notify_ready(&self) {
        if let Err(e) = self.notifier.ready("idle") {
            tracing::warn!(error = %e, "cannot tell the service manager we are ready");
        }
    }

    pub fn notify_status(&self, status: &str) {
        if let Err(e) = self.notifier.status(status) {
            tracing::debug!(error = %e, "status notification failed");
        }
    }

    pub fn health(&self) -> Value {
        let capture = lock(&self.table).capture.clone();
        json!({
            "status": "ok",
            "version": env!("CARGO_PKG_VERSION"),
            "rig": self.rig_summary,
            "capture": capture,
            "state_dir": self.state_dir.display().to_string(),
        })
    }

    fn register(&self, status: JobStatus) -> Arc<JobHandle> {
        let handle = Arc::new(JobHandle::new(status));
        lock(&self.table).jobs.insert(handle.id(), handle.clone());
        handle
    }

    /// `Busy` naming the running capture, if one runs.
    fn check_idle(&self) -> Result<(), ServiceError> {
        Self::busy(&lock(&self.table))
    }

    fn busy(t: &Table) -> Result<(), ServiceError> {
        match &t.capture {
            Some(running) => Err(ServiceError::Busy {
                running: running.clone(),
                kind: t
                    .jobs
                    .get(running)
                    .map(|j| j.snapshot().kind)
                    .unwrap_or(JobKind::Material),
            }),
            None => Ok(()),
        }
    }

    /// Claim the rig for `id`, or say who holds it.
    fn claim_rig(&self, id: &str) -> Result<(), ServiceError> {
        if self.shutting_down.load(Ordering::SeqCst) {
            return Err(ServiceError::Internal(
                "the service is shutting down".into(),
            ));
        }
        let mut t = lock(&self.table);
        Self::busy(&t)?;
        t.capture = Some(id.to_string());
        Ok(())
    }

    fn release_rig(&self, id: &str) {
        let mut t = lock(&self.table);
        if t.capture.as_deref() == Some(id) {
            t.capture = None;
        }
    }

    /// Start a reference capture. Returns once the job is registered; the
    /// capture runs in the background.
    pub fn start_reference(
        self: &Arc<Self>,
        req: ReferenceRequest,
    ) -> Result<JobStatus, ServiceError> {
        request::check_label(&req.label)?;
        let (bracket, settle) =
            request::resolve_timing(&req.exposures_s, req.settle_s, &self.config)?;
        request::check_bracket_fits(&bracket, self.exposure_range)?;
        let albedo = match req.plate_albedo {
            Some(a) => {
                crate::config::validate_albedo("plate_albedo", a)?;
                Some(a)
            }
            None => None,
        };
        let id = session::new_session_id(SessionKind::Reference, Utc::now());
        self.claim_rig(&id)?;
        let spec = capture::CaptureSpec {
            kind: JobKind::Reference,
            session_id: id.clone(),
            reference: None,
            exposures_s: bracket,
            settle_s: settle,
            plate_albedo: albedo,
            label: req.label,
            estimate: None,
            resume: false,
        };
        Ok(self.launch_capture(spec))
    }

    /// Start a material scan against a compatible reference.
    pub fn start_scan(self: &Arc<Self>, req: ScanRequest) -> Result<JobStatus, ServiceError> {
        request::check_label(&req.label)?;
        if let Some(r) = &req.reference {
            crate::engine::validate_id("reference", r)?;
        }
        if let Some(e) = &req.exposures_s {
            crate::config::validate_bracket("exposures_s", e)?;
        }
        let (_, settle) = request::resolve_timing(&req.exposures_s, req.settle_s, &self.config)?;
        let params = req.estimator.resolve(&self.config)?;
        // A running capture is the first thing to report: the reference it
        // may be taking is not complete yet.
        self.check_idle()?;
        let estimate = req.estimate.unwrap_or(true).then_some(params);
        let reference = self.pick_reference(
            req.reference.as_deref(),
            req.exposures_s.as_deref(),
            estimate.as_ref().map(|p| p.input),
        )?;
        let bracket = reference.rig().exposure_bracket_s.clone();
        request::check_bracket_fits(&bracket, self.exposure_range)?;
        let id = session::new_session_id(SessionKind::Material, Utc::now());
        self.claim_rig(&id)?;
        let spec = capture::CaptureSpec {
            kind: JobKind::Material,
            session_id: id,
            reference: Some(reference.id().to_string()),
            exposures_s: bracket,
            settle_s: settle,
            plate_albedo: Some(reference.rig().plate_albedo),
            label: req.label,
            estimate,
            resume: false,
        };
        Ok(self.launch_capture(spec))
    }

    fn launch_capture(self: &Arc<Self>, spec: capture::CaptureSpec) -> JobStatus {
        let status = JobStatus {
            id: spec.session_id.clone(),
            kind: spec.kind,
            state: JobState::Queued,
            session: spec.session_id.clone(),
            reference: spec.reference.clone(),
            created_at: Utc::now(),
            finished_at: None,
            progress: Progress::default(),
            error: None,
            result: None,
        };
        let job = self.register(status);
        let snapshot = job.snapshot();
        let service = self.clone();
        tokio::spawn(async move {
            let id = job.id();
            let kind = spec.kind;
            let started = std::time::Instant::now();
            let outcome = {
                let mut rig = service.rig.lock().await;
                capture::run(&service, &mut rig, &job, spec).await
            };
            let capture_s = started.elapsed().as_secs_f64();
            let (state, error) = match outcome {
                Ok(state) => (state, None),
                Err(e) => {
                    tracing::error!(job = %id, error = %e, "capture failed");
                    (JobState::Failed, Some(e.to_string()))
                }
            };
            let error = error.or_else(|| match state {
                JobState::Cancelled => Some("cancelled on request".to_string()),
                JobState::Interrupted => {
                    Some("the service shut down during the capture".to_string())
                }
                _ => None,
            });
            service.release_rig(&id);
            let kind_name = serde_json::to_value(kind)
                .ok()
                .and_then(|v| v.as_str().map(str::to_string))
                .unwrap_or_default();
            let state_name = serde_json::to_value(state)
                .ok()
                .and_then(|v| v.as_str().map(str::to_string))
                .unwrap_or_default();
            service
                .metrics
                .job_finished(&kind_name, &state_name, Some(capture_s));
            job.finish(state, error);
            service.notify_status("idle");
        });
        snapshot
    }

    /// Resume an interrupted, failed or cancelled capture: the same session
    /// takes only the frames it lacks (after processing what it already
    /// holds), on this rig, with the bracket, settle time and estimator
    /// settings it was started with; it then ends like an uninterrupted one.
    pub fn resume(
        self: &Arc<Self>,
        id: &str,
        req: ResumeRequest,
    ) -> Result<JobStatus, ServiceError> {
        let session = self.open_session(id)?;
        let refuse = |why: String| ServiceError::NotResumable {
            id: id.to_string(),
            why,
        };
        let m = session.manifest();
        match &m.status {
            Status::Completed => {
                return Err(refuse(format!(
                    "its capture is already completed (to estimate it again: POST /v1/sessions/{id}/estimate)"
                )))
            }
            Status::Running if self.running_capture().as_deref() == Some(id) => {
                return Err(ServiceError::Busy {
                    running: id.to_string(),
                    kind: self
                        .job(id)
                        .map_or(JobKind::Material, |j| j.snapshot().kind),
                })
            }
            Status::Running if session.writer_alive() => {
                return Err(refuse("another process is capturing it".into()))
            }
            _ => {}
        }
        if m.replay_from != session::ReplayFrom::Raw {
            return Err(refuse(
                "it was built from HDR or separated images, not captured".into(),
            ));
        }
        capture::check_rig(&m.rig, &self.template)
            .map_err(|why| refuse(format!("this rig differs from the one that took it: {why}")))?;
        let kind = match m.kind {
            SessionKind::Reference => JobKind::Reference,
            SessionKind::Material => JobKind::Material,
        };
        let settle_s = m
            .extra
            .get(capture::EXTRA_SETTLE)
            .and_then(Value::as_f64)
            .ok_or_else(|| refuse(format!("its manifest records no {}", capture::EXTRA_SETTLE)))?;
        let bracket = m.rig.exposure_bracket_s.clone();
        let plan = capture::plan_for(kind, bracket.clone(), settle_s)
            .map_err(|e| refuse(format!("its plan cannot be rebuilt: {e}")))?;
        if !plan.all_patterns().eq(m.plan.iter()) {
            return Err(refuse(
                "its plan differs from the plan this version captures".into(),
            ));
        }
        // What a material scan was started with: settings, or `null` for no
        // estimate; sessions from before this was recorded get the defaults.
        let estimate = if kind == JobKind::Material && req.estimate != Some(false) {
            let defaults = || request::EstimatorSettings::default().resolve(&self.config);
            let recorded: Option<request::EstimatorParams> =
                match m.extra.get(capture::EXTRA_ESTIMATE) {
                    Some(v) => serde_json::from_value(v.clone()).map_err(|e| {
                        refuse(format!(
                            "its manifest's extra.{} is not estimator settings: {e}",
                            capture::EXTRA_ESTIMATE
                        ))
                    })?,
                    None => Some(defaults()?),
                };
            match recorded {
                None if req.estimate == Some(true) => Some(defaults()?),
                recorded => recorded,
            }
        } else {
            None
        };
        let reference = match (&m.reference, kind) {
            (Some(r), JobKind::Material) => {
                let rs = self
                    .open_session(r)
                    .map_err(|_| refuse(format!("its reference session {r:?} is gone")))?;
                capture::check_reference(
                    &rs,
                    &self.template,
                    Some(&bracket),
                    estimate.as_ref().map(|p| p.input),
                )
                .map_err(|why| ServiceError::Incompatible {
                    reference: r.clone(),
                    why,
                })?;
                Some(r.clone())
            }
            (None, JobKind::Material) => return Err(refuse("it names no reference".into())),
            _ => None,
        };
        let label = m
            .extra
            .get("label")
            .and_then(Value::as_str)
            .map(str::to_string);
        self.claim_rig(id)?;
        let spec = capture::CaptureSpec {
            kind,
            session_id: id.to_string(),
            reference,
            exposures_s: bracket,
            settle_s,
            plate_albedo: Some(m.rig.plate_albedo),
            label,
            estimate,
            resume: true,
        };
        Ok(self.launch_capture(spec))
    }

    /// The reference a scan uses: the one named (checked), else the newest
    /// completed compatible one.
    fn pick_reference(
        &self,
        named: Option<&str>,
        bracket: Option<&[f64]>,
        input: Option<EstimatorInput>,
    ) -> Result<Session, ServiceError> {
        let template = &self.template;
        if let Some(id) = named {
            let s = match Session::open_in(&self.state_dir, id) {
                Ok(s) => s,
                Err(SessionError::Missing { .. }) => {
                    return Err(ServiceError::NotFound {
                        what: "reference session",
                        id: id.to_string(),
                    })
                }
                Err(e) => return Err(e.into()),
            };
            capture::check_reference(&s, template, bracket, input).map_err(|why| {
                ServiceError::Incompatible {
                    reference: id.to_string(),
                    why,
                }
            })?;
            return Ok(s);
        }
        let list = session::list_sessions(&self.state_dir)?;
        let mut last_reason = None;
        for summary in list.sessions.iter().rev() {
            let m = &summary.manifest;
            if m.kind != SessionKind::Reference || m.status != Status::Completed {
                continue;
            }
            let s = Session::open(&summary.dir)?;
            match capture::check_reference(&s, template, bracket, input) {
                Ok(()) => return Ok(s),
                Err(why) => last_reason = Some((m.id.clone(), why)),
            }
        }
        match last_reason {
            Some((reference, why)) => Err(ServiceError::Incompatible { reference, why }),
            None => Err(ServiceError::NoReference),
        }
    }

    /// Re-estimate a completed material session.
    pub fn start_estimate(
        self: &Arc<Self>,
        session_id: &str,
        req: EstimateRequest,
    ) -> Result<JobStatus, ServiceError> {
        validate_id("session", session_id)?;
        let params = req.settings().resolve(&self.config)?;
        if let Some(r) = &req.reference {
            validate_id("reference", r)?;
        }
        let material = self.open_session(session_id)?;
        if material.manifest().kind != SessionKind::Material {
            return Err(ServiceError::NotFinished {
                id: session_id.into(),
                why: "it is a reference session; estimation runs on material sessions".into(),
            });
        }
        if material.status() != &Status::Completed {
            return Err(ServiceError::NotFinished {
                id: session_id.into(),
                why: format!(
                    "its status is {:?}; only completed scans can be estimated",
                    material.status()
                ),
            });
        }
        let reference_id = req
            .reference
            .clone()
            .or_else(|| material.manifest().reference.clone())
            .ok_or_else(|| ServiceError::NotFinished {
                id: session_id.into(),
                why: "it names no reference session".into(),
            })?;
        let reference = self.open_session(&reference_id).map_err(|e| match e {
            ServiceError::NotFound { id, .. } => ServiceError::NotFound {
                what: "reference session",
                id,
            },
            other => other,
        })?;
        process::check_pair(&reference, &material, params.input).map_err(|why| {
            ServiceError::Incompatible {
                reference: reference_id.clone(),
                why,
            }
        })?;
        {
            let mut t = lock(&self.table);
            if t.estimating.iter().any(|s| s == session_id) {
                return Err(ServiceError::NotFinished {
                    id: session_id.into(),
                    why: "an estimate of it is already running".into(),
                });
            }
            t.estimating.push(session_id.to_string());
        }
        let n = self.estimate_seq.fetch_add(1, Ordering::SeqCst) + 1;
        let id = format!("{session_id}.estimate-{n}");
        let job = self.register(JobStatus {
            id: id.clone(),
            kind: JobKind::Estimate,
            state: JobState::Queued,
            session: session_id.to_string(),
            reference: Some(reference_id),
            created_at: Utc::now(),
            finished_at: None,
            progress: Progress::default(),
            error: None,
            result: None,
        });
        let snapshot = job.snapshot();
        let service = self.clone();
        let session_id = session_id.to_string();
        tokio::spawn(async move {
            job.set_state(JobState::Estimating);
            let metrics = service.metrics.clone();
            // The capture's span, so a re-estimate logs under the same
            // `SCAN=` as the scan's own estimate.
            let span = tracing::info_span!("scan", scan = %session_id, kind = ?JobKind::Estimate);
            let outcome = span
                .in_scope(|| {
                    capture::spawn_blocking_in_span(move || {
                        let started = std::time::Instant::now();
                        let out = process::estimate_into(&reference, &material, &params);
                        metrics.estimator_finished(started.elapsed().as_secs_f64());
                        out
                    })
                })
                .await;
            {
                let mut t = lock(&service.table);
                t.estimating.retain(|s| s != &session_id);
            }
            let (state, error) = match outcome {
                Ok(Ok(summary)) => {
                    job.update(|s| s.result = Some(summary), None);
                    (JobState::Completed, None)
                }
                Ok(Err(e)) => (JobState::Failed, Some(e.to_string())),
                Err(e) => (
                    JobState::Failed,
                    Some(format!("the estimator stopped abnormally: {e}")),
                ),
            };
            service.metrics.job_finished(
                "estimate",
                if state == JobState::Completed {
                    "completed"
                } else {
                    "failed"
                },
                None,
            );
            job.finish(state, error);
        });
        Ok(snapshot)
    }

    fn open_session(&self, id: &str) -> Result<Session, ServiceError> {
        validate_id("session", id)?;
        match Session::open_in(&self.state_dir, id) {
            Ok(s) => Ok(s),
            Err(SessionError::Missing { .. }) | Err(SessionError::UnsafeName { .. }) => {
                Err(ServiceError::NotFound {
                    what: "session",
                    id: id.to_string(),
                })
            }
            Err(e) => Err(e.into()),
        }
    }

    /// A job by id. Capture jobs of earlier processes are rebuilt from their
    /// session's manifest.
    pub fn job(&self, id: &str) -> Result<Arc<JobHandle>, ServiceError> {
        if let Some(j) = lock(&self.table).jobs.get(id) {
            return Ok(j.clone());
        }
        let not_found = || ServiceError::NotFound {
            what: "job",
            id: id.to_string(),
        };
        if validate_id("job", id).is_err() {
            return Err(not_found());
        }
        let s = match Session::open_in(&self.state_dir, id) {
            Ok(s) => s,
            Err(_) => return Err(not_found()),
        };
        let m = s.manifest();
        let planned = s.planned_frames().len();
        let done = planned - s.missing_frames().len();
        let status = JobStatus {
            id: id.to_string(),
            kind: match m.kind {
                SessionKind::Reference => JobKind::Reference,
                SessionKind::Material => JobKind::Material,
            },
            state: state_of(&m.status),
            session: id.to_string(),
            reference: m.reference.clone(),
            created_at: m.created,
            finished_at: m.finished,
            progress: Progress {
                frames_done: done,
                frames_total: planned,
                patterns_total: m.plan.len(),
                ..Progress::default()
            },
            error: match &m.status {
                Status::Failed { reason } | Status::Interrupted { reason } => Some(reason.clone()),
                _ => None,
            },
            result: s.read_json::<Value>(process::SUMMARY_FILE).ok(),
        };
        Ok(Arc::new(JobHandle::new(status)))
    }

    /// Ask a job to stop after its current frame.
    pub fn cancel(&self, id: &str) -> Result<JobStatus, ServiceError> {
        let job = self.job(id)?;
        job.request_stop(StopReason::Cancel);
        Ok(job.snapshot())
    }

    /// Stop the running capture (it ends `interrupted`) and wait for it.
    pub async fn shutdown(&self) {
        self.shutting_down.store(true, Ordering::SeqCst);
        if let Err(e) = self.notifier.stopping("stopping") {
            tracing::debug!(error = %e, "stopping notification failed");
        }
        let running = {
            let t = lock(&self.table);
            t.capture.as_ref().and_then(|id| t.jobs.get(id).cloned())
        };
        if let Some(job) = running {
            job.request_stop(StopReason::Shutdown);
            // The frame in progress finishes first: give it the longest
            // exposure plus slack, then leave the session to recovery.
            let limit = Duration::from_secs_f64(crate::config::MAX_EXPOSURE_S + 5.0);
            if tokio::time::timeout(limit, job.wait()).await.is_err() {
                tracing::error!(job = %job.id(), "capture did not stop in time; its session is left to recovery");
            }
        }
    }

    /// Every session under the state directory, newest first.
    pub fn list_sessions(&self) -> Result<Vec<Value>, ServiceError> {
        let list = session::list_sessions(&self.state_dir)?;
        for (dir, e) in &list.unreadable {
            tracing::warn!(dir = %dir.display(), error = %e, "unreadable session skipped");
        }
        Ok(list
            .sessions
            .iter()
            .rev()
            .map(|s| {
                let m = &s.manifest;
                // How far a capture got is in the journal, not the manifest.
                let frames = match Session::open(&s.dir) {
                    Ok(session) => Some(session.frame_counts()),
                    Err(e) => {
                        tracing::warn!(dir = %s.dir.display(), error = %e, "session frames unreadable");
                        None
                    }
                };
                json!({
                    "id": m.id,
                    "kind": m.kind,
                    "status": m.status,
                    "created": m.created,
                    "finished": m.finished,
                    "reference": m.reference,
                    "label": m.extra.get("label"),
                    "frames_recorded": frames.map(|(recorded, _)| recorded),
                    "frames_planned": frames.map(|(_, planned)| planned),
                })
            })
            .collect())
    }

    /// A session's manifest, frame count and file list.
    pub fn session(&self, id: &str) -> Result<Value, ServiceError> {
        let s = self.open_session(id)?;
        let files = s.files()?;
        let (recorded, planned) = s.frame_counts();
        Ok(json!({
            "id": s.id(),
            "manifest": s.manifest(),
            "frames_recorded": recorded,
            "frames_planned": planned,
            "files": files,
            "result": s.read_json::<Value>(process::SUMMARY_FILE).ok(),
        }))
    }

    /// The path of a file inside a session, checked to stay inside it.
    pub fn session_file(&self, id: &str, name: &str) -> Result<PathBuf, ServiceError> {
        let s = self.open_session(id)?;
        let not_found = || ServiceError::NotFound {
            what: "session file",
            id: format!("{id}/{name}"),
        };
        let path = s.file_path(name).map_err(|_| not_found())?;
        // Belt and braces: resolve links and insist on the state directory.
        let real = path.canonicalize().map_err(|_| not_found())?;
        let root = self.state_dir.canonicalize().map_err(|_| not_found())?;
        if !real.starts_with(&root) || !real.is_file() {
            return Err(not_found());
        }
        Ok(real)
    }

    /// The running capture's id, if any.
    pub fn running_capture(&self) -> Option<String> {
        lock(&self.table).capture.clone()
    }
}

/// Ids from clients: the session store's name rules.
pub fn validate_id(field: &'static str, id: &str) -> Result<(), ServiceError> {
    session::validate_component(id, "id").map_err(|e| {
        ServiceError::Invalid(ConfigError::Invalid {
            field,
            value: format!("{id:?}"),
            why: e.to_string(),
        })
    })
}
