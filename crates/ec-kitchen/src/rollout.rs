//! Rolling out the scripted expert (or random actions) in batches of kitchen environments:
//! expert evaluation and dataset collection in the `ec-data` episode format.
//!
//! A recorded episode holds the observation **before** every action; an episode ends when all
//! its tasks are done or after 280 actions, so `len` varies. Its goal is its own final
//! observation (after the last action) and its rendering, as the original takes the last frame
//! of each demonstration as the goal.

use crate::batch::KitchenBatch;
use crate::config::KitchenConfig;
use crate::env::{ACTION_DIM, ENTITY_FEATURES, NUM_ENTITIES, OBS_DIM};
use crate::expert::{Expert, ExpertParams, TaskOutcome, TaskRecord};
use crate::tasks::{ALL_TASKS, one_hot};
use anyhow::Context;
use ec_data::dataset::{DatasetSpec, DatasetWriter, EpisodeRecord, FieldData, FieldSpec};
use ec_data::env::{BatchEnv, EnvError};
use ec_data::metrics::EpisodeMetrics;
use ec_data::scene::{Scene, SceneRenderer};
use ec_data::seeds::{SeedDomain, episode_seed};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Which policy drives the episodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyKind {
    Expert,
    Random,
}

impl PolicyKind {
    pub fn name(self) -> &'static str {
        match self {
            PolicyKind::Expert => "expert",
            PolicyKind::Random => "random",
        }
    }

    pub fn seed_domain(self) -> SeedDomain {
        match self {
            PolicyKind::Expert => SeedDomain::Demos,
            PolicyKind::Random => SeedDomain::RandomImages,
        }
    }
}

/// Uniform random actions in [−1, 1]⁹ from a seeded stream.
pub struct RandomPolicy {
    rng: ChaCha8Rng,
}

impl RandomPolicy {
    pub fn new(seed: u64) -> Self {
        Self { rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5241_4e44_4f4d) }
    }

    pub fn act(&mut self) -> [f32; ACTION_DIM] {
        std::array::from_fn(|_| self.rng.random_range(-1.0f32..=1.0))
    }
}

enum Policy {
    Expert(Box<Expert>),
    Random(Box<RandomPolicy>),
}

/// One recorded episode (per-step arrays have `len` rows).
#[derive(Debug, Clone)]
pub struct Recorded {
    pub seed: u64,
    pub len: usize,
    /// `[len, 9]`
    pub actions: Vec<f32>,
    /// `[len, 25]`: robot joint positions and object states before each action
    pub observations: Vec<f32>,
    /// `[len, 10, 19]`: the same as entity matrices
    pub states: Vec<f32>,
    /// `[len, 3]`: grip-site position
    pub ee_pos: Vec<f32>,
    /// `[len, 7]`: tasks done before each action (one-hot over `ALL_TASKS`)
    pub completed: Vec<f32>,
    /// `[7]`: the requested tasks
    pub tasks: Vec<f32>,
    /// `[25]`, `[10, 19]`: the final observation (the goal)
    pub goal_obs: Vec<f32>,
    pub goal_state: Vec<f32>,
    /// `[len, V, 3, R, R]` u8 (empty without a renderer)
    pub images: Vec<u8>,
    /// `[V, 3, R, R]` u8: the final frame
    pub goal_images: Vec<u8>,
    pub metrics: EpisodeMetrics,
    /// The expert's account of each requested task (None for random actions).
    pub expert: Option<Vec<TaskRecord>>,
}

