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
    pub estimation: PatternId,
    pub shifts: [PatternId; 4],
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// Exposure bracket, seconds, shortest first: every exposure a pattern
    /// may take; exposure index k is entry k.
    pub exposures_s: Vec<f64>,
    /// The exposure indices each pattern takes, dark first
    /// ([`Plan::all_patterns`] order), increasing: the whole bracket for
    /// each (the fixed bracket) unless [`Plan::with_brackets`] chose.
    pub brackets: Vec<Vec<usize>>,
    /// Wait after each pattern change, seconds.
    pub settle_s: f64,
    /// The all-black pattern captured first (the dark bracket).
    pub dark: PatternId,
    /// The lit patterns, in capture order, after the dark one.
    pub patterns: Vec<PatternId>,
    /// How the lit patterns group for separation (material scans only).
    pub separation: Vec<SeparationGroup>,
}

/// How a capture's patterns get their exposures.
#[derive(Clone, Debug, PartialEq)]
pub enum Bracketing {
    /// Every pattern at every exposure of the bracket (the paper's).
    Fixed,
    /// Each lit pattern metered with one frame at the bracket's shortest
    /// exposure, then given the subset of the bracket (the candidate
    /// ladder) that reaches the target in the least time
    /// ([`crate::exposure_plan::choose`]); chosen before the session is
    /// created, so it is recorded before the first frame.
    Adaptive(crate::exposure_plan::SnrTarget),
    /// The per-pattern exposures a session recorded, in
    /// [`Plan::all_patterns`] order (a resume of an adaptive capture).
    Recorded(Vec<Vec<usize>>),
}

impl Bracketing {
    /// How the session records it: a recorded plan was an adaptive one.
    pub fn mode(&self) -> crate::session::BracketMode {
        match self {
            Bracketing::Fixed => crate::session::BracketMode::Fixed,
            Bracketing::Adaptive(_) | Bracketing::Recorded(_) => {
                crate::session::BracketMode::Adaptive
            }
        }
    }
}

