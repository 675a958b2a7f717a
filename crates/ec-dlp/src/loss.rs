//! The ELBO of ECRL's `ObjectDLP.calc_elbo` (dlp-spec §10).

use crate::config::Config;
use crate::model::{Output, Phase};
use crate::special::beta_kl;
use candle_core::{Result, Tensor};
use serde::{Deserialize, Serialize};

/// The loss terms, as tensors (`total` is what trains).
pub struct Loss {
    pub total: Tensor,
    pub rec: Tensor,
    pub chamfer: Tensor,
    pub offset: Tensor,
    pub scale: Tensor,
    pub depth: Tensor,
    pub obj_on: Tensor,
    pub features: Tensor,
    pub bg: Tensor,
    /// The centring term (unweighted; zero in the warm-up).
    pub centre: Tensor,
    /// The position pull (unweighted; zero in the warm-up).
    pub pull: Tensor,
    /// The alpha area (unweighted; zero in the warm-up).
    pub area: Tensor,
}

/// The loss terms as numbers (the JSONL log).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct LossValues {
    pub total: f32,
    pub rec: f32,
    pub chamfer: f32,
    pub offset: f32,
    pub scale: f32,
    pub depth: f32,
    pub obj_on: f32,
    pub features: f32,
    pub bg: f32,
    /// Absent in logs written before the centring term.
    #[serde(default)]
    pub centre: f32,
    /// Absent in logs written before the position pull.
    #[serde(default)]
    pub pull: f32,
    /// Absent in logs written before the alpha area.
    #[serde(default)]
    pub area: f32,
}

impl Loss {
    pub fn values(&self) -> Result<LossValues> {
        let v = |t: &Tensor| t.to_scalar::<f32>();
        Ok(LossValues {
            total: v(&self.total)?,
            rec: v(&self.rec)?,
            chamfer: v(&self.chamfer)?,
            offset: v(&self.offset)?,
            scale: v(&self.scale)?,
            depth: v(&self.depth)?,
            obj_on: v(&self.obj_on)?,
            features: v(&self.features)?,
            bg: v(&self.bg)?,
            centre: v(&self.centre)?,
            pull: v(&self.pull)?,
            area: v(&self.area)?,
        })
    }
}

impl LossValues {
    /// Running sum helper.
    pub fn add_scaled(&mut self, o: &LossValues, w: f32) {
        self.total += w * o.total;
        self.rec += w * o.rec;
        self.chamfer += w * o.chamfer;
        self.offset += w * o.offset;
        self.scale += w * o.scale;
        self.depth += w * o.depth;
        self.obj_on += w * o.obj_on;
        self.features += w * o.features;
        self.bg += w * o.bg;
        self.centre += w * o.centre;
        self.pull += w * o.pull;
        self.area += w * o.area;
    }
}

/// Σ KL(N(mu, e^lv) ‖ N(mu_p, e^lv_p)) over all elements.
pub fn gauss_kl_sum(mu: &Tensor, lv: &Tensor, mu_p: f64, lv_p: f64) -> Result<Tensor> {
    // −½(1 + lv − lv_p − e^lv/e^lv_p − (mu − mu_p)²/e^lv_p)
    let inv = (-lv_p).exp();
    let t = ((((lv - lv_p)? + 1.0)? - (lv.exp()? * inv)?)? - ((mu - mu_p)?.sqr()? * inv)?)?;
    t.sum_all()? * -0.5
}

/// Chamfer-KL between posterior means `mu` `[B, M, 2]` and prior proposals `kp` `[B, L, 2]`
/// (detached here), averaged over the batch.
pub fn chamfer_kl(mu: &Tensor, kp: &Tensor, sigma: f64) -> Result<Tensor> {
    let b = mu.dim(0)?;
    let d = mu.unsqueeze(2)?.broadcast_sub(&kp.detach().unsqueeze(1)?)?; // [B, M, L, 2]
    let p = (d.sqr()?.sum(3)? * (0.5 / (sigma * sigma)))?; // [B, M, L]
    let fwd = p.min(1)?.sum_all()?; // Σ_j min_i
    let rev = p.min(2)?.sum_all()?; // Σ_i min_j
    (fwd + rev)? / b as f64
}

