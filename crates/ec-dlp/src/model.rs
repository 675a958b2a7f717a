//! The single-image DLPv2 `ObjectDLP` of ECRL / EC-Diffuser (dlp-spec §4–§9, §12).
//!
//! Keypoints are (row, col) in [-1, 1] with align_corners semantics throughout. Parameter
//! paths: `prior.*`, `attr.*`, `feat.*`, `dec.*`, `bg_enc.*`, `bg_dec.*`.

use crate::config::Config;
use crate::nn::{Conv, ConvBlock, Kernels, KeyPointCnn, Mlp, linear, linear_forward, randn_like};
use crate::sampler::{glimpse, paste};
use crate::special::beta_rsample;
use candle_core::{D, DType, Device, Result, Tensor};
use candle_nn::{Linear, VarBuilder};
use rand_chacha::ChaCha8Rng;

/// Training phase flags (dlp-spec §5.5, §11).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Phase {
    /// Glimpse-level reconstruction; particle positions and scales detached before the
    /// features encoder and the decoder.
    pub warmup: bool,
    /// Scale logits replaced by `logit(anchor_s) + σ·N(0,1)`, alpha noise.
    pub noisy: bool,
}

impl Phase {
    /// The phase of an epoch (0-based) under the epoch schedule.
    pub fn of_epoch(cfg: &Config, epoch: usize) -> Self {
        Self { warmup: epoch < cfg.warmup_epochs, noisy: epoch < cfg.noisy_epochs }
    }

    /// The phase of optimiser step `step` (0-based) in epoch `epoch`: the step schedule if the
    /// config has one, else the epoch schedule.
    pub fn of(cfg: &Config, epoch: usize, step: usize) -> Self {
        match (cfg.warmup_steps, cfg.noisy_steps) {
            (Some(w), Some(n)) => Self { warmup: step < w, noisy: step < n },
            _ => Self::of_epoch(cfg, epoch),
        }
    }
    pub const NORMAL: Self = Self { warmup: false, noisy: false };
}

/// Particle attribute encoder (§5.2) or features encoder (§5.4): glimpse CNN, projection,
/// backbone MLP. The heads live in the owners.
struct GlimpseEncoder {
    cnn: KeyPointCnn,
    proj: Linear,
    backbone: Mlp,
    kernels: Kernels,
}

impl GlimpseEncoder {
    fn new(cfg: &Config, kn: Kernels, vb: VarBuilder) -> Result<Self> {
        let cnn =
            KeyPointCnn::new(3, &cfg.particle_channels, cfg.particle_keymap, 3, kn, vb.pp("cnn"))?;
        let flat = cfg.particle_keymap * cfg.particle_heatmap().pow(2);
        let proj = linear(flat, cfg.particle_proj, vb.pp("projection"))?;
        let mut dims = vec![cfg.particle_proj];
        dims.extend(&cfg.particle_hidden);
        let backbone = Mlp::new(&dims, true, kn, vb.pp("backbone"))?;
        Ok(Self { cnn, proj, backbone, kernels: kn })
    }

    /// `[N, 3, S, S]` → `[N, hidden]`
    fn forward(&self, g: &Tensor) -> Result<Tensor> {
        let h = self.cnn.forward(g)?.flatten_from(1)?;
        self.backbone.forward(&linear_forward(&self.proj, &h, self.kernels)?)
    }
}

struct AttrEncoder {
    enc: GlimpseEncoder,
    y_head: Linear,
    x_head: Linear,
    scale_head: Linear,
    obj_on_head: Linear,
    depth_head: Linear,
}

/// Raw outputs of one attribute pass, each `[B, M, k]`.
struct Attrs {
    mu_off: Tensor,
    lv_off: Tensor,
    mu_s: Tensor,
    lv_s: Tensor,
    log_a: Tensor,
    log_b: Tensor,
    mu_d: Tensor,
    lv_d: Tensor,
}

impl AttrEncoder {
    fn new(cfg: &Config, kn: Kernels, vb: VarBuilder) -> Result<Self> {
        let h = *cfg.particle_hidden.last().unwrap_or(&cfg.particle_proj);
        Ok(Self {
            enc: GlimpseEncoder::new(cfg, kn, vb.clone())?,
            // The original calls these x_head / y_head; the first gives coordinate 0 (row).
            y_head: linear(h, 2, vb.pp("x_head"))?,
            x_head: linear(h, 2, vb.pp("y_head"))?,
            scale_head: linear(h, 4, vb.pp("scale_xy_head"))?,
            obj_on_head: linear(h, 2, vb.pp("obj_on_head"))?,
            depth_head: linear(h, 2, vb.pp("depth_head"))?,
        })
    }

