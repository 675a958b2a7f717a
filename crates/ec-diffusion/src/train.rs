//! Training of the diffusion policy (ec-diffuser-spec §5.1): Adam (lr 8e-5, PyTorch defaults),
//! batch 32 with 2-step gradient accumulation, EMA 0.995 every 10 steps (a hard copy before step
//! 2000), checkpoints with the optimiser state, the EMA, the RNG and the step so that a killed
//! run resumes exactly, and a guard that stops on a non-finite loss.
//!
//! Parameters are handled in name order, so updates and checkpoints do not depend on hash-map
//! iteration order.

use crate::diffusion::{DenoiseNet, Diffusion};
use crate::windows::Windows;
use candle_core::{Device, Result, Tensor, Var};
use candle_nn::VarMap;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// Optimisation settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub lr: f64,
    pub batch: usize,
    /// Micro-batches per optimiser step (the loss is divided by this).
    pub accumulate: usize,
    pub ema_decay: f64,
    pub ema_every: usize,
    /// Before this step the EMA is a copy of the model.
    pub ema_start: usize,
    pub seed: u64,
    /// Windows start at most this many steps after an episode's last non-idle action
    /// ([`crate::windows::Windows::load_with_idle_tail`]); `None` keeps every start, as the
    /// original.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub idle_tail: Option<usize>,
    /// An optional cosine decay of the learning rate at the end of the run; `None` keeps it
    /// constant, as the original.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lr_decay: Option<LrDecay>,
    /// An optional larger optimiser batch late in the run: from step `start` on, `accumulate`
    /// micro-batches per step. `None` keeps the batch, as the original.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grow: Option<Grow>,
}

/// From optimiser step `start` (0-based, as [`TrainConfig::lr_at`]) on, each step accumulates
/// `accumulate` micro-batches instead of [`TrainConfig::accumulate`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Grow {
    pub start: usize,
    pub accumulate: usize,
}

/// Cosine decay of the learning rate from `lr` at step `start` to `final_lr` at step `end`
/// (constant before `start` and after `end`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LrDecay {
    pub start: usize,
    pub end: usize,
    pub final_lr: f64,
}

impl TrainConfig {
    /// The learning rate of optimiser step `step` (0-based: the step taken when
    /// [`Trainer::step`] equals `step`).
    pub fn lr_at(&self, step: usize) -> f64 {
        let Some(d) = self.lr_decay else { return self.lr };
        if step <= d.start {
            return self.lr;
        }
        if step >= d.end {
            return d.final_lr;
        }
        let x = (step - d.start) as f64 / (d.end - d.start) as f64;
        d.final_lr + (self.lr - d.final_lr) * 0.5 * (1.0 + (std::f64::consts::PI * x).cos())
    }

    /// Micro-batches of optimiser step `step` (0-based).
    pub fn accumulate_at(&self, step: usize) -> usize {
        match self.grow {
            Some(g) if step >= g.start => g.accumulate,
            _ => self.accumulate,
        }
    }

    /// Whether a run trained with `self` up to `step` can continue under `other`: every
    /// setting is the same, and the two learning-rate and batch schedules agree on every step
    /// already taken (a decay or growth added or changed later starts at or after `step`), so
    /// the resumed run is the run `other` would have made uninterrupted.
    pub fn resumable_as(&self, other: &TrainConfig, step: usize) -> bool {
        let same_but_schedules =
            TrainConfig { lr_decay: other.lr_decay, grow: other.grow, ..self.clone() } == *other;
        let decay_untouched = |d: Option<LrDecay>| d.is_none_or(|d| d.start >= step);
        let grow_untouched = |g: Option<Grow>| g.is_none_or(|g| g.start >= step);
        same_but_schedules
            && (self.lr_decay == other.lr_decay
                || (decay_untouched(self.lr_decay) && decay_untouched(other.lr_decay)))
            && (self.grow == other.grow
                || (grow_untouched(self.grow) && grow_untouched(other.grow)))
    }

    /// The original's settings.
    pub fn paper() -> Self {
        Self {
            lr: 8e-5,
            batch: 32,
            accumulate: 2,
            ema_decay: 0.995,
            ema_every: 10,
            ema_start: 2000,
            seed: 42,
            idle_tail: None,
            lr_decay: None,
            grow: None,
        }
    }
}

/// One optimiser step's log line.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepLog {
    pub step: usize,
    pub loss: f32,
    pub a0_loss: f32,
}

/// Adam as in PyTorch (betas 0.9/0.999, eps 1e-8, no weight decay), with state we can save.
struct Adam {
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    t: usize,
}

/// The trainer: owns the optimiser, the EMA copy and the data RNG.
pub struct Trainer {
    pub cfg: TrainConfig,
    names: Vec<String>,
    vars: Vec<Var>,
    ema: Vec<Tensor>,
    adam: Adam,
    rng: ChaCha8Rng,
    /// Optimiser steps taken.
    pub step: usize,
}

