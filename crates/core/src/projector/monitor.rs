//! Which monitor is the projector: the choice an operator writes in the
//! config or on the command line, and picking it from the monitor list.
//! Pure: the list comes from the display backend.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use super::ProjectorError;

/// How the projector's monitor is named.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum MonitorChoice {
    /// The primary monitor ("primary").
    Primary,
    /// The only monitor that is not the primary one ("non-primary"): the
    /// usual lab setup of a desk monitor plus a projector.
    #[default]
    NonPrimary,
    /// Position in the backend's monitor list, from 0 ("1").
    Index(usize),
    /// Output name as the display server reports it ("DUMMY1", "HDMI-1").
    Name(String),
}

impl FromStr for MonitorChoice {
    type Err = ProjectorError;

    /// "primary", "non-primary" (also "secondary" or empty), a decimal
    /// index, or an output name; "name:X" forces X to be read as a name even
    /// if it looks like one of the others.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim();
        if let Some(name) = s.strip_prefix("name:") {
            return Ok(MonitorChoice::Name(name.to_owned()));
        }
        match s.to_ascii_lowercase().as_str() {
            "primary" => Ok(MonitorChoice::Primary),
            // Empty is the config file's "not set": the default.
            "" | "non-primary" | "nonprimary" | "secondary" => Ok(MonitorChoice::NonPrimary),
            lower if lower.bytes().all(|b| b.is_ascii_digit()) => lower
                .parse()
                .map(MonitorChoice::Index)
                .map_err(|_| ProjectorError::NoSuchMonitor {
                    wanted: s.to_owned(),
                    available: "(monitor index out of range)".into(),
                }),
            _ => Ok(MonitorChoice::Name(s.to_owned())),
        }
    }
}

impl fmt::Display for MonitorChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            MonitorChoice::Primary => f.write_str("primary"),
            MonitorChoice::NonPrimary => f.write_str("non-primary"),
            MonitorChoice::Index(i) => write!(f, "{i}"),
            MonitorChoice::Name(n) => {
                // Round-trips through FromStr even for names like "primary".
                if n.parse::<MonitorChoice>().ok().as_ref() == Some(self) {
                    f.write_str(n)
                } else {
                    write!(f, "name:{n}")
                }
            }
        }
    }
}

impl TryFrom<String> for MonitorChoice {
    type Error = ProjectorError;
    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

impl From<MonitorChoice> for String {
    fn from(c: MonitorChoice) -> String {
        c.to_string()
    }
}

/// One monitor as the display backend lists it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct MonitorDesc {
    /// Position in the backend's list.
    pub index: usize,
    pub name: String,
    /// Native mode, physical pixels.
    pub width: u32,
    pub height: u32,
    /// Top-left corner on the desktop, physical pixels.
    pub x: i32,
    pub y: i32,
    pub primary: bool,
    pub refresh_millihertz: Option<u32>,
}

impl fmt::Display for MonitorDesc {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}: {} {}x{}+{}+{}",
            self.index, self.name, self.width, self.height, self.x, self.y
        )?;
        if let Some(mhz) = self.refresh_millihertz {
            write!(f, " {:.2} Hz", f64::from(mhz) / 1000.0)?;
        }
        if self.primary {
            f.write_str(" (primary)")?;
        }
        Ok(())
    }
}

