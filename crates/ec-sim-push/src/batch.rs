//! A batch of environments stepped in parallel with rayon (each owns its rapier world, so
//! parallel stepping is bitwise identical to sequential stepping).

use crate::config::PushEnvConfig;
use crate::env::PushEnv;
use ec_data::env::{BatchEnv, EnvError};
use ec_data::metrics::EpisodeMetrics;
use rayon::prelude::*;

/// `n` identical PushCube / PushT environments.
pub struct PushBatch {
    envs: Vec<PushEnv>,
}

impl PushBatch {
    pub fn new(cfg: &PushEnvConfig, n: usize) -> Result<Self, EnvError> {
        if n == 0 {
            return Err(EnvError::Config("a batch needs at least 1 environment, got 0".into()));
        }
        let envs = (0..n).map(|_| PushEnv::new(cfg.clone())).collect::<Result<Vec<_>, _>>()?;
        Ok(Self { envs })
    }

    pub fn envs(&self) -> &[PushEnv] {
        &self.envs
    }

    pub fn envs_mut(&mut self) -> &mut [PushEnv] {
        &mut self.envs
    }

    pub fn config(&self) -> &PushEnvConfig {
        self.envs[0].config()
    }
}

impl BatchEnv for PushBatch {
    fn num_envs(&self) -> usize {
        self.envs.len()
    }

    fn action_dim(&self) -> usize {
        3
    }

    fn entity_shape(&self) -> [usize; 2] {
        let c = self.config();
        [c.num_objects + 1, c.entity_features()]
    }

    fn episode_len(&self) -> usize {
        self.config().episode_len
    }

    fn reset(&mut self, seeds: &[u64]) -> Result<(), EnvError> {
        if seeds.len() != self.envs.len() {
            return Err(EnvError::Config(format!(
                "reset needs one seed per environment: {} environments, got {} seeds",
                self.envs.len(),
                seeds.len()
            )));
        }
        self.envs.par_iter_mut().zip(seeds.par_iter()).try_for_each(|(e, &s)| e.reset(s))
    }

    fn step(&mut self, actions: &[f32]) -> Result<(), EnvError> {
        let n = self.envs.len();
        if actions.len() != n * 3 {
            return Err(EnvError::Action(format!(
                "expected [{n} envs × 3] = {} values, got {}",
                n * 3,
                actions.len()
            )));
        }
        // Validate everything before stepping anything, so an error leaves the batch unchanged.
        for (i, a) in actions.chunks(3).enumerate() {
            crate::env::check_action(a).map_err(|e| EnvError::Action(format!("env {i}: {e}")))?;
        }
        self.envs.par_iter_mut().zip(actions.par_chunks(3)).try_for_each(|(e, a)| e.step(a))
    }

    fn entity_states(&self) -> Vec<f32> {
        self.envs.iter().flat_map(|e| e.entity_state()).collect()
    }

    fn goal_entity_states(&self) -> Vec<f32> {
        self.envs.iter().flat_map(|e| e.goal_entity_state()).collect()
    }

    fn metrics(&self) -> Vec<EpisodeMetrics> {
        self.envs.iter().map(|e| e.metrics()).collect()
    }
}