fn sorted_vars(varmap: &VarMap) -> (Vec<String>, Vec<Var>) {
    let data = varmap.data().lock().expect("the VarMap lock is never poisoned by this crate");
    let mut named: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named.into_iter().unzip()
}

impl Trainer {
    /// A trainer for the parameters in `varmap`.
    pub fn new(cfg: TrainConfig, varmap: &VarMap) -> Result<Self> {
        if let Some(d) = cfg.lr_decay
            && !(d.end > d.start && d.final_lr >= 0.0 && d.final_lr.is_finite())
        {
            candle_core::bail!("lr decay needs end > start and a finite final lr ≥ 0, got {d:?}");
        }
        if cfg.batch == 0
            || cfg.accumulate == 0
            || cfg.grow.is_some_and(|g| g.accumulate == 0)
            || cfg.ema_every == 0
            || cfg.lr.is_nan()
            || cfg.lr <= 0.0
        {
            candle_core::bail!(
                "train config needs batch, accumulate (also grown), ema_every ≥ 1 and lr > 0, got {cfg:?}"
            );
        }
        let (names, vars) = sorted_vars(varmap);
        let zeros = |v: &Var| v.as_tensor().zeros_like();
        let m = vars.iter().map(zeros).collect::<Result<Vec<_>>>()?;
        let v = vars.iter().map(zeros).collect::<Result<Vec<_>>>()?;
        let ema = vars.iter().map(|v| v.as_tensor().copy()).collect::<Result<Vec<_>>>()?;
        let rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        Ok(Self { cfg, names, vars, ema, adam: Adam { m, v, t: 0 }, rng, step: 0 })
    }

    /// One optimiser step on `accumulate` (from the growth's start: its `accumulate`) random
    /// micro-batches of windows.
    pub fn train_step(
        &mut self,
        diffusion: &Diffusion,
        net: &dyn DenoiseNet,
        data: &Windows,
        dev: &Device,
    ) -> Result<StepLog> {
        ec_kernels::on_pool(|| self.train_step_here(diffusion, net, data, dev))
    }

    fn train_step_here(
        &mut self,
        diffusion: &Diffusion,
        net: &dyn DenoiseNet,
        data: &Windows,
        dev: &Device,
    ) -> Result<StepLog> {
        let (h, d) = (data.horizon, data.transition_dim());
        let acc = self.cfg.accumulate_at(self.step);
        // Every micro-batch's windows, steps and noise, drawn in the order one micro-batch after
        // another would draw them, so the run's random stream does not depend on what follows.
        let mut buf = Vec::new();
        let mut draws = Vec::with_capacity(acc);
        for _ in 0..acc {
            let mut x0 = Vec::with_capacity(self.cfg.batch * h * d);
            for _ in 0..self.cfg.batch {
                let i = self.rng.random_range(0..data.len());
                data.window(i, &mut buf);
                x0.extend_from_slice(&buf);
            }
            let x0 = Tensor::from_vec(x0, (self.cfg.batch, h, d), dev)?;
            let t = diffusion.random_steps(self.cfg.batch, &mut self.rng);
            let noise = Diffusion::noise_like(&x0, &mut self.rng)?;
            draws.push((x0, t, noise));
        }
        // The micro-batches' forward and backward passes run side by side, one per pool thread:
        // at the CPU sizes one pass keeps two cores only ~1.1× as busy as one (its parallel
        // regions are short), two passes nearly 2×. Each pass computes what it computed alone,
        // and the gradients are summed in micro-batch order below, so the step is the same.
        let vars = &self.vars;
        let passes = draws
            .into_par_iter()
            .map(|(x0, t, noise)| {
                let l = diffusion.loss(net, &x0, &t, &noise)?;
                let lv = l.loss.to_scalar::<f32>()?;
                let a0 = l.a0_loss.to_scalar::<f32>()?;
                let g = (l.loss / acc as f64)?.backward()?;
                let g: Vec<Option<Tensor>> =
                    vars.iter().map(|v| g.get(v.as_tensor()).cloned()).collect();
                Ok((lv, a0, g))
            })
            .collect::<Result<Vec<_>>>()?;
        let mut grads: Vec<Option<Tensor>> = vec![None; self.vars.len()];
        let (mut loss_sum, mut a0_sum) = (0f32, 0f32);
        for (lv, a0, g) in passes {
            if !lv.is_finite() {
                candle_core::bail!(
                    "non-finite loss {lv} at step {}: stopping; the last checkpoint is intact",
                    self.step
                );
            }
            loss_sum += lv;
            a0_sum += a0;
            for (k, gk) in g.into_iter().enumerate() {
                if let Some(gk) = gk {
                    grads[k] = Some(match grads[k].take() {
                        Some(acc) => (acc + gk)?,
                        None => gk,
                    });
                }
            }
        }
        self.adam.t += 1;
        // PyTorch's Adam (betas 0.9 / 0.999, eps 1e-8, no weight decay).
        let s = ec_kernels::AdamStep {
            lr: self.cfg.lr_at(self.step),
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            t: self.adam.t,
        };
        for (k, v) in self.vars.iter().enumerate() {
            let Some(g) = grads[k].take() else { continue };
            if ec_kernels::supported(v.as_tensor()) {
                // In place, one pass each for m, v and the parameter; the same arithmetic.
                ec_kernels::adam_step(v.as_tensor(), &self.adam.m[k], &self.adam.v[k], &g, s)?;
                continue;
            }
            let (p, m, vv) = ec_kernels::adam_step_reference(
                v.as_tensor(),
                &self.adam.m[k],
                &self.adam.v[k],
                &g,
                s,
            )?;
            v.set(&p)?;
            self.adam.m[k] = m;
            self.adam.v[k] = vv;
        }
        self.step += 1;
        if self.step.is_multiple_of(self.cfg.ema_every) {
            for (e, v) in self.ema.iter_mut().zip(&self.vars) {
                *e = if self.step < self.cfg.ema_start {
                    v.as_tensor().copy()?
                } else {
                    // Detached: an op on the Var is recorded for backprop, and each EMA would
                    // then hold the graph of all earlier ones (a leak of ~3 MB per step of
                    // the cpu preset, found as an out-of-memory kill at step 20,700).
                    let (e, v) = (e.detach(), v.as_tensor().detach());
                    ((e * self.cfg.ema_decay)? + (v * (1.0 - self.cfg.ema_decay))?)?
                };
            }
        }
        let n = acc as f32;
        Ok(StepLog { step: self.step, loss: loss_sum / n, a0_loss: a0_sum / n })
    }

