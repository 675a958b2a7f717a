//! End to end at toy size: expert episodes → dataset on disk → reopen and read back, plus the
//! rejection of damaged files.

use ec_data::dataset::{Dataset, META_FILE};
use ec_data::seeds::SeedDomain;
use ec_sim_push::rollout::{self, PolicyKind};
use ec_sim_push::{PushEnvConfig, Task};

fn collect(dir: &std::path::Path, task: Task, n: usize, episodes: usize) -> Vec<rollout::Recorded> {
    let mut cfg = PushEnvConfig::new(task, n);
    cfg.episode_len = 12;
    rollout::collect_dataset(
        &cfg,
        PolicyKind::Expert,
        episodes,
        3,
        4,
        dir,
        rollout::Existing::Refuse,
        None,
        |_| {},
    )
    .expect("collect");
    let seeds = rollout::seeds_for(SeedDomain::Demos, 3, episodes);
    let mut recs = Vec::new();
    rollout::run_episodes(&cfg, PolicyKind::Expert, &seeds, 2, None, |r| {
        recs.push(r);
        Ok(())
    })
    .expect("rerun");
    recs
}

#[test]
fn collected_dataset_round_trips_and_is_deterministic() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("demos");
    // The rerun uses a different batch size: results must not depend on batching.
    let recs = collect(&dir, Task::PushT, 2, 5);
    let ds = Dataset::open(&dir).expect("open");
    assert_eq!(ds.num_episodes(), 5);
    assert_eq!(ds.meta().env["task"], "push-t");
    for (i, r) in recs.iter().enumerate() {
        assert_eq!(ds.meta().episodes[i].seed, r.seed);
        assert_eq!(ds.meta().episodes[i].success, r.metrics.success);
        assert_eq!(ds.read_episode_f32("actions", i).expect("actions"), r.actions);
        assert_eq!(ds.read_episode_f32("states", i).expect("states"), r.states);
        assert_eq!(ds.read_episode_f32("goal_state", i).expect("goal"), r.goal_state);
        assert_eq!(ds.read_episode_f32("object_poses", i).expect("poses"), r.object_poses);
    }
    // Windows stream from the memory map: a slice of steps equals the same rows of the episode.
    let w = ds.read_f32("states", 2, 3..8).expect("window");
    let f = 3 * (3 + 3);
    assert_eq!(w, recs[2].states[3 * f..8 * f]);
}

fn open_err(dir: &std::path::Path, what: &str) -> String {
    match Dataset::open(dir) {
        Ok(_) => panic!("{what}: the damaged dataset opened"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn damaged_datasets_are_rejected_with_the_file_named() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("demos");
    collect(&dir, Task::PushCube, 1, 3);
    let shard = std::fs::read_dir(&dir)
        .expect("ls")
        .map(|e| e.expect("entry").path())
        .find(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .expect("a shard");
    let name = shard.file_name().expect("name").to_string_lossy().into_owned();
    let bytes = std::fs::read(&shard).expect("read");

    // Corrupted payload, same size.
    let mut bad = bytes.clone();
    let k = bad.len() - 10;
    bad[k] ^= 0x40;
    std::fs::write(&shard, &bad).expect("write");
    let e = open_err(&dir, "corruption detected");
    assert!(e.contains("checksum") && e.contains(&name), "{e}");

    // Truncated.
    std::fs::write(&shard, &bytes[..bytes.len() / 2]).expect("write");
    let e = open_err(&dir, "truncation detected");
    assert!(e.contains("truncated") && e.contains(&name), "{e}");

    // Metadata gone (a crash before the dataset was finished).
    std::fs::write(&shard, &bytes).expect("write");
    Dataset::open(&dir).expect("intact again");
    std::fs::remove_file(dir.join(META_FILE)).expect("rm");
    let e = open_err(&dir, "incomplete detected");
    assert!(e.contains("incomplete"), "{e}");
}
