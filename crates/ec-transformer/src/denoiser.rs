//! The EC-Diffuser denoiser `AdaLNPINTDenoiser` (ICLR 2025; ec-diffuser-spec §1.1–§1.2,
//! original `diffuser/models/pint.py`): it tokenizes a noisy trajectory `[B, H, A + P·F]` into
//! one action token and P entity tokens per horizon step, runs the AdaLN particle transformer
//! over all of them and decodes the x0 estimate in the same layout.
//!
//! Parameter paths are the PyTorch `state_dict` keys (`action_projection.0.weight`,
//! `time_mlp.1.weight`, `particle_transformer.blocks.0.attn.query.weight`, ...), so a converted
//! original checkpoint loads without key remapping.

use candle_core::{DType, Result, Tensor, bail};
use candle_nn::{Init, Linear, Module, VarBuilder};

use crate::config::Config;
use crate::layers::{FrozenMlp, Kernels, Mlp, linear_gelu, linear_nd, linear_torch_default};
use crate::transformer::ParticleTransformer;

/// Scale of the learned action / view encodings, `0.02 · randn` in the original.
const ENCODING_STD: f64 = 0.02;

/// The sinusoidal diffusion-step embedding `SinusoidalPosEmb(dim)`: with `half = dim/2` and
/// `freq_k = exp(−k·ln(10000)/(half−1))`, it is `[sin(t·freq), cos(t·freq)]`, sine block first.
/// `t` is the integer diffusion step, not rescaled.
///
/// # Shapes
/// - `t`: `[B]`, any dtype (integer steps are converted to f32)
/// - returns `[B, dim]` in f32
///
/// `dim` must be even and ≥ 4 ([`Config::validate`] checks this for the width).
pub fn sinusoidal_embedding(t: &Tensor, dim: usize) -> Result<Tensor> {
    if !dim.is_multiple_of(2) || dim < 4 {
        bail!("sinusoidal embedding width must be even and ≥ 4, got {dim}");
    }
    let half = dim / 2;
    let step = (10000f64).ln() / (half - 1) as f64;
    let freqs: Vec<f32> = (0..half).map(|k| (-(k as f64) * step).exp() as f32).collect();
    let freqs = Tensor::from_vec(freqs, (1, half), t.device())?; // [1, half]
    let t = t.to_dtype(DType::F32)?.unsqueeze(1)?; // [B, 1]
    let args = t.broadcast_mul(&freqs)?; // [B, half]
    Tensor::cat(&[args.sin()?, args.cos()?], 1) // [B, dim]
}

/// `time_mlp`: SinusoidalPosEmb(D) → Linear(D→4D) → GELU → Linear(4D→D). The Linears sit at
/// indices 1 and 3 of the original `nn.Sequential`.
#[derive(Debug, Clone)]
struct TimeMlp {
    fc1: Linear,
    fc2: Linear,
    width: usize,
    kernels: Kernels,
    frozen: Option<FrozenMlp>,
}

impl TimeMlp {
    fn new(width: usize, kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc1: linear_torch_default(width, 4 * width, true, vb.pp("1"))?,
            fc2: linear_torch_default(4 * width, width, true, vb.pp("3"))?,
            width,
            kernels,
            frozen: None,
        })
    }

    /// `t: [B]` → `[B, D]` in `dtype`.
    fn forward(&self, t: &Tensor, dtype: DType) -> Result<Tensor> {
        let emb = sinusoidal_embedding(t, self.width)?.to_dtype(dtype)?; // [B, D]
        if let Some(f) = &self.frozen
            && self.kernels.fused_for(&emb)
        {
            return f.forward(&emb);
        }
        linear_nd(&self.fc2, &linear_gelu(&self.fc1, &emb, self.kernels)?, self.kernels) // [B, D]
    }
}

/// The EC-Diffuser denoiser: predicts x0 from a noisy trajectory and the diffusion step.
///
/// Tokens carry no per-entity index, so the network is equivariant to permutations of the
/// entities within a view; a learned embedding per view is all that tells views apart. With
/// `views == 1` it is called `particle_encoding` (Kitchen, ground-truth entities); with
/// `views == 2` `view1_encoding` / `view2_encoding` as in the original; with more views
/// `view{k}_encoding` for k = 1..=views.
#[derive(Debug, Clone)]
pub struct Denoiser {
    cfg: Config,
    action_projection: Mlp,
    particle_projection: Mlp,
    /// `[1, 1, D]`
    action_encoding: Tensor,
    /// One `[1, 1, 1, D]` per view, in view order.
    view_encodings: Vec<Tensor>,
    time_mlp: TimeMlp,
    particle_transformer: ParticleTransformer,
    action_decoder: Mlp,
    particle_decoder: Mlp,
}

/// The parameter names of the view embeddings for `views` views, in view order.
pub fn view_encoding_names(views: usize) -> Vec<String> {
    match views {
        1 => vec!["particle_encoding".to_string()],
        n => (1..=n).map(|k| format!("view{k}_encoding")).collect(),
    }
}

