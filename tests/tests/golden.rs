//! Golden-image tests of the renderer on real environment scenes: PushCube with 3 cubes and
//! PushT with 3 T-blocks, both views, at 64×64, on the GL (llvmpipe) and Vulkan (lavapipe)
//! adapters.
//!
//! Regenerate the references (after a deliberate change to the scene or the shading) with
//! `EC_UPDATE_GOLDEN=1 cargo test -p ec-integration-tests --test golden`, look at the PNGs in
//! `assets/golden/`, and commit them.

use ec_integration_tests::private_runtime_dir;
use ec_render::io;
use ec_render::{Renderer, RendererOptions};
use ec_sim_push::{PushEnv, PushEnvConfig, Task};
use std::path::PathBuf;

const RES: u32 = 64;

fn golden_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../assets/golden")
}

fn scenes() -> Vec<(&'static str, ec_render::Scene)> {
    let mut out = Vec::new();
    for (name, task) in [("push-cube-3", Task::PushCube), ("push-t-3", Task::PushT)] {
        let mut env = PushEnv::new(PushEnvConfig::new(task, 3)).expect("env");
        env.reset(7).expect("reset");
        for _ in 0..3 {
            env.step(&[0.4, -0.3, 0.0]).expect("step");
        }
        out.push((name, env.scene()));
    }
    out
}

/// Mean absolute difference per channel value, and the fraction of values off by more than 24.
fn diff(a: &[u8], b: &[u8]) -> (f64, f64) {
    let n = a.len().max(1) as f64;
    let mad = a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).abs()).sum::<f64>() / n;
    let far = a.iter().zip(b).filter(|(x, y)| x.abs_diff(**y) > 24).count() as f64 / n;
    (mad, far)
}

fn check_backend(backend: wgpu::Backends, label: &str) {
    private_runtime_dir();
    let mut r = Renderer::with_backends(RendererOptions::paper(RES), backend)
        .unwrap_or_else(|e| panic!("{label}: no renderer: {e}"));
    let update = std::env::var_os("EC_UPDATE_GOLDEN").is_some();
    for (name, scene) in scenes() {
        let img = r.render(std::slice::from_ref(&scene)).expect("render");
        let views = io::planar_batch_to_images(&img, RES).expect("views");
        for (v, view) in ["front", "side"].iter().zip(views) {
            let path = golden_dir().join(format!("{name}-{v}-{RES}.png"));
            if update {
                io::save_png(&path, &view).expect("write golden");
                continue;
            }
            let golden = image::open(&path)
                .unwrap_or_else(|e| {
                    panic!("{}: {e} (regenerate: see the module doc)", path.display())
                })
                .into_rgb8();
            let (mad, far) = diff(view.as_raw(), golden.as_raw());
            if mad > 1.5 || far > 0.01 {
                let bad = std::env::temp_dir().join(format!("{name}-{v}-{label}-actual.png"));
                let _ = io::save_png(&bad, &view);
                panic!(
                    "{label} {name} {v}: mean abs diff {mad:.3}, {:.2}% values off by > 24 (actual image: {})",
                    far * 100.0,
                    bad.display()
                );
            }
        }
    }
}

#[test]
fn golden_images_on_gl_llvmpipe() {
    check_backend(wgpu::Backends::GL, "gl");
}

#[test]
fn golden_images_on_vulkan_lavapipe() {
    check_backend(wgpu::Backends::VULKAN, "vulkan");
}

#[test]
fn scene_content_is_visible() {
    // Independent of the references: the cubes' colours appear in the front view and the
    // table's white dominates the image centre.
    private_runtime_dir();
    let mut r = Renderer::new(RendererOptions::paper(RES)).expect("renderer");
    let (_, scene) = scenes().remove(0);
    let img = r.render(&[scene]).expect("render");
    let front = io::planar_to_image(&img[..3 * (RES * RES) as usize], RES).expect("front");
    let c = front.get_pixel(RES / 2, RES / 2).0;
    let reds = front.pixels().filter(|p| p.0[0] > 120 && p.0[1] < 80 && p.0[2] < 60).count();
    let blues = front.pixels().filter(|p| p.0[2] > 150 && p.0[0] < 60).count();
    assert!(reds > 3 && blues > 3, "red {reds} px, blue {blues} px");
    assert!(c.iter().all(|&v| v > 200), "centre pixel {c:?} is not the white table");
}
