//! The seven FrankaKitchen subtasks and the original's success test (`kitchen_multitask_v0`:
//! `OBS_ELEMENT_INDICES`, `OBS_ELEMENT_GOALS`, `BONUS_THRESH = 0.3`).
//!
//! A task is done when the Euclidean distance between its object's joint state and its goal is
//! below 0.3. Tasks can be done in any order; once done a task is removed from the episode's
//! list (so undoing it later does not count against it), and the episode ends when the list is
//! empty.
//!
//! # Object state (16 values, after the 9 robot joint positions in the observation)
//!
//! | index | value | unit | task |
//! |---|---|---|---|
//! | 0..4 | knob angles, burners bottom-right, bottom-left, top-right, top-left | rad | 1: bottom burner, 3: top burner |
//! | 4 | light-switch angle | rad | light switch |
//! | 5 | sliding-door position | m | slide cabinet |
//! | 6, 7 | left and right hinge-door angles | rad | hinge cabinet |
//! | 8 | microwave-door angle | rad | microwave |
//! | 9..16 | kettle `x, y, z, qw, qx, qy, qz` in the original's frame | m, - | kettle |
//!
//! Goals are the original's numbers. Mapping to our geometry (deviations in
//! `docs/ARCHITECTURE.md`): our joints have the original's ranges and signs, so angles and the
//! slide position are compared directly; the original's burner and light-switch elements have a
//! second, nearly constant coordinate (goal −0.01 / −0.05) that our 1-DoF knobs and switch do
//! not have, so it is left out of the distance. The kettle's pose is expressed in the original's
//! frame through the similarity [`kettle_to_original`], which maps our bottom-left burner to the
//! original's kettle start and our top-left burner to the original's kettle goal.

use crate::layout::{BURNER_TOP, BURNERS};
use glam::{DQuat, DVec3};
use serde::{Deserialize, Serialize};

/// Success threshold on the Euclidean distance to the goal (`BONUS_THRESH`).
pub const SUCCESS_THRESHOLD: f64 = 0.3;
/// Length of the object state vector.
pub const OBJECT_STATE_DIM: usize = 16;

/// One subtask.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Task {
    BottomBurner,
    TopBurner,
    LightSwitch,
    SlideCabinet,
    HingeCabinet,
    Microwave,
    Kettle,
}

/// All tasks in the original's order (`ALL_TASKS`); a task's index here is its one-hot index.
pub const ALL_TASKS: [Task; 7] = [
    Task::BottomBurner,
    Task::TopBurner,
    Task::LightSwitch,
    Task::SlideCabinet,
    Task::HingeCabinet,
    Task::Microwave,
    Task::Kettle,
];

impl Task {
    /// The original's name.
    pub fn name(self) -> &'static str {
        match self {
            Task::BottomBurner => "bottom burner",
            Task::TopBurner => "top burner",
            Task::LightSwitch => "light switch",
            Task::SlideCabinet => "slide cabinet",
            Task::HingeCabinet => "hinge cabinet",
            Task::Microwave => "microwave",
            Task::Kettle => "kettle",
        }
    }

    /// Index in [`ALL_TASKS`].
    pub fn index(self) -> usize {
        ALL_TASKS.iter().position(|&t| t == self).expect("every task is in ALL_TASKS")
    }

    /// Indices of the task's element in the object state.
    pub fn state_indices(self) -> std::ops::Range<usize> {
        match self {
            Task::BottomBurner => 1..2,
            Task::TopBurner => 3..4,
            Task::LightSwitch => 4..5,
            Task::SlideCabinet => 5..6,
            Task::HingeCabinet => 6..8,
            Task::Microwave => 8..9,
            Task::Kettle => 9..16,
        }
    }

    /// The goal of the task's element (`OBS_ELEMENT_GOALS`, mapped as in the module docs).
    pub fn goal(self) -> &'static [f64] {
        match self {
            Task::BottomBurner => &[-0.88],
            Task::TopBurner => &[-0.92],
            Task::LightSwitch => &[-0.69],
            Task::SlideCabinet => &[0.37],
            Task::HingeCabinet => &[0.0, 1.45],
            Task::Microwave => &[-0.75],
            Task::Kettle => &KETTLE_GOAL,
        }
    }

    /// Euclidean distance of the task's element of `object_state` to its goal.
    pub fn distance(self, object_state: &[f64]) -> f64 {
        let el = &object_state[self.state_indices()];
        el.iter().zip(self.goal()).map(|(a, b)| (a - b).powi(2)).sum::<f64>().sqrt()
    }

    /// Whether the task counts as done in `object_state` (distance < 0.3).
    pub fn is_done(self, object_state: &[f64]) -> bool {
        self.distance(object_state) < SUCCESS_THRESHOLD
    }
}

