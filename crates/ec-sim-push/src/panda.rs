//! Franka Emika Panda kinematics: forward kinematics, geometric Jacobian and a fast
//! damped-least-squares inverse kinematics for the grip site, plus a box approximation of the
//! arm, hand and (closed) fingers for rendering and collisions.
//!
//! Pure math, no physics: the simulator drives a kinematic hand collider to the poses produced
//! here.
//!
//! # Model
//!
//! Seven revolute joints, parameters from the ECRL `franka_panda_gripper.urdf`, which uses the
//! standard `franka_description` values. Each joint `i` has a URDF origin `(xyz_i, rpy_i)`
//! relative to the previous link frame, followed by a rotation `q_i` about the *local* z axis:
//!
//! ```text
//! T_link0 = Trans(BASE_POSITION)                       (identity rotation, world z up)
//! T_link_i = T_link_{i-1} · Trans(xyz_i) · R(rpy_i) · Rz(q_i)      i = 1..7
//! T_hand   = T_link7 · Trans(0, 0, 0.107) · Rz(-π/4)    (fixed joint "panda_hand_joint")
//! T_grip   = T_hand  · Trans(0, 0, GRIP_SITE_OFFSET)    (between the closed fingertips)
//! ```
//!
//! | joint | xyz                   | rpy          |
//! |-------|-----------------------|--------------|
//! | 1     | (0, 0, 0.333)         | (0, 0, 0)    |
//! | 2     | (0, 0, 0)             | (−π/2, 0, 0) |
//! | 3     | (0, −0.316, 0)        | (π/2, 0, 0)  |
//! | 4     | (0.0825, 0, 0)        | (π/2, 0, 0)  |
//! | 5     | (−0.0825, 0.384, 0)   | (−π/2, 0, 0) |
//! | 6     | (0, 0, 0)             | (π/2, 0, 0)  |
//! | 7     | (0.088, 0, 0)         | (π/2, 0, 0)  |
//!
//! URDF `rpy` is fixed-axis roll–pitch–yaw: `R = Rz(yaw)·Ry(pitch)·Rx(roll)`. All the rotations
//! above are exact multiples of π/2 (or π/4), so they are stored as exact matrices
//! ([`JOINT_ORIGINS`]); a test checks them against the rpy formula.
//!
//! Frame conventions of the hand (also the grip-site frame, which only differs by a translation):
//! * `z`: tool axis, pointing from the flange towards the fingertips (straight down when the
//!   gripper points at the table);
//! * `y`: finger travel direction (the fingers close towards `y = 0`);
//! * `x`: completes the right-handed frame (the thin direction of the hand body).
//!
//! At [`DEFAULT_Q`] the grip site is at ≈ (−0.0020, 0.0000, 1.0380) in world coordinates with
//! the tool axis tilted ≈ 7° from straight down, matching the ECRL reference values.
//!
//! # Jacobian and IK
//!
//! [`PandaKinematics::jacobian`] is the geometric Jacobian of the grip-site origin in the world
//! frame: rows 0..3 are linear velocity, rows 3..6 angular velocity. Column `i` is
//! `[z_i × (p_grip − p_i); z_i]` where `z_i`, `p_i` are the axis and origin of link `i+1`.
//!
//! [`PandaKinematics::solve_ik`] iterates damped least squares on the 6-D error
//! `e = [p* − p; log(R*·R⁻¹)]` (orientation error as a world-frame rotation vector):
//!
//! ```text
//! v  = null_gain · (q_rest − q)
//! dq = Jᵀ (J Jᵀ + λ² I)⁻¹ e  +  (v − Jᵀ (J Jᵀ + ε I)⁻¹ J v)
//! ```
//!
//! The second term is `v` projected onto the (numerically undamped, ε = 1e-9) null space, so the
//! rest-pose pull does not bias the task error. Per iteration:
//! * the task error is clamped to 0.05 m / 0.25 rad (keeps cold starts to far targets stable);
//! * joints that sit at a limit and would be pushed further out are removed from the problem
//!   (their Jacobian column zeroed) and the step is recomputed, so the other joints compensate;
//! * the step is scaled to at most [`IK_MAX_JOINT_STEP`] rad per joint, and joints are clamped to
//!   [`Q_LOWER`]/[`Q_UPPER`].
//!
//! Everything is fixed-size arrays with a hand-written 6×6 Cholesky solve: no allocation, one FK
//! per iteration (≈ 0.6 µs per iteration). Warm-started from the previous solution with a target
//! that moved ≤ 5 mm, it converges in 2–3 iterations (≈ 1.5 µs per call).
//! [`PandaKinematics::solve_ik_weighted`] additionally scales the orientation rows by a weight
//! (position priority when the target is not reachable with the requested orientation).
//!
//! # Reachability with the default tool orientation
//!
//! The ECRL controller box (x ∈ ±0.2675, y ∈ ±0.3175, z ∈ [1.045, 1.06]) is **not** entirely
//! reachable with the tool held at its default orientation in the elbow-up branch that is
//! continuous with [`DEFAULT_Q`]: the wrist centre sits ≈ 0.1 m closer to the base than the grip
//! site, and the shoulder–wrist distance cannot drop below 0.201 m (q4 ≥ −3.0718). Targets closer
//! than ≈ 0.31 m (horizontally) to the base axis (e.g. x < −0.148 at y = 0) force q4 onto its
//! limit. With `solve_ik` (equal weights) the solver then reaches many of them by swivelling the
//! arm into contorted configurations (q1, q3, q5 ≈ ±1.5–2.4); after such an excursion it can get
//! stuck against q6/q7 limits and fail to track afterwards. `solve_ik_weighted` with
//! `rot_weight ≈ 0.1` instead tilts the hand by a few degrees, saturates within ≈ 1 cm of the
//! target and recovers once the target moves back (see the tests).
//!
//! # Geometry
//!
//! [`arm_boxes`] gives a coarse chain of boxes (joint housings and link bodies) per link, good
//! enough for a recognisable rendering. [`hand_boxes`] gives the colliders of the end effector,
//! in the hand frame (dimensions follow the real Panda hand, rounded):
//! * hand body: 0.063 (x) × 0.20 (y) × 0.0584 (z), spanning hand-z ∈ [0, 0.0584] (the finger
//!   mounts of the real hand are at z = 0.0584);
//! * two fingers, each 0.02 (x) × 0.02 (y) × 0.05 (z), spanning hand-z ∈ [0.0525, 0.1025]
//!   (5 mm overlap with the body), centred at y = ±0.01 so that the closed fingers touch at
//!   y = 0. The fingertips end exactly at the grip site ([`GRIP_SITE_OFFSET`]).
//!
//! Sources: ECRL `franka_panda_gripper.urdf`; `franka_description` (panda arm / hand xacro).

