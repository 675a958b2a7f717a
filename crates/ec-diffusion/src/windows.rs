//! Training windows of the original `GoalDataset` (ec-diffuser-spec §3.3), over any entity
//! field of an episode dataset (ground-truth `states` or DLP `particles`).
//!
//! For an episode of length L and horizon H, windows start at every `s ∈ [0, L−2]`. With
//! `e = min(s + H, L)`, a window is
//! - entities: `obs[s .. e−1]`, then the **goal** (the episode's goal if it succeeded, else its
//!   last observation, a hindsight goal), then the goal repeated up to H rows;
//! - actions: `act[s .. e−1]`, then the zero action, repeated up to H rows.
//!
//! so the trajectory is `[a_s … a_{s+3}, 0] ⊕ [x_s, x_{s+1}, x_{s+2}, x_{s+3}, g]` for H = 5, and
//! the conditions are row 0 (the current state) and row H−1 (the goal). Rows are
//! `[action (A) | entities (P·F)]`, normalised.

use crate::normalizer::{LimitsNormalizer, NormalizerError};
use ec_data::dataset::{Dataset, DatasetError};
use serde::{Deserialize, Serialize};

/// An action whose every component is at most this in magnitude counts as idle
/// ([`Windows::load_with_idle_tail`]); the experts' idle steps carry ~1e-7 residues of their
/// height hold, and 1e-3 is an eighth of a millimetre per step in the push environments.
pub const IDLE_ACTION: f32 = 1e-3;

/// Which dataset fields feed the windows.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct WindowFields {
    /// Per-step entity field, item shape `[.., F]` (e.g. `states` `[K, F]`).
    pub entities: String,
    /// Per-episode goal field with the same item shape (e.g. `goal_state`).
    pub goal: String,
    /// Per-step action field, item shape `[A]`.
    pub actions: String,
    /// Keep only the K most opaque particles of each view (pixel policies; `None`: all).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub topk: Option<crate::select::TopK>,
}

impl WindowFields {
    /// Ground-truth entities of the push environments.
    pub fn ground_truth() -> Self {
        Self {
            entities: "states".into(),
            goal: "goal_state".into(),
            actions: "actions".into(),
            topk: None,
        }
    }

    /// Rows of raw entities `[N, V·M·F]` as the model sees them: after the top-K selection
    /// (`[N, V·K·F]`), or unchanged without one.
    pub fn select(&self, rows: Vec<f32>) -> Vec<f32> {
        match &self.topk {
            Some(t) => t.apply(&rows),
            None => rows,
        }
    }
}

/// Errors building windows; they name the dataset field.
#[derive(Debug, thiserror::Error)]
pub enum WindowError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Normalizer(#[from] NormalizerError),
    #[error("{0}")]
    Invalid(String),
}

/// Options of [`Windows::load_with`]; the default is [`Windows::load`].
#[derive(Debug, Clone, Default)]
pub struct WindowOptions {
    /// See [`Windows::load_with_idle_tail`].
    pub idle_tail: Option<usize>,
    /// Only these episodes of the dataset (`None`: all of them).
    pub episodes: Option<std::ops::Range<usize>>,
    /// Normalise with these (entity, action) normalisers instead of fitting them on the data.
    pub norms: Option<(LimitsNormalizer, LimitsNormalizer)>,
}

/// All windows of a dataset, normalised, in memory (entity datasets are small: 2000 episodes
/// × 100 steps × 48 × 10 floats is 384 MB at most, ground-truth states far less).
pub struct Windows {
    pub horizon: usize,
    pub action_dim: usize,
    /// Entities × features per row (P·F).
    pub entity_dim: usize,
    /// Features per entity (the normaliser's dimension).
    pub features: usize,
    pub entity_norm: LimitsNormalizer,
    pub action_norm: LimitsNormalizer,
    /// Per episode: normalised entities `[L, P·F]`, goal `[P·F]`, actions `[L, A]`.
    episodes: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)>,
    /// (episode, start) of every window.
    index: Vec<(usize, usize)>,
}