/// One frame to take.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Step {
    /// Index into [`Plan::all_patterns`] (0 is the dark bracket).
    pub pattern_index: usize,
    pub pattern: PatternId,
    pub exposure_index: usize,
    pub exposure_s: f64,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PlanError {
    #[error("separation group for {estimation} names pattern {pattern}, which the plan does not capture")]
    UnknownShift {
        estimation: PatternId,
        pattern: PatternId,
    },
    #[error("pattern {0} appears twice in the plan")]
    Duplicate(PatternId),
    #[error(transparent)]
    NotAPattern(#[from] patterns::PatternIdError),
    #[error("a plan needs at least one exposure")]
    NoExposure,
    #[error("the exposures of pattern {pattern}, {exposures:?}, {why}")]
    Bracket {
        pattern: String,
        exposures: Vec<usize>,
        why: String,
    },
    #[error("{got} exposure lists for the {expected} patterns of the plan")]
    BracketCount { expected: usize, got: usize },
    #[error("the recorded pattern list is not this plan's patterns in another order: {why}")]
    NotAReordering { why: String },
}

impl Plan {
    pub fn new(
        exposures_s: Vec<f64>,
        settle_s: f64,
        dark: PatternId,
        patterns: Vec<PatternId>,
        separation: Vec<SeparationGroup>,
    ) -> Result<Plan, PlanError> {
        if exposures_s.is_empty() {
            return Err(PlanError::NoExposure);
        }
        let mut seen = std::collections::HashSet::new();
        for p in std::iter::once(&dark).chain(&patterns) {
            if !seen.insert(p) {
                return Err(PlanError::Duplicate(*p));
            }
        }
        for g in &separation {
            for s in &g.shifts {
                if !patterns.contains(s) {
                    return Err(PlanError::UnknownShift {
                        estimation: g.estimation,
                        pattern: *s,
                    });
                }
            }
        }
        let whole: Vec<usize> = (0..exposures_s.len()).collect();
        Ok(Plan {
            brackets: vec![whole; 1 + patterns.len()],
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
        let dark = PatternId::Black;
        match kind {
            SessionKind::Material => {
                let groups = patterns::estimation_patterns()
                    .into_iter()
                    .map(|e| SeparationGroup {
                        estimation: PatternId::Estimation(e),
                        shifts: patterns::separation_group(e),
                    })
                    .collect();
                let lit = patterns::material_sequence();
                Plan::new(exposures_s, settle_s, dark, lit, groups)
            }
            SessionKind::Reference => {
                let lit = patterns::reference_sequence();
                Plan::new(exposures_s, settle_s, dark, lit, Vec::new())
            }
        }
    }

    /// This plan with the lit patterns `last` names moved to the end, each
    /// part keeping its order: a material scan takes the held-out check's
    /// separation groups last, so the fit without them can run while they
    /// are captured (`engine::overlap`).
    pub fn taking_last(self, last: &[PatternId]) -> Plan {
        let (late, early): (Vec<usize>, Vec<usize>) =
            (0..self.patterns.len()).partition(|&i| last.contains(&self.patterns[i]));
        let order: Vec<usize> = early.into_iter().chain(late).collect();
        self.reordered(&order)
    }

    /// This plan in the order a session recorded (its `plan`: the dark
    /// pattern, then the lit ones), which must hold exactly this plan's
    /// patterns: a resume captures in the order its session began with,
    /// whichever order this version would choose.
    pub fn in_recorded_order(self, names: &[String]) -> Result<Plan, PlanError> {
        let refuse = |why: String| PlanError::NotAReordering { why };
        if names.len() != self.pattern_count() {
            return Err(refuse(format!(
                "{} patterns recorded, {} planned",
                names.len(),
                self.pattern_count()
            )));
        }
        if names[0] != self.dark.to_string() {
            return Err(refuse(format!(
                "it starts with {}, not the dark pattern {}",
                names[0], self.dark
            )));
        }
        let position: std::collections::HashMap<String, usize> = self
            .patterns
            .iter()
            .enumerate()
            .map(|(i, p)| (p.to_string(), i))
            .collect();
        let mut order = Vec::with_capacity(self.patterns.len());
        for name in &names[1..] {
            match position.get(name) {
                Some(&i) if !order.contains(&i) => order.push(i),
                Some(_) => return Err(refuse(format!("{name} is recorded twice"))),
                None => return Err(refuse(format!("{name} is not a pattern of this plan"))),
            }
        }
        Ok(self.reordered(&order))
    }

    /// The lit patterns (and their brackets) in the order of `order`, a
    /// permutation of their indices.
    fn reordered(mut self, order: &[usize]) -> Plan {
        self.patterns = order.iter().map(|&i| self.patterns[i]).collect();
        let lit = self.brackets.split_off(1);
        self.brackets.extend(order.iter().map(|&i| lit[i].clone()));
        self
    }

    /// This plan with each pattern (dark first) taking the exposure
    /// indices `brackets` names: increasing, inside the bracket, and the
    /// dark pattern's covering every lit pattern's (each merge subtracts
    /// the dark frame of the same exposure).
    pub fn with_brackets(mut self, brackets: Vec<Vec<usize>>) -> Result<Plan, PlanError> {
        if brackets.len() != self.pattern_count() {
            return Err(PlanError::BracketCount {
                expected: self.pattern_count(),
                got: brackets.len(),
            });
        }
        let n = self.exposures_s.len();
        for (pattern, b) in self.all_patterns().zip(&brackets) {
            let bad = |why: &str| PlanError::Bracket {
                pattern: pattern.to_string(),
                exposures: b.clone(),
                why: why.into(),
            };
            if b.is_empty() || !b.windows(2).all(|w| w[0] < w[1]) || b.iter().any(|&k| k >= n) {
                return Err(bad(&format!(
                    "must be increasing indices into the {n} exposures, at least one"
                )));
            }
            if b.iter().any(|k| !brackets[0].contains(k)) {
                return Err(bad("include one the dark pattern does not take"));
            }
        }
        self.brackets = brackets;
        Ok(self)
    }

    /// This plan with the exposures a session recorded (`plan_exposures`,
    /// one list per entry of its pattern list `names`); unchanged where it
    /// recorded none (the fixed bracket).
    pub fn with_recorded(
        self,
        names: &[String],
        recorded: Option<&Vec<Vec<usize>>>,
    ) -> Result<Plan, PlanError> {
        let Some(lists) = recorded else {
            return Ok(self);
        };
        let brackets = self
            .all_patterns()
            .map(|p| {
                let name = p.to_string();
                names
                    .iter()
                    .position(|n| *n == name)
                    .and_then(|i| lists.get(i).cloned())
                    .unwrap_or_default()
            })
            .collect();
        self.with_brackets(brackets)
    }

    /// The per-pattern exposures as a session records them
    /// (`plan_exposures`): `None` for the fixed bracket.
    pub fn recorded_brackets(&self) -> Option<Vec<Vec<usize>>> {
        let whole: Vec<usize> = (0..self.exposures_s.len()).collect();
        (!self.brackets.iter().all(|b| *b == whole)).then(|| self.brackets.clone())
    }

    /// The exposure indices `pattern` takes (none for a pattern the plan
    /// does not hold).
    pub fn bracket_of(&self, pattern: &PatternId) -> &[usize] {
        self.all_patterns()
            .position(|p| p == pattern)
            .and_then(|i| self.brackets.get(i))
            .map_or(&[], Vec::as_slice)
    }

    /// Most exposures any pattern takes.
    pub fn longest_bracket(&self) -> usize {
        self.brackets.iter().map(Vec::len).max().unwrap_or(0)
    }

    /// Dark first, then the lit patterns.
    pub fn all_patterns(&self) -> impl Iterator<Item = &PatternId> {
        std::iter::once(&self.dark).chain(&self.patterns)
    }

    pub fn pattern_count(&self) -> usize {
        1 + self.patterns.len()
    }

    pub fn frame_count(&self) -> usize {
        self.brackets.iter().map(Vec::len).sum()
    }

    /// Every step, pattern-major (all exposures of a pattern are taken
    /// while it is on screen).
    pub fn steps(&self) -> Vec<Step> {
        self.all_patterns()
            .zip(&self.brackets)
            .enumerate()
            .flat_map(|(pi, (p, bracket))| {
                bracket.iter().map(move |&ei| Step {
                    pattern_index: pi,
                    pattern: *p,
                    exposure_index: ei,
                    exposure_s: self.exposures_s[ei],
                })
            })
            .collect()
    }

    /// The steps whose frame `have(pattern, exposure_index)` says is not yet
    /// recorded, in plan order.
    pub fn missing(&self, have: impl Fn(&PatternId, usize) -> bool) -> Vec<Step> {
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
    pub fn group_of(&self, pattern: &PatternId) -> Option<&SeparationGroup> {
        self.separation
            .iter()
            .find(|g| g.shifts.iter().any(|s| s == pattern))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::patterns::{Axis, EstimationPattern};

    fn estimation(cycles: u32) -> EstimationPattern {
        EstimationPattern {
            axis: Axis::X,
            cycles,
            phase_deg: 0,
        }
    }

    /// Two separation groups of four products, three exposures.
    fn plan() -> Plan {
        let (a, b) = (estimation(4), estimation(8));
        let group = |e| SeparationGroup {
            estimation: PatternId::Estimation(e),
            shifts: patterns::separation_group(e),
        };
        let lit = [a, b]
            .into_iter()
            .flat_map(patterns::separation_group)
            .collect();
        Plan::new(
            vec![0.5, 1.0, 2.0],
            0.25,
            PatternId::Black,
            lit,
            vec![group(a), group(b)],
        )
        .unwrap()
    }

    #[test]
    fn steps_are_pattern_major_with_the_dark_bracket_first() {
        let p = plan();
        let steps = p.steps();
        assert_eq!(steps.len(), 27);
        assert_eq!(p.frame_count(), 27);
        assert_eq!(steps[0].pattern, PatternId::Black);
        assert_eq!(steps[2].exposure_s, 2.0);
        assert_eq!(steps[3].pattern.to_string(), "est-x-c04-p000+sep-y-s000");
        assert_eq!(steps[3].exposure_index, 0);
        assert_eq!(steps[26].pattern.to_string(), "est-x-c08-p000+sep-y-s270");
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
        let first = p.patterns[0];
        let have = |pat: &PatternId, e: usize| *pat == PatternId::Black || (*pat == first && e < 2);
        let missing = p.missing(have);
        assert_eq!(missing.len(), 27 - 3 - 2);
        assert_eq!((missing[0].pattern, missing[0].exposure_index), (first, 2));
        // Resuming mid-pattern costs a settle for that pattern again.
        assert!((p.nominal_seconds(&missing) - (2.0 + 7.0 * 3.5 + 8.0 * 0.25)).abs() < 1e-12);
    }

    #[test]
    fn malformed_plans_are_refused() {
        let black = PatternId::Black;
        let e = Plan::new(vec![1.0], 0.0, black, vec![black], vec![]).unwrap_err();
        assert_eq!(e, PlanError::Duplicate(black));
        let a = estimation(4);
        let mut shifts = patterns::separation_group(a);
        let lit = shifts.to_vec();
        shifts[3] = PatternId::White;
        let sep = vec![SeparationGroup {
            estimation: PatternId::Estimation(a),
            shifts,
        }];
        let e = Plan::new(vec![1.0], 0.0, black, lit, sep).unwrap_err();
        assert!(matches!(
            e,
            PlanError::UnknownShift {
                pattern: PatternId::White,
                ..
            }
        ));
        assert_eq!(group_count(&plan()), 2);
    }

    #[test]
    fn a_capture_plans_the_dark_bracket_then_its_kind_of_patterns() {
        let r = Plan::for_capture(SessionKind::Reference, vec![0.01, 0.1], 0.2).unwrap();
        assert_eq!(r.dark, PatternId::Black);
        assert_eq!((r.pattern_count(), r.frame_count()), (161, 322));
        assert!(r.separation.is_empty());
        let m = Plan::for_capture(SessionKind::Material, vec![0.01], 0.2).unwrap();
        assert_eq!(m.pattern_count(), 129);
        assert_eq!(group_count(&m), 32);
        // Every group is four consecutive products of its estimation pattern.
        for g in &m.separation {
            let at = m.patterns.iter().position(|p| p == &g.shifts[0]).unwrap();
            assert_eq!(m.patterns[at..at + 4], g.shifts);
            let estimation = g.estimation.estimation();
            assert!(g.shifts.iter().all(|s| s.estimation() == estimation));
        }
    }

    #[test]
    fn per_pattern_brackets_take_only_their_exposures() {
        let p = plan();
        let mut b = vec![vec![0, 1, 2]; p.pattern_count()];
        b[1] = vec![2];
        b[2] = vec![0, 1];
        let q = p.clone().with_brackets(b.clone()).unwrap();
        let steps = q.steps();
        assert_eq!(q.frame_count(), 27 - 2 - 1);
        assert_eq!(steps.len(), q.frame_count());
        assert_eq!(
            (steps[3].pattern, steps[3].exposure_index),
            (p.patterns[0], 2)
        );
        assert_eq!(steps[3].exposure_s, 2.0);
        assert_eq!(q.bracket_of(&p.patterns[1]), &[0, 1]);
        assert_eq!(q.recorded_brackets(), Some(b.clone()));
        assert_eq!(p.recorded_brackets(), None);
        // The dark pattern covers what the others take.
        b[0] = vec![0, 1];
        let e = p.clone().with_brackets(b.clone()).unwrap_err();
        assert!(e.to_string().contains("dark"), "{e}");
        b[0] = vec![0, 1, 2];
        b[3] = vec![1, 0];
        assert!(p.clone().with_brackets(b).is_err());
        assert!(matches!(
            p.with_brackets(vec![vec![0]]),
            Err(PlanError::BracketCount { got: 1, .. })
        ));
    }

    #[test]
    fn patterns_move_last_and_a_recorded_order_comes_back() {
        let p = plan();
        let mut b = vec![vec![0, 1, 2]; p.pattern_count()];
        b[1] = vec![2];
        let p = p.with_brackets(b).unwrap();
        let second_group = p.separation[1].shifts;
        let first_group = p.separation[0].shifts;
        let q = p.clone().taking_last(&first_group);
        assert_eq!(q.patterns[..4], second_group);
        assert_eq!(q.patterns[4..], first_group);
        // Each pattern keeps its own exposures.
        assert_eq!(q.bracket_of(&first_group[0]), &[2]);
        assert_eq!(q.brackets[5], vec![2]);
        assert_eq!(q.dark, PatternId::Black);
        assert_eq!(q.frame_count(), p.frame_count());

        let names: Vec<String> = q.all_patterns().map(PatternId::to_string).collect();
        let back = p.clone().in_recorded_order(&names).unwrap();
        assert_eq!(back, q);
        let original: Vec<String> = p.all_patterns().map(PatternId::to_string).collect();
        assert_eq!(q.clone().in_recorded_order(&original).unwrap(), p);

        let mut twice = names.clone();
        twice[2] = twice[1].clone();
        let e = p.clone().in_recorded_order(&twice).unwrap_err();
        assert!(e.to_string().contains("recorded twice"), "{e}");
        let mut foreign = names.clone();
        foreign[3] = "white".into();
        let e = p.clone().in_recorded_order(&foreign).unwrap_err();
        assert!(e.to_string().contains("white is not a pattern"), "{e}");
        let e = p.clone().in_recorded_order(&names[1..]).unwrap_err();
        assert!(
            e.to_string().contains("8 patterns recorded, 9 planned"),
            "{e}"
        );
        let mut dark_later = names.clone();
        dark_later.swap(0, 1);
        assert!(p.in_recorded_order(&dark_later).is_err());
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
