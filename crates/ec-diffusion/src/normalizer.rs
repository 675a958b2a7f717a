//! Limits normalisation to [−1, 1] (the original's `ParticleLimitsNormalizer` and
//! `SafeLimitsNormalizer`, ec-diffuser-spec §3.4). The statistics travel with the policy.
//!
//! - Entities: one (min, max) per **attribute** (feature index), pooled over all entities,
//!   views, valid steps and episodes, plus the goal frames. A constant attribute is widened to
//!   (min − 1, max + 1).
//! - Actions: one (min, max) per action dimension; if any dimension is constant, the original
//!   widens **all** of them by 1 (a quirk kept for fidelity).
//! - `normalize(x) = 2 (x − min)/(max − min) − 1`; `unnormalize` clips to [−1, 1] first.

use serde::{Deserialize, Serialize};

/// Errors of fitting or applying a normaliser.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum NormalizerError {
    #[error(
        "cannot fit a normaliser of dimension {dim} on {len} values (not a whole number of rows, or none)"
    )]
    Shape { dim: usize, len: usize },
    #[error("non-finite value {value} at index {index} while fitting the normaliser")]
    NonFinite { index: usize, value: f32 },
}

/// Per-dimension limits; the data is rows of `mins.len()` values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LimitsNormalizer {
    pub mins: Vec<f32>,
    pub maxs: Vec<f32>,
}

fn limits(rows: &[f32], dim: usize) -> Result<(Vec<f32>, Vec<f32>), NormalizerError> {
    if dim == 0 || rows.is_empty() || !rows.len().is_multiple_of(dim) {
        return Err(NormalizerError::Shape { dim, len: rows.len() });
    }
    if let Some((index, &value)) = rows.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return Err(NormalizerError::NonFinite { index, value });
    }
    let mut mins = vec![f32::INFINITY; dim];
    let mut maxs = vec![f32::NEG_INFINITY; dim];
    for row in rows.chunks(dim) {
        for (k, &v) in row.iter().enumerate() {
            mins[k] = mins[k].min(v);
            maxs[k] = maxs[k].max(v);
        }
    }
    Ok((mins, maxs))
}

impl LimitsNormalizer {
    /// Per-attribute limits with constant attributes widened by 1 each way (entities).
    pub fn fit_per_attribute(rows: &[f32], dim: usize) -> Result<Self, NormalizerError> {
        let (mut mins, mut maxs) = limits(rows, dim)?;
        for k in 0..dim {
            if mins[k] == maxs[k] {
                mins[k] -= 1.0;
                maxs[k] += 1.0;
            }
        }
        Ok(Self { mins, maxs })
    }

    /// Per-dimension limits; if any dimension is constant, every dimension is widened by 1
    /// (the original `SafeLimitsNormalizer`, used for actions).
    pub fn fit_safe(rows: &[f32], dim: usize) -> Result<Self, NormalizerError> {
        let (mut mins, mut maxs) = limits(rows, dim)?;
        if mins.iter().zip(&maxs).any(|(a, b)| a == b) {
            mins.iter_mut().for_each(|m| *m -= 1.0);
            maxs.iter_mut().for_each(|m| *m += 1.0);
        }
        Ok(Self { mins, maxs })
    }

    pub fn dim(&self) -> usize {
        self.mins.len()
    }

    /// Normalises rows in place.
    pub fn normalize(&self, rows: &mut [f32]) {
        let d = self.dim();
        for row in rows.chunks_mut(d) {
            for (k, v) in row.iter_mut().enumerate() {
                *v = 2.0 * (*v - self.mins[k]) / (self.maxs[k] - self.mins[k]) - 1.0;
            }
        }
    }

    /// Inverts [`Self::normalize`] in place, clipping to [−1, 1] first.
    pub fn unnormalize(&self, rows: &mut [f32]) {
        let d = self.dim();
        for row in rows.chunks_mut(d) {
            for (k, v) in row.iter_mut().enumerate() {
                let x = v.clamp(-1.0, 1.0);
                *v = (x + 1.0) / 2.0 * (self.maxs[k] - self.mins[k]) + self.mins[k];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn per_attribute_limits_pool_rows_and_widen_constants() {
        // Rows of 3 attributes; the third is constant.
        let rows = [0.0, -1.0, 5.0, 2.0, 3.0, 5.0, 1.0, 1.0, 5.0];
        let n = LimitsNormalizer::fit_per_attribute(&rows, 3).expect("fit");
        assert_eq!(n.mins, vec![0.0, -1.0, 4.0]);
        assert_eq!(n.maxs, vec![2.0, 3.0, 6.0]);
        let mut x = rows;
        n.normalize(&mut x);
        assert_eq!(&x[..3], &[-1.0, -1.0, 0.0]);
        assert_eq!(&x[3..6], &[1.0, 1.0, 0.0]);
        n.unnormalize(&mut x);
        for (a, b) in x.iter().zip(rows) {
            assert!((a - b).abs() < 1e-6);
        }
    }

    #[test]
    fn safe_limits_widen_every_dimension_when_one_is_constant() {
        let rows = [0.0, 1.0, 2.0, 1.0];
        let n = LimitsNormalizer::fit_safe(&rows, 2).expect("fit");
        assert_eq!(n.mins, vec![-1.0, 0.0]);
        assert_eq!(n.maxs, vec![3.0, 2.0]);
        let m = LimitsNormalizer::fit_safe(&[0.0, 1.0, 2.0, 3.0], 2).expect("fit");
        assert_eq!((m.mins.clone(), m.maxs.clone()), (vec![0.0, 1.0], vec![2.0, 3.0]));
    }

    #[test]
    fn unnormalize_clips_out_of_range_values() {
        let n = LimitsNormalizer { mins: vec![0.0], maxs: vec![10.0] };
        let mut x = [1.5, -3.0];
        n.unnormalize(&mut x);
        assert_eq!(x, [10.0, 0.0]);
    }

    #[test]
    fn bad_input_is_an_error() {
        assert!(matches!(
            LimitsNormalizer::fit_safe(&[1.0, 2.0, 3.0], 2),
            Err(NormalizerError::Shape { .. })
        ));
        assert!(matches!(
            LimitsNormalizer::fit_per_attribute(&[1.0, f32::NAN], 2),
            Err(NormalizerError::NonFinite { index: 1, .. })
        ));
    }
}
