//! The session manifest (`manifest.json`): what the session is, on which rig
//! it was taken, what it planned to capture and how each attempt ended. It is
//! the run's start document and stop record in one small file, rewritten
//! atomically only when a run starts or ends (a handful of times per
//! session); the per-frame record lives in the journal (see `journal`).

use super::atomic::write_atomic;
use super::error::{Result, SessionError};
use super::names::validate_component;
use chrono::{DateTime, Utc};
use scatterscan_types::estimate::EstimatorParams;
use scatterscan_types::frame::PixelFormat;
use scatterscan_types::image::Rect;
use serde::{Deserialize, Serialize};
use std::collections::HashSet;
use std::path::Path;

/// The manifest format this build writes. It reads this one,
/// [`FORMAT_VERSION_2`] (the same but for `plan_exposures`, which it
/// lacks) and [`FORMAT_VERSION_1`], which it migrates on read
/// ([`migrate_from_1`]).
pub const FORMAT_VERSION: u32 = 3;
/// Every pattern took the whole bracket (no `plan_exposures`).
pub const FORMAT_VERSION_2: u32 = 2;
/// The first format: what a capture was started with lay in `extra`.
pub const FORMAT_VERSION_1: u32 = 1;
pub const MANIFEST_FILE: &str = "manifest.json";

/// Most patterns a plan may hold (the paper's material scan has 129).
pub const MAX_PLAN_LEN: usize = 10_000;
/// Most exposures in one bracket.
pub const MAX_BRACKET_LEN: usize = 64;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SessionKind {
    /// The white plate under the estimation patterns: measures irradiance.
    Reference,
    /// A material under the estimation x separation patterns; names the
    /// reference session it is estimated against.
    Material,
}

/// How a run (or the session as a whole) stands or ended.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "state", rename_all = "snake_case", deny_unknown_fields)]
pub enum Status {
    /// Being captured now, or the process died without a stop record (then
    /// no process holds the session's lock; see `Session::writer_alive`).
    Running,
    Completed,
    Cancelled,
    Failed {
        reason: String,
    },
    /// Stopped from outside (SIGTERM, power cut, daemon restart); resumable.
    Interrupted {
        reason: String,
    },
}

impl Status {
    pub fn is_running(&self) -> bool {
        matches!(self, Status::Running)
    }
}

/// One attempt at capturing the session: the first run, then one per resume.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Run {
    pub started: DateTime<Utc>,
    #[serde(default)]
    pub ended: Option<DateTime<Utc>>,
    /// `None` while the run is going on.
    #[serde(default)]
    pub exit: Option<Status>,
}

/// Which level of data replay starts from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReplayFrom {
    /// Raw frames listed in `frames.jsonl` (a captured session).
    #[default]
    Raw,
    /// `hdr/<pattern>.exr` for every planned pattern.
    Hdr,
    /// `separated/<estimation pattern>.exr` (material) or `hdr/<pattern>.exr`
    /// (reference) for every estimation pattern.
    Separated,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraRecord {
    #[serde(default)]
    pub vendor: String,
    #[serde(default)]
    pub model: String,
    #[serde(default)]
    pub serial: String,
    /// "aravis", "v4l2", "sim", "renderer", ...
    #[serde(default)]
    pub backend: String,
    pub sensor_width: usize,
    pub sensor_height: usize,
    /// The raw samples' format. Absent (`None`) only in a session built from
    /// HDR or separated images with no camera behind it (a renderer's float
    /// images): raw frames need it, nothing else reads it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pixel_format: Option<PixelFormat>,
    /// Device black level (DN), where set.
    #[serde(default)]
    pub black_level: Option<f64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProjectorRecord {
    /// Monitor or backend name ("DUMMY1", "offscreen", "memory").
    #[serde(default)]
    pub output: String,
    pub width: usize,
    pub height: usize,
}

/// Everything about the rig that the images depend on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rig {
    pub camera: CameraRecord,
    pub projector: ProjectorRecord,
    /// Where the patterns are drawn, in projector pixels.
    pub pattern_region: Rect,
    /// Sensor region read out (the captured region), in sensor pixels;
    /// every raw frame and every HDR and separated image has its size.
    pub roi: Rect,
    /// The region the results cover (weights, surface reflectance, the
    /// `.sss` export), in sensor pixels, inside `roi`; what lies between
    /// the two is the margin, fitted and not reported. `None` (sessions
    /// written before margins existed, hand-built ones): `roi` itself, no
    /// margin.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reported_roi: Option<Rect>,
    /// Exposure times of one bracket, seconds; exposure index k is entry k.
    pub exposure_bracket_s: Vec<f64>,
    /// Linear analog gain (1.0 = unity).
    #[serde(default = "one")]
    pub gain: f64,
    /// Albedo of the white reference plate, in (0, 1].
    pub plate_albedo: f64,
    /// Size of one camera pixel on the object, millimetres.
    pub pixel_pitch_mm: f64,
    /// Projector black level relative to white (β), in [0, 1).
    #[serde(default)]
    pub projector_black_leakage: f64,
    /// Sensor noise/response model, owned by the HDR merge (opaque here).
    #[serde(default)]
    pub sensor_model: serde_json::Value,
    /// scatterscan version (or the tool) that wrote the session.
    pub software_version: String,
    /// The projector calibration in use (`scatterscan calibrate`'s output),
    /// where the rig has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub projector_calibration: Option<serde_json::Value>,
}