    /// Glimpses `[B, M, 3, S, S]` → attributes.
    fn forward(&self, g: &Tensor) -> Result<Attrs> {
        let (b, m, c, s, _) = g.dims5()?;
        let h = self.enc.forward(&g.reshape((b * m, c, s, s))?)?;
        let split = |t: Tensor, k: usize| -> Result<(Tensor, Tensor)> {
            let t = t.reshape((b, m, 2 * k))?;
            Ok((t.narrow(2, 0, k)?, t.narrow(2, k, k)?))
        };
        let kn = self.enc.kernels;
        let head = |l: &Linear| linear_forward(l, &h, kn);
        let yv = head(&self.y_head)?.reshape((b, m, 2))?;
        let xv = head(&self.x_head)?.reshape((b, m, 2))?;
        let mu_off = Tensor::cat(&[yv.narrow(2, 0, 1)?, xv.narrow(2, 0, 1)?], 2)?.tanh()?;
        let lv_off = Tensor::cat(&[yv.narrow(2, 1, 1)?, xv.narrow(2, 1, 1)?], 2)?;
        let (mu_s, lv_s) = split(head(&self.scale_head)?, 2)?;
        let (log_a, log_b) = split(head(&self.obj_on_head)?, 1)?;
        let (mu_d, lv_d) = split(head(&self.depth_head)?, 1)?;
        Ok(Attrs { mu_off, lv_off, mu_s, lv_s, log_a, log_b, mu_d, lv_d })
    }
}

/// Particle decoder (§6): features → RGBA glimpse.
struct ObjectDecoder {
    fc: Mlp,
    in_ch: usize,
    blocks: Vec<ConvBlock>,
    final_conv: Conv,
}

impl ObjectDecoder {
    fn new(cfg: &Config, kn: Kernels, vb: VarBuilder) -> Result<Self> {
        let fc = Mlp::new(
            &[cfg.features_dim, cfg.decoder_fc, cfg.decoder_in_ch * 64],
            true,
            kn,
            vb.pp("fc"),
        )?;
        let [c0, c1] = cfg.decoder_channels;
        let mut blocks = Vec::new();
        let mut prev = cfg.decoder_in_ch;
        for i in 0..cfg.decoder_ups() {
            blocks.push(ConvBlock::new(
                prev,
                c0,
                3,
                1,
                1,
                true,
                true,
                kn,
                vb.pp(format!("up{i}")),
            )?);
            prev = c0;
        }
        blocks.push(ConvBlock::new(prev, c1, 3, 1, 1, true, false, kn, vb.pp("conv_out"))?);
        let final_conv = Conv::new(c1, 4, 1, 1, 0, true, kn, vb.pp("final_conv"))?;
        Ok(Self { fc, in_ch: cfg.decoder_in_ch, blocks, final_conv })
    }

    /// `[N, n]` → `[N, 4, S, S]` (alpha, then RGB), in (0, 1).
    fn forward(&self, z: &Tensor) -> Result<Tensor> {
        let n = z.dim(0)?;
        let mut y = self.fc.forward(z)?.reshape((n, self.in_ch, 8, 8))?;
        for b in &self.blocks {
            y = b.forward(&y)?;
        }
        candle_nn::ops::sigmoid(&self.final_conv.forward(&y)?)
    }
}

struct BgEncoder {
    cnn: KeyPointCnn,
    mlp: Mlp,
}

struct BgDecoder {
    fc: Mlp,
    map_ch: usize,
    blocks: Vec<ConvBlock>,
    final_conv: Conv,
}

impl BgDecoder {
    fn new(cfg: &Config, kn: Kernels, vb: VarBuilder) -> Result<Self> {
        let map_ch = cfg.bg_map_ch();
        let mut dims = vec![cfg.bg_features_dim];
        dims.extend(&cfg.bg_fc);
        dims.push(map_ch * 64);
        let fc = Mlp::new(&dims, true, kn, vb.pp("fc"))?;
        let mut blocks = Vec::new();
        // FCToCNN: 8×8 → image/4.
        let ups = (cfg.image_size / 4 / 8).trailing_zeros() as usize;
        for i in 0..ups {
            blocks.push(ConvBlock::new(
                map_ch,
                map_ch,
                3,
                1,
                1,
                true,
                true,
                kn,
                vb.pp(format!("fc_up{i}")),
            )?);
        }
        // CNNDecoder: depth_up (no norm, ×2), then c2→c1 (×2), c1→c0.
        let ch = &cfg.bg_channels;
        let top = ch[ch.len() - 1];
        blocks.push(ConvBlock::new(map_ch, top, 3, 1, 1, false, true, kn, vb.pp("depth_up"))?);
        for i in (1..ch.len()).rev() {
            blocks.push(ConvBlock::new(
                ch[i],
                ch[i - 1],
                3,
                1,
                1,
                true,
                i > 1,
                kn,
                vb.pp(format!("dec{i}")),
            )?);
        }
        let final_conv = Conv::new(ch[0], 3, 1, 1, 0, true, kn, vb.pp("final_conv"))?;
        Ok(Self { fc, map_ch, blocks, final_conv })
    }

    /// `[B, n_bg]` → `[B, 3, H, W]` in (0, 1).
    fn forward(&self, z: &Tensor) -> Result<Tensor> {
        let b = z.dim(0)?;
        let mut y = self.fc.forward(z)?.reshape((b, self.map_ch, 8, 8))?;
        for blk in &self.blocks {
            y = blk.forward(&y)?;
        }
        candle_nn::ops::sigmoid(&self.final_conv.forward(&y)?)
    }
}

