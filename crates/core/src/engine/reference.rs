//! Which reference session may serve a material: one rule set for a new
//! scan, a resumed scan and a re-estimate, so none of them accepts a
//! reference another refuses.
//!
//! Pure: a rule looks at manifests and at which HDR images a session holds,
//! never at files; the shell ([`super::Service`], [`super::process`]) opens
//! the sessions and hands their facts in.

use crate::config::EstimatorInput;
use crate::patterns;
use crate::session::{self, Manifest, SessionKind, Status};

/// What the rules know about a candidate reference session.
pub struct Candidate<'a> {
    pub manifest: &'a Manifest,
    /// Whether the session holds `hdr/<pattern>.exr`.
    pub has_hdr: &'a dyn Fn(&str) -> bool,
}

/// What a reference must fit.
pub struct Use<'a> {
    /// The rig the material is (or will be) captured on: the service's rig
    /// for a scan, the material session's record for a re-estimate.
    pub rig: &'a session::Rig,
    /// The fixed bracket a scan takes, where it must be the reference's: a
    /// fixed reference serves only scans of its own bracket; an adaptive
    /// one (its exposures chosen per pattern) serves any.
    pub bracket: Option<&'a [f64]>,
    /// The estimator input the material will be fitted with; `None`: no
    /// estimate (the scan still needs the estimation patterns' images).
    pub input: Option<EstimatorInput>,
}

/// The reference plate's images an estimate fitting `input` needs.
pub fn needed_patterns(input: EstimatorInput) -> Vec<String> {
    let ids = match input {
        EstimatorInput::Total => patterns::reference_sequence(),
        EstimatorInput::Separated => patterns::estimation_sequence(),
    };
    ids.iter().map(|p| p.to_string()).collect()
}

/// Why `reference` cannot serve `use_`.
pub fn check(reference: &Candidate, use_: &Use) -> Result<(), String> {
    let m = reference.manifest;
    if m.kind != SessionKind::Reference {
        return Err(format!("{} is not a reference session", m.id));
    }
    if m.status != Status::Completed {
        return Err(format!(
            "its capture is not completed (status {:?})",
            m.status
        ));
    }
    check_rig(&m.rig, use_.rig)?;
    if let Some(b) = use_.bracket.filter(|_| !m.adaptive_exposures()) {
        if b != m.rig.exposure_bracket_s.as_slice() {
            return Err(format!(
                "its exposure bracket {:?} differs from the requested {:?}",
                m.rig.exposure_bracket_s, b
            ));
        }
    }
    let input = use_.input.unwrap_or(EstimatorInput::Separated);
    if let Some(p) = needed_patterns(input)
        .into_iter()
        .find(|p| !(reference.has_hdr)(p))
    {
        return Err(format!(
            "{} lacks hdr/{p}.exr, which an estimate with input = \"{input}\" needs{}",
            m.id,
            if input == EstimatorInput::Total {
                " (references captured before the joint fit of total images hold only the 32 \
                 estimation patterns: capture a new reference, or estimate with input = \"separated\")"
            } else {
                ""
            }
        ));
    }
    Ok(())
}

/// Why images taken on the rig `r` records cannot be combined with images
/// from the rig `template` describes: camera, pixel format, captured
/// region, pattern region, gain (the bracket and the plate albedo are per
/// capture; which part of the captured region a scan reports does not
/// matter to the plate's irradiance).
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

/// Why no reference was chosen.
#[derive(Debug, PartialEq)]
pub enum Refusal {
    /// No completed reference session at all.
    None,
    /// The newest completed reference, and why it does not fit.
    Incompatible { reference: String, why: String },
}

