//! One PushCube / PushT environment: rapier3d physics, the end-effector controller, goal
//! procedure, ground-truth observations and metrics.
//!
//! # Control (push-envs-spec §4)
//! An action `a ∈ [−1, 1]³` sets the end-effector target `clamp(ee + 0.125·a, limits)`. The
//! original tracks it with an operational-space controller (kp = 150, critically damped); here
//! the closed gripper (hand + two fingers) is a kinematic body that follows the exact
//! critically damped response `ë = −ω²e − 2ωė`, ω = √150, integrated in closed form every
//! physics step (38 steps of 1/120 s per action). The orientation is held at the reset pose.
//! The arm's joint angles come from inverse kinematics of the tracked grip-site pose, so every
//! link pose is available for rendering. Deviation: only the hand and fingers collide with
//! objects, and the hand is infinitely strong (the original's torques are limited).
//!
//! # Episode protocol (§8)
//! `reset(seed)` draws colours (random-colour mode), samples a goal layout, settles it, pulls
//! the arm back with two steps of action (−1, 0, 0) and records the goal; then it samples the
//! initial layout with the arm at its default pose. Rapier's world is rebuilt for each layout,
//! so an episode depends on its seed only (bitwise).

use crate::config::{PushEnvConfig, Task};
use crate::geometry::*;
use crate::panda::{self, PandaFrames, PandaKinematics};
use ec_data::env::EnvError;
use ec_data::metrics::{EpisodeMetrics, angle_distance};
use glam::{DQuat, DVec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::math::{Pose, Rot3 as Quat, Vec3};
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

/// The pose of one object: position (metres) and yaw (radians, in (−π, π]).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ObjectPose {
    pub pos: [f64; 3],
    pub yaw: f64,
    /// Full orientation (x, y, z, w); objects can tip over, yaw alone does not say everything.
    pub quat: [f64; 4],
}

/// What the renderer needs to draw the goal image: object poses (hidden objects are `None`),
/// and the arm's joints after it was pulled back.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GoalSnapshot {
    pub objects: Vec<Option<ObjectPose>>,
    pub ee_pos: [f64; 3],
    pub arm_q: [f64; 7],
}

/// A PushCube / PushT environment.
pub struct PushEnv {
    cfg: PushEnvConfig,
    kin: PandaKinematics,
    /// Grip-site orientation at the default joint pose: held for the whole episode.
    ee_rot: DQuat,
    ee_default: DVec3,
    world: PhysicsWorld,
    hand: RigidBodyHandle,
    objects: Vec<RigidBodyHandle>,
    ee_pos: DVec3,
    ee_vel: DVec3,
    ee_target: DVec3,
    arm_q: [f64; 7],
    /// Palette index of every object.
    colors: Vec<usize>,
    goal: GoalSnapshot,
    seed: u64,
    steps: usize,
}

fn pose_f32(p: DVec3, r: DQuat) -> Pose {
    Pose::from_parts(p.as_vec3(), Quat::from_xyzw(r.x as f32, r.y as f32, r.z as f32, r.w as f32))
}

impl PushEnv {
    /// Builds an environment; call [`PushEnv::reset`] before stepping.
    pub fn new(cfg: PushEnvConfig) -> Result<Self, EnvError> {
        cfg.validate()?;
        let kin = PandaKinematics::new(panda::BASE_POSITION);
        let (ee_default, ee_rot) = kin.grip_site(&panda::DEFAULT_Q);
        let n = cfg.num_objects;
        let mut env = Self {
            kin,
            ee_rot,
            ee_default,
            world: PhysicsWorld::default(),
            hand: RigidBodyHandle::invalid(),
            objects: Vec::new(),
            ee_pos: ee_default,
            ee_vel: DVec3::ZERO,
            ee_target: ee_default,
            arm_q: panda::DEFAULT_Q,
            colors: (0..n).map(|j| j % cfg.num_colors).collect(),
            goal: GoalSnapshot {
                objects: vec![None; n],
                ee_pos: ee_default.to_array(),
                arm_q: panda::DEFAULT_Q,
            },
            seed: 0,
            steps: 0,
            cfg,
        };
        env.reset(0)?;
        Ok(env)
    }

    pub fn config(&self) -> &PushEnvConfig {
        &self.cfg
    }

    /// The seed of the current episode.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Steps taken since the last reset.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Palette index of every object (see [`crate::geometry::PALETTE`]).
    pub fn colors(&self) -> &[usize] {
        &self.colors
    }

