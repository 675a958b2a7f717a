//! Batched headless rendering of [`Scene`]s into the learning stack's camera images.
//!
//! # Pipeline
//! Every object of a scene is an oriented box ([`SceneBox`]), so one render pipeline draws
//! everything: a unit cube mesh (36 vertices, flat per-face normals, corners at ±1) instanced
//! once per box, each instance carrying its centre, rotation quaternion, half extents and
//! albedo. A call to [`Renderer::render`] splits the scenes into submissions of at most
//! [`RendererOptions::max_batch`] scenes; each submission is
//! 1. one `write_buffer` of all the submission's box instances (scene after scene; within a
//!    scene the boxes with the smallest faces first, so the CPU rasterisers' depth test rejects
//!    most of the table and ground behind the objects instead of overwriting them),
//! 2. one render pass into the **atlas**: per (scene, view) tile a viewport + scissor, the
//!    view's camera (a uniform array of view-projection matrices selected by a dynamic
//!    offset), the scene's instance range as the instance vertex buffer, and one instanced draw,
//! 3. one `copy_texture_to_buffer` of the used part of the atlas and one map/readback,
//! 4. on the CPU, in parallel over tiles (rayon): the s×s box-filter downsample and the
//!    RGBA → channel-planar RGB conversion straight into the output.
//!
//! GPU resources (atlas, depth buffer, instance and readback buffers) are cached between
//! calls and grown when a larger batch or more boxes arrive. wgpu errors are caught in error
//! scopes and returned as [`RenderError::Device`] rather than panicking.
//!
//! # Backends
//! On a machine without a GPU, Mesa provides Vulkan lavapipe (preferred by wgpu when
//! `mesa-vulkan-drivers` is installed) and GL llvmpipe through EGL; both rasterise on the CPU.
//! [`Renderer::new`] honours `WGPU_BACKEND=gl|vulkan`; [`Renderer::with_backends`] pins one.
//!
//! # Atlas layout
//! A tile is `T = resolution · supersample` pixels square. Tile `t = scene_in_submission · V +
//! view` sits at column `t % cols`, row `t / cols`, i.e. at pixel `(col·T, row·T)`, of a
//! `cols × rows` grid sized for the atlas capacity (a power of two of scenes up to a full
//! submission) with the fewest empty cells, then the squarest: the paper's 16 scenes × 2 views
//! at 128² are 8 × 4 tiles of 256², a 2048 × 1024 atlas. The colour target is `Rgba8Unorm`, the
//! depth target `Depth32Float` (cleared to 1, `Less`, not stored). Only the used rows and
//! columns are copied out, with rows padded to 256 bytes (`COPY_BYTES_PER_ROW_ALIGNMENT`).
//!
//! # Shading
//! IsaacGym's camera renderer as the push-envs spec (§7, §14) describes it: four directional
//! lights of intensity 0.4 towards (±0.5, ±0.5, 0.55) (normalised), each with ambient 0.3
//! (summed: 1.2), no shadows, no textures:
//! `colour = min(1, albedo · (1.2 + Σᵢ 0.4 · max(0, n·lᵢ)))`, written as linear `Rgba8Unorm`
//! (no sRGB encoding). A white table therefore saturates to 255. Background (clear colour):
//! dark grey (0.2, 0.2, 0.2); scenes bring their own ground box.
//!
//! # Output layout
//! `[N, V, 3, R, R]` u8, row-major: scene, view (camera order), channel (R, G, B), image row
//! (row 0 at the top), column — the original's IsaacGym `image_buf [num_envs, 2, 3, 128, 128]`.
//! Each output pixel is the rounded mean of its s×s supersamples.
//!
//! # Determinism
//! The same scenes on the same adapter give identical bytes; batching does not change pixels
//! (each tile is drawn with only its own scene's instances at an integer pixel offset; tested on
//! llvmpipe and lavapipe). GL llvmpipe and Vulkan lavapipe differ only in a handful of edge
//! pixels where a supersample falls on the other side of an edge (11 of 393 216 bytes for
//! four 12-box scenes at 128²).

use std::num::NonZeroU64;
use std::sync::mpsc;
use std::time::Instant;

use bytemuck::{Pod, Zeroable};
use ec_data::scene::{Scene, SceneBox, SceneRenderer};
use glam::{Quat, Vec3};
use rayon::prelude::*;
use wgpu::util::DeviceExt;

use crate::camera::Camera;

/// Errors from creating the renderer or rendering.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// No adapter for the requested backends.
    #[error(
        "no graphics adapter was found (backends tried: {backends}). This renderer runs on the \
         CPU through Mesa: install `apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri \
         mesa-vulkan-drivers`, or pin a backend with WGPU_BACKEND=gl|vulkan"
    )]
    NoAdapter { backends: String },
    /// Device creation failed or the device reported an error.
    #[error("graphics device error: {0}")]
    Device(String),
    /// Bad options or bad scene data.
    #[error("invalid render input: {0}")]
    Invalid(String),
    /// Mapping or reading back the rendered atlas failed.
    #[error("readback failed: {0}")]
    Readback(String),
}

