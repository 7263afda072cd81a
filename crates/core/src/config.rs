//! The service's TOML configuration. Every field has a default, so an empty
//! file (or no file at all) describes the simulated rig on loopback; the
//! field-by-field reference is `docs/configuration.md`, the commented example
//! `systemd/scatterscan.toml`.

use crate::authority::Authority;
use crate::image::Rect;
use crate::projector::calibrate::ProjectorCalibration;
use serde::{Deserialize, Serialize};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

pub use scatterscan_types::estimate::EstimatorInput;

/// The port `serve` listens on unless told otherwise ("7878" has no meaning
/// beyond being unassigned and easy to type).
pub const DEFAULT_PORT: u16 = 7878;

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("config file {path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("config field `{field}` = {value}: {why}")]
    Invalid {
        field: &'static str,
        value: String,
        why: String,
    },
}

pub(crate) fn invalid(
    field: &'static str,
    value: impl std::fmt::Display,
    why: impl Into<String>,
) -> ConfigError {
    ConfigError::Invalid {
        field,
        value: value.to_string(),
        why: why.into(),
    }
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub server: ServerConfig,
    pub capture: CaptureConfig,
    pub estimator: EstimatorConfig,
    pub camera: CameraConfig,
    pub projector: ProjectorConfig,
    pub sim: SimConfig,
    /// The file `projector.calibration` names, read when the config is.
    #[serde(skip)]
    pub projector_calibration: Option<ProjectorCalibration>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    /// Address and port the HTTP API listens on.
    pub listen: SocketAddr,
    /// Bearer token every request must carry. Required when `listen` is not
    /// a loopback address: the lab network must not drive the rig anonymously.
    pub bearer_token: Option<String>,
    /// File holding the bearer token (first line), so it need not sit in the
    /// config; used when `bearer_token` is unset.
    pub bearer_token_file: Option<PathBuf>,
    /// Where sessions are written. Empty: `$STATE_DIRECTORY` (set by systemd's
    /// `StateDirectory=`) or else `./sessions`.
    pub state_dir: PathBuf,
    /// Largest request body accepted, bytes.
    pub max_body_bytes: usize,
    /// Names (or addresses) the API answers for besides the address it
    /// listens on, as a browser sends them in `Host`: `"labpc.local"` (the
    /// listening port) or `"labpc.local:80"` (behind a proxy). Any other
    /// `Host` is refused, so a page on a name rebound to this machine
    /// cannot call the API (`docs/http-api.md`, "Browser safety").
    pub allowed_hosts: Vec<String>,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            listen: SocketAddr::from(([127, 0, 0, 1], DEFAULT_PORT)),
            bearer_token: None,
            bearer_token_file: None,
            state_dir: PathBuf::new(),
            max_body_bytes: 64 * 1024,
            allowed_hosts: Vec::new(),
        }
    }
}

/// How frames are taken; a request may override the bracket and settle time.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CaptureConfig {
    /// Exposure bracket, seconds, shortest first.
    pub exposures_s: Vec<f64>,
    /// Extra wait after the projector reports a pattern on screen, seconds.
    pub settle_s: f64,
    /// A frame that fails is taken again this many times before the scan fails.
    pub frame_retries: u32,
    /// Brackets waiting for HDR merge / separation before capture waits
    /// (the back-pressure bound).
    pub queue_depth: usize,
    /// Albedo of the white reference plate (0 < albedo <= 1). `None`: the
    /// rig's own value (the simulated plate's albedo; 0.99 on a real rig, a
    /// typical sintered-PTFE reflectance standard).
    pub plate_albedo: Option<f64>,
    /// Camera region reported (the paper's 256x256 crop): the results cover
    /// it. `None`: the centred `default_roi_size` square of the sensor.
    pub roi: Option<Rect>,
    /// Side of the default centred ROI, pixels.
    pub default_roi_size: usize,
    /// Size of one camera pixel on the object, millimetres (widths are
    /// reported in pixels and in millimetres).
    pub pixel_pitch_mm: f64,
    /// Margin captured and fitted around the ROI on every side, millimetres
    /// on the object ([`CaptureConfig::margin_px`] in camera pixels): the
    /// camera reads out the ROI grown by it (the captured region), the
    /// pattern region lights all of that, the estimator fits weights there
    /// too and reports only the ROI, so light scattering into the ROI from
    /// around it is explained instead of inflating the border weights
    /// (`docs/configuration.md`, "Margin").
    pub margin_mm: f64,
    /// How a capture (reference or material; a request's `bracket` may
    /// say otherwise) chooses its exposures: `fixed`, every pattern at
    /// `exposures_s` (the paper's), or `adaptive`, each pattern metered and
    /// given the least exposure that reaches `adaptive`'s target, a
    /// reference's no noisier than `exposures_s` would be
    /// (`docs/configuration.md`, "Adaptive exposures").
    pub bracket: BracketMode,
    pub adaptive: AdaptiveConfig,
    /// How raw frames are compressed in the session: `auto` (ZIP below
    /// 640x640 pixels, PIZ from there), `zip`, `piz` or `none`. All are
    /// lossless and any EXR reader opens them; `none` takes about twice the
    /// disk and almost no CPU, where encoding would not keep up with the
    /// frames (`docs/session-format.md`, the encoding costs).
    pub raw_compression: RawCompression,
    /// How the processed f32 planes (HDR radiance, separated images) are
    /// compressed: `zip` (about half the bytes, ~33 ms a 336x336 image) or
    /// `none` (twice the disk, almost no CPU: for large frames whose
    /// encoding would hold up the processing). Lossless either way
    /// (`docs/session-format.md`).
    pub plane_compression: PlaneCompression,
}

