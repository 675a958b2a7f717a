//! DLP training (dlp-spec §11): Adam (betas 0.9/0.999, no weight decay; the original's lr
//! 2e-4 and eps 1e-4 over all parameters, or a second lr and eps for `Config::fast_modules`
//! as in the cpu preset, where the logged `lr` is the first group's), StepLR 0.95 per epoch,
//! drop-last shuffled batches, warm-up and noisy epochs; checkpoints that resume exactly
//! (weights, Adam moments, RNG, position in the epoch, config), written atomically and
//! validated on load. The Adam step is `ec_kernels::adam_step`, as in `ec_diffusion::train`.
//!
//! Parameters are handled in name order, so updates and checkpoints do not depend on hash-map
//! iteration order.

use crate::config::Config;
use crate::data::ImageSet;
use crate::loss::{LossValues, elbo, psnr};
use crate::model::{Dlp, Phase};
use crate::nn::Kernels;
use crate::seeded_var_builder;
use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::VarMap;
use ec_data::atomic::write_atomic;
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// File names of a model directory (weights + config) and of a trainer checkpoint.
pub const MODEL_TENSORS: &str = "model.safetensors";
pub const MODEL_META: &str = "dlp.json";
pub const TRAINER_TENSORS: &str = "trainer.safetensors";
pub const TRAINER_STATE: &str = "trainer.json";
const MODEL_FORMAT: &str = "ec-dlp-model";
const TRAINER_FORMAT: &str = "ec-dlp-trainer";
const VERSION: u32 = 1;

fn err(path: &Path, e: impl std::fmt::Display) -> candle_core::Error {
    candle_core::Error::msg(format!("{}: {e}", path.display()))
}

fn sorted_vars(varmap: &VarMap) -> (Vec<String>, Vec<Var>) {
    let data = varmap.data().lock().expect("the VarMap lock is never poisoned by this crate");
    let mut named: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named.into_iter().unzip()
}

/// A freshly initialised model (seeded) and its parameters, on the fused kernels.
pub fn new_model(cfg: &Config, seed: u64, dev: &Device) -> Result<(VarMap, Dlp)> {
    new_model_with(cfg, seed, dev, Kernels::Fused)
}

/// [`new_model`] on the given kernels (the same parameters either way).
pub fn new_model_with(
    cfg: &Config,
    seed: u64,
    dev: &Device,
    kernels: Kernels,
) -> Result<(VarMap, Dlp)> {
    let vm = VarMap::new();
    let model = Dlp::with_kernels(cfg, seeded_var_builder(&vm, seed, DType::F32, dev), kernels)?;
    Ok((vm, model))
}

#[derive(Debug, Serialize, Deserialize)]
struct ModelMeta {
    format: String,
    version: u32,
    config: Config,
}

/// Writes `dir/model.safetensors` and `dir/dlp.json` (format, version, config) atomically.
pub fn save_model(dir: &Path, cfg: &Config, varmap: &VarMap) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| err(dir, e))?;
    let (names, vars) = sorted_vars(varmap);
    let map: HashMap<String, Tensor> =
        names.into_iter().zip(vars.iter().map(|v| v.as_tensor().clone())).collect();
    let path = dir.join(MODEL_TENSORS);
    let bytes = safetensors::tensor::serialize(&map, None)
        .map_err(|e| candle_core::Error::msg(format!("{}: {e}", path.display())))?;
    write_atomic(&path, &bytes).map_err(|e| err(&path, e))?;
    let meta = ModelMeta { format: MODEL_FORMAT.into(), version: VERSION, config: cfg.clone() };
    let json = serde_json::to_vec_pretty(&meta).map_err(candle_core::Error::wrap)?;
    let meta_path = dir.join(MODEL_META);
    write_atomic(&meta_path, &json).map_err(|e| err(&meta_path, e))?;
    Ok(())
}

