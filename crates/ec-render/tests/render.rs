//! GPU tests of the renderer (run on Mesa's CPU rasterisers: GL llvmpipe, Vulkan lavapipe).

use ec_render::{Camera, RenderError, Renderer, RendererOptions, Scene, SceneBox, SceneRenderer};
use glam::{Quat, Vec3};

const R: u32 = 64;
const BACKGROUND: [u8; 3] = [51, 51, 51]; // clear colour 0.2

fn setup() {
    ec_render::private_runtime_dir();
}

fn renderer(opts: RendererOptions) -> Renderer {
    setup();
    Renderer::new(opts).expect("creating a renderer")
}

fn front_only(resolution: u32) -> RendererOptions {
    RendererOptions { cameras: vec![Camera::front()], ..RendererOptions::paper(resolution) }
}

fn boxed(center: [f32; 3], half: [f32; 3], color: [f32; 3]) -> SceneBox {
    SceneBox { center, rotation: [0.0, 0.0, 0.0, 1.0], half_extents: half, color }
}

/// A box straddling the front camera's look-at point, big enough to fill the image centre.
fn red_box_scene() -> Scene {
    Scene { boxes: vec![boxed([0.12, 0.0, 1.025], [0.05, 0.05, 0.05], [0.6, 0.1, 0.0])] }
}

/// Pixel `(col, row)` of view `v` of scene `n` in `[N, V, 3, R, R]` output.
fn pixel(img: &[u8], views: usize, r: u32, n: usize, v: usize, col: u32, row: u32) -> [u8; 3] {
    let r = r as usize;
    let base = (n * views + v) * 3 * r * r + row as usize * r + col as usize;
    [img[base], img[base + r * r], img[base + 2 * r * r]]
}

/// Expected 8-bit value of a face with normal `n` and albedo `a` under the spec's lights.
fn lit(albedo: [f32; 3], n: Vec3) -> [f32; 3] {
    let lights = [(0.5, 0.5), (0.5, -0.5), (-0.5, 0.5), (-0.5, -0.5)]
        .map(|(x, y)| Vec3::new(x, y, 0.55).normalize());
    let diffuse: f32 = lights.iter().map(|l| 0.4 * n.dot(*l).max(0.0)).sum();
    albedo.map(|a| (a * (1.2 + diffuse)).min(1.0) * 255.0)
}

fn assert_close(got: [u8; 3], want: [f32; 3], tol: f32, what: &str) {
    for c in 0..3 {
        assert!(
            (f32::from(got[c]) - want[c]).abs() <= tol,
            "{what}: got {got:?}, expected ≈ {want:?} (±{tol})"
        );
    }
}

#[test]
fn red_box_in_the_centre_background_in_the_corners() {
    let mut r = renderer(front_only(R));
    let img = r.render(&[red_box_scene()]).expect("render");
    assert_eq!(img.len(), 3 * (R * R) as usize);
    let centre = pixel(&img, 1, R, 0, 0, R / 2, R / 2);
    assert!(centre[0] > 150 && centre[1] < 100 && centre[2] < 30, "centre {centre:?}");
    for (c, row) in [(0, 0), (R - 1, 0), (0, R - 1), (R - 1, R - 1)] {
        assert_eq!(pixel(&img, 1, R, 0, 0, c, row), BACKGROUND, "corner ({c}, {row})");
    }
}

#[test]
fn rendering_is_deterministic() {
    let mut r = renderer(RendererOptions::paper(R));
    let scenes: Vec<Scene> = (0..3).map(|i| ec_render::renderer::benchmark_scene(12, i)).collect();
    let a = r.render(&scenes).expect("render");
    let b = r.render(&scenes).expect("render");
    assert!(a == b, "two renders of the same scenes differ");
    // A fresh renderer gives the same bytes too.
    let c = renderer(RendererOptions::paper(R)).render(&scenes).expect("render");
    assert!(a == c, "a second renderer differs");
}

#[test]
fn batching_does_not_change_pixels() {
    let scenes = vec![
        red_box_scene(),
        ec_render::renderer::benchmark_scene(12, 1),
        ec_render::renderer::benchmark_scene(7, 2),
    ];
    let mut r = renderer(RendererOptions::paper(R));
    let batch = r.render(&scenes).expect("batch render");
    let per_scene = r.bytes_per_scene();
    assert_eq!(batch.len(), 3 * per_scene);
    for (i, s) in scenes.iter().enumerate() {
        let alone = r.render(std::slice::from_ref(s)).expect("single render");
        assert!(
            alone == batch[i * per_scene..(i + 1) * per_scene],
            "scene {i} differs in the batch"
        );
    }
    // The scenes really differ, so the comparison above could fail.
    assert!(batch[..per_scene] != batch[per_scene..2 * per_scene]);
}