/// Runs one episode per seed in batches of `batch`, calling `on_episode` in seed order.
/// With a renderer every observation and the final frame are rendered. Deterministic.
pub fn run_episodes(
    cfg: &KitchenConfig,
    policy: PolicyKind,
    seeds: &[u64],
    batch: usize,
    mut renderer: Option<&mut dyn SceneRenderer>,
    mut on_episode: impl FnMut(Recorded) -> Result<(), EnvError>,
) -> Result<(), EnvError> {
    let render = |r: &mut dyn SceneRenderer, scenes: &[Scene]| {
        r.render(scenes).map_err(|e| EnvError::Other(format!("rendering failed: {e}")))
    };
    let batch = batch.clamp(1, seeds.len().max(1));
    let mut envs = KitchenBatch::new(cfg, batch)?;
    let t_cap = cfg.episode_len;
    for chunk in seeds.chunks(batch) {
        if chunk.len() != envs.envs().len() {
            envs = KitchenBatch::new(cfg, chunk.len())?;
        }
        envs.reset_episodes(chunk)?;
        let mut policies: Vec<Policy> = envs
            .envs()
            .iter()
            .zip(chunk)
            .map(|(e, &s)| match policy {
                PolicyKind::Expert => {
                    Policy::Expert(Box::new(Expert::new(e, s, ExpertParams::default())))
                }
                PolicyKind::Random => Policy::Random(Box::new(RandomPolicy::new(s))),
            })
            .collect();
        let mut recs: Vec<Recorded> = envs
            .envs()
            .iter()
            .zip(chunk)
            .map(|(e, &s)| Recorded {
                seed: s,
                len: 0,
                actions: Vec::with_capacity(t_cap * ACTION_DIM),
                observations: Vec::with_capacity(t_cap * OBS_DIM),
                states: Vec::with_capacity(t_cap * NUM_ENTITIES * ENTITY_FEATURES),
                ee_pos: Vec::with_capacity(t_cap * 3),
                completed: Vec::with_capacity(t_cap * 7),
                tasks: one_hot(e.tasks()).to_vec(),
                goal_obs: Vec::new(),
                goal_state: Vec::new(),
                images: Vec::new(),
                goal_images: Vec::new(),
                metrics: e.metrics(),
                expert: None,
            })
            .collect();
        let mut actions = vec![0f32; chunk.len() * ACTION_DIM];
        while envs.dones().iter().any(|d| !d) {
            let active: Vec<usize> =
                (0..chunk.len()).filter(|&i| !envs.envs()[i].is_done()).collect();
            if let Some(r) = renderer.as_deref_mut() {
                let scenes: Vec<Scene> = active.iter().map(|&i| envs.envs()[i].scene()).collect();
                let imgs = render(r, &scenes)?;
                let per = imgs.len() / scenes.len();
                for (k, &i) in active.iter().enumerate() {
                    recs[i].images.extend_from_slice(&imgs[k * per..(k + 1) * per]);
                }
            }
            envs.envs()
                .par_iter()
                .zip(policies.par_iter_mut())
                .zip(recs.par_iter_mut())
                .zip(actions.par_chunks_mut(ACTION_DIM))
                .for_each(|(((e, p), r), out)| {
                    if e.is_done() {
                        out.fill(0.0);
                        return;
                    }
                    let a = match p {
                        Policy::Expert(x) => x.act(e),
                        Policy::Random(r) => r.act(),
                    };
                    out.copy_from_slice(&a);
                    let obs = e.obs();
                    r.actions.extend_from_slice(&a);
                    r.states.extend(crate::env::KitchenEnv::entity_state_of(&obs));
                    r.observations.extend(obs);
                    r.ee_pos.extend(e.grip_site().0.to_array().map(|v| v as f32));
                    r.completed.extend(one_hot(e.completed()));
                    r.len += 1;
                });
            envs.step(&actions)?;
        }
        // The goal: the final observation and frame.
        if let Some(r) = renderer.as_deref_mut() {
            let scenes: Vec<Scene> = envs.envs().iter().map(|e| e.scene()).collect();
            let imgs = render(r, &scenes)?;
            let per = imgs.len() / scenes.len();
            for (rec, img) in recs.iter_mut().zip(imgs.chunks(per)) {
                rec.goal_images = img.to_vec();
            }
        }
        for ((r, e), p) in recs.iter_mut().zip(envs.envs()).zip(&policies) {
            let g = e.snapshot_goal();
            r.goal_obs = g.obs;
            r.goal_state = g.entity_state;
            r.metrics = e.metrics();
            if let Policy::Expert(x) = p {
                r.expert = Some(x.report(e));
            }
        }
        for r in recs {
            on_episode(r)?;
        }
    }
    Ok(())
}

