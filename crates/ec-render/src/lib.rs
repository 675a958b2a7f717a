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

/// Points `XDG_RUNTIME_DIR` at a private directory when it is unset: Mesa's lavapipe warns
/// without one. Call it before creating a renderer, while no other thread reads the environment
/// (at the start of `main` or of a test); it acts once per process.
pub fn private_runtime_dir() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
            let dir = std::env::temp_dir().join(format!("ec-render-xdg-{}", std::process::id()));
            if std::fs::create_dir_all(&dir).is_ok() {
                // SAFETY: runs once; callers invoke it before threads that read the environment
                // exist, and concurrent callers block in `call_once` until it returns.
                unsafe { std::env::set_var("XDG_RUNTIME_DIR", &dir) };
            }
        }
    });
}
pub use ec_data::scene::{Rgb, Scene, SceneBox, SceneRenderer};
pub use renderer::{RenderError, Renderer, RendererOptions};