#[test]
fn batches_larger_than_max_batch_are_split() {
    let opts = RendererOptions { max_batch: 4, ..RendererOptions::paper(32) };
    let mut r = renderer(opts);
    assert_eq!(r.scenes_per_submission(), 4);
    let scenes: Vec<Scene> = (0..11).map(|i| ec_render::renderer::benchmark_scene(8, i)).collect();
    let all = r.render(&scenes).expect("render 11 scenes in batches of 4");
    let per_scene = r.bytes_per_scene();
    assert_eq!(all.len(), 11 * per_scene);
    for i in [0, 3, 4, 7, 10] {
        let alone = r.render(&scenes[i..=i]).expect("single render");
        assert!(alone == all[i * per_scene..(i + 1) * per_scene], "scene {i} differs");
    }
    // Empty scene lists and empty scenes are fine.
    assert!(r.render(&[]).expect("no scenes").is_empty());
    let empty = r.render(&[Scene::default()]).expect("empty scene");
    assert!(empty.chunks_exact(3 * 32 * 32).all(|v| v.iter().all(|&b| b == 51)));
}

/// Top face (normal +z) seen by the front camera at the image centre.
fn top_face_pixel(color: [f32; 3]) -> [u8; 3] {
    // A wide flat slab whose top face (z = 1.025) contains the look-at point.
    let scene = Scene { boxes: vec![boxed([0.12, 0.0, 1.0], [0.2, 0.2, 0.025], color)] };
    let img = renderer(front_only(R)).render(&[scene]).expect("render");
    pixel(&img, 1, R, 0, 0, R / 2, R / 2)
}

#[test]
fn white_top_face_saturates() {
    assert_eq!(top_face_pixel([1.0, 1.0, 1.0]), [255, 255, 255]);
}

#[test]
fn red_top_face_matches_the_lighting_model() {
    let want = lit([0.6, 0.1, 0.0], Vec3::Z);
    assert_close(top_face_pixel([0.6, 0.1, 0.0]), want, 2.0, "red top face");
    // A dark albedo does not saturate, so this checks the unclamped sum too.
    let dark = [0.2, 0.3, 0.4];
    assert_close(top_face_pixel(dark), lit(dark, Vec3::Z), 2.0, "dark top face");
}

#[test]
fn side_faces_get_the_lights_they_face() {
    // The front camera sees the +x face of a tall box: lit by the two lights at +x.
    let albedo = [0.3, 0.3, 0.3];
    let scene = Scene { boxes: vec![boxed([0.12, 0.0, 0.9], [0.1, 0.3, 0.3], albedo)] };
    let img = renderer(front_only(R)).render(&[scene]).expect("render");
    let p = pixel(&img, 1, R, 0, 0, R / 2, R / 2);
    assert_close(p, lit(albedo, Vec3::X), 2.0, "+x face");
    // A box yawed 90° shows its (rotated) −y face to the camera: same light, same colour.
    let q = Quat::from_rotation_z(std::f32::consts::FRAC_PI_2).to_array();
    let scene = Scene {
        boxes: vec![SceneBox {
            center: [0.12, 0.0, 0.9],
            rotation: q,
            half_extents: [0.3, 0.1, 0.3],
            color: albedo,
        }],
    };
    let img = renderer(front_only(R)).render(&[scene]).expect("render");
    assert_close(pixel(&img, 1, R, 0, 0, R / 2, R / 2), lit(albedo, Vec3::X), 2.0, "rotated face");
}

#[test]
fn projection_matches_rendered_pixels() {
    // A small bright cube on a dark slab: its brightest pixels are where `project` says.
    for (v, cam) in Camera::paper_views().iter().enumerate() {
        let centre = Vec3::new(0.1, -0.08, 1.045);
        let scene = Scene {
            boxes: vec![
                boxed([0.0, 0.0, 1.0], [0.25, 0.3, 0.025], [0.1, 0.1, 0.1]),
                boxed(centre.into(), [0.02; 3], [0.0, 1.0, 0.0]),
            ],
        };
        let img = renderer(RendererOptions::paper(R)).render(&[scene]).expect("render");
        let (mut sum, mut n) = ((0.0, 0.0), 0.0);
        for row in 0..R {
            for col in 0..R {
                if pixel(&img, 2, R, 0, v, col, row)[1] > 200 {
                    sum = (sum.0 + col as f32 + 0.5, sum.1 + row as f32 + 0.5);
                    n += 1.0;
                }
            }
        }
        assert!(n > 4.0, "{}: cube not visible", cam.name);
        let (c, r) = cam.project(centre, R).expect("cube centre in view");
        let (mc, mr) = (sum.0 / n, sum.1 / n);
        assert!(
            (mc - c).abs() < 1.5 && (mr - r).abs() < 1.5,
            "{}: cube at ({mc}, {mr}), projected ({c}, {r})",
            cam.name
        );
    }
}

