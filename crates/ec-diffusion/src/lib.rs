//! Diffusion over future entity states and actions (EC-Diffuser, ec-diffuser-spec §2–§5).
//!
//! - [`schedule`]: the cosine schedule and DDPM buffers of the original code.
//! - [`diffusion`]: conditioning by inpainting, the weighted L1 loss, DDPM and DDIM sampling.
//! - [`normalizer`]: per-attribute limits normalisation to [−1, 1], saved with the policy.
//! - [`windows`]: the original's training windows (goal as the last frame, padding).
//! - [`select`]: optional top-K particle selection by transparency (fewer tokens).
//!
//! - [`train`]: Adam, gradient accumulation, EMA, checkpoints that resume exactly.
//! - [`policy`]: the MPC policy, saved with its configs and normalisers.

pub mod diffusion;
pub mod normalizer;
pub mod policy;
pub mod schedule;
pub mod select;
pub mod train;
pub mod windows;

pub use diffusion::{DenoiseNet, Diffusion, DiffusionConfig};
pub use schedule::Schedule;
