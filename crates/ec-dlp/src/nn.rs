//! DLP's building blocks (dlp-spec §3): `ConvBlock` (replicate pad, conv, GroupNorm, ReLU,
//! ×2 bilinear upsampling *after* the activation), `KeyPointCNNOriginal`, ReLU MLPs, and the
//! original initialisation (§11: conv N(0, 0.01²) with zero bias, GroupNorm 1/0, Linear
//! PyTorch default U(±1/√fan_in)). Every op here has a backward.
//!
//! Two implementations of the same maths, chosen per model with [`Kernels`]: the fused CPU
//! kernels of `ec-kernels` (im2col + SGEMM convolution, replicate padding, GroupNorm + ReLU,
//! linear layers), and the composed candle ops they are checked against (candle's conv2d with
//! [`conv2d`]'s backward, `pad_with_same`, candle-nn's GroupNorm and Linear).

use crate::sampler::upsample2x;
use candle_core::{CpuStorage, CustomOp2, DType, Layout, Module, Result, Shape, Tensor, bail};
use candle_nn::{GroupNorm, Init, Linear, VarBuilder};
use rand::Rng;

pub use ec_kernels::Kernels;

/// A 2-D convolution with replicate padding done outside the conv.
pub struct Conv {
    w: Tensor,
    b: Option<Tensor>,
    stride: usize,
    pad: usize,
    kernels: Kernels,
}

impl Conv {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        c_in: usize,
        c_out: usize,
        k: usize,
        stride: usize,
        pad: usize,
        bias: bool,
        kernels: Kernels,
        vb: VarBuilder,
    ) -> Result<Self> {
        let w = vb.get_with_hints(
            (c_out, c_in, k, k),
            "weight",
            Init::Randn { mean: 0.0, stdev: 0.01 },
        )?;
        let b = if bias { Some(vb.get_with_hints(c_out, "bias", Init::Const(0.0))?) } else { None };
        Ok(Self { w, b, stride, pad, kernels })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if self.kernels.fused_for(x) {
            let x = ec_kernels::pad_replicate(x, self.pad)?;
            return ec_kernels::conv2d(&x, &self.w, self.b.as_ref(), self.stride, 0);
        }
        let x = if self.pad > 0 {
            x.pad_with_same(2, self.pad, self.pad)?.pad_with_same(3, self.pad, self.pad)?
        } else {
            x.clone()
        };
        let y = conv2d(&x, &self.w, self.stride)?;
        match &self.b {
            Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?),
            None => Ok(y),
        }
    }
}

/// candle's conv2d forward (tiled im2col) with a backward that avoids candle's direct
/// `conv_transpose2d` (a per-pixel dot-product loop that took 60% of a DLP training step):
/// the input gradient is a stride-1 `conv2d` of the zero-dilated, padded output gradient with
/// the flipped kernel; the kernel gradient is candle's own formula. No padding (callers pad).
struct ConvGrad {
    stride: usize,
    out: Tensor,
}