impl Denoiser {
    /// Builds the network, creating (with a `VarMap`-backed `vb`) or loading its parameters.
    ///
    /// With `VarBuilder::from_varmap` every parameter becomes a trainable Var initialised as in
    /// the original: the transformer's Linears N(0, 0.02) with zero bias, the denoiser-level
    /// Linears (time MLP, projections, decoders) with PyTorch's default U(±1/√fan_in), the
    /// action and view encodings and `pos_emb` N(0, 0.02). [`crate::seeded_var_builder`] does
    /// the same reproducibly from a seed.
    ///
    /// Fails if `cfg` does not validate (the message names the field).
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        Self::with_kernels(cfg, Kernels::default(), vb)
    }

    /// [`Denoiser::new`] with a choice of kernels: the fused CPU kernels (the default) or the
    /// composed reference ops. Both compute the same function from the same parameters.
    pub fn with_kernels(cfg: &Config, kernels: Kernels, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::wrap)?;
        let (d, hidden) = (cfg.width, cfg.hidden);
        let encoding = Init::Randn { mean: 0.0, stdev: ENCODING_STD };
        let view_encodings = view_encoding_names(cfg.views)
            .iter()
            .map(|name| vb.get_with_hints((1, 1, 1, d), name, encoding))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            action_projection: Mlp::new(
                cfg.action_dim,
                hidden,
                d,
                kernels,
                vb.pp("action_projection"),
            )?,
            particle_projection: Mlp::new(
                cfg.features,
                hidden,
                d,
                kernels,
                vb.pp("particle_projection"),
            )?,
            action_encoding: vb.get_with_hints((1, 1, d), "action_encoding", encoding)?,
            view_encodings,
            time_mlp: TimeMlp::new(d, kernels, vb.pp("time_mlp"))?,
            particle_transformer: ParticleTransformer::new(
                cfg,
                kernels,
                vb.pp("particle_transformer"),
            )?,
            action_decoder: Mlp::new(d, hidden, cfg.action_dim, kernels, vb.pp("action_decoder"))?,
            particle_decoder: Mlp::new(
                d,
                hidden,
                cfg.features,
                kernels,
                vb.pp("particle_decoder"),
            )?,
        })
    }

    /// The sizes this network was built with.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// The x0 estimate for a noisy trajectory `x` at diffusion step `t`.
    ///
    /// The last axis of `x` is `[action | entities]`, entities view-major, F values each
    /// (spec §1.1). Horizons shorter than `cfg.horizon` are accepted, as in the original
    /// (`pos_emb[:, :H]`); `cond` is not an input: conditioning is done by inpainting outside.
    ///
    /// # Shapes
    /// - `x`: `[B, H, A + P·F]`, H ≤ horizon, in the dtype of the parameters
    /// - `t`: `[B]`, the integer diffusion step (u32, i64 or a float holding an integer)
    /// - returns `[B, H, A + P·F]`
    ///
    /// Internally: `action_tok [B, H, D]`, entity tokens `[B, H, P, D]`, tokens
    /// `[B, N = 1 + P, H, D]`, conditioning `c [B, H, D]`.
    pub fn forward(&self, x: &Tensor, t: &Tensor) -> Result<Tensor> {
        let cfg = &self.cfg;
        let (b, h, width) = x.dims3()?;
        if width != cfg.transition_dim() {
            bail!(
                "denoiser input has {width} values per step, expected action_dim + entities · \
                 features = {} + {} · {} = {}",
                cfg.action_dim,
                cfg.entities(),
                cfg.features,
                cfg.transition_dim()
            );
        }
        if h == 0 || h > cfg.horizon {
            bail!("denoiser input horizon must be in 1..={}, got {h}", cfg.horizon);
        }
        if t.dims() != [b] {
            bail!("diffusion step tensor must have shape [{b}], got {:?}", t.dims());
        }
        let (a, p, f, d) = (cfg.action_dim, cfg.entities(), cfg.features, cfg.width);

        // Tokens (spec §1.2 steps 1–5).
        let actions = x.narrow(2, 0, a)?.contiguous()?; // [B, H, A]
        let entities = x.narrow(2, a, p * f)?.contiguous()?.reshape((b, h, p, f))?; // [B, H, P, F]
        let action_tok =
            self.action_projection.forward(&actions)?.broadcast_add(&self.action_encoding)?; // [B, H, D]
        let entity_tok = self.particle_projection.forward(&entities)?; // [B, H, P, D]
        let entity_tok = entity_tok.broadcast_add(&self.view_embedding()?)?; // [B, H, P, D]
        let tokens = Tensor::cat(&[action_tok.unsqueeze(2)?, entity_tok], 2)?; // [B, H, N, D]

        // Diffusion-step embedding, added to every token (step 6).
        let t_emb = self.time_mlp.forward(t, x.dtype())?; // [B, D]
        let tokens = tokens.broadcast_add(&t_emb.reshape((b, 1, 1, d))?)?; // [B, H, N, D]
        let tokens = tokens.permute((0, 2, 1, 3))?.contiguous()?; // [B, N, H, D]

        // Transformer (steps 7–9); AdaLN conditions on the noisy action token plus t_emb.
        let c = action_tok.broadcast_add(&t_emb.unsqueeze(1)?)?; // [B, H, D]
        let out = self.particle_transformer.forward(&tokens, &c)?; // [B, N, H, D]
        let out = out.permute((0, 2, 1, 3))?.contiguous()?; // [B, H, N, D]

        // Decoders: token 0 → action, tokens 1.. → entities (view-major as the input).
        let action_out = self.action_decoder.forward(&out.narrow(2, 0, 1)?.squeeze(2)?)?; // [B, H, A]
        let entity_out = self.particle_decoder.forward(&out.narrow(2, 1, p)?.contiguous()?)?; // [B, H, P, F]
        let entity_out = entity_out.reshape((b, h, p * f))?; // [B, H, P·F]
        Tensor::cat(&[action_out, entity_out], 2) // [B, H, A + P·F]
    }

    /// For inference on fixed weights (a loaded policy): every Linear of the fused path is
    /// packed once here ([`ec_kernels::PackedLinear`]) rather than at every forward. Training
    /// this network afterwards would leave those copies stale, so only call it on weights that
    /// no longer change.
    pub fn freeze_weights(&mut self) -> Result<()> {
        self.time_mlp.frozen = Some(FrozenMlp::new(&self.time_mlp.fc1, &self.time_mlp.fc2)?);
        for mlp in [
            &mut self.action_projection,
            &mut self.particle_projection,
            &mut self.action_decoder,
            &mut self.particle_decoder,
        ] {
            mlp.freeze()?;
        }
        self.particle_transformer.freeze()
    }

    /// The view embedding of every entity slot, view-major: `[1, 1, P, D]`.
    fn view_embedding(&self) -> Result<Tensor> {
        let (m, d) = (self.cfg.entities_per_view, self.cfg.width);
        let per_view = Tensor::cat(&self.view_encodings, 2)?; // [1, 1, V, D]
        let views = self.view_encodings.len();
        per_view
            .reshape((views, 1, d))? // [V, 1, D]
            .broadcast_as((views, m, d))? // [V, M, D]
            .reshape((1, 1, views * m, d)) // [1, 1, P, D]
    }
}

