//! The cosine noise schedule of the original code (`diffuser/models/helpers.py:
//! cosine_beta_schedule`, ec-diffuser-spec §2.1) and the DDPM buffers derived from it.
//!
//! Computed in f64 and stored as f64; tensors are built from these in f32 where needed.
//! (candle-transformers' `betas_for_alpha_bar` uses integer division and gives all-zero betas
//! but the last: it is not used.)

use serde::{Deserialize, Serialize};

/// The schedule and every per-step coefficient the training loss and the samplers need.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Schedule {
    /// Number of diffusion steps T.
    pub steps: usize,
    pub betas: Vec<f64>,
    pub alphas_cumprod: Vec<f64>,
    /// ᾱ_{t−1}, with ᾱ_{−1} = 1.
    pub alphas_cumprod_prev: Vec<f64>,
    pub sqrt_alphas_cumprod: Vec<f64>,
    pub sqrt_one_minus_alphas_cumprod: Vec<f64>,
    /// Posterior variance β_t (1 − ᾱ_{t−1}) / (1 − ᾱ_t).
    pub posterior_variance: Vec<f64>,
    /// log of the posterior variance, clamped at 1e-20 (step 0 has variance 0).
    pub posterior_log_variance_clipped: Vec<f64>,
    /// Posterior mean coefficient of x̂0: β_t √ᾱ_{t−1} / (1 − ᾱ_t).
    pub posterior_mean_coef1: Vec<f64>,
    /// Posterior mean coefficient of x_t: (1 − ᾱ_{t−1}) √α_t / (1 − ᾱ_t).
    pub posterior_mean_coef2: Vec<f64>,
}

impl Schedule {
    /// `cosine_beta_schedule(T, s = 0.008)`: `x = linspace(0, T+1, T+1)`,
    /// `ᾱ(x) = cos(((x/(T+1)) + s)/(1+s) · π/2)²` normalised by `ᾱ(0)`,
    /// `β_t = clip(1 − ᾱ_{t+1}/ᾱ_t, 0, 0.999)`.
    ///
    /// # Panics
    /// If `steps == 0` (a configuration error caught by the config's validation).
    pub fn cosine(steps: usize) -> Self {
        assert!(steps > 0, "a diffusion schedule needs at least one step");
        let s = 0.008f64;
        let n = steps + 1;
        let abar = |i: usize| {
            let x = n as f64 * i as f64 / (n - 1) as f64;
            (((x / n as f64) + s) / (1.0 + s) * std::f64::consts::FRAC_PI_2).cos().powi(2)
        };
        let a0 = abar(0);
        let ac: Vec<f64> = (0..n).map(|i| abar(i) / a0).collect();
        let betas: Vec<f64> =
            (0..steps).map(|t| (1.0 - ac[t + 1] / ac[t]).clamp(0.0, 0.999)).collect();
        Self::from_betas(betas)
    }

    /// The DDPM buffers for arbitrary betas.
    pub fn from_betas(betas: Vec<f64>) -> Self {
        let steps = betas.len();
        let mut alphas_cumprod = Vec::with_capacity(steps);
        let mut p = 1.0;
        for b in &betas {
            p *= 1.0 - b;
            alphas_cumprod.push(p);
        }
        let alphas_cumprod_prev: Vec<f64> =
            (0..steps).map(|t| if t == 0 { 1.0 } else { alphas_cumprod[t - 1] }).collect();
        let mut s = Self {
            steps,
            sqrt_alphas_cumprod: alphas_cumprod.iter().map(|a| a.sqrt()).collect(),
            sqrt_one_minus_alphas_cumprod: alphas_cumprod
                .iter()
                .map(|a| (1.0 - a).sqrt())
                .collect(),
            posterior_variance: vec![0.0; steps],
            posterior_log_variance_clipped: vec![0.0; steps],
            posterior_mean_coef1: vec![0.0; steps],
            posterior_mean_coef2: vec![0.0; steps],
            betas,
            alphas_cumprod,
            alphas_cumprod_prev,
        };
        for t in 0..steps {
            let (b, a, ap) = (s.betas[t], s.alphas_cumprod[t], s.alphas_cumprod_prev[t]);
            let var = b * (1.0 - ap) / (1.0 - a);
            s.posterior_variance[t] = var;
            s.posterior_log_variance_clipped[t] = var.max(1e-20).ln();
            s.posterior_mean_coef1[t] = b * ap.sqrt() / (1.0 - a);
            s.posterior_mean_coef2[t] = (1.0 - ap) * (1.0 - b).sqrt() / (1.0 - a);
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_t5_matches_the_original_numbers() {
        // ec-diffuser-spec §2.1.
        let s = Schedule::cosine(5);
        let betas = [0.10129, 0.27954, 0.47364, 0.72405, 0.999];
        let abar = [0.89871, 0.64748, 0.34081, 0.094046, 9.4e-5];
        for t in 0..5 {
            assert!((s.betas[t] - betas[t]).abs() < 1e-5, "beta[{t}] = {}", s.betas[t]);
            let rel = (s.alphas_cumprod[t] - abar[t]).abs() / abar[t];
            assert!(rel < 1e-3, "abar[{t}] = {}", s.alphas_cumprod[t]);
        }
    }

    #[test]
    fn cosine_t100_ends() {
        let s = Schedule::cosine(100);
        assert!((s.betas[0] - 6.3128e-4).abs() < 1e-7, "{}", s.betas[0]);
        assert_eq!(s.betas[99], 0.999);
        assert!(s.betas.windows(2).all(|w| w[0] <= w[1]), "betas increase");
    }

    #[test]
    fn posterior_is_consistent() {
        let s = Schedule::cosine(5);
        // Step 0: no noise is added back (variance 0, log clamped), and the posterior mean is x̂0.
        assert_eq!(s.posterior_variance[0], 0.0);
        assert!((s.posterior_log_variance_clipped[0] - 1e-20f64.ln()).abs() < 1e-9);
        assert!((s.posterior_mean_coef1[0] - 1.0).abs() < 1e-12);
        assert!(s.posterior_mean_coef2[0].abs() < 1e-12);
        // If x_t is exactly the forward mean of x0, the posterior mean is back on x0's path:
        // coef1 + coef2·√ᾱ_t = √ᾱ_{t−1}.
        for t in 1..5 {
            let lhs =
                s.posterior_mean_coef1[t] + s.posterior_mean_coef2[t] * s.sqrt_alphas_cumprod[t];
            assert!((lhs - s.alphas_cumprod_prev[t].sqrt()).abs() < 1e-9, "t={t}");
        }
    }
}
