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
    /// The EC-Diffuser denoiser: training step (batch 32, forward + backward + Adam) and T=5
    /// sampling at batch 1 and 96, at the paper and CPU configurations (2 views × 24 particles
    /// × 10 features, horizon 5), as `shared/bench/torch_ecdiffuser_ref.py` measures PyTorch;
    /// also an optimiser step of two micro-batches of 16 (their passes side by side).
    Denoiser,
    /// Kitchen environment steps per second (random actions), without and with rendering.
    Kitchen,
    /// The 4-layer conv net of `shared/bench/torch_cnn_ref.py` (3→32→64→128→256, k3 s2 p1,
    /// ReLU, loss mean(y²), batch 32) at 64 and 128 px: forward and forward + backward, with
    /// our kernels or (`--kernels reference`) candle's conv2d.
    Conv,
    /// DLP: training step (forward + backward + Adam, the preset's batch, normal phase) and
    /// deterministic encoding throughput, at the CPU (64 px) and paper (128 px) presets.
    Dlp,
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
    /// `bench denoiser`: which configurations (paper, cpu).
    #[arg(long, value_delimiter = ',', default_value = "cpu")]
    pub configs: Vec<String>,
    /// `bench denoiser` and `bench conv`: our fused kernels (default) or candle's ops.
    #[arg(long, value_enum, default_value = "fused")]
    pub kernels: KernelChoice,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum KernelChoice {
    Fused,
    Reference,
}

/// Median wall time of `iters` calls after one warm-up call.
fn median_seconds(iters: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut ts = Vec::with_capacity(iters);
    for _ in 0..iters.max(1) {
        let t0 = Instant::now();
        f()?;
        ts.push(t0.elapsed().as_secs_f64());
    }
    ts.sort_by(f64::total_cmp);
    Ok(ts[ts.len() / 2])
}

fn bench_conv(a: &BenchArgs) -> Result<()> {
    use candle_core::{DType, Tensor, Var};
    let iters = a.steps.clamp(1, 20);
    let mut layers = Vec::new();
    let mut c = 3;
    for (i, o) in [32usize, 64, 128, 256].into_iter().enumerate() {
        let bound = 1.0 / ((c * 9) as f64).sqrt();
        let w = Var::from_tensor(&seeded_uniform(&[o, c, 3, 3], bound, i as u64)?)?;
        let b = Var::from_tensor(&seeded_uniform(&[o], bound, 10 + i as u64)?)?;
        layers.push((w, b));
        c = o;
    }
    let net = |x: &Tensor, ours: bool| -> candle_core::Result<Tensor> {
        let mut h = x.clone();
        for (w, b) in &layers {
            h = if ours {
                ec_kernels::relu(&ec_kernels::conv2d(&h, w, Some(b), 2, 1)?)?
            } else {
                ec_kernels::conv2d_reference(&h, w, Some(b), 2, 1)?.relu()?
            };
        }
        Ok(h)
    };
    let mut rows = Vec::new();
    for res in [64usize, 128] {
        let x = seeded_uniform(&[32, 3, res, res], 1.0, 99)?;
        let ours = a.kernels == KernelChoice::Fused;
        for (name, ours) in [("ec-kernels", ours), ("candle", ours)]
            .into_iter()
            .filter(|(n, o)| (*n == "ec-kernels") == *o)
        {
            let fwd = median_seconds(iters, || {
                std::hint::black_box(net(&x, ours)?.to_dtype(DType::F32)?);
                Ok(())
            })?;
            let fwd_bwd = median_seconds(iters, || {
                let y = net(&x, ours)?;
                std::hint::black_box(y.sqr()?.mean_all()?.backward()?);
                Ok(())
            })?;
            rows.push(serde_json::json!({
                "kernels": name, "resolution": res, "fwd_s": fwd, "fwd_bwd_s": fwd_bwd,
                "threads": rayon::current_num_threads(),
            }));
        }
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!("conv net 3→32→64→128→256 (k3 s2 p1, ReLU), batch 32, loss mean(y²)");
        println!("{:<11} {:>5} {:>10} {:>14}", "kernels", "px", "fwd s", "fwd+bwd s");
        for r in &rows {
            println!(
                "{:<11} {:>5} {:>10.4} {:>14.4}",
                r["kernels"].as_str().unwrap_or("?"),
                r["resolution"].as_u64().unwrap_or(0),
                r["fwd_s"].as_f64().unwrap_or(0.0),
                r["fwd_bwd_s"].as_f64().unwrap_or(0.0)
            );
        }
    }
    Ok(())
}

