//! `train-dlp`, `encode`, `dlp-viz`, `dlp-eval`: Deep Latent Particles on episode datasets
//! (ec-dlp).

use anyhow::{Context, Result, bail};
use candle_core::{Device, Tensor};
use clap::Args;
use ec_data::dataset::{Dataset, FieldData, FieldSpec};
use ec_dlp::Config;
use ec_dlp::data::{ImageSet, load_splits};
use ec_dlp::train::{Trainer, load_model, new_model, save_model};
use indicatif::{ProgressBar, ProgressStyle};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Layout of a DLP training directory.
pub(crate) const CHECKPOINT_DIR: &str = "checkpoint";
const BEST_DIR: &str = "best";
const LAST_DIR: &str = "last";
const LOG_FILE: &str = "log.jsonl";
const LOSS_PNG: &str = "loss.png";
/// Name of the group `encode` adds, and its fields.
const PARTICLES_GROUP: &str = "particles";

/// candle asks for the number of physical cores (reading /proc/cpuinfo) in every matmul unless
/// RAYON_NUM_THREADS is set: set it once, before any worker thread starts.
fn pin_threads() {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        let n = std::thread::available_parallelism().map_or(1, |n| n.get());
        // SAFETY: called at the start of the verb, before this process starts other threads.
        unsafe { std::env::set_var("RAYON_NUM_THREADS", n.to_string()) };
    }
}

#[derive(Args, Debug)]
pub struct TrainDlpArgs {
    /// Episode datasets with `images` (from `collect --images R`); several are pooled.
    #[arg(long, num_args = 1.., required = true)]
    pub data: Vec<PathBuf>,
    /// Model preset: `cpu` (64×64) or `paper` (128×128).
    #[arg(long, default_value = "cpu")]
    pub preset: String,
    /// A full model config as JSON (the `config.json` a run writes), instead of --preset.
    #[arg(long, conflicts_with = "preset")]
    pub config: Option<PathBuf>,
    /// Epochs in total (a resumed run continues up to this).
    #[arg(long, default_value_t = 60)]
    pub epochs: usize,
    /// Override the preset's batch size.
    #[arg(long)]
    pub batch: Option<usize>,
    /// Step-based schedule: glimpse-level warm-up for this many optimiser steps (instead of the
    /// preset's one epoch). Needs --noisy-steps.
    #[arg(long, requires = "noisy_steps")]
    pub warmup_steps: Option<usize>,
    /// Step-based schedule: noisy scales and transparencies for this many steps (≥ the
    /// warm-up; instead of the preset's two epochs). Needs --warmup-steps.
    #[arg(long, requires = "warmup_steps")]
    pub noisy_steps: Option<usize>,
    /// Adam learning rate of the --fast-modules alone (the rest keeps the preset's lr; the cpu
    /// preset has 1e-3, the paper preset none). Not in the original, which has one group
    /// (`--fast-lr 2e-4 --fast-adam-eps 1e-4` gives it back): see ARCHITECTURE, DLP.
    #[arg(long)]
    pub fast_lr: Option<f64>,
    /// Adam eps of the --fast-modules alone (cpu preset: 1e-8).
    #[arg(long)]
    pub fast_adam_eps: Option<f64>,
    /// The modules of the second parameter group (of prior, attr, feat, dec, bg_enc, bg_dec;
    /// cpu preset: feat, dec, bg_enc, bg_dec).
    #[arg(long, value_delimiter = ',', num_args = 1..)]
    pub fast_modules: Option<Vec<String>>,
    /// Weight of the centring term (each decoded glimpse's alpha centroid pulled to the
    /// glimpse centre; not in the original, 0 in both presets): see ARCHITECTURE, DLP.
    #[arg(long)]
    pub centre_weight: Option<f64>,
    /// Weight of the position pull (each particle's position pulled towards the centroid of
    /// its decoded alpha; only the position modules move; not in the original, 0 in both
    /// presets, untried in a full run): see ARCHITECTURE, DLP.
    #[arg(long)]
    pub pull_weight: Option<f64>,
    /// Paste each decoded glimpse with the centroid of its alpha on the particle's position,
    /// so that a position is the centre of what its particle draws (not in the original):
    /// see ARCHITECTURE, DLP.
    #[arg(long)]
    pub centroid_paste: bool,
    /// Make each decoded glimpse's alpha symmetric under row and column flips, so that the
    /// centre of what a particle masks is its position (not in the original): see
    /// ARCHITECTURE, DLP.
    #[arg(long)]
    pub symmetric_alpha: bool,
    /// Weight of the alpha area (every decoded glimpse's alpha times its transparency, summed;
    /// not in the original, 0 in both presets): see ARCHITECTURE, DLP.
    #[arg(long)]
    pub area_weight: Option<f64>,
    /// Stop (with a checkpoint) after this many minutes of training; resume later.
    #[arg(long)]
    pub max_minutes: Option<f64>,
    /// Training directory (checkpoint/, best/, last/, log.jsonl, loss.png). Resumes if it holds
    /// a checkpoint.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 200)]
    pub checkpoint_every: usize,
    #[arg(long, default_value_t = 10)]
    pub log_every: usize,
    /// Validation images per epoch: a fixed random subset of the held-out images (all
    /// datasets, both views), the same every epoch.
    #[arg(long, default_value_t = 512)]
    pub val_images: usize,
}

impl TrainDlpArgs {
    /// The config before the flags' overrides: the --config file, or the preset.
    fn base_config(&self) -> Result<Config> {
        match &self.config {
            Some(p) => serde_json::from_slice::<Config>(
                &std::fs::read(p).with_context(|| format!("reading {}", p.display()))?,
            )
            .with_context(|| format!("{}: not a DLP config", p.display())),
            None => Config::preset(&self.preset).map_err(anyhow::Error::msg),
        }
    }

