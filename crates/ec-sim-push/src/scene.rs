//! What an environment looks like: the scene description the renderer draws
//! ([`ec_data::scene::Scene`]), for the current state and for the goal.
//!
//! Every object is boxes: ground, table, pedestal, cubes or T-blocks in their palette colours,
//! the arm's links (posed by the IK joint angles) and the closed gripper (posed where the
//! physics has it).

use crate::config::Task;
use crate::env::{ObjectPose, PushEnv};
use crate::geometry::*;
use crate::panda::{self, LinkBox, PandaFrames};
use ec_data::scene::{Rgb, Scene, SceneBox};
use glam::{DAffine3, DQuat, DVec3};

/// Albedo of the ground. With the four lights and ambient of the original (factor ≈ 2.18 on an
/// upward face) it renders at about 130/255, the grey measured in the original's images.
pub const GROUND_COLOR: Rgb = [0.235, 0.235, 0.235];
/// The table renders saturated white, as in the original.
pub const TABLE_COLOR: Rgb = [1.0, 1.0, 1.0];
/// Robot pedestal.
pub const STAND_COLOR: Rgb = [0.35, 0.35, 0.35];
/// The Panda's links: a light grey that stays distinguishable from the saturated white table.
pub const ARM_COLOR: Rgb = [0.42, 0.42, 0.44];
/// The hand and fingers.
pub const HAND_COLOR: Rgb = [0.25, 0.25, 0.25];

fn fixed_box(center: [f32; 3], half: [f32; 3], color: Rgb) -> SceneBox {
    SceneBox { center, rotation: [0.0, 0.0, 0.0, 1.0], half_extents: half, color }
}

fn posed_box(pose: DAffine3, half: DVec3, color: Rgb) -> SceneBox {
    let (_, r, t) = pose.to_scale_rotation_translation();
    SceneBox {
        center: t.as_vec3().to_array(),
        rotation: [r.x as f32, r.y as f32, r.z as f32, r.w as f32],
        half_extents: half.as_vec3().to_array(),
        color,
    }
}

/// The boxes of one object of `task` at `pose`.
pub fn object_boxes(task: Task, pose: &ObjectPose, color: Rgb) -> Vec<SceneBox> {
    let [qx, qy, qz, qw] = pose.quat;
    let body = DAffine3::from_rotation_translation(
        DQuat::from_xyzw(qx, qy, qz, qw),
        DVec3::from_array(pose.pos),
    );
    match task {
        Task::PushCube => {
            vec![posed_box(body, DVec3::splat(CUBE_SIZE as f64 / 2.0), color)]
        }
        Task::PushT => T_BOXES
            .iter()
            .map(|(c, h)| {
                let local = DAffine3::from_translation(DVec3::from_array(c.map(f64::from)));
                posed_box(body * local, DVec3::from_array(h.map(f64::from)), color)
            })
            .collect(),
    }
}

fn static_boxes() -> Vec<SceneBox> {
    vec![
        fixed_box([0.0, 0.0, -0.05], [2.0, 2.0, 0.05], GROUND_COLOR),
        fixed_box(TABLE_CENTER, TABLE_HALF_EXTENTS, TABLE_COLOR),
        fixed_box(STAND_CENTER, STAND_HALF_EXTENTS, STAND_COLOR),
    ]
}

fn robot_boxes(frames: &PandaFrames, grip_pos: DVec3, grip_rot: DQuat) -> Vec<SceneBox> {
    let mut out: Vec<SceneBox> = panda::arm_boxes()
        .iter()
        .map(|b| posed_box(frames.world_pose(b), b.half_extents, ARM_COLOR))
        .collect();
    // The gripper is drawn where the physics has it (the grip site), which the IK pose of the
    // arm tracks closely.
    let hand_from_grip = DAffine3::from_translation(DVec3::new(0.0, 0.0, -panda::GRIP_SITE_OFFSET));
    let grip = DAffine3::from_rotation_translation(grip_rot, grip_pos);
    out.extend(
        panda::hand_boxes().iter().map(|b: &LinkBox| {
            posed_box(grip * hand_from_grip * b.local, b.half_extents, HAND_COLOR)
        }),
    );
    out
}

impl PushEnv {
    /// The scene of the current state.
    pub fn scene(&self) -> Scene {
        let task = self.config().task;
        let mut boxes = static_boxes();
        for (j, p) in self.object_poses().iter().enumerate() {
            boxes.extend(object_boxes(task, p, PALETTE[self.colors()[j]]));
        }
        let (_, rot) = self.kinematics().grip_site(&panda::DEFAULT_Q);
        boxes.extend(robot_boxes(&self.arm_frames(), self.ee_pos(), rot));
        Scene { boxes }
    }

    /// The scene of the goal, as the original's goal image: the goal objects (hidden ones left
    /// out) and the arm pulled back.
    pub fn goal_scene(&self) -> Scene {
        let task = self.config().task;
        let g = self.goal();
        let mut boxes = static_boxes();
        for (j, p) in g.objects.iter().enumerate() {
            if let Some(p) = p {
                boxes.extend(object_boxes(task, p, PALETTE[self.colors()[j]]));
            }
        }
        let kin = self.kinematics();
        let (_, rot) = kin.grip_site(&panda::DEFAULT_Q);
        boxes.extend(robot_boxes(&kin.forward(&g.arm_q), DVec3::from_array(g.ee_pos), rot));
        Scene { boxes }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::PushEnvConfig;

    #[test]
    fn scene_has_every_object_and_the_robot() {
        let mut env = PushEnv::new(PushEnvConfig::new(Task::PushT, 3)).expect("env");
        env.reset(2).expect("reset");
        let s = env.scene();
        let robot = panda::arm_boxes().len() + panda::hand_boxes().len();
        assert_eq!(s.boxes.len(), 3 + 3 * T_BOXES.len() + robot);
        let red = s.boxes.iter().filter(|b| b.color == PALETTE[0]).count();
        assert_eq!(red, T_BOXES.len());
        assert!(s.boxes.iter().all(|b| b.center.iter().all(|v| v.is_finite())));
    }

    #[test]
    fn goal_scene_hides_extra_t_blocks_and_pulls_the_arm_back() {
        let mut cfg = PushEnvConfig::new(Task::PushT, 3);
        cfg.num_colors = 1;
        let mut env = PushEnv::new(cfg).expect("env");
        env.reset(3).expect("reset");
        let g = env.goal_scene();
        let robot = panda::arm_boxes().len() + panda::hand_boxes().len();
        assert_eq!(g.boxes.len(), 3 + T_BOXES.len() + robot);
        // The fingers (last boxes) sit near the −x limit in the goal, near the centre at t = 0.
        let finger_x = |s: &Scene| s.boxes[s.boxes.len() - 1].center[0];
        assert!(finger_x(&g) < -0.2, "{}", finger_x(&g));
        assert!(finger_x(&env.scene()).abs() < 0.03);
    }
}
