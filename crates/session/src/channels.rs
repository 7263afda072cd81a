//! Channel names of HDR and separated images, and the checks that make a
//! file built by another tool safe to process: required channels present,
//! flags really 0 or 1, and no NaN or infinity where a pixel claims to be
//! valid.
//!
//! HDR image (`hdr/<pattern>.exr`):
//! - radiance: `Y` (mono) or `R`, `G`, `B` (colour); linear, per second at
//!   unit gain, dark subtracted. Required.
//! - `valid` (or per colour `valid.Y`, `valid.R`, ...): 1 where the
//!   radiance is usable, 0 where not (no usable exposure, saturated even at
//!   the shortest one). Optional; absent means every pixel is valid.
//! - `count` (or `count.Y`, ...): number of exposures merged into the pixel
//!   (0..=bracket length), optional.
//! - anything else (e.g. `variance.Y`, `saturated`) is kept and not checked.
//!
//! Separated image (`separated/<estimation pattern>.exr`):
//! - `global.Y` or `global.R`, `global.G`, `global.B`: the subsurface
//!   (global) component, required.
//! - `direct.Y` / `direct.R,G,B`: optional.
//! - `valid` / `valid.Y` ...: as above, optional (`valid.Y` covers both
//!   `global.Y` and `direct.Y`).

use super::error::{Result, SessionError};
use super::exr_io::Planes;
use scatterscan_types::image::Plane;
use std::path::Path;

pub const VALID: &str = "valid";
pub const COUNT: &str = "count";
pub const MONO: [&str; 1] = ["Y"];
pub const RGB: [&str; 3] = ["R", "G", "B"];

/// A view of planes being written or read: names and planes, any order.
pub(crate) trait PlaneSet {
    fn plane(&self, name: &str) -> Option<&Plane<f32>>;
    fn plane_names(&self) -> Vec<&str>;
    fn has(&self, name: &str) -> bool {
        self.plane(name).is_some()
    }
}

impl PlaneSet for Planes {
    fn plane(&self, name: &str) -> Option<&Plane<f32>> {
        self.get(name)
    }
    fn plane_names(&self) -> Vec<&str> {
        self.names().collect()
    }
}

impl PlaneSet for [(&str, &Plane<f32>)] {
    fn plane(&self, name: &str) -> Option<&Plane<f32>> {
        self.iter().find(|(n, _)| *n == name).map(|(_, p)| *p)
    }
    fn plane_names(&self) -> Vec<&str> {
        self.iter().map(|(n, _)| *n).collect()
    }
}

/// `base` itself or `base.<colour>`: a flag given once for all colours or
/// per colour.
fn is_flag(name: &str, base: &str) -> bool {
    name == base
        || name
            .strip_prefix(base)
            .is_some_and(|rest| rest.starts_with('.'))
}

fn channel_err(path: &Path, channel: &str, problem: String) -> SessionError {
    SessionError::Channel {
        path: path.to_path_buf(),
        channel: channel.to_string(),
        problem,
    }
}

/// The colour channels present under `prefix` (`""` or `"global."`): mono
/// or RGB; an error names what is missing.
fn colour_channels(
    path: &Path,
    set: &(impl PlaneSet + ?Sized),
    prefix: &str,
    required: bool,
) -> Result<Vec<String>> {
    let mono: Vec<String> = MONO.iter().map(|c| format!("{prefix}{c}")).collect();
    let rgb: Vec<String> = RGB.iter().map(|c| format!("{prefix}{c}")).collect();
    let mut found = Vec::new();
    if set.has(&mono[0]) {
        found.push(mono[0].clone());
    }
    let rgb_present = rgb.iter().filter(|c| set.has(c)).count();
    if rgb_present == 3 {
        found.extend(rgb.iter().cloned());
    } else if rgb_present > 0 {
        let missing: Vec<&String> = rgb.iter().filter(|c| !set.has(c)).collect();
        return Err(channel_err(
            path,
            &missing[0].clone(),
            format!("is missing; colour needs all of {rgb:?}"),
        ));
    }
    if found.is_empty() && required {
        return Err(channel_err(
            path,
            &mono[0],
            format!(
                "is missing: the image needs `{}` (mono) or {rgb:?} (colour)",
                mono[0]
            ),
        ));
    }
    Ok(found)
}

/// Checks `valid` (0/1) and `count` (whole, 0..=max_count), then that every
/// channel in `finite` is finite wherever the pixel is valid.
fn check_flags_and_finite(
    path: &Path,
    set: &(impl PlaneSet + ?Sized),
    finite: &[String],
    max_count: Option<usize>,
) -> Result<()> {
    for name in set.plane_names() {
        let Some(p) = set.plane(name) else { continue };
        if is_flag(name, VALID) {
            if let Some(i) = p.data.iter().position(|&f| f != 0.0 && f != 1.0) {
                return Err(channel_err(
                    path,
                    name,
                    format!(
                        "{} at x={}, y={}: must be 0 or 1",
                        p.data[i],
                        i % p.width,
                        i / p.width
                    ),
                ));
            }
        } else if is_flag(name, COUNT) {
            let max = max_count.map_or(f32::MAX, |m| m as f32);
            let bad = |f: f32| !(f.is_finite() && f >= 0.0 && f.fract() == 0.0 && f <= max);
            if let Some(i) = p.data.iter().position(|&f| bad(f)) {
                return Err(channel_err(
                    path,
                    name,
                    format!(
                        "{} at x={}, y={}: must be a whole number of exposures{}",
                        p.data[i],
                        i % p.width,
                        i / p.width,
                        max_count.map_or(String::new(), |m| format!(" in 0..={m}"))
                    ),
                ));
            }
        }
    }
    for name in finite {
        let Some(p) = set.plane(name) else { continue };
        // The flag for this colour (`valid.Y` for `global.Y`), else the
        // shared one, else every pixel counts as valid.
        let colour = name.rsplit('.').next().unwrap_or(name);
        let per_colour = format!("{VALID}.{colour}");
        let (valid_name, valid) = match set.plane(&per_colour) {
            Some(v) => (per_colour.as_str(), Some(v)),
            None => (VALID, set.plane(VALID)),
        };
        let bad = p
            .data
            .iter()
            .enumerate()
            .position(|(i, f)| !f.is_finite() && valid.is_none_or(|v| v.data[i] == 1.0));
        if let Some(i) = bad {
            return Err(channel_err(
                path,
                name,
                format!(
                    "{} at x={}, y={} where the pixel is valid (set `{valid_name}` to 0 there, \
                     or give a finite value)",
                    p.data[i],
                    i % p.width,
                    i / p.width
                ),
            ));
        }
    }
    Ok(())
}

