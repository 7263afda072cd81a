//! Pattern ids: the names of the projector patterns of the capture protocol
//! (`docs/patterns.md`), their structure and their one spelling. Sessions
//! on disk name frames by these ids; what each pattern looks like (values,
//! rasters) and the capture orderings are the `patterns` module's.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// The image axis a pattern varies along (x: columns, y: rows).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Axis {
    X,
    Y,
}

impl Axis {
    pub fn perpendicular(self) -> Axis {
        match self {
            Axis::X => Axis::Y,
            Axis::Y => Axis::X,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Axis::X => "x",
            Axis::Y => "y",
        }
    }
}

impl fmt::Display for Axis {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}
/// `0.5 + 0.5·sin(2π·cycles·u + phase)` along `axis`, constant across it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct EstimationPattern {
    pub axis: Axis,
    pub cycles: u32,
    pub phase_deg: u32,
}

/// A 50%-duty binary square wave (64 cycles across the region) along
/// `axis`, shifted by `shift_deg` degrees of its period.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct SeparationPattern {
    pub axis: Axis,
    pub shift_deg: u32,
}

/// What a pattern is, for indexes and session manifests.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PatternKind {
    Black,
    White,
    Estimation,
    Separation,
    Product,
}

/// One projector pattern, named by a stable id (see `docs/patterns.md`):
/// `black`, `white`, `est-x-c04-p045`, `sep-x-s090`,
/// `est-x-c04-p045+sep-y-s090`. Serialised as its id string.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PatternId {
    Black,
    White,
    Estimation(EstimationPattern),
    Separation(SeparationPattern),
    /// An estimation sinusoid times the separation square wave along the
    /// perpendicular axis (the only orientation the protocol uses, so the
    /// type cannot express another).
    Product {
        estimation: EstimationPattern,
        shift_deg: u32,
    },
}

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("invalid pattern id {id:?}: {reason}")]
pub struct PatternIdError {
    pub id: String,
    pub reason: String,
}

impl PatternId {
    pub fn kind(&self) -> PatternKind {
        match self {
            PatternId::Black => PatternKind::Black,
            PatternId::White => PatternKind::White,
            PatternId::Estimation(_) => PatternKind::Estimation,
            PatternId::Separation(_) => PatternKind::Separation,
            PatternId::Product { .. } => PatternKind::Product,
        }
    }

    /// The sinusoid this pattern carries, if any.
    pub fn estimation(&self) -> Option<EstimationPattern> {
        match *self {
            PatternId::Estimation(e) | PatternId::Product { estimation: e, .. } => Some(e),
            _ => None,
        }
    }

    /// The square wave this pattern carries, if any.
    pub fn separation(&self) -> Option<SeparationPattern> {
        match *self {
            PatternId::Separation(s) => Some(s),
            PatternId::Product {
                estimation,
                shift_deg,
            } => Some(SeparationPattern {
                axis: estimation.axis.perpendicular(),
                shift_deg,
            }),
            _ => None,
        }
    }
}

impl fmt::Display for EstimationPattern {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "est-{}-c{:02}-p{:03}",
            self.axis, self.cycles, self.phase_deg
        )
    }
}

impl fmt::Display for SeparationPattern {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "sep-{}-s{:03}", self.axis, self.shift_deg)
    }
}

impl fmt::Display for PatternId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PatternId::Black => f.write_str("black"),
            PatternId::White => f.write_str("white"),
            PatternId::Estimation(e) => e.fmt(f),
            PatternId::Separation(s) => s.fmt(f),
            PatternId::Product { estimation, .. } => {
                let sep = self.separation().ok_or(fmt::Error)?;
                write!(f, "{estimation}+{sep}")
            }
        }
    }
}

/// Splits `"<prefix><axis>-<letter><digits>..."` pieces; returns the number
/// after `letter` in `part`.
fn parse_number(part: &str, letter: char, id: &str) -> Result<u32, PatternIdError> {
    let digits = part.strip_prefix(letter).ok_or_else(|| PatternIdError {
        id: id.to_string(),
        reason: format!("expected `{letter}` followed by digits, found {part:?}"),
    })?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return Err(PatternIdError {
            id: id.to_string(),
            reason: format!("expected digits after `{letter}`, found {digits:?}"),
        });
    }
    digits.parse().map_err(|_| PatternIdError {
        id: id.to_string(),
        reason: format!("number {digits:?} is too large"),
    })
}