// Index loops over fixed-size arrays read like the matrix formulas they implement.
#![allow(clippy::needless_range_loop)]

use glam::{DAffine3, DMat3, DQuat, DVec3};
use serde::{Deserialize, Serialize};
use std::f64::consts::FRAC_1_SQRT_2;

/// Number of arm joints.
pub const NUM_JOINTS: usize = 7;

/// Default (rest) joint configuration used by ECRL (`franka_default_dof_pos`).
#[allow(clippy::approx_constant)] // 0.7854 is the ECRL value, not π/4.
pub const DEFAULT_Q: [f64; 7] = [0.0, 0.1963, 0.0, -2.6180, 0.0, 2.9416, 0.7854];

/// Lower joint limits (rad).
pub const Q_LOWER: [f64; 7] = [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973];

/// Upper joint limits (rad).
pub const Q_UPPER: [f64; 7] = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973];

/// World position of the robot base (link0); the base rotation is the identity.
pub const BASE_POSITION: DVec3 = DVec3::new(-0.46, 0.0, 0.945);

/// Distance from the hand frame (flange + 0.107) to the grip site along the hand's +z axis.
pub const GRIP_SITE_OFFSET: f64 = 0.1025;

/// Offset of the hand frame from link7 along link7's z axis (fixed joint `panda_hand_joint`).
pub const HAND_OFFSET: f64 = 0.107;

/// Largest change of any joint in one IK iteration (rad).
pub const IK_MAX_JOINT_STEP: f64 = 0.2;

/// URDF joint origins `(xyz, rpy)` of joints 1..7, as in the URDF file.
pub const JOINT_ORIGINS_URDF: [([f64; 3], [f64; 3]); 7] = [
    ([0.0, 0.0, 0.333], [0.0, 0.0, 0.0]),
    ([0.0, 0.0, 0.0], [-std::f64::consts::FRAC_PI_2, 0.0, 0.0]),
    ([0.0, -0.316, 0.0], [std::f64::consts::FRAC_PI_2, 0.0, 0.0]),
    ([0.0825, 0.0, 0.0], [std::f64::consts::FRAC_PI_2, 0.0, 0.0]),
    ([-0.0825, 0.384, 0.0], [-std::f64::consts::FRAC_PI_2, 0.0, 0.0]),
    ([0.0, 0.0, 0.0], [std::f64::consts::FRAC_PI_2, 0.0, 0.0]),
    ([0.088, 0.0, 0.0], [std::f64::consts::FRAC_PI_2, 0.0, 0.0]),
];

/// Rx(+π/2), exact.
const RX_PLUS_HALF_PI: DMat3 = DMat3::from_cols(
    DVec3::new(1.0, 0.0, 0.0),
    DVec3::new(0.0, 0.0, 1.0),
    DVec3::new(0.0, -1.0, 0.0),
);

/// Rx(−π/2), exact.
const RX_MINUS_HALF_PI: DMat3 = DMat3::from_cols(
    DVec3::new(1.0, 0.0, 0.0),
    DVec3::new(0.0, 0.0, -1.0),
    DVec3::new(0.0, 1.0, 0.0),
);

/// Joint origins of joints 1..7 as `(translation, rotation)` with exact rotation matrices
/// (equal to [`JOINT_ORIGINS_URDF`] evaluated with the URDF rpy convention).
pub const JOINT_ORIGINS: [(DVec3, DMat3); 7] = [
    (DVec3::new(0.0, 0.0, 0.333), DMat3::IDENTITY),
    (DVec3::new(0.0, 0.0, 0.0), RX_MINUS_HALF_PI),
    (DVec3::new(0.0, -0.316, 0.0), RX_PLUS_HALF_PI),
    (DVec3::new(0.0825, 0.0, 0.0), RX_PLUS_HALF_PI),
    (DVec3::new(-0.0825, 0.384, 0.0), RX_MINUS_HALF_PI),
    (DVec3::new(0.0, 0.0, 0.0), RX_PLUS_HALF_PI),
    (DVec3::new(0.088, 0.0, 0.0), RX_PLUS_HALF_PI),
];

/// Rotation of the hand relative to link7: Rz(−π/4), exact.
const HAND_ROTATION: DMat3 = DMat3::from_cols(
    DVec3::new(FRAC_1_SQRT_2, -FRAC_1_SQRT_2, 0.0),
    DVec3::new(FRAC_1_SQRT_2, FRAC_1_SQRT_2, 0.0),
    DVec3::new(0.0, 0.0, 1.0),
);

/// URDF fixed-axis roll–pitch–yaw to a rotation matrix: `Rz(yaw)·Ry(pitch)·Rx(roll)`.
pub fn rpy_to_mat3(rpy: [f64; 3]) -> DMat3 {
    DMat3::from_rotation_z(rpy[2]) * DMat3::from_rotation_y(rpy[1]) * DMat3::from_rotation_x(rpy[0])
}

/// Clamp a joint vector to [`Q_LOWER`]/[`Q_UPPER`].
pub fn clamp_to_limits(q: &[f64; 7]) -> [f64; 7] {
    let mut out = *q;
    for (i, v) in out.iter_mut().enumerate() {
        *v = v.clamp(Q_LOWER[i], Q_UPPER[i]);
    }
    out
}

/// Whether every joint is within its limits (with tolerance `tol`).
pub fn within_limits(q: &[f64; 7], tol: f64) -> bool {
    (0..NUM_JOINTS).all(|i| q[i] >= Q_LOWER[i] - tol && q[i] <= Q_UPPER[i] + tol)
}

/// World poses of all frames for one joint configuration.
#[derive(Clone, Debug)]
pub struct PandaFrames {
    /// link0 (base) .. link7, world poses. The axis of joint `i` (1-based) is the z axis of
    /// `links[i]`.
    pub links: [DAffine3; 8],
    /// Hand frame (link7 · Trans(0,0,0.107) · Rz(−π/4)).
    pub hand: DAffine3,
    /// Grip site (hand · Trans(0,0,[`GRIP_SITE_OFFSET`])), same orientation as the hand.
    pub grip_site: DAffine3,
}

