//! The 7-DoF Franka Panda with its two-finger gripper as a rapier multibody.
//!
//! Kinematic parameters, joint limits and the hand offset are the standard `franka_description`
//! values, shared with the push environments ([`ec_sim_push::panda`]): link `i` is
//! `T_{i−1} · Trans(xyz_i) · R(rpy_i) · Rz(q_i)`. In rapier a revolute joint turns about the
//! local **x** axis of its joint frames, so each joint uses the frames
//! `F1 = (xyz_i, R(rpy_i)·C)` on the parent and `F2 = (0, C)` on the child, where `C` turns
//! x onto z; then `parent · F1 · Rx(q) · F2⁻¹ = parent · Trans(xyz_i) · R(rpy_i) · Rz(q)` and the
//! rapier coordinate is the URDF joint angle (a test checks the link poses against
//! [`PandaKinematics::forward`]).
//!
//! Bodies: a fixed base (link0), seven dynamic links, two dynamic fingers on prismatic joints
//! along the hand's y axis (opening `d ∈ [0, 0.04]` m each, 0 = closed, as `panda_finger_joint1/2`).
//! Colliders are the coarse link boxes of [`ec_sim_push::panda::arm_boxes`], the hand body box
//! and one box per finger. Link masses are the URDF's.
//!
//! Contacts: every joint has `contacts_enabled(false)` (adjacent links never collide: their
//! boxes overlap at the joints and rapier goes NaN within a few dozen steps if they do) and the
//! multibody's self-contacts are off, so the arm never collides with itself; it collides with
//! the kitchen and its objects. Gravity does not act on the arm (the real Panda and the
//! original's position servos compensate it).
//!
//! Actuation: every DoF has a rapier joint motor with a position and a velocity target
//! (force-based spring–damper) and a force limit (the Panda's joint torque limits and
//! its 70 N gripper force).

use crate::scene::tag;
use ec_sim_push::panda::{self, JOINT_ORIGINS, LinkFrame, PandaKinematics};
use glam::{DAffine3, DMat3, DQuat, DVec3};
use rapier3d::math::{Pose, Rot3 as Quat, Vec3};
use rapier3d::prelude::*;

/// Degrees of freedom: 7 arm joints, then the two finger openings.
pub const NUM_DOFS: usize = 9;
/// Arm joint lower limits (rad), then the finger openings (m).
pub const Q_LOWER: [f64; NUM_DOFS] = [
    panda::Q_LOWER[0],
    panda::Q_LOWER[1],
    panda::Q_LOWER[2],
    panda::Q_LOWER[3],
    panda::Q_LOWER[4],
    panda::Q_LOWER[5],
    panda::Q_LOWER[6],
    0.0,
    0.0,
];
/// Arm joint upper limits (rad), then the finger openings (m).
pub const Q_UPPER: [f64; NUM_DOFS] = [
    panda::Q_UPPER[0],
    panda::Q_UPPER[1],
    panda::Q_UPPER[2],
    panda::Q_UPPER[3],
    panda::Q_UPPER[4],
    panda::Q_UPPER[5],
    panda::Q_UPPER[6],
    FINGER_MAX,
    FINGER_MAX,
];
/// Largest opening of one finger (m).
pub const FINGER_MAX: f64 = 0.04;
/// Joint velocity limits of the Panda (rad/s), `franka_description`.
pub const VELOCITY_LIMITS: [f64; 7] = [2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61];
/// Joint torque limits (N·m), `franka_description`.
pub const TORQUE_LIMITS: [f32; 7] = [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0];
/// Gripper force limit per finger (N), the Panda hand's continuous force.
pub const FINGER_FORCE: f32 = 70.0;
/// URDF masses of link1..link7 (link7 carries the hand: 0.7355 + 0.73 kg), kg.
pub const LINK_MASSES: [f32; 7] = [4.9707, 0.6469, 3.2286, 3.5879, 1.2259, 1.6666, 1.4655];
/// Mass of one finger, kg.
pub const FINGER_MASS: f32 = 0.015;

/// Finger box half extents in the hand frame: 2 cm wide (hand x), 1.2 cm thick (hand y), 5.2 cm
/// long (hand z), inner faces at y = ±opening.
pub const FINGER_HALF: [f64; 3] = [0.01, 0.006, 0.026];
/// The fingertips end at the grip site ([`panda::GRIP_SITE_OFFSET`] along the hand z axis).
pub const FINGER_CENTER_Z: f64 = panda::GRIP_SITE_OFFSET - FINGER_HALF[2];
/// Where a grasped part sits: this far from the grip site back along the tool axis (m).
pub const GRASP_DEPTH: f64 = 0.014;

