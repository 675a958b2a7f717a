//! DLP configuration (dlp-spec §1) with the presets `paper` (ECRL's 128×128 checkpoints) and
//! `cpu` (64×64, lean networks for training on two CPU cores).

use serde::{Deserialize, Serialize};

/// Every knob of the model, its losses and its optimisation. Serialised beside each
/// checkpoint so a checkpoint describes itself.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Config {
    /// Square input side in pixels (RGB in [0, 1]).
    pub image_size: usize,
    /// Side of the prior's non-overlapping patches; one proposal per patch.
    pub patch_size: usize,
    /// L: lowest-variance proposals kept by the prior.
    pub n_kp_prior: usize,
    /// M: posterior particles (the first M of the L proposals).
    pub n_kp_enc: usize,
    /// Glimpse side S in pixels (= round(anchor_s · (image_size − 1))).
    pub glimpse_size: usize,
    /// n: visual features per particle.
    pub features_dim: usize,
    /// n_bg: background latent size.
    pub bg_features_dim: usize,
    /// Prior patch CNN channels; every stage after the first halves the resolution.
    pub prior_channels: Vec<usize>,
    /// Channels of the attribute and features encoders' glimpse CNNs.
    pub particle_channels: Vec<usize>,
    /// Keymap channels of the glimpse CNNs (32 in the original).
    pub particle_keymap: usize,
    /// Projection width after the glimpse CNN (128).
    pub particle_proj: usize,
    /// Backbone MLP widths after the projection ((256, 128)).
    pub particle_hidden: Vec<usize>,
    /// Particle decoder: fc hidden width (256), channels at 8×8 (32), conv widths (64, 32).
    pub decoder_fc: usize,
    pub decoder_in_ch: usize,
    pub decoder_channels: [usize; 2],
    /// Background encoder CNN channels ((32, 64, 128)) and its MLP widths ((256, 128)).
    pub bg_channels: Vec<usize>,
    pub bg_hidden: Vec<usize>,
    /// Background decoder FCToCNN MLP widths ((64, 128, 256, 512)).
    pub bg_fc: Vec<usize>,
    /// Prior std of keypoints (1.0), offsets (0.2), scales (0.3).
    pub sigma: f64,
    pub offset_std: f64,
    pub scale_std: f64,
    /// Beta prior of the transparency (0.1, 0.1).
    pub obj_on_alpha: f64,
    pub obj_on_beta: f64,
    pub beta_kl: f64,
    pub beta_rec: f64,
    /// Fixed weight on the feature and background KLs (0.001).
    pub kl_balance: f64,
    /// Weight of the centring term (not in the original, 0 there): the squared offset of
    /// each decoded glimpse's alpha centroid from the glimpse centre (glimpse units, −1..1),
    /// summed over particles and averaged over the batch, outside the warm-up. Nothing in
    /// the ELBO ties a particle's position to the middle of what it draws, so the particles
    /// sit wherever the prior's heat put them (about 1 px below the cubes' centres at 64 px);
    /// this term makes the position the centre of the particle's own alpha. At 1 and 10 it
    /// cost reconstruction and did not remove the colour-dependent offsets (ARCHITECTURE, DLP).
    #[serde(default)]
    pub centre_weight: f64,
    /// Weight of the position pull (not in the original, 0 there): each particle's position
    /// is pulled towards the centroid of its decoded alpha (where it draws), with the target
    /// detached so that only the position modules move ([`crate::loss::position_pull`]),
    /// outside the warm-up. Untried in a full run so far (ARCHITECTURE, DLP).
    #[serde(default)]
    pub pull_weight: f64,
    /// Paste each decoded glimpse so that the centroid of its alpha lands on the particle's
    /// position (not in the original, false there): the glimpse is pasted at `z − c·s`, with
    /// `c` its alpha centroid in glimpse units ([`crate::loss::alpha_centroid`]) and `s` its
    /// size, so a position is by construction the centre of what its particle draws. In the
    /// original the decoder may draw anywhere inside the glimpse, and at 64 px the positions
    /// sit 1–2 px beside the cubes they draw (ARCHITECTURE, DLP).
    #[serde(default)]
    pub centroid_paste: bool,
    /// Make every decoded glimpse's alpha symmetric under row and column flips (the mean of
    /// the four flips; not in the original, false there), so that the centre of what a
    /// particle masks is its position by construction. In the original the decoder may draw
    /// its alpha anywhere inside the glimpse, and at 64 px the positions sit 1–2 px below
    /// and beside the cubes they draw, by about the same amount for every colour
    /// (ARCHITECTURE, DLP). The colours stay free (a cube's top and front faces differ).
    #[serde(default)]
    pub symmetric_alpha: bool,
    /// Weight of the alpha area (not in the original, 0 there): the sum of every decoded
    /// glimpse's alpha times its transparency ([`crate::loss::alpha_area`]), outside the
    /// warm-up. Alpha that paints the table's own colour costs nothing in the
    /// reconstruction; this makes it cost, so that what a particle paints is what it shows.
    #[serde(default)]
    pub area_weight: f64,
    pub lr: f64,
    pub adam_eps: f64,
    /// A second Adam parameter group: the modules named in `fast_modules` (top-level names:
    /// `prior`, `attr`, `feat`, `dec`, `bg_enc`, `bg_dec`) train with `fast_lr` and
    /// `fast_adam_eps` where these are set (both decay with `lr_gamma` as `lr` does). Not in
    /// the original, which has one group: with its lr 2e-4 and eps 1e-4 the decoded glimpses
    /// stay grey for thousands of steps, while a higher lr and a small eps for every module
    /// keeps the particles off the cubes (ARCHITECTURE, DLP).
    #[serde(default, alias = "glimpse_lr")]
    pub fast_lr: Option<f64>,
    #[serde(default, alias = "glimpse_adam_eps")]
    pub fast_adam_eps: Option<f64>,
    #[serde(default = "default_fast_modules")]
    pub fast_modules: Vec<String>,
    /// Learning-rate decay per epoch (StepLR, step 1).
    pub lr_gamma: f64,
    pub batch: usize,
    /// Epochs with glimpse-level reconstruction (1) and with noisy scales/alphas (2).
    pub warmup_epochs: usize,
    pub noisy_epochs: usize,
    /// Step-based schedule: when set, the warm-up lasts this many optimiser steps and the noisy
    /// phase `noisy_steps` steps, in place of `warmup_epochs` / `noisy_epochs` (for budgets of
    /// a few epochs, where one epoch of warm-up is a large share of the run). Both or neither.
    #[serde(default)]
    pub warmup_steps: Option<usize>,
    #[serde(default)]
    pub noisy_steps: Option<usize>,
    /// Noise std on the scale logit during noisy epochs (0.3) and on alphas (0.1).
    pub noisy_scale_std: f64,
    pub noisy_alpha_std: f64,
}

