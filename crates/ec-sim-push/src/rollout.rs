//! Rolling out policies in batches of environments: expert evaluation and dataset collection.

use crate::batch::PushBatch;
use crate::config::PushEnvConfig;
use crate::expert::{Expert, ExpertParams, ObjectOrder};
use crate::random::RandomPolicy;
use anyhow::Context;
use ec_data::dataset::{DatasetSpec, DatasetWriter, EpisodeRecord, FieldData, FieldSpec};
use ec_data::env::{BatchEnv, EnvError};
use ec_data::metrics::EpisodeMetrics;
use ec_data::scene::{Scene, SceneRenderer};
use ec_data::seeds::{SeedDomain, episode_seed};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Which policy drives the episodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyKind {
    /// The scripted expert (demonstrations).
    Expert,
    /// Uniform random actions (representation-learning images).
    Random,
}

impl PolicyKind {
    pub fn name(self) -> &'static str {
        match self {
            PolicyKind::Expert => "expert",
            PolicyKind::Random => "random",
        }
    }

    /// The seed stream of this kind of data.
    pub fn seed_domain(self) -> SeedDomain {
        match self {
            PolicyKind::Expert => SeedDomain::Demos,
            PolicyKind::Random => SeedDomain::RandomImages,
        }
    }
}

enum Policy {
    Expert(Expert),
    Random(RandomPolicy),
}

/// One recorded episode (all per-step arrays have `len` rows).
#[derive(Debug, Clone)]
pub struct Recorded {
    pub seed: u64,
    pub len: usize,
    /// `[len, 3]`
    pub actions: Vec<f32>,
    /// `[len, K, F]`: the observation before each action
    pub states: Vec<f32>,
    /// `[K, F]`
    pub goal_state: Vec<f32>,
    /// `[len, 3]`: grip-site position (metres)
    pub ee_pos: Vec<f32>,
    /// `[len, N, 7]`: object position and quaternion (x, y, z, qx, qy, qz, qw)
    pub object_poses: Vec<f32>,
    /// `[len, 7]`: arm joint angles
    pub arm_q: Vec<f32>,
    /// `[N, 7]`; hidden goal objects (PushT with fewer colours) are all zeros
    pub goal_object_poses: Vec<f32>,
    /// `[7]`
    pub goal_arm_q: Vec<f32>,
    /// `[N]` palette indices
    pub colors: Vec<f32>,
    /// `[len, V, 3, R, R]` u8 camera images of each observation (empty without a renderer)
    pub images: Vec<u8>,
    /// `[V, 3, R, R]` u8 goal images (empty without a renderer)
    pub goal_images: Vec<u8>,
    pub metrics: EpisodeMetrics,
}

fn pose7(p: &crate::env::ObjectPose) -> [f32; 7] {
    let [x, y, z] = p.pos;
    let [qx, qy, qz, qw] = p.quat;
    [x, y, z, qx, qy, qz, qw].map(|v| v as f32)
}

/// Gaussian noise on the scripted expert's *executed* actions, the clean action recorded (DART,
/// Laskey et al. 2017): the demonstrations then visit states off the expert's own path and show
/// how the expert recovers from them. `sigma` is the standard deviation added to the x and y
/// components (actions lie in [−1, 1]; the executed action is clamped there); the height
/// component is left alone. Zero (the default) is the plain expert. Ignored for the random
/// policy.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ActionNoise {
    pub sigma: f32,
}

impl ActionNoise {
    pub const NONE: ActionNoise = ActionNoise { sigma: 0.0 };

    /// Refuses a negative or non-finite σ.
    pub fn new(sigma: f32) -> Result<Self, EnvError> {
        if !(sigma.is_finite() && sigma >= 0.0) {
            return Err(EnvError::Other(format!(
                "action noise σ must be a finite number ≥ 0, got {sigma}"
            )));
        }
        Ok(Self { sigma })
    }
}

/// How the scripted expert is run for collection: the noise on its executed actions and how it
/// orders the objects. Both are ignored for the random policy.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct ExpertSetup {
    pub noise: ActionNoise,
    pub order: ObjectOrder,
}

impl ExpertSetup {
    /// The plain expert: no noise, a random object order per episode.
    pub const PLAIN: ExpertSetup =
        ExpertSetup { noise: ActionNoise::NONE, order: ObjectOrder::Random };
}

