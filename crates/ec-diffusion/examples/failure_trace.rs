//! Diagnostic: which cube does a policy push, step by step? Rolls out a ground-truth policy (or
//! the scripted expert, `expert`, `expert-nearest` or `expert-nearest-fresh` (the
//! `ObjectOrder` of that name) in place of the policy directory) on evaluation episodes of
//! PushCube and prints, per episode, the run-length sequence of pushed cubes (the cube that
//! moved most in a step, if it moved more than 2 mm), how often the pushing switched away from
//! a cube that was not yet at its goal ("abandonments"), and the final distances.
//!
//! `cargo run -p ec-diffusion --example failure_trace -- POLICY_DIR|expert|expert-nearest|
//! expert-nearest-fresh OBJECTS [EPISODES]`

use candle_core::Device;
use ec_data::seeds::SeedDomain;
use ec_diffusion::policy::Policy;
use ec_sim_push::env::ObjectPose;
use ec_sim_push::expert::{Expert, ExpertParams, ObjectOrder};
use ec_sim_push::{PushEnv, PushEnvConfig, Task};

const MOVED: f64 = 0.002;
const AT_GOAL: f64 = 0.04;

/// Distance in the table plane (metres).
fn xy_dist(a: &ObjectPose, b: &ObjectPose) -> f64 {
    ((a.pos[0] - b.pos[0]).powi(2) + (a.pos[1] - b.pos[1]).powi(2)).sqrt()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let (Some(pdir), Some(n)) = (args.get(1), args.get(2)) else {
        return Err(
            "usage: failure_trace POLICY_DIR|expert|expert-nearest|expert-nearest-fresh OBJECTS \
             [EPISODES]"
                .into(),
        );
    };
    let n: usize = n.parse()?;
    let eps: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(96);
    let (order, policy) = match pdir.as_str() {
        "expert" => (ObjectOrder::Random, None),
        "expert-nearest" => (ObjectOrder::Nearest, None),
        "expert-nearest-fresh" => (ObjectOrder::NearestFresh, None),
        _ => (ObjectOrder::Random, Some(Policy::load(pdir.as_ref(), &Device::Cpu)?)),
    };
    let seeds = ec_sim_push::rollout::seeds_for(SeedDomain::Eval, 0, eps);
    // `TRACE_EP=k` also prints every step of episode k.
    let trace: Option<usize> = std::env::var("TRACE_EP").ok().and_then(|v| v.parse().ok());
    let (mut tot, mut ok) = ([0usize; 2], [0usize; 2]);
    let mut aband = [0usize; 2];
    for (k, &seed) in seeds.iter().enumerate() {
        let mut env = PushEnv::new(PushEnvConfig::new(Task::PushCube, n))?;
        env.reset(seed)?;
        let mut expert = Expert::new(&env, seed, ExpertParams { order, ..ExpertParams::default() });
        let goal = env.goal_entity_state();
        let goals: Vec<_> = (0..n).map(|j| env.goal_pose(j)).collect();
        if trace == Some(k) {
            for (j, g) in goals.iter().enumerate() {
                println!("  goal {j}: ({:+.3},{:+.3})", g.pos[0], g.pos[1]);
            }
        }
        let dist = |env: &PushEnv, j: usize| xy_dist(&env.object_poses()[j], &goals[j]);
        let mut runs: Vec<(usize, usize)> = Vec::new();
        let mut abandon = 0;
        let mut prev = env.object_poses();
        for t in 0..env.config().episode_len {
            let a = match &policy {
                Some(p) => p.act(&env.entity_state(), &goal, t as u64)?,
                None => expert.act(&env).to_vec(),
            };
            if trace == Some(k) {
                let e = env.ee_pos();
                let o: Vec<String> = env
                    .object_poses()
                    .iter()
                    .map(|p| format!("({:+.3},{:+.3},{:.3})", p.pos[0], p.pos[1], p.pos[2]))
                    .collect();
                println!(
                    "  t{t:3} ee ({:+.3},{:+.3}) a ({:+.2},{:+.2},{:+.2}) objs {}",
                    e.x,
                    e.y,
                    a[0],
                    a[1],
                    a[2],
                    o.join(" ")
                );
            }
            env.step(&a)?;
            let now = env.object_poses();
            let (j, d) = (0..n)
                .map(|j| (j, xy_dist(&now[j], &prev[j])))
                .fold((0, 0.0), |b, x| if x.1 > b.1 { x } else { b });
            prev = now;
            if d < MOVED {
                continue;
            }
            match runs.last_mut() {
                Some((c, len)) if *c == j => *len += 1,
                last => {
                    if let Some((c, _)) = last
                        && dist(&env, *c) > AT_GOAL
                    {
                        abandon += 1;
                    }
                    runs.push((j, 1));
                }
            }
        }
        let m = env.metrics();
        let s = usize::from(m.success);
        tot[s] += 1;
        aband[s] += abandon;
        ok[s] += usize::from(abandon == 0);
        let seq: Vec<String> = runs.iter().map(|(c, l)| format!("{c}:{l}")).collect();
        let fin: Vec<String> = (0..n).map(|j| format!("{:.3}", dist(&env, j))).collect();
        println!(
            "ep {k:2} {} abandon {abandon} final [{}] pushes {}",
            if s == 1 { "ok  " } else { "FAIL" },
            fin.join(" "),
            seq.join(" ")
        );
    }
    for (s, name) in [(1, "successes"), (0, "failures")] {
        if tot[s] > 0 {
            println!(
                "{name}: {} episodes, mean abandonments {:.2}, none in {}",
                tot[s],
                aband[s] as f64 / tot[s] as f64,
                ok[s]
            );
        }
    }
    Ok(())
}
