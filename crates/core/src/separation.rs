//! Fast direct/global separation (Nayar et al. 2006) of the 4 HDR images of
//! one estimation pattern under the shifted square waves.
//!
//! Pure, per pixel, in floating point (integer `2·min` or `max - black`
//! wrap). With 50% duty and shifts 0/90/180/270 every projector pixel is lit
//! in exactly two of the four images (see `patterns::SeparationPattern`),
//! so per camera pixel the maximum saw the direct light and the minimum did
//! not. Projector black leaks a fraction `beta` of white:
//!
//! ```text
//! max = d + (1 + β)·g/2        min = β·d + (1 + β)·g/2
//! direct = (max - min) / (1 - β)        global = 2·(min - β·max) / (1 - β²)
//! ```
//!
//! Where the global light is not smooth at the stripe period the split is
//! biased (docs/hdr-and-separation.md, measurement-physics.md §2).

use crate::hdr::{Channel, HdrImage, PixelState};
use crate::image::Plane;
use serde::{Deserialize, Serialize};

/// Direct and global components of one channel. Invalid pixels (any input
/// invalid) hold NaN in both planes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SeparatedChannel {
    pub channel: Channel,
    pub direct: Plane<f32>,
    /// Not clamped at 0: noise around a dark pixel stays unbiased.
    pub global: Plane<f32>,
    pub valid: Plane<bool>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Separated {
    pub width: usize,
    pub height: usize,
    pub channels: Vec<SeparatedChannel>,
}

