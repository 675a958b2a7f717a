//! The MPC policy (ec-diffuser-spec §4): at every environment step, sample a plan conditioned
//! on the current entities and the goal, execute its first action. One sample per
//! environment, batched over environments; evaluation uses the EMA weights.
//!
//! A policy directory holds `policy.json` (format, version, every config, the normalisers) and
//! the trainer checkpoint (`trainer.safetensors`, whose `ema.*` tensors are the weights used).

use crate::diffusion::{Diffusion, DiffusionConfig};
use crate::normalizer::LimitsNormalizer;
use crate::train::{InitFrom, TRAINER_TENSORS, TrainConfig};
use crate::windows::{WindowFields, Windows};
use candle_core::{DType, Device, Result, Tensor};
use candle_nn::VarBuilder;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// File name of the policy description.
pub const POLICY_FILE: &str = "policy.json";
const POLICY_FORMAT: &str = "ec-diffusion-policy";

/// Which sampler the policy uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Sampler {
    /// Ancestral DDPM over all T steps (the original).
    Ddpm,
    /// Deterministic DDIM over this many steps.
    Ddim(usize),
}

/// Everything needed to rebuild a policy, saved beside its weights: the format fields, the
/// sampler, and the model description ([`PolicySpecParts`], flattened into the same JSON object
/// and reachable directly through `Deref`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicySpec {
    pub format: String,
    pub version: u32,
    pub sampler: Sampler,
    #[serde(flatten)]
    pub parts: PolicySpecParts,
}

impl std::ops::Deref for PolicySpec {
    type Target = PolicySpecParts;
    fn deref(&self) -> &PolicySpecParts {
        &self.parts
    }
}

impl PolicySpec {
    pub fn new(parts: PolicySpecParts) -> Self {
        Self { format: POLICY_FORMAT.into(), version: 1, sampler: Sampler::Ddpm, parts }
    }

    /// Writes `dir/policy.json` atomically.
    pub fn save(&self, dir: &Path) -> std::io::Result<()> {
        let json = serde_json::to_vec_pretty(self).map_err(std::io::Error::other)?;
        ec_data::atomic::write_atomic(&dir.join(POLICY_FILE), &json)
    }

    /// Reads and validates `dir/policy.json`.
    pub fn load(dir: &Path) -> Result<Self> {
        let p = dir.join(POLICY_FILE);
        let err = |m: String| candle_core::Error::msg(format!("{}: {m}", p.display()));
        let bytes = std::fs::read(&p).map_err(|e| err(e.to_string()))?;
        let s: Self = serde_json::from_slice(&bytes).map_err(|e| err(e.to_string()))?;
        if s.format != POLICY_FORMAT || s.version != 1 {
            return Err(err(format!(
                "format {} v{} is not {POLICY_FORMAT} v1",
                s.format, s.version
            )));
        }
        s.net.validate().map_err(|e| err(format!("net: {e}")))?;
        s.diffusion.validate().map_err(|e| err(format!("diffusion: {e}")))?;
        if let Some(t) = &s.fields.topk {
            t.validate().map_err(|e| err(format!("fields.topk: {e}")))?;
            if t.output_dim() != s.diffusion.entity_dim {
                return Err(err(format!(
                    "fields.topk keeps {} values per observation, the diffusion models {}",
                    t.output_dim(),
                    s.diffusion.entity_dim
                )));
            }
        }
        if s.net.transition_dim() != s.diffusion.transition_dim() {
            return Err(err(format!(
                "net transition dim {} != diffusion transition dim {}",
                s.net.transition_dim(),
                s.diffusion.transition_dim()
            )));
        }
        Ok(s)
    }
}

