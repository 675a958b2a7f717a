//! The AdaLN particle transformer of EC-Diffuser (ec-diffuser-spec §1.3–§1.4; original
//! `diffuser/models/transformer_modules.py`: `CausalParticleAttention` with `att_type='self'`,
//! `AdaLNPINTBlock`, `FinalLayer`, `AdaLNParticleTransformer` with `positional_bias=False`).
//!
//! Every Linear here is initialised N(0, 0.02) with zero bias: the original zero-inits its
//! modulation layers but `self.apply(self._init_weights)` then overwrites them, so the gates
//! start small and random, not zero (spec §1.3).
//!
//! Parameter paths follow the PyTorch module names (`blocks.{i}.attn.query.weight`,
//! `blocks.{i}.gamma_1.bias`, `ln_f.gamma.weight`, `head.weight`, `pos_emb`, ...).

use candle_core::{D, Result, Tensor};
use candle_nn::{Init, Linear, Module, VarBuilder};

use crate::config::Config;
use crate::layers::{
    FrozenMlp, INIT_STD, Kernels, LN_EPS, layer_norm, linear_gelu, linear_nd, linear_transformer,
    linear_transformer_std, modulate,
};
use ec_kernels::PackedLinear;

/// Full multi-head self-attention over all N·H tokens: no mask, no relative bias, q/k/v/proj
/// without bias.
#[derive(Debug, Clone)]
struct SelfAttention {
    query: Linear,
    key: Linear,
    value: Linear,
    proj: Linear,
    heads: usize,
    head_dim: usize,
    /// q/k/v as one `[3D, D]` weight and the output projection, packed once for inference
    /// ([`ParticleTransformer::freeze`]).
    frozen: Option<(PackedLinear, PackedLinear)>,
}

impl SelfAttention {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let d = cfg.width;
        let qk_std = cfg.qk_init_std.unwrap_or(INIT_STD);
        Ok(Self {
            query: linear_transformer_std(d, d, false, qk_std, vb.pp("query"))?,
            key: linear_transformer_std(d, d, false, qk_std, vb.pp("key"))?,
            value: linear_transformer(d, d, false, vb.pp("value"))?,
            proj: linear_transformer(d, d, false, vb.pp("proj"))?,
            heads: cfg.heads,
            head_dim: cfg.head_dim(),
            frozen: None,
        })
    }

    fn freeze(&mut self) -> Result<()> {
        let w_qkv = Tensor::cat(&[self.query.weight(), self.key.weight(), self.value.weight()], 0)?;
        self.frozen =
            Some((PackedLinear::new(&w_qkv, None)?, PackedLinear::new(self.proj.weight(), None)?));
        Ok(())
    }

    /// # Shapes
    /// - `x`: `[B, N, H, D]`, contiguous
    /// - returns `[B, N, H, D]`
    fn forward(&self, x: &Tensor, kernels: Kernels) -> Result<Tensor> {
        if kernels.fused_for(x) {
            return self.forward_fused(x);
        }
        let (b, n, h, d) = x.dims4()?;
        let tokens = n * h;
        let x = x.reshape((b, tokens, d))?; // [B, N·H, D], particle-major as the original
        let split_heads = |t: Tensor| -> Result<Tensor> {
            t.reshape((b, tokens, self.heads, self.head_dim))? // [B, N·H, nh, hd]
                .transpose(1, 2)? // [B, nh, N·H, hd]
                .contiguous()
        };
        // 1/√hd is applied to q rather than to the scores: the same product, on a tensor
        // N·H/hd times smaller than the score matrix.
        let q = split_heads((self.query.forward(&x)? * (1.0 / (self.head_dim as f64).sqrt()))?)?;
        let k = split_heads(self.key.forward(&x)?)?; // [B, nh, N·H, hd]
        let v = split_heads(self.value.forward(&x)?)?; // [B, nh, N·H, hd]
        let scores = q.matmul(&k.t()?)?; // [B, nh, N·H, N·H]
        let attn = candle_nn::ops::softmax(&scores, D::Minus1)?; // [B, nh, N·H, N·H]
        let y = attn.matmul(&v)?; // [B, nh, N·H, hd]
        let y = y.transpose(1, 2)?.reshape((b, tokens, d))?; // [B, N·H, D]
        self.proj.forward(&y)?.reshape((b, n, h, d)) // [B, N, H, D]
    }

    /// The same with one packed q/k/v matmul and the fused attention kernel.
    fn forward_fused(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, h, d) = x.dims4()?;
        if let Some((qkv, proj)) = &self.frozen {
            let qkv = qkv.forward(x)?.reshape((b, n * h, 3 * d))?; // [B, N·H, 3D]
            let y = ec_kernels::attention(&qkv, self.heads)?; // [B, N·H, D]
            return proj.forward(&y)?.reshape((b, n, h, d)); // [B, N, H, D]
        }
        let w_qkv = Tensor::cat(&[self.query.weight(), self.key.weight(), self.value.weight()], 0)?; // [3D, D]
        let qkv = ec_kernels::linear(x, &w_qkv, None)?.reshape((b, n * h, 3 * d))?; // [B, N·H, 3D]
        let y = ec_kernels::attention(&qkv, self.heads)?; // [B, N·H, D]
        ec_kernels::linear(&y, self.proj.weight(), None)?.reshape((b, n, h, d)) // [B, N, H, D]
    }
}

