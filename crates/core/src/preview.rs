//! Previews: linear images as 8-bit sRGB PNGs a person can look at (in a
//! file browser, the console, `render`'s output). Pure: planes in, bytes
//! out. A preview maps 0 to black and a stated `white` value to white on
//! the sRGB curve, clipping above it, so what it shows is readable back
//! from its scale.

use crate::estimator::relight::{relight_planes, RelightError, ScatteringModel};
use crate::image::Plane;
use serde::Serialize;

#[derive(Debug, thiserror::Error)]
pub enum PreviewError {
    #[error("a preview needs 1 (grey) or 3 (RGB) images of one size, got {0}")]
    Shape(String),
    #[error("encoding the PNG: {0}")]
    Png(#[from] png::EncodingError),
    #[error("relighting the preview: {0}")]
    Relight(#[from] RelightError),
}

/// How to read one preview: what it shows, in which unit, and the value
/// shown as white (0 is black; the sRGB curve in between).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Scale {
    pub quantity: String,
    pub unit: &'static str,
    pub white: f32,
}

/// One preview image: its file name, PNG bytes and scale.
pub struct Preview {
    pub name: String,
    pub png: Vec<u8>,
    pub scale: Scale,
}

/// The previews of an estimate, one model per colour channel (`Y`, or
/// `R`, `G`, `B`): the total albedo `Σ W_h` and the surface reflectance
/// `ρ` (where fitted) on a fixed scale of 1 so sessions compare, the
/// subsurface image under uniform unit light (what a flood relights to),
/// each Gaussian's weight map on its own scale, and the fit's residual
/// map (`residuals`, one per channel, [`crate::estimator::Estimate::residual`])
/// on its own scale.
pub fn estimate_previews(
    models: &[ScatteringModel],
    residuals: &[Plane<f32>],
) -> Result<Vec<Preview>, PreviewError> {
    let Some(first) = models.first() else {
        return Err(PreviewError::Shape("no colour channel".into()));
    };
    let (w, h) = (first.width(), first.height());
    let per_channel = |f: &dyn Fn(&ScatteringModel) -> Plane<f32>| -> Vec<Plane<f32>> {
        models.iter().map(f).collect()
    };
    let fraction = "fraction of the incident light";
    let mut out = Vec::new();
    let mut add = |name: String, images: Vec<Plane<f32>>, quantity: String, unit, white| {
        let png = png(&images, white)?;
        let scale = Scale {
            quantity,
            unit,
            white,
        };
        out.push(Preview { name, png, scale });
        Ok::<(), PreviewError>(())
    };
    let albedo = per_channel(&|m| sum(&m.weights, w, h));
    add(
        "albedo.png".into(),
        albedo,
        "total albedo, sum of the Gaussians' weights".into(),
        fraction,
        1.0,
    )?;
    let rho: Vec<Plane<f32>> = models.iter().filter_map(|m| m.surface.clone()).collect();
    if rho.len() == models.len() {
        add(
            "rho.png".into(),
            rho,
            "surface reflectance".into(),
            fraction,
            1.0,
        )?;
    }
    let unit_light = vec![Plane {
        width: w,
        height: h,
        data: vec![1.0; w * h],
    }];
    let relit = models
        .iter()
        .map(|m| Ok(relight_planes(m, &unit_light)?.remove(0)))
        .collect::<Result<Vec<_>, PreviewError>>()?;
    add(
        "relit-uniform.png".into(),
        relit,
        "subsurface light under uniform unit light".into(),
        "irradiance = 1",
        1.0,
    )?;
    for (g, sigma) in first.sigmas_px.iter().enumerate() {
        let weights = per_channel(&|m| m.weights[g].clone());
        let white = white_point(&weights);
        let quantity = format!("weight of Gaussian {g} (sigma {sigma:.3} px)");
        add(format!("w{g}.png"), weights, quantity, fraction, white)?;
    }
    if residuals.len() != models.len() {
        return Err(PreviewError::Shape(format!(
            "{} residual maps for {} colour channels",
            residuals.len(),
            models.len()
        )));
    }
    let white = white_point(residuals);
    add(
        "residual.png".into(),
        residuals.to_vec(),
        "fit residual per pixel: RMS over the patterns, relative to the RMS observation (invalid pixels black)".into(),
        "fraction of the RMS observed light",
        white,
    )?;
    Ok(out)
}

fn zeros(width: usize, height: usize) -> Plane<f32> {
    Plane {
        width,
        height,
        data: vec![0.0; width * height],
    }
}

fn sum(planes: &[Plane<f32>], width: usize, height: usize) -> Plane<f32> {
    let mut total = zeros(width, height);
    for p in planes {
        for (t, v) in total.data.iter_mut().zip(&p.data) {
            *t += v;
        }
    }
    total
}

/// What a preview shows as white: the 99.5th percentile of all values
/// (the value of rank ⌈0.995 n⌉ in ascending order), or the maximum if that
/// is not positive, or 1 for an all-black image.
pub fn white_point(images: &[Plane<f32>]) -> f32 {
    let mut v: Vec<f32> = images
        .iter()
        .flat_map(|p| p.data.iter().copied())
        .filter(|v| v.is_finite())
        .collect();
    if v.is_empty() {
        return 1.0;
    }
    let rank = ((0.995 * v.len() as f64).ceil() as usize).clamp(1, v.len());
    // One order statistic and the maximum: a selection, not a sort.
    let (_, &mut at_rank, above) = v.select_nth_unstable_by(rank - 1, f32::total_cmp);
    let max = above.iter().copied().fold(at_rank, f32::max);
    [at_rank, max, 1.0]
        .into_iter()
        .find(|w| *w > 0.0)
        .unwrap_or(1.0)
}

/// Linear [0, 1] to the sRGB transfer curve, 8 bit; NaN is black.
fn srgb8(v: f32) -> u8 {
    let v = if v.is_nan() { 0.0 } else { v.clamp(0.0, 1.0) };
    let e = if v <= 0.003_130_8 {
        12.92 * v
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    };
    (e * 255.0).round() as u8
}

/// `images` (one: grey, three: RGB) with `white` shown as white, as PNG
/// bytes.
pub fn png(images: &[Plane<f32>], white: f32) -> Result<Vec<u8>, PreviewError> {
    let shape = || {
        let sizes: Vec<String> = images
            .iter()
            .map(|p| format!("{}x{}", p.width, p.height))
            .collect();
        PreviewError::Shape(format!("[{}]", sizes.join(", ")))
    };
    let first = images.first().ok_or_else(shape)?;
    let (w, h) = (first.width, first.height);
    let consistent = images
        .iter()
        .all(|p| p.width == w && p.height == h && p.data.len() == w * h);
    if !(images.len() == 1 || images.len() == 3) || !consistent || w == 0 || h == 0 {
        return Err(shape());
    }
    let (pw, ph) = (
        u32::try_from(w).map_err(|_| shape())?,
        u32::try_from(h).map_err(|_| shape())?,
    );
    let mut data = Vec::with_capacity(w * h * images.len());
    for i in 0..w * h {
        data.extend(images.iter().map(|p| srgb8(p.data[i] / white)));
    }
    let color = if images.len() == 3 {
        png::ColorType::Rgb
    } else {
        png::ColorType::Grayscale
    };
    Ok(encode_srgb8(
        (pw, ph),
        color,
        &data,
        png::Compression::Default,
    )?)
}

/// 8-bit sRGB samples (`color`: grey or RGB, row-major) as PNG bytes.
pub fn encode_srgb8(
    (width, height): (u32, u32),
    color: png::ColorType,
    data: &[u8],
    compression: png::Compression,
) -> Result<Vec<u8>, png::EncodingError> {
    let mut bytes = Vec::new();
    let mut encoder = png::Encoder::new(&mut bytes, width, height);
    encoder.set_color(color);
    encoder.set_depth(png::BitDepth::Eight);
    encoder.set_compression(compression);
    encoder.set_source_srgb(png::SrgbRenderingIntent::Perceptual);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(data)?;
    writer.finish()?;
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode(bytes: &[u8]) -> (png::OutputInfo, Vec<u8>) {
        let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
            .read_info()
            .unwrap();
        let mut buf = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).unwrap();
        buf.truncate(info.buffer_size());
        (info, buf)
    }

