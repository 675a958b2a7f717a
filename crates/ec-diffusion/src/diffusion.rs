//! The conditional DDPM of the original code (ec-diffuser-spec §2): x0 prediction, conditioning
//! by inpainting, the weighted L1 loss, ancestral sampling, and DDIM as a faster option.
//!
//! Trajectories are `[B, H, A + P·F]`: per horizon step the action, then the entities. The
//! conditions are the entity part of row 0 (the current state) and of row H−1 (the goal); the
//! action entries of those rows are always generated.

use crate::schedule::Schedule;
use candle_core::{Device, IndexOp, Result, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// A network that estimates x0 from a noisy trajectory and the diffusion step (`Sync`, so
/// that whole sampling loops and training steps run on rayon's pool).
pub trait DenoiseNet: Sync {
    /// `x [B, H, A + P·F]`, `t [B]` (u32) → x̂0 `[B, H, A + P·F]`.
    fn forward(&self, x: &Tensor, t: &Tensor) -> Result<Tensor>;
}

impl DenoiseNet for ec_transformer::Denoiser {
    fn forward(&self, x: &Tensor, t: &Tensor) -> Result<Tensor> {
        ec_transformer::Denoiser::forward(self, x, t)
    }
}

/// Diffusion settings (the original's defaults in [`DiffusionConfig::paper`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DiffusionConfig {
    /// Diffusion steps T (5; 100 for the generalisation model).
    pub steps: usize,
    pub horizon: usize,
    pub action_dim: usize,
    /// Entities × features per row.
    pub entity_dim: usize,
    /// Loss weight of the first action (10).
    pub action_weight: f32,
    /// The ablation "without state generation": only the actions are learned.
    pub action_only: bool,
}

impl DiffusionConfig {
    pub fn paper(horizon: usize, action_dim: usize, entity_dim: usize) -> Self {
        Self { steps: 5, horizon, action_dim, entity_dim, action_weight: 10.0, action_only: false }
    }

    pub fn transition_dim(&self) -> usize {
        self.action_dim + self.entity_dim
    }

    /// Checks the settings; errors say what is expected.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.steps == 0 {
            return Err("steps must be ≥ 1, got 0".into());
        }
        if self.horizon < 2 {
            return Err(format!(
                "horizon must be ≥ 2 (current state and goal), got {}",
                self.horizon
            ));
        }
        if self.action_dim == 0 || self.entity_dim == 0 {
            return Err(format!(
                "action_dim and entity_dim must be ≥ 1, got {} and {}",
                self.action_dim, self.entity_dim
            ));
        }
        if !(self.action_weight.is_finite() && self.action_weight > 0.0) {
            return Err(format!("action_weight must be > 0, got {}", self.action_weight));
        }
        Ok(())
    }
}

/// The diffusion process: schedule, conditioning, loss and samplers.
pub struct Diffusion {
    pub cfg: DiffusionConfig,
    pub schedule: Schedule,
    /// Loss weights `[H, A + P·F]`.
    weights: Tensor,
}

/// The training loss of one batch.
pub struct Loss {
    /// Weighted L1, averaged over every entry (the quantity optimised).
    pub loss: Tensor,
    /// Unweighted L1 of the first action (logged as `a0_loss`).
    pub a0_loss: Tensor,
}

