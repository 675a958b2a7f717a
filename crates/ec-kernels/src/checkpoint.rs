//! The optimiser step stored inside a trainer checkpoint's tensors, shared by the denoiser and
//! DLP trainers: a checkpoint is two files (tensors, then a JSON state) written one after the
//! other, and the step in both tells a torn pair (a crash between the two renames) from a whole
//! one.

use candle_core::{Device, Result, Tensor};
use std::collections::HashMap;
use std::path::Path;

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
}
