//! The pixel path of EC-Diffuser (ec-diffuser-spec §3.1, §4): which DLP model a policy's
//! particles came from, rendering and encoding observations during MPC, and the imagination
//! strips (the policy's generated particle states decoded with the DLP decoder).
//!
//! A DLP policy directory holds, beside `policy.json`, a [`DLP_SOURCE_FILE`] naming the DLP
//! model directory and a hash of its content; evaluation refuses another DLP, because particles
//! of two models have nothing in common (order, scale and feature meaning all differ).

use anyhow::{Context, Result, bail};
use candle_core::{Device, Tensor};
use ec_data::dataset::Dataset;
use ec_data::scene::Scene;
use ec_diffusion::windows::WindowFields;
use ec_dlp::Dlp;
use ec_dlp::train::{MODEL_META, MODEL_TENSORS, load_model};
use ec_render::io::{draw_label, grid, planar_to_image, upscale};
use image::RgbImage;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use xxhash_rust::xxh3::Xxh3Default;

/// File in a policy directory recording the DLP of its particles.
pub const DLP_SOURCE_FILE: &str = "dlp.json";
const DLP_SOURCE_FORMAT: &str = "ec-policy-dlp-source";
/// Dataset fields of the particles `encode` adds.
pub const PARTICLES: &str = "particles";
pub const GOAL_PARTICLES: &str = "goal_particles";

/// The DLP model a policy's particles came from, and the image geometry it encodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DlpSource {
    pub format: String,
    pub version: u32,
    /// DLP model directory (`best/` or `last/` of a `train-dlp` run), as an absolute path.
    pub path: String,
    /// XXH3-64 of the model's `dlp.json` and `model.safetensors` (see [`model_hash`]).
    pub hash: String,
    /// Square image side the model encodes (the renderer's resolution).
    pub image_size: usize,
    /// Camera views, in the dataset's order (`front`, `side`).
    pub views: Vec<String>,
    /// Particle item shape `[V, M, F]`.
    pub particles: [usize; 3],
}

/// XXH3-64 (16 hex digits) over the model files of a DLP directory: the config and the weights,
/// each prefixed by its length.
pub fn model_hash(dir: &Path) -> Result<String> {
    let mut h = Xxh3Default::new();
    for name in [MODEL_META, MODEL_TENSORS] {
        let p = dir.join(name);
        let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
        h.update(&(bytes.len() as u64).to_le_bytes());
        h.update(&bytes);
    }
    Ok(format!("{:016x}", h.digest()))
}

impl DlpSource {
    /// Writes `dir/dlp.json` atomically.
    pub fn save(&self, dir: &Path) -> Result<()> {
        let p = dir.join(DLP_SOURCE_FILE);
        ec_data::atomic::write_atomic(&p, &serde_json::to_vec_pretty(self)?)
            .with_context(|| format!("writing {}", p.display()))
    }

    /// `dir/dlp.json` if the policy was trained on particles, `None` for a ground-truth policy.
    pub fn load(dir: &Path) -> Result<Option<Self>> {
        let p = dir.join(DLP_SOURCE_FILE);
        if !p.exists() {
            return Ok(None);
        }
        let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
        let s: Self =
            serde_json::from_slice(&bytes).with_context(|| format!("parsing {}", p.display()))?;
        if s.format != DLP_SOURCE_FORMAT || s.version != 1 {
            bail!(
                "{}: format {} v{} is not {DLP_SOURCE_FORMAT} v1",
                p.display(),
                s.format,
                s.version
            );
        }
        Ok(Some(s))
    }
}