/// The centroid (row, col) of each decoded glimpse's alpha, in glimpse coordinates (−1 at the
/// first pixel centre, +1 at the last).
///
/// # Shapes
/// `alpha` `[B, M, 1, S, S]` → `[B, M, 2]`
pub fn alpha_centroid(alpha: &Tensor) -> Result<Tensor> {
    let (b, m, _, s, s2) = alpha.dims5()?;
    let a = alpha.reshape((b * m, s, s2))?;
    let axis = |n: usize| -> Result<Tensor> {
        Tensor::from_vec(crate::nn::unit_axis(n), n, alpha.device())?.to_dtype(alpha.dtype())
    };
    let mass = (a.sum((1, 2))? + 1e-6)?; // [B·M]
    let row = a.sum(2)?.broadcast_mul(&axis(s)?.unsqueeze(0)?)?.sum(1)?; // Σ α·u_row
    let col = a.sum(1)?.broadcast_mul(&axis(s2)?.unsqueeze(0)?)?.sum(1)?;
    Tensor::stack(&[(row / &mass)?, (col / &mass)?], 1)?.reshape((b, m, 2))
}

/// Σ over glimpses of the squared offset of the alpha centroid ([`alpha_centroid`]) from the
/// glimpse centre, averaged over the batch.
///
/// # Shapes
/// `centroid` `[B, M, 2]` → scalar
pub fn centring(centroid: &Tensor) -> Result<Tensor> {
    let b = centroid.dim(0)?;
    centroid.sqr()?.sum_all()? / b as f64
}

/// Σ of every decoded glimpse's alpha times its particle's transparency, averaged over the
/// batch: the area each particle paints, in glimpse pixels. Alpha that paints the background's
/// own colour costs no reconstruction, so without this term a glimpse may carry alpha anywhere
/// it is invisible, and its alpha centroid is not where the object it draws is.
///
/// # Shapes
/// `alpha` `[B, M, 1, S, S]`, `obj_on` `[B, M, 1]` → scalar
pub fn alpha_area(alpha: &Tensor, obj_on: &Tensor) -> Result<Tensor> {
    let (b, m, _, _, _) = alpha.dims5()?;
    let per = alpha.reshape((b, m, ()))?.sum(2)?; // [B, M]
    (per * obj_on.reshape((b, m))?)?.sum_all()? / b as f64
}

/// Where each particle paints relative to its position, in image units: the centroid `c` of
/// its decoded alpha (`[B, M, 2]`, glimpse units, [`alpha_centroid`]) times its glimpse size
/// `sigmoid(z_scale)` (a glimpse spans z ± s); zero when the glimpses are pasted centroid on
/// position ([`Config::centroid_paste`]).
pub fn drawn_offset(cfg: &Config, centroid: &Tensor, z_scale: &Tensor) -> Result<Tensor> {
    if cfg.centroid_paste {
        centroid.zeros_like()
    } else {
        centroid * candle_nn::ops::sigmoid(z_scale)?
    }
}

/// Σ over particles of ‖z − sg(z + d)‖², averaged over the batch: pulls each position `z`
/// (`[B, M, 2]`, image units) towards where the particle draws, `z + d` with `d` its
/// [`drawn_offset`]. The target is detached, so the gradient reaches the positions alone:
/// −2·d per particle. The value is Σ ‖d‖² / B.
pub fn position_pull(z: &Tensor, drawn: &Tensor) -> Result<Tensor> {
    let b = z.dim(0)?;
    let target = (z + drawn)?.detach();
    (z - target)?.sqr()?.sum_all()? / b as f64
}

