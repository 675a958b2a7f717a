//! Diagnostic: roll out a ground-truth policy on a few evaluation episodes of PushCube and,
//! at every visited state, print the policy's action beside the scripted expert's.
//!
//! `cargo run -p ec-diffusion --example mpc_probe -- POLICY_DIR OBJECTS [EPISODES]`

use candle_core::Device;
use ec_data::seeds::SeedDomain;
use ec_diffusion::policy::Policy;
use ec_sim_push::expert::{Expert, ExpertParams};
use ec_sim_push::{PushEnv, PushEnvConfig, Task};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(pdir), Some(n)) = (args.get(1), args.get(2)) else {
        return Err("usage: mpc_probe POLICY_DIR OBJECTS [EPISODES]".into());
    };
    let n: usize = n.parse()?;
    let eps: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(3);
    let policy = Policy::load(pdir.as_ref(), &Device::Cpu)?;
    let seeds = ec_sim_push::rollout::seeds_for(SeedDomain::Eval, 0, eps);
    for &seed in &seeds {
        let mut env = PushEnv::new(PushEnvConfig::new(Task::PushCube, n))?;
        env.reset(seed)?;
        let mut expert = Expert::new(&env, seed, ExpertParams::default());
        let goal = env.goal_entity_state();
        println!("episode seed {seed}: goal {:?}", &goal);
        for t in 0..env.config().episode_len {
            let s = env.entity_state();
            let a = policy.act(&s, &goal, t as u64)?;
            let e = expert.act(&env);
            let ee = env.ee_pos();
            println!(
                "t={t:2} ee ({:+.3},{:+.3},{:.3}) obj {:+.3?} policy {:+.2?} expert {:+.2?}",
                ee.x,
                ee.y,
                ee.z,
                &s[s.len() / (n + 1)..s.len() / (n + 1) + 2],
                a,
                e
            );
            env.step(&a)?;
        }
    }
    Ok(())
}