/// Loads a model saved by [`save_model`] (or the model part of a trainer checkpoint
/// directory). Errors name the file and what is wrong.
pub fn load_model(dir: &Path, dev: &Device) -> Result<(Config, VarMap, Dlp)> {
    let mp = dir.join(MODEL_META);
    let bytes = std::fs::read(&mp).map_err(|e| err(&mp, e))?;
    let meta: ModelMeta = serde_json::from_slice(&bytes).map_err(|e| err(&mp, e))?;
    if meta.format != MODEL_FORMAT || meta.version != VERSION {
        return Err(err(
            &mp,
            format!("format {} v{} is not {MODEL_FORMAT} v{VERSION}", meta.format, meta.version),
        ));
    }
    meta.config.validate().map_err(|e| err(&mp, e))?;
    let (vm, model) = new_model(&meta.config, 0, dev)?;
    let tp = dir.join(MODEL_TENSORS);
    let tensors = candle_core::safetensors::load(&tp, dev).map_err(|e| err(&tp, e))?;
    assign(&vm, &tensors, "", &tp)?;
    Ok((meta.config, vm, model))
}

/// Sets every Var of `varmap` from `tensors[prefix + name]`, checking presence and shapes.
fn assign(
    varmap: &VarMap,
    tensors: &HashMap<String, Tensor>,
    prefix: &str,
    path: &Path,
) -> Result<()> {
    let (names, vars) = sorted_vars(varmap);
    for (name, var) in names.iter().zip(&vars) {
        let key = format!("{prefix}{name}");
        let t = tensors.get(&key).ok_or_else(|| err(path, format!("missing tensor '{key}'")))?;
        if t.shape() != var.shape() {
            return Err(err(
                path,
                format!("'{key}' has shape {:?}, the model {:?}", t.shape(), var.shape()),
            ));
        }
        var.set(t)?;
    }
    Ok(())
}

/// One optimiser step's numbers.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepLog {
    pub step: usize,
    pub epoch: usize,
    pub lr: f64,
    /// The second group's lr (`fast_modules`), when the config has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fast_lr: Option<f64>,
    #[serde(flatten)]
    pub loss: LossValues,
}

/// Validation numbers: the ELBO with posterior means (normal phase) and PSNR.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ValLog {
    pub epoch: usize,
    pub step: usize,
    pub val_loss: f64,
    pub val_rec: f64,
    pub val_psnr: f64,
}

/// The trainer: Adam state, RNG and the position in the schedule.
pub struct Trainer {
    pub cfg: Config,
    pub seed: u64,
    names: Vec<String>,
    vars: Vec<Var>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    adam_t: usize,
    rng: ChaCha8Rng,
    /// Optimiser steps taken.
    pub step: usize,
    /// Current epoch (0-based) and optimiser steps already taken in it.
    pub epoch: usize,
    pub step_in_epoch: usize,
    /// Best validation loss so far (`None` before the first validation).
    pub best_val: Option<f64>,
}