/// Handles of the robot's bodies and joints in one world.
#[derive(Debug, Clone, Copy)]
pub struct Robot {
    pub base: RigidBodyHandle,
    /// link1..link7
    pub links: [RigidBodyHandle; 7],
    /// +y finger, −y finger
    pub fingers: [RigidBodyHandle; 2],
    /// the 9 DoFs in order (7 arm joints, 2 fingers)
    pub joints: [MultibodyJointHandle; NUM_DOFS],
}

/// Motor gains of the arm and fingers (force-based spring–dampers on the joint coordinates).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MotorGains {
    /// Arm joint stiffness, N·m/rad (libfranka's joint-impedance example gains).
    pub arm_kp: [f32; 7],
    /// Arm joint damping, N·m·s/rad.
    pub arm_kd: [f32; 7],
    /// Finger stiffness, N/m (the force saturates at [`FINGER_FORCE`]).
    pub finger_kp: f32,
    /// Finger damping, N·s/m.
    pub finger_kd: f32,
}

impl Default for MotorGains {
    fn default() -> Self {
        Self {
            arm_kp: [600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0],
            arm_kd: [50.0, 50.0, 50.0, 20.0, 20.0, 20.0, 10.0],
            finger_kp: 20000.0,
            finger_kd: 100.0,
        }
    }
}

/// Rotation taking x onto z: the frame correction between rapier's revolute x axis and the
/// URDF's z axis.
fn x_to_z() -> DQuat {
    DQuat::from_rotation_y(-std::f64::consts::FRAC_PI_2)
}

/// Rotation taking x onto ±y (finger travel).
fn x_to_y(sign: f64) -> DQuat {
    DQuat::from_rotation_z(sign * std::f64::consts::FRAC_PI_2)
}

pub(crate) fn pose(t: DVec3, r: DQuat) -> Pose {
    let r = r.normalize();
    Pose::from_parts(t.as_vec3(), Quat::from_xyzw(r.x as f32, r.y as f32, r.z as f32, r.w as f32))
}

pub(crate) fn affine_pose(a: &DAffine3) -> Pose {
    let (_, r, t) = a.to_scale_rotation_translation();
    pose(t, r)
}

/// The hand frame in link7's frame: `Trans(0, 0, 0.107) · Rz(−π/4)`.
pub fn link7_to_hand() -> DAffine3 {
    DAffine3::from_rotation_translation(
        DQuat::from_rotation_z(-std::f64::consts::FRAC_PI_4),
        DVec3::new(0.0, 0.0, panda::HAND_OFFSET),
    )
}

/// Collision group of the robot; the kitchen and objects use the others.
pub const ROBOT_GROUP: Group = Group::GROUP_1;

/// Box colliders of one body: `(pose in the body frame, half extents)`.
fn link_boxes(frame: LinkFrame) -> Vec<(DAffine3, DVec3)> {
    panda::arm_boxes()
        .into_iter()
        .filter(|b| std::mem::discriminant(&b.frame) == std::mem::discriminant(&frame))
        .filter(|b| match (b.frame, frame) {
            (LinkFrame::Link(i), LinkFrame::Link(j)) => i == j,
            _ => true,
        })
        .map(|b| (b.local, b.half_extents))
        .collect()
}

/// The hand body box in link7's frame (the hand is rigidly attached to link7).
pub fn hand_body_box() -> (DAffine3, DVec3) {
    let h = panda::HAND_BODY_HALF_EXTENTS;
    (link7_to_hand() * DAffine3::from_translation(DVec3::new(0.0, 0.0, h.z)), h)
}

/// The finger box in the finger's body frame (= the hand frame at opening 0), `sign` = +1 for
/// the +y finger.
pub fn finger_box(sign: f64) -> (DAffine3, DVec3) {
    (
        DAffine3::from_translation(DVec3::new(0.0, sign * FINGER_HALF[1], FINGER_CENTER_Z)),
        DVec3::from_array(FINGER_HALF),
    )
}

