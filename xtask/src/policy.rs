//! `train` and `eval`: the EC-Diffuser policy on ground-truth entities or on DLP particles
//! (the pixel path: `pixels`).

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device};
use candle_nn::VarMap;
use clap::{Args, ValueEnum};
use ec_data::atomic::write_atomic;
use ec_data::dataset::Dataset;
use ec_data::env::BatchEnv;
use ec_data::metrics::{EpisodeMetrics, MetricsSummary};
use ec_data::seeds::SeedDomain;
use ec_diffusion::policy::{Policy, PolicySpec, PolicySpecParts, Sampler};
use ec_diffusion::train::{Grow, LrDecay, TrainConfig, Trainer};
use ec_diffusion::windows::{WindowFields, WindowOptions, Windows};
use ec_diffusion::{Diffusion, DiffusionConfig};
use ec_transformer::{Denoiser, seeded_var_builder};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Input {
    /// Ground-truth entities (the paper's "ground-truth state" variant).
    Gt,
    /// DLP particles (the `particles` group `encode` adds; needs `--dlp`).
    Dlp,
}

#[derive(Clone, Copy, Debug, ValueEnum, Serialize)]
pub enum NetPreset {
    Cpu,
    Paper,
    PaperLarge,
    /// Toy sizes (width 32, one layer) for tests and the smoke run: plumbing, not quality.
    Tiny,
}

/// The planning horizon `train` builds by default (the original's 5; `--horizon` changes it).
pub(crate) const HORIZON: usize = 5;

/// The network `train` builds for `preset` on entities of this shape, before `--width`,
/// `--layers` and `--heads`.
fn net_config(
    preset: NetPreset,
    action_dim: usize,
    views: usize,
    entities: usize,
    features: usize,
) -> ec_transformer::Config {
    let (ad, v, k, f) = (action_dim, views, entities, features);
    let mut c = match preset {
        NetPreset::Cpu => ec_transformer::Config::cpu(ad, v, k, f),
        NetPreset::Paper => ec_transformer::Config::paper(ad, v, k, f),
        NetPreset::PaperLarge => ec_transformer::Config::paper_large(ad, v, k, f),
        NetPreset::Tiny => {
            let mut c = ec_transformer::Config::cpu(ad, v, k, f);
            (c.width, c.hidden, c.layers, c.heads) = (32, 32, 1, 2);
            c
        }
    };
    c.horizon = HORIZON;
    c
}

/// The defaults `train` starts from for `preset` (network, diffusion and optimisation
/// settings, on placeholder entity shapes), before any flag changes them. A cached
/// policy keyed on this is retrained when a default in the code changes.
pub fn train_defaults(preset: NetPreset) -> serde_json::Value {
    serde_json::json!({
        "net": net_config(preset, 1, 1, 1, 1),
        "diffusion": DiffusionConfig::paper(HORIZON, 1, 1),
        "train": TrainConfig::paper(),
    })
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// Episode dataset (from `collect --policy expert`).
    #[arg(long)]
    pub data: PathBuf,
    #[arg(long, value_enum, default_value = "gt")]
    pub input: Input,
    #[arg(long, value_enum, default_value = "cpu")]
    pub preset: NetPreset,
    /// Optimiser steps in total (a resumed run continues up to this).
    #[arg(long, default_value_t = 20_000)]
    pub steps: usize,
    /// Policy directory (checkpoints, log.jsonl, policy.json). Resumes if it holds a checkpoint.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 1000)]
    pub checkpoint_every: usize,
    #[arg(long, default_value_t = 100)]
    pub log_every: usize,
    /// Adam learning rate (the original's 8e-5 by default).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Weight of the first action in the L1 loss (the original's 10; an experiment's option).
    #[arg(long)]
    pub action_weight: Option<f32>,
    /// Train on windows starting at most this many steps after an episode's last non-idle
    /// action (the scripted experts idle once done; default: every window, as the original).
    #[arg(long)]
    pub idle_tail: Option<usize>,
    /// DLP model directory that encoded the dataset's particles (`--input dlp`); recorded in
    /// the policy (path and content hash) so evaluation uses the same model.
    #[arg(long)]
    pub dlp: Option<PathBuf>,
    /// Keep only the K most opaque particles of each view (`--input dlp`; the original keeps
    /// all M). Fewer tokens, a cheaper step; the policy applies the same selection when it acts.
    #[arg(long, conflicts_with = "first")]
    pub topk: Option<usize>,
    /// Keep only the first K particles of each view (`--input dlp`): the K anchors of lowest
    /// prior variance, i.e. the particles the same DLP with M = K would encode (`dlp-eval
    /// --first K` measures what they cover). Fewer tokens; the policy applies it when it acts.
    #[arg(long)]
    pub first: Option<usize>,
    /// Training seed (initialisation and batches; the original's 42 by default).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Windows per micro-batch (the original's 32; two micro-batches per optimiser step).
    #[arg(long)]
    pub batch: Option<usize>,
    /// Decay the learning rate (cosine) from this step to `--steps`, down to `--lr-final`
    /// (the original keeps it constant). May be added when resuming a run that has not yet
    /// passed this step.
    #[arg(long)]
    pub lr_decay_from: Option<usize>,
    /// The learning rate at the end of the decay (default: a tenth of `--lr`).
    #[arg(long, requires = "lr_decay_from")]
    pub lr_final: Option<f64>,
    /// From this step on, accumulate `--grow-accumulate` micro-batches per optimiser step (a
    /// larger batch late in the run; the original keeps 2). May be added when resuming a run
    /// that has not yet passed this step.
    #[arg(long)]
    pub grow_batch_from: Option<usize>,
    /// Micro-batches per step after `--grow-batch-from` (default 4: twice the windows).
    #[arg(long, requires = "grow_batch_from")]
    pub grow_accumulate: Option<usize>,
    /// Token width D in place of the preset's (the input and output MLPs' hidden width
    /// follows it). A pixel window has 245 tokens, so a narrower network is the main lever on
    /// a CPU step's cost; the head count must divide it.
    #[arg(long)]
    pub width: Option<usize>,
    /// Transformer blocks in place of the preset's.
    #[arg(long)]
    pub layers: Option<usize>,
    /// Attention heads in place of the preset's.
    #[arg(long)]
    pub heads: Option<usize>,
    /// Standard deviation of the attention's query and key weights at initialisation in place
    /// of the original's 0.02 (saved in the network config; a resume must give the same).
    #[arg(long)]
    pub qk_init_std: Option<f64>,
    /// Planning horizon H in place of the original's 5: each window is the current state, H − 2
    /// free future states and the goal, with an action at every step (an experiment's option:
    /// fewer tokens, a cheaper step). At least 2.
    #[arg(long)]
    pub horizon: Option<usize>,
    /// Start from the weights (model and EMA) of this trained policy instead of a fresh
    /// initialisation, with fresh Adam moments and step 0: fine-tuning, e.g. on all particles of
    /// a run trained on the first K (the network has no per-particle parameters). The network
    /// options must give the source's network; the normalisers are this data's. Recorded in
    /// policy.json; a resumed run must name the same source.
    #[arg(long)]
    pub init_from: Option<PathBuf>,
    /// With --init-from: normalise with the source policy's normalisers instead of fitting them
    /// on --data, so the network sees its inputs at the scale it was trained on (fine-tuning on
    /// other data of the same task). A resumed run needs the flag again.
    #[arg(long, requires = "init_from")]
    pub keep_normalisers: bool,
}