impl CustomOp2 for ConvGrad {
    fn name(&self) -> &'static str {
        "conv2d-im2col-grad"
    }

    fn cpu_fwd(
        &self,
        _: &CpuStorage,
        _: &Layout,
        _: &CpuStorage,
        _: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let flat = self.out.flatten_all()?;
        let s = match self.out.dtype() {
            DType::F32 => CpuStorage::F32(flat.to_vec1::<f32>()?),
            DType::F64 => CpuStorage::F64(flat.to_vec1::<f64>()?),
            dt => bail!("conv2d: unsupported dtype {dt:?}"),
        };
        Ok((s, self.out.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let s = self.stride;
        // Detached: the gradients must not carry (and keep alive) the forward graph.
        let (x, w, g) = (&x.detach(), &w.detach(), &g.detach());
        let (_, _, hp, wp) = x.dims4()?;
        let (_, _, k, kw) = w.dims4()?;
        let (_, _, ho, wo) = g.dims4()?;
        let g = g.contiguous()?;
        // Kernel: Σ_{n,oh,ow} g[n,co,oh,ow]·x[n,ci,s·oh+kh,s·ow+kw], as a conv over the batch.
        let gw = x
            .transpose(0, 1)?
            .contiguous()?
            .conv2d(&g.transpose(0, 1)?.contiguous()?, 0, 1, s, 1)?
            .transpose(0, 1)?
            .narrow(2, 0, k)?
            .narrow(3, 0, kw)?
            .contiguous()?;
        // Input: dilate g by the stride, pad by k − 1 (+ the rows the stride dropped), and
        // correlate with the flipped kernel.
        let mut gd = g;
        if s > 1 {
            let dilate = |t: &Tensor, dim: usize| -> Result<Tensor> {
                let z = t.zeros_like()?;
                let mut parts = vec![t.clone()];
                parts.extend(std::iter::repeat_n(z, s - 1));
                let st = Tensor::stack(&parts, dim + 1)?;
                let mut dims = t.dims().to_vec();
                dims[dim] *= s;
                let n = (t.dim(dim)? - 1) * s + 1;
                st.reshape(dims)?.narrow(dim, 0, n)
            };
            gd = dilate(&dilate(&gd, 3)?, 2)?;
        }
        let (eh, ew) = (hp - ((ho - 1) * s + k), wp - ((wo - 1) * s + kw));
        let gp = gd.pad_with_zeros(2, k - 1, k - 1 + eh)?.pad_with_zeros(3, kw - 1, kw - 1 + ew)?;
        let rev =
            |n: usize| Tensor::from_vec((0..n as u32).rev().collect::<Vec<_>>(), n, w.device());
        let wf = w
            .index_select(&rev(k)?, 2)?
            .index_select(&rev(kw)?, 3)?
            .transpose(0, 1)?
            .contiguous()?;
        let gx = gp.conv2d(&wf, 0, 1, 1, 1)?;
        Ok((Some(gx), Some(gw)))
    }
}

/// `conv2d(x, w)` with stride `stride`, no padding, and the faster backward of [`ConvGrad`].
pub fn conv2d(x: &Tensor, w: &Tensor, stride: usize) -> Result<Tensor> {
    let x = x.contiguous()?;
    let out = x.detach().conv2d(&w.detach(), 0, stride, 1, 1)?;
    if !(x.track_op() || w.track_op()) {
        return Ok(out);
    }
    x.apply_op2(&w.contiguous()?, ConvGrad { stride, out })
}

/// ConvBlock(c_in, c_out, k, stride, pad, upsample, bias=False, activation=True, batchnorm).
pub struct ConvBlock {
    conv: Conv,
    /// candle-nn's GroupNorm and its parameters and group count (for the fused kernel).
    norm: Option<(GroupNorm, Tensor, Tensor, usize)>,
    up: bool,
    kernels: Kernels,
}

impl ConvBlock {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        c_in: usize,
        c_out: usize,
        k: usize,
        stride: usize,
        pad: usize,
        norm: bool,
        up: bool,
        kernels: Kernels,
        vb: VarBuilder,
    ) -> Result<Self> {
        let conv = Conv::new(c_in, c_out, k, stride, pad, false, kernels, vb.pp("conv"))?;
        let norm = if norm {
            let groups = if c_out.is_multiple_of(4) { 4 } else { 5 };
            let vbn = vb.pp("norm");
            let w = vbn.get_with_hints(c_out, "weight", Init::Const(1.0))?;
            let b = vbn.get_with_hints(c_out, "bias", Init::Const(0.0))?;
            Some((GroupNorm::new(w.clone(), b.clone(), c_out, groups, 1e-4)?, w, b, groups))
        } else {
            None
        };
        Ok(Self { conv, norm, up, kernels })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.conv.forward(x)?;
        let y = match &self.norm {
            Some((_, w, b, groups)) if self.kernels.fused_for(&y) => {
                ec_kernels::group_norm(&y, w, b, *groups, 1e-4, true)?
            }
            Some((n, ..)) => n.forward(&y)?.relu()?,
            None if self.kernels.fused_for(&y) => ec_kernels::relu(&y)?,
            None => y.relu()?,
        };
        if self.up { upsample2x(&y) } else { Ok(y) }
    }
}

/// KeyPointCNNOriginal: two stride-1 blocks at `channels[0]`, then per later channel count a
/// stride-2 block and a stride-1 block, then a 1×1 keymap conv with bias. Returns the heatmap.
pub struct KeyPointCnn {
    blocks: Vec<ConvBlock>,
    keymap: Conv,
}

impl KeyPointCnn {
    pub fn new(
        c_in: usize,
        channels: &[usize],
        n_kp: usize,
        k0: usize,
        kernels: Kernels,
        vb: VarBuilder,
    ) -> Result<Self> {
        let c0 = channels[0];
        let kn = kernels;
        let mut blocks = vec![
            ConvBlock::new(c_in, c0, k0, 1, k0 / 2, true, false, kn, vb.pp("in_block_1"))?,
            ConvBlock::new(c0, c0, 3, 1, 1, true, false, kn, vb.pp("in_block_2"))?,
        ];
        let mut prev = c0;
        for (i, &c) in channels.iter().enumerate().skip(1) {
            blocks.push(ConvBlock::new(
                prev,
                c,
                3,
                2,
                1,
                true,
                false,
                kn,
                vb.pp(format!("stage{i}_down")),
            )?);
            blocks.push(ConvBlock::new(
                c,
                c,
                3,
                1,
                1,
                true,
                false,
                kn,
                vb.pp(format!("stage{i}_conv")),
            )?);
            prev = c;
        }
        let keymap = Conv::new(prev, n_kp, 1, 1, 0, true, kn, vb.pp("keymap"))?;
        Ok(Self { blocks, keymap })
    }