/// `MLP`: Linear(D→4D) → exact GELU → Linear(4D→D), paths `fc_1`, `proj`.
#[derive(Debug, Clone)]
struct FeedForward {
    fc_1: Linear,
    proj: Linear,
    /// `fc_1` and `proj` packed once for inference.
    frozen: Option<FrozenMlp>,
}

impl FeedForward {
    fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        let d = cfg.width;
        Ok(Self {
            fc_1: linear_transformer(d, 4 * d, true, vb.pp("fc_1"))?,
            proj: linear_transformer(4 * d, d, true, vb.pp("proj"))?,
            frozen: None,
        })
    }

    fn freeze(&mut self) -> Result<()> {
        self.frozen = Some(FrozenMlp::new(&self.fc_1, &self.proj)?);
        Ok(())
    }

    /// `[B, N, H, D] → [B, N, H, D]`.
    fn forward(&self, x: &Tensor, kernels: Kernels) -> Result<Tensor> {
        if let Some(f) = &self.frozen
            && kernels.fused_for(x)
        {
            return f.forward(x);
        }
        linear_nd(&self.proj, &linear_gelu(&self.fc_1, x, kernels)?, kernels)
    }
}

/// `AdaLNPINTBlock`: six separate Linear(D, D) on the conditioning `c` give the attention and
/// MLP scale/shift/gate; gates are used raw (not 1 + gate).
#[derive(Debug, Clone)]
struct AdaLnBlock {
    attn: SelfAttention,
    mlp: FeedForward,
    /// scale_msa
    gamma_1: Linear,
    /// shift_msa
    beta_1: Linear,
    /// scale_mlp
    gamma_2: Linear,
    /// shift_mlp
    beta_2: Linear,
    /// gate_msa
    scale_1: Linear,
    /// gate_mlp
    scale_2: Linear,
    kernels: Kernels,
    /// The six modulations as one Linear `[6D, D]`, packed once for inference.
    frozen_mods: Option<PackedLinear>,
}

impl AdaLnBlock {
    fn new(cfg: &Config, kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        let d = cfg.width;
        let modulation = |name: &str| linear_transformer(d, d, true, vb.pp(name));
        Ok(Self {
            attn: SelfAttention::new(cfg, vb.pp("attn"))?,
            mlp: FeedForward::new(cfg, vb.pp("mlp"))?,
            gamma_1: modulation("gamma_1")?,
            beta_1: modulation("beta_1")?,
            gamma_2: modulation("gamma_2")?,
            beta_2: modulation("beta_2")?,
            scale_1: modulation("scale_1")?,
            scale_2: modulation("scale_2")?,
            kernels,
            frozen_mods: None,
        })
    }

