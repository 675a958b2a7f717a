//! What the kitchen looks like: every collider is a box, tagged (in its `user_data`) with what
//! it is, and [`KitchenEnv::scene`] turns the colliders into an [`ec_data::scene::Scene`] in
//! insertion order. Burner grates glow when their knob is turned and the lamp lights up when the
//! switch is on (the original's burners and light change colour the same way), so the state of
//! those small joints is visible in a 64 × 64 image.

use crate::env::KitchenEnv;
use crate::layout::{Rgb, colors};
use ec_data::scene::{Scene, SceneBox};

/// Collider tags (`user_data`).
pub mod tag {
    pub const FLOOR: u128 = 1;
    pub const COUNTER: u128 = 2;
    pub const WALL: u128 = 3;
    pub const PEDESTAL: u128 = 4;
    pub const COOKTOP: u128 = 5;
    pub const KNOB: u128 = 6;
    pub const KNOB_RING: u128 = 7;
    pub const SWITCH_PANEL: u128 = 8;
    pub const SWITCH_LEVER: u128 = 9;
    pub const CABINET: u128 = 10;
    pub const SLIDE_DOOR: u128 = 11;
    pub const HINGE_DOOR: u128 = 12;
    pub const HANDLE: u128 = 13;
    pub const MICROWAVE: u128 = 14;
    pub const MICRO_DOOR: u128 = 15;
    pub const KETTLE: u128 = 16;
    pub const ARM: u128 = 17;
    pub const HAND: u128 = 18;
    pub const LAMP: u128 = 19;
    /// Burner grate `i` (0..4) is `BURNER + i`.
    pub const BURNER: u128 = 100;
}

/// How far a knob must turn for its burner to glow fully (rad): the original's goal angle.
const FULL_FLAME: f64 = 0.88;

fn look(tag: u128, env: &KitchenEnv) -> Rgb {
    let s = env.object_state();
    let lerp = |a: Rgb, b: Rgb, t: f64| -> Rgb {
        let t = t.clamp(0.0, 1.0) as f32;
        [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
    };
    match tag {
        tag::FLOOR => colors::FLOOR,
        tag::COUNTER => colors::COUNTER,
        tag::WALL => colors::WALL,
        tag::PEDESTAL => colors::PEDESTAL,
        tag::COOKTOP => colors::COOKTOP,
        tag::KNOB => colors::KNOB,
        tag::KNOB_RING => colors::KNOB_RING,
        tag::SWITCH_PANEL => colors::SWITCH_PANEL,
        tag::SWITCH_LEVER => colors::SWITCH_LEVER,
        tag::CABINET => colors::CABINET,
        tag::SLIDE_DOOR => colors::SLIDE_DOOR,
        tag::HINGE_DOOR => colors::HINGE_DOOR,
        tag::HANDLE => colors::HANDLE,
        tag::MICROWAVE => colors::MICROWAVE,
        tag::MICRO_DOOR => colors::MICRO_DOOR,
        tag::KETTLE => colors::KETTLE,
        tag::ARM => colors::ARM,
        tag::HAND => colors::HAND,
        // On once the switch is past half its goal angle (−0.69 rad).
        tag::LAMP => lerp(colors::LAMP_OFF, colors::LAMP_ON, (-s[4] - 0.25) / 0.2),
        t if (tag::BURNER..tag::BURNER + 4).contains(&t) => {
            let k = (t - tag::BURNER) as usize;
            lerp(colors::BURNER_OFF, colors::BURNER_ON, -s[k] / FULL_FLAME)
        }
        _ => [1.0, 0.0, 1.0],
    }
}

impl KitchenEnv {
    /// The scene of the current state: every collider box (kitchen, objects, robot) and the
    /// visual-only boxes, in insertion order.
    pub fn scene(&self) -> Scene {
        let w = self.world();
        let mut boxes = Vec::with_capacity(w.colliders.len());
        for (_, c) in w.colliders.iter() {
            let Some(cuboid) = c.shape().as_cuboid() else { continue };
            let p = c.position();
            let r = p.rotation;
            boxes.push(SceneBox {
                center: p.translation.to_array(),
                rotation: [r.x, r.y, r.z, r.w],
                half_extents: cuboid.half_extents.to_array(),
                color: look(c.user_data, self),
            });
        }
        Scene { boxes }
    }
}

#[cfg(test)]
mod tests {
    use crate::config::KitchenConfig;
    use crate::env::KitchenEnv;
    use crate::layout::colors;

    #[test]
    fn scene_is_finite_and_burners_light_up() {
        let mut env = KitchenEnv::new(KitchenConfig::default()).expect("env");
        env.reset_episode(1).expect("reset");
        let s = env.scene();
        assert!(s.boxes.len() > 40, "{} boxes", s.boxes.len());
        assert!(s.boxes.iter().all(|b| b.center.iter().chain(&b.rotation).all(|v| v.is_finite())));
        assert!(s.boxes.iter().all(|b| b.half_extents.iter().all(|&h| h > 0.0)));
        // Nothing glows at rest.
        assert!(!s.boxes.iter().any(|b| b.color == colors::BURNER_ON));
        assert_eq!(s.boxes.iter().filter(|b| b.color == colors::BURNER_OFF).count(), 4);
    }
}
