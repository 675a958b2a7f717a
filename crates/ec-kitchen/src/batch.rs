//! A batch of kitchen environments stepped in parallel with rayon (each owns its rapier world,
//! so parallel stepping is bitwise identical to sequential stepping).
//!
//! Adaptation of [`BatchEnv`] to the kitchen: `entity_shape` is `[10, 19]` (the robot and the 9
//! objects, see [`crate::env::ENTITY_FEATURES`]); `episode_len` is the 280-step cap. Kitchen
//! episodes end early once every requested task is done: [`KitchenBatch::dones`] reports it,
//! and [`BatchEnv::step`] leaves finished environments untouched (their actions are still
//! validated).

use crate::config::KitchenConfig;
use crate::env::{ACTION_DIM, ENTITY_FEATURES, KitchenEnv, NUM_ENTITIES, check_action};
use ec_data::env::{BatchEnv, EnvError};
use ec_data::metrics::EpisodeMetrics;
use rayon::prelude::*;

/// `n` kitchen environments.
pub struct KitchenBatch {
    envs: Vec<KitchenEnv>,
}

impl KitchenBatch {
    pub fn new(cfg: &KitchenConfig, n: usize) -> Result<Self, EnvError> {
        if n == 0 {
            return Err(EnvError::Config("a batch needs at least 1 environment, got 0".into()));
        }
        let envs = (0..n).map(|_| KitchenEnv::new(cfg.clone())).collect::<Result<Vec<_>, _>>()?;
        Ok(Self { envs })
    }

    pub fn envs(&self) -> &[KitchenEnv] {
        &self.envs
    }

    pub fn envs_mut(&mut self) -> &mut [KitchenEnv] {
        &mut self.envs
    }

    pub fn config(&self) -> &KitchenConfig {
        self.envs[0].config()
    }

    /// Which environments' episodes are over (all tasks done or the step cap reached).
    pub fn dones(&self) -> Vec<bool> {
        self.envs.iter().map(|e| e.is_done()).collect()
    }

    /// Resets every environment without recording goals (collection uses the episodes' own
    /// final observations).
    pub fn reset_episodes(&mut self, seeds: &[u64]) -> Result<(), EnvError> {
        self.check_seeds(seeds)?;
        self.envs.par_iter_mut().zip(seeds.par_iter()).try_for_each(|(e, &s)| e.reset_episode(s))
    }

    fn check_seeds(&self, seeds: &[u64]) -> Result<(), EnvError> {
        if seeds.len() != self.envs.len() {
            return Err(EnvError::Config(format!(
                "reset needs one seed per environment: {} environments, got {} seeds",
                self.envs.len(),
                seeds.len()
            )));
        }
        Ok(())
    }
}

impl BatchEnv for KitchenBatch {
    fn num_envs(&self) -> usize {
        self.envs.len()
    }

    fn action_dim(&self) -> usize {
        ACTION_DIM
    }

    fn entity_shape(&self) -> [usize; 2] {
        [NUM_ENTITIES, ENTITY_FEATURES]
    }

    fn episode_len(&self) -> usize {
        self.config().episode_len
    }

    /// Resets with goals: each environment runs a scripted goal demonstration
    /// ([`crate::expert::goal_demo`]), so this costs about one expert episode per environment.
    fn reset(&mut self, seeds: &[u64]) -> Result<(), EnvError> {
        self.check_seeds(seeds)?;
        self.envs.par_iter_mut().zip(seeds.par_iter()).try_for_each(|(e, &s)| e.reset(s))
    }

    fn step(&mut self, actions: &[f32]) -> Result<(), EnvError> {
        let n = self.envs.len();
        if actions.len() != n * ACTION_DIM {
            return Err(EnvError::Action(format!(
                "expected [{n} envs × {ACTION_DIM}] = {} values, got {}",
                n * ACTION_DIM,
                actions.len()
            )));
        }
        // Validate everything before stepping anything, so an error leaves the batch unchanged.
        for (i, a) in actions.chunks(ACTION_DIM).enumerate() {
            check_action(a).map_err(|e| EnvError::Action(format!("env {i}: {e}")))?;
        }
        self.envs
            .par_iter_mut()
            .zip(actions.par_chunks(ACTION_DIM))
            .try_for_each(|(e, a)| if e.is_done() { Ok(()) } else { e.step(a) })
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rollout::RandomPolicy;

    #[test]
    fn parallel_batch_equals_single_environments() {
        let cfg = KitchenConfig::default();
        let seeds = [3u64, 8, 13];
        let mut b = KitchenBatch::new(&cfg, 3).expect("batch");
        b.reset_episodes(&seeds).expect("reset");
        let mut singles: Vec<KitchenEnv> = seeds
            .iter()
            .map(|&s| {
                let mut e = KitchenEnv::new(cfg.clone()).expect("env");
                e.reset_episode(s).expect("reset");
                e
            })
            .collect();
        let mut pols: Vec<RandomPolicy> = seeds.iter().map(|&s| RandomPolicy::new(s)).collect();
        for _ in 0..8 {
            let acts: Vec<[f32; ACTION_DIM]> = pols.iter_mut().map(|p| p.act()).collect();
            b.step(&acts.concat()).expect("step");
            for (e, a) in singles.iter_mut().zip(&acts) {
                e.step(a).expect("step");
            }
        }
        let batch_states = b.entity_states();
        let single: Vec<f32> = singles.iter().flat_map(|e| e.entity_state()).collect();
        assert_eq!(batch_states, single);
        assert_eq!(b.entity_shape(), [NUM_ENTITIES, ENTITY_FEATURES]);
        assert_eq!(b.action_dim(), 9);
        assert_eq!(b.episode_len(), 280);
        // A batch rejects a bad action of any environment before stepping any.
        let mut bad = vec![0.0f32; 3 * ACTION_DIM];
        bad[2 * ACTION_DIM] = f32::NAN;
        let before = b.entity_states();
        assert!(b.step(&bad).is_err());
        assert!(b.step(&[0.0; 5]).is_err());
        assert_eq!(before, b.entity_states());
    }
}
