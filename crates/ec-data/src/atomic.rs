//! Atomic file writes: write to a temporary file in the same directory, fsync, rename.
//!
//! A crash leaves either the old file or the new one, never a torn file. [`write_pair`] does the
//! same for a checkpoint of two files (large tensors and the small state that commits them).

use std::fs;
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// A fresh temporary path for writing `path` (same directory, so the rename is atomic; unique
/// per process and per call, so concurrent writers of the same file never share one).
pub fn temp_path(path: &Path) -> PathBuf {
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let k = NEXT.fetch_add(1, Ordering::Relaxed);
    path.with_file_name(format!(".{name}.{}.{k}.tmp", std::process::id()))
}

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_atomic_with(path, |f| f.write_all(bytes))
}

/// Writes to `path` atomically through a callback that receives the temporary file.
pub fn write_atomic_with(
    path: &Path,
    fill: impl FnOnce(&mut io::BufWriter<fs::File>) -> io::Result<()>,
) -> io::Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        fs::create_dir_all(dir)?;
    }
    let tmp = temp_path(path);
    let result = (|| {
        let file = fs::File::create(&tmp)?;
        let mut w = io::BufWriter::new(file);
        fill(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}

/// Where [`write_pair`] puts the new state before it commits it: `STATE.next`, beside `state`.
pub fn pending_path(state: &Path) -> PathBuf {
    let name = state.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    state.with_file_name(format!("{name}.next"))
}

/// Writes a two-file checkpoint, a large `data` file (tensors) and the small `state` that
/// describes it, so that a crash at any moment leaves one whole checkpoint, old or new:
/// 1. the new state goes (atomically) to [`pending_path`]`(state)`;
/// 2. the new data replaces the old (atomically);
/// 3. the pending state is renamed over `state`.
///
/// A crash before 2 leaves the old pair and a stale pending state; one between 2 and 3 leaves the
/// new data, the old state and the new state pending. [`settle_pair`] tells the two apart and
/// finishes or discards the save; every loader calls it first.
pub fn write_pair(
    data: &Path,
    data_bytes: &[u8],
    state: &Path,
    state_bytes: &[u8],
) -> io::Result<()> {
    let pending = pending_path(state);
    write_atomic(&pending, state_bytes)?;
    write_atomic(data, data_bytes)?;
    fs::rename(&pending, state)?;
    sync_dir(state)
}

/// Finishes or discards a [`write_pair`] that a crash cut short. Without a pending state there
/// is nothing to do. With one, `data_is_pending(pending_bytes)` says whether `data` already holds
/// the data that state describes (the save got past step 2): then the pending state replaces
/// `state`, otherwise it is removed and the old pair stands. Returns whether it changed anything.
pub fn settle_pair(
    state: &Path,
    data_is_pending: impl FnOnce(&[u8]) -> io::Result<bool>,
) -> io::Result<bool> {
    let pending = pending_path(state);
    let bytes = match fs::read(&pending) {
        Ok(b) => b,
        Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(false),
        Err(e) => return Err(io::Error::new(e.kind(), format!("{}: {e}", pending.display()))),
    };
    if data_is_pending(&bytes)? {
        fs::rename(&pending, state)?;
    } else {
        fs::remove_file(&pending)?;
    }
    sync_dir(state)?;
    Ok(true)
}

/// Makes the renames in `path`'s directory durable.
fn sync_dir(path: &Path) -> io::Result<()> {
    match path.parent().filter(|d| !d.as_os_str().is_empty()) {
        Some(dir) => fs::File::open(dir)?.sync_all(),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_replaces_content_and_leaves_no_temp_file() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("a.json");
        write_atomic(&p, b"one").expect("write");
        write_atomic(&p, b"two").expect("write");
        assert_eq!(fs::read(&p).expect("read"), b"two");
        let names: Vec<_> =
            fs::read_dir(dir.path()).expect("ls").map(|e| e.expect("entry").file_name()).collect();
        assert_eq!(names.len(), 1, "{names:?}");
    }

    #[test]
    fn concurrent_writers_of_one_file_do_not_collide() {
        // Regression: the temp name was per process only, so two threads writing the same file
        // raced on one temp file and a rename failed.
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("shared.bin");
        std::thread::scope(|s| {
            for k in 0..8u8 {
                let p = &p;
                s.spawn(move || {
                    for _ in 0..20 {
                        write_atomic(p, &[k; 4096]).expect("write");
                    }
                });
            }
        });
        let b = fs::read(&p).expect("read");
        assert!(b.len() == 4096 && b.iter().all(|&x| x == b[0]), "torn file");
    }

    #[test]
    fn failed_fill_keeps_old_file() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("a.bin");
        write_atomic(&p, b"old").expect("write");
        let err = write_atomic_with(&p, |_| Err(io::Error::other("boom")));
        assert!(err.is_err());
        assert_eq!(fs::read(&p).expect("read"), b"old");
    }

    /// A pair at step 1, then the files a save of step 2 leaves when it stops after `stage`
    /// renames (0: pending state written; 1: data replaced too).
    fn cut_save(dir: &Path, stage: usize) -> (PathBuf, PathBuf) {
        let (data, state) = (dir.join("t.bin"), dir.join("t.json"));
        write_pair(&data, b"data 1", &state, b"state 1").expect("pair");
        write_atomic(&pending_path(&state), b"state 2").expect("pending");
        if stage >= 1 {
            write_atomic(&data, b"data 2").expect("data");
        }
        (data, state)
    }

    #[test]
    fn a_pair_write_leaves_two_files_and_nothing_pending() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (data, state) = (dir.path().join("t.bin"), dir.path().join("t.json"));
        write_pair(&data, b"d", &state, b"s").expect("pair");
        write_pair(&data, b"d2", &state, b"s2").expect("pair");
        assert_eq!(
            (fs::read(&data).expect("d"), fs::read(&state).expect("s")),
            (b"d2".to_vec(), b"s2".to_vec())
        );
        assert_eq!(fs::read_dir(dir.path()).expect("ls").count(), 2);
        assert!(!settle_pair(&state, |_| panic!("nothing is pending")).expect("settle"));
    }

    #[test]
    fn settling_a_cut_save_keeps_a_whole_pair() {
        for stage in [0, 1] {
            let dir = tempfile::tempdir().expect("tempdir");
            let (data, state) = cut_save(dir.path(), stage);
            // The loader's check: does the data belong to the pending state?
            let data_now = fs::read(&data).expect("data");
            let changed = settle_pair(&state, |p| Ok(p.last() == data_now.last())).expect("settle");
            assert!(changed);
            let want: (&[u8], &[u8]) =
                if stage == 0 { (b"data 1", b"state 1") } else { (b"data 2", b"state 2") };
            assert_eq!(fs::read(&data).expect("d"), want.0, "stage {stage}");
            assert_eq!(fs::read(&state).expect("s"), want.1, "stage {stage}");
            assert!(!pending_path(&state).exists());
        }
    }
}