fn volume(boxes: &[(DAffine3, DVec3)]) -> f64 {
    boxes.iter().map(|(_, h)| 8.0 * h.x * h.y * h.z).sum()
}

fn insert_boxes(
    w: &mut PhysicsWorld,
    body: RigidBodyHandle,
    boxes: &[(DAffine3, DVec3)],
    mass: f32,
    friction: f32,
    filter: InteractionGroups,
    tag: u128,
) {
    let density = if mass > 0.0 { mass / volume(boxes) as f32 } else { 0.0 };
    for (local, h) in boxes {
        let e = h.as_vec3();
        w.insert_collider(
            ColliderBuilder::cuboid(e.x, e.y, e.z)
                .position(affine_pose(local))
                .density(density)
                .friction(friction)
                .restitution(0.0)
                .collision_groups(filter)
                .user_data(tag),
            Some(body),
        );
    }
}

impl Robot {
    /// Builds the robot at `q` (clamped to the limits), at rest. `filter` is the robot
    /// colliders' interaction groups.
    pub fn build(
        w: &mut PhysicsWorld,
        kin: &PandaKinematics,
        q: &[f64; NUM_DOFS],
        friction: f32,
        gains: &MotorGains,
        filter: InteractionGroups,
    ) -> Self {
        let q = clamp_q(q);
        let arm_q: [f64; 7] = std::array::from_fn(|i| q[i]);
        let frames = kin.forward(&arm_q);
        let base = w.insert_body(RigidBodyBuilder::fixed().pose(affine_pose(&frames.links[0])));
        insert_boxes(w, base, &link_boxes(LinkFrame::Link(0)), 0.0, friction, filter, tag::ARM);
        let c = x_to_z();
        let mut links = [RigidBodyHandle::invalid(); 7];
        let mut joints = [MultibodyJointHandle::invalid(); NUM_DOFS];
        let mut parent = base;
        for i in 0..7 {
            let body = w.insert_body(
                RigidBodyBuilder::dynamic()
                    .pose(affine_pose(&frames.links[i + 1]))
                    .gravity_scale(0.0)
                    .can_sleep(false),
            );
            let boxes = link_boxes(LinkFrame::Link(i + 1));
            if i == 6 {
                // link7 carries the hand: 0.7355 kg housing + 0.73 kg hand.
                insert_boxes(w, body, &boxes, 0.7355, friction, filter, tag::ARM);
                insert_boxes(w, body, &[hand_body_box()], 0.73, friction, filter, tag::HAND);
            } else {
                insert_boxes(w, body, &boxes, LINK_MASSES[i], friction, filter, tag::ARM);
            }
            let (xyz, rot) = JOINT_ORIGINS[i];
            let f1 = pose(xyz, DQuat::from_mat3(&rot) * c);
            let f2 = pose(DVec3::ZERO, c);
            let joint = GenericJointBuilder::new(JointAxesMask::LOCKED_REVOLUTE_AXES)
                .local_frame1(f1)
                .local_frame2(f2)
                .limits(JointAxis::AngX, [Q_LOWER[i] as f32, Q_UPPER[i] as f32])
                .motor_model(JointAxis::AngX, MotorModel::ForceBased)
                .set_motor(JointAxis::AngX, q[i] as f32, 0.0, gains.arm_kp[i], gains.arm_kd[i])
                .motor_max_force(JointAxis::AngX, TORQUE_LIMITS[i])
                .contacts_enabled(false)
                .build();
            joints[i] = w
                .insert_multibody_joint(parent, body, joint)
                .expect("a fresh chain link always joins the multibody");
            links[i] = body;
            parent = body;
        }
        let hand = frames.links[7] * link7_to_hand();
        let mut fingers = [RigidBodyHandle::invalid(); 2];
        for (k, sign) in [1.0, -1.0].into_iter().enumerate() {
            let body = w.insert_body(
                RigidBodyBuilder::dynamic()
                    .pose(affine_pose(&hand))
                    .gravity_scale(0.0)
                    .can_sleep(false),
            );
            insert_boxes(w, body, &[finger_box(sign)], FINGER_MASS, friction, filter, tag::HAND);
            let r = x_to_y(sign);
            let (_, hr, ht) = link7_to_hand().to_scale_rotation_translation();
            let joint = GenericJointBuilder::new(JointAxesMask::LOCKED_PRISMATIC_AXES)
                .local_frame1(pose(ht, hr * r))
                .local_frame2(pose(DVec3::ZERO, r))
                .limits(JointAxis::LinX, [0.0, FINGER_MAX as f32])
                .motor_model(JointAxis::LinX, MotorModel::ForceBased)
                .set_motor(JointAxis::LinX, q[7 + k] as f32, 0.0, gains.finger_kp, gains.finger_kd)
                .motor_max_force(JointAxis::LinX, FINGER_FORCE)
                .contacts_enabled(false)
                .build();
            joints[7 + k] = w
                .insert_multibody_joint(links[6], body, joint)
                .expect("a finger always joins the multibody");
            fingers[k] = body;
        }
        let robot = Self { base, links, fingers, joints };
        // The chain was built at coordinates 0: move it to `q` and put the bodies there.
        let (mb, _) = w.multibody_joints.get_mut(joints[0]).expect("the arm's multibody");
        mb.set_self_contacts_enabled(false);
        mb.forward_kinematics(&w.bodies, true);
        let disp: Vec<f32> = q.iter().map(|&v| v as f32).collect();
        mb.apply_displacements(&disp);
        mb.forward_kinematics(&w.bodies, true);
        mb.update_rigid_bodies(&mut w.bodies, true);
        robot
    }