/// A reproducible tensor uniform in [−bound, bound).
fn seeded_uniform(dims: &[usize], bound: f64, seed: u64) -> Result<candle_core::Tensor> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let n = dims.iter().product();
    let b = bound as f32;
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-b..b)).collect();
    Ok(candle_core::Tensor::from_vec(v, dims, &candle_core::Device::Cpu)?)
}

pub fn bench(a: BenchArgs) -> Result<()> {
    match a.what {
        BenchWhat::Env => bench_env(&a),
        BenchWhat::Render => bench_render(&a),
        BenchWhat::Denoiser => bench_denoiser(&a),
        BenchWhat::Kitchen => crate::kitchen::bench(&a),
        BenchWhat::Conv => bench_conv(&a),
        BenchWhat::Dlp => bench_dlp(&a),
    }
}

fn bench_dlp(a: &BenchArgs) -> Result<()> {
    use candle_core::Device;
    let iters = a.steps.clamp(1, 20);
    let dev = Device::Cpu;
    let mut rows = Vec::new();
    for preset in ["cpu", "paper"] {
        let mut cfg = ec_dlp::Config::preset(preset).map_err(anyhow::Error::msg)?;
        // Straight to the normal phase (no warm-up glimpse reconstruction, no noise).
        (cfg.warmup_epochs, cfg.noisy_epochs, cfg.warmup_steps, cfg.noisy_steps) =
            (0, 0, None, None);
        let (vm, model) = ec_dlp::train::new_model(&cfg, 0, &dev)?;
        let mut trainer = ec_dlp::train::Trainer::new(&cfg, &vm, 0)?;
        let r = cfg.image_size;
        let x = seeded_uniform(&[cfg.batch, 3, r, r], 1.0, 5)?.affine(0.5, 0.5)?;
        let train_s = median_seconds(iters, || {
            trainer.train_step(&model, &x)?;
            Ok(())
        })?;
        let enc_s = median_seconds(iters, || {
            std::hint::black_box(model.encode(&x)?);
            Ok(())
        })?;
        rows.push(serde_json::json!({
            "preset": preset, "image_size": r, "batch": cfg.batch,
            "params": ec_transformer::num_parameters(&vm),
            "train_step_s": train_s, "encode_images_per_s": cfg.batch as f64 / enc_s,
            "threads": rayon::current_num_threads(),
        }));
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!("DLP (normal phase), random images");
        println!(
            "{:<7} {:>5} {:>6} {:>10} {:>14} {:>16}",
            "preset", "px", "batch", "params", "train step s", "encode images/s"
        );
        for r in &rows {
            println!(
                "{:<7} {:>5} {:>6} {:>10} {:>14.3} {:>16.1}",
                r["preset"].as_str().unwrap_or("?"),
                r["image_size"].as_u64().unwrap_or(0),
                r["batch"].as_u64().unwrap_or(0),
                r["params"].as_u64().unwrap_or(0),
                r["train_step_s"].as_f64().unwrap_or(0.0),
                r["encode_images_per_s"].as_f64().unwrap_or(0.0)
            );
        }
    }
    Ok(())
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

fn bench_denoiser(a: &BenchArgs) -> Result<()> {
    use candle_core::{DType, Device, Tensor};
    use ec_diffusion::train::{TrainConfig, Trainer};
    let dev = Device::Cpu;
    let iters = a.steps.clamp(1, 20);
    let mut rows = Vec::new();
    for name in &a.configs {
        let cfg = match name.as_str() {
            "paper" => ec_transformer::Config::paper(3, 2, 24, 10),
            "cpu" => ec_transformer::Config::cpu(3, 2, 24, 10),
            other => bail!("unknown denoiser config '{other}': expected paper or cpu"),
        };
        let varmap = candle_nn::VarMap::new();
        let kernels = match a.kernels {
            KernelChoice::Fused => ec_transformer::Kernels::Fused,
            KernelChoice::Reference => ec_transformer::Kernels::Reference,
        };
        let mut net = ec_transformer::Denoiser::with_kernels(
            &cfg,
            kernels,
            ec_transformer::seeded_var_builder(&varmap, 0, DType::F32, &dev),
        )?;
        let diffusion = ec_diffusion::Diffusion::new(
            ec_diffusion::DiffusionConfig::paper(cfg.horizon, 3, 480),
            &dev,
        )?;
        // One training step = one batch of 32 (the PyTorch reference's unit), no accumulation.
        let tcfg = TrainConfig { accumulate: 1, ..TrainConfig::paper() };
        let mut trainer = Trainer::new(tcfg, &varmap)?;
        let data = synthetic_windows(cfg.horizon)?;
        // The same statistic and counts as `torch_ecdiffuser_ref.py`: the median of `iters`
        // training steps, of 4 × `iters` batch-1 samples and of `iters` batch-96 samples,
        // each after one warm-up call.
        let train_s = median_seconds(iters, || {
            trainer.train_step(&diffusion, &net, &data, &dev)?;
            Ok(())
        })?;
        // The quick preset's step: two micro-batches of 16, whose passes run side by side.
        let tcfg2 = TrainConfig { batch: 16, accumulate: 2, ..TrainConfig::paper() };
        let mut trainer2 = Trainer::new(tcfg2, &varmap)?;
        let train2_s = median_seconds(iters, || {
            trainer2.train_step(&diffusion, &net, &data, &dev)?;
            Ok(())
        })?;
        // Sampling runs as a loaded policy does, on frozen weights.
        net.freeze_weights()?;
        let mut sample = Vec::new();
        for (b, n) in [(1usize, 4 * iters), (96, iters)] {
            let state = Tensor::zeros((b, 480), DType::F32, &dev)?;
            let mut seed = 0u64;
            sample.push(median_seconds(n, || {
                seed += 1;
                std::hint::black_box(diffusion.sample_ddpm(&net, &state, &state, seed)?);
                Ok(())
            })?);
        }
        rows.push(serde_json::json!({
            "config": name, "params": ec_transformer::num_parameters(&varmap),
            "train_step_s": train_s, "train_step_2x16_s": train2_s,
            "sample_b1_s": sample[0], "sample_b96_s": sample[1],
            "threads": rayon::current_num_threads(), "kernels": format!("{:?}", a.kernels),
        }));
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
    } else {
        println!(
            "denoiser, 2 views × 24 particles × 10 features, horizon 5 (245 tokens), batch 32"
        );
        println!(
            "{:<8} {:>11} {:>14} {:>16} {:>16} {:>17}",
            "config",
            "params",
            "train step s",
            "train 2×16 s",
            "sample T=5 b1 s",
            "sample T=5 b96 s"
        );
        for r in &rows {
            println!(
                "{:<8} {:>11} {:>14.3} {:>16.3} {:>16.3} {:>17.3}",
                r["config"].as_str().unwrap_or("?"),
                r["params"].as_u64().unwrap_or(0),
                r["train_step_s"].as_f64().unwrap_or(0.0),
                r["train_step_2x16_s"].as_f64().unwrap_or(0.0),
                r["sample_b1_s"].as_f64().unwrap_or(0.0),
                r["sample_b96_s"].as_f64().unwrap_or(0.0)
            );
        }
    }
    Ok(())
}

/// A small in-memory dataset of random particle windows for the denoiser benchmark.
fn synthetic_windows(horizon: usize) -> Result<ec_diffusion::windows::Windows> {
    use ec_data::dataset::{DatasetSpec, DatasetWriter, EpisodeRecord, FieldSpec};
    use rand::{Rng, SeedableRng};
    let dir = std::env::temp_dir().join(format!("ec-bench-windows-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let spec = DatasetSpec {
        env: serde_json::Value::Null,
        policy: "synthetic".into(),
        seed: 0,
        max_len: 20,
        episodes_per_shard: 8,
        fields: vec![
            FieldSpec::step_f32("particles", vec![48, 10]),
            FieldSpec::episode_f32("goal_particles", vec![48, 10]),
            FieldSpec::step_f32("actions", vec![3]),
        ],
        extra: serde_json::Value::Null,
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let mut w = DatasetWriter::create(&dir, spec)?;
    for e in 0..8u64 {
        let mut v = |n: usize| (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect::<Vec<f32>>();
        w.push(
            EpisodeRecord::new(e, 20, true)
                .with("particles", v(20 * 480))
                .with("goal_particles", v(480))
                .with("actions", v(60)),
        )?;
    }
    w.finish()?;
    let ds = ec_data::dataset::Dataset::open(&dir)?;
    let fields = ec_diffusion::windows::WindowFields {
        entities: "particles".into(),
        goal: "goal_particles".into(),
        actions: "actions".into(),
        topk: None,
    };
    let out = ec_diffusion::windows::Windows::load(&ds, &fields, horizon)?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(out)
}