/// The ELBO of one forward pass on images `x` `[B, 3, H, W]`.
pub fn elbo(cfg: &Config, x: &Tensor, o: &Output, phase: Phase) -> Result<Loss> {
    let b = x.dim(0)? as f64;
    let m = cfg.n_kp_enc as f64;
    let rec = if phase.warmup {
        ((&o.glimpses - &o.dec_rgb)?.sqr()?.sum_all()? / (b * m))?
    } else {
        ((x - &o.rec)?.sqr()?.sum_all()? / b)?
    };
    let chamfer = chamfer_kl(&o.mu, &o.kp_p, cfg.sigma)?;
    let offset = (gauss_kl_sum(&o.mu_off, &o.lv_off, 0.0, (cfg.offset_std.powi(2)).ln())? / b)?;
    let s_prior = 0.75 * cfg.anchor_s();
    let mu_scale_prior = (s_prior / (1.0 - s_prior + 1e-5)).ln();
    let scale =
        (gauss_kl_sum(&o.mu_s, &o.lv_s, mu_scale_prior, (cfg.scale_std.powi(2)).ln())? / b)?;
    let depth = (gauss_kl_sum(&o.mu_d, &o.lv_d, 0.0, 0.0)? / b)?;
    let obj_on = (beta_kl(&o.a, &o.b, cfg.obj_on_alpha, cfg.obj_on_beta)?.sum_all()? / b)?;
    let features = (gauss_kl_sum(&o.mu_f, &o.lv_f, 0.0, 0.0)? / b)?;
    let bg = (gauss_kl_sum(&o.mu_bg, &o.lv_bg, 0.0, 0.0)? / b)?;
    let kl = (((((&chamfer + &offset)? + &depth)? + &scale)? + &obj_on)?
        + ((&features + &bg)? * cfg.kl_balance)?)?;
    let mut total = ((&rec * cfg.beta_rec)? + (kl * cfg.beta_kl)?)?;
    let (mut centre, mut pull) = (rec.zeros_like()?, rec.zeros_like()?);
    if !phase.warmup && (cfg.centre_weight != 0.0 || cfg.pull_weight != 0.0) {
        let c = alpha_centroid(&o.dec_alpha)?;
        if cfg.centre_weight != 0.0 {
            centre = centring(&c)?;
            total = (total + (&centre * cfg.centre_weight)?)?;
        }
        if cfg.pull_weight != 0.0 {
            pull = position_pull(&o.z, &drawn_offset(cfg, &c, &o.z_scale)?)?;
            total = (total + (&pull * cfg.pull_weight)?)?;
        }
    }
    let mut area = rec.zeros_like()?;
    if !phase.warmup && cfg.area_weight != 0.0 {
        area = alpha_area(&o.dec_alpha, &o.obj_on)?;
        total = (total + (&area * cfg.area_weight)?)?;
    }
    Ok(Loss { total, rec, chamfer, offset, scale, depth, obj_on, features, bg, centre, pull, area })
}