/// What to render and how.
#[derive(Debug, Clone, PartialEq)]
pub struct RendererOptions {
    /// Output image side, pixels (images are square).
    pub resolution: u32,
    /// Supersampling factor per axis: tiles are rendered at `resolution · supersample` and
    /// box-filtered down (the original's `cameraSupersampleRatio`, 2).
    pub supersample: u32,
    /// Views, in output order.
    pub cameras: Vec<Camera>,
    /// Scenes per GPU submission (one atlas, one readback). Larger batches are split.
    pub max_batch: usize,
}

impl RendererOptions {
    /// The paper's setup: front and side cameras, 2× supersampling, 16 scenes per submission.
    pub fn paper(resolution: u32) -> Self {
        Self { resolution, supersample: 2, cameras: Camera::paper_views(), max_batch: 16 }
    }

    /// Checks the options, naming the offending field.
    pub fn validate(&self) -> Result<(), RenderError> {
        let invalid = |m: String| Err(RenderError::Invalid(m));
        if self.resolution == 0 {
            return invalid("resolution must be ≥ 1, got 0".into());
        }
        if self.supersample == 0 {
            return invalid("supersample must be ≥ 1, got 0".into());
        }
        if self.cameras.is_empty() {
            return invalid("cameras must name at least one view, got none".into());
        }
        if self.max_batch == 0 {
            return invalid("max_batch must be ≥ 1, got 0".into());
        }
        if self.resolution.checked_mul(self.supersample).is_none() {
            return invalid(format!(
                "resolution × supersample overflows: {} × {}",
                self.resolution, self.supersample
            ));
        }
        for cam in &self.cameras {
            cam.validate().map_err(RenderError::Invalid)?;
        }
        Ok(())
    }

    fn tile_size(&self) -> u32 {
        self.resolution * self.supersample
    }
}

/// One corner of the unit cube.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct Vertex {
    position: [f32; 3],
    normal: [f32; 3],
}

/// One box, as the vertex shader reads it (instance-stepped vertex buffer).
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
struct Instance {
    center: [f32; 3],
    rotation: [f32; 4],
    half_extents: [f32; 3],
    color: [f32; 3],
}

const INSTANCE_SIZE: u64 = std::mem::size_of::<Instance>() as u64;
const CLEAR_COLOR: wgpu::Color = wgpu::Color { r: 0.2, g: 0.2, b: 0.2, a: 1.0 };
const COLOR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
const VIEW_UNIFORM_SIZE: u64 = 64; // one mat4x4<f32>

/// The 36 vertices of the cube [-1, 1]³, two counter-clockwise (seen from outside) triangles
/// per face, each vertex carrying its face's normal.
fn unit_cube() -> Vec<Vertex> {
    let mut out = Vec::with_capacity(36);
    for axis in 0..3 {
        for sign in [1.0f32, -1.0] {
            let mut n = Vec3::ZERO;
            n[axis] = sign;
            // (u, v, n) right-handed, so (u, v) counter-clockwise seen from +n.
            let (mut u, mut v) = (Vec3::ZERO, Vec3::ZERO);
            u[(axis + 1) % 3] = 1.0;
            v[(axis + 2) % 3] = 1.0;
            if sign < 0.0 {
                std::mem::swap(&mut u, &mut v);
            }
            for (a, b) in
                [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
            {
                out.push(Vertex { position: (n + a * u + b * v).into(), normal: n.into() });
            }
        }
    }
    out
}

/// Converts and checks one box.
fn instance(scene: usize, index: usize, b: &SceneBox) -> Result<Instance, RenderError> {
    let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
    let bad = |what: &str| {
        Err(RenderError::Invalid(format!("scene {scene}, box {index}: {what}: {b:?}")))
    };
    if !(finite(&b.center) && finite(&b.rotation) && finite(&b.half_extents) && finite(&b.color)) {
        return bad("non-finite field");
    }
    if b.half_extents.iter().any(|&h| h < 0.0) {
        return bad("negative half extent");
    }
    let q = Quat::from_array(b.rotation);
    let len = q.length();
    if len < 1e-6 {
        return bad("zero rotation quaternion");
    }
    let q = q / len;
    Ok(Instance {
        center: b.center,
        rotation: q.to_array(),
        half_extents: b.half_extents,
        color: b.color,
    })
}

/// Largest face area of a box (up to a factor 4): the draw-order key.
fn face_area(b: &Instance) -> f32 {
    let [x, y, z] = b.half_extents;
    (x * y).max(y * z).max(x * z)
}

/// The cached colour/depth targets and readback buffer, sized for `capacity` tiles.
struct Atlas {
    capacity: usize,
    cols: u32,
    color: wgpu::Texture,
    color_view: wgpu::TextureView,
    depth_view: wgpu::TextureView,
    readback: wgpu::Buffer,
}

/// Grid columns and rows for `tiles` tiles with at most `max_per_axis` tiles per side:
/// the fewest empty cells, then the squarest (`cols ≥ rows`). Power-of-two tile counts
/// (the usual 2 views × 2ᵏ scenes) fill their grid exactly, e.g. 32 tiles → 8 × 4.
fn grid(tiles: usize, max_per_axis: usize) -> (u32, u32) {
    let tiles = tiles.max(1);
    let mut square = 1;
    while square * square < tiles {
        square += 1;
    }
    let mut best = (square, tiles.div_ceil(square));
    for cols in square..=(2 * square).min(max_per_axis.max(square)) {
        let rows = tiles.div_ceil(cols);
        if rows <= max_per_axis && cols * rows < best.0 * best.1 {
            best = (cols, rows);
        }
    }
    (best.0 as u32, best.1 as u32)
}

fn padded_row_bytes(width: u32) -> u32 {
    (width * 4).next_multiple_of(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT)
}

/// Multi-view batched box renderer. See the [module docs](self).
pub struct Renderer {
    opts: RendererOptions,
    adapter: wgpu::Adapter,
    device: wgpu::Device,
    queue: wgpu::Queue,
    pipeline: wgpu::RenderPipeline,
    view_bind_group: wgpu::BindGroup,
    /// Bytes between consecutive cameras' matrices in the view uniform buffer.
    view_stride: u32,
    cube: wgpu::Buffer,
    instances: Option<wgpu::Buffer>,
    atlas: Option<Atlas>,
    /// Scenes per submission: `max_batch`, reduced if the atlas would not fit the adapter's
    /// texture or buffer limits.
    scenes_per_submission: usize,
    /// Atlas tiles that fit along one side of the largest texture the adapter allows.
    max_tiles_per_axis: usize,
    staging: Vec<Instance>,
}

impl std::fmt::Debug for Renderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let info = self.adapter.get_info();
        f.debug_struct("Renderer")
            .field("opts", &self.opts)
            .field("adapter", &info.name)
            .field("backend", &info.backend)
            .field("scenes_per_submission", &self.scenes_per_submission)
            .finish_non_exhaustive()
    }
}