impl Trainer {
    /// A trainer for the parameters in `varmap`; `seed` drives the noise and the batch order.
    pub fn new(cfg: &Config, varmap: &VarMap, seed: u64) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::msg)?;
        let (names, vars) = sorted_vars(varmap);
        let zeros = |v: &Var| v.as_tensor().zeros_like();
        let m = vars.iter().map(zeros).collect::<Result<Vec<_>>>()?;
        let v = vars.iter().map(zeros).collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            seed,
            names,
            vars,
            m,
            v,
            adam_t: 0,
            rng: ChaCha8Rng::seed_from_u64(seed),
            step: 0,
            epoch: 0,
            step_in_epoch: 0,
            best_val: None,
        })
    }

    /// The learning rate of the current epoch (StepLR, gamma per epoch).
    pub fn lr(&self) -> f64 {
        self.decayed(self.cfg.lr)
    }

    /// A group's base learning rate after this epoch's StepLR decay.
    fn decayed(&self, base: f64) -> f64 {
        base * self.cfg.lr_gamma.powi(self.epoch as i32)
    }

    /// Phase of the next optimiser step.
    pub fn phase(&self) -> Phase {
        Phase::of(&self.cfg, self.epoch, self.step)
    }

    /// Optimiser steps per epoch on `n_train` images (drop last).
    pub fn steps_per_epoch(&self, n_train: usize) -> usize {
        n_train / self.cfg.batch
    }

    /// The image indices of the next batch: a permutation of the training set fixed by the
    /// seed and the epoch, so a resumed run picks up the same order.
    pub fn next_batch(&self, n_train: usize) -> Vec<usize> {
        let mut order: Vec<usize> = (0..n_train).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(
            self.seed ^ (0x9e37_79b9 * (self.epoch as u64 + 1)),
        ));
        let b = self.cfg.batch;
        order[self.step_in_epoch * b..(self.step_in_epoch + 1) * b].to_vec()
    }

    /// One optimiser step on images `x` `[B, 3, R, R]`. Stops with an error (and no update)
    /// on a non-finite loss.
    pub fn train_step(&mut self, model: &Dlp, x: &Tensor) -> Result<StepLog> {
        // On rayon's pool: the kernels' many short parallel regions then cost no wake-ups.
        ec_kernels::on_pool(|| self.train_step_here(model, x))
    }

    fn train_step_here(&mut self, model: &Dlp, x: &Tensor) -> Result<StepLog> {
        let phase = self.phase();
        let out = model.forward(x, phase, Some(&mut self.rng))?;
        let loss = elbo(&self.cfg, x, &out, phase)?;
        let values = loss.values()?;
        if !values.total.is_finite() {
            candle_core::bail!(
                "non-finite loss {} at step {} ({values:?}): stopping; the last checkpoint is intact",
                values.total,
                self.step
            );
        }
        let grads = loss.total.backward()?;
        drop(out);
        self.adam_t += 1;
        let lr = self.lr();
        let step =
            |lr, eps| ec_kernels::AdamStep { lr, beta1: 0.9, beta2: 0.999, eps, t: self.adam_t };
        let base = step(lr, self.cfg.adam_eps);
        let fast_lr = self.cfg.fast_lr.map(|l| self.decayed(l));
        let fast = step(fast_lr.unwrap_or(lr), self.cfg.fast_adam_eps.unwrap_or(self.cfg.adam_eps));
        for (k, var) in self.vars.iter().enumerate() {
            let Some(g) = grads.get(var.as_tensor()) else { continue };
            let s = if self.cfg.is_fast(&self.names[k]) { fast } else { base };
            // Gradients computed by ops on tracked tensors carry their op graph: without the
            // detach the Adam moments would keep every step's graph alive (an OOM kill at 16 GB).
            let g = &g.detach();
            if model.kernels.fused_for(var.as_tensor()) {
                // In place, one pass each for m, v and the parameter; the same arithmetic.
                ec_kernels::adam_step(var.as_tensor(), &self.m[k], &self.v[k], g, s)?;
                continue;
            }
            let (p, m, v) =
                ec_kernels::adam_step_reference(var.as_tensor(), &self.m[k], &self.v[k], g, s)?;
            var.set(&p)?;
            self.m[k] = m;
            self.v[k] = v;
        }
        let log = StepLog { step: self.step + 1, epoch: self.epoch, lr, fast_lr, loss: values };
        self.step += 1;
        self.step_in_epoch += 1;
        Ok(log)
    }

    /// Moves to the next epoch (the learning rate decays).
    pub fn end_epoch(&mut self) {
        self.epoch += 1;
        self.step_in_epoch = 0;
    }

    /// Validation ELBO (normal phase, posterior means) and PSNR over up to `max_images` images
    /// of `set` (a fixed subset, [`ImageSet::spread`]), in batches.
    pub fn validate(
        &self,
        model: &Dlp,
        set: &ImageSet,
        max_images: usize,
        dev: &Device,
    ) -> Result<ValLog> {
        // A fixed subset over the whole set, which is ordered by dataset.
        let picks = set.spread(max_images);
        let (mut loss, mut rec, mut se, mut count) = (0f64, 0f64, 0f64, 0usize);
        for idx in picks.chunks(self.cfg.batch) {
            let x = set.batch(idx, dev)?;
            let out = model.forward(&x, Phase::NORMAL, None)?;
            let l = elbo(&self.cfg, &x, &out, Phase::NORMAL)?.values()?;
            let k = idx.len() as f64;
            loss += f64::from(l.total) * k;
            rec += f64::from(l.rec) * k;
            let p = psnr(&x, &out.rec)?;
            se += 10f64.powf(-p / 10.0) * k;
            count += idx.len();
        }
        let c = count.max(1) as f64;
        Ok(ValLog {
            epoch: self.epoch,
            step: self.step,
            val_loss: loss / c,
            val_rec: rec / c,
            val_psnr: -10.0 * (se / c).max(1e-12).log10(),
        })
    }

    /// Writes `dir/trainer.safetensors` (weights, Adam moments, the step) and `dir/trainer.json`
    /// (format, version, step, epoch, RNG, config), each atomically, plus the model files.
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| err(dir, e))?;
        let mut map: HashMap<String, Tensor> = HashMap::new();
        for (k, name) in self.names.iter().enumerate() {
            map.insert(format!("model.{name}"), self.vars[k].as_tensor().clone());
            map.insert(format!("adam_m.{name}"), self.m[k].clone());
            map.insert(format!("adam_v.{name}"), self.v[k].clone());
        }
        let state = TrainerState {
            format: TRAINER_FORMAT.into(),
            version: VERSION,
            seed: self.seed,
            step: self.step,
            epoch: self.epoch,
            step_in_epoch: self.step_in_epoch,
            adam_t: self.adam_t,
            best_val: self.best_val,
            rng_seed: self.rng.get_seed().iter().map(|b| format!("{b:02x}")).collect(),
            rng_stream: self.rng.get_stream(),
            rng_word_pos: self.rng.get_word_pos().to_string(),
            config: self.cfg.clone(),
        };
        let json = serde_json::to_vec_pretty(&state).map_err(candle_core::Error::wrap)?;
        // The tensors carry the step too, so that a load can tell them from another step's
        // trainer.json.
        let (tp, sp) = (dir.join(TRAINER_TENSORS), dir.join(TRAINER_STATE));
        ec_kernels::checkpoint::save(map, self.step, &tp, &sp, &json)
    }

    /// Whether `dir` holds a checkpoint to resume, after finishing or discarding a save that a
    /// crash cut short (`ec_kernels::checkpoint::settle`).
    pub fn saved(dir: &Path) -> Result<bool> {
        ec_kernels::checkpoint::saved(&dir.join(TRAINER_TENSORS), &dir.join(TRAINER_STATE))
    }

    /// Restores a checkpoint written by [`Trainer::save`]: builds the model from the saved
    /// config and sets its weights. Errors name the file and the field or parameter.
    pub fn load(dir: &Path, dev: &Device) -> Result<(Self, VarMap, Dlp)> {
        let sp = dir.join(TRAINER_STATE);
        ec_kernels::checkpoint::settle(&dir.join(TRAINER_TENSORS), &sp)?;
        let bytes = std::fs::read(&sp).map_err(|e| err(&sp, e))?;
        let st: TrainerState = serde_json::from_slice(&bytes).map_err(|e| err(&sp, e))?;
        if st.format != TRAINER_FORMAT || st.version != VERSION {
            return Err(err(
                &sp,
                format!("format {} v{} is not {TRAINER_FORMAT} v{VERSION}", st.format, st.version),
            ));
        }
        st.config.validate().map_err(|e| err(&sp, e))?;
        let (vm, model) = new_model(&st.config, 0, dev)?;
        let tp = dir.join(TRAINER_TENSORS);
        let tensors = candle_core::safetensors::load(&tp, dev).map_err(|e| err(&tp, e))?;
        // Tensors of another step than trainer.json's: a torn checkpoint.
        ec_kernels::checkpoint::check_not_torn(&tensors, &tp, &sp, st.step)?;
        assign(&vm, &tensors, "model.", &tp)?;
        let mut t = Self::new(&st.config, &vm, st.seed)?;
        for k in 0..t.names.len() {
            for (prefix, slot) in [("adam_m.", &mut t.m[k]), ("adam_v.", &mut t.v[k])] {
                let key = format!("{prefix}{}", t.names[k]);
                let v =
                    tensors.get(&key).ok_or_else(|| err(&tp, format!("missing tensor '{key}'")))?;
                if v.shape() != slot.shape() {
                    return Err(err(
                        &tp,
                        format!("'{key}' has shape {:?}, expected {:?}", v.shape(), slot.shape()),
                    ));
                }
                // A copy: the in-place Adam must own its moments' storage.
                *slot = v.copy()?;
            }
        }
        if st.rng_seed.len() != 64 {
            return Err(err(&sp, "rng_seed must be 64 hex digits"));
        }
        let mut seed = [0u8; 32];
        for (i, b) in seed.iter_mut().enumerate() {
            *b = u8::from_str_radix(&st.rng_seed[2 * i..2 * i + 2], 16)
                .map_err(|e| err(&sp, format!("rng_seed: {e}")))?;
        }
        let mut rng = ChaCha8Rng::from_seed(seed);
        rng.set_stream(st.rng_stream);
        rng.set_word_pos(
            st.rng_word_pos.parse::<u128>().map_err(|e| err(&sp, format!("rng_word_pos: {e}")))?,
        );
        t.rng = rng;
        t.step = st.step;
        t.epoch = st.epoch;
        t.step_in_epoch = st.step_in_epoch;
        t.adam_t = st.adam_t;
        t.best_val = st.best_val;
        Ok((t, vm, model))
    }
}