/// The noise stream of one episode: keyed by its seed, so noisy collection stays deterministic
/// and independent of batching.
fn noise_rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ 0x6461_7274_6e6f_6973) // "dartnois"
}

/// Runs `seeds.len()` episodes of `policy` in batches of `batch` environments, calling `on_episode`
/// for every finished episode in seed order. With a renderer, every observation and the goal
/// are rendered too. Deterministic: results depend only on the seeds (and `expert`).
pub fn run_episodes(
    cfg: &PushEnvConfig,
    policy: PolicyKind,
    expert: ExpertSetup,
    seeds: &[u64],
    batch: usize,
    mut renderer: Option<&mut dyn SceneRenderer>,
    mut on_episode: impl FnMut(Recorded) -> Result<(), EnvError>,
) -> Result<(), EnvError> {
    let render = |r: &mut dyn SceneRenderer, scenes: &[Scene]| {
        r.render(scenes).map_err(|e| EnvError::Other(format!("rendering failed: {e}")))
    };
    let batch = batch.clamp(1, seeds.len().max(1));
    let mut envs = PushBatch::new(cfg, batch)?;
    let [k, f] = envs.entity_shape();
    let n = cfg.num_objects;
    let t_len = cfg.episode_len;
    for chunk in seeds.chunks(batch) {
        if chunk.len() != envs.num_envs() {
            envs = PushBatch::new(cfg, chunk.len())?;
        }
        envs.reset(chunk)?;
        let mut policies: Vec<Policy> = envs
            .envs()
            .iter()
            .zip(chunk)
            .map(|(e, &s)| match policy {
                PolicyKind::Expert => Policy::Expert(Expert::new(
                    e,
                    s,
                    ExpertParams { order: expert.order, ..ExpertParams::default() },
                )),
                PolicyKind::Random => Policy::Random(RandomPolicy::new(s)),
            })
            .collect();
        let mut rngs: Vec<ChaCha8Rng> = chunk.iter().map(|&s| noise_rng(s)).collect();
        let mut recs: Vec<Recorded> = envs
            .envs()
            .iter()
            .zip(chunk)
            .map(|(e, &s)| {
                let g = e.goal();
                Recorded {
                    seed: s,
                    len: t_len,
                    actions: Vec::with_capacity(t_len * 3),
                    states: Vec::with_capacity(t_len * k * f),
                    goal_state: e.goal_entity_state(),
                    ee_pos: Vec::with_capacity(t_len * 3),
                    object_poses: Vec::with_capacity(t_len * n * 7),
                    arm_q: Vec::with_capacity(t_len * 7),
                    goal_object_poses: g
                        .objects
                        .iter()
                        .flat_map(|o| o.as_ref().map(pose7).unwrap_or([0.0; 7]))
                        .collect(),
                    goal_arm_q: g.arm_q.map(|v| v as f32).to_vec(),
                    colors: e.colors().iter().map(|&c| c as f32).collect(),
                    images: Vec::new(),
                    goal_images: Vec::new(),
                    metrics: e.metrics(),
                }
            })
            .collect();
        if let Some(r) = renderer.as_deref_mut() {
            let scenes: Vec<Scene> = envs.envs().iter().map(|e| e.goal_scene()).collect();
            let imgs = render(r, &scenes)?;
            let per = imgs.len() / scenes.len();
            for (rec, img) in recs.iter_mut().zip(imgs.chunks(per)) {
                rec.goal_images = img.to_vec();
            }
        }
        let mut actions = vec![0f32; chunk.len() * 3];
        for _ in 0..t_len {
            if let Some(r) = renderer.as_deref_mut() {
                let scenes: Vec<Scene> = envs.envs().iter().map(|e| e.scene()).collect();
                let imgs = render(r, &scenes)?;
                let per = imgs.len() / scenes.len();
                for (rec, img) in recs.iter_mut().zip(imgs.chunks(per)) {
                    rec.images.extend_from_slice(img);
                }
            }
            // Policies and recording run in parallel too: the expert's planning costs about as
            // much as a physics step.
            envs.envs()
                .par_iter()
                .zip(policies.par_iter_mut())
                .zip(recs.par_iter_mut())
                .zip(rngs.par_iter_mut())
                .zip(actions.par_chunks_mut(3))
                .for_each(|((((e, p), r), rng), out)| {
                    let a = match p {
                        Policy::Expert(x) => x.act(e),
                        Policy::Random(r) => r.act(),
                    };
                    out.copy_from_slice(&a);
                    if expert.noise.sigma > 0.0 && matches!(p, Policy::Expert(_)) {
                        for o in &mut out[..2] {
                            let z: f32 = StandardNormal.sample(rng);
                            *o = (*o + expert.noise.sigma * z).clamp(-1.0, 1.0);
                        }
                    }
                    r.actions.extend_from_slice(&a);
                    r.states.extend(e.entity_state());
                    r.ee_pos.extend(e.ee_pos().to_array().map(|v| v as f32));
                    r.object_poses.extend(e.object_poses().iter().flat_map(pose7));
                    r.arm_q.extend(e.arm_q().map(|v| v as f32));
                });
            envs.step(&actions)?;
        }
        for (r, m) in recs.iter_mut().zip(envs.metrics()) {
            r.metrics = m;
        }
        for r in recs {
            on_episode(r)?;
        }
    }
    Ok(())
}

