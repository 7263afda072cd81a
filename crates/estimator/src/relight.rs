//! Relighting: the subsurface image an estimate predicts under any incident
//! light (uniform, a line, a disc, a point, any image), by eq. 8 on the
//! estimate's region, with no light or material outside it.

use super::gaussian::WidthBound;
use super::model::Problem;
use super::real::Real;
use rayon::prelude::*;
use scatterscan_types::image::Plane;
use serde::{Deserialize, Serialize};

/// Weights and widths: everything needed to predict images.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScatteringModel {
    /// Widths in pixels, descending.
    pub sigmas_px: Vec<f64>,
    /// One weight map per width, all the same size.
    pub weights: Vec<Plane<f32>>,
    /// Surface reflectance `ρ` (same size), where the fit had one: the
    /// total appearance adds `ρ ⊙ E` to the subsurface light.
    #[serde(default)]
    pub surface: Option<Plane<f32>>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RelightError {
    #[error(
        "model has {weights} weight maps for {sigmas} widths (need the same number, at least 1)"
    )]
    Shape { weights: usize, sigmas: usize },
    #[error("weight map {index} is {got_w}x{got_h}, expected {want_w}x{want_h}")]
    WeightSize {
        index: usize,
        got_w: usize,
        got_h: usize,
        want_w: usize,
        want_h: usize,
    },
    #[error("light image {index} is {got_w}x{got_h}, the model is {want_w}x{want_h}")]
    LightSize {
        index: usize,
        got_w: usize,
        got_h: usize,
        want_w: usize,
        want_h: usize,
    },
    #[error("width σ_{index} = {sigma} must be finite and > 0")]
    Sigma { index: usize, sigma: f64 },
    #[error("{what} {index} has a non-finite value at pixel {pixel}")]
    NonFinite {
        what: &'static str,
        index: usize,
        pixel: usize,
    },
}

impl ScatteringModel {
    pub fn width(&self) -> usize {
        self.weights.first().map_or(0, |p| p.width)
    }

    pub fn height(&self) -> usize {
        self.weights.first().map_or(0, |p| p.height)
    }

    pub fn check(&self) -> Result<(), RelightError> {
        if self.weights.is_empty() || self.weights.len() != self.sigmas_px.len() {
            return Err(RelightError::Shape {
                weights: self.weights.len(),
                sigmas: self.sigmas_px.len(),
            });
        }
        let (w, h) = (self.width(), self.height());
        for (index, p) in self.weights.iter().enumerate() {
            if p.width != w || p.height != h || p.data.len() != w * h {
                return Err(RelightError::WeightSize {
                    index,
                    got_w: p.width,
                    got_h: p.height,
                    want_w: w,
                    want_h: h,
                });
            }
            if let Some(pixel) = p.data.iter().position(|v| !v.is_finite()) {
                return Err(RelightError::NonFinite {
                    what: "weight map",
                    index,
                    pixel,
                });
            }
        }
        if let Some(p) = &self.surface {
            if p.width != w || p.height != h || p.data.len() != w * h {
                return Err(RelightError::WeightSize {
                    index: self.weights.len(),
                    got_w: p.width,
                    got_h: p.height,
                    want_w: w,
                    want_h: h,
                });
            }
            if let Some(pixel) = p.data.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
                return Err(RelightError::NonFinite {
                    what: "surface reflectance",
                    index: 0,
                    pixel,
                });
            }
        }
        for (index, &sigma) in self.sigmas_px.iter().enumerate() {
            if !(sigma.is_finite() && sigma > 0.0) {
                return Err(RelightError::Sigma { index, sigma });
            }
        }
        Ok(())
    }
}

/// Planes per batch: bounds memory (`NG` gathered planes per light).
const BATCH: usize = 8;

/// Predicts `L` for each light from flat weights `w` (`ng` planes of
/// `width x height`) and widths `sigmas`. No checks: callers validate.
pub(crate) fn predict<T: Real>(
    w: &[T],
    width: usize,
    height: usize,
    sigmas: &[f64],
    lights: &[Vec<T>],
) -> Vec<Vec<T>> {
    let n = width * height;
    let ng = sigmas.len();
    let smax = sigmas.iter().cloned().fold(0.0, f64::max);
    let bound = WidthBound::full(smax, width, height);
    let mut out = Vec::with_capacity(lights.len());
    // Reused from batch to batch: every plane is written whole.
    let (mut c, mut l) = (Vec::new(), Vec::new());
    for batch in lights.chunks(BATCH) {
        let mut e = vec![T::zero(); batch.len() * n];
        e.par_chunks_mut(n)
            .zip(batch)
            .for_each(|(o, v)| o.copy_from_slice(v));
        let zeros = vec![T::zero(); e.len()];
        let ones = vec![T::one(); n];
        let p = Problem::new(width, height, ng, bound, e, zeros, ones);
        let k = p.kernels(sigmas);
        p.gathered_into(&k, &mut c);
        l.resize(p.r * n, T::zero());
        p.apply(&k, &c, w, &mut l, None);
        out.par_extend(l.par_chunks(n).map(|c| c.to_vec()));
    }
    out
}

/// The subsurface image `model` predicts under one light image.
pub fn relight(model: &ScatteringModel, light: &Plane<f32>) -> Result<Plane<f32>, RelightError> {
    let mut v = relight_planes(model, std::slice::from_ref(light))?;
    Ok(v.remove(0))
}

/// What a prediction holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Appearance {
    /// Light that entered the material and left it elsewhere (eq. 8): what
    /// the estimate is for, and what renderers take.
    Subsurface,
    /// Subsurface light plus the surface reflection `ρ ⊙ E` (the same as
    /// `Subsurface` for a model without `ρ`): what a camera sees.
    Total,
}

/// The images `model` predicts under several light images: subsurface
/// light, or the total appearance.
pub fn relight_as(
    model: &ScatteringModel,
    lights: &[Plane<f32>],
    appearance: Appearance,
) -> Result<Vec<Plane<f32>>, RelightError> {
    let mut out = relight_planes(model, lights)?;
    if let (Appearance::Total, Some(rho)) = (appearance, &model.surface) {
        for (o, l) in out.iter_mut().zip(lights) {
            for ((o, &e), &r) in o.data.iter_mut().zip(&l.data).zip(&rho.data) {
                *o += r * e;
            }
        }
    }
    Ok(out)
}

/// The subsurface images `model` predicts under several light images.
pub fn relight_planes(
    model: &ScatteringModel,
    lights: &[Plane<f32>],
) -> Result<Vec<Plane<f32>>, RelightError> {
    model.check()?;
    let (w, h) = (model.width(), model.height());
    for (index, l) in lights.iter().enumerate() {
        if l.width != w || l.height != h || l.data.len() != w * h {
            return Err(RelightError::LightSize {
                index,
                got_w: l.width,
                got_h: l.height,
                want_w: w,
                want_h: h,
            });
        }
        if let Some(pixel) = l.data.iter().position(|v| !v.is_finite()) {
            return Err(RelightError::NonFinite {
                what: "light image",
                index,
                pixel,
            });
        }
    }
    let flat: Vec<f32> = model
        .weights
        .iter()
        .flat_map(|p| p.data.iter().copied())
        .collect();
    let e: Vec<Vec<f32>> = lights.iter().map(|l| l.data.clone()).collect();
    let out = predict(&flat, w, h, &model.sigmas_px, &e);
    Ok(out
        .into_iter()
        .map(|data| Plane {
            width: w,
            height: h,
            data,
        })
        .collect())
}
