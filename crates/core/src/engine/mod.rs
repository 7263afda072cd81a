//! The capture engine and the service around it.
//!
//! - `plan`: the (pattern, exposure) steps of a scan, computed up front (pure).
//! - `reference`: which reference may serve a material (pure; one rule set
//!   for scans, resumes and re-estimates).
//! - `resume`: whether a session's capture can be resumed, and how (pure).
//! - `job`: job status, events, state transitions and stop requests (pure
//!   bookkeeping).
//! - `request`: what clients may ask for, resolved against the config.
//! - `settings`: estimator settings from session records, files and flags,
//!   layered over the config (`replay`).
//! - `capture`: running a plan on the rig, pipelined through bounded queues.
//! - `process`: HDR merge, separation and estimation of recorded data; the
//!   live pipeline and `replay` both call it, so they agree bit for bit.
//! - `live`: the console's single frames and projector control between
//!   captures, refused while one holds the rig.
//! - `results`: a stored estimate relit under a chosen light, and a whole
//!   session as one streamed archive, for the console.
//! - [`Service`]: the jobs, the one-capture-at-a-time rule, references,
//!   sessions; what the HTTP layer and the `demo` command drive. Its
//!   methods that read sessions are async and do that reading on the
//!   blocking pool, never on the async workers.

pub mod capture;
#[cfg(test)]
mod fixtures;
pub mod job;
pub mod live;
pub mod memory;
mod meter;
mod overlap;
pub mod plan;
pub mod process;
pub mod reference;
pub mod replay;
pub mod request;
pub mod results;
pub mod resume;
pub mod settings;

use crate::config::{BracketMode, Config, ConfigError, EstimatorInput};
use crate::metrics::Metrics;
use crate::notify::{Notifier, Watchdog};
use crate::rig::{Rig, RigError};
use crate::session::{self, Session, SessionError, SessionKind, Status};
use chrono::Utc;
use job::{JobHandle, JobKind, JobState, JobStatus, StopReason};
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
    /// An estimate would need more memory than it may use: refused before
    /// anything is captured or claimed.
    #[error(
        "an estimate of the {}x{} ROI at ({}, {}) ({patterns} patterns of the {input} input, about \
         {directions} pattern directions kept, {channels} colour channel(s)) would need about \
         {needed_gib:.1} GiB of memory; estimates may use {limit_gib:.1} GiB \
         (estimator.memory_limit_mib, by default 80 % of the machine's memory): {advice}",
        .roi.width, .roi.height, .roi.x, .roi.y
    )]
    TooLarge {
        roi: crate::image::Rect,
        input: EstimatorInput,
        patterns: usize,
        directions: usize,
        channels: usize,
        needed_gib: f64,
        limit_gib: f64,
        advice: String,
    },
    /// The camera is held by another live request (not by a capture).
    #[error("the camera is busy: {0}")]
    CameraBusy(String),
    #[error("{0}")]
    Internal(String),
}

impl From<SessionError> for ServiceError {
    fn from(e: SessionError) -> Self {
        ServiceError::Internal(e.to_string())
    }
}

impl ServiceError {
    /// A missing session named for the role it was asked for in.
    fn naming(self, what: &'static str) -> ServiceError {
        match self {
            ServiceError::NotFound { id, .. } => ServiceError::NotFound { what, id },
            other => other,
        }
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
    /// The camera's gain range, where it says.
    gain_range: Option<(f64, f64)>,
    clock: Arc<dyn crate::clock::Clock>,
    sim: Option<hw_sim::Rig>,
    table: Mutex<Table>,
    metrics: Arc<Metrics>,
    notifier: Notifier,
    watchdog: Watchdog,
    shutting_down: AtomicBool,
    estimate_seq: AtomicU64,
    /// The most memory an estimate may use ([`memory::limit_bytes`]).
    estimate_memory_limit: Option<u64>,
    /// The console's latest live frame.
    live: Mutex<Option<Arc<live::LiveFrame>>>,
    live_seq: AtomicU64,
}

fn lock(t: &Mutex<Table>) -> std::sync::MutexGuard<'_, Table> {
    t.lock().unwrap_or_else(|p| p.into_inner())
}

