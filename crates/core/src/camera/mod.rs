//! The camera abstraction between backends (Aravis, V4L2, simulated) and the
//! capture engine.
//!
//! A backend implements the blocking [`Camera`] trait; it is driven from one
//! thread that owns it (see `worker`), so SDK calls never block the async
//! runtime. Every frame carries its metadata, as areaDetector drivers do.

use crate::image::Rect;
use serde::{Deserialize, Serialize};

pub use crate::frame::{BayerPattern, FrameMeta, FrameStatus, PixelFormat, RawFrame};

/// Static description of an opened camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    pub id: String,
    pub vendor: String,
    pub model: String,
    pub serial: String,
    pub backend: String,
    pub sensor_width: usize,
    pub sensor_height: usize,
    pub pixel_formats: Vec<PixelFormat>,
    /// Seconds.
    pub exposure_range: (f64, f64),
    pub gain_range: (f64, f64),
}

/// Settings applied before capture.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraSettings {
    /// Sensor region read out; `None` is the full sensor.
    pub roi: Option<Rect>,
    pub binning: u32,
    pub pixel_format: PixelFormat,
    pub gain: f64,
    /// Device black level (DN) where the device lets it be set.
    pub black_level: Option<f64>,
}

/// A camera found by a backend, before it is opened.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraListing {
    pub id: String,
    pub vendor: String,
    pub model: String,
    pub serial: String,
    pub backend: String,
}

#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("no camera with id or serial {0:?} (run `scatterscan cameras` to list them)")]
    NotFound(String),
    #[error("camera {camera}: {what} = {value} is outside the supported range {range}")]
    OutOfRange {
        camera: String,
        what: &'static str,
        value: String,
        range: String,
    },
    #[error("camera {camera}: pixel format {format} is not supported: {why}")]
    UnsupportedFormat {
        camera: String,
        format: String,
        why: String,
    },
    #[error("camera {camera} was lost: {why}")]
    Disconnected { camera: String, why: String },
    #[error("camera {camera}: no complete frame after {attempts} attempts: {why}")]
    NoFrame {
        camera: String,
        attempts: u32,
        why: String,
    },
    #[error("camera {camera}: {why}")]
    Device { camera: String, why: String },
}

/// A camera opened for capture. Implementations may block; they are owned
/// by one thread.
pub trait Camera: Send {
    fn info(&self) -> &CameraInfo;

    fn configure(&mut self, settings: &CameraSettings) -> Result<(), CameraError>;

    /// Expose one frame for `exposure_s` by software trigger and return it.
    ///
    /// Invariant (no stale frames): the returned frame was exposed entirely
    /// after this call began, so it shows whatever the projector showed when
    /// the call was made.
    fn capture(&mut self, exposure_s: f64) -> Result<RawFrame, CameraError>;
}

/// A family of cameras (one SDK).
pub trait CameraBackend: Send + Sync {
    fn name(&self) -> &'static str;
    fn enumerate(&self) -> Result<Vec<CameraListing>, CameraError>;
    /// Open by id or serial number.
    fn open(&self, id_or_serial: &str) -> Result<Box<dyn Camera>, CameraError>;
}

/// Whether frame id `id` comes after `last`. GigE Vision 1.x block ids
/// are 16 bits and wrap from 65535 to 1 (0 is never used), within a few
/// minutes of free-running frames; later ids are 64 bits and do not wrap in
/// practice.
pub fn frame_id_is_newer(id: u64, last: u64) -> bool {
    id > last || ((0xFF00..=0xFFFF).contains(&last) && (1..0x100).contains(&id))
}

#[cfg(feature = "aravis")]
pub mod aravis;
pub mod sim;
#[cfg(feature = "v4l")]
pub mod v4l2;
pub mod v4l2_formats;
pub mod worker;

/// Every camera backend compiled into this build, the simulated one first.
pub fn backends() -> Vec<Box<dyn CameraBackend>> {
    #[allow(unused_mut)]
    let mut all: Vec<Box<dyn CameraBackend>> = vec![Box::new(sim::SimBackend::default())];
    #[cfg(feature = "aravis")]
    all.push(Box::new(aravis::AravisBackend::new()));
    #[cfg(feature = "v4l")]
    all.push(Box::new(v4l2::V4l2Backend::new()));
    all
}

/// Backends this build leaves out, as (backend, cargo feature that adds it).
pub fn backends_not_compiled() -> Vec<(&'static str, &'static str)> {
    [
        (cfg!(feature = "aravis"), ("aravis", "aravis")),
        (cfg!(feature = "v4l"), ("v4l2", "v4l")),
    ]
    .into_iter()
    .filter(|(compiled, _)| !compiled)
    .map(|(_, missing)| missing)
    .collect()
}