/// Runs `f` inside out-of-memory, validation and internal error scopes and turns anything they
/// caught into [`RenderError::Device`] (instead of wgpu's default panic).
fn scoped<T>(device: &wgpu::Device, what: &str, f: impl FnOnce() -> T) -> Result<T, RenderError> {
    let oom = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
    let validation = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let internal = device.push_error_scope(wgpu::ErrorFilter::Internal);
    let out = f();
    let errors: Vec<String> = [internal.pop(), validation.pop(), oom.pop()]
        .into_iter()
        .filter_map(pollster::block_on)
        .map(|e| e.to_string())
        .collect();
    if errors.is_empty() {
        Ok(out)
    } else {
        Err(RenderError::Device(format!("{what}: {}", errors.join("; "))))
    }
}

impl Renderer {
    /// Creates a renderer on the backends named by `WGPU_BACKEND` (e.g. `gl`, `vulkan`, or a
    /// comma-separated list), or on any backend when it is unset or blank.
    pub fn new(opts: RendererOptions) -> Result<Self, RenderError> {
        let backends = match std::env::var("WGPU_BACKEND") {
            Ok(v) if !v.trim().is_empty() => match wgpu::Backends::from_env() {
                Some(b) if !b.is_empty() => b,
                _ => {
                    return Err(RenderError::Invalid(format!(
                        "WGPU_BACKEND={v:?} names no known backend; use gl, vulkan \
                         (or a comma-separated list), or unset it to try all"
                    )));
                }
            },
            _ => wgpu::Backends::all(),
        };
        Self::with_backends(opts, backends)
    }