    /// The EMA weights by parameter name (evaluation uses these).
    pub fn ema_tensors(&self) -> HashMap<String, Tensor> {
        self.names.iter().cloned().zip(self.ema.iter().cloned()).collect()
    }

    /// Writes `dir/trainer.safetensors` (model, EMA, Adam moments) and `dir/trainer.json`
    /// (step, Adam step, RNG position, config), each atomically.
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir)?;
        let mut map: HashMap<String, Tensor> = HashMap::new();
        for (k, name) in self.names.iter().enumerate() {
            map.insert(format!("model.{name}"), self.vars[k].as_tensor().clone());
            map.insert(format!("ema.{name}"), self.ema[k].clone());
            map.insert(format!("adam_m.{name}"), self.adam.m[k].clone());
            map.insert(format!("adam_v.{name}"), self.adam.v[k].clone());
        }
        let state = TrainerState {
            format: TRAINER_FORMAT.into(),
            version: 1,
            step: self.step,
            adam_t: self.adam.t,
            rng_seed: self.rng.get_seed().iter().map(|b| format!("{b:02x}")).collect(),
            rng_stream: self.rng.get_stream(),
            rng_word_pos: self.rng.get_word_pos().to_string(),
            train: self.cfg.clone(),
        };
        let json = serde_json::to_vec_pretty(&state).map_err(candle_core::Error::wrap)?;
        // The step travels with the weights too (`ec_kernels::checkpoint::save`): an evaluation
        // that reads only the tensors knows which checkpoint it evaluated.
        let (tp, sp) = (dir.join(TRAINER_TENSORS), dir.join(TRAINER_STATE));
        ec_kernels::checkpoint::save(map, self.step, &tp, &sp, &json)
    }

    /// Whether `dir` holds a checkpoint to resume, after finishing or discarding a save that a
    /// crash cut short (`ec_kernels::checkpoint::settle`).
    pub fn saved(dir: &Path) -> Result<bool> {
        ec_kernels::checkpoint::saved(&dir.join(TRAINER_TENSORS), &dir.join(TRAINER_STATE))
    }

    /// Restores a trainer saved by [`Trainer::save`] into `varmap` (which must hold the same
    /// parameters). Errors name the file and the parameter.
    pub fn load(dir: &Path, varmap: &VarMap, dev: &Device) -> Result<Self> {
        let sp = dir.join(TRAINER_STATE);
        ec_kernels::checkpoint::settle(&dir.join(TRAINER_TENSORS), &sp)?;
        let bytes = std::fs::read(&sp)
            .map_err(|e| candle_core::Error::msg(format!("{}: {e}", sp.display())))?;
        let state: TrainerState = serde_json::from_slice(&bytes)
            .map_err(|e| candle_core::Error::msg(format!("{}: {e}", sp.display())))?;
        if state.format != TRAINER_FORMAT || state.version != 1 {
            candle_core::bail!(
                "{}: format {} v{} is not {TRAINER_FORMAT} v1",
                sp.display(),
                state.format,
                state.version
            );
        }
        let tp = dir.join(TRAINER_TENSORS);
        let tensors = read_tensors(&tp, dev)?;
        ec_kernels::checkpoint::check_not_torn(&tensors, &tp, &sp, state.step)?;
        let mut t = Self::new(state.train.clone(), varmap)?;
        for k in 0..t.names.len() {
            let name = &t.names[k];
            let model =
                tensor(&tensors, &tp, &format!("model.{name}"), Some(t.vars[k].shape()), "")?;
            t.vars[k].set(&model)?;
            t.ema[k] = tensor(&tensors, &tp, &format!("ema.{name}"), None, "")?;
            t.adam.m[k] = tensor(&tensors, &tp, &format!("adam_m.{name}"), None, "")?;
            t.adam.v[k] = tensor(&tensors, &tp, &format!("adam_v.{name}"), None, "")?;
        }
        let mut seed = [0u8; 32];
        if state.rng_seed.len() != 64 {
            candle_core::bail!("{}: rng_seed must be 64 hex digits", sp.display());
        }
        for (i, b) in seed.iter_mut().enumerate() {
            *b = u8::from_str_radix(&state.rng_seed[2 * i..2 * i + 2], 16)
                .map_err(|e| candle_core::Error::msg(format!("{}: rng_seed: {e}", sp.display())))?;
        }
        let mut rng = ChaCha8Rng::from_seed(seed);
        rng.set_stream(state.rng_stream);
        rng.set_word_pos(state.rng_word_pos.parse::<u128>().map_err(|e| {
            candle_core::Error::msg(format!("{}: rng_word_pos: {e}", sp.display()))
        })?);
        t.rng = rng;
        t.step = state.step;
        t.adam.t = state.adam_t;
        Ok(t)
    }
}

