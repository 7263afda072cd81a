//! What sits in front of the camera: a white reference plate, or a
//! heterogeneous translucent material with known ground truth.
//!
//! Units: irradiance `E` in the projector's units (`peak_irradiance` is full
//! white at the projector's centre); radiance in the same units, with the
//! Lambertian `1/π` folded in, so a surface of reflectance ρ under `E`
//! returns `ρ E`.
//!
//! # Reference plate
//! Lambertian, no subsurface transport, spectrally flat albedo
//! `a (1 + u sin(2πx/P) sin(2πy/P))` (sensor coordinates): `u` is a small,
//! documented non-uniformity (default 0.3 %) that a scan dividing by the
//! nominal albedo does not know about, as with a real plate.
//!
//! # Translucent material
//! Radiance = surface (direct) reflection + subsurface transport:
//!
//! `L(xo) = ρs(xo) E(xo) + Σ_xi Rd(xi, xo) E(xi)`
//!
//! * Materials `m = 1..M` are blended smoothly by a soft Voronoi layout:
//!   `α_m(x) = Σ_{seeds s of m} exp(-(d_s(x) - d_min(x)) / τ) / Σ_s (...)`.
//!   `ρs(x) = Σ_m α_m(x) ρs_m`.
//! * Each material has its own radial profile `P_m(r)`: a non-negative sum of
//!   lobes whose kinds and widths differ per material: Christensen–Burley
//!   normalised diffusion `(e^{-r/d} + e^{-r/3d}) / (8π d r)` (dipole-like,
//!   heavy-tailed and singular at 0), exponentials `e^{-r/ℓ} / (2π ℓ²)` and
//!   Gaussians `e^{-r²/2σ²} / (2πσ²)`, each with its own weight.
//! * Transport between materials follows the *geometric* mean rule of
//!   Song et al. (eq. 5 of method.md), blended bilinearly in the fractions:
//!   `Rd(xi, xo) = Σ_m Σ_n α_m(xi) α_n(xo) K_mn(xo - xi)`,
//!   `K_mn = sqrt(K_m ⊙ K_n)`, so it is exactly eq. 5 wherever both points
//!   are pure materials, and stays computable by FFT:
//!   `L_ss = Σ_n α_n ⊙ (Σ_m K_mn * (α_m ⊙ E))`.
//! * Discretisation: `K_m(dx, dy)` is the mean of `P_m` over the pixel square
//!   at offset `(dx, dy)` (midpoint rule, `n x n` samples, `8n x 8n` within
//!   one pixel of the centre where the diffusion lobe is singular), for
//!   `|dx|, |dy| <= R` (square support, mass beyond R is lost: up to a few
//!   per cent for the heaviest tails; the truth uses the same kernels, so
//!   it is exact for the simulated scene).
//!
//! # Default material (`Translucent::demo`)
//! Scales, at scatterscan's default 0.05 mm a pixel, where the 64-cycle
//! separation stripes have a 4-pixel (0.2 mm) period on the default rig:
//! each material has a *multiple-scattering* part a few tenths of a
//! millimetre wide (diffusion `d` = 4–8 px, Gaussians of 12–16 px) and a
//! *low-order* part within about one scattering mean free path of the
//! entry point (exponentials of 1.0 and 1.2 px, a Gaussian of 1.0 px:
//! 50–60 µm; marble's reduced scattering coefficient of about 2.2 per mm
//! with a forward-peaked phase function, g ≈ 0.9, gives a scattering mean
//! free path of about 45 µm), which is shorter than the stripe period and
//! holds 18–32 % of the subsurface albedo; surface reflection 3.5–4.5 %
//! (Fresnel at normal incidence for n ≈ 1.46–1.54). "milky" (wax, soap):
//! diffusion d = 7 px, 0.40; exponential ℓ = 1.0 px, 0.15; surface 0.035.
//! "amber" (jade-like, the most translucent): diffusion d = 8 px, 0.35;
//! Gaussian σ = 16 px, 0.10; exponential ℓ = 1.2 px, 0.10; surface 0.04.
//! "dense" (marble-like): diffusion d = 4 px, 0.30; Gaussian σ = 1.0 px,
//! 0.18; Gaussian σ = 12 px, 0.08; surface 0.045. (A first version put the
//! low-order light at 0.5–0.7 px, 25–35 µm: half of it then left the
//! material in the pixel it entered, where no camera at this pitch can
//! tell it from surface reflection, and no lab's material scatters that
//! tightly with a forward-peaked phase function.)
//!
//! Why: the material used to have diffusion lengths of 1.2–6 px
//! (0.06–0.3 mm, short for multiple scattering) and little mass below one
//! pixel. On the default rig Nayar's fast separation then lost only 6.5 %
//! of the global light and 8, 10, 12 and 15 % of the 4-, 8-, 16- and
//! 32-cycle sinusoid amplitude, and called 1.7x the surface reflection
//! direct: milder and flatter in frequency than physically based
//! acceptance data (10 % low; 12, 18, 30 and 47 % lost; 2.1x), so the
//! simulation, scatterscan's only truth, understated the separation bias
//! (measurement-physics.md §2). With the scales above the bias has the
//! acceptance data's shape at about a third of its size: 2.8 % low; 4, 5,
//! 6 and 7 % of the amplitude lost; 1.36x (`tests/truth/separation_truth.rs`,
//! `docs/hdr-and-separation.md`; with the low-order light at 0.5–0.7 px,
//! 8.2 %; 12–24 %; 2.0x). The material is not tuned to the acceptance
//! figures: light tight enough to match them leaves the material in the
//! pixel it entered (part of the gap is also the rig's optics: the defocus
//! blur leaks direct light into the stripes' minimum). The widest
//! lobes keep within the kernel support: d = 8 px loses 4 % of its mass
//! beyond R = 64 px (9 % in the red of three bands, whose widths are 1.4x).
//!
//! How this differs from the estimator's model (eq. 8, NG = 8 Gaussians with
//! shared widths, arithmetic-mean rule): profiles are not Gaussian sums
//! (diffusion and exponential lobes, and Gaussians of widths the estimator
//! does not share across materials); the geometric-mean rule instead of the
//! arithmetic mean; material boundaries only a few pixels wide (so
//! `P_xi ≈ P_xo` is violated near them); a surface reflection the estimator
//! does not model; light from beyond the ROI; and an FFT convolution of
//! pixel-averaged continuous profiles rather than sampled Gaussians.