impl PandaFrames {
    /// World pose of the frame a box is attached to.
    pub fn frame_pose(&self, frame: LinkFrame) -> DAffine3 {
        match frame {
            LinkFrame::Link(i) => self.links[i.min(7)],
            LinkFrame::Hand => self.hand,
        }
    }

    /// World pose of a box (its centre and orientation; extents are `b.half_extents`).
    pub fn world_pose(&self, b: &LinkBox) -> DAffine3 {
        self.frame_pose(b.frame) * b.local
    }

    /// Grip-site position and orientation.
    pub fn grip_site_pose(&self) -> (DVec3, DQuat) {
        (self.grip_site.translation, DQuat::from_mat3(&self.grip_site.matrix3).normalize())
    }

    /// Tool axis (hand +z) in world coordinates.
    pub fn tool_axis(&self) -> DVec3 {
        self.hand.matrix3.z_axis
    }
}

/// Kinematics of a Panda whose base sits at `base` with identity rotation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PandaKinematics {
    /// World position of link0.
    pub base: DVec3,
}

impl Default for PandaKinematics {
    fn default() -> Self {
        Self::new(BASE_POSITION)
    }
}

/// Options of [`PandaKinematics::solve_ik`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct IkOptions {
    /// Maximum number of DLS iterations (each costs one FK + one 6×6 solve pair).
    pub max_iters: usize,
    /// Stop when the position error (m) is at most this ...
    pub pos_tol: f64,
    /// ... and the orientation error (rad) is at most this.
    pub rot_tol: f64,
    /// DLS damping λ (the normal matrix is `J Jᵀ + λ² I`).
    pub damping: f64,
    /// Rest configuration the null-space term pulls towards.
    pub q_rest: [f64; 7],
    /// Gain of the null-space pull (fraction of `q_rest − q` per iteration).
    pub null_gain: f64,
}

impl Default for IkOptions {
    fn default() -> Self {
        Self {
            max_iters: 50,
            pos_tol: 1e-5,
            rot_tol: 1e-4,
            damping: 0.02,
            q_rest: DEFAULT_Q,
            null_gain: 0.05,
        }
    }
}

/// Result of [`PandaKinematics::solve_ik`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct IkSolution {
    /// Joint positions (always within limits).
    pub q: [f64; 7],
    /// Final position error (m).
    pub pos_err: f64,
    /// Final orientation error (rad).
    pub rot_err: f64,
    /// Iterations performed (0 if `q_init` already met the tolerances).
    pub iters: usize,
    /// Whether both tolerances were met.
    pub converged: bool,
}

impl PandaKinematics {
    /// Kinematics with the base at `base`.
    pub fn new(base: DVec3) -> Self {
        Self { base }
    }

    /// Forward kinematics: world poses of all links, the hand and the grip site.
    pub fn forward(&self, q: &[f64; 7]) -> PandaFrames {
        let mut links = [DAffine3::IDENTITY; 8];
        let mut m = DMat3::IDENTITY;
        let mut t = self.base;
        links[0] = DAffine3::from_mat3_translation(m, t);
        for i in 0..NUM_JOINTS {
            let (xyz, r) = JOINT_ORIGINS[i];
            t += m * xyz;
            let (s, c) = q[i].sin_cos();
            let rz = DMat3::from_cols(DVec3::new(c, s, 0.0), DVec3::new(-s, c, 0.0), DVec3::Z);
            m *= r * rz;
            links[i + 1] = DAffine3::from_mat3_translation(m, t);
        }
        let hand_t = t + m.z_axis * HAND_OFFSET;
        let hand_m = m * HAND_ROTATION;
        let hand = DAffine3::from_mat3_translation(hand_m, hand_t);
        let grip_site =
            DAffine3::from_mat3_translation(hand_m, hand_t + hand_m.z_axis * GRIP_SITE_OFFSET);
        PandaFrames { links, hand, grip_site }
    }

    /// Grip-site world position and orientation.
    pub fn grip_site(&self, q: &[f64; 7]) -> (DVec3, DQuat) {
        self.forward(q).grip_site_pose()
    }

    /// Geometric Jacobian of the grip site in the world frame (rows: vx, vy, vz, wx, wy, wz).
    pub fn jacobian(&self, q: &[f64; 7]) -> [[f64; 7]; 6] {
        jacobian_from_frames(&self.forward(q))
    }

    /// Damped-least-squares IK for the grip site, warm-started from `q_init` (see module docs).
    ///
    /// Position and orientation errors are weighted equally (1 m ≙ 1 rad). Equivalent to
    /// [`Self::solve_ik_weighted`] with `rot_weight = 1`.
    pub fn solve_ik(
        &self,
        q_init: &[f64; 7],
        target_pos: DVec3,
        target_rot: DQuat,
        opts: &IkOptions,
    ) -> IkSolution {
        self.solve_ik_weighted(q_init, target_pos, target_rot, opts, 1.0)
    }

