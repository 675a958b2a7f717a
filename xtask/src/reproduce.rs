//! `reproduce`: the whole pipeline on a preset, from nothing to the paper's table.
//!
//! Stages: random-policy images → DLP training → expert demonstrations → particle encoding →
//! policy training (EC-Diffuser on DLP particles and on ground-truth state) → evaluation →
//! report. Every stage writes into its own directory of the run, named
//! `<kind>-<label>-<hash>` after a hash of its configuration (which includes the hashes of the
//! stages it reads), and is complete once its `stage.json` exists. A rerun skips complete
//! stages; a killed run continues: the training stages resume from their checkpoints (exactly),
//! the others are redone from scratch (their directory is cleared first). Nothing is faked: a
//! stage that fails stops the run with its error.

use crate::collect::{EnvArgs, EnvName};
use crate::policy::{EvalArgs, EvalReport, NetPreset, TrainArgs};
use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use ec_data::atomic::write_atomic;
use ec_data::metrics::{MeanStd, MetricsSummary};
use ec_sim_push::rollout::{self, Existing, ExpertSetup, PolicyKind};
use ec_sim_push::{PushEnvConfig, Task};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The paper's numbers (`/work/shared/docs/paper-results.json`, copied so a clean clone has it).
const PAPER_RESULTS: &str = include_str!("paper-results.json");
/// Marks a finished stage: its configuration, result and wall time.
const STAGE_FILE: &str = "stage.json";
/// The wall time a resumable stage has spent over its invocations so far, rewritten every
/// [`CLOCK_EVERY`] while it runs.
const CLOCK_FILE: &str = "stage-clock.json";
const CLOCK_FORMAT: &str = "ec-reproduce-stage-clock";
const CLOCK_VERSION: u32 = 1;
const CLOCK_EVERY: std::time::Duration = std::time::Duration::from_secs(30);
const REPORT_FILE: &str = "REPORT.md";
const RESULTS_FILE: &str = "results.json";

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, Serialize, Deserialize)]
pub enum Preset {
    /// The whole pipeline at toy sizes, minutes on 2 cores (CI): plumbing, not quality.
    Smoke,
    /// PushCube 1 and 2 cubes from pixels with the settings measured to work on a 2-core CPU
    /// (default; several hours there, resumable: `--dry-run` estimates them; on the AVX-512
    /// host the 1-cube half, with its fine-tune on all particles, took 5.6 h:
    /// docs/ARCHITECTURE.md, "Presets").
    Quick,
    /// The paper's PushCube and PushT tables (1/2/3 objects) at CPU scale (overnight).
    Cpu,
    /// The paper's hyper-parameters: 128 px, 2000 demos, the paper models (large machines).
    Paper,
}

/// The methods of the table.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// EC-Diffuser on DLP particles of two rendered views (the paper's main method).
    Dlp,
    /// EC-Diffuser on ground-truth entity states (the paper's "ground-truth state" input).
    Gt,
}

impl Method {
    fn name(self) -> &'static str {
        match self {
            Method::Dlp => "EC-Diffuser (DLP, pixels)",
            Method::Gt => "EC-Diffuser (ground-truth state)",
        }
    }
    fn key(self) -> &'static str {
        match self {
            Method::Dlp => "dlp",
            Method::Gt => "gt",
        }
    }
}

#[derive(Args, Debug)]
pub struct ReproduceArgs {
    #[arg(long, value_enum, default_value = "quick")]
    pub preset: Preset,
    /// Run directory (default data/reproduce-<preset>).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the stage plan with estimated times and exit.
    #[arg(long)]
    pub dry_run: bool,
    /// Environments (default: the preset's).
    #[arg(long, value_enum, value_delimiter = ',', num_args = 1..)]
    pub envs: Option<Vec<EnvName>>,
    /// Methods (default: the preset's).
    #[arg(long, value_enum, value_delimiter = ',', num_args = 1..)]
    pub methods: Option<Vec<Method>>,
    /// Object counts (default: the preset's).
    #[arg(long, value_delimiter = ',', num_args = 1..)]
    pub objects: Option<Vec<usize>>,
    /// Training seeds per cell (mean ± std over them).
    #[arg(long)]
    pub seeds: Option<usize>,
}

