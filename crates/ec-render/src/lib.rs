//! Headless multi-view renderer on wgpu.
//!
//! - [`camera`]: named cameras (the original's front and side views) and their matrices.
//! - [`renderer`]: batched rendering of [`ec_data::scene::Scene`]s, many environments × views
//!   per submission with one readback, 2× supersampling, RGB u8 output.
//! - [`io`]: images people look at: PNG, image grids, animated GIF rollouts.

pub mod camera;
pub mod io;
pub mod renderer;

pub use camera::Camera;
pub use ec_data::scene::{Rgb, Scene, SceneBox, SceneRenderer};
pub use renderer::{RenderError, Renderer, RendererOptions};