impl Separated {
    pub fn channel(&self, channel: Channel) -> Option<&SeparatedChannel> {
        self.channels.iter().find(|c| c.channel == channel)
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SeparationError {
    #[error("projector black leakage beta = {0} must lie in [0, 1)")]
    InvalidBeta(f64),
    #[error("separation needs the 4 HDR images of one estimation pattern (shifts 0, 90, 180, 270), got {0}")]
    WrongCount(usize),
    #[error("HDR image {index} is {got}, but image 0 is {expected}")]
    Mismatch {
        index: usize,
        got: String,
        expected: String,
    },
}

fn shape(image: &HdrImage) -> String {
    let names: Vec<&str> = image.channels.iter().map(|c| c.channel.name()).collect();
    format!("{}x{} [{}]", image.width, image.height, names.join(","))
}

/// Separates the 4 images (any order) of one estimation pattern's
/// separation group, with projector black leakage `beta` (black / white).
pub fn separate(images: &[HdrImage], beta: f64) -> Result<Separated, SeparationError> {
    if !(0.0..1.0).contains(&beta) {
        return Err(SeparationError::InvalidBeta(beta));
    }
    if images.len() != 4 {
        return Err(SeparationError::WrongCount(images.len()));
    }
    let first = &images[0];
    for (index, image) in images.iter().enumerate() {
        let consistent = image.width == first.width
            && image.height == first.height
            && image.channels.len() == first.channels.len()
            && image.channels.iter().zip(&first.channels).all(|(a, b)| {
                a.channel == b.channel
                    && a.radiance.data.len() == first.width * first.height
                    && a.state.data.len() == first.width * first.height
            });
        if !consistent {
            return Err(SeparationError::Mismatch {
                index,
                got: shape(image),
                expected: shape(first),
            });
        }
    }

    let n = first.width * first.height;
    let channels = (0..first.channels.len())
        .map(|c| {
            let mut direct = Vec::with_capacity(n);
            let mut global = Vec::with_capacity(n);
            let mut valid = Vec::with_capacity(n);
            for i in 0..n {
                let ok = images
                    .iter()
                    .all(|im| im.channels[c].state.data[i] == PixelState::Ok);
                let (d, g) = if ok {
                    let values = images
                        .iter()
                        .map(|im| f64::from(im.channels[c].radiance.data[i]));
                    let max = values.clone().fold(f64::NEG_INFINITY, f64::max);
                    let min = values.fold(f64::INFINITY, f64::min);
                    direct_global(max, min, beta)
                } else {
                    (f64::NAN, f64::NAN)
                };
                direct.push(d as f32);
                global.push(g as f32);
                valid.push(ok);
            }
            let plane = |data| Plane {
                width: first.width,
                height: first.height,
                data,
            };
            SeparatedChannel {
                channel: first.channels[c].channel,
                direct: plane(direct),
                global: plane(global),
                valid: Plane {
                    width: first.width,
                    height: first.height,
                    data: valid,
                },
            }
        })
        .collect();
    Ok(Separated {
        width: first.width,
        height: first.height,
        channels,
    })
}

/// (direct, global) from the brightest and darkest of the shifted images.
fn direct_global(max: f64, min: f64, beta: f64) -> (f64, f64) {
    let direct = (max - min) / (1.0 - beta);
    let global = 2.0 * (min - beta * max) / (1.0 - beta * beta);
    (direct, global)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hdr::HdrChannel;

    const W: usize = 24;
    const H: usize = 10;

    fn truth(x: usize, y: usize) -> (f64, f64) {
        // Direct and global vary independently over the image, with a dark
        // corner where global is tiny.
        let d = 50.0 + 40.0 * x as f64 + 3.0 * y as f64;
        let g = 0.5 + 120.0 * (y as f64 / H as f64) + 7.0 * ((x * 5) % 11) as f64;
        (d, g)
    }

    /// The 4 images of the image formation: under shift k, projector pixel
    /// columns with (x + k) mod 4 < 2 are lit (period 4, 90° = 1 px); a lit
    /// pixel gets all its direct light, an unlit one β of it; half the
    /// projector is at 1 and half at β, so global gets (1 + β)/2 of g.
    fn images(beta: f64) -> Vec<HdrImage> {
        (0..4)
            .map(|k| {
                let radiance = Plane::from_fn(W, H, |x, y| {
                    let (d, g) = truth(x, y);
                    let lit = (x + k) % 4 < 2;
                    let direct = if lit { d } else { beta * d };
                    (direct + 0.5 * (1.0 + beta) * g) as f32
                });
                HdrImage {
                    width: W,
                    height: H,
                    channels: vec![HdrChannel {
                        channel: Channel::Y,
                        radiance,
                        variance: Plane::filled(W, H, 1.0),
                        usable: Plane::filled(W, H, 5),
                        state: Plane::filled(W, H, PixelState::Ok),
                    }],
                }
            })
            .collect()
    }

    #[test]
    fn recovers_direct_and_global_with_leakage() {
        let beta = 0.08;
        let out = separate(&images(beta), beta).unwrap();
        let y = out.channel(Channel::Y).unwrap();
        for yy in 0..H {
            for x in 0..W {
                let (d, g) = truth(x, yy);
                assert!(y.valid.get(x, yy));
                let (gd, gg) = (y.direct.get(x, yy) as f64, y.global.get(x, yy) as f64);
                assert!(
                    (gd / d - 1.0).abs() < 0.01,
                    "direct at {x},{yy}: {gd} vs {d}"
                );
                assert!(
                    (gg / g - 1.0).abs() < 0.01,
                    "global at {x},{yy}: {gg} vs {g}"
                );
            }
        }
        // Ignoring the leakage (β = 0: global = 2·min) would overstate the
        // global light by far more than the tolerance.
        let naive = separate(&images(beta), 0.0).unwrap();
        let (d, g) = truth(20, 1);
        let naive_global = naive.channels[0].global.get(20, 1) as f64;
        assert!(naive_global > g + 1.5 * beta * d, "{naive_global} vs {g}");
    }

    #[test]
    fn without_leakage_it_is_nayars_max_minus_min_and_twice_min() {
        let out = separate(&images(0.0), 0.0).unwrap();
        let (d, g) = truth(5, 7);
        assert!((out.channels[0].direct.get(5, 7) as f64 - d).abs() < 1e-3);
        assert!((out.channels[0].global.get(5, 7) as f64 - g).abs() < 1e-3);
    }

    /// The protocol's products light the stripes at the sinusoid's level s,
    /// not at white, while black still leaks β of white. Subtracting a
    /// projector-black dark bracket leaves stripes at (1-β)·s and black at 0,
    /// so β = 0 gives the components under (1-β)·s: what a dark-subtracted
    /// reference plate measures as that pattern's irradiance.
    #[test]
    fn dark_subtracted_products_separate_with_zero_beta() {
        let beta = 0.06;
        let s = 0.3; // the sinusoid's value at this pixel
        let (d, g) = (80.0, 200.0); // responses to full white
        let shots: Vec<HdrImage> = (0..4)
            .map(|k| {
                let lit = k < 2;
                let level = if lit { beta + (1.0 - beta) * s } else { beta };
                // Half the stripes at the lit level, half at black.
                let global = g * 0.5 * ((beta + (1.0 - beta) * s) + beta);
                let dark = beta * (d + g);
                let value = level * d + global - dark;
                let mut img = images(0.0).swap_remove(0);
                img.channels[0].radiance = Plane::filled(W, H, value as f32);
                img
            })
            .collect();
        let out = separate(&shots, 0.0).unwrap();
        let want_d = (1.0 - beta) * s * d;
        let want_g = (1.0 - beta) * s * g;
        let y = &out.channels[0];
        assert!((y.direct.get(0, 0) as f64 / want_d - 1.0).abs() < 1e-4);
        assert!((y.global.get(0, 0) as f64 / want_g - 1.0).abs() < 1e-4);
    }

    #[test]
    fn invalid_inputs_make_invalid_outputs() {
        let mut imgs = images(0.05);
        imgs[2].channels[0].state.set(3, 1, PixelState::Saturated);
        imgs[0].channels[0].state.set(9, 4, PixelState::NoSignal);
        let out = separate(&imgs, 0.05).unwrap();
        let y = &out.channels[0];
        for (x, yy) in [(3, 1), (9, 4)] {
            assert!(!y.valid.get(x, yy));
            assert!(y.direct.get(x, yy).is_nan() && y.global.get(x, yy).is_nan());
        }
        assert_eq!(y.valid.data.iter().filter(|&&v| !v).count(), 2);
    }

    #[test]
    fn bad_arguments_are_errors() {
        for beta in [-0.01, 1.0, 1.5, f64::NAN] {
            assert!(matches!(
                separate(&images(0.0), beta),
                Err(SeparationError::InvalidBeta(_))
            ));
        }
        assert_eq!(
            separate(&images(0.0)[..3], 0.0),
            Err(SeparationError::WrongCount(3))
        );
        let mut imgs = images(0.0);
        imgs[3].width = 12;
        let err = separate(&imgs, 0.0).unwrap_err();
        assert!(matches!(err, SeparationError::Mismatch { index: 3, .. }));
        assert!(err.to_string().contains("12x10 [Y]"), "{err}");
        let mut imgs = images(0.0);
        imgs[1].channels[0].channel = Channel::R;
        assert!(matches!(
            separate(&imgs, 0.0),
            Err(SeparationError::Mismatch { index: 1, .. })
        ));
    }
}
