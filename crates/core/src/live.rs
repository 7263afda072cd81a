//! What the console's live view shows of one camera frame: its statistics
//! (histogram, clipped fractions, a focus figure) and an 8-bit picture of
//! it with the clipped pixels painted. Pure: a frame in, numbers and PNG
//! bytes out; taking the frame is the service's (`Service::live_frame`).

use crate::frame::RawFrame;
use crate::preview;
use serde::Serialize;

/// Bins of [`FrameStats::histogram`], equal widths over the format's range.
pub const HISTOGRAM_BINS: usize = 64;

/// A pixel below this fraction of full scale is under-exposed: its signal
/// is within a few percent of the noise floor, where the HDR merge trusts
/// it least.
pub const UNDEREXPOSED_LEVEL: f64 = 0.02;

/// Overlay colours: saturated pixels red, under-exposed ones blue, so that
/// neither can be mistaken for a bright or dark part of a grey scene.
const SATURATED_RGB: [u8; 3] = [255, 0, 0];
const UNDEREXPOSED_RGB: [u8; 3] = [0, 90, 255];

#[derive(Debug, thiserror::Error)]
pub enum LiveError {
    #[error("frame of {width}x{height} carries {samples} samples")]
    Shape {
        width: usize,
        height: usize,
        samples: usize,
    },
    #[error("encoding the live frame as PNG: {0}")]
    Png(#[from] png::EncodingError),
}

/// What the live view reports of one frame.
#[derive(Clone, Debug, PartialEq, Serialize, utoipa::ToSchema)]
pub struct FrameStats {
    pub width: usize,
    pub height: usize,
    /// Full scale of the pixel format (DN).
    pub max_value: u16,
    /// Mean sample as a fraction of full scale.
    pub mean: f64,
    /// Fraction of pixels at full scale.
    pub saturated_fraction: f64,
    /// Fraction of pixels below [`UNDEREXPOSED_LEVEL`] of full scale.
    pub underexposed_fraction: f64,
    /// [`focus_measure`] of the frame.
    pub focus: f64,
    /// [`HISTOGRAM_BINS`] pixel counts, darkest first.
    pub histogram: Vec<u32>,
}

fn check_shape(frame: &RawFrame) -> Result<(), LiveError> {
    if frame.pixels.len() != frame.width * frame.height {
        return Err(LiveError::Shape {
            width: frame.width,
            height: frame.height,
            samples: frame.pixels.len(),
        });
    }
    Ok(())
}

/// How a sample reads against the format's range.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Exposure {
    Under,
    Fine,
    Saturated,
}

fn classify(sample: u16, max_value: u16) -> Exposure {
    if sample >= max_value {
        Exposure::Saturated
    } else if f64::from(sample) < UNDEREXPOSED_LEVEL * f64::from(max_value) {
        Exposure::Under
    } else {
        Exposure::Fine
    }
}

/// The statistics of `frame`.
pub fn stats(frame: &RawFrame) -> Result<FrameStats, LiveError> {
    check_shape(frame)?;
    let max_value = frame.format.max_value();
    let full = f64::from(max_value);
    let mut histogram = vec![0u32; HISTOGRAM_BINS];
    let (mut sum, mut saturated, mut under) = (0.0, 0usize, 0usize);
    for &s in &frame.pixels {
        let bin = usize::from(s.min(max_value)) * HISTOGRAM_BINS / (usize::from(max_value) + 1);
        histogram[bin] += 1;
        sum += f64::from(s.min(max_value));
        match classify(s, max_value) {
            Exposure::Saturated => saturated += 1,
            Exposure::Under => under += 1,
            Exposure::Fine => {}
        }
    }
    let n = frame.pixels.len().max(1) as f64;
    Ok(FrameStats {
        width: frame.width,
        height: frame.height,
        max_value,
        mean: sum / n / full,
        saturated_fraction: saturated as f64 / n,
        underexposed_fraction: under as f64 / n,
        focus: focus_measure(&frame.pixels, frame.width, frame.height, max_value),
        histogram,
    })
}

/// Variance of the 4-neighbour Laplacian over the interior pixels, with
/// samples scaled to [0, 1] so the figure does not depend on the bit
/// depth. Blur removes high spatial frequencies, which is what the
/// Laplacian measures, so the figure rises as focus improves; it only
/// compares frames of one scene, it has no absolute meaning. 0 for images
/// too small to have an interior, or with fewer samples than `width *
/// height`.
pub fn focus_measure(pixels: &[u16], width: usize, height: usize, max_value: u16) -> f64 {
    if width < 3 || height < 3 || pixels.len() < width * height || max_value == 0 {
        return 0.0;
    }
    let scale = 1.0 / f64::from(max_value);
    let at = |x: usize, y: usize| f64::from(pixels[y * width + x]) * scale;
    let (mut sum, mut sum_sq) = (0.0, 0.0);
    for y in 1..height - 1 {
        for x in 1..width - 1 {
            let lap = at(x - 1, y) + at(x + 1, y) + at(x, y - 1) + at(x, y + 1) - 4.0 * at(x, y);
            sum += lap;
            sum_sq += lap * lap;
        }
    }
    let n = ((width - 2) * (height - 2)) as f64;
    let mean = sum / n;
    (sum_sq / n - mean * mean).max(0.0)
}