impl Diffusion {
    pub fn new(cfg: DiffusionConfig, device: &Device) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::msg)?;
        let schedule = Schedule::cosine(cfg.steps);
        let (h, d, a) = (cfg.horizon, cfg.transition_dim(), cfg.action_dim);
        let mut w = vec![1f32; h * d];
        if cfg.action_only {
            // Only actions are learned: every entity weight is 0.
            for r in 0..h {
                w[r * d + a..(r + 1) * d].iter_mut().for_each(|v| *v = 0.0);
            }
        }
        w[..a].iter_mut().for_each(|v| *v = cfg.action_weight);
        let weights = Tensor::from_vec(w, (h, d), device)?;
        Ok(Self { cfg, schedule, weights })
    }

    /// Overwrites the entity part of row 0 with `state` and of row H−1 with `goal`.
    ///
    /// # Shapes
    /// `x [B, H, A + E]`, `state [B, E]`, `goal [B, E]` → `[B, H, A + E]`.
    pub fn apply_conditioning(&self, x: &Tensor, state: &Tensor, goal: &Tensor) -> Result<Tensor> {
        let (_, h, _) = x.dims3()?;
        let a = self.cfg.action_dim;
        let row = |k: usize, cond: &Tensor| -> Result<Tensor> {
            let act = x.i((.., k..k + 1, ..a))?; // [B, 1, A]
            Tensor::cat(&[&act, &cond.unsqueeze(1)?], 2) // [B, 1, A + E]
        };
        let first = row(0, state)?;
        let last = row(h - 1, goal)?;
        if h == 2 {
            return Tensor::cat(&[&first, &last], 1);
        }
        let middle = x.i((.., 1..h - 1, ..))?;
        Tensor::cat(&[&first, &middle, &last], 1)
    }

    /// The conditions of a batch of clean trajectories: entity rows 0 and H−1.
    pub fn conditions(&self, x0: &Tensor) -> Result<(Tensor, Tensor)> {
        let (_, h, _) = x0.dims3()?;
        let a = self.cfg.action_dim;
        Ok((x0.i((.., 0, a..))?.contiguous()?, x0.i((.., h - 1, a..))?.contiguous()?))
    }

    /// `x_t = √ᾱ_t x0 + √(1−ᾱ_t) ε`.
    pub fn q_sample(&self, x0: &Tensor, t: &[u32], noise: &Tensor) -> Result<Tensor> {
        let dev = x0.device();
        let b = t.len();
        let sa: Vec<f32> =
            t.iter().map(|&k| self.schedule.sqrt_alphas_cumprod[k as usize] as f32).collect();
        let sb: Vec<f32> = t
            .iter()
            .map(|&k| self.schedule.sqrt_one_minus_alphas_cumprod[k as usize] as f32)
            .collect();
        let sa = Tensor::from_vec(sa, (b, 1, 1), dev)?;
        let sb = Tensor::from_vec(sb, (b, 1, 1), dev)?;
        x0.broadcast_mul(&sa)?.add(&noise.broadcast_mul(&sb)?)
    }

    /// The training loss (spec §2.3): noise x0 at step t, inpaint, predict x̂0, inpaint, weighted
    /// L1 against x0 averaged over all B·H·(A+E) entries.
    pub fn loss(
        &self,
        net: &dyn DenoiseNet,
        x0: &Tensor,
        t: &[u32],
        noise: &Tensor,
    ) -> Result<Loss> {
        let (state, goal) = self.conditions(x0)?;
        let xt = self.apply_conditioning(&self.q_sample(x0, t, noise)?, &state, &goal)?;
        let tt = Tensor::from_vec(t.to_vec(), t.len(), x0.device())?;
        let x0_hat = self.apply_conditioning(&net.forward(&xt, &tt)?, &state, &goal)?;
        let err = (&x0_hat - x0)?.abs()?; // [B, H, A + E]
        let loss = err.broadcast_mul(&self.weights)?.mean_all()?;
        let a = self.cfg.action_dim;
        let a0_loss = err.i((.., 0, ..a))?.mean_all()?;
        Ok(Loss { loss, a0_loss })
    }

    fn normal(shape: (usize, usize, usize), rng: &mut ChaCha8Rng, dev: &Device) -> Result<Tensor> {
        let n = shape.0 * shape.1 * shape.2;
        let v: Vec<f32> = (0..n).map(|_| StandardNormal.sample(rng)).collect();
        Tensor::from_vec(v, shape, dev)
    }

    fn step_tensor(&self, k: usize, b: usize, dev: &Device) -> Result<Tensor> {
        Tensor::from_vec(vec![k as u32; b], b, dev)
    }

    /// Ancestral DDPM sampling over all T steps (spec §2.5), conditioned on `state` and `goal`
    /// (`[B, E]`, normalised). Deterministic for a given `seed`.
    pub fn sample_ddpm(
        &self,
        net: &dyn DenoiseNet,
        state: &Tensor,
        goal: &Tensor,
        seed: u64,
    ) -> Result<Tensor> {
        ec_kernels::on_pool(|| {
            let (dev, shape) = (state.device(), self.plan_shape(state)?);
            let b = shape.0;
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut x =
                self.apply_conditioning(&Self::normal(shape, &mut rng, dev)?, state, goal)?;
            let s = &self.schedule;
            for i in (0..s.steps).rev() {
                let x0_hat = net.forward(&x, &self.step_tensor(i, b, dev)?)?.detach();
                let mean =
                    ((x0_hat * s.posterior_mean_coef1[i])? + (&x * s.posterior_mean_coef2[i])?)?;
                x = if i > 0 {
                    let sd = (0.5 * s.posterior_log_variance_clipped[i]).exp();
                    (mean + (Self::normal(shape, &mut rng, dev)? * sd)?)?
                } else {
                    mean
                };
                // Sampling needs no gradient: detaching drops the op graph, which otherwise keeps
                // every intermediate of every step alive (tens of GB at batch 96).
                x = self.apply_conditioning(&x, state, goal)?.detach();
            }
            Ok(x)
        })
    }

    /// Deterministic DDIM sampling (η = 0) over `steps` evenly spaced diffusion steps
    /// (`steps ≤ T`; `steps == T` visits every step), a faster option than [`Self::sample_ddpm`].
    pub fn sample_ddim(
        &self,
        net: &dyn DenoiseNet,
        state: &Tensor,
        goal: &Tensor,
        steps: usize,
        seed: u64,
    ) -> Result<Tensor> {
        ec_kernels::on_pool(|| {
            let s = &self.schedule;
            if steps == 0 || steps > s.steps {
                candle_core::bail!("DDIM needs 1..={} steps, got {steps}", s.steps);
            }
            let (dev, shape) = (state.device(), self.plan_shape(state)?);
            let b = shape.0;
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut x =
                self.apply_conditioning(&Self::normal(shape, &mut rng, dev)?, state, goal)?;
            // Visited steps, evenly spaced from T−1 down to 0 (rounded).
            let last = s.steps - 1;
            let ts: Vec<usize> = if steps == 1 {
                vec![last]
            } else {
                let m = steps - 1;
                (0..steps).map(|k| (last * (m - k) + m / 2) / m).collect()
            };
            for (k, &t) in ts.iter().enumerate() {
                let x0_hat = net.forward(&x, &self.step_tensor(t, b, dev)?)?.detach();
                let a_t = s.alphas_cumprod[t];
                let eps = ((&x - (&x0_hat * a_t.sqrt())?)? / (1.0 - a_t).sqrt())?;
                x = match ts.get(k + 1) {
                    Some(&next) => {
                        let a_n = s.alphas_cumprod[next];
                        ((x0_hat * a_n.sqrt())? + (eps * (1.0 - a_n).sqrt())?)?
                    }
                    None => x0_hat,
                };
                x = self.apply_conditioning(&x, state, goal)?.detach();
            }
            Ok(x)
        })
    }

    /// `[B, H, A + P·F]` for a batch of conditions `state [B, P·F]`.
    fn plan_shape(&self, state: &Tensor) -> Result<(usize, usize, usize)> {
        Ok((state.dim(0)?, self.cfg.horizon, self.cfg.transition_dim()))
    }

    /// The first action of every sampled plan, `[B, A]` (what the MPC policy executes).
    pub fn first_action(&self, plan: &Tensor) -> Result<Tensor> {
        plan.i((.., 0, ..self.cfg.action_dim))?.contiguous()
    }

    /// Random diffusion steps for a training batch.
    pub fn random_steps(&self, b: usize, rng: &mut impl rand::Rng) -> Vec<u32> {
        (0..b).map(|_| rng.random_range(0..self.cfg.steps as u32)).collect()
    }

    /// Standard normal noise of the shape of `x0`.
    pub fn noise_like(x0: &Tensor, rng: &mut ChaCha8Rng) -> Result<Tensor> {
        let (b, h, d) = x0.dims3()?;
        Self::normal((b, h, d), rng, x0.device())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;

    /// A fake network that returns a fixed x0 whatever the input: the samplers must then end
    /// exactly on it (with the conditions inpainted).
    struct Oracle(Tensor);
    impl DenoiseNet for Oracle {
        fn forward(&self, x: &Tensor, _t: &Tensor) -> Result<Tensor> {
            self.0.broadcast_as(x.shape())?.contiguous()
        }
    }

    fn setup() -> (Diffusion, Tensor) {
        let dev = Device::Cpu;
        let d = Diffusion::new(DiffusionConfig::paper(5, 2, 3), &dev).expect("diffusion");
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let x0 = Diffusion::normal((4, 5, 5), &mut rng, &dev).expect("x0");
        (d, x0)
    }

    #[test]
    fn conditioning_overwrites_only_entity_rows_0_and_last() {
        let (d, x0) = setup();
        let state = Tensor::ones((4, 3), DType::F32, &Device::Cpu).expect("s");
        let goal = (Tensor::ones((4, 3), DType::F32, &Device::Cpu).expect("g") * 2.0).expect("g");
        let y = d.apply_conditioning(&x0, &state, &goal).expect("cond");
        let (y, x) = (y.to_vec3::<f32>().expect("y"), x0.to_vec3::<f32>().expect("x"));
        for b in 0..4 {
            for h in 0..5 {
                for k in 0..5 {
                    let expect = match (h, k) {
                        (0, k) if k >= 2 => 1.0,
                        (4, k) if k >= 2 => 2.0,
                        _ => x[b][h][k],
                    };
                    assert_eq!(y[b][h][k], expect, "b{b} h{h} k{k}");
                }
            }
        }
    }

    #[test]
    fn perfect_prediction_has_zero_loss_and_the_first_action_weighs_ten() {
        let (d, x0) = setup();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let noise = Diffusion::noise_like(&x0, &mut rng).expect("noise");
        let t = [0, 1, 2, 4];
        let l = d.loss(&Oracle(x0.clone()), &x0, &t, &noise).expect("loss");
        assert_eq!(l.loss.to_scalar::<f32>().expect("scalar"), 0.0);
        // An error of 1 on one first-action entry of one sample counts 10 / (B·H·D).
        let mut bump = x0.to_vec3::<f32>().expect("v");
        bump[0][0][0] += 1.0;
        let bumped = Tensor::new(bump, &Device::Cpu).expect("t");
        let l = d.loss(&Oracle(bumped), &x0, &t, &noise).expect("loss");
        let got = l.loss.to_scalar::<f32>().expect("scalar");
        assert!((got - 10.0 / (4.0 * 5.0 * 5.0)).abs() < 1e-6, "{got}");
        assert!((l.a0_loss.to_scalar::<f32>().expect("a0") - 1.0 / 8.0).abs() < 1e-6);
        // An error in a conditioned entity entry contributes nothing (it is inpainted).
        let mut bump = x0.to_vec3::<f32>().expect("v");
        bump[1][0][3] += 5.0;
        bump[2][4][2] -= 5.0;
        let l = d
            .loss(&Oracle(Tensor::new(bump, &Device::Cpu).expect("t")), &x0, &t, &noise)
            .expect("loss");
        assert_eq!(l.loss.to_scalar::<f32>().expect("scalar"), 0.0);
    }

    #[test]
    fn samplers_end_on_the_predicted_x0_with_the_conditions_inpainted() {
        let (d, x0) = setup();
        let (state, goal) = d.conditions(&x0).expect("cond");
        let oracle = Oracle(x0.clone());
        let ddpm = d.sample_ddpm(&oracle, &state, &goal, 3).expect("ddpm");
        let diff = (ddpm - &x0).expect("d").abs().expect("a").max_all().expect("m");
        assert!(diff.to_scalar::<f32>().expect("s") < 1e-5);
        for k in [1, 2, 3, 5] {
            let ddim = d.sample_ddim(&oracle, &state, &goal, k, 3).expect("ddim");
            let diff = (ddim - &x0).expect("d").abs().expect("a").max_all().expect("m");
            assert!(diff.to_scalar::<f32>().expect("s") < 1e-5, "ddim {k}");
        }
        assert!(d.sample_ddim(&oracle, &state, &goal, 6, 3).is_err());
    }

    #[test]
    fn sampling_is_deterministic_per_seed() {
        let (d, x0) = setup();
        let (state, goal) = d.conditions(&x0).expect("cond");
        // A net that depends on its input, so the noise matters.
        struct Half;
        impl DenoiseNet for Half {
            fn forward(&self, x: &Tensor, _t: &Tensor) -> Result<Tensor> {
                x * 0.5
            }
        }
        let a = d.sample_ddpm(&Half, &state, &goal, 9).expect("a").to_vec3::<f32>().expect("v");
        let b = d.sample_ddpm(&Half, &state, &goal, 9).expect("b").to_vec3::<f32>().expect("v");
        let c = d.sample_ddpm(&Half, &state, &goal, 10).expect("c").to_vec3::<f32>().expect("v");
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn action_only_ablation_ignores_entities() {
        let dev = Device::Cpu;
        let mut cfg = DiffusionConfig::paper(5, 2, 3);
        cfg.action_only = true;
        let d = Diffusion::new(cfg, &dev).expect("diffusion");
        let (_, x0) = setup();
        let mut bump = x0.to_vec3::<f32>().expect("v");
        bump[0][2][4] += 3.0; // an entity entry of a free row
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let noise = Diffusion::noise_like(&x0, &mut rng).expect("noise");
        let l = d
            .loss(&Oracle(Tensor::new(bump, &dev).expect("t")), &x0, &[0, 1, 2, 3], &noise)
            .expect("loss");
        assert_eq!(l.loss.to_scalar::<f32>().expect("s"), 0.0);
    }
}
