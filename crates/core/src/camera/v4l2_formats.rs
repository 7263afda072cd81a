//! V4L2 pixel layouts and their conversion into right-aligned `u16` samples.
//!
//! Pure byte shuffling, always compiled (no `v4l` feature needed) so the
//! conversions are tested on every machine. The device side lives in
//! `camera::v4l2`.
//!
//! Compressed formats (MJPEG, JPEG, H.264) are refused rather than decoded:
//! a JPEG decoder returns tone-mapped, chroma-subsampled, quantised 8-bit
//! data, and the scan's HDR merge and separation assume raw samples that are
//! linear in irradiance.

use super::PixelFormat;

/// A V4L2 capture layout the scan can use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum V4l2Layout {
    /// `GREY`: 8-bit luma, one byte per pixel.
    Grey,
    /// `Y10 ` / `Y12 ` / `Y16 `: one little-endian 16-bit word per pixel
    /// holding `bits` significant bits, right-aligned.
    Y16 { bits: u8 },
    /// `YUYV` (4:2:2): `Y0 U Y1 V` per pixel pair; only luma is kept.
    Yuyv,
}

#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum V4l2FormatError {
    #[error("V4L2 format {fourcc} is refused: {why}")]
    Refused { fourcc: String, why: &'static str },
    #[error("V4L2 format {fourcc} is not supported (use GREY, Y10, Y12, Y16 or YUYV)")]
    Unknown { fourcc: String },
    #[error("V4L2 {layout:?} frame {width}x{height}: stride {stride} bytes is shorter than a row ({row} bytes)")]
    Stride {
        layout: V4l2Layout,
        width: usize,
        height: usize,
        stride: usize,
        row: usize,
    },
    #[error(
        "V4L2 {layout:?} frame {width}x{height} (stride {stride}) needs {needed} bytes, got {got}"
    )]
    Short {
        layout: V4l2Layout,
        width: usize,
        height: usize,
        stride: usize,
        needed: usize,
        got: usize,
    },
    #[error("V4L2 YUYV frame width {width} is odd; YUYV carries pixels in pairs")]
    OddYuyvWidth { width: usize },
}

/// Printable form of a fourcc (`MJPG`, `Y16 `), non-ASCII bytes escaped.
pub fn fourcc_name(fourcc: &[u8; 4]) -> String {
    fourcc
        .iter()
        .flat_map(|&b| std::ascii::escape_default(b))
        .map(char::from)
        .collect()
}

impl V4l2Layout {
    /// The layout for a V4L2 fourcc, or why it cannot be used.
    pub fn from_fourcc(fourcc: &[u8; 4]) -> Result<Self, V4l2FormatError> {
        match fourcc {
            b"GREY" => Ok(V4l2Layout::Grey),
            b"Y10 " => Ok(V4l2Layout::Y16 { bits: 10 }),
            b"Y12 " => Ok(V4l2Layout::Y16 { bits: 12 }),
            b"Y16 " => Ok(V4l2Layout::Y16 { bits: 16 }),
            b"YUYV" => Ok(V4l2Layout::Yuyv),
            b"MJPG" | b"JPEG" => Err(V4l2FormatError::Refused {
                fourcc: fourcc_name(fourcc),
                why: "compressed JPEG frames are tone-mapped and quantised, not linear raw \
                      samples; select GREY, Y16 or YUYV (list them with \
                      `v4l2-ctl --list-formats-ext`)",
            }),
            b"H264" | b"HEVC" => Err(V4l2FormatError::Refused {
                fourcc: fourcc_name(fourcc),
                why: "inter-frame video codecs cannot deliver one exact frame per exposure; \
                      select GREY, Y16 or YUYV",
            }),
            _ => Err(V4l2FormatError::Unknown {
                fourcc: fourcc_name(fourcc),
            }),
        }
    }

    pub fn fourcc(self) -> [u8; 4] {
        match self {
            V4l2Layout::Grey => *b"GREY",
            V4l2Layout::Y16 { bits: 10 } => *b"Y10 ",
            V4l2Layout::Y16 { bits: 12 } => *b"Y12 ",
            V4l2Layout::Y16 { .. } => *b"Y16 ",
            V4l2Layout::Yuyv => *b"YUYV",
        }
    }