/// Where a warm-started run took its first weights from: another run's checkpoint
/// ([`Trainer::warm_start`]), recorded in the new policy.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct InitFrom {
    /// The source policy directory, as given.
    pub path: String,
    /// The source checkpoint's step.
    pub step: usize,
}

impl Trainer {
    /// A fresh trainer (step 0, fresh Adam moments, the data RNG of `cfg.seed`) whose model and
    /// EMA weights are those of the checkpoint in `dir`: fine-tuning a trained policy on other
    /// data or on another number of particles (the network has no per-particle parameters, so
    /// its weights fit any count). Every parameter of `varmap` must be in the checkpoint with
    /// the same shape, and the checkpoint must hold no other; errors name the file and the
    /// parameter.
    pub fn warm_start(
        cfg: TrainConfig,
        dir: &Path,
        varmap: &VarMap,
        dev: &Device,
    ) -> Result<(Self, InitFrom)> {
        let (tp, sp) = (dir.join(TRAINER_TENSORS), dir.join(TRAINER_STATE));
        ec_kernels::checkpoint::settle(&tp, &sp)?;
        let tensors = read_tensors(&tp, dev)?;
        let step = match ec_kernels::checkpoint::step_of(&tensors) {
            Some(Ok(s)) => s,
            Some(Err(e)) => candle_core::bail!("{}: {e}", tp.display()),
            None => candle_core::bail!(
                "{}: no step tensor, so not a trainer checkpoint of this version",
                tp.display()
            ),
        };
        let mut t = Self::new(cfg, varmap)?;
        const DIFFERS: &str = ": the source network differs from this one";
        for k in 0..t.names.len() {
            let (name, shape) = (&t.names[k], Some(t.vars[k].shape()));
            t.vars[k].set(&tensor(&tensors, &tp, &format!("model.{name}"), shape, DIFFERS)?)?;
            // As in `load`: no copy, since an EMA update makes a new tensor, never writes one.
            t.ema[k] = tensor(&tensors, &tp, &format!("ema.{name}"), shape, DIFFERS)?;
        }
        let extra = tensors
            .keys()
            .filter_map(|k| k.strip_prefix("model."))
            .find(|n| t.names.binary_search_by(|m| m.as_str().cmp(n)).is_err());
        if let Some(n) = extra {
            candle_core::bail!("{}: parameter '{n}' is not in this network{DIFFERS}", tp.display());
        }
        Ok((t, InitFrom { path: dir.display().to_string(), step }))
    }
}

/// Every tensor of the checkpoint file `tp`; errors name the file.
pub(crate) fn read_tensors(tp: &Path, dev: &Device) -> Result<HashMap<String, Tensor>> {
    candle_core::safetensors::load(tp, dev)
        .map_err(|e| candle_core::Error::msg(format!("{}: {e}", tp.display())))
}