pub use crate::session::{PlaneCompression, RawCompression};

/// Recorded in every captured session (`capture.bracket` of its manifest).
pub use crate::session::BracketMode;

/// The adaptive bracket's knobs: the candidate ladder and the target.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AdaptiveConfig {
    /// Shortest candidate exposure, seconds; the metering frame's too.
    pub shortest_s: f64,
    /// Longest candidate exposure, seconds.
    pub longest_s: f64,
    /// Ratio of one candidate to the one before (> 1).
    pub ratio: f64,
    /// Signal-to-noise ratio of each pattern's merged radiance over the
    /// captured region (RMS radiance over RMS noise).
    pub snr: f64,
    /// Fraction of the captured region's pixels that may be saturated at
    /// every exposure a pattern takes.
    pub saturated_fraction: f64,
}

impl Default for AdaptiveConfig {
    fn default() -> Self {
        AdaptiveConfig {
            shortest_s: 0.02,
            longest_s: 3.0,
            ratio: std::f64::consts::SQRT_2,
            snr: 120.0,
            saturated_fraction: 0.01,
        }
    }
}

impl AdaptiveConfig {
    /// The target the planner reaches.
    pub fn target(&self) -> crate::exposure_plan::SnrTarget {
        crate::exposure_plan::SnrTarget {
            snr: self.snr,
            saturated_fraction: self.saturated_fraction,
            no_noisier_than_s: Vec::new(),
        }
    }

    /// A reference capture's target: also no noisier, pattern by pattern,
    /// than the fixed bracket `fixed_s` would be, since the plate's noise
    /// enters every estimate made with it as measured irradiance.
    pub fn reference_target(&self, fixed_s: &[f64]) -> crate::exposure_plan::SnrTarget {
        crate::exposure_plan::SnrTarget {
            no_noisier_than_s: fixed_s.to_vec(),
            ..self.target()
        }
    }

    /// The candidate exposures, inside the camera's range where known.
    pub fn ladder(&self, camera_s: Option<(f64, f64)>) -> Vec<f64> {
        crate::exposure_plan::ladder(self.shortest_s, self.longest_s, self.ratio, camera_s)
    }

    fn validate(&self) -> Result<(), ConfigError> {
        let a = self;
        if !(a.shortest_s.is_finite() && a.shortest_s > 0.0 && a.longest_s >= a.shortest_s) {
            return Err(invalid(
                "capture.adaptive.longest_s",
                a.longest_s,
                "at least capture.adaptive.shortest_s, which must be positive",
            ));
        }
        let n = (a.longest_s / a.shortest_s).ln() / a.ratio.ln();
        if !(a.ratio > 1.0 && n < crate::exposure_plan::MAX_CANDIDATES as f64) {
            return Err(invalid(
                "capture.adaptive.ratio",
                a.ratio,
                "above 1, and leaving at most 16 candidates between shortest_s and longest_s",
            ));
        }
        if !(a.snr.is_finite() && a.snr > 0.0) {
            return Err(invalid("capture.adaptive.snr", a.snr, "positive"));
        }
        if !(0.0..1.0).contains(&a.saturated_fraction) {
            return Err(invalid(
                "capture.adaptive.saturated_fraction",
                a.saturated_fraction,
                "in [0, 1)",
            ));
        }
        Ok(())
    }
}

/// The default [`CaptureConfig::margin_mm`]: 2 mm, 40 camera pixels at the
/// default 0.05 mm pitch. On hw-sim's default materials (diffusion tails
/// decaying over up to 1.2 mm, Gaussian lobes up to 0.8 mm) less than 1.5 %
/// of the light a uniformly lit border pixel receives enters beyond 2 mm of
/// it; at 1 mm it is up to 7.6 % (`docs/configuration.md`, "Margin").
pub const DEFAULT_MARGIN_MM: f64 = 2.0;