/// The kettle goal of the original: position on the top-left burner and orientation
/// `(qw, qx, qy, qz)`.
pub const KETTLE_GOAL: [f64; 7] = [-0.23, 0.75, 1.62, 0.99, 0.0, 0.0, -0.06];
/// The original's kettle position at the start of an episode, used with the goal to pin the
/// frame map; its x is set to the goal's so that the map is a pure similarity.
pub const KETTLE_START_ORIGINAL: [f64; 3] = [-0.23, 0.35, 1.62];

/// The kettle's rest orientation in the original (`KETTLE_GOAL`'s quaternion, normalised).
fn original_rest_quat() -> DQuat {
    DQuat::from_xyzw(KETTLE_GOAL[4], KETTLE_GOAL[5], KETTLE_GOAL[6], KETTLE_GOAL[3]).normalize()
}

/// Our kettle pose (position of the bottom centre, orientation) → the original's 7-D kettle
/// element `[x, y, z, qw, qx, qy, qz]`.
///
/// Position: `start + s · Rz(90°) · (p − p_bottom_left)` with `s = 0.40 / d`, where `d` is our
/// distance between the bottom-left and top-left burners and 0.40 m the original's; so the
/// bottom-left burner maps to the original's start and the top-left burner to its goal (the
/// robot faces +y in the original, +x here). Orientation: the original's rest orientation
/// composed with ours (ours is the identity at rest), the sign chosen with `qw ≥ 0`.
pub fn kettle_to_original(pos: DVec3, rot: DQuat) -> [f64; 7] {
    let bl = DVec3::new(BURNERS[1][0] as f64, BURNERS[1][1] as f64, BURNER_TOP as f64);
    let tl = DVec3::new(BURNERS[3][0] as f64, BURNERS[3][1] as f64, BURNER_TOP as f64);
    let s = 0.40 / (tl - bl).length();
    let d = pos - bl;
    // Rz(+90°): our +x (away from the robot) is the original's +y.
    let r = DVec3::new(-d.y, d.x, d.z) * s;
    let p = DVec3::from_array(KETTLE_START_ORIGINAL) + r;
    let mut q = (original_rest_quat() * rot).normalize();
    if q.w < 0.0 {
        q = -q;
    }
    [p.x, p.y, p.z, q.w, q.x, q.y, q.z]
}