    /// Creates a renderer on the given backends (e.g. `wgpu::Backends::GL` to pin one).
    pub fn with_backends(
        opts: RendererOptions,
        backends: wgpu::Backends,
    ) -> Result<Self, RenderError> {
        opts.validate()?;
        let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
        desc.backends = backends;
        let wgpu_instance = wgpu::Instance::new(desc);
        let adapter =
            pollster::block_on(wgpu_instance.request_adapter(&wgpu::RequestAdapterOptions {
                power_preference: wgpu::PowerPreference::default(),
                force_fallback_adapter: false,
                compatible_surface: None,
                ..Default::default()
            }))
            .map_err(|e| RenderError::NoAdapter { backends: format!("{backends:?} ({e})") })?;
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("ec-render"),
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .map_err(|e| {
            RenderError::Device(format!("requesting a device from {:?}: {e}", adapter.get_info()))
        })?;

        let tile = opts.tile_size();
        let max_dim = limits.max_texture_dimension_2d;
        if tile > max_dim {
            return Err(RenderError::Invalid(format!(
                "resolution × supersample = {tile} exceeds the adapter's maximum texture size {max_dim}"
            )));
        }
        let views = opts.cameras.len();
        let per_axis = (max_dim / tile) as usize;
        let mut scenes_per_submission = opts.max_batch.min(per_axis * per_axis / views);
        let atlas_bytes = |scenes: usize| {
            let (cols, rows) = grid(scenes * views, per_axis);
            u64::from(padded_row_bytes(cols * tile)) * u64::from(rows * tile)
        };
        while scenes_per_submission > 0
            && atlas_bytes(scenes_per_submission) > limits.max_buffer_size
        {
            scenes_per_submission -= 1;
        }
        if scenes_per_submission == 0 {
            return Err(RenderError::Invalid(format!(
                "{views} views of {tile}² pixels do not fit one {max_dim}² texture / {}-byte buffer",
                limits.max_buffer_size
            )));
        }

        let view_stride =
            (VIEW_UNIFORM_SIZE as u32).next_multiple_of(limits.min_uniform_buffer_offset_alignment);
        let mut view_data = vec![0u8; view_stride as usize * views];
        for (i, cam) in opts.cameras.iter().enumerate() {
            let m = cam.view_proj(1.0).to_cols_array();
            let at = i * view_stride as usize;
            view_data[at..at + VIEW_UNIFORM_SIZE as usize]
                .copy_from_slice(bytemuck::cast_slice(&m));
        }

        let (pipeline, view_bind_group, cube) = scoped(&device, "creating the pipeline", || {
            let views_buffer = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("ec-render views"),
                contents: &view_data,
                usage: wgpu::BufferUsages::UNIFORM,
            });
            let cube = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("ec-render unit cube"),
                contents: bytemuck::cast_slice(&unit_cube()),
                usage: wgpu::BufferUsages::VERTEX,
            });
            let bgl = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("ec-render views"),
                entries: &[wgpu::BindGroupLayoutEntry {
                    binding: 0,
                    visibility: wgpu::ShaderStages::VERTEX,
                    ty: wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Uniform,
                        has_dynamic_offset: true,
                        min_binding_size: NonZeroU64::new(VIEW_UNIFORM_SIZE),
                    },
                    count: None,
                }],
            });
            let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("ec-render views"),
                layout: &bgl,
                entries: &[wgpu::BindGroupEntry {
                    binding: 0,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &views_buffer,
                        offset: 0,
                        size: NonZeroU64::new(VIEW_UNIFORM_SIZE),
                    }),
                }],
            });
            let layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some("ec-render"),
                bind_group_layouts: &[Some(&bgl)],
                immediate_size: 0,
            });
            let shader = device.create_shader_module(wgpu::include_wgsl!("shader.wgsl"));
            let pipeline = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some("ec-render boxes"),
                layout: Some(&layout),
                vertex: wgpu::VertexState {
                    module: &shader,
                    entry_point: Some("vs_main"),
                    compilation_options: Default::default(),
                    buffers: &[
                        Some(wgpu::VertexBufferLayout {
                            array_stride: std::mem::size_of::<Vertex>() as u64,
                            step_mode: wgpu::VertexStepMode::Vertex,
                            attributes: &wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3],
                        }),
                        Some(wgpu::VertexBufferLayout {
                            array_stride: INSTANCE_SIZE,
                            step_mode: wgpu::VertexStepMode::Instance,
                            attributes: &wgpu::vertex_attr_array![
                                2 => Float32x3, 3 => Float32x4, 4 => Float32x3, 5 => Float32x3
                            ],
                        }),
                    ],
                },
                primitive: wgpu::PrimitiveState {
                    topology: wgpu::PrimitiveTopology::TriangleList,
                    front_face: wgpu::FrontFace::Ccw,
                    cull_mode: Some(wgpu::Face::Back),
                    ..Default::default()
                },
                depth_stencil: Some(wgpu::DepthStencilState {
                    format: DEPTH_FORMAT,
                    depth_write_enabled: Some(true),
                    depth_compare: Some(wgpu::CompareFunction::Less),
                    stencil: Default::default(),
                    bias: Default::default(),
                }),
                multisample: Default::default(),
                fragment: Some(wgpu::FragmentState {
                    module: &shader,
                    entry_point: Some("fs_main"),
                    compilation_options: Default::default(),
                    targets: &[Some(wgpu::ColorTargetState {
                        format: COLOR_FORMAT,
                        blend: None,
                        write_mask: wgpu::ColorWrites::ALL,
                    })],
                }),
                multiview_mask: None,
                cache: None,
            });
            (pipeline, bind_group, cube)
        })?;

        Ok(Self {
            opts,
            adapter,
            device,
            queue,
            pipeline,
            view_bind_group,
            view_stride,
            cube,
            instances: None,
            atlas: None,
            scenes_per_submission,
            max_tiles_per_axis: per_axis,
            staging: Vec::new(),
        })
    }

    /// The adapter in use (name, backend, driver).
    pub fn adapter_info(&self) -> wgpu::AdapterInfo {
        self.adapter.get_info()
    }

    /// The options the renderer was created with.
    pub fn options(&self) -> &RendererOptions {
        &self.opts
    }

    /// Scenes per GPU submission: `max_batch`, or fewer if the adapter's limits require it.
    pub fn scenes_per_submission(&self) -> usize {
        self.scenes_per_submission
    }

    /// Bytes of one scene's output: `V · 3 · R · R`.
    pub fn bytes_per_scene(&self) -> usize {
        let r = self.opts.resolution as usize;
        self.opts.cameras.len() * 3 * r * r
    }

    /// Renders every scene from every view: `[N, V, 3, R, R]` u8 (see the module docs).
    /// All scenes are checked before anything is drawn; a bad box gives
    /// [`RenderError::Invalid`] naming the scene and box.
    pub fn render(&mut self, scenes: &[Scene]) -> Result<Vec<u8>, RenderError> {
        for (s, scene) in scenes.iter().enumerate() {
            for (i, b) in scene.boxes.iter().enumerate() {
                instance(s, i, b)?;
            }
        }
        let per_scene = self.bytes_per_scene();
        let mut out = vec![0u8; scenes.len() * per_scene];
        for (chunk, dst) in scenes
            .chunks(self.scenes_per_submission)
            .zip(out.chunks_mut(self.scenes_per_submission * per_scene))
        {
            self.render_submission(chunk, dst)?;
        }
        Ok(out)
    }

    /// Makes sure the atlas holds `tiles` tiles, re-creating it (larger) if not.
    fn ensure_atlas(&mut self, tiles: usize) -> Result<(), RenderError> {
        if self.atlas.as_ref().is_some_and(|a| a.capacity >= tiles) {
            return Ok(());
        }
        // Grow in powers of two of scenes, up to a full submission, to avoid re-creating the
        // atlas for every slightly larger batch.
        let views = self.opts.cameras.len();
        let scenes = tiles.div_ceil(views).next_power_of_two().min(self.scenes_per_submission);
        let capacity = scenes * views;
        let tile = self.opts.tile_size();
        let (cols, rows) = grid(capacity, self.max_tiles_per_axis);
        let (width, height) = (cols * tile, rows * tile);
        let padded_bytes_per_row = padded_row_bytes(width);
        let device = &self.device;
        let atlas = scoped(device, "creating the atlas", || {
            let size = wgpu::Extent3d { width, height, depth_or_array_layers: 1 };
            let texture = |label, format, usage| {
                device.create_texture(&wgpu::TextureDescriptor {
                    label: Some(label),
                    size,
                    mip_level_count: 1,
                    sample_count: 1,
                    dimension: wgpu::TextureDimension::D2,
                    format,
                    usage,
                    view_formats: &[],
                })
            };
            let color = texture(
                "ec-render atlas",
                COLOR_FORMAT,
                wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::COPY_SRC,
            );
            let depth =
                texture("ec-render depth", DEPTH_FORMAT, wgpu::TextureUsages::RENDER_ATTACHMENT);
            let readback = device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("ec-render readback"),
                size: u64::from(padded_bytes_per_row) * u64::from(height),
                usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
                mapped_at_creation: false,
            });
            Atlas {
                capacity,
                cols,
                color_view: color.create_view(&Default::default()),
                depth_view: depth.create_view(&Default::default()),
                color,
                readback,
            }
        })?;
        self.atlas = Some(atlas);
        Ok(())
    }

    /// Makes sure the instance buffer holds `count` instances.
    fn ensure_instances(&mut self, count: usize) -> Result<(), RenderError> {
        let needed = (count.max(1) as u64) * INSTANCE_SIZE;
        if self.instances.as_ref().is_some_and(|b| b.size() >= needed) {
            return Ok(());
        }
        let size = needed.next_power_of_two().max(64 * INSTANCE_SIZE);
        let device = &self.device;
        let buffer = scoped(device, "creating the instance buffer", || {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("ec-render instances"),
                size,
                usage: wgpu::BufferUsages::VERTEX | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        })?;
        self.instances = Some(buffer);
        Ok(())
    }

    /// Renders at most `scenes_per_submission` scenes into `out` (`scenes.len()` scenes' bytes).
    fn render_submission(&mut self, scenes: &[Scene], out: &mut [u8]) -> Result<(), RenderError> {
        let views = self.opts.cameras.len();
        let tiles = scenes.len() * views;
        self.ensure_atlas(tiles)?;

        // Instances of all scenes back to back; `ranges[s]` is scene s's slice.
        self.staging.clear();
        let mut ranges = Vec::with_capacity(scenes.len());
        for (s, scene) in scenes.iter().enumerate() {
            let start = self.staging.len();
            for (i, b) in scene.boxes.iter().enumerate() {
                self.staging.push(instance(s, i, b)?);
            }
            // Small boxes first: on the CPU rasterisers the depth test then rejects most of the
            // ground and table behind the objects instead of overwriting them (less fill).
            self.staging[start..].sort_by(|a, b| face_area(a).total_cmp(&face_area(b)));
            ranges.push(start as u64..self.staging.len() as u64);
        }
        self.ensure_instances(self.staging.len())?;

        let (Some(atlas), Some(instances)) = (&self.atlas, &self.instances) else {
            return Err(RenderError::Device("GPU buffers missing after allocation".into()));
        };
        let tile = self.opts.tile_size();
        // Only the used part of the atlas is copied (and mapped): a small batch in a large
        // atlas reads back little more than its own tiles.
        let cols = atlas.cols;
        let used_width = (tiles as u32).min(cols) * tile;
        let used_height = (tiles as u32).div_ceil(cols) * tile;
        let bpr = padded_row_bytes(used_width);

        scoped(&self.device, "rendering", || {
            if !self.staging.is_empty() {
                self.queue.write_buffer(instances, 0, bytemuck::cast_slice(&self.staging));
            }
            let mut encoder = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("ec-render"),
            });
            {
                let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                    label: Some("ec-render atlas"),
                    color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                        view: &atlas.color_view,
                        depth_slice: None,
                        resolve_target: None,
                        ops: wgpu::Operations {
                            load: wgpu::LoadOp::Clear(CLEAR_COLOR),
                            store: wgpu::StoreOp::Store,
                        },
                    })],
                    depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                        view: &atlas.depth_view,
                        depth_ops: Some(wgpu::Operations {
                            load: wgpu::LoadOp::Clear(1.0),
                            store: wgpu::StoreOp::Discard,
                        }),
                        stencil_ops: None,
                    }),
                    ..Default::default()
                });
                pass.set_pipeline(&self.pipeline);
                pass.set_vertex_buffer(0, self.cube.slice(..));
                for (s, range) in ranges.iter().enumerate() {
                    if range.is_empty() {
                        continue;
                    }
                    let count = (range.end - range.start) as u32;
                    pass.set_vertex_buffer(
                        1,
                        instances.slice(range.start * INSTANCE_SIZE..range.end * INSTANCE_SIZE),
                    );
                    for v in 0..views {
                        let t = (s * views + v) as u32;
                        let (x, y) = ((t % cols) * tile, (t / cols) * tile);
                        pass.set_viewport(x as f32, y as f32, tile as f32, tile as f32, 0.0, 1.0);
                        pass.set_scissor_rect(x, y, tile, tile);
                        pass.set_bind_group(
                            0,
                            &self.view_bind_group,
                            &[v as u32 * self.view_stride],
                        );
                        pass.draw(0..36, 0..count);
                    }
                }
            }
            encoder.copy_texture_to_buffer(
                wgpu::TexelCopyTextureInfo {
                    texture: &atlas.color,
                    mip_level: 0,
                    origin: wgpu::Origin3d::ZERO,
                    aspect: wgpu::TextureAspect::All,
                },
                wgpu::TexelCopyBufferInfo {
                    buffer: &atlas.readback,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: 0,
                        bytes_per_row: Some(bpr),
                        rows_per_image: Some(used_height),
                    },
                },
                wgpu::Extent3d { width: used_width, height: used_height, depth_or_array_layers: 1 },
            );
            self.queue.submit([encoder.finish()]);
        })?;

        // One map of the used rows, then the CPU post-process straight into `out`.
        let slice = atlas.readback.slice(..u64::from(bpr) * u64::from(used_height));
        let (tx, rx) = mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            // The receiver outlives the poll below; a failed send only means it gave up.
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| RenderError::Readback(format!("waiting for the GPU: {e}")))?;
        match rx.try_recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(RenderError::Readback(format!("mapping the atlas: {e}"))),
            Err(e) => return Err(RenderError::Readback(format!("map callback did not run: {e}"))),
        }
        let result = (|| {
            let mapped = slice
                .get_mapped_range()
                .map_err(|e| RenderError::Readback(format!("reading the mapped atlas: {e}")))?;
            let src: &[u8] = &mapped;
            let r = self.opts.resolution as usize;
            let s = self.opts.supersample as usize;
            out.par_chunks_mut(3 * r * r).enumerate().for_each(|(t, dst)| {
                let t = t as u32;
                let origin =
                    ((t / cols) * tile) as usize * bpr as usize + ((t % cols) * tile) as usize * 4;
                downsample_tile(&src[origin..], bpr as usize, r, s, dst);
            });
            Ok(())
        })();
        atlas.readback.unmap();
        result
    }
}