/// Number of scalar parameters in a `VarMap` (8,089,869 for `Config::paper(3, 2, 24, 10)`).
pub fn num_parameters(varmap: &candle_nn::VarMap) -> usize {
    varmap.all_vars().iter().map(|v| v.elem_count()).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::seeded_var_builder;
    use candle_core::{Device, Var};
    use candle_nn::{AdamW, Optimizer, ParamsAdamW, VarMap};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::collections::{BTreeMap, BTreeSet};

    fn small(views: usize) -> Config {
        Config {
            width: 16,
            hidden: 12,
            layers: 2,
            heads: 4,
            horizon: 3,
            action_dim: 2,
            views,
            entities_per_view: 3,
            features: 4,
            dropout: 0.0,
            qk_init_std: None,
        }
    }

    fn seeded(cfg: &Config, seed: u64) -> Result<(VarMap, Denoiser)> {
        let varmap = VarMap::new();
        let vb = seeded_var_builder(&varmap, seed, DType::F32, &Device::Cpu);
        let net = Denoiser::new(cfg, vb)?;
        Ok((varmap, net))
    }

    /// Values uniform in [−1.5, 1.5), reproducible from `seed`.
    fn uniform(dims: &[usize], seed: u64) -> Result<Tensor> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = dims.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1.5f32..1.5)).collect();
        Tensor::from_vec(v, dims, &Device::Cpu)
    }

    fn max_abs_diff(a: &Tensor, b: &Tensor) -> Result<f32> {
        (a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()
    }

    /// Reorders the entity slots of a `[B, H, A + P·F]` trajectory: slot j of the result is slot
    /// `perm[j]` of `x`. Actions are untouched.
    fn permute_entities(x: &Tensor, cfg: &Config, perm: &[usize]) -> Result<Tensor> {
        let (b, h, _) = x.dims3()?;
        let (a, p, f) = (cfg.action_dim, cfg.entities(), cfg.features);
        let idx = Tensor::from_vec(perm.iter().map(|&i| i as u32).collect(), p, x.device())?;
        let ent = x.narrow(2, a, p * f)?.reshape((b, h, p, f))?.index_select(&idx, 2)?;
        Tensor::cat(&[x.narrow(2, 0, a)?, ent.reshape((b, h, p * f))?], 2)
    }

    fn count(cfg: &Config) -> Result<usize> {
        let varmap = VarMap::new();
        Denoiser::new(cfg, VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu))?;
        Ok(num_parameters(&varmap))
    }

    #[test]
    fn parameter_count_paper_pushcube() -> Result<()> {
        let n = count(&Config::paper(3, 2, 24, 10))?;
        println!("paper(3, 2, 24, 10): {n} parameters");
        assert_eq!(n, 8_089_869);
        Ok(())
    }

    #[test]
    fn parameter_count_paper_kitchen() -> Result<()> {
        // The single-view network has one `particle_encoding` (multiview=False in the original
        // Kitchen config). The spec's table value 8,092,947 is this plus a second view
        // embedding of D = 256 values: the count of a two-view network with A = 9.
        let n = count(&Config::paper(9, 1, 40, 10))?;
        println!("paper(9, 1, 40, 10): {n} parameters");
        assert_eq!(n, 8_092_691);
        let two_views = count(&Config::paper(9, 2, 20, 10))?;
        println!("paper(9, 2, 20, 10): {two_views} parameters");
        assert_eq!(two_views, 8_092_947);
        Ok(())
    }

    #[test]
    fn parameter_count_paper_large() -> Result<()> {
        let n = count(&Config::paper_large(3, 2, 24, 10))?;
        println!("paper_large(3, 2, 24, 10): {n} parameters");
        assert_eq!(n, 60_646_925);
        let n12 = count(&Config::paper_large(3, 2, 24, 12))?;
        println!("paper_large(3, 2, 24, 12): {n12} parameters");
        assert_eq!(n12, 60_648_975);
        Ok(())
    }

    #[test]
    fn parameter_count_cpu_preset() -> Result<()> {
        let n = count(&Config::cpu(3, 2, 24, 10))?;
        println!("cpu(3, 2, 24, 10): {n} parameters");
        assert_eq!(n, 1_437_069);
        Ok(())
    }

    #[test]
    fn parameter_paths_are_the_pytorch_state_dict_keys() -> Result<()> {
        let cfg = small(2);
        let (varmap, _) = seeded(&cfg, 0)?;
        let got: BTreeMap<String, Vec<usize>> = varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::msg("poisoned"))?
            .iter()
            .map(|(k, v)| (k.clone(), v.dims().to_vec()))
            .collect();
        let (d, hid, a, f, h) = (16, 12, 2, 4, 3);
        let mut want: BTreeMap<String, Vec<usize>> = BTreeMap::new();
        let mut put = |k: &str, s: &[usize]| want.insert(k.to_string(), s.to_vec());
        for (m, i, o) in [
            ("action_projection", a, d),
            ("particle_projection", f, d),
            ("action_decoder", d, a),
            ("particle_decoder", d, f),
        ] {
            put(&format!("{m}.0.weight"), &[hid, i]);
            put(&format!("{m}.0.bias"), &[hid]);
            put(&format!("{m}.2.weight"), &[o, hid]);
            put(&format!("{m}.2.bias"), &[o]);
        }
        put("time_mlp.1.weight", &[4 * d, d]);
        put("time_mlp.1.bias", &[4 * d]);
        put("time_mlp.3.weight", &[d, 4 * d]);
        put("time_mlp.3.bias", &[d]);
        put("action_encoding", &[1, 1, d]);
        put("view1_encoding", &[1, 1, 1, d]);
        put("view2_encoding", &[1, 1, 1, d]);
        let tr = "particle_transformer";
        put(&format!("{tr}.pos_emb"), &[1, h, d]);
        put(&format!("{tr}.head.weight"), &[d, d]);
        for m in ["gamma", "beta"] {
            put(&format!("{tr}.ln_f.{m}.weight"), &[d, d]);
            put(&format!("{tr}.ln_f.{m}.bias"), &[d]);
        }
        for i in 0..2 {
            let blk = format!("{tr}.blocks.{i}");
            for m in ["query", "key", "value", "proj"] {
                put(&format!("{blk}.attn.{m}.weight"), &[d, d]);
            }
            put(&format!("{blk}.mlp.fc_1.weight"), &[4 * d, d]);
            put(&format!("{blk}.mlp.fc_1.bias"), &[4 * d]);
            put(&format!("{blk}.mlp.proj.weight"), &[d, 4 * d]);
            put(&format!("{blk}.mlp.proj.bias"), &[d]);
            for m in ["gamma_1", "beta_1", "gamma_2", "beta_2", "scale_1", "scale_2"] {
                put(&format!("{blk}.{m}.weight"), &[d, d]);
                put(&format!("{blk}.{m}.bias"), &[d]);
            }
        }
        assert_eq!(got, want);

        let names = |views| -> Result<BTreeSet<String>> {
            let (varmap, _) = seeded(&small(views), 0)?;
            let all = varmap.data().lock().map_err(|_| candle_core::Error::msg("poisoned"))?;
            Ok(all.keys().filter(|k| k.ends_with("_encoding")).cloned().collect())
        };
        let set = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<BTreeSet<_>>();
        assert_eq!(names(1)?, set(&["action_encoding", "particle_encoding"]));
        assert_eq!(
            names(3)?,
            set(&["action_encoding", "view1_encoding", "view2_encoding", "view3_encoding"])
        );
        Ok(())
    }

    #[test]
    fn initialisation_follows_the_original() -> Result<()> {
        // Through a plain VarMap-backed VarBuilder: the hints alone must give the right init.
        let cfg = Config { width: 64, hidden: 48, ..small(2) };
        let varmap = VarMap::new();
        Denoiser::new(&cfg, VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu))?;
        let vars = varmap.data().lock().map_err(|_| candle_core::Error::msg("poisoned"))?;
        let values = |name: &str| -> Result<Vec<f32>> {
            match vars.get(name) {
                Some(v) => v.as_tensor().flatten_all()?.to_vec1::<f32>(),
                None => Err(candle_core::Error::msg(format!("missing {name}"))),
            }
        };
        let std = |v: &[f32]| {
            let n = v.len() as f32;
            let m = v.iter().sum::<f32>() / n;
            (v.iter().map(|x| (x - m).powi(2)).sum::<f32>() / n).sqrt()
        };
        for name in [
            "particle_transformer.blocks.0.attn.query.weight",
            "particle_transformer.blocks.1.scale_1.weight",
            "particle_transformer.blocks.0.gamma_2.weight",
            "particle_transformer.blocks.0.mlp.fc_1.weight",
            "particle_transformer.ln_f.beta.weight",
            "particle_transformer.head.weight",
        ] {
            let s = std(&values(name)?);
            assert!((s - 0.02).abs() < 0.002, "{name}: std {s}, want 0.02");
        }
        for name in [
            "particle_transformer.blocks.0.scale_1.bias",
            "particle_transformer.blocks.1.mlp.proj.bias",
            "particle_transformer.ln_f.gamma.bias",
        ] {
            assert!(values(name)?.iter().all(|&x| x == 0.0), "{name} must start at zero");
        }
        let pos = values("particle_transformer.pos_emb")?;
        assert!((std(&pos) - 0.02).abs() < 0.005 && pos.iter().all(|x| x.abs() < 0.15));
        // PyTorch default: U(±1/√fan_in) for weight and bias, std bound/√3.
        for (name, fan_in) in [
            ("time_mlp.1.weight", 64),
            ("time_mlp.3.weight", 256),
            ("time_mlp.3.bias", 256),
            ("particle_projection.2.weight", 48),
            ("action_decoder.0.weight", 64),
        ] {
            let v = values(name)?;
            let bound = 1.0 / (fan_in as f32).sqrt();
            assert!(v.iter().all(|x| x.abs() <= bound), "{name} outside ±1/√{fan_in}");
            let s = std(&v);
            let want = bound / 3f32.sqrt();
            assert!((s - want).abs() < 0.15 * want, "{name}: std {s}, want {want}");
        }
        let enc = values("view1_encoding")?;
        assert!(enc.iter().any(|&x| x != 0.0) && enc.iter().all(|x| x.abs() < 0.15));
        Ok(())
    }

    #[test]
    fn qk_init_std_scales_only_the_queries_and_keys() -> Result<()> {
        let base = Config { width: 64, hidden: 48, ..small(2) };
        let wide = Config { qk_init_std: Some(0.08), ..base.clone() };
        let (a, _) = seeded(&base, 3)?;
        let (b, _) = seeded(&wide, 3)?;
        let get = |m: &VarMap, name: &str| -> Result<Vec<f32>> {
            let vars = m.data().lock().map_err(|_| candle_core::Error::msg("poisoned"))?;
            vars[name].as_tensor().flatten_all()?.to_vec1::<f32>()
        };
        for name in ["blocks.0.attn.query.weight", "blocks.1.attn.key.weight"] {
            let name = format!("particle_transformer.{name}");
            let (x, y) = (get(&a, &name)?, get(&b, &name)?);
            // The same seeded draws, four times as large.
            assert!(x.iter().zip(&y).all(|(x, y)| (4.0 * x - y).abs() <= 1e-6 * y.abs().max(1.0)));
        }
        for name in ["blocks.0.attn.value.weight", "blocks.0.attn.proj.weight", "head.weight"] {
            let name = format!("particle_transformer.{name}");
            assert_eq!(get(&a, &name)?, get(&b, &name)?, "{name}");
        }
        // `None` is not written, so a config saved before the option reads and hashes the same.
        let json = serde_json::to_value(&base).map_err(candle_core::Error::wrap)?;
        assert!(json.get("qk_init_std").is_none());
        let back: Config = serde_json::from_value(json).map_err(candle_core::Error::wrap)?;
        assert_eq!(back, base);
        Ok(())
    }

    #[test]
    fn forward_keeps_the_trajectory_shape_and_rejects_bad_inputs() -> Result<()> {
        let cfg = small(2);
        let (_, net) = seeded(&cfg, 1)?;
        let x = uniform(&[5, 3, cfg.transition_dim()], 2)?;
        let t = Tensor::new(&[0u32, 1, 2, 3, 4], &Device::Cpu)?;
        let y = net.forward(&x, &t)?;
        assert_eq!(y.dims(), [5, 3, 2 + 6 * 4]);
        assert!(y.flatten_all()?.to_vec1::<f32>()?.iter().all(|v| v.is_finite()));
        // i64 steps give the same result as u32 steps.
        let y64 = net.forward(&x, &t.to_dtype(DType::I64)?)?;
        assert_eq!(max_abs_diff(&y, &y64)?, 0.0);
        // A shorter horizon uses the first rows of pos_emb, as the original.
        assert_eq!(net.forward(&x.narrow(1, 0, 2)?, &t)?.dims(), [5, 2, 26]);

        let err = net.forward(&uniform(&[5, 3, 25], 0)?, &t).expect_err("wrong width");
        assert!(err.to_string().contains("expected action_dim"), "{err}");
        assert!(net.forward(&uniform(&[5, 4, 26], 0)?, &t).is_err(), "horizon too long");
        assert!(net.forward(&x, &t.narrow(0, 0, 4)?).is_err(), "one step per sample");
        let bad = Config { heads: 5, ..cfg };
        let err = Denoiser::new(&bad, VarBuilder::zeros(DType::F32, &Device::Cpu))
            .expect_err("invalid config");
        assert!(err.to_string().contains("16 % 5 != 0"), "{err}");
        Ok(())
    }

    #[test]
    fn seeded_init_is_reproducible() -> Result<()> {
        let cfg = small(2);
        let x = uniform(&[2, 3, cfg.transition_dim()], 3)?;
        let t = Tensor::new(&[1u32, 4], &Device::Cpu)?;
        let y1 = seeded(&cfg, 11)?.1.forward(&x, &t)?;
        let y2 = seeded(&cfg, 11)?.1.forward(&x, &t)?;
        let y3 = seeded(&cfg, 12)?.1.forward(&x, &t)?;
        assert_eq!(max_abs_diff(&y1, &y2)?, 0.0);
        assert!(max_abs_diff(&y1, &y3)? > 1e-3);
        Ok(())
    }

    #[test]
    fn equivariant_to_permutations_within_a_view_but_not_across_views() -> Result<()> {
        let cfg = small(2); // P = 6: view 0 is slots 0..3, view 1 is slots 3..6
        let (mut varmap, net) = seeded(&cfg, 5)?;
        let x = uniform(&[2, 3, cfg.transition_dim()], 6)?;
        let t = Tensor::new(&[2u32, 0], &Device::Cpu)?;
        let y = net.forward(&x, &t)?;
        let a = cfg.action_dim;

        for perm in [[2, 0, 1, 3, 4, 5], [0, 1, 2, 5, 3, 4], [1, 2, 0, 4, 5, 3]] {
            let y_perm = net.forward(&permute_entities(&x, &cfg, &perm)?, &t)?;
            let want = permute_entities(&y, &cfg, &perm)?;
            let err = max_abs_diff(&y_perm, &want)?;
            assert!(err < 1e-5, "within-view permutation {perm:?}: max error {err}");
            let action_err = max_abs_diff(&y_perm.narrow(2, 0, a)?, &y.narrow(2, 0, a)?)?;
            assert!(action_err < 1e-5, "actions changed by {action_err}");
        }

        // Swapping an entity of view 0 with one of view 1 changes what each is: the view
        // embedding enters the computation.
        let across = [4, 1, 2, 3, 0, 5];
        let y_perm = net.forward(&permute_entities(&x, &cfg, &across)?, &t)?;
        let gap = max_abs_diff(&y_perm, &permute_entities(&y, &cfg, &across)?)?;
        println!("across-view permutation: output differs by {gap}");
        assert!(gap > 1e-4, "across-view permutation commuted (max difference {gap})");

        // Control: with identical view embeddings the same swap commutes.
        let v1 = varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::msg("poisoned"))?
            .get("view1_encoding")
            .map(|v| v.as_tensor().copy())
            .ok_or_else(|| candle_core::Error::msg("missing view1_encoding"))??;
        varmap.set_one("view2_encoding", &v1)?;
        let y = net.forward(&x, &t)?;
        let y_perm = net.forward(&permute_entities(&x, &cfg, &across)?, &t)?;
        let err = max_abs_diff(&y_perm, &permute_entities(&y, &cfg, &across)?)?;
        assert!(err < 1e-5, "with equal view embeddings: max error {err}");
        Ok(())
    }

    #[test]
    fn every_parameter_receives_a_gradient() -> Result<()> {
        let cfg = small(2);
        let (varmap, fused) = seeded(&cfg, 7)?;
        let vb = candle_nn::VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let reference = Denoiser::with_kernels(&cfg, Kernels::Reference, vb)?;
        for net in [fused, reference] {
            every_parameter_receives_a_gradient_through(&cfg, &varmap, &net)?;
        }
        Ok(())
    }

    fn every_parameter_receives_a_gradient_through(
        cfg: &Config,
        varmap: &VarMap,
        net: &Denoiser,
    ) -> Result<()> {
        let x = uniform(&[2, 3, cfg.transition_dim()], 8)?;
        let t = Tensor::new(&[1u32, 3], &Device::Cpu)?;
        let loss = net.forward(&x, &t)?.sqr()?.sum_all()?;
        let grads = loss.backward()?;
        let vars: Vec<(String, Var)> = varmap
            .data()
            .lock()
            .map_err(|_| candle_core::Error::msg("poisoned"))?
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        assert_eq!(vars.len(), 4 * 4 + 4 + 3 + 1 + 1 + 4 + 2 * (4 + 4 + 12));
        let mut missing = Vec::new();
        for (name, var) in &vars {
            let norm = match grads.get(var.as_tensor()) {
                Some(g) => g.abs()?.sum_all()?.to_scalar::<f32>()?,
                None => 0.0,
            };
            if !(norm > 0.0 && norm.is_finite()) {
                missing.push(format!("{name} (|grad|₁ = {norm})"));
            }
        }
        assert!(missing.is_empty(), "no gradient reaches: {missing:?}");
        Ok(())
    }

    #[test]
    fn fused_kernels_match_the_reference_ops_in_outputs_and_gradients() -> Result<()> {
        // Two horizons: the full one and a shorter one (pos_emb[:, :H]).
        for (cfg, h) in [(small(2), 3), (small(1), 2)] {
            let (varmap, fused) = seeded(&cfg, 21)?;
            let vb = candle_nn::VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
            let reference = Denoiser::with_kernels(&cfg, Kernels::Reference, vb)?;
            let x = uniform(&[3, h, cfg.transition_dim()], 22)?;
            let t = Tensor::new(&[0u32, 2, 4], &Device::Cpu)?;
            let w = uniform(&[3, h, cfg.transition_dim()], 23)?;
            let run = |net: &Denoiser| -> Result<(Tensor, candle_core::backprop::GradStore)> {
                let y = net.forward(&x, &t)?;
                let grads = (&y * &w)?.sum_all()?.backward()?;
                Ok((y, grads))
            };
            let (y_f, g_f) = run(&fused)?;
            let (y_r, g_r) = run(&reference)?;
            let scale = y_r.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
            assert!(max_abs_diff(&y_f, &y_r)? <= 1e-5 * (1.0 + scale), "outputs differ");
            for (name, var) in varmap.data().lock().expect("varmap").iter() {
                let (a, b) = (
                    g_f.get(var.as_tensor()).expect("fused gradient"),
                    g_r.get(var.as_tensor()).expect("reference gradient"),
                );
                let scale = b.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
                let diff = max_abs_diff(a, b)?;
                assert!(diff <= 1e-4 * (1.0 + scale), "{name}: gradients differ by {diff}");
            }
        }
        Ok(())
    }

    #[test]
    fn frozen_weights_give_the_same_outputs() -> Result<()> {
        let cfg = small(2);
        let (_varmap, net) = seeded(&cfg, 31)?;
        let x = uniform(&[2, 3, cfg.transition_dim()], 32)?;
        let t = Tensor::new(&[1u32, 3], &Device::Cpu)?;
        let before = net.forward(&x, &t)?.flatten_all()?.to_vec1::<f32>()?;
        let mut frozen = net.clone();
        frozen.freeze_weights()?;
        assert_eq!(frozen.forward(&x, &t)?.flatten_all()?.to_vec1::<f32>()?, before);
        Ok(())
    }

    #[test]
    fn time_embedding_matches_a_hand_computation() -> Result<()> {
        let t = Tensor::new(&[0u32, 3], &Device::Cpu)?;
        let e = sinusoidal_embedding(&t, 8)?.to_vec2::<f32>()?;
        // half = 4, freq_k = 10000^(−k/3) = [1, 0.0464158883, 0.0021544347, 0.0001].
        assert_eq!(e[0], [0., 0., 0., 0., 1., 1., 1., 1.]);
        let want = [
            3f64.sin(),
            (3.0 * 0.046_415_888_336_127_774f64).sin(),
            (3.0 * 0.002_154_434_690_031_882_5f64).sin(),
            (3.0 * 1e-4f64).sin(),
            3f64.cos(),
            (3.0 * 0.046_415_888_336_127_774f64).cos(),
            (3.0 * 0.002_154_434_690_031_882_5f64).cos(),
            (3.0 * 1e-4f64).cos(),
        ];
        // The same numbers, spelled out: sin block first, then cos.
        let literal = [
            0.141_120_01,
            0.138_798_1,
            0.006_463_259,
            0.000_3,
            -0.989_992_5,
            0.990_320_7,
            0.999_979_1,
            1.0,
        ];
        for ((got, w), l) in e[1].iter().zip(want).zip(literal) {
            assert!((f64::from(*got) - w).abs() < 1e-6, "{got} vs {w}");
            assert!((got - l).abs() < 1e-6, "{got} vs {l}");
        }
        assert!(sinusoidal_embedding(&t, 7).is_err());
        Ok(())
    }

    /// An independent, loop-by-loop f64 evaluation of spec §1.2–§1.4 from the stored weights.
    mod reference {
        use super::*;

        pub(super) struct Weights(pub BTreeMap<String, Vec<f64>>);

        impl Weights {
            pub(super) fn from(varmap: &VarMap) -> Result<Self> {
                let vars = varmap.data().lock().map_err(|_| candle_core::Error::msg("poisoned"))?;
                let mut out = BTreeMap::new();
                for (k, v) in vars.iter() {
                    out.insert(k.clone(), v.as_tensor().flatten_all()?.to_vec1::<f32>()?);
                }
                Ok(Self(
                    out.into_iter()
                        .map(|(k, v)| (k, v.into_iter().map(f64::from).collect()))
                        .collect(),
                ))
            }

            fn get(&self, k: &str) -> &[f64] {
                self.0.get(k).map(Vec::as_slice).unwrap_or_else(|| panic!("missing {k}"))
            }

            /// `y = W x + b` with `W` stored `[out, in]`.
            fn linear(&self, name: &str, x: &[f64], bias: bool) -> Vec<f64> {
                let w = self.get(&format!("{name}.weight"));
                let out = w.len() / x.len();
                (0..out)
                    .map(|o| {
                        let dot: f64 = (0..x.len()).map(|i| w[o * x.len() + i] * x[i]).sum();
                        dot + if bias { self.get(&format!("{name}.bias"))[o] } else { 0.0 }
                    })
                    .collect()
            }

            fn mlp(&self, name: &str, x: &[f64]) -> Vec<f64> {
                let h: Vec<f64> =
                    self.linear(&format!("{name}.0"), x, true).into_iter().map(gelu).collect();
                self.linear(&format!("{name}.2"), &h, true)
            }
        }

        /// Abramowitz & Stegun 7.1.26 (|error| ≤ 1.5e-7).
        fn erf(x: f64) -> f64 {
            let s = x.signum();
            let x = x.abs();
            let t = 1.0 / (1.0 + 0.327_591_1 * x);
            let poly = t
                * (0.254_829_592
                    + t * (-0.284_496_736
                        + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
            s * (1.0 - poly * (-x * x).exp())
        }

        fn gelu(x: f64) -> f64 {
            0.5 * x * (1.0 + erf(x / std::f64::consts::SQRT_2))
        }

        fn add(a: &[f64], b: &[f64]) -> Vec<f64> {
            a.iter().zip(b).map(|(x, y)| x + y).collect()
        }

        fn ln_modulate(x: &[f64], shift: &[f64], scale: &[f64]) -> Vec<f64> {
            let n = x.len() as f64;
            let mean = x.iter().sum::<f64>() / n;
            let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
            let inv = 1.0 / (var + 1e-6).sqrt();
            (0..x.len()).map(|i| (x[i] - mean) * inv * (1.0 + scale[i]) + shift[i]).collect()
        }

        /// One sample: `x [H][A + P·F]`, step `t` → `[H][A + P·F]`.
        pub(super) fn forward(w: &Weights, cfg: &Config, x: &[Vec<f64>], t: f64) -> Vec<Vec<f64>> {
            let (a, p, f, d) = (cfg.action_dim, cfg.entities(), cfg.features, cfg.width);
            let (nh, hd) = (cfg.heads, cfg.head_dim());
            let h = x.len();
            let half = d / 2;
            let mut sincos = vec![0.0; d];
            for k in 0..half {
                let freq = (-(k as f64) * 10000f64.ln() / (half - 1) as f64).exp();
                sincos[k] = (t * freq).sin();
                sincos[half + k] = (t * freq).cos();
            }
            let hidden: Vec<f64> =
                w.linear("time_mlp.1", &sincos, true).into_iter().map(gelu).collect();
            let temb = w.linear("time_mlp.3", &hidden, true);
            let views = view_encoding_names(cfg.views);

            // tokens[n][τ], n = 0 the action.
            let mut c = Vec::new();
            let mut tokens = vec![vec![Vec::new(); h]; 1 + p];
            for tau in 0..h {
                let act = add(&w.mlp("action_projection", &x[tau][..a]), w.get("action_encoding"));
                c.push(add(&act, &temb));
                tokens[0][tau] = act;
                for e in 0..p {
                    let feat = &x[tau][a + e * f..a + (e + 1) * f];
                    let view = w.get(&views[e / cfg.entities_per_view]);
                    tokens[1 + e][tau] = add(&w.mlp("particle_projection", feat), view);
                }
            }
            let pos = w.get("particle_transformer.pos_emb");
            for tok in tokens.iter_mut() {
                for (tau, v) in tok.iter_mut().enumerate() {
                    *v = add(&add(v, &temb), &pos[tau * d..(tau + 1) * d]);
                }
            }
            let all = |tokens: &Vec<Vec<Vec<f64>>>| -> Vec<(usize, Vec<f64>)> {
                let mut flat = Vec::new();
                for tok in tokens {
                    for (tau, v) in tok.iter().enumerate() {
                        flat.push((tau, v.clone()));
                    }
                }
                flat
            };
            for l in 0..cfg.layers {
                let blk = format!("particle_transformer.blocks.{l}");
                let m = |name: &str, tau: usize| w.linear(&format!("{blk}.{name}"), &c[tau], true);
                // Attention over all (n, τ).
                let flat = all(&tokens);
                let hs: Vec<Vec<f64>> = flat
                    .iter()
                    .map(|(tau, v)| ln_modulate(v, &m("beta_1", *tau), &m("gamma_1", *tau)))
                    .collect();
                let proj = |name: &str| -> Vec<Vec<f64>> {
                    hs.iter().map(|v| w.linear(&format!("{blk}.attn.{name}"), v, false)).collect()
                };
                let (q, k, v) = (proj("query"), proj("key"), proj("value"));
                let mut out = Vec::new();
                for qi in &q {
                    let mut y = vec![0.0; d];
                    for head in 0..nh {
                        let r = head * hd..(head + 1) * hd;
                        let scores: Vec<f64> = k
                            .iter()
                            .map(|kj| {
                                r.clone().map(|c| qi[c] * kj[c]).sum::<f64>() / (hd as f64).sqrt()
                            })
                            .collect();
                        let max = scores.iter().cloned().fold(f64::MIN, f64::max);
                        let ex: Vec<f64> = scores.iter().map(|s| (s - max).exp()).collect();
                        let z: f64 = ex.iter().sum();
                        for (exj, vj) in ex.iter().zip(&v) {
                            for c in r.clone() {
                                y[c] += exj / z * vj[c];
                            }
                        }
                    }
                    out.push(w.linear(&format!("{blk}.attn.proj"), &y, false));
                }
                for (i, (tau, _)) in flat.iter().enumerate() {
                    let (n, tau) = (i / h, *tau);
                    let gate = m("scale_1", tau);
                    for c in 0..d {
                        tokens[n][tau][c] += gate[c] * out[i][c];
                    }
                }
                for tok in tokens.iter_mut() {
                    for (tau, v) in tok.iter_mut().enumerate() {
                        let hmod = ln_modulate(v, &m("beta_2", tau), &m("gamma_2", tau));
                        let inner: Vec<f64> = w
                            .linear(&format!("{blk}.mlp.fc_1"), &hmod, true)
                            .into_iter()
                            .map(gelu)
                            .collect();
                        let mlp = w.linear(&format!("{blk}.mlp.proj"), &inner, true);
                        let gate = m("scale_2", tau);
                        for c in 0..d {
                            v[c] += gate[c] * mlp[c];
                        }
                    }
                }
            }
            let fin = |name: &str, tau: usize| {
                w.linear(&format!("particle_transformer.ln_f.{name}"), &c[tau], true)
            };
            (0..h)
                .map(|tau| {
                    let mut row = Vec::new();
                    for (n, tok) in tokens.iter().enumerate() {
                        let z = ln_modulate(&tok[tau], &fin("beta", tau), &fin("gamma", tau));
                        let z = w.linear("particle_transformer.head", &z, false);
                        let dec = if n == 0 { "action_decoder" } else { "particle_decoder" };
                        row.extend(w.mlp(dec, &z));
                    }
                    row
                })
                .collect()
        }
    }

    #[test]
    fn forward_matches_a_loop_by_loop_reference() -> Result<()> {
        for views in [1, 2] {
            let cfg = small(views);
            let (varmap, net) = seeded(&cfg, 21 + views as u64)?;
            let x = uniform(&[2, 3, cfg.transition_dim()], 22)?;
            let steps = [4u32, 0];
            let y = net.forward(&x, &Tensor::new(&steps, &Device::Cpu)?)?.to_vec3::<f32>()?;
            let w = reference::Weights::from(&varmap)?;
            let xs = x.to_dtype(DType::F64)?.to_vec3::<f64>()?;
            let mut worst = 0f64;
            for (b, step) in steps.iter().enumerate() {
                let want = reference::forward(&w, &cfg, &xs[b], f64::from(*step));
                for (got_row, want_row) in y[b].iter().zip(&want) {
                    assert_eq!(got_row.len(), want_row.len());
                    for (g, r) in got_row.iter().zip(want_row) {
                        worst = worst.max((f64::from(*g) - r).abs());
                    }
                }
            }
            println!("views = {views}: max |candle − reference| = {worst:e}");
            assert!(worst < 1e-4, "views = {views}: candle and reference differ by {worst}");
        }
        Ok(())
    }

    #[test]
    fn tiny_network_overfits_four_trajectories() -> Result<()> {
        let cfg = Config { width: 32, hidden: 32, ..small(2) };
        let (varmap, net) = seeded(&cfg, 31)?;
        let x = uniform(&[4, 3, cfg.transition_dim()], 32)?;
        let target = uniform(&[4, 3, cfg.transition_dim()], 33)?;
        let t = Tensor::new(&[1u32, 1, 1, 1], &Device::Cpu)?;
        let params = ParamsAdamW { lr: 3e-3, weight_decay: 0.0, ..Default::default() };
        let mut opt = AdamW::new(varmap.all_vars(), params)?;
        let mse = |net: &Denoiser| -> Result<Tensor> {
            (net.forward(&x, &t)? - &target)?.sqr()?.mean_all()
        };
        let first = mse(&net)?.to_scalar::<f32>()?;
        let start = std::time::Instant::now();
        let mut last = first;
        for _ in 0..300 {
            let loss = mse(&net)?;
            last = loss.to_scalar::<f32>()?;
            opt.backward_step(&loss)?;
        }
        let last = mse(&net)?.to_scalar::<f32>()?.min(last);
        println!("overfit: loss {first:.4} → {last:.5} in 300 steps, {:?}", start.elapsed());
        assert!(last * 10.0 <= first, "loss only went from {first} to {last}");
        Ok(())
    }
}
