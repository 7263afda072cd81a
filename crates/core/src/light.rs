//! Incident lights on an ROI, as `render --light` and the demo's truth
//! comparison give them: `uniform`, `line`, `disc`, `point` (rasterised
//! here, pure) and `image:PATH` (read from its file by the caller, checked
//! here). Coordinates are ROI pixels: origin at the top-left pixel, x to
//! the right, y down; the centre is `(width/2, height/2)`, integer
//! division. Lit pixels are 1, the others 0. The spec syntax is
//! `docs/cli.md`'s and `scatterscan render --help`'s.

use crate::image::Plane;
use std::path::{Path, PathBuf};

/// Why a light spec or a light on an ROI is refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LightError {
    /// The spec does not parse; the text says why.
    #[error("{0}")]
    Spec(String),
    /// A pixel index lies outside the ROI.
    #[error(
        "{what} {axis} = {value} lies outside the {width}x{height} ROI ({axis} is 0 to {last})"
    )]
    Outside {
        what: &'static str,
        axis: &'static str,
        value: usize,
        width: usize,
        height: usize,
        last: usize,
    },
    /// A disc that covers no pixel centre of the ROI.
    #[error("disc r = {r} at ({cx}, {cy}) lights no pixel of the {width}x{height} ROI")]
    EmptyDisc {
        r: f64,
        cx: f64,
        cy: f64,
        width: usize,
        height: usize,
    },
    /// An image light is read from its file by the caller ([`check_image`]).
    #[error("light image {}: an image light is read from its file", .0.display())]
    FromFile(PathBuf),
    /// An image light's size differs from the ROI's.
    #[error("light image {} is {w}x{h}; the estimate (the session's ROI) is {width}x{height}", path.display())]
    ImageSize {
        path: PathBuf,
        w: usize,
        h: usize,
        width: usize,
        height: usize,
    },
    /// An image light with a negative or non-finite value.
    #[error("light image {}: channel {channel}, pixel ({x}, {y}) is {value}; light must be finite and >= 0", path.display())]
    ImageValue {
        path: PathBuf,
        channel: usize,
        x: usize,
        y: usize,
        value: f32,
    },
    /// An image light with no plane.
    #[error("light image {} has no channel", .0.display())]
    ImageEmpty(PathBuf),
}

/// An incident light, as `--light` gives it; defaults (`None`) are
/// resolved against the ROI by [`Light::planes`].
#[derive(Clone, Debug, PartialEq)]
pub enum Light {
    Uniform,
    /// Vertical at column `x`, or horizontal at row `y` (at most one given).
    Line {
        x: Option<usize>,
        y: Option<usize>,
    },
    Disc {
        r: Option<f64>,
        cx: Option<f64>,
        cy: Option<f64>,
    },
    Point {
        x: Option<usize>,
        y: Option<usize>,
    },
    Image(PathBuf),
}

/// `key=value` pairs of a light spec, each key at most once and one of `keys`.
fn params<'a>(
    kind: &str,
    list: Option<&'a str>,
    keys: &[&str],
) -> Result<Vec<(&'a str, &'a str)>, String> {
    let Some(list) = list else {
        return Ok(Vec::new());
    };
    let mut out: Vec<(&str, &str)> = Vec::new();
    for item in list.split(',') {
        let (k, v) = item
            .split_once('=')
            .ok_or_else(|| format!("{kind} parameter {item:?} is not key=value"))?;
        if !keys.contains(&k) {
            return Err(format!(
                "{kind} has no parameter {k:?} (it takes {})",
                keys.join(", ")
            ));
        }
        if out.iter().any(|(seen, _)| *seen == k) {
            return Err(format!("{kind} parameter {k} is given twice"));
        }
        out.push((k, v));
    }
    Ok(out)
}

fn pixel(kind: &str, key: &str, v: &str) -> Result<usize, String> {
    v.parse()
        .map_err(|_| format!("{kind} {key} = {v:?} is not a pixel index (a whole number from 0)"))
}

fn number(kind: &str, key: &str, v: &str) -> Result<f64, String> {
    match v.parse::<f64>() {
        Ok(n) if n.is_finite() => Ok(n),
        _ => Err(format!("{kind} {key} = {v:?} is not a finite number")),
    }
}