/// "0: DUMMY0 1920x1080+0+0 (primary), 1: ..." for error messages.
pub fn describe_monitors(monitors: &[MonitorDesc]) -> String {
    if monitors.is_empty() {
        return "none".into();
    }
    monitors
        .iter()
        .map(|m| m.to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

/// The monitor `choice` names in `monitors`. A name matches exactly, or
/// else ignoring ASCII case if that is unambiguous.
pub fn select_monitor<'a>(
    monitors: &'a [MonitorDesc],
    choice: &MonitorChoice,
) -> Result<&'a MonitorDesc, ProjectorError> {
    let none = |why: &str| ProjectorError::NoSuchMonitor {
        wanted: format!("{choice}{why}"),
        available: describe_monitors(monitors),
    };
    match choice {
        MonitorChoice::Primary => monitors
            .iter()
            .find(|m| m.primary)
            .ok_or_else(|| none(" (no monitor is marked primary)")),
        MonitorChoice::NonPrimary => {
            let others: Vec<_> = monitors.iter().filter(|m| !m.primary).collect();
            if !monitors.iter().any(|m| m.primary) && monitors.len() > 1 {
                return Err(none(
                    " (no monitor is marked primary, so \"the other one\" is undefined; name it)",
                ));
            }
            match others.as_slice() {
                [one] => Ok(one),
                [] => Err(none(" (only the primary monitor is connected)")),
                _ => Err(none(
                    " (several monitors are not primary; choose one by name or index)",
                )),
            }
        }
        MonitorChoice::Index(i) => monitors
            .iter()
            .find(|m| m.index == *i)
            .ok_or_else(|| none("")),
        MonitorChoice::Name(name) => {
            if let Some(m) = monitors.iter().find(|m| m.name == *name) {
                return Ok(m);
            }
            let folded: Vec<_> = monitors
                .iter()
                .filter(|m| m.name.eq_ignore_ascii_case(name))
                .collect();
            match folded.as_slice() {
                [one] => Ok(one),
                [] => Err(none("")),
                _ => Err(none(" (matches several monitors when case is ignored)")),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mon(index: usize, name: &str, w: u32, h: u32, x: i32, primary: bool) -> MonitorDesc {
        MonitorDesc {
            index,
            name: name.into(),
            width: w,
            height: h,
            x,
            y: 0,
            primary,
            refresh_millihertz: Some(60_000),
        }
    }

    /// The list winit gives on the two-output Xorg dummy server.
    fn lab() -> Vec<MonitorDesc> {
        vec![
            mon(0, "DUMMY0", 1920, 1080, 0, true),
            mon(1, "DUMMY1", 1280, 800, 1920, false),
        ]
    }

    #[test]
    fn parses_every_form() {
        assert_eq!(
            "primary".parse::<MonitorChoice>().unwrap(),
            MonitorChoice::Primary
        );
        assert_eq!(
            "Non-Primary".parse::<MonitorChoice>().unwrap(),
            MonitorChoice::NonPrimary
        );
        assert_eq!(
            "secondary".parse::<MonitorChoice>().unwrap(),
            MonitorChoice::NonPrimary
        );
        assert_eq!(
            " 1 ".parse::<MonitorChoice>().unwrap(),
            MonitorChoice::Index(1)
        );
        assert_eq!(
            "HDMI-1".parse::<MonitorChoice>().unwrap(),
            MonitorChoice::Name("HDMI-1".into())
        );
        assert_eq!(
            "name:primary".parse::<MonitorChoice>().unwrap(),
            MonitorChoice::Name("primary".into())
        );
        assert_eq!(
            "".parse::<MonitorChoice>().unwrap(),
            MonitorChoice::NonPrimary
        );
        assert!("99999999999999999999999".parse::<MonitorChoice>().is_err());
    }

    #[test]
    fn display_round_trips_through_parse_and_serde() {
        for c in [
            MonitorChoice::Primary,
            MonitorChoice::NonPrimary,
            MonitorChoice::Index(3),
            MonitorChoice::Name("DP-2".into()),
            MonitorChoice::Name("primary".into()),
            MonitorChoice::Name("7".into()),
        ] {
            assert_eq!(c.to_string().parse::<MonitorChoice>().unwrap(), c, "{c}");
            let json = serde_json::to_string(&c).unwrap();
            assert_eq!(
                serde_json::from_str::<MonitorChoice>(&json).unwrap(),
                c,
                "{json}"
            );
        }
    }

    #[test]
    fn selects_by_name_index_and_role() {
        let l = lab();
        assert_eq!(
            select_monitor(&l, &MonitorChoice::Name("DUMMY1".into()))
                .unwrap()
                .index,
            1
        );
        assert_eq!(
            select_monitor(&l, &MonitorChoice::Name("dummy0".into()))
                .unwrap()
                .index,
            0
        );
        assert_eq!(
            select_monitor(&l, &MonitorChoice::Index(1)).unwrap().name,
            "DUMMY1"
        );
        assert_eq!(
            select_monitor(&l, &MonitorChoice::Primary).unwrap().name,
            "DUMMY0"
        );
        assert_eq!(
            select_monitor(&l, &MonitorChoice::NonPrimary).unwrap().name,
            "DUMMY1"
        );
    }

    #[test]
    fn refusals_list_the_monitors() {
        let l = lab();
        let err = select_monitor(&l, &MonitorChoice::Name("HDMI-1".into()))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("HDMI-1")
                && err.contains("DUMMY0 1920x1080+0+0")
                && err.contains("1: DUMMY1 1280x800+1920+0"),
            "{err}"
        );
        assert!(select_monitor(&l, &MonitorChoice::Index(2)).is_err());

        let single = vec![mon(0, "screen", 1280, 800, 0, true)];
        let err = select_monitor(&single, &MonitorChoice::NonPrimary)
            .unwrap_err()
            .to_string();
        assert!(err.contains("only the primary"), "{err}");

        let three = vec![
            mon(0, "A", 1, 1, 0, true),
            mon(1, "B", 1, 1, 1, false),
            mon(2, "C", 1, 1, 2, false),
        ];
        let err = select_monitor(&three, &MonitorChoice::NonPrimary)
            .unwrap_err()
            .to_string();
        assert!(err.contains("several"), "{err}");

        let unmarked = vec![mon(0, "A", 1, 1, 0, false), mon(1, "B", 1, 1, 1, false)];
        assert!(select_monitor(&unmarked, &MonitorChoice::NonPrimary).is_err());
        assert!(select_monitor(&unmarked, &MonitorChoice::Primary).is_err());

        let clash = vec![
            mon(0, "hdmi", 1, 1, 0, true),
            mon(1, "HDMI", 1, 1, 1, false),
        ];
        assert_eq!(
            select_monitor(&clash, &MonitorChoice::Name("HDMI".into()))
                .unwrap()
                .index,
            1
        );
        assert!(select_monitor(&clash, &MonitorChoice::Name("Hdmi".into())).is_err());
    }
}