    #[test]
    fn zero_is_black_white_is_white_and_the_curve_is_srgb() {
        let p = Plane {
            width: 4,
            height: 1,
            data: vec![0.0, 0.5, 2.0, 4.0],
        };
        let (info, px) = decode(&png(std::slice::from_ref(&p), 2.0).unwrap());
        assert_eq!((info.width, info.height), (4, 1));
        assert_eq!(info.color_type, png::ColorType::Grayscale);
        // 0.25 of white: sRGB 1.055·0.25^(1/2.4) − 0.055 = 0.5371 → 137.
        assert_eq!(px, vec![0, 137, 255, 255]);
    }

    #[test]
    fn three_planes_are_rgb_and_bad_shapes_are_errors() {
        let plane = |v: f32| Plane {
            width: 2,
            height: 2,
            data: vec![v; 4],
        };
        let (info, px) = decode(&png(&[plane(1.0), plane(0.0), plane(1.0)], 1.0).unwrap());
        assert_eq!(info.color_type, png::ColorType::Rgb);
        assert_eq!(&px[..3], &[255, 0, 255]);
        assert!(matches!(png(&[], 1.0), Err(PreviewError::Shape(_))));
        assert!(matches!(
            png(&[plane(1.0), plane(1.0)], 1.0),
            Err(PreviewError::Shape(_))
        ));
        let odd = Plane {
            width: 3,
            height: 1,
            data: vec![0.0; 3],
        };
        assert!(matches!(
            png(&[plane(1.0), plane(1.0), odd], 1.0),
            Err(PreviewError::Shape(_))
        ));
    }