/// The value of `key` among `pairs`, parsed by `parse`.
fn get<T>(
    pairs: &[(&str, &str)],
    kind: &str,
    key: &str,
    parse: fn(&str, &str, &str) -> Result<T, String>,
) -> Result<Option<T>, String> {
    pairs
        .iter()
        .find(|(k, _)| *k == key)
        .map(|(_, v)| parse(kind, key, v))
        .transpose()
}

fn parse_line(list: Option<&str>) -> Result<Light, String> {
    let p = params("line", list, &["x", "y"])?;
    if p.len() > 1 {
        return Err("line takes x=COLUMN (vertical) or y=ROW (horizontal), not both".into());
    }
    Ok(Light::Line {
        x: get(&p, "line", "x", pixel)?,
        y: get(&p, "line", "y", pixel)?,
    })
}

fn parse_point(list: Option<&str>) -> Result<Light, String> {
    let p = params("point", list, &["x", "y"])?;
    Ok(Light::Point {
        x: get(&p, "point", "x", pixel)?,
        y: get(&p, "point", "y", pixel)?,
    })
}

fn parse_disc(list: Option<&str>) -> Result<Light, String> {
    let p = params("disc", list, &["r", "cx", "cy"])?;
    let r = get(&p, "disc", "r", number)?;
    if let Some(r) = r.filter(|r| *r <= 0.0) {
        return Err(format!("disc r = {r} must be > 0"));
    }
    Ok(Light::Disc {
        r,
        cx: get(&p, "disc", "cx", number)?,
        cy: get(&p, "disc", "cy", number)?,
    })
}

impl std::str::FromStr for Light {
    type Err = LightError;

    fn from_str(spec: &str) -> Result<Light, LightError> {
        let (kind, list) = match spec.split_once(':') {
            Some((k, rest)) => (k, Some(rest)),
            None => (spec, None),
        };
        match kind {
            "uniform" => match list {
                None => Ok(Light::Uniform),
                Some(_) => Err("uniform takes no parameters".into()),
            },
            "line" => parse_line(list),
            "point" => parse_point(list),
            "disc" => parse_disc(list),
            "image" => match list {
                Some(path) if !path.is_empty() => Ok(Light::Image(PathBuf::from(path))),
                _ => Err("image needs a file: image:PATH".into()),
            },
            _ => Err(format!(
                "unknown light {kind:?}: use uniform, line, disc, point or image:PATH"
            )),
        }
        .map_err(LightError::Spec)
    }
}

/// `v` if it is below `side`, else the error naming the ROI.
fn inside(
    what: &'static str,
    axis: &'static str,
    v: usize,
    side: usize,
    (width, height): (usize, usize),
) -> Result<usize, LightError> {
    if v < side {
        Ok(v)
    } else {
        Err(LightError::Outside {
            what,
            axis,
            value: v,
            width,
            height,
            last: side.saturating_sub(1),
        })
    }
}

/// 1 where `f(x, y)`, 0 elsewhere.
fn lit(width: usize, height: usize, f: impl Fn(usize, usize) -> bool) -> Plane<f32> {
    Plane::from_fn(width, height, |x, y| if f(x, y) { 1.0f32 } else { 0.0 })
}

impl Light {
    /// The light on a `width x height` ROI, one plane (every colour
    /// channel). An image light is read by the caller from its file and
    /// checked with [`check_image`]: here it is [`LightError::FromFile`].
    pub fn planes(&self, width: usize, height: usize) -> Result<Vec<Plane<f32>>, LightError> {
        let roi = (width, height);
        let (cx, cy) = (width / 2, height / 2);
        Ok(match self {
            Light::Uniform => vec![Plane::filled(width, height, 1.0)],
            Light::Line { x: _, y: Some(y) } => {
                let y = inside("line", "y", *y, height, roi)?;
                vec![lit(width, height, |_, j| j == y)]
            }
            Light::Line { x, y: None } => {
                let x = inside("line", "x", x.unwrap_or(cx), width, roi)?;
                vec![lit(width, height, |i, _| i == x)]
            }
            Light::Point { x, y } => {
                let x = inside("point", "x", x.unwrap_or(cx), width, roi)?;
                let y = inside("point", "y", y.unwrap_or(cy), height, roi)?;
                vec![lit(width, height, |i, j| (i, j) == (x, y))]
            }
            Light::Disc { r, cx: dx, cy: dy } => vec![disc(
                r.unwrap_or((width.min(height) / 8).max(1) as f64),
                dx.unwrap_or(cx as f64),
                dy.unwrap_or(cy as f64),
                width,
                height,
            )?],
            Light::Image(path) => return Err(LightError::FromFile(path.clone())),
        })
    }
}

