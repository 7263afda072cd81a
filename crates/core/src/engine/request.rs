//! What a client may ask for, and how it resolves against the configuration.
//! Every field is optional with the configured value as default, so `{}` is
//! always a valid request; values are range-checked here, before any job
//! starts, with messages that name the field.

use crate::alignment::AlignmentAid;
use crate::config::{self, invalid, BracketMode, Config, ConfigError, EstimatorInput};
use crate::patterns::PatternId;
use serde::{Deserialize, Serialize};

pub use scatterscan_types::estimate::EstimatorParams;

pub mod schema;

/// Body of `POST /v1/references`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ReferenceRequest {
    /// Exposure bracket, seconds, strictly increasing. Default `capture.exposures_s`.
    #[schema(schema_with = schema::exposures_s)]
    pub exposures_s: Option<Vec<f64>>,
    /// `fixed` or `adaptive` (no noisier than the fixed bracket, pattern
    /// by pattern). Default `capture.bracket`, or `fixed` where
    /// `exposures_s` is given.
    #[schema(schema_with = schema::bracket)]
    pub bracket: Option<BracketMode>,
    /// Default `capture.settle_s`.
    #[schema(schema_with = schema::settle_s)]
    pub settle_s: Option<f64>,
    /// Albedo of the plate in place. Default `capture.plate_albedo`.
    #[schema(exclusive_minimum = 0, maximum = 1)]
    pub plate_albedo: Option<f64>,
    /// Free text recorded in the session.
    #[schema(schema_with = schema::label)]
    pub label: Option<String>,
}

/// Estimator settings; each defaults to the `[estimator]` config section.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct EstimatorSettings {
    /// `total` (default) or `separated`.
    pub input: Option<EstimatorInput>,
    #[schema(schema_with = schema::gaussians)]
    pub gaussians: Option<usize>,
    #[schema(schema_with = schema::heldout)]
    pub heldout: Option<usize>,
    #[schema(schema_with = schema::max_outer_iterations)]
    pub max_outer_iterations: Option<usize>,
    #[schema(minimum = 0, exclusive_maximum = 1)]
    pub target_rel_residual: Option<f64>,
}

/// Body of `POST /v1/scans`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ScanRequest {
    /// Reference session to use. Default: the latest completed reference
    /// compatible with this scan.
    #[schema(schema_with = schema::reference)]
    pub reference: Option<String>,
    /// Default: the reference's bracket (a different one is refused), or
    /// `capture.exposures_s` after an adaptive reference.
    #[schema(schema_with = schema::exposures_s)]
    pub exposures_s: Option<Vec<f64>>,
    /// `fixed` or `adaptive`. Default `capture.bracket`, or `fixed` where
    /// `exposures_s` is given.
    #[schema(schema_with = schema::bracket)]
    pub bracket: Option<BracketMode>,
    /// Default `capture.settle_s`.
    #[schema(schema_with = schema::settle_s)]
    pub settle_s: Option<f64>,
    /// Run the estimator after capture. Default true.
    pub estimate: Option<bool>,
    pub estimator: EstimatorSettings,
    #[schema(schema_with = schema::label)]
    pub label: Option<String>,
}

/// Body of `POST /v1/sessions/{id}/estimate`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct EstimateRequest {
    /// Reference session. Default: the one the material scan used.
    #[schema(schema_with = schema::reference)]
    pub reference: Option<String>,
    pub input: Option<EstimatorInput>,
    #[schema(schema_with = schema::gaussians)]
    pub gaussians: Option<usize>,
    #[schema(schema_with = schema::heldout)]
    pub heldout: Option<usize>,
    #[schema(schema_with = schema::max_outer_iterations)]
    pub max_outer_iterations: Option<usize>,
    #[schema(minimum = 0, exclusive_maximum = 1)]
    pub target_rel_residual: Option<f64>,
}

impl EstimateRequest {
    pub fn settings(&self) -> EstimatorSettings {
        EstimatorSettings {
            input: self.input,
            gaussians: self.gaussians,
            heldout: self.heldout,
            max_outer_iterations: self.max_outer_iterations,
            target_rel_residual: self.target_rel_residual,
        }
    }
}

/// Body of `POST /v1/scans/{id}/resume`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ResumeRequest {
    /// Run the estimator once a resumed material scan completes. Default:
    /// what the scan was started with.
    pub estimate: Option<bool>,
}