fn one() -> f64 {
    1.0
}

impl Rig {
    /// The region the results cover, in sensor pixels: `reported_roi`, or
    /// `roi` where the session has none.
    pub fn reported(&self) -> Rect {
        self.reported_roi.unwrap_or(self.roi)
    }

    /// [`Rig::reported`] in the coordinates of a captured frame (origin at
    /// `roi`'s top-left pixel); `None` where it does not lie inside `roi`
    /// (a manifest that passed [`Rig::validate`] always has it inside).
    pub fn reported_in_frame(&self) -> Option<Rect> {
        let r = self.reported();
        let x = r.x.checked_sub(self.roi.x)?;
        let y = r.y.checked_sub(self.roi.y)?;
        let inner = Rect::new(x, y, r.width, r.height);
        inner
            .fits_in(self.roi.width, self.roi.height)
            .then_some(inner)
    }

    /// The widest of the four margins between [`Rig::reported`] and `roi`,
    /// pixels (0 without a margin or where the reported ROI lies outside).
    pub fn margin_px(&self) -> usize {
        let Some(i) = self.reported_in_frame() else {
            return 0;
        };
        let right = self.roi.width - (i.x + i.width);
        let bottom = self.roi.height - (i.y + i.height);
        i.x.max(i.y).max(right).max(bottom)
    }

    /// `sensor_model` as the HDR merge's type; the error names the field.
    pub fn sensor_model_as<T: serde::de::DeserializeOwned>(
        &self,
        manifest_path: &Path,
    ) -> Result<T> {
        serde_path_to_error::deserialize(self.sensor_model.clone()).map_err(|e| {
            SessionError::field(
                manifest_path,
                field_path("rig.sensor_model", e.path()),
                e.inner().to_string(),
            )
        })
    }
}

/// `prefix` followed by a path serde found inside it (`.` for the value
/// itself): `rig.sensor_model`, `rig.sensor_model.black_level_dn`,
/// `plan[3]`.
pub fn field_path(prefix: &str, inner: &serde_path_to_error::Path) -> String {
    let inner = inner.to_string();
    match inner.as_str() {
        "" | "." => prefix.to_string(),
        i if prefix.is_empty() => i.to_string(),
        i if i.starts_with('[') => format!("{prefix}{i}"),
        i => format!("{prefix}.{i}"),
    }
}

/// How the service captured a session: what a resume reads to finish the
/// capture as it was started.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CaptureRecord {
    /// Wait after each pattern is shown, seconds.
    pub settle_s: f64,
    /// Whether a material scan estimates once its capture completes: with
    /// [`Manifest::estimator`], or with the config's settings where a
    /// format-1 session recorded none.
    #[serde(default)]
    pub estimate: bool,
    /// Exposure of the metering frames an adaptive plan was chosen from,
    /// seconds in all (they are not kept); absent for a fixed bracket.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub metering_exposure_s: Option<f64>,
    /// How the capture chose its exposures; absent in sessions recorded
    /// before it was (their `plan_exposures` tells).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bracket: Option<BracketMode>,
}