/// The newest of `candidates` (oldest first) that serves `use_`. Only
/// completed references count; the refusal names the newest of those.
pub fn choose<'a>(candidates: &'a [Candidate<'a>], use_: &Use) -> Result<usize, Refusal> {
    let mut refusal = Refusal::None;
    for (i, c) in candidates.iter().enumerate().rev() {
        let m = c.manifest;
        if m.kind != SessionKind::Reference || m.status != Status::Completed {
            continue;
        }
        match check(c, use_) {
            Ok(()) => return Ok(i),
            Err(why) if refusal == Refusal::None => {
                refusal = Refusal::Incompatible {
                    reference: m.id.clone(),
                    why,
                }
            }
            Err(_) => {}
        }
    }
    Err(refusal)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::fixtures::{all, manifest, rig};

    fn use_total(rig: &session::Rig) -> Use<'_> {
        Use {
            rig,
            bracket: None,
            input: Some(EstimatorInput::Total),
        }
    }

    /// A reference captured before the joint fit: no products (`E+S`).
    fn only_estimation(p: &str) -> bool {
        !p.contains('+')
    }

    #[test]
    fn a_reference_fits_only_a_completed_plate_on_the_same_rig() {
        let r = rig();
        let use_ = use_total(&r);
        let ok = manifest("ref-a", SessionKind::Reference, Status::Completed);
        assert_eq!(
            check(
                &Candidate {
                    manifest: &ok,
                    has_hdr: &all
                },
                &use_
            ),
            Ok(())
        );

        let material = manifest("mat-a", SessionKind::Material, Status::Completed);
        let e = check(
            &Candidate {
                manifest: &material,
                has_hdr: &all,
            },
            &use_,
        )
        .unwrap_err();
        assert!(e.contains("not a reference"), "{e}");

        let failed = manifest(
            "ref-b",
            SessionKind::Reference,
            Status::Failed { reason: "x".into() },
        );
        let e = check(
            &Candidate {
                manifest: &failed,
                has_hdr: &all,
            },
            &use_,
        )
        .unwrap_err();
        assert!(e.contains("not completed"), "{e}");

        // Each part of the rig that the images depend on.
        type Change = fn(&mut session::Rig);
        let changes: [(&str, Change); 5] = [
            ("camera", |r| r.camera.serial = "2".into()),
            ("captured region", |r| r.roi.width = 32),
            ("pattern region", |r| r.pattern_region.x = 8),
            ("projector", |r| r.projector.width = 1920),
            ("gain", |r| r.gain = 2.0),
        ];
        for (what, change) in changes {
            let mut other = ok.clone();
            change(&mut other.rig);
            let e = check(
                &Candidate {
                    manifest: &other,
                    has_hdr: &all,
                },
                &use_,
            )
            .unwrap_err();
            assert!(!e.is_empty(), "{what}");
        }
    }

    #[test]
    fn the_bracket_and_the_plate_are_per_capture_unless_a_bracket_is_named() {
        let r = rig();
        let use_ = use_total(&r);
        let ok = manifest("ref-a", SessionKind::Reference, Status::Completed);
        let mut other = ok.clone();
        other.rig.plate_albedo = 0.5;
        other.rig.exposure_bracket_s = vec![0.02];
        assert_eq!(
            check(
                &Candidate {
                    manifest: &other,
                    has_hdr: &all
                },
                &use_
            ),
            Ok(())
        );
        let named = Use {
            bracket: Some(&[0.01, 0.1]),
            ..use_
        };
        let e = check(
            &Candidate {
                manifest: &other,
                has_hdr: &all,
            },
            &named,
        )
        .unwrap_err();
        assert!(e.contains("[0.02]"), "{e}");
        // An adaptive reference (its ladder recorded as its bracket, its
        // exposures chosen per pattern) serves a scan of any bracket.
        let mut adaptive = other.clone();
        adaptive.capture.as_mut().unwrap().bracket = Some(session::BracketMode::Adaptive);
        assert_eq!(
            check(
                &Candidate {
                    manifest: &adaptive,
                    has_hdr: &all,
                },
                &named,
            ),
            Ok(())
        );
    }

    #[test]
    fn a_joint_fit_needs_the_plate_under_every_product() {
        let r = rig();
        let old = manifest("ref-a", SessionKind::Reference, Status::Completed);
        let c = Candidate {
            manifest: &old,
            has_hdr: &only_estimation,
        };
        let separated = Use {
            rig: &r,
            bracket: None,
            input: Some(EstimatorInput::Separated),
        };
        assert_eq!(check(&c, &separated), Ok(()));
        // A scan without an estimate checks the estimation patterns too.
        assert_eq!(
            check(
                &c,
                &Use {
                    input: None,
                    ..separated
                }
            ),
            Ok(())
        );
        let total = Use {
            input: Some(EstimatorInput::Total),
            ..separated
        };
        let e = check(&c, &total).unwrap_err();
        assert!(
            e.contains("lacks hdr/") && e.contains("input = \"total\""),
            "{e}"
        );
        assert_eq!(needed_patterns(EstimatorInput::Separated).len(), 32);
        assert_eq!(needed_patterns(EstimatorInput::Total).len(), 160);
    }

    #[test]
    fn the_newest_fitting_reference_is_chosen_and_a_refusal_names_the_newest() {
        let r = rig();
        let use_ = Use {
            rig: &r,
            bracket: None,
            input: Some(EstimatorInput::Separated),
        };
        let a = manifest("ref-a", SessionKind::Reference, Status::Completed);
        let b = manifest("ref-b", SessionKind::Reference, Status::Completed);
        let mut c = manifest("ref-c", SessionKind::Reference, Status::Completed);
        c.rig.gain = 4.0;
        let running = manifest("ref-d", SessionKind::Reference, Status::Running);
        let mat = manifest("mat-a", SessionKind::Material, Status::Completed);
        let cands: Vec<Candidate> = [&a, &b, &c, &running, &mat]
            .into_iter()
            .map(|m| Candidate {
                manifest: m,
                has_hdr: &all,
            })
            .collect();
        // ref-c is newer but another gain; ref-d is not finished.
        assert_eq!(choose(&cands, &use_), Ok(1));
        let e = choose(&cands[2..], &use_).unwrap_err();
        assert!(
            matches!(&e, Refusal::Incompatible { reference, why } if reference == "ref-c" && why.contains("gain")),
            "{e:?}"
        );
        assert_eq!(choose(&cands[3..], &use_), Err(Refusal::None));
    }
}