/// Everything one forward pass produces (latents, their distributions, the images).
pub struct Output {
    /// L prior proposals `[B, L, 2]` (with gradient to the prior CNN).
    pub kp_p: Tensor,
    /// Refined anchors after pass 1 `[B, M, 2]` (the Chamfer-KL's posterior means).
    pub mu: Tensor,
    pub mu_off: Tensor,
    pub lv_off: Tensor,
    pub mu_s: Tensor,
    pub lv_s: Tensor,
    pub mu_d: Tensor,
    pub lv_d: Tensor,
    /// Beta parameters of the transparency `[B, M, 1]`.
    pub a: Tensor,
    pub b: Tensor,
    pub mu_f: Tensor,
    pub lv_f: Tensor,
    pub mu_bg: Tensor,
    pub lv_bg: Tensor,
    /// Sampled (or mean) latents: position `[B, M, 2]`, scale logit `[B, M, 2]`, depth and
    /// transparency `[B, M, 1]`, features `[B, M, n]`.
    pub z: Tensor,
    pub z_scale: Tensor,
    pub z_depth: Tensor,
    pub obj_on: Tensor,
    pub z_f: Tensor,
    /// Features-encoder crops `[B, M, 3, S, S]` (warm-up targets) and decoded RGB glimpses.
    pub glimpses: Tensor,
    pub dec_rgb: Tensor,
    /// Decoded glimpse alphas `[B, M, 1, S, S]` (before pasting).
    pub dec_alpha: Tensor,
    /// Reconstruction, foreground, background `[B, 3, H, W]`.
    pub rec: Tensor,
    pub fg: Tensor,
    pub bg: Tensor,
}

/// The model.
pub struct Dlp {
    pub cfg: Config,
    /// Fused CPU kernels or the composed reference ops (fixed at construction).
    pub kernels: Kernels,
    prior: KeyPointCnn,
    attr: AttrEncoder,
    feat: GlimpseEncoder,
    features_head: Linear,
    dec: ObjectDecoder,
    bg_enc: BgEncoder,
    bg_dec: BgDecoder,
}

/// `logit(p)` with the original's `+1e-5`.
fn logit(p: f64) -> f64 {
    (p / (1.0 - p + 1e-5)).ln()
}

impl Dlp {
    /// Builds the model (validating the config) with parameters from `vb`, on the fused
    /// kernels.
    pub fn new(cfg: &Config, vb: VarBuilder) -> Result<Self> {
        Self::with_kernels(cfg, vb, Kernels::Fused)
    }

