//! Whether a session's capture can be resumed, and the capture that
//! finishes it (pure): the session's record, what the service knows of it
//! and its reference in; the capture to run, or why not, out.
//!
//! A resume takes the frames the session lacks on this rig, with the
//! bracket, settle time and estimator settings the capture was started
//! with, so it ends like an uninterrupted capture.

use super::capture::CaptureSpec;
use super::plan::{Bracketing, Plan};
use super::reference::{self, Candidate};
use super::request::{EstimatorParams, EstimatorSettings, ResumeRequest};
use crate::config::{Config, ConfigError};
use crate::session::{self, CaptureRecord, Manifest, ReplayFrom, SessionKind, Status};

/// What the service knows of the session to resume.
pub struct Facts<'a> {
    pub manifest: &'a Manifest,
    /// This process is capturing it now.
    pub capturing_here: bool,
    /// Another process holds its writer lock.
    pub writer_alive: bool,
    /// Its reference session (material sessions), where it could be opened.
    pub reference: Option<Candidate<'a>>,
}

#[derive(Debug)]
pub enum Refusal {
    /// The capture runs in this process now.
    Busy,
    NotResumable(String),
    Incompatible {
        reference: String,
        why: String,
    },
    Invalid(ConfigError),
}

impl From<ConfigError> for Refusal {
    fn from(e: ConfigError) -> Refusal {
        Refusal::Invalid(e)
    }
}

/// The capture that resumes `facts.manifest`'s session on the rig
/// `template` describes.
pub fn resume_spec(
    facts: &Facts,
    template: &session::Rig,
    req: &ResumeRequest,
    config: &Config,
) -> Result<CaptureSpec, Refusal> {
    let m = facts.manifest;
    let refuse = |why: String| Refusal::NotResumable(why);
    check_resumable(facts)?;
    reference::check_rig(&m.rig, template)
        .map_err(|why| refuse(format!("this rig differs from the one that took it: {why}")))?;
    let Some(capture) = &m.capture else {
        return Err(refuse(
            "its manifest records no capture (settle time, estimate)".into(),
        ));
    };
    let settle_s = capture.settle_s;
    let bracket = m.rig.exposure_bracket_s.clone();
    // Any order of this version's patterns resumes, in the order recorded.
    Plan::for_capture(m.kind, bracket.clone(), settle_s)
        .and_then(|plan| plan.in_recorded_order(&m.plan))
        .map_err(|e| {
            refuse(format!(
                "its plan differs from the plan this version captures: {e}"
            ))
        })?;
    let estimate = match m.kind {
        SessionKind::Material => recorded_estimate(m, capture, req, config)?,
        SessionKind::Reference => None,
    };
    let reference = match m.kind {
        SessionKind::Material => Some(checked_reference(facts, template, &estimate)?),
        SessionKind::Reference => None,
    };
    Ok(CaptureSpec {
        kind: m.kind,
        session_id: m.id.clone(),
        reference,
        exposures_s: bracket,
        bracketing: match &m.plan_exposures {
            Some(recorded) => Bracketing::Recorded(recorded.clone()),
            None => Bracketing::Fixed,
        },
        settle_s,
        plate_albedo: Some(m.rig.plate_albedo),
        label: m.label.clone(),
        estimate,
        recorded_order: Some(m.plan.clone()),
        resume: true,
    })
}

/// Refuses a session whose capture is complete, running, or not captured
/// at all.
fn check_resumable(facts: &Facts) -> Result<(), Refusal> {
    let m = facts.manifest;
    match &m.status {
        Status::Completed => Err(Refusal::NotResumable(format!(
            "its capture is already completed (to estimate it again: POST /v1/sessions/{}/estimate)",
            m.id
        ))),
        Status::Running if facts.capturing_here => Err(Refusal::Busy),
        Status::Running if facts.writer_alive => Err(Refusal::NotResumable(
            "another process is capturing it".into(),
        )),
        _ if m.replay_from != ReplayFrom::Raw => Err(Refusal::NotResumable(
            "it was built from HDR or separated images, not captured".into(),
        )),
        _ => Ok(()),
    }
}

/// What a material scan was started with: its settings, or no estimate;
/// a session from before the settings were recorded gets the config's. The
/// request may turn the estimate off, or on where the scan had none.
fn recorded_estimate(
    m: &Manifest,
    capture: &CaptureRecord,
    req: &ResumeRequest,
    config: &Config,
) -> Result<Option<EstimatorParams>, Refusal> {
    let wanted = req.estimate.unwrap_or(capture.estimate);
    if !wanted {
        return Ok(None);
    }
    match (&m.estimator, capture.estimate) {
        (Some(params), true) => Ok(Some(params.clone())),
        _ => Ok(Some(EstimatorSettings::default().resolve(config)?)),
    }
}

