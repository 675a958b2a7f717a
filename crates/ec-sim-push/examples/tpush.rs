//! Measures how a T-block turns when pushed at one contact (expert tuning aid).
//! `cargo run -p ec-sim-push --example tpush -- BX BY DX DY` pushes the T (at the origin, yaw 0)
//! at body point (BX, BY) along body direction (DX, DY).

use ec_sim_push::{PushEnv, PushEnvConfig, Task};
use glam::DVec3;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let a: Vec<f64> = std::env::args().skip(1).map(|s| s.parse()).collect::<Result<_, _>>()?;
    let [bx, by, dx, dy] = a[..] else { return Err("need BX BY DX DY".into()) };
    let mut env = PushEnv::new(PushEnvConfig::new(Task::PushT, 1))?;
    let (x0, y0) = (0.05, 0.1);
    env.reset_with_layout(0, &[(x0, y0, 0.0)])?;
    let f = env.pusher_footprint();
    let d = glam::DVec2::new(dx, dy).normalize();
    let support = d.x.abs() * f[0] + d.y.abs() * f[1];
    let start = glam::DVec2::new(x0 + bx, y0 + by) - d * (support + 0.03);
    // Approach from far away along -d.
    let far = start - d * 0.1;
    for target in [far, start] {
        for _ in 0..6 {
            let e = env.ee_pos();
            let v = (DVec3::new(target.x, target.y, 1.0525) - e) / 0.125;
            env.step(&[v.x as f32, v.y as f32, v.z as f32])?;
        }
    }
    let p0 = env.object_poses()[0];
    println!("start T ({:.3},{:.3}) yaw {:.3}", p0.pos[0], p0.pos[1], p0.yaw);
    for k in 0..6 {
        let e = env.ee_pos();
        let t = glam::DVec2::new(e.x, e.y) + d * 0.02;
        let v = (DVec3::new(t.x, t.y, 1.0525) - e) / 0.125;
        env.step(&[v.x as f32, v.y as f32, v.z as f32])?;
        let p = env.object_poses()[0];
        println!("push {k}: T ({:.3},{:.3}) yaw {:.3}", p.pos[0], p.pos[1], p.yaw);
    }
    Ok(())
}