impl Windows {
    /// Loads the fields, fits the normalisers (valid steps and goals only) and indexes windows.
    pub fn load(ds: &Dataset, fields: &WindowFields, horizon: usize) -> Result<Self, WindowError> {
        Self::load_with_idle_tail(ds, fields, horizon, None)
    }

    /// [`Windows::load`], with windows starting at most `idle_tail` steps after an episode's last
    /// non-idle action (`None`: every start). The scripted experts stop dead once the task is
    /// done, so most steps of a demonstration can be the zero action; this keeps a few of them
    /// (the policy must learn to stop); idle means every component ≤ [`IDLE_ACTION`] without letting them outweigh the pushing. The data of
    /// the idle steps still fill the windows that reach into them, and the normalisers are fit
    /// on every valid step as before.
    pub fn load_with_idle_tail(
        ds: &Dataset,
        fields: &WindowFields,
        horizon: usize,
        idle_tail: Option<usize>,
    ) -> Result<Self, WindowError> {
        Self::load_with(ds, fields, horizon, &WindowOptions { idle_tail, ..Default::default() })
    }

    /// [`Windows::load`] with [`WindowOptions`]: the idle tail, a range of episodes, and the
    /// normalisers of a trained policy instead of fitted ones (to measure it on other data).
    pub fn load_with(
        ds: &Dataset,
        fields: &WindowFields,
        horizon: usize,
        opts: &WindowOptions,
    ) -> Result<Self, WindowError> {
        let idle_tail = opts.idle_tail;
        if horizon < 2 {
            return Err(WindowError::Invalid(format!("horizon must be ≥ 2, got {horizon}")));
        }
        let spec = |name: &str| {
            ds.field_spec(name).cloned().ok_or_else(|| {
                WindowError::Invalid(format!("{}: no field '{name}'", ds.dir().display()))
            })
        };
        let ent = spec(&fields.entities)?;
        let goal = spec(&fields.goal)?;
        let act = spec(&fields.actions)?;
        if ent.shape != goal.shape || ent.shape.is_empty() || act.shape.len() != 1 {
            return Err(WindowError::Invalid(format!(
                "{}: fields '{}' {:?} and '{}' {:?} must share an item shape [.., F], and '{}' {:?} must be [A]",
                ds.dir().display(),
                fields.entities,
                ent.shape,
                fields.goal,
                goal.shape,
                fields.actions,
                act.shape
            )));
        }
        let features = *ent.shape.last().unwrap_or(&1);
        let mut entity_dim: usize = ent.shape.iter().product();
        if let Some(t) = &fields.topk {
            let shape = [t.views, t.particles, t.features];
            if ent.shape != shape {
                return Err(WindowError::Invalid(format!(
                    "{}: field '{}' is {:?}, the top-k selection expects {shape:?}",
                    ds.dir().display(),
                    fields.entities,
                    ent.shape
                )));
            }
            t.validate().map_err(WindowError::Invalid)?;
        }
        let action_dim = act.shape[0];
        let episodes = opts.episodes.clone().unwrap_or(0..ds.num_episodes());
        if episodes.start >= episodes.end || episodes.end > ds.num_episodes() {
            return Err(WindowError::Invalid(format!(
                "{}: episodes {}..{} are not a non-empty range of its {} episodes",
                ds.dir().display(),
                episodes.start,
                episodes.end,
                ds.num_episodes()
            )));
        }
        let mut raw = Vec::with_capacity(episodes.len());
        for ep in episodes {
            let len = ds.episode_len(ep);
            if len < 2 {
                continue; // no window starts in an episode of one step
            }
            let x = ds.read_episode_f32(&fields.entities, ep)?;
            let a = ds.read_episode_f32(&fields.actions, ep)?;
            // Successful episodes are conditioned on their goal, the others on where they ended.
            let g = if ds.meta().episodes[ep].success {
                ds.read_episode_f32(&fields.goal, ep)?
            } else {
                x[(len - 1) * entity_dim..].to_vec()
            };
            raw.push((fields.select(x), fields.select(g), a));
        }
        if let Some(t) = &fields.topk {
            entity_dim = t.output_dim();
        }
        if raw.is_empty() {
            return Err(WindowError::Invalid(format!(
                "{}: no episode of length ≥ 2",
                ds.dir().display()
            )));
        }
        let (entity_norm, action_norm) = match &opts.norms {
            Some((e, a)) => {
                if e.dim() != features || a.dim() != action_dim {
                    return Err(WindowError::Invalid(format!(
                        "{}: the given normalisers are for {} features per entity and {} action \
                         values, the fields have {features} and {action_dim}",
                        ds.dir().display(),
                        e.dim(),
                        a.dim()
                    )));
                }
                (e.clone(), a.clone())
            }
            None => {
                let mut pooled: Vec<f32> = Vec::new();
                for (x, g, _) in &raw {
                    pooled.extend_from_slice(x);
                    pooled.extend_from_slice(g);
                }
                let acts: Vec<f32> = raw.iter().flat_map(|(_, _, a)| a.iter().copied()).collect();
                (
                    LimitsNormalizer::fit_per_attribute(&pooled, features)?,
                    LimitsNormalizer::fit_safe(&acts, action_dim)?,
                )
            }
        };
        let mut episodes = Vec::with_capacity(raw.len());
        let mut index = Vec::new();
        for (k, (mut x, mut g, mut a)) in raw.into_iter().enumerate() {
            // Steps up to the last non-idle raw action (before normalising: 0 maps elsewhere).
            let active = (0..a.len() / action_dim)
                .rev()
                .find(|&t| {
                    a[t * action_dim..(t + 1) * action_dim].iter().any(|v| v.abs() > IDLE_ACTION)
                })
                .map_or(0, |t| t + 1);
            entity_norm.normalize(&mut x);
            entity_norm.normalize(&mut g);
            action_norm.normalize(&mut a);
            let len = x.len() / entity_dim;
            let starts = match idle_tail {
                None => len - 1,
                Some(tail) => (active + tail).clamp(1, len - 1),
            };
            index.extend((0..starts).map(|s| (k, s)));
            episodes.push((x, g, a));
        }
        Ok(Self {
            horizon,
            action_dim,
            entity_dim,
            features,
            entity_norm,
            action_norm,
            episodes,
            index,
        })
    }

