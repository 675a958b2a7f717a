//! Times the fused kernels and the matmuls around them at a given size (development aid).
//! `cargo run --release -p ec-kernels --example parts -- B T D HEADS`
use std::time::Instant;

use candle_core::{DType, Device, Result, Tensor, Var};

fn cpu_seconds() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: a valid out-pointer.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// Wall time and CPU time per call (CPU time is what contention does not inflate).
fn time<F: FnMut() -> Result<()>>(what: &str, flops: f64, mut f: F) -> Result<()> {
    f()?;
    let n = 5;
    let (t0, c0) = (Instant::now(), cpu_seconds());
    for _ in 0..n {
        f()?;
    }
    let s = t0.elapsed().as_secs_f64() / n as f64;
    let c = (cpu_seconds() - c0) / n as f64;
    println!(
        "{what:<34} wall {:>8.2} ms  cpu {:>8.2} ms  {:>6.1} GFLOP/cpu-s",
        s * 1e3,
        c * 1e3,
        flops / c / 1e9
    );
    Ok(())
}

fn main() -> Result<()> {
    let args: Vec<usize> = std::env::args().skip(1).map(|a| a.parse().expect("number")).collect();
    if args.len() == 1 {
        // Square SGEMM of side n: the kernel's throughput alone.
        let n = args[0];
        let a = Tensor::randn(0f32, 1., (n, n), &Device::Cpu)?;
        let b = Tensor::randn(0f32, 1., (n, n), &Device::Cpu)?;
        let fl = 2.0 * (n as f64).powi(3);
        time("ec_kernels::linear n³", fl, || ec_kernels::linear(&a, &b, None).map(|_| ()))?;
        time("candle matmul n³", fl, || a.matmul(&b.t()?).map(|_| ()))?;
        return Ok(());
    }
    let [b, t, d, heads] = args[..] else { panic!("B T D HEADS") };
    let dev = Device::Cpu;
    let rows = b * t;
    let x = Tensor::randn(0f32, 1., (rows, d), &dev)?;
    let w = Var::randn(0f32, 0.02, (3 * d, d), &dev)?;
    let w4 = Var::randn(0f32, 0.02, (4 * d, d), &dev)?;
    let f = 2.0 * rows as f64 * d as f64;
    time("matmul x·Wqkvᵀ [R,D]x[D,3D]", f * 3.0 * d as f64, || x.matmul(&w.t()?).map(|_| ()))?;
    let wt = w4.t()?.contiguous()?;
    time("matmul x·W1ᵀ contiguous rhs", f * 4.0 * d as f64, || x.matmul(&wt).map(|_| ()))?;
    let xs = x.flatten_all()?.to_vec1::<f32>()?;
    let ws = wt.flatten_all()?.to_vec1::<f32>()?;
    let mut out = vec![0f32; rows * 4 * d];
    for (name, par) in [
        ("gemm direct rayon(2)", gemm::Parallelism::Rayon(2)),
        ("gemm direct none", gemm::Parallelism::None),
    ] {
        time(name, f * 4.0 * d as f64, || {
            unsafe {
                gemm::gemm(
                    rows,
                    4 * d,
                    d,
                    out.as_mut_ptr(),
                    1,
                    (4 * d) as isize,
                    false,
                    xs.as_ptr(),
                    1,
                    d as isize,
                    ws.as_ptr(),
                    1,
                    (4 * d) as isize,
                    1.0,
                    1.0,
                    false,
                    false,
                    false,
                    par,
                );
            }
            Ok(())
        })?;
    }
    let w4v = w4.as_tensor().clone();
    time("ec_kernels::linear x·W1ᵀ", f * 4.0 * d as f64, || {
        ec_kernels::linear(&x, &w4v, None).map(|_| ())
    })?;
    time("ec_kernels::linear fwd+bwd", 3.0 * f * 4.0 * d as f64, || {
        let y = ec_kernels::linear(xv_early(&x)?.as_tensor(), &w4, None)?;
        y.sum_all()?.backward().map(|_| ())
    })?;
    time("matmul x·W1ᵀ [R,D]x[D,4D]", f * 4.0 * d as f64, || x.matmul(&w4.t()?).map(|_| ()))?;
    let xv = Var::from_tensor(&x)?;
    time("matmul fwd+bwd [R,D]x[D,4D]", 3.0 * f * 4.0 * d as f64, || {
        let y = xv.as_tensor().matmul(&w4.t()?)?;
        y.sum_all()?.backward().map(|_| ())
    })?;
    let qkv = Var::from_tensor(&Tensor::randn(0f32, 1., (b, t, 3 * d), &dev)?)?;
    let af = 4.0 * (b * t * t * d) as f64;
    time("attention fwd", af, || ec_kernels::attention(&qkv, heads).map(|_| ()))?;
    let g = Tensor::randn(0f32, 1., (b, t, d), &dev)?;
    time("attention fwd+bwd", 3.0 * af, || {
        let y = ec_kernels::attention(&qkv, heads)?;
        (y * &g)?.sum_all()?.backward().map(|_| ())
    })?;
    let z = Var::from_tensor(&Tensor::randn(0f32, 1., (rows, 4 * d), &dev)?)?;
    let bias = Var::zeros(4 * d, DType::F32, &dev)?;
    time("bias_gelu fwd+bwd [R,4D]", 0.0, || {
        ec_kernels::bias_gelu(&z, &bias)?.sum_all()?.backward().map(|_| ())
    })?;
    let x4 = Var::from_tensor(&x.reshape((b, t / 5, 5, d))?)?;
    let sc = Var::zeros((b, 5, d), DType::F32, &dev)?;
    time("ln_modulate fwd+bwd", 0.0, || {
        ec_kernels::ln_modulate(&x4, &sc, &sc, 1e-6)?.sum_all()?.backward().map(|_| ())
    })?;
    time("gated_residual fwd+bwd", 0.0, || {
        ec_kernels::gated_residual(&x4, &x4, &sc)?.sum_all()?.backward().map(|_| ())
    })?;
    let _ = DType::F32;
    Ok(())
}

fn xv_early(x: &Tensor) -> Result<Var> {
    Var::from_tensor(x)
}