/// PSNR in dB of a reconstruction against images in [0, 1].
pub fn psnr(x: &Tensor, rec: &Tensor) -> Result<f64> {
    let mse = (x - rec.clamp(0.0, 1.0)?)?.sqr()?.mean_all()?.to_scalar::<f32>()?;
    Ok(-10.0 * f64::from(mse.max(1e-12)).log10())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn gaussian_kl_is_zero_at_the_prior_and_matches_the_closed_form() -> Result<()> {
        let dev = Device::Cpu;
        let mu = Tensor::new(&[0.3f64], &dev)?;
        let lv = Tensor::new(&[(0.04f64).ln()], &dev)?;
        assert!(gauss_kl_sum(&mu, &lv, 0.3, 0.04f64.ln())?.to_scalar::<f64>()?.abs() < 1e-12);
        // KL(N(1, 1) ‖ N(0, 4)) = ln 2 + (1 + 1)/8 − ½.
        let kl = gauss_kl_sum(
            &Tensor::new(&[1f64], &dev)?,
            &Tensor::new(&[0f64], &dev)?,
            0.0,
            4f64.ln(),
        )?;
        assert!((kl.to_scalar::<f64>()? - (2f64.ln() + 0.25 - 0.5)).abs() < 1e-12);
        Ok(())
    }

    #[test]
    fn centring_is_the_squared_alpha_centroid_in_glimpse_units() -> Result<()> {
        let dev = Device::Cpu;
        // A 5×5 glimpse (u = −1, −½, 0, ½, 1) with all alpha at (row 1, col 3): centroid
        // (−½, ½), so 0.5; a second glimpse centred on its middle adds 0. Batch 2 halves it.
        let mut a = vec![0f32; 4 * 25];
        a[5 + 3] = 1.0;
        a[25 + 2 * 5 + 2] = 0.7;
        // Glimpse 3 splits its mass evenly between (2, 0) and (2, 4): centroid (0, 0).
        a[2 * 25 + 10] = 0.5;
        a[2 * 25 + 14] = 0.5;
        // Glimpse 4: mass 3 at col 4 and 1 at col 0 on row 2: centroid (0, ½), 0.25.
        a[3 * 25 + 14] = 3.0;
        a[3 * 25 + 10] = 1.0;
        let alpha = Tensor::from_vec(a, (2, 2, 1, 5, 5), &dev)?;
        let v = centring(&alpha_centroid(&alpha)?)?.to_scalar::<f32>()?;
        assert!((v - (0.5 + 0.25) / 2.0).abs() < 1e-5, "{v}");
        Ok(())
    }

    #[test]
    fn the_position_pull_moves_positions_alone_towards_the_drawing() -> Result<()> {
        let dev = Device::Cpu;
        let z = candle_core::Var::new(&[[[0.1f32, -0.2], [0.3, 0.0]]], &dev)?;
        let c = candle_core::Var::new(&[[[0.5f32, -0.25], [0.0, 1.0]]], &dev)?;
        let s = Tensor::new(&[[[0.2f32, 0.2], [0.1, 0.4]]], &dev)?;
        let pull = position_pull(z.as_tensor(), &(c.as_tensor() * &s)?)?;
        // Σ ‖c·s‖² = 0.1² + 0.05² + 0 + 0.4².
        let v = pull.to_scalar::<f32>()?;
        assert!((v - (0.01 + 0.0025 + 0.16)).abs() < 1e-6, "{v}");
        let g = pull.backward()?;
        let gz =
            g.get(z.as_tensor()).expect("z gets a gradient").flatten_all()?.to_vec1::<f32>()?;
        let want = [-0.2f32, 0.1, 0.0, -0.8]; // −2·c·s
        assert!(gz.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-6), "{gz:?}");
        assert!(g.get(c.as_tensor()).is_none(), "the drawing gets no gradient");
        Ok(())
    }

    #[test]
    fn chamfer_kl_pairs_each_point_with_its_nearest() -> Result<()> {
        let dev = Device::Cpu;
        let mu = Tensor::new(&[[[0f64, 0.0], [1.0, 0.0]]], &dev)?;
        let kp = Tensor::new(&[[[0f64, 0.0], [1.0, 0.0], [1.0, 2.0]]], &dev)?;
        // Forward (over kp): 0 + 0 + ½·4; reverse (over mu): 0 + 0.
        let v = chamfer_kl(&mu, &kp, 1.0)?.to_scalar::<f64>()?;
        assert!((v - 2.0).abs() < 1e-12, "{v}");
        Ok(())
    }

    #[test]
    fn alpha_area_is_the_painted_area_weighted_by_transparency() -> Result<()> {
        let dev = Device::Cpu;
        // Two particles of 4×4 glimpses: one paints 3 pixels at 0.5, the other 16 at 1.
        let mut a = vec![0f32; 2 * 16];
        a[..3].copy_from_slice(&[0.5; 3]);
        a[16..].copy_from_slice(&[1.0; 16]);
        let alpha = candle_core::Var::from_tensor(&Tensor::from_vec(a, (1, 2, 1, 4, 4), &dev)?)?;
        let on = Tensor::from_vec(vec![1f32, 0.25], (1, 2, 1), &dev)?;
        let v = alpha_area(alpha.as_tensor(), &on)?;
        assert!((v.to_scalar::<f32>()? - (1.5 + 4.0)).abs() < 1e-5);
        // d/dα is the particle's transparency.
        let g = v.backward()?.get(&alpha).expect("grad").flatten_all()?.to_vec1::<f32>()?;
        assert!(g[..16].iter().all(|&x| (x - 1.0).abs() < 1e-6));
        assert!(g[16..].iter().all(|&x| (x - 0.25).abs() < 1e-6));
        Ok(())
    }
}