fn parse_axis(part: &str, id: &str) -> Result<Axis, PatternIdError> {
    match part {
        "x" => Ok(Axis::X),
        "y" => Ok(Axis::Y),
        _ => Err(PatternIdError {
            id: id.to_string(),
            reason: format!("axis must be `x` or `y`, found {part:?}"),
        }),
    }
}

fn parse_estimation(s: &str, id: &str) -> Result<EstimationPattern, PatternIdError> {
    let fields: Vec<&str> = s.split('-').collect();
    let [_, axis, cycles, phase] = fields[..] else {
        return Err(PatternIdError {
            id: id.to_string(),
            reason: "an estimation pattern reads est-<x|y>-c<cycles>-p<phase>".into(),
        });
    };
    let pattern = EstimationPattern {
        axis: parse_axis(axis, id)?,
        cycles: parse_number(cycles, 'c', id)?,
        phase_deg: parse_number(phase, 'p', id)?,
    };
    if pattern.cycles == 0 {
        return Err(PatternIdError {
            id: id.to_string(),
            reason: "cycles must be at least 1".into(),
        });
    }
    if pattern.phase_deg >= 360 {
        return Err(PatternIdError {
            id: id.to_string(),
            reason: format!("phase {} must be below 360 degrees", pattern.phase_deg),
        });
    }
    Ok(pattern)
}

fn parse_separation(s: &str, id: &str) -> Result<SeparationPattern, PatternIdError> {
    let fields: Vec<&str> = s.split('-').collect();
    let [_, axis, shift] = fields[..] else {
        return Err(PatternIdError {
            id: id.to_string(),
            reason: "a separation pattern reads sep-<x|y>-s<shift>".into(),
        });
    };
    let pattern = SeparationPattern {
        axis: parse_axis(axis, id)?,
        shift_deg: parse_number(shift, 's', id)?,
    };
    if pattern.shift_deg >= 360 {
        return Err(PatternIdError {
            id: id.to_string(),
            reason: format!("shift {} must be below 360 degrees", pattern.shift_deg),
        });
    }
    Ok(pattern)
}

impl FromStr for PatternId {
    type Err = PatternIdError;

    fn from_str(id: &str) -> Result<Self, Self::Err> {
        let err = |reason: String| PatternIdError {
            id: id.to_string(),
            reason,
        };
        let parsed = match id.split_once('+') {
            Some((est, sep)) => {
                if !est.starts_with("est-") || !sep.starts_with("sep-") {
                    return Err(err("a product reads est-...+sep-...".into()));
                }
                let estimation = parse_estimation(est, id)?;
                let separation = parse_separation(sep, id)?;
                if separation.axis == estimation.axis {
                    return Err(err(format!(
                        "the separation square wave must be perpendicular to the sinusoid (sep-{}-...)",
                        estimation.axis.perpendicular()
                    )));
                }
                PatternId::Product {
                    estimation,
                    shift_deg: separation.shift_deg,
                }
            }
            None if id == "black" => PatternId::Black,
            None if id == "white" => PatternId::White,
            None if id.starts_with("est-") => PatternId::Estimation(parse_estimation(id, id)?),
            None if id.starts_with("sep-") => PatternId::Separation(parse_separation(id, id)?),
            None => {
                return Err(err(
                    "expected black, white, est-..., sep-... or est-...+sep-...".into(),
                ))
            }
        };
        // One pattern, one spelling: ids name files and manifest entries.
        let canonical = parsed.to_string();
        if canonical != id {
            return Err(err(format!("not in canonical form (write {canonical:?})")));
        }
        Ok(parsed)
    }
}

impl Serialize for PatternId {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for PatternId {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let id = String::deserialize(deserializer)?;
        id.parse().map_err(serde::de::Error::custom)
    }
}