/// Why requested tasks were not done, counted over episodes.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TaskFailures {
    /// Both attempts of the skill ran to their end and the task was not done.
    pub gave_up: usize,
    /// The episode hit its cap while the expert was working on the task.
    pub timeout_in_progress: usize,
    /// The episode hit its cap before the expert got to the task.
    pub timeout_not_started: usize,
}

/// One task's results over the episodes that requested it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskBreakdown {
    /// The original's name.
    pub task: String,
    /// Episodes that requested it.
    pub requested: usize,
    /// Episodes in which it was done.
    pub completed: usize,
    /// `completed / requested` (0 when never requested).
    pub completion_rate: f64,
    /// Done by the first attempt of its skill, by the retry, or before the expert worked on it.
    pub first_attempt: usize,
    pub on_retry: usize,
    pub incidental: usize,
    /// Steps from the first start of its skill to done (over completions by its skill).
    pub steps_to_complete: Option<ec_data::metrics::MeanStd>,
    /// Episode step at which it was done.
    pub done_at: Option<ec_data::metrics::MeanStd>,
    /// Steps spent on it when it was not done (from its skill's first start until the expert
    /// moved on or the episode ended).
    pub steps_when_failed: Option<ec_data::metrics::MeanStd>,
    pub failures: TaskFailures,
}

/// The per-task breakdown of expert episodes (one row per task of [`ALL_TASKS`], in order).
/// `episode_lens[k]` is episode k's length.
pub fn task_breakdown(episodes: &[Vec<TaskRecord>], episode_lens: &[usize]) -> Vec<TaskBreakdown> {
    use ec_data::metrics::MeanStd;
    ALL_TASKS
        .iter()
        .map(|&task| {
            let mut b = TaskBreakdown {
                task: task.name().to_string(),
                requested: 0,
                completed: 0,
                completion_rate: 0.0,
                first_attempt: 0,
                on_retry: 0,
                incidental: 0,
                steps_to_complete: None,
                done_at: None,
                steps_when_failed: None,
                failures: TaskFailures::default(),
            };
            let (mut to_complete, mut done_at, mut failed) = (Vec::new(), Vec::new(), Vec::new());
            for (recs, &len) in episodes.iter().zip(episode_lens) {
                for r in recs.iter().filter(|r| r.task == task) {
                    b.requested += 1;
                    match r.outcome {
                        TaskOutcome::Completed => {
                            b.completed += 1;
                            let d = r.done_at.unwrap_or(len);
                            done_at.push(d as f64);
                            match r.started_at {
                                Some(s) if s < d => {
                                    to_complete.push((d - s) as f64);
                                    if r.attempts <= 1 {
                                        b.first_attempt += 1;
                                    } else {
                                        b.on_retry += 1;
                                    }
                                }
                                _ => b.incidental += 1,
                            }
                        }
                        TaskOutcome::GaveUp => b.failures.gave_up += 1,
                        TaskOutcome::TimeoutInProgress => b.failures.timeout_in_progress += 1,
                        TaskOutcome::TimeoutNotStarted => b.failures.timeout_not_started += 1,
                    }
                    if r.outcome != TaskOutcome::Completed
                        && let Some(s) = r.started_at
                    {
                        failed.push(r.left_at.unwrap_or(len).saturating_sub(s) as f64);
                    }
                }
            }
            if b.requested > 0 {
                b.completion_rate = b.completed as f64 / b.requested as f64;
            }
            b.steps_to_complete = MeanStd::of(&to_complete);
            b.done_at = MeanStd::of(&done_at);
            b.steps_when_failed = MeanStd::of(&failed);
            b
        })
        .collect()
}

/// The episode seeds of a dataset or evaluation run.
pub fn seeds_for(domain: SeedDomain, base: u64, episodes: usize) -> Vec<u64> {
    (0..episodes as u64).map(|i| episode_seed(domain, base, i)).collect()
}