    /// [`Self::solve_ik`] with the orientation rows of the task scaled by `rot_weight` (> 0).
    ///
    /// When the target is reachable the solution is the same (only the convergence path
    /// differs); when it is not (e.g. close to the base with the tool held near vertical),
    /// `rot_weight < 1` trades orientation error for position error, roughly like an
    /// operational-space controller with a stiffer position than orientation gain.
    /// The convergence test still uses the unweighted `pos_tol` / `rot_tol`.
    pub fn solve_ik_weighted(
        &self,
        q_init: &[f64; 7],
        target_pos: DVec3,
        target_rot: DQuat,
        opts: &IkOptions,
        rot_weight: f64,
    ) -> IkSolution {
        let w = if rot_weight.is_finite() && rot_weight > 0.0 { rot_weight } else { 1.0 };
        let target_rot = target_rot.normalize();
        let mut q = clamp_to_limits(q_init);
        let mut frames = self.forward(&q);
        let mut err = pose_error(&frames.grip_site, target_pos, target_rot);
        let lambda2 = opts.damping * opts.damping;
        let mut iters = 0;
        while iters < opts.max_iters && !err.within(opts.pos_tol, opts.rot_tol) {
            let mut j = jacobian_from_frames(&frames);
            let mut e = clamp_task_error(err.e);
            if w != 1.0 {
                for r in 3..6 {
                    e[r] *= w;
                    for v in j[r].iter_mut() {
                        *v *= w;
                    }
                }
            }
            let mut v = [0.0; 7];
            if opts.null_gain != 0.0 {
                for i in 0..NUM_JOINTS {
                    v[i] = opts.null_gain * (opts.q_rest[i] - q[i]);
                }
            }

            // Joints sitting at a limit that the step would push further out are removed from
            // the problem (column zeroed) and the step is recomputed, so that the remaining
            // joints compensate within the same iteration.
            let mut dq = dls_step(&j, &e, &v, lambda2);
            for _ in 0..3 {
                let mut changed = false;
                for i in 0..NUM_JOINTS {
                    let at_lo = q[i] <= Q_LOWER[i] + LIMIT_EPS && dq[i] < 0.0;
                    let at_hi = q[i] >= Q_UPPER[i] - LIMIT_EPS && dq[i] > 0.0;
                    if (at_lo || at_hi) && (j.iter().any(|row| row[i] != 0.0) || v[i] != 0.0) {
                        for row in j.iter_mut() {
                            row[i] = 0.0;
                        }
                        v[i] = 0.0;
                        changed = true;
                    }
                }
                if !changed {
                    break;
                }
                dq = dls_step(&j, &e, &v, lambda2);
            }

            // Step limit, update, clamp.
            let max_abs = dq.iter().fold(0.0_f64, |acc, d| acc.max(d.abs()));
            let scale = if max_abs > IK_MAX_JOINT_STEP { IK_MAX_JOINT_STEP / max_abs } else { 1.0 };
            for i in 0..NUM_JOINTS {
                q[i] = (q[i] + scale * dq[i]).clamp(Q_LOWER[i], Q_UPPER[i]);
            }
            frames = self.forward(&q);
            err = pose_error(&frames.grip_site, target_pos, target_rot);
            iters += 1;
        }
        IkSolution {
            q,
            pos_err: err.pos,
            rot_err: err.rot,
            iters,
            converged: err.within(opts.pos_tol, opts.rot_tol),
        }
    }
}

/// Joints closer than this to a limit count as "at the limit" (rad).
const LIMIT_EPS: f64 = 1e-9;

/// Largest position / orientation error used in one IK iteration (m / rad); larger errors are
/// scaled down (error clamping keeps cold starts towards far targets well behaved).
const IK_MAX_POS_ERR: f64 = 0.05;
const IK_MAX_ROT_ERR: f64 = 0.25;

fn clamp_task_error(mut e: [f64; 6]) -> [f64; 6] {
    for (range, max) in [(0..3, IK_MAX_POS_ERR), (3..6, IK_MAX_ROT_ERR)] {
        let n = e[range.clone()].iter().map(|x| x * x).sum::<f64>().sqrt();
        if n > max {
            for x in &mut e[range] {
                *x *= max / n;
            }
        }
    }
    e
}

/// One DLS step with a null-space term:
/// `dq = Jᵀ (J Jᵀ + λ² I)⁻¹ e + v − Jᵀ (J Jᵀ + ε I)⁻¹ J v`.
fn dls_step(j: &[[f64; 7]; 6], e: &[f64; 6], v: &[f64; 7], lambda2: f64) -> [f64; 7] {
    let jjt = j_jt(j);
    let mut dq = [0.0; 7];
    let mut a = jjt;
    for (k, row) in a.iter_mut().enumerate() {
        row[k] += lambda2;
    }
    if let Some(l) = cholesky6(&a) {
        let y = cholesky6_solve(&l, e);
        add_jt_y(j, &y, 1.0, &mut dq);
    }
    if v.iter().any(|x| *x != 0.0) {
        let mut a0 = jjt;
        for (k, row) in a0.iter_mut().enumerate() {
            row[k] += NULL_SPACE_EPS;
        }
        if let Some(l0) = cholesky6(&a0) {
            let jv = j_x(j, v);
            let wv = cholesky6_solve(&l0, &jv);
            for i in 0..NUM_JOINTS {
                dq[i] += v[i];
            }
            add_jt_y(j, &wv, -1.0, &mut dq);
        }
    }
    dq
}

/// Regulariser of the null-space projector `I − Jᵀ (J Jᵀ + ε I)⁻¹ J`.
const NULL_SPACE_EPS: f64 = 1e-9;

/// 6-D pose error and its norms.
#[derive(Clone, Copy, Debug)]
struct PoseError {
    e: [f64; 6],
    pos: f64,
    rot: f64,
}

impl PoseError {
    fn within(&self, pos_tol: f64, rot_tol: f64) -> bool {
        self.pos <= pos_tol && self.rot <= rot_tol
    }
}

/// Rotation vector (axis · angle, angle ∈ [0, π]) of a unit quaternion.
pub fn quat_to_rotvec(q: DQuat) -> DVec3 {
    let q = if q.w < 0.0 { -q } else { q };
    let v = DVec3::new(q.x, q.y, q.z);
    let s = v.length();
    if s < 1e-12 {
        // angle ≈ 2 s, axis = v / s.
        return 2.0 * v;
    }
    let angle = 2.0 * s.atan2(q.w);
    v * (angle / s)
}

/// Orientation error of `current` relative to `target` as a world-frame rotation vector
/// (`log(target · current⁻¹)`).
pub fn rotation_error(target: DQuat, current: DQuat) -> DVec3 {
    quat_to_rotvec(target * current.conjugate())
}

fn pose_error(grip: &DAffine3, target_pos: DVec3, target_rot: DQuat) -> PoseError {
    let dp = target_pos - grip.translation;
    let cur = DQuat::from_mat3(&grip.matrix3).normalize();
    let dr = rotation_error(target_rot, cur);
    PoseError { e: [dp.x, dp.y, dp.z, dr.x, dr.y, dr.z], pos: dp.length(), rot: dr.length() }
}

fn jacobian_from_frames(f: &PandaFrames) -> [[f64; 7]; 6] {
    let p = f.grip_site.translation;
    let mut j = [[0.0; 7]; 6];
    for i in 0..NUM_JOINTS {
        let l = &f.links[i + 1];
        let z = l.matrix3.z_axis;
        let lin = z.cross(p - l.translation);
        j[0][i] = lin.x;
        j[1][i] = lin.y;
        j[2][i] = lin.z;
        j[3][i] = z.x;
        j[4][i] = z.y;
        j[5][i] = z.z;
    }
    j
}