/// Body of `POST /v1/live/frame`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct LiveFrameRequest {
    /// Seconds. Default: the middle exposure of `capture.exposures_s`.
    #[schema(schema_with = schema::live_exposure_s)]
    pub exposure_s: Option<f64>,
    /// Linear analog gain of the live frame (1.0 = unity), within the
    /// camera's gain range. Default `camera.gain`, what every capture is
    /// taken with: a capture never keeps the live view's gain.
    #[schema(exclusive_minimum = 0)]
    pub gain: Option<f64>,
    /// Paint saturated pixels red and under-exposed ones blue. Default true.
    pub overlays: Option<bool>,
}

/// The longest live-view exposure, seconds: the live view runs at a few
/// frames a second; longer exposures are a scan's business.
pub const MAX_LIVE_EXPOSURE_S: f64 = 2.0;

impl LiveFrameRequest {
    /// The exposure to take, checked against the live view's bound and
    /// the camera's range (`None` where the camera does not say).
    pub fn exposure(&self, config: &Config, range: Option<(f64, f64)>) -> Result<f64, ConfigError> {
        let bracket = &config.capture.exposures_s;
        let e = match self.exposure_s {
            Some(e) => e,
            None => bracket.get(bracket.len() / 2).copied().unwrap_or(0.01),
        };
        if !(e.is_finite() && e > 0.0 && e <= MAX_LIVE_EXPOSURE_S) {
            return Err(invalid(
                "exposure_s",
                e,
                format!("must be in (0, {MAX_LIVE_EXPOSURE_S}] seconds"),
            ));
        }
        match range {
            Some((lo, hi)) if e < lo || e > hi => Err(invalid(
                "exposure_s",
                e,
                format!("the camera exposes from {lo:?} to {hi:?} s"),
            )),
            _ => Ok(e),
        }
    }

    /// The gain to take the frame at, checked against the camera's range
    /// (`None` where the camera does not say).
    pub fn gain(&self, config: &Config, range: Option<(f64, f64)>) -> Result<f64, ConfigError> {
        let g = self.gain.unwrap_or(config.camera.gain);
        if !(g.is_finite() && g > 0.0) {
            return Err(invalid("gain", g, "must be a positive number"));
        }
        match range {
            Some((lo, hi)) if g < lo || g > hi => Err(invalid(
                "gain",
                g,
                format!("the camera's gain goes from {lo:?} to {hi:?}"),
            )),
            _ => Ok(g),
        }
    }
}

/// Body of `POST /v1/projector`: exactly one of `pattern` and `aid`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ProjectorRequest {
    /// A capture pattern's id (`docs/patterns.md`), e.g. `white`, `black`.
    #[schema(max_length = 64)]
    pub pattern: Option<String>,
    /// An alignment aid over the pattern region.
    pub aid: Option<AlignmentAid>,
}

/// What `POST /v1/projector` puts on the projector.
#[derive(Clone, Debug, PartialEq)]
pub enum ProjectorChoice {
    Pattern(PatternId),
    Aid(AlignmentAid),
}

impl ProjectorRequest {
    pub fn choice(&self) -> Result<ProjectorChoice, ConfigError> {
        match (&self.pattern, self.aid) {
            (Some(id), None) => id
                .parse::<PatternId>()
                .map(ProjectorChoice::Pattern)
                .map_err(|e| invalid("pattern", format!("{id:?}"), e.reason)),
            (None, Some(aid)) => Ok(ProjectorChoice::Aid(aid)),
            _ => Err(invalid(
                "pattern",
                format!("{:?} with aid {:?}", self.pattern, self.aid),
                "give exactly one of `pattern` and `aid`",
            )),
        }
    }
}

pub const MAX_LABEL_LEN: usize = 200;

pub fn check_label(label: &Option<String>) -> Result<(), ConfigError> {
    if let Some(l) = label {
        if l.len() > MAX_LABEL_LEN {
            return Err(invalid(
                "label",
                format!("{} bytes", l.len()),
                format!("at most {MAX_LABEL_LEN} bytes"),
            ));
        }
        if l.chars().any(char::is_control) {
            return Err(invalid(
                "label",
                format!("{l:?}"),
                "control characters are not allowed",
            ));
        }
    }
    Ok(())
}

