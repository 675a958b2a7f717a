//! GroupNorm with its per-channel affine transform, optionally followed by ReLU (DLP's
//! `ConvBlock`), forward and backward.
//!
//! Composed from candle ops (candle-nn's `GroupNorm`) this is eight broadcast and reduction ops
//! and their mostly single-threaded backward passes over the whole activation; here it is one
//! pass forward and two backward over each (sample, group), in parallel. The backward pass
//! recomputes the group statistics instead of caching them (one extra read of the input).

use candle_core::{CpuStorage, CustomOp3, Error, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use crate::cpu::{SendPtr, f32_slice, with_f32};

/// `GroupNorm(x)·γ + β`, then `max(·, 0)` if `relu`.
///
/// Statistics per (sample, group) over `C / groups` channels and all spatial positions, with the
/// biased variance and `eps` inside the square root (PyTorch's `nn.GroupNorm`).
///
/// # Shapes
/// - `x`: `[B, C, ...]` (rank ≥ 3)
/// - `gamma`, `beta`: `[C]`
/// - returns the shape of `x`
pub fn group_norm(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    groups: usize,
    eps: f32,
    relu: bool,
) -> Result<Tensor> {
    let op = GroupNormOp { groups, eps, relu };
    x.contiguous()?.apply_op3(&gamma.contiguous()?, &beta.contiguous()?, op)
}

/// The same computation composed from candle ops (candle-nn's `GroupNorm`, then `relu`).
pub fn group_norm_reference(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    groups: usize,
    eps: f32,
    relu: bool,
) -> Result<Tensor> {
    let c = gamma.elem_count();
    let y = candle_nn_group_norm(x, gamma, beta, c, groups, f64::from(eps))?;
    if relu { y.relu() } else { Ok(y) }
}

/// candle-nn 0.11's `GroupNorm::forward` (ec-kernels does not depend on candle-nn).
fn candle_nn_group_norm(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    c: usize,
    groups: usize,
    eps: f64,
) -> Result<Tensor> {
    let dims = x.dims().to_vec();
    if dims.len() < 3 || dims[1] != c || groups == 0 || !c.is_multiple_of(groups) {
        return Err(Error::Msg(format!("group_norm: bad shapes {dims:?}, {c} channels")));
    }
    let hidden = dims[2..].iter().product::<usize>() * c / groups;
    let xr = x.reshape((dims[0], groups, hidden))?;
    let mean = (xr.sum_keepdim(2)? / hidden as f64)?;
    let xc = xr.broadcast_sub(&mean)?;
    let var = (xc.sqr()?.sum_keepdim(2)? / hidden as f64)?;
    let normed = xc.broadcast_div(&(var + eps)?.sqrt()?)?;
    let mut wd = vec![1; dims.len()];
    wd[1] = c;
    normed
        .reshape(dims)?
        .broadcast_mul(&weight.reshape(wd.clone())?)?
        .broadcast_add(&bias.reshape(wd)?)
}

struct GroupNormOp {
    groups: usize,
    eps: f32,
    relu: bool,
}

/// Sizes of one call: batch, channels, channels per group, spatial positions per channel.
#[derive(Clone, Copy)]
struct Geom {
    b: usize,
    c: usize,
    cg: usize,
    hw: usize,
}

impl Geom {
    fn new(x: &Shape, gamma: &Shape, beta: &Shape, groups: usize) -> Result<Self> {
        let d = x.dims();
        let bad = |m: String| Err(Error::Msg(format!("group_norm: {m}")));
        if d.len() < 3 {
            return bad(format!("input must be [B, C, ...] of rank ≥ 3, got {x:?}"));
        }
        let (b, c) = (d[0], d[1]);
        if groups == 0 || !c.is_multiple_of(groups) {
            return bad(format!("{groups} groups do not divide {c} channels"));
        }
        if gamma.dims() != [c] || beta.dims() != [c] {
            return bad(format!("gamma and beta must be [{c}], got {gamma:?} and {beta:?}"));
        }
        Ok(Self { b, c, cg: c / groups, hw: d[2..].iter().product() })
    }

    fn group_len(&self) -> usize {
        self.cg * self.hw
    }
}

/// Σ f(v) over `v`, in 16 lanes (vectorises; the summation order is fixed).
#[inline(always)]
fn lane_sum(v: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0f32; 16];
    let mut chunks = v.chunks_exact(16);
    for ch in &mut chunks {
        for (a, &x) in acc.iter_mut().zip(ch) {
            *a += f(x);
        }
    }
    let tail: f32 = chunks.remainder().iter().map(|&x| f(x)).sum();
    acc.iter().sum::<f32>() + tail
}