/// The episode seeds of a dataset or evaluation run.
pub fn seeds_for(domain: SeedDomain, base: u64, episodes: usize) -> Vec<u64> {
    (0..episodes as u64).map(|i| episode_seed(domain, base, i)).collect()
}

/// Image geometry of a dataset: views and square resolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ImageSpec {
    pub views: usize,
    pub resolution: usize,
}

/// The dataset fields written for `cfg`: ground truth, plus per-view images when `images` is
/// given (particles are added later by the encoder, as a group of their own).
pub fn dataset_fields(cfg: &PushEnvConfig, images: Option<ImageSpec>) -> Vec<FieldSpec> {
    let n = cfg.num_objects;
    let kf = vec![n + 1, cfg.entity_features()];
    let mut fields = vec![
        FieldSpec::step_f32("actions", vec![3]),
        FieldSpec::step_f32("states", kf.clone()),
        FieldSpec::episode_f32("goal_state", kf),
        FieldSpec::step_f32("ee_pos", vec![3]),
        FieldSpec::step_f32("object_poses", vec![n, 7]),
        FieldSpec::step_f32("arm_q", vec![7]),
        FieldSpec::episode_f32("goal_object_poses", vec![n, 7]),
        FieldSpec::episode_f32("goal_arm_q", vec![7]),
        FieldSpec::episode_f32("colors", vec![n]),
    ];
    if let Some(ImageSpec { views, resolution: r }) = images {
        fields.push(FieldSpec::step_u8("images", vec![views, 3, r, r]));
        fields.push(FieldSpec::episode_u8("goal_images", vec![views, 3, r, r]));
    }
    fields
}

impl Recorded {
    /// The dataset record of this episode.
    pub fn into_record(self) -> EpisodeRecord {
        let f = |name: &str, v: Vec<f32>| (name.to_string(), FieldData::F32(v));
        let mut rec = EpisodeRecord {
            seed: self.seed,
            len: self.len,
            success: self.metrics.success,
            fields: vec![
                f("actions", self.actions),
                f("states", self.states),
                f("goal_state", self.goal_state),
                f("ee_pos", self.ee_pos),
                f("object_poses", self.object_poses),
                f("arm_q", self.arm_q),
                f("goal_object_poses", self.goal_object_poses),
                f("goal_arm_q", self.goal_arm_q),
                f("colors", self.colors),
            ],
        };
        if !self.images.is_empty() {
            rec.fields.push(("images".into(), FieldData::U8(self.images)));
            rec.fields.push(("goal_images".into(), FieldData::U8(self.goal_images)));
        }
        rec
    }
}

/// What a collection run produced.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CollectSummary {
    pub episodes: usize,
    pub metrics: Vec<EpisodeMetrics>,
}

/// How to treat an existing dataset at the output path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Existing {
    /// Refuse a directory that holds a dataset or the shards of an unfinished one.
    Refuse,
    /// Replace it (the shards of an unfinished collection are removed).
    Overwrite,
}