    /// The goal of the current episode.
    pub fn goal(&self) -> &GoalSnapshot {
        &self.goal
    }

    /// Grip-site (end-effector) position, metres.
    pub fn ee_pos(&self) -> DVec3 {
        self.ee_pos
    }

    /// The current end-effector target (after clamping), metres.
    pub fn ee_target(&self) -> DVec3 {
        self.ee_target
    }

    /// Half extents (metres, world x and y) of the xy footprint of the fingers, the part of the
    /// hand that sweeps through objects; the orientation is held, so it is fixed.
    pub fn pusher_footprint(&self) -> [f64; 2] {
        let grip_from_hand =
            glam::DAffine3::from_translation(DVec3::new(0.0, 0.0, -panda::GRIP_SITE_OFFSET));
        let rot = glam::DAffine3::from_quat(self.ee_rot);
        let mut half = [0.0f64; 2];
        for b in panda::hand_boxes() {
            let m = rot * grip_from_hand * b.local;
            let mut lo = DVec3::splat(f64::INFINITY);
            let mut hi = DVec3::splat(f64::NEG_INFINITY);
            for i in 0..8 {
                let s = DVec3::new(
                    if i & 1 == 0 { -1.0 } else { 1.0 },
                    if i & 2 == 0 { -1.0 } else { 1.0 },
                    if i & 4 == 0 { -1.0 } else { 1.0 },
                );
                let p = m.transform_point3(s * b.half_extents);
                lo = lo.min(p);
                hi = hi.max(p);
            }
            // Only boxes reaching down to object height (top of a cube) can touch objects.
            if lo.z < (OBJECT_SPAWN_Z + CUBE_SIZE / 2.0) as f64 - EE_LIMITS_LO[2] {
                half[0] = half[0].max(lo.x.abs()).max(hi.x.abs());
                half[1] = half[1].max(lo.y.abs()).max(hi.y.abs());
            }
        }
        half
    }

    /// World-space bounding boxes (min, max) of the hand's colliders, for tests and debugging.
    pub fn hand_collider_aabbs(&self) -> Vec<([f32; 3], [f32; 3])> {
        self.world.bodies[self.hand]
            .colliders()
            .iter()
            .map(|&c| {
                let a = self.world.colliders[c].compute_aabb();
                (a.mins.to_array(), a.maxs.to_array())
            })
            .collect()
    }

    /// Joint angles of the arm (from inverse kinematics of the tracked grip site).
    pub fn arm_q(&self) -> [f64; 7] {
        self.arm_q
    }

    /// The arm's kinematic model.
    pub fn kinematics(&self) -> &PandaKinematics {
        &self.kin
    }

    /// World poses of every arm link, the hand and the grip site.
    pub fn arm_frames(&self) -> PandaFrames {
        self.kin.forward(&self.arm_q)
    }

    /// Current pose of every object.
    pub fn object_poses(&self) -> Vec<ObjectPose> {
        self.objects.iter().map(|&h| object_pose(&self.world.bodies[h])).collect()
    }

    /// Goal pose of object `j` (PushT objects share the goal of their colour: goals are tiled
    /// cyclically over `num_goal_objects`).
    pub fn goal_pose(&self, j: usize) -> ObjectPose {
        let g = j % self.cfg.num_goal_objects();
        // Goal objects are always placed; the `expect` documents the invariant.
        self.goal.objects[g].expect("goal objects 0..num_goal_objects are always placed")
    }

