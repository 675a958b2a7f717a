//! `train` and `eval`: the EC-Diffuser policy on ground-truth entities (pixels come with the DLP
//! issue).

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device};
use candle_nn::VarMap;
use clap::{Args, ValueEnum};
use ec_data::dataset::Dataset;
use ec_data::env::BatchEnv;
use ec_data::metrics::MetricsSummary;
use ec_data::seeds::SeedDomain;
use ec_diffusion::policy::{Policy, PolicySpec, PolicySpecParts, Sampler};
use ec_diffusion::train::{TRAINER_STATE, TrainConfig, Trainer};
use ec_diffusion::windows::{WindowFields, Windows};
use ec_diffusion::{Diffusion, DiffusionConfig};
use ec_transformer::{Denoiser, seeded_var_builder};
use indicatif::{ProgressBar, ProgressStyle};
use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Input {
    /// Ground-truth entities (the paper's "ground-truth state" variant).
    Gt,
    /// DLP particles (needs ec-dlp).
    Dlp,
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum NetPreset {
    Cpu,
    Paper,
    PaperLarge,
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
    /// Train on windows starting at most this many steps after an episode's last non-idle
    /// action (the scripted experts idle once done; default: every window, as the original).
    #[arg(long)]
    pub idle_tail: Option<usize>,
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

pub fn train(a: TrainArgs) -> Result<()> {
    if let Input::Dlp = a.input {
        bail!("--input dlp needs DLP particles (issue 'ec-dlp' is not built yet); use --input gt");
    }
    let dev = Device::Cpu;
    let ds = Dataset::open_unverified(&a.data)
        .with_context(|| format!("opening {}", a.data.display()))?;
    let fields = WindowFields::ground_truth();
    let horizon = 5;
    let mut train_cfg = TrainConfig::paper();
    if let Some(lr) = a.lr {
        if !(lr > 0.0 && lr.is_finite()) {
            bail!("--lr must be a positive number, got {lr}");
        }
        train_cfg.lr = lr;
    }
    train_cfg.idle_tail = a.idle_tail;
    let data = Windows::load_with_idle_tail(&ds, &fields, horizon, train_cfg.idle_tail)
        .with_context(|| format!("windows of {}", a.data.display()))?;
    let states = ds.field_spec("states").context("no 'states' field")?.shape.clone();
    let [k, f] = states[..] else { bail!("'states' has shape {states:?}, expected [K, F]") };
    let ad = data.action_dim;
    let mut net_cfg = match a.preset {
        NetPreset::Cpu => ec_transformer::Config::cpu(ad, 1, k, f),
        NetPreset::Paper => ec_transformer::Config::paper(ad, 1, k, f),
        NetPreset::PaperLarge => ec_transformer::Config::paper_large(ad, 1, k, f),
    };
    net_cfg.horizon = horizon;
    let diffusion_cfg = DiffusionConfig::paper(horizon, ad, k * f);
    let diffusion = Diffusion::new(diffusion_cfg.clone(), &dev)?;
    let varmap = VarMap::new();
    let net =
        Denoiser::new(&net_cfg, seeded_var_builder(&varmap, train_cfg.seed, DType::F32, &dev))?;
    std::fs::create_dir_all(&a.out)?;
    let mut trainer = if a.out.join(TRAINER_STATE).exists() {
        let t = Trainer::load(&a.out, &varmap, &dev)?;
        if t.cfg != train_cfg {
            bail!(
                "{} holds a run trained with {:?}; resuming it with {:?} would mix two runs \
                 (pass the same options, or another --out)",
                a.out.display(),
                t.cfg,
                train_cfg
            );
        }
        println!("resuming {} at step {}", a.out.display(), t.step);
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
    });
    // The log keeps only lines up to the checkpoint, so a resumed run's log matches an
    // uninterrupted one.
    let log_path = a.out.join("log.jsonl");
    let kept: Vec<String> = std::fs::read_to_string(&log_path)
        .unwrap_or_default()
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["step"].as_u64())
                .is_some_and(|s| s as usize <= trainer.step)
        })
        .map(str::to_string)
        .collect();
    ec_data::atomic::write_atomic(
        &log_path,
        (kept.join("\n") + if kept.is_empty() { "" } else { "\n" }).as_bytes(),
    )?;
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

#[derive(Args, Debug)]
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
    #[arg(long)]
    pub json: bool,
}

pub fn eval(a: EvalArgs) -> Result<()> {
    let dev = Device::Cpu;
    let mut policy = Policy::load(&a.policy, &dev)?;
    if let Some(k) = a.ddim {
        policy.spec.sampler = Sampler::Ddim(k);
    }
    let cfg = a.env.config()?;
    let batch = a.batch.clamp(1, a.episodes.max(1));
    let mut envs = ec_sim_push::PushBatch::new(&cfg, batch)?;
    let [k, f] = envs.entity_shape();
    if k * f != policy.spec.diffusion.entity_dim {
        bail!(
            "the policy expects {} entity values, {} × {} gives {}×{} = {}",
            policy.spec.diffusion.entity_dim,
            cfg.task.name(),
            cfg.num_objects,
            k,
            f,
            k * f
        );
    }
    let pb = ProgressBar::new(a.episodes as u64);
    if a.json {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let mut metrics = Vec::new();
    let t0 = Instant::now();
    let seeds = ec_sim_push::rollout::seeds_for(SeedDomain::Eval, a.seed, a.episodes);
    for chunk in seeds.chunks(batch) {
        if chunk.len() != envs.num_envs() {
            envs = ec_sim_push::PushBatch::new(&cfg, chunk.len())?;
        }
        envs.reset(chunk)?;
        let goals = envs.goal_entity_states();
        for t in 0..cfg.episode_len {
            let states = envs.entity_states();
            let actions =
                policy.act(&states, &goals, chunk[0] ^ (t as u64).wrapping_mul(0x9e37_79b9))?;
            envs.step(&actions)?;
        }
        metrics.extend(envs.metrics());
        pb.set_position(metrics.len() as u64);
    }
    pb.finish_and_clear();
    let m = MetricsSummary::from_episodes(&metrics).context("no episodes")?;
    let secs = t0.elapsed().as_secs_f64();
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({"policy": a.policy.display().to_string(), "env": cfg.task.name(), "objects": cfg.num_objects, "episodes": a.episodes, "seed": a.seed, "seconds": secs, "summary": m})
            )?
        );
    } else {
        println!(
            "policy {} on {} × {} ({} episodes, {:.1} s):",
            a.policy.display(),
            cfg.task.name(),
            cfg.num_objects,
            a.episodes,
            secs
        );
        print!("{}", m.to_table());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ec_sim_push::rollout::{self, Existing, PolicyKind};
    use ec_sim_push::{PushEnvConfig, Task};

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
            idle_tail: None,
        }
    }

    #[test]
    fn collect_train_resume_eval_end_to_end() {
        let tmp = tempfile::tempdir().expect("tmp");
        let data = tmp.path().join("demos");
        let mut cfg = PushEnvConfig::new(Task::PushCube, 1);
        cfg.episode_len = 6;
        rollout::collect_dataset(
            &cfg,
            PolicyKind::Expert,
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
            json: true,
        };
        eval(args).expect("eval");
        // A policy for 1 cube refuses a 2-cube environment with a clear error.
        let mut bad = EvalArgs { policy: a, ..eval_args_for(2) };
        bad.json = true;
        let e = eval(bad).err().map(|e| e.to_string()).unwrap_or_default();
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
            json: true,
        }
    }
}