/// How a capture chooses its exposures.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BracketMode {
    /// Every pattern at every exposure of `rig.exposure_bracket_s` (the
    /// paper's).
    Fixed,
    /// Each lit pattern metered and given the subset of the candidate
    /// ladder (`rig.exposure_bracket_s`) that reaches a noise target in the
    /// least time, recorded in `plan_exposures` before the first frame.
    Adaptive,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format_version: u32,
    pub id: String,
    pub kind: SessionKind,
    /// Id of the reference session (material sessions only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reference: Option<String>,
    pub created: DateTime<Utc>,
    /// When the last run ended; `None` while running.
    #[serde(default)]
    pub finished: Option<DateTime<Utc>>,
    pub status: Status,
    #[serde(default)]
    pub runs: Vec<Run>,
    #[serde(default)]
    pub replay_from: ReplayFrom,
    pub rig: Rig,
    /// Pattern ids in capture order; each is taken at every exposure of the
    /// bracket, or at those `plan_exposures` names.
    pub plan: Vec<String>,
    /// The exposures each pattern of `plan` takes (an adaptive plan): one
    /// list per entry, indices into `rig.exposure_bracket_s`, increasing.
    /// `None`: every pattern takes the whole bracket (the fixed bracket,
    /// and every session before format 3).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plan_exposures: Option<Vec<Vec<usize>>>,
    /// Free text the session was started with (the request's `label`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub label: Option<String>,
    /// How the service captured the session; absent in one built by hand.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub capture: Option<CaptureRecord>,
    /// The resolved estimator settings of the session's estimate: what a
    /// material scan was started with, or what a replay estimated with.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub estimator: Option<EstimatorParams>,
    /// The session directory a replay was made from (replays only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replayed_from: Option<String>,
    /// Free-form annotations (operator, sample name, renderer settings).
    #[serde(default, skip_serializing_if = "serde_json::Map::is_empty")]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

fn check(path: &Path, field: &str, ok: bool, problem: impl FnOnce() -> String) -> Result<()> {
    if ok {
        Ok(())
    } else {
        Err(SessionError::field(path, field, problem()))
    }
}

fn name_field(path: &Path, field: &str, value: &str, what: &'static str) -> Result<()> {
    validate_component(value, what).map_err(|e| SessionError::field(path, field, e.to_string()))
}

fn finite_in(
    path: &Path,
    field: &str,
    v: f64,
    lo: f64,
    lo_incl: bool,
    hi: f64,
    hi_incl: bool,
) -> Result<()> {
    let ok = v.is_finite()
        && (if lo_incl { v >= lo } else { v > lo })
        && (if hi_incl { v <= hi } else { v < hi });
    check(path, field, ok, || {
        format!(
            "{v} is outside {}{lo}, {hi}{}",
            if lo_incl { "[" } else { "(" },
            if hi_incl { "]" } else { ")" }
        )
    })
}

impl Rig {
    pub fn validate(&self, path: &Path) -> Result<()> {
        let cam = &self.camera;
        if let Some(format) = cam.pixel_format {
            let bits = format.bits();
            check(
                path,
                "rig.camera.pixel_format.bits",
                (1..=16).contains(&bits),
                || format!("{bits} is outside 1..=16"),
            )?;
        }
        check(
            path,
            "rig.roi",
            self.roi.fits_in(cam.sensor_width, cam.sensor_height),
            || {
                format!(
                    "{:?} is empty or does not fit the {}x{} sensor",
                    self.roi, cam.sensor_width, cam.sensor_height
                )
            },
        )?;
        if let Some(r) = self.reported_roi {
            check(
                path,
                "rig.reported_roi",
                self.reported_in_frame().is_some(),
                || {
                    format!(
                        "{r:?} is empty or does not lie inside rig.roi {:?} (the captured region)",
                        self.roi
                    )
                },
            )?;
        }
        if let Some(b) = cam.black_level {
            let Some(format) = cam.pixel_format else {
                return Err(SessionError::field(
                    path,
                    "rig.camera.black_level",
                    format!("{b} is a raw sample value, but rig.camera.pixel_format is absent"),
                ));
            };
            finite_in(
                path,
                "rig.camera.black_level",
                b,
                0.0,
                true,
                f64::from(format.max_value()),
                true,
            )?;
        }
        let pj = &self.projector;
        check(
            path,
            "rig.pattern_region",
            self.pattern_region.fits_in(pj.width, pj.height),
            || {
                format!(
                    "{:?} is empty or does not fit the {}x{} projector raster",
                    self.pattern_region, pj.width, pj.height
                )
            },
        )?;
        let n = self.exposure_bracket_s.len();
        check(
            path,
            "rig.exposure_bracket_s",
            (1..=MAX_BRACKET_LEN).contains(&n),
            || format!("has {n} exposures; 1 to {MAX_BRACKET_LEN} are allowed"),
        )?;
        for (i, &e) in self.exposure_bracket_s.iter().enumerate() {
            finite_in(
                path,
                &format!("rig.exposure_bracket_s[{i}]"),
                e,
                0.0,
                false,
                3600.0,
                true,
            )?;
        }
        finite_in(path, "rig.gain", self.gain, 0.0, false, 1e6, true)?;
        finite_in(
            path,
            "rig.plate_albedo",
            self.plate_albedo,
            0.0,
            false,
            1.0,
            true,
        )?;
        finite_in(
            path,
            "rig.pixel_pitch_mm",
            self.pixel_pitch_mm,
            0.0,
            false,
            1e3,
            true,
        )?;
        finite_in(
            path,
            "rig.projector_black_leakage",
            self.projector_black_leakage,
            0.0,
            true,
            1.0,
            false,
        )?;
        Ok(())
    }
}

