//! The capture plan: every (pattern, exposure) step of a scan, computed up
//! front. Pure: the engine executes a plan, and resuming a scan is running
//! the plan minus the frames its session already holds.

use crate::patterns::{self, PatternId};
use crate::session::SessionKind;
use serde::{Deserialize, Serialize};

/// Four products of one estimation pattern with the shifted separation
/// square waves, separated into one global image named for the estimation
/// pattern.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SeparationGroup {
    pub estimation: String,
    pub shifts: [String; 4],
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// Exposure bracket, seconds, shortest first.
    pub exposures_s: Vec<f64>,
    /// Wait after each pattern change, seconds.
    pub settle_s: f64,
    /// The all-black pattern captured first (the dark bracket).
    pub dark: String,
    /// The lit patterns, in capture order, after the dark one.
    pub patterns: Vec<String>,
    /// How the lit patterns group for separation (material scans only).
    pub separation: Vec<SeparationGroup>,
}

/// One frame to take.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Step {
    /// Index into [`Plan::all_patterns`] (0 is the dark bracket).
    pub pattern_index: usize,
    pub pattern: String,
    pub exposure_index: usize,
    pub exposure_s: f64,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PlanError {
    #[error("separation group for {estimation:?} names pattern {pattern:?}, which the plan does not capture")]
    UnknownShift { estimation: String, pattern: String },
    #[error("pattern {0:?} appears twice in the plan")]
    Duplicate(String),
    #[error("a plan needs at least one exposure")]
    NoExposure,
}

impl Plan {
    pub fn new(
        exposures_s: Vec<f64>,
        settle_s: f64,
        dark: String,
        patterns: Vec<String>,
        separation: Vec<SeparationGroup>,
    ) -> Result<Plan, PlanError> {
        if exposures_s.is_empty() {
            return Err(PlanError::NoExposure);
        }
        let mut seen = std::collections::HashSet::new();
        for p in std::iter::once(&dark).chain(&patterns) {
            if !seen.insert(p.as_str()) {
                return Err(PlanError::Duplicate(p.clone()));
            }
        }
        for g in &separation {
            for s in &g.shifts {
                if !patterns.contains(s) {
                    return Err(PlanError::UnknownShift {
                        estimation: g.estimation.clone(),
                        pattern: s.clone(),
                    });
                }
            }
        }
        Ok(Plan {
            exposures_s,
            settle_s,
            dark,
            patterns,
            separation,
        })
    }

    /// What a capture of `kind` takes: a reference the plate under the 32
    /// estimation patterns and the 128 products, a material the 128
    /// products grouped for separation; each after the dark bracket.
    pub fn for_capture(
        kind: SessionKind,
        exposures_s: Vec<f64>,
        settle_s: f64,
    ) -> Result<Plan, PlanError> {
        let dark = PatternId::Black.to_string();
        let names = |ids: &[PatternId]| ids.iter().map(|p| p.to_string()).collect();
        match kind {
            SessionKind::Material => {
                let groups = patterns::estimation_patterns()
                    .into_iter()
                    .map(|e| SeparationGroup {
                        estimation: PatternId::Estimation(e).to_string(),
                        shifts: patterns::separation_group(e).map(|p| p.to_string()),
                    })
                    .collect();
                let lit = names(&patterns::material_sequence());
                Plan::new(exposures_s, settle_s, dark, lit, groups)
            }
            SessionKind::Reference => {
                let lit = names(&patterns::reference_sequence());
                Plan::new(exposures_s, settle_s, dark, lit, Vec::new())
            }
        }
    }

    /// Dark first, then the lit patterns.
    pub fn all_patterns(&self) -> impl Iterator<Item = &String> {
        std::iter::once(&self.dark).chain(&self.patterns)
    }

    pub fn pattern_count(&self) -> usize {
        1 + self.patterns.len()
    }

    pub fn frame_count(&self) -> usize {
        self.pattern_count() * self.exposures_s.len()
    }

    /// Every step, pattern-major (all exposures of a pattern are taken
    /// while it is on screen).
    pub fn steps(&self) -> Vec<Step> {
        self.all_patterns()
            .enumerate()
            .flat_map(|(pi, p)| {
                self.exposures_s
                    .iter()
                    .enumerate()
                    .map(move |(ei, &e)| Step {
                        pattern_index: pi,
                        pattern: p.clone(),
                        exposure_index: ei,
                        exposure_s: e,
                    })
            })
            .collect()
    }

    /// The steps whose frame `have(pattern, exposure_index)` says is not yet
    /// recorded, in plan order.
    pub fn missing(&self, have: impl Fn(&str, usize) -> bool) -> Vec<Step> {
        self.steps()
            .into_iter()
            .filter(|s| !have(&s.pattern, s.exposure_index))
            .collect()
    }