#[test]
fn invalid_options_and_scenes_are_rejected() {
    setup();
    let bad_opts = [
        RendererOptions { resolution: 0, ..RendererOptions::paper(R) },
        RendererOptions { supersample: 0, ..RendererOptions::paper(R) },
        RendererOptions { cameras: vec![], ..RendererOptions::paper(R) },
        RendererOptions { max_batch: 0, ..RendererOptions::paper(R) },
    ];
    for opts in bad_opts {
        assert!(matches!(Renderer::new(opts.clone()), Err(RenderError::Invalid(_))), "{opts:?}");
    }
    let mut r = renderer(RendererOptions::paper(R));
    let mut bad = red_box_scene();
    bad.boxes[0].center[1] = f32::NAN;
    let err = r.render(&[red_box_scene(), bad.clone()]).expect_err("NaN box");
    assert!(matches!(&err, RenderError::Invalid(m) if m.contains("scene 1, box 0")), "{err}");
    // Through the trait, the error is its message.
    let msg = SceneRenderer::render(&mut r, &[bad]).expect_err("NaN box");
    assert!(msg.contains("non-finite"), "{msg}");
    // The renderer still works afterwards.
    assert!(r.render(&[red_box_scene()]).is_ok());
}

#[test]
fn scene_renderer_trait_reports_layout() {
    let mut r = renderer(RendererOptions::paper(R));
    assert_eq!(r.num_views(), 2);
    assert_eq!(SceneRenderer::resolution(&r), R);
    let img = SceneRenderer::render(&mut r, &[red_box_scene(), red_box_scene()]).expect("render");
    assert_eq!(img.len(), 2 * 2 * 3 * (R * R) as usize);
}

fn render_on(backends: wgpu::Backends, scenes: &[Scene]) -> (wgpu::AdapterInfo, Vec<u8>) {
    setup();
    let mut r = Renderer::with_backends(RendererOptions::paper(128), backends)
        .unwrap_or_else(|e| panic!("backend {backends:?} is not available on this machine: {e}"));
    let img = r.render(scenes).unwrap_or_else(|e| panic!("rendering on {backends:?}: {e}"));
    (r.adapter_info(), img)
}

#[test]
fn gl_and_vulkan_agree() {
    let scenes: Vec<Scene> = (0..4).map(|i| ec_render::renderer::benchmark_scene(12, i)).collect();
    let (gl_info, gl) = render_on(wgpu::Backends::GL, &scenes);
    let (vk_info, vk) = render_on(wgpu::Backends::VULKAN, &scenes);
    assert_eq!(gl_info.backend, wgpu::Backend::Gl);
    assert_eq!(vk_info.backend, wgpu::Backend::Vulkan);
    assert_eq!(gl.len(), vk.len());
    let diff: u64 = gl.iter().zip(&vk).map(|(a, b)| u64::from(a.abs_diff(*b))).sum();
    let mean = diff as f64 / gl.len() as f64;
    let differing = gl.iter().zip(&vk).filter(|(a, b)| a != b).count();
    eprintln!(
        "GL: {} ({:?}), Vulkan: {} ({:?}): mean abs diff {mean:.4}, {differing} of {} bytes differ",
        gl_info.name,
        gl_info.device_type,
        vk_info.name,
        vk_info.device_type,
        gl.len()
    );
    assert!(mean < 1.0, "GL and Vulkan renders differ: mean abs diff {mean}");
}

/// `cargo test -p ec-render --test render -- --ignored --nocapture throughput`
/// (`WGPU_BACKEND=gl|vulkan` to pick the backend).
#[test]
#[ignore = "benchmark"]
fn throughput() {
    let info = renderer(RendererOptions::paper(128)).adapter_info();
    eprintln!("adapter: {} ({:?}, {})", info.name, info.backend, info.driver_info);
    for res in [128, 64] {
        let obs = ec_render::renderer::bench_throughput(res, 16, 12, 100).expect("bench");
        eprintln!("{res}×{res}, 2 views, 16 scenes × 12 boxes: {obs:.0} observations/s");
    }
}