/// The `core` fields of a kitchen dataset (plus images with a renderer of `views` views at
/// `resolution`).
pub fn dataset_fields(images: Option<(usize, usize)>) -> Vec<FieldSpec> {
    let kf = vec![NUM_ENTITIES, ENTITY_FEATURES];
    let mut fields = vec![
        FieldSpec::step_f32("actions", vec![ACTION_DIM]),
        FieldSpec::step_f32("observations", vec![OBS_DIM]),
        FieldSpec::step_f32("states", kf.clone()),
        FieldSpec::step_f32("ee_pos", vec![3]),
        FieldSpec::step_f32("completed", vec![7]),
        FieldSpec::episode_f32("tasks", vec![7]),
        FieldSpec::episode_f32("goal_obs", vec![OBS_DIM]),
        FieldSpec::episode_f32("goal_state", kf),
    ];
    if let Some((v, r)) = images {
        fields.push(FieldSpec::step_u8("images", vec![v, 3, r, r]));
        fields.push(FieldSpec::episode_u8("goal_images", vec![v, 3, r, r]));
    }
    fields
}

impl Recorded {
    /// The dataset record of this episode (`success` = every requested task done).
    pub fn into_record(self) -> EpisodeRecord {
        let f = |name: &str, v: Vec<f32>| (name.to_string(), FieldData::F32(v));
        let mut rec = EpisodeRecord {
            seed: self.seed,
            len: self.len,
            success: self.metrics.success,
            fields: vec![
                f("actions", self.actions),
                f("observations", self.observations),
                f("states", self.states),
                f("ee_pos", self.ee_pos),
                f("completed", self.completed),
                f("tasks", self.tasks),
                f("goal_obs", self.goal_obs),
                f("goal_state", self.goal_state),
            ],
        };
        if !self.images.is_empty() {
            rec.fields.push(("images".into(), FieldData::U8(self.images)));
            rec.fields.push(("goal_images".into(), FieldData::U8(self.goal_images)));
        }
        rec
    }
}

/// How to treat an existing dataset at the output path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Existing {
    Refuse,
    Overwrite,
}