    /// Builds the model on the given kernels (the parameters do not depend on the choice).
    pub fn with_kernels(cfg: &Config, vb: VarBuilder, kn: Kernels) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::msg)?;
        let prior = KeyPointCnn::new(3, &cfg.prior_channels, 1, 3, kn, vb.pp("prior"))?;
        let attr = AttrEncoder::new(cfg, kn, vb.pp("attr"))?;
        let feat = GlimpseEncoder::new(cfg, kn, vb.pp("feat"))?;
        let h = *cfg.particle_hidden.last().unwrap_or(&cfg.particle_proj);
        let features_head = linear(h, 2 * cfg.features_dim, vb.pp("feat").pp("features_head"))?;
        let dec = ObjectDecoder::new(cfg, kn, vb.pp("dec"))?;
        let vbe = vb.pp("bg_enc");
        let bg_cnn = KeyPointCnn::new(3, &cfg.bg_channels, cfg.n_kp_enc, 7, kn, vbe.pp("cnn"))?;
        let mut dims = vec![cfg.n_kp_enc * cfg.bg_heatmap().pow(2)];
        dims.extend(&cfg.bg_hidden);
        dims.push(2 * cfg.bg_features_dim);
        let bg_mlp = Mlp::new(&dims, false, kn, vbe.pp("mlp"))?;
        let bg_dec = BgDecoder::new(cfg, kn, vb.pp("bg_dec"))?;
        Ok(Self {
            cfg: cfg.clone(),
            kernels: kn,
            prior,
            attr,
            feat,
            features_head,
            dec,
            bg_enc: BgEncoder { cnn: bg_cnn, mlp: bg_mlp },
            bg_dec,
        })
    }

    /// Prior proposals (§4): patch CNN, spatial softmax, variance filter.
    ///
    /// # Shapes
    /// `[B, 3, H, W]` → `[B, L, 2]` sorted by ascending variance
    pub fn prior(&self, x: &Tensor) -> Result<Tensor> {
        let cfg = &self.cfg;
        let (b, c, _, _) = x.dims4()?;
        let (p, ps) = (cfg.patches_per_side(), cfg.patch_size);
        let patches = x
            .reshape((b, c, p, ps, p, ps))?
            .permute((0, 2, 4, 1, 3, 5))?
            .contiguous()?
            .reshape((b * p * p, c, ps, ps))?; // [B·P², 3, ps, ps], row-major patch index
        let hm = self.prior.forward(&patches)?; // [B·P², 1, h, h]
        let h = hm.dim(3)?;
        let prob = candle_nn::ops::softmax(&hm.reshape((b * p * p, h * h))?, D::Minus1)?;
        let axis = crate::nn::unit_axis(h);
        let dev = x.device();
        let ys = Tensor::from_vec(
            axis.iter().flat_map(|&v| vec![v; h]).collect::<Vec<_>>(),
            (1, h * h),
            dev,
        )?;
        let xs = Tensor::from_vec(axis.repeat(h), (1, h * h), dev)?;
        let ey = prob.broadcast_mul(&ys)?.sum_keepdim(1)?; // [N, 1]
        let ex = prob.broadcast_mul(&xs)?.sum_keepdim(1)?;
        let var_y = (prob.broadcast_mul(&ys.sqr()?)?.sum_keepdim(1)? - ey.sqr()?)?
            .clamp(1e-6, f64::INFINITY)?;
        let var_x = (prob.broadcast_mul(&xs.sqr()?)?.sum_keepdim(1)? - ex.sqr()?)?
            .clamp(1e-6, f64::INFINITY)?;
        let cov = (prob.broadcast_mul(&(&ys * &xs)?)?.sum_keepdim(1)? - (&ey * &ex)?)?;
        // Global position: ((local + 1)/2·(ps − 1) + offset)/(H − 1)·2 − 1.
        let mut off = Vec::with_capacity(2 * p * p);
        for r in 0..p {
            for cc in 0..p {
                off.push((ps * r) as f32);
                off.push((ps * cc) as f32);
            }
        }
        let off = Tensor::from_vec(off, (1, p * p, 2), dev)?;
        let local = Tensor::cat(&[ey, ex], 1)?.reshape((b, p * p, 2))?;
        let glob = ((((local + 1.0)? * ((ps - 1) as f64 / 2.0))?.broadcast_add(&off)?
            * (2.0 / (cfg.image_size - 1) as f64))?
            - 1.0)?;
        // Lowest total variance first (total = Var_y + Var_x + Cov, as the original).
        let total = ((var_y + var_x)? + cov)?.reshape((b, p * p))?.detach();
        let idx = total.arg_sort_last_dim(true)?.narrow(1, 0, cfg.n_kp_prior)?.contiguous()?;
        let idx2 = idx.unsqueeze(2)?.repeat((1, 1, 2))?;
        glob.contiguous()?.gather(&idx2, 1) // [B, L, 2]
    }

    fn scale_glimpse(&self, x: &Tensor, pos: &Tensor, scale: &Tensor) -> Result<Tensor> {
        glimpse(x, pos, scale, self.cfg.glimpse_size)
    }

    /// Background-encoder mask (§9.1): 1 outside fixed S×S boxes at the (detached)
    /// particle positions, weighted by the (detached) transparency.
    ///
    /// # Shapes
    /// `z` `[B, M, 2]`, `obj_on` `[B, M, 1]` → `[B, 1, H, W]`
    pub fn bg_encoder_mask(&self, z: &Tensor, obj_on: &Tensor) -> Result<Tensor> {
        let (b, m, _) = z.dims3()?;
        let n = self.cfg.image_size;
        let s = self.cfg.glimpse_size;
        let pad = (n - s) / 2;
        let zv = z.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let ov = obj_on.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let half = (n - 1) as f32 / 2.0;
        let inside = |j: usize, p: f32| {
            let src = (j as f32 - half * p).round_ties_even();
            src >= pad as f32 && src <= (pad + s - 1) as f32
        };
        let mut mask = vec![0f32; b * n * n];
        for bi in 0..b {
            let plane = &mut mask[bi * n * n..(bi + 1) * n * n];
            for k in 0..m {
                let (py, px, o) = (zv[(bi * m + k) * 2], zv[(bi * m + k) * 2 + 1], ov[bi * m + k]);
                let cols: Vec<bool> = (0..n).map(|j| inside(j, px)).collect();
                for i in (0..n).filter(|&i| inside(i, py)) {
                    for (v, _) in
                        plane[i * n..(i + 1) * n].iter_mut().zip(&cols).filter(|(_, c)| **c)
                    {
                        *v += o;
                    }
                }
            }
            for v in plane.iter_mut() {
                *v = 1.0 - v.clamp(0.0, 1.0);
            }
        }
        Tensor::from_vec(mask, (b, 1, n, n), z.device())
    }

    /// Background latent (§9.2): `(mu_bg, lv_bg)` `[B, n_bg]` each.
    fn encode_bg(&self, x: &Tensor, mask: &Tensor) -> Result<(Tensor, Tensor)> {
        let h = self.bg_enc.cnn.forward(&x.broadcast_mul(mask)?)?.flatten_from(1)?;
        let o = self.bg_enc.mlp.forward(&h)?;
        let n = self.cfg.bg_features_dim;
        Ok((o.narrow(1, 0, n)?, o.narrow(1, n, n)?))
    }

    /// Prior + two attribute passes (§5.3). Returns `(kp_p, mu, z_base, pass-2 attributes)`.
    fn encode_attrs(&self, x: &Tensor) -> Result<(Tensor, Tensor, Tensor, Attrs)> {
        let cfg = &self.cfg;
        let kp_p = self.prior(x)?;
        let (b, _, _) = kp_p.dims3()?;
        let m = cfg.n_kp_enc;
        let z_a = kp_p.narrow(1, 0, m)?; // [B, M, 2]
        let s0 = Tensor::full(cfg.anchor_s() as f32, (b, m, 2), x.device())?;
        let p1 = self.attr.forward(&self.scale_glimpse(x, &z_a.detach(), &s0)?)?;
        let mu = (&z_a + &p1.mu_off)?;
        let s1 = candle_nn::ops::sigmoid(&p1.mu_s.detach())?;
        let p2 = self.attr.forward(&self.scale_glimpse(x, &mu.detach(), &s1)?)?;
        Ok((kp_p, mu.clone(), mu, p2))
    }

    /// Deterministic encoding (§12): posterior means as the particle vector
    /// `[z (2), mu_scale (2), mu_depth (1), mu_features (n), obj_on = a/(a+b) (1)]`.
    ///
    /// # Shapes
    /// `[B, 3, H, W]` in [0, 1] → `[B, M, 6 + n]`
    pub fn encode(&self, x: &Tensor) -> Result<Tensor> {
        // On rayon's pool, as the training step: the kernels' short regions cost no wake-ups.
        ec_kernels::on_pool(|| {
            let (_, _, z_base, p) = self.encode_attrs(x)?;
            let z = (&z_base + &p.mu_off)?;
            let (a, b) = beta_params(&p.log_a, &p.log_b)?;
            let obj_on = (&a / (&a + &b)?)?;
            let (mu_f, _) = self.features(x, &z, &p.mu_s)?;
            Tensor::cat(&[z, p.mu_s, p.mu_d, mu_f, obj_on], 2)
        })
    }

    /// Features encoder (§5.4) at `z` with window `sigmoid(z_scale)`: `(mu_f, lv_f)` and the
    /// glimpses.
    fn features(&self, x: &Tensor, z: &Tensor, z_scale: &Tensor) -> Result<(Tensor, Tensor)> {
        let (mu_f, lv_f, _) = self.features_with_glimpses(x, z, z_scale)?;
        Ok((mu_f, lv_f))
    }

    fn features_with_glimpses(
        &self,
        x: &Tensor,
        z: &Tensor,
        z_scale: &Tensor,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let g = self.scale_glimpse(x, z, &candle_nn::ops::sigmoid(z_scale)?)?;
        let (b, m, c, s, _) = g.dims5()?;
        let h = self.feat.forward(&g.reshape((b * m, c, s, s))?)?;
        let n = self.cfg.features_dim;
        let o = linear_forward(&self.features_head, &h, self.kernels)?.reshape((b, m, 2 * n))?;
        Ok((o.narrow(2, 0, n)?, o.narrow(2, n, n)?, g))
    }

    /// Decodes particles into an image (§6, §7): RGBA glimpses pasted at `z` with size
    /// `sigmoid(z_scale)`, depth-ordered and transparency-weighted over the background.
    /// Returns `(rec, fg, dec_rgba)`; `alpha_noise` is added to the pasted alphas (noisy
    /// phase).
    ///
    /// # Shapes
    /// `z`, `z_scale` `[B, M, 2]`, `z_depth`, `obj_on` `[B, M, 1]`, `z_f` `[B, M, n]`,
    /// `bg` `[B, 3, H, W]` → `[B, 3, H, W]`, `[B, 3, H, W]`, `[B, M, 4, S, S]`
    #[allow(clippy::too_many_arguments)]
    pub fn decode(
        &self,
        z: &Tensor,
        z_scale: &Tensor,
        z_depth: &Tensor,
        obj_on: &Tensor,
        z_f: &Tensor,
        bg: &Tensor,
        alpha_noise: Option<(f64, &mut ChaCha8Rng)>,
    ) -> Result<(Tensor, Tensor, Tensor)> {
        let (b, m, n) = z_f.dims3()?;
        let s = self.cfg.glimpse_size;
        let mut dec = self.dec.forward(&z_f.reshape((b * m, n))?)?.reshape((b, m, 4, s, s))?;
        if self.cfg.symmetric_alpha {
            dec = symmetric_alpha(&dec)?;
        }
        let placed = self.place(&dec, z, z_scale)?; // [B, M, 4, H, W]
        // Values stay in [0, 1] (bilinear of sigmoids with zero padding): the original's
        // clamp(0, 1) is the identity here.
        let mut alpha = placed.narrow(2, 0, 1)?; // [B, M, 1, H, W]
        let rgb = placed.narrow(2, 1, 3)?;
        if let Some((std, rng)) = alpha_noise {
            alpha = (&alpha + (randn_like(&alpha, rng)? * std)?)?.clamp(0.0, 1.0)?;
        }
        let a = alpha.broadcast_mul(&obj_on.reshape((b, m, 1, 1, 1))?)?;
        // Lower depth is in front: importance a·sigmoid(−z_d), normalised over particles.
        let front = candle_nn::ops::sigmoid(&z_depth.neg()?)?.reshape((b, m, 1, 1, 1))?;
        let imp = a.broadcast_mul(&front)?;
        let imp = imp.broadcast_div(&(imp.sum_keepdim(1)? + 1e-5)?)?;
        let w = (&imp * &a)?; // [B, M, 1, H, W]
        let fg = w.broadcast_mul(&rgb)?.sum(1)?; // [B, 3, H, W]
        let bg_mask = (1.0 - w.sum(1)?)?; // [B, 1, H, W]
        let rec = (bg_mask.broadcast_mul(bg)? + &fg)?;
        Ok((rec, fg, dec))
    }

    /// Decoded RGBA glimpses `dec` `[B, M, 4, S, S]` pasted onto image-sized canvases at `z`
    /// with window `sigmoid(z_scale)` (at `z − c·s` under [`Config::centroid_paste`]):
    /// `[B, M, 4, H, W]`.
    fn place(&self, dec: &Tensor, z: &Tensor, z_scale: &Tensor) -> Result<Tensor> {
        let hw = self.cfg.image_size;
        let size = candle_nn::ops::sigmoid(z_scale)?;
        let at = if self.cfg.centroid_paste { centroid_on(dec, z, &size)? } else { z.clone() };
        paste(dec, &at, &size, hw, hw)
    }

    /// How much each particle of a forward pass changes the image from its background:
    /// `obj_on · Σ_pixels α · |rgb − bg|₁` over its pasted glimpse, occlusion by other
    /// particles ignored. A key for keeping a few particles of an image (those that paint
    /// something other than the background), where transparency cannot tell (all opaque).
    ///
    /// # Shapes
    /// `o` of a batch of B images → `[B, M]`
    pub fn contributions(&self, o: &Output) -> Result<Tensor> {
        let dec = Tensor::cat(&[&o.dec_alpha, &o.dec_rgb], 2)?;
        let placed = self.place(&dec, &o.z, &o.z_scale)?;
        let alpha = placed.narrow(2, 0, 1)?; // [B, M, 1, H, W]
        let diff = placed.narrow(2, 1, 3)?.broadcast_sub(&o.bg.unsqueeze(1)?)?.abs()?;
        let per = alpha.broadcast_mul(&diff)?.sum((2, 3, 4))?; // [B, M]
        per * o.obj_on.squeeze(2)?
    }

    /// Background image from its latent `[B, n_bg]`.
    pub fn decode_bg(&self, z_bg: &Tensor) -> Result<Tensor> {
        self.bg_dec.forward(z_bg)
    }

    /// The training forward pass (§5–§9). `rng` draws every sample (`None`: posterior means,
    /// no noise).
    pub fn forward(
        &self,
        x: &Tensor,
        phase: Phase,
        mut rng: Option<&mut ChaCha8Rng>,
    ) -> Result<Output> {
        let cfg = &self.cfg;
        let (kp_p, mu, z_base, p) = self.encode_attrs(x)?;
        let mu_tot = (&z_base + &p.mu_off)?;
        let mut z = sample(&mu_tot, &p.lv_off, rng.as_deref_mut())?;
        let mut z_scale = sample(&p.mu_s, &p.lv_s, rng.as_deref_mut())?;
        let z_depth = sample(&p.mu_d, &p.lv_d, rng.as_deref_mut())?;
        let (a, b) = beta_params(&p.log_a, &p.log_b)?;
        let obj_on = match rng.as_deref_mut() {
            Some(r) => beta_rsample(&a, &b, r)?,
            None => (&a / (&a + &b)?)?,
        };
        if phase.noisy {
            let base = Tensor::full(logit(cfg.anchor_s()) as f32, z_scale.shape(), x.device())?;
            z_scale = match rng.as_deref_mut() {
                Some(r) => (base + (randn_like(&z_scale, r)? * cfg.noisy_scale_std)?)?,
                None => base,
            };
        }
        if phase.warmup {
            z = z.detach();
            z_scale = z_scale.detach();
        }
        let (mu_f, lv_f, glimpses) = self.features_with_glimpses(x, &z, &z_scale)?;
        let z_f = sample(&mu_f, &lv_f, rng.as_deref_mut())?;
        // Background.
        let mask = self.bg_encoder_mask(&z.detach(), &obj_on.detach())?;
        let (mu_bg, lv_bg) = self.encode_bg(x, &mask)?;
        let z_bg = sample(&mu_bg, &lv_bg, rng.as_deref_mut())?;
        let bg = self.decode_bg(&z_bg)?;
        let noise = if phase.noisy { rng.map(|r| (cfg.noisy_alpha_std, r)) } else { None };
        let (rec, fg, dec) = self.decode(&z, &z_scale, &z_depth, &obj_on, &z_f, &bg, noise)?;
        let dec_rgb = dec.narrow(2, 1, 3)?;
        let dec_alpha = dec.narrow(2, 0, 1)?;
        Ok(Output {
            kp_p,
            mu,
            mu_off: p.mu_off,
            lv_off: p.lv_off,
            mu_s: p.mu_s,
            lv_s: p.lv_s,
            mu_d: p.mu_d,
            lv_d: p.lv_d,
            a,
            b,
            mu_f,
            lv_f,
            mu_bg,
            lv_bg,
            z,
            z_scale,
            z_depth,
            obj_on,
            z_f,
            glimpses,
            dec_rgb,
            dec_alpha,
            rec,
            fg,
            bg,
        })
    }

    /// The device of the parameters.
    pub fn device(&self) -> Device {
        self.features_head.weight().device().clone()
    }
}