/// The DLP's top-level modules (parameter-name prefixes).
pub const MODULES: [&str; 6] = ["prior", "attr", "feat", "dec", "bg_enc", "bg_dec"];

/// The glimpse autoencoder: the features encoder and the particle decoder.
fn default_fast_modules() -> Vec<String> {
    vec!["feat".into(), "dec".into()]
}

impl Config {
    /// Whether parameter `name` is in the `fast_modules` group.
    pub fn is_fast(&self, name: &str) -> bool {
        let top = name.split('.').next().unwrap_or(name);
        self.fast_modules.iter().any(|m| m == top)
    }

    /// ECRL's `dlp_push_5C/6C` configuration (dlp-spec §1).
    pub fn paper() -> Self {
        Self {
            image_size: 128,
            patch_size: 16,
            n_kp_prior: 32,
            n_kp_enc: 24,
            glimpse_size: 32,
            features_dim: 4,
            bg_features_dim: 1,
            prior_channels: vec![16, 32, 64],
            particle_channels: vec![16, 32, 64],
            particle_keymap: 32,
            particle_proj: 128,
            particle_hidden: vec![256, 128],
            decoder_fc: 256,
            decoder_in_ch: 32,
            decoder_channels: [64, 32],
            bg_channels: vec![32, 64, 128],
            bg_hidden: vec![256, 128],
            bg_fc: vec![64, 128, 256, 512],
            sigma: 1.0,
            offset_std: 0.2,
            scale_std: 0.3,
            obj_on_alpha: 0.1,
            obj_on_beta: 0.1,
            beta_kl: 0.1,
            beta_rec: 1.0,
            kl_balance: 0.001,
            centre_weight: 0.0,
            pull_weight: 0.0,
            centroid_paste: false,
            symmetric_alpha: false,
            area_weight: 0.0,
            lr: 2e-4,
            adam_eps: 1e-4,
            fast_lr: None,
            fast_adam_eps: None,
            fast_modules: default_fast_modules(),
            lr_gamma: 0.95,
            batch: 64,
            warmup_epochs: 1,
            noisy_epochs: 2,
            warmup_steps: None,
            noisy_steps: None,
            noisy_scale_std: 0.3,
            noisy_alpha_std: 0.1,
        }
    }

