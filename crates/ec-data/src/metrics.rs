//! The evaluation metrics of the paper (App. B, and `check_success` of the original env wrapper).
//!
//! All metrics are taken at the **final step** of an episode and averaged over episodes.
//! - `success`: every object within its threshold of its goal (cubes: xy distance < 0.04 m;
//!   T-blocks: wrapped yaw difference < 0.3 rad).
//! - `success_frac`: the fraction of objects within threshold.
//! - `max_obj_dist` / `avg_obj_dist`: xy distance to goal in metres (cubes).
//! - `avg_ori_dist`: the yaw distance to goal in radians, taking the shorter rotation direction
//!   (max π; a random policy averages about π/2), averaged over objects (T-blocks).
//! - `tasks_completed`: the number of subtasks done (kitchen).

use serde::{Deserialize, Serialize};

/// Metrics of one finished episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    pub success: bool,
    pub success_frac: f64,
    /// metres; `None` where position is not part of the task (PushT, kitchen)
    pub max_obj_dist: Option<f64>,
    /// metres
    pub avg_obj_dist: Option<f64>,
    /// radians; T-blocks only
    pub avg_ori_dist: Option<f64>,
    /// kitchen only
    pub tasks_completed: Option<f64>,
}

/// Mean and standard deviation of a metric over episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MeanStd {
    pub mean: f64,
    pub std: f64,
}

impl MeanStd {
    /// Population mean and standard deviation; `None` for an empty slice.
    pub fn of(values: &[f64]) -> Option<Self> {
        if values.is_empty() {
            return None;
        }
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        Some(Self { mean, std: var.sqrt() })
    }
}

/// Metrics summarised over a set of episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricsSummary {
    pub episodes: usize,
    pub success: MeanStd,
    pub success_frac: MeanStd,
    pub max_obj_dist: Option<MeanStd>,
    pub avg_obj_dist: Option<MeanStd>,
    pub avg_ori_dist: Option<MeanStd>,
    pub tasks_completed: Option<MeanStd>,
}

impl MetricsSummary {
    /// Summarises episodes; returns `None` for an empty slice.
    pub fn from_episodes(eps: &[EpisodeMetrics]) -> Option<Self> {
        let col = |f: &dyn Fn(&EpisodeMetrics) -> Option<f64>| -> Option<MeanStd> {
            let v: Option<Vec<f64>> = eps.iter().map(f).collect();
            v.and_then(|v| MeanStd::of(&v))
        };
        Some(Self {
            episodes: eps.len(),
            success: col(&|m| Some(if m.success { 1.0 } else { 0.0 }))?,
            success_frac: col(&|m| Some(m.success_frac))?,
            max_obj_dist: col(&|m| m.max_obj_dist),
            avg_obj_dist: col(&|m| m.avg_obj_dist),
            avg_ori_dist: col(&|m| m.avg_ori_dist),
            tasks_completed: col(&|m| m.tasks_completed),
        })
    }

    /// A human-readable table with the metric definitions.
    pub fn to_table(&self) -> String {
        let mut s = format!("episodes: {}\n", self.episodes);
        let mut row = |name: &str, m: Option<&MeanStd>, def: &str| {
            if let Some(m) = m {
                s.push_str(&format!("{name:<16} {:>8.4} ± {:<8.4} {def}\n", m.mean, m.std));
            }
        };
        row("success", Some(&self.success), "all objects within threshold at the final step");
        row("success_frac", Some(&self.success_frac), "fraction of objects within threshold");
        row("max_obj_dist", self.max_obj_dist.as_ref(), "m, largest object-goal xy distance");
        row("avg_obj_dist", self.avg_obj_dist.as_ref(), "m, mean object-goal xy distance");
        row("avg_ori_dist", self.avg_ori_dist.as_ref(), "rad, mean |yaw - goal yaw| (shorter way)");
        row("tasks_completed", self.tasks_completed.as_ref(), "subtasks done");
        s
    }
}

/// The distance between two angles in radians, the shorter way round: in [0, π].
pub fn angle_distance(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(std::f64::consts::TAU);
    d.min(std::f64::consts::TAU - d)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn angle_distance_takes_the_shorter_way() {
        assert!((angle_distance(0.1, -0.1) - 0.2).abs() < 1e-12);
        assert!((angle_distance(PI - 0.1, -PI + 0.1) - 0.2).abs() < 1e-12);
        assert!((angle_distance(3.0 * PI, 0.0) - PI).abs() < 1e-12);
        assert!(angle_distance(1.0, 1.0 + 4.0 * PI).abs() < 1e-9);
    }

    #[test]
    fn summary_means_and_stds() {
        let m = |s: bool, d: f64| EpisodeMetrics {
            success: s,
            success_frac: if s { 1.0 } else { 0.5 },
            max_obj_dist: Some(d),
            avg_obj_dist: Some(d / 2.0),
            avg_ori_dist: None,
            tasks_completed: None,
        };
        let sum =
            MetricsSummary::from_episodes(&[m(true, 0.02), m(false, 0.06)]).expect("non-empty");
        assert_eq!(sum.success, MeanStd { mean: 0.5, std: 0.5 });
        assert!((sum.max_obj_dist.expect("present").mean - 0.04).abs() < 1e-12);
        assert!(sum.avg_ori_dist.is_none());
        assert!(MetricsSummary::from_episodes(&[]).is_none());
    }
}