    /// Resets to a new episode drawn from `seed`: goal first, then the initial state.
    pub fn reset(&mut self, seed: u64) -> Result<(), EnvError> {
        self.seed = seed;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        if self.cfg.rand_color {
            let mut pool: Vec<usize> = (0..RAND_COLOR_POOL).collect();
            for i in 0..self.cfg.num_objects {
                let k = rng.random_range(i..pool.len());
                pool.swap(i, k);
            }
            self.colors = pool[..self.cfg.num_objects].to_vec();
        }
        // Goal: place the goal objects, settle for one sim step, pull the arm back twice. A
        // layout whose objects lie in the arm's way back is redrawn (deviation: the original
        // keeps it, with the object swept towards, often off, the table edge).
        let placed = self.cfg.num_goal_objects();
        let mut attempts = 0;
        let poses = loop {
            let goal_layout = self.sample_layout(&mut rng)?;
            self.build_world(&goal_layout, placed);
            for _ in 0..2 {
                self.step(&[-1.0, 0.0, 0.0])?;
            }
            let poses = self.object_poses();
            let undisturbed = goal_layout[..placed]
                .iter()
                .zip(&poses)
                .all(|(&(x, y, _), p)| (p.pos[0] - x).hypot(p.pos[1] - y) < GOAL_SETTLE_TOLERANCE);
            if undisturbed {
                break poses;
            }
            attempts += 1;
            if attempts >= SAMPLE_ROUNDS {
                return Err(EnvError::Config(format!(
                    "no goal layout in {SAMPLE_ROUNDS} tries left the arm's way back clear"
                )));
            }
        };
        self.goal = GoalSnapshot {
            objects: (0..self.cfg.num_objects).map(|j| (j < placed).then(|| poses[j])).collect(),
            ee_pos: self.ee_pos.to_array(),
            arm_q: self.arm_q,
        };
        // Initial state.
        let init_layout = self.sample_layout(&mut rng)?;
        self.build_world(&init_layout, self.cfg.num_objects);
        self.steps = 0;
        Ok(())
    }

    /// Like [`PushEnv::reset`] (the goal comes from `seed`), but the initial objects are placed
    /// at `layout` (x, y, yaw per object), as the original's `reset(set_init_states=...)`.
    pub fn reset_with_layout(
        &mut self,
        seed: u64,
        layout: &[(f64, f64, f64)],
    ) -> Result<(), EnvError> {
        if layout.len() != self.cfg.num_objects {
            return Err(EnvError::Config(format!(
                "layout has {} objects, the environment {}",
                layout.len(),
                self.cfg.num_objects
            )));
        }
        if let Some(bad) =
            layout.iter().find(|(x, y, a)| !(x.is_finite() && y.is_finite() && a.is_finite()))
        {
            return Err(EnvError::Config(format!("layout entry {bad:?} is not finite")));
        }
        self.reset(seed)?;
        self.build_world(layout, self.cfg.num_objects);
        Ok(())
    }

    /// Rejection-samples object xy (and yaw for T-blocks) as `_reset_init_cube_states`: object k
    /// keeps a minimum distance from the default EE and from objects 0..k.
    fn sample_layout(&self, rng: &mut ChaCha8Rng) -> Result<Vec<(f64, f64, f64)>, EnvError> {
        let min_d = match self.cfg.task {
            Task::PushCube => CUBE_MIN_SEPARATION,
            Task::PushT => T_MIN_SEPARATION,
        };
        let ee = (self.ee_default.x, self.ee_default.y);
        let mut out: Vec<(f64, f64, f64)> = Vec::with_capacity(self.cfg.num_objects);
        for k in 0..self.cfg.num_objects {
            let mut found = None;
            for _ in 0..SAMPLE_ROUNDS {
                let x = rng.random_range(SAMPLE_X[0]..SAMPLE_X[1]);
                let y = rng.random_range(SAMPLE_Y[0]..SAMPLE_Y[1]);
                let far = |(px, py): (f64, f64)| (x - px).hypot(y - py) >= min_d;
                if far(ee) && out.iter().all(|&(px, py, _)| far((px, py))) {
                    found = Some((x, y));
                    break;
                }
            }
            let Some((x, y)) = found else {
                return Err(EnvError::Config(format!(
                    "could not place object {k} of {} at ≥ {min_d:.4} m from the others in {SAMPLE_ROUNDS} tries: too many objects for the workspace",
                    self.cfg.num_objects
                )));
            };
            let yaw = match self.cfg.task {
                Task::PushCube => 0.0,
                Task::PushT => std::f64::consts::PI * (2.0 * rng.random::<f64>() - 1.0),
            };
            out.push((x, y, yaw));
        }
        Ok(out)
    }