/// Largest [`CaptureConfig::margin_mm`] accepted, millimetres.
pub const MAX_MARGIN_MM: f64 = 100.0;

impl CaptureConfig {
    /// The margin in camera pixels: `margin_mm / pixel_pitch_mm`, rounded
    /// to the nearest pixel.
    pub fn margin_px(&self) -> usize {
        let px = (self.margin_mm / self.pixel_pitch_mm).round();
        if px.is_finite() && px > 0.0 {
            px as usize
        } else {
            0
        }
    }
}

/// The paper's bracket: 5 exposures spaced geometrically from 0.16 s to 3.0 s.
pub fn paper_bracket() -> Vec<f64> {
    geometric_bracket(0.16, 3.0, 5)
}

/// `n` exposures spaced geometrically from `shortest` to `longest`.
pub fn geometric_bracket(shortest: f64, longest: f64, n: usize) -> Vec<f64> {
    if n <= 1 {
        return vec![shortest];
    }
    let ratio = (longest / shortest).powf(1.0 / (n - 1) as f64);
    (0..n)
        .map(|k| {
            if k == n - 1 {
                longest
            } else {
                shortest * ratio.powi(k as i32)
            }
        })
        .collect()
}

impl Default for CaptureConfig {
    fn default() -> Self {
        CaptureConfig {
            exposures_s: paper_bracket(),
            settle_s: 0.1,
            frame_retries: 3,
            queue_depth: 2,
            plate_albedo: None,
            roi: None,
            default_roi_size: 256,
            pixel_pitch_mm: 0.05,
            margin_mm: DEFAULT_MARGIN_MM,
            bracket: BracketMode::Adaptive,
            adaptive: AdaptiveConfig::default(),
            raw_compression: RawCompression::Auto,
            plane_compression: PlaneCompression::Zip,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EstimatorConfig {
    /// Which material images are fitted.
    pub input: EstimatorInput,
    /// Number of Gaussians per profile (the paper's NG).
    pub gaussians: usize,
    /// Patterns held out of the fit to report a prediction error, then used.
    pub heldout: usize,
    /// Cap on outer iterations (each: weight steps, then a width step).
    pub max_outer_iterations: usize,
    /// Stop once the fit's relative residual falls to this.
    pub target_rel_residual: f64,
    /// Stop once an outer iteration lowers the objective by less than this
    /// fraction.
    pub min_progress: f64,
    /// After the held-out check, fit again on every pattern (the paper's
    /// use of all of them); off, the estimate is the held-out fit, which
    /// the check then measures. Unset: by the input
    /// ([`refit_by_default`]).
    pub refit_with_held_out: Option<bool>,
    /// The most memory one estimate may use, MiB: a scan, re-estimate or
    /// resume whose estimate is predicted to need more is refused before it
    /// captures or claims anything. Unset: 80 % of the machine's physical
    /// memory (`MemTotal` in `/proc/meminfo`; no limit where that cannot
    /// be read).
    pub memory_limit_mib: Option<u64>,
}

/// Whether an estimate of `input` refits on every pattern after its
/// held-out check when the config does not say: the separated images' 32
/// patterns, yes (the library's default; the benchmark's relit errors are
/// 1-2 % lower with it); the 128 products of the joint fit, no (its relit
/// errors were no better with it, for a third of the time:
/// `docs/estimator.md`, "Held-out check").
pub fn refit_by_default(input: EstimatorInput) -> bool {
    input == EstimatorInput::Separated
}

/// The defaults are the estimator library's own
/// ([`crate::estimator::EstimatorConfig::default`]), so the service and the
/// library never disagree.
impl Default for EstimatorConfig {
    fn default() -> Self {
        let lib = crate::estimator::EstimatorConfig::default();
        EstimatorConfig {
            input: EstimatorInput::default(),
            gaussians: lib.gaussians,
            heldout: lib
                .heldout
                .indices(crate::patterns::estimation_patterns().len())
                .len(),
            max_outer_iterations: lib.max_outer_iterations,
            target_rel_residual: lib.target_rel_residual,
            min_progress: lib.min_progress,
            refit_with_held_out: None,
            memory_limit_mib: None,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraBackendKind {
    /// hw-sim's simulated camera looking at the simulated scene.
    Sim,
    /// A GenICam camera through Aravis (feature `aravis`).
    Aravis,
    /// A V4L2 camera (feature `v4l`).
    V4l2,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    pub backend: CameraBackendKind,
    /// Camera id or serial (`scatterscan cameras` lists them); empty: the
    /// first one found.
    pub id: String,
    /// Linear analog gain (1.0 = unity).
    pub gain: f64,
    /// Bits per sample requested (8, 10, 12, 16), where the camera offers it.
    pub bits: u8,
    /// Device black level, DN (real cameras; `None`: leave the device's).
    pub black_level_dn: Option<f64>,
    /// Electrons per DN at unit gain (real cameras: from the data sheet or
    /// a photon-transfer measurement); drives the HDR merge's weights.
    pub conversion_gain_e_per_dn: f64,
    /// Read noise, electrons RMS (real cameras).
    pub read_noise_e: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            backend: CameraBackendKind::Sim,
            id: String::new(),
            gain: 1.0,
            bits: 12,
            black_level_dn: None,
            conversion_gain_e_per_dn: 1.0,
            read_noise_e: 2.0,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ProjectorBackendKind {
    /// An in-memory raster (the simulated rig reads it back).
    Memory,
    /// Off-screen wgpu rendering with read-back.
    Offscreen,
    /// A full-screen winit + wgpu window on a real monitor.
    Window,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ProjectorConfig {
    pub backend: ProjectorBackendKind,
    /// Window backend: monitor by name ("DP-1"), index ("1"), or
    /// "non-primary". Empty: the non-primary monitor.
    pub monitor: String,
    /// Raster size for the memory and offscreen backends (a window takes the
    /// monitor's native size).
    pub width: usize,
    pub height: usize,
    /// Where patterns are drawn, projector pixels. `None`: on the simulated
    /// rig the region that lights the ROI, else the largest centred square
    /// whose side is a multiple of 256 (see `docs/patterns.md`).
    pub pattern_rect: Option<Rect>,
    /// Projector black relative to white (β, in [0, 1)), for separation;
    /// measured by `scatterscan calibrate`. The simulated rig knows its own.
    pub black_leakage: f64,
    /// JSON file `scatterscan calibrate --out` wrote (relative paths: from
    /// the config file's directory). Recorded in every session; its
    /// recommended settle time is the shortest a capture may use.
    pub calibration: Option<PathBuf>,
}

impl Default for ProjectorConfig {
    fn default() -> Self {
        ProjectorConfig {
            backend: ProjectorBackendKind::Memory,
            monitor: String::new(),
            width: 1280,
            height: 800,
            pattern_rect: None,
            black_leakage: 0.0,
            calibration: None,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ClockKind {
    /// Exposures and settle times pass instantly (tests, demo).
    Virtual,
    /// Exposures and settle times take their real duration.
    Realtime,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SimScene {
    /// The white reference plate is in place.
    Plate,
    /// The heterogeneous translucent material is in place.
    Material,
    /// Plate for reference captures, material for scans: the simulated
    /// operator swaps them as asked.
    Auto,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    pub clock: ClockKind,
    /// Seed of every random draw (noise, material); equal seeds, equal frames.
    pub seed: u64,
    pub scene: SimScene,
    /// Faults to inject (hw-sim's fault plan: disconnect after N triggers,
    /// corrupt, missing or slow buffers); none by default.
    pub faults: Option<hw_sim::FaultPlan>,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            clock: ClockKind::Virtual,
            seed: 1,
            scene: SimScene::Auto,
            faults: None,
        }
    }
}

impl Config {
    /// Parse TOML text; `origin` names the source in errors.
    pub fn from_toml(text: &str, origin: &Path) -> Result<Config, ConfigError> {
        let mut config: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: origin.to_path_buf(),
            message: e.to_string(),
        })?;
        config.validate()?;
        if let Some(file) = &config.projector.calibration {
            let path = origin.parent().unwrap_or(Path::new(".")).join(file);
            config.projector_calibration = Some(read_calibration(&path)?);
        }
        Ok(config)
    }

    /// The settle time a capture uses unless it asks for another:
    /// `capture.settle_s`, or the calibrated one where that is longer.
    pub fn default_settle_s(&self) -> f64 {
        self.capture.settle_s.max(self.calibrated_settle_s())
    }

    /// The projector calibration's recommended settle time (0 without one):
    /// a shorter wait could capture a pattern before the projector shows it.
    pub fn calibrated_settle_s(&self) -> f64 {
        self.projector_calibration
            .as_ref()
            .map_or(0.0, |c| c.recommended_settle_s)
    }

    /// The calibration as sessions record it.
    pub fn calibration_record(&self) -> Option<serde_json::Value> {
        self.projector_calibration
            .as_ref()
            .and_then(|c| serde_json::to_value(c).ok())
    }

    pub fn load(path: &Path) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Config::from_toml(&text, path)
    }

    /// Check every field's range, naming the first one that is wrong.
    pub fn validate(&self) -> Result<(), ConfigError> {
        validate_bracket("capture.exposures_s", &self.capture.exposures_s)?;
        validate_settle("capture.settle_s", self.capture.settle_s)?;
        self.capture.adaptive.validate()?;
        let c = &self.capture;
        if c.frame_retries > 100 {
            return Err(invalid(
                "capture.frame_retries",
                c.frame_retries,
                "at most 100",
            ));
        }
        if c.queue_depth == 0 || c.queue_depth > 64 {
            return Err(invalid(
                "capture.queue_depth",
                c.queue_depth,
                "must be 1..=64",
            ));
        }
        if let Some(a) = c.plate_albedo {
            validate_albedo("capture.plate_albedo", a)?;
        }
        if c.default_roi_size == 0 {
            return Err(invalid("capture.default_roi_size", 0, "must be positive"));
        }
        if let Some(r) = c.roi {
            if r.width == 0 || r.height == 0 {
                return Err(invalid(
                    "capture.roi",
                    format!("{r:?}"),
                    "width and height must be positive",
                ));
            }
        }
        let e = &self.estimator;
        validate_estimator(
            e.gaussians,
            e.heldout,
            e.max_outer_iterations,
            e.target_rel_residual,
            e.min_progress,
        )?;
        if e.memory_limit_mib == Some(0) {
            return Err(invalid(
                "estimator.memory_limit_mib",
                0,
                "must be at least 1 (MiB); leave it out for 80 % of the machine's memory",
            ));
        }
        if !(self.camera.gain.is_finite() && self.camera.gain > 0.0) {
            return Err(invalid(
                "camera.gain",
                self.camera.gain,
                "must be a positive number",
            ));
        }
        if ![8, 10, 12, 14, 16].contains(&self.camera.bits) {
            return Err(invalid(
                "camera.bits",
                self.camera.bits,
                "must be 8, 10, 12, 14 or 16",
            ));
        }
        let p = &self.projector;
        if p.width == 0 || p.height == 0 || p.width > 16384 || p.height > 16384 {
            return Err(invalid(
                "projector.width/height",
                format!("{}x{}", p.width, p.height),
                "must be 1..=16384 each",
            ));
        }
        if let Some(r) = p.pattern_rect {
            if p.backend != ProjectorBackendKind::Window && !r.fits_in(p.width, p.height) {
                return Err(invalid(
                    "projector.pattern_rect",
                    format!("{r:?}"),
                    format!("must lie inside the {}x{} raster", p.width, p.height),
                ));
            }
        }
        if !(c.pixel_pitch_mm.is_finite() && c.pixel_pitch_mm > 0.0 && c.pixel_pitch_mm <= 1000.0) {
            return Err(invalid(
                "capture.pixel_pitch_mm",
                c.pixel_pitch_mm,
                "must be in (0, 1000] mm",
            ));
        }
        if !(c.margin_mm.is_finite() && (0.0..=MAX_MARGIN_MM).contains(&c.margin_mm)) {
            return Err(invalid(
                "capture.margin_mm",
                c.margin_mm,
                format!("must be in [0, {MAX_MARGIN_MM}] mm"),
            ));
        }
        if c.margin_px() > 10_000 {
            return Err(invalid(
                "capture.margin_mm",
                c.margin_mm,
                format!(
                    "is {} camera pixels at capture.pixel_pitch_mm = {}: at most 10000",
                    c.margin_px(),
                    c.pixel_pitch_mm
                ),
            ));
        }
        if !(p.black_leakage.is_finite() && (0.0..1.0).contains(&p.black_leakage)) {
            return Err(invalid(
                "projector.black_leakage",
                p.black_leakage,
                "must be in [0, 1)",
            ));
        }
        let cam = &self.camera;
        if !(cam.conversion_gain_e_per_dn.is_finite() && cam.conversion_gain_e_per_dn > 0.0) {
            return Err(invalid(
                "camera.conversion_gain_e_per_dn",
                cam.conversion_gain_e_per_dn,
                "must be a positive number",
            ));
        }
        if !(cam.read_noise_e.is_finite() && cam.read_noise_e >= 0.0) {
            return Err(invalid(
                "camera.read_noise_e",
                cam.read_noise_e,
                "must be >= 0",
            ));
        }
        if let Some(b) = cam.black_level_dn {
            if !(b.is_finite() && b >= 0.0 && b < f64::from(1u32 << cam.bits)) {
                return Err(invalid(
                    "camera.black_level_dn",
                    b,
                    "must be in [0, 2^bits)",
                ));
            }
        }
        if self.server.max_body_bytes < 1024 {
            return Err(invalid(
                "server.max_body_bytes",
                self.server.max_body_bytes,
                "at least 1024",
            ));
        }
        self.allowed_hosts()?;
        Ok(())
    }

    /// The sessions directory this config resolves to.
    pub fn state_dir(&self) -> PathBuf {
        if !self.server.state_dir.as_os_str().is_empty() {
            return self.server.state_dir.clone();
        }
        // systemd may list several colon-separated directories; the first is ours.
        if let Some(dir) = std::env::var_os("STATE_DIRECTORY") {
            if let Some(first) = dir.to_string_lossy().split(':').next() {
                if !first.is_empty() {
                    return PathBuf::from(first);
                }
            }
        }
        PathBuf::from("sessions")
    }

    /// The bearer token, read from `bearer_token` or `bearer_token_file`.
    pub fn bearer_token(&self) -> Result<Option<String>, ConfigError> {
        if let Some(t) = &self.server.bearer_token {
            return check_token("server.bearer_token", t.clone()).map(Some);
        }
        if let Some(path) = &self.server.bearer_token_file {
            let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
                path: path.clone(),
                source,
            })?;
            let first = text.lines().next().unwrap_or("").trim().to_string();
            return check_token("server.bearer_token_file", first).map(Some);
        }
        Ok(None)
    }

    /// `server.allowed_hosts`, parsed as a `Host` header is.
    pub fn allowed_hosts(&self) -> Result<Vec<Authority>, ConfigError> {
        self.server
            .allowed_hosts
            .iter()
            .map(|host| {
                Authority::parse(host).ok_or_else(|| {
                    invalid(
                        "server.allowed_hosts",
                        format!("{host:?}"),
                        "each must be a host name or address, optionally with `:port` \
                         (no scheme, no path)",
                    )
                })
            })
            .collect()
    }

    /// Whether this is the simulated rig (camera and projector simulated).
    pub fn is_simulated(&self) -> bool {
        self.camera.backend == CameraBackendKind::Sim
    }
}

fn check_token(field: &'static str, token: String) -> Result<String, ConfigError> {
    if token.len() < 16 {
        return Err(invalid(
            field,
            "(hidden)",
            "a bearer token needs at least 16 characters",
        ));
    }
    if !token.bytes().all(|b| b.is_ascii_graphic()) {
        return Err(invalid(
            field,
            "(hidden)",
            "a bearer token may hold only visible ASCII characters",
        ));
    }
    Ok(token)
}

/// Longest single exposure accepted, seconds (a 30-minute scan has 800
/// frames; anything near this is a typo in milliseconds).
pub const MAX_EXPOSURE_S: f64 = 60.0;
/// Most exposures in one bracket.
pub const MAX_BRACKET_LEN: usize = 16;
/// Longest settle time accepted, seconds.
pub const MAX_SETTLE_S: f64 = 10.0;
/// Most Gaussians per profile.
pub const MAX_GAUSSIANS: usize = 32;
/// Most patterns held out of the fit: half of the 32.
pub const MAX_HELDOUT: usize = 16;
/// Most outer iterations of a fit.
pub const MAX_OUTER_ITERATIONS: usize = 10_000;

pub fn validate_bracket(field: &'static str, bracket: &[f64]) -> Result<(), ConfigError> {
    if bracket.is_empty() || bracket.len() > MAX_BRACKET_LEN {
        return Err(invalid(
            field,
            format!("{} exposures", bracket.len()),
            format!("a bracket holds 1..={MAX_BRACKET_LEN} exposures"),
        ));
    }
    for &e in bracket {
        if !(e.is_finite() && e > 0.0 && e <= MAX_EXPOSURE_S) {
            return Err(invalid(
                field,
                e,
                format!("every exposure must be in (0, {MAX_EXPOSURE_S}] seconds"),
            ));
        }
    }
    if bracket.windows(2).any(|w| w[0] >= w[1]) {
        return Err(invalid(
            field,
            format!("{bracket:?}"),
            "exposures must be strictly increasing",
        ));
    }
    Ok(())
}

pub fn validate_settle(field: &'static str, settle_s: f64) -> Result<(), ConfigError> {
    if !(settle_s.is_finite() && (0.0..=MAX_SETTLE_S).contains(&settle_s)) {
        return Err(invalid(
            field,
            settle_s,
            format!("must be in [0, {MAX_SETTLE_S}] seconds"),
        ));
    }
    Ok(())
}

pub fn validate_albedo(field: &'static str, albedo: f64) -> Result<(), ConfigError> {
    if !(albedo.is_finite() && albedo > 0.0 && albedo <= 1.0) {
        return Err(invalid(field, albedo, "must be in (0, 1]"));
    }
    Ok(())
}

/// The estimator settings' ranges, for the `[estimator]` section and for
/// the settings a request resolves to alike.
pub fn validate_estimator(
    gaussians: usize,
    heldout: usize,
    max_outer_iterations: usize,
    target_rel_residual: f64,
    min_progress: f64,
) -> Result<(), ConfigError> {
    validate_gaussians("estimator.gaussians", gaussians)?;
    if heldout > MAX_HELDOUT {
        return Err(invalid(
            "estimator.heldout",
            heldout,
            format!("at most {MAX_HELDOUT} of the 32 patterns"),
        ));
    }
    if max_outer_iterations == 0 || max_outer_iterations > MAX_OUTER_ITERATIONS {
        return Err(invalid(
            "estimator.max_outer_iterations",
            max_outer_iterations,
            format!("must be 1..={MAX_OUTER_ITERATIONS}"),
        ));
    }
    for (field, v) in [
        ("estimator.target_rel_residual", target_rel_residual),
        ("estimator.min_progress", min_progress),
    ] {
        if !(v.is_finite() && (0.0..1.0).contains(&v)) {
            return Err(invalid(field, v, "must be in [0, 1)"));
        }
    }
    Ok(())
}

pub fn validate_gaussians(field: &'static str, n: usize) -> Result<(), ConfigError> {
    if n == 0 || n > MAX_GAUSSIANS {
        return Err(invalid(field, n, format!("must be 1..={MAX_GAUSSIANS}")));
    }
    Ok(())
}

/// Reads a projector calibration; errors name the file and the field.
fn read_calibration(path: &Path) -> Result<ProjectorCalibration, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    let mut de = serde_json::Deserializer::from_str(&text);
    let calibration: ProjectorCalibration =
        serde_path_to_error::deserialize(&mut de).map_err(|e| ConfigError::Parse {
            path: path.to_path_buf(),
            message: format!("projector calibration field `{}`: {}", e.path(), e.inner()),
        })?;
    let settle = calibration.recommended_settle_s;
    if !(settle.is_finite() && (0.0..=MAX_SETTLE_S).contains(&settle)) {
        return Err(ConfigError::Parse {
            path: path.to_path_buf(),
            message: format!(
                "recommended_settle_s = {settle} must be in [0, {MAX_SETTLE_S}] seconds"
            ),
        });
    }
    Ok(calibration)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_config_is_the_simulated_rig_on_loopback() {
        let c = Config::from_toml("", Path::new("x.toml")).unwrap();
        assert!(c.is_simulated());
        assert_eq!(c.server.listen.to_string(), "127.0.0.1:7878");
        assert_eq!(c.capture.exposures_s.len(), 5);
        assert_eq!(c.estimator.gaussians, 8);
    }

    #[test]
    fn paper_bracket_spans_0_16_to_3_0_geometrically() {
        let b = paper_bracket();
        assert_eq!(b.first(), Some(&0.16));
        assert_eq!(b.last(), Some(&3.0));
        let r0 = b[1] / b[0];
        for w in b.windows(2) {
            assert!((w[1] / w[0] - r0).abs() < 1e-12);
        }
        // (3.0 / 0.16)^(1/4), worked by hand.
        assert!((r0 - 2.080_894).abs() < 1e-5);
    }

    /// Each name of the `[capture]` setting `field` reads as its value, and
    /// a bad one gives the parser's own message: the file, the line with
    /// the field, the values allowed.
    fn check_named_setting<T: PartialEq + std::fmt::Debug>(
        field: &str,
        names: &[(&str, T)],
        get: impl Fn(&Config) -> T,
        (bad, allowed): (&str, &str),
    ) {
        for (name, want) in names {
            let text = format!("[capture]\n{field} = \"{name}\"\n");
            let c = Config::from_toml(&text, Path::new("x")).unwrap();
            assert_eq!(&get(&c), want, "{field} = {name}");
        }
        let line = format!("{field} = \"{bad}\"");
        let e = Config::from_toml(&format!("[capture]\n{line}\n"), Path::new("x"))
            .unwrap_err()
            .to_string();
        for part in ["config file x", &line, allowed] {
            assert!(e.contains(part), "{part:?} in {e}");
        }
    }

    #[test]
    fn compressions_are_named_and_a_bad_one_names_the_field() {
        let default = Config::default().capture;
        assert_eq!(default.raw_compression, RawCompression::Auto);
        assert_eq!(default.plane_compression, PlaneCompression::Zip);
        check_named_setting(
            "raw_compression",
            &[
                ("auto", RawCompression::Auto),
                ("zip", RawCompression::Zip),
                ("piz", RawCompression::Piz),
                ("none", RawCompression::None),
            ],
            |c| c.capture.raw_compression,
            ("lzma", "`auto`, `zip`, `piz`, `none`"),
        );
        check_named_setting(
            "plane_compression",
            &[
                ("zip", PlaneCompression::Zip),
                ("none", PlaneCompression::None),
            ],
            |c| c.capture.plane_compression,
            ("piz", "expected `zip` or `none`"),
        );
    }

    #[test]
    fn the_estimate_memory_limit_is_read_in_mib_and_must_be_positive() {
        let c = Config::from_toml("[estimator]\nmemory_limit_mib = 512\n", Path::new("x")).unwrap();
        assert_eq!(c.estimator.memory_limit_mib, Some(512));
        assert_eq!(Config::default().estimator.memory_limit_mib, None);
        let e =
            Config::from_toml("[estimator]\nmemory_limit_mib = 0\n", Path::new("x")).unwrap_err();
        assert!(e.to_string().contains("estimator.memory_limit_mib"), "{e}");
    }

    #[test]
    fn unknown_field_and_bad_values_name_the_field() {
        let e = Config::from_toml("[capture]\nexposure_s = [1.0]\n", Path::new("lab.toml"))
            .unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("lab.toml") && msg.contains("exposure_s"),
            "{msg}"
        );

        let e = Config::from_toml("[capture]\nexposures_s = [-0.1, 1.0]\n", Path::new("x"))
            .unwrap_err();
        assert!(e.to_string().contains("capture.exposures_s"), "{e}");

        let e =
            Config::from_toml("[capture]\nexposures_s = [1.0, 0.5]\n", Path::new("x")).unwrap_err();
        assert!(e.to_string().contains("increasing"), "{e}");

        let e = Config::from_toml("[estimator]\ngaussians = 0\n", Path::new("x")).unwrap_err();
        assert!(e.to_string().contains("estimator.gaussians"), "{e}");
    }

    #[test]
    fn margin_is_in_pixels_of_the_pitch_and_range_checked() {
        let c = Config::from_toml("", Path::new("x")).unwrap();
        assert_eq!(c.capture.margin_mm, DEFAULT_MARGIN_MM);
        assert_eq!(c.capture.margin_px(), 40);
        let c = Config::from_toml(
            "[capture]\nmargin_mm = 1.0\npixel_pitch_mm = 0.03\n",
            Path::new("x"),
        )
        .unwrap();
        assert_eq!(c.capture.margin_px(), 33);
        let c = Config::from_toml("[capture]\nmargin_mm = 0\n", Path::new("x")).unwrap();
        assert_eq!(c.capture.margin_px(), 0);
        for bad in ["-0.5", "101.0", "nan"] {
            let e = Config::from_toml(&format!("[capture]\nmargin_mm = {bad}\n"), Path::new("x"))
                .unwrap_err();
            assert!(e.to_string().contains("capture.margin_mm"), "{e}");
        }
        let e = Config::from_toml(
            "[capture]\nmargin_mm = 50\npixel_pitch_mm = 0.001\n",
            Path::new("x"),
        )
        .unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("capture.margin_mm") && msg.contains("50000"),
            "{msg}"
        );
    }

    #[test]
    fn allowed_hosts_are_names_or_addresses_with_an_optional_port() {
        let c = Config::from_toml(
            "[server]\nallowed_hosts = [\"LabPC.local\", \"proxy.lab:80\", \"[::1]:8080\"]\n",
            Path::new("x"),
        )
        .unwrap();
        let hosts: Vec<String> = c
            .allowed_hosts()
            .unwrap()
            .iter()
            .map(ToString::to_string)
            .collect();
        assert_eq!(hosts, ["labpc.local", "proxy.lab:80", "[::1]:8080"]);
        assert!(Config::default().allowed_hosts().unwrap().is_empty());
        for bad in ["http://labpc.local", "labpc.local/", "", "a b", "x:70000"] {
            let e = Config::from_toml(
                &format!("[server]\nallowed_hosts = [{bad:?}]\n"),
                Path::new("x"),
            )
            .unwrap_err();
            assert!(e.to_string().contains("server.allowed_hosts"), "{bad}: {e}");
        }
    }

    #[test]
    fn short_tokens_are_refused() {
        let c = Config::from_toml("[server]\nbearer_token = \"abc\"\n", Path::new("x")).unwrap();
        let e = c.bearer_token().unwrap_err();
        assert!(e.to_string().contains("16 characters"), "{e}");
        assert!(
            !e.to_string().contains("abc"),
            "the token must not be echoed: {e}"
        );
    }
}