/// Box-filters one `(r·s)²` RGBA tile (rows `stride` bytes apart, starting at `src[0]`) down to
/// `r²` and writes it channel-planar (`[3, r, r]`) into `dst`, rounding to nearest.
fn downsample_tile(src: &[u8], stride: usize, r: usize, s: usize, dst: &mut [u8]) {
    // Constant factors let the compiler unroll the inner loops for the common cases.
    match s {
        1 => downsample_fixed::<1>(src, stride, r, dst),
        2 => downsample_2x2(src, stride, r, dst),
        3 => downsample_fixed::<3>(src, stride, r, dst),
        4 => downsample_fixed::<4>(src, stride, r, dst),
        _ => downsample_any(src, stride, r, s, dst),
    }
}

/// The paper's case (supersample 2), written so the compiler keeps it branch- and
/// bounds-check-free: two source rows of 8-byte pixel pairs per output row.
fn downsample_2x2(src: &[u8], stride: usize, r: usize, dst: &mut [u8]) {
    let (red, rest) = dst.split_at_mut(r * r);
    let (green, blue) = rest.split_at_mut(r * r);
    let row_bytes = r * 8;
    for (y, ((red, green), blue)) in red
        .chunks_exact_mut(r)
        .zip(green.chunks_exact_mut(r))
        .zip(blue.chunks_exact_mut(r))
        .enumerate()
    {
        let top = &src[2 * y * stride..][..row_bytes];
        let bottom = &src[(2 * y + 1) * stride..][..row_bytes];
        let pairs = top.chunks_exact(8).zip(bottom.chunks_exact(8));
        for ((((a, b), red), green), blue) in
            pairs.zip(red.iter_mut()).zip(green.iter_mut()).zip(blue.iter_mut())
        {
            let mean = |c: usize| {
                let sum =
                    u16::from(a[c]) + u16::from(a[c + 4]) + u16::from(b[c]) + u16::from(b[c + 4]);
                ((sum + 2) >> 2) as u8
            };
            *red = mean(0);
            *green = mean(1);
            *blue = mean(2);
        }
    }
}

