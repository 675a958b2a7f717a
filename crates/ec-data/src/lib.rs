//! Shared types of the EC-Diffuser workspace.
//!
//! Every other crate agrees on these and nothing else:
//! - [`dataset`]: the on-disk episode dataset (safetensors shards + versioned JSON), written
//!   atomically, validated on load, read as windows without loading everything into memory.
//! - [`env`]: the batched-environment trait and the ground-truth entity layout.
//! - [`metrics`]: the paper's evaluation metrics.
//! - [`scene`]: the physics-independent scene description the renderer draws.
//! - [`seeds`]: per-episode seeds in disjoint streams (demos, random images, evaluation).
//! - [`atomic`]: temp-file-and-rename writes used by every artifact.

pub mod atomic;
pub mod dataset;
pub mod env;
pub mod metrics;
pub mod scene;
pub mod seeds;
