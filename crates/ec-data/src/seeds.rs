//! Episode seeds. Every episode is drawn from its own seed, derived from a base seed, the
//! episode index and a **domain** (what the episode is for), so that evaluation episodes never
//! reuse the seeds of training data, whatever base seeds the user picks.

/// What an episode is used for; each domain is a disjoint seed stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SeedDomain {
    /// Expert demonstrations (policy training data).
    Demos,
    /// Random-policy episodes (representation-learning images).
    RandomImages,
    /// Evaluation episodes.
    Eval,
}

impl SeedDomain {
    fn tag(self) -> u64 {
        match self {
            SeedDomain::Demos => 0x1000_0000_0000_0000,
            SeedDomain::RandomImages => 0x2000_0000_0000_0000,
            SeedDomain::Eval => 0x3000_0000_0000_0000,
        }
    }

    /// Which domain a seed belongs to (the top 4 bits), if any.
    pub fn of(seed: u64) -> Option<Self> {
        [SeedDomain::Demos, SeedDomain::RandomImages, SeedDomain::Eval]
            .into_iter()
            .find(|d| seed >> 60 == d.tag() >> 60)
    }
}

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The seed of episode `index` of a run with base seed `base` in `domain`. The top 4 bits hold
/// the domain, so seeds of different domains never collide.
pub fn episode_seed(domain: SeedDomain, base: u64, index: u64) -> u64 {
    let h = splitmix64(splitmix64(base) ^ index.wrapping_mul(0xd6e8_feb8_6659_fd93));
    domain.tag() | (h >> 4)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    const PINNED_DEMOS_0_0: u64 = 0x1a70_6dd2_f4d1_97e6;

    #[test]
    fn domains_are_disjoint_and_recoverable() {
        let mut all = HashSet::new();
        for d in [SeedDomain::Demos, SeedDomain::RandomImages, SeedDomain::Eval] {
            for base in 0..4 {
                for i in 0..500 {
                    let s = episode_seed(d, base, i);
                    assert_eq!(SeedDomain::of(s), Some(d));
                    assert!(all.insert(s), "duplicate seed {s:#x}");
                }
            }
        }
    }

    #[test]
    fn seeds_are_stable() {
        // Pinned: changing the derivation silently changes every dataset.
        assert_eq!(
            episode_seed(SeedDomain::Demos, 0, 0),
            PINNED_DEMOS_0_0,
            "{:#x}",
            episode_seed(SeedDomain::Demos, 0, 0)
        );
        assert_ne!(episode_seed(SeedDomain::Demos, 0, 1), episode_seed(SeedDomain::Demos, 1, 0));
    }
}