/// Tensor `key` of `tensors` (read from `tp`), of `shape` if one is given; errors name the file
/// and the tensor, followed by `why`.
fn tensor(
    tensors: &HashMap<String, Tensor>,
    tp: &Path,
    key: &str,
    shape: Option<&candle_core::Shape>,
    why: &str,
) -> Result<Tensor> {
    let t = tensors.get(key).ok_or_else(|| {
        candle_core::Error::msg(format!("{}: missing tensor '{key}'{why}", tp.display()))
    })?;
    if let Some(shape) = shape
        && t.shape() != shape
    {
        candle_core::bail!(
            "{}: '{key}' has shape {:?}, the model {shape:?}{why}",
            tp.display(),
            t.shape()
        );
    }
    Ok(t.clone())
}

pub use ec_kernels::checkpoint::step_of;

/// File names of a trainer checkpoint.
pub const TRAINER_TENSORS: &str = "trainer.safetensors";
pub use ec_kernels::checkpoint::STEP_TENSOR;
pub const TRAINER_STATE: &str = "trainer.json";
const TRAINER_FORMAT: &str = "ec-diffusion-trainer";

#[derive(Debug, Serialize, Deserialize)]
struct TrainerState {
    format: String,
    version: u32,
    step: usize,
    adam_t: usize,
    rng_seed: String,
    rng_stream: u64,
    rng_word_pos: String,
    train: TrainConfig,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diffusion::DiffusionConfig;
    use crate::windows::{WindowFields, test_util::dataset};
    use candle_core::DType;
    use ec_transformer::{Config, Denoiser, seeded_var_builder};

    struct Setup {
        _tmp: tempfile::TempDir,
        data: Windows,
        diffusion: Diffusion,
        net_cfg: Config,
    }

    fn setup() -> Setup {
        let tmp = tempfile::tempdir().expect("tmp");
        let ds = dataset(tmp.path(), &[8, 6, 7], &[true, true, false]);
        let data = Windows::load(&ds, &WindowFields::ground_truth(), 5).expect("windows");
        let diffusion = Diffusion::new(DiffusionConfig::paper(5, 1, 2), &Device::Cpu).expect("d");
        let mut net_cfg = Config::cpu(1, 1, 2, 1);
        net_cfg.width = 32;
        net_cfg.hidden = 32;
        net_cfg.layers = 2;
        net_cfg.heads = 2;
        Setup { _tmp: tmp, data, diffusion, net_cfg }
    }

    impl Setup {
        /// The losses of `n` more training steps of `t` on `net`.
        fn losses(&self, t: &mut Trainer, net: &dyn DenoiseNet, n: usize) -> Vec<f32> {
            (0..n)
                .map(|_| {
                    t.train_step(&self.diffusion, net, &self.data, &Device::Cpu).expect("step").loss
                })
                .collect()
        }

        /// The losses of `n` steps of a fresh trainer of `cfg` (model seed 3).
        fn fresh_run(&self, cfg: TrainConfig, n: usize) -> Vec<f32> {
            let (vm, net) = model(&self.net_cfg, 3);
            let mut t = Trainer::new(cfg, &vm).expect("trainer");
            self.losses(&mut t, &net, n)
        }

        /// The losses of `before` steps of `small_cfg()`, a checkpoint restored into a model
        /// of another seed, then `after` steps under `then` (checked to be resumable).
        fn resumed_as(&self, before: usize, then: TrainConfig, after: usize) -> Vec<f32> {
            let tmp = tempfile::tempdir().expect("tmp");
            let (vm1, net1) = model(&self.net_cfg, 3);
            let mut t1 = Trainer::new(small_cfg(), &vm1).expect("trainer");
            let mut losses = self.losses(&mut t1, &net1, before);
            t1.save(tmp.path()).expect("save");
            let (vm2, net2) = model(&self.net_cfg, 99);
            let mut t2 = Trainer::load(tmp.path(), &vm2, &Device::Cpu).expect("load");
            assert!(t2.cfg.resumable_as(&then, t2.step));
            t2.cfg = then;
            losses.extend(self.losses(&mut t2, &net2, after));
            losses
        }
    }

    fn model(cfg: &Config, seed: u64) -> (VarMap, Denoiser) {
        let vm = VarMap::new();
        let net = Denoiser::new(cfg, seeded_var_builder(&vm, seed, DType::F32, &Device::Cpu))
            .expect("net");
        (vm, net)
    }

    fn small_cfg() -> TrainConfig {
        TrainConfig {
            lr: 1e-3,
            batch: 8,
            accumulate: 2,
            ema_decay: 0.9,
            ema_every: 2,
            ema_start: 4,
            seed: 5,
            idle_tail: None,
            lr_decay: None,
            grow: None,
        }
    }

