//! The kitchen environment's verbs (`ec-kitchen`): `collect --env kitchen`,
//! `expert-eval --env kitchen` and `bench kitchen`, and the kitchen's camera.

use crate::bench::BenchArgs;
use crate::collect::{CollectArgs, ExpertEvalArgs, PolicyName, bar};
use anyhow::{Context, Result, bail};
use ec_data::env::BatchEnv;
use ec_data::metrics::MetricsSummary;
use ec_data::seeds::SeedDomain;
use ec_kitchen::rollout::{self, Existing, PolicyKind, RandomPolicy};
use ec_kitchen::{KitchenBatch, KitchenConfig};
use ec_render::{Camera, Renderer, RendererOptions, SceneRenderer};
use glam::Vec3;
use std::time::Instant;

/// The kitchen's single fixed view (the original renders one view): behind and above the
/// robot's right shoulder, looking at the counter, so the cabinets, microwave, stove and
/// switch are all in the image.
pub fn kitchen_camera() -> Camera {
    Camera {
        name: "kitchen".to_owned(),
        eye: Vec3::new(-0.85, -0.20, 1.95),
        target: Vec3::new(0.62, 0.05, 1.12),
        up: Vec3::Z,
        fov_y_deg: 48.0,
    }
}

/// A renderer of the kitchen view at `resolution` (2× supersampling).
pub fn renderer(resolution: u32, max_batch: usize) -> Result<Renderer> {
    Renderer::new(RendererOptions {
        resolution,
        supersample: 2,
        cameras: vec![kitchen_camera()],
        max_batch: max_batch.max(1),
    })
    .with_context(|| format!("creating the kitchen renderer at {resolution}×{resolution}"))
}

fn config(episode_len: Option<usize>) -> Result<KitchenConfig> {
    let mut cfg = KitchenConfig::default();
    if let Some(l) = episode_len {
        cfg.episode_len = l;
    }
    cfg.validate()?;
    Ok(cfg)
}

/// `collect --env kitchen`.
pub fn collect(a: CollectArgs) -> Result<()> {
    if a.action_noise != 0.0 {
        bail!("--action-noise is implemented for PushCube and PushT only, not for --env kitchen");
    }
    refuse_expert_order(a.expert_order)?;
    let cfg = config(a.env.episode_len)?;
    if a.episodes == 0 {
        bail!("--episodes must be ≥ 1");
    }
    let mut renderer = a.images.map(|res| renderer(res, a.batch)).transpose()?;
    let policy = match a.policy {
        PolicyName::Expert => PolicyKind::Expert,
        PolicyName::Random => PolicyKind::Random,
    };
    let pb = bar(a.episodes, &format!("collect {} kitchen", policy.name()));
    let t0 = Instant::now();
    let existing = if a.overwrite { Existing::Overwrite } else { Existing::Refuse };
    let metrics = rollout::collect_dataset(
        &cfg,
        policy,
        a.episodes,
        a.seed,
        a.batch,
        &a.out,
        existing,
        renderer.as_mut().map(|r| r as &mut dyn SceneRenderer),
        |k| pb.set_position(k as u64),
    )
    .with_context(|| format!("collecting into {}", a.out.display()))?;
    pb.finish();
    let secs = t0.elapsed().as_secs_f64();
    let m = MetricsSummary::from_episodes(&metrics).context("no episodes")?;
    println!("wrote {} kitchen episodes to {} in {:.1} s", metrics.len(), a.out.display(), secs);
    print!("{}", m.to_table());
    Ok(())
}

/// The kitchen expert has its own task order: `--expert-order` other than `random` is refused.
fn refuse_expert_order(o: crate::collect::OrderName) -> Result<()> {
    if o != crate::collect::OrderName::Random {
        bail!("--expert-order is implemented for PushCube only, not for --env kitchen");
    }
    Ok(())
}

