use ec_sim_push::panda::{self, PandaKinematics};
use glam::DVec3;
fn main() {
    let kin = PandaKinematics::new(DVec3::new(0.0, 0.0, 0.80));
    let mut best = (1e9, [0.0; 7]);
    for i in 0..60 {
        for j in 0..60 {
            for k in 0..80 {
                let q2 = -1.7 + 3.4 * i as f64 / 59.0;
                let q4 = -3.0 + 2.9 * j as f64 / 59.0;
                let q6 = 0.0 + 3.7 * k as f64 / 79.0;
                let q = [0.0, q2, 0.0, q4, 0.0, q6, 0.785];
                let f = kin.forward(&q);
                let z = f.grip_site.matrix3.z_axis;
                let p = f.grip_site.translation;
                let cost =
                    (z - DVec3::X).length() * 2.0 + (p - DVec3::new(0.50, 0.0, 1.25)).length();
                if cost < best.0 {
                    best = (cost, q);
                }
            }
        }
    }
    let f = kin.forward(&best.1);
    println!(
        "best {:?} cost {} grip {:?} x {:?} y {:?} z {:?}",
        best.1,
        best.0,
        f.grip_site.translation,
        f.grip_site.matrix3.x_axis,
        f.grip_site.matrix3.y_axis,
        f.grip_site.matrix3.z_axis
    );
}
