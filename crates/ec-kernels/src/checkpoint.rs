//! Trainer checkpoints, shared by the denoiser and DLP trainers: two files, the tensors and a
//! JSON state holding `step`, written by [`save`] in an order that a crash cannot tear
//! (`ec_data::atomic::write_pair`), with the step in both so that [`settle`] can finish a save a
//! crash cut short and a load can refuse a pair torn some other way (a copy of one file).

use candle_core::{Device, Result, Tensor};
use std::collections::HashMap;
use std::path::Path;

/// Writes `tensors` (plus the [`STEP_TENSOR`] of `step`) to `tensors_path` and `state`, a JSON
/// object whose `step` is `step`, to `state_path`, through `ec_data::atomic::write_pair`.
pub fn save(
    mut tensors: HashMap<String, Tensor>,
    step: usize,
    tensors_path: &Path,
    state_path: &Path,
    state: &[u8],
) -> Result<()> {
    tensors.insert(STEP_TENSOR.into(), step_tensor(step, &Device::Cpu)?);
    let bytes = safetensors::tensor::serialize(&tensors, None)
        .map_err(|e| candle_core::Error::msg(format!("{}: {e}", tensors_path.display())))?;
    ec_data::atomic::write_pair(tensors_path, &bytes, state_path, state)
        .map_err(|e| candle_core::Error::msg(format!("{}: {e}", state_path.display())))
}

/// Whether a checkpoint is there to resume from, once [`settle`] has finished or discarded a
/// save a crash cut short.
pub fn saved(tensors_path: &Path, state_path: &Path) -> Result<bool> {
    settle(tensors_path, state_path)?;
    Ok(state_path.exists())
}

/// Finishes or discards a [`save`] a crash cut short (`ec_data::atomic::settle_pair`): the
/// pending state replaces `state_path` when the tensors at `tensors_path` are of its step.
/// Loaders call it before they read either file.
pub fn settle(tensors_path: &Path, state_path: &Path) -> Result<()> {
    let pending = ec_data::atomic::pending_path(state_path);
    ec_data::atomic::settle_pair(state_path, |bytes| {
        let msg = |e: String| std::io::Error::other(format!("{}: {e}", pending.display()));
        let v: serde_json::Value = serde_json::from_slice(bytes).map_err(|e| msg(e.to_string()))?;
        let Some(step) = v.get("step").and_then(|s| s.as_u64()) else {
            return Err(msg("no 'step'".into()));
        };
        if !tensors_path.exists() {
            return Ok(false);
        }
        let tensors = candle_core::safetensors::load(tensors_path, &Device::Cpu)
            .map_err(|e| std::io::Error::other(format!("{}: {e}", tensors_path.display())))?;
        Ok(matches!(step_of(&tensors), Some(Ok(s)) if s as u64 == step))
    })
    .map(|_| ())
    .map_err(|e| candle_core::Error::msg(e.to_string()))
}

/// The tensor of `trainer.safetensors` that holds the step (one i64).
pub const STEP_TENSOR: &str = "step";

/// The `step` tensor to save with a checkpoint's tensors.
pub fn step_tensor(step: usize, dev: &Device) -> Result<Tensor> {
    Tensor::new(&[step as i64], dev)
}

/// The optimiser step of a checkpoint's weights, from its `step` tensor (`None` for
/// checkpoints written before it existed).
pub fn step_of(tensors: &HashMap<String, Tensor>) -> Option<std::result::Result<usize, String>> {
    let t = tensors.get(STEP_TENSOR)?;
    Some(
        t.flatten_all()
            .and_then(|t| t.to_vec1::<i64>())
            .map_err(|e| format!("tensor '{STEP_TENSOR}': {e}"))
            .and_then(|v| match v[..] {
                [s] if s >= 0 => Ok(s as usize),
                _ => Err(format!("tensor '{STEP_TENSOR}' must be one step ≥ 0, got {v:?}")),
            }),
    )
}

/// Refuses tensors (read from `tensors_path`) whose step is not `state_step`, the step of the
/// JSON state at `state_path`. Tensors without a step (older checkpoints) pass.
pub fn check_not_torn(
    tensors: &HashMap<String, Tensor>,
    tensors_path: &Path,
    state_path: &Path,
    state_step: usize,
) -> Result<()> {
    let Some(step) = step_of(tensors) else { return Ok(()) };
    let step =
        step.map_err(|e| candle_core::Error::msg(format!("{}: {e}", tensors_path.display())))?;
    if step != state_step {
        candle_core::bail!(
            "{} holds the weights of step {step} but {} the state of step {state_step}: the \
             checkpoint was torn by a crash between its two writes (resume from a copy, or \
             start another --out)",
            tensors_path.display(),
            state_path.display(),
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_step_round_trips_and_a_mismatch_is_named() -> Result<()> {
        let dev = Device::Cpu;
        let mut t = HashMap::new();
        let (tp, sp) = (Path::new("ckpt/trainer.safetensors"), Path::new("ckpt/trainer.json"));
        assert!(step_of(&t).is_none());
        check_not_torn(&t, tp, sp, 7)?; // an old checkpoint passes
        t.insert(STEP_TENSOR.to_string(), step_tensor(7, &dev)?);
        assert_eq!(step_of(&t), Some(Ok(7)));
        check_not_torn(&t, tp, sp, 7)?;
        let e = check_not_torn(&t, tp, sp, 6).expect_err("torn").to_string();
        assert!(e.contains("step 7") && e.contains("step 6") && e.contains("torn"), "{e}");
        t.insert(STEP_TENSOR.to_string(), Tensor::new(&[-1i64, 2], &dev)?);
        assert!(step_of(&t).is_some_and(|r| r.is_err()));
        Ok(())
    }

    #[test]
    fn settle_finishes_a_save_cut_between_its_renames() -> Result<()> {
        let dir = tempfile::tempdir().map_err(candle_core::Error::wrap)?;
        let (tp, sp) = (dir.path().join("trainer.safetensors"), dir.path().join("trainer.json"));
        let w = |v: f32| -> Result<HashMap<String, Tensor>> {
            Ok(HashMap::from([("w".to_string(), Tensor::new(&[v], &Device::Cpu)?)]))
        };
        save(w(1.0)?, 1, &tp, &sp, br#"{"step": 1}"#)?;
        settle(&tp, &sp)?; // nothing pending
        // A save of step 2 that wrote its tensors but not its state.
        let pending = ec_data::atomic::pending_path(&sp);
        std::fs::write(&pending, br#"{"step": 2}"#).map_err(candle_core::Error::wrap)?;
        let mut t2 = w(2.0)?;
        t2.insert(STEP_TENSOR.into(), step_tensor(2, &Device::Cpu)?);
        candle_core::safetensors::save(&t2, &tp)?;
        settle(&tp, &sp)?;
        assert_eq!(std::fs::read(&sp).map_err(candle_core::Error::wrap)?, br#"{"step": 2}"#);
        assert!(!pending.exists());
        // One that stopped before its tensors: the old pair stands.
        std::fs::write(&pending, br#"{"step": 3}"#).map_err(candle_core::Error::wrap)?;
        settle(&tp, &sp)?;
        assert_eq!(std::fs::read(&sp).map_err(candle_core::Error::wrap)?, br#"{"step": 2}"#);
        assert!(!pending.exists());
        Ok(())
    }
}