/// Σ f(x, y) over two equally long slices, two sums at once, in 16 lanes.
#[inline(always)]
fn lane_sum2(xs: &[f32], ys: &[f32], f: impl Fn(f32, f32) -> (f32, f32)) -> (f32, f32) {
    let (mut a0, mut a1) = ([0f32; 16], [0f32; 16]);
    let mut cx = xs.chunks_exact(16);
    let mut cy = ys.chunks_exact(16);
    for (x, y) in (&mut cx).zip(&mut cy) {
        for l in 0..16 {
            let (p, q) = f(x[l], y[l]);
            a0[l] += p;
            a1[l] += q;
        }
    }
    let (mut t0, mut t1) = (0f32, 0f32);
    for (&x, &y) in cx.remainder().iter().zip(cy.remainder()) {
        let (p, q) = f(x, y);
        t0 += p;
        t1 += q;
    }
    (a0.iter().sum::<f32>() + t0, a1.iter().sum::<f32>() + t1)
}

/// Mean and 1/√(var + eps) of one group (two passes, as the reference).
fn stats(x: &[f32], eps: f32) -> (f32, f32) {
    let n = x.len() as f32;
    let mean = lane_sum(x, |v| v) / n;
    let var = lane_sum(x, |v| (v - mean) * (v - mean)) / n;
    (mean, 1.0 / (var + eps).sqrt())
}

fn forward(x: &[f32], gamma: &[f32], beta: &[f32], g: Geom, op: &GroupNormOp) -> Vec<f32> {
    let mut y = vec![0f32; x.len()];
    let len = g.group_len();
    y.par_chunks_mut(len).zip(x.par_chunks(len)).enumerate().for_each(|(k, (yg, xg))| {
        let c0 = (k % op.groups) * g.cg;
        let (mean, rstd) = stats(xg, op.eps);
        for (ci, (yc, xc)) in yg.chunks_exact_mut(g.hw).zip(xg.chunks_exact(g.hw)).enumerate() {
            // Computed exactly as the backward pass recomputes it (the ReLU masks agree).
            let (gm, bt) = (gamma[c0 + ci], beta[c0 + ci]);
            if op.relu {
                yc.iter_mut()
                    .zip(xc)
                    .for_each(|(y, &x)| *y = ((x - mean) * rstd * gm + bt).max(0.0));
            } else {
                yc.iter_mut().zip(xc).for_each(|(y, &x)| *y = (x - mean) * rstd * gm + bt);
            }
        }
    });
    y
}

/// `(dx, dγ, dβ)`.
fn backward(
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    dy: &[f32],
    g: Geom,
    op: &GroupNormOp,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let len = g.group_len();
    let mut dx = vec![0f32; x.len()];
    // Per (sample, channel) partial sums of dγ and dβ, written by the task owning the group.
    let mut pg = vec![0f32; g.b * g.c];
    let mut pb = vec![0f32; g.b * g.c];
    let (pg_ptr, pb_ptr) = (SendPtr::new(&mut pg), SendPtr::new(&mut pb));
    let relu = op.relu;
    dx.par_chunks_mut(len).enumerate().for_each(|(k, dxg)| {
        let (xg, dyg) = (&x[k * len..(k + 1) * len], &dy[k * len..(k + 1) * len]);
        let (bi, c0) = (k / op.groups, (k % op.groups) * g.cg);
        let (mean, rstd) = stats(xg, op.eps);
        // Pass 1: per channel Σ gy and Σ gy·x̂, where gy is dy masked by the ReLU (candle's
        // ReLU passes the gradient where the pre-activation is ≥ 0).
        let (mut s1, mut s2) = (0f32, 0f32);
        for ci in 0..g.cg {
            let (gm, bt) = (gamma[c0 + ci], beta[c0 + ci]);
            let (xc, dc) = (&xg[ci * g.hw..][..g.hw], &dyg[ci * g.hw..][..g.hw]);
            let (sb, sg) = lane_sum2(xc, dc, |x, d| {
                let xh = (x - mean) * rstd;
                let gy = if !relu || xh * gm + bt >= 0.0 { d } else { 0.0 };
                (gy, gy * xh)
            });
            // SAFETY: entry (bi, c0 + ci) belongs to this task's group only.
            unsafe {
                *pb_ptr.at(bi * g.c + c0 + ci) = sb;
                *pg_ptr.at(bi * g.c + c0 + ci) = sg;
            }
            s1 += gm * sb;
            s2 += gm * sg;
        }
        // Pass 2: dx = rstd·(gy·γ − mean(gy·γ) − x̂·mean(gy·γ·x̂)).
        let n = len as f32;
        let (m1, m2) = (s1 / n, s2 / n);
        for ci in 0..g.cg {
            let (gm, bt) = (gamma[c0 + ci], beta[c0 + ci]);
            let base = ci * g.hw;
            let (xc, dc) = (&xg[base..][..g.hw], &dyg[base..][..g.hw]);
            for ((o, &x), &d) in dxg[base..base + g.hw].iter_mut().zip(xc).zip(dc) {
                let xh = (x - mean) * rstd;
                let gy = if !relu || xh * gm + bt >= 0.0 { d } else { 0.0 };
                *o = rstd * (gy * gm - m1 - xh * m2);
            }
        }
    });
    // Sum the partials over the batch in a fixed order.
    let reduce = |p: &[f32]| -> Vec<f32> {
        let mut out = vec![0f32; g.c];
        for row in p.chunks_exact(g.c) {
            out.iter_mut().zip(row).for_each(|(o, v)| *o += v);
        }
        out
    };
    (dx, reduce(&pg), reduce(&pb))
}