fn j_jt(j: &[[f64; 7]; 6]) -> [[f64; 6]; 6] {
    let mut a = [[0.0; 6]; 6];
    for r in 0..6 {
        for c in r..6 {
            let mut s = 0.0;
            for k in 0..NUM_JOINTS {
                s += j[r][k] * j[c][k];
            }
            a[r][c] = s;
            a[c][r] = s;
        }
    }
    a
}

fn j_x(j: &[[f64; 7]; 6], x: &[f64; 7]) -> [f64; 6] {
    let mut out = [0.0; 6];
    for r in 0..6 {
        let mut s = 0.0;
        for k in 0..NUM_JOINTS {
            s += j[r][k] * x[k];
        }
        out[r] = s;
    }
    out
}

/// `out += alpha · Jᵀ y`.
fn add_jt_y(j: &[[f64; 7]; 6], y: &[f64; 6], alpha: f64, out: &mut [f64; 7]) {
    for (k, o) in out.iter_mut().enumerate() {
        let mut s = 0.0;
        for r in 0..6 {
            s += j[r][k] * y[r];
        }
        *o += alpha * s;
    }
}

/// Cholesky factor `L` (lower triangular, `A = L Lᵀ`) of a symmetric 6×6 matrix; `None` if not
/// numerically positive definite.
fn cholesky6(a: &[[f64; 6]; 6]) -> Option<[[f64; 6]; 6]> {
    let mut l = [[0.0; 6]; 6];
    for i in 0..6 {
        for k in 0..=i {
            let mut s = a[i][k];
            for m in 0..k {
                s -= l[i][m] * l[k][m];
            }
            if i == k {
                if s <= 0.0 || !s.is_finite() {
                    return None;
                }
                l[i][i] = s.sqrt();
            } else {
                l[i][k] = s / l[k][k];
            }
        }
    }
    Some(l)
}

/// Solve `L Lᵀ x = b`.
fn cholesky6_solve(l: &[[f64; 6]; 6], b: &[f64; 6]) -> [f64; 6] {
    let mut y = [0.0; 6];
    for i in 0..6 {
        let mut s = b[i];
        for k in 0..i {
            s -= l[i][k] * y[k];
        }
        y[i] = s / l[i][i];
    }
    let mut x = [0.0; 6];
    for i in (0..6).rev() {
        let mut s = y[i];
        for k in i + 1..6 {
            s -= l[k][i] * x[k];
        }
        x[i] = s / l[i][i];
    }
    x
}

/// Frame a [`LinkBox`] is attached to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum LinkFrame {
    /// `PandaFrames::links[i]`, i = 0 (base) ..= 7.
    Link(usize),
    /// The hand frame.
    Hand,
}

/// A box attached to a link, for rendering the arm and for the hand/finger colliders.
#[derive(Clone, Copy, Debug)]
pub struct LinkBox {
    /// Frame the box moves with.
    pub frame: LinkFrame,
    /// Pose of the box centre in that frame.
    pub local: DAffine3,
    /// Half extents along the box's local axes.
    pub half_extents: DVec3,
}

impl LinkBox {
    fn axis_aligned(frame: LinkFrame, center: [f64; 3], half: [f64; 3]) -> Self {
        Self {
            frame,
            local: DAffine3::from_translation(DVec3::from_array(center)),
            half_extents: DVec3::from_array(half),
        }
    }
}

/// Half extents of the hand body box (hand frame).
pub const HAND_BODY_HALF_EXTENTS: DVec3 = DVec3::new(0.0315, 0.10, 0.0292);
/// Half extents of each finger box (hand frame).
pub const FINGER_HALF_EXTENTS: DVec3 = DVec3::new(0.01, 0.01, 0.025);

/// Coarse boxes for link0..link7 (joint housings and link bodies), for rendering.
///
/// Dimensions are rounded from the real Panda meshes (link radius ≈ 0.05–0.06 m).
pub fn arm_boxes() -> Vec<LinkBox> {
    use LinkFrame::Link;
    vec![
        // link0: base block (z from 0 to 0.14).
        LinkBox::axis_aligned(Link(0), [-0.03, 0.0, 0.07], [0.11, 0.09, 0.07]),
        // link1: shoulder column below joint 2 (frame at 0.333, z = joint-1 axis).
        LinkBox::axis_aligned(Link(1), [0.0, 0.0, -0.09], [0.06, 0.06, 0.10]),
        // link2: joint-2 housing (axis = link2 z) and upper arm (towards link2 −y).
        LinkBox::axis_aligned(Link(2), [0.0, 0.0, 0.0], [0.06, 0.06, 0.07]),
        LinkBox::axis_aligned(Link(2), [0.0, -0.10, 0.0], [0.055, 0.10, 0.055]),
        // link3: upper end of the upper arm and the elbow offset towards joint 4.
        LinkBox::axis_aligned(Link(3), [0.0, 0.0, -0.06], [0.055, 0.055, 0.06]),
        LinkBox::axis_aligned(Link(3), [0.04, 0.0, 0.0], [0.07, 0.055, 0.055]),
        // link4: elbow housing (axis = link4 z) and forearm root back towards the joint-5 axis.
        LinkBox::axis_aligned(Link(4), [0.0, 0.0, 0.0], [0.055, 0.055, 0.06]),
        LinkBox::axis_aligned(Link(4), [-0.04, 0.06, 0.0], [0.07, 0.06, 0.055]),
        // link5: forearm along the joint-5 axis, ending at the wrist.
        LinkBox::axis_aligned(Link(5), [0.0, 0.0, -0.14], [0.05, 0.05, 0.14]),
        // link6: wrist block from joint 6 to joint 7 (along link6 x).
        LinkBox::axis_aligned(Link(6), [0.044, 0.0, 0.0], [0.09, 0.05, 0.05]),
        // link7: joint-7 housing and flange (along link7 z, up to 0.107).
        LinkBox::axis_aligned(Link(7), [0.0, 0.0, 0.05], [0.045, 0.045, 0.06]),
    ]
}

