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

pub use scatterscan_types::projector_image::ProjectorImage;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProjectorInfo {
    /// Monitor or backend name ("DUMMY1", "offscreen", "memory").
    pub name: String,
    pub width: usize,
    pub height: usize,
}

impl ProjectorInfo {
    /// `Ok` when `image` has exactly this projector's size and a
    /// consistent buffer; projectors never scale.
    pub fn check_image(&self, image: &ProjectorImage) -> Result<(), ProjectorError> {
        if image.width != self.width || image.height != self.height {
            return Err(ProjectorError::SizeMismatch {
                got_w: image.width,
                got_h: image.height,
                want_w: self.width,
                want_h: self.height,
            });
        }
        if image.data.len() != image.width * image.height {
            return Err(ProjectorError::Backend(format!(
                "pattern image {}x{} has {} bytes, expected {}",
                image.width,
                image.height,
                image.data.len(),
                image.width * image.height
            )));
        }
        Ok(())
    }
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