    /// # Shapes
    /// `[N, C, H, W]` → `[N, n_kp, H/2^s, W/2^s]`
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut y = x.clone();
        for b in &self.blocks {
            y = b.forward(&y)?;
        }
        self.keymap.forward(&y)
    }
}

/// A Linear layer with PyTorch's default initialisation.
pub fn linear(d_in: usize, d_out: usize, vb: VarBuilder) -> Result<Linear> {
    let bound = 1.0 / (d_in as f64).sqrt();
    let init = Init::Uniform { lo: -bound, up: bound };
    let w = vb.get_with_hints((d_out, d_in), "weight", init)?;
    let b = vb.get_with_hints(d_out, "bias", init)?;
    Ok(Linear::new(w, Some(b)))
}

/// Linear layers with ReLU between them (and after the last if `relu_last`).
pub struct Mlp {
    layers: Vec<Linear>,
    relu_last: bool,
    kernels: Kernels,
}

/// A linear layer on `[N, I]`, fused or candle-nn's.
pub fn linear_forward(l: &Linear, x: &Tensor, kernels: Kernels) -> Result<Tensor> {
    if kernels.fused_for(x) { ec_kernels::linear(x, l.weight(), l.bias()) } else { l.forward(x) }
}

impl Mlp {
    pub fn new(dims: &[usize], relu_last: bool, kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, d)| linear(d[0], d[1], vb.pp(i.to_string())))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { layers, relu_last, kernels })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut y = x.clone();
        let n = self.layers.len();
        for (i, l) in self.layers.iter().enumerate() {
            y = linear_forward(l, &y, self.kernels)?;
            if i + 1 < n || self.relu_last {
                y = if self.kernels.fused_for(&y) { ec_kernels::relu(&y)? } else { y.relu()? };
            }
        }
        Ok(y)
    }
}

/// `n` align-corners coordinates from −1 (the first pixel centre) to +1 (the last), as
/// `torch.linspace(-1, 1, n)`; `[−1]` for `n` = 1.
pub fn unit_axis(n: usize) -> Vec<f32> {
    (0..n).map(|i| -1.0 + 2.0 * i as f32 / (n - 1).max(1) as f32).collect()
}

/// Standard normal values from `rng` (Box–Muller), as a tensor shaped like `like`.
pub fn randn_like(like: &Tensor, rng: &mut impl Rng) -> Result<Tensor> {
    let n = like.elem_count();
    let mut v = Vec::with_capacity(n + 1);
    while v.len() < n {
        let u1 = 1.0 - rng.random::<f64>();
        let u2 = rng.random::<f64>();
        let r = (-2.0 * u1.ln()).sqrt();
        let (s, c) = (std::f64::consts::TAU * u2).sin_cos();
        v.push((r * c) as f32);
        v.push((r * s) as f32);
    }
    v.truncate(n);
    Tensor::from_vec(v, like.shape(), like.device())?.to_dtype(like.dtype())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    #[test]
    fn conv_gradients_equal_candles() -> Result<()> {
        let dev = Device::Cpu;
        // Square inputs: candle's own backward mishandles non-square stride-2 inputs (it takes
        // the output padding of both axes from the rows).
        for (stride, h) in [(1, 7), (2, 8), (2, 9)] {
            let x = Var::from_tensor(&Tensor::randn(0f64, 1.0, (3, 4, h, h), &dev)?)?;
            let w = Var::from_tensor(&Tensor::randn(0f64, 1.0, (5, 4, 3, 3), &dev)?)?;
            let ours = conv2d(x.as_tensor(), w.as_tensor(), stride)?;
            let theirs = x.as_tensor().conv2d(w.as_tensor(), 0, stride, 1, 1)?;
            let r = Tensor::randn(0f64, 1.0, ours.shape(), &dev)?;
            let g1 = (&ours * &r)?.sum_all()?.backward()?;
            let g2 = (&theirs * &r)?.sum_all()?.backward()?;
            for v in [&x, &w] {
                let d = (g1.get(v.as_tensor()).expect("g1") - g2.get(v.as_tensor()).expect("g2"))?
                    .abs()?
                    .max_all()?
                    .to_scalar::<f64>()?;
                assert!(d < 1e-10, "stride {stride}, h {h}: {d}");
            }
        }
        Ok(())
    }
}