    /// Bytes one pixel occupies in a row.
    pub fn bytes_per_pixel(self) -> usize {
        match self {
            V4l2Layout::Grey => 1,
            V4l2Layout::Y16 { .. } | V4l2Layout::Yuyv => 2,
        }
    }

    /// The samples the conversion produces.
    pub fn pixel_format(self) -> PixelFormat {
        match self {
            V4l2Layout::Grey | V4l2Layout::Yuyv => PixelFormat::Mono { bits: 8 },
            V4l2Layout::Y16 { bits } => PixelFormat::Mono { bits },
        }
    }

    /// The layout that delivers `format`, if any.
    pub fn for_pixel_format(format: PixelFormat) -> Option<Self> {
        match format {
            PixelFormat::Mono { bits: 8 } => Some(V4l2Layout::Grey),
            PixelFormat::Mono { bits } if matches!(bits, 10 | 12 | 16) => {
                Some(V4l2Layout::Y16 { bits })
            }
            _ => None,
        }
    }
}

/// Convert one frame into `width * height` right-aligned samples.
///
/// `stride` is the byte distance between row starts (V4L2 `bytesperline`);
/// the last row need not carry its padding, as some drivers trim
/// `bytesused`.
pub fn to_samples(
    layout: V4l2Layout,
    data: &[u8],
    width: usize,
    height: usize,
    stride: usize,
) -> Result<Vec<u16>, V4l2FormatError> {
    if layout == V4l2Layout::Yuyv && width % 2 == 1 {
        return Err(V4l2FormatError::OddYuyvWidth { width });
    }
    let row = width * layout.bytes_per_pixel();
    if stride < row {
        return Err(V4l2FormatError::Stride {
            layout,
            width,
            height,
            stride,
            row,
        });
    }
    let needed = if height == 0 {
        0
    } else {
        stride * (height - 1) + row
    };
    if data.len() < needed {
        return Err(V4l2FormatError::Short {
            layout,
            width,
            height,
            stride,
            needed,
            got: data.len(),
        });
    }
    let mut out = Vec::with_capacity(width * height);
    for y in 0..height {
        let line = &data[y * stride..y * stride + row];
        match layout {
            V4l2Layout::Grey => out.extend(line.iter().map(|&b| u16::from(b))),
            V4l2Layout::Y16 { bits } => {
                // Y10/Y12 drivers leave the unused high bits zero; masking keeps
                // the "right-aligned, at most max_value" promise if one doesn't.
                let mask = ((1u32 << bits) - 1) as u16;
                out.extend(
                    line.chunks_exact(2)
                        .map(|w| u16::from_le_bytes([w[0], w[1]]) & mask),
                );
            }
            V4l2Layout::Yuyv => out.extend(line.iter().step_by(2).map(|&b| u16::from(b))),
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grey_widens_bytes_and_skips_row_padding() {
        // 3x2 image, stride 5: two padding bytes (0xEE) per row.
        let data = [1, 2, 255, 0xEE, 0xEE, 10, 20, 30, 0xEE, 0xEE];
        let out = to_samples(V4l2Layout::Grey, &data, 3, 2, 5).unwrap();
        assert_eq!(out, vec![1, 2, 255, 10, 20, 30]);
    }

    #[test]
    fn last_row_may_omit_its_padding() {
        let data = [1, 2, 3, 0xEE, 4, 5, 6];
        let out = to_samples(V4l2Layout::Grey, &data, 3, 2, 4).unwrap();
        assert_eq!(out, vec![1, 2, 3, 4, 5, 6]);
    }

    #[test]
    fn y16_is_little_endian() {
        // 0x1234, 0xFFFF, 0x0001 then padding, second row 0xABCD, 0x0100, 0x8000.
        let data = [
            0x34, 0x12, 0xFF, 0xFF, 0x01, 0x00, 0xEE, 0xEE, //
            0xCD, 0xAB, 0x00, 0x01, 0x00, 0x80, 0xEE, 0xEE,
        ];
        let out = to_samples(V4l2Layout::Y16 { bits: 16 }, &data, 3, 2, 8).unwrap();
        assert_eq!(out, vec![0x1234, 0xFFFF, 0x0001, 0xABCD, 0x0100, 0x8000]);
    }

    #[test]
    fn y12_keeps_twelve_bits() {
        // 4095 and a word with stray high bits set (0xF123 -> 0x123).
        let data = [0xFF, 0x0F, 0x23, 0xF1];
        let out = to_samples(V4l2Layout::Y16 { bits: 12 }, &data, 2, 1, 4).unwrap();
        assert_eq!(out, vec![4095, 0x123]);
    }

    #[test]
    fn yuyv_keeps_luma_only() {
        // Y0 U Y1 V Y2 U Y3 V: luma 16, 235, 100, 50; chroma 128/90/200 ignored.
        let data = [16, 128, 235, 90, 100, 200, 50, 128];
        let out = to_samples(V4l2Layout::Yuyv, &data, 4, 1, 8).unwrap();
        assert_eq!(out, vec![16, 235, 100, 50]);
    }

    #[test]
    fn yuyv_with_stride_padding() {
        let data = [1, 0, 2, 0, 0xEE, 0xEE, 3, 0, 4, 0, 0xEE, 0xEE];
        let out = to_samples(V4l2Layout::Yuyv, &data, 2, 2, 6).unwrap();
        assert_eq!(out, vec![1, 2, 3, 4]);
    }

    #[test]
    fn odd_yuyv_width_is_an_error() {
        let err = to_samples(V4l2Layout::Yuyv, &[0; 6], 3, 1, 6).unwrap_err();
        assert_eq!(err, V4l2FormatError::OddYuyvWidth { width: 3 });
    }

    #[test]
    fn short_buffer_is_an_error_naming_sizes() {
        let err = to_samples(V4l2Layout::Y16 { bits: 16 }, &[0; 7], 2, 2, 4).unwrap_err();
        assert_eq!(
            err,
            V4l2FormatError::Short {
                layout: V4l2Layout::Y16 { bits: 16 },
                width: 2,
                height: 2,
                stride: 4,
                needed: 8,
                got: 7,
            }
        );
        assert!(err.to_string().contains("needs 8 bytes, got 7"), "{err}");
    }

    #[test]
    fn stride_shorter_than_row_is_an_error() {
        let err = to_samples(V4l2Layout::Y16 { bits: 16 }, &[0; 64], 4, 2, 6).unwrap_err();
        assert!(
            matches!(err, V4l2FormatError::Stride { row: 8, .. }),
            "{err}"
        );
    }

    #[test]
    fn mjpeg_is_refused_with_a_reason() {
        let err = V4l2Layout::from_fourcc(b"MJPG").unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("MJPG") && msg.contains("linear"), "{msg}");
        assert!(matches!(
            V4l2Layout::from_fourcc(b"RGB3"),
            Err(V4l2FormatError::Unknown { .. })
        ));
    }

    #[test]
    fn fourcc_round_trip() {
        for fourcc in [b"GREY", b"Y10 ", b"Y12 ", b"Y16 ", b"YUYV"] {
            let layout = V4l2Layout::from_fourcc(fourcc).unwrap();
            assert_eq!(&layout.fourcc(), fourcc);
        }
        assert_eq!(fourcc_name(&[b'Y', b'1', b'6', 0x01]), "Y16\\x01");
    }

    #[test]
    fn pixel_format_mapping() {
        assert_eq!(
            V4l2Layout::for_pixel_format(PixelFormat::Mono { bits: 16 }),
            Some(V4l2Layout::Y16 { bits: 16 })
        );
        assert_eq!(
            V4l2Layout::for_pixel_format(PixelFormat::Mono { bits: 8 }),
            Some(V4l2Layout::Grey)
        );
        assert_eq!(
            V4l2Layout::for_pixel_format(PixelFormat::Mono { bits: 14 }),
            None
        );
        assert_eq!(
            V4l2Layout::Yuyv.pixel_format(),
            PixelFormat::Mono { bits: 8 }
        );
    }
}
