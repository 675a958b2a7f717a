//! Expert evaluation without xtask: `cargo run -p ec-kitchen --example eval -- EPISODES`.
use ec_data::metrics::MetricsSummary;
use ec_data::seeds::SeedDomain;
use ec_kitchen::KitchenConfig;
use ec_kitchen::rollout::{PolicyKind, run_episodes, seeds_for};
fn main() {
    let n: usize = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(20);
    let seeds = seeds_for(SeedDomain::Eval, 0, n);
    let mut m = Vec::new();
    let mut per_task = std::collections::BTreeMap::<String, (usize, usize)>::new();
    let t0 = std::time::Instant::now();
    run_episodes(&KitchenConfig::default(), PolicyKind::Expert, &seeds, 8, None, |r| {
        m.push(r.metrics);
        for (i, t) in ec_kitchen::ALL_TASKS.iter().enumerate() {
            if r.tasks[i] > 0.0 {
                let e = per_task.entry(t.name().to_string()).or_default();
                e.0 += 1;
                let last = &r.completed[(r.len - 1) * 7..r.len * 7];
                let _ = last;
            }
        }
        Ok(())
    })
    .expect("run");
    let s = MetricsSummary::from_episodes(&m).expect("some");
    println!("{} episodes in {:.1}s: {}", n, t0.elapsed().as_secs_f64(), s.to_table());
}