/// Checks an HDR image; `max_count` is the bracket length.
pub(crate) fn check_hdr(
    path: &Path,
    set: &(impl PlaneSet + ?Sized),
    max_count: usize,
) -> Result<()> {
    let radiance = colour_channels(path, set, "", true)?;
    check_flags_and_finite(path, set, &radiance, Some(max_count))
}

/// Checks a separated image.
pub(crate) fn check_separated(path: &Path, set: &(impl PlaneSet + ?Sized)) -> Result<()> {
    let mut finite = colour_channels(path, set, "global.", true)?;
    finite.extend(colour_channels(path, set, "direct.", false)?);
    check_flags_and_finite(path, set, &finite, None)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p() -> &'static Path {
        Path::new("hdr/x.exr")
    }

    #[test]
    fn hdr_rules() {
        let y = Plane::filled(2, 2, 1.5f32);
        let nan = Plane::from_fn(2, 2, |x, _| if x == 1 { f32::NAN } else { 0.5 });
        let valid_left = Plane::from_fn(2, 2, |x, _| if x == 0 { 1.0 } else { 0.0 });
        let all_valid = Plane::filled(2, 2, 1.0f32);
        let count = Plane::filled(2, 2, 5.0f32);
        check_hdr(p(), &[("Y", &y)][..], 5).unwrap();
        check_hdr(
            p(),
            &[("Y", &nan), ("valid", &valid_left), ("count", &count)][..],
            5,
        )
        .unwrap();
        let e = check_hdr(p(), &[("Y", &nan), ("valid", &all_valid)][..], 5).unwrap_err();
        assert!(
            e.to_string().contains("`Y`") && e.to_string().contains("x=1, y=0"),
            "{e}"
        );
        assert!(check_hdr(p(), &[("Y", &nan)][..], 5).is_err());
        assert!(check_hdr(p(), &[("count", &count)][..], 5).is_err());
        assert!(check_hdr(p(), &[("R", &y), ("G", &y)][..], 5).is_err());
        check_hdr(p(), &[("R", &y), ("G", &y), ("B", &y)][..], 5).unwrap();
        let half = Plane::filled(2, 2, 0.5f32);
        assert!(check_hdr(p(), &[("Y", &y), ("valid", &half)][..], 5).is_err());
        assert!(check_hdr(p(), &[("Y", &y), ("count", &half)][..], 5).is_err());
        assert!(check_hdr(p(), &[("Y", &y), ("count", &count)][..], 4).is_err());
    }

    #[test]
    fn per_colour_flags() {
        let y = Plane::filled(2, 1, 1.0f32);
        let nan_r = Plane::from_fn(2, 1, |x, _| if x == 0 { f32::NAN } else { 1.0 });
        let v_r = Plane::from_fn(2, 1, |x, _| if x == 0 { 0.0 } else { 1.0 });
        let ones = Plane::filled(2, 1, 1.0f32);
        let rgb = |v: &'static str, p: &Plane<f32>| {
            check_hdr(
                Path::new("x.exr"),
                &[
                    ("R", &nan_r),
                    ("G", &y),
                    ("B", &y),
                    (v, p),
                    ("valid.G", &ones),
                ][..],
                5,
            )
        };
        rgb("valid.R", &v_r).unwrap();
        // The shared flag does not cover R when it says valid.
        let e = rgb("valid", &ones).unwrap_err();
        assert!(e.to_string().contains("`valid`"), "{e}");
        let two = Plane::filled(2, 1, 2.0f32);
        assert!(check_hdr(Path::new("x.exr"), &[("Y", &y), ("valid.Y", &two)][..], 5).is_err());
        assert!(check_hdr(Path::new("x.exr"), &[("Y", &y), ("count.Y", &two)][..], 1).is_err());
        // Names that merely start like a flag are not flags.
        check_hdr(Path::new("x.exr"), &[("Y", &y), ("validity", &two)][..], 5).unwrap();
    }

    #[test]
    fn separated_rules() {
        let g = Plane::filled(2, 2, 0.25f32);
        let inf = Plane::filled(2, 2, f32::INFINITY);
        check_separated(p(), &[("global.Y", &g)][..]).unwrap();
        check_separated(p(), &[("global.Y", &g), ("direct.Y", &g)][..]).unwrap();
        assert!(check_separated(p(), &[("Y", &g)][..]).is_err());
        assert!(check_separated(p(), &[("global.Y", &g), ("direct.Y", &inf)][..]).is_err());
    }
}
