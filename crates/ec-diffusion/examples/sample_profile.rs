//! Profiling harness: T=5 DDPM sampling of the paper denoiser at a given batch, repeated,
//! for `perf record` (`cargo run -p ec-diffusion --example sample_profile -- [BATCH] [REPS]`).

use candle_core::{DType, Device, Tensor};
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let b: usize = args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(1);
    let reps: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(20);
    let dev = Device::Cpu;
    let cfg = ec_transformer::Config::paper(3, 2, 24, 10);
    let varmap = candle_nn::VarMap::new();
    let mut net = ec_transformer::Denoiser::new(
        &cfg,
        ec_transformer::seeded_var_builder(&varmap, 0, DType::F32, &dev),
    )?;
    net.freeze_weights()?;
    let diffusion = ec_diffusion::Diffusion::new(
        ec_diffusion::DiffusionConfig::paper(cfg.horizon, 3, 480),
        &dev,
    )?;
    let state = Tensor::zeros((b, 480), DType::F32, &dev)?;
    diffusion.sample_ddpm(&net, &state, &state, 0)?;
    let t0 = Instant::now();
    for k in 0..reps {
        std::hint::black_box(diffusion.sample_ddpm(&net, &state, &state, k as u64)?);
    }
    println!("batch {b}: {:.4} s per T=5 sample", t0.elapsed().as_secs_f64() / reps as f64);
    Ok(())
}
