//! Sizes of the denoiser (ec-diffuser-spec §1.1, §1.5) with the paper presets and validation.
//!
//! # Entity layouts
//! The network only sees `views × entities_per_view` entities of `features` values each, laid
//! out view-major after the action. DLP particles from two cameras are
//! `views = 2, entities_per_view = 24, features = 10`; Kitchen's single camera is
//! `views = 1, entities_per_view = 40`. Ground-truth entities (e.g. object poses with a one-hot
//! id) need nothing special: they are `views = 1, entities_per_view = K, features = F`, and the
//! network is equivariant to the order of the K entities.

use serde::{Deserialize, Serialize};

/// The sizes of an [`crate::Denoiser`]. The config that trained a checkpoint should be saved
/// beside it (it is `serde`-serializable), so the checkpoint is self-describing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Token width D (`projection_dim` in the original code).
    pub width: usize,
    /// Hidden width of the input projection and output decoder MLPs (`hidden_dim`).
    pub hidden: usize,
    /// Number of AdaLN transformer blocks (`n_layer`).
    pub layers: usize,
    /// Attention heads per block (`n_head`); `width / heads` is the head dimension.
    pub heads: usize,
    /// Planning horizon H (`block_size`): the length of the timestep positional embedding.
    pub horizon: usize,
    /// Action dimension A.
    pub action_dim: usize,
    /// Number of camera views; each view has its own learned embedding.
    pub views: usize,
    /// Entities (particles) per view, M.
    pub entities_per_view: usize,
    /// Values per entity, F.
    pub features: usize,
    /// Dropout probability. Every EC-Diffuser config uses 0.0; dropout is not implemented, so
    /// [`Config::validate`] rejects any other value.
    pub dropout: f32,
    /// Standard deviation of the attention's query and key weights at initialisation in place
    /// of the original's 0.02 (every other transformer Linear keeps 0.02). `None`: the
    /// original. Not written when `None`, so older configs and their hashes are unchanged.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub qk_init_std: Option<f64>,
}

/// Why a [`Config`] cannot build a network.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("{field} must be ≥ 1, got 0")]
    Zero { field: &'static str },
    #[error("width must be divisible by heads: {width} % {heads} != 0")]
    WidthNotDivisibleByHeads { width: usize, heads: usize },
    #[error(
        "width must be even and ≥ 4 (the sinusoidal time embedding has width/2 sine and \
         width/2 cosine frequencies, at least 2 of each), got {width}"
    )]
    WidthUnfitForTimeEmbedding { width: usize },
    #[error(
        "horizon must be ≥ 2 (step 0 is conditioned on the current state and step H−1 on the \
         goal), got {horizon}"
    )]
    HorizonTooShort { horizon: usize },
    #[error(
        "dropout must be 0.0 (dropout is not implemented; every EC-Diffuser config uses 0.0), \
         got {dropout}"
    )]
    Dropout { dropout: f32 },
    #[error("qk_init_std must be a finite number > 0, got {std}")]
    QkInitStd { std: f64 },
}

impl Config {
    /// The default model of the paper (all cube tasks, PushT 1T/2T, Kitchen): D = 256,
    /// hidden 256, 6 blocks, 8 heads, H = 5. 8,089,869 parameters for
    /// `paper(3, 2, 24, 10)` (PushCube), 8,092,691 for Kitchen `paper(9, 1, 40, 10)` (one
    /// `particle_encoding`; the spec table's 8,092,947 counts a second view embedding).
    pub fn paper(
        action_dim: usize,
        views: usize,
        entities_per_view: usize,
        features: usize,
    ) -> Self {
        Self {
            width: 256,
            hidden: 256,
            layers: 6,
            heads: 8,
            horizon: 5,
            action_dim,
            views,
            entities_per_view,
            features,
            dropout: 0.0,
            qk_init_std: None,
        }
    }

    /// The large model (3-cube random-colour generalization, PushT 3T): D = 512, hidden 512,
    /// 12 blocks, 8 heads, H = 5. 60,646,925 parameters for `paper_large(3, 2, 24, 10)`.
    pub fn paper_large(
        action_dim: usize,
        views: usize,
        entities_per_view: usize,
        features: usize,
    ) -> Self {
        Self {
            width: 512,
            hidden: 512,
            layers: 12,
            ..Self::paper(action_dim, views, entities_per_view, features)
        }
    }

    /// A model sized for training on a 2-core CPU: D = 128, hidden 128, 4 blocks, 4 heads,
    /// H = 5 (1,437,069 parameters for `cpu(3, 2, 24, 10)`).
    ///
    /// Why these numbers: candle's CPU backward is dominated by elementwise work on the
    /// attention scores (heads × (N·H)², 245 tokens for PushCube) and by matmuls that scale
    /// with D². Keeping the paper's head dimension of 32 with 4 heads halves the score tensors;
    /// D = 128 cuts the matmul work 4× and 4 blocks instead of 6 cuts everything by a third,
    /// and the network keeps the same structure (AdaLN conditioning, full attention over all
    /// tokens, 4× MLP). Measured on the 2-core project machine, batch 32 of PushCube
    /// trajectories (245 tokens), forward + backward: about 5–7 s for this preset against
    /// 23–30 s for [`Config::paper`], i.e. a fifth of the cost.
    pub fn cpu(action_dim: usize, views: usize, entities_per_view: usize, features: usize) -> Self {
        Self {
            width: 128,
            hidden: 128,
            layers: 4,
            heads: 4,
            ..Self::paper(action_dim, views, entities_per_view, features)
        }
    }