fn downsample_fixed<const S: usize>(src: &[u8], stride: usize, r: usize, dst: &mut [u8]) {
    let n = (S * S) as u32;
    let (red, rest) = dst.split_at_mut(r * r);
    let (green, blue) = rest.split_at_mut(r * r);
    for y in 0..r {
        let rows: [&[u8]; S] = std::array::from_fn(|k| {
            let at = (y * S + k) * stride;
            &src[at..at + r * S * 4]
        });
        let out = y * r..(y + 1) * r;
        let (red, green, blue) = (&mut red[out.clone()], &mut green[out.clone()], &mut blue[out]);
        for x in 0..r {
            let mut sum = [0u32; 3];
            for row in &rows {
                for px in row[x * S * 4..(x + 1) * S * 4].chunks_exact(4) {
                    sum[0] += u32::from(px[0]);
                    sum[1] += u32::from(px[1]);
                    sum[2] += u32::from(px[2]);
                }
            }
            red[x] = ((sum[0] + n / 2) / n) as u8;
            green[x] = ((sum[1] + n / 2) / n) as u8;
            blue[x] = ((sum[2] + n / 2) / n) as u8;
        }
    }
}

fn downsample_any(src: &[u8], stride: usize, r: usize, s: usize, dst: &mut [u8]) {
    let n = (s * s) as u32;
    for y in 0..r {
        for x in 0..r {
            let mut sum = [0u32; 3];
            for sy in 0..s {
                let row = (y * s + sy) * stride + x * s * 4;
                for px in src[row..row + s * 4].chunks_exact(4) {
                    for c in 0..3 {
                        sum[c] += u32::from(px[c]);
                    }
                }
            }
            for c in 0..3 {
                dst[c * r * r + y * r + x] = ((sum[c] + n / 2) / n) as u8;
            }
        }
    }
}