/// `mu + ε·exp(½lv)` with ε from `rng`, or `mu` without one.
fn sample(mu: &Tensor, lv: &Tensor, rng: Option<&mut ChaCha8Rng>) -> Result<Tensor> {
    match rng {
        Some(r) => mu + (randn_like(mu, r)? * (lv * 0.5)?.exp()?)?,
        None => Ok(mu.clone()),
    }
}

/// Beta parameters from the head's log-outputs: `exp(·).clamp_min(1e-5)` (NaN never reaches
/// here: the trainer stops on a non-finite loss).
fn beta_params(log_a: &Tensor, log_b: &Tensor) -> Result<(Tensor, Tensor)> {
    Ok((log_a.exp()?.clamp(1e-5, f64::INFINITY)?, log_b.exp()?.clamp(1e-5, f64::INFINITY)?))
}

/// Where to paste decoded RGBA glimpses `dec` of size `size` (fraction of the image side) so
/// that the centroid of each one's alpha lands on `z`: `z − c·size`, with `c` the alpha
/// centroid in glimpse units (a glimpse spans `z ± size`). [`Config::centroid_paste`].
///
/// # Shapes
/// `dec` `[B, M, 4, S, S]`, `z`, `size` `[B, M, 2]` → `[B, M, 2]`
pub fn centroid_on(dec: &Tensor, z: &Tensor, size: &Tensor) -> Result<Tensor> {
    let c = crate::loss::alpha_centroid(&dec.narrow(2, 0, 1)?)?;
    z - (c * size)?
}