/// A size that depends on the object count: entry n − 1, the last entry for more objects.
#[derive(Debug, Clone, Serialize)]
struct PerCount(&'static [usize]);

impl PerCount {
    fn at(&self, n: usize) -> usize {
        self.0[n.saturating_sub(1).min(self.0.len() - 1)]
    }
}

/// Every size of a run.
#[derive(Debug, Clone, Serialize)]
struct Sizes {
    tasks: Vec<Task>,
    objects: Vec<usize>,
    methods: Vec<Method>,
    seeds: usize,
    /// Episode length override (toy runs); `None`: the paper's per object count.
    episode_len: Option<usize>,
    image_res: usize,
    /// Object counts of the random-policy images the DLP learns from (`None`: the evaluated
    /// ones), and their episode length (`None`: as the demonstrations').
    random_objects: Option<Vec<usize>>,
    random_episode_len: Option<usize>,
    random_episodes: usize,
    dlp_preset: &'static str,
    dlp_epochs: usize,
    dlp_batch: Option<usize>,
    /// `train-dlp --warmup-steps W --noisy-steps N` (`None`: the original's epoch schedule).
    dlp_schedule: Option<(usize, usize)>,
    demos: PerCount,
    net: NetPreset,
    train_steps: PerCount,
    /// Policy micro-batch (`None`: the original's 32); two of them make an optimiser step.
    train_batch: Option<usize>,
    /// `train --grow-batch-from S`: twice the windows per optimiser step from step S on.
    train_grow: Option<usize>,
    /// `train --first K`: the DLP policy keeps each view's first K particles (`None`: all).
    first: Option<PerCount>,
    /// Steps of a second policy stage that goes on from the first-K policy on all particles
    /// (`train --init-from`, four micro-batches per step from the start; the network has no
    /// per-particle parameters); 0 or `None`: none. Only DLP policies with `first`.
    finetune_all: Option<PerCount>,
    /// Policy learning rate (`None`: the original's 8e-5) and `--idle-tail` (`None`: every
    /// window). The CPU presets use 6e-4 and 3: on ground-truth PushCube (1 cube) that leaves
    /// the loss plateau at ~11k steps instead of ~14k and reaches 1.00 / 0.98 success at 24k
    /// steps (docs/ARCHITECTURE.md, "How fast the method learns").
    train_lr: Option<f64>,
    idle_tail: Option<usize>,
    /// `train --horizon H` by object count (`None`: the original's 5 for every count).
    horizon: Option<PerCount>,
    eval_episodes: usize,
    eval_batch: usize,
    ddim: Option<usize>,
    gifs: usize,
}

fn sizes(p: Preset) -> Sizes {
    match p {
        Preset::Smoke => Sizes {
            tasks: vec![Task::PushCube, Task::PushT],
            objects: vec![1],
            methods: vec![Method::Dlp, Method::Gt],
            seeds: 1,
            episode_len: Some(8),
            image_res: 64,
            random_objects: None,
            random_episode_len: None,
            random_episodes: 6,
            dlp_preset: "cpu",
            dlp_epochs: 1,
            dlp_batch: Some(8),
            dlp_schedule: None,
            demos: PerCount(&[6]),
            net: NetPreset::Tiny,
            train_steps: PerCount(&[20]),
            train_batch: None,
            train_grow: Some(10),
            first: Some(PerCount(&[12])),
            finetune_all: Some(PerCount(&[4])),
            train_lr: None,
            idle_tail: None,
            horizon: None,
            eval_episodes: 4,
            eval_batch: 4,
            ddim: Some(2),
            gifs: 1,
        },
        // The settings measured to work on this 2-core machine (docs/ARCHITECTURE.md, "From
        // pixels"): the DLP of `runs/dlp-app3` (random images of 3–6 cubes, with a 500 +
        // 1,500-step schedule; 3 epochs since December 22, half the 110 min that 6 took on the
        // AVX2 host the presets were sized on, 82 min on a 2.0 GHz AVX2 host; validation PSNR
        // after epochs 0–5 on the AVX-512 host 17.8 / 23.4 / 25.9 / 26.0 / 26.9 / 25.5 dB), 2,000
        // demonstrations, and a cpu-net policy on each view's first 12 / 16 particles with
        // micro-batch 16, lr 6e-4 and idle tail 3, twice the windows per step from step 6,000,
        // 28,000 steps (on 1-cube ground truth: 0.979 / 0.958;
        // at 20,000 steps only 0.906 / 0.875, and from pixels 0.82–0.84 with growth from 12,000).
        // 1 cube from pixels on 500 demonstrations gave 0.865 / 0.823 at 26,000 steps, on 2,000
        // 0.927 / 0.833 ("Thirteenth session"), so both counts get 2,000. That 1-cube policy
        // gave 0.823 / 0.833 here, 0.833 / 0.802 after 4,000 more steps, and 0.875 / 0.917 after
        // 4,000 steps on all 24 particles from it instead (0.885 / 0.927 at 5,500; ground truth
        // on the same demonstrations: 1.000 / 1.000), so each policy goes on for 8,000 steps on
        // all particles ("Seventeenth session"). Since December 22 (twenty-first session) 1 cube
        // trains at horizon 3 (1-cube ground truth at H = 3: 0.958 / 0.927 at 12,000 steps, at
        // H = 5 0.635 at 16,000; from pixels the first-action error falls as fast per step,
        // at 0.6 of the step's cost), for 10,000 + 4,000 steps; 2 cubes keep H = 5 (at H = 3
        // ground truth gave 0.698 / 0.708 at 30,000 steps against 0.865; "Twentieth session").
        // From pixels that 1-cube policy gave 0.323 at 10,000 steps (seed 0; 0.094 at 5,000),
        // so since the twenty-second session it trains 20,000 steps and then 8,000 on all 24
        // particles (the steps that took the 28,000-step H = 5 policy to 0.938 / 0.917), and
        // the 2-cube policy trains 8,000 steps with no second stage: the preset is held to the
        // 1-cube bar only, and the old 2-cube recipe (28,000 + 8,000 steps) was estimated at
        // 15.4 h on a 2.0 GHz AVX2 host, so the run could not finish. 8,000 steps are expected
        // to give little on 2 cubes (2-cube ground truth gave 0.052 at 10,000 steps and 0.177 at
        // 15,000; "More demonstrations and lr 6e-4"); the 2-cube pixel bar is a `train` run of
        // the old recipe of its own. Since the twenty-third session the 2-cube policy trains
        // 4,000 steps on 1,000 demonstrations (8,000 on 2,000 were estimated at 2.8 h with their
        // particles here, more than a session's time after the 1-cube stages): the 2-cube row of
        // the quick report checks the pipeline, not quality. Since the twenty-eighth session the
        // DLP trains 10 epochs (55.9 min on the AMD EPYC host, 2.8 h at the Intel host's rate):
        // on the held-out images 27.95 dB and 76.5 % of visible cubes within 2 px, against
        // 25.92 dB and 56.5 % after 3 ("Twenty-seventh session"), for policies that see the
        // cubes where they are.
        Preset::Quick => Sizes {
            tasks: vec![Task::PushCube],
            objects: vec![1, 2],
            methods: vec![Method::Dlp],
            seeds: 1,
            episode_len: None,
            image_res: 64,
            random_objects: Some(vec![3, 4, 5, 6]),
            random_episode_len: Some(30),
            random_episodes: 100,
            dlp_preset: "cpu",
            dlp_epochs: 10,
            dlp_batch: None,
            dlp_schedule: Some((500, 1500)),
            demos: PerCount(&[2000, 1000]),
            net: NetPreset::Cpu,
            train_steps: PerCount(&[20_000, 4_000]),
            train_batch: Some(16),
            train_grow: Some(6_000),
            first: Some(PerCount(&[12, 16])),
            finetune_all: Some(PerCount(&[8_000, 0])),
            train_lr: Some(6e-4),
            idle_tail: Some(3),
            horizon: Some(PerCount(&[3, 5])),
            eval_episodes: 96,
            eval_batch: 16,
            ddim: None,
            gifs: 2,
        },
        Preset::Cpu => Sizes {
            tasks: vec![Task::PushCube, Task::PushT],
            objects: vec![1, 2, 3],
            methods: vec![Method::Dlp, Method::Gt],
            seeds: 3,
            episode_len: None,
            image_res: 64,
            random_objects: None,
            random_episode_len: None,
            random_episodes: 300,
            dlp_preset: "cpu",
            dlp_epochs: 10,
            dlp_batch: None,
            dlp_schedule: None,
            demos: PerCount(&[1000]),
            net: NetPreset::Cpu,
            train_steps: PerCount(&[30_000]),
            train_batch: None,
            train_grow: None,
            first: None,
            finetune_all: None,
            train_lr: Some(6e-4),
            idle_tail: Some(3),
            horizon: None,
            eval_episodes: 96,
            eval_batch: 16,
            ddim: None,
            gifs: 2,
        },
        Preset::Paper => Sizes {
            tasks: vec![Task::PushCube, Task::PushT],
            objects: vec![1, 2, 3],
            methods: vec![Method::Dlp, Method::Gt],
            seeds: 5,
            episode_len: None,
            image_res: 128,
            random_objects: None,
            random_episode_len: None,
            random_episodes: 1000,
            dlp_preset: "paper",
            dlp_epochs: 60,
            dlp_batch: None,
            dlp_schedule: None,
            demos: PerCount(&[2000]),
            net: NetPreset::Paper,
            train_steps: PerCount(&[500_000]),
            train_batch: None,
            train_grow: None,
            first: None,
            finetune_all: None,
            train_lr: None,
            idle_tail: None,
            horizon: None,
            eval_episodes: 96,
            eval_batch: 16,
            ddim: None,
            gifs: 2,
        },
    }
}

/// Seconds per unit of work on this 2-core machine (AVX2 host, December 2026); estimates only,
/// for the plan and the progress display.
mod rate {
    /// Environment step with rendering of two 64 px views (collection: 2,000 two-cube
    /// episodes of 50 steps in 171 s).
    pub const COLLECT_STEP_IMAGES: f64 = 0.0017;
    pub const COLLECT_STEP: f64 = 0.001;
    /// One DLP training image (cpu preset, 64 px: 6 epochs of 22,320 images in 110 min); the
    /// paper preset is ~8× dearer.
    pub const DLP_IMAGE: f64 = 0.05;
    /// One DLP encoding of an image (cpu preset: 155 images/s).
    pub const ENCODE_IMAGE: f64 = 0.0065;
    /// One token of one training window (an optimiser step is two micro-batches), cpu net:
    /// 0.22 s per step of 2 × 16 windows of 125 tokens, the two micro-batches side by side
    /// (0.42 s one after the other). Tiny and paper scaled from earlier measurements, made
    /// before the micro-batches ran side by side.
    pub const TRAIN_TOKEN_WINDOW_CPU: f64 = 5.5e-5;
    pub const TRAIN_TOKEN_WINDOW_TINY: f64 = 1.6e-5;
    pub const TRAIN_TOKEN_WINDOW_PAPER: f64 = 6.5e-4;
    /// One MPC environment step per sampler step per token (batch 16).
    pub const EVAL_STEP_TOKEN: f64 = 0.0002;
}

/// One stage of the plan.
#[derive(Debug, Clone)]
struct Stage {
    kind: &'static str,
    label: String,
    /// Everything its output depends on (including the hashes of the stages it reads).
    config: Value,
    /// Training stages resume from their checkpoints; the others restart from an empty
    /// directory.
    resumable: bool,
    est_secs: f64,
    job: Job,
}

#[derive(Debug, Clone)]
enum Job {
    RandomImages {
        cfg: PushEnvConfig,
        episodes: usize,
        res: usize,
    },
    Dlp {
        images: Vec<usize>,
    },
    Demos {
        cfg: PushEnvConfig,
        episodes: usize,
        res: Option<usize>,
    },
    Encode {
        demos: usize,
        dlp: usize,
    },
    Train {
        data: usize,
        dlp: Option<usize>,
        method: Method,
        /// `train --seed`.
        train_seed: u64,
        steps: usize,
        /// `train --grow-batch-from`: four micro-batches per step from this step on.
        grow: Option<usize>,
        first: Option<usize>,
        /// `train --horizon` (`None`: the original's 5).
        horizon: Option<usize>,
        /// The policy stage whose weights this one starts from (`train --init-from`).
        init_from: Option<usize>,
    },
    Eval {
        policy: usize,
        /// The DLP stage whose model renders-and-encodes the observations (`--input dlp`).
        dlp: Option<usize>,
        cfg: PushEnvConfig,
        method: Method,
        seed: usize,
    },
}

impl Stage {
    fn hash(&self) -> String {
        let h = xxhash_rust::xxh3::xxh3_64(self.config.to_string().as_bytes());
        format!("{:08x}", h >> 32)
    }
    fn dir(&self, out: &Path) -> PathBuf {
        out.join(format!("{}-{}-{}", self.kind, self.label, self.hash()))
    }
}

fn env_label(cfg: &PushEnvConfig) -> String {
    format!("{}-{}", cfg.task.name(), cfg.num_objects)
}

fn env_cfg(task: Task, n: usize, s: &Sizes) -> PushEnvConfig {
    let mut c = PushEnvConfig::new(task, n);
    if let Some(l) = s.episode_len {
        c.episode_len = l;
    }
    c
}

/// Tokens of one denoiser window: at each of the H horizon steps (the original's 5 unless the
/// preset sets one), an action token and every entity.
fn tokens(method: Method, cfg: &PushEnvConfig, s: &Sizes) -> f64 {
    let per_step = match method {
        // Two views of the DLP preset's M particles, or of the first K of them.
        Method::Dlp => {
            let m = ec_dlp::Config::preset(s.dlp_preset).map_or(24, |c| c.n_kp_enc);
            2 * s.first.as_ref().map_or(m, |f| f.at(cfg.num_objects).min(m))
        }
        Method::Gt => cfg.num_objects + 1,
    };
    (horizon(cfg.num_objects, s).unwrap_or(crate::policy::HORIZON) * (1 + per_step)) as f64
}

/// The preset's `train --horizon` for N objects (`None`: the original's 5).
fn horizon(n: usize, s: &Sizes) -> Option<usize> {
    s.horizon.as_ref().map(|h| h.at(n))
}

/// A policy stage's config with `"horizon": H` when the preset sets one; without it the key is
/// absent, so the hashes of the stages of presets without a horizon stay what they were.
fn with_horizon(mut config: Value, horizon: Option<usize>) -> Value {
    if let (Some(h), Some(obj)) = (horizon, config.as_object_mut()) {
        obj.insert("horizon".into(), json!(h));
    }
    config
}

fn build_plan(s: &Sizes) -> Vec<Stage> {
    let mut st: Vec<Stage> = Vec::new();
    let hash_of = |st: &Vec<Stage>, i: usize| st[i].hash();
    let dlp_on = s.methods.contains(&Method::Dlp);
    for &task in &s.tasks {
        let cfgs: Vec<PushEnvConfig> = s.objects.iter().map(|&n| env_cfg(task, n, s)).collect();
        // DLP: one model per task, on random-policy images of every object count (or of the
        // preset's).
        let dlp = if dlp_on {
            let random_cfgs: Vec<PushEnvConfig> = match &s.random_objects {
                Some(ns) => ns.iter().map(|&n| env_cfg(task, n, s)).collect(),
                None => cfgs.clone(),
            };
            let mut imgs = Vec::new();
            let mut n_img = 0;
            for mut c in random_cfgs {
                if let Some(l) = s.random_episode_len {
                    c.episode_len = l;
                }
                n_img += s.random_episodes * (c.episode_len + 1) * 2;
                let steps = (s.random_episodes * c.episode_len) as f64;
                st.push(Stage {
                    kind: "images",
                    label: env_label(&c),
                    config: json!({"env": c, "policy": "random", "episodes": s.random_episodes, "res": s.image_res, "base_seed": 0}),
                    resumable: false,
                    est_secs: steps * rate::COLLECT_STEP_IMAGES,
                    job: Job::RandomImages { cfg: c, episodes: s.random_episodes, res: s.image_res },
                });
                imgs.push(st.len() - 1);
            }
            let cost = if s.dlp_preset == "paper" { 8.0 } else { 1.0 };
            st.push(Stage {
                kind: "dlp",
                label: task.name().into(),
                config: json!({"images": imgs.iter().map(|&i| hash_of(&st, i)).collect::<Vec<_>>(), "preset": s.dlp_preset, "dlp_config": ec_dlp::Config::preset(s.dlp_preset).ok(), "epochs": s.dlp_epochs, "batch": s.dlp_batch, "schedule": s.dlp_schedule, "seed": 0}),
                resumable: true,
                est_secs: (n_img * s.dlp_epochs) as f64 * 0.9 * rate::DLP_IMAGE * cost,
                job: Job::Dlp { images: imgs },
            });
            Some(st.len() - 1)
        } else {
            None
        };
        for c in &cfgs {
            let n = c.num_objects;
            let res = dlp.map(|_| s.image_res);
            let demos_n = s.demos.at(n);
            let steps = (demos_n * c.episode_len) as f64;
            st.push(Stage {
                kind: "demos",
                label: env_label(c),
                config: json!({"env": c, "policy": "expert", "episodes": demos_n, "res": res, "base_seed": 0}),
                resumable: false,
                est_secs: steps
                    * if res.is_some() { rate::COLLECT_STEP_IMAGES } else { rate::COLLECT_STEP },
                job: Job::Demos { cfg: c.clone(), episodes: demos_n, res },
            });
            let demos = st.len() - 1;
            let encoded = dlp.map(|d| {
                st.push(Stage {
                    kind: "particles",
                    label: env_label(c),
                    config: json!({"demos": hash_of(&st, demos), "dlp": hash_of(&st, d)}),
                    resumable: false,
                    est_secs: (demos_n * (c.episode_len + 1) * 2) as f64 * rate::ENCODE_IMAGE,
                    job: Job::Encode { demos, dlp: d },
                });
                st.len() - 1
            });
            for &method in &s.methods {
                let data = match method {
                    Method::Dlp => encoded.unwrap_or(demos),
                    Method::Gt => demos,
                };
                let tok = tokens(method, c, s);
                let per_tok = match s.net {
                    NetPreset::Tiny => rate::TRAIN_TOKEN_WINDOW_TINY,
                    NetPreset::Cpu => rate::TRAIN_TOKEN_WINDOW_CPU,
                    NetPreset::Paper | NetPreset::PaperLarge => rate::TRAIN_TOKEN_WINDOW_PAPER,
                };
                let steps = s.train_steps.at(n);
                // A training shorter than the growth step never grows (`train` refuses a
                // `--grow-batch-from` at or past `--steps`).
                let grow = s.train_grow.filter(|&g| g < steps);
                let batch = s.train_batch.unwrap_or(32);
                let windows = micro_batches(steps as f64, steps, grow) * batch as f64;
                let finetune = match (method, s.finetune_all.as_ref().map(|f| f.at(n))) {
                    (Method::Dlp, Some(f)) if f > 0 && s.first.is_some() => Some(f),
                    _ => None,
                };
                let first = match method {
                    Method::Dlp => s.first.as_ref().map(|f| f.at(n)),
                    Method::Gt => None,
                };
                let horizon = horizon(n, s);
                for seed in 0..s.seeds {
                    st.push(Stage {
                        kind: "policy",
                        label: format!("{}-{}-seed{seed}", method.key(), env_label(c)),
                        config: with_horizon(json!({"data": hash_of(&st, data), "dlp": (method == Method::Dlp).then(|| dlp.map(|d| hash_of(&st, d))), "method": method, "net": format!("{:?}", s.net), "defaults": crate::policy::train_defaults(s.net), "steps": steps, "batch": s.train_batch, "grow": grow, "first": first, "lr": s.train_lr, "idle_tail": s.idle_tail, "seed": 42 + seed}), horizon),
                        resumable: true,
                        est_secs: windows * tok * per_tok,
                        job: Job::Train {
                            data,
                            dlp: if method == Method::Dlp { dlp } else { None },
                            method,
                            train_seed: 42 + seed as u64,
                            steps,
                            grow,
                            first,
                            horizon,
                            init_from: None,
                        },
                    });
                    let mut policy = st.len() - 1;
                    if let Some(ft) = finetune {
                        // Seconds per window on all particles.
                        let per_window_all =
                            tokens(method, c, &Sizes { first: None, ..s.clone() }) * per_tok;
                        // The seed after the first stage's: another stream of batches.
                        let train_seed = 43 + seed as u64;
                        st.push(Stage {
                            kind: "policy",
                            label: format!("{}-{}-seed{seed}-all", method.key(), env_label(c)),
                            config: with_horizon(json!({"from": hash_of(&st, policy), "data": hash_of(&st, data), "dlp": dlp.map(|d| hash_of(&st, d)), "steps": ft, "batch": s.train_batch, "grow": 0, "lr": s.train_lr, "idle_tail": s.idle_tail, "seed": train_seed}), horizon),
                            resumable: true,
                            est_secs: micro_batches(ft as f64, ft, Some(0))
                                * batch as f64
                                * per_window_all,
                            job: Job::Train {
                                data,
                                dlp,
                                method,
                                train_seed,
                                steps: ft,
                                grow: Some(0),
                                first: None,
                                horizon,
                                init_from: Some(policy),
                            },
                        });
                        policy = st.len() - 1;
                    }
                    let sampler_steps = s.ddim.unwrap_or(5) as f64;
                    let render = if method == Method::Dlp { 2.0 } else { 1.0 };
                    st.push(Stage {
                        kind: "eval",
                        label: format!("{}-{}-seed{seed}", method.key(), env_label(c)),
                        config: json!({"policy": hash_of(&st, policy), "env": c, "episodes": s.eval_episodes, "batch": s.eval_batch, "ddim": s.ddim, "seed": seed, "gifs": s.gifs}),
                        resumable: false,
                        est_secs: (s.eval_episodes * c.episode_len) as f64
                            * (sampler_steps * tok * rate::EVAL_STEP_TOKEN
                                + render * rate::COLLECT_STEP_IMAGES),
                        job: Job::Eval {
                            policy,
                            dlp: if method == Method::Dlp { dlp } else { None },
                            cfg: c.clone(),
                            method,
                            seed,
                        },
                    });
                }
            }
        }
    }
    st
}

fn fmt_secs(s: f64) -> String {
    if s < 0.5 {
        "0 s".into()
    } else if s < 90.0 {
        format!("{s:.0} s")
    } else if s < 5400.0 {
        format!("{:.1} min", s / 60.0)
    } else {
        format!("{:.1} h", s / 3600.0)
    }
}

/// What a finished stage left in its `stage.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct StageRecord {
    kind: String,
    label: String,
    config: Value,
    /// Wall time of the invocation that finished the stage (a resumed training stage counts
    /// only its last invocation).
    seconds: f64,
    resumed: bool,
    result: Value,
    /// Wall time over every invocation of a resumable stage (see [`StageClock`]); `None` in
    /// records written before it was kept, which count `seconds`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    total_seconds: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    invocations: Option<u32>,
}