    fn model(w: usize, h: usize) -> ScatteringModel {
        ScatteringModel {
            sigmas_px: vec![2.0, 0.5],
            weights: vec![Plane::filled(w, h, 0.25), Plane::filled(w, h, 0.5)],
            surface: None,
        }
    }

    #[test]
    fn an_estimate_previews_its_albedo_weights_and_residual_with_their_scales() {
        let residual = Plane {
            width: 4,
            height: 2,
            data: vec![0.0, 0.01, 0.02, 0.04, 0.0, 0.0, 0.04, f32::NAN],
        };
        let previews = estimate_previews(&[model(4, 2)], std::slice::from_ref(&residual)).unwrap();
        let names: Vec<&str> = previews.iter().map(|p| p.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "albedo.png",
                "relit-uniform.png",
                "w0.png",
                "w1.png",
                "residual.png"
            ]
        );
        let albedo = &previews[0];
        assert_eq!(albedo.scale.white, 1.0);
        // 0.25 + 0.5 of the incident light: sRGB(0.75) = 0.8808 → 225.
        assert!(decode(&albedo.png).1.iter().all(|&v| v == 225));
        let res = &previews[4];
        assert_eq!(res.scale.unit, "fraction of the RMS observed light");
        // The largest finite value is white; an invalid pixel is black.
        assert_eq!(res.scale.white, 0.04);
        let (info, px) = decode(&res.png);
        assert_eq!((info.width, info.height), (4, 2));
        assert_eq!(px[3], 255);
        assert_eq!(px[7], 0);
        assert!(px[1] > 0 && px[1] < px[2]);
    }

    #[test]
    fn residual_maps_must_match_the_colour_channels() {
        let res = Plane::filled(4, 2, 0.01f32);
        assert!(matches!(
            estimate_previews(&[model(4, 2)], &[res.clone(), res]),
            Err(PreviewError::Shape(_))
        ));
    }

    #[test]
    fn the_white_point_ignores_a_few_hot_pixels_and_non_finite_values() {
        let mut data: Vec<f32> = (0..1000).map(|i| i as f32 / 1000.0).collect();
        data[10] = 1e6;
        data[11] = f32::NAN;
        let p = Plane {
            width: 1000,
            height: 1,
            data,
        };
        let w = white_point(&[p]);
        assert!((0.99..=1.0).contains(&w), "{w}");
        assert_eq!(white_point(&[]), 1.0);
    }
}