impl Manifest {
    /// Whether the capture chose its exposures per pattern (an adaptive
    /// plan), as recorded; a session from before the record says so by
    /// its `plan_exposures`.
    pub fn adaptive_exposures(&self) -> bool {
        match self.capture.as_ref().and_then(|c| c.bracket) {
            Some(mode) => mode == BracketMode::Adaptive,
            None => self.plan_exposures.is_some(),
        }
    }

    /// Checks every value that serde cannot: ranges, names, consistency.
    /// `dir_name` is the session directory's name, which must equal `id`.
    pub fn validate(&self, path: &Path, dir_name: Option<&str>) -> Result<()> {
        if self.format_version != FORMAT_VERSION {
            return Err(SessionError::UnsupportedVersion {
                path: path.to_path_buf(),
                found: self.format_version.to_string(),
                supported: FORMAT_VERSION,
            });
        }
        name_field(path, "id", &self.id, "session id")?;
        if let Some(dir) = dir_name {
            check(path, "id", dir == self.id, || {
                format!("{:?} differs from the directory name {dir:?}", self.id)
            })?;
        }
        match (self.kind, &self.reference) {
            (SessionKind::Reference, None) => {}
            (SessionKind::Reference, Some(_)) => {
                return Err(SessionError::field(
                    path,
                    "reference",
                    "only material sessions name a reference",
                ))
            }
            (SessionKind::Material, None) => {
                return Err(SessionError::field(
                    path,
                    "reference",
                    "a material session must name its reference session",
                ))
            }
            (SessionKind::Material, Some(r)) => {
                name_field(path, "reference", r, "session id")?;
                check(path, "reference", r != &self.id, || {
                    "names the session itself".into()
                })?;
            }
        }
        match (&self.status, self.finished) {
            (Status::Running, Some(_)) => {
                return Err(SessionError::field(
                    path,
                    "finished",
                    "is set but status is running",
                ))
            }
            (s, None) if !s.is_running() => {
                return Err(SessionError::field(
                    path,
                    "finished",
                    "is missing but the session has ended",
                ))
            }
            (_, Some(f)) => check(path, "finished", f >= self.created, || {
                format!("{f} is before created {}", self.created)
            })?,
            _ => {}
        }
        for (i, run) in self.runs.iter().enumerate() {
            check(
                path,
                &format!("runs[{i}].started"),
                run.started >= self.created,
                || format!("{} is before created {}", run.started, self.created),
            )?;
            if let Some(end) = run.ended {
                check(
                    path,
                    &format!("runs[{i}].ended"),
                    end >= run.started,
                    || format!("{end} is before the run started ({})", run.started),
                )?;
            }
            check(
                path,
                &format!("runs[{i}].exit"),
                run.exit.as_ref().is_none_or(|s| !s.is_running()),
                || "a run cannot end as running".into(),
            )?;
        }
        self.rig.validate(path)?;
        check(
            path,
            "rig.camera.pixel_format",
            self.replay_from != ReplayFrom::Raw || self.rig.camera.pixel_format.is_some(),
            || {
                "is missing; a session replayed from raw frames needs it (only sessions \
                 built from HDR or separated images may leave it out)"
                    .into()
            },
        )?;
        self.validate_record(path)?;
        let n = self.plan.len();
        check(path, "plan", (1..=MAX_PLAN_LEN).contains(&n), || {
            format!("has {n} patterns; 1 to {MAX_PLAN_LEN} are allowed")
        })?;
        let mut seen = HashSet::with_capacity(n);
        for (i, id) in self.plan.iter().enumerate() {
            name_field(path, &format!("plan[{i}]"), id, "pattern id")?;
            check(
                path,
                &format!("plan[{i}]"),
                seen.insert(id.as_str()),
                || format!("pattern {id:?} is planned twice"),
            )?;
        }
        self.validate_plan_exposures(path)
    }