    /// Rebuilds the physics world with objects 0..`placed` at `layout`; the others are disabled
    /// (hidden from the goal). The arm returns to its default pose at rest.
    fn build_world(&mut self, layout: &[(f64, f64, f64)], placed: usize) {
        let p = &self.cfg.physics;
        let mut w =
            PhysicsWorld { gravity: Vec3::new(0.0, 0.0, p.gravity), ..PhysicsWorld::default() };
        w.integration_parameters.dt = p.dt;
        w.integration_parameters.num_solver_iterations = p.solver_iterations;
        // Contact recycling keeps a pair's contact points while the pair moved less than 5 cm —
        // larger than a cube — so a finger sliding past a cube dragged it by stale contacts.
        w.integration_parameters.contact_recycling = false;
        let fixed_box = |half: [f32; 3], center: [f32; 3]| {
            ColliderBuilder::cuboid(half[0], half[1], half[2])
                .translation(Vec3::from_array(center))
                .friction(p.object_friction)
                .restitution(0.0)
        };
        w.insert_collider(fixed_box([2.0, 2.0, 0.05], [0.0, 0.0, -0.05]), None);
        w.insert_collider(fixed_box(TABLE_HALF_EXTENTS, TABLE_CENTER), None);
        w.insert_collider(fixed_box(STAND_HALF_EXTENTS, STAND_CENTER), None);

        self.objects.clear();
        for (j, &(x, y, yaw)) in layout.iter().enumerate() {
            let body = RigidBodyBuilder::dynamic()
                .translation(Vec3::new(x as f32, y as f32, OBJECT_SPAWN_Z))
                .rotation(Vec3::new(0.0, 0.0, yaw as f32))
                .can_sleep(false)
                .enabled(j < placed);
            let h = w.insert_body(body);
            let collider = |half: [f32; 3], center: [f32; 3]| {
                ColliderBuilder::cuboid(half[0], half[1], half[2])
                    .translation(Vec3::from_array(center))
                    .density(OBJECT_DENSITY)
                    .friction(p.object_friction)
                    .restitution(0.0)
            };
            match self.cfg.task {
                Task::PushCube => {
                    let half = CUBE_SIZE / 2.0;
                    w.insert_collider(collider([half; 3], [0.0; 3]), Some(h));
                }
                Task::PushT => {
                    for (c, half) in T_BOXES {
                        w.insert_collider(collider(half, c), Some(h));
                    }
                }
            }
            self.objects.push(h);
        }

        self.arm_q = panda::DEFAULT_Q;
        self.ee_pos = self.ee_default;
        self.ee_vel = DVec3::ZERO;
        self.ee_target = self.ee_default;
        let hand = w.insert_body(
            RigidBodyBuilder::kinematic_position_based()
                .pose(pose_f32(self.ee_pos, self.ee_rot))
                .can_sleep(false),
        );
        // Hand and finger boxes are given in the hand frame; the body frame is the grip site.
        let grip_from_hand =
            glam::DAffine3::from_translation(DVec3::new(0.0, 0.0, -panda::GRIP_SITE_OFFSET));
        for b in panda::hand_boxes() {
            let local = grip_from_hand * b.local;
            let (_, r, t) = local.to_scale_rotation_translation();
            let e = b.half_extents.as_vec3();
            w.insert_collider(
                ColliderBuilder::cuboid(e.x, e.y, e.z)
                    .position(pose_f32(t, r))
                    .friction(p.finger_friction)
                    .restitution(0.0),
                Some(hand),
            );
        }
        self.hand = hand;
        self.world = w;
        for _ in 0..p.steps_on_reset {
            self.physics_step();
        }
    }

    /// Advances the controller and the world by one physics step.
    fn physics_step(&mut self) {
        let dt = self.cfg.physics.dt as f64;
        let w = self.cfg.control.omega;
        // Exact solution of the critically damped error dynamics over dt.
        let e0 = self.ee_pos - self.ee_target;
        let v0 = self.ee_vel;
        let k = (-w * dt).exp();
        let c = v0 + w * e0;
        self.ee_pos = self.ee_target + (e0 + c * dt) * k;
        self.ee_vel = (v0 - w * c * dt) * k;
        let pose = pose_f32(self.ee_pos, self.ee_rot);
        self.world.bodies[self.hand].set_next_kinematic_position(pose);
        self.world.step();
    }

    /// Applies one action: `a ∈ [−1, 1]³` (values outside are clipped, as the original's
    /// `clipActions`). Non-finite values and a wrong dimension are errors.
    pub fn step(&mut self, action: &[f32]) -> Result<(), EnvError> {
        let a = check_action(action)?;
        let s = self.cfg.control.action_scale;
        let lo = DVec3::from_array(EE_LIMITS_LO);
        let hi = DVec3::from_array(EE_LIMITS_HI);
        let delta = DVec3::new(a[0] as f64, a[1] as f64, a[2] as f64)
            .clamp(DVec3::splat(-1.0), DVec3::ONE)
            * s;
        self.ee_target = (self.ee_pos + delta).clamp(lo, hi);
        for _ in 0..self.cfg.physics.steps_per_action {
            self.physics_step();
        }
        let ik = self.kin.solve_ik_weighted(
            &self.arm_q,
            self.ee_pos,
            self.ee_rot,
            &panda::IkOptions::default(),
            0.1,
        );
        self.arm_q = ik.q;
        self.steps += 1;
        Ok(())
    }