    /// Sets the config fields these flags give (the others stay).
    fn override_config(&self, cfg: &mut Config) {
        if let Some(b) = self.batch {
            cfg.batch = b;
        }
        if self.warmup_steps.is_some() {
            // clap requires both.
            (cfg.warmup_steps, cfg.noisy_steps) = (self.warmup_steps, self.noisy_steps);
        }
        cfg.fast_lr = self.fast_lr.or(cfg.fast_lr);
        cfg.fast_adam_eps = self.fast_adam_eps.or(cfg.fast_adam_eps);
        if let Some(m) = &self.fast_modules {
            cfg.fast_modules = m.clone();
        }
        cfg.centre_weight = self.centre_weight.unwrap_or(cfg.centre_weight);
        cfg.pull_weight = self.pull_weight.unwrap_or(cfg.pull_weight);
        cfg.centroid_paste |= self.centroid_paste;
        cfg.symmetric_alpha |= self.symmetric_alpha;
        cfg.area_weight = self.area_weight.unwrap_or(cfg.area_weight);
    }
}

/// The config fields in which `b` differs from `a`, as `field: a → b` (`fast_modules`
/// compared as a set).
fn config_differences(a: &Config, b: &Config) -> Result<Vec<String>> {
    let json = |c: &Config| -> Result<serde_json::Value> {
        let mut c = c.clone();
        c.fast_modules.sort();
        Ok(serde_json::to_value(&c)?)
    };
    Ok(crate::configs::differences(&json(a)?, &json(b)?))
}

fn open_all(paths: &[PathBuf]) -> Result<Vec<Dataset>> {
    paths
        .iter()
        .map(|p| Dataset::open(p).with_context(|| format!("opening {}", p.display())))
        .collect()
}

/// `loss.png` from `log.jsonl`: total and reconstruction loss per step, validation loss.
fn write_loss_plot(dir: &Path) -> Result<()> {
    let text = std::fs::read_to_string(dir.join(LOG_FILE)).unwrap_or_default();
    let (mut total, mut rec, mut val) = (Vec::new(), Vec::new(), Vec::new());
    for line in text.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else { continue };
        let step = v["step"].as_f64().unwrap_or(0.0);
        if let Some(l) = v["val_loss"].as_f64() {
            val.push((step, l));
        } else if let (Some(t), Some(r)) = (v["total"].as_f64(), v["rec"].as_f64()) {
            total.push((step, t));
            rec.push((step, r));
        }
    }
    let img =
        ec_render::io::line_chart(&[("total", total), ("rec", rec), ("val", val)], 640, 360, true);
    ec_render::io::save_png(&dir.join(LOSS_PNG), &img)?;
    Ok(())
}

