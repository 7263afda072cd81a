//! The one wgpu pipeline every GPU projector shares: a pattern is uploaded as
//! an `R8Unorm` texture and drawn texel for texel (`textureLoad` at the
//! fragment's integer position: no sampler, so no filtering, scaling or
//! colour conversion) into a window surface or an offscreen texture.
//!
//! Exactness rests on two facts: an 8-bit value `v` is stored as `v / 255`
//! and written to an 8-bit UNORM target as `round(f * 255)`, which gives `v`
//! back; and the target format is never an `*Srgb` one, which would encode
//! the value (128 → 188).

use super::{ProjectorError, ProjectorImage};

const SHADER: &str = r#"
@group(0) @binding(0) var pattern: texture_2d<f32>;

// One triangle whose inside covers the whole target, so no vertex buffer.
@vertex
fn vs_main(@builtin(vertex_index) i: u32) -> @builtin(position) vec4<f32> {
    let x = f32((i << 1u) & 2u) * 2.0 - 1.0;
    let y = f32(i & 2u) * 2.0 - 1.0;
    return vec4<f32>(x, y, 0.0, 1.0);
}

@fragment
fn fs_main(@builtin(position) pos: vec4<f32>) -> @location(0) vec4<f32> {
    // pos.xy is the pixel centre (x + 0.5, y + 0.5), y down: floor gives
    // the texel with the same row and column.
    let texel = vec2<i32>(floor(pos.xy));
    let size = vec2<i32>(textureDimensions(pattern));
    if (texel.x >= size.x || texel.y >= size.y) {
        return vec4<f32>(0.0, 0.0, 0.0, 1.0);
    }
    let v = textureLoad(pattern, texel, 0).r;
    return vec4<f32>(v, v, v, 1.0);
}
"#;

/// A wgpu device and queue, with the adapter they came from.
pub struct GpuContext {
    pub instance: wgpu::Instance,
    pub adapter: wgpu::Adapter,
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
}

impl GpuContext {
    /// A context with no surface: the offscreen projector's. Honours
    /// `WGPU_BACKEND` (e.g. `vulkan`, `gl`) and `WGPU_ADAPTER_NAME`.
    pub fn headless() -> Result<Self, ProjectorError> {
        let instance =
            wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        Self::with_instance(instance, None)
    }

    /// A context on `instance` whose adapter can present to `surface`, if given.
    pub fn with_instance(
        instance: wgpu::Instance,
        surface: Option<&wgpu::Surface<'_>>,
    ) -> Result<Self, ProjectorError> {
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::default(),
            force_fallback_adapter: false,
            compatible_surface: surface,
            ..Default::default()
        }))
        .map_err(|e| {
            ProjectorError::Backend(format!(
                "no wgpu adapter{}: {e} (install a Vulkan driver, e.g. Mesa's lavapipe, or use the memory projector)",
                if surface.is_some() {
                    " that can present to the projector window"
                } else {
                    ""
                }
            ))
        })?;
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("scatterscan projector"),
            // A pattern is at most the projector's size; the adapter's own
            // limits allow the largest monitors, downlevel defaults may not.
            required_limits: adapter.limits(),
            ..Default::default()
        }))
        .map_err(|e| {
            ProjectorError::Backend(format!("wgpu device on {}: {e}", describe(&adapter)))
        })?;
        // wgpu's default handler panics on an uncaught validation error;
        // every operation here runs inside an error scope, so anything that
        // still reaches this handler is only worth a log line.
        device.on_uncaptured_error(std::sync::Arc::new(|e: wgpu::Error| {
            tracing::error!(error = %e, "uncaptured wgpu error");
        }));
        Ok(GpuContext {
            instance,
            adapter,
            device,
            queue,
        })
    }

    /// "name (backend, device type)", for logs and reports.
    pub fn adapter_description(&self) -> String {
        describe(&self.adapter)
    }

    /// Run `f`, turning any wgpu validation or out-of-memory error it
    /// raises into a `ProjectorError::Backend` naming `what`.
    pub fn checked<T>(&self, what: &str, f: impl FnOnce() -> T) -> Result<T, ProjectorError> {
        let validation = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let oom = self.device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let out = f();
        let oom = pollster::block_on(oom.pop());
        let validation = pollster::block_on(validation.pop());
        match oom.or(validation) {
            None => Ok(out),
            Some(e) => Err(ProjectorError::Backend(format!("{what}: {e}"))),
        }
    }
}

fn describe(adapter: &wgpu::Adapter) -> String {
    let info = adapter.get_info();
    format!("{} ({:?}, {:?})", info.name, info.backend, info.device_type)
}

/// Whether `format` stores 8-bit values unchanged (UNORM, 8 bits per
/// channel, no sRGB encoding): the only formats a pattern may be drawn to.
pub fn is_exact_format(format: wgpu::TextureFormat) -> bool {
    matches!(
        format,
        wgpu::TextureFormat::Bgra8Unorm | wgpu::TextureFormat::Rgba8Unorm
    )
}

/// The pattern texture and the pipeline that draws it.
pub struct PatternRenderer {
    pipeline: wgpu::RenderPipeline,
    layout: wgpu::BindGroupLayout,
    texture: wgpu::Texture,
    bind_group: wgpu::BindGroup,
    size: (usize, usize),
}

