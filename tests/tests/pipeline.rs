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
        rollout::ExpertSetup::PLAIN,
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
    rollout::run_episodes(
        &cfg,
        PolicyKind::Expert,
        rollout::ExpertSetup::PLAIN,
        &seeds,
        2,
        None,
        |r| {
            recs.push(r);
            Ok(())
        },
    )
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

#[test]
fn collect_with_images_stores_every_view_of_every_step_and_the_goal() {
    ec_integration_tests::private_runtime_dir();
    let tmp = tempfile::tempdir().expect("tempdir");
    let dir = tmp.path().join("imgs");
    let mut cfg = PushEnvConfig::new(Task::PushCube, 2);
    cfg.episode_len = 5;
    let mut r = ec_render::Renderer::new(ec_render::RendererOptions::paper(32)).expect("renderer");
    rollout::collect_dataset(
        &cfg,
        PolicyKind::Random,
        rollout::ExpertSetup::PLAIN,
        3,
        1,
        2,
        &dir,
        rollout::Existing::Refuse,
        Some(&mut r),
        |_| {},
    )
    .expect("collect");
    let ds = Dataset::open(&dir).expect("open");
    assert_eq!(ds.field_spec("images").expect("images").shape, vec![2, 3, 32, 32]);
    assert_eq!(ds.meta().extra["images"]["views"][1], "side");
    let imgs = ds.read_episode_u8("images", 1).expect("read");
    assert_eq!(imgs.len(), 5 * 2 * 3 * 32 * 32);
    let goal = ds.read_episode_u8("goal_images", 1).expect("goal");
    assert_eq!(goal.len(), 2 * 3 * 32 * 32);
    // The first frame shows the arm at its default pose, the goal image shows it pulled back.
    assert_ne!(&imgs[..goal.len()], goal.as_slice());
}