    fn validate_plan_exposures(&self, path: &Path) -> Result<()> {
        let Some(lists) = &self.plan_exposures else {
            return Ok(());
        };
        check(
            path,
            "plan_exposures",
            lists.len() == self.plan.len(),
            || {
                format!(
                    "has {} lists for the {} patterns of plan",
                    lists.len(),
                    self.plan.len()
                )
            },
        )?;
        let bracket = self.rig.exposure_bracket_s.len();
        for (i, list) in lists.iter().enumerate() {
            check(
                path,
                &format!("plan_exposures[{i}]"),
                !list.is_empty()
                    && list.windows(2).all(|w| w[0] < w[1])
                    && list.iter().all(|&k| k < bracket),
                || {
                    format!(
                        "{list:?} must be increasing indices into the {bracket} exposures of \
                         rig.exposure_bracket_s, at least one"
                    )
                },
            )?;
        }
        Ok(())
    }

    /// The exposure indices plan entry `plan_index` takes.
    pub fn exposures_of(&self, plan_index: usize) -> Vec<usize> {
        match &self.plan_exposures {
            Some(lists) => lists.get(plan_index).cloned().unwrap_or_default(),
            None => (0..self.rig.exposure_bracket_s.len()).collect(),
        }
    }

    /// The typed record of how the session was started: values JSON cannot
    /// hold (non-finite floats) and an estimate no reference session has.
    fn validate_record(&self, path: &Path) -> Result<()> {
        if let Some(c) = &self.capture {
            finite_in(
                path,
                "capture.settle_s",
                c.settle_s,
                0.0,
                true,
                3600.0,
                true,
            )?;
            check(
                path,
                "capture.estimate",
                !c.estimate || self.kind == SessionKind::Material,
                || "only a material session is estimated".into(),
            )?;
        }
        if let Some(e) = &self.estimator {
            for (field, v) in [
                ("estimator.target_rel_residual", e.target_rel_residual),
                ("estimator.min_progress", e.min_progress),
            ] {
                check(path, field, v.is_finite(), || format!("{v} is not finite"))?;
            }
        }
        Ok(())
    }

    /// Position of a pattern in the plan.
    pub fn plan_index(&self, pattern_id: &str) -> Option<usize> {
        self.plan.iter().position(|p| p == pattern_id)
    }
}

/// Turns a serde_json error at `path` into [`SessionError::Json`].
pub(crate) fn json_error(
    path: &Path,
    e: &serde_json::Error,
    field: Option<String>,
) -> SessionError {
    SessionError::Json {
        path: path.to_path_buf(),
        line: e.line(),
        column: e.column(),
        field,
        message: json_message(e),
    }
}

/// serde_json's message without the " at line L column C" it appends (we
/// report those as separate fields).
pub fn json_message(e: &serde_json::Error) -> String {
    let msg = e.to_string();
    match msg.rfind(" at line ") {
        Some(i) => msg[..i].to_string(),
        None => msg.to_string(),
    }
}

