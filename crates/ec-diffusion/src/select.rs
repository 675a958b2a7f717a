//! Top-K particle selection: a pixel policy may keep, in every view, only the K particles with
//! the highest transparency (`obj_on`, the last of the 10 DLP values). The original feeds all
//! M = 24 (`topk=None`, dlp-spec §12); fewer tokens make a training step several times cheaper
//! on a CPU (the token count is `H · (1 + V·K)`), and the cubes are among the most opaque
//! particles. The selection is a deterministic function of one frame's particles, applied
//! alike to the training windows and to the observations and goals at evaluation.
//!
//! The other selection, [`TopK::first`], keeps each view's first K particles. The DLP lists
//! its particles by ascending variance of their prior proposals, and every particle's
//! attributes come from its own glimpse, so the first K are the particles that the same DLP
//! with M = K anchors would encode: a smaller M without training another DLP.

use serde::{Deserialize, Serialize};

/// Keep `keep` of the `particles` particles of each of `views` views, by feature `key`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct TopK {
    pub views: usize,
    pub particles: usize,
    pub features: usize,
    pub keep: usize,
    /// Index of the ranking feature (the transparency: `features − 1`); `None` keeps the
    /// first `keep` particles of each view as they come.
    #[serde(default)]
    pub key: Option<usize>,
}

impl TopK {
    /// Ranks by the last feature (the DLP transparency).
    pub fn new(
        views: usize,
        particles: usize,
        features: usize,
        keep: usize,
    ) -> Result<Self, String> {
        let t = Self { views, particles, features, keep, key: Some(features.saturating_sub(1)) };
        t.validate()?;
        Ok(t)
    }

    /// Keeps the first `keep` particles of each view, in order (for DLP particles: the
    /// `keep` anchors of lowest prior variance).
    pub fn first(
        views: usize,
        particles: usize,
        features: usize,
        keep: usize,
    ) -> Result<Self, String> {
        let t = Self { views, particles, features, keep, key: None };
        t.validate()?;
        Ok(t)
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.views == 0 || self.features == 0 {
            return Err(format!(
                "top-k: views ({}) and features ({}) must be ≥ 1",
                self.views, self.features
            ));
        }
        if self.keep == 0 || self.keep > self.particles {
            return Err(format!(
                "top-k: keep must be in 1..={} (particles per view), got {}",
                self.particles, self.keep
            ));
        }
        if let Some(key) = self.key
            && key >= self.features
        {
            return Err(format!("top-k: key feature {key} ≥ {} features", self.features));
        }
        Ok(())
    }

    /// Values per row before the selection (`V·M·F`).
    pub fn input_dim(&self) -> usize {
        self.views * self.particles * self.features
    }

    /// Values per row after it (`V·K·F`).
    pub fn output_dim(&self) -> usize {
        self.views * self.keep * self.features
    }

    /// Rows `[N, V·M·F]` → `[N, V·K·F]`: in each view, the `keep` particles with the largest key
    /// (ties and NaN by `f32::total_cmp`, then the lower index), or the first `keep` without a
    /// key, in their original order.
    ///
    /// # Panics
    /// If `rows.len()` is not a multiple of [`TopK::input_dim`].
    pub fn apply(&self, rows: &[f32]) -> Vec<f32> {
        let (m, f) = (self.particles, self.features);
        assert!(
            rows.len().is_multiple_of(self.input_dim()),
            "top-k: {} values are not whole rows of {}",
            rows.len(),
            self.input_dim()
        );
        let mut out = Vec::with_capacity(rows.len() / self.input_dim() * self.output_dim());
        let mut idx: Vec<usize> = Vec::with_capacity(m);
        for view in rows.chunks_exact(m * f) {
            idx.clear();
            idx.extend(0..m);
            if let Some(key) = self.key {
                idx.sort_by(|&a, &b| {
                    view[b * f + key].total_cmp(&view[a * f + key]).then(a.cmp(&b))
                });
            }
            idx.truncate(self.keep);
            idx.sort_unstable();
            for &i in &idx {
                out.extend_from_slice(&view[i * f..(i + 1) * f]);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_the_most_opaque_particles_of_each_view_in_their_order() {
        // 2 rows × 2 views × 4 particles × 2 features [id, key].
        let t = TopK::new(2, 4, 2, 2).expect("valid");
        let rows = [
            [0.0, 0.1, 1.0, 0.9, 2.0, 0.5, 3.0, 0.95], // view 0: keep 1, 3
            [4.0, 0.7, 5.0, 0.7, 6.0, 0.2, 7.0, 0.1],  // view 1: tie, keep 4, 5
            [8.0, 0.0, 9.0, 0.0, 10.0, 0.0, 11.0, 0.3], // all low: keep 8 (lowest index) and 11
            [12.0, f32::NAN, 13.0, 0.5, 14.0, 0.6, 15.0, 0.4],
        ]
        .concat();
        let ids: Vec<f32> = t.apply(&rows).chunks(2).map(|p| p[0]).collect();
        // NaN ranks above every number under total_cmp: kept, and that is deterministic.
        assert_eq!(ids, [1.0, 3.0, 4.0, 5.0, 8.0, 11.0, 12.0, 14.0]);
        assert_eq!(t.output_dim(), 8);
        assert_eq!(t.apply(&rows).len(), 2 * 8);
    }

    #[test]
    fn selection_commutes_with_shuffling_the_particles_of_a_view() {
        // The set of kept particles does not depend on the order they come in (distinct keys).
        let t = TopK::new(1, 5, 2, 3).expect("valid");
        let a = [0.0, 0.3, 1.0, 0.8, 2.0, 0.1, 3.0, 0.6, 4.0, 0.9];
        let b = [4.0, 0.9, 2.0, 0.1, 0.0, 0.3, 3.0, 0.6, 1.0, 0.8];
        let set = |r: &[f32]| {
            let mut v: Vec<i32> = t.apply(r).chunks(2).map(|p| p[0] as i32).collect();
            v.sort();
            v
        };
        assert_eq!(set(&a), set(&b));
        assert_eq!(set(&a), [1, 3, 4]);
    }

    #[test]
    fn first_keeps_the_leading_particles_of_each_view() {
        // 1 row × 2 views × 3 particles × 2 features [id, key]: the keys do not matter.
        let t = TopK::first(2, 3, 2, 2).expect("valid");
        let rows = [0.0, 0.1, 1.0, 0.9, 2.0, 0.95, 3.0, 0.9, 4.0, 0.1, 5.0, 0.2];
        let ids: Vec<f32> = t.apply(&rows).chunks(2).map(|p| p[0]).collect();
        assert_eq!(ids, [0.0, 1.0, 3.0, 4.0]);
        assert!(TopK::first(2, 3, 2, 4).is_err());
    }

    #[test]
    fn policies_written_before_the_first_k_selection_still_load() {
        let old = r#"{"views":2,"particles":24,"features":10,"keep":8,"key":9}"#;
        let t: TopK = serde_json::from_str(old).expect("parses");
        assert_eq!(t, TopK::new(2, 24, 10, 8).expect("valid"));
    }

    #[test]
    fn rejects_bad_sizes() {
        assert!(TopK::new(2, 24, 10, 0).is_err());
        assert!(TopK::new(2, 24, 10, 25).is_err());
        assert!(TopK::new(0, 24, 10, 4).is_err());
        assert!(TopK::new(2, 24, 10, 24).is_ok());
    }
}