    /// Joint positions: 7 arm angles (rad), 2 finger openings (m).
    pub fn q(&self, w: &PhysicsWorld) -> [f64; NUM_DOFS] {
        std::array::from_fn(|i| {
            let (mb, id) = w.multibody_joints.get(self.joints[i]).expect("robot joint");
            let c = mb.link(id).expect("robot link").joint.coords();
            if i < 7 { c[3] as f64 } else { c[0] as f64 }
        })
    }

    /// Joint velocities (rad/s, m/s).
    pub fn qd(&self, w: &PhysicsWorld) -> [f64; NUM_DOFS] {
        let (mb, _) = w.multibody_joints.get(self.joints[0]).expect("robot joint");
        std::array::from_fn(|i| {
            let (_, id) = w.multibody_joints.get(self.joints[i]).expect("robot joint");
            let link = mb.link(id).expect("robot link");
            mb.joint_velocity(link)[0] as f64
        })
    }

    /// Sets every DoF's motor to a position and velocity target.
    pub fn set_targets(
        &self,
        w: &mut PhysicsWorld,
        pos: &[f64; NUM_DOFS],
        vel: &[f64; NUM_DOFS],
        gains: &MotorGains,
    ) {
        for i in 0..NUM_DOFS {
            let (mb, id) = w.multibody_joints.get_mut(self.joints[i]).expect("robot joint");
            let data = &mut mb.link_mut(id).expect("robot link").joint.data;
            if i < 7 {
                data.set_motor(
                    JointAxis::AngX,
                    pos[i] as f32,
                    vel[i] as f32,
                    gains.arm_kp[i],
                    gains.arm_kd[i],
                );
            } else {
                data.set_motor(
                    JointAxis::LinX,
                    pos[i] as f32,
                    vel[i] as f32,
                    gains.finger_kp,
                    gains.finger_kd,
                );
            }
        }
    }

    /// World poses of link1..link7 as the physics has them.
    pub fn link_poses(&self, w: &PhysicsWorld) -> [DAffine3; 7] {
        std::array::from_fn(|i| body_affine(&w.bodies[self.links[i]]))
    }
}

/// A rigid body's pose as an f64 affine map.
pub fn body_affine(b: &RigidBody) -> DAffine3 {
    let t = b.translation();
    let r = b.rotation();
    DAffine3::from_rotation_translation(
        DQuat::from_xyzw(r.x as f64, r.y as f64, r.z as f64, r.w as f64).normalize(),
        DVec3::new(t.x as f64, t.y as f64, t.z as f64),
    )
}

/// Clamps joint positions to the limits.
pub fn clamp_q(q: &[f64; NUM_DOFS]) -> [f64; NUM_DOFS] {
    std::array::from_fn(|i| q[i].clamp(Q_LOWER[i], Q_UPPER[i]))
}

/// Rotation matrix helper for tests and the expert.
pub fn mat_of(q: DQuat) -> DMat3 {
    DMat3::from_quat(q)
}

/// World velocity helper: a rapier vector as f64.
pub fn dvec(v: Vec3) -> DVec3 {
    DVec3::new(v.x as f64, v.y as f64, v.z as f64)
}