/// The model description of a policy: its configs, normalisers and provenance.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicySpecParts {
    pub net: ec_transformer::Config,
    pub diffusion: DiffusionConfig,
    pub train: TrainConfig,
    pub fields: WindowFields,
    /// Features per entity (the entity normaliser's dimension).
    pub features: usize,
    pub entity_norm: LimitsNormalizer,
    pub action_norm: LimitsNormalizer,
    /// The dataset the policy was trained on and its environment config, for the record.
    pub dataset: String,
    pub env: serde_json::Value,
    /// The checkpoint the run's weights started from, if it was warm-started.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_from: Option<InitFrom>,
}

/// A loaded policy.
pub struct Policy {
    pub spec: PolicySpec,
    /// The trainer step of the weights (`None` for checkpoints that predate the step tensor).
    pub step: Option<usize>,
    net: ec_transformer::Denoiser,
    diffusion: Diffusion,
    dev: Device,
}

/// The EMA weights of the trainer checkpoint in `dir` by parameter name, and their step (`None`
/// for checkpoints that predate the step tensor). Errors name the file.
pub fn load_ema(dir: &Path, dev: &Device) -> Result<(HashMap<String, Tensor>, Option<usize>)> {
    let tp = dir.join(TRAINER_TENSORS);
    let all = crate::train::read_tensors(&tp, dev)?;
    let step = crate::train::step_of(&all)
        .transpose()
        .map_err(|e| candle_core::Error::msg(format!("{}: {e}", tp.display())))?;
    let ema: HashMap<String, Tensor> = all
        .into_iter()
        .filter_map(|(k, v)| k.strip_prefix("ema.").map(|n| (n.to_string(), v)))
        .collect();
    if ema.is_empty() {
        candle_core::bail!("{}: no 'ema.*' tensors", tp.display());
    }
    Ok((ema, step))
}

impl Policy {
    /// Loads `policy.json` and the EMA weights of the trainer checkpoint in `dir`.
    pub fn load(dir: &Path, dev: &Device) -> Result<Self> {
        let spec = PolicySpec::load(dir)?;
        let tp = dir.join(TRAINER_TENSORS);
        let (ema, step) = load_ema(dir, dev)?;
        let vb = VarBuilder::from_tensors(ema, DType::F32, dev);
        let mut net = ec_transformer::Denoiser::new(&spec.net, vb)
            .map_err(|e| candle_core::Error::msg(format!("{}: {e}", tp.display())))?;
        net.freeze_weights()?; // a loaded policy's weights never change
        let diffusion = Diffusion::new(spec.diffusion.clone(), dev)?;
        Ok(Self { spec, step, net, diffusion, dev: dev.clone() })
    }

    /// Entity values per observation the policy takes (before its top-K selection, if any).
    pub fn input_dim(&self) -> usize {
        self.spec.fields.topk.map_or(self.spec.diffusion.entity_dim, |t| t.input_dim())
    }

    /// Actions for a batch of environments: `states` and `goals` are raw entities
    /// `[B, P·F]` (`P·F` = [`Policy::input_dim`]); returns raw actions `[B, A]`.
    pub fn act(&self, states: &[f32], goals: &[f32], seed: u64) -> Result<Vec<f32>> {
        let plan = self.sample_raw(states, goals, seed)?;
        self.raw_first_actions(&plan)
    }

