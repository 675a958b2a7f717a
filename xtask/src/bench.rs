//! `bench`: throughput measurements printed as a table or JSON.

use anyhow::{Result, bail};
use clap::{Args, ValueEnum};
use ec_data::env::BatchEnv;
use ec_sim_push::random::RandomPolicy;
use ec_sim_push::{PushBatch, PushEnvConfig, Task};
use std::time::Instant;

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum BenchWhat {
    /// Batched environment steps per second (random actions), PushCube and PushT.
    Env,
    /// Rendered two-view observations per second (PushCube with 3 cubes, 128 and 64 px).
    Render,
}

#[derive(Args, Debug)]
pub struct BenchArgs {
    #[arg(value_enum)]
    pub what: BenchWhat,
    /// Environments stepped in parallel.
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Steps per environment to time (after one warm-up episode reset).
    #[arg(long, default_value_t = 50)]
    pub steps: usize,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

pub fn bench(a: BenchArgs) -> Result<()> {
    match a.what {
        BenchWhat::Env => bench_env(&a),
        BenchWhat::Render => bench_render(&a),
    }
}

fn bench_env(a: &BenchArgs) -> Result<()> {
    if a.batch == 0 || a.steps == 0 {
        bail!("--batch and --steps must be ≥ 1");
    }
    let threads = rayon::current_num_threads();
    let mut rows = Vec::new();
    for (task, n) in
        [(Task::PushCube, 1), (Task::PushCube, 3), (Task::PushCube, 6), (Task::PushT, 3)]
    {
        let cfg = PushEnvConfig::new(task, n);
        let mut envs = PushBatch::new(&cfg, a.batch)?;
        let seeds: Vec<u64> = (0..a.batch as u64).collect();
        let t_reset = Instant::now();
        envs.reset(&seeds)?;
        let reset_s = t_reset.elapsed().as_secs_f64() / a.batch as f64;
        let mut pols: Vec<RandomPolicy> = seeds.iter().map(|&s| RandomPolicy::new(s)).collect();
        let t0 = Instant::now();
        for _ in 0..a.steps {
            let actions: Vec<f32> = pols.iter_mut().flat_map(|p| p.act()).collect();
            envs.step(&actions)?;
        }
        let secs = t0.elapsed().as_secs_f64();
        let sps = (a.steps * a.batch) as f64 / secs;
        rows.push(serde_json::json!({
            "env": task.name(), "objects": n, "batch": a.batch, "threads": threads,
            "env_steps_per_s": sps,
            "physics_steps_per_s": sps * cfg.physics.steps_per_action as f64,
            "reset_ms": reset_s * 1e3,
        }));
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!(
            "environment throughput: {} envs batched, {} rayon threads, random actions",
            a.batch, threads
        );
        println!(
            "{:<10} {:>7} {:>14} {:>18} {:>10}",
            "env", "objects", "env steps/s", "physics steps/s", "reset ms"
        );
        for r in &rows {
            println!(
                "{:<10} {:>7} {:>14.0} {:>18.0} {:>10.2}",
                r["env"].as_str().unwrap_or("?"),
                r["objects"].as_u64().unwrap_or(0),
                r["env_steps_per_s"].as_f64().unwrap_or(0.0),
                r["physics_steps_per_s"].as_f64().unwrap_or(0.0),
                r["reset_ms"].as_f64().unwrap_or(0.0)
            );
        }
    }
    Ok(())
}

fn bench_render(a: &BenchArgs) -> Result<()> {
    if a.batch == 0 || a.steps == 0 {
        bail!("--batch and --steps must be ≥ 1");
    }
    // Real scenes: PushCube with 3 cubes after a few random steps (ground, table, pedestal,
    // 3 cubes and the 14 boxes of the arm and gripper).
    let cfg = PushEnvConfig::new(Task::PushCube, 3);
    let mut envs = PushBatch::new(&cfg, a.batch)?;
    envs.reset(&(0..a.batch as u64).collect::<Vec<_>>())?;
    let mut pols: Vec<RandomPolicy> = (0..a.batch as u64).map(RandomPolicy::new).collect();
    for _ in 0..3 {
        let actions: Vec<f32> = pols.iter_mut().flat_map(|p| p.act()).collect();
        envs.step(&actions)?;
    }
    let scenes: Vec<_> = envs.envs().iter().map(|e| e.scene()).collect();
    let mut rows = Vec::new();
    for res in [128u32, 64] {
        let mut opts = ec_render::RendererOptions::paper(res);
        opts.max_batch = a.batch;
        let mut r = ec_render::Renderer::new(opts)?;
        r.render(&scenes)?; // warm-up: pipeline creation, buffer allocation
        let t0 = Instant::now();
        for _ in 0..a.steps {
            std::hint::black_box(r.render(&scenes)?);
        }
        let secs = t0.elapsed().as_secs_f64();
        let info = r.adapter_info();
        rows.push(serde_json::json!({
            "resolution": res, "views": 2, "batch": a.batch, "boxes_per_scene": scenes[0].boxes.len(),
            "observations_per_s": (a.steps * a.batch) as f64 / secs,
            "adapter": info.name, "backend": format!("{:?}", info.backend),
        }));
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!("render throughput: {} scenes batched, 2 views, 2× supersampling", a.batch);
        println!(
            "{:>10} {:>8} {:>22} {:>10}  adapter",
            "resolution", "boxes", "observations/s", "backend"
        );
        for r in &rows {
            println!(
                "{:>10} {:>8} {:>22.0} {:>10}  {}",
                r["resolution"].as_u64().unwrap_or(0),
                r["boxes_per_scene"].as_u64().unwrap_or(0),
                r["observations_per_s"].as_f64().unwrap_or(0.0),
                r["backend"].as_str().unwrap_or("?"),
                r["adapter"].as_str().unwrap_or("?")
            );
        }
    }
    Ok(())
}
