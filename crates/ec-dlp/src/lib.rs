//! Deep Latent Particles (DLPv2, Daniel & Tamar 2023) in candle, as ECRL / EC-Diffuser use it
//! (spec `dlp-spec.md`): the unsupervised VAE that turns an image into particles
//! `[pos(2), scale logit(2), depth(1), features(n), transparency(1)]` and decodes them back.
//!
//! - [`sampler`]: the differentiable separable bilinear sampler (glimpses, pasting, ×2 upsampling).
//! - [`special`]: lgamma / digamma from differentiable ops, the Beta KL, Beta sampling with
//!   implicit reparameterisation gradients.

pub mod sampler;
pub mod special;