#[derive(Debug, Serialize, Deserialize)]
struct TrainerState {
    format: String,
    version: u32,
    seed: u64,
    step: usize,
    epoch: usize,
    step_in_epoch: usize,
    adam_t: usize,
    best_val: Option<f64>,
    rng_seed: String,
    rng_stream: u64,
    rng_word_pos: String,
    config: Config,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::ImageRef;

    /// A small 32×32 model that trains in seconds.
    pub(crate) fn tiny() -> Config {
        Config {
            image_size: 32,
            patch_size: 8,
            n_kp_prior: 8,
            n_kp_enc: 4,
            glimpse_size: 8,
            prior_channels: vec![8, 8],
            particle_channels: vec![8, 8],
            particle_keymap: 8,
            particle_proj: 32,
            particle_hidden: vec![32, 32],
            decoder_fc: 32,
            decoder_in_ch: 8,
            decoder_channels: [16, 8],
            bg_channels: vec![8, 8, 8],
            bg_hidden: vec![32],
            bg_fc: vec![16],
            batch: 4,
            warmup_epochs: 0,
            noisy_epochs: 0,
            // The overfit and resume tests were tuned with the paper's weight and one Adam
            // group.
            beta_kl: 0.1,
            fast_lr: None,
            fast_adam_eps: None,
            ..Config::cpu()
        }
    }