    #[test]
    fn loss_goes_down_on_a_tiny_dataset() {
        let s = setup();
        let (vm, net) = model(&s.net_cfg, 1);
        let mut t = Trainer::new(small_cfg(), &vm).expect("trainer");
        let first: f32 = s.losses(&mut t, &net, 5).iter().sum::<f32>() / 5.0;
        for _ in 0..300 {
            t.train_step(&s.diffusion, &net, &s.data, &Device::Cpu).expect("step");
        }
        let last: f32 = s.losses(&mut t, &net, 5).iter().sum::<f32>() / 5.0;
        assert!(last < first * 0.8, "loss {first} -> {last}");
    }

    #[test]
    fn fused_kernels_train_like_the_reference_ops() {
        // Issue "Fast CPU training": a seeded tiny run gives the same losses with the fused
        // kernels as with the composed candle ops (to float tolerance: sums run in another
        // order).
        let s = setup();
        let run = |kernels: ec_transformer::Kernels| -> Vec<f32> {
            let vm = VarMap::new();
            let vb = seeded_var_builder(&vm, 5, DType::F32, &Device::Cpu);
            let net = Denoiser::with_kernels(&s.net_cfg, kernels, vb).expect("net");
            let mut t = Trainer::new(small_cfg(), &vm).expect("trainer");
            s.losses(&mut t, &net, 12)
        };
        let fused = run(ec_transformer::Kernels::Fused);
        let reference = run(ec_transformer::Kernels::Reference);
        let mut worst = 0f32;
        for (step, (a, b)) in fused.iter().zip(&reference).enumerate() {
            assert!((a - b).abs() <= 1e-4 * b.abs().max(1.0), "step {step}: {a} vs {b}");
            worst = worst.max((a - b).abs() / b.abs().max(1.0));
        }
        assert_ne!(fused[0], fused[11], "the run trains");
        println!("fused {fused:?}\nreference {reference:?}\nworst relative difference {worst:e}");
    }

    #[test]
    fn the_ema_holds_no_graph_of_earlier_updates() {
        // small_cfg: EMA every 2 steps, averaging from step 4; 10 steps make 3 averaged updates.
        let s = setup();
        let (vm, net) = model(&s.net_cfg, 3);
        let mut t = Trainer::new(small_cfg(), &vm).expect("trainer");
        for _ in 0..10 {
            t.train_step(&s.diffusion, &net, &s.data, &Device::Cpu).expect("step");
        }
        for (name, e) in t.ema_tensors() {
            assert!(!e.track_op(), "EMA of {name} records ops (it would keep every earlier EMA)");
        }
    }

    #[test]
    fn a_resumed_run_continues_exactly() {
        let s = setup();
        let dev = Device::Cpu;
        // Uninterrupted: 8 steps.
        let (vm, net) = model(&s.net_cfg, 3);
        let mut t = Trainer::new(small_cfg(), &vm).expect("trainer");
        let full = s.losses(&mut t, &net, 8);
        // Interrupted after 5 steps, restored into a freshly initialised model (other seed).
        let tmp = tempfile::tempdir().expect("tmp");
        let (vm1, net1) = model(&s.net_cfg, 3);
        let mut t1 = Trainer::new(small_cfg(), &vm1).expect("trainer");
        let mut resumed = s.losses(&mut t1, &net1, 5);
        t1.save(tmp.path()).expect("save");
        drop((t1, net1, vm1));
        let (vm2, net2) = model(&s.net_cfg, 99);
        let mut t2 = Trainer::load(tmp.path(), &vm2, &dev).expect("load");
        assert_eq!(t2.step, 5);
        resumed.extend(s.losses(&mut t2, &net2, 3));
        assert_eq!(full, resumed);
        let a = t.ema_tensors();
        let b = t2.ema_tensors();
        for (k, v) in &a {
            let d = (v - &b[k])
                .expect("d")
                .abs()
                .expect("a")
                .max_all()
                .expect("m")
                .to_scalar::<f32>()
                .expect("s");
            assert_eq!(d, 0.0, "EMA {k} differs");
        }
    }

    #[test]
    fn the_cosine_decay_runs_from_lr_to_the_final_lr() {
        let d = LrDecay { start: 100, end: 200, final_lr: 1e-4 };
        let c = TrainConfig { lr: 1e-3, lr_decay: Some(d), ..small_cfg() };
        assert_eq!(c.lr_at(0), 1e-3);
        assert_eq!(c.lr_at(100), 1e-3);
        assert!((c.lr_at(150) - 5.5e-4).abs() < 1e-12, "midpoint {}", c.lr_at(150));
        assert!(c.lr_at(120) > c.lr_at(121), "decreasing");
        assert_eq!(c.lr_at(200), 1e-4);
        assert_eq!(c.lr_at(10_000), 1e-4);
        assert_eq!(small_cfg().lr_at(10_000), small_cfg().lr, "no decay: constant");
        let bad = TrainConfig { lr_decay: Some(LrDecay { start: 5, end: 5, final_lr: 0.0 }), ..c };
        let err = Trainer::new(bad, &VarMap::new()).err().expect("an empty decay is refused");
        assert!(err.to_string().contains("end > start"), "{err}");
    }

