//! An estimate against the simulated rig's ground truth: the relit errors
//! the demo reports (and `tests/truth/` checks), and the HDR images' own
//! noise they are read against. hw-sim's truth covers the camera's
//! configured region (the captured region: ROI and margin); an estimate
//! reports the ROI, so the truth is cut to it first.

use crate::engine::process;
use crate::estimator::relight::RelightError;
use crate::estimator::{relight, ScatteringModel};
use crate::image::{Plane, Rect};
use crate::light::{Light, LightError};
use crate::patterns;
use crate::session::{Session, SessionError};
use serde::Serialize;

#[derive(Debug, thiserror::Error)]
pub enum TruthError {
    #[error("hw-sim's truth has no band")]
    NoBand,
    #[error("the reported ROI {roi:?} does not lie inside hw-sim's truth region {truth:?}")]
    Outside { roi: Rect, truth: hw_sim::Rect },
    #[error(transparent)]
    Relight(#[from] RelightError),
    #[error(transparent)]
    Light(#[from] LightError),
    #[error(transparent)]
    Session(#[from] SessionError),
    #[error("{0}")]
    Images(String),
}

/// Relative RMSE of `pred` against `truth`: RMS of the difference over the
/// RMS of the truth (infinite for an all-zero truth).
pub fn rel_rmse(pred: &[f32], truth: &[f32]) -> f64 {
    let (mut d2, mut t2) = (0.0f64, 0.0f64);
    for (&p, &t) in pred.iter().zip(truth) {
        let (p, t) = (f64::from(p), f64::from(t));
        d2 += (p - t) * (p - t);
        t2 += t * t;
    }
    if t2 > 0.0 {
        (d2 / t2).sqrt()
    } else {
        f64::INFINITY
    }
}

/// The first band of hw-sim's `truth` (which covers the camera's
/// configured region: the captured region, ROI and margin) over `roi`
/// (sensor pixels), the region an estimate reports.
pub fn truth_over(truth: &hw_sim::Truth, roi: Rect) -> Result<Vec<f32>, TruthError> {
    let t = truth.roi;
    let band = truth.bands.first().ok_or(TruthError::NoBand)?;
    let inside = roi.x >= t.x
        && roi.y >= t.y
        && roi.x + roi.width <= t.x + t.width
        && roi.y + roi.height <= t.y + t.height;
    if !inside || band.len() != t.width * t.height {
        return Err(TruthError::Outside { roi, truth: t });
    }
    let mut out = Vec::with_capacity(roi.width * roi.height);
    for y in roi.y..roi.y + roi.height {
        let row = (y - t.y) * t.width + (roi.x - t.x);
        out.extend_from_slice(&band[row..row + roi.width]);
    }
    Ok(out)
}

/// Relit errors of an estimate against the truth (relative RMSE each).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct RelitErrors {
    /// Unit light over the whole ROI.
    pub uniform: f64,
    /// A vertical line through the ROI's centre.
    pub line: f64,
    /// A disc of radius ROI/8 at its centre.
    pub disc: f64,
    /// Unit light also beyond the ROI, where the model knows neither
    /// weights nor light, so light scattering in from outside is missing
    /// from its prediction near the border.
    pub uniform_everywhere: f64,
}

/// `light` (on the ROI `roi`) as hw-sim's projector-free irradiance
/// function of sensor coordinates: the light's pixel there, 0 outside.
fn irradiance_of(light: &Plane<f32>, roi: Rect) -> impl Fn(f64, f64) -> f64 + '_ {
    let (w, h) = (roi.width, roi.height);
    move |x: f64, y: f64| {
        let (i, j) = (
            x.floor() as i64 - roi.x as i64,
            y.floor() as i64 - roi.y as i64,
        );
        if i >= 0 && j >= 0 && (i as usize) < w && (j as usize) < h {
            f64::from(light.get(i as usize, j as usize))
        } else {
            0.0
        }
    }
}

/// Relit error of `model` under `light` (a `render` default on the ROI)
/// against the simulation over `roi`.
fn relit_error(
    model: &ScatteringModel,
    sim: &hw_sim::Rig,
    roi: Rect,
    light: Light,
) -> Result<f64, TruthError> {
    let light = light.planes(roi.width, roi.height)?.remove(0);
    let truth = truth_over(&sim.truth_under(&irradiance_of(&light, roi)), roi)?;
    let pred = relight(model, &light)?;
    Ok(rel_rmse(&pred.data, &truth))
}

/// Relit errors of `model` (reporting the sensor region `roi`) against the
/// simulation over `roi`, under lights that lie inside the ROI, `render`'s
/// defaults ([`Light`]), and unit light everywhere ([`RelitErrors`]).
pub fn relit_errors(
    model: &ScatteringModel,
    sim: &hw_sim::Rig,
    roi: Rect,
) -> Result<RelitErrors, TruthError> {
    let everywhere = truth_over(&sim.truth_uniform(), roi)?;
    let pred = relight(model, &Plane::filled(roi.width, roi.height, 1.0f32))?;
    let uniform_everywhere = rel_rmse(&pred.data, &everywhere);
    let disc = Light::Disc {
        r: None,
        cx: None,
        cy: None,
    };
    Ok(RelitErrors {
        uniform: relit_error(model, sim, roi, Light::Uniform)?,
        line: relit_error(model, sim, roi, Light::Line { x: None, y: None })?,
        disc: relit_error(model, sim, roi, disc)?,
        uniform_everywhere,
    })
}

/// The HDR merge's own noise estimate (its model variance) relative to the
/// signal, over the reported ROI of the material's images of the 128
/// products: the relative residual of a fit of the total images that
/// reaches the data's noise (the reference's noise enters the model
/// smoothed by the scattering kernels).
pub fn noise_rel_rmse(material: &Session) -> Result<f64, TruthError> {
    let (mut variance, mut signal) = (0.0f64, 0.0f64);
    for id in patterns::material_sequence() {
        let id = id.to_string();
        let hdr = material.read_hdr(&id)?;
        let (y, var) = hdr
            .get("Y")
            .zip(hdr.get("variance.Y"))
            .ok_or_else(|| TruthError::Images(format!("hdr/{id}.exr lacks Y or variance.Y")))?;
        let (roi, _) = process::reported_in_image(material.rig(), y.width, y.height)
            .map_err(TruthError::Images)?;
        for py in roi.y..roi.y + roi.height {
            for px in roi.x..roi.x + roi.width {
                let v = f64::from(var.get(px, py));
                if v.is_finite() {
                    variance += v;
                    signal += f64::from(y.get(px, py)).powi(2);
                }
            }
        }
    }
    Ok((variance / signal.max(f64::MIN_POSITIVE)).sqrt())
}

/// A session's HDR radiance (a material's, or a reference's with the rig
/// still on the plate) against hw-sim's own radiance under each of its lit
/// patterns, over the reported ROI: per pattern the relative
/// RMSE of the HDR image against the truth (direct plus subsurface, less
/// the truth under the black pattern, which the dark bracket takes away,
/// in DN/s at unit gain through hw-sim's sensor factor `κ·V(x)/K`), and
/// the median over the patterns. This is the HDR noise an exposure plan
/// buys, measured against what the simulator computes itself.
pub fn hdr_rel_rmse(session: &Session, sim: &hw_sim::Rig) -> Result<f64, TruthError> {
    let rig = session.rig();
    let sensor: crate::hdr::SensorModel =
        rig.sensor_model_as(&session.dir().join(crate::session::MANIFEST_FILE))?;
    let sc = &sim.config().sensor;
    let raster = |id: &patterns::PatternId| -> Result<hw_sim::GreyRaster, TruthError> {
        let img = patterns::render(
            id,
            rig.projector.width,
            rig.projector.height,
            rig.pattern_region,
        )
        .map_err(|e| TruthError::Images(e.to_string()))?;
        Ok(hw_sim::GreyRaster {
            width: img.width,
            height: img.height,
            data: img.data,
        })
    };
    let total = |id: &patterns::PatternId| -> Result<hw_sim::SceneTruth, TruthError> {
        sim.truth_for_raster(&raster(id)?)
            .map_err(|e| TruthError::Images(e.to_string()))
    };
    let black = total(&patterns::PatternId::Black)?;
    let mut per_pattern = Vec::new();
    // The plan's lit patterns: all but the dark one, first.
    for name in session.manifest().plan.iter().skip(1) {
        let id: patterns::PatternId = name
            .parse()
            .map_err(|e| TruthError::Images(format!("{name}: {e}")))?;
        let truth = total(&id)?;
        let hdr = session.read_hdr(&id.to_string())?;
        let y = hdr
            .get("Y")
            .ok_or_else(|| TruthError::Images(format!("hdr/{id}.exr lacks Y")))?;
        let (roi, _) =
            process::reported_in_image(rig, y.width, y.height).map_err(TruthError::Images)?;
        let (mut got, mut want) = (Vec::new(), Vec::new());
        for py in roi.y..roi.y + roi.height {
            for px in roi.x..roi.x + roi.width {
                // Sensor coordinates, then the truth's own index.
                let (sx, sy) = (rig.roi.x + px, rig.roi.y + py);
                let i = (sy - truth.roi.y) * truth.roi.width + (sx - truth.roi.x);
                let radiance =
                    |t: &hw_sim::SceneTruth| f64::from(t.direct[0][i] + t.subsurface[0][i]);
                let factor = sc.electrons_per_s_per_radiance * sc.vignette(sx, sy)
                    / sensor.conversion_gain_e_per_dn;
                got.push(y.get(px, py));
                want.push((factor * (radiance(&truth) - radiance(&black))) as f32);
            }
        }
        per_pattern.push(rel_rmse(&got, &want));
    }
    per_pattern.sort_by(f64::total_cmp);
    Ok(per_pattern
        .get(per_pattern.len() / 2)
        .copied()
        .unwrap_or(f64::NAN))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rel_rmse_is_the_rms_difference_over_the_rms_truth() {
        assert_eq!(rel_rmse(&[1.0, 2.0], &[1.0, 2.0]), 0.0);
        // Difference (0, 3), truth (4, 0): 3 / 4.
        assert_eq!(rel_rmse(&[4.0, 3.0], &[4.0, 0.0]), 0.75);
        assert_eq!(rel_rmse(&[1.0], &[0.0]), f64::INFINITY);
    }

    fn truth(x: usize, y: usize, w: usize, h: usize) -> hw_sim::Truth {
        hw_sim::Truth {
            roi: hw_sim::Rect::new(x, y, w, h),
            bands: vec![(0..w * h).map(|i| i as f32).collect()],
        }
    }

    #[test]
    fn the_truth_is_cut_to_the_reported_roi() {
        // A 4x3 truth region at (10, 20): values 0..12 row-major. The 2x2
        // ROI at (11, 21) is rows 1-2, columns 1-2: 5, 6, 9, 10.
        let t = truth(10, 20, 4, 3);
        assert_eq!(
            truth_over(&t, Rect::new(11, 21, 2, 2)).unwrap(),
            vec![5.0, 6.0, 9.0, 10.0]
        );
        assert_eq!(truth_over(&t, Rect::new(10, 20, 4, 3)).unwrap(), t.bands[0]);
    }

    #[test]
    fn an_roi_beyond_the_truth_region_is_refused() {
        let t = truth(10, 20, 4, 3);
        for roi in [Rect::new(9, 20, 2, 2), Rect::new(12, 21, 3, 2)] {
            assert!(
                matches!(truth_over(&t, roi), Err(TruthError::Outside { .. })),
                "{roi:?}"
            );
        }
        let empty = hw_sim::Truth {
            roi: hw_sim::Rect::new(0, 0, 1, 1),
            bands: vec![],
        };
        assert!(matches!(
            truth_over(&empty, Rect::new(0, 0, 1, 1)),
            Err(TruthError::NoBand)
        ));
    }

    #[test]
    fn a_light_reaches_hw_sim_where_it_lies_on_the_sensor() {
        // A point at ROI pixel (1, 0) of the ROI at sensor (10, 20) is the
        // sensor pixel (11, 20): lit across that pixel, dark around it.
        let light = Light::Point {
            x: Some(1),
            y: Some(0),
        }
        .planes(3, 2)
        .unwrap()
        .remove(0);
        let e = irradiance_of(&light, Rect::new(10, 20, 3, 2));
        assert_eq!(e(11.0, 20.0), 1.0);
        assert_eq!(e(11.99, 20.5), 1.0);
        assert_eq!(e(10.5, 20.5), 0.0);
        assert_eq!(e(12.0, 20.0), 0.0);
        assert_eq!(e(11.5, 19.5), 0.0);
        assert_eq!(e(-3.0, 20.0), 0.0);
    }
}
