use ec_kitchen::expert::{Expert, ExpertParams};
use ec_kitchen::{KitchenConfig, KitchenEnv};
fn main() {
    let seed = 1;
    let mut cfg = KitchenConfig::default();
    if let Ok(v) = std::env::var("ITERS") {
        cfg.physics.solver_iterations = v.parse().expect("iters");
    }
    if let Ok(v) = std::env::var("FF") {
        cfg.control.gains.finger_kp = v.parse().expect("ff");
    }
    let mut env = KitchenEnv::new(cfg).expect("env");
    env.reset_episode(seed).expect("reset");
    let mut ex = Expert::new(&env, seed, ExpertParams::default());
    while env.steps() < 24 {
        let a = ex.act(&env);
        env.step(&a).expect("step");
        let w = env.world();
        let fingers = env.robot().fingers;
        let mut n = 0;
        let mut depth = 0.0f32;
        for pair in w.narrow_phase.contact_pairs() {
            let b1 = w.colliders[pair.collider1].parent();
            let b2 = w.colliders[pair.collider2].parent();
            let is_f = |b: Option<rapier3d::prelude::RigidBodyHandle>| {
                b.map(|b| fingers.contains(&b)).unwrap_or(false)
            };
            if is_f(b1) || is_f(b2) {
                for m in pair.manifolds() {
                    for c in &m.points {
                        n += 1;
                        depth = depth.min(c.dist);
                    }
                }
            }
        }
        if env.steps() == 19 || env.steps() == 20 {
            for (_, c) in w.colliders.iter() {
                let b = c.parent();
                if b.map(|b| fingers.contains(&b)).unwrap_or(false) || c.user_data == 16 {
                    let a = c.compute_aabb();
                    println!("  tag {} aabb {:?} {:?}", c.user_data, a.mins, a.maxs);
                }
            }
            for pair in w.narrow_phase.contact_pairs() {
                let (t1, t2) =
                    (w.colliders[pair.collider1].user_data, w.colliders[pair.collider2].user_data);
                if t1 == 18 || t2 == 18 {
                    let d: Vec<f32> = pair
                        .manifolds()
                        .iter()
                        .flat_map(|m| m.points.iter().map(|p| p.dist))
                        .collect();
                    let solver: Vec<usize> =
                        pair.manifolds().iter().map(|m| m.data.solver_contacts.len()).collect();
                    println!(
                        "  pair tags {} {} active {} dists {:?} solver {:?}",
                        t1,
                        t2,
                        pair.has_any_active_contact(),
                        d,
                        solver
                    );
                }
            }
        }
        println!(
            "t={} fingers {:?} finger contacts {} min dist {:.4} {}",
            env.steps(),
            &env.robot_q()[7..],
            n,
            depth,
            ex.debug_phase()
        );
    }
}
