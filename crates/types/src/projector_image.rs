//! What a projector shows: one 8-bit grey raster the size of its screen.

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
}