    /// [`Policy::act`] by consensus (not in the original): `k` plans per environment, each from
    /// its own noise, and the executed action is the medoid of their first actions (the one
    /// with the least summed L1 distance, in normalised units, to the others), so a single
    /// outlying sample does not steer the robot and the action follows the mode most samples
    /// agree on. `k = 1` is [`Policy::act`] exactly.
    pub fn act_medoid(
        &self,
        states: &[f32],
        goals: &[f32],
        seed: u64,
        k: usize,
    ) -> Result<Vec<f32>> {
        if k <= 1 {
            return self.act(states, goals, seed);
        }
        let e = self.input_dim();
        let b = self.check_rows(states, goals)?;
        let repeat = |x: &[f32]| -> Vec<f32> {
            x.chunks(e).flat_map(|row| std::iter::repeat_n(row, k).flatten().copied()).collect()
        };
        let plan = self.sample_raw(&repeat(states), &repeat(goals), seed)?;
        let first = self.diffusion.first_action(&plan)?.flatten_all()?.to_vec1::<f32>()?;
        let ad = self.spec.diffusion.action_dim;
        let mut out = Vec::with_capacity(b * ad);
        for env in first.chunks(k * ad) {
            let cand: Vec<&[f32]> = env.chunks(ad).collect();
            let cost = |i: usize| -> f32 {
                cand.iter()
                    .map(|c| c.iter().zip(cand[i]).map(|(x, y)| (x - y).abs()).sum::<f32>())
                    .sum()
            };
            // Each candidate's cost once; the first of equal minima wins, as with `min_by`.
            let best = (0..k).map(|i| (cost(i), i)).min_by(|x, y| x.0.total_cmp(&y.0));
            out.extend_from_slice(cand[best.map_or(0, |(_, i)| i)]);
        }
        self.spec.action_norm.unnormalize(&mut out);
        Ok(out)
    }

    /// [`Policy::act`] with the whole plan it executes the first action of: the raw actions
    /// `[B, A]` and the raw entity rows of every plan `[B, H, E]` (after any top-K selection),
    /// to show what the policy imagines.
    pub fn plan(&self, states: &[f32], goals: &[f32], seed: u64) -> Result<(Vec<f32>, Vec<f32>)> {
        let plan = self.sample_raw(states, goals, seed)?;
        let (ad, e) = (self.spec.diffusion.action_dim, self.spec.diffusion.entity_dim);
        let mut ent = plan.narrow(2, ad, e)?.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        self.spec.entity_norm.unnormalize(&mut ent);
        Ok((self.raw_first_actions(&plan)?, ent))
    }

    /// The number of environments in `states` and `goals`, checked to be whole rows.
    fn check_rows(&self, states: &[f32], goals: &[f32]) -> Result<usize> {
        let e = self.input_dim();
        if states.len() != goals.len() || states.is_empty() || !states.len().is_multiple_of(e) {
            candle_core::bail!(
                "policy act/plan: states ({}) and goals ({}) must be whole rows of {e} entity values",
                states.len(),
                goals.len()
            );
        }
        Ok(states.len() / e)
    }

    /// Normalised plans `[B, H, A + E]` for raw states and goals.
    fn sample_raw(&self, states: &[f32], goals: &[f32], seed: u64) -> Result<Tensor> {
        let b = self.check_rows(states, goals)?;
        let fields = &self.spec.fields;
        let (mut s, mut g) = (fields.select(states.to_vec()), fields.select(goals.to_vec()));
        let e = self.spec.diffusion.entity_dim;
        self.spec.entity_norm.normalize(&mut s);
        self.spec.entity_norm.normalize(&mut g);
        let s = Tensor::from_vec(s, (b, e), &self.dev)?;
        let g = Tensor::from_vec(g, (b, e), &self.dev)?;
        self.sample(&s, &g, seed)
    }

    /// Plans for normalised states and goals `[B, E]`, with the policy's sampler.
    fn sample(&self, s: &Tensor, g: &Tensor, seed: u64) -> Result<Tensor> {
        match self.spec.sampler {
            Sampler::Ddpm => self.diffusion.sample_ddpm(&self.net, s, g, seed),
            Sampler::Ddim(k) => self.diffusion.sample_ddim(&self.net, s, g, k, seed),
        }
    }

    fn raw_first_actions(&self, plan: &Tensor) -> Result<Vec<f32>> {
        let mut a = self.diffusion.first_action(plan)?.flatten_all()?.to_vec1::<f32>()?;
        self.spec.action_norm.unnormalize(&mut a);
        Ok(a)
    }

