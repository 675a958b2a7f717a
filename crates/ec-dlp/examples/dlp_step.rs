//! Times a training step (forward + backward) and deterministic encoding at a preset:
//! `RAYON_NUM_THREADS=2 CANDLE_NUM_THREADS=1 cargo run -p ec-dlp --example dlp_step -- cpu [batch] [iters] [fused|reference]`.
//!
//! Like `xtask`, it uses mimalloc without purging (freed tensors are reused, not re-faulted);
//! `CANDLE_NUM_THREADS=1` keeps candle's own element-wise pool from spinning against rayon's.

use candle_core::{DType, Device, Tensor};
use candle_nn::VarMap;
use ec_dlp::{Config, Dlp, Kernels, Phase, loss::elbo, seeded_var_builder};
use rand::SeedableRng;
use std::time::Instant;

#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// `mi_option_purge_delay` in mimalloc v2's `mi_option_e` (libmimalloc-sys 0.1.49, pinned).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

fn main() -> candle_core::Result<()> {
    // SAFETY: first thing in `main`, before any other thread exists.
    unsafe { libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, -1) };
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: as above, no other thread exists yet.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", "1") };
    }
    let args: Vec<String> = std::env::args().collect();
    let mut cfg = Config::preset(args.get(1).map_or("cpu", |s| s.as_str()))
        .map_err(candle_core::Error::msg)?;
    if let Some(b) = args.get(2) {
        cfg.batch = b.parse().map_err(candle_core::Error::wrap)?;
    }
    let iters: usize =
        args.get(3).map_or(Ok(4), |s| s.parse()).map_err(candle_core::Error::wrap)?;
    let kernels = match args.get(4).map(|s| s.as_str()) {
        None | Some("fused") => Kernels::Fused,
        Some("reference") => Kernels::Reference,
        Some(k) => candle_core::bail!("kernels must be fused or reference, got {k}"),
    };
    let dev = Device::Cpu;
    let vm = VarMap::new();
    let model = Dlp::with_kernels(&cfg, seeded_var_builder(&vm, 0, DType::F32, &dev), kernels)?;
    let n: usize = vm.all_vars().iter().map(|v| v.elem_count()).sum();
    println!("params {n}, {kernels:?} kernels");
    let cpu0 = cpu_seconds();
    let r = cfg.image_size;
    let x = Tensor::rand(0f32, 1.0, (cfg.batch, 3, r, r), &dev)?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    for phase in [Phase { warmup: true, noisy: true }, Phase::NORMAL] {
        for it in 0..iters {
            let t0 = Instant::now();
            let o = model.forward(&x, phase, Some(&mut rng))?;
            let l = elbo(&cfg, &x, &o, phase)?;
            let t1 = Instant::now();
            let g = l.total.backward()?;
            let t2 = Instant::now();
            drop(g);
            if it > 0 || iters == 1 {
                println!(
                    "{phase:?} batch {}: fwd {:.0} ms, bwd {:.0} ms, step {:.0} ms",
                    cfg.batch,
                    (t1 - t0).as_secs_f64() * 1e3,
                    (t2 - t1).as_secs_f64() * 1e3,
                    (t2 - t0).as_secs_f64() * 1e3
                );
            }
        }
    }
    let steps = 2 * iters;
    println!(
        "process CPU time per step (all threads, mean over all {steps} steps): {:.0} ms",
        (cpu_seconds() - cpu0) * 1e3 / steps as f64
    );
    let t0 = Instant::now();
    let reps = 3;
    for _ in 0..reps {
        model.encode(&x)?;
    }
    let dt = t0.elapsed().as_secs_f64();
    println!("encode: {:.1} images/s", (reps * cfg.batch) as f64 / dt);
    Ok(())
}

/// CPU time of the whole process (all threads), in seconds: comparable across runs when other
/// processes load the machine.
fn cpu_seconds() -> f64 {
    let mut ts = Timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: a valid clock id and a pointer to a timespec-shaped struct.
    unsafe { clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

#[repr(C)]
struct Timespec {
    tv_sec: i64,
    tv_nsec: i64,
}

const CLOCK_PROCESS_CPUTIME_ID: i32 = 2;

unsafe extern "C" {
    fn clock_gettime(clk: i32, ts: *mut Timespec) -> i32;
}