    /// Coloured squares (side 5) at seeded positions on a grey background, u8 CHW.
    fn squares(n: usize, r: usize, seed: u64) -> ImageSet {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let colors = [[230u8, 30, 30], [30, 200, 40], [40, 60, 230]];
        let mut pixels = Vec::new();
        for _ in 0..n {
            let mut img = vec![128u8; 3 * r * r];
            for col in &colors {
                let (y0, x0) = (
                    rand::Rng::random_range(&mut rng, 2..r - 7),
                    rand::Rng::random_range(&mut rng, 2..r - 7),
                );
                for y in y0..y0 + 5 {
                    for x in x0..x0 + 5 {
                        for c in 0..3 {
                            img[(c * r + y) * r + x] = col[c];
                        }
                    }
                }
            }
            pixels.extend(img);
        }
        let refs = (0..n).map(|i| ImageRef { dataset: 0, episode: i, step: 0, view: 0 }).collect();
        ImageSet::from_pixels(r, pixels, refs).expect("sizes match")
    }

    #[test]
    fn every_parameter_receives_a_gradient() -> Result<()> {
        let cfg = tiny();
        let dev = Device::Cpu;
        let (vm, model) = new_model(&cfg, 1, &dev)?;
        let x = squares(4, 32, 0).batch(&[0, 1, 2, 3], &dev)?;
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let out = model.forward(&x, Phase::NORMAL, Some(&mut rng))?;
        let grads = elbo(&cfg, &x, &out, Phase::NORMAL)?.total.backward()?;
        let (names, vars) = sorted_vars(&vm);
        assert!(names.len() > 50, "{} parameters", names.len());
        // `fast_modules` names modules by these prefixes, so every parameter must have one.
        for name in &names {
            let top = name.split('.').next().unwrap_or_default();
            assert!(crate::config::MODULES.contains(&top), "{name}: module '{top}' not in MODULES");
        }
        for (name, var) in names.iter().zip(&vars) {
            let g = grads
                .get(var.as_tensor())
                .ok_or_else(|| candle_core::Error::msg(format!("no grad for {name}")))?;
            let norm = g.abs()?.sum_all()?.to_scalar::<f32>()?;
            assert!(norm > 0.0 && norm.is_finite(), "{name}: |grad| = {norm}");
        }
        // Warm-up: the glimpse loss still trains the decoder and the features encoder.
        let out = model.forward(&x, Phase { warmup: true, noisy: true }, Some(&mut rng))?;
        let grads = elbo(&cfg, &x, &out, Phase { warmup: true, noisy: true })?.total.backward()?;
        for (name, var) in
            names.iter().zip(&vars).filter(|(n, _)| n.starts_with("dec.") || n.starts_with("feat."))
        {
            let g = grads
                .get(var.as_tensor())
                .ok_or_else(|| candle_core::Error::msg(format!("no grad for {name}")))?;
            assert!(g.abs()?.sum_all()?.to_scalar::<f32>()? > 0.0, "warm-up: {name}");
        }
        Ok(())
    }

