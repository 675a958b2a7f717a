//! Expert evaluation with the per-task breakdown, without xtask:
//! `cargo run -p ec-kitchen --example breakdown -- [episodes] [seed] [batch]`.
//! The same episodes as `cargo xtask expert-eval --env kitchen --episodes N --seed S`; prints
//! the goals reached, the per-task table and, per failed task, its episode seed.
use ec_data::seeds::SeedDomain;
use ec_kitchen::KitchenConfig;
use ec_kitchen::expert::TaskOutcome;
use ec_kitchen::rollout::{self, PolicyKind};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let episodes: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(100);
    let seed: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(0);
    let batch: usize = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(16);
    let cfg = KitchenConfig::default();
    let seeds = rollout::seeds_for(SeedDomain::Eval, seed, episodes);
    let (mut recs, mut lens, mut goals) = (Vec::new(), Vec::new(), Vec::new());
    let t0 = std::time::Instant::now();
    rollout::run_episodes(&cfg, PolicyKind::Expert, &seeds, batch, None, |r| {
        let ex = r.expert.clone().unwrap_or_default();
        for t in &ex {
            if t.outcome != TaskOutcome::Completed {
                println!(
                    "episode {} seed {} len {}: {} {:?} (position {}, attempts {}, started {:?})",
                    lens.len(),
                    r.seed,
                    r.len,
                    t.task.name(),
                    t.outcome,
                    t.position,
                    t.attempts,
                    t.started_at
                );
            }
        }
        goals.push(r.metrics.tasks_completed.unwrap_or(0.0));
        lens.push(r.len);
        recs.push(ex);
        Ok(())
    })
    .expect("rollout");
    let n = goals.len() as f64;
    let mean = goals.iter().sum::<f64>() / n;
    let all = goals.iter().filter(|&&g| g >= 4.0).count();
    let ml = lens.iter().sum::<usize>() as f64 / n;
    println!(
        "{} episodes, seed {seed}: goals {mean:.3}, all 4 in {all}, mean len {ml:.1} ({:.0} s)",
        goals.len(),
        t0.elapsed().as_secs_f64()
    );
    println!(
        "{:<14} {:>4} {:>4} {:>5} {:>4} {:>4} {:>4} {:>12} {:>6} {:>6} {:>6}",
        "task", "req", "done", "rate", "1st", "2nd", "inc", "steps", "gaveup", "t/o-in", "t/o-ns"
    );
    for b in rollout::task_breakdown(&recs, &lens) {
        let st = b.steps_to_complete.map(|m| format!("{:.0}±{:.0}", m.mean, m.std));
        println!(
            "{:<14} {:>4} {:>4} {:>5.2} {:>4} {:>4} {:>4} {:>12} {:>6} {:>6} {:>6}",
            b.task,
            b.requested,
            b.completed,
            b.completion_rate,
            b.first_attempt,
            b.on_retry,
            b.incidental,
            st.unwrap_or_default(),
            b.failures.gave_up,
            b.failures.timeout_in_progress,
            b.failures.timeout_not_started
        );
    }
}