    /// Ground-truth entity matrix `[N+1, F]` row-major: the EE then the objects, each
    /// `[x, y, (yaw,) one_hot(N+1)]`.
    pub fn entity_state(&self) -> Vec<f32> {
        let poses = self.object_poses();
        self.entities(self.ee_pos.to_array(), poses.iter().map(|p| Some(*p)))
    }

    /// Goal entity matrix, same layout; object j carries the goal of its colour (tiled).
    pub fn goal_entity_state(&self) -> Vec<f32> {
        let goals: Vec<ObjectPose> = (0..self.cfg.num_objects).map(|j| self.goal_pose(j)).collect();
        self.entities(self.goal.ee_pos, goals.into_iter().map(Some))
    }

    fn entities(
        &self,
        ee: [f64; 3],
        objects: impl Iterator<Item = Option<ObjectPose>>,
    ) -> Vec<f32> {
        let n = self.cfg.num_objects;
        let f = self.cfg.entity_features();
        let with_yaw = self.cfg.task == Task::PushT;
        let mut out = vec![0f32; (n + 1) * f];
        let mut write = |row: usize, x: f64, y: f64, yaw: f64| {
            let r = &mut out[row * f..(row + 1) * f];
            r[0] = x as f32;
            r[1] = y as f32;
            let off = if with_yaw {
                r[2] = yaw as f32;
                3
            } else {
                2
            };
            r[off + row] = 1.0;
        };
        let (_, ee_yaw) = yaw_of(self.ee_rot);
        write(0, ee[0], ee[1], ee_yaw);
        for (j, p) in objects.enumerate() {
            if let Some(p) = p {
                write(j + 1, p.pos[0], p.pos[1], p.yaw);
            }
        }
        out
    }

    /// The paper's metrics for the current state (final-step metrics when called at the end).
    pub fn metrics(&self) -> EpisodeMetrics {
        let poses = self.object_poses();
        let n = poses.len();
        match self.cfg.task {
            Task::PushCube => {
                let d: Vec<f64> = poses
                    .iter()
                    .enumerate()
                    .map(|(j, p)| {
                        let g = self.goal_pose(j);
                        (p.pos[0] - g.pos[0]).hypot(p.pos[1] - g.pos[1])
                    })
                    .collect();
                cube_metrics(&d)
            }
            Task::PushT => {
                let d: Vec<f64> =
                    (0..n).map(|j| angle_distance(poses[j].yaw, self.goal_pose(j).yaw)).collect();
                t_metrics(&d)
            }
        }
    }
}

/// Cube metrics from per-object xy distances (metres).
pub fn cube_metrics(dists: &[f64]) -> EpisodeMetrics {
    let n = dists.len() as f64;
    let ok = dists.iter().filter(|&&d| d < CUBE_SUCCESS_DIST).count();
    EpisodeMetrics {
        success: ok == dists.len(),
        success_frac: ok as f64 / n,
        max_obj_dist: Some(dists.iter().cloned().fold(0.0, f64::max)),
        avg_obj_dist: Some(dists.iter().sum::<f64>() / n),
        avg_ori_dist: None,
        tasks_completed: None,
    }
}

/// T-block metrics from per-object orientation distances (radians, in [0, π]).
pub fn t_metrics(oris: &[f64]) -> EpisodeMetrics {
    let n = oris.len() as f64;
    let ok = oris.iter().filter(|&&d| d < T_SUCCESS_ORI).count();
    EpisodeMetrics {
        success: ok == oris.len(),
        success_frac: ok as f64 / n,
        max_obj_dist: None,
        avg_obj_dist: None,
        avg_ori_dist: Some(oris.iter().sum::<f64>() / n),
        tasks_completed: None,
    }
}

/// Validates an action of one environment.
pub fn check_action(action: &[f32]) -> Result<[f32; 3], EnvError> {
    let a: [f32; 3] = action.try_into().map_err(|_| {
        EnvError::Action(format!("expected 3 values (dx, dy, dz), got {}", action.len()))
    })?;
    if let Some(i) = a.iter().position(|v| !v.is_finite()) {
        return Err(EnvError::Action(format!("component {i} is not finite: {a:?}")));
    }
    Ok(a)
}