use crate::convolution::Convolver;
use crate::optics::Region;
use rand::{Rng, SeedableRng};
use rustfft::num_complex::Complex32;
use serde::{Deserialize, Serialize};

/// One term of a radial scattering profile; each integrates to `weight`
/// over the plane.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Lobe {
    /// Christensen–Burley normalised diffusion with shape parameter `d_px`.
    Diffusion {
        weight: f64,
        d_px: f64,
    },
    Exponential {
        weight: f64,
        length_px: f64,
    },
    Gaussian {
        weight: f64,
        sigma_px: f64,
    },
}

impl Lobe {
    pub fn weight(&self) -> f64 {
        match *self {
            Lobe::Diffusion { weight, .. }
            | Lobe::Exponential { weight, .. }
            | Lobe::Gaussian { weight, .. } => weight,
        }
    }

    fn width(&self) -> f64 {
        match *self {
            Lobe::Diffusion { d_px, .. } => d_px,
            Lobe::Exponential { length_px, .. } => length_px,
            Lobe::Gaussian { sigma_px, .. } => sigma_px,
        }
    }

    /// Density per unit area at distance `r` (pixels).
    pub fn density(&self, r: f64) -> f64 {
        use std::f64::consts::PI;
        match *self {
            Lobe::Diffusion { weight, d_px: d } => {
                weight * ((-r / d).exp() + (-r / (3.0 * d)).exp()) / (8.0 * PI * d * r.max(1e-9))
            }
            Lobe::Exponential {
                weight,
                length_px: l,
            } => weight * (-r / l).exp() / (2.0 * PI * l * l),
            Lobe::Gaussian {
                weight,
                sigma_px: s,
            } => weight * (-r * r / (2.0 * s * s)).exp() / (2.0 * PI * s * s),
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Material {
    pub name: String,
    /// Profile lobes per spectral band (1 band, or 3: R, G, B).
    pub bands: Vec<Vec<Lobe>>,
    /// Surface (direct) reflectance per band.
    pub surface_albedo: Vec<f64>,
}

impl Material {
    pub fn profile(&self, band: usize, r: f64) -> f64 {
        self.bands[band].iter().map(|l| l.density(r)).sum()
    }

    /// Total subsurface albedo of a band over the infinite plane.
    pub fn albedo(&self, band: usize) -> f64 {
        self.bands[band].iter().map(Lobe::weight).sum()
    }
}

/// A seed of the soft Voronoi layout, in sensor coordinates.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Seed {
    pub x: f64,
    pub y: f64,
    pub material: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Layout {
    pub seeds: Vec<Seed>,
    /// τ: how soft the boundaries are (pixels).
    pub softness_px: f64,
}

impl Layout {
    /// `per_material` seeds for each of `materials`, uniformly at random in
    /// the rectangle `(x, y, w, h)`.
    pub fn random(
        materials: usize,
        per_material: usize,
        area: (f64, f64, f64, f64),
        softness_px: f64,
        seed: u64,
    ) -> Self {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let (x0, y0, w, h) = area;
        let mut seeds = Vec::new();
        for _ in 0..per_material {
            for m in 0..materials {
                seeds.push(Seed {
                    x: x0 + w * rng.random::<f64>(),
                    y: y0 + h * rng.random::<f64>(),
                    material: m,
                });
            }
        }
        Layout { seeds, softness_px }
    }

    /// Material fractions at a point (they sum to 1).
    pub fn fractions(&self, x: f64, y: f64, materials: usize) -> Vec<f64> {
        let mut out = vec![0.0; materials];
        let d: Vec<f64> = self
            .seeds
            .iter()
            .map(|s| ((s.x - x).powi(2) + (s.y - y).powi(2)).sqrt())
            .collect();
        let dmin = d.iter().cloned().fold(f64::INFINITY, f64::min);
        let mut total = 0.0;
        for (s, &di) in self.seeds.iter().zip(&d) {
            let w = (-(di - dmin) / self.softness_px).exp();
            out[s.material] += w;
            total += w;
        }
        for v in &mut out {
            *v /= total;
        }
        out
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Plate {
    pub albedo: f64,
    /// Relative amplitude `u` of the plate's smooth albedo variation.
    pub nonuniformity: f64,
    /// Period `P` of that variation (pixels).
    pub period_px: f64,
}

impl Plate {
    pub fn albedo_at(&self, x: f64, y: f64) -> f64 {
        use std::f64::consts::TAU;
        self.albedo
            * (1.0
                + self.nonuniformity
                    * (TAU * x / self.period_px).sin()
                    * (TAU * y / self.period_px).sin())
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Translucent {
    pub materials: Vec<Material>,
    pub layout: Layout,
    /// R: kernels cover offsets `-R..=R` (pixels).
    pub kernel_radius_px: usize,
    /// n: midpoint samples per pixel axis when averaging profiles.
    pub kernel_supersampling: usize,
}

impl Translucent {
    /// Three materials with different profile families, blended over `area`
    /// (sensor coordinates). With `bands == 3`, red scatters wider and
    /// further than green, blue less (a typical translucent look).
    ///
    /// Scales and why: the module documentation, "Default material".
    pub fn demo(bands: usize, area: (f64, f64, f64, f64), seed: u64) -> Self {
        let base: Vec<(&str, Vec<Lobe>, f64)> = vec![
            (
                // Wax or soap: one wide diffusion lobe and low-order light.
                "milky",
                vec![
                    Lobe::Diffusion {
                        weight: 0.40,
                        d_px: 7.0,
                    },
                    Lobe::Exponential {
                        weight: 0.15,
                        length_px: 1.0,
                    },
                ],
                0.035,
            ),
            (
                // Jade-like: the most translucent, least low-order light.
                "amber",
                vec![
                    Lobe::Diffusion {
                        weight: 0.35,
                        d_px: 8.0,
                    },
                    Lobe::Gaussian {
                        weight: 0.10,
                        sigma_px: 16.0,
                    },
                    Lobe::Exponential {
                        weight: 0.10,
                        length_px: 1.2,
                    },
                ],
                0.04,
            ),
            (
                // Marble-like: dense, most of its light close to the entry.
                "dense",
                vec![
                    Lobe::Diffusion {
                        weight: 0.30,
                        d_px: 4.0,
                    },
                    Lobe::Gaussian {
                        weight: 0.18,
                        sigma_px: 1.0,
                    },
                    Lobe::Gaussian {
                        weight: 0.08,
                        sigma_px: 12.0,
                    },
                ],
                0.045,
            ),
        ];
        let (width_scale, weight_scale): (Vec<f64>, Vec<f64>) = if bands == 3 {
            (vec![1.4, 1.0, 0.7], vec![1.0, 0.85, 0.6])
        } else {
            (vec![1.0], vec![1.0])
        };
        let scale = |l: &Lobe, ws: f64, ss: f64| match *l {
            Lobe::Diffusion { weight, d_px } => Lobe::Diffusion {
                weight: weight * ss,
                d_px: d_px * ws,
            },
            Lobe::Exponential { weight, length_px } => Lobe::Exponential {
                weight: weight * ss,
                length_px: length_px * ws,
            },
            Lobe::Gaussian { weight, sigma_px } => Lobe::Gaussian {
                weight: weight * ss,
                sigma_px: sigma_px * ws,
            },
        };
        let materials = base
            .iter()
            .map(|(name, lobes, surface)| Material {
                name: name.to_string(),
                bands: width_scale
                    .iter()
                    .zip(&weight_scale)
                    .map(|(&ws, &ss)| lobes.iter().map(|l| scale(l, ws, ss)).collect())
                    .collect(),
                surface_albedo: vec![*surface; width_scale.len()],
            })
            .collect::<Vec<_>>();
        Translucent {
            layout: Layout::random(materials.len(), 4, area, 6.0, seed),
            materials,
            kernel_radius_px: 64,
            kernel_supersampling: 4,
        }
    }

    pub fn bands(&self) -> usize {
        self.materials.first().map_or(0, |m| m.bands.len())
    }

    pub(crate) fn validate(&self) -> Result<(), String> {
        let b = self.bands();
        if self.materials.is_empty() {
            return Err("scene.material.materials is empty".into());
        }
        if b != 1 && b != 3 {
            return Err(format!(
                "scene.material: {b} spectral bands; 1 or 3 are supported"
            ));
        }
        for (i, m) in self.materials.iter().enumerate() {
            if m.bands.len() != b || m.surface_albedo.len() != b {
                return Err(format!(
                    "scene.material.materials[{i}] ({}): every material needs {b} bands and {b} surface albedos",
                    m.name
                ));
            }
            for l in m.bands.iter().flatten() {
                if !(l.weight().is_finite()
                    && l.weight() >= 0.0
                    && l.width().is_finite()
                    && l.width() > 0.0)
                {
                    return Err(format!(
                        "scene.material.materials[{i}] ({}): lobe {l:?} needs weight >= 0 and width > 0",
                        m.name
                    ));
                }
            }
            if m.surface_albedo
                .iter()
                .any(|a| !(a.is_finite() && *a >= 0.0))
            {
                return Err(format!(
                    "scene.material.materials[{i}] ({}): surface_albedo must be >= 0",
                    m.name
                ));
            }
        }
        if self.layout.seeds.is_empty()
            || self
                .layout
                .seeds
                .iter()
                .any(|s| s.material >= self.materials.len())
        {
            return Err(
                "scene.material.layout: needs seeds, each naming an existing material".into(),
            );
        }
        if !(self.layout.softness_px.is_finite() && self.layout.softness_px > 0.0) {
            return Err(format!(
                "scene.material.layout.softness_px = {} must be positive",
                self.layout.softness_px
            ));
        }
        if !(1..=512).contains(&self.kernel_radius_px)
            || !(1..=16).contains(&self.kernel_supersampling)
        {
            return Err(format!(
                "scene.material: kernel_radius_px = {} must be in 1..=512 and kernel_supersampling = {} in 1..=16",
                self.kernel_radius_px, self.kernel_supersampling
            ));
        }
        Ok(())
    }

    /// The pixel-averaged kernel `K_m` of one material and band, `(2R+1)^2`
    /// samples, row-major, centre in the middle.
    pub fn discrete_kernel(&self, material: usize, band: usize) -> Vec<f64> {
        let r = self.kernel_radius_px as i64;
        let side = (2 * r + 1) as usize;
        let m = &self.materials[material];
        let mut k = vec![0.0; side * side];
        for dy in -r..=r {
            for dx in -r..=r {
                let n = if dx.abs() <= 1 && dy.abs() <= 1 {
                    8 * self.kernel_supersampling
                } else {
                    self.kernel_supersampling
                };
                let mut s = 0.0;
                for b in 0..n {
                    let y = dy as f64 - 0.5 + (b as f64 + 0.5) / n as f64;
                    for a in 0..n {
                        let x = dx as f64 - 0.5 + (a as f64 + 0.5) / n as f64;
                        s += m.profile(band, (x * x + y * y).sqrt());
                    }
                }
                k[(dy + r) as usize * side + (dx + r) as usize] = s / (n * n) as f64;
            }
        }
        k
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    pub plate: Plate,
    pub material: Translucent,
}

/// Which object is in front of the camera.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Target {
    Plate,
    Material,
}

/// The material's transport precomputed for one ROI: fractions and
/// surface albedo over the input region, kernel spectra per band and pair.
pub(crate) struct MaterialTransport {
    roi: Region,
    input: Region,
    conv: Convolver,
    /// `α_m` over the input region.
    alpha: Vec<Vec<f32>>,
    /// `ρs` per band over the ROI.
    surface: Vec<Vec<f32>>,
    /// Per band, `K̂_mn` for `m <= n` at index `pair(m, n)`.
    spectra: Vec<Vec<Vec<f32>>>,
    materials: usize,
}

fn pair(m: usize, n: usize) -> (usize, usize) {
    if m <= n {
        (m, n)
    } else {
        (n, m)
    }
}

impl MaterialTransport {
    pub(crate) fn new(t: &Translucent, roi: Region) -> Self {
        let r = t.kernel_radius_px;
        let input = roi.grow(r);
        let conv = Convolver::new(input.width, input.height);
        let mcount = t.materials.len();
        let mut alpha = vec![Vec::with_capacity(input.len()); mcount];
        for i in 0..input.len() {
            let (x, y) = input.centre(i);
            for (m, f) in t.layout.fractions(x, y, mcount).into_iter().enumerate() {
                alpha[m].push(f as f32);
            }
        }
        let bands = t.bands();
        let surface = (0..bands)
            .map(|b| {
                let full: Vec<f32> = (0..input.len())
                    .map(|i| {
                        (0..mcount)
                            .map(|m| alpha[m][i] * t.materials[m].surface_albedo[b] as f32)
                            .sum()
                    })
                    .collect();
                input.crop(&full, &roi)
            })
            .collect();
        let spectra = (0..bands)
            .map(|b| {
                let kernels: Vec<Vec<f64>> = (0..mcount).map(|m| t.discrete_kernel(m, b)).collect();
                let mut out = Vec::new();
                for m in 0..mcount {
                    for n in m..mcount {
                        let k: Vec<f64> = kernels[m]
                            .iter()
                            .zip(&kernels[n])
                            .map(|(a, b)| (a * b).sqrt())
                            .collect();
                        out.push(conv.kernel_spectrum(&k, r));
                    }
                }
                out
            })
            .collect();
        MaterialTransport {
            roi,
            input,
            conv,
            alpha,
            surface,
            spectra,
            materials: mcount,
        }
    }

    pub(crate) fn input_region(&self) -> Region {
        self.input
    }

    pub(crate) fn bands(&self) -> usize {
        self.surface.len()
    }

    fn spectrum(&self, band: usize, m: usize, n: usize) -> &[f32] {
        let (a, b) = pair(m, n);
        // Index of (a, b), a <= b, in the upper-triangle enumeration.
        let idx = a * self.materials - a * (a + 1) / 2 + b;
        &self.spectra[band][idx]
    }

    /// Subsurface radiance per band over the ROI, from the irradiance over
    /// the input region.
    pub(crate) fn subsurface(&self, irradiance: &[f32]) -> Vec<Vec<f32>> {
        let mc = self.materials;
        let weighted: Vec<Vec<f32>> = self
            .alpha
            .iter()
            .map(|a| a.iter().zip(irradiance).map(|(a, e)| a * e).collect())
            .collect();
        let mut spectra: Vec<Vec<Complex32>> = Vec::with_capacity(mc);
        for chunk in weighted.chunks(2) {
            let (sa, sb) = self
                .conv
                .forward_real_pair(&chunk[0], chunk.get(1).map(|v| v.as_slice()));
            spectra.push(sa);
            if let Some(sb) = sb {
                spectra.push(sb);
            }
        }
        (0..self.bands())
            .map(|band| {
                let per_n: Vec<Vec<Complex32>> = (0..mc)
                    .map(|n| {
                        let mut acc = vec![Complex32::new(0.0, 0.0); self.conv.len()];
                        for (m, am) in spectra.iter().enumerate() {
                            let k = self.spectrum(band, m, n);
                            for ((o, z), &g) in acc.iter_mut().zip(am).zip(k) {
                                *o += z * g;
                            }
                        }
                        acc
                    })
                    .collect();
                let mut out = vec![0f32; self.roi.len()];
                let mut it = per_n.into_iter().enumerate();
                while let Some((n0, s0)) = it.next() {
                    let next = it.next();
                    let (sn1, s1) = match next {
                        Some((n1, s1)) => (Some(n1), Some(s1)),
                        None => (None, None),
                    };
                    let (o0, o1) = self.conv.inverse_real_pair(s0, s1);
                    self.accumulate(&mut out, n0, &o0);
                    if let (Some(n1), Some(o1)) = (sn1, o1) {
                        self.accumulate(&mut out, n1, &o1);
                    }
                }
                out
            })
            .collect()
    }

    /// `out += α_n ⊙ conv` over the ROI.
    fn accumulate(&self, out: &mut [f32], n: usize, conv: &[f32]) {
        let ox = (self.roi.x0 - self.input.x0) as usize;
        let oy = (self.roi.y0 - self.input.y0) as usize;
        let w = self.input.width;
        for y in 0..self.roi.height {
            let row = (oy + y) * w + ox;
            let a = &self.alpha[n][row..row + self.roi.width];
            let c = &conv[row..row + self.roi.width];
            for ((o, &a), &c) in out[y * self.roi.width..(y + 1) * self.roi.width]
                .iter_mut()
                .zip(a)
                .zip(c)
            {
                *o += a * c;
            }
        }
    }

    /// Surface reflection per band over the ROI.
    pub(crate) fn direct(&self, irradiance: &[f32]) -> Vec<Vec<f32>> {
        let e = self.input.crop(irradiance, &self.roi);
        self.surface
            .iter()
            .map(|s| s.iter().zip(&e).map(|(s, e)| s * e).collect())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn single(lobes: Vec<Lobe>, radius: usize) -> Translucent {
        Translucent {
            materials: vec![Material {
                name: "one".into(),
                bands: vec![lobes],
                surface_albedo: vec![0.1],
            }],
            layout: Layout {
                seeds: vec![Seed {
                    x: 0.0,
                    y: 0.0,
                    material: 0,
                }],
                softness_px: 5.0,
            },
            kernel_radius_px: radius,
            kernel_supersampling: 4,
        }
    }

    /// Trapezoidal ∫ 2πr P(r) dr, independent of the pixel discretisation.
    fn radial_mass(l: &Lobe, rmax: f64) -> f64 {
        let n = 200_000;
        let h = rmax / n as f64;
        (1..n)
            .map(|i| {
                let r = i as f64 * h;
                2.0 * std::f64::consts::PI * r * l.density(r) * h
            })
            .sum()
    }

    #[test]
    fn lobes_integrate_to_their_weight() {
        for l in [
            Lobe::Diffusion {
                weight: 0.7,
                d_px: 2.0,
            },
            Lobe::Exponential {
                weight: 0.3,
                length_px: 1.5,
            },
            Lobe::Gaussian {
                weight: 0.5,
                sigma_px: 3.0,
            },
        ] {
            let m = radial_mass(&l, 400.0);
            assert!((m - l.weight()).abs() < 2e-3 * l.weight(), "{l:?}: {m}");
        }
    }

    #[test]
    fn discrete_kernel_holds_the_mass_inside_its_support() {
        // A Gaussian well inside R keeps all its mass; a heavy diffusion tail
        // loses what lies beyond R, as documented.
        let g = single(
            vec![Lobe::Gaussian {
                weight: 0.6,
                sigma_px: 2.0,
            }],
            16,
        );
        let s: f64 = g.discrete_kernel(0, 0).iter().sum();
        // (Midpoint rule: O(h²) per pixel, 1e-3 relative here.)
        assert!((s - 0.6).abs() < 6e-4, "{s}");
        let d = single(
            vec![Lobe::Diffusion {
                weight: 1.0,
                d_px: 3.0,
            }],
            20,
        );
        let s: f64 = d.discrete_kernel(0, 0).iter().sum();
        // The square support lies between the discs of radius R and R√2; a
        // disc of radius ρ keeps 1 - 0.75 e^{-ρ/3d} - 0.25 e^{-ρ/d}.
        let disc = |rho: f64| 1.0 - 0.75 * (-rho / 9.0).exp() - 0.25 * (-rho / 3.0).exp();
        let (lo, hi) = (disc(20.0), disc(20.0 * 2f64.sqrt()));
        assert!(
            s > lo - 0.01 && s < hi + 0.01 && s < 1.0,
            "{s} vs {lo}..{hi}"
        );
    }

    #[test]
    fn fractions_sum_to_one_and_are_pure_near_seeds() {
        let l = Layout {
            seeds: vec![
                Seed {
                    x: 0.0,
                    y: 0.0,
                    material: 0,
                },
                Seed {
                    x: 100.0,
                    y: 0.0,
                    material: 1,
                },
            ],
            softness_px: 3.0,
        };
        let f = l.fractions(5.0, 0.0, 2);
        assert!((f[0] + f[1] - 1.0).abs() < 1e-12);
        assert!(f[0] > 0.999_999);
        let mid = l.fractions(50.0, 3.0, 2);
        assert!((mid[0] - 0.5).abs() < 1e-9);
    }

    /// Direct summation of `Σ_m Σ_n α_m(xi) α_n(xo) sqrt(K_m K_n)(xo - xi)
    /// E(xi)` against the FFT path, on a small two-material scene with an
    /// irregular irradiance.
    #[test]
    fn transport_matches_direct_summation() {
        let t = Translucent {
            materials: vec![
                Material {
                    name: "a".into(),
                    bands: vec![vec![Lobe::Gaussian {
                        weight: 0.5,
                        sigma_px: 1.5,
                    }]],
                    surface_albedo: vec![0.05],
                },
                Material {
                    name: "b".into(),
                    bands: vec![vec![Lobe::Diffusion {
                        weight: 0.6,
                        d_px: 2.0,
                    }]],
                    surface_albedo: vec![0.02],
                },
            ],
            layout: Layout {
                seeds: vec![
                    Seed {
                        x: 8.0,
                        y: 10.0,
                        material: 0,
                    },
                    Seed {
                        x: 20.0,
                        y: 14.0,
                        material: 1,
                    },
                ],
                softness_px: 2.0,
            },
            kernel_radius_px: 6,
            kernel_supersampling: 3,
        };
        let roi = Region {
            x0: 4,
            y0: 5,
            width: 19,
            height: 13,
        };
        let tr = MaterialTransport::new(&t, roi);
        let input = tr.input_region();
        let e: Vec<f32> = (0..input.len())
            .map(|i| ((i * 7919) % 13) as f32 * 0.1)
            .collect();
        let got = tr.subsurface(&e);
        let k: Vec<Vec<f64>> = (0..2).map(|m| t.discrete_kernel(m, 0)).collect();
        let side = 13;
        let frac = |x: f64, y: f64| t.layout.fractions(x, y, 2);
        for oy in 0..roi.height {
            for ox in 0..roi.width {
                let xo = (roi.x0 + ox as i64) as f64 + 0.5;
                let yo = (roi.y0 + oy as i64) as f64 + 0.5;
                let fo = frac(xo, yo);
                let mut want = 0.0;
                for dy in -6i64..=6 {
                    for dx in -6i64..=6 {
                        let ix = (ox as i64 + 6 - dx) as usize;
                        let iy = (oy as i64 + 6 - dy) as usize;
                        let ei = e[iy * input.width + ix] as f64;
                        let fi = frac(xo - dx as f64, yo - dy as f64);
                        let ki = ((dy + 6) as usize) * side + (dx + 6) as usize;
                        for m in 0..2 {
                            for n in 0..2 {
                                want += fi[m] * fo[n] * (k[m][ki] * k[n][ki]).sqrt() * ei;
                            }
                        }
                    }
                }
                let g = got[0][oy * roi.width + ox] as f64;
                assert!(
                    (g - want).abs() < 1e-4 * (1.0 + want),
                    "({ox},{oy}): {g} vs {want}"
                );
            }
        }
        let d = tr.direct(&e);
        let (ox, oy) = (3, 2);
        let fo = frac((roi.x0 + 3) as f64 + 0.5, (roi.y0 + 2) as f64 + 0.5);
        let ei = e[(oy + 6) * input.width + ox + 6] as f64;
        let want = (fo[0] * 0.05 + fo[1] * 0.02) * ei;
        assert!((d[0][oy * roi.width + ox] as f64 - want).abs() < 1e-6);
    }

    #[test]
    fn plate_variation_is_as_documented() {
        let p = Plate {
            albedo: 0.9,
            nonuniformity: 0.01,
            period_px: 100.0,
        };
        assert!((p.albedo_at(25.0, 25.0) - 0.9 * 1.01).abs() < 1e-12);
        assert!((p.albedo_at(0.0, 40.0) - 0.9).abs() < 1e-12);
    }
}
