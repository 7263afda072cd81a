//! Replaying a recorded session: HDR merge, separation and estimation run
//! again, offline, from what the session recorded, through the same code
//! the service runs ([`super::process`]), and compared with what the
//! session holds (its estimate only when the replay estimated with the
//! same settings). `scatterscan replay` is its command line; the user
//! guide is `docs/replay.md`.
//!
//! What replay starts from is the session's `replay_from`: `raw` (captured
//! frames), `hdr` (HDR images, e.g. a hand-built session) or `separated`.
//! The replayed session is written to `DIR/<id>` (manifest, images,
//! `results/`), itself replayable from HDR. An earlier replay of the same
//! session in `DIR` is replaced; a replay's run ends (completed, or failed
//! with the reason) only after its estimate is stored.
//!
//! Estimator settings, lowest first: the config's `[estimator]` section,
//! what a hand-built session asks for (`extra.estimate`), the settings the
//! session was started or replayed with (`estimator`), the `settings` of
//! its stored results, then the caller's overrides ([`super::settings`]).
//!
//! A replay is prepared ([`Replay::prepare`]: the inputs opened, the
//! settings resolved, the destinations checked; nothing written), then run
//! ([`Replay::run`]).

use super::plan::{Plan, PlanError, SeparationGroup};
use super::process::{self, hdr_from_planes, ProcessError, Processor};
use super::request::EstimatorParams;
use super::settings::{layered, resolve_layers, SettingsError, SettingsLayer};
use crate::config::{Config, EstimatorInput};
use crate::hdr::SensorModel;
use crate::image::Plane;
use crate::patterns::{self, PatternId};
use crate::session::{
    Planes, ReplayFrom, Session, SessionError, SessionKind, SessionStart, SessionWriter, Status,
};
use serde_json::Value;
use std::path::{Path, PathBuf};

/// The `extra` key under which a hand-built session asks a replay for
/// estimator settings (an object of [`super::request::EstimatorSettings`]).
pub const EXTRA_ESTIMATE: &str = "estimate";

/// Why a replay stopped.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// The session to replay could not be opened.
    #[error("opening session {}", dir.display())]
    Open {
        dir: PathBuf,
        #[source]
        source: SessionError,
    },
    #[error("the material session names no reference")]
    NoReference,
    /// The reference of a material session could not be opened.
    #[error("opening the reference session {} (give --reference DIR)", dir.display())]
    OpenReference {
        dir: PathBuf,
        #[source]
        source: SessionError,
    },
    /// The settings recorded or given are refused.
    #[error(transparent)]
    Settings(#[from] SettingsError),
    /// A material session's stored results could not be read for the
    /// settings they record.
    #[error(transparent)]
    Record(SessionError),
    /// What is in the output directory may not be replaced; the text says
    /// what to do.
    #[error("{0}")]
    Destination(String),
    /// The earlier replay could not be moved aside.
    #[error("moving the earlier replay {} aside", dir.display())]
    MoveAside {
        dir: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The replay itself failed (its run is marked failed with the reason).
    #[error(transparent)]
    Failed(StepError),
    /// Comparing the replay with the recording failed.
    #[error(transparent)]
    Compare(StepError),
}

/// The kinds of [`ReplayError`], as a caller tells them apart.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ReplayErrorKind {
    /// The input or the settings were refused before anything was written.
    Refused,
    /// The replay ran and failed; its run records the reason.
    Failed,
    /// Anything else (an I/O error around the replay).
    Other,
}

impl ReplayError {
    pub fn kind(&self) -> ReplayErrorKind {
        match self {
            ReplayError::Open { .. }
            | ReplayError::NoReference
            | ReplayError::OpenReference { .. }
            | ReplayError::Settings(_)
            | ReplayError::Record(_)
            | ReplayError::Destination(_) => ReplayErrorKind::Refused,
            ReplayError::Failed(_) => ReplayErrorKind::Failed,
            ReplayError::MoveAside { .. } | ReplayError::Compare(_) => ReplayErrorKind::Other,
        }
    }
}