impl SceneRenderer for Renderer {
    fn num_views(&self) -> usize {
        self.opts.cameras.len()
    }

    fn resolution(&self) -> u32 {
        self.opts.resolution
    }

    fn view_names(&self) -> Vec<String> {
        self.opts.cameras.iter().map(|c| c.name.clone()).collect()
    }

    fn render(&mut self, scenes: &[Scene]) -> Result<Vec<u8>, String> {
        Renderer::render(self, scenes).map_err(|e| e.to_string())
    }
}

/// A tabletop scene like the push environments': ground, table, robot pedestal, and
/// `boxes - 3` cubes (or fewer boxes if `boxes < 3`), laid out deterministically from `seed`.
/// Used by the throughput benchmark and tests.
pub fn benchmark_scene(boxes: usize, seed: u64) -> Scene {
    let fixed = [
        SceneBox {
            center: [0.0, 0.0, -0.01],
            rotation: [0.0, 0.0, 0.0, 1.0],
            half_extents: [3.0, 3.0, 0.01],
            color: [0.25, 0.25, 0.26], // ≈ 130 grey under the lights, like the published images
        },
        SceneBox {
            center: [0.0, 0.0, 1.0],
            rotation: [0.0, 0.0, 0.0, 1.0],
            half_extents: [0.25, 0.3, 0.025],
            color: [1.0, 1.0, 1.0],
        },
        SceneBox {
            center: [-0.51, 0.0, 0.92],
            rotation: [0.0, 0.0, 0.0, 1.0],
            half_extents: [0.1, 0.1, 0.025],
            color: [0.3, 0.3, 0.3],
        },
    ];
    const COLORS: [[f32; 3]; 6] = [
        [0.6, 0.1, 0.0],
        [0.0, 0.6, 0.1],
        [0.0, 0.1, 0.8],
        [0.7, 0.7, 0.0],
        [0.5, 0.0, 0.5],
        [0.0, 0.9, 0.9],
    ];
    // SplitMix64: a few well-mixed deterministic numbers without a dependency.
    let mut state = seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut next = || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32
    };
    let mut scene = Scene { boxes: fixed.iter().take(boxes).copied().collect() };
    for j in 0..boxes.saturating_sub(fixed.len()) {
        let (x, y, yaw) = (next() * 0.4 - 0.2, next() * 0.5 - 0.25, next() * std::f32::consts::TAU);
        scene.boxes.push(SceneBox {
            center: [x, y, 1.0425],
            rotation: Quat::from_rotation_z(yaw).to_array(),
            half_extents: [0.0175; 3],
            color: COLORS[j % COLORS.len()],
        });
    }
    scene
}

