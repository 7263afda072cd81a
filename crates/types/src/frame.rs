//! A camera frame as a driver delivers it: samples, their format, and the
//! metadata that travels with every frame (as areaDetector drivers attach
//! it), which the session journal records.

use serde::{Deserialize, Serialize};

/// Colour filter layout of a Bayer sensor, named by its top-left 2x2 block.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BayerPattern {
    Rggb,
    Bggr,
    Grbg,
    Gbrg,
}

/// Pixel formats the scan understands. Samples always arrive as `u16`,
/// right-aligned (a Mono12 sample is 0..=4095).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum PixelFormat {
    Mono { bits: u8 },
    Bayer { pattern: BayerPattern, bits: u8 },
}

impl PixelFormat {
    pub fn bits(&self) -> u8 {
        match *self {
            PixelFormat::Mono { bits } | PixelFormat::Bayer { bits, .. } => bits,
        }
    }

    /// Largest sample value the format can hold.
    pub fn max_value(&self) -> u16 {
        ((1u32 << self.bits()) - 1) as u16
    }
}

/// What happened to the buffer that delivered a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameStatus {
    /// Delivered complete on the first try.
    Ok,
    /// Delivered complete after `failed_attempts` bad buffers were discarded.
    Retried { failed_attempts: u32 },
}

/// Metadata that travels with every frame and is recorded in the session.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameMeta {
    /// Device frame counter (GenICam block id, V4L2 sequence, simulator count).
    pub frame_id: u64,
    pub exposure_requested_s: f64,
    /// Exposure read back from the device after it was set.
    pub exposure_s: f64,
    /// Linear analog gain factor (1.0 = unity); backends convert from dB.
    pub gain: f64,
    /// Device clock, nanoseconds (0 where the device has none).
    pub device_timestamp_ns: u64,
    /// Host wall clock when the frame arrived.
    pub host_time: chrono::DateTime<chrono::Utc>,
    pub status: FrameStatus,
}

/// One frame as the camera delivered it.
#[derive(Clone, Debug, PartialEq)]
pub struct RawFrame {
    pub width: usize,
    pub height: usize,
    pub format: PixelFormat,
    /// Row-major samples, `width * height` of them.
    pub pixels: Vec<u16>,
    pub meta: FrameMeta,
}