impl CustomOp3 for GroupNormOp {
    fn name(&self) -> &'static str {
        "ec-group-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = Geom::new(l1.shape(), l2.shape(), l3.shape(), self.groups)?;
        let y = forward(
            f32_slice(s1, l1, "group_norm x")?,
            f32_slice(s2, l2, "group_norm gamma")?,
            f32_slice(s3, l3, "group_norm beta")?,
            g,
            self,
        );
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = Geom::new(x.shape(), gamma.shape(), beta.shape(), self.groups)?;
        let (dx, dg, db) = with_f32(x, "group_norm x", |xs| {
            with_f32(gamma, "group_norm gamma", |gs| {
                with_f32(beta, "group_norm beta", |bs| {
                    with_f32(grad, "group_norm gradient", |dy| {
                        Ok(backward(xs, gs, bs, dy, g, self))
                    })
                })
            })
        })?;
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), dev)?),
            Some(Tensor::from_vec(dg, g.c, dev)?),
            Some(Tensor::from_vec(db, g.c, dev)?),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{assert_close, uniform};
    use candle_core::Var;

    /// Values and the gradients of x, γ and β against the composed reference.
    #[test]
    fn matches_the_reference_in_values_and_gradients() -> Result<()> {
        // (B, C, H, W, groups): several channels per group, one channel per group, one group,
        // odd spatial sizes (lane tails), a group longer than 16 lanes.
        for (b, c, h, w, groups) in
            [(2, 8, 5, 7, 4), (3, 5, 4, 4, 5), (1, 6, 3, 3, 1), (2, 4, 16, 16, 2)]
        {
            let x = Var::from_tensor(&(uniform(&[b, c, h, w], 1)? * 3.0)?.affine(1.0, 0.5)?)?;
            let gamma = Var::from_tensor(&uniform(&[c], 2)?.affine(1.0, 1.0)?)?;
            let beta = Var::from_tensor(&uniform(&[c], 3)?)?;
            let r = uniform(&[b, c, h, w], 4)?;
            for relu in [false, true] {
                let run = |fused: bool| -> Result<Vec<Tensor>> {
                    let f = if fused { group_norm } else { group_norm_reference };
                    let y = f(&x, &gamma, &beta, groups, 1e-4, relu)?;
                    let grads = (&y * &r)?.sum_all()?.backward()?;
                    let mut out = vec![y];
                    for v in [&x, &gamma, &beta] {
                        out.push(grads.get(v.as_tensor()).expect("gradient").clone());
                    }
                    Ok(out)
                };
                for (n, (a, e)) in run(true)?.iter().zip(&run(false)?).enumerate() {
                    assert_close(
                        a,
                        e,
                        2e-5,
                        &format!(
                            "{b}x{c}x{h}x{w}/{groups} relu {relu}: output {n} (y, dx, dγ, dβ)"
                        ),
                    )?;
                }
            }
        }
        Ok(())
    }

    /// The reference is candle-nn's `GroupNorm` (+ `relu`), bit for bit.
    #[test]
    fn reference_is_candle_nn_group_norm() -> Result<()> {
        use candle_core::Module;
        let x = uniform(&[2, 6, 5, 5], 6)?;
        let (gamma, beta) = (uniform(&[6], 7)?, uniform(&[6], 8)?);
        let gn = candle_nn::GroupNorm::new(gamma.clone(), beta.clone(), 6, 3, 1e-4)?;
        let want = gn.forward(&x)?.relu()?;
        let got = group_norm_reference(&x, &gamma, &beta, 3, 1e-4, true)?;
        assert_close(&got, &want, 0.0, "reference vs candle-nn")?;
        Ok(())
    }

    /// Normalised output: zero mean and unit variance per group with γ = 1, β = 0.
    #[test]
    fn normalises_each_group() -> Result<()> {
        let x = (uniform(&[2, 4, 6, 6], 5)? * 10.0)?.affine(1.0, 3.0)?;
        let ones = Tensor::ones(4, candle_core::DType::F32, x.device())?;
        let zeros = ones.zeros_like()?;
        let y = group_norm(&x, &ones, &zeros, 2, 1e-5, false)?.reshape((2, 2, 72))?;
        let mean = y.mean_keepdim(2)?.abs()?.max_all()?.to_scalar::<f32>()?;
        let var =
            y.sqr()?.mean_keepdim(2)?.affine(1.0, -1.0)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(mean < 1e-5 && var < 1e-4, "mean {mean}, var − 1 {var}");
        Ok(())
    }

    #[test]
    fn names_bad_shapes() -> Result<()> {
        let x = uniform(&[1, 6, 4, 4], 0)?;
        let p = uniform(&[6], 0)?;
        let err = group_norm(&x, &p, &p, 4, 1e-5, false).expect_err("groups");
        assert!(err.to_string().contains("do not divide"), "{err}");
        let err = group_norm(&x, &uniform(&[5], 0)?, &p, 3, 1e-5, false).expect_err("gamma");
        assert!(err.to_string().contains("[6]"), "{err}");
        Ok(())
    }
}