pub fn train_dlp(a: TrainDlpArgs) -> Result<()> {
    pin_threads();
    let dev = Device::Cpu;
    std::fs::create_dir_all(&a.out)?;
    let ckpt = a.out.join(CHECKPOINT_DIR);
    let (mut trainer, varmap, model) = if Trainer::saved(&ckpt)? {
        let (t, vm, m) = Trainer::load(&ckpt, &dev)?;
        // The config the flags ask for (preset or --config, then the overrides) must be the
        // checkpoint's, and so must the seed.
        let mut asked = a.base_config()?;
        a.override_config(&mut asked);
        let mut differ = config_differences(&t.cfg, &asked)?;
        if t.seed != a.seed {
            differ.push(format!("seed: {} → {}", t.seed, a.seed));
        }
        if !differ.is_empty() {
            bail!(
                "{} was trained with another {}: give the flags it was trained with (its config is {}, which --config accepts; its seed {}), or use another --out",
                ckpt.display(),
                differ.join(", "),
                a.out.join("config.json").display(),
                t.seed
            );
        }
        println!("resuming {} at epoch {} step {}", ckpt.display(), t.epoch, t.step);
        crate::runlog::trim_log(&a.out.join(LOG_FILE), t.step, t.step_in_epoch > 0)?;
        (t, vm, m)
    } else {
        // No checkpoint: whatever log is there is a killed run's before its first checkpoint.
        crate::runlog::trim_log(&a.out.join(LOG_FILE), 0, true)?;
        let mut cfg = a.base_config()?;
        a.override_config(&mut cfg);
        cfg.validate().map_err(anyhow::Error::msg)?;
        let (vm, m) = new_model(&cfg, a.seed, &dev)?;
        let t = Trainer::new(&cfg, &vm, a.seed)?;
        (t, vm, m)
    };
    let cfg = trainer.cfg.clone();
    let cfg_path = a.out.join("config.json");
    ec_data::atomic::write_atomic(&cfg_path, &serde_json::to_vec_pretty(&cfg)?)
        .with_context(|| format!("writing {}", cfg_path.display()))?;
    let datasets = open_all(&a.data)?;
    let refs: Vec<&Dataset> = datasets.iter().collect();
    let splits = load_splits(&refs, cfg.image_size, a.seed)?;
    let spe = trainer.steps_per_epoch(splits.train.len());
    if spe == 0 {
        bail!("{} training images are fewer than one batch of {}", splits.train.len(), cfg.batch);
    }
    let n_params: usize = varmap.all_vars().iter().map(|v| v.elem_count()).sum();
    println!(
        "DLP {}×{}, M={} L={}: {n_params} parameters; {} train / {} val images, {spe} steps per epoch of batch {}",
        cfg.image_size,
        cfg.image_size,
        cfg.n_kp_enc,
        cfg.n_kp_prior,
        splits.train.len(),
        splits.val.len(),
        cfg.batch
    );
    let total = (a.epochs * spe) as u64;
    let pb = ProgressBar::new(total);
    pb.set_style(
        ProgressStyle::with_template("train-dlp [{bar:30}] {pos}/{len} steps ETA {eta} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    pb.set_position(trainer.step as u64);
    let mut log =
        std::fs::OpenOptions::new().create(true).append(true).open(a.out.join(LOG_FILE))?;
    let t0 = Instant::now();
    let mut step_ms = Vec::new();
    let save_all = |t: &Trainer| -> Result<()> {
        t.save(&ckpt)?;
        save_model(&a.out.join(LAST_DIR), &t.cfg, &varmap)?;
        write_loss_plot(&a.out)?;
        Ok(())
    };
    while trainer.epoch < a.epochs {
        if trainer.step_in_epoch >= spe {
            let v = trainer.validate(&model, &splits.val, a.val_images, &dev)?;
            writeln!(log, "{}", serde_json::to_string(&v)?)?;
            pb.println(format!(
                "epoch {}: val loss {:.2}, rec {:.2}, PSNR {:.2} dB",
                v.epoch, v.val_loss, v.val_rec, v.val_psnr
            ));
            if trainer.best_val.is_none_or(|b| v.val_loss < b) {
                trainer.best_val = Some(v.val_loss);
                save_model(&a.out.join(BEST_DIR), &cfg, &varmap)?;
            }
            trainer.end_epoch();
            save_all(&trainer)?;
            continue;
        }
        let ts = Instant::now();
        let x = splits.train.batch(&trainer.next_batch(splits.train.len()), &dev)?;
        let s = trainer.train_step(&model, &x)?;
        step_ms.push(ts.elapsed().as_secs_f64() * 1e3);
        pb.set_position(trainer.step as u64);
        if trainer.step.is_multiple_of(a.log_every) {
            // With the wall time since this process started (as the policy log).
            let mut line = serde_json::to_value(s)?;
            line["seconds"] = serde_json::json!(t0.elapsed().as_secs_f64());
            writeln!(log, "{line}")?;
            let recent = &step_ms[step_ms.len().saturating_sub(20)..];
            let ms = recent.iter().sum::<f64>() / recent.len() as f64;
            let l = s.loss;
            pb.set_message(format!(
                "ep {} loss {:.1} rec {:.1} ch {:.1} off {:.1} sc {:.1} d {:.2} on {:.2} f {:.1} c {:.2} | {ms:.0} ms/step",
                s.epoch,
                l.total,
                l.rec,
                l.chamfer,
                l.offset,
                l.scale,
                l.depth,
                l.obj_on,
                l.features,
                l.centre
            ));
        }
        if trainer.step.is_multiple_of(a.checkpoint_every) {
            save_all(&trainer)?;
        }
        if a.max_minutes.is_some_and(|m| t0.elapsed().as_secs_f64() > m * 60.0) {
            save_all(&trainer)?;
            pb.abandon_with_message("time limit: checkpoint written, rerun to resume");
            return Ok(());
        }
    }
    save_all(&trainer)?;
    pb.finish_with_message("done");
    // No step in this process (a finished run resumed): no rate to print.
    let rate = match step_ms.len() {
        0 => "no step this run".to_string(),
        n => format!("{:.0} ms/step this run", step_ms.iter().sum::<f64>() / n as f64),
    };
    println!(
        "trained to epoch {} step {} in {:.1} min ({rate}); best val loss {:?}",
        trainer.epoch,
        trainer.step,
        t0.elapsed().as_secs_f64() / 60.0,
        trainer.best_val
    );
    Ok(())
}

#[derive(Args, Debug)]
pub struct EncodeArgs {
    /// Model directory (`best/` or `last/` of a train-dlp run).
    #[arg(long)]
    pub dlp: PathBuf,
    /// Episode dataset with `images` and `goal_images`.
    #[arg(long)]
    pub data: PathBuf,
    /// Dataset to write: `--data` itself (adds the group in place) or a new directory (the
    /// dataset is copied there first).
    #[arg(long)]
    pub out: PathBuf,
    /// Images per forward pass.
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
}

/// Copies the files of a dataset (dataset.json and every shard it lists) into `out`.
fn copy_dataset(ds: &Dataset, out: &Path) -> Result<()> {
    if out.join("dataset.json").exists() {
        bail!(
            "{} already holds a dataset; pass it as --data and --out to add particles in place",
            out.display()
        );
    }
    std::fs::create_dir_all(out)?;
    for g in &ds.meta().groups {
        for s in &g.shards {
            std::fs::copy(ds.dir().join(&s.file), out.join(&s.file))
                .with_context(|| format!("copying {}", s.file))?;
        }
    }
    std::fs::copy(ds.dir().join("dataset.json"), out.join("dataset.json"))?;
    Ok(())
}

/// Encodes u8 images `[N, 3, R, R]` in batches: `[N, M, F]` f32.
fn encode_images(
    model: &ec_dlp::Dlp,
    pixels: &[u8],
    res: usize,
    batch: usize,
    dev: &Device,
) -> Result<Vec<f32>> {
    let per = 3 * res * res;
    let n = pixels.len() / per;
    let mut out = Vec::new();
    for start in (0..n).step_by(batch.max(1)) {
        let end = (start + batch).min(n);
        let v: Vec<f32> =
            pixels[start * per..end * per].iter().map(|&p| f32::from(p) / 255.0).collect();
        let x = Tensor::from_vec(v, (end - start, 3, res, res), dev)?;
        out.extend(model.encode(&x)?.flatten_all()?.to_vec1::<f32>()?);
    }
    Ok(out)
}

pub fn encode(a: EncodeArgs) -> Result<()> {
    pin_threads();
    let dev = Device::Cpu;
    let (cfg, _vm, model) = load_model(&a.dlp, &dev)?;
    let src = Dataset::open(&a.data)?;
    let res = cfg.image_size;
    let spec = src.field_spec("images").context("the dataset has no 'images' field")?.clone();
    if spec.shape[1..] != [3, res, res] {
        bail!("images are {:?} per step, the model wants [V, 3, {res}, {res}]", spec.shape);
    }
    let views = spec.shape[0];
    let in_place =
        std::fs::canonicalize(&a.data)? == std::fs::canonicalize(&a.out).unwrap_or_default();
    if !in_place {
        copy_dataset(&src, &a.out)?;
    }
    let (m, f) = (cfg.n_kp_enc, cfg.particle_dim());
    let fields = vec![
        FieldSpec::step_f32("particles", vec![views, m, f]),
        FieldSpec::episode_f32("goal_particles", vec![views, m, f]),
    ];
    let pb = ProgressBar::new(src.num_episodes() as u64);
    let t0 = Instant::now();
    let mut images = 0usize;
    let fill = |ep: usize| -> ec_data::dataset::Result<Vec<(String, FieldData)>> {
        let wrap = ec_data::dataset::DatasetError::external;
        let len = src.episode_len(ep);
        let px = src.read_u8("images", ep, 0..len)?;
        let goal = src.read_episode_u8("goal_images", ep)?;
        let p = encode_images(&model, &px, res, a.batch, &dev).map_err(|e| wrap(e.to_string()))?;
        let g =
            encode_images(&model, &goal, res, a.batch, &dev).map_err(|e| wrap(e.to_string()))?;
        images += len * views + views;
        pb.inc(1);
        Ok(vec![
            ("particles".into(), FieldData::F32(p)),
            ("goal_particles".into(), FieldData::F32(g)),
        ])
    };
    let exists = src.meta().group(PARTICLES_GROUP).is_some();
    if exists {
        Dataset::replace_group(&a.out, PARTICLES_GROUP, fields, fill)?;
    } else {
        Dataset::add_group(&a.out, PARTICLES_GROUP, fields, fill)?;
    }
    pb.finish_and_clear();
    let dt = t0.elapsed().as_secs_f64();
    println!(
        "encoded {images} images in {dt:.1} s ({:.1} images/s): group '{PARTICLES_GROUP}' (particles [T, {views}, {m}, {f}], goal_particles [{views}, {m}, {f}]) in {}",
        images as f64 / dt,
        a.out.display()
    );
    Ok(())
}

#[derive(Args, Debug)]
pub struct DlpVizArgs {
    #[arg(long)]
    pub dlp: PathBuf,
    #[arg(long)]
    pub data: PathBuf,
    /// Episodes to show (first step of each, both views).
    #[arg(long, num_args = 1.., default_values_t = [0usize])]
    pub episodes: Vec<usize>,
    /// Steps per episode, evenly spaced.
    #[arg(long, default_value_t = 1)]
    pub steps: usize,
    #[arg(long)]
    pub out: PathBuf,
}

/// u8 CHW from f32 CHW in [0, 1].
fn to_u8(v: &[f32]) -> Vec<u8> {
    v.iter().map(|&x| (x.clamp(0.0, 1.0) * 255.0).round() as u8).collect()
}

/// Draws a cross of `color` at (row, col) into an upscaled CHW image.
fn cross(img: &mut [u8], side: usize, row: f32, col: f32, color: [u8; 3]) {
    let (r, c) = (row.round() as i64, col.round() as i64);
    for d in -3i64..=3 {
        for (y, x) in [(r + d, c), (r, c + d)] {
            if y >= 0 && x >= 0 && (y as usize) < side && (x as usize) < side {
                for ch in 0..3 {
                    img[(ch * side + y as usize) * side + x as usize] = color[ch];
                }
            }
        }
    }
}

pub fn dlp_viz(a: DlpVizArgs) -> Result<()> {
    pin_threads();
    let dev = Device::Cpu;
    let (cfg, _vm, model) = load_model(&a.dlp, &dev)?;
    let ds = Dataset::open(&a.data)?;
    std::fs::create_dir_all(&a.out)?;
    let r = cfg.image_size;
    let scale = 4u32;
    for &ep in &a.episodes {
        let len = ds.episode_len(ep);
        let px = ds.read_u8("images", ep, 0..len)?;
        let per = 3 * r * r;
        let n_img = px.len() / per;
        let views = n_img / len;
        let steps: Vec<usize> = (0..a.steps.max(1)).map(|k| k * len / a.steps.max(1)).collect();
        for &t in &steps {
            for v in 0..views {
                let i = t * views + v;
                let img = &px[i * per..(i + 1) * per];
                let x = Tensor::from_vec(
                    img.iter().map(|&p| f32::from(p) / 255.0).collect::<Vec<_>>(),
                    (1, 3, r, r),
                    &dev,
                )?;
                let o = model.forward(&x, ec_dlp::Phase::NORMAL, None)?;
                let bg_only = o.bg.flatten_all()?.to_vec1::<f32>()?;
                let rec = o.rec.flatten_all()?.to_vec1::<f32>()?;
                let fg = o.fg.flatten_all()?.to_vec1::<f32>()?;
                let z = o.z.flatten_all()?.to_vec1::<f32>()?;
                let on = o.obj_on.flatten_all()?.to_vec1::<f32>()?;
                let up = |chw: &[u8]| {
                    ec_render::io::planar_to_image(chw, r as u32)
                        .map(|i| ec_render::io::upscale(&i, scale))
                };
                // Keypoints on the upscaled original: green if transparency > 0.5, else red.
                let big = up(img)?;
                let side = r * scale as usize;
                let mut kp: Vec<u8> = vec![0; 3 * side * side];
                for (k, p) in big.pixels().enumerate() {
                    for ch in 0..3 {
                        kp[ch * side * side + k] = p.0[ch];
                    }
                }
                for k in 0..cfg.n_kp_enc {
                    // The centre of the upscaled pixel.
                    let to_px = |u: f32| kp_to_px(u, r) * scale as f32 + scale as f32 / 2.0;
                    let color = if on[k] > 0.5 { [0, 220, 0] } else { [220, 0, 0] };
                    cross(&mut kp, side, to_px(z[2 * k]), to_px(z[2 * k + 1]), color);
                }
                let mut cells = vec![big, ec_render::io::planar_to_image(&kp, side as u32)?];
                for (label, v) in [("rec", &rec), ("fg", &fg), ("bg", &bg_only)] {
                    let mut c = up(&to_u8(v))?;
                    ec_render::io::draw_label(&mut c, 2, 2, label, 1);
                    cells.push(c);
                }
                let grid = ec_render::io::grid(&cells, cells.len(), 4);
                let path = a.out.join(format!("ep{ep}-t{t}-v{v}.png"));
                ec_render::io::save_png(&path, &grid)?;
                println!("wrote {}", path.display());
            }
        }
    }
    Ok(())
}

#[derive(Args, Debug)]
pub struct DlpEvalArgs {
    #[arg(long)]
    pub dlp: PathBuf,
    /// Datasets the model was trained on (the same split seed gives the held-out episodes).
    #[arg(long, num_args = 1.., required = true)]
    pub data: Vec<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Held-out images to evaluate, a fixed random subset of the held-out set (which is
    /// ordered by dataset); default all of them.
    #[arg(long)]
    pub images: Option<usize>,
    /// Distance in pixels within which a particle counts as on a cube.
    #[arg(long, default_value_t = 2.0)]
    pub radius: f32,
    /// Also measure coverage with only each image's K particles of largest contribution
    /// (`Dlp::contributions`: how much a particle changes the image from the background),
    /// the selection a pixel policy with few tokens would need, and how often an opaque
    /// particle lies within 2 × radius of the projected end effector, with all particles and
    /// with the K.
    #[arg(long, conflicts_with = "first")]
    pub topk: Option<usize>,
    /// The same measures with only each image's first K particles: the K anchors of lowest
    /// prior variance, which are the particles a DLP with M = K would encode (every particle's
    /// attributes come from its own glimpse), as `train --first K` keeps them.
    #[arg(long)]
    pub first: Option<usize>,
}

/// A DLP keypoint coordinate in [-1, 1] as a pixel coordinate of an image of side `r`
/// (align corners: -1 and 1 are the centres of the first and last pixels).
fn kp_to_px(u: f32, r: usize) -> f32 {
    (u + 1.0) / 2.0 * (r - 1) as f32
}

/// Whether pixel (y, x) of a u8 CHW image of side r has the palette `colour`: its RGB points
/// the way of the colour (cosine > 0.95; shading scales brightness, not hue) and is not
/// black. Table, floor and arm are grey. Pixels outside the image do not match.
fn pixel_matches(img: &[u8], r: usize, y: i64, x: i64, colour: [f32; 3]) -> bool {
    if y < 0 || x < 0 || y as usize >= r || x as usize >= r {
        return false;
    }
    let norm = |v: [f32; 3]| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    let at = |ch: usize| f32::from(img[(ch * r + y as usize) * r + x as usize]) / 255.0;
    let p = [at(0), at(1), at(2)];
    let dot = p[0] * colour[0] + p[1] * colour[1] + p[2] * colour[2];
    norm(p) > 0.1 && dot > 0.95 * norm(p) * norm(colour)
}

/// Whether a cube of palette `colour` shows at pixel (row, col) or one of its 8 neighbours
/// ([`pixel_matches`]), so an occluded cube fails.
fn colour_visible(img: &[u8], r: usize, row: f32, col: f32, colour: [f32; 3]) -> bool {
    let (ri, ci) = (row.round() as i64, col.round() as i64);
    (-1..=1).any(|dy| (-1..=1).any(|dx| pixel_matches(img, r, ri + dy, ci + dx, colour)))
}

/// The centroid (row, col) of the pixels of `colour` ([`pixel_matches`]) within a square of
/// half side `half` around (`row`, `col`).
fn colour_centroid(
    img: &[u8],
    r: usize,
    row: f32,
    col: f32,
    colour: [f32; 3],
    half: i64,
) -> Option<(f32, f32)> {
    let (ri, ci) = (row.round() as i64, col.round() as i64);
    let (mut sy, mut sx, mut n) = (0f32, 0f32, 0f32);
    for y in ri - half..=ri + half {
        for x in ci - half..=ci + half {
            if pixel_matches(img, r, y, x, colour) {
                (sy, sx, n) = (sy + y as f32, sx + x as f32, n + 1.0);
            }
        }
    }
    (n > 0.0).then(|| (sy / n, sx / n))
}

/// A running mean of (row, col) offsets.
#[derive(Clone, Copy, Default)]
struct MeanOffset {
    sum: [f64; 2],
    n: usize,
}

impl MeanOffset {
    fn add(&mut self, dy: f32, dx: f32) {
        self.sum[0] += f64::from(dy);
        self.sum[1] += f64::from(dx);
        self.n += 1;
    }
    fn mean(&self) -> (f64, f64) {
        let n = self.n.max(1) as f64;
        (self.sum[0] / n, self.sum[1] / n)
    }
}

/// Held-out PSNR and cube coverage: for every visible cube (its colour shows at its
/// projected centre), is there a particle with transparency > 0.5 within `radius` pixels?
/// Cubes whose centre projects into the image but is hidden (by the arm, mostly) are
/// counted separately. Object colours are the episode's `colors` (palette indices).
pub fn dlp_eval(a: DlpEvalArgs) -> Result<()> {
    pin_threads();
    let dev = Device::Cpu;
    let (cfg, _vm, model) = load_model(&a.dlp, &dev)?;
    for (flag, k) in [("--topk", a.topk), ("--first", a.first)] {
        if let Some(k) = k
            && !(1..=cfg.n_kp_enc).contains(&k)
        {
            bail!("{flag} {k}: {} has {} particles per image", a.dlp.display(), cfg.n_kp_enc);
        }
    }
    let datasets = open_all(&a.data)?;
    let refs: Vec<&Dataset> = datasets.iter().collect();
    let val: ImageSet = load_splits(&refs, cfg.image_size, a.seed)?.val;
    let cams = ec_render::Camera::paper_views();
    let picks = val.spread(a.images.unwrap_or(usize::MAX));
    let n = picks.len();
    let r = cfg.image_size;
    let (mut se, mut covered, mut cubes, mut hidden) = (0f64, 0usize, 0usize, 0usize);
    let (mut chroma_x, mut chroma_rec) = (0f64, 0f64);
    // Per view: the (row, col) offset from a visible cube's centre to its nearest particle of
    // transparency > 0.5, summed over cubes that have one within 2 × radius (a systematic
    // shift shows here), and their count.
    let mut shift = vec![MeanOffset::default(); cams.len()];
    // The same for the centroid of the cube's colour within 4 px of its projected centre: a
    // check of the projection itself.
    let mut centroid = shift.clone();
    // And from a cube's centre to the nearest of the particles' M anchors (the first M prior
    // proposals): where a shift starts.
    let mut prior_shift = shift.clone();
    // The anchors' offset by where the cube's centre falls within its prior patch (row and
    // col modulo the patch size, rounded): a keypoint mapping that is off by a stretch, not a
    // shift, shows as a slope here.
    let ps = cfg.patch_size;
    // Squared error on the pixels of the 7×7 boxes around visible cubes' centres, and elsewhere.
    let (mut se_near, mut se_far, mut n_near) = (0f64, 0f64, 0usize);
    let mut by_phase = vec![[MeanOffset::default(), MeanOffset::default()]; ps];
    // Coverage by palette colour (covered, visible), and what the missed cubes have near them.
    let n_col = ec_sim_push::geometry::PALETTE.len();
    let mut by_colour = vec![(0usize, 0usize); n_col];
    let mut shift_by_colour = vec![MeanOffset::default(); n_col];
    // The same from the centroid of that particle's decoded alpha (where it draws), per colour.
    let mut drawn_by_colour = shift_by_colour.clone();
    let mut covered_drawn = 0usize;
    let (mut miss_transparent, mut miss_crowded) = (0usize, 0usize);
    // Particles with transparency > 0.5, of all: whether transparency can select particles.
    let (mut opaque, mut particles) = (0usize, 0usize);
    // With --topk or --first: cubes covered by the K kept particles; end effectors
    // in the image, and those with an opaque particle near them (all particles, the K).
    let (mut covered_selected, mut ees, mut ee_all, mut ee_selected) =
        (0usize, 0usize, 0usize, 0usize);
    let t0 = Instant::now();
    for idx in picks.chunks(32) {
        let x = val.batch(idx, &dev)?;
        let o = model.forward(&x, ec_dlp::Phase::NORMAL, None)?;
        let sq = (&x - o.rec.clamp(0.0, 1.0)?)?.sqr()?;
        let mse = sq.mean((1, 2, 3))?.to_vec1::<f32>()?;
        se += mse.iter().map(|&v| f64::from(v)).sum::<f64>();
        // Per-pixel squared error summed over channels, [B·H·W], for the split by region.
        let px_err = sq.sum(1)?.flatten_all()?.to_vec1::<f32>()?;
        // Colour: mean |RGB − its grey level| of the input and of the reconstruction.
        let chroma = |t: &Tensor| -> Result<f64> {
            let t = t.clamp(0.0, 1.0)?;
            let grey = t.mean_keepdim(1)?;
            Ok(f64::from(t.broadcast_sub(&grey)?.abs()?.sum_all()?.to_scalar::<f32>()?))
        };
        chroma_x += chroma(&x)?;
        chroma_rec += chroma(&o.rec)?;
        let z = o.z.flatten_all()?.to_vec1::<f32>()?;
        let on = o.obj_on.flatten_all()?.to_vec1::<f32>()?;
        opaque += on.iter().filter(|&&v| v > 0.5).count();
        particles += on.len();
        let kp_p = o.kp_p.flatten_all()?.to_vec1::<f32>()?;
        // Pixel offset of particle j's alpha centroid from its position, (row, col): the drawn
        // offset in image units times the image's half side in pixels.
        let c = ec_dlp::loss::alpha_centroid(&o.dec_alpha)?;
        let drawn_px = (ec_dlp::loss::drawn_offset(&cfg, &c, &o.z_scale)?
            * ((r - 1) as f64 / 2.0))?
            .flatten_all()?
            .to_vec1::<f32>()?; // [B·M·2]
        let drawn = |j: usize| (drawn_px[2 * j], drawn_px[2 * j + 1]);
        let m = cfg.n_kp_enc;
        // Per image, whether particle j is among its K of largest contribution.
        let mut selected = vec![false; on.len()];
        if let Some(k) = a.first {
            selected.iter_mut().enumerate().for_each(|(j, v)| *v = j % m < k);
        }
        if let Some(k) = a.topk {
            let contrib = model.contributions(&o)?.flatten_all()?.to_vec1::<f32>()?;
            for b in 0..idx.len() {
                let mut order: Vec<usize> = (b * m..(b + 1) * m).collect();
                order.sort_by(|&p, &q| contrib[q].total_cmp(&contrib[p]));
                for &j in order.iter().take(k) {
                    selected[j] = true;
                }
            }
        }
        for (b, &i) in idx.iter().enumerate() {
            let rf = val.refs[i];
            let ds = &datasets[rf.dataset];
            let poses = ds.read_f32("object_poses", rf.episode, rf.step..rf.step + 1)?;
            // Palette index of every object, as recorded by the collection.
            let colors = ds.read_episode_f32("colors", rf.episode)?;
            // (row, col) offset in pixels of keypoint j of `p` from the pixel `at`.
            let px_offset = |p: &[f32], j: usize, (row, col): (f32, f32)| {
                (kp_to_px(p[2 * j], r) - row, kp_to_px(p[2 * j + 1], r) - col)
            };
            let within_px = |j: usize, at: (f32, f32), radius: f32| {
                let (dy, dx) = px_offset(&z, j, at);
                dy.hypot(dx) <= radius
            };
            // A world point as a DLP pixel position (row, col), if it is in the image: camera
            // pixels have centres at +0.5, DLP pixel k is centre k.
            let to_px = |p: glam::Vec3| {
                cams[rf.view].project(p, r as u32).map(|(col, row)| (row - 0.5, col - 0.5))
            };
            if a.topk.is_some() || a.first.is_some() {
                let ee = ds.read_f32("ee_pos", rf.episode, rf.step..rf.step + 1)?;
                if let Some(at) = to_px(glam::Vec3::new(ee[0], ee[1], ee[2])) {
                    let near = |j: &usize| on[*j] > 0.5 && within_px(*j, at, 2.0 * a.radius);
                    ees += 1;
                    ee_all += usize::from((b * m..(b + 1) * m).any(|j| near(&j)));
                    ee_selected +=
                        usize::from((b * m..(b + 1) * m).any(|j| selected[j] && near(&j)));
                }
            }
            let centres: Vec<Option<(f32, f32)>> = poses
                .chunks(7)
                .map(|pose| to_px(glam::Vec3::new(pose[0], pose[1], pose[2])))
                .collect();
            let mut near = vec![false; r * r];
            for (j, centre) in centres.iter().enumerate() {
                let Some((row, col)) = *centre else { continue };
                let palette_index = colors.get(j).map(|&c| c as usize);
                let colour = palette_index
                    .and_then(|c| ec_sim_push::geometry::PALETTE.get(c))
                    .copied()
                    .with_context(|| {
                        format!(
                            "{}: episode {}: no palette colour for object {j} in 'colors' {colors:?}",
                            ds.dir().display(),
                            rf.episode
                        )
                    })?;
                if !colour_visible(val.pixels(i), r, row, col, colour) {
                    hidden += 1;
                    continue;
                }
                cubes += 1;
                let (ri, ci) = (row.round() as i64, col.round() as i64);
                for y in (ri - 3).max(0)..=(ri + 3).min(r as i64 - 1) {
                    for x in (ci - 3).max(0)..=(ci + 3).min(r as i64 - 1) {
                        near[y as usize * r + x as usize] = true;
                    }
                }
                if let Some((cy, cx)) = colour_centroid(val.pixels(i), r, row, col, colour, 4) {
                    centroid[rf.view].add(cy - row, cx - col);
                }
                let offset = |p: &[f32], j: usize| px_offset(p, j, (row, col));
                let nearest = |it: &mut dyn Iterator<Item = (f32, f32)>| {
                    it.min_by(|p, q| p.0.hypot(p.1).total_cmp(&q.0.hypot(q.1)))
                };
                // The first M proposals are the particles' anchors (dlp-spec §4.4).
                let l = cfg.n_kp_prior;
                if let Some((dy, dx)) = nearest(&mut (b * l..b * l + m).map(|j| offset(&kp_p, j)))
                    && dy.hypot(dx) <= 2.0 * a.radius
                {
                    prior_shift[rf.view].add(dy, dx);
                    let phase = |u: f32| (u.round() as i64).rem_euclid(ps as i64) as usize;
                    by_phase[phase(row)][0].add(dy, 0.0);
                    by_phase[phase(col)][1].add(dx, 0.0);
                }
                let dist = |j: usize| {
                    let (dy, dx) = offset(&z, j);
                    dy.hypot(dx)
                };
                let best = (b * m..(b + 1) * m)
                    .filter(|&j| on[j] > 0.5)
                    .min_by(|&p, &q| dist(p).total_cmp(&dist(q)));
                let hit = best.map(|j| offset(&z, j));
                // Coverage if each particle stood at the centroid of its decoded alpha.
                let drawn_d = (b * m..(b + 1) * m)
                    .filter(|&j| on[j] > 0.5)
                    .map(|j| {
                        let ((dy, dx), (ay, ax)) = (offset(&z, j), drawn(j));
                        (dy + ay).hypot(dx + ax)
                    })
                    .fold(f32::INFINITY, f32::min);
                covered_drawn += usize::from(drawn_d <= a.radius);
                covered_selected += usize::from(
                    (b * m..(b + 1) * m)
                        .any(|j| selected[j] && on[j] > 0.5 && within_px(j, (row, col), a.radius)),
                );
                let d = hit.map_or(f32::INFINITY, |(dy, dx)| dy.hypot(dx));
                // In range: the colour lookup above errs otherwise.
                let c = palette_index.unwrap_or(0);
                by_colour[c].1 += 1;
                if d <= a.radius {
                    covered += 1;
                    by_colour[c].0 += 1;
                } else {
                    let within = |(dy, dx): (f32, f32)| dy.hypot(dx) <= a.radius;
                    miss_transparent +=
                        usize::from((b * m..(b + 1) * m).any(|j| within(offset(&z, j))));
                    miss_crowded += usize::from(centres.iter().enumerate().any(|(k, o)| {
                        k != j && o.is_some_and(|(y, x)| (y - row).hypot(x - col) <= 2.0 * a.radius)
                    }));
                }
                if let Some((dy, dx)) = hit
                    && d <= 2.0 * a.radius
                {
                    shift[rf.view].add(dy, dx);
                    shift_by_colour[c].add(dy, dx);
                    if let Some(j) = best {
                        let (ay, ax) = drawn(j);
                        drawn_by_colour[c].add(dy + ay, dx + ax);
                    }
                }
            }
            for (k, &is_near) in near.iter().enumerate() {
                let e = f64::from(px_err[b * r * r + k]);
                if is_near {
                    (se_near, n_near) = (se_near + e, n_near + 1);
                } else {
                    se_far += e;
                }
            }
        }
    }
    let psnr = -10.0 * (se / n.max(1) as f64).max(1e-12).log10();
    println!(
        "{n} held-out images: PSNR {psnr:.2} dB; visible cubes with a particle (transparency > 0.5) within {} px: {covered}/{cubes} = {:.1}% ({hidden} hidden cubes not counted; {:.1} s)",
        a.radius,
        100.0 * covered as f64 / cubes.max(1) as f64,
        t0.elapsed().as_secs_f64()
    );
    for (v, ((s, c), p)) in shift.iter().zip(&centroid).zip(&prior_shift).enumerate() {
        let ((sy, sx), (cy, cx), (py, px)) = (s.mean(), c.mean(), p.mean());
        println!(
            "view {v}: mean offset (row, col) from a cube's centre to its nearest opaque particle within {} px: ({sy:+.2}, {sx:+.2}) px over {} cubes; to its nearest anchor (prior proposal): ({py:+.2}, {px:+.2}) px over {}",
            2.0 * a.radius,
            s.n,
            p.n
        );
        println!(
            "view {v}: mean offset (row, col) from a cube's projected centre to the centroid of its colour: ({cy:+.2}, {cx:+.2}) px"
        );
    }
    let fmt = |k: usize| {
        by_phase
            .iter()
            .map(|b| format!("{:+.2} ({})", b[k].mean().0, b[k].n))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let share = |v: f64, of: f64| 100.0 * v / of.max(1e-12);
    println!(
        "squared error: {:.1}% on the {:.1}% of pixels in the 7×7 boxes around visible cubes' centres, {:.1}% elsewhere",
        share(se_near, se_near + se_far),
        share(n_near as f64, (n * r * r) as f64),
        share(se_far, se_near + se_far)
    );
    let missed = cubes - covered;
    println!(
        "missed cubes: {missed}; of them (not exclusive) {miss_transparent} have a transparent particle (≤ 0.5) within {} px, {miss_crowded} another cube's centre within {} px",
        a.radius,
        2.0 * a.radius
    );
    println!(
        "particles with transparency > 0.5: {opaque}/{particles} = {:.1}% ({:.1} of {} per image)",
        share(opaque as f64, particles as f64),
        opaque as f64 / n.max(1) as f64,
        cfg.n_kp_enc
    );
    let kept = match (a.topk, a.first) {
        (Some(k), _) => Some(format!("each image's {k} particles of largest contribution")),
        (_, Some(k)) => Some(format!("each image's first {k} particles (lowest prior variance)")),
        _ => None,
    };
    if let Some(kept) = kept {
        println!(
            "keeping {kept}: visible cubes covered within {} px {covered_selected}/{cubes} = {:.1}%; end effectors with an opaque particle within {} px: {ee_selected}/{ees} = {:.1}% (all {m} particles: {ee_all}/{ees} = {:.1}%)",
            a.radius,
            share(covered_selected as f64, cubes as f64),
            2.0 * a.radius,
            share(ee_selected as f64, ees as f64),
            share(ee_all as f64, ees as f64),
            m = cfg.n_kp_enc
        );
    }
    let colours: Vec<String> = by_colour
        .iter()
        .zip(ec_sim_push::geometry::PALETTE_NAMES)
        .zip(&shift_by_colour)
        .filter(|(((_, n), _), _)| *n > 0)
        .map(|(((c, n), name), o)| {
            let (dy, dx) = o.mean();
            format!("{name} {:.1}% of {n} ({dy:+.2}, {dx:+.2})", 100.0 * *c as f64 / *n as f64)
        })
        .collect();
    println!(
        "covered by colour, with the mean offset (row, col) to the nearest opaque particle (transparency > 0.5) within {} px: {}",
        2.0 * a.radius,
        colours.join(", ")
    );
    let drawn: Vec<String> = by_colour
        .iter()
        .zip(ec_sim_push::geometry::PALETTE_NAMES)
        .zip(&drawn_by_colour)
        .filter(|(((_, n), _), _)| *n > 0)
        .map(|((_, name), o)| {
            let (dy, dx) = o.mean();
            format!("{name} ({dy:+.2}, {dx:+.2})")
        })
        .collect();
    println!(
        "by colour, the mean offset (row, col) to the centroid of that particle's decoded alpha: {}",
        drawn.join(", ")
    );
    println!(
        "a diagnostic, not the measure: with every particle at the centroid of its decoded alpha, {covered_drawn}/{cubes} = {:.1}% of visible cubes would have one within {} px",
        100.0 * covered_drawn as f64 / cubes.max(1) as f64,
        a.radius
    );
    println!(
        "anchor row offset by the centre's row within its {ps}-px patch (0..{ps}): {}",
        fmt(0)
    );
    println!(
        "anchor col offset by the centre's col within its {ps}-px patch (0..{ps}): {}",
        fmt(1)
    );
    println!(
        "colour: the reconstructions keep {:.0}% of the input's chroma (mean |RGB − grey|)",
        100.0 * chroma_rec / chroma_x.max(1e-12)
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::{MeanOffset, colour_centroid, colour_visible, config_differences};

    /// A 5×5 CHW image: grey table (0.8) with one pixel of `rgb` at (row, col).
    fn image_with(row: usize, col: usize, rgb: [f32; 3]) -> Vec<u8> {
        let r = 5;
        let mut img = vec![204u8; 3 * r * r];
        for (ch, v) in rgb.iter().enumerate() {
            img[(ch * r + row) * r + col] = (v * 255.0).round() as u8;
        }
        img
    }

    #[test]
    fn a_cube_is_visible_where_its_hue_shows_even_shaded() {
        let red = [0.6, 0.1, 0.0];
        // Darker (shaded face), same hue: visible at the pixel and from a neighbour.
        let img = image_with(2, 2, [0.3, 0.05, 0.0]);
        assert!(colour_visible(&img, 5, 2.0, 2.0, red));
        assert!(colour_visible(&img, 5, 1.2, 3.4, red));
        // Two pixels away, another colour, or only grey: hidden.
        assert!(!colour_visible(&img, 5, 0.0, 0.0, red));
        assert!(!colour_visible(&img, 5, 2.0, 2.0, [0.0, 0.1, 0.8]));
        assert!(!colour_visible(&image_with(2, 2, [0.4, 0.4, 0.4]), 5, 2.0, 2.0, red));
        // Off the image: hidden, no panic.
        assert!(!colour_visible(&img, 5, -3.0, 9.0, red));
    }

    #[test]
    fn the_colour_centroid_is_where_the_colour_is() {
        let red = [0.6, 0.1, 0.0];
        let mut img = image_with(1, 3, red);
        // A second red pixel at (3, 4).
        for (ch, v) in [153u8, 25, 0].into_iter().enumerate() {
            img[(ch * 5 + 3) * 5 + 4] = v;
        }
        let (y, x) = colour_centroid(&img, 5, 2.0, 2.0, red, 2).expect("two red pixels");
        assert!((y - 2.0).abs() < 1e-6 && (x - 3.5).abs() < 1e-6, "({y}, {x})");
        // Half side 1 around (0, 0): neither pixel; off the image: none, no panic.
        assert_eq!(colour_centroid(&img, 5, 0.0, 0.0, red, 1), None);
        assert_eq!(colour_centroid(&img, 5, -9.0, 9.0, red, 2), None);
        let mut m = MeanOffset::default();
        assert_eq!(m.mean(), (0.0, 0.0));
        m.add(1.0, -2.0);
        m.add(2.0, 0.0);
        assert_eq!(m.mean(), (1.5, -1.0));
    }

    #[test]
    fn config_differences_name_the_fields() {
        let a = ec_dlp::Config::cpu();
        let mut b = a.clone();
        b.fast_modules.reverse();
        assert!(config_differences(&a, &b).expect("objects").is_empty(), "order does not count");
        b.fast_lr = Some(2e-3);
        b.batch = 8;
        let d = config_differences(&a, &b).expect("objects");
        assert_eq!(d, ["batch: 16 → 8", "fast_lr: 0.001 → 0.002"]);
    }
}