/// Measures rendering throughput with the paper's options (front + side, supersample 2,
/// `max_batch` 16) at `resolution`, on the backend [`Renderer::new`] picks: renders `batch`
/// scenes of `boxes_per_scene` boxes (see [`benchmark_scene`]) `iterations` times after two
/// warm-up calls and returns observations per second at the **median** call time (robust to
/// the noisy neighbours of a shared CPU machine). One observation is all views of one scene,
/// readback, downsample and planar conversion included.
pub fn bench_throughput(
    resolution: u32,
    batch: usize,
    boxes_per_scene: usize,
    iterations: usize,
) -> Result<f64, RenderError> {
    let mut renderer = Renderer::new(RendererOptions::paper(resolution))?;
    let scenes: Vec<Scene> =
        (0..batch).map(|i| benchmark_scene(boxes_per_scene, i as u64)).collect();
    for _ in 0..2 {
        renderer.render(&scenes)?;
    }
    let mut secs = Vec::with_capacity(iterations.max(1));
    for _ in 0..iterations.max(1) {
        let start = Instant::now();
        std::hint::black_box(renderer.render(&scenes)?);
        secs.push(start.elapsed().as_secs_f64());
    }
    secs.sort_by(f64::total_cmp);
    let median = secs[secs.len() / 2].max(1e-9);
    Ok(batch as f64 / median)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renderer_can_move_between_threads() {
        fn assert_send<T: Send>() {}
        assert_send::<Renderer>();
    }

    #[test]
    fn unit_cube_faces_are_counter_clockwise_from_outside() {
        let cube = unit_cube();
        assert_eq!(cube.len(), 36);
        for tri in cube.chunks_exact(3) {
            let [a, b, c] = [0, 1, 2].map(|i| Vec3::from(tri[i].position));
            let n = Vec3::from(tri[0].normal);
            assert!((b - a).cross(c - a).normalize().dot(n) > 0.999, "{tri:?}");
            for v in tri {
                assert!(Vec3::from(v.position).dot(n) > 0.999, "vertex off its face: {v:?}");
            }
        }
    }

    #[test]
    fn grid_holds_all_tiles_within_limits() {
        for max in [1000, 8, 5] {
            for tiles in 1..=(max * max).min(300) {
                let (cols, rows) = grid(tiles, max);
                assert!((cols * rows) as usize >= tiles, "{tiles}: {cols}×{rows}");
                assert!(cols as usize <= max && rows as usize <= max, "{tiles}: {cols}×{rows}");
                assert!(cols >= rows, "{tiles}: {cols}×{rows}");
            }
        }
        assert_eq!(grid(32, 32), (8, 4));
        assert_eq!(grid(16, 32), (4, 4));
        assert_eq!(grid(2, 32), (2, 1));
        assert_eq!(grid(1, 32), (1, 1));
        assert_eq!(grid(32, 6), (6, 6));
    }

    /// A synthetic RGBA tile with distinct values, downsampled by the fixed and generic paths.
    #[test]
    fn downsample_averages_blocks_and_writes_planar_rgb() {
        let (r, s) = (3usize, 2usize);
        let stride = r * s * 4 + 8; // padded rows
        let mut src = vec![0u8; stride * r * s];
        for y in 0..r * s {
            for x in 0..r * s {
                let p = y * stride + x * 4;
                src[p] = (10 * x + y) as u8;
                src[p + 1] = 200;
                src[p + 2] = ((x + y) % 2 * 255) as u8;
                src[p + 3] = 255;
            }
        }
        let mut fixed = vec![0u8; 3 * r * r];
        let mut generic = vec![0u8; 3 * r * r];
        downsample_tile(&src, stride, r, s, &mut fixed);
        downsample_any(&src, stride, r, s, &mut generic);
        assert_eq!(fixed, generic);
        downsample_fixed::<2>(&src, stride, r, &mut generic);
        assert_eq!(fixed, generic);
        for y in 0..r {
            for x in 0..r {
                // Mean of (10·x' + y') over the 2×2 block: 10·(2x + 0.5) + (2y + 0.5) = 20x + 2y + 5.5.
                let expected_red = (20 * x + 2 * y + 6) as u8; // 5.5 rounds up
                assert_eq!(fixed[y * r + x], expected_red, "red at ({x}, {y})");
                assert_eq!(fixed[r * r + y * r + x], 200, "green at ({x}, {y})");
                assert_eq!(fixed[2 * r * r + y * r + x], 128, "blue at ({x}, {y})"); // 127.5 → 128
            }
        }
    }

    #[test]
    fn invalid_boxes_are_rejected() {
        let good = SceneBox {
            center: [0.0; 3],
            rotation: [0.0, 0.0, 0.0, 1.0],
            half_extents: [0.1; 3],
            color: [1.0; 3],
        };
        assert!(instance(0, 0, &good).is_ok());
        let cases = [
            SceneBox { center: [f32::NAN, 0.0, 0.0], ..good },
            SceneBox { rotation: [0.0, 0.0, 0.0, f32::INFINITY], ..good },
            SceneBox { rotation: [0.0; 4], ..good },
            SceneBox { half_extents: [0.1, -0.1, 0.1], ..good },
            SceneBox { color: [f32::NAN, 0.0, 0.0], ..good },
        ];
        for b in cases {
            assert!(
                matches!(instance(3, 7, &b), Err(RenderError::Invalid(m)) if m.contains("scene 3, box 7"))
            );
        }
    }

    #[test]
    fn options_are_validated() {
        assert!(RendererOptions::paper(128).validate().is_ok());
        let bad = [
            RendererOptions { resolution: 0, ..RendererOptions::paper(128) },
            RendererOptions { supersample: 0, ..RendererOptions::paper(128) },
            RendererOptions { cameras: vec![], ..RendererOptions::paper(128) },
            RendererOptions { max_batch: 0, ..RendererOptions::paper(128) },
        ];
        for opts in bad {
            assert!(matches!(opts.validate(), Err(RenderError::Invalid(_))), "{opts:?}");
        }
    }

    #[test]
    fn no_adapter_message_names_the_packages_and_backend_switch() {
        let msg = RenderError::NoAdapter { backends: "GL".into() }.to_string();
        assert!(msg.contains("no graphics adapter was found"), "{msg}");
        assert!(
            msg.contains(
                "apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri mesa-vulkan-drivers"
            )
        );
        assert!(msg.contains("WGPU_BACKEND=gl|vulkan"));
    }

    #[test]
    fn benchmark_scene_is_deterministic_and_sized() {
        assert_eq!(benchmark_scene(12, 5), benchmark_scene(12, 5));
        assert_ne!(benchmark_scene(12, 5), benchmark_scene(12, 6));
        assert_eq!(benchmark_scene(12, 0).boxes.len(), 12);
        assert_eq!(benchmark_scene(2, 0).boxes.len(), 2);
    }
}