    /// The six modulation Linears as one: weights `[6D, D]`, biases `[6D]`.
    fn modulation_weights(&self) -> Result<(Tensor, Tensor)> {
        let mods = [
            &self.gamma_1,
            &self.beta_1,
            &self.gamma_2,
            &self.beta_2,
            &self.scale_1,
            &self.scale_2,
        ];
        let weights = mods.iter().map(|l| l.weight().clone()).collect::<Vec<_>>();
        let biases = mods
            .iter()
            .map(|l| l.bias().cloned().ok_or_else(|| candle_core::Error::Msg("bias".into())))
            .collect::<Result<Vec<_>>>()?;
        Ok((Tensor::cat(&weights, 0)?, Tensor::cat(&biases, 0)?))
    }

    fn freeze(&mut self) -> Result<()> {
        let (w, b) = self.modulation_weights()?;
        self.frozen_mods = Some(PackedLinear::new(&w, Some(&b))?);
        self.attn.freeze()?;
        self.mlp.freeze()
    }

    /// `x + gate_msa ⊙ Attn(modulate(LN(x)))`, then `x + gate_mlp ⊙ MLP(modulate(LN(x)))`.
    ///
    /// # Shapes
    /// - `x`: `[B, N, H, D]`
    /// - `c`: `[B, H, D]`, one conditioning vector per horizon step, shared by its N tokens
    /// - returns `[B, N, H, D]`
    fn forward(&self, x: &Tensor, c: &Tensor) -> Result<Tensor> {
        if self.kernels.fused_for(x) {
            return self.forward_fused(x, c);
        }
        let scale_msa = self.gamma_1.forward(c)?; // [B, H, D]
        let shift_msa = self.beta_1.forward(c)?; // [B, H, D]
        let scale_mlp = self.gamma_2.forward(c)?; // [B, H, D]
        let shift_mlp = self.beta_2.forward(c)?; // [B, H, D]
        let gate_msa = self.scale_1.forward(c)?.unsqueeze(1)?; // [B, 1, H, D]
        let gate_mlp = self.scale_2.forward(c)?.unsqueeze(1)?; // [B, 1, H, D]

        let h = modulate(&layer_norm(x)?, &shift_msa, &scale_msa)?; // [B, N, H, D]
        let x = (self.attn.forward(&h, Kernels::Reference)?.broadcast_mul(&gate_msa)? + x)?; // [B, N, H, D]
        let h = modulate(&layer_norm(&x)?, &shift_mlp, &scale_mlp)?; // [B, N, H, D]
        self.mlp.forward(&h, Kernels::Reference)?.broadcast_mul(&gate_mlp)? + x // [B, N, H, D]
    }

    /// The same with the six modulations as one matmul and the fused kernels.
    fn forward_fused(&self, x: &Tensor, c: &Tensor) -> Result<Tensor> {
        let d = x.dim(3)?;
        let m = match &self.frozen_mods {
            Some(mods) => mods.forward(c)?,
            None => {
                let (w_mod, b_mod) = self.modulation_weights()?;
                ec_kernels::linear(c, &w_mod, Some(&b_mod))?
            }
        }; // [B, H, 6D]
        let part = |k: usize| m.narrow(2, k * d, d)?.contiguous(); // [B, H, D]
        let [scale_msa, shift_msa, scale_mlp, shift_mlp, gate_msa, gate_mlp] =
            [part(0)?, part(1)?, part(2)?, part(3)?, part(4)?, part(5)?];
        let eps = LN_EPS as f32;
        let y = self
            .attn
            .forward(&ec_kernels::ln_modulate(x, &scale_msa, &shift_msa, eps)?, self.kernels)?;
        let x = ec_kernels::gated_residual(x, &y, &gate_msa)?; // [B, N, H, D]
        let y = self
            .mlp
            .forward(&ec_kernels::ln_modulate(&x, &scale_mlp, &shift_mlp, eps)?, self.kernels)?;
        ec_kernels::gated_residual(&x, &y, &gate_mlp) // [B, N, H, D]
    }
}

/// `FinalLayer`: LN, then modulate with scale `gamma(c)` and shift `beta(c)`; no gate.
#[derive(Debug, Clone)]
struct FinalLayer {
    gamma: Linear,
    beta: Linear,
    kernels: Kernels,
    /// `gamma` and `beta` packed once for inference.
    frozen: Option<(PackedLinear, PackedLinear)>,
}

