//! The JSONL training logs that the DLP and policy trainers append to.

use std::path::Path;

use anyhow::Result;

/// Keeps the lines of the log at `path` up to `step`, the checkpoint's (a killed run may have
/// logged past it; `step` 0 empties it), for the DLP and policy trainers. `mid_epoch`: the
/// checkpoint is inside an epoch, so a validation line at `step` itself came from a run cut
/// after validating and before checkpointing, and the resumed run will write it again.
pub fn trim_log(path: &Path, step: usize, mid_epoch: bool) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else { return Ok(()) };
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| {
            let Ok(v) = serde_json::from_str::<serde_json::Value>(l) else { return false };
            let Some(s) = v["step"].as_u64().map(|s| s as usize) else { return false };
            s < step || (s == step && !(mid_epoch && v.get("val_loss").is_some()))
        })
        .collect();
    let mut out = kept.join("\n");
    if !out.is_empty() {
        out.push('\n');
    }
    ec_data::atomic::write_atomic(path, out.as_bytes())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::trim_log;

    #[test]
    fn a_resumed_log_keeps_what_the_checkpoint_has_done() {
        let tmp = tempfile::tempdir().expect("tempdir");
        let log = tmp.path().join("log.jsonl");
        let lines = [
            r#"{"step": 100, "total": 1.0}"#,
            r#"{"step": 200, "total": 0.9}"#,
            r#"{"step": 200, "val_loss": 0.8}"#,
            r#"{"step": 300, "total": 0.7}"#,
        ];
        let write = || std::fs::write(&log, lines.join("\n") + "\n").expect("write");
        let read = || std::fs::read_to_string(&log).expect("read");
        // Checkpoint at the end of an epoch (after its validation): the validation line stays.
        write();
        trim_log(&log, 200, false).expect("trim");
        assert_eq!(read(), lines[..3].join("\n") + "\n");
        // Checkpoint at step 200 inside the epoch: the validation line is a cut run's.
        write();
        trim_log(&log, 200, true).expect("trim");
        assert_eq!(read(), lines[..2].join("\n") + "\n");
        // A fresh start keeps nothing.
        write();
        trim_log(&log, 0, true).expect("trim");
        assert_eq!(read(), "");
    }
}