    /// `fast_lr` moves the `fast_modules`, and only them, at its own rate: Adam's first step
    /// moves each weight by about lr (eps ≪ |g|).
    #[test]
    fn the_fast_modules_have_their_own_learning_rate() -> Result<()> {
        let mut cfg = tiny();
        cfg.lr = 1e-3;
        cfg.adam_eps = 1e-12;
        cfg.fast_lr = Some(1e-5);
        cfg.fast_adam_eps = Some(1e-12);
        cfg.fast_modules = vec!["dec".into(), "bg_enc".into()];
        let dev = Device::Cpu;
        let set = squares(4, 32, 0);
        let (vm, model) = new_model(&cfg, 1, &dev)?;
        let (names, vars) = sorted_vars(&vm);
        let before = vars.iter().map(|v| v.as_tensor().copy()).collect::<Result<Vec<_>>>()?;
        let mut t = Trainer::new(&cfg, &vm, 3)?;
        run(&mut t, &model, &set, 1)?;
        let (mut fast, mut rest) = (0, 0);
        for ((name, var), b) in names.iter().zip(&vars).zip(&before) {
            let moved = (var.as_tensor() - b)?.abs()?.max_all()?.to_scalar::<f32>()?;
            if name.starts_with("dec.") || name.starts_with("bg_enc.") {
                fast += 1;
                assert!(moved > 0.0 && moved <= 1.01e-5, "{name} moved {moved}");
            } else {
                rest += 1;
                assert!(moved > 0.9e-3 && moved <= 1.01e-3, "{name} moved {moved}");
            }
        }
        assert!(fast > 10 && rest > 10, "{fast} fast parameters, {rest} others");
        Ok(())
    }

    fn run(t: &mut Trainer, model: &Dlp, set: &ImageSet, steps: usize) -> Result<Vec<f32>> {
        let dev = Device::Cpu;
        let mut out = Vec::new();
        for _ in 0..steps {
            if t.step_in_epoch >= t.steps_per_epoch(set.len()) {
                t.end_epoch();
            }
            let x = set.batch(&t.next_batch(set.len()), &dev)?;
            out.push(t.train_step(model, &x)?.loss.total);
        }
        Ok(out)
    }

