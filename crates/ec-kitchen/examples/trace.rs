//! One expert episode, step by step: `cargo run -p ec-kitchen --example trace -- SEED [every]`.
use ec_kitchen::expert::{Expert, ExpertParams};
use ec_kitchen::{KitchenConfig, KitchenEnv};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let seed: u64 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(1);
    let every: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(1);
    let mut env = KitchenEnv::new(KitchenConfig::default()).expect("env");
    env.reset_episode(seed).expect("reset");
    let mut ex = Expert::new(&env, seed, ExpertParams::default());
    println!("tasks {:?} order {:?}", env.tasks(), ex.order());
    let t0 = std::time::Instant::now();
    while !env.is_done() {
        let a = ex.act(&env);
        env.step(&a).expect("step");
        if env.steps().is_multiple_of(every) {
            let (g, _) = env.grip_site();
            let s = env.object_state();
            println!(
                "t={:3} task={:?} {} grip=({:.3},{:.3},{:.3}) fing=({:.3},{:.3}) knobs=[{:.2},{:.2}] sw={:.2} sl={:.2} hg={:.2} mw={:.2} k=({:.2},{:.2},{:.2}) done={:?}",
                env.steps(),
                ex.current_task(),
                ex.debug_phase(),
                g.x,
                g.y,
                g.z,
                env.robot_q()[7],
                env.robot_q()[8],
                s[1],
                s[3],
                s[4],
                s[5],
                s[7],
                s[8],
                s[9],
                s[10],
                s[11],
                env.completed()
            );
        }
    }
    println!(
        "{:?} steps {} completed {:?} in {:?}",
        env.metrics(),
        env.steps(),
        env.completed(),
        t0.elapsed()
    );
}