/// Yaw of an orientation: the heading of its rotated x axis, in (−π, π]. Returns (tilt, yaw)
/// where tilt is the angle between the rotated z axis and +z.
fn yaw_of(q: DQuat) -> (f64, f64) {
    let x = q * DVec3::X;
    let z = q * DVec3::Z;
    (z.z.clamp(-1.0, 1.0).acos(), x.y.atan2(x.x))
}

fn object_pose(b: &RigidBody) -> ObjectPose {
    let t = b.translation();
    let r = b.rotation();
    let q = DQuat::from_xyzw(r.x as f64, r.y as f64, r.z as f64, r.w as f64);
    ObjectPose {
        pos: [t.x as f64, t.y as f64, t.z as f64],
        yaw: yaw_of(q).1,
        quat: [q.x, q.y, q.z, q.w],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::random::RandomPolicy;

    fn cube_env(n: usize) -> PushEnv {
        PushEnv::new(PushEnvConfig::new(Task::PushCube, n)).expect("valid config")
    }

    fn rollout_bits(task: Task, n: usize, seed: u64, steps: usize) -> Vec<u32> {
        let mut env = PushEnv::new(PushEnvConfig::new(task, n)).expect("env");
        env.reset(seed).expect("reset");
        let mut pol = RandomPolicy::new(seed);
        let mut bits = Vec::new();
        for _ in 0..steps {
            env.step(&pol.act()).expect("step");
            bits.extend(env.entity_state().iter().map(|v| v.to_bits()));
            bits.extend(
                env.object_poses().iter().flat_map(|p| p.quat.map(|q| (q as f32).to_bits())),
            );
        }
        bits
    }

    #[test]
    fn same_seed_gives_bitwise_identical_rollouts() {
        for task in [Task::PushCube, Task::PushT] {
            let a = rollout_bits(task, 3, 11, 20);
            let b = rollout_bits(task, 3, 11, 20);
            assert_eq!(a, b, "{task:?}");
            let c = rollout_bits(task, 3, 12, 20);
            assert_ne!(a, c, "{task:?}: different seeds should differ");
        }
    }

    #[test]
    fn reset_is_independent_of_history() {
        // An episode depends on its seed only, not on what ran before in the same env.
        let mut env = cube_env(2);
        env.reset(5).expect("reset");
        let fresh = env.entity_state();
        let mut pol = RandomPolicy::new(1);
        for _ in 0..10 {
            env.step(&pol.act()).expect("step");
        }
        env.reset(5).expect("reset");
        assert_eq!(env.entity_state(), fresh);
    }

    #[test]
    fn pushed_cube_moves_and_stays_on_the_table() {
        let mut env = cube_env(1);
        env.reset(3).expect("reset");
        let cube = env.object_poses()[0];
        // Go behind the cube (−x side, 6 cm away), then push through it along +x.
        let behind = DVec3::new(cube.pos[0] - 0.06, cube.pos[1], 1.0525);
        for _ in 0..6 {
            let d = (behind - env.ee_pos()) / 0.125;
            // Detour around the cube in y when the straight line would hit it.
            env.step(&[d.x as f32, d.y as f32 + 0.3, d.z as f32]).expect("step");
        }
        for _ in 0..6 {
            let d = (DVec3::new(behind.x, behind.y, 1.0525) - env.ee_pos()) / 0.125;
            env.step(&[d.x as f32, d.y as f32, d.z as f32]).expect("step");
        }
        let before = env.object_poses()[0];
        for _ in 0..2 {
            env.step(&[0.5, 0.0, 0.0]).expect("step");
        }
        let after = env.object_poses()[0];
        assert!(after.pos[0] - before.pos[0] > 0.03, "cube did not move: {before:?} -> {after:?}");
        assert!(
            (after.pos[2] - OBJECT_SPAWN_Z as f64).abs() < 0.005,
            "cube left the table surface: {after:?}"
        );
    }

    #[test]
    fn objects_rest_on_the_table_under_random_actions() {
        let mut env = cube_env(3);
        env.reset(9).expect("reset");
        let mut pol = RandomPolicy::new(9);
        for _ in 0..40 {
            env.step(&pol.act()).expect("step");
            for p in env.object_poses() {
                let on_table = p.pos[0].abs() < 0.25 && p.pos[1].abs() < 0.3;
                if on_table {
                    // Never sunk into the table (tunnelling or penetration).
                    assert!(
                        p.pos[2] > TABLE_TOP as f64 + 0.012,
                        "object sank into the table: {p:?}"
                    );
                }
                assert!(p.pos[2] > -0.01, "object fell through the ground: {p:?}");
            }
        }
    }

    #[test]
    fn no_tunnelling_at_maximum_push_speed() {
        // Full actions (0.125 m target steps) drive the fingers into a cube at the highest speed
        // the controller reaches; the cube must be pushed ahead, never passed through.
        let mut env = cube_env(1);
        for y in [-0.01, 0.0, 0.012] {
            env.reset_with_layout(0, &[(0.10, y, 0.0)]).expect("reset");
            let start = env.object_poses()[0];
            let mut peak_speed: f64 = 0.0;
            for _ in 0..3 {
                let before = env.ee_pos();
                env.step(&[1.0, 0.0, 0.0]).expect("step");
                peak_speed = peak_speed.max((env.ee_pos() - before).length() / (38.0 / 120.0));
                let c = env.object_poses()[0];
                let ee = env.ee_pos();
                assert!(c.pos[0] > ee.x + 0.015, "fingers passed the cube: ee {ee:?}, cube {c:?}");
            }
            let end = env.object_poses()[0];
            assert!(end.pos[0] - start.pos[0] > 0.1, "cube not pushed: {start:?} -> {end:?}");
            assert!(peak_speed > 0.3, "not at full speed: {peak_speed} m/s");
        }
    }

    #[test]
    fn controller_follows_the_critically_damped_response() {
        // One action from rest toward a free target completes (1+ωt)e^(−ωt) ≈ 90% of the step.
        let mut env = cube_env(1);
        env.reset(0).expect("reset");
        for _ in 0..4 {
            env.step(&[0.0, 0.0, 0.5]).expect("step"); // settle into the height band
        }
        let y0 = env.ee_pos().y;
        let dy = if y0 < 0.0 { 0.5 } else { -0.5 };
        env.step(&[0.0, dy, 0.0]).expect("step");
        let moved = (env.ee_pos().y - y0).abs() / (0.125 * 0.5);
        let w = 150f64.sqrt();
        let t = 38.0 / 120.0;
        let expected = 1.0 - (1.0 + w * t) * (-w * t).exp();
        assert!((moved - expected).abs() < 0.02, "fraction {moved:.4}, expected {expected:.4}");
    }

    #[test]
    fn bad_input_is_an_error_not_a_panic() {
        let mut env = cube_env(1);
        assert!(matches!(env.step(&[f32::NAN, 0.0, 0.0]), Err(EnvError::Action(_))));
        assert!(matches!(env.step(&[0.0, f32::INFINITY, 0.0]), Err(EnvError::Action(_))));
        let e = env.step(&[0.0, 0.0]).expect_err("wrong dimension");
        assert!(e.to_string().contains("expected 3 values"), "{e}");
        let e = PushEnv::new(PushEnvConfig::new(Task::PushCube, 0)).err().expect("zero objects");
        assert!(e.to_string().contains("num_objects must be ≥ 1"), "{e}");
        let mut cfg = PushEnvConfig::new(Task::PushT, 2);
        cfg.num_colors = 3;
        assert!(PushEnv::new(cfg).is_err());
        let mut cfg = PushEnvConfig::new(Task::PushCube, 7);
        cfg.rand_color = true;
        assert!(PushEnv::new(cfg).is_err(), "7 distinct colours out of 6");
    }

    #[test]
    fn layouts_respect_workspace_and_separation() {
        for (task, n, min_d) in
            [(Task::PushCube, 6, CUBE_MIN_SEPARATION), (Task::PushT, 3, T_MIN_SEPARATION)]
        {
            let mut env = PushEnv::new(PushEnvConfig::new(task, n)).expect("env");
            for seed in 0..20 {
                env.reset(seed).expect("reset");
                let p = env.object_poses();
                let ee = env.ee_pos();
                for (j, a) in p.iter().enumerate() {
                    // Objects may settle a little, so allow 2 mm.
                    assert!(a.pos[0].abs() <= 0.152 && a.pos[1].abs() <= 0.202, "{a:?}");
                    assert!((a.pos[0] - ee.x).hypot(a.pos[1] - ee.y) >= min_d - 0.002);
                    for b in &p[..j] {
                        assert!((a.pos[0] - b.pos[0]).hypot(a.pos[1] - b.pos[1]) >= min_d - 0.002);
                    }
                }
            }
        }
    }

    #[test]
    fn goal_procedure_pulls_the_arm_back_and_hides_extra_t_blocks() {
        let mut cfg = PushEnvConfig::new(Task::PushT, 3);
        cfg.num_colors = 1;
        let mut env = PushEnv::new(cfg).expect("env");
        env.reset(4).expect("reset");
        let g = env.goal();
        // Two steps of action (−1, 0, 0) from x ≈ 0: the EE ends near the −x limit.
        assert!(g.ee_pos[0] < -0.2, "goal EE not pulled back: {:?}", g.ee_pos);
        assert!(g.objects[0].is_some() && g.objects[1].is_none() && g.objects[2].is_none());
        // All three T's share the single goal orientation; the initial EE is at the default.
        let goal = env.goal_entity_state();
        let f = env.config().entity_features();
        assert_eq!(goal[f + 2], goal[2 * f + 2]);
        assert_eq!(goal[f + 2], goal[3 * f + 2]);
        assert!(env.ee_pos().x.abs() < 0.01);
    }

    #[test]
    fn goal_layouts_are_not_disturbed_by_the_pull_back() {
        // Regression: objects in the arm's way back were swept to (or off) the table edge.
        let mut env = cube_env(3);
        for seed in 0..30 {
            env.reset(seed).expect("reset");
            for j in 0..3 {
                let g = env.goal_pose(j);
                assert!(g.pos[0].abs() <= 0.16 && g.pos[1].abs() <= 0.21, "seed {seed}: {g:?}");
                assert!((g.pos[2] - OBJECT_SPAWN_Z as f64).abs() < 0.005, "seed {seed}: {g:?}");
            }
        }
    }

    #[test]
    fn random_colours_are_distinct_and_vary() {
        let mut cfg = PushEnvConfig::new(Task::PushCube, 3);
        cfg.rand_color = true;
        let mut env = PushEnv::new(cfg).expect("env");
        let mut seen = std::collections::HashSet::new();
        for seed in 0..10 {
            env.reset(seed).expect("reset");
            let c = env.colors().to_vec();
            let distinct: std::collections::HashSet<_> = c.iter().collect();
            assert_eq!(distinct.len(), 3, "{c:?}");
            assert!(c.iter().all(|&k| k < RAND_COLOR_POOL));
            seen.insert(c);
        }
        assert!(seen.len() > 3);
    }

    #[test]
    fn entity_state_layout() {
        let mut env = PushEnv::new(PushEnvConfig::new(Task::PushT, 2)).expect("env");
        env.reset(1).expect("reset");
        let s = env.entity_state();
        let f = 3 + 3;
        assert_eq!(s.len(), 3 * f);
        let p = env.object_poses();
        for row in 0..3 {
            let one_hot = &s[row * f + 3..(row + 1) * f];
            let expect: Vec<f32> = (0..3).map(|i| if i == row { 1.0 } else { 0.0 }).collect();
            assert_eq!(one_hot, expect.as_slice());
        }
        assert_eq!(s[f], p[0].pos[0] as f32);
        assert_eq!(s[f + 2], p[0].yaw as f32);
    }

    #[test]
    fn metric_definitions_match_hand_computed_cases() {
        let m = cube_metrics(&[0.01, 0.039, 0.05]);
        assert!(!m.success);
        assert!((m.success_frac - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(m.max_obj_dist, Some(0.05));
        assert!((m.avg_obj_dist.expect("cubes") - 0.033).abs() < 1e-12);
        assert!(cube_metrics(&[0.0399, 0.0]).success);
        assert!(!cube_metrics(&[0.04]).success, "the threshold is strict");
        let t = t_metrics(&[0.1, 0.29]);
        assert!(t.success && t.max_obj_dist.is_none());
        assert!((t.avg_ori_dist.expect("T") - 0.195).abs() < 1e-12);
        assert!(!t_metrics(&[0.31, 0.0]).success);
        // The env computes them from poses: a fresh episode far from its goal is no success.
        let mut env = cube_env(1);
        env.reset(2).expect("reset");
        let p = env.object_poses()[0];
        let g = env.goal_pose(0);
        let d = (p.pos[0] - g.pos[0]).hypot(p.pos[1] - g.pos[1]);
        assert_eq!(env.metrics().avg_obj_dist, Some(d));
    }
}