/// `train --input dlp`: checks that `ds` holds particles of the DLP model in `dlp` (their shape,
/// and the goal particles of episode 0 re-encoded from its goal images) and returns the window
/// fields and the record of the DLP.
pub fn dlp_training_inputs(ds: &Dataset, dlp: Option<&Path>) -> Result<(WindowFields, DlpSource)> {
    let dir = ds.dir().display().to_string();
    let Some(spec) = ds.field_spec(PARTICLES) else {
        bail!(
            "{dir} has no '{PARTICLES}' field: add the DLP particles first with \
             `cargo xtask encode --dlp DLP_DIR --data {dir} --out {dir}`"
        );
    };
    let Some(dlp) = dlp else {
        bail!("--input dlp needs --dlp DLP_DIR, the model that encoded the particles of {dir}");
    };
    let shape = spec.shape.clone();
    let goal = ds
        .field_spec(GOAL_PARTICLES)
        .with_context(|| format!("{dir}: no '{GOAL_PARTICLES}' field"))?;
    if goal.shape != shape {
        bail!(
            "{dir}: '{GOAL_PARTICLES}' is {:?} per episode, '{PARTICLES}' {shape:?} per step",
            goal.shape
        );
    }
    let [v, m, f] = shape[..] else {
        bail!("{dir}: field '{PARTICLES}' has item shape {shape:?}, expected [V, M, F]")
    };
    let dev = Device::Cpu;
    let (cfg, _vm, model) =
        load_model(dlp, &dev).with_context(|| format!("loading the DLP in {}", dlp.display()))?;
    if [m, f] != [cfg.n_kp_enc, cfg.particle_dim()] {
        bail!(
            "{dir}: particles are [{v}, {m}, {f}], the DLP in {} makes [V, {}, {}]: \
             they were encoded by another model",
            dlp.display(),
            cfg.n_kp_enc,
            cfg.particle_dim()
        );
    }
    let images = &ds.meta().extra["images"];
    let views: Vec<String> = images["views"]
        .as_array()
        .map(|a| a.iter().filter_map(|s| s.as_str().map(str::to_string)).collect())
        .unwrap_or_default();
    if views.len() != v {
        bail!("{dir}/dataset.json: extra.images.views is {views:?}, the particles have {v} views");
    }
    let res = images["resolution"].as_u64().unwrap_or(0) as usize;
    if res != cfg.image_size {
        bail!(
            "{dir}/dataset.json: extra.images.resolution is {res}, the DLP in {} encodes {} px",
            dlp.display(),
            cfg.image_size
        );
    }
    // The encoding is deterministic: the stored goal particles of episode 0 must be what this
    // model makes of the goal images (up to the thread-count-dependent rounding of the convs).
    let px = ds.read_episode_u8("goal_images", 0)?;
    let mine = encode_u8(&model, &px, res, &dev)?;
    let stored = ds.read_episode_f32(GOAL_PARTICLES, 0)?;
    let scale = stored.iter().fold(1f32, |a, &x| a.max(x.abs()));
    let diff = mine.iter().zip(&stored).fold(0f32, |a, (x, y)| a.max((x - y).abs()));
    if diff > 1e-3 * scale {
        bail!(
            "{dir}: the goal particles of episode 0 differ from the encoding by the DLP in {} \
             (max |Δ| = {diff:.3e}): the dataset was encoded by another model; rerun \
             `cargo xtask encode --dlp {} --data {dir} --out {dir}`",
            dlp.display(),
            dlp.display()
        );
    }
    let path = std::fs::canonicalize(dlp).unwrap_or_else(|_| dlp.to_path_buf());
    let src = DlpSource {
        format: DLP_SOURCE_FORMAT.into(),
        version: 1,
        path: path.display().to_string(),
        hash: model_hash(dlp)?,
        image_size: cfg.image_size,
        views,
        particles: [v, m, f],
    };
    let fields = WindowFields {
        entities: PARTICLES.into(),
        goal: GOAL_PARTICLES.into(),
        actions: "actions".into(),
        topk: None,
    };
    Ok((fields, src))
}

/// Encodes u8 images `[N, 3, R, R]` (any N): particles `[N, M, F]`, flat.
fn encode_u8(model: &Dlp, px: &[u8], res: usize, dev: &Device) -> Result<Vec<f32>> {
    let n = px.len() / (3 * res * res);
    let x: Vec<f32> = px.iter().map(|&p| f32::from(p) / 255.0).collect();
    let x = Tensor::from_vec(x, (n, 3, res, res), dev)?;
    Ok(model.encode(&x)?.flatten_all()?.to_vec1::<f32>()?)
}

/// u8 `[N, 3, R, R]` → f32 tensor in [0, 1].
fn to_tensor(px: &[u8], res: usize, dev: &Device) -> Result<Tensor> {
    let n = px.len() / (3 * res * res);
    let x: Vec<f32> = px.iter().map(|&p| f32::from(p) / 255.0).collect();
    Ok(Tensor::from_vec(x, (n, 3, res, res), dev)?)
}

/// The cameras named in `views`, from the paper's set.
fn cameras(views: &[String]) -> Result<Vec<ec_render::Camera>> {
    let known = ec_render::Camera::paper_views();
    views
        .iter()
        .map(|v| {
            known.iter().find(|c| &c.name == v).cloned().with_context(|| {
                format!(
                    "view '{v}' is not a known camera ({})",
                    known.iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join(", ")
                )
            })
        })
        .collect()
}

/// A renderer for `views` at `res` px (the paper's supersampling).
pub fn renderer(views: &[String], res: usize) -> Result<ec_render::Renderer> {
    let opts = ec_render::RendererOptions {
        cameras: cameras(views)?,
        ..ec_render::RendererOptions::paper(res as u32)
    };
    ec_render::Renderer::new(opts).with_context(|| format!("creating a {res} px renderer"))
}

/// What MPC from pixels observes: the environments' scenes rendered as the training data were,
/// then encoded by the policy's DLP model.
pub struct PixelObserver {
    pub src: DlpSource,
    pub model: Dlp,
    renderer: ec_render::Renderer,
    dev: Device,
}