impl PatternRenderer {
    /// A renderer drawing into targets of `format`, showing black until the
    /// first upload. `format` must satisfy [`is_exact_format`].
    pub fn new(ctx: &GpuContext, format: wgpu::TextureFormat) -> Result<Self, ProjectorError> {
        if !is_exact_format(format) {
            return Err(ProjectorError::Backend(format!(
                "target format {format:?} would not show 8-bit values exactly (need Bgra8Unorm or Rgba8Unorm)"
            )));
        }
        ctx.checked("creating the pattern pipeline", || {
            let device = &ctx.device;
            let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some("pattern shader"),
                source: wgpu::ShaderSource::Wgsl(SHADER.into()),
            });
            let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("pattern bind group layout"),
                entries: &[wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::FRAGMENT,
                    ty: wgpu::BindingType::Texture {
                        sample_type: wgpu::TextureSampleType::Float { filterable: false },
                        view_dimension: wgpu::TextureViewDimension::D2,
                        multisampled: false,
                    },
                    count: None,
                }],
            });
            let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some("pattern pipeline layout"),
                bind_group_layouts: &[Some(&layout)],
                immediate_size: 0,
            });
            let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some("pattern pipeline"),
                layout: Some(&pipeline_layout),
                vertex: wgpu::VertexState {
                    module: &module,
                    entry_point: Some("vs_main"),
                    compilation_options: Default::default(),
                    buffers: &[],
                },
                primitive: wgpu::PrimitiveState::default(),
                depth_stencil: None,
                multisample: wgpu::MultisampleState::default(),
                fragment: Some(wgpu::FragmentState {
                    module: &module,
                    entry_point: Some("fs_main"),
                    compilation_options: Default::default(),
                    targets: &[Some(wgpu::ColorTargetState {
                        format,
                        blend: None,
                        write_mask: wgpu::ColorWrites::ALL,
                    })],
                }),
                multiview_mask: None,
                cache: None,
            });
            let (texture, bind_group) = create_pattern_texture(device, &layout, 1, 1);
            PatternRenderer {
                pipeline,
                layout,
                texture,
                bind_group,
                size: (1, 1),
            }
        })
        .and_then(|mut renderer| {
            // The 1x1 texture starts zeroed, but say so explicitly: black.
            renderer.upload(
                ctx,
                &ProjectorImage {
                    width: 1,
                    height: 1,
                    data: vec![0],
                },
            )?;
            Ok(renderer)
        })
    }

    /// Make `image` the pattern drawn from now on.
    pub fn upload(
        &mut self,
        ctx: &GpuContext,
        image: &ProjectorImage,
    ) -> Result<(), ProjectorError> {
        if image.width == 0 || image.height == 0 || image.data.len() != image.width * image.height {
            return Err(ProjectorError::Backend(format!(
                "pattern image {}x{} has {} bytes (need width * height > 0)",
                image.width,
                image.height,
                image.data.len()
            )));
        }
        let (w, h) = (
            to_u32(image.width, "pattern width")?,
            to_u32(image.height, "pattern height")?,
        );
        ctx.checked("uploading the pattern texture", || {
            if self.size != (image.width, image.height) {
                let (texture, bind_group) = create_pattern_texture(&ctx.device, &self.layout, w, h);
                self.texture = texture;
                self.bind_group = bind_group;
                self.size = (image.width, image.height);
            }
            ctx.queue.write_texture(
                wgpu::TexelCopyTextureInfo {
                    texture: &self.texture,
                    mip_level: 0,
                    origin: wgpu::Origin3d::ZERO,
                    aspect: wgpu::TextureAspect::All,
                },
                &image.data,
                wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(w),
                    rows_per_image: Some(h),
                },
                wgpu::Extent3d {
                    width: w,
                    height: h,
                    depth_or_array_layers: 1,
                },
            );
        })
    }

    /// Record drawing the current pattern into `target` (black where the
    /// target is larger than the pattern).
    pub fn draw(&self, encoder: &mut wgpu::CommandEncoder, target: &wgpu::TextureView) {
        let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
            label: Some("pattern pass"),
            color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                view: target,
                depth_slice: None,
                resolve_target: None,
                ops: wgpu::Operations {
                    load: wgpu::LoadOp::Clear(wgpu::Color::BLACK),
                    store: wgpu::StoreOp::Store,
                },
            })],
            depth_stencil_attachment: None,
            timestamp_writes: None,
            occlusion_query_set: None,
            multiview_mask: None,
        });
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &self.bind_group, &[]);
        pass.draw(0..3, 0..1);
    }
}

fn create_pattern_texture(
    device: &wgpu::Device,
    layout: &wgpu::BindGroupLayout,
    width: u32,
    height: u32,
) -> (wgpu::Texture, wgpu::BindGroup) {
    let texture = device.create_texture(&wgpu::TextureDescriptor {
        label: Some("pattern texture"),
        size: wgpu::Extent3d {
            width,
            height,
            depth_or_array_layers: 1,
        },
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format: wgpu::TextureFormat::R8Unorm,
        usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
        view_formats: &[],
    });
    let view = texture.create_view(&wgpu::TextureViewDescriptor::default());
    let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some("pattern bind group"),
        layout,
        entries: &[wgpu::BindGroupEntry {
            binding: 0,
            resource: wgpu::BindingResource::TextureView(&view),
        }],
    });
    (texture, bind_group)
}

pub(crate) fn to_u32(v: usize, what: &str) -> Result<u32, ProjectorError> {
    u32::try_from(v)
        .map_err(|_| ProjectorError::Backend(format!("{what} {v} does not fit a GPU texture")))
}
