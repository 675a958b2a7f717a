//! `cargo bench -p ec-kernels`: the fused kernels at the sizes of the paper's denoiser (batch 32,
//! 245 tokens, width 256, 8 heads) and of the reference conv net, forward + backward, each next
//! to the composed candle ops it replaces.

use candle_core::{DType, Device, Result, Tensor, Var};
use criterion::{Criterion, criterion_group, criterion_main};

fn randn(dims: &[usize]) -> Var {
    Var::from_tensor(&Tensor::randn(0f32, 1.0, dims, &Device::Cpu).expect("randn")).expect("var")
}

/// Forward, then backward of `sum(y ⊙ w)`.
fn fwd_bwd(y: Result<Tensor>) {
    let y = y.expect("forward");
    let w = y.ones_like().expect("ones");
    std::hint::black_box((y * w).expect("mul").sum_all().expect("sum").backward().expect("bwd"));
}

fn denoiser_ops(c: &mut Criterion) {
    let (b, n, h, d, heads) = (32, 49, 5, 256, 8);
    let x = randn(&[b, n, h, d]);
    let per = randn(&[b, h, d]);
    let w = randn(&[4 * d, d]);
    let bias = randn(&[4 * d]);
    let qkv = randn(&[b, n * h, 3 * d]);
    let mut g = c.benchmark_group("denoiser ops (paper size), fwd+bwd");
    g.sample_size(10);
    for (name, fused) in [("fused", true), ("candle", false)] {
        g.bench_function(format!("linear 256→1024 + bias [{name}]"), |bn| {
            bn.iter(|| {
                fwd_bwd(if fused {
                    ec_kernels::linear(&x, &w, Some(&bias))
                } else {
                    ec_kernels::linear_reference(&x, &w, Some(&bias))
                })
            })
        });
        g.bench_function(format!("attention 245 tokens, 8 heads [{name}]"), |bn| {
            bn.iter(|| {
                fwd_bwd(if fused {
                    ec_kernels::attention(&qkv, heads)
                } else {
                    ec_kernels::attention_reference(&qkv, heads)
                })
            })
        });
        g.bench_function(format!("ln_modulate [{name}]"), |bn| {
            bn.iter(|| {
                fwd_bwd(if fused {
                    ec_kernels::ln_modulate(&x, &per, &per, 1e-6)
                } else {
                    ec_kernels::ln_modulate_reference(&x, &per, &per, 1e-6)
                })
            })
        });
        let z = randn(&[b * n * h, 4 * d]);
        g.bench_function(format!("bias_gelu [{name}]"), |bn| {
            bn.iter(|| {
                fwd_bwd(if fused {
                    ec_kernels::bias_gelu(&z, &bias)
                } else {
                    ec_kernels::bias_gelu_reference(&z, &bias)
                })
            })
        });
    }
    g.finish();
}

fn conv_ops(c: &mut Criterion) {
    let mut g = c.benchmark_group("conv2d 3→32, k3 s2 p1, batch 32, fwd+bwd");
    g.sample_size(10);
    for res in [64usize, 128] {
        let x = randn(&[32, 3, res, res]);
        let w = randn(&[32, 3, 3, 3]);
        let b = Var::zeros(32, DType::F32, &Device::Cpu).expect("zeros");
        for (name, fused) in [("fused", true), ("candle", false)] {
            g.bench_function(format!("{res}px [{name}]"), |bn| {
                bn.iter(|| {
                    fwd_bwd(if fused {
                        ec_kernels::conv2d(&x, &w, Some(&b), 2, 1)
                    } else {
                        ec_kernels::conv2d_reference(&x, &w, Some(&b), 2, 1)
                    })
                })
            });
        }
    }
    g.finish();
}

criterion_group!(benches, denoiser_ops, conv_ops);
criterion_main!(benches);