/// Collects `episodes` episodes into a dataset at `out`; returns their metrics. `progress` is
/// called with the number of finished episodes.
#[allow(clippy::too_many_arguments)]
pub fn collect_dataset(
    cfg: &KitchenConfig,
    policy: PolicyKind,
    episodes: usize,
    base_seed: u64,
    batch: usize,
    out: &Path,
    existing: Existing,
    mut renderer: Option<&mut dyn SceneRenderer>,
    mut progress: impl FnMut(usize),
) -> anyhow::Result<Vec<EpisodeMetrics>> {
    let seeds = seeds_for(policy.seed_domain(), base_seed, episodes);
    let images = renderer.as_deref_mut().map(|r| (r.num_views(), r.resolution() as usize));
    let extra = match renderer.as_deref_mut() {
        Some(r) => serde_json::json!({
            "images": { "views": r.view_names(), "resolution": r.resolution(), "layout": "[T, V, 3, R, R] u8 RGB" },
            "tasks": crate::tasks::ALL_TASKS.iter().map(|t| t.name()).collect::<Vec<_>>(),
        }),
        None => serde_json::json!({
            "tasks": crate::tasks::ALL_TASKS.iter().map(|t| t.name()).collect::<Vec<_>>(),
        }),
    };
    let spec = DatasetSpec {
        env: serde_json::json!({ "task": "kitchen", "config": cfg }),
        policy: policy.name().to_string(),
        seed: base_seed,
        max_len: cfg.episode_len,
        episodes_per_shard: 64,
        fields: dataset_fields(images),
        extra,
    };
    let writer = match existing {
        Existing::Refuse => DatasetWriter::create(out, spec),
        Existing::Overwrite => DatasetWriter::overwrite(out, spec),
    };
    let mut writer = writer.with_context(|| format!("creating dataset {}", out.display()))?;
    let mut metrics = Vec::with_capacity(episodes);
    let mut write_err = None;
    run_episodes(cfg, policy, &seeds, batch, renderer, |rec| {
        metrics.push(rec.metrics);
        if let Err(e) = writer.push(rec.into_record()) {
            write_err = Some(e);
            return Err(EnvError::Other("dataset write failed".into()));
        }
        progress(metrics.len());
        Ok(())
    })
    .map_err(|e| match write_err.take() {
        Some(w) => anyhow::Error::new(w),
        None => anyhow::Error::new(e),
    })?;
    writer.finish()?;
    Ok(metrics)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tasks::Task;
    use ec_data::dataset::Dataset;

    #[test]
    fn task_breakdown_counts_outcomes() {
        let rec = |task, position, attempts, started_at, done_at, left_at, outcome| TaskRecord {
            task,
            position,
            attempts,
            started_at,
            done_at,
            left_at,
            outcome,
        };
        use TaskOutcome::*;
        let episodes = vec![
            vec![
                rec(Task::Kettle, 0, 1, Some(0), Some(40), Some(45), Completed),
                rec(Task::Microwave, 1, 2, Some(45), Some(145), Some(150), Completed),
                rec(Task::LightSwitch, 2, 2, Some(150), None, Some(230), GaveUp),
                rec(Task::TopBurner, 3, 1, Some(230), None, None, TimeoutInProgress),
            ],
            vec![
                rec(Task::Kettle, 0, 1, Some(0), Some(60), Some(65), Completed),
                rec(Task::TopBurner, 1, 0, None, Some(30), None, Completed),
                rec(Task::SlideCabinet, 2, 1, Some(65), None, None, TimeoutInProgress),
                rec(Task::Microwave, 3, 0, None, None, None, TimeoutNotStarted),
            ],
        ];
        let b = task_breakdown(&episodes, &[280, 280]);
        assert_eq!(b.len(), 7);
        let row = |t: Task| &b[t.index()];
        let k = row(Task::Kettle);
        assert_eq!((k.requested, k.completed, k.first_attempt), (2, 2, 2));
        assert_eq!(k.steps_to_complete.map(|m| m.mean), Some(50.0));
        let m = row(Task::Microwave);
        assert_eq!(
            (m.requested, m.completed, m.on_retry, m.failures.timeout_not_started),
            (2, 1, 1, 1)
        );
        assert_eq!(m.completion_rate, 0.5);
        let t = row(Task::TopBurner);
        assert_eq!((t.incidental, t.failures.timeout_in_progress), (1, 1));
        assert_eq!(t.steps_when_failed.map(|m| m.mean), Some(50.0));
        let l = row(Task::LightSwitch);
        assert_eq!((l.failures.gave_up, l.steps_when_failed.map(|m| m.mean)), (1, Some(80.0)));
        assert_eq!(row(Task::BottomBurner).requested, 0);
        assert!(row(Task::BottomBurner).steps_to_complete.is_none());
    }

    #[test]
    fn collected_dataset_reopens_with_goals_and_variable_lengths() {
        let cfg = KitchenConfig { episode_len: 6, ..Default::default() };
        let dir = tempfile::tempdir().expect("tempdir");
        let out = dir.path().join("kitchen");
        let m = collect_dataset(
            &cfg,
            PolicyKind::Random,
            3,
            0,
            2,
            &out,
            Existing::Refuse,
            None,
            |_| {},
        )
        .expect("collect");
        assert_eq!(m.len(), 3);
        let ds = Dataset::open(&out).expect("open");
        assert_eq!(ds.num_episodes(), 3);
        for ep in 0..3 {
            assert_eq!(ds.episode_len(ep), 6);
            let obs = ds.read_f32("observations", ep, 0..6).expect("obs");
            assert_eq!(obs.len(), 6 * OBS_DIM);
            let goal = ds.read_episode_f32("goal_obs", ep).expect("goal");
            assert_eq!(goal.len(), OBS_DIM);
            // The goal is the observation after the last action, not the last recorded one.
            assert_ne!(&goal[..], &obs[5 * OBS_DIM..]);
            let tasks = ds.read_episode_f32("tasks", ep).expect("tasks");
            assert_eq!(tasks.iter().sum::<f32>(), 4.0);
        }
        // Refuses to overwrite by default.
        assert!(
            collect_dataset(
                &cfg,
                PolicyKind::Random,
                1,
                0,
                1,
                &out,
                Existing::Refuse,
                None,
                |_| {}
            )
            .is_err()
        );
    }
}