/// Parses manifest bytes read from `path` (not validated).
pub(crate) fn parse_manifest(path: &Path, bytes: &[u8]) -> Result<Manifest> {
    // Syntax first (line and column of broken JSON), then the version, so an
    // unknown version is reported as such rather than as a missing field.
    let value: serde_json::Value =
        serde_json::from_slice(bytes).map_err(|e| json_error(path, &e, None))?;
    let Some(obj) = value.as_object() else {
        return Err(SessionError::field(
            path,
            "(top level)",
            "must be a JSON object",
        ));
    };
    let version = match obj.get("format_version") {
        None => return Err(SessionError::field(path, "format_version", "is missing")),
        Some(v) => v.as_u64(),
    };
    if version == Some(u64::from(FORMAT_VERSION_1)) {
        let migrated = migrate_from_1(obj.clone());
        return serde_path_to_error::deserialize(migrated).map_err(|e| {
            SessionError::field(path, field_path("", e.path()), e.inner().to_string())
        });
    }
    let known = [FORMAT_VERSION, FORMAT_VERSION_2].map(u64::from);
    if !version.is_some_and(|v| known.contains(&v)) {
        return Err(SessionError::UnsupportedVersion {
            path: path.to_path_buf(),
            found: obj["format_version"].to_string(),
            supported: FORMAT_VERSION,
        });
    }
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let mut manifest: Manifest = serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let field = e.path().to_string();
        json_error(path, e.inner(), Some(field))
    })?;
    // Format 2 is format 3 with every pattern at the whole bracket, which
    // an absent `plan_exposures` already says.
    manifest.format_version = FORMAT_VERSION;
    Ok(manifest)
}

/// A format-1 manifest as the current format. Format 1 kept what the service
/// started a capture with in `extra`: `label`, `settle_s`, `estimate` (the
/// resolved settings, `null` for no estimate, absent in sessions from
/// before it was recorded, which estimate with the config's settings) and a
/// replay's `replayed_from`. These move to their typed fields. A hand-built
/// session's `extra.estimate` (settings a replay is asked to use, often
/// partial) is no capture record and stays where it is.
pub fn migrate_from_1(
    mut manifest: serde_json::Map<String, serde_json::Value>,
) -> serde_json::Map<String, serde_json::Value> {
    use serde_json::Value;
    manifest.insert("format_version".into(), FORMAT_VERSION.into());
    let is_material = manifest.get("kind").and_then(Value::as_str) == Some("material");
    let Some(Value::Object(mut extra)) = manifest.remove("extra") else {
        return manifest;
    };
    let mut take_string = |key: &str, extra: &mut serde_json::Map<String, Value>| {
        if matches!(extra.get(key), Some(Value::String(_))) {
            manifest.insert(key.into(), extra.remove(key).unwrap_or_default());
        }
    };
    take_string("label", &mut extra);
    take_string("replayed_from", &mut extra);
    let resolved = |v: &Value| serde_json::from_value::<EstimatorParams>(v.clone()).is_ok();
    let recorded = extra.get("estimate").filter(|v| resolved(v)).cloned();
    if let Some(settle_s) = extra.get("settle_s").filter(|v| v.is_number()).cloned() {
        let estimate = match extra.get("estimate") {
            None => is_material,
            Some(v) => !v.is_null(),
        };
        extra.remove("settle_s");
        if recorded.is_some() || extra.get("estimate").is_some_and(Value::is_null) {
            extra.remove("estimate");
        }
        manifest.insert(
            "capture".into(),
            serde_json::json!({ "settle_s": settle_s, "estimate": estimate }),
        );
    } else if recorded.is_some() && manifest.contains_key("replayed_from") {
        extra.remove("estimate");
    } else {
        // Hand-built: its `extra.estimate` is a request, read by replay.
        manifest.insert("extra".into(), Value::Object(extra));
        return manifest;
    }
    if let Some(params) = recorded {
        manifest.insert("estimator".into(), params);
    }
    if !extra.is_empty() {
        manifest.insert("extra".into(), Value::Object(extra));
    }
    manifest
}

/// Reads and validates `dir/manifest.json`; `id` must equal the directory name.
pub fn read_manifest(dir: &Path) -> Result<Manifest> {
    let path = dir.join(MANIFEST_FILE);
    let bytes = std::fs::read(&path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            SessionError::Missing {
                path: path.clone(),
                what: "session manifest".into(),
            }
        } else {
            SessionError::io(&path, "read", e)
        }
    })?;
    let manifest = parse_manifest(&path, &bytes)?;
    let dir_name = dir.file_name().and_then(|n| n.to_str());
    manifest.validate(&path, dir_name)?;
    Ok(manifest)
}