/// A set of tasks as the original's one-hot vector over [`ALL_TASKS`].
pub fn one_hot(tasks: &[Task]) -> [f32; 7] {
    let mut v = [0.0; 7];
    for t in tasks {
        v[t.index()] = 1.0;
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rest_state() -> [f64; OBJECT_STATE_DIM] {
        let mut s = [0.0; OBJECT_STATE_DIM];
        let bl = DVec3::new(BURNERS[1][0] as f64, BURNERS[1][1] as f64, BURNER_TOP as f64);
        s[9..16].copy_from_slice(&kettle_to_original(bl, DQuat::IDENTITY));
        s
    }

    #[test]
    fn nothing_is_done_at_rest() {
        let s = rest_state();
        for t in ALL_TASKS {
            assert!(!t.is_done(&s), "{} done at rest (distance {})", t.name(), t.distance(&s));
        }
        // Hand-computed distances at rest: |0 − (−0.88)| = 0.88, ‖(0,0) − (0,1.45)‖ = 1.45.
        assert!((Task::BottomBurner.distance(&s) - 0.88).abs() < 1e-12);
        assert!((Task::HingeCabinet.distance(&s) - 1.45).abs() < 1e-12);
        // The kettle starts 0.40 m (in the original's frame) from its goal, plus 0.008 from
        // normalising the rest quaternion: the start–goal distance of the original.
        assert!((Task::Kettle.distance(&s) - 0.40).abs() < 1e-3, "{}", Task::Kettle.distance(&s));
    }

    #[test]
    fn success_test_against_hand_computed_states() {
        let mut s = rest_state();
        // Bottom burner: −0.6 is 0.28 from −0.88 (done), −0.55 is 0.33 (not done).
        s[1] = -0.6;
        assert!(Task::BottomBurner.is_done(&s));
        s[1] = -0.55;
        assert!(!Task::BottomBurner.is_done(&s));
        // Top burner is knob 4 (index 3), not knob 2.
        assert!(!Task::TopBurner.is_done(&s));
        s[3] = -1.2; // 0.28 from −0.92
        assert!(Task::TopBurner.is_done(&s));
        // Light switch: −0.40 is 0.29 away.
        s[4] = -0.40;
        assert!(Task::LightSwitch.is_done(&s));
        // Slide: 0.08 is 0.29 away; 0.06 is 0.31 away.
        s[5] = 0.06;
        assert!(!Task::SlideCabinet.is_done(&s));
        s[5] = 0.08;
        assert!(Task::SlideCabinet.is_done(&s));
        // Hinge cabinet is 2-D: right door at 1.25 (0.2 short) with the left door at −0.25:
        // √(0.2² + 0.25²) = 0.320 > 0.3, not done; left door at −0.2: √(0.04 + 0.04) = 0.283.
        s[7] = 1.25;
        s[6] = -0.25;
        assert!(!Task::HingeCabinet.is_done(&s));
        s[6] = -0.2;
        assert!(Task::HingeCabinet.is_done(&s));
        // Microwave: −0.46 is 0.29 away.
        s[8] = -0.46;
        assert!(Task::Microwave.is_done(&s));
    }

    #[test]
    fn kettle_on_the_top_burner_is_the_goal() {
        let tl = DVec3::new(BURNERS[3][0] as f64, BURNERS[3][1] as f64, BURNER_TOP as f64);
        let k = kettle_to_original(tl, DQuat::IDENTITY);
        for (a, b) in k.iter().zip(KETTLE_GOAL.iter()) {
            assert!((a - b).abs() < 0.01, "{k:?} vs {KETTLE_GOAL:?}");
        }
        let mut s = [0.0; OBJECT_STATE_DIM];
        s[9..16].copy_from_slice(&k);
        assert!(Task::Kettle.distance(&s) < 0.01);
        // Lifted 10 cm above the top burner: 0.10·s ≈ 0.18 in the original's units, still done;
        // halfway between the burners (0.20 away) done; a quarter of the way (0.30 away) not.
        let bl = DVec3::new(BURNERS[1][0] as f64, BURNERS[1][1] as f64, BURNER_TOP as f64);
        let at = |f: f64| {
            let mut s = [0.0; OBJECT_STATE_DIM];
            s[9..16].copy_from_slice(&kettle_to_original(bl.lerp(tl, f), DQuat::IDENTITY));
            Task::Kettle.distance(&s)
        };
        assert!((at(0.5) - 0.2).abs() < 1e-3);
        assert!(at(0.26) > 0.29 && at(0.24) > SUCCESS_THRESHOLD);
        // A kettle tipped over by 90° is far from the goal even on the right burner.
        let tipped = kettle_to_original(tl, DQuat::from_rotation_x(std::f64::consts::FRAC_PI_2));
        s[9..16].copy_from_slice(&tipped);
        assert!(!Task::Kettle.is_done(&s));
    }

    #[test]
    fn one_hot_follows_all_tasks_order() {
        assert_eq!(one_hot(&[Task::Kettle, Task::BottomBurner]), [1., 0., 0., 0., 0., 0., 1.]);
        assert_eq!(Task::Microwave.index(), 5);
    }
}