    #[test]
    fn overfits_a_handful_of_synthetic_images() -> Result<()> {
        let mut cfg = tiny();
        cfg.lr = 2e-3;
        cfg.lr_gamma = 1.0; // 2 steps per epoch here
        let dev = Device::Cpu;
        let set = squares(8, 32, 3);
        let (vm, model) = new_model(&cfg, 2, &dev)?;
        let mut t = Trainer::new(&cfg, &vm, 7)?;
        let before = t.validate(&model, &set, 8, &dev)?;
        // 1200 steps: runs agree to float rounding for ~20 steps, then follow their own noisy
        // paths (fused and reference runs alike); at 500 steps some seeds are still at 0.7×,
        // and a change of summation order in the kernels left one at 0.59× after 800.
        run(&mut t, &model, &set, 1200)?;
        let after = t.validate(&model, &set, 8, &dev)?;
        assert!(
            after.val_rec < 0.5 * before.val_rec,
            "rec {} -> {}",
            before.val_rec,
            after.val_rec
        );
        assert!(after.val_psnr > 23.5, "PSNR {} -> {}", before.val_psnr, after.val_psnr);
        Ok(())
    }

    #[test]
    fn same_seed_same_losses_and_resume_continues_exactly() -> Result<()> {
        let mut cfg = tiny();
        cfg.warmup_epochs = 1;
        cfg.noisy_epochs = 1;
        // The centring term, the position pull and the alpha area from the noisy phase on.
        (cfg.centre_weight, cfg.pull_weight, cfg.area_weight) = (1.0, 1.0, 0.01);
        let dev = Device::Cpu;
        let set = squares(8, 32, 5); // 2 steps per epoch: crosses the warm-up boundary
        let (vm, model) = new_model(&cfg, 4, &dev)?;
        let mut t = Trainer::new(&cfg, &vm, 11)?;
        let full = run(&mut t, &model, &set, 5)?;

        let (vm1, model1) = new_model(&cfg, 4, &dev)?;
        let mut t1 = Trainer::new(&cfg, &vm1, 11)?;
        let mut resumed = run(&mut t1, &model1, &set, 3)?;
        assert_eq!(resumed, full[..3], "same seed, same losses");
        let tmp = tempfile::tempdir().map_err(candle_core::Error::wrap)?;
        t1.save(tmp.path())?;
        drop((t1, model1, vm1));
        let (mut t2, _vm2, model2) = Trainer::load(tmp.path(), &dev)?;
        assert_eq!((t2.step, t2.epoch, t2.step_in_epoch), (3, 1, 1));
        resumed.extend(run(&mut t2, &model2, &set, 2)?);
        assert_eq!(full, resumed);
        Ok(())
    }

    #[test]
    fn a_torn_checkpoint_is_refused() -> Result<()> {
        let cfg = tiny();
        let dev = Device::Cpu;
        let set = squares(4, 32, 5);
        let (vm, model) = new_model(&cfg, 4, &dev)?;
        let mut t = Trainer::new(&cfg, &vm, 11)?;
        let (old, new) = (
            tempfile::tempdir().map_err(candle_core::Error::wrap)?,
            tempfile::tempdir().map_err(candle_core::Error::wrap)?,
        );
        t.save(old.path())?;
        run(&mut t, &model, &set, 1)?;
        t.save(new.path())?;
        assert_eq!(Trainer::load(new.path(), &dev)?.0.step, 1);
        // The tensors of step 1 beside the trainer.json of step 0.
        std::fs::copy(old.path().join(TRAINER_STATE), new.path().join(TRAINER_STATE))
            .map_err(candle_core::Error::wrap)?;
        let e = Trainer::load(new.path(), &dev).err().expect("refused").to_string();
        assert!(e.contains("torn") && e.contains(TRAINER_TENSORS), "{e}");
        // A checkpoint from before the step was saved with the tensors still loads.
        let mut tensors = candle_core::safetensors::load(old.path().join(TRAINER_TENSORS), &dev)?;
        tensors.remove(ec_kernels::checkpoint::STEP_TENSOR);
        candle_core::safetensors::save(&tensors, old.path().join(TRAINER_TENSORS))?;
        assert_eq!(Trainer::load(old.path(), &dev)?.0.step, 0);
        Ok(())
    }