    /// How well the policy's weights fit `data`, windows normalised with the policy's own
    /// normalisers (e.g. [`Windows::load_with`] given them, on episodes it was not trained on):
    /// the mean over every window of the training loss and its first-action L1 (each window at
    /// one random diffusion step), and of the first action of a plan sampled as `act` samples
    /// it, against the demonstration's (L1 in normalised units). Deterministic for a `seed`.
    pub fn measure(&self, data: &Windows, batch: usize, seed: u64) -> Result<Measures> {
        let (h, d) = (self.spec.diffusion.horizon, self.spec.diffusion.transition_dim());
        if data.horizon != h || data.transition_dim() != d || data.is_empty() || batch == 0 {
            candle_core::bail!(
                "measure: {} windows of horizon {} and width {} (batch {batch}); the policy models horizon {h} and width {d}",
                data.len(),
                data.horizon,
                data.transition_dim()
            );
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let one = Tensor::zeros((1, h, d), DType::F32, &self.dev)?;
        let (mut loss, mut a0, mut sampled) = (0f64, 0f64, 0f64);
        let mut buf = Vec::new();
        for (k, start) in (0..data.len()).step_by(batch).enumerate() {
            let n = batch.min(data.len() - start);
            let mut x0 = Vec::with_capacity(n * h * d);
            for i in start..start + n {
                data.window(i, &mut buf);
                x0.extend_from_slice(&buf);
            }
            let x0 = Tensor::from_vec(x0, (n, h, d), &self.dev)?;
            // Drawn window by window, so the loss does not depend on the batch size.
            let mut t = Vec::with_capacity(n);
            let mut noise = Vec::with_capacity(n);
            for _ in 0..n {
                t.extend(self.diffusion.random_steps(1, &mut rng));
                noise.push(Diffusion::noise_like(&one, &mut rng)?);
            }
            let noise = Tensor::cat(&noise, 0)?;
            let l = self.diffusion.loss(&self.net, &x0, &t, &noise)?;
            loss += l.loss.to_scalar::<f32>()? as f64 * n as f64;
            a0 += l.a0_loss.to_scalar::<f32>()? as f64 * n as f64;
            let (state, goal) = self.diffusion.conditions(&x0)?;
            let plan_seed = seed ^ (k as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15);
            let plan = self.sample(&state, &goal, plan_seed)?;
            let err = (self.diffusion.first_action(&plan)? - self.diffusion.first_action(&x0)?)?;
            sampled += err.abs()?.mean_all()?.to_scalar::<f32>()? as f64 * n as f64;
        }
        let m = data.len() as f64;
        Ok(Measures {
            windows: data.len(),
            loss: loss / m,
            a0_loss: a0 / m,
            sampled_a0_l1: sampled / m,
        })
    }
}

/// What [`Policy::measure`] measures, means over windows.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Measures {
    pub windows: usize,
    /// The training loss (weighted L1 of x̂0 over every entry, at a random diffusion step).
    pub loss: f64,
    /// Its first-action part (plain L1 of the first action's x̂0).
    pub a0_loss: f64,
    /// L1 of a sampled plan's first action against the demonstration's.
    pub sampled_a0_l1: f64,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::Trainer;
    use crate::windows::{Windows, test_util::dataset};
    use candle_nn::VarMap;
    use ec_transformer::{Denoiser, seeded_var_builder};