    #[test]
    fn a_decay_may_be_added_on_resume_only_where_no_step_was_taken() {
        let plain = small_cfg();
        let at = |start| TrainConfig {
            lr_decay: Some(LrDecay { start, end: start + 10, final_lr: 0.0 }),
            ..small_cfg()
        };
        assert!(plain.resumable_as(&plain, 50));
        assert!(plain.resumable_as(&at(50), 50), "a decay from the resume step");
        assert!(!plain.resumable_as(&at(40), 50), "a decay that rewrites taken steps");
        assert!(at(60).resumable_as(&at(70), 50), "a future decay moved later");
        assert!(!at(40).resumable_as(&at(60), 50), "a decay already under way");
        assert!(at(40).resumable_as(&at(40), 50));
        let other_lr = TrainConfig { lr: 2e-3, ..at(50) };
        assert!(!plain.resumable_as(&other_lr, 50), "another base lr");
    }

    #[test]
    fn a_decay_added_on_resume_trains_as_if_it_had_been_set_from_the_start() {
        let s = setup();
        let decayed = TrainConfig {
            lr_decay: Some(LrDecay { start: 4, end: 8, final_lr: 1e-5 }),
            ..small_cfg()
        };
        let full = s.fresh_run(decayed.clone(), 10);
        assert_ne!(full, s.fresh_run(small_cfg(), 10), "the decay changes the run");
        // Four constant-lr steps, then resumed with the decay.
        assert_eq!(full, s.resumed_as(4, decayed, 6));
    }

    #[test]
    fn a_growth_may_be_added_on_resume_only_where_no_step_was_taken() {
        let plain = small_cfg();
        let at = |start| TrainConfig { grow: Some(Grow { start, accumulate: 4 }), ..small_cfg() };
        assert_eq!((at(5).accumulate_at(4), at(5).accumulate_at(5)), (2, 4));
        assert!(plain.resumable_as(&at(50), 50), "a growth from the resume step");
        assert!(!plain.resumable_as(&at(40), 50), "a growth that rewrites taken steps");
        assert!(at(60).resumable_as(&at(70), 50), "a future growth moved later");
        assert!(!at(40).resumable_as(&plain, 50), "a growth already under way");
        let other_batch = TrainConfig { batch: 16, ..at(50) };
        assert!(!plain.resumable_as(&other_batch, 50), "another micro-batch");
        let empty = TrainConfig { grow: Some(Grow { start: 3, accumulate: 0 }), ..small_cfg() };
        let err = Trainer::new(empty, &VarMap::new()).err().expect("no micro-batch refused");
        assert!(err.to_string().contains("also grown"), "{err}");
    }

    #[test]
    fn a_growth_added_on_resume_trains_as_if_it_had_been_set_from_the_start() {
        let s = setup();
        let grown = TrainConfig { grow: Some(Grow { start: 4, accumulate: 3 }), ..small_cfg() };
        let full = s.fresh_run(grown.clone(), 8);
        let plain = s.fresh_run(small_cfg(), 8);
        assert_eq!(full[..4], plain[..4], "the same run before the growth");
        assert_ne!(full[4..], plain[4..], "the growth changes the run");
        // Four plain steps, then resumed with the growth.
        assert_eq!(full, s.resumed_as(4, grown, 4));
    }