impl EstimatorSettings {
    pub fn resolve(&self, config: &Config) -> Result<EstimatorParams, ConfigError> {
        let d = &config.estimator;
        let p = EstimatorParams {
            input: self.input.unwrap_or(d.input),
            gaussians: self.gaussians.unwrap_or(d.gaussians),
            heldout: self.heldout.unwrap_or(d.heldout),
            max_outer_iterations: self.max_outer_iterations.unwrap_or(d.max_outer_iterations),
            target_rel_residual: self.target_rel_residual.unwrap_or(d.target_rel_residual),
            min_progress: d.min_progress,
            refit_with_held_out: d.refit_with_held_out,
        };
        config::validate_estimator(
            p.gaussians,
            p.heldout,
            p.max_outer_iterations,
            p.target_rel_residual,
            p.min_progress,
        )?;
        Ok(p)
    }
}

/// Resolve a bracket and settle time, defaulting to the config's.
pub fn resolve_timing(
    exposures_s: &Option<Vec<f64>>,
    settle_s: Option<f64>,
    config: &Config,
) -> Result<(Vec<f64>, f64), ConfigError> {
    let bracket = exposures_s
        .clone()
        .unwrap_or_else(|| config.capture.exposures_s.clone());
    config::validate_bracket("exposures_s", &bracket)?;
    let settle = settle_s.unwrap_or_else(|| config.default_settle_s());
    config::validate_settle("settle_s", settle)?;
    let calibrated = config.calibrated_settle_s();
    if settle < calibrated {
        return Err(ConfigError::Invalid {
            field: "settle_s",
            value: settle.to_string(),
            why: format!(
                "below the projector's calibrated settle time {calibrated} s \
                 (projector.calibration): a pattern could be captured before it is shown"
            ),
        });
    }
    Ok((bracket, settle))
}

/// How a capture chooses its exposures: as asked, else fixed where the
/// request names its bracket, else the config's. An adaptive capture
/// chooses from `capture.adaptive`'s ladder, so it names no bracket.
pub fn resolve_bracket_mode(
    bracket: Option<BracketMode>,
    exposures_s: &Option<Vec<f64>>,
    config: &Config,
) -> Result<BracketMode, ConfigError> {
    match (bracket, exposures_s) {
        (Some(BracketMode::Adaptive), Some(_)) => Err(invalid(
            "bracket",
            "\"adaptive\" with exposures_s",
            "an adaptive capture chooses from capture.adaptive's ladder: name exposures_s \
             only with bracket \"fixed\"",
        )),
        (Some(mode), _) => Ok(mode),
        (None, Some(_)) => Ok(BracketMode::Fixed),
        (None, None) => Ok(config.capture.bracket),
    }
}