/// Validates and atomically writes `dir/manifest.json`.
pub(crate) fn write_manifest(dir: &Path, manifest: &Manifest) -> Result<()> {
    let path = dir.join(MANIFEST_FILE);
    // Validation also catches non-finite floats, which serde_json would
    // silently write as `null`.
    manifest.validate(&path, None)?;
    let mut bytes = serde_json::to_vec_pretty(manifest).map_err(|e| json_error(&path, &e, None))?;
    bytes.push(b'\n');
    write_atomic(&path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rig_with_sensor_model(model: serde_json::Value) -> Rig {
        let mut v: serde_json::Value = serde_json::json!({
            "camera": { "sensor_width": 4, "sensor_height": 4 },
            "projector": { "width": 4, "height": 4 },
            "pattern_region": { "x": 0, "y": 0, "width": 4, "height": 4 },
            "roi": { "x": 0, "y": 0, "width": 4, "height": 4 },
            "exposure_bracket_s": [1.0], "plate_albedo": 1.0, "pixel_pitch_mm": 1.0,
            "software_version": "test"
        });
        v["sensor_model"] = model;
        serde_json::from_value(v).unwrap()
    }

    #[test]
    fn reported_roi_defaults_to_the_roi_and_must_lie_inside_it() {
        let path = Path::new("s/manifest.json");
        let mut rig = rig_with_sensor_model(serde_json::Value::Null);
        rig.camera.sensor_width = 100;
        rig.camera.sensor_height = 80;
        rig.roi = Rect::new(10, 5, 60, 50);
        assert_eq!(rig.reported(), rig.roi);
        assert_eq!(rig.reported_in_frame(), Some(Rect::new(0, 0, 60, 50)));
        assert_eq!(rig.margin_px(), 0);
        rig.validate(path).unwrap();

        // 12 px on the left, 8 above, 20 right, 2 below.
        rig.reported_roi = Some(Rect::new(22, 13, 28, 40));
        rig.validate(path).unwrap();
        assert_eq!(rig.reported_in_frame(), Some(Rect::new(12, 8, 28, 40)));
        assert_eq!(rig.margin_px(), 20);

        for bad in [
            Rect::new(9, 5, 10, 10),
            Rect::new(10, 5, 61, 10),
            Rect::new(10, 50, 10, 6),
            Rect::new(20, 20, 0, 10),
        ] {
            rig.reported_roi = Some(bad);
            assert_eq!(rig.reported_in_frame(), None, "{bad:?}");
            assert_eq!(rig.margin_px(), 0);
            match rig.validate(path).unwrap_err() {
                SessionError::Field { field, .. } => assert_eq!(field, "rig.reported_roi"),
                other => panic!("{other}"),
            }
        }
    }

    #[derive(Debug, Deserialize)]
    #[allow(dead_code)]
    struct Model {
        gain: f64,
        taps: Vec<f64>,
    }

    #[test]
    fn sensor_model_errors_name_the_field_without_a_stray_dot() {
        let path = Path::new("s/manifest.json");
        let field = |model: serde_json::Value| match rig_with_sensor_model(model)
            .sensor_model_as::<Model>(path)
            .unwrap_err()
        {
            SessionError::Field { field, .. } => field,
            other => panic!("{other}"),
        };
        assert_eq!(field(serde_json::Value::Null), "rig.sensor_model");
        assert_eq!(
            field(serde_json::json!({"gain": "x", "taps": []})),
            "rig.sensor_model.gain"
        );
        assert_eq!(
            field(serde_json::json!({"gain": 1.0, "taps": [1.0, "x"]})),
            "rig.sensor_model.taps[1]"
        );
    }

    /// A manifest the format-1 service wrote (`tests/fixtures/format-1`,
    /// taken with scatterscan at format 1), read by this build.
    fn format_1(relative: &str) -> Manifest {
        let path = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../tests/fixtures/format-1")
            .join(relative);
        let bytes = std::fs::read(&path).unwrap();
        let m = parse_manifest(&path, &bytes).unwrap();
        m.validate(&path, None).unwrap();
        m
    }

    #[test]
    fn a_format_1_capture_record_moves_to_its_typed_fields() {
        let material = format_1("sessions/mat-20261223T135854Z-b5304c01/manifest.json");
        assert_eq!(material.format_version, FORMAT_VERSION);
        assert_eq!(material.label.as_deref(), Some("jade, format 1"));
        let capture = material.capture.as_ref().unwrap();
        assert_eq!((capture.settle_s, capture.estimate), (0.02, true));
        let params = material.estimator.as_ref().unwrap();
        assert_eq!((params.gaussians, params.max_outer_iterations), (2, 3));
        assert!(material.extra.is_empty(), "{:?}", material.extra);
        assert_eq!(material.replayed_from, None);

        let plate = format_1("sessions/ref-20261223T135845Z-a9424700/manifest.json");
        assert_eq!(plate.label.as_deref(), Some("plate, format 1"));
        let capture = plate.capture.as_ref().unwrap();
        assert_eq!((capture.settle_s, capture.estimate), (0.02, false));
        assert_eq!(plate.estimator, None);

        let replay = format_1("replay-manifest.json");
        assert_eq!(
            replay.replayed_from.as_deref(),
            Some("sessions/ref-20261223T135845Z-a9424700")
        );
        assert_eq!(replay.capture, plate.capture);
        assert!(replay.extra.is_empty(), "{:?}", replay.extra);
    }

    #[test]
    fn a_format_2_manifest_reads_as_every_pattern_at_the_whole_bracket() {
        let mut m = format_1("sessions/mat-20261223T135854Z-b5304c01/manifest.json");
        let path = Path::new("manifest.json");
        let mut v = serde_json::to_value(&m).unwrap();
        v["format_version"] = FORMAT_VERSION_2.into();
        let two = parse_manifest(path, &serde_json::to_vec(&v).unwrap()).unwrap();
        two.validate(path, None).unwrap();
        assert_eq!(two.format_version, FORMAT_VERSION);
        assert_eq!(two.plan_exposures, None);
        let bracket = m.rig.exposure_bracket_s.len();
        assert_eq!(two.exposures_of(3), (0..bracket).collect::<Vec<_>>());

        // Format 3 records each pattern's exposures, checked against the
        // plan and the bracket.
        let mut lists = vec![vec![0]; m.plan.len()];
        lists[1] = vec![bracket - 1];
        m.plan_exposures = Some(lists.clone());
        m.validate(path, None).unwrap();
        assert_eq!(m.exposures_of(1), vec![bracket - 1]);
        for (bad, why) in [
            (vec![bracket], "an index past the bracket"),
            (vec![], "no exposure"),
        ] {
            let mut b = m.clone();
            let mut l = lists.clone();
            l[2] = bad;
            b.plan_exposures = Some(l);
            let e = b.validate(path, None).unwrap_err().to_string();
            assert!(e.contains("plan_exposures[2]"), "{why}: {e}");
        }
        m.plan_exposures = Some(vec![vec![0]]);
        let e = m.validate(path, None).unwrap_err().to_string();
        assert!(e.contains("plan_exposures"), "{e}");
    }

    /// `extra` of a format-1 material manifest, migrated.
    fn migrated(extra: serde_json::Value) -> serde_json::Map<String, serde_json::Value> {
        let serde_json::Value::Object(m) = serde_json::json!({
            "format_version": 1, "kind": "material", "extra": extra,
        }) else {
            unreachable!()
        };
        migrate_from_1(m)
    }

    #[test]
    fn format_1_estimates_absent_null_and_asked_for_by_hand_are_told_apart() {
        use serde_json::json;
        // Before the settings were recorded: estimate, with the config's.
        let m = migrated(json!({ "settle_s": 0.1 }));
        assert_eq!(m["capture"], json!({ "settle_s": 0.1, "estimate": true }));
        assert!(!m.contains_key("estimator") && !m.contains_key("extra"));
        // Started without an estimate.
        let m = migrated(json!({ "settle_s": 0.1, "estimate": null, "operator": "ak" }));
        assert_eq!(m["capture"]["estimate"], json!(false));
        assert_eq!(m["extra"], json!({ "operator": "ak" }));
        // Built by hand: no capture; the settings asked for stay a request.
        let asked = json!({ "gaussians": 3 });
        let m = migrated(json!({ "estimate": asked, "label": "renderer" }));
        assert!(!m.contains_key("capture"));
        assert_eq!(m["label"], json!("renderer"));
        assert_eq!(m["extra"], json!({ "estimate": asked }));
        assert_eq!(m["format_version"], json!(FORMAT_VERSION));
    }
}
