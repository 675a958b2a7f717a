//! Deep Latent Particles (DLPv2) in candle (skeleton).
//!
//! Planned (issue "ec-dlp", spec `dlp-spec.md`): the unsupervised VAE that turns each image
//! into particles `[pos(2), scale logit(2), depth(1), features(n), transparency(1)]` and decodes
//! particles back to images; its losses, trainer and the `encode` verb that adds a `particles`
//! group to an episode dataset. Nothing is implemented yet.