    /// Number of windows.
    pub fn len(&self) -> usize {
        self.index.len()
    }

    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// Row width `A + P·F`.
    pub fn transition_dim(&self) -> usize {
        self.action_dim + self.entity_dim
    }

    /// Writes window `i` as `[H, A + P·F]` row-major into `out` (cleared first).
    pub fn window(&self, i: usize, out: &mut Vec<f32>) {
        let (ep, s) = self.index[i];
        let (x, g, a) = &self.episodes[ep];
        let (ad, ed, h) = (self.action_dim, self.entity_dim, self.horizon);
        let len = x.len() / ed;
        let e = (s + h).min(len);
        let mut zero = vec![0.0; ad];
        self.action_norm.normalize(&mut zero);
        out.clear();
        for r in 0..h {
            let t = s + r;
            if r < e - 1 - s {
                out.extend_from_slice(&a[t * ad..(t + 1) * ad]);
                out.extend_from_slice(&x[t * ed..(t + 1) * ed]);
            } else {
                out.extend_from_slice(&zero);
                out.extend_from_slice(g);
            }
        }
    }
}

#[cfg(test)]
pub(crate) mod test_util {
    use super::*;
    use ec_data::dataset::{DatasetSpec, DatasetWriter, EpisodeRecord, FieldSpec};

    /// Episode k of length `len`: entity value at step t = 10k + t (2 entities × 1 feature:
    /// [v, −v]), goal [100, −100], action [t].
    pub(crate) fn dataset(dir: &std::path::Path, lens: &[usize], success: &[bool]) -> Dataset {
        dataset_with_actions(dir, lens, success, |t| t as f32)
    }