impl StageRecord {
    /// The record of `st` finished by an invocation of `seconds` after `before`.
    fn finished(
        st: &Stage,
        seconds: f64,
        resumed: bool,
        result: Value,
        before: &StageClock,
    ) -> Self {
        StageRecord {
            kind: st.kind.into(),
            label: st.label.clone(),
            config: st.config.clone(),
            seconds,
            resumed,
            result,
            total_seconds: Some(before.seconds + seconds),
            invocations: Some(before.invocations + 1),
        }
    }

    /// The stage's wall time over all its invocations.
    fn spent(&self) -> f64 {
        self.total_seconds.unwrap_or(self.seconds)
    }
}

/// The wall time a resumable stage spent in its earlier invocations, so that one spread over
/// several sittings reports all of it. Work lost to a kill (steps after the last checkpoint)
/// is counted: it was spent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct StageClock {
    format: String,
    version: u32,
    seconds: f64,
    invocations: u32,
}

impl StageClock {
    fn new(seconds: f64, invocations: u32) -> Self {
        StageClock { format: CLOCK_FORMAT.into(), version: CLOCK_VERSION, seconds, invocations }
    }

    /// The clock of `dir`, validated; `None` if there is none.
    fn load(dir: &Path) -> Result<Option<Self>> {
        let path = dir.join(CLOCK_FILE);
        let Some(b) = read_if_present(&path)? else { return Ok(None) };
        let c: StageClock = serde_json::from_slice(&b)
            .with_context(|| format!("{}: not a stage clock", path.display()))?;
        if c.format != CLOCK_FORMAT || c.version != CLOCK_VERSION {
            bail!(
                "{}: format {:?} version {}, expected {CLOCK_FORMAT:?} version {CLOCK_VERSION}",
                path.display(),
                c.format,
                c.version
            );
        }
        if !(c.seconds.is_finite() && c.seconds >= 0.0) {
            bail!("{}: seconds {} is not a duration", path.display(), c.seconds);
        }
        Ok(Some(c))
    }

    /// The time a stage about to run in `dir` spent before. Without a clock (a new stage, or
    /// one begun before clocks were kept), a policy training counts what its log kept (see
    /// [`logged_processes`]). The clock is bookkeeping, so a bad one is a warning, not a reason
    /// to stop a run hours in: the count then restarts from the log.
    fn before(dir: &Path, job: &Job) -> Self {
        match StageClock::load(dir) {
            Ok(Some(c)) => return c,
            Ok(None) => {}
            Err(e) => eprintln!("warning: {e:#}; the stage's earlier time is counted afresh"),
        }
        match job {
            Job::Train { .. } => {
                let (secs, runs) = logged_processes(dir);
                StageClock::new(secs, runs)
            }
            _ => StageClock::new(0.0, 0),
        }
    }

    fn save(&self, dir: &Path) -> Result<()> {
        let path = dir.join(CLOCK_FILE);
        write_atomic(&path, &serde_json::to_vec_pretty(self)?)
            .with_context(|| format!("writing {}", path.display()))
    }
}