    /// A seeded run on the fused kernels gives the losses of the composed reference ops, through
    /// the warm-up, noisy and normal phases (step schedule).
    #[test]
    fn fused_kernels_train_like_the_reference_ops() -> Result<()> {
        let mut cfg = tiny();
        cfg.warmup_steps = Some(2);
        cfg.noisy_steps = Some(4);
        let dev = Device::Cpu;
        let set = squares(8, 32, 6);
        let mut losses = Vec::new();
        for kn in [Kernels::Fused, Kernels::Reference] {
            let (vm, model) = new_model_with(&cfg, 5, &dev, kn)?;
            assert_eq!(model.kernels, kn);
            let mut t = Trainer::new(&cfg, &vm, 13)?;
            losses.push(run(&mut t, &model, &set, 7)?);
        }
        let (fused, reference) = (&losses[0], &losses[1]);
        for (k, (a, b)) in fused.iter().zip(reference).enumerate() {
            assert!(
                (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
                "step {k}: fused {a} vs reference {b}"
            );
        }
        assert!(reference[6] < reference[0], "training lowers the loss: {reference:?}");
        // Two implementations, not one: one forward pass agrees to rounding, but not bit for bit.
        let x = set.batch(&[0, 1, 2, 3], &dev)?;
        let mut recs = Vec::new();
        for kn in [Kernels::Fused, Kernels::Reference] {
            let (_vm, model) = new_model_with(&cfg, 5, &dev, kn)?;
            recs.push(model.forward(&x, Phase::NORMAL, None)?.rec);
        }
        let d = (&recs[0] - &recs[1])?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(d > 0.0 && d < 1e-5, "max |rec fused − rec reference| = {d}");
        Ok(())
    }

    #[test]
    fn the_step_schedule_sets_the_phases() -> Result<()> {
        let mut cfg = tiny();
        cfg.warmup_epochs = 5;
        cfg.noisy_epochs = 5;
        let (vm, _model) = new_model(&cfg, 0, &Device::Cpu)?;
        let mut t = Trainer::new(&cfg, &vm, 0)?;
        assert_eq!(t.phase(), Phase { warmup: true, noisy: true }, "epoch schedule");
        cfg.warmup_steps = Some(3);
        cfg.noisy_steps = Some(5);
        t.cfg = cfg;
        let phases: Vec<Phase> = [0, 2, 3, 4, 5, 100]
            .iter()
            .map(|&s| {
                t.step = s;
                t.phase()
            })
            .collect();
        let (w, n, p) = (
            Phase { warmup: true, noisy: true },
            Phase { warmup: false, noisy: true },
            Phase::NORMAL,
        );
        assert_eq!(phases, [w, w, n, n, p, p]);
        Ok(())
    }

    #[test]
    fn model_round_trip_and_damaged_files_are_named() -> Result<()> {
        let cfg = tiny();
        let dev = Device::Cpu;
        let (vm, model) = new_model(&cfg, 9, &dev)?;
        let x = squares(2, 32, 1).batch(&[0, 1], &dev)?;
        let tmp = tempfile::tempdir().map_err(candle_core::Error::wrap)?;
        save_model(tmp.path(), &cfg, &vm)?;
        let (cfg2, _vm2, model2) = load_model(tmp.path(), &dev)?;
        assert_eq!(cfg2, cfg);
        let (a, b) = (model.encode(&x)?, model2.encode(&x)?);
        assert_eq!(a.flatten_all()?.to_vec1::<f32>()?, b.flatten_all()?.to_vec1::<f32>()?);
        // A config for another architecture does not load these weights.
        let mut meta: serde_json::Value = serde_json::from_slice(
            &std::fs::read(tmp.path().join(MODEL_META)).map_err(candle_core::Error::wrap)?,
        )
        .map_err(candle_core::Error::wrap)?;
        meta["config"]["features_dim"] = serde_json::json!(6);
        std::fs::write(
            tmp.path().join(MODEL_META),
            serde_json::to_vec(&meta).map_err(candle_core::Error::wrap)?,
        )
        .map_err(candle_core::Error::wrap)?;
        let e = load_model(tmp.path(), &dev).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains(MODEL_TENSORS) && e.contains("shape"), "{e}");
        std::fs::write(tmp.path().join(MODEL_META), b"{").map_err(candle_core::Error::wrap)?;
        let e = load_model(tmp.path(), &dev).err().map(|e| e.to_string()).unwrap_or_default();
        assert!(e.contains(MODEL_META), "{e}");
        Ok(())
    }
}
