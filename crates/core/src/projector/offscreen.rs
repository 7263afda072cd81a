//! The shared wgpu pipeline drawing into a texture instead of a window, with
//! read-back: used where there is no display, and as the simulated rig's
//! "what the projector shows", so simulated scans exercise the real
//! rendering code.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::gpu::{to_u32, GpuContext, PatternRenderer};
use super::{Projector, ProjectorError, ProjectorImage, ProjectorInfo, Screen};
use crate::clock::{Clock, SystemClock};

/// Rendering target: 8-bit UNORM, so read-back returns the drawn values.
const TARGET_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;

pub struct OffscreenProjector {
    info: ProjectorInfo,
    ctx: GpuContext,
    renderer: PatternRenderer,
    target: wgpu::Texture,
    readback: wgpu::Buffer,
    /// Bytes per row in `readback`: copies need rows padded to 256 bytes.
    padded_row: u32,
    screen: Arc<LastFrame>,
    settle: Duration,
    clock: Arc<dyn Clock>,
}

/// The last frame read back from an offscreen projector.
pub struct LastFrame {
    image: Mutex<ProjectorImage>,
}

impl Screen for LastFrame {
    fn capture_screen(&self) -> Result<ProjectorImage, ProjectorError> {
        self.image
            .lock()
            .map(|img| img.clone())
            .map_err(|_| ProjectorError::Backend("offscreen frame lock poisoned".into()))
    }
}

impl OffscreenProjector {
    /// A `width` x `height` offscreen projector on the first wgpu adapter
    /// (honours `WGPU_BACKEND`); it starts out showing black, rendered.
    pub fn new(width: usize, height: usize) -> Result<Self, ProjectorError> {
        let ctx = GpuContext::headless()?;
        Self::with_context(ctx, width, height)
    }