    /// 64×64 for two CPU cores. At 64 px a cube is 4–6 px wide, so:
    /// - patch 8 (64 proposals, as the paper's 8×8 grid), with one stride-2 prior stage so
    ///   the heatmap is still 4×4 per patch;
    /// - glimpse 16 = round(0.25 · 63) (the paper's anchor 0.25), about 3× a cube: room for
    ///   the offsets the encoder predicts and a little context;
    /// - L = 32, M = 24, as the paper: the variance filter ranks patches by how sharp their
    ///   heatmap is, and with 12 anchors the table borders and arm edges took the slots of the
    ///   3–6 cubes (38% of cubes covered after 52 minutes);
    /// - `beta_kl` 0.025 = 0.1 · (64/128)²: the reconstruction sums 4× fewer pixels than at
    ///   128 px while the per-particle KLs do not shrink, and at 0.1 the attribute posterior
    ///   collapsed to the prior (offset, scale and depth KL exactly 0 for 1,700 steps);
    /// - networks about 4× narrower than the paper's (CPU time);
    /// - the appearance modules (features encoder, particle decoder, background encoder and
    ///   decoder) train with Adam lr 1e-3, eps 1e-8; the prior and the attribute encoder keep
    ///   the original's 2e-4 / 1e-4. In 55 minutes this gave 26.6 dB and 67 % of visible cubes
    ///   covered (all held-out images, 3–6 cubes); with one group the decodes stay grey.
    pub fn cpu() -> Self {
        Self {
            image_size: 64,
            patch_size: 8,
            n_kp_prior: 32,
            n_kp_enc: 24,
            glimpse_size: 16,
            prior_channels: vec![8, 16],
            particle_channels: vec![8, 16, 32],
            particle_keymap: 16,
            particle_proj: 64,
            particle_hidden: vec![128, 64],
            decoder_fc: 128,
            decoder_in_ch: 16,
            decoder_channels: [32, 16],
            bg_channels: vec![8, 16, 32],
            bg_hidden: vec![128, 64],
            bg_fc: vec![32, 64, 128],
            beta_kl: 0.025,
            batch: 16,
            fast_lr: Some(1e-3),
            fast_adam_eps: Some(1e-8),
            fast_modules: ["feat", "dec", "bg_enc", "bg_dec"].map(String::from).to_vec(),
            ..Self::paper()
        }
    }

    /// A preset by name (`paper`, `cpu`).
    pub fn preset(name: &str) -> Result<Self, String> {
        match name {
            "paper" => Ok(Self::paper()),
            "cpu" => Ok(Self::cpu()),
            _ => Err(format!("unknown DLP preset '{name}' (known: paper, cpu)")),
        }
    }

    /// Glimpse size as a fraction of the image side (anchor_s).
    pub fn anchor_s(&self) -> f64 {
        self.glimpse_size as f64 / self.image_size as f64
    }

    /// Patches per side of the prior grid.
    pub fn patches_per_side(&self) -> usize {
        self.image_size / self.patch_size
    }

    /// Side of the prior heatmap of one patch.
    pub fn prior_heatmap(&self) -> usize {
        self.patch_size >> (self.prior_channels.len() - 1)
    }

    /// Side of the glimpse CNN's heatmap.
    pub fn particle_heatmap(&self) -> usize {
        self.glimpse_size >> (self.particle_channels.len() - 1)
    }

    /// Side of the background CNN's heatmap.
    pub fn bg_heatmap(&self) -> usize {
        self.image_size >> (self.bg_channels.len() - 1)
    }

    /// Decoder upsampling stages from 8×8 to the glimpse size.
    pub fn decoder_ups(&self) -> usize {
        (self.glimpse_size / 8).trailing_zeros() as usize
    }

    /// Channels of the background feature map (max(M, 8)).
    pub fn bg_map_ch(&self) -> usize {
        self.n_kp_enc.max(8)
    }

    /// Length of the exported particle vector: 6 + n.
    pub fn particle_dim(&self) -> usize {
        6 + self.features_dim
    }