/// Keeps `dir`'s [`StageClock`] up to date while a stage runs: `before` plus the time since
/// it started, rewritten every `every` by a thread that stops when this is dropped.
struct Ticking {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Ticking {
    fn start(dir: &Path, before: StageClock, t0: Instant, every: std::time::Duration) -> Self {
        use std::sync::atomic::{AtomicBool, Ordering};
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        let (flag, dir) = (stop.clone(), dir.to_path_buf());
        let thread = std::thread::spawn(move || {
            let mut last = Instant::now();
            while !flag.load(Ordering::Relaxed) {
                std::thread::sleep(every.min(std::time::Duration::from_millis(200)));
                if last.elapsed() >= every {
                    last = Instant::now();
                    let now = StageClock::new(
                        before.seconds + t0.elapsed().as_secs_f64(),
                        before.invocations + 1,
                    );
                    if let Err(e) = now.save(&dir) {
                        eprintln!("warning: {:#} (the stage's time will be undercounted)", e);
                    }
                }
            }
        });
        Ticking { stop, thread: Some(thread) }
    }
}

impl Drop for Ticking {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn env_name(t: Task) -> EnvName {
    match t {
        Task::PushCube => EnvName::PushCube,
        Task::PushT => EnvName::PushT,
    }
}

fn bar(len: u64, what: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template(&format!("{what} [{{bar:30}}] {{pos}}/{{len}} ETA {{eta}}"))
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    pb
}

/// Hard-links a dataset's files into `dst` (shards are never modified in place; the copy of
/// `dataset.json` is rewritten there, so the source is untouched).
fn link_dataset(src: &Path, dst: &Path) -> Result<()> {
    let ds = ec_data::dataset::Dataset::open_unverified(src)
        .with_context(|| format!("opening {}", src.display()))?;
    for g in &ds.meta().groups {
        for sh in &g.shards {
            let (a, b) = (src.join(&sh.file), dst.join(&sh.file));
            if std::fs::hard_link(&a, &b).is_err() {
                std::fs::copy(&a, &b).with_context(|| format!("copying {}", a.display()))?;
            }
        }
    }
    std::fs::copy(src.join(ec_data::dataset::META_FILE), dst.join(ec_data::dataset::META_FILE))?;
    Ok(())
}

fn strs(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

/// The arguments of an xtask verb from its command line, so a stage runs exactly what the
/// printed command would (and options added to the verb later take their defaults).
fn verb_args<T: clap::Args + clap::FromArgMatches>(verb: &str, argv: &[String]) -> Result<T> {
    let cmd = T::augment_args(clap::Command::new("xtask").no_binary_name(true));
    let m = cmd.try_get_matches_from(argv).with_context(|| format!("arguments of {verb}"))?;
    Ok(T::from_arg_matches(&m)?)
}

fn command(verb: &str, argv: &[String]) -> String {
    format!("cargo xtask {verb} {}", argv.join(" "))
}

fn net_name(n: NetPreset) -> &'static str {
    match n {
        NetPreset::Cpu => "cpu",
        NetPreset::Paper => "paper",
        NetPreset::PaperLarge => "paper-large",
        NetPreset::Tiny => "tiny",
    }
}

/// Runs one stage's job in `dir`; returns its result for `stage.json`.
fn run_job(st: &Stage, dir: &Path, dirs: &[PathBuf], s: &Sizes) -> Result<Value> {
    let collect = |cfg: &PushEnvConfig, kind: PolicyKind, eps: usize, res: Option<usize>| {
        let mut r = match res {
            Some(res) => Some(crate::pixels::renderer(&["front".into(), "side".into()], res)?),
            None => None,
        };
        let pb = bar(eps as u64, &format!("{} {}", kind.name(), env_label(cfg)));
        let sum = rollout::collect_dataset(
            cfg,
            kind,
            ExpertSetup::PLAIN,
            eps,
            0,
            16,
            dir,
            Existing::Overwrite,
            r.as_mut().map(|r| r as &mut dyn ec_render::SceneRenderer),
            |n| pb.set_position(n as u64),
        )?;
        pb.finish_and_clear();
        let m = MetricsSummary::from_episodes(&sum.metrics).context("no episodes")?;
        anyhow::Ok(json!({"episodes": eps, "success": m.success, "summary": m}))
    };
    match &st.job {
        Job::RandomImages { cfg, episodes, res } => {
            collect(cfg, PolicyKind::Random, *episodes, Some(*res))
        }
        Job::Demos { cfg, episodes, res } => collect(cfg, PolicyKind::Expert, *episodes, *res),
        Job::Dlp { images } => {
            let mut argv = vec!["--data".to_string()];
            argv.extend(images.iter().map(|&i| dirs[i].display().to_string()));
            argv.extend(strs(&["--preset", s.dlp_preset, "--epochs", &s.dlp_epochs.to_string()]));
            if let Some(b) = s.dlp_batch {
                argv.extend(strs(&["--batch", &b.to_string()]));
            }
            if let Some((w, n)) = s.dlp_schedule {
                argv.extend(strs(&[
                    "--warmup-steps",
                    &w.to_string(),
                    "--noisy-steps",
                    &n.to_string(),
                ]));
            }
            argv.extend(strs(&["--out", &dir.display().to_string(), "--seed", "0"]));
            argv.extend(strs(&["--checkpoint-every", "200", "--log-every", "10"]));
            argv.extend(strs(&["--val-images", "256"]));
            crate::dlp::train_dlp(verb_args("train-dlp", &argv)?)?;
            Ok(
                json!({"model": "last", "loss_png": "loss.png", "command": command("train-dlp", &argv)}),
            )
        }
        Job::Encode { demos, dlp } => {
            link_dataset(&dirs[*demos], dir)?;
            let d = dir.display().to_string();
            let argv = strs(&[
                "--dlp",
                &dirs[*dlp].join("last").display().to_string(),
                "--data",
                &d,
                "--out",
                &d,
                "--batch",
                "64",
            ]);
            crate::dlp::encode(verb_args("encode", &argv)?)?;
            Ok(json!({"command": command("encode", &argv)}))
        }
        Job::Train { data, dlp, method, train_seed, steps, grow, first, horizon, init_from } => {
            let mut argv = strs(&[
                "--data",
                &dirs[*data].display().to_string(),
                "--input",
                method.key(),
                "--preset",
                net_name(s.net),
                "--steps",
                &steps.to_string(),
                "--out",
                &dir.display().to_string(),
                "--checkpoint-every",
                &(steps / 10).clamp(1, 1000).to_string(),
                "--log-every",
                &(steps / 100).clamp(1, 100).to_string(),
                "--seed",
                &train_seed.to_string(),
            ]);
            if let Some(b) = s.train_batch {
                argv.extend(strs(&["--batch", &b.to_string()]));
            }
            if let Some(k) = first {
                argv.extend(strs(&["--first", &k.to_string()]));
            }
            if let Some(g) = grow {
                argv.extend(strs(&["--grow-batch-from", &g.to_string()]));
            }
            if let Some(p) = init_from {
                argv.extend(strs(&["--init-from", &dirs[*p].display().to_string()]));
            }
            if let Some(d) = dlp {
                argv.extend(strs(&["--dlp", &dirs[*d].join("last").display().to_string()]));
            }
            if let Some(lr) = s.train_lr {
                argv.extend(strs(&["--lr", &lr.to_string()]));
            }
            if let Some(t) = s.idle_tail {
                argv.extend(strs(&["--idle-tail", &t.to_string()]));
            }
            if let Some(h) = horizon {
                argv.extend(strs(&["--horizon", &h.to_string()]));
            }
            let t0 = Instant::now();
            crate::policy::train(verb_args::<TrainArgs>("train", &argv)?)?;
            let log = std::fs::read_to_string(dir.join("log.jsonl")).unwrap_or_default();
            let last = log.lines().last().and_then(|l| serde_json::from_str::<Value>(l).ok());
            Ok(
                json!({"final_loss": last.as_ref().map(|v| v["loss"].clone()), "loss_png": "loss.png", "command": command("train", &argv), "seconds_this_run": t0.elapsed().as_secs_f64()}),
            )
        }
        Job::Eval { policy, dlp, cfg, seed, .. } => {
            let r = crate::policy::eval_policy(&EvalArgs {
                policy: dirs[*policy].clone(),
                env: EnvArgs {
                    env: env_name(cfg.task),
                    objects: cfg.num_objects,
                    num_colors: None,
                    rand_color: false,
                    episode_len: Some(cfg.episode_len),
                },
                episodes: s.eval_episodes,
                seed: *seed as u64,
                batch: s.eval_batch,
                ddim: s.ddim,
                samples: 1,
                json: false,
                // This run's DLP stage, not the path the policy saved: the run directory may
                // have moved since (the policy's check of the model's content hash still holds).
                dlp: dlp.map(|d| dirs[d].join("last")),
                out: Some(dir.to_path_buf()),
                gifs: s.gifs,
            })?;
            println!(
                "   {} × {}: success {:.3} over {} episodes",
                r.env, r.objects, r.summary.success.mean, r.episodes
            );
            Ok(serde_json::to_value(r)?)
        }
    }
}

pub fn reproduce(a: ReproduceArgs) -> Result<()> {
    let name = format!("{:?}", a.preset).to_lowercase();
    let out = a.out.clone().unwrap_or_else(|| PathBuf::from(format!("data/reproduce-{name}")));
    let mut s = sizes(a.preset);
    if let Some(e) = &a.envs {
        s.tasks = e
            .iter()
            .map(|e| match e {
                EnvName::PushCube => Ok(Task::PushCube),
                EnvName::PushT => Ok(Task::PushT),
                EnvName::Kitchen => {
                    bail!("--envs kitchen: the kitchen is not in the reproduce pipeline yet")
                }
            })
            .collect::<Result<_>>()?;
    }
    if let Some(m) = &a.methods {
        s.methods = m.clone();
    }
    if let Some(o) = &a.objects {
        if o.contains(&0) {
            bail!("--objects must be ≥ 1, got {o:?}");
        }
        s.objects = o.clone();
        s.objects.sort_unstable();
        s.objects.dedup();
    }
    if let Some(n) = a.seeds {
        if n == 0 {
            bail!("--seeds must be ≥ 1");
        }
        s.seeds = n;
    }
    let plan = build_plan(&s);
    check_envs(&plan)?;
    let dirs: Vec<PathBuf> = plan.iter().map(|st| st.dir(&out)).collect();
    let mut records: Vec<Option<StageRecord>> =
        dirs.iter().map(|d| read_record(d)).collect::<Result<_>>()?;
    let done = |records: &[Option<StageRecord>], i: usize| {
        finished_record(&plan[i], &records[i]).is_some()
    };
    println!("reproduce --preset {name} → {}", out.display());
    // What is left of each stage (a training stage killed part way resumes from its
    // checkpoint), at the rates this run has measured so far.
    let calib = Calibration::measure(&plan, &dirs, &records);
    let left_of = calib.left(&plan, &dirs, &records, &s);
    let total_est: f64 = left_of.iter().sum();
    println!("{} stages, estimated {} left on 2 cores:", plan.len(), fmt_secs(total_est));
    for (i, st) in plan.iter().enumerate() {
        println!(
            "  [{:>2}] {:<9} {:<28} {:>9}  {}",
            i + 1,
            st.kind,
            st.label,
            if done(&records, i) {
                "done".to_string()
            } else {
                format!("~{}", fmt_secs(left_of[i]))
            },
            dirs[i].file_name().map(|f| f.to_string_lossy().to_string()).unwrap_or_default()
        );
    }
    let host = "the rates of the 2-core AVX2 host the presets were sized on";
    let unmeasured =
        plan.iter().enumerate().any(|(i, st)| !done(&records, i) && !calib.0.contains_key(st.kind));
    match (calib.0.is_empty(), unmeasured) {
        (true, _) => println!("(estimates at {host})"),
        (false, true) => println!(
            "(estimates scaled by this run's measured time over estimated time: {}; other kinds \
             at {host})",
            calib.describe()
        ),
        (false, false) => println!(
            "(estimates scaled by this run's measured time over estimated time: {})",
            calib.describe()
        ),
    }
    if a.dry_run {
        return Ok(());
    }
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let t_run = Instant::now();
    let mut finished = Vec::with_capacity(plan.len());
    for (i, st) in plan.iter().enumerate() {
        let dir = &dirs[i];
        if let Some(r) = finished_record(st, &records[i]) {
            finished.push((r.clone(), true));
            continue;
        }
        // Re-measured at each stage, so the stages already run correct the estimates.
        let calib = Calibration::measure(&plan, &dirs, &records);
        let left_of = calib.left(&plan, &dirs, &records, &s);
        let (est_left, left) = (left_of[i], left_of.iter().sum::<f64>());
        println!(
            "\n== [{}/{}] {} {} (est. {}, run elapsed {}, left ~{}) → {}",
            i + 1,
            plan.len(),
            st.kind,
            st.label,
            fmt_secs(est_left),
            fmt_secs(t_run.elapsed().as_secs_f64()),
            fmt_secs(left),
            dir.display()
        );
        let resumed = dir.exists() && st.resumable;
        if dir.exists() && !st.resumable {
            // An interrupted non-resumable stage starts over.
            std::fs::remove_dir_all(dir).with_context(|| format!("clearing {}", dir.display()))?;
        }
        std::fs::create_dir_all(dir)?;
        let before =
            if st.resumable { StageClock::before(dir, &st.job) } else { StageClock::new(0.0, 0) };
        if before.invocations > 0 {
            println!(
                "   resuming after {} invocation(s) of {} in all",
                before.invocations,
                fmt_secs(before.seconds)
            );
        }
        let t0 = Instant::now();
        let ticking = st.resumable.then(|| Ticking::start(dir, before.clone(), t0, CLOCK_EVERY));
        let result = run_job(st, dir, &dirs, &s)
            .with_context(|| format!("stage {} {} ({})", st.kind, st.label, dir.display()))?;
        drop(ticking);
        let seconds = t0.elapsed().as_secs_f64();
        let rec = StageRecord::finished(st, seconds, resumed, result, &before);
        write_atomic(&dir.join(STAGE_FILE), &serde_json::to_vec_pretty(&rec)?)?;
        if rec.invocations > Some(1) {
            println!(
                "   done in {} ({} over {} invocations)",
                fmt_secs(seconds),
                fmt_secs(rec.spent()),
                before.invocations + 1
            );
        } else {
            println!("   done in {}", fmt_secs(seconds));
        }
        records[i] = Some(rec.clone());
        finished.push((rec, false));
    }
    report(&out, &name, &s, &plan, &dirs, &finished, t_run.elapsed().as_secs_f64())?;
    println!(
        "\nwrote {} and {}",
        out.join(REPORT_FILE).display(),
        out.join(RESULTS_FILE).display()
    );
    Ok(())
}

/// Checks every environment the plan will build, so that a bad `--objects` fails now rather
/// than hours in, after the DLP stage.
fn check_envs(plan: &[Stage]) -> Result<()> {
    for st in plan {
        if let Job::RandomImages { cfg, .. } | Job::Demos { cfg, .. } | Job::Eval { cfg, .. } =
            &st.job
        {
            cfg.validate().with_context(|| {
                format!("--envs / --objects: {} with {} objects", cfg.task.name(), cfg.num_objects)
            })?;
        }
    }
    Ok(())
}

/// The bytes of `path`; `None` if it does not exist, an error naming it if it cannot be read.
fn read_if_present(path: &Path) -> Result<Option<Vec<u8>>> {
    match std::fs::read(path) {
        Ok(b) => Ok(Some(b)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e).with_context(|| path.display().to_string()),
    }
}

/// The record that marks `st` finished: its record, if it was written for `st`'s
/// configuration.
fn finished_record<'a>(st: &Stage, rec: &'a Option<StageRecord>) -> Option<&'a StageRecord> {
    rec.as_ref().filter(|r| r.config == st.config)
}