    #[test]
    fn a_warm_start_takes_the_weights_on_another_particle_count_and_nothing_else() {
        let s = setup();
        let dev = Device::Cpu;
        let (vm, net) = model(&s.net_cfg, 3);
        let mut t = Trainer::new(small_cfg(), &vm).expect("trainer");
        s.losses(&mut t, &net, 6);
        let dir = tempfile::tempdir().expect("tmp");
        t.save(dir.path()).expect("save");
        // More entities per view: the same parameters (none is per particle).
        let wider = Config { entities_per_view: 5, ..s.net_cfg.clone() };
        let (vm2, _net2) = model(&wider, 99);
        let cfg = TrainConfig { seed: 8, ..small_cfg() };
        let (w, from) = Trainer::warm_start(cfg.clone(), dir.path(), &vm2, &dev).expect("warm");
        assert_eq!((w.step, w.adam.t, from.step), (0, 0, 6));
        assert_eq!(from.path, dir.path().display().to_string());
        let flat = |t: &Tensor| t.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("f32");
        for (k, name) in w.names.iter().enumerate() {
            assert_eq!(flat(w.vars[k].as_tensor()), flat(t.vars[k].as_tensor()), "model {name}");
            assert_eq!(flat(&w.ema[k]), flat(&t.ema[k]), "ema {name}");
            assert!(flat(&w.adam.m[k]).iter().all(|&x| x == 0.0), "fresh Adam moments");
        }
        assert_ne!(flat(&w.ema[0]), flat(w.vars[0].as_tensor()), "the EMA is the source's own");
        let fresh = Trainer::new(cfg, &vm2).expect("fresh");
        assert_eq!(w.rng.get_word_pos(), fresh.rng.get_word_pos(), "the new run's data RNG");
        // Another network is refused, naming the file and the parameter.
        let narrow = Config { width: 16, hidden: 16, ..s.net_cfg.clone() };
        let (vm3, _) = model(&narrow, 1);
        let e = Trainer::warm_start(small_cfg(), dir.path(), &vm3, &dev).err().expect("refused");
        assert!(
            e.to_string().contains("trainer.safetensors") && e.to_string().contains("shape"),
            "{e}"
        );
        let deeper = Config { layers: 3, ..s.net_cfg.clone() };
        let (vm4, _) = model(&deeper, 1);
        let e = Trainer::warm_start(small_cfg(), dir.path(), &vm4, &dev).err().expect("refused");
        assert!(e.to_string().contains("missing tensor"), "{e}");
        let shallow = Config { layers: 1, ..s.net_cfg.clone() };
        let (vm5, _) = model(&shallow, 1);
        let e = Trainer::warm_start(small_cfg(), dir.path(), &vm5, &dev).err().expect("refused");
        assert!(e.to_string().contains("is not in this network"), "{e}");
    }

    #[test]
    fn a_torn_checkpoint_is_refused_and_the_step_travels_with_the_weights() {
        let s = setup();
        let dev = Device::Cpu;
        let (vm, net) = model(&s.net_cfg, 3);
        let mut t = Trainer::new(small_cfg(), &vm).expect("trainer");
        let (old, new) = (tempfile::tempdir().expect("tmp"), tempfile::tempdir().expect("tmp"));
        t.train_step(&s.diffusion, &net, &s.data, &dev).expect("step");
        t.save(old.path()).expect("save");
        t.train_step(&s.diffusion, &net, &s.data, &dev).expect("step");
        t.save(new.path()).expect("save");
        let tensors =
            candle_core::safetensors::load(new.path().join(TRAINER_TENSORS), &dev).expect("load");
        assert_eq!(step_of(&tensors), Some(Ok(2)));
        // The weights of step 2 beside the state of step 1 and nothing pending: one file copied
        // over from another run.
        std::fs::copy(new.path().join(TRAINER_TENSORS), old.path().join(TRAINER_TENSORS))
            .expect("copy");
        let err = Trainer::load(old.path(), &model(&s.net_cfg, 3).0, &dev)
            .err()
            .expect("a torn checkpoint is refused");
        assert!(err.to_string().contains("torn"), "{err}");
        assert!(err.to_string().contains("step 2"), "{err}");
        Trainer::load(new.path(), &model(&s.net_cfg, 3).0, &dev).expect("a whole one loads");
        // The same with step 2's state pending: what a kill between the save's last two renames
        // leaves. The resume finishes the save.
        let pending = ec_data::atomic::pending_path(&old.path().join(TRAINER_STATE));
        std::fs::copy(new.path().join(TRAINER_STATE), &pending).expect("copy");
        assert!(Trainer::saved(old.path()).expect("settle"));
        assert!(!pending.exists());
        let t = Trainer::load(old.path(), &model(&s.net_cfg, 3).0, &dev).expect("finished save");
        assert_eq!(t.step, 2);
    }

    #[test]
    fn a_non_finite_loss_stops_training_with_a_clear_error() {
        struct Broken<'a>(&'a Denoiser);
        impl DenoiseNet for Broken<'_> {
            fn forward(&self, x: &Tensor, t: &Tensor) -> Result<Tensor> {
                self.0.forward(x, t)? * f64::NAN
            }
        }
        let s = setup();
        let (vm, net) = model(&s.net_cfg, 1);
        let mut t = Trainer::new(small_cfg(), &vm).expect("trainer");
        let e = t
            .train_step(&s.diffusion, &Broken(&net), &s.data, &Device::Cpu)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("non-finite loss"), "{e}");
        assert_eq!(t.step, 0, "no update was applied");
    }

    #[test]
    fn loading_a_damaged_checkpoint_names_the_file() {
        let s = setup();
        let (vm, _net) = model(&s.net_cfg, 1);
        let tmp = tempfile::tempdir().expect("tmp");
        Trainer::new(small_cfg(), &vm).expect("trainer").save(tmp.path()).expect("save");
        std::fs::write(tmp.path().join(TRAINER_STATE), b"{ not json").expect("write");
        let e = Trainer::load(tmp.path(), &vm, &Device::Cpu)
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains(TRAINER_STATE), "{e}");
    }
}