/// The pixels whose centre lies within `r` of `(ox, oy)`; an error if that
/// is none of the ROI's.
fn disc(r: f64, ox: f64, oy: f64, width: usize, height: usize) -> Result<Plane<f32>, LightError> {
    let plane = lit(width, height, |i, j| {
        let (u, v) = (i as f64 - ox, j as f64 - oy);
        u * u + v * v <= r * r
    });
    if plane.data.iter().all(|&v| v == 0.0) {
        return Err(LightError::EmptyDisc {
            r,
            cx: ox,
            cy: oy,
            width,
            height,
        });
    }
    Ok(plane)
}

/// An image light read from `path` (one plane, or R, G, B), checked to be
/// ROI-sized and finite and ≥ 0 everywhere.
pub fn check_image(
    path: &Path,
    planes: Vec<Plane<f32>>,
    width: usize,
    height: usize,
) -> Result<Vec<Plane<f32>>, LightError> {
    let first = planes
        .first()
        .ok_or_else(|| LightError::ImageEmpty(path.to_path_buf()))?;
    let (w, h) = (first.width, first.height);
    if (w, h) != (width, height) {
        return Err(LightError::ImageSize {
            path: path.to_path_buf(),
            w,
            h,
            width,
            height,
        });
    }
    for (c, p) in planes.iter().enumerate() {
        if let Some(i) = p.data.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
            return Err(LightError::ImageValue {
                path: path.to_path_buf(),
                channel: c,
                x: i % w,
                y: i / w,
                value: p.data[i],
            });
        }
    }
    Ok(planes)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn one(light: &str, w: usize, h: usize) -> Plane<f32> {
        let mut planes = light.parse::<Light>().unwrap().planes(w, h).unwrap();
        assert_eq!(planes.len(), 1);
        planes.remove(0)
    }

    fn lit_pixels(p: &Plane<f32>) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        for y in 0..p.height {
            for x in 0..p.width {
                match p.get(x, y) {
                    1.0 => out.push((x, y)),
                    v => assert_eq!(v, 0.0, "pixel ({x}, {y})"),
                }
            }
        }
        out
    }

    #[test]
    fn uniform_lights_every_pixel() {
        let p = one("uniform", 5, 3);
        assert_eq!((p.width, p.height), (5, 3));
        assert_eq!(lit_pixels(&p).len(), 15);
    }

    #[test]
    fn a_line_is_one_column_or_one_row() {
        // Default: the vertical line through the centre, column 6 / 2 = 3.
        assert_eq!(
            lit_pixels(&one("line", 6, 4)),
            vec![(3, 0), (3, 1), (3, 2), (3, 3)]
        );
        assert_eq!(
            lit_pixels(&one("line:y=1", 3, 4)),
            vec![(0, 1), (1, 1), (2, 1)]
        );
        assert_eq!(lit_pixels(&one("line:x=0", 2, 2)), vec![(0, 0), (0, 1)]);
    }

    #[test]
    fn a_point_is_one_pixel_at_the_centre_by_default() {
        assert_eq!(lit_pixels(&one("point", 7, 5)), vec![(3, 2)]);
        assert_eq!(lit_pixels(&one("point:x=1", 7, 5)), vec![(1, 2)]);
        assert_eq!(lit_pixels(&one("point:x=6,y=0", 7, 5)), vec![(6, 0)]);
    }

    #[test]
    fn a_disc_lights_the_pixel_centres_within_its_radius() {
        // r = 1 at (5, 5): the centre and its four neighbours (the diagonals
        // lie at sqrt 2 > 1).
        assert_eq!(
            lit_pixels(&one("disc:r=1,cx=5,cy=5", 11, 11)),
            vec![(5, 4), (4, 5), (5, 5), (6, 5), (5, 6)]
        );
        // r = 2: the 13 integer points with u² + v² ≤ 4 (1 + 4 + 4 + 4).
        assert_eq!(lit_pixels(&one("disc:r=2,cx=5,cy=5", 11, 11)).len(), 13);
        // r = 10: the 317 lattice points of the disc of radius 10 (Gauss's
        // circle problem, N(10) = 317); the ROI holds it all.
        assert_eq!(lit_pixels(&one("disc:r=10,cx=20,cy=20", 41, 41)).len(), 317);
        // Default radius min(32, 16) / 8 = 2 at the centre (16, 8).
        let p = one("disc", 32, 16);
        let px = lit_pixels(&p);
        assert_eq!(px.len(), 13);
        assert!(px.contains(&(16, 8)) && px.contains(&(18, 8)) && !px.contains(&(19, 8)));
    }

    #[test]
    fn a_disc_off_the_roi_is_cut_and_an_empty_one_refused() {
        // Centred on the corner pixel (0, 0), r = 1: the quarter that lies
        // inside, 3 pixels.
        assert_eq!(
            lit_pixels(&one("disc:r=1,cx=0,cy=0", 4, 4)),
            vec![(0, 0), (1, 0), (0, 1)]
        );
        let err = "disc:r=1,cx=-5,cy=-5"
            .parse::<Light>()
            .unwrap()
            .planes(4, 4)
            .unwrap_err();
        assert!(matches!(err, LightError::EmptyDisc { .. }), "{err}");
    }

    #[test]
    fn pixels_outside_the_roi_are_refused_naming_the_range() {
        for (light, message) in [
            (
                "line:x=4",
                "line x = 4 lies outside the 4x3 ROI (x is 0 to 3)",
            ),
            (
                "point:y=3",
                "point y = 3 lies outside the 4x3 ROI (y is 0 to 2)",
            ),
        ] {
            let err = light.parse::<Light>().unwrap().planes(4, 3).unwrap_err();
            assert_eq!(err.to_string(), message);
        }
    }

    #[test]
    fn specs_parse_and_bad_ones_say_why() {
        assert_eq!("uniform".parse::<Light>(), Ok(Light::Uniform));
        assert_eq!(
            "disc:cy=2.5".parse::<Light>(),
            Ok(Light::Disc {
                r: None,
                cx: None,
                cy: Some(2.5)
            })
        );
        assert_eq!(
            "image:a/b.png".parse::<Light>(),
            Ok(Light::Image(PathBuf::from("a/b.png")))
        );
        for (spec, why) in [
            ("uniform:x=1", "no parameters"),
            ("line:x=1,y=2", "not both"),
            ("line:x=-1", "not a pixel index"),
            ("point:z=1", "no parameter \"z\""),
            ("point:x=1,x=2", "given twice"),
            ("disc:r=0", "must be > 0"),
            ("disc:r=inf", "not a finite number"),
            ("disc:r", "not key=value"),
            ("image:", "needs a file"),
            ("spot", "unknown light"),
        ] {
            let err = spec.parse::<Light>().unwrap_err().to_string();
            assert!(err.contains(why), "{spec}: {err}");
        }
    }

    #[test]
    fn an_image_light_is_checked_for_size_and_values() {
        let path = Path::new("l.exr");
        assert!(matches!(
            Light::Image(path.into()).planes(2, 2),
            Err(LightError::FromFile(_))
        ));
        let ok = check_image(path, vec![Plane::filled(2, 2, 0.5f32)], 2, 2).unwrap();
        assert_eq!(ok[0].data, vec![0.5; 4]);
        assert!(matches!(
            check_image(path, vec![Plane::filled(3, 2, 0.5f32)], 2, 2),
            Err(LightError::ImageSize { w: 3, h: 2, .. })
        ));
        let mut bad = Plane::filled(2, 2, 0.5f32);
        bad.data[3] = -1.0;
        assert_eq!(
            check_image(path, vec![Plane::filled(2, 2, 0.0f32), bad], 2, 2),
            Err(LightError::ImageValue {
                path: path.into(),
                channel: 1,
                x: 1,
                y: 1,
                value: -1.0
            })
        );
    }
}