impl PixelObserver {
    /// Loads the DLP of `src` (from `dlp` when given, else from the recorded path) and refuses a
    /// model whose content hash differs from the one the policy was trained with.
    pub fn new(src: &DlpSource, dlp: Option<&Path>, policy_dir: &Path) -> Result<Self> {
        let dir: PathBuf = dlp.map_or_else(|| PathBuf::from(&src.path), Path::to_path_buf);
        let hash = model_hash(&dir).with_context(|| {
            format!(
                "{}: the policy's DLP model (pass --dlp DIR if it moved)",
                policy_dir.join(DLP_SOURCE_FILE).display()
            )
        })?;
        if hash != src.hash {
            bail!(
                "the DLP in {} (hash {hash}) is not the one the policy in {} was trained with \
                 ({} in {}, hash {}): its particles would mean nothing to the policy",
                dir.display(),
                policy_dir.display(),
                src.path,
                DLP_SOURCE_FILE,
                src.hash
            );
        }
        let dev = Device::Cpu;
        let (cfg, _vm, model) = load_model(&dir, &dev)?;
        if cfg.image_size != src.image_size {
            bail!(
                "{}: image size {} != {} recorded in the policy",
                dir.display(),
                cfg.image_size,
                src.image_size
            );
        }
        let renderer = renderer(&src.views, src.image_size)?;
        Ok(Self { src: src.clone(), model, renderer, dev })
    }

    /// Values per observation (`V·M·F`).
    pub fn entity_dim(&self) -> usize {
        self.src.particles.iter().product()
    }

    pub fn resolution(&self) -> usize {
        self.src.image_size
    }

    /// Renders scenes: u8 `[B, V, 3, R, R]`.
    pub fn render(&mut self, scenes: &[Scene]) -> Result<Vec<u8>> {
        Ok(self.renderer.render(scenes)?)
    }

    /// Encodes rendered observations `[B, V, 3, R, R]` in one batch: particles `[B, V·M·F]`.
    pub fn encode(&self, px: &[u8]) -> Result<Vec<f32>> {
        encode_u8(&self.model, px, self.src.image_size, &self.dev)
    }

    /// The decoded background of each image `[N, 3, R, R]` (EC-Diffuser's particles have no
    /// background latent; the imagination uses that of the frame it planned from).
    pub fn backgrounds(&self, px: &[u8]) -> Result<Tensor> {
        let x = to_tensor(px, self.src.image_size, &self.dev)?;
        Ok(self.model.forward(&x, ec_dlp::Phase::NORMAL, None)?.bg)
    }

    /// Decodes raw particle states `[H, V·m·F]` (`m` particles per view: the DLP's M, or the
    /// policy's top-K) over the backgrounds `[V, 3, R, R]` of the frame they were planned
    /// from: u8 images `[H, V, 3, R, R]`.
    pub fn decode_states(&self, states: &[f32], m: usize, bg: &Tensor) -> Result<Vec<u8>> {
        let [v, _, f] = self.src.particles;
        let h = states.len() / (v * m * f);
        let p = Tensor::from_vec(states.to_vec(), (h * v, m, f), &self.dev)?;
        let bg = bg.unsqueeze(0)?.repeat((h, 1, 1, 1, 1))?.flatten_to(1)?; // [H·V, 3, R, R]
        let rec = ec_dlp::decode::decode_particles(&self.model, &p, &bg)?;
        Ok(rec
            .flatten_all()?
            .to_vec1::<f32>()?
            .iter()
            .map(|&x| (x.clamp(0.0, 1.0) * 255.0).round() as u8)
            .collect())
    }
}

/// The imagination strip: per view, a row of the real frames `t0 … t0+H−1` and the goal, and
/// below it the plan's states decoded by the DLP (the last planned row is the inpainted goal).
/// `real[k]` is `[V, 3, R, R]` for step `t0 + k` (fewer than H when the episode ended first).
pub fn imagination_strip(
    real: &[Vec<u8>],
    goal: &[u8],
    imagined: &[u8],
    views: &[String],
    res: usize,
    t0: usize,
) -> Result<RgbImage> {
    let per = 3 * res * res;
    let v = views.len();
    let h = imagined.len() / (v * per);
    let scale = 3;
    let blank = RgbImage::new(res as u32 * scale, res as u32 * scale);
    let cell = |chw: &[u8], label: &str| -> Result<RgbImage> {
        let mut img = upscale(&planar_to_image(chw, res as u32)?, scale);
        draw_label(&mut img, 2, 2, label, 1);
        Ok(img)
    };
    let mut cells = Vec::new();
    for (vi, name) in views.iter().enumerate() {
        for k in 0..h {
            match real.get(k) {
                Some(f) => {
                    cells.push(cell(&f[vi * per..(vi + 1) * per], &format!("{name} t={}", t0 + k))?)
                }
                None => cells.push(blank.clone()),
            }
        }
        cells.push(cell(&goal[vi * per..(vi + 1) * per], "goal")?);
        for k in 0..h {
            let i = (k * v + vi) * per;
            let label =
                if k + 1 == h { "plan: goal".to_string() } else { format!("plan t={}", t0 + k) };
            cells.push(cell(&imagined[i..i + per], &label)?);
        }
        cells.push(blank.clone());
    }
    Ok(grid(&cells, h + 1, 4))
}
