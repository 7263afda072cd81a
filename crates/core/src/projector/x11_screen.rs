//! What the X server actually shows, read with core-protocol `GetImage` on
//! the root window: the window projector confirms frames with it, and the
//! closed-loop test points the simulated camera at it.
//!
//! `GetImage` on the root reads the framebuffer before the CRTC's gamma
//! table, so it sees the values the projector is sent, not what the
//! projector's own response makes of them.

use x11rb::connection::Connection;
use x11rb::protocol::xproto::{ConnectionExt as _, ImageFormat, ImageOrder, Window};
use x11rb::rust_connection::RustConnection;

use super::{ProjectorError, ProjectorImage, Screen};

/// A rectangle of the X screen, in root-window pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ScreenRegion {
    pub x: i16,
    pub y: i16,
    pub width: u16,
    pub height: u16,
}

/// An RGB read-out of a [`ScreenRegion`], row-major.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub data: Vec<[u8; 3]>,
}

/// The first pixel where a screen read-out differs from a grey pattern.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Mismatch {
    pub x: usize,
    pub y: usize,
    pub screen_rgb: [u8; 3],
    pub pattern: u8,
    /// How many pixels differ in all.
    pub count: usize,
}

impl std::fmt::Display for Mismatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} pixels differ; first at ({}, {}): screen RGB {:?}, pattern {}",
            self.count, self.x, self.y, self.screen_rgb, self.pattern
        )
    }
}

impl RgbImage {
    /// `None` when every pixel has R = G = B = the pattern's value (and the
    /// sizes agree); else the first differing pixel. A size difference is
    /// reported at (0, 0) with every pixel counted.
    pub fn mismatch(&self, pattern: &ProjectorImage) -> Option<Mismatch> {
        if self.width != pattern.width || self.height != pattern.height {
            return Some(Mismatch {
                x: 0,
                y: 0,
                screen_rgb: self.data.first().copied().unwrap_or_default(),
                pattern: pattern.data.first().copied().unwrap_or_default(),
                count: self.width.max(pattern.width) * self.height.max(pattern.height),
            });
        }
        let mut first = None;
        let mut count = 0;
        for (i, (rgb, &p)) in self.data.iter().zip(&pattern.data).enumerate() {
            if *rgb != [p, p, p] {
                count += 1;
                first.get_or_insert((i, *rgb, p));
            }
        }
        first.map(|(i, screen_rgb, pattern)| Mismatch {
            x: i % self.width,
            y: i / self.width,
            screen_rgb,
            pattern,
            count,
        })
    }

    /// Grey as a camera without colour filters sees it: the rounded mean.
    pub fn to_grey(&self) -> ProjectorImage {
        ProjectorImage {
            width: self.width,
            height: self.height,
            data: self
                .data
                .iter()
                .map(|&[r, g, b]| ((u16::from(r) + u16::from(g) + u16::from(b) + 1) / 3) as u8)
                .collect(),
        }
    }
}

/// How a pixel of the root visual is laid out in a `ZPixmap` reply.
#[derive(Clone, Copy, Debug)]
struct PixelLayout {
    bytes_per_pixel: usize,
    scanline_pad_bits: usize,
    msb_first: bool,
    masks: [u32; 3],
}

pub struct X11Screen {
    conn: RustConnection,
    root: Window,
    region: ScreenRegion,
    layout: PixelLayout,
    display: String,
}

impl X11Screen {
    /// Connect to `display` (`None`: `$DISPLAY`) and read `region` of its
    /// default screen (`None`: all of it).
    pub fn connect(
        display: Option<&str>,
        region: Option<ScreenRegion>,
    ) -> Result<Self, ProjectorError> {
        let name = display
            .map(str::to_owned)
            .or_else(|| std::env::var("DISPLAY").ok())
            .unwrap_or_default();
        let (conn, screen_num) = x11rb::connect(display).map_err(|e| {
            ProjectorError::NoDisplay(format!("X11 connection to DISPLAY={name:?} failed: {e}"))
        })?;
        let setup = conn.setup();
        let screen = &setup.roots[screen_num];
        let root = screen.root;
        let depth = screen.root_depth;
        let format = setup
            .pixmap_formats
            .iter()
            .find(|f| f.depth == depth)
            .ok_or_else(|| {
                ProjectorError::Backend(format!(
                    "X display {name}: no pixmap format for depth {depth}"
                ))
            })?;
        let visual = screen
            .allowed_depths
            .iter()
            .flat_map(|d| d.visuals.iter())
            .find(|v| v.visual_id == screen.root_visual)
            .ok_or_else(|| {
                ProjectorError::Backend(format!("X display {name}: root visual not found"))
            })?;
        if format.bits_per_pixel != 32
            || [visual.red_mask, visual.green_mask, visual.blue_mask]
                .iter()
                .any(|m| m.count_ones() != 8)
        {
            return Err(ProjectorError::Backend(format!(
                "X display {name}: root visual has {} bits per pixel and masks {:#x}/{:#x}/{:#x}; only 8-bit-per-channel TrueColor in 32-bit pixels can be read exactly",
                format.bits_per_pixel, visual.red_mask, visual.green_mask, visual.blue_mask
            )));
        }
        let layout = PixelLayout {
            bytes_per_pixel: 4,
            scanline_pad_bits: usize::from(format.scanline_pad),
            msb_first: setup.image_byte_order == ImageOrder::MSB_FIRST,
            masks: [visual.red_mask, visual.green_mask, visual.blue_mask],
        };
        let full = ScreenRegion {
            x: 0,
            y: 0,
            width: screen.width_in_pixels,
            height: screen.height_in_pixels,
        };
        let region = region.unwrap_or(full);
        Ok(X11Screen {
            conn,
            root,
            region,
            layout,
            display: name,
        })
    }