    pub fn with_context(
        ctx: GpuContext,
        width: usize,
        height: usize,
    ) -> Result<Self, ProjectorError> {
        if width == 0 || height == 0 {
            return Err(ProjectorError::Backend(format!(
                "offscreen projector size {width}x{height} must be positive"
            )));
        }
        let (w, h) = (
            to_u32(width, "projector width")?,
            to_u32(height, "projector height")?,
        );
        let max = ctx.device.limits().max_texture_dimension_2d;
        if w > max || h > max {
            return Err(ProjectorError::Backend(format!(
                "offscreen projector size {width}x{height} exceeds the adapter's texture limit {max} ({})",
                ctx.adapter_description()
            )));
        }
        let renderer = PatternRenderer::new(&ctx, TARGET_FORMAT)?;
        let padded_row = (w * 4).div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT)
            * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
        let (target, readback) = ctx.checked("creating the offscreen target", || {
            let target = ctx.device.create_texture(&wgpu::TextureDescriptor {
                label: Some("offscreen projector target"),
                size: wgpu::Extent3d {
                    width: w,
                    height: h,
                    depth_or_array_layers: 1,
                },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D2,
                format: TARGET_FORMAT,
                usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
                view_formats: &[],
            });
            let readback = ctx.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("offscreen read-back"),
                size: u64::from(padded_row) * u64::from(h),
                usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
                mapped_at_creation: false,
            });
            (target, readback)
        })?;
        let mut projector = OffscreenProjector {
            info: ProjectorInfo {
                name: "offscreen".into(),
                width,
                height,
            },
            ctx,
            renderer,
            target,
            readback,
            padded_row,
            screen: Arc::new(LastFrame {
                image: Mutex::new(ProjectorImage::filled(width, height, 0)),
            }),
            settle: Duration::ZERO,
            clock: Arc::new(SystemClock::new()),
        };
        let black = projector.render_and_read()?;
        projector.store(black)?;
        Ok(projector)
    }

    /// Wait `settle` on `clock` after each frame, as a real projector would.
    pub fn with_settle(mut self, settle: Duration, clock: Arc<dyn Clock>) -> Self {
        self.settle = settle;
        self.clock = clock;
        self
    }

    /// What this projector shows: the last frame, as read back from the GPU.
    pub fn screen(&self) -> Arc<dyn Screen> {
        self.screen.clone()
    }

    pub fn adapter_description(&self) -> String {
        self.ctx.adapter_description()
    }

    /// Draw the current pattern and read the target back, as grey.
    fn render_and_read(&mut self) -> Result<ProjectorImage, ProjectorError> {
        let (w, h) = (self.info.width, self.info.height);
        self.ctx.checked("rendering offscreen", || {
            let view = self
                .target
                .create_view(&wgpu::TextureViewDescriptor::default());
            let mut encoder =
                self.ctx
                    .device
                    .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                        label: Some("offscreen frame"),
                    });
            self.renderer.draw(&mut encoder, &view);
            encoder.copy_texture_to_buffer(
                wgpu::TexelCopyTextureInfo {
                    texture: &self.target,
                    mip_level: 0,
                    origin: wgpu::Origin3d::ZERO,
                    aspect: wgpu::TextureAspect::All,
                },
                wgpu::TexelCopyBufferInfo {
                    buffer: &self.readback,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: 0,
                        bytes_per_row: Some(self.padded_row),
                        rows_per_image: Some(h as u32),
                    },
                },
                wgpu::Extent3d {
                    width: w as u32,
                    height: h as u32,
                    depth_or_array_layers: 1,
                },
            );
            self.ctx.queue.submit([encoder.finish()]);
        })?;

        let (tx, rx) = std::sync::mpsc::channel();
        self.readback.map_async(wgpu::MapMode::Read, .., move |r| {
            // The receiver outlives the poll below; a send can only fail
            // if this function already returned with an error.
            let _ = tx.send(r);
        });
        self.ctx
            .device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| {
                ProjectorError::Backend(format!("waiting for the offscreen frame: {e}"))
            })?;
        rx.recv()
            .map_err(|_| ProjectorError::Backend("offscreen read-back was never mapped".into()))?
            .map_err(|e| {
                ProjectorError::Backend(format!("mapping the offscreen read-back: {e}"))
            })?;

        let grey = {
            let bytes = self.readback.get_mapped_range(..).map_err(|e| {
                ProjectorError::Backend(format!("reading the offscreen read-back: {e}"))
            })?;
            rgba_rows_to_grey(&bytes, w, h, self.padded_row as usize)
        };
        self.readback.unmap();
        grey
    }

    fn store(&self, image: ProjectorImage) -> Result<(), ProjectorError> {
        let mut slot = self
            .screen
            .image
            .lock()
            .map_err(|_| ProjectorError::Backend("offscreen frame lock poisoned".into()))?;
        *slot = image;
        Ok(())
    }
}

/// Grey from padded RGBA rows; a pixel that is not grey and opaque means
/// the pipeline is broken, which must not pass as a slightly wrong pattern.
fn rgba_rows_to_grey(
    bytes: &[u8],
    width: usize,
    height: usize,
    padded_row: usize,
) -> Result<ProjectorImage, ProjectorError> {
    let mut data = Vec::with_capacity(width * height);
    for y in 0..height {
        let row = &bytes[y * padded_row..y * padded_row + width * 4];
        for (x, px) in row.chunks_exact(4).enumerate() {
            if px[0] != px[1] || px[0] != px[2] || px[3] != 255 {
                return Err(ProjectorError::Backend(format!(
                    "offscreen pixel ({x}, {y}) reads back as RGBA {px:?}, not an opaque grey"
                )));
            }
            data.push(px[0]);
        }
    }
    Ok(ProjectorImage {
        width,
        height,
        data,
    })
}

impl Projector for OffscreenProjector {
    fn info(&self) -> &ProjectorInfo {
        &self.info
    }

    fn show(&mut self, image: &ProjectorImage) -> Result<(), ProjectorError> {
        self.info.check_image(image)?;
        let _span = tracing::debug_span!("projector_show", backend = "offscreen").entered();
        self.renderer.upload(&self.ctx, image)?;
        let frame = self.render_and_read()?;
        self.store(frame)?;
        self.clock.sleep(self.settle);
        Ok(())
    }
}