/// `expert-eval --env kitchen`: goals reached (tasks completed out of 4) per episode.
pub fn expert_eval(a: ExpertEvalArgs) -> Result<()> {
    refuse_expert_order(a.expert_order)?;
    let cfg = config(a.env.episode_len)?;
    if a.episodes == 0 {
        bail!("--episodes must be ≥ 1");
    }
    let seeds = rollout::seeds_for(SeedDomain::Eval, a.seed, a.episodes);
    let pb = bar(a.episodes, "expert-eval kitchen");
    if a.json {
        pb.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let mut metrics = Vec::with_capacity(a.episodes);
    let mut lens = Vec::with_capacity(a.episodes);
    let mut records = Vec::with_capacity(a.episodes);
    let t0 = Instant::now();
    rollout::run_episodes(&cfg, PolicyKind::Expert, &seeds, a.batch, None, |r| {
        metrics.push(r.metrics);
        lens.push(r.len as f64);
        records.push(r.expert.unwrap_or_default());
        pb.set_position(metrics.len() as u64);
        Ok(())
    })?;
    pb.finish_and_clear();
    let secs = t0.elapsed().as_secs_f64();
    let m = MetricsSummary::from_episodes(&metrics).context("no episodes")?;
    let goals = m.tasks_completed.context("kitchen metrics have tasks_completed")?;
    let len = ec_data::metrics::MeanStd::of(&lens).context("no episodes")?;
    let int_lens: Vec<usize> = lens.iter().map(|&l| l as usize).collect();
    let per_task = rollout::task_breakdown(&records, &int_lens);
    if a.json {
        let out = serde_json::json!({
            "env": "kitchen", "episodes": a.episodes, "seed": a.seed,
            "tasks_per_episode": cfg.tasks_per_episode, "episode_cap": cfg.episode_len,
            "goals_reached": goals, "episode_len": len, "seconds": secs, "summary": m,
            "per_task": per_task,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "expert on kitchen, {} episodes of ≤ {} steps, {} tasks each ({:.1} s):",
            a.episodes, cfg.episode_len, cfg.tasks_per_episode, secs
        );
        println!(
            "goals reached    {:>8.4} ± {:<8.4} of {}; episode length {:.1} ± {:.1} steps",
            goals.mean, goals.std, cfg.tasks_per_episode, len.mean, len.std
        );
        print!("{}", m.to_table());
        print_breakdown(&per_task);
    }
    Ok(())
}

/// The per-task table of `expert-eval --env kitchen`: requested, done (by the first attempt of
/// the skill, its retry, or incidentally), steps from the skill's start to done, and failures
/// (gave up after the retry, time-out while on the task, time-out before reaching it).
fn print_breakdown(rows: &[rollout::TaskBreakdown]) {
    println!(
        "{:<14} {:>9} {:>9} {:>6} {:>6} {:>6} {:>14} {:>8} {:>8} {:>8}",
        "task",
        "requested",
        "completed",
        "1st",
        "retry",
        "other",
        "steps to done",
        "gave up",
        "t/o on",
        "t/o before"
    );
    for b in rows {
        let st = b
            .steps_to_complete
            .map(|m| format!("{:.1} ± {:.1}", m.mean, m.std))
            .unwrap_or_else(|| "-".into());
        println!(
            "{:<14} {:>9} {:>9} {:>6} {:>6} {:>6} {:>14} {:>8} {:>8} {:>8}",
            b.task,
            b.requested,
            b.completed,
            b.first_attempt,
            b.on_retry,
            b.incidental,
            st,
            b.failures.gave_up,
            b.failures.timeout_in_progress,
            b.failures.timeout_not_started
        );
    }
}

/// `bench kitchen`: batched environment steps per second with random actions, without
/// rendering and with the kitchen view rendered every step at 128 and 64 px.
pub fn bench(a: &BenchArgs) -> Result<()> {
    if a.batch == 0 || a.steps == 0 {
        bail!("--batch and --steps must be ≥ 1");
    }
    let cfg = KitchenConfig::default();
    let threads = rayon::current_num_threads();
    let mut rows = Vec::new();
    for res in [None, Some(128u32), Some(64)] {
        let mut envs = KitchenBatch::new(&cfg, a.batch)?;
        let seeds: Vec<u64> = (0..a.batch as u64).collect();
        let t_reset = Instant::now();
        envs.reset_episodes(&seeds)?;
        let reset_ms = t_reset.elapsed().as_secs_f64() * 1e3 / a.batch as f64;
        let mut pols: Vec<RandomPolicy> = seeds.iter().map(|&s| RandomPolicy::new(s)).collect();
        let mut r = res.map(|res| renderer(res, a.batch)).transpose()?;
        if let Some(r) = r.as_mut() {
            let scenes: Vec<_> = envs.envs().iter().map(|e| e.scene()).collect();
            r.render(&scenes)?; // warm-up
        }
        // Steps stay within one episode (random actions never finish the tasks early).
        let steps = a.steps.min(cfg.episode_len);
        let t0 = Instant::now();
        for _ in 0..steps {
            if let Some(r) = r.as_mut() {
                let scenes: Vec<_> = envs.envs().iter().map(|e| e.scene()).collect();
                std::hint::black_box(r.render(&scenes)?);
            }
            let actions: Vec<f32> = pols.iter_mut().flat_map(|p| p.act()).collect();
            envs.step(&actions)?;
        }
        let secs = t0.elapsed().as_secs_f64();
        let sps = (steps * a.batch) as f64 / secs;
        rows.push(serde_json::json!({
            "env": "kitchen", "render": res, "batch": a.batch, "threads": threads,
            "env_steps_per_s": sps,
            "physics_steps_per_s": sps * cfg.physics.steps_per_action as f64,
            "reset_ms": reset_ms,
        }));
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!(
            "kitchen throughput: {} envs batched, {} rayon threads, random actions, 40 rapier steps per env step",
            a.batch, threads
        );
        println!(
            "{:<14} {:>14} {:>18} {:>10}",
            "render", "env steps/s", "physics steps/s", "reset ms"
        );
        for r in &rows {
            let render = match r["render"].as_u64() {
                Some(p) => format!("{p}×{p}, 1 view"),
                None => "none".to_string(),
            };
            println!(
                "{:<14} {:>14.1} {:>18.0} {:>10.2}",
                render,
                r["env_steps_per_s"].as_f64().unwrap_or(0.0),
                r["physics_steps_per_s"].as_f64().unwrap_or(0.0),
                r["reset_ms"].as_f64().unwrap_or(0.0)
            );
        }
    }
    Ok(())
}
