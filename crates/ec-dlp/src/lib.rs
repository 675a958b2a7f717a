//! Deep Latent Particles (DLPv2, Daniel & Tamar 2023) in candle, as ECRL / EC-Diffuser use it
//! (spec `dlp-spec.md`): the unsupervised VAE that turns an image into particles
//! `[pos(2), scale logit(2), depth(1), features(n), transparency(1)]` and decodes them back.
//!
//! - [`sampler`]: the differentiable separable bilinear sampler (glimpses, pasting, ×2 upsampling).
//! - [`special`]: lgamma / digamma from differentiable ops, the Beta KL, Beta sampling with
//!   implicit reparameterisation gradients.
//! - [`config`]: `Config` with the `paper` and `cpu` presets.
//! - [`nn`]: ConvBlock, KeyPointCNN, MLPs with the original initialisation.
//! - [`model`]: prior, encoders, decoders, compositing; deterministic encoding.
//! - [`loss`]: the ELBO with its warm-up and noisy phases.
//! - [`data`]: images from episode datasets, split by episode.
//! - [`decode`]: particle vectors back to images (imagination strips).
//! - [`train`]: Adam, StepLR, exact-resume checkpoints, model files.

pub mod config;
pub mod data;
pub mod decode;
pub mod loss;
pub mod model;
pub mod nn;
pub mod sampler;
pub mod special;
pub mod train;

pub use config::Config;
pub use ec_kernels::seeded_var_builder;
pub use model::{Dlp, Output, Phase};
pub use nn::Kernels;
