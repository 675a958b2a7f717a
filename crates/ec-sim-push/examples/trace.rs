//! Prints one expert episode step by step (for debugging the experts).
//!
//! `cargo run -p ec-sim-push --example trace -- push-cube 2 5 [BASE_SEED]` runs evaluation episode 5
//! (of the evaluation stream with that base seed, default 0) with 2 cubes.

use ec_data::seeds::SeedDomain;
use ec_sim_push::expert::{Expert, ExpertParams};
use ec_sim_push::rollout::seeds_for;
use ec_sim_push::{PushEnv, PushEnvConfig, Task};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let task = Task::from_name(args.get(1).map(String::as_str).unwrap_or("push-cube"))?;
    let n: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(1);
    let idx: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(0);
    let base: u64 = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(0);
    let cfg = PushEnvConfig::new(task, n);
    let seed = seeds_for(SeedDomain::Eval, base, idx + 1)[idx];
    let mut env = PushEnv::new(cfg.clone())?;
    env.reset(seed)?;
    let mut ex = Expert::new(&env, seed, ExpertParams::default());
    println!("seed {seed:#x} order {:?}", ex.order());
    for j in 0..n {
        let g = env.goal_pose(j);
        println!("goal {j}: ({:.3}, {:.3}) yaw {:.2}", g.pos[0], g.pos[1], g.yaw);
    }
    for t in 0..cfg.episode_len {
        let a = ex.act(&env);
        let e = env.ee_pos();
        let objs: Vec<String> = env
            .object_poses()
            .iter()
            .map(|p| format!("({:.3},{:.3},{:.3} y{:.2})", p.pos[0], p.pos[1], p.pos[2], p.yaw))
            .collect();
        print!("cur {:?} ", ex.current());
        println!(
            "t{t:3} ee ({:.3},{:.3},{:.3}) a ({:.2},{:.2},{:.2}) {}",
            e.x,
            e.y,
            e.z,
            a[0],
            a[1],
            a[2],
            objs.join(" ")
        );
        env.step(&a)?;
    }
    println!("{:?}", env.metrics());
    Ok(())
}
