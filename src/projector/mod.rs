//! The projector abstraction between display backends (a winit + wgpu window,
//! offscreen wgpu, in-memory) and the capture engine.

use serde::{Deserialize, Serialize};

pub mod calibrate;
pub mod gpu;
pub mod memory;
pub mod monitor;
pub mod offscreen;
mod serde_secs;
pub mod window;
pub mod x11_screen;

/// An 8-bit grey raster the size of the projector, row-major. The same value
/// drives the red, green and blue sub-pixels.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ProjectorImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl ProjectorImage {
    /// Every pixel `value`.
    pub fn filled(width: usize, height: usize, value: u8) -> Self {
        ProjectorImage {
            width,
            height,
            data: vec![value; width * height],
        }
    }

    /// `Ok` when this image has exactly the projector's size and a
    /// consistent buffer; projectors never scale.
    pub fn check_size(&self, info: &ProjectorInfo) -> Result<(), ProjectorError> {
        if self.width != info.width || self.height != info.height {
            return Err(ProjectorError::SizeMismatch {
                got_w: self.width,
                got_h: self.height,
                want_w: info.width,
                want_h: info.height,
            });
        }
        if self.data.len() != self.width * self.height {
            return Err(ProjectorError::Backend(format!(
                "pattern image {}x{} has {} bytes, expected {}",
                self.width,
                self.height,
                self.data.len(),
                self.width * self.height
            )));
        }
        Ok(())
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProjectorInfo {
    /// Monitor or backend name ("DUMMY1", "offscreen", "memory").
    pub name: String,
    pub width: usize,
    pub height: usize,
}

#[derive(Debug, thiserror::Error)]
pub enum ProjectorError {
    #[error("no display to open the projector window on: neither DISPLAY nor WAYLAND_DISPLAY is set (or the server refused: {0})")]
    NoDisplay(String),
    #[error("no monitor matches {wanted:?}; monitors: {available}")]
    NoSuchMonitor { wanted: String, available: String },
    #[error("pattern is {got_w}x{got_h} but the projector is {want_w}x{want_h}")]
    SizeMismatch {
        got_w: usize,
        got_h: usize,
        want_w: usize,
        want_h: usize,
    },
    #[error("projector window lost: {0}")]
    Lost(String),
    #[error("projector: {0}")]
    Backend(String),
}

/// A projector that shows one full-screen image at a time.
pub trait Projector: Send {
    fn info(&self) -> &ProjectorInfo;

    /// Show `image`; returns only once the frame was presented and the
    /// configured settle time has passed, so a camera triggered next sees it.
    fn show(&mut self, image: &ProjectorImage) -> Result<(), ProjectorError>;
}

/// What is on the projector's screen right now, read back from wherever it
/// is shown (an offscreen texture, the in-memory projector, the X server).
/// A simulated camera looks at the world through this.
pub trait Screen: Send + Sync {
    fn capture_screen(&self) -> Result<ProjectorImage, ProjectorError>;
}