    /// Capture time the rig itself needs for `steps`: every exposure plus
    /// one settle per pattern change.
    pub fn nominal_seconds(&self, steps: &[Step]) -> f64 {
        let exposures: f64 = steps.iter().map(|s| s.exposure_s).sum();
        let changes = steps
            .iter()
            .enumerate()
            .filter(|(i, s)| *i == 0 || steps[i - 1].pattern_index != s.pattern_index)
            .count();
        exposures + changes as f64 * self.settle_s
    }

    /// The separation group a lit pattern belongs to.
    pub fn group_of(&self, pattern: &str) -> Option<&SeparationGroup> {
        self.separation
            .iter()
            .find(|g| g.shifts.iter().any(|s| s == pattern))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan() -> Plan {
        let patterns: Vec<String> = ["a0", "a1", "a2", "a3", "b0", "b1", "b2", "b3"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let group = |e: &str, p: &[String]| SeparationGroup {
            estimation: e.into(),
            shifts: [p[0].clone(), p[1].clone(), p[2].clone(), p[3].clone()],
        };
        let sep = vec![group("a", &patterns[0..4]), group("b", &patterns[4..8])];
        Plan::new(vec![0.5, 1.0, 2.0], 0.25, "black".into(), patterns, sep).unwrap()
    }

    #[test]
    fn steps_are_pattern_major_with_the_dark_bracket_first() {
        let p = plan();
        let steps = p.steps();
        assert_eq!(steps.len(), 27);
        assert_eq!(p.frame_count(), 27);
        assert_eq!(steps[0].pattern, "black");
        assert_eq!(steps[2].exposure_s, 2.0);
        assert_eq!(steps[3].pattern, "a0");
        assert_eq!(steps[3].exposure_index, 0);
        assert_eq!(steps[26].pattern, "b3");
    }

    #[test]
    fn nominal_time_is_exposures_plus_one_settle_per_pattern() {
        let p = plan();
        // 9 patterns x (0.5 + 1 + 2) s + 9 x 0.25 s.
        assert!((p.nominal_seconds(&p.steps()) - (9.0 * 3.5 + 9.0 * 0.25)).abs() < 1e-12);
    }

    #[test]
    fn missing_skips_recorded_frames_and_keeps_order() {
        let p = plan();
        let have = |pat: &str, e: usize| pat == "black" || (pat == "a0" && e < 2);
        let missing = p.missing(have);
        assert_eq!(missing.len(), 27 - 3 - 2);
        assert_eq!(
            (missing[0].pattern.as_str(), missing[0].exposure_index),
            ("a0", 2)
        );
        // Resuming mid-pattern costs a settle for that pattern again.
        assert!((p.nominal_seconds(&missing) - (2.0 + 7.0 * 3.5 + 8.0 * 0.25)).abs() < 1e-12);
    }

    #[test]
    fn malformed_plans_are_refused() {
        let e =
            Plan::new(vec![1.0], 0.0, "black".into(), vec!["black".into()], vec![]).unwrap_err();
        assert_eq!(e, PlanError::Duplicate("black".into()));
        let sep = vec![SeparationGroup {
            estimation: "a".into(),
            shifts: ["a0".into(), "a1".into(), "a2".into(), "zz".into()],
        }];
        let pats = vec!["a0".into(), "a1".into(), "a2".into(), "a3".into()];
        let e = Plan::new(vec![1.0], 0.0, "black".into(), pats, sep).unwrap_err();
        assert!(matches!(e, PlanError::UnknownShift { .. }));
        assert_eq!(group_count(&plan()), 2);
    }

    #[test]
    fn a_capture_plans_the_dark_bracket_then_its_kind_of_patterns() {
        let r = Plan::for_capture(SessionKind::Reference, vec![0.01, 0.1], 0.2).unwrap();
        assert_eq!(r.dark, "black");
        assert_eq!((r.pattern_count(), r.frame_count()), (161, 322));
        assert!(r.separation.is_empty());
        let m = Plan::for_capture(SessionKind::Material, vec![0.01], 0.2).unwrap();
        assert_eq!(m.pattern_count(), 129);
        assert_eq!(group_count(&m), 32);
        // Every group is four consecutive products of its estimation pattern.
        for g in &m.separation {
            let at = m.patterns.iter().position(|p| p == &g.shifts[0]).unwrap();
            assert_eq!(m.patterns[at..at + 4], g.shifts);
            assert!(g
                .shifts
                .iter()
                .all(|s| s.starts_with(&format!("{}+", g.estimation))));
        }
    }

    fn group_count(p: &Plan) -> usize {
        p.patterns
            .iter()
            .filter_map(|x| p.group_of(x))
            .map(|g| &g.estimation)
            .collect::<std::collections::HashSet<_>>()
            .len()
    }
}