    #[test]
    fn a_saved_policy_loads_and_acts_deterministically() {
        let tmp = tempfile::tempdir().expect("tmp");
        let ds = dataset(&tmp.path().join("ds"), &[8, 6], &[true, true]);
        let data = Windows::load(&ds, &WindowFields::ground_truth(), 5).expect("windows");
        let mut net = ec_transformer::Config::cpu(1, 1, 2, 1);
        (net.width, net.hidden, net.layers, net.heads) = (32, 32, 1, 2);
        let diffusion = DiffusionConfig::paper(5, 1, 2);
        let train = TrainConfig { batch: 4, ..TrainConfig::paper() };
        let vm = VarMap::new();
        let _net =
            Denoiser::new(&net, seeded_var_builder(&vm, 1, DType::F32, &Device::Cpu)).expect("net");
        let dir = tmp.path().join("policy");
        Trainer::new(train.clone(), &vm).expect("trainer").save(&dir).expect("save");
        let spec = PolicySpec::new(PolicySpecParts {
            net,
            diffusion,
            train,
            fields: WindowFields::ground_truth(),
            features: data.features,
            entity_norm: data.entity_norm.clone(),
            action_norm: data.action_norm.clone(),
            dataset: "test".into(),
            env: serde_json::Value::Null,
            init_from: None,
        });
        spec.save(&dir).expect("spec");
        let p = Policy::load(&dir, &Device::Cpu).expect("load");
        assert_eq!(p.spec, spec);
        let states = [1.0, -1.0, 3.0, -3.0, 12.0, -12.0];
        let goals = [100.0, -100.0, 100.0, -100.0, 100.0, -100.0];
        let a = p.act(&states, &goals, 7).expect("act");
        assert_eq!(a.len(), 3);
        // Unnormalised actions stay inside the training range [0, 7].
        assert!(a.iter().all(|v| (0.0..=7.0).contains(v)), "{a:?}");
        assert_eq!(a, p.act(&states, &goals, 7).expect("act"));
        let (pa, ent) = p.plan(&states, &goals, 7).expect("plan");
        assert_eq!((pa, ent.len()), (a.clone(), 3 * 5 * 2), "the plan of the executed action");
        assert!(p.act(&states[..5], &goals[..5], 7).is_err());
        // The medoid of k plans: k = 1 is `act`; otherwise, per environment, the one of the k
        // first actions `act` samples for its row repeated k times that is closest, summed, to
        // the others (one action value, so raw units order them as normalised ones do).
        assert_eq!(p.act_medoid(&states, &goals, 7, 1).expect("k = 1"), a);
        let k = 4;
        let rep = |x: &[f32]| -> Vec<f32> {
            x.chunks(2).flat_map(|r| std::iter::repeat_n(r, k).flatten().copied()).collect()
        };
        let cand = p.act(&rep(&states), &rep(&goals), 7).expect("candidates");
        let m = p.act_medoid(&states, &goals, 7, k).expect("medoid");
        assert_eq!(m.len(), 3);
        for (c, &got) in cand.chunks(k).zip(&m) {
            assert!(c.iter().any(|&y| y != c[0]), "the k plans differ: {c:?}");
            let cost = |x: f32| c.iter().map(|y| (x - y).abs()).sum::<f32>();
            assert!(c.contains(&got), "{got} is one of {c:?}");
            assert!(c.iter().all(|&y| cost(got) <= cost(y) + 1e-5), "{got} is the medoid of {c:?}");
        }
        assert!(p.act_medoid(&states[..5], &goals[..5], 7, 3).is_err());
        // Measured on windows: the same seed gives the same numbers, and the loss does not
        // depend on the batch the windows are grouped in.
        let m = p.measure(&data, 4, 3).expect("measure");
        assert_eq!(m.windows, data.len());
        assert_eq!(m, p.measure(&data, 4, 3).expect("again"));
        let m2 = p.measure(&data, 3, 3).expect("batch 3");
        assert!((m.loss - m2.loss).abs() < 1e-6 && (m.a0_loss - m2.a0_loss).abs() < 1e-6);
        assert_ne!(m.loss, p.measure(&data, 4, 4).expect("seed 4").loss);
        assert!(m.loss > 0.0 && m.a0_loss > 0.0 && m.sampled_a0_l1 > 0.0, "{m:?}");
        let other = Windows::load(&ds, &WindowFields::ground_truth(), 4).expect("horizon 4");
        assert!(p.measure(&other, 4, 3).is_err(), "another horizon");
        // A damaged policy.json is refused with its name.
        std::fs::write(dir.join(POLICY_FILE), b"{}").expect("write");
        let e = Policy::load(&dir, &Device::Cpu).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains(POLICY_FILE), "{e}");
    }
}
