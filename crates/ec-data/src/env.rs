//! The batched-environment interface shared by the tabletop and kitchen environments.
//!
//! Ground-truth state is an **entity matrix** per environment, `[K, F]` row-major:
//! row 0 is the end effector, rows 1.. are the objects in creation order. For the pushing
//! tasks each row is `[x, y, one_hot(K)]` (cubes) or `[x, y, yaw, one_hot(K)]` (T-blocks), as
//! in the original `_get_state_obs` (env-local metres, z dropped).

use crate::metrics::EpisodeMetrics;

/// Errors of environment construction and stepping. Messages say what was wrong and what was expected.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    #[error("invalid environment configuration: {0}")]
    Config(String),
    #[error("invalid action: {0}")]
    Action(String),
    #[error("{0}")]
    Other(String),
}

/// A batch of environments stepped in lockstep (in parallel where the implementation can).
pub trait BatchEnv: Send {
    /// Number of environments in the batch.
    fn num_envs(&self) -> usize;
    /// Action dimension of one environment.
    fn action_dim(&self) -> usize;
    /// `[K, F]`: entities per environment and features per entity of the ground-truth state.
    fn entity_shape(&self) -> [usize; 2];
    /// Episode length in steps (no early termination).
    fn episode_len(&self) -> usize;
    /// Resets environment `i` with `seeds[i]`: new goal, then new initial state.
    fn reset(&mut self, seeds: &[u64]) -> Result<(), EnvError>;
    /// Steps every environment with its action; `actions` is `[num_envs, action_dim]` row-major.
    fn step(&mut self, actions: &[f32]) -> Result<(), EnvError>;
    /// Current ground-truth entity states, `[num_envs, K, F]` row-major.
    fn entity_states(&self) -> Vec<f32>;
    /// Goal entity states, `[num_envs, K, F]` row-major.
    fn goal_entity_states(&self) -> Vec<f32>;
    /// Metrics of the current state of every environment (final-step metrics when called at the end).
    fn metrics(&self) -> Vec<EpisodeMetrics>;
}