    /// Checks every constraint with an error that says what to change.
    pub fn validate(&self) -> Result<(), String> {
        let pow2 = |v: usize| v.is_power_of_two();
        let err = |m: String| Err(m);
        for (name, w) in [
            ("centre_weight", self.centre_weight),
            ("pull_weight", self.pull_weight),
            ("area_weight", self.area_weight),
        ] {
            if !(w >= 0.0 && w.is_finite()) {
                return err(format!("{name} must be finite and ≥ 0, got {w}"));
            }
        }
        if self.image_size < 16 || !pow2(self.image_size) {
            return err(format!("image_size must be a power of two ≥ 16, got {}", self.image_size));
        }
        if self.patch_size == 0 || !self.image_size.is_multiple_of(self.patch_size) {
            return err(format!(
                "patch_size must divide image_size {}, got {}",
                self.image_size, self.patch_size
            ));
        }
        let n_patches = self.patches_per_side().pow(2);
        if self.n_kp_prior == 0 || self.n_kp_prior > n_patches {
            return err(format!(
                "n_kp_prior (L) must be in 1..={n_patches} (one proposal per patch), got {}",
                self.n_kp_prior
            ));
        }
        if self.n_kp_enc == 0 || self.n_kp_enc > self.n_kp_prior {
            return err(format!(
                "n_kp_enc (M) must be in 1..=n_kp_prior ({}), got {}",
                self.n_kp_prior, self.n_kp_enc
            ));
        }
        if self.glimpse_size < 8 || !pow2(self.glimpse_size) || self.glimpse_size > self.image_size
        {
            return err(format!(
                "glimpse_size must be a power of two in 8..=image_size, got {}",
                self.glimpse_size
            ));
        }
        for (name, ch, side) in [
            ("prior_channels", &self.prior_channels, self.patch_size),
            ("particle_channels", &self.particle_channels, self.glimpse_size),
            ("bg_channels", &self.bg_channels, self.image_size),
        ] {
            if ch.is_empty() || ch.contains(&0) {
                return err(format!("{name} must be non-empty and positive, got {ch:?}"));
            }
            let stages = ch.len() - 1;
            if side >> stages == 0 || !side.is_multiple_of(1 << stages) {
                return err(format!(
                    "{name} {ch:?}: {stages} stride-2 stages do not divide the input side {side}"
                ));
            }
        }
        if self.bg_heatmap() != self.image_size / 4 {
            return err(format!(
                "bg_channels must have 3 entries (the decoder upsamples ×4), got {:?}",
                self.bg_channels
            ));
        }
        if self.image_size / 4 < 8 {
            return err(format!("image_size/4 must be ≥ 8, got {}", self.image_size / 4));
        }
        if self.features_dim == 0 || self.bg_features_dim == 0 {
            return err("features_dim and bg_features_dim must be ≥ 1".into());
        }
        if self.particle_hidden.is_empty() || self.bg_hidden.is_empty() || self.bg_fc.is_empty() {
            return err("particle_hidden, bg_hidden and bg_fc must be non-empty".into());
        }
        let pos = [
            ("sigma", self.sigma),
            ("offset_std", self.offset_std),
            ("scale_std", self.scale_std),
            ("obj_on_alpha", self.obj_on_alpha),
            ("obj_on_beta", self.obj_on_beta),
            ("lr", self.lr),
            ("adam_eps", self.adam_eps),
            ("lr_gamma", self.lr_gamma),
        ];
        let optional = [("fast_lr", self.fast_lr), ("fast_adam_eps", self.fast_adam_eps)];
        for (name, v) in
            pos.into_iter().chain(optional.into_iter().filter_map(|(n, v)| Some((n, v?))))
        {
            if !(v.is_finite() && v > 0.0) {
                return err(format!("{name} must be finite and > 0, got {v}"));
            }
        }
        if let Some((i, m)) =
            self.fast_modules.iter().enumerate().find(|(i, m)| self.fast_modules[..*i].contains(m))
        {
            return err(format!("fast_modules: '{m}' is listed twice (at {i})"));
        }
        if let Some(m) = self.fast_modules.iter().find(|m| !MODULES.contains(&m.as_str())) {
            return err(format!(
                "fast_modules: unknown module '{m}' (known: {})",
                MODULES.join(", ")
            ));
        }
        if self.batch == 0 {
            return err("batch must be ≥ 1".into());
        }
        match (self.warmup_steps, self.noisy_steps) {
            (None, None) => {}
            (Some(w), Some(n)) if n >= w => {}
            (Some(w), Some(n)) => {
                return err(format!(
                    "noisy_steps ({n}) must be ≥ warmup_steps ({w}): warm-up steps are noisy"
                ));
            }
            _ => return err("warmup_steps and noisy_steps must be set together".into()),
        }
        if self.noisy_epochs < self.warmup_epochs {
            return err(format!(
                "noisy_epochs ({}) must be ≥ warmup_epochs ({}): warm-up epochs are noisy",
                self.noisy_epochs, self.warmup_epochs
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_follow_the_spec() {
        let p = Config::paper();
        p.validate().expect("paper");
        assert_eq!((p.patches_per_side(), p.prior_heatmap(), p.particle_heatmap()), (8, 4, 8));
        assert_eq!(
            (p.decoder_ups(), p.bg_heatmap(), p.bg_map_ch(), p.particle_dim()),
            (2, 32, 24, 10)
        );
        assert_eq!(p.glimpse_size, (0.25f64 * 127.0).round() as usize);
        let c = Config::cpu();
        c.validate().expect("cpu");
        assert_eq!((c.patches_per_side(), c.prior_heatmap(), c.particle_heatmap()), (8, 4, 4));
        assert_eq!(c.glimpse_size, (0.25f64 * 63.0).round() as usize);
        let json = serde_json::to_string(&c).expect("json");
        assert_eq!(serde_json::from_str::<Config>(&json).expect("parse"), c);
    }

    #[test]
    fn invalid_configs_say_what_is_wrong() {
        let mut c = Config::cpu();
        c.n_kp_enc = c.n_kp_prior + 1;
        assert!(c.validate().expect_err("M > L").contains("n_kp_enc"));
        let mut c = Config::cpu();
        c.patch_size = 7;
        assert!(c.validate().expect_err("patch").contains("patch_size"));
        let mut c = Config::paper();
        c.glimpse_size = 24;
        assert!(c.validate().expect_err("glimpse").contains("glimpse_size"));
        assert!(Config::preset("gpu").expect_err("preset").contains("known: paper, cpu"));
        let mut c = Config::cpu();
        c.warmup_steps = Some(100);
        assert!(c.validate().expect_err("one of two").contains("together"));
        c.noisy_steps = Some(50);
        assert!(c.validate().expect_err("order").contains("noisy_steps"));
        c.noisy_steps = Some(300);
        c.validate().expect("step schedule");
        let mut c = Config::cpu();
        c.fast_lr = Some(0.0);
        assert!(c.validate().expect_err("fast lr").contains("fast_lr"));
        c.fast_lr = Some(1e-3);
        c.fast_adam_eps = Some(f64::NAN);
        assert!(c.validate().expect_err("fast eps").contains("fast_adam_eps"));
        c.fast_adam_eps = Some(1e-8);
        c.fast_modules.push("decoder".into());
        assert!(c.validate().expect_err("module").contains("unknown module 'decoder'"));
        c.fast_modules = vec!["dec".into(), "feat".into(), "dec".into()];
        assert!(c.validate().expect_err("twice").contains("'dec' is listed twice"));
        // Configs written before the step schedule and the second Adam group existed still
        // load, as one group.
        let old = Config {
            warmup_steps: None,
            noisy_steps: None,
            fast_lr: None,
            fast_adam_eps: None,
            fast_modules: default_fast_modules(),
            centre_weight: 0.0,
            pull_weight: 0.0,
            centroid_paste: false,
            symmetric_alpha: false,
            area_weight: 0.0,
            ..Config::cpu()
        };
        let mut v = serde_json::to_value(&old).expect("json");
        let o = v.as_object_mut().expect("object");
        o.remove("centre_weight");
        o.remove("pull_weight");
        o.remove("centroid_paste");
        o.remove("symmetric_alpha");
        o.remove("area_weight");
        o.remove("warmup_steps");
        o.remove("noisy_steps");
        o.remove("fast_lr");
        o.remove("fast_adam_eps");
        o.remove("fast_modules");
        assert_eq!(serde_json::from_value::<Config>(v.clone()).expect("old config"), old);
        // The group's first names: the glimpse autoencoder's lr and eps.
        let o = v.as_object_mut().expect("object");
        o.insert("glimpse_lr".into(), 1e-3.into());
        o.insert("glimpse_adam_eps".into(), 1e-8.into());
        let c = serde_json::from_value::<Config>(v).expect("glimpse_lr config");
        assert_eq!(
            (c.fast_lr, c.fast_adam_eps, c.is_fast("dec.fc.0.weight")),
            (Some(1e-3), Some(1e-8), true)
        );
        assert!(!c.is_fast("bg_dec.final_conv.weight") && !c.is_fast("attr.cnn.keymap.weight"));
    }
}
