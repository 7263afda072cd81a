//! Projector images for lining up projector, camera and sample by eye: a
//! crosshair through the pattern region's centre, a grid over it, and its
//! outline. They are not capture patterns (no session names them), so
//! they live beside `patterns` rather than in its id space. Pure.

use crate::image::Rect;
use crate::patterns::{self, PatternError};
use scatterscan_types::projector_image::ProjectorImage;
use serde::{Deserialize, Serialize};

/// Lines are this many projector pixels wide: thin enough to place
/// precisely, wide enough to survive the optics' blur on the camera.
const LINE_PX: usize = 3;
/// Cells of [`AlignmentAid::Grid`] across each side of the region.
const GRID_CELLS: usize = 8;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum AlignmentAid {
    /// A horizontal and a vertical line through the region's centre.
    Crosshair,
    /// [`GRID_CELLS`] x [`GRID_CELLS`] cells over the region, its border included.
    Grid,
    /// The region's border.
    Outline,
}

impl AlignmentAid {
    /// Whether the region-local pixel (`x`, `y`) of a `w` x `h` region is lit.
    fn lit(self, x: usize, y: usize, w: usize, h: usize) -> bool {
        let on_line = |i: usize, at: usize| i >= at && i < at + LINE_PX;
        let border = x < LINE_PX || y < LINE_PX || x + LINE_PX >= w || y + LINE_PX >= h;
        match self {
            AlignmentAid::Crosshair => {
                on_line(x, (w / 2).saturating_sub(LINE_PX / 2))
                    || on_line(y, (h / 2).saturating_sub(LINE_PX / 2))
            }
            AlignmentAid::Grid => {
                let on_grid = |i: usize, extent: usize| {
                    (1..GRID_CELLS)
                        .any(|k| on_line(i, (k * extent / GRID_CELLS).saturating_sub(LINE_PX / 2)))
                };
                border || on_grid(x, w) || on_grid(y, h)
            }
            AlignmentAid::Outline => border,
        }
    }
}

/// `aid` drawn white on black inside `region` of the projector raster.
pub fn render(
    aid: AlignmentAid,
    projector_width: usize,
    projector_height: usize,
    region: Rect,
) -> Result<ProjectorImage, PatternError> {
    patterns::check_region(region, projector_width, projector_height)?;
    let mut image = ProjectorImage::filled(projector_width, projector_height, 0);
    for y in 0..region.height {
        let row = (region.y + y) * projector_width + region.x;
        for x in 0..region.width {
            if aid.lit(x, y, region.width, region.height) {
                image.data[row + x] = 255;
            }
        }
    }
    Ok(image)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(image: &ProjectorImage, x: usize, y: usize) -> u8 {
        image.data[y * image.width + x]
    }

    #[test]
    fn each_aid_lights_its_lines_inside_the_region_only() {
        let region = Rect::new(10, 20, 80, 60);
        let cross = render(AlignmentAid::Crosshair, 100, 100, region).unwrap();
        assert_eq!(at(&cross, 50, 25), 255, "vertical line at the centre");
        assert_eq!(at(&cross, 15, 50), 255, "horizontal line at the centre");
        assert_eq!(at(&cross, 15, 25), 0);
        assert_eq!(at(&cross, 5, 50), 0, "nothing outside the region");

        let outline = render(AlignmentAid::Outline, 100, 100, region).unwrap();
        assert_eq!(at(&outline, 10, 20), 255);
        assert_eq!(at(&outline, 89, 79), 255);
        assert_eq!(at(&outline, 50, 50), 0);

        let grid = render(AlignmentAid::Grid, 100, 100, region).unwrap();
        assert_eq!(at(&grid, 10 + 80 / 8, 50), 255, "first inner vertical line");
        assert_eq!(at(&grid, 10, 20), 255, "the border");
        assert_eq!(at(&grid, 10 + 5, 20 + 5), 0, "inside a cell");
    }

    #[test]
    fn a_region_off_the_raster_is_an_error() {
        let r = render(AlignmentAid::Grid, 100, 100, Rect::new(50, 50, 60, 10));
        assert!(matches!(r, Err(PatternError::RegionOutside { .. })));
    }
}
