//! Development probe: tracking, timing, reachability.
use ec_kitchen::{KitchenConfig, KitchenEnv};
use std::time::Instant;

fn main() {
    let mut env = KitchenEnv::new(KitchenConfig::default()).expect("env");
    env.reset_episode(3).expect("reset");
    let q0 = env.robot_q();
    println!("home q {:?}", ec_kitchen::env::home_q());
    println!("q0 {:?}", q0);
    let (p, r) = env.grip_site();
    println!("grip {p:?} rot {r:?}");
    // FK vs physics link poses
    let fk = env.kinematics().forward(&env.arm_q());
    let lp = env.robot().link_poses(env.world());
    for i in 0..7 {
        println!("link{} fk {:?} phys {:?}", i + 1, fk.links[i + 1].translation, lp[i].translation);
    }
    let t0 = Instant::now();
    for _ in 0..10 {
        env.step(&[0.0; 9]).expect("step");
    }
    println!(
        "10 zero steps {:?}, q drift {:?}",
        t0.elapsed(),
        env.robot_q().iter().zip(q0.iter()).map(|(a, b)| a - b).collect::<Vec<_>>()
    );
    let q1 = env.robot_q();
    let t0 = Instant::now();
    for _ in 0..5 {
        env.step(&[0.5, 0.0, 0.0, 0.0, 0.0, 0.0, -0.5, -1.0, -1.0]).expect("step");
    }
    let q2 = env.robot_q();
    println!(
        "5 steps {:?}: dq {:?}",
        t0.elapsed(),
        q2.iter().zip(q1.iter()).map(|(a, b)| a - b).collect::<Vec<_>>()
    );
    println!("obj {:?}", env.object_state());
}