    /// [`dataset`] with action `action(t)` at step t.
    pub(crate) fn dataset_with_actions(
        dir: &std::path::Path,
        lens: &[usize],
        success: &[bool],
        action: impl Fn(usize) -> f32,
    ) -> Dataset {
        let spec = DatasetSpec {
            env: serde_json::Value::Null,
            policy: "test".into(),
            seed: 0,
            max_len: *lens.iter().max().expect("lens"),
            episodes_per_shard: 2,
            fields: vec![
                FieldSpec::step_f32("states", vec![2, 1]),
                FieldSpec::episode_f32("goal_state", vec![2, 1]),
                FieldSpec::step_f32("actions", vec![1]),
            ],
            extra: serde_json::Value::Null,
        };
        let mut w = DatasetWriter::create(dir, spec).expect("writer");
        for (k, (&len, &ok)) in lens.iter().zip(success).enumerate() {
            let x: Vec<f32> =
                (0..len).flat_map(|t| [(10 * k + t) as f32, -((10 * k + t) as f32)]).collect();
            let a: Vec<f32> = (0..len).map(&action).collect();
            w.push(
                EpisodeRecord::new(k as u64, len, ok)
                    .with("states", x)
                    .with("goal_state", vec![100.0f32, -100.0])
                    .with("actions", a),
            )
            .expect("push");
        }
        w.finish().expect("finish");
        Dataset::open(dir).expect("open")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use super::test_util::dataset;

    #[test]
    fn windows_follow_the_original_goal_dataset() {
        let tmp = tempfile::tempdir().expect("tmp");
        let ds = dataset(tmp.path(), &[7, 3], &[true, false]);
        let w = Windows::load(&ds, &WindowFields::ground_truth(), 5).expect("windows");
        assert_eq!(w.len(), 6 + 2, "L−1 windows per episode");
        assert_eq!(w.transition_dim(), 1 + 2);
        let un = |row: &[f32]| {
            let mut a = row[..1].to_vec();
            w.action_norm.unnormalize(&mut a);
            let mut x = row[1..].to_vec();
            w.entity_norm.unnormalize(&mut x);
            (a[0], x[0])
        };
        let mut out = Vec::new();
        // Episode 0, start 1: x1..x4, then the goal; actions a1..a4, then 0.
        w.window(1, &mut out);
        let rows: Vec<(f32, f32)> = out.chunks(3).map(un).collect();
        let expect = [(1.0, 1.0), (2.0, 2.0), (3.0, 3.0), (4.0, 4.0), (0.0, 100.0)];
        for (r, e) in rows.iter().zip(expect) {
            assert!((r.0 - e.0).abs() < 1e-4 && (r.1 - e.1).abs() < 1e-3, "{rows:?}");
        }
        // Episode 0, start 5 (short): x5, then the goal padded; a5, then zeros.
        w.window(5, &mut out);
        let rows: Vec<(f32, f32)> = out.chunks(3).map(un).collect();
        assert!((rows[0].1 - 5.0).abs() < 1e-3 && (rows[0].0 - 5.0).abs() < 1e-4, "{rows:?}");
        assert!(
            rows[1..].iter().all(|r| (r.1 - 100.0).abs() < 1e-3 && r.0.abs() < 1e-4),
            "{rows:?}"
        );
        // Episode 1 failed: its goal is its last observation (hindsight), x = 12.
        w.window(6, &mut out);
        let rows: Vec<(f32, f32)> = out.chunks(3).map(un).collect();
        assert!((rows[4].1 - 12.0).abs() < 1e-3, "{rows:?}");
        // Everything is normalised to [−1, 1].
        assert!(out.iter().all(|v| (-1.0 - 1e-6..=1.0 + 1e-6).contains(v)));
    }

    #[test]
    fn the_idle_tail_limits_window_starts_after_the_last_action() {
        let tmp = tempfile::tempdir().expect("tmp");
        // Actions 1 for t < 3, then idle (a residue below IDLE_ACTION): the last active step is 2.
        let ds =
            super::test_util::dataset_with_actions(tmp.path(), &[10, 10], &[true, true], |t| {
                if t < 3 { 1.0 } else { 1e-7 }
            });
        let f = WindowFields::ground_truth();
        assert_eq!(Windows::load(&ds, &f, 5).expect("all").len(), 2 * 9);
        // Starts 0..=2 are active, plus 2 idle starts: 5 per episode.
        let w = Windows::load_with_idle_tail(&ds, &f, 5, Some(2)).expect("trimmed");
        assert_eq!(w.len(), 2 * 5);
        // The last kept window (start 4) still reaches into the idle steps' data.
        let mut out = Vec::new();
        w.window(4, &mut out);
        let mut x = out[3 * 3 + 1..3 * 3 + 3].to_vec();
        w.entity_norm.unnormalize(&mut x);
        assert!((x[0] - 7.0).abs() < 1e-3, "row 3 holds x7, got {x:?}");
        // A tail longer than the episode keeps every start; zero keeps just the active ones.
        assert_eq!(Windows::load_with_idle_tail(&ds, &f, 5, Some(50)).expect("w").len(), 18);
        assert_eq!(Windows::load_with_idle_tail(&ds, &f, 5, Some(0)).expect("w").len(), 6);
    }

    #[test]
    fn an_episode_range_with_given_normalisers_measures_other_data_on_a_policy_scale() {
        let tmp = tempfile::tempdir().expect("tmp");
        let ds = dataset(tmp.path(), &[7, 3, 9], &[true, true, true]);
        let f = WindowFields::ground_truth();
        let all = Windows::load(&ds, &f, 5).expect("all");
        // The first two episodes, normalised as the three were.
        let opts = WindowOptions {
            episodes: Some(0..2),
            norms: Some((all.entity_norm.clone(), all.action_norm.clone())),
            ..Default::default()
        };
        let part = Windows::load_with(&ds, &f, 5, &opts).expect("part");
        assert_eq!(part.len(), 6 + 2);
        assert_eq!(part.entity_norm, all.entity_norm);
        let (mut a, mut b) = (Vec::new(), Vec::new());
        for i in 0..part.len() {
            part.window(i, &mut a);
            all.window(i, &mut b);
            assert_eq!(a, b, "window {i}");
        }
        // Fitted on those two alone, the action scale differs (episode 2 reaches a = 8).
        let fitted = WindowOptions { episodes: Some(0..2), ..Default::default() };
        let own = Windows::load_with(&ds, &f, 5, &fitted).expect("own");
        assert_ne!(own.action_norm, all.action_norm);
        // Empty or out-of-range episode ranges and normalisers of another shape are refused.
        for r in [2..2, 1..4] {
            let o = WindowOptions { episodes: Some(r.clone()), ..Default::default() };
            let e = Windows::load_with(&ds, &f, 5, &o).err().map(|e| e.to_string());
            assert!(e.unwrap_or_default().contains("of its 3 episodes"), "{r:?}");
        }
        let wide = LimitsNormalizer { mins: vec![0.0; 2], maxs: vec![1.0; 2] };
        let o =
            WindowOptions { norms: Some((wide, all.action_norm.clone())), ..Default::default() };
        let e = Windows::load_with(&ds, &f, 5, &o).err().map(|e| e.to_string());
        assert!(e.unwrap_or_default().contains("2 features per entity"));
    }

    #[test]
    fn missing_fields_and_bad_horizons_are_errors() {
        let tmp = tempfile::tempdir().expect("tmp");
        let ds = dataset(tmp.path(), &[4], &[true]);
        let mut f = WindowFields::ground_truth();
        f.entities = "particles".into();
        let e = Windows::load(&ds, &f, 5).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains("no field 'particles'"), "{e}");
        assert!(Windows::load(&ds, &WindowFields::ground_truth(), 1).is_err());
    }
}