fn lock_live(
    l: &Mutex<Option<Arc<live::LiveFrame>>>,
) -> std::sync::MutexGuard<'_, Option<Arc<live::LiveFrame>>> {
    l.lock().unwrap_or_else(|p| p.into_inner())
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
        let gain_range = rig.gain_range();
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
        let estimate_memory_limit = memory::limit_bytes(&config);
        let service = Arc::new(Service {
            config,
            state_dir,
            rig: tokio::sync::Mutex::new(rig),
            rig_summary,
            template,
            exposure_range,
            gain_range,
            clock,
            sim,
            table: Mutex::new(Table::default()),
            metrics: Arc::new(Metrics::default()),
            notifier,
            watchdog,
            shutting_down: AtomicBool::new(false),
            estimate_seq: AtomicU64::new(0),
            estimate_memory_limit,
            live: Mutex::new(None),
            live_seq: AtomicU64::new(0),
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
                    matches!(
                        j.snapshot().state,
                        JobState::Queued | JobState::Metering | JobState::Capturing
                    )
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
            "defaults": self.request_defaults(),
        })
    }

    /// What a capture request's absent fields become (`[capture]`,
    /// `[estimator]`): the console shows them beside its fields.
    fn request_defaults(&self) -> Value {
        let e = &self.config.estimator;
        json!({
            "exposures_s": self.config.capture.exposures_s,
            "bracket": self.config.capture.bracket,
            "settle_s": self.config.default_settle_s(),
            "estimator": {
                "input": e.input,
                "gaussians": e.gaussians,
                "heldout": e.heldout,
                "max_outer_iterations": e.max_outer_iterations,
                "target_rel_residual": e.target_rel_residual,
            },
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

    /// What a capture may use of the service.
    fn capture_context(&self) -> capture::CaptureContext {
        capture::CaptureContext {
            state_dir: self.state_dir.clone(),
            metrics: self.metrics.clone(),
            watchdog: self.watchdog.clone(),
            notifier: self.notifier.clone(),
            queue_depth: self.config.capture.queue_depth,
            frame_retries: self.config.capture.frame_retries,
            raw_compression: self.config.capture.raw_compression,
            plane_compression: self.config.capture.plane_compression,
            estimate_memory_limit: self.estimate_memory_limit,
        }
    }

    /// Run `work`, which reads or writes sessions, on the blocking pool.
    async fn on_storage<T: Send + 'static>(
        self: &Arc<Self>,
        work: impl FnOnce(&Arc<Service>) -> Result<T, ServiceError> + Send + 'static,
    ) -> Result<T, ServiceError> {
        let service = self.clone();
        tokio::task::spawn_blocking(move || work(&service))
            .await
            .map_err(|e| {
                ServiceError::Internal(format!("a storage thread stopped abnormally: {e}"))
            })?
    }

    /// Start a reference capture. Returns once the job is registered; the
    /// capture runs in the background.
    pub fn start_reference(
        self: &Arc<Self>,
        req: ReferenceRequest,
    ) -> Result<JobStatus, ServiceError> {
        request::check_label(&req.label)?;
        let mode = request::resolve_bracket_mode(req.bracket, &req.exposures_s, &self.config)?;
        let (fixed, settle) =
            request::resolve_timing(&req.exposures_s, req.settle_s, &self.config)?;
        let (bracket, bracketing) = match mode {
            BracketMode::Fixed => (fixed, plan::Bracketing::Fixed),
            BracketMode::Adaptive => {
                let adaptive = &self.config.capture.adaptive;
                (
                    adaptive.ladder(self.exposure_range),
                    plan::Bracketing::Adaptive(adaptive.reference_target(&fixed)),
                )
            }
        };
        request::check_bracket_fits(&bracket, self.exposure_range)?;
        if let Some(a) = req.plate_albedo {
            crate::config::validate_albedo("plate_albedo", a)?;
        }
        let id = session::new_session_id(SessionKind::Reference, Utc::now());
        self.claim_rig(&id)?;
        Ok(self.launch_capture(capture::CaptureSpec {
            kind: SessionKind::Reference,
            session_id: id,
            reference: None,
            exposures_s: bracket,
            bracketing,
            settle_s: settle,
            plate_albedo: req.plate_albedo,
            label: req.label,
            estimate: None,
            recorded_order: None,
            resume: false,
        }))
    }

    /// A material scan's bracket and how its patterns take it: a fixed
    /// bracket (the one requested, else a fixed reference's, else
    /// `capture.exposures_s`) for each, or the adaptive ladder, inside the
    /// camera's range, to choose from.
    fn material_bracket(
        &self,
        reference: &session::Manifest,
        mode: BracketMode,
        requested: Option<&[f64]>,
    ) -> (Vec<f64>, plan::Bracketing) {
        let c = &self.config.capture;
        match mode {
            BracketMode::Adaptive => (
                c.adaptive.ladder(self.exposure_range),
                plan::Bracketing::Adaptive(c.adaptive.target()),
            ),
            BracketMode::Fixed => {
                let bracket = match requested {
                    Some(b) => b.to_vec(),
                    None if reference.adaptive_exposures() => c.exposures_s.clone(),
                    None => reference.rig.exposure_bracket_s.clone(),
                };
                (bracket, plan::Bracketing::Fixed)
            }
        }
    }

    /// Start a material scan against a compatible reference.
    pub async fn start_scan(self: &Arc<Self>, req: ScanRequest) -> Result<JobStatus, ServiceError> {
        request::check_label(&req.label)?;
        if let Some(r) = &req.reference {
            validate_id("reference", r)?;
        }
        if let Some(e) = &req.exposures_s {
            crate::config::validate_bracket("exposures_s", e)?;
        }
        let mode = request::resolve_bracket_mode(req.bracket, &req.exposures_s, &self.config)?;
        let (_, settle) = request::resolve_timing(&req.exposures_s, req.settle_s, &self.config)?;
        let params = req.estimator.resolve(&self.config)?;
        // A running capture is the first thing to report: the reference it
        // may be taking is not complete yet.
        self.check_idle()?;
        let estimate = req.estimate.unwrap_or(true).then_some(params);
        self.on_storage(move |s| {
            let reference = s.pick_reference(
                req.reference.as_deref(),
                req.exposures_s.as_deref(),
                estimate.as_ref().map(|p| p.input),
            )?;
            let (bracket, bracketing) =
                s.material_bracket(&reference, mode, req.exposures_s.as_deref());
            request::check_bracket_fits(&bracket, s.exposure_range)?;
            if let Some(params) = &estimate {
                let plate = s.open_session(&reference.id)?;
                s.check_estimate_memory(&plate, &s.template, params, memory::SCAN_INSTEAD)?;
            }
            let id = session::new_session_id(SessionKind::Material, Utc::now());
            s.claim_rig(&id)?;
            Ok(s.launch_capture(capture::CaptureSpec {
                kind: SessionKind::Material,
                session_id: id,
                reference: Some(reference.id),
                exposures_s: bracket,
                bracketing,
                settle_s: settle,
                plate_albedo: Some(reference.rig.plate_albedo),
                label: req.label,
                estimate,
                recorded_order: None,
                resume: false,
            }))
        })
        .await
    }

    fn launch_capture(self: &Arc<Self>, spec: capture::CaptureSpec) -> JobStatus {
        let job = self.register(JobStatus::queued(
            spec.session_id.clone(),
            spec.kind.into(),
            spec.session_id.clone(),
            spec.reference.clone(),
        ));
        let snapshot = job.snapshot();
        let service = self.clone();
        tokio::spawn(async move {
            let kind = JobKind::from(spec.kind);
            let started = std::time::Instant::now();
            let outcome = {
                let ctx = service.capture_context();
                let mut rig = service.rig.lock().await;
                capture::run(&ctx, &mut rig, &job, spec).await
            };
            let capture_s = started.elapsed().as_secs_f64();
            if let Err(e) = &outcome {
                tracing::error!(job = %job.id(), error = %e, "capture failed");
            }
            let (state, error) = JobState::ending(outcome.map_err(|e| e.to_string()));
            service.release_rig(&job.id());
            service
                .metrics
                .job_finished(kind.name(), state.name(), Some(capture_s));
            job.finish(state, error);
            service.notify_status("idle");
        });
        snapshot
    }

    /// Resume an interrupted, failed or cancelled capture: the same session
    /// takes only the frames it lacks (after processing what it already
    /// holds), on this rig, with the bracket, settle time and estimator
    /// settings it was started with; it then ends like an uninterrupted one.
    pub async fn resume(
        self: &Arc<Self>,
        id: &str,
        req: ResumeRequest,
    ) -> Result<JobStatus, ServiceError> {
        // A capture started a moment ago may have no session on disk yet:
        // it is busy, not missing.
        if self.running_capture().as_deref() == Some(id) {
            self.check_idle()?;
        }
        let id = id.to_string();
        self.on_storage(move |s| {
            let session = s.open_session(&id)?;
            let m = session.manifest();
            let reference = match &m.reference {
                Some(r) => s.open_session(r).ok(),
                None => None,
            };
            let has_hdr = |p: &str| reference.as_ref().is_some_and(|r| r.has_hdr(p));
            let facts = resume::Facts {
                manifest: m,
                capturing_here: s.running_capture().as_deref() == Some(id.as_str()),
                writer_alive: session.writer_alive(),
                reference: reference.as_ref().map(|r| reference::Candidate {
                    manifest: r.manifest(),
                    has_hdr: &has_hdr,
                }),
            };
            let spec =
                resume::resume_spec(&facts, &s.template, &req, &s.config).map_err(|r| match r {
                    resume::Refusal::Busy => ServiceError::Busy {
                        running: id.clone(),
                        kind: m.kind.into(),
                    },
                    resume::Refusal::NotResumable(why) => ServiceError::NotResumable {
                        id: id.clone(),
                        why,
                    },
                    resume::Refusal::Incompatible { reference, why } => {
                        ServiceError::Incompatible { reference, why }
                    }
                    resume::Refusal::Invalid(e) => ServiceError::Invalid(e),
                })?;
            if let (Some(params), Some(plate)) = (&spec.estimate, &reference) {
                s.check_estimate_memory(plate, &m.rig, params, memory::RESUME_INSTEAD)?;
            }
            s.claim_rig(&id)?;
            Ok(s.launch_capture(spec))
        })
        .await
    }

    /// The most memory an estimate may use, bytes ([`memory::limit_bytes`]).
    pub fn estimate_memory_limit(&self) -> Option<u64> {
        self.estimate_memory_limit
    }

    /// Refuses an estimate with `params` of a material on `rig` against
    /// `reference` that would need more memory than estimates may use
    /// ([`memory::check`]).
    fn check_estimate_memory(
        &self,
        reference: &Session,
        rig: &session::Rig,
        params: &request::EstimatorParams,
        instead: &str,
    ) -> Result<(), ServiceError> {
        match self.estimate_memory_limit {
            Some(limit) => memory::check(reference, rig, params, limit, instead),
            None => Ok(()),
        }
    }

    /// The reference a scan uses: the one named (checked), else the newest
    /// completed compatible one. Its manifest.
    fn pick_reference(
        &self,
        named: Option<&str>,
        bracket: Option<&[f64]>,
        input: Option<EstimatorInput>,
    ) -> Result<session::Manifest, ServiceError> {
        let use_ = reference::Use {
            rig: &self.template,
            bracket,
            input,
        };
        let fits = |s: &Session| {
            let has_hdr = |p: &str| s.has_hdr(p);
            reference::check(
                &reference::Candidate {
                    manifest: s.manifest(),
                    has_hdr: &has_hdr,
                },
                &use_,
            )
        };
        if let Some(id) = named {
            let s = self
                .open_session(id)
                .map_err(|e| e.naming("reference session"))?;
            fits(&s).map_err(|why| ServiceError::Incompatible {
                reference: id.to_string(),
                why,
            })?;
            return Ok(s.manifest().clone());
        }
        let list = session::list_sessions(&self.state_dir)?;
        let has_hdr: Vec<_> = list
            .sessions
            .iter()
            .map(|s| move |p: &str| s.has_hdr(p))
            .collect();
        let candidates: Vec<reference::Candidate> = list
            .sessions
            .iter()
            .zip(&has_hdr)
            .map(|(s, has_hdr)| reference::Candidate {
                manifest: &s.manifest,
                has_hdr,
            })
            .collect();
        match reference::choose(&candidates, &use_) {
            Ok(i) => Ok(list.sessions[i].manifest.clone()),
            Err(reference::Refusal::None) => Err(ServiceError::NoReference),
            Err(reference::Refusal::Incompatible { reference, why }) => {
                Err(ServiceError::Incompatible { reference, why })
            }
        }
    }

    /// Re-estimate a completed material session.
    pub async fn start_estimate(
        self: &Arc<Self>,
        session_id: &str,
        req: EstimateRequest,
    ) -> Result<JobStatus, ServiceError> {
        validate_id("session", session_id)?;
        let params = req.settings().resolve(&self.config)?;
        if let Some(r) = &req.reference {
            validate_id("reference", r)?;
        }
        let session_id = session_id.to_string();
        let checked = params.clone();
        let (reference, material) = self
            .on_storage(move |s| {
                let (reference, material) =
                    s.estimate_pair(&session_id, req.reference, checked.input)?;
                let rig = material.rig();
                s.check_estimate_memory(&reference, rig, &checked, memory::ESTIMATE_INSTEAD)?;
                Ok((reference, material))
            })
            .await?;
        let material_id = material.id().to_string();
        {
            let mut t = lock(&self.table);
            if t.estimating.iter().any(|s| s == &material_id) {
                return Err(ServiceError::NotFinished {
                    id: material_id,
                    why: "an estimate of it is already running".into(),
                });
            }
            t.estimating.push(material_id.clone());
        }
        let n = self.estimate_seq.fetch_add(1, Ordering::SeqCst) + 1;
        let job = self.register(JobStatus::queued(
            format!("{material_id}.estimate-{n}"),
            JobKind::Estimate,
            material_id,
            Some(reference.id().to_string()),
        ));
        let snapshot = job.snapshot();
        tokio::spawn(self.clone().run_estimate(job, reference, material, params));
        Ok(snapshot)
    }

    /// The reference and material sessions a re-estimate of `session_id`
    /// pairs, checked: a completed material, and the reference named or
    /// else its own, by the rules a scan applies.
    fn estimate_pair(
        &self,
        session_id: &str,
        named_reference: Option<String>,
        input: EstimatorInput,
    ) -> Result<(Session, Session), ServiceError> {
        let not_ready = |why: String| ServiceError::NotFinished {
            id: session_id.into(),
            why,
        };
        let material = self.open_session(session_id)?;
        if material.manifest().kind != SessionKind::Material {
            return Err(not_ready(
                "it is a reference session; estimation runs on material sessions".into(),
            ));
        }
        if material.status() != &Status::Completed {
            return Err(not_ready(format!(
                "its status is {:?}; only completed scans can be estimated",
                material.status()
            )));
        }
        let reference_id = named_reference
            .or_else(|| material.manifest().reference.clone())
            .ok_or_else(|| not_ready("it names no reference session".into()))?;
        let reference = self
            .open_session(&reference_id)
            .map_err(|e| e.naming("reference session"))?;
        process::check_pair(&reference, &material, input).map_err(|why| {
            ServiceError::Incompatible {
                reference: reference_id,
                why,
            }
        })?;
        Ok((reference, material))
    }

    /// The estimate job's work: estimate, store, report.
    async fn run_estimate(
        self: Arc<Self>,
        job: Arc<JobHandle>,
        reference: Session,
        material: Session,
        params: request::EstimatorParams,
    ) {
        job.set_state(JobState::Estimating);
        let metrics = self.metrics.clone();
        let material_id = material.id().to_string();
        // The capture's span, so a re-estimate logs under the same `SCAN=`
        // as the scan's own estimate.
        let span = tracing::info_span!("scan", scan = %material_id, kind = ?JobKind::Estimate);
        let progress = job.clone();
        let limit = self.estimate_memory_limit;
        let outcome = span
            .in_scope(|| {
                capture::spawn_blocking_in_span(move || {
                    let writer = session::SessionWriter::reopen(material.dir())?;
                    let started = std::time::Instant::now();
                    let out =
                        process::estimate_into(&reference, &writer, &params, limit, &mut |p| {
                            progress.estimation_progress(p)
                        });
                    metrics.estimator_finished(started.elapsed().as_secs_f64());
                    out
                })
            })
            .await;
        lock(&self.table).estimating.retain(|s| s != &material_id);
        let outcome = match outcome {
            Ok(Ok(summary)) => {
                job.update(|s| s.result = Some(summary), None);
                Ok(JobState::Completed)
            }
            Ok(Err(e)) => Err(e.to_string()),
            Err(e) => Err(format!("the estimator stopped abnormally: {e}")),
        };
        let (state, error) = JobState::ending(outcome);
        self.metrics
            .job_finished(JobKind::Estimate.name(), state.name(), None);
        job.finish(state, error);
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
    pub async fn job(self: &Arc<Self>, id: &str) -> Result<Arc<JobHandle>, ServiceError> {
        if let Some(j) = lock(&self.table).jobs.get(id) {
            return Ok(j.clone());
        }
        let id = id.to_string();
        self.on_storage(move |s| {
            let not_found = || ServiceError::NotFound {
                what: "job",
                id: id.clone(),
            };
            validate_id("job", &id).map_err(|_| not_found())?;
            let session = Session::open_in(&s.state_dir, &id).map_err(|_| not_found())?;
            let planned = session.planned_frames().len();
            let done = planned - session.missing_frames().len();
            let result = session.read_json::<Value>(process::SUMMARY_FILE).ok();
            Ok(Arc::new(JobHandle::new(JobStatus::of_session(
                session.manifest(),
                done,
                planned,
                result,
            ))))
        })
        .await
    }

    /// Ask a job to stop after its current frame.
    pub async fn cancel(self: &Arc<Self>, id: &str) -> Result<JobStatus, ServiceError> {
        let job = self.job(id).await?;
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
    pub async fn list_sessions(self: &Arc<Self>) -> Result<Vec<Value>, ServiceError> {
        self.on_storage(|s| s.session_entries()).await
    }

    fn session_entries(&self) -> Result<Vec<Value>, ServiceError> {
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
                    "label": m.label,
                    "frames_recorded": frames.map(|(recorded, _)| recorded),
                    "frames_planned": frames.map(|(_, planned)| planned),
                })
            })
            .collect())
    }

    /// A session's manifest, frame count and file list.
    pub async fn session(self: &Arc<Self>, id: &str) -> Result<Value, ServiceError> {
        let id = id.to_string();
        self.on_storage(move |svc| {
            let s = svc.open_session(&id)?;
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
        })
        .await
    }

    /// The path of a file inside a session, checked to stay inside it.
    pub async fn session_file(
        self: &Arc<Self>,
        id: &str,
        name: &str,
    ) -> Result<PathBuf, ServiceError> {
        let (id, name) = (id.to_string(), name.to_string());
        self.on_storage(move |svc| {
            let s = svc.open_session(&id)?;
            let not_found = || ServiceError::NotFound {
                what: "session file",
                id: format!("{id}/{name}"),
            };
            let path = s.file_path(&name).map_err(|_| not_found())?;
            // Belt and braces: resolve links and insist on the state directory.
            let real = path.canonicalize().map_err(|_| not_found())?;
            let root = svc.state_dir.canonicalize().map_err(|_| not_found())?;
            if !real.starts_with(&root) || !real.is_file() {
                return Err(not_found());
            }
            Ok(real)
        })
        .await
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
