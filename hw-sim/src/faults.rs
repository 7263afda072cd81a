//! Fault injection: what can go wrong between the sensor and the host.
//!
//! Faults are chosen by trigger number `n`: the 0-based count of capture
//! requests since the plan was installed (`Rig::set_faults` restarts it).
//! Random selections draw from the plan's own seed and `n`, so a plan
//! replays identically.

use crate::raster::splitmix;
use serde::{Deserialize, Serialize};

/// A set of trigger numbers.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FrameSelect {
    /// These trigger numbers.
    #[serde(default)]
    pub triggers: Vec<u64>,
    /// Every `k`-th trigger (`n % k == k - 1`), if set.
    #[serde(default)]
    pub every: Option<u64>,
    /// Each trigger independently with this probability.
    #[serde(default)]
    pub probability: f64,
}

impl FrameSelect {
    pub fn none() -> Self {
        FrameSelect::default()
    }

    pub fn at(triggers: impl IntoIterator<Item = u64>) -> Self {
        FrameSelect {
            triggers: triggers.into_iter().collect(),
            ..Default::default()
        }
    }

    fn contains(&self, n: u64, seed: u64, salt: u64) -> bool {
        if self.triggers.contains(&n) {
            return true;
        }
        if let Some(k) = self.every {
            if k > 0 && n % k == k - 1 {
                return true;
            }
        }
        if self.probability > 0.0 {
            let u = splitmix(seed ^ splitmix(n ^ salt)) >> 11;
            return (u as f64) / ((1u64 << 53) as f64) < self.probability;
        }
        false
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FaultPlan {
    pub seed: u64,
    /// The camera drops off the bus at trigger `N`: triggers `0..N` are
    /// served, the rest fail until `Rig::reconnect`.
    #[serde(default)]
    pub disconnect_after: Option<u64>,
    /// How long the host takes to notice a lost camera.
    pub disconnect_detect_s: f64,
    /// Buffers delivered incomplete (missing packets): zero-filled rows.
    #[serde(default)]
    pub corrupt: FrameSelect,
    /// Buffers that never arrive: the caller's timeout expires.
    #[serde(default)]
    pub missing: FrameSelect,
    /// Buffers that arrive `slow_delay_s` late (a timeout if that is past
    /// the caller's timeout).
    #[serde(default)]
    pub slow: FrameSelect,
    pub slow_delay_s: f64,
}

impl Default for FaultPlan {
    fn default() -> Self {
        FaultPlan {
            seed: 0,
            disconnect_after: None,
            disconnect_detect_s: 1.0,
            corrupt: FrameSelect::none(),
            missing: FrameSelect::none(),
            slow: FrameSelect::none(),
            slow_delay_s: 0.5,
        }
    }
}

/// What happens to one trigger.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Fate {
    pub disconnect: bool,
    pub corrupt: bool,
    pub missing: bool,
    pub extra_delay_s: f64,
}

impl FaultPlan {
    pub fn none() -> Self {
        FaultPlan::default()
    }

    pub(crate) fn validate(&self) -> Result<(), String> {
        for (name, p) in [
            ("faults.corrupt.probability", self.corrupt.probability),
            ("faults.missing.probability", self.missing.probability),
            ("faults.slow.probability", self.slow.probability),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(format!("{name} = {p} must be in [0, 1]"));
            }
        }
        for (name, v) in [
            ("faults.disconnect_detect_s", self.disconnect_detect_s),
            ("faults.slow_delay_s", self.slow_delay_s),
        ] {
            if !(v.is_finite() && (0.0..=3600.0).contains(&v)) {
                return Err(format!("{name} = {v} must be in [0, 3600] seconds"));
            }
        }
        Ok(())
    }

    pub(crate) fn fate(&self, n: u64) -> Fate {
        Fate {
            disconnect: self.disconnect_after.is_some_and(|k| n >= k),
            corrupt: self.corrupt.contains(n, self.seed, 0xC0),
            missing: self.missing.contains(n, self.seed, 0x15),
            extra_delay_s: if self.slow.contains(n, self.seed, 0x51) {
                self.slow_delay_s
            } else {
                0.0
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn selections() {
        let s = FrameSelect {
            triggers: vec![2],
            every: Some(5),
            probability: 0.0,
        };
        let hits: Vec<u64> = (0..15).filter(|&n| s.contains(n, 1, 0)).collect();
        assert_eq!(hits, vec![2, 4, 9, 14]);
    }

    #[test]
    fn probability_is_roughly_honoured_and_replays() {
        let s = FrameSelect {
            probability: 0.1,
            ..Default::default()
        };
        let hits: Vec<u64> = (0..10_000).filter(|&n| s.contains(n, 7, 3)).collect();
        assert!((800..1200).contains(&hits.len()), "{}", hits.len());
        let again: Vec<u64> = (0..10_000).filter(|&n| s.contains(n, 7, 3)).collect();
        assert_eq!(hits, again);
    }

    #[test]
    fn disconnect_is_sticky_from_n() {
        let p = FaultPlan {
            disconnect_after: Some(3),
            ..FaultPlan::none()
        };
        let d: Vec<bool> = (0..6).map(|n| p.fate(n).disconnect).collect();
        assert_eq!(d, vec![false, false, false, true, true, true]);
    }
}