impl FinalLayer {
    fn new(cfg: &Config, kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        let d = cfg.width;
        Ok(Self {
            gamma: linear_transformer(d, d, true, vb.pp("gamma"))?,
            beta: linear_transformer(d, d, true, vb.pp("beta"))?,
            kernels,
            frozen: None,
        })
    }

    fn freeze(&mut self) -> Result<()> {
        self.frozen = Some((
            PackedLinear::new(self.gamma.weight(), self.gamma.bias())?,
            PackedLinear::new(self.beta.weight(), self.beta.bias())?,
        ));
        Ok(())
    }

    /// `x: [B, N, H, D]`, `c: [B, H, D]` → `[B, N, H, D]`.
    fn forward(&self, x: &Tensor, c: &Tensor) -> Result<Tensor> {
        let (scale, shift) = match &self.frozen {
            Some((gamma, beta)) if self.kernels.fused_for(c) => {
                (gamma.forward(c)?, beta.forward(c)?)
            }
            _ => {
                (linear_nd(&self.gamma, c, self.kernels)?, linear_nd(&self.beta, c, self.kernels)?)
            }
        }; // [B, H, D] each
        if self.kernels.fused_for(x) {
            return ec_kernels::ln_modulate(x, &scale, &shift, LN_EPS as f32);
        }
        modulate(&layer_norm(x)?, &shift, &scale)
    }
}

/// `AdaLNParticleTransformer` (`positional_bias=False`): timestep positional embedding,
/// the AdaLN blocks, the final modulation and a bias-free head Linear(D, D).
#[derive(Debug, Clone)]
pub(crate) struct ParticleTransformer {
    /// `[1, horizon, D]`, N(0, 0.02); added to every token of a timestep.
    pos_emb: Tensor,
    blocks: Vec<AdaLnBlock>,
    ln_f: FinalLayer,
    head: Linear,
    kernels: Kernels,
    /// `head` packed once for inference.
    frozen_head: Option<PackedLinear>,
}

impl ParticleTransformer {
    pub(crate) fn new(cfg: &Config, kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        let d = cfg.width;
        let pos_emb = vb.get_with_hints(
            (1, cfg.horizon, d),
            "pos_emb",
            Init::Randn { mean: 0.0, stdev: INIT_STD },
        )?;
        let blocks = (0..cfg.layers)
            .map(|i| AdaLnBlock::new(cfg, kernels, vb.pp("blocks").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            pos_emb,
            blocks,
            ln_f: FinalLayer::new(cfg, kernels, vb.pp("ln_f"))?,
            head: linear_transformer(d, d, false, vb.pp("head"))?,
            kernels,
            frozen_head: None,
        })
    }

    /// Packs every Linear's weight once (q/k/v and the six modulations concatenated) instead
    /// of at every forward. The weights must not change afterwards (training would leave the
    /// packed copies stale): for loaded policies only.
    pub(crate) fn freeze(&mut self) -> Result<()> {
        self.blocks.iter_mut().try_for_each(AdaLnBlock::freeze)?;
        self.ln_f.freeze()?;
        self.frozen_head = Some(PackedLinear::new(self.head.weight(), None)?);
        Ok(())
    }

    /// # Shapes
    /// - `tokens`: `[B, N, H, D]` with H ≤ horizon, contiguous
    /// - `c`: `[B, H, D]`, `action_tok + t_emb` per horizon step
    /// - returns `[B, N, H, D]`
    pub(crate) fn forward(&self, tokens: &Tensor, c: &Tensor) -> Result<Tensor> {
        let (_, _, h, d) = tokens.dims4()?;
        let pos = self.pos_emb.narrow(1, 0, h)?.reshape((1, 1, h, d))?; // [1, 1, H, D]
        let mut x = tokens.broadcast_add(&pos)?; // [B, N, H, D]
        for block in &self.blocks {
            x = block.forward(&x, c)?; // [B, N, H, D]
        }
        let x = self.ln_f.forward(&x, c)?; // [B, N, H, D]
        match &self.frozen_head {
            Some(head) if self.kernels.fused_for(&x) => head.forward(&x),
            _ => linear_nd(&self.head, &x, self.kernels), // [B, N, H, D]
        }
    }
}