/// `loss.png` from `log.jsonl`: the weighted loss and the first-action loss, log scale.
fn write_loss_plot(dir: &std::path::Path) -> Result<()> {
    let text = std::fs::read_to_string(dir.join("log.jsonl")).unwrap_or_default();
    let (mut loss, mut a0) = (Vec::new(), Vec::new());
    for v in text.lines().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()) {
        if let (Some(s), Some(l), Some(x)) =
            (v["step"].as_f64(), v["loss"].as_f64(), v["a0_loss"].as_f64())
        {
            loss.push((s, l));
            a0.push((s, x));
        }
    }
    let img = ec_render::io::line_chart(&[("loss", loss), ("a0_loss", a0)], 640, 360, true);
    ec_render::io::save_png(&dir.join("loss.png"), &img)?;
    Ok(())
}

/// The schedule changes a resume may make (see `TrainConfig::resumable_as`), one phrase each.
fn schedule_changes(from: &TrainConfig, to: &TrainConfig) -> Vec<String> {
    let decay = |d: &Option<LrDecay>| match d {
        None => "none".to_string(),
        Some(d) => format!("steps {}–{} down to {:.3e}", d.start, d.end, d.final_lr),
    };
    let grow = |g: &Option<Grow>| match g {
        None => "none".to_string(),
        Some(g) => format!("{} micro-batches per step from step {}", g.accumulate, g.start),
    };
    let mut out = Vec::new();
    if from.lr_decay != to.lr_decay {
        out.push(format!(
            "learning-rate decay: {} -> {}",
            decay(&from.lr_decay),
            decay(&to.lr_decay)
        ));
    }
    if from.grow != to.grow {
        out.push(format!("batch growth: {} -> {}", grow(&from.grow), grow(&to.grow)));
    }
    out
}