/// `frame` as an 8-bit RGB PNG, grey levels scaled from the format's full
/// scale; with `overlays`, saturated pixels red and under-exposed ones blue.
pub fn render_png(frame: &RawFrame, overlays: bool) -> Result<Vec<u8>, LiveError> {
    check_shape(frame)?;
    let max_value = frame.format.max_value();
    let scale = 255.0 / f64::from(max_value.max(1));
    let mut rgb = Vec::with_capacity(frame.pixels.len() * 3);
    for &s in &frame.pixels {
        let colour = match (overlays, classify(s, max_value)) {
            (true, Exposure::Saturated) => SATURATED_RGB,
            (true, Exposure::Under) => UNDEREXPOSED_RGB,
            _ => {
                let grey = (f64::from(s.min(max_value)) * scale).round() as u8;
                [grey; 3]
            }
        };
        rgb.extend_from_slice(&colour);
    }
    let width = u32::try_from(frame.width).map_err(|_| shape_error(frame))?;
    let height = u32::try_from(frame.height).map_err(|_| shape_error(frame))?;
    // A live frame is looked at once and replaced: encode fast, not small.
    let fast = png::Compression::Fast;
    Ok(preview::encode_srgb8(
        (width, height),
        png::ColorType::Rgb,
        &rgb,
        fast,
    )?)
}

fn shape_error(frame: &RawFrame) -> LiveError {
    LiveError::Shape {
        width: frame.width,
        height: frame.height,
        samples: frame.pixels.len(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{FrameMeta, FrameStatus, PixelFormat};

    fn frame(width: usize, height: usize, pixels: Vec<u16>) -> RawFrame {
        RawFrame {
            width,
            height,
            format: PixelFormat::Mono { bits: 12 },
            pixels,
            meta: FrameMeta {
                frame_id: 0,
                exposure_requested_s: 0.01,
                exposure_s: 0.01,
                gain: 1.0,
                device_timestamp_ns: 0,
                host_time: chrono::Utc::now(),
                status: FrameStatus::Ok,
            },
        }
    }

    /// A checkerboard of 8-pixel squares, box-blurred `radius` times.
    fn blurred_checkerboard(size: usize, radius: usize) -> Vec<u16> {
        let mut img: Vec<f64> = (0..size * size)
            .map(|i| {
                let (x, y) = (i % size, i / size);
                if (x / 8 + y / 8) % 2 == 0 {
                    3500.0
                } else {
                    500.0
                }
            })
            .collect();
        for _ in 0..radius {
            let prev = img.clone();
            for y in 0..size {
                for x in 0..size {
                    let mut acc = 0.0;
                    let mut n = 0.0;
                    for (dx, dy) in [(0i64, 0i64), (-1, 0), (1, 0), (0, -1), (0, 1)] {
                        let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                        if (0..size as i64).contains(&xx) && (0..size as i64).contains(&yy) {
                            acc += prev[yy as usize * size + xx as usize];
                            n += 1.0;
                        }
                    }
                    img[y * size + x] = acc / n;
                }
            }
        }
        img.iter().map(|&v| v.round() as u16).collect()
    }

    #[test]
    fn focus_rises_as_the_image_gets_sharper() {
        let figures: Vec<f64> = [6, 3, 1, 0]
            .iter()
            .map(|&blur| focus_measure(&blurred_checkerboard(64, blur), 64, 64, 4095))
            .collect();
        for pair in figures.windows(2) {
            assert!(
                pair[1] > pair[0],
                "less blur should focus higher: {figures:?}"
            );
        }
    }

    #[test]
    fn a_flat_image_has_no_focus_and_tiny_images_do_not_fail() {
        assert_eq!(focus_measure(&[1000; 100], 10, 10, 4095), 0.0);
        assert_eq!(focus_measure(&[1, 2], 2, 1, 4095), 0.0);
        assert_eq!(focus_measure(&[], 10, 10, 4095), 0.0);
    }

    #[test]
    fn stats_count_clipped_pixels_and_fill_the_histogram() {
        // 4 saturated, 2 under-exposed (< 2 % of 4095 = 81.9) in the
        // first bin (64 levels wide), 2 mid-grey.
        let f = frame(4, 2, vec![4095, 4095, 4095, 4095, 0, 60, 2048, 2048]);
        let s = stats(&f).unwrap();
        assert_eq!(s.saturated_fraction, 0.5);
        assert_eq!(s.underexposed_fraction, 0.25);
        assert_eq!(s.histogram.len(), HISTOGRAM_BINS);
        assert_eq!(s.histogram.iter().sum::<u32>(), 8);
        assert_eq!(s.histogram[HISTOGRAM_BINS - 1], 4);
        assert_eq!(s.histogram[0], 2);
        assert_eq!(s.histogram[32], 2);
    }

    #[test]
    fn a_frame_whose_samples_do_not_fill_it_is_an_error() {
        let f = frame(4, 4, vec![0; 3]);
        assert!(matches!(stats(&f), Err(LiveError::Shape { .. })));
        assert!(matches!(render_png(&f, true), Err(LiveError::Shape { .. })));
    }

    #[test]
    fn the_picture_paints_clipped_pixels_only_with_overlays() {
        let f = frame(3, 1, vec![4095, 0, 2048]);
        let decode = |bytes: Vec<u8>| {
            let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
                .read_info()
                .unwrap();
            let mut buf = vec![0; reader.output_buffer_size()];
            let info = reader.next_frame(&mut buf).unwrap();
            buf.truncate(info.buffer_size());
            buf
        };
        let painted = decode(render_png(&f, true).unwrap());
        assert_eq!(&painted[0..3], &SATURATED_RGB);
        assert_eq!(&painted[3..6], &UNDEREXPOSED_RGB);
        assert_eq!(&painted[6..9], &[128, 128, 128]);
        let plain = decode(render_png(&f, false).unwrap());
        assert_eq!(plain, vec![255, 255, 255, 0, 0, 0, 128, 128, 128]);
    }
}