    pub fn region(&self) -> ScreenRegion {
        self.region
    }

    /// Read the region's pixels now.
    pub fn capture_rgb(&self) -> Result<RgbImage, ProjectorError> {
        let r = self.region;
        let reply = self
            .conn
            .get_image(ImageFormat::Z_PIXMAP, self.root, r.x, r.y, r.width, r.height, !0)
            .map_err(|e| self.lost(e))?
            .reply()
            .map_err(|e| match e {
                x11rb::errors::ReplyError::X11Error(err) => ProjectorError::Backend(format!(
                    "GetImage of {}x{}+{}+{} on X display {}: {:?} (is the region inside the screen?)",
                    r.width, r.height, r.x, r.y, self.display, err.error_kind
                )),
                other => self.lost(other),
            })?;
        decode_zpixmap(
            &reply.data,
            usize::from(r.width),
            usize::from(r.height),
            self.layout,
        )
    }

    fn lost(&self, e: impl std::fmt::Display) -> ProjectorError {
        ProjectorError::Lost(format!("X display {} connection: {e}", self.display))
    }
}

fn decode_zpixmap(
    data: &[u8],
    width: usize,
    height: usize,
    layout: PixelLayout,
) -> Result<RgbImage, ProjectorError> {
    let bits = width * layout.bytes_per_pixel * 8;
    let stride = bits.div_ceil(layout.scanline_pad_bits) * layout.scanline_pad_bits / 8;
    if data.len() < stride * height {
        return Err(ProjectorError::Backend(format!(
            "GetImage returned {} bytes for {width}x{height}, expected {}",
            data.len(),
            stride * height
        )));
    }
    let mut out = Vec::with_capacity(width * height);
    for y in 0..height {
        let row = &data[y * stride..y * stride + width * 4];
        for px in row.chunks_exact(4) {
            let bytes = [px[0], px[1], px[2], px[3]];
            let v = if layout.msb_first {
                u32::from_be_bytes(bytes)
            } else {
                u32::from_le_bytes(bytes)
            };
            let channel = |mask: u32| ((v & mask) >> mask.trailing_zeros()) as u8;
            out.push([
                channel(layout.masks[0]),
                channel(layout.masks[1]),
                channel(layout.masks[2]),
            ]);
        }
    }
    Ok(RgbImage {
        width,
        height,
        data: out,
    })
}

impl Screen for X11Screen {
    fn capture_screen(&self) -> Result<ProjectorImage, ProjectorError> {
        Ok(self.capture_rgb()?.to_grey())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const BGRX_LSB: PixelLayout = PixelLayout {
        bytes_per_pixel: 4,
        scanline_pad_bits: 32,
        msb_first: false,
        masks: [0xff0000, 0x00ff00, 0x0000ff],
    };

    #[test]
    fn decodes_lsb_first_bgrx() {
        // Two pixels, written the way an x86 Xorg sends them: B, G, R, pad.
        let data = [3, 2, 1, 0, 30, 20, 10, 0];
        let img = decode_zpixmap(&data, 2, 1, BGRX_LSB).unwrap();
        assert_eq!(img.data, vec![[1, 2, 3], [10, 20, 30]]);
    }

    #[test]
    fn decodes_msb_first_with_other_masks() {
        let layout = PixelLayout {
            msb_first: true,
            masks: [0x0000ff, 0x00ff00, 0xff0000],
            ..BGRX_LSB
        };
        // Big-endian 0x00_30_20_10: red in the low byte.
        let data = [0, 0x30, 0x20, 0x10];
        let img = decode_zpixmap(&data, 1, 1, layout).unwrap();
        assert_eq!(img.data, vec![[0x10, 0x20, 0x30]]);
    }

    #[test]
    fn respects_scanline_padding() {
        let layout = PixelLayout {
            scanline_pad_bits: 64 * 8,
            ..BGRX_LSB
        };
        let mut data = vec![0u8; 128];
        data[0..4].copy_from_slice(&[9, 9, 9, 0]);
        data[64..68].copy_from_slice(&[7, 7, 7, 0]);
        let img = decode_zpixmap(&data, 1, 2, layout).unwrap();
        assert_eq!(img.data, vec![[9, 9, 9], [7, 7, 7]]);
        assert!(decode_zpixmap(&data[..100], 1, 2, layout).is_err());
    }

    #[test]
    fn mismatch_finds_first_and_counts_all() {
        let rgb = RgbImage {
            width: 3,
            height: 2,
            data: vec![
                [1, 1, 1],
                [2, 2, 2],
                [3, 3, 4],
                [4, 4, 4],
                [0, 5, 5],
                [6, 6, 6],
            ],
        };
        let pattern = ProjectorImage {
            width: 3,
            height: 2,
            data: vec![1, 2, 3, 4, 5, 6],
        };
        let m = rgb.mismatch(&pattern).unwrap();
        assert_eq!(
            (m.x, m.y, m.screen_rgb, m.pattern, m.count),
            (2, 0, [3, 3, 4], 3, 2)
        );
        let exact = RgbImage {
            data: pattern.data.iter().map(|&v| [v, v, v]).collect(),
            ..rgb
        };
        assert_eq!(exact.mismatch(&pattern), None);
        assert_eq!(exact.to_grey(), pattern);
    }
}