/// The record of a finished stage; `None` if the stage has not finished (no record yet). A
/// record that does not parse is an error naming the file, not a reason to redo the stage.
fn read_record(dir: &Path) -> Result<Option<StageRecord>> {
    let path = dir.join(STAGE_FILE);
    let Some(bytes) = read_if_present(&path)? else { return Ok(None) };
    let rec = serde_json::from_slice(&bytes).with_context(|| {
        format!("{}: not a stage record (delete it to redo the stage)", path.display())
    })?;
    Ok(Some(rec))
}

/// The share of a training stage's work its checkpoint in `dir` has done (0 for other stages
/// and for a training that has not checkpointed yet): for a policy, the windows of its steps
/// so far over those of all its steps (see [`train_work`]); for the DLP, its finished epochs
/// over its epochs.
fn progress(st: &Stage, dir: &Path, s: &Sizes) -> f64 {
    let (state, key) = match &st.job {
        Job::Train { .. } => (dir.join(ec_diffusion::train::TRAINER_STATE), "step"),
        Job::Dlp { .. } => {
            (dir.join(crate::dlp::CHECKPOINT_DIR).join(ec_dlp::train::TRAINER_STATE), "epoch")
        }
        _ => return 0.0,
    };
    let done = checkpoint_value(&state, key);
    match &st.job {
        Job::Train { steps, grow, .. } => train_work(done, *steps, *grow),
        _ if s.dlp_epochs > 0 => (done / s.dlp_epochs as f64).clamp(0.0, 1.0),
        _ => 0.0,
    }
}

/// A number in a checkpoint's JSON state (0 if there is none yet, or it does not parse: the
/// stage then counts as not begun).
fn checkpoint_value(state: &Path, key: &str) -> f64 {
    std::fs::read(state)
        .ok()
        .and_then(|b| serde_json::from_slice::<Value>(&b).ok())
        .and_then(|v| v[key].as_f64())
        .unwrap_or(0.0)
}

/// The (step, seconds) of each line of the training log in `dir` (none without one).
fn logged_points(dir: &Path) -> Vec<(f64, f64)> {
    let text = std::fs::read_to_string(dir.join("log.jsonl")).unwrap_or_default();
    text.lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter_map(|v| Some((v["step"].as_f64()?, v["seconds"].as_f64()?)))
        .collect()
}

/// The micro-batches of a policy training's first `step` of its `steps` steps: two per step
/// before the batch growth at step `grow`, four after it.
fn micro_batches(step: f64, steps: usize, grow: Option<usize>) -> f64 {
    let n = steps as f64;
    let g = grow.map_or(n, |g| (g as f64).min(n));
    let s = step.clamp(0.0, n);
    2.0 * s.min(g) + 4.0 * (s - g).max(0.0)
}

/// The share of a policy training's windows (its cost) that its first `step` steps take (see
/// [`micro_batches`]).
fn train_work(step: f64, steps: usize, grow: Option<usize>) -> f64 {
    let total = micro_batches(steps as f64, steps, grow);
    if total <= 0.0 {
        return 0.0;
    }
    micro_batches(step, steps, grow) / total
}

/// What a policy training's `log.jsonl` in `dir` measured: the seconds between consecutive
/// lines of one process and the share of the stage's work (see [`train_work`]) they did. Its
/// `seconds` restart at each resume, so an interval across a restart is skipped. `None` without
/// two such lines.
fn logged_work(dir: &Path, steps: usize, grow: Option<usize>) -> Option<(f64, f64)> {
    let points = logged_points(dir);
    let (mut secs, mut work) = (0.0, 0.0);
    for w in points.windows(2) {
        let ((s0, t0), (s1, t1)) = (w[0], w[1]);
        if s1 > s0 && t1 > t0 {
            secs += t1 - t0;
            work += train_work(s1, steps, grow) - train_work(s0, steps, grow);
        }
    }
    (work > 0.0).then_some((secs, work))
}