/// A step of a replay that failed.
#[derive(Debug, thiserror::Error)]
pub enum StepError {
    #[error(transparent)]
    Session(#[from] SessionError),
    #[error(transparent)]
    Process(Box<ProcessError>),
    #[error(transparent)]
    Plan(#[from] PlanError),
    #[error(transparent)]
    Json(#[from] serde_json::Error),
    #[error("creating the replay of {id} under {}", root.display())]
    Create {
        id: String,
        root: PathBuf,
        #[source]
        source: Box<SessionError>,
    },
    #[error("reading the raw bracket of {pattern}")]
    RawBracket {
        pattern: String,
        #[source]
        source: Box<SessionError>,
    },
    #[error("reading the HDR image of {pattern}")]
    Hdr {
        pattern: String,
        #[source]
        source: Box<SessionError>,
    },
}

impl From<ProcessError> for StepError {
    fn from(e: ProcessError) -> Self {
        StepError::Process(Box::new(e))
    }
}

/// `error` and its sources, joined by ": " (what a failed run records).
fn chain(error: &dyn std::error::Error) -> String {
    let mut text = error.to_string();
    let mut source = error.source();
    while let Some(s) = source {
        text.push_str(": ");
        text.push_str(&s.to_string());
        source = s.source();
    }
    text
}

/// Rebuild a plan from a manifest's pattern list: `black` is the dark
/// bracket, every estimation pattern whose four products are all planned
/// forms a separation group.
pub fn plan_of(session: &Session) -> Result<Plan, PlanError> {
    let m = session.manifest();
    let dark = PatternId::Black;
    let mut patterns = Vec::with_capacity(m.plan.len());
    for name in &m.plan {
        let id: PatternId = name.parse()?;
        if id != dark {
            patterns.push(id);
        }
    }
    let groups: Vec<SeparationGroup> = patterns::estimation_patterns()
        .into_iter()
        .filter_map(|e| {
            let shifts = patterns::separation_group(e);
            shifts
                .iter()
                .all(|s| patterns.contains(s))
                .then_some(SeparationGroup {
                    estimation: PatternId::Estimation(e),
                    shifts,
                })
        })
        .collect();
    Plan::new(
        m.rig.exposure_bracket_s.clone(),
        0.0,
        dark,
        patterns,
        groups,
    )?
    .with_recorded(&m.plan, m.plan_exposures.as_ref())
}

/// Bitwise equality of two planes (NaN equal to the same NaN).
fn plane_identical(x: &Plane<f32>, y: &Plane<f32>) -> bool {
    x.width == y.width
        && x.height == y.height
        && x.data.len() == y.data.len()
        && x.data
            .iter()
            .zip(&y.data)
            .all(|(p, q)| p.to_bits() == q.to_bits())
}

/// Bitwise equality of two sets of planes (NaN equal to the same NaN).
pub fn planes_identical(a: &Planes, b: &Planes) -> bool {
    let mut an: Vec<&str> = a.names().collect();
    let mut bn: Vec<&str> = b.names().collect();
    an.sort_unstable();
    bn.sort_unstable();
    an == bn
        && an.iter().all(|n| match (a.get(n), b.get(n)) {
            (Some(x), Some(y)) => plane_identical(x, y),
            _ => false,
        })
}

/// What a replay produced and how it compares with the recording.
#[derive(Debug, Default)]
pub struct ReplayReport {
    pub out: PathBuf,
    /// Files compared with the original, and whether they were identical.
    pub compared: Vec<(String, bool)>,
    /// Recorded results not compared: the replay estimated with other
    /// settings than they were made with.
    pub skipped: Vec<String>,
    pub summary: Option<Value>,
    /// The settings a material session was estimated with.
    pub estimator: Option<EstimatorParams>,
}

impl ReplayReport {
    pub fn identical(&self) -> bool {
        self.compared.iter().all(|(_, same)| *same)
    }
}

fn start_for(
    src: &Session,
    replay_from: ReplayFrom,
    origin: &Path,
    estimate: Option<&EstimatorParams>,
) -> Result<SessionStart, StepError> {
    let m = src.manifest();
    Ok(SessionStart {
        id: m.id.clone(),
        kind: m.kind,
        reference: m.reference.clone(),
        created: m.created,
        rig: m.rig.clone(),
        plan: m.plan.clone(),
        plan_exposures: m.plan_exposures.clone(),
        replay_from,
        label: m.label.clone(),
        capture: m.capture.clone(),
        // What the replay estimated with, recorded where a scan records it.
        estimator: estimate.cloned().or_else(|| m.estimator.clone()),
        replayed_from: Some(origin.display().to_string()),
        extra: m.extra.clone(),
    })
}

/// Create the replay of `src` under `out_root`, recording `estimate`.
fn create_replay(
    src: &Session,
    out_root: &Path,
    estimate: Option<&EstimatorParams>,
) -> Result<SessionWriter, StepError> {
    let out_from = match src.manifest().replay_from {
        ReplayFrom::Separated => ReplayFrom::Separated,
        _ => ReplayFrom::Hdr,
    };
    let start = start_for(src, out_from, src.dir(), estimate)?;
    SessionWriter::create(out_root, start).map_err(|source| StepError::Create {
        id: src.id().to_string(),
        root: out_root.to_path_buf(),
        source: Box::new(source),
    })
}

/// Replay one session's image processing into `out_root/<id>`, then run
/// `work` on it (the estimation of a material session). The replay's run
/// ends only after `work`: completed, or failed with the reason of whatever
/// stopped it, so partial output is never taken for a complete one.
/// `estimate` is recorded in the replay's `estimator`.
fn replay_session<T>(
    src: &Session,
    out_root: &Path,
    estimate: Option<&EstimatorParams>,
    work: impl FnOnce(&SessionWriter) -> Result<T, StepError>,
) -> Result<(Session, T), StepError> {
    let plan = plan_of(src)?;
    // Only raw frames need the sensor model; it is read from the session
    // given, so an error names that session's manifest.
    let sensor = match src.manifest().replay_from {
        ReplayFrom::Raw => Some(process::sensor_model(src)?),
        _ => None,
    };
    let mut writer = create_replay(src, out_root, estimate)?;
    let done = replay_into(src, &plan, &writer, sensor).and_then(|()| work(&writer));
    let value = match done {
        Ok(v) => v,
        Err(e) => {
            let reason = chain(&e);
            if let Err(f) = writer.finish(Status::Failed { reason }, chrono::Utc::now()) {
                tracing::warn!(error = %f, "could not mark the replay failed");
            }
            return Err(e);
        }
    };
    writer.finish(Status::Completed, chrono::Utc::now())?;
    let dir = writer.session().dir().to_path_buf();
    drop(writer);
    Ok((Session::open(&dir)?, value))
}

/// Compare the HDR and separated images a raw session recorded with those
/// its replay `out` made.
fn compare_images(
    src: &Session,
    out: &Session,
    report: &mut ReplayReport,
) -> Result<(), StepError> {
    if src.manifest().replay_from != ReplayFrom::Raw {
        return Ok(());
    }
    let plan = plan_of(src)?;
    for id in &plan.patterns {
        let p = id.to_string();
        if src.has_hdr(&p) {
            let same = planes_identical(&src.read_hdr(&p)?, &out.read_hdr(&p)?);
            report
                .compared
                .push((format!("{}/hdr/{p}.exr", src.id()), same));
        }
    }
    for g in &plan.separation {
        let e = g.estimation.to_string();
        if src.has_separated(&e) {
            let same = planes_identical(&src.read_separated(&e)?, &out.read_separated(&e)?);
            report
                .compared
                .push((format!("{}/separated/{e}.exr", src.id()), same));
        }
    }
    Ok(())
}

/// Merge, separate or copy `src`'s images into `writer`'s session.
fn replay_into(
    src: &Session,
    plan: &Plan,
    writer: &SessionWriter,
    sensor: Option<SensorModel>,
) -> Result<(), StepError> {
    let mut processor =
        Processor::with_sensor(plan.clone(), writer.images(), writer.session(), sensor);
    match src.manifest().replay_from {
        ReplayFrom::Raw => {
            for pattern in plan.all_patterns() {
                let name = pattern.to_string();
                let frames = plan
                    .bracket_of(pattern)
                    .iter()
                    .map(|&k| src.read_raw(&name, k))
                    .collect::<Result<Vec<_>, _>>()
                    .map_err(|source| StepError::RawBracket {
                        pattern: name.clone(),
                        source: Box::new(source),
                    })?;
                processor.add(pattern, frames)?;
            }
        }
        ReplayFrom::Hdr => {
            for pattern in &plan.patterns {
                let name = pattern.to_string();
                let planes = src.read_hdr(&name).map_err(|source| StepError::Hdr {
                    pattern: name.clone(),
                    source: Box::new(source),
                })?;
                processor.add_hdr(
                    pattern,
                    hdr_from_planes(&planes, plan.bracket_of(pattern).len()),
                    true,
                )?;
            }
        }
        ReplayFrom::Separated => copy_separated(src, writer)?,
    }
    Ok(())
}

/// Copy the images of a session recorded from separation on: a material
/// holds the 32 separated images; a reference the plate under the 32
/// estimation patterns and, when it was captured for the joint fit, the
/// 128 products.
fn copy_separated(src: &Session, writer: &SessionWriter) -> Result<(), StepError> {
    let images = writer.images();
    let material = src.manifest().kind == SessionKind::Material;
    let wanted = if material {
        patterns::estimation_sequence()
    } else {
        patterns::reference_sequence()
    };
    for (k, p) in wanted.iter().enumerate() {
        let p = p.to_string();
        let optional = !material && k >= patterns::estimation_patterns().len();
        if optional && !src.has_hdr(&p) {
            continue;
        }
        let name = if material {
            format!("separated/{p}.exr")
        } else {
            format!("hdr/{p}.exr")
        };
        let planes = src.read_planes(&name)?;
        let owned: Vec<(String, Plane<f32>)> = planes
            .names()
            .filter_map(|n| planes.get(n).map(|x| (n.to_string(), x.clone())))
            .collect();
        let refs: Vec<(&str, &Plane<f32>)> = owned.iter().map(|(n, x)| (n.as_str(), x)).collect();
        if material {
            images.write_separated(&p, &refs)?;
        } else {
            images.write_hdr(&p, &refs)?;
        }
    }
    Ok(())
}

/// The estimator settings a material session records, lowest first: what
/// a hand-built manifest asks for (`extra.estimate`), what the scan was
/// started or the session replayed with (`estimator`), then the `settings`
/// its stored results were made with (so a re-estimated session replays to
/// its results).
pub fn recorded_layers(material: &Session) -> Result<Vec<SettingsLayer>, ReplayError> {
    let mut layers = Vec::new();
    let manifest = material.dir().join(crate::session::MANIFEST_FILE);
    if let Some(v) = material.manifest().extra.get(EXTRA_ESTIMATE) {
        let prefix = format!("extra.{EXTRA_ESTIMATE}");
        layers.extend(SettingsLayer::from_record(&manifest, &prefix, v)?);
    }
    if let Some(params) = &material.manifest().estimator {
        let v = serde_json::to_value(params).map_err(|e| SettingsError::Field {
            origin: manifest.display().to_string(),
            field: "estimator".into(),
            problem: e.to_string(),
        })?;
        layers.extend(SettingsLayer::from_record(&manifest, "estimator", &v)?);
    }
    if material.dir().join(process::SUMMARY_FILE).is_file() {
        let summary: Value = material
            .read_json(process::SUMMARY_FILE)
            .map_err(ReplayError::Record)?;
        if let Some(v) = summary.get("settings") {
            let path = material.dir().join(process::SUMMARY_FILE);
            let results = SettingsLayer::from_record(&path, "settings", v)?;
            if let (Some(recorded), Some(results)) = (layers.last(), &results) {
                if layered(&recorded.settings, &results.settings)
                    != layered(&results.settings, &recorded.settings)
                {
                    tracing::warn!(
                        "{} and {} record different estimator settings; the results' win (give --estimator FILE to choose)",
                        recorded.origin,
                        results.origin
                    );
                }
            }
            layers.extend(results);
        }
    }
    Ok(layers)
}

/// Whether `out_root/<id>` holds an earlier replay that this one replaces
/// (`true`), or nothing (`false`); anything else there is an error saying
/// what to do.
fn check_destination(out_root: &Path, id: &str, inputs: &[&Path]) -> Result<bool, ReplayError> {
    let dest = out_root.join(id);
    if std::fs::symlink_metadata(&dest).is_err() {
        return Ok(false);
    }
    let refuse = |why: String| Err(ReplayError::Destination(why));
    let canonical = |p: &Path| std::fs::canonicalize(p).ok();
    if inputs
        .iter()
        .any(|i| canonical(i).is_some() && canonical(i) == canonical(&dest))
    {
        return refuse(format!(
            "--out {}: {} is a session being replayed; give another --out",
            out_root.display(),
            dest.display()
        ));
    }
    let earlier = match Session::open(&dest) {
        Ok(s) => s,
        Err(e) => {
            return refuse(format!(
                "{} exists and is not a readable session ({e}); remove it or give another --out",
                dest.display()
            ))
        }
    };
    if earlier.manifest().replayed_from.is_none() {
        return refuse(format!(
            "{} exists and is not a replay (its manifest has no replayed_from), so replay \
             leaves it alone; move it away or give another --out",
            dest.display()
        ));
    }
    if earlier.writer_alive() {
        return refuse(format!(
            "{} is being written by another replay (its lock is held); wait for it or give another --out",
            dest.display()
        ));
    }
    Ok(true)
}

/// Remove the earlier replay `out_root/<id>`: first renamed to a hidden
/// name (so `out_root/<id>` is free at once and an interrupted removal
/// leaves only a hidden directory), then deleted.
fn remove_earlier_replay(out_root: &Path, id: &str) -> Result<(), ReplayError> {
    static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let dest = out_root.join(id);
    let aside = out_root.join(format!(
        ".{id}.replaced-{}-{}",
        std::process::id(),
        N.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
    ));
    std::fs::rename(&dest, &aside).map_err(|source| ReplayError::MoveAside {
        dir: dest.clone(),
        source,
    })?;
    if let Err(e) = std::fs::remove_dir_all(&aside) {
        tracing::warn!(dir = %aside.display(), error = %e, "could not delete the earlier replay");
    }
    Ok(())
}

/// A replay prepared: its inputs open, its settings resolved, its
/// destinations checked; nothing written yet.
pub struct Replay {
    src: Session,
    out_root: PathBuf,
    /// A material session's reference and the settings it is estimated with.
    reference: Option<(Session, EstimatorParams)>,
    /// Ids of the earlier replays in `out_root` this one replaces.
    replaces: Vec<String>,
    notes: Vec<String>,
}

/// The reference session of the material session `src` (at `session_dir`):
/// `reference_dir`, else the one its manifest names, next to it.
fn open_reference(
    src: &Session,
    session_dir: &Path,
    reference_dir: Option<&Path>,
) -> Result<Session, ReplayError> {
    let dir = match reference_dir {
        Some(d) => d.to_path_buf(),
        None => {
            let id = src
                .manifest()
                .reference
                .clone()
                .ok_or(ReplayError::NoReference)?;
            session_dir.parent().unwrap_or(Path::new(".")).join(id)
        }
    };
    Session::open(&dir).map_err(|source| ReplayError::OpenReference { dir, source })
}

/// The settings the material `src` is estimated with: what it records,
/// then `overrides`, over `config`'s; the joint fit of the total images
/// becomes the separated one where only separated images were recorded
/// (said in `notes`).
fn resolve_settings(
    src: &Session,
    config: &Config,
    overrides: &[SettingsLayer],
    notes: &mut Vec<String>,
) -> Result<EstimatorParams, ReplayError> {
    let mut layers = recorded_layers(src)?;
    layers.extend(overrides.iter().cloned());
    let mut params = resolve_layers(&layers, config)?;
    if src.manifest().replay_from == ReplayFrom::Separated && params.input == EstimatorInput::Total
    {
        // Only the separated images are there: the joint fit of the
        // total images has nothing to fit.
        notes.push(format!(
            "{} holds separated images only: estimating with input = \"separated\"",
            src.id()
        ));
        params.input = EstimatorInput::Separated;
    }
    Ok(params)
}

impl Replay {
    /// Prepare the replay of `session_dir` into `out_root`: its reference
    /// too when it is a material session, with the settings `overrides`
    /// (lowest first) layered over what the session records, over
    /// `config`'s `[estimator]` section. Every error here is
    /// [`ReplayErrorKind::Refused`], and nothing is written.
    pub fn prepare(
        session_dir: &Path,
        out_root: &Path,
        reference_dir: Option<&Path>,
        config: &Config,
        overrides: &[SettingsLayer],
    ) -> Result<Replay, ReplayError> {
        let src = Session::open(session_dir).map_err(|source| ReplayError::Open {
            dir: session_dir.to_path_buf(),
            source,
        })?;
        let mut notes = Vec::new();
        let reference = if src.manifest().kind == SessionKind::Reference {
            None
        } else {
            let reference = open_reference(&src, session_dir, reference_dir)?;
            let params = resolve_settings(&src, config, overrides, &mut notes)?;
            Some((reference, params))
        };
        let mut inputs: Vec<&Session> = vec![&src];
        if let Some((r, _)) = &reference {
            inputs.insert(0, r);
        }
        let dirs: Vec<&Path> = inputs.iter().map(|s| s.dir()).collect();
        let mut replaces = Vec::new();
        for s in &inputs {
            if check_destination(out_root, s.id(), &dirs)? {
                replaces.push(s.id().to_string());
            }
        }
        Ok(Replay {
            src,
            out_root: out_root.to_path_buf(),
            reference,
            replaces,
            notes,
        })
    }

    /// What the caller should tell the user before the replay runs.
    pub fn notes(&self) -> &[String] {
        &self.notes
    }

    /// Replace the earlier replays, replay, estimate a material session,
    /// and compare with the recording.
    pub fn run(self) -> Result<ReplayReport, ReplayError> {
        for id in &self.replaces {
            remove_earlier_replay(&self.out_root, id)?;
        }
        let mut report = ReplayReport {
            out: self.out_root.join(self.src.id()),
            ..ReplayReport::default()
        };
        let Some((reference, params)) = &self.reference else {
            let (out, ()) = replay_session(&self.src, &self.out_root, None, |_| Ok(()))
                .map_err(ReplayError::Failed)?;
            compare_images(&self.src, &out, &mut report).map_err(ReplayError::Compare)?;
            return Ok(report);
        };
        let (replayed_ref, ()) = replay_session(reference, &self.out_root, None, |_| Ok(()))
            .map_err(ReplayError::Failed)?;
        compare_images(reference, &replayed_ref, &mut report).map_err(ReplayError::Compare)?;
        let (material, out) = replay_session(&self.src, &self.out_root, Some(params), |writer| {
            // A replay reproduces an estimate that was made: no limit.
            let out =
                process::estimate(&replayed_ref, writer.session(), params, None, &mut |_| ())?;
            process::store_estimate(&writer.images(), &out)?;
            Ok(out)
        })
        .map_err(ReplayError::Failed)?;
        compare_images(&self.src, &material, &mut report).map_err(ReplayError::Compare)?;
        compare_results(&self.src, &material, &out.summary, params, &mut report)
            .map_err(ReplayError::Compare)?;
        report.summary = Some(out.summary);
        report.estimator = Some(params.clone());
        Ok(report)
    }
}

/// Compare the estimate a material session recorded (`results/`) with the
/// replay's (`summary`, stored in `material`), or list it as skipped when
/// it was made with other settings than `params`: an estimate made with
/// other settings is meant to differ, comparing the two would only report
/// the change asked for.
fn compare_results(
    src: &Session,
    material: &Session,
    summary: &Value,
    params: &EstimatorParams,
    report: &mut ReplayReport,
) -> Result<(), StepError> {
    let recorded = src.read_json::<Value>(process::SUMMARY_FILE).ok();
    let same_settings = recorded
        .as_ref()
        .and_then(|s| serde_json::from_value::<EstimatorParams>(s.get("settings")?.clone()).ok())
        .is_some_and(|p| p == *params);
    let mut compare = |file: &str, same: &dyn Fn() -> Result<bool, StepError>| {
        let name = format!("{}/{file}", src.id());
        if same_settings {
            report.compared.push((name, same()?));
        } else {
            report.skipped.push(name);
        }
        Ok::<(), StepError>(())
    };
    if let Some(orig) = &recorded {
        compare(process::SUMMARY_FILE, &|| Ok(orig == summary))?;
    }
    if let Ok(orig) = src.read_planes(process::WEIGHTS_FILE) {
        compare(process::WEIGHTS_FILE, &|| {
            Ok(planes_identical(
                &orig,
                &material.read_planes(process::WEIGHTS_FILE)?,
            ))
        })?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn planes(channels: &[(&str, Vec<f32>)]) -> Planes {
        let width = channels[0].1.len();
        let channels = channels
            .iter()
            .map(|(name, data)| {
                let plane = Plane::from_fn(width, 1, |x, _| data[x]);
                (name.to_string(), plane)
            })
            .collect();
        Planes {
            width,
            height: 1,
            channels,
        }
    }

    #[test]
    fn planes_are_identical_bit_for_bit_in_any_channel_order() {
        let nan = f32::from_bits(0x7fc0_0001);
        let a = planes(&[("Y", vec![1.0, nan]), ("variance.Y", vec![0.5, 0.25])]);
        let b = planes(&[("variance.Y", vec![0.5, 0.25]), ("Y", vec![1.0, nan])]);
        assert!(planes_identical(&a, &b));
        // Another NaN payload, -0 against 0, a missing channel, another size.
        let other_nan = planes(&[
            ("Y", vec![1.0, f32::from_bits(0x7fc0_0002)]),
            ("variance.Y", vec![0.5, 0.25]),
        ]);
        assert!(!planes_identical(&a, &other_nan));
        let zero = planes(&[("Y", vec![0.0])]);
        let negative_zero = planes(&[("Y", vec![-0.0])]);
        assert!(!planes_identical(&zero, &negative_zero));
        assert!(!planes_identical(&a, &planes(&[("Y", vec![1.0, nan])])));
        assert!(!planes_identical(&zero, &planes(&[("Y", vec![0.0, 0.0])])));
    }

    #[test]
    fn a_failed_step_records_its_whole_chain() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        let e = ReplayError::MoveAside {
            dir: PathBuf::from("out/s1"),
            source: io,
        };
        assert_eq!(
            chain(&e),
            "moving the earlier replay out/s1 aside: no such file"
        );
        assert_eq!(e.kind(), ReplayErrorKind::Other);
        assert_eq!(ReplayError::NoReference.kind(), ReplayErrorKind::Refused);
    }
}