/// Refuse a bracket the camera cannot expose, before any frame is taken:
/// `range` is the camera's shortest and longest exposure, seconds (`None`
/// where the camera does not say).
pub fn check_bracket_fits(bracket: &[f64], range: Option<(f64, f64)>) -> Result<(), ConfigError> {
    let Some((lo, hi)) = range else {
        return Ok(());
    };
    match bracket.iter().find(|&&e| e < lo || e > hi) {
        Some(e) => Err(ConfigError::Invalid {
            field: "exposures_s",
            value: format!("{e:?}"),
            why: format!("the camera exposes from {lo:?} to {hi:?} s"),
        }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_requests_take_the_configured_defaults() {
        let c = Config::default();
        let (b, s) = resolve_timing(&None, None, &c).unwrap();
        assert_eq!(b, c.capture.exposures_s);
        assert_eq!(s, c.capture.settle_s);
        let p = EstimatorSettings::default().resolve(&c).unwrap();
        assert_eq!(p.gaussians, 8);
        let r: ScanRequest = serde_json::from_str("{}").unwrap();
        assert_eq!(r, ScanRequest::default());
        let e: EstimateRequest = serde_json::from_str("{\"gaussians\": 4}").unwrap();
        assert_eq!(e.settings().gaussians, Some(4));
        assert!(serde_json::from_str::<EstimateRequest>("{\"gauss\": 4}").is_err());
    }

    #[test]
    fn out_of_range_values_name_their_field() {
        let c = Config::default();
        let e = resolve_timing(&Some(vec![-1.0]), None, &c).unwrap_err();
        assert!(e.to_string().contains("exposures_s"), "{e}");
        let e = resolve_timing(&Some(vec![1e9]), None, &c).unwrap_err();
        assert!(e.to_string().contains("exposures_s"), "{e}");
        let e = resolve_timing(&None, Some(f64::INFINITY), &c).unwrap_err();
        assert!(e.to_string().contains("settle_s"), "{e}");
        let s = EstimatorSettings {
            gaussians: Some(1_000_000_000),
            ..Default::default()
        };
        assert!(s
            .resolve(&c)
            .unwrap_err()
            .to_string()
            .contains("estimator.gaussians"));
        assert!(check_label(&Some("a\nb".into())).is_err());
    }

    #[test]
    fn a_bracket_mode_is_asked_for_or_follows_the_bracket_or_the_config() {
        let mut c = Config::default();
        let named = Some(vec![0.1, 0.2]);
        for config in [BracketMode::Fixed, BracketMode::Adaptive] {
            c.capture.bracket = config;
            assert_eq!(resolve_bracket_mode(None, &None, &c).unwrap(), config);
            assert_eq!(
                resolve_bracket_mode(None, &named, &c).unwrap(),
                BracketMode::Fixed
            );
            for asked in [BracketMode::Fixed, BracketMode::Adaptive] {
                assert_eq!(resolve_bracket_mode(Some(asked), &None, &c).unwrap(), asked);
            }
        }
        let e = resolve_bracket_mode(Some(BracketMode::Adaptive), &named, &c).unwrap_err();
        assert!(e.to_string().contains("bracket"), "{e}");
        let r: ScanRequest = serde_json::from_str(r#"{"bracket": "fixed"}"#).unwrap();
        assert_eq!(r.bracket, Some(BracketMode::Fixed));
        assert!(serde_json::from_str::<ScanRequest>(r#"{"bracket": "auto"}"#).is_err());
        assert!(serde_json::from_str::<ReferenceRequest>(r#"{"bracket": 1}"#).is_err());
    }

    #[test]
    fn a_live_exposure_defaults_to_the_bracket_middle_and_is_bounded() {
        let c = Config::default();
        let middle = c.capture.exposures_s[c.capture.exposures_s.len() / 2];
        let live = |e: Option<f64>| LiveFrameRequest {
            exposure_s: e,
            ..Default::default()
        };
        assert_eq!(live(None).exposure(&c, None).unwrap(), middle);
        assert_eq!(
            live(Some(MAX_LIVE_EXPOSURE_S)).exposure(&c, None).unwrap(),
            2.0
        );
        for bad in [0.0, -1.0, f64::NAN, MAX_LIVE_EXPOSURE_S.next_up()] {
            let e = live(Some(bad)).exposure(&c, None).unwrap_err();
            assert!(e.to_string().contains("exposure_s"), "{e}");
        }
        let e = live(Some(0.5)).exposure(&c, Some((1e-5, 0.1))).unwrap_err();
        assert!(e.to_string().contains("the camera exposes"), "{e}");
    }

    #[test]
    fn a_live_gain_defaults_to_the_configured_one_and_stays_in_the_cameras_range() {
        let mut c = Config::default();
        c.camera.gain = 2.0;
        let live = |g: Option<f64>| LiveFrameRequest {
            gain: g,
            ..Default::default()
        };
        assert_eq!(live(None).gain(&c, Some((1.0, 16.0))).unwrap(), 2.0);
        assert_eq!(live(Some(16.0)).gain(&c, Some((1.0, 16.0))).unwrap(), 16.0);
        assert_eq!(live(Some(40.0)).gain(&c, None).unwrap(), 40.0);
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let e = live(Some(bad)).gain(&c, None).unwrap_err();
            assert!(e.to_string().contains("gain"), "{e}");
        }
        let e = live(Some(16.5)).gain(&c, Some((1.0, 16.0))).unwrap_err();
        assert!(e.to_string().contains("from 1.0 to 16.0"), "{e}");
    }

    #[test]
    fn the_projector_shows_exactly_one_pattern_or_aid() {
        let pattern = |id: &str| ProjectorRequest {
            pattern: Some(id.into()),
            aid: None,
        };
        assert_eq!(
            pattern("white").choice().unwrap(),
            ProjectorChoice::Pattern(PatternId::White)
        );
        assert!(pattern("est-x-c4-p0").choice().is_err(), "not canonical");
        let aid = ProjectorRequest {
            pattern: None,
            aid: Some(AlignmentAid::Grid),
        };
        assert_eq!(
            aid.choice().unwrap(),
            ProjectorChoice::Aid(AlignmentAid::Grid)
        );
        let both = ProjectorRequest {
            pattern: Some("white".into()),
            aid: Some(AlignmentAid::Grid),
        };
        for wrong in [both, ProjectorRequest::default()] {
            let e = wrong.choice().unwrap_err();
            assert!(e.to_string().contains("exactly one"), "{e}");
        }
    }
}