/// Hand body and the two closed fingers, in the hand frame (see module docs for dimensions).
///
/// Order: `[hand body, finger at +y, finger at −y]`. The fingertips end at hand-z =
/// [`GRIP_SITE_OFFSET`].
pub fn hand_boxes() -> Vec<LinkBox> {
    let f = FINGER_HALF_EXTENTS;
    let finger_z = GRIP_SITE_OFFSET - f.z;
    vec![
        LinkBox::axis_aligned(
            LinkFrame::Hand,
            [0.0, 0.0, HAND_BODY_HALF_EXTENTS.z],
            HAND_BODY_HALF_EXTENTS.to_array(),
        ),
        LinkBox::axis_aligned(LinkFrame::Hand, [0.0, f.y, finger_z], f.to_array()),
        LinkBox::axis_aligned(LinkFrame::Hand, [0.0, -f.y, finger_z], f.to_array()),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Instant;

    /// Small deterministic PRNG (xorshift64*), to keep the tests dependency-free.
    struct Rng(u64);
    impl Rng {
        fn next_f64(&mut self) -> f64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
        }
        fn q_within_limits(&mut self, margin: f64) -> [f64; 7] {
            let mut q = [0.0; 7];
            for i in 0..NUM_JOINTS {
                let lo = Q_LOWER[i] + margin;
                let hi = Q_UPPER[i] - margin;
                q[i] = lo + (hi - lo) * self.next_f64();
            }
            q
        }
    }

    fn tilt_deg(frames: &PandaFrames) -> f64 {
        frames.tool_axis().dot(DVec3::NEG_Z).clamp(-1.0, 1.0).acos().to_degrees()
    }

    #[test]
    fn joint_origins_match_urdf_rpy() {
        for (i, ((xyz, rpy), (t, m))) in JOINT_ORIGINS_URDF.iter().zip(JOINT_ORIGINS).enumerate() {
            assert!((DVec3::from_array(*xyz) - t).length() < 1e-15, "joint {}", i + 1);
            let r = rpy_to_mat3(*rpy);
            assert!(r.abs_diff_eq(m, 1e-12), "joint {}: {r:?} vs {m:?}", i + 1);
        }
        let h = rpy_to_mat3([0.0, 0.0, -std::f64::consts::FRAC_PI_4]);
        assert!(h.abs_diff_eq(HAND_ROTATION, 1e-12));
    }

    #[test]
    fn fk_zero_q_is_upright() {
        // At q = 0 the Panda stands upright with the tool pointing straight down:
        // flange at base + (0.088, 0, 0.333 + 0.316 + 0.384 − 0.107).
        let k = PandaKinematics::new(DVec3::ZERO);
        let f = k.forward(&[0.0; 7]);
        let flange = f.links[7].translation + f.links[7].matrix3.z_axis * HAND_OFFSET;
        assert!((flange - DVec3::new(0.088, 0.0, 0.926)).length() < 1e-12, "{flange:?}");
        assert!(
            (f.grip_site.translation - DVec3::new(0.088, 0.0, 0.926 - GRIP_SITE_OFFSET)).length()
                < 1e-12
        );
        assert!(tilt_deg(&f) < 1e-9);
    }

    #[test]
    fn fk_default_q_matches_reference() {
        let k = PandaKinematics::default();
        let f = k.forward(&DEFAULT_Q);
        let p = f.grip_site.translation;
        let tilt = tilt_deg(&f);
        let reference = DVec3::new(-0.002, 0.0, 1.038);
        let d = (p - reference).length();
        println!(
            "FK(DEFAULT_Q): grip site = ({:.5}, {:.5}, {:.5}), |Δ| to reference = {:.2} mm, tool tilt = {:.3}°",
            p.x,
            p.y,
            p.z,
            d * 1e3,
            tilt
        );
        assert!(d < 0.003, "grip site {p:?} is {:.2} mm from {reference:?}", d * 1e3);
        assert!(
            (5.0..=9.0).contains(&tilt),
            "tool axis tilted {tilt:.3}° from −z (axis {:?})",
            f.tool_axis()
        );
        // Rotations stay orthonormal.
        let m = f.grip_site.matrix3;
        assert!((m * m.transpose()).abs_diff_eq(DMat3::IDENTITY, 1e-12));
        assert!((m.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let k = PandaKinematics::default();
        let mut rng = Rng(0x1234_5678_9abc_def1);
        let h = 1e-6;
        for _ in 0..5 {
            let q = rng.q_within_limits(0.01);
            let j = k.jacobian(&q);
            let (p0, r0) = k.grip_site(&q);
            let mut max_err: f64 = 0.0;
            for i in 0..NUM_JOINTS {
                let mut qp = q;
                let mut qm = q;
                qp[i] += h;
                qm[i] -= h;
                let (pp, rp) = k.grip_site(&qp);
                let (pm, rm) = k.grip_site(&qm);
                let lin = (pp - pm) / (2.0 * h);
                let ang = (rotation_error(rp, r0) - rotation_error(rm, r0)) / (2.0 * h);
                let col_lin = DVec3::new(j[0][i], j[1][i], j[2][i]);
                let col_ang = DVec3::new(j[3][i], j[4][i], j[5][i]);
                max_err = max_err.max((lin - col_lin).length()).max((ang - col_ang).length());
                assert!(
                    (lin - col_lin).length() < 1e-6,
                    "q={q:?} joint {i}: linear FD {lin:?} vs J {col_lin:?}"
                );
                assert!(
                    (ang - col_ang).length() < 1e-6,
                    "q={q:?} joint {i}: angular FD {ang:?} vs J {col_ang:?}"
                );
                let _ = p0;
            }
            println!("jacobian vs FD: max column error {max_err:.2e}");
        }
    }

    #[test]
    fn cholesky_solves_spd_system() {
        let mut rng = Rng(42);
        let mut m = [[0.0; 6]; 6];
        for row in m.iter_mut() {
            for v in row.iter_mut() {
                *v = rng.next_f64() - 0.5;
            }
        }
        let mut a = [[0.0; 6]; 6];
        for r in 0..6 {
            for c in 0..6 {
                a[r][c] = (0..6).map(|k| m[r][k] * m[c][k]).sum::<f64>();
            }
            a[r][r] += 0.1;
        }
        let b = [1.0, -2.0, 0.5, 3.0, 0.0, -1.0];
        let l = cholesky6(&a).expect("SPD");
        let x = cholesky6_solve(&l, &b);
        for r in 0..6 {
            let ax: f64 = (0..6).map(|c| a[r][c] * x[c]).sum();
            assert!((ax - b[r]).abs() < 1e-10, "row {r}: {ax} vs {}", b[r]);
        }
        assert!(cholesky6(&[[0.0; 6]; 6]).is_none());
    }

    /// Horizontal distance of a world point from the joint-1 axis.
    fn base_radius(p: DVec3) -> f64 {
        (p - BASE_POSITION).truncate().length()
    }

    /// Grid points closer than this to the base axis cannot be reached with the default tool
    /// orientation in the elbow-up branch (q4 hits its lower limit at r ≈ 0.305–0.315 m).
    const NATURAL_REACH_MIN_RADIUS: f64 = 0.32;

    #[test]
    fn ik_reaches_workspace_grid() {
        let k = PandaKinematics::default();
        let (_, rot0) = k.grip_site(&DEFAULT_Q);
        let opts = IkOptions { max_iters: 300, ..IkOptions::default() };
        let xs: Vec<f64> = (0..=8).map(|i| -0.2675 + 0.535 * i as f64 / 8.0).collect();
        let ys: Vec<f64> = (0..=8).map(|i| -0.3175 + 0.635 * i as f64 / 8.0).collect();
        let zs = [1.045, 1.0525, 1.06];
        let (mut max_pos, mut max_rot) = (0.0_f64, 0.0_f64);
        let (mut n, mut total_iters, mut max_iters) = (0usize, 0usize, 0usize);
        let (mut near, mut near_converged) = (0usize, 0usize);
        let mut dt = 0.0;
        for &x in &xs {
            for &y in &ys {
                for &z in &zs {
                    let target = DVec3::new(x, y, z);
                    let t0 = Instant::now();
                    let sol = k.solve_ik(&DEFAULT_Q, target, rot0, &opts);
                    let elapsed = t0.elapsed().as_secs_f64();
                    assert!(within_limits(&sol.q, 0.0), "limits violated: {:?}", sol.q);
                    assert!(sol.q.iter().all(|v| v.is_finite()));
                    if base_radius(target) < NATURAL_REACH_MIN_RADIUS {
                        near += 1;
                        near_converged += usize::from(sol.converged);
                        continue;
                    }
                    // Re-check with an independent FK call.
                    let (p, r) = k.grip_site(&sol.q);
                    let pe = (p - target).length();
                    let re = rotation_error(rot0, r).length();
                    assert!(
                        pe < 1e-4 && re < 1e-3 && sol.converged,
                        "target {target:?}: pos_err {pe:.2e} rot_err {re:.2e} after {} iters, q={:?}",
                        sol.iters,
                        sol.q
                    );
                    max_pos = max_pos.max(pe);
                    max_rot = max_rot.max(re);
                    max_iters = max_iters.max(sol.iters);
                    total_iters += sol.iters;
                    dt += elapsed;
                    n += 1;
                }
            }
        }
        println!(
            "IK grid, cold start from DEFAULT_Q, {n} targets with r >= {NATURAL_REACH_MIN_RADIUS} m: \
             max pos_err {max_pos:.2e} m, max rot_err {max_rot:.2e} rad, iters mean {:.1} max {max_iters}, \
             {:.1} us/solve ({:.2} us/iter); {near} targets nearer the base: {near_converged} converged \
             (contorted branches), all within limits",
            total_iters as f64 / n as f64,
            dt * 1e6 / n as f64,
            dt * 1e6 / total_iters.max(1) as f64
        );
        assert!(n >= 200, "too few reachable grid points: {n}");
    }

    /// Documents why part of the requested grid is out of reach: walking the target towards the
    /// base along y = 0 with the default orientation, q4 runs into its lower limit at r ≈ 0.31 m.
    #[test]
    fn near_base_reach_is_limited_by_q4() {
        let k = PandaKinematics::default();
        let (p0, rot0) = k.grip_site(&DEFAULT_Q);
        let opts = IkOptions { max_iters: 100, ..IkOptions::default() };
        let mut q = DEFAULT_Q;
        let start = DVec3::new(0.0, 0.0, 1.045);
        for s in 1..=20 {
            q = k.solve_ik(&q, p0 + (start - p0) * (s as f64 / 20.0), rot0, &opts).q;
        }
        let mut x = 0.0;
        let mut last_ok = x;
        while x > -0.2675 {
            let sol = k.solve_ik(&q, DVec3::new(x, 0.0, 1.045), rot0, &opts);
            if !sol.converged {
                break;
            }
            q = sol.q;
            last_ok = x;
            x -= 0.001;
        }
        let r = base_radius(DVec3::new(last_ok, 0.0, 1.045));
        println!(
            "elbow-up reach along y=0, z=1.045, default orientation: down to x = {last_ok:.3} (r = {r:.3} m), q4 = {:.4} (limit {})",
            q[3], Q_LOWER[3]
        );
        assert!((0.29..0.33).contains(&r), "reach boundary moved: r = {r}");
        assert!((q[3] - Q_LOWER[3]).abs() < 0.02, "boundary not caused by q4: {q:?}");
    }

    /// Tracking a target that moves ≤ 5 mm per call, warm-started, ≤ 10 iterations per call,
    /// over the part of the workspace reachable in the elbow-up branch.
    #[test]
    fn ik_tracks_moving_target_with_warm_start() {
        let k = PandaKinematics::default();
        let (p0, rot0) = k.grip_site(&DEFAULT_Q);
        let opts = IkOptions { max_iters: 10, ..IkOptions::default() };
        let waypoints = [
            p0,
            DVec3::new(0.0, 0.0, 1.045),
            DVec3::new(0.2675, 0.3175, 1.045),
            DVec3::new(0.2675, -0.3175, 1.06),
            DVec3::new(-0.2675, -0.3175, 1.0525),
            DVec3::new(-0.10, -0.15, 1.045),
            DVec3::new(-0.10, 0.15, 1.06),
            DVec3::new(-0.2675, 0.3175, 1.045),
            DVec3::new(0.2675, 0.3175, 1.06),
            DVec3::new(0.2675, 0.0, 1.045),
            DVec3::new(0.0, 0.0, 1.0525),
        ];
        let mut q = DEFAULT_Q;
        let (mut max_pos, mut max_rot) = (0.0_f64, 0.0_f64);
        let (mut calls, mut total_iters, mut max_iters) = (0usize, 0usize, 0usize);
        let mut elapsed = 0.0;
        for w in waypoints.windows(2) {
            let d = w[1] - w[0];
            let steps = (d.length() / 0.005).ceil().max(1.0) as usize;
            for s in 1..=steps {
                let target = w[0] + d * (s as f64 / steps as f64);
                assert!(base_radius(target) >= NATURAL_REACH_MIN_RADIUS);
                let t0 = Instant::now();
                let sol = k.solve_ik(&q, target, rot0, &opts);
                elapsed += t0.elapsed().as_secs_f64();
                assert!(
                    sol.pos_err < 5e-4 && sol.rot_err < 5e-3,
                    "tracking target {target:?}: pos_err {:.2e} rot_err {:.2e} iters {}",
                    sol.pos_err,
                    sol.rot_err,
                    sol.iters
                );
                assert!(within_limits(&sol.q, 0.0));
                q = sol.q;
                max_pos = max_pos.max(sol.pos_err);
                max_rot = max_rot.max(sol.rot_err);
                max_iters = max_iters.max(sol.iters);
                total_iters += sol.iters;
                calls += 1;
            }
        }
        println!(
            "IK tracking ({calls} calls, <= 5 mm steps, <= 10 iters): max pos_err {max_pos:.2e} m, max rot_err {max_rot:.2e} rad, \
             iters mean {:.2} max {max_iters}, {:.2} us/call",
            total_iters as f64 / calls as f64,
            elapsed * 1e6 / calls as f64
        );
    }

    /// Excursions into the near-base region and back with the orientation down-weighted
    /// (`solve_ik_weighted`, w = 0.1): the hand saturates gracefully and tracking recovers.
    #[test]
    fn weighted_ik_recovers_from_near_base_excursion() {
        let k = PandaKinematics::default();
        let (p0, rot0) = k.grip_site(&DEFAULT_Q);
        let opts = IkOptions { max_iters: 10, ..IkOptions::default() };
        let w = 0.1;
        let mut worst_excursion: f64 = 0.0;
        let mut worst_after: f64 = 0.0;
        for (bx, by) in [(-0.2675, 0.0), (-0.2675, -0.12), (-0.2, 0.1), (-0.22, -0.05)] {
            for z in [1.045, 1.06] {
                let a = DVec3::new(0.0, 0.0, z);
                let b = DVec3::new(bx, by, z);
                let c = DVec3::new(0.2, 0.2, z);
                let mut q = DEFAULT_Q;
                for (si, (u, v)) in [(p0, a), (a, b), (b, a), (a, c)].into_iter().enumerate() {
                    let n = ((v - u).length() / 0.005).ceil().max(1.0) as usize;
                    for s in 1..=n {
                        let t = u + (v - u) * (s as f64 / n as f64);
                        let sol = k.solve_ik_weighted(&q, t, rot0, &opts, w);
                        assert!(within_limits(&sol.q, 0.0));
                        if si == 3 {
                            worst_after = worst_after.max(sol.pos_err);
                        } else {
                            worst_excursion = worst_excursion.max(sol.pos_err);
                        }
                        q = sol.q;
                    }
                }
            }
        }
        println!(
            "weighted IK (w = {w}) near-base excursions: max pos_err during excursion {worst_excursion:.2e} m, \
             after return {worst_after:.2e} m"
        );
        assert!(worst_excursion < 0.02, "{worst_excursion}");
        assert!(worst_after < 5e-4, "{worst_after}");
    }

    #[test]
    fn ik_respects_limits_for_unreachable_target() {
        let k = PandaKinematics::default();
        let (_, rot0) = k.grip_site(&DEFAULT_Q);
        let sol = k.solve_ik(&DEFAULT_Q, DVec3::new(1.5, 0.0, 1.0), rot0, &IkOptions::default());
        assert!(!sol.converged);
        assert!(within_limits(&sol.q, 0.0), "{:?}", sol.q);
        assert!(sol.q.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn fingertips_end_at_grip_site_height() {
        let k = PandaKinematics::default();
        let f = k.forward(&DEFAULT_Q);
        let grip_z = f.grip_site.translation.z;
        let boxes = hand_boxes();
        assert_eq!(boxes.len(), 3);
        let mut lowest = f64::INFINITY;
        for b in &boxes[1..] {
            let pose = f.world_pose(b);
            for sx in [-1.0, 1.0] {
                for sy in [-1.0, 1.0] {
                    for sz in [-1.0, 1.0] {
                        let c = pose.transform_point3(b.half_extents * DVec3::new(sx, sy, sz));
                        lowest = lowest.min(c.z);
                    }
                }
            }
        }
        println!(
            "lowest finger point z = {lowest:.5}, grip site z = {grip_z:.5}, Δ = {:.2} mm",
            (lowest - grip_z) * 1e3
        );
        assert!(
            (lowest - grip_z).abs() < 0.005,
            "lowest finger point {lowest} vs grip site {grip_z}"
        );
        // Closed fingers touch at hand y = 0 and do not overlap.
        let inner_plus = boxes[1].local.translation.y - boxes[1].half_extents.y;
        let inner_minus = boxes[2].local.translation.y + boxes[2].half_extents.y;
        assert!(inner_plus.abs() < 1e-12 && inner_minus.abs() < 1e-12);
        // Hand body sits above the fingers (towards the flange).
        let body_bottom = boxes[0].local.translation.z + boxes[0].half_extents.z;
        let finger_top = boxes[1].local.translation.z - boxes[1].half_extents.z;
        assert!(body_bottom >= finger_top && body_bottom < GRIP_SITE_OFFSET);
    }

    #[test]
    fn arm_boxes_are_valid_and_follow_links() {
        let boxes = arm_boxes();
        let mut seen = [false; 8];
        for b in &boxes {
            match b.frame {
                LinkFrame::Link(i) => {
                    assert!(i < 8);
                    seen[i] = true;
                }
                LinkFrame::Hand => panic!("arm box attached to hand"),
            }
            assert!(b.half_extents.min_element() > 0.0);
        }
        assert!(seen.iter().all(|s| *s), "every link has a box: {seen:?}");
        // At q = 0 the arm is an upright column: every box centre is within 0.2 m of the base
        // axis and between the base and the flange height.
        let k = PandaKinematics::new(DVec3::ZERO);
        let f = k.forward(&[0.0; 7]);
        for b in &boxes {
            let c = f.world_pose(b).translation;
            assert!(c.x.abs() < 0.2 && c.y.abs() < 0.2, "{b:?} at {c:?}");
            assert!(c.z > 0.0 && c.z < 1.1, "{b:?} at {c:?}");
        }
    }
}