pub fn train(a: TrainArgs) -> Result<()> {
    let dev = Device::Cpu;
    let ds = Dataset::open_unverified(&a.data)
        .with_context(|| format!("opening {}", a.data.display()))?;
    // Ground truth: one view of K entities × F features. Particles: V views of M × 10.
    let (fields, dlp_source) = match a.input {
        Input::Gt => {
            if a.topk.is_some() || a.first.is_some() {
                bail!("--topk and --first select DLP particles: they need --input dlp");
            }
            (WindowFields::ground_truth(), None)
        }
        Input::Dlp => {
            let (mut f, s) = crate::pixels::dlp_training_inputs(&ds, a.dlp.as_deref())?;
            let [v, m, pf] = s.particles;
            use ec_diffusion::select::TopK;
            // clap refuses both at once.
            let chosen = match (a.topk, a.first) {
                (Some(k), _) => Some(("--topk", k, TopK::new(v, m, pf, k))),
                (_, Some(k)) => Some(("--first", k, TopK::first(v, m, pf, k))),
                _ => None,
            };
            if let Some((flag, k, t)) = chosen {
                f.topk = Some(t.map_err(|e| anyhow::anyhow!("{flag} {k}: {e}"))?);
            }
            (f, Some(s))
        }
    };
    let mut train_cfg = TrainConfig::paper();
    if let Some(lr) = a.lr {
        if !(lr > 0.0 && lr.is_finite()) {
            bail!("--lr must be a positive number, got {lr}");
        }
        train_cfg.lr = lr;
    }
    train_cfg.idle_tail = a.idle_tail;
    if let Some(b) = a.batch {
        if b == 0 {
            bail!("--batch must be at least 1");
        }
        train_cfg.batch = b;
    }
    if let Some(seed) = a.seed {
        train_cfg.seed = seed;
    }
    if let Some(start) = a.lr_decay_from {
        let final_lr = a.lr_final.unwrap_or(train_cfg.lr / 10.0);
        if start >= a.steps {
            bail!("--lr-decay-from {start} must be below --steps {}", a.steps);
        }
        if !(final_lr >= 0.0 && final_lr.is_finite()) {
            bail!("--lr-final must be a number ≥ 0, got {final_lr}");
        }
        train_cfg.lr_decay = Some(LrDecay { start, end: a.steps, final_lr });
    }
    if let Some(start) = a.grow_batch_from {
        let accumulate = a.grow_accumulate.unwrap_or(2 * train_cfg.accumulate);
        if start >= a.steps {
            bail!("--grow-batch-from {start} must be below --steps {}", a.steps);
        }
        if accumulate == 0 {
            bail!("--grow-accumulate must be at least 1");
        }
        train_cfg.grow = Some(Grow { start, accumulate });
    }
    // The windows refuse a horizon below 2 themselves; the context names the flag.
    let horizon = a.horizon.unwrap_or(HORIZON);
    let norms = match (&a.init_from, a.keep_normalisers) {
        (Some(src), true) => {
            let s = PolicySpec::load(src)
                .with_context(|| format!("--keep-normalisers: the policy of {}", src.display()))?;
            Some((s.entity_norm.clone(), s.action_norm.clone()))
        }
        _ => None,
    };
    let opts = WindowOptions { idle_tail: train_cfg.idle_tail, norms, ..Default::default() };
    let data = Windows::load_with(&ds, &fields, horizon, &opts)
        .with_context(|| format!("windows of {} (--horizon {horizon})", a.data.display()))?;
    let (views, k, f) = match &dlp_source {
        None => {
            let states = ds.field_spec("states").context("no 'states' field")?.shape.clone();
            let [k, f] = states[..] else {
                bail!("'states' has shape {states:?}, expected [K, F]")
            };
            (1, k, f)
        }
        Some(s) => (s.particles[0], a.topk.or(a.first).unwrap_or(s.particles[1]), s.particles[2]),
    };
    let ad = data.action_dim;
    let mut net_cfg = net_config(a.preset, ad, views, k, f);
    if let Some(w) = a.width {
        (net_cfg.width, net_cfg.hidden) = (w, w);
    }
    net_cfg.layers = a.layers.unwrap_or(net_cfg.layers);
    net_cfg.heads = a.heads.unwrap_or(net_cfg.heads);
    net_cfg.qk_init_std = a.qk_init_std;
    net_cfg.horizon = horizon;
    net_cfg
        .validate()
        .map_err(|e| anyhow::anyhow!("--width/--layers/--heads/--qk-init-std: {e}"))?;
    let mut diffusion_cfg = DiffusionConfig::paper(horizon, ad, views * k * f);
    diffusion_cfg.action_weight = a.action_weight.unwrap_or(diffusion_cfg.action_weight);
    diffusion_cfg.validate().map_err(|e| anyhow::anyhow!("--action-weight: {e}"))?;
    let diffusion = Diffusion::new(diffusion_cfg.clone(), &dev)?;
    let varmap = VarMap::new();
    let net =
        Denoiser::new(&net_cfg, seeded_var_builder(&varmap, train_cfg.seed, DType::F32, &dev))?;
    std::fs::create_dir_all(&a.out)?;
    if let Some(s) = &dlp_source {
        if let Some(old) = crate::pixels::DlpSource::load(&a.out)?
            && old.hash != s.hash
        {
            bail!(
                "{} holds a run on particles of the DLP {} (hash {}); --dlp {} has hash {}",
                a.out.display(),
                old.path,
                old.hash,
                s.path,
                s.hash
            );
        }
        s.save(&a.out)?;
    }
    let mut init_from = None;
    let mut trainer = if Trainer::saved(&a.out)? {
        // The run must go on with the data it started on: other data has other normalisers
        // (the network's input scale would change mid-run) or other fields.
        if a.out.join(ec_diffusion::policy::POLICY_FILE).exists() {
            let old = PolicySpec::load(&a.out)?;
            let mut differ = Vec::new();
            if old.fields != fields {
                differ.push("fields");
            }
            if old.entity_norm != data.entity_norm {
                differ.push("entity normaliser");
            }
            if old.action_norm != data.action_norm {
                differ.push("action normaliser");
            }
            if !differ.is_empty() {
                bail!(
                    "{} holds a run trained on {}; {} gives another {}: resume it on the data \
                     it was trained on (with --keep-normalisers if it started with it), or use \
                     another --out",
                    a.out.display(),
                    old.dataset,
                    a.data.display(),
                    differ.join(" and ")
                );
            }
            // ... the same network (a width shows in the shapes, an initialisation does not) ...
            if old.net != net_cfg {
                bail!(
                    "{} holds a run of network {:?}; these options give {:?} (pass the same \
                     --preset/--width/--layers/--heads/--qk-init-std/--horizon, or use another --out)",
                    a.out.display(),
                    old.net,
                    net_cfg
                );
            }
            // ... with the same loss ...
            if old.diffusion != diffusion_cfg {
                bail!(
                    "{} holds a run trained with diffusion settings {:?}; these options give \
                     {:?} (pass the same --action-weight, or use another --out)",
                    a.out.display(),
                    old.diffusion,
                    diffusion_cfg
                );
            }
            // ... and from the weights it started from.
            init_from = old.parts.init_from;
            let started = init_from.as_ref().map(|i| i.path.clone());
            let now = a.init_from.as_ref().map(|p| p.display().to_string());
            if started != now {
                bail!(
                    "{} holds a run started from {}; resuming it with --init-from {} would mix \
                     two runs (pass the same --init-from, or use another --out)",
                    a.out.display(),
                    started.as_deref().unwrap_or("a fresh initialisation"),
                    now.as_deref().unwrap_or("(none)")
                );
            }
        }
        let mut t = Trainer::load(&a.out, &varmap, &dev)?;
        if !t.cfg.resumable_as(&train_cfg, t.step) {
            bail!(
                "{} holds a run trained with {:?} to step {}; resuming it with {:?} would mix \
                 two runs (pass the same options, a learning-rate decay or batch growth that \
                 starts at or after the checkpoint's step, or another --out)",
                a.out.display(),
                t.cfg,
                t.step,
                train_cfg
            );
        }
        let changes = schedule_changes(&t.cfg, &train_cfg);
        if !changes.is_empty() {
            println!("{} (no step taken so far is affected)", changes.join("; "));
            t.cfg = train_cfg.clone();
        }
        println!("resuming {} at step {}", a.out.display(), t.step);
        t
    } else if let Some(src) = &a.init_from {
        let (t, from) = Trainer::warm_start(train_cfg.clone(), src, &varmap, &dev)
            .with_context(|| format!("--init-from {}", src.display()))?;
        println!("starting from the weights of {} at step {}", src.display(), from.step);
        init_from = Some(from);
        t
    } else {
        Trainer::new(train_cfg.clone(), &varmap)?
    };
    let spec = PolicySpec::new(PolicySpecParts {
        net: net_cfg,
        diffusion: diffusion_cfg,
        train: train_cfg,
        fields,
        features: data.features,
        entity_norm: data.entity_norm.clone(),
        action_norm: data.action_norm.clone(),
        dataset: a.data.display().to_string(),
        env: ds.meta().env.clone(),
        init_from,
    });
    // The log keeps only lines up to the checkpoint, so a resumed run's log matches an
    // uninterrupted one.
    let log_path = a.out.join("log.jsonl");
    crate::runlog::trim_log(&log_path, trainer.step, false)?;
    let mut log = std::fs::OpenOptions::new().append(true).create(true).open(&log_path)?;
    println!(
        "training on {} windows of {} ({} parameters)",
        data.len(),
        a.data.display(),
        ec_transformer::num_parameters(&varmap)
    );
    let pb = ProgressBar::new(a.steps as u64);
    pb.set_style(
        ProgressStyle::with_template(
            "train [{bar:30}] {pos}/{len} steps {per_sec} ETA {eta} {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    pb.set_position(trainer.step as u64);
    let t0 = Instant::now();
    let (mut acc, mut acc_a0, mut n) = (0f64, 0f64, 0usize);
    while trainer.step < a.steps {
        let s = trainer.train_step(&diffusion, &net, &data, &dev)?;
        acc += s.loss as f64;
        acc_a0 += s.a0_loss as f64;
        n += 1;
        if trainer.step % a.log_every == 0 {
            let line = serde_json::json!({"step": trainer.step, "loss": acc / n as f64, "a0_loss": acc_a0 / n as f64, "seconds": t0.elapsed().as_secs_f64()});
            writeln!(log, "{line}")?;
            pb.set_message(format!("loss {:.4} a0 {:.4}", acc / n as f64, acc_a0 / n as f64));
            (acc, acc_a0, n) = (0.0, 0.0, 0);
        }
        if trainer.step % a.checkpoint_every == 0 || trainer.step == a.steps {
            trainer.save(&a.out)?;
            spec.save(&a.out)?;
            write_loss_plot(&a.out)?;
        }
        pb.set_position(trainer.step as u64);
    }
    trainer.save(&a.out)?;
    spec.save(&a.out)?;
    write_loss_plot(&a.out)?;
    pb.finish();
    println!(
        "trained to step {} in {:.1} s; policy in {}",
        trainer.step,
        t0.elapsed().as_secs_f64(),
        a.out.display()
    );
    Ok(())
}

#[derive(Args, Debug, Clone)]
pub struct EvalArgs {
    /// Policy directory (from `train`).
    #[arg(long)]
    pub policy: PathBuf,
    #[command(flatten)]
    pub env: crate::collect::EnvArgs,
    #[arg(long, default_value_t = 96)]
    pub episodes: usize,
    /// Base seed of the evaluation stream (disjoint from every training-data stream).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Sample with DDIM over this many steps instead of the original's DDPM.
    #[arg(long)]
    pub ddim: Option<usize>,
    /// Plans sampled per environment and step; the executed action is the medoid of their
    /// first actions (not in the original, which samples one: 1).
    #[arg(long, default_value_t = 1)]
    pub samples: usize,
    /// Print the report as JSON (no progress bar).
    #[arg(long)]
    pub json: bool,
    /// DLP model directory of a pixel policy, if it moved since training (its content must be
    /// the model the policy was trained with).
    #[arg(long)]
    pub dlp: Option<PathBuf>,
    /// Output directory for eval.json, GIFs and the imagination strip (default
    /// POLICY/eval-<env>-<objects>-seed<seed>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Episodes (the first ones) written as GIF rollouts.
    #[arg(long, default_value_t = 2)]
    pub gifs: usize,
}

/// What `eval` measured, written to `eval.json`. Paths are relative to the output directory.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EvalReport {
    pub format: String,
    pub version: u32,
    pub policy: String,
    /// The trainer step of the evaluated weights (read from the same file as the weights).
    #[serde(default)]
    pub policy_step: Option<usize>,
    /// `gt` (ground-truth entities) or `dlp` (particles of rendered images).
    pub input: String,
    pub dlp: Option<crate::pixels::DlpSource>,
    pub env: String,
    pub objects: usize,
    pub episodes: usize,
    pub seed: u64,
    pub sampler: Sampler,
    /// Plans sampled per environment and step (`--samples`; 1 in the original).
    #[serde(default = "one")]
    pub samples: usize,
    /// Where the evaluation environment differs from the training data's, as
    /// `path: training → evaluation` (generalisation runs differ on purpose).
    #[serde(default)]
    pub env_differences: Vec<String>,
    pub seconds: f64,
    pub summary: MetricsSummary,
    pub per_episode: Vec<EpisodeMetrics>,
    pub out: String,
    pub gifs: Vec<String>,
    pub imagination: Option<String>,
}

fn one() -> usize {
    1
}

/// File names in an evaluation directory.
pub const EVAL_JSON: &str = "eval.json";
const IMAGINATION_PNG: &str = "imagination.png";
/// Resolution of the GIFs of ground-truth policies (pixel policies show what they see).
const GT_GIF_RES: usize = 96;

/// The seed of the plan sampled at step `t` of the batch whose first episode seed is `s0`.
fn plan_seed(s0: u64, t: usize) -> u64 {
    s0 ^ (t as u64).wrapping_mul(0x9e37_79b9)
}

fn planar_views(px: &[u8], res: usize) -> Result<Vec<image::RgbImage>> {
    Ok(ec_render::io::planar_batch_to_images(px, res as u32)?)
}

/// MPC evaluation (ec-diffuser-spec §4): at every step every environment's observation (its
/// ground-truth entities, or for a pixel policy its rendered views encoded by the policy's DLP,
/// in one batch) and the goal's go to the policy, whose first action is executed. Writes
/// `eval.json`, GIFs of the first `gifs` episodes and, for a pixel policy, the imagination
/// strip of the first episode's first plan; returns the report.
pub fn eval_policy(a: &EvalArgs) -> Result<EvalReport> {
    let dev = Device::Cpu;
    let mut policy = Policy::load(&a.policy, &dev)?;
    if let Some(k) = a.ddim {
        policy.spec.sampler = Sampler::Ddim(k);
    }
    if a.samples == 0 {
        bail!("--samples must be at least 1");
    }
    let cfg = a.env.config()?;
    let env_differences = match &policy.spec.env {
        serde_json::Value::Null => Vec::new(),
        train => crate::configs::differences(train, &serde_json::to_value(&cfg)?),
    };
    if !env_differences.is_empty() {
        eprintln!(
            "note: this environment differs from the one of the policy's training data: {}",
            env_differences.join(", ")
        );
    }
    let out = a.out.clone().unwrap_or_else(|| {
        a.policy.join(format!("eval-{}-{}-seed{}", cfg.task.name(), cfg.num_objects, a.seed))
    });
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let src = crate::pixels::DlpSource::load(&a.policy)?;
    let mut pixels = match &src {
        Some(s) => Some(crate::pixels::PixelObserver::new(s, a.dlp.as_deref(), &a.policy)?),
        None => None,
    };
    let batch = a.batch.clamp(1, a.episodes.max(1));
    let mut envs = ec_sim_push::PushBatch::new(&cfg, batch)?;
    let [k, f] = envs.entity_shape();
    let (obs_dim, what) = match &pixels {
        Some(p) => {
            let [v, m, pf] = p.src.particles;
            (p.entity_dim(), format!("{v} views × {m} particles × {pf}"))
        }
        None => (k * f, format!("{} × {}: {k}×{f}", cfg.task.name(), cfg.num_objects)),
    };
    if obs_dim != policy.input_dim() {
        bail!(
            "the policy in {} expects {} entity values, {what} gives {obs_dim}",
            a.policy.display(),
            policy.input_dim()
        );
    }
    // GIFs of a ground-truth policy need a renderer of their own.
    let mut gif_renderer = match (&pixels, a.gifs) {
        (None, g) if g > 0 => {
            let views: Vec<String> =
                ec_render::Camera::paper_views().into_iter().map(|c| c.name).collect();
            match crate::pixels::renderer(&views, GT_GIF_RES) {
                Ok(r) => Some(r),
                Err(e) => {
                    eprintln!("warning: no GIFs ({e:#}); evaluating without them");
                    None
                }
            }
        }
        _ => None,
    };
    let pb = ProgressBar::new(a.episodes as u64);
    pb.set_style(
        ProgressStyle::with_template("eval [{bar:30}] {pos}/{len} episodes ETA {eta} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    if a.json {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let mut metrics = Vec::new();
    let mut gifs = Vec::new();
    let mut imagination = None;
    let t0 = Instant::now();
    let seeds = ec_sim_push::rollout::seeds_for(SeedDomain::Eval, a.seed, a.episodes);
    let h = policy.spec.diffusion.horizon;
    for (ci, chunk) in seeds.chunks(batch).enumerate() {
        if chunk.len() != envs.num_envs() {
            envs = ec_sim_push::PushBatch::new(&cfg, chunk.len())?;
        }
        envs.reset(chunk)?;
        let first = ci * batch;
        let n_gif = a.gifs.saturating_sub(first).min(chunk.len());
        let goal_scenes: Vec<_> = envs.envs().iter().map(|e| e.goal_scene()).collect();
        let (goals, goal_px, res) = match pixels.as_mut() {
            Some(p) => {
                let px = p.render(&goal_scenes)?;
                (p.encode(&px)?, px, p.resolution())
            }
            None => {
                let px = match gif_renderer.as_mut() {
                    Some(r) if n_gif > 0 => r.render(&goal_scenes[..n_gif])?,
                    _ => Vec::new(),
                };
                (envs.goal_entity_states(), px, GT_GIF_RES)
            }
        };
        let mut frames: Vec<Vec<image::RgbImage>> = vec![Vec::new(); n_gif];
        // The first episode's first plan and the frames it covers, for the imagination strip.
        let mut imagined: Option<(Vec<u8>, Vec<u8>)> = None; // (decoded [H, V, 3, R, R], goal)
        let mut real: Vec<Vec<u8>> = Vec::new();
        for t in 0..cfg.episode_len {
            let scenes: Vec<_> = envs.envs().iter().map(|e| e.scene()).collect();
            let (states, px) = match pixels.as_mut() {
                Some(p) => {
                    let px = p.render(&scenes)?;
                    (p.encode(&px)?, px)
                }
                None => {
                    let px = match gif_renderer.as_mut() {
                        Some(r) if n_gif > 0 => r.render(&scenes[..n_gif])?,
                        _ => Vec::new(),
                    };
                    (envs.entity_states(), px)
                }
            };
            let seed = plan_seed(chunk[0], t);
            let actions = match &pixels {
                Some(p) if ci == 0 && t == 0 => {
                    let (act, plan) = policy.plan(&states, &goals, seed)?;
                    let e = policy.spec.diffusion.entity_dim; // after any top-K selection
                    let m = policy.spec.fields.topk.map_or(p.src.particles[1], |t| t.keep);
                    let bpv = px.len() / chunk.len(); // bytes of one env's views
                    let bg = p.backgrounds(&px[..bpv])?;
                    let dec = p.decode_states(&plan[..h * e], m, &bg)?;
                    imagined = Some((dec, goal_px[..bpv].to_vec()));
                    // The strip shows one plan; the executed action honours --samples too.
                    if a.samples > 1 {
                        policy.act_medoid(&states, &goals, seed, a.samples)?
                    } else {
                        act
                    }
                }
                _ => policy.act_medoid(&states, &goals, seed, a.samples)?,
            };
            if !px.is_empty() && n_gif > 0 {
                let bpv = px.len() / if pixels.is_some() { chunk.len() } else { n_gif };
                for (i, fr) in frames.iter_mut().enumerate() {
                    let views = planar_views(&px[i * bpv..(i + 1) * bpv], res)?;
                    let goal = planar_views(&goal_px[i * bpv..(i + 1) * bpv], res)?;
                    fr.push(ec_render::io::rollout_frame(&views, &goal, t, 2));
                }
                if ci == 0 && t < h && pixels.is_some() {
                    real.push(px[..bpv].to_vec());
                }
            }
            envs.step(&actions)?;
        }
        for (i, fr) in frames.iter().enumerate() {
            let name = format!("episode{}.gif", first + i);
            ec_render::io::save_gif(&out.join(&name), fr, 150)?;
            gifs.push(name);
        }
        if let (Some((dec, goal)), Some(p)) = (imagined, &pixels) {
            let strip = crate::pixels::imagination_strip(
                &real,
                &goal,
                &dec,
                &p.src.views,
                p.resolution(),
                0,
            )?;
            ec_render::io::save_png(&out.join(IMAGINATION_PNG), &strip)?;
            imagination = Some(IMAGINATION_PNG.to_string());
        }
        metrics.extend(envs.metrics());
        pb.set_position(metrics.len() as u64);
        let ok = metrics.iter().filter(|m| m.success).count();
        pb.set_message(format!("success {ok}/{}", metrics.len()));
    }
    pb.finish_and_clear();
    let summary = MetricsSummary::from_episodes(&metrics).context("no episodes")?;
    let report = EvalReport {
        format: "ec-eval".into(),
        version: 1,
        policy: a.policy.display().to_string(),
        policy_step: policy.step,
        input: if src.is_some() { "dlp" } else { "gt" }.into(),
        dlp: src,
        env: cfg.task.name().into(),
        objects: cfg.num_objects,
        episodes: a.episodes,
        seed: a.seed,
        sampler: policy.spec.sampler,
        samples: a.samples,
        env_differences,
        seconds: t0.elapsed().as_secs_f64(),
        summary,
        per_episode: metrics,
        out: out.display().to_string(),
        gifs,
        imagination,
    };
    let p = out.join(EVAL_JSON);
    write_atomic(&p, &serde_json::to_vec_pretty(&report)?)
        .with_context(|| format!("writing {}", p.display()))?;
    Ok(report)
}

pub fn eval(a: EvalArgs) -> Result<()> {
    let r = eval_policy(&a)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        let step = r.policy_step.map(|s| format!(", step {s}")).unwrap_or_default();
        println!(
            "policy {} ({} input{step}) on {} × {} ({} episodes, seed {}, {:.1} s):",
            r.policy, r.input, r.env, r.objects, r.episodes, r.seed, r.seconds
        );
        print!("{}", r.summary.to_table());
        println!(
            "success: all objects within threshold at the final step; success_frac: fraction of \
             objects within it; distances in metres (xy) and radians (yaw, the shorter way)"
        );
        println!(
            "wrote {}/{EVAL_JSON} ({} GIFs{})",
            r.out,
            r.gifs.len(),
            if r.imagination.is_some() { ", imagination.png" } else { "" }
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ec_sim_push::rollout::{self, Existing, PolicyKind};
    use ec_sim_push::{PushEnvConfig, Task};

    #[test]
    fn train_defaults_are_the_configs_train_starts_from() {
        let d = train_defaults(NetPreset::Cpu);
        assert_eq!(d["net"]["width"], 128);
        assert_eq!(d["net"]["horizon"], HORIZON);
        assert_eq!(d["train"]["lr"], TrainConfig::paper().lr);
        assert_eq!(d["diffusion"]["horizon"], HORIZON);
        // Presets sharing everything but the network still differ.
        assert_ne!(d, train_defaults(NetPreset::Tiny));
        assert_eq!(d["train"], train_defaults(NetPreset::Tiny)["train"]);
    }

    #[test]
    fn a_resume_names_only_the_schedules_it_changes() {
        let a = TrainConfig::paper();
        let mut b = a.clone();
        assert!(schedule_changes(&a, &b).is_empty());
        b.lr_decay = Some(LrDecay { start: 20_000, end: 26_000, final_lr: 6e-5 });
        assert_eq!(
            schedule_changes(&a, &b),
            vec!["learning-rate decay: none -> steps 20000–26000 down to 6.000e-5".to_string()]
        );
        b.grow = Some(Grow { start: 12_000, accumulate: 4 });
        let c = schedule_changes(&a, &b);
        assert_eq!(c.len(), 2);
        assert_eq!(c[1], "batch growth: none -> 4 micro-batches per step from step 12000");
    }

    fn train_args(data: &std::path::Path, out: &std::path::Path, steps: usize) -> TrainArgs {
        TrainArgs {
            data: data.to_path_buf(),
            input: Input::Gt,
            preset: NetPreset::Cpu,
            steps,
            out: out.to_path_buf(),
            checkpoint_every: 2,
            log_every: 1,
            lr: None,
            action_weight: None,
            idle_tail: None,
            dlp: None,
            topk: None,
            first: None,
            seed: None,
            batch: None,
            lr_decay_from: None,
            lr_final: None,
            grow_batch_from: None,
            grow_accumulate: None,
            width: None,
            layers: None,
            heads: None,
            qk_init_std: None,
            horizon: None,
            init_from: None,
            keep_normalisers: false,
        }
    }

    #[test]
    fn collect_train_resume_eval_end_to_end() {
        ec_render::private_runtime_dir(); // the evaluation's GIFs render
        let tmp = tempfile::tempdir().expect("tmp");
        let data = tmp.path().join("demos");
        let mut cfg = PushEnvConfig::new(Task::PushCube, 1);
        cfg.episode_len = 6;
        rollout::collect_dataset(
            &cfg,
            PolicyKind::Expert,
            rollout::ExpertSetup::PLAIN,
            3,
            0,
            3,
            &data,
            Existing::Refuse,
            None,
            |_| {},
        )
        .expect("collect");
        // Uninterrupted: 4 steps. Interrupted: 2 steps, then the same command to 4.
        let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
        train(train_args(&data, &a, 4)).expect("train a");
        train(train_args(&data, &b, 2)).expect("train b");
        train(train_args(&data, &b, 4)).expect("resume b");
        let log = |d: &std::path::Path| -> Vec<(u64, f64)> {
            std::fs::read_to_string(d.join("log.jsonl"))
                .expect("log")
                .lines()
                .map(|l| serde_json::from_str::<serde_json::Value>(l).expect("json"))
                .map(|v| (v["step"].as_u64().expect("step"), v["loss"].as_f64().expect("loss")))
                .collect()
        };
        assert_eq!(log(&a), log(&b), "a resumed run logs the same losses");
        // A run started from `a`'s weights records them, and resumes only from the same source.
        let c = tmp.path().join("c");
        train(TrainArgs { init_from: Some(a.clone()), ..train_args(&data, &c, 2) }).expect("warm");
        let from = PolicySpec::load(&c).expect("spec").parts.init_from.clone().expect("recorded");
        assert_eq!((from.path, from.step), (a.display().to_string(), 4));
        train(TrainArgs { init_from: Some(a.clone()), ..train_args(&data, &c, 3) }).expect("on");
        assert!(PolicySpec::load(&c).expect("spec").parts.init_from.is_some(), "kept on resume");
        let e = train(train_args(&data, &c, 4)).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("started from") && e.contains("--init-from"), "{e}");
        // Another loss weight is another run: refused on resume, and a weight ≤ 0 at once.
        let weighted = |w| TrainArgs { action_weight: Some(w), ..train_args(&data, &a, 6) };
        let e = train(weighted(50.0)).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("diffusion settings") && e.contains("--action-weight"), "{e}");
        let e = train(weighted(0.0)).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("--action-weight: action_weight must be > 0"), "{e}");
        // So is another query/key initialisation, and a standard deviation ≤ 0 at once.
        let qk = |s| TrainArgs { qk_init_std: Some(s), ..train_args(&data, &a, 6) };
        let e = train(qk(0.08)).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("holds a run of network") && e.contains("--qk-init-std"), "{e}");
        let e = train(qk(0.0)).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("--qk-init-std: qk_init_std must be a finite number > 0"), "{e}");
        // Demonstrations of other seeds: held out, and no data to resume the run on.
        let other = tmp.path().join("other");
        rollout::collect_dataset(
            &cfg,
            PolicyKind::Expert,
            rollout::ExpertSetup::PLAIN,
            3,
            1000,
            3,
            &other,
            Existing::Refuse,
            None,
            |_| {},
        )
        .expect("collect other");
        let e = train(train_args(&other, &a, 6)).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("trained on") && e.contains("normaliser"), "{e}");
        // Fine-tuning on other data fits that data's normalisers, or keeps the source's.
        let norms = |d: &std::path::Path| {
            let s = PolicySpec::load(d).expect("spec");
            (s.entity_norm.clone(), s.action_norm.clone())
        };
        let fine = |out: &str, keep, steps| TrainArgs {
            init_from: Some(a.clone()),
            keep_normalisers: keep,
            ..train_args(&other, &tmp.path().join(out), steps)
        };
        train(fine("fit", false, 2)).expect("fine-tune, fitted normalisers");
        train(fine("kept", true, 2)).expect("fine-tune, kept normalisers");
        assert_ne!(norms(&tmp.path().join("fit")).0, norms(&a).0, "other data, other ranges");
        assert_eq!(norms(&tmp.path().join("kept")), norms(&a));
        train(fine("kept", true, 3)).expect("resumes with the flag");
        let e = train(fine("kept", false, 4)).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("normaliser") && e.contains("--keep-normalisers"), "{e}");
        let loss_args = |d: &std::path::Path, episodes| crate::heldout::PolicyLossArgs {
            policy: a.clone(),
            data: d.to_path_buf(),
            episodes,
            seed: 0,
            batch: 4,
            ddim: None,
            dlp: None,
            json: true,
        };
        let seen = crate::heldout::policy_loss_of(&loss_args(&data, None)).expect("on its data");
        assert_eq!((seen.in_training_data, seen.policy_step), (Some(3), Some(4)));
        let held = crate::heldout::policy_loss_of(&loss_args(&other, Some(1..3))).expect("held");
        assert_eq!((held.in_training_data, held.episodes.clone()), (Some(0), 1..3));
        assert!(held.measures.windows > 0 && held.measures.windows < seen.measures.windows);
        assert!(held.measures.loss.is_finite() && held.measures.sampled_a0_l1.is_finite());
        let ddim_args =
            crate::heldout::PolicyLossArgs { ddim: Some(2), ..loss_args(&other, Some(1..3)) };
        let ddim = crate::heldout::policy_loss_of(&ddim_args).expect("held, DDIM");
        assert_eq!((held.sampler, ddim.sampler), (Sampler::Ddpm, Sampler::Ddim(2)));
        assert_eq!(ddim.measures.loss, held.measures.loss, "the sampler moves only the plans");
        assert_ne!(ddim.measures.sampled_a0_l1, held.measures.sampled_a0_l1);
        assert_eq!(log(&a).len(), 4);
        assert!(a.join("loss.png").exists() && a.join("policy.json").exists());
        let args = EvalArgs {
            policy: a.clone(),
            env: crate::collect::EnvArgs {
                env: crate::collect::EnvName::PushCube,
                objects: 1,
                num_colors: None,
                rand_color: false,
                episode_len: Some(3),
            },
            episodes: 2,
            seed: 0,
            batch: 2,
            ddim: Some(2),
            samples: 1,
            json: true,
            dlp: None,
            out: Some(tmp.path().join("eval")),
            gifs: 1,
        };
        let r = eval_policy(&args).expect("eval");
        assert_eq!((r.input.as_str(), r.per_episode.len()), ("gt", 2));
        assert_eq!(r.policy_step, Some(4), "the report names the evaluated checkpoint");
        assert_eq!(r.env_differences, ["episode_len: 6 → 3"], "collected with 6 steps");
        assert!(tmp.path().join("eval").join(EVAL_JSON).exists());
        assert_eq!(r.gifs, ["episode0.gif"]);
        assert!(tmp.path().join("eval/episode0.gif").exists());
        // Another horizon: windows, network and diffusion of that length, and the policy acts
        // with it; a horizon below 2 (no room for the state and the goal) is refused.
        let h3 = tmp.path().join("h3");
        train(TrainArgs { horizon: Some(3), ..train_args(&data, &h3, 2) }).expect("horizon 3");
        let spec = PolicySpec::load(&h3).expect("spec");
        assert_eq!((spec.net.horizon, spec.diffusion.horizon), (3, 3));
        let out = Some(tmp.path().join("eval-h3"));
        let r = eval_policy(&EvalArgs { policy: h3.clone(), out, samples: 3, ..eval_args_for(1) });
        let r = r.expect("eval at horizon 3, medoid of 3 plans");
        assert_eq!((r.per_episode.len(), r.samples), (eval_args_for(1).episodes, 3));
        let zero = EvalArgs { policy: h3.clone(), samples: 0, ..eval_args_for(1) };
        let e = eval_policy(&zero).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("--samples must be at least 1"), "{e}");
        let h1 = TrainArgs { horizon: Some(1), ..train_args(&data, &tmp.path().join("h1"), 2) };
        let e = train(h1).err().map(|e| format!("{e:#}")).unwrap_or_default();
        assert!(e.contains("(--horizon 1)") && e.contains("horizon must be ≥ 2, got 1"), "{e}");
        let e = train(TrainArgs { horizon: Some(4), ..train_args(&data, &h3, 3) }).err();
        assert!(e.map(|e| e.to_string()).unwrap_or_default().contains("holds a run of network"));
        // A policy for 1 cube refuses a 2-cube environment with a clear error.
        let bad = EvalArgs { policy: a, out: Some(tmp.path().join("bad")), ..eval_args_for(2) };
        let e = eval_policy(&bad).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("entity values"), "{e}");
    }

    fn eval_args_for(objects: usize) -> EvalArgs {
        EvalArgs {
            policy: PathBuf::new(),
            env: crate::collect::EnvArgs {
                env: crate::collect::EnvName::PushCube,
                objects,
                num_colors: None,
                rand_color: false,
                episode_len: Some(2),
            },
            episodes: 1,
            seed: 0,
            batch: 1,
            ddim: None,
            samples: 1,
            json: true,
            dlp: None,
            out: None,
            gifs: 0,
        }
    }

    /// The pixel path end to end at toy sizes: images → DLP (a few steps) → particles → policy
    /// (a few steps) → MPC from rendered, encoded observations, GIF and imagination strip; and
    /// the refusals (no particles, another DLP).
    #[test]
    fn pixel_path_collect_dlp_encode_train_eval() {
        ec_render::private_runtime_dir();
        let tmp = tempfile::tempdir().expect("tmp");
        let data = tmp.path().join("demos");
        let mut cfg = PushEnvConfig::new(Task::PushCube, 1);
        cfg.episode_len = 4;
        let mut r =
            crate::pixels::renderer(&["front".into(), "side".into()], 64).expect("renderer");
        rollout::collect_dataset(
            &cfg,
            PolicyKind::Expert,
            rollout::ExpertSetup::PLAIN,
            4,
            0,
            4,
            &data,
            Existing::Refuse,
            Some(&mut r),
            |_| {},
        )
        .expect("collect");
        drop(r);
        let dlp_dir = tmp.path().join("dlp");
        crate::dlp::train_dlp(crate::dlp::TrainDlpArgs {
            data: vec![data.clone()],
            preset: "cpu".into(),
            config: None,
            epochs: 1,
            batch: Some(4),
            max_minutes: None,
            warmup_steps: None,
            noisy_steps: None,
            fast_lr: None,
            fast_adam_eps: None,
            fast_modules: None,
            centre_weight: None,
            pull_weight: None,
            centroid_paste: false,
            symmetric_alpha: false,
            area_weight: None,
            out: dlp_dir.clone(),
            seed: 0,
            checkpoint_every: 100,
            log_every: 1,
            val_images: 4,
        })
        .expect("train-dlp");
        let model = dlp_dir.join("last");
        // Training on a dataset without particles says what to run.
        let mut args = train_args(&data, &tmp.path().join("p0"), 2);
        args.input = Input::Dlp;
        args.dlp = Some(model.clone());
        let e = train(args).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("cargo xtask encode"), "{e}");
        crate::dlp::encode(crate::dlp::EncodeArgs {
            dlp: model.clone(),
            data: data.clone(),
            out: data.clone(),
            batch: 16,
        })
        .expect("encode");
        let pol = tmp.path().join("policy");
        let mut args = train_args(&data, &pol, 2);
        (args.input, args.preset, args.dlp) = (Input::Dlp, NetPreset::Tiny, Some(model.clone()));
        train(args).expect("train dlp");
        let spec = PolicySpec::load(&pol).expect("spec");
        assert_eq!(spec.fields.entities, "particles");
        assert_eq!(spec.net.views, 2);
        let src = crate::pixels::DlpSource::load(&pol).expect("dlp.json").expect("recorded");
        assert_eq!(src.hash, crate::pixels::model_hash(&model).expect("hash"));
        let mut ev = eval_args_for(1);
        (ev.policy, ev.episodes, ev.batch, ev.gifs, ev.ddim) = (pol.clone(), 2, 2, 1, Some(2));
        ev.env.episode_len = Some(6);
        ev.out = Some(tmp.path().join("eval"));
        let r = eval_policy(&ev).expect("eval");
        assert_eq!((r.input.as_str(), r.per_episode.len()), ("dlp", 2));
        let out = tmp.path().join("eval");
        assert!(out.join(EVAL_JSON).exists() && out.join("episode0.gif").exists());
        assert_eq!(r.imagination.as_deref(), Some("imagination.png"));
        assert!(out.join("imagination.png").exists());
        // Top-K: the policy models 5 particles per view and selects them itself when it acts.
        let pol_k = tmp.path().join("policy-top5");
        let mut args = train_args(&data, &pol_k, 2);
        (args.input, args.preset, args.dlp) = (Input::Dlp, NetPreset::Tiny, Some(model.clone()));
        args.topk = Some(5);
        train(args).expect("train dlp top-5");
        let spec = PolicySpec::load(&pol_k).expect("spec");
        assert_eq!(spec.fields.topk.map(|t| (t.particles, t.keep)), Some((24, 5)));
        assert_eq!((spec.net.entities_per_view, spec.diffusion.entity_dim), (5, 2 * 5 * 10));
        let mut ev_k = eval_args_for(1);
        (ev_k.policy, ev_k.episodes, ev_k.batch, ev_k.gifs, ev_k.ddim) = (pol_k, 2, 2, 1, Some(2));
        ev_k.env.episode_len = Some(3);
        ev_k.out = Some(tmp.path().join("eval-top5"));
        let r = eval_policy(&ev_k).expect("eval top-5");
        assert_eq!(r.imagination.as_deref(), Some("imagination.png"));
        let mut args = train_args(&data, &tmp.path().join("p-top0"), 2);
        (args.input, args.dlp, args.topk) = (Input::Dlp, Some(model.clone()), Some(0));
        let e = train(args).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("--topk 0"), "{e}");
        // First K: the leading 5 particles of each view, whatever their transparency.
        let pol_f = tmp.path().join("policy-first5");
        let mut args = train_args(&data, &pol_f, 2);
        (args.input, args.preset, args.dlp) = (Input::Dlp, NetPreset::Tiny, Some(model.clone()));
        args.first = Some(5);
        train(args).expect("train dlp first-5");
        let spec = PolicySpec::load(&pol_f).expect("spec");
        assert_eq!(spec.fields.topk.map(|t| (t.keep, t.key)), Some((5, None)));
        assert_eq!(spec.net.entities_per_view, 5);
        let mut args = train_args(&data, &tmp.path().join("p-first25"), 2);
        (args.input, args.dlp, args.first) = (Input::Dlp, Some(model.clone()), Some(25));
        let e = train(args).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("--first 25"), "{e}");
        // Another DLP (same config, other weights) is refused.
        let (cfg2, _, _) = ec_dlp::train::load_model(&model, &Device::Cpu).expect("load");
        let (vm2, _m2) = ec_dlp::train::new_model(&cfg2, 7, &Device::Cpu).expect("model");
        let other = tmp.path().join("other-dlp");
        ec_dlp::train::save_model(&other, &cfg2, &vm2).expect("save");
        ev.dlp = Some(other);
        let e = eval_policy(&ev).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("is not the one the policy"), "{e}");
    }
}