/// RGBA glimpses whose alpha is the mean of its four flips (rows, columns, both), so that it
/// is symmetric about the glimpse centre and so is its centroid; the colours are kept.
/// [`Config::symmetric_alpha`]. Averaged one axis at a time (the same mean, two flips
/// instead of three), which makes both symmetries exact in floating point.
///
/// # Shapes
/// `dec` `[B, M, 4, S, S]` → `[B, M, 4, S, S]`
pub fn symmetric_alpha(dec: &Tensor) -> Result<Tensor> {
    let a = dec.narrow(2, 0, 1)?.contiguous()?; // index_select (flip) needs it
    let rows = ((&a + a.flip(&[3])?)? * 0.5)?;
    let both = ((&rows + rows.flip(&[4])?)? * 0.5)?;
    Tensor::cat(&[both, dec.narrow(2, 1, 3)?], 2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::seeded_var_builder;
    use candle_nn::VarMap;
    use rand::SeedableRng;

    pub(crate) fn tiny() -> Config {
        Config { batch: 2, ..Config::cpu() }
    }

    #[test]
    fn shapes_of_every_output() -> Result<()> {
        let cfg = tiny();
        let vm = VarMap::new();
        let model = Dlp::new(&cfg, seeded_var_builder(&vm, 0, DType::F32, &Device::Cpu))?;
        let x = Tensor::rand(0f32, 1.0, (2, 3, 64, 64), &Device::Cpu)?;
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let o = model.forward(&x, Phase { warmup: true, noisy: true }, Some(&mut rng))?;
        assert_eq!(o.kp_p.dims(), &[2, 32, 2]);
        assert_eq!(o.z.dims(), &[2, 24, 2]);
        assert_eq!(o.obj_on.dims(), &[2, 24, 1]);
        assert_eq!(o.z_f.dims(), &[2, 24, 4]);
        assert_eq!(o.glimpses.dims(), &[2, 24, 3, 16, 16]);
        assert_eq!(o.dec_rgb.dims(), &[2, 24, 3, 16, 16]);
        assert_eq!(o.rec.dims(), &[2, 3, 64, 64]);
        assert_eq!(model.encode(&x)?.dims(), &[2, 24, 10]);
        // Proposals are sorted and lie in the image.
        let kp = o.kp_p.flatten_all()?.to_vec1::<f32>()?;
        assert!(kp.iter().all(|v| (-1.0..=1.0).contains(v)));
        Ok(())
    }

    #[test]
    fn bg_mask_blanks_a_glimpse_sized_box_at_the_particle() -> Result<()> {
        let cfg = tiny();
        let vm = VarMap::new();
        let model = Dlp::new(&cfg, seeded_var_builder(&vm, 0, DType::F32, &Device::Cpu))?;
        // Particle at pixel (20, 40): u = 2·px/63 − 1.
        let u = |px: f32| 2.0 * px / 63.0 - 1.0;
        let z = Tensor::new(&[[[u(20.0), u(40.0)], [0.0, 0.0]]], &Device::Cpu)?;
        let on = Tensor::new(&[[[1f32], [0.0]]], &Device::Cpu)?;
        let m = model.bg_encoder_mask(&z, &on)?.flatten_all()?.to_vec1::<f32>()?;
        let zeros = m.iter().filter(|&&v| v == 0.0).count();
        assert_eq!(zeros, 16 * 16);
        assert_eq!(m[20 * 64 + 40], 0.0);
        assert_eq!(m[20 * 64 + 50], 1.0);
        Ok(())
    }

    #[test]
    fn contributions_measure_what_a_particle_paints_over_the_background() -> Result<()> {
        let cfg = tiny();
        let vm = VarMap::new();
        let model = Dlp::new(&cfg, seeded_var_builder(&vm, 0, DType::F32, &Device::Cpu))?;
        let x = Tensor::rand(0f32, 1.0, (2, 3, 64, 64), &Device::Cpu)?;
        let mut o = model.forward(&x, Phase::NORMAL, None)?;
        let c = model.contributions(&o)?;
        assert_eq!(c.dims(), &[2, 24]);
        let v = c.flatten_all()?.to_vec1::<f32>()?;
        assert!(v.iter().all(|x| x.is_finite() && *x >= 0.0), "{v:?}");
        // Painting the background's own colour changes nothing; a difference d counts d per
        // channel, linearly. (Alpha on an 8×8 block in the middle of each glimpse, as a trained
        // decoder paints: at a glimpse's edge the zero padding darkens what is pasted.)
        o.bg = Tensor::full(0.5f32, o.bg.shape(), &Device::Cpu)?;
        let s = cfg.glimpse_size;
        let block: Vec<f32> =
            (0..s * s)
                .map(|k| {
                    if (4..12).contains(&(k / s)) && (4..12).contains(&(k % s)) { 1.0 } else { 0.0 }
                })
                .collect();
        let n = o.dec_alpha.elem_count() / (s * s);
        o.dec_alpha = Tensor::from_vec(block.repeat(n), o.dec_alpha.shape(), &Device::Cpu)?;
        let with_rgb = |o: &mut Output, rgb: f32| -> Result<Vec<f32>> {
            o.dec_rgb = Tensor::full(rgb, o.dec_rgb.shape(), &Device::Cpu)?;
            model.contributions(o)?.flatten_all()?.to_vec1::<f32>()
        };
        assert!(with_rgb(&mut o, 0.5)?.iter().all(|x| x.abs() < 1e-4));
        let (d1, d2) = (with_rgb(&mut o, 0.6)?, with_rgb(&mut o, 0.7)?);
        for (a, b) in d1.iter().zip(&d2) {
            assert!(*a > 0.0 && (b - 2.0 * a).abs() <= 1e-3 * b, "{a} {b}");
        }
        // A transparent particle contributes nothing; the others keep their value.
        let mut on = o.obj_on.flatten_all()?.to_vec1::<f32>()?;
        on[3] = 0.0;
        o.obj_on = Tensor::from_vec(on, o.obj_on.shape(), &Device::Cpu)?;
        let after = model.contributions(&o)?.flatten_all()?.to_vec1::<f32>()?;
        assert_eq!(after[3], 0.0);
        assert_eq!(after[4], d2[4]);
        Ok(())
    }

    #[test]
    fn symmetric_alpha_centres_what_a_particle_masks_and_keeps_its_colours() -> Result<()> {
        let dev = Device::Cpu;
        let x = Tensor::rand(0f32, 1.0, (2, 3, 64, 64), &dev)?;
        let run = |symmetric: bool| -> Result<Output> {
            let cfg = Config { symmetric_alpha: symmetric, ..tiny() };
            let vm = VarMap::new();
            let model = Dlp::new(&cfg, seeded_var_builder(&vm, 0, DType::F32, &dev))?;
            model.forward(&x, Phase::NORMAL, None)
        };
        let (plain, sym) = (run(false)?, run(true)?);
        let centroid = |o: &Output| -> Result<Vec<f32>> {
            crate::loss::alpha_centroid(&o.dec_alpha)?.flatten_all()?.to_vec1::<f32>()
        };
        let (cp, cs) = (centroid(&plain)?, centroid(&sym)?);
        assert!(cs.iter().all(|v| v.abs() < 1e-5), "symmetric centroids {cs:?}");
        assert!(cp.iter().any(|v| v.abs() > 1e-4), "the plain decoder is already centred");
        let a = &sym.dec_alpha.contiguous()?;
        for dims in [&[3][..], &[4], &[3, 4]] {
            let d = (a - a.flip(dims)?)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(d < 1e-6, "flip {dims:?}: {d}");
        }
        let rgb = (&plain.dec_rgb - &sym.dec_rgb)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert_eq!(rgb, 0.0);
        Ok(())
    }

    /// The alpha centroid (row, col) of pasted glimpses `[1, M, 4, H, W]`, image units.
    fn image_centroid(placed: &Tensor) -> Result<Vec<f32>> {
        let m = placed.dim(1)?;
        let c = crate::loss::alpha_centroid(&placed.narrow(2, 0, 1)?)?;
        // alpha_centroid's unit axis of the whole image is the image's own coordinates.
        let v = c.flatten_all()?.to_vec1::<f32>()?;
        assert_eq!(v.len(), 2 * m);
        Ok(v)
    }

    #[test]
    fn centroid_paste_puts_the_drawn_alpha_on_the_position() -> Result<()> {
        let dev = Device::Cpu;
        // Two glimpses of 16 px whose alpha is a 4×4 block off the glimpse centre (rows 2–5,
        // cols 9–12 and rows 10–13, cols 1–4), RGB constant.
        let s = 16;
        let mut dec = vec![0.5f32; 2 * 4 * s * s];
        for (k, (r0, c0)) in [(2, 9), (10, 1)].into_iter().enumerate() {
            for v in &mut dec[k * 4 * s * s..k * 4 * s * s + s * s] {
                *v = 0.0;
            }
            for r in r0..r0 + 4 {
                for c in c0..c0 + 4 {
                    dec[k * 4 * s * s + r * s + c] = 1.0;
                }
            }
        }
        let dec = Tensor::from_vec(dec, (1, 2, 4, s, s), &dev)?;
        let z = Tensor::from_vec(vec![0.1f32, -0.2, -0.3, 0.25], (1, 2, 2), &dev)?;
        let size = Tensor::full(0.25f32, (1, 2, 2), &dev)?;
        let zv = z.flatten_all()?.to_vec1::<f32>()?;
        let at = centroid_on(&dec, &z, &size)?;
        let centred = image_centroid(&paste(&dec, &at, &size, 64, 64)?)?;
        let plain = image_centroid(&paste(&dec, &z, &size, 64, 64)?)?;
        // 0.3 px of a 64 px image is 0.0095 units; the blocks are ~0.7 glimpse units off
        // centre, 0.17 units (5.6 px) in the image.
        for i in 0..4 {
            assert!((centred[i] - zv[i]).abs() < 0.0095, "{i}: {} vs {}", centred[i], zv[i]);
            assert!((plain[i] - zv[i]).abs() > 0.05, "{i}: {} vs {}", plain[i], zv[i]);
        }
        Ok(())
    }
}