/// The wall time a policy training's `log.jsonl` in `dir` kept, and in how many processes:
/// each process's last `seconds` (they restart at each resume, which is how a new process is
/// told: its first line comes `log_every` steps after its checkpoint, the previous process's
/// last at least that far after its own start). Only lines up to the checkpoint count, as
/// `train` keeps them, so the steps lost to kills and each process's start-up are left out.
/// (0, 0) without a log.
fn logged_processes(dir: &Path) -> (f64, u32) {
    let checkpoint = checkpoint_value(&dir.join(ec_diffusion::train::TRAINER_STATE), "step");
    let (mut total, mut runs, mut last) = (0.0, 0, f64::INFINITY);
    for (_, secs) in logged_points(dir).into_iter().filter(|&(step, _)| step <= checkpoint) {
        if secs < last {
            runs += 1;
        } else {
            total -= last;
        }
        total += secs;
        last = secs;
    }
    (total, runs)
}

/// This run's measured speed against the plan's estimates, by stage kind: the seconds its
/// stages took over the seconds estimated for them. Finished stages count with their records,
/// except those that resumed (a record counts only the last invocation); policy trainings count
/// with their logs, finished or not. The estimates' rates are of one machine, so on another the
/// time left is the estimate of each kind scaled by its measured ratio.
#[derive(Debug, Default)]
struct Calibration(std::collections::BTreeMap<&'static str, (f64, f64)>);

impl Calibration {
    fn measure(plan: &[Stage], dirs: &[PathBuf], records: &[Option<StageRecord>]) -> Self {
        let mut c = Calibration::default();
        for (i, st) in plan.iter().enumerate() {
            let rec = finished_record(st, &records[i]);
            let measured = match &st.job {
                Job::Train { steps, grow, .. } => logged_work(&dirs[i], *steps, *grow)
                    .map(|(secs, work)| (secs, work * st.est_secs)),
                _ => None,
            }
            .or_else(|| rec.filter(|r| !r.resumed).map(|r| (r.seconds, st.est_secs)));
            if let Some((secs, est)) = measured.filter(|&(_, est)| est > 0.0) {
                let e = c.0.entry(st.kind).or_insert((0.0, 0.0));
                e.0 += secs;
                e.1 += est;
            }
        }
        c
    }

    /// Seconds taken over seconds estimated for stages of this kind (1 if none measured).
    fn ratio(&self, kind: &str) -> f64 {
        self.0.get(kind).map_or(1.0, |&(secs, est)| secs / est)
    }

    /// The estimated seconds left of each stage: none for a finished one.
    fn left(
        &self,
        plan: &[Stage],
        dirs: &[PathBuf],
        records: &[Option<StageRecord>],
        s: &Sizes,
    ) -> Vec<f64> {
        plan.iter()
            .enumerate()
            .map(|(i, st)| {
                if finished_record(st, &records[i]).is_some() {
                    0.0
                } else {
                    st.est_secs * (1.0 - progress(st, &dirs[i], s)) * self.ratio(st.kind)
                }
            })
            .collect()
    }

    /// "policy 0.27, dlp 0.63": the measured ratios, for the plan's header.
    fn describe(&self) -> String {
        self.0.keys().map(|k| format!("{k} {:.2}", self.ratio(k))).collect::<Vec<_>>().join(", ")
    }
}

/// The headline metric of an environment (the paper's main table): success rate on PushCube,
/// average orientation distance (rad, lower is better) on PushT.
fn headline(task: Task, m: &MetricsSummary) -> Option<f64> {
    match task {
        Task::PushCube => Some(m.success.mean),
        Task::PushT => m.avg_ori_dist.map(|x| x.mean),
    }
}

fn paper_cell(paper: &Value, method: Method, task: Task, n: usize) -> Option<(f64, f64)> {
    let pair = |v: &Value| Some((v.get(0)?.as_f64()?, v.get(1)?.as_f64()?));
    let env = match task {
        Task::PushCube => "push_cube",
        Task::PushT => "push_t",
    };
    match method {
        Method::Dlp => pair(&paper["main_table"][env][n.to_string()]["ec_diffuser_dlp"]),
        Method::Gt if task == Task::PushCube => pair(
            &paper["push_cube_input_variations_success_rate_and_fraction"]["ground_truth_state"]
                [n.checked_sub(1)?][0],
        ),
        Method::Gt => None,
    }
}

fn rel(out: &Path, p: &Path) -> String {
    p.strip_prefix(out).unwrap_or(p).display().to_string()
}

#[allow(clippy::too_many_arguments)]
fn report(
    out: &Path,
    name: &str,
    s: &Sizes,
    plan: &[Stage],
    dirs: &[PathBuf],
    records: &[(StageRecord, bool)],
    run_secs: f64,
) -> Result<()> {
    let paper: Value = serde_json::from_str(PAPER_RESULTS).context("paper-results.json")?;
    let evals: Vec<(usize, EvalReport)> = plan
        .iter()
        .enumerate()
        .filter(|(_, st)| st.kind == "eval")
        .map(|(i, _)| Ok((i, serde_json::from_value(records[i].0.result.clone())?)))
        .collect::<Result<_>>()?;
    let mut md = String::new();
    writeln!(md, "# EC-Diffuser reproduction: preset `{name}`\n")?;
    writeln!(
        md,
        "Run directory `{}`; {} stages ({} run now, {} reused from earlier invocations); wall time of this invocation {}; the stages' wall times over all invocations add up to {}.\n",
        out.display(),
        plan.len(),
        records.iter().filter(|r| !r.1).count(),
        records.iter().filter(|r| r.1).count(),
        fmt_secs(run_secs),
        fmt_secs(records.iter().map(|(r, _)| r.spent()).sum())
    )?;
    if name == "smoke" {
        writeln!(
            md,
            "**Smoke preset: toy sizes that check the plumbing; the numbers say nothing about the method.**\n"
        )?;
    }
    writeln!(md, "## Results\n")?;
    writeln!(
        md,
        "Ours: mean ± std over {} training seed(s) (population std; each seed evaluated on {} episodes of its own evaluation seed stream). Paper: mean ± std over 5 seeds, 96 episodes. PushCube: success rate (↑); PushT: average orientation distance in rad (↓).\n",
        s.seeds, s.eval_episodes
    )?;
    let cols: Vec<(Task, usize)> =
        s.tasks.iter().flat_map(|&t| s.objects.iter().map(move |&n| (t, n))).collect();
    write!(md, "| method |")?;
    for (t, n) in &cols {
        write!(md, " {} {n} (ours) | {} {n} (paper) |", t.name(), t.name())?;
    }
    writeln!(md)?;
    writeln!(md, "|---|{}", "---|---|".repeat(cols.len()))?;
    let mut rows_json = Vec::new();
    let mut plot: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    for &m in &s.methods {
        write!(md, "| {} |", m.name())?;
        for &(t, n) in &cols {
            let vals: Vec<f64> = evals
                .iter()
                .filter(|(_, r)| r.env == t.name() && r.objects == n)
                .filter(|(i, _)| matches!(plan[*i].job, Job::Eval { method, .. } if method == m))
                .filter_map(|(_, r)| headline(t, &r.summary))
                .collect();
            let ours = MeanStd::of(&vals);
            let p = paper_cell(&paper, m, t, n);
            let cell = ours.map_or("–".into(), |v| format!("{:.3} ± {:.3}", v.mean, v.std));
            let pc = p.map_or("–".into(), |(a, b)| format!("{a:.3} ± {b:.3}"));
            write!(md, " {cell} | {pc} |")?;
            if t == Task::PushCube
                && let Some(v) = ours
            {
                let label = format!("{} push-cube", m.key());
                match plot.iter_mut().find(|(l, _)| *l == label) {
                    Some((_, pts)) => pts.push((n as f64, v.mean)),
                    None => plot.push((label, vec![(n as f64, v.mean)])),
                }
            }
            rows_json.push(json!({"method": m.key(), "env": t.name(), "objects": n, "metric": if t == Task::PushCube {"success_rate"} else {"avg_ori_dist_rad"}, "per_seed": vals, "ours": ours, "paper": p.map(|(a, b)| json!({"mean": a, "std": b}))}));
        }
        writeln!(md)?;
    }
    if !plot.is_empty() {
        let series: Vec<(&str, Vec<(f64, f64)>)> =
            plot.iter().map(|(l, p)| (l.as_str(), p.clone())).collect();
        let img = ec_render::io::line_chart(&series, 480, 300, false);
        ec_render::io::save_png(&out.join("success_by_objects.png"), &img)?;
        writeln!(md, "\nSuccess rate by cube count: ![success](success_by_objects.png)")?;
    }
    writeln!(md, "\n### All metrics per evaluation\n")?;
    writeln!(
        md,
        "| method | env | objects | seed | episodes | success | success_frac | avg obj dist (m) | max obj dist (m) | avg ori dist (rad) | eval time | media |"
    )?;
    writeln!(md, "|---|---|---|---|---|---|---|---|---|---|---|---|")?;
    let f = |x: Option<MeanStd>| x.map_or("–".into(), |v| format!("{:.4}", v.mean));
    for (i, r) in &evals {
        let Job::Eval { method, seed, .. } = plan[*i].job else { continue };
        let d = rel(out, &dirs[*i]);
        let mut media: Vec<String> = r.gifs.iter().map(|g| format!("[{g}]({d}/{g})")).collect();
        if let Some(im) = &r.imagination {
            media.push(format!("[imagination]({d}/{im})"));
        }
        writeln!(
            md,
            "| {} | {} | {} | {seed} | {} | {:.3} | {:.3} | {} | {} | {} | {} | {} |",
            method.key(),
            r.env,
            r.objects,
            r.episodes,
            r.summary.success.mean,
            r.summary.success_frac.mean,
            f(r.summary.avg_obj_dist),
            f(r.summary.max_obj_dist),
            f(r.summary.avg_ori_dist),
            fmt_secs(r.seconds),
            media.join(" ")
        )?;
    }
    writeln!(md, "\n## Scripted expert (the demonstrator)\n")?;
    writeln!(md, "| env | objects | demos | demo success |")?;
    writeln!(md, "|---|---|---|---|")?;
    for (i, st) in plan.iter().enumerate().filter(|(_, st)| st.kind == "demos") {
        let Job::Demos { cfg, episodes, .. } = &st.job else { continue };
        let succ = records[i].0.result["success"]["mean"].as_f64().unwrap_or(f64::NAN);
        writeln!(md, "| {} | {} | {episodes} | {succ:.3} |", cfg.task.name(), cfg.num_objects)?;
    }
    writeln!(md, "\n## Metric definitions\n")?;
    writeln!(
        md,
        "Taken at the final step of each episode (ec-diffuser-spec §4): **success** = every object within its threshold (cubes: xy distance < 0.04 m; T-blocks: yaw distance < 0.3 rad); **success_frac** = fraction of objects within it; **avg / max obj dist** = mean / max over objects of the xy distance to the goal (m); **avg ori dist** = mean over T-blocks of |yaw − yaw_goal| the shorter way round (rad, ≤ π). The MPC policy samples a plan at every step from the current observation and the goal and executes its first action."
    )?;
    writeln!(md, "\n## Stages, training times and plots\n")?;
    writeln!(
        md,
        "Wall time over all the invocations of a stage (a resumed one names how many it took).\n"
    )?;
    writeln!(md, "| # | stage | label | wall time | status | output |")?;
    writeln!(md, "|---|---|---|---|---|---|")?;
    for (i, (r, cached)) in records.iter().enumerate() {
        let d = rel(out, &dirs[i]);
        let mut link = format!("[{d}]({d})");
        if let Some(p) = r.result["loss_png"].as_str() {
            write!(link, " [loss]({d}/{p})")?;
        }
        let status = match (cached, r.resumed, r.invocations) {
            (true, ..) => "reused".to_string(),
            (false, true, Some(n)) if n > 1 => format!("resumed ({n} invocations)"),
            (false, true, _) => "resumed".to_string(),
            (false, false, _) => "ran".to_string(),
        };
        writeln!(
            md,
            "| {} | {} | {} | {} | {status} | {link} |",
            i + 1,
            r.kind,
            r.label,
            fmt_secs(r.spent())
        )?;
    }
    writeln!(md, "\n### The equivalent commands\n")?;
    writeln!(
        md,
        "Each learning stage called its verb with exactly these arguments (collection and evaluation stages call `collect_dataset` / `eval_policy` with the sizes below).\n"
    )?;
    writeln!(md, "```sh")?;
    for (r, _) in records {
        if let Some(c) = r.result["command"].as_str() {
            writeln!(md, "{c}")?;
        }
    }
    writeln!(md, "```")?;
    writeln!(md, "\nSizes of this run: `{}`", serde_json::to_string(s)?)?;
    write_atomic(&out.join(REPORT_FILE), md.as_bytes())?;
    let stages: Vec<Value> = records
        .iter()
        .enumerate()
        .map(|(i, (r, cached))| json!({"kind": r.kind, "label": r.label, "dir": rel(out, &dirs[i]), "seconds": r.seconds, "total_seconds": r.spent(), "invocations": r.invocations, "reused": cached, "resumed": r.resumed}))
        .collect();
    let stage_secs: f64 = records.iter().map(|(r, _)| r.spent()).sum();
    let results = json!({"format": "ec-reproduce-results", "version": 3, "stage_seconds": stage_secs, "preset": name, "sizes": s, "table": rows_json, "evals": evals.iter().map(|(_, r)| r).collect::<Vec<_>>(), "stages": stages, "wall_seconds": run_secs});
    write_atomic(&out.join(RESULTS_FILE), &serde_json::to_vec_pretty(&results)?)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stage_dirs_depend_on_the_configuration_and_its_inputs() {
        let s = sizes(Preset::Smoke);
        let a = build_plan(&s);
        let mut s2 = sizes(Preset::Smoke);
        s2.dlp_epochs = 2;
        let b = build_plan(&s2);
        let out = Path::new("run");
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            // A DLP change reaches the DLP, the particles, the DLP policies and their evals;
            // the images, the demos and the ground-truth branch are reused.
            let depends_on_dlp = x.kind == "dlp"
                || x.kind == "particles"
                || (matches!(x.kind, "policy" | "eval") && x.label.starts_with("dlp-"));
            assert_eq!(x.dir(out) != y.dir(out), depends_on_dlp, "{} {}", x.kind, x.label);
        }
        // Every directory is distinct.
        let mut d: Vec<PathBuf> = a.iter().map(|x| x.dir(out)).collect();
        d.sort();
        d.dedup();
        assert_eq!(d.len(), a.len());
    }

    #[test]
    fn windows_count_the_kept_particles() {
        // At each of the H horizon steps: an action token and two views of K particles.
        let q = sizes(Preset::Quick);
        let one = env_cfg(Task::PushCube, 1, &q);
        let two = env_cfg(Task::PushCube, 2, &q);
        // Quick's horizon is 3 for 1 cube, 5 for 2.
        assert_eq!(tokens(Method::Dlp, &one, &q), 75.0);
        assert_eq!(tokens(Method::Dlp, &two, &q), 165.0);
        assert_eq!(tokens(Method::Gt, &two, &q), 20.0);
        let mut all = q.clone();
        all.first = None;
        assert_eq!(tokens(Method::Dlp, &one, &all), 147.0);
        assert_eq!(tokens(Method::Dlp, &two, &all), 245.0);
        // Sizes by object count: the last entry holds for more objects.
        let first = q.first.as_ref().expect("quick keeps the first particles");
        assert_eq!((first.at(1), first.at(2), first.at(6)), (12, 16, 16));
        // The quick plan trains each count on its own K at the count's horizon; 1 cube then goes
        // on on all particles, 2 cubes have no second stage.
        let (firsts, horizons): (Vec<Option<usize>>, Vec<Option<usize>>) = build_plan(&q)
            .iter()
            .filter_map(|st| match st.job {
                Job::Train { first, horizon, .. } => Some((first, horizon)),
                _ => None,
            })
            .unzip();
        assert_eq!(firsts, vec![Some(12), None, Some(16)]);
        assert_eq!(horizons, vec![Some(3), Some(3), Some(5)]);
    }

    #[test]
    fn a_horizon_changes_the_policy_stages_and_what_follows_them_only() {
        let q = sizes(Preset::Quick);
        let q = Sizes { horizon: None, ..q };
        let h3 = Sizes { horizon: Some(PerCount(&[3])), ..q.clone() };
        let one = env_cfg(Task::PushCube, 1, &q);
        assert_eq!((tokens(Method::Dlp, &one, &q), tokens(Method::Dlp, &one, &h3)), (125.0, 75.0));
        let (a, b) = (build_plan(&q), build_plan(&h3));
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            let trained = matches!(x.kind, "policy" | "eval");
            assert_eq!(x.hash() != y.hash(), trained, "{} {}", x.kind, x.label);
            assert_eq!(
                y.config.get("horizon").and_then(Value::as_u64),
                (x.kind == "policy").then_some(3)
            );
            assert!(x.config.get("horizon").is_none(), "no key without a horizon: the old hashes");
        }
    }

    #[test]
    fn every_training_grows_before_its_last_step_or_not_at_all() {
        // `train` refuses `--grow-batch-from G` unless G < `--steps`: the quick preset's
        // 2-cube policy (4,000 steps, the preset's growth at 6,000) once stopped a run there.
        for p in [Preset::Smoke, Preset::Quick, Preset::Cpu, Preset::Paper] {
            let s = sizes(p);
            let mut trainings = 0;
            for st in build_plan(&s) {
                if let Job::Train { steps, grow, .. } = st.job {
                    trainings += 1;
                    assert!(
                        grow.is_none_or(|g| g < steps),
                        "{p:?} {}: {grow:?} ≥ {steps}",
                        st.label
                    );
                    assert_eq!(
                        st.config["grow"].as_u64().map(|g| g as usize),
                        grow,
                        "{}",
                        st.label
                    );
                }
            }
            assert!(trainings > 0, "{p:?}");
        }
        let s = sizes(Preset::Quick);
        let plan = build_plan(&s);
        let grow_of = |label: &str| {
            let st = plan.iter().find(|st| st.label == label).expect(label);
            let Job::Train { grow, .. } = st.job else { panic!("{label}: a training") };
            grow
        };
        assert_eq!(grow_of("dlp-push-cube-1-seed0"), Some(6_000));
        assert_eq!(grow_of("dlp-push-cube-2-seed0"), None);
    }

    #[test]
    fn a_finetune_stage_goes_on_from_the_first_k_policy_on_all_particles() {
        let s = sizes(Preset::Smoke);
        let plan = build_plan(&s);
        let at = |label: &str| plan.iter().position(|st| st.label == label).expect(label);
        let (base, all) = (at("dlp-push-cube-1-seed0"), at("dlp-push-cube-1-seed0-all"));
        assert_eq!(all, base + 1);
        let Job::Train { init_from, first, grow, steps, train_seed, .. } = plan[all].job else {
            panic!("a training stage")
        };
        assert_eq!((init_from, first, grow, steps, train_seed), (Some(base), None, Some(0), 4, 43));
        assert!(matches!(plan[base].job, Job::Train { init_from: None, first: Some(12), .. }));
        // The evaluation takes the fine-tuned policy; ground truth has no second stage.
        let evals: Vec<usize> = plan
            .iter()
            .filter_map(|st| match st.job {
                Job::Eval { policy, method: Method::Dlp, .. } => Some(policy),
                _ => None,
            })
            .collect();
        assert!(evals.contains(&all) && !evals.contains(&base), "{evals:?}");
        assert!(!plan.iter().any(|st| st.label.starts_with("gt-") && st.label.ends_with("-all")));
        // Its directory depends on the stage it starts from.
        let mut other = s.clone();
        other.train_steps = PerCount(&[21]);
        let plan2 = build_plan(&other);
        assert_ne!(plan[all].hash(), plan2[all].hash());
        // Without it the policies are as before.
        let none = Sizes { finetune_all: None, ..s.clone() };
        let plan3 = build_plan(&none);
        assert_eq!(plan3.len(), plan.len() - 2, "one fine-tune per task");
        assert_eq!(plan3[base].hash(), plan[base].hash());
    }

    #[test]
    fn paper_numbers_are_found() {
        let p: Value = serde_json::from_str(PAPER_RESULTS).expect("json");
        assert_eq!(paper_cell(&p, Method::Dlp, Task::PushCube, 1), Some((0.948, 0.015)));
        assert_eq!(paper_cell(&p, Method::Dlp, Task::PushT, 3), Some((0.805, 0.256)));
        assert_eq!(paper_cell(&p, Method::Gt, Task::PushCube, 2), Some((0.963, 0.015)));
        assert_eq!(paper_cell(&p, Method::Gt, Task::PushT, 1), None);
    }

    #[test]
    fn an_impossible_object_count_fails_before_any_stage() {
        let mut s = sizes(Preset::Quick);
        check_envs(&build_plan(&s)).expect("the quick plan builds");
        s.objects = vec![1, 12];
        let e = format!("{:#}", check_envs(&build_plan(&s)).expect_err("12 objects"));
        assert!(e.contains("--objects") && e.contains("12 objects"), "{e}");
    }

    #[test]
    fn records_and_progress_are_read_from_the_stage_directory() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let dir = tmp.path();
        let s = sizes(Preset::Quick);
        let plan = build_plan(&s);
        let policy = plan
            .iter()
            .find(|st| st.label == "dlp-push-cube-2-seed0")
            .expect("the 2-cube policy stage");
        let dlp = plan.iter().find(|st| st.kind == "dlp").expect("a DLP stage");
        // Nothing there yet: not finished, nothing done.
        assert!(read_record(dir).expect("no record").is_none());
        assert_eq!((progress(policy, dir, &s), progress(dlp, dir, &s)), (0.0, 0.0));
        // A policy checkpoint at step 3,000 of 4,000 (before the growth at 6,000), a DLP one
        // after the first of 10 epochs.
        assert_eq!((s.train_steps.at(2), s.train_grow), (4_000, Some(6_000)));
        std::fs::write(dir.join("trainer.json"), br#"{"step": 3000}"#).expect("write");
        std::fs::create_dir_all(dir.join("checkpoint")).expect("mkdir");
        std::fs::write(dir.join("checkpoint/trainer.json"), br#"{"epoch": 1}"#).expect("write");
        assert!((progress(policy, dir, &s) - 0.75).abs() < 1e-12);
        // Steps cost two micro-batches up to the growth and four after it, so the 1-cube
        // policy's checkpoint at step 13,000 of 20,000 is 2·6,000 + 4·7,000 of its
        // 2·6,000 + 4·14,000 micro-batches.
        let one = plan.iter().find(|st| st.label == "dlp-push-cube-1-seed0").expect("1 cube");
        assert!(matches!(one.job, Job::Train { steps: 20_000, grow: Some(6_000), .. }));
        std::fs::write(dir.join("trainer.json"), br#"{"step": 13000}"#).expect("write");
        assert!((progress(one, dir, &s) - 40_000.0 / 68_000.0).abs() < 1e-12);
        assert_eq!(s.dlp_epochs, 10);
        assert_eq!(progress(dlp, dir, &s), 1.0 / 10.0);
        assert_eq!(train_work(28_000.0, 28_000, None), 1.0);
        assert_eq!(train_work(7_000.0, 28_000, None), 0.25);
        assert_eq!(progress(&plan[0], dir, &s), 0.0, "an image stage has no checkpoint");
        // A record that does not parse is an error naming the file, not a stage to redo.
        std::fs::write(dir.join(STAGE_FILE), b"{ torn").expect("write");
        let e = format!("{:#}", read_record(dir).expect_err("torn record"));
        assert!(e.contains(STAGE_FILE), "{e}");
    }

    #[test]
    fn the_estimates_are_scaled_by_the_measured_rates() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let s = sizes(Preset::Quick);
        let plan = build_plan(&s);
        let dirs: Vec<PathBuf> = plan.iter().map(|st| st.dir(tmp.path())).collect();
        let mut records: Vec<Option<StageRecord>> = vec![None; plan.len()];
        let no_data = Calibration::measure(&plan, &dirs, &records);
        assert!(no_data.0.is_empty());
        assert_eq!(no_data.left(&plan, &dirs, &records, &s)[0], plan[0].est_secs);
        // The DLP stage finished in a quarter of its estimate, in one invocation.
        let d = plan.iter().position(|st| st.kind == "dlp").expect("a DLP stage");
        let record = |secs: f64, resumed: bool| StageRecord {
            kind: plan[d].kind.into(),
            label: plan[d].label.clone(),
            config: plan[d].config.clone(),
            seconds: secs,
            resumed,
            result: Value::Null,
            total_seconds: None,
            invocations: None,
        };
        records[d] = Some(record(plan[d].est_secs / 4.0, false));
        // The first policy: a log of 1,000 steps before the growth in 100 s, then a process
        // resumed at step 7,000 (its clock restarts, so the pair across it is no interval) that
        // did 1,000 steps after the growth in 300 s.
        let p = plan.iter().position(|st| st.kind == "policy").expect("a policy stage");
        std::fs::create_dir_all(&dirs[p]).expect("mkdir");
        let log = [(1000, 10.0), (2000, 110.0), (7000, 3.0), (8000, 303.0)]
            .map(|(step, secs)| format!(r#"{{"step": {step}, "loss": 0.1, "seconds": {secs}}}"#))
            .join("\n");
        std::fs::write(dirs[p].join("log.jsonl"), log).expect("write");
        std::fs::write(dirs[p].join("trainer.json"), br#"{"step": 8000}"#).expect("write");
        let c = Calibration::measure(&plan, &dirs, &records);
        let Job::Train { steps, .. } = plan[p].job else { unreachable!() };
        let est = plan[p].est_secs / (2.0 * 6000.0 + 4.0 * (steps as f64 - 6000.0));
        assert!((c.ratio("policy") - 400.0 / (est * (2.0 * 1000.0 + 4.0 * 1000.0))).abs() < 1e-9);
        assert!((c.ratio("dlp") - 0.25).abs() < 1e-12);
        assert_eq!(c.ratio("eval"), 1.0, "not measured: as estimated");
        let left = c.left(&plan, &dirs, &records, &s);
        assert_eq!(left[d], 0.0, "finished");
        let done = train_work(8000.0, steps, s.train_grow);
        assert!((left[p] - plan[p].est_secs * (1.0 - done) * c.ratio("policy")).abs() < 1e-6);
        // The second policy has no log yet: it takes the first one's ratio.
        let p2 = plan.iter().rposition(|st| st.kind == "policy").expect("two policies");
        assert!((left[p2] - plan[p2].est_secs * c.ratio("policy")).abs() < 1e-6);
        // A resumed record counts only its last invocation: it does not measure.
        records[d] = Some(record(1.0, true));
        let c = Calibration::measure(&plan, &dirs, &records);
        assert_eq!(c.ratio("dlp"), 1.0);
        assert!(c.describe().starts_with("policy "), "{}", c.describe());
    }

    #[test]
    fn a_stage_clock_counts_every_invocation() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let dir = tmp.path();
        let plan = build_plan(&sizes(Preset::Quick));
        let policy = plan.iter().find(|st| st.kind == "policy").expect("a policy stage");
        let dlp = plan.iter().find(|st| st.kind == "dlp").expect("a DLP stage");
        // Nothing yet.
        assert_eq!(StageClock::load(dir).expect("none"), None);
        assert_eq!(StageClock::before(dir, &policy.job), StageClock::new(0.0, 0));
        // A policy begun before clocks were kept: three processes, the last killed after its
        // checkpoint at step 3,000, so its lines past it do not count (`train` trims them).
        let log = [(1000, 100.0), (2000, 200.0), (2100, 12.0), (3000, 95.0), (3100, 11.0)]
            .map(|(step, secs)| format!(r#"{{"step": {step}, "seconds": {secs}}}"#))
            .join("\n");
        std::fs::write(dir.join("log.jsonl"), log).expect("write");
        std::fs::write(dir.join("trainer.json"), br#"{"step": 3000}"#).expect("write");
        assert_eq!(logged_processes(dir), (200.0 + 95.0, 2));
        let before = StageClock::before(dir, &policy.job);
        assert_eq!(before, StageClock::new(295.0, 2));
        assert_eq!(StageClock::before(dir, &dlp.job), StageClock::new(0.0, 0), "not a policy");
        // While the stage runs, the clock is rewritten with the time so far.
        let t0 = Instant::now();
        let ticking = Ticking::start(dir, before.clone(), t0, std::time::Duration::from_millis(20));
        std::thread::sleep(std::time::Duration::from_millis(300));
        drop(ticking);
        let now = StageClock::load(dir).expect("valid").expect("the clock");
        assert_eq!(now.invocations, 3);
        assert!(now.seconds > 295.0 && now.seconds <= 295.0 + t0.elapsed().as_secs_f64());
        assert_eq!(StageClock::before(dir, &policy.job), now, "the clock, not the log");
        // The record of the invocation that finishes it adds its time to the earlier ones.
        let rec = StageRecord::finished(policy, 7.0, true, Value::Null, &now);
        assert_eq!((rec.seconds, rec.spent(), rec.invocations), (7.0, now.seconds + 7.0, Some(4)));
        // A bad clock is an error naming the file; the run goes on counting from the log.
        std::fs::write(dir.join(CLOCK_FILE), b"{ torn").expect("write");
        let e = format!("{:#}", StageClock::load(dir).expect_err("torn"));
        assert!(e.contains(CLOCK_FILE), "{e}");
        assert_eq!(StageClock::before(dir, &policy.job), StageClock::new(295.0, 2));
        let mut other = StageClock::new(1.0, 1);
        other.version = 99;
        other.save(dir).expect("save");
        let e = format!("{:#}", StageClock::load(dir).expect_err("version"));
        assert!(e.contains(CLOCK_FILE) && e.contains("99"), "{e}");
        // A record written before the totals were kept counts its last invocation.
        let old = r#"{"kind": "policy", "label": "x", "config": null, "seconds": 10.0,
            "resumed": true, "result": null}"#;
        std::fs::write(dir.join(STAGE_FILE), old).expect("write");
        let r = read_record(dir).expect("an old record").expect("a record");
        assert_eq!((r.spent(), r.invocations), (10.0, None));
    }
}