/// The material's reference, checked by the rules a new scan applies.
fn checked_reference(
    facts: &Facts,
    template: &session::Rig,
    estimate: &Option<EstimatorParams>,
) -> Result<String, Refusal> {
    let Some(id) = &facts.manifest.reference else {
        return Err(Refusal::NotResumable("it names no reference".into()));
    };
    let Some(candidate) = &facts.reference else {
        return Err(Refusal::NotResumable(format!(
            "its reference session {id:?} is gone"
        )));
    };
    let use_ = reference::Use {
        rig: template,
        // A fixed bracket is the reference's; an adaptive one its own
        // ladder, which no reference needs to share.
        bracket: (!facts.manifest.adaptive_exposures())
            .then_some(facts.manifest.rig.exposure_bracket_s.as_slice()),
        input: estimate.as_ref().map(|p| p.input),
    };
    reference::check(candidate, &use_).map_err(|why| Refusal::Incompatible {
        reference: id.clone(),
        why,
    })?;
    Ok(id.clone())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::EstimatorInput;
    use crate::engine::fixtures::{all, manifest, rig};

    /// What the service knows of `m`, idle, with `plate` as its reference.
    fn idle_with<'a>(m: &'a Manifest, plate: &'a Manifest) -> Facts<'a> {
        Facts {
            manifest: m,
            capturing_here: false,
            writer_alive: false,
            reference: Some(Candidate {
                manifest: plate,
                has_hdr: &all,
            }),
        }
    }

    fn interrupted() -> Status {
        Status::Interrupted {
            reason: "power cut".into(),
        }
    }

    #[test]
    fn a_resume_finishes_the_capture_as_it_was_started() {
        let (r, config) = (rig(), Config::default());
        let plate = manifest("ref-a", SessionKind::Reference, Status::Completed);
        let mut m = manifest("mat-a", SessionKind::Material, interrupted());
        let params = EstimatorSettings {
            gaussians: Some(3),
            input: Some(EstimatorInput::Separated),
            ..Default::default()
        }
        .resolve(&config)
        .unwrap();
        m.estimator = Some(params);
        let facts = idle_with(&m, &plate);
        let spec = resume_spec(&facts, &r, &ResumeRequest::default(), &config).unwrap();
        assert!(spec.resume);
        assert_eq!(spec.kind, SessionKind::Material);
        assert_eq!(
            (spec.settle_s, spec.exposures_s.clone()),
            (0.25, vec![0.01, 0.1])
        );
        assert_eq!(spec.reference.as_deref(), Some("ref-a"));
        assert_eq!(spec.label.as_deref(), Some("jade"));
        assert_eq!(spec.estimate.as_ref().map(|p| p.gaussians), Some(3));
        // The request may drop the estimate.
        let off = ResumeRequest {
            estimate: Some(false),
        };
        assert_eq!(
            resume_spec(&facts, &r, &off, &config).unwrap().estimate,
            None
        );

        // A scan started without an estimate resumes without one, unless
        // the request asks; then with the config's settings.
        m.estimator = None;
        m.capture.as_mut().unwrap().estimate = false;
        let facts = idle_with(&m, &plate);
        let spec = resume_spec(&facts, &r, &ResumeRequest::default(), &config).unwrap();
        assert_eq!(spec.estimate, None);
        let on = ResumeRequest {
            estimate: Some(true),
        };
        let spec = resume_spec(&facts, &r, &on, &config).unwrap();
        assert_eq!(
            spec.estimate.map(|p| p.gaussians),
            Some(config.estimator.gaussians)
        );

        // A format-1 scan that recorded no settings estimates with the
        // config's.
        m.capture.as_mut().unwrap().estimate = true;
        let facts = idle_with(&m, &plate);
        let spec = resume_spec(&facts, &r, &ResumeRequest::default(), &config).unwrap();
        assert_eq!(
            spec.estimate,
            Some(EstimatorSettings::default().resolve(&config).unwrap())
        );
    }

    #[test]
    fn what_cannot_be_resumed_says_why() {
        let (r, config) = (rig(), Config::default());
        let req = ResumeRequest::default();
        let plate = manifest("ref-a", SessionKind::Reference, Status::Completed);
        let refusal = |m: &Manifest, here: bool, alive: bool, reference: Option<&Manifest>| {
            let facts = Facts {
                manifest: m,
                capturing_here: here,
                writer_alive: alive,
                reference: reference.map(|p| Candidate {
                    manifest: p,
                    has_hdr: &all,
                }),
            };
            resume_spec(&facts, &r, &req, &config).unwrap_err()
        };
        let why = |e: Refusal| match e {
            Refusal::NotResumable(why) => why,
            other => panic!("expected NotResumable, got {other:?}"),
        };

        let done = manifest("mat-a", SessionKind::Material, Status::Completed);
        assert!(why(refusal(&done, false, false, Some(&plate))).contains("already completed"));
        let running = manifest("mat-a", SessionKind::Material, Status::Running);
        assert!(matches!(
            refusal(&running, true, true, Some(&plate)),
            Refusal::Busy
        ));
        assert!(why(refusal(&running, false, true, Some(&plate))).contains("another process"));
        // Running with no live writer: the process died; resumable.
        let facts = idle_with(&running, &plate);
        assert!(resume_spec(&facts, &r, &req, &config).is_ok());

        let mut built = manifest("mat-a", SessionKind::Material, interrupted());
        built.replay_from = ReplayFrom::Hdr;
        assert!(why(refusal(&built, false, false, Some(&plate))).contains("built from HDR"));

        let mut other_rig = manifest("mat-a", SessionKind::Material, interrupted());
        other_rig.rig.camera.serial = "2".into();
        assert!(why(refusal(&other_rig, false, false, Some(&plate))).contains("rig differs"));

        let mut not_captured = manifest("mat-a", SessionKind::Material, interrupted());
        not_captured.capture = None;
        assert!(why(refusal(&not_captured, false, false, Some(&plate))).contains("no capture"));

        let mut other_plan = manifest("mat-a", SessionKind::Material, interrupted());
        other_plan.plan.pop();
        assert!(why(refusal(&other_plan, false, false, Some(&plate))).contains("plan differs"));

        let orphan = manifest("mat-a", SessionKind::Material, interrupted());
        assert!(why(refusal(&orphan, false, false, None)).contains("is gone"));
        // The reference is checked as a new scan checks it.
        let mut plate_gain = plate.clone();
        plate_gain.rig.gain = 2.0;
        assert!(matches!(
            refusal(&orphan, false, false, Some(&plate_gain)),
            Refusal::Incompatible { reference, why } if reference == "ref-a" && why.contains("gain")
        ));
    }
}
