use ec_sim_push::panda::{self, PandaKinematics};
use glam::{DQuat, DVec3};
fn main() {
    let kin = PandaKinematics::new(DVec3::new(0.0, 0.0, 0.80));
    let f = kin.forward(&panda::DEFAULT_Q);
    println!(
        "default grip {:?}\n x {:?}\n y {:?}\n z {:?}",
        f.grip_site.translation,
        f.grip_site.matrix3.x_axis,
        f.grip_site.matrix3.y_axis,
        f.grip_site.matrix3.z_axis
    );
    let down_y = DQuat::from_rotation_x(std::f64::consts::PI);
    let down_x = DQuat::from_rotation_z(std::f64::consts::FRAC_PI_2) * down_y;
    let front = DQuat::from_rotation_y(-std::f64::consts::FRAC_PI_2) * down_y;
    let rest = panda::DEFAULT_Q;
    let front2 = front * DQuat::from_rotation_z(std::f64::consts::PI);
    let p45 = DQuat::from_rotation_y(-std::f64::consts::FRAC_PI_4) * down_y;
    let p60 = DQuat::from_rotation_y(-std::f64::consts::FRAC_PI_3) * down_y;
    let opts = panda::IkOptions { max_iters: 500, q_rest: rest, ..Default::default() };
    let targets: Vec<(&str, DVec3, DQuat)> = vec![
        ("home", DVec3::new(0.30, 0.0, 1.12), down_y),
        ("knob1", DVec3::new(0.35, -0.40, 0.93), down_y),
        ("knob4", DVec3::new(0.35, -0.13, 0.93), down_y),
        ("kettleBL", DVec3::new(0.52, 0.04, 1.10), down_x),
        ("kettleTL", DVec3::new(0.74, 0.04, 1.10), down_x),
        ("kettleTLhigh", DVec3::new(0.74, 0.04, 1.20), down_x),
        ("switch", DVec3::new(0.603, -0.48, 1.095), down_y),
        ("slide0", DVec3::new(0.64, -0.46, 1.38), front),
        ("slide0-45", DVec3::new(0.64, -0.46, 1.38), p45),
        ("slide1-45", DVec3::new(0.64, -0.09, 1.38), p45),
        ("hinge0-45", DVec3::new(0.645, 0.425, 1.42), p45),
        ("hingeopen-45", DVec3::new(0.376, 0.164, 1.42), DQuat::from_rotation_z(1.3) * p45),
        ("hingeopen-60", DVec3::new(0.376, 0.164, 1.42), DQuat::from_rotation_z(1.3) * p60),
        ("micro0-45", DVec3::new(0.465, 0.38, 1.06), p45),
        ("microopen-45", DVec3::new(0.17, 0.52, 1.06), DQuat::from_rotation_z(-0.75) * p45),
        ("microhalf-45", DVec3::new(0.30, 0.45, 1.06), DQuat::from_rotation_z(-0.4) * p45),
        ("slide1b-2", DVec3::new(0.64, -0.09, 1.38), front2),
        ("hinge0-2", DVec3::new(0.645, 0.425, 1.42), front2),
        ("micro0-2", DVec3::new(0.465, 0.38, 1.06), front2),
        ("hingeopen-2", DVec3::new(0.376, 0.164, 1.42), DQuat::from_rotation_z(1.3) * front2),
        ("microopen-2", DVec3::new(0.17, 0.52, 1.06), DQuat::from_rotation_z(-0.75) * front2),
        ("slide1b", DVec3::new(0.64, -0.09, 1.38), front),
        ("slide1", DVec3::new(0.64, -0.16, 1.42), front),
        ("hinge0", DVec3::new(0.645, 0.425, 1.42), front),
        ("micro0", DVec3::new(0.465, 0.38, 1.06), front),
    ];
    for (name, p, r) in targets {
        let mut q = rest;
        let mut best = None;
        // walk there from home in small steps, as the expert would
        let start = kin.grip_site(&rest);
        for k in 1..=60 {
            let f = k as f64 / 60.0;
            let s = kin.solve_ik(&q, start.0.lerp(p, f), start.1.slerp(r, f), &opts);
            q = s.q;
            best = Some(s);
        }
        let s = best.expect("ik");
        println!(
            "{name:14} pos_err {:.4} rot_err {:.4} q {:?}",
            s.pos_err,
            s.rot_err,
            s.q.map(|v| (v * 100.0).round() / 100.0)
        );
    }
}
