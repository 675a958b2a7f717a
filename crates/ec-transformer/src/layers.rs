//! Small building blocks shared by the denoiser and its transformer, written from candle
//! primitives so every one of them is differentiable (rust-stack-notes: candle's fused
//! `layer_norm` / `softmax_last_dim` silently drop gradients).
//!
//! Two initialisations exist, as in the original code (ec-diffuser-spec §1.3):
//! - [`linear_torch_default`]: PyTorch's `nn.Linear` default (kaiming-uniform with a = √5, i.e.
//!   weight and bias ~ U(±1/√fan_in)), used by the denoiser-level layers;
//! - [`linear_transformer`]: weight ~ N(0, 0.02), bias 0, what
//!   `AdaLNParticleTransformer._init_weights` applies to every Linear inside the transformer.

use candle_core::{D, Result, Tensor};
use candle_nn::{Init, Linear, Module, VarBuilder};

/// Standard deviation of the transformer's normal init (`_init_weights`, std = 0.02).
pub(crate) const INIT_STD: f64 = 0.02;

/// LayerNorm epsilon of every `nn.LayerNorm(D, elementwise_affine=False, eps=1e-6)`.
pub(crate) const LN_EPS: f64 = 1e-6;

/// `nn.Linear(fan_in, fan_out, bias)` with PyTorch's default init.
/// Parameters: `{vb}.weight [fan_out, fan_in]`, `{vb}.bias [fan_out]`.
pub(crate) fn linear_torch_default(
    fan_in: usize,
    fan_out: usize,
    bias: bool,
    vb: VarBuilder,
) -> Result<Linear> {
    let bound = 1.0 / (fan_in as f64).sqrt();
    let init = Init::Uniform { lo: -bound, up: bound };
    let weight = vb.get_with_hints((fan_out, fan_in), "weight", init)?;
    let bias = if bias { Some(vb.get_with_hints(fan_out, "bias", init)?) } else { None };
    Ok(Linear::new(weight, bias))
}

/// `nn.Linear(fan_in, fan_out, bias)` re-initialised as inside the transformer: weight
/// ~ N(0, 0.02), bias 0.
pub(crate) fn linear_transformer(
    fan_in: usize,
    fan_out: usize,
    bias: bool,
    vb: VarBuilder,
) -> Result<Linear> {
    linear_transformer_std(fan_in, fan_out, bias, INIT_STD, vb)
}

/// [`linear_transformer`] with weight ~ N(0, `std`) (`Config::qk_init_std`).
pub(crate) fn linear_transformer_std(
    fan_in: usize,
    fan_out: usize,
    bias: bool,
    std: f64,
    vb: VarBuilder,
) -> Result<Linear> {
    let weight =
        vb.get_with_hints((fan_out, fan_in), "weight", Init::Randn { mean: 0.0, stdev: std })?;
    let bias =
        if bias { Some(vb.get_with_hints(fan_out, "bias", Init::Const(0.0))?) } else { None };
    Ok(Linear::new(weight, bias))
}

pub use ec_kernels::Kernels;

/// `x·Wᵀ + b` over the last axis as one 2-D matmul whatever the rank of `x` (candle's `Linear`
/// broadcasts the weight over the leading axes and runs a slow batched matmul instead); the
/// fused linear kernel where it applies.
pub(crate) fn linear_nd(lin: &Linear, x: &Tensor, kernels: Kernels) -> Result<Tensor> {
    if kernels.fused_for(x) {
        return ec_kernels::linear(x, lin.weight(), lin.bias());
    }
    let (last, lead) = x.dims().split_last().ok_or_else(|| {
        candle_core::Error::Msg("linear: input must have at least one axis".into())
    })?;
    let rows = lead.iter().product::<usize>();
    let y = lin.forward(&x.reshape((rows, *last))?)?;
    let mut dims = lead.to_vec();
    dims.push(y.dim(1)?);
    y.reshape(dims)
}

/// `gelu_erf(lin(x))` over the last axis, fused where the kernels apply.
pub(crate) fn linear_gelu(lin: &Linear, x: &Tensor, kernels: Kernels) -> Result<Tensor> {
    match lin.bias() {
        Some(bias) if kernels.fused_for(x) => {
            ec_kernels::bias_gelu(&ec_kernels::linear(x, lin.weight(), None)?, bias)
        }
        _ => linear_nd(lin, x, kernels)?.gelu_erf(),
    }
}

/// `nn.Sequential(Linear(i→h), GELU(), Linear(h→o))` with PyTorch default init; the two
/// Linears sit at indices 0 and 2 of the Sequential, hence the paths `{vb}.0` and `{vb}.2`.
#[derive(Debug, Clone)]
pub(crate) struct Mlp {
    fc1: Linear,
    fc2: Linear,
    kernels: Kernels,
    frozen: Option<FrozenMlp>,
}