    /// Checks that the sizes can build a network; the error says which field to change.
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (field, value) in [
            ("width", self.width),
            ("hidden", self.hidden),
            ("layers", self.layers),
            ("heads", self.heads),
            ("action_dim", self.action_dim),
            ("views", self.views),
            ("entities_per_view", self.entities_per_view),
            ("features", self.features),
        ] {
            if value == 0 {
                return Err(ConfigError::Zero { field });
            }
        }
        if !self.width.is_multiple_of(2) || self.width < 4 {
            return Err(ConfigError::WidthUnfitForTimeEmbedding { width: self.width });
        }
        if !self.width.is_multiple_of(self.heads) {
            return Err(ConfigError::WidthNotDivisibleByHeads {
                width: self.width,
                heads: self.heads,
            });
        }
        if self.horizon < 2 {
            return Err(ConfigError::HorizonTooShort { horizon: self.horizon });
        }
        if self.dropout != 0.0 {
            return Err(ConfigError::Dropout { dropout: self.dropout });
        }
        if let Some(std) = self.qk_init_std
            && !(std > 0.0 && std.is_finite())
        {
            return Err(ConfigError::QkInitStd { std });
        }
        Ok(())
    }

    /// Entities over all views, P = views · entities_per_view.
    pub fn entities(&self) -> usize {
        self.views * self.entities_per_view
    }

    /// Tokens per horizon step, N = 1 + P (the action token first).
    pub fn tokens_per_step(&self) -> usize {
        1 + self.entities()
    }

    /// Width of one trajectory step, `A + P·F` (483 for PushCube, 409 for Kitchen).
    pub fn transition_dim(&self) -> usize {
        self.action_dim + self.entities() * self.features
    }

    /// Head dimension, `width / heads`.
    pub fn head_dim(&self) -> usize {
        self.width / self.heads
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate_and_have_the_paper_sizes() {
        let push = Config::paper(3, 2, 24, 10);
        push.validate().expect("paper preset is valid");
        assert_eq!(push.transition_dim(), 483);
        assert_eq!(push.tokens_per_step(), 49);
        let kitchen = Config::paper(9, 1, 40, 10);
        kitchen.validate().expect("kitchen preset is valid");
        assert_eq!(kitchen.transition_dim(), 409);
        let large = Config::paper_large(3, 2, 24, 12);
        large.validate().expect("large preset is valid");
        assert_eq!((large.width, large.hidden, large.layers, large.heads), (512, 512, 12, 8));
        let cpu = Config::cpu(3, 2, 24, 10);
        cpu.validate().expect("cpu preset is valid");
        assert_eq!(cpu.head_dim(), push.head_dim());
    }

    #[test]
    fn validation_errors_name_the_field_and_the_value() {
        let ok = Config::paper(3, 2, 24, 10);
        let msg = |c: Config| c.validate().expect_err("config must be rejected").to_string();

        assert_eq!(
            msg(Config { width: 250, ..ok.clone() }),
            "width must be divisible by heads: 250 % 8 != 0"
        );
        assert!(msg(Config { horizon: 1, ..ok.clone() }).starts_with("horizon must be ≥ 2"));
        assert!(msg(Config { horizon: 1, ..ok.clone() }).ends_with("got 1"));
        assert_eq!(msg(Config { heads: 0, ..ok.clone() }), "heads must be ≥ 1, got 0");
        assert_eq!(msg(Config { views: 0, ..ok.clone() }), "views must be ≥ 1, got 0");
        assert_eq!(
            msg(Config { entities_per_view: 0, ..ok.clone() }),
            "entities_per_view must be ≥ 1, got 0"
        );
        assert!(msg(Config { width: 255, heads: 5, ..ok.clone() }).contains("got 255"));
        assert!(msg(Config { width: 2, heads: 1, ..ok.clone() }).starts_with("width must be even"));
        assert!(msg(Config { dropout: 0.1, ..ok.clone() }).contains("got 0.1"));
        for bad in [0.0, -0.02, f64::NAN] {
            let m = msg(Config { qk_init_std: Some(bad), ..ok.clone() });
            assert!(m.starts_with("qk_init_std must be a finite number > 0"), "{m}");
        }
        assert_eq!(Config { qk_init_std: Some(0.08), ..ok.clone() }.validate(), Ok(()));
        assert_eq!(
            Config { width: 250, ..ok.clone() }.validate(),
            Err(ConfigError::WidthNotDivisibleByHeads { width: 250, heads: 8 })
        );
    }

    #[test]
    fn config_round_trips_through_json() {
        let cfg = Config::paper(9, 1, 40, 10);
        let json = serde_json::to_string(&cfg).expect("serialize");
        let back: Config = serde_json::from_str(&json).expect("deserialize");
        assert_eq!(back, cfg);
        assert!(serde_json::from_str::<Config>(&json.replace("\"width\"", "\"widht\"")).is_err());
    }
}
