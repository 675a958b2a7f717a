//! The entity-centric AdaLN Transformer denoiser of EC-Diffuser (Qi et al., ICLR 2025),
//! implemented as the original code does it (ec-diffuser-spec §1, `AdaLNPINTDenoiser`).
//!
//! A noisy trajectory `[B, H, A + P·F]` becomes one action token and P entity tokens per
//! horizon step. Nothing distinguishes the entities within a view but their features, so the
//! network is permutation-equivariant within a view; a learned embedding per view tells views
//! apart. AdaLN blocks condition every token of step τ on `action_tok[τ] + t_emb`, and full
//! self-attention runs over all `(1 + P)·H` tokens. The output is the x0 estimate in the input
//! layout.
//!
//! - [`Config`]: sizes, the `paper` (8,089,869 parameters for PushCube), `paper_large`
//!   (60,646,925) and `cpu` presets, validation.
//! - [`Denoiser`]: `new(cfg, vb)` and `forward(x, t)`; parameter paths are the PyTorch
//!   `state_dict` keys.
//! - [`seeded_var_builder`]: reproducible initialisation (candle's CPU RNG cannot be seeded).
//! - [`num_parameters`].
//!
//! Ground-truth entities use the same network with `views = 1` (see [`config`]).
//!
//! Every op here is differentiable: LayerNorm and softmax are written from primitives because
//! candle's fused `layer_norm` / `softmax_last_dim` drop gradients (rust-stack-notes). On the
//! CPU in f32 the hot ops (LayerNorm + modulation, attention, bias + GELU, gated residuals) run
//! as the fused kernels of `ec-kernels` ([`Kernels::Fused`], the default); [`Kernels::Reference`]
//! keeps the composed ops, and the tests hold the two together.

pub mod config;
mod denoiser;
mod layers;
mod transformer;

pub use config::{Config, ConfigError};
pub use denoiser::{Denoiser, num_parameters, sinusoidal_embedding, view_encoding_names};
pub use ec_kernels::seeded_var_builder;
pub use layers::Kernels;