/// Collects `episodes` episodes of `policy` into a dataset at `out`; `progress` is called with
/// the number of finished episodes.
#[allow(clippy::too_many_arguments)]
pub fn collect_dataset(
    cfg: &PushEnvConfig,
    policy: PolicyKind,
    expert: ExpertSetup,
    episodes: usize,
    base_seed: u64,
    batch: usize,
    out: &Path,
    existing: Existing,
    mut renderer: Option<&mut dyn SceneRenderer>,
    mut progress: impl FnMut(usize),
) -> anyhow::Result<CollectSummary> {
    let seeds = seeds_for(policy.seed_domain(), base_seed, episodes);
    let images = renderer
        .as_deref_mut()
        .map(|r| ImageSpec { views: r.num_views(), resolution: r.resolution() as usize });
    let mut extra = match renderer.as_deref_mut() {
        Some(r) => serde_json::json!({
            "images": { "views": r.view_names(), "resolution": r.resolution(), "layout": "[T, V, 3, R, R] u8 RGB" }
        }),
        None => serde_json::Value::Null,
    };
    if expert.noise.sigma > 0.0 && policy == PolicyKind::Expert {
        extra["action_noise"] = serde_json::json!({
            "sigma": expert.noise.sigma,
            "applies_to": "executed x, y actions; the recorded actions are the expert's clean ones",
        });
    }
    if expert.order != ObjectOrder::Random && policy == PolicyKind::Expert {
        extra["expert_order"] = serde_json::to_value(expert.order)?;
    }
    let spec = DatasetSpec {
        env: serde_json::to_value(cfg)?,
        policy: policy.name().to_string(),
        seed: base_seed,
        max_len: cfg.episode_len,
        episodes_per_shard: 64,
        fields: dataset_fields(cfg, images),
        extra,
    };
    let writer = match existing {
        Existing::Refuse => DatasetWriter::create(out, spec),
        Existing::Overwrite => DatasetWriter::overwrite(out, spec),
    };
    let mut writer = writer.with_context(|| format!("creating dataset {}", out.display()))?;
    let mut metrics = Vec::with_capacity(episodes);
    let mut write_err = None;
    run_episodes(cfg, policy, expert, &seeds, batch, renderer, |rec| {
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
    Ok(CollectSummary { episodes, metrics })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Task;

    fn episodes(noise: ActionNoise, batch: usize) -> Vec<Recorded> {
        let mut cfg = PushEnvConfig::new(Task::PushCube, 2);
        cfg.episode_len = 10;
        let seeds = seeds_for(SeedDomain::Demos, 0, 3);
        let mut out = Vec::new();
        let expert = ExpertSetup { noise, ..ExpertSetup::PLAIN };
        run_episodes(&cfg, PolicyKind::Expert, expert, &seeds, batch, None, |r| {
            out.push(r);
            Ok(())
        })
        .expect("episodes");
        out
    }

    #[test]
    fn action_noise_moves_the_states_but_records_clean_actions() {
        let clean = episodes(ActionNoise::NONE, 3);
        let noisy = episodes(ActionNoise::new(0.3).expect("sigma"), 3);
        for (c, n) in clean.iter().zip(&noisy) {
            // Same initial state, so the same (clean) first action; a noisy record would differ.
            assert_eq!(c.states[..c.states.len() / 10], n.states[..n.states.len() / 10]);
            assert_eq!(c.actions[..3], n.actions[..3]);
            // The executed actions were perturbed, so the visited states are not the expert's.
            assert_ne!(c.ee_pos[3..], n.ee_pos[3..]);
            assert!(n.actions.iter().all(|a| (-1.0..=1.0).contains(a)));
        }
    }

    #[test]
    fn noisy_collection_is_deterministic_and_independent_of_batching() {
        let noise = ActionNoise::new(0.2).expect("sigma");
        let (a, b) = (episodes(noise, 3), episodes(noise, 2));
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.actions, y.actions);
            assert_eq!(x.states, y.states);
        }
    }

    #[test]
    fn action_noise_refuses_bad_sigma() {
        for s in [-0.1, f32::NAN, f32::INFINITY] {
            let e = ActionNoise::new(s).expect_err("bad sigma").to_string();
            assert!(e.contains("action noise σ must be a finite number ≥ 0"), "{e}");
        }
        assert_eq!(ActionNoise::new(0.0).expect("zero"), ActionNoise::NONE);
    }
}
