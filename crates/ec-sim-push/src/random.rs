//! The uniform random policy of the original data collection (`action_space.sample()`), used
//! for representation-learning images.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Uniform actions in [−1, 1]³ from a seeded stream.
pub struct RandomPolicy {
    rng: ChaCha8Rng,
}

impl RandomPolicy {
    pub fn new(seed: u64) -> Self {
        Self { rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5241_4e44_4f4d) }
    }

    pub fn act(&mut self) -> [f32; 3] {
        std::array::from_fn(|_| self.rng.random_range(-1.0f32..=1.0))
    }
}