/// `Linear → GELU → Linear` with both weights packed once, for inference on fixed weights.
#[derive(Debug, Clone)]
pub(crate) struct FrozenMlp {
    /// The first Linear (its bias and the GELU applied in the product's epilogue), the second.
    fc1: ec_kernels::PackedLinear,
    fc2: ec_kernels::PackedLinear,
}

impl FrozenMlp {
    pub(crate) fn new(fc1: &Linear, fc2: &Linear) -> Result<Self> {
        if fc1.bias().is_none() {
            return Err(candle_core::Error::Msg("frozen MLP: the first Linear has no bias".into()));
        }
        Ok(Self {
            fc1: ec_kernels::PackedLinear::new(fc1.weight(), fc1.bias())?,
            fc2: ec_kernels::PackedLinear::new(fc2.weight(), fc2.bias())?,
        })
    }

    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.fc1.forward_gelu(x)?)
    }
}

impl Mlp {
    pub(crate) fn new(
        input: usize,
        hidden: usize,
        output: usize,
        kernels: Kernels,
        vb: VarBuilder,
    ) -> Result<Self> {
        Ok(Self {
            fc1: linear_torch_default(input, hidden, true, vb.pp("0"))?,
            fc2: linear_torch_default(hidden, output, true, vb.pp("2"))?,
            kernels,
            frozen: None,
        })
    }

    /// Packs the weights once (see [`crate::Denoiser::freeze_weights`]).
    pub(crate) fn freeze(&mut self) -> Result<()> {
        self.frozen = Some(FrozenMlp::new(&self.fc1, &self.fc2)?);
        Ok(())
    }
}

impl Module for Mlp {
    /// `[.., i] → [.., o]`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if let Some(f) = &self.frozen
            && self.kernels.fused_for(x)
        {
            return f.forward(x);
        }
        linear_nd(&self.fc2, &linear_gelu(&self.fc1, x, self.kernels)?, self.kernels)
    }
}

/// LayerNorm over the last axis without affine parameters, eps 1e-6:
/// `(x − mean) / sqrt(var + eps)` with the biased variance, as `nn.LayerNorm`.
pub(crate) fn layer_norm(x: &Tensor) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?; // [.., 1]
    let centred = x.broadcast_sub(&mean)?; // [.., D]
    let var = centred.sqr()?.mean_keepdim(D::Minus1)?; // [.., 1]
    centred.broadcast_div(&(var + LN_EPS)?.sqrt()?)
}

/// `modulate(x, shift, scale) = x·(1 + scale) + shift` with `shift`, `scale` given per batch
/// element and horizon step and broadcast over the token axis.
///
/// # Shapes
/// - `x`: `[B, N, H, D]`
/// - `shift`, `scale`: `[B, H, D]`
/// - returns `[B, N, H, D]`
pub(crate) fn modulate(x: &Tensor, shift: &Tensor, scale: &Tensor) -> Result<Tensor> {
    let scale = (scale + 1.0)?.unsqueeze(1)?; // [B, 1, H, D]
    let shift = shift.unsqueeze(1)?; // [B, 1, H, D]
    x.broadcast_mul(&scale)?.broadcast_add(&shift)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn layer_norm_matches_the_definition() -> Result<()> {
        let x = Tensor::new(&[[1f32, 2., 3., 6.], [-1., -1., -1., -1.]], &Device::Cpu)?;
        let y = layer_norm(&x)?.to_vec2::<f32>()?;
        // Row 0: mean 3, biased variance (4 + 1 + 0 + 9)/4 = 3.5.
        let s = (3.5f32 + 1e-6).sqrt();
        for (got, want) in y[0].iter().zip([-2.0 / s, -1.0 / s, 0.0, 3.0 / s]) {
            assert!((got - want).abs() < 1e-6, "{got} vs {want}");
        }
        // A constant row has zero variance: eps keeps it finite and zero.
        assert!(y[1].iter().all(|v| v.abs() < 1e-6));
        Ok(())
    }

    #[test]
    fn modulate_broadcasts_over_tokens() -> Result<()> {
        let dev = Device::Cpu;
        let x = Tensor::ones((1, 3, 2, 2), DType::F32, &dev)?; // [B, N, H, D]
        let shift = Tensor::new(&[[[1f32, 2.], [3., 4.]]], &dev)?; // [B, H, D]
        let scale = Tensor::new(&[[[1f32, 0.], [-1., 2.]]], &dev)?;
        let y = modulate(&x, &shift, &scale)?;
        assert_eq!(y.dims(), [1, 3, 2, 2]);
        let y = y.flatten_all()?.to_vec1::<f32>()?;
        // Step 0: 1·(1+1)+1, 1·(1+0)+2; step 1: 1·(1−1)+3, 1·(1+2)+4.
        let per_token = [3f32, 3., 3., 7.];
        for token in y.chunks(4) {
            assert_eq!(token, per_token);
        }
        Ok(())
    }
}
