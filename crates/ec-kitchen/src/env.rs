//! One kitchen environment: the rapier world (kitchen, articulated objects, kettle, Panda
//! multibody), joint-velocity control, task bookkeeping, observations and metrics.
//!
//! # Control (the original's `KitchenV0.step` and Franka velocity mode)
//! An action is 9 values in [−1, 1] (clipped): 7 arm joint velocities, `a · 2 rad/s` (clipped to
//! the Panda's velocity limits), and 2 finger opening velocities, `a · 0.2 m/s`. For the 40
//! rapier steps of 2 ms of one action, each joint motor tracks `q₀ + v·t` (clamped to the joint
//! limits; a clamped joint gets velocity target 0), where `q₀` is the joint position measured at
//! the start of the action, as the original sets its position servos to `qpos + v·dt`.
//!
//! # Episode protocol
//! [`KitchenEnv::reset_episode`] draws, from the seed, the 4 requested tasks (uniformly among
//! the 35 sets of 4 of 7), the initial arm pose (home pose + small noise) and the kettle's
//! small offset on the bottom-left burner; every other object starts at joint position 0.
//! The world is rebuilt, so an episode depends only on its seed (bitwise). After every action
//! the requested tasks are checked with the original's test (see [`crate::tasks`]); a done task
//! is removed; the episode is over when none is left or after `episode_len` (280) actions.
//! [`KitchenEnv::reset`] also records a goal: the final observation of a scripted
//! demonstration of the same tasks from a different seed ([`crate::expert::goal_demo`]), as the
//! original evaluation conditions on the last frame of a dataset episode.

use crate::config::KitchenConfig;
use crate::layout::*;
use crate::robot::{self, NUM_DOFS, Q_LOWER, Q_UPPER, ROBOT_GROUP, Robot, VELOCITY_LIMITS};
use crate::scene::tag;
use crate::tasks::{ALL_TASKS, OBJECT_STATE_DIM, Task, kettle_to_original};
use ec_data::env::EnvError;
use ec_data::metrics::EpisodeMetrics;
use ec_data::scene::Scene;
use ec_sim_push::panda::{self, PandaKinematics};
use glam::{DQuat, DVec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::math::Vec3;
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

/// Observation length: 9 robot joint positions + 16 object joint states.
pub const OBS_DIM: usize = NUM_DOFS + OBJECT_STATE_DIM;
/// Action length: 7 arm joint velocities + 2 finger velocities.
pub const ACTION_DIM: usize = 9;
/// Entities of the ground-truth entity matrix: the robot, 4 knobs, the switch, the sliding
/// door, the hinge cabinet, the microwave, the kettle.
pub const NUM_ENTITIES: usize = 10;
/// Features per entity: the entity's joint state padded to 9, then a one-hot of its row.
pub const ENTITY_FEATURES: usize = 9 + NUM_ENTITIES;
/// Object-state ranges of the entities 1..10 (row r holds `object_state[ENTITY_SLICES[r-1]]`).
pub const ENTITY_SLICES: [std::ops::Range<usize>; NUM_ENTITIES - 1] =
    [0..1, 1..2, 2..3, 3..4, 4..5, 5..6, 6..8, 8..9, 9..16];

/// Grip-site position of the home pose (the arm above the front of the counter, the gripper
/// pointing down, fingers travelling along y).
pub const HOME_GRIP: DVec3 = DVec3::new(0.30, 0.0, 1.12);

/// The tool orientation pointing straight down with the fingers travelling along world y (the
/// Panda's default hand orientation, hand x along world +x).
pub fn down_rotation() -> DQuat {
    DQuat::from_rotation_x(std::f64::consts::PI)
}

/// The home arm pose: IK of [`HOME_GRIP`] with [`down_rotation`] from the Panda's default pose.
pub fn home_q() -> [f64; 7] {
    static HOME: std::sync::OnceLock<[f64; 7]> = std::sync::OnceLock::new();
    *HOME.get_or_init(|| {
        let kin = PandaKinematics::new(ROBOT_BASE.as_dvec3());
        // Walk there from the default pose so the solution stays on its branch.
        let mut q = panda::DEFAULT_Q;
        let (p0, r0) = kin.grip_site(&q);
        let opts = panda::IkOptions::default();
        for k in 1..=50 {
            let f = k as f64 / 50.0;
            q = kin.solve_ik(&q, p0.lerp(HOME_GRIP, f), r0.slerp(down_rotation(), f), &opts).q;
        }
        q
    })
}

/// An articulated object: its body and the multibody joint that holds it to the world.
#[derive(Debug, Clone, Copy)]
struct ObjJoint {
    joint: MultibodyJointHandle,
    prismatic: bool,
}

#[derive(Debug, Clone, Copy)]
struct Objects {
    knobs: [ObjJoint; 4],
    switch: ObjJoint,
    slide: ObjJoint,
    hinges: [ObjJoint; 2],
    micro: ObjJoint,
    kettle: RigidBodyHandle,
}

/// The goal of an episode: the requested tasks and the final observation of a demonstration
/// that completed them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Goal {
    pub tasks: Vec<Task>,
    /// `[OBS_DIM]`
    pub obs: Vec<f32>,
    /// `[NUM_ENTITIES, ENTITY_FEATURES]`
    pub entity_state: Vec<f32>,
    /// What the goal looks like (for the goal image).
    pub scene: Scene,
    /// Whether the demonstration completed every task.
    pub complete: bool,
}

/// A kitchen environment.
pub struct KitchenEnv {
    cfg: KitchenConfig,
    kin: PandaKinematics,
    world: PhysicsWorld,
    robot: Robot,
    objects: Objects,
    tasks: Vec<Task>,
    remaining: Vec<Task>,
    completed: Vec<Task>,
    steps: usize,
    seed: u64,
    goal: Option<Goal>,
}

/// Collision groups: the fixed kitchen, the articulated objects and the kettle. Fixed boxes and
/// articulated objects never touch each other (joint limits hold the objects in place; a door
/// pressed against its carcass by a contact and a joint limit at once is overconstrained and
/// goes NaN with stiff contacts); everything touches the robot and the kettle.
const KITCHEN_GROUP: Group = Group::GROUP_2;
/// A fixed box of the layout: centre and half extents.
type FixedBox = ([f32; 3], [f32; 3]);
const OBJECT_GROUP: Group = Group::GROUP_3;
const KETTLE_GROUP: Group = Group::GROUP_4;

fn groups_all() -> InteractionGroups {
    InteractionGroups::new(KITCHEN_GROUP, ROBOT_GROUP.union(KETTLE_GROUP), InteractionTestMode::And)
}

fn object_groups() -> InteractionGroups {
    InteractionGroups::new(OBJECT_GROUP, ROBOT_GROUP.union(KETTLE_GROUP), InteractionTestMode::And)
}

fn kettle_groups() -> InteractionGroups {
    InteractionGroups::new(KETTLE_GROUP, Group::ALL, InteractionTestMode::And)
}

fn groups_none() -> InteractionGroups {
    InteractionGroups::new(Group::NONE, Group::NONE, InteractionTestMode::And)
}

fn cuboid(center: [f32; 3], half: [f32; 3], friction: f32, t: u128) -> ColliderBuilder {
    ColliderBuilder::cuboid(half[0], half[1], half[2])
        .translation(Vec3::from_array(center))
        .friction(friction)
        .restitution(0.0)
        .collision_groups(groups_all())
        .user_data(t)
}

/// Checks an action: 9 finite values.
pub fn check_action(action: &[f32]) -> Result<[f32; ACTION_DIM], EnvError> {
    let a: [f32; ACTION_DIM] = action.try_into().map_err(|_| {
        EnvError::Action(format!(
            "expected {ACTION_DIM} values (7 joint velocities, 2 finger velocities), got {}",
            action.len()
        ))
    })?;
    if let Some(i) = a.iter().position(|v| !v.is_finite()) {
        return Err(EnvError::Action(format!("component {i} is not finite: {a:?}")));
    }
    Ok(a)
}

impl KitchenEnv {
    /// Builds an environment (reset with seed 0, without a goal).
    pub fn new(cfg: KitchenConfig) -> Result<Self, EnvError> {
        cfg.validate()?;
        let kin = PandaKinematics::new(ROBOT_BASE.as_dvec3());
        let dummy = ObjJoint { joint: MultibodyJointHandle::invalid(), prismatic: false };
        let mut env = Self {
            cfg,
            kin,
            world: PhysicsWorld::default(),
            robot: Robot {
                base: RigidBodyHandle::invalid(),
                links: [RigidBodyHandle::invalid(); 7],
                fingers: [RigidBodyHandle::invalid(); 2],
                joints: [MultibodyJointHandle::invalid(); NUM_DOFS],
            },
            objects: Objects {
                knobs: [dummy; 4],
                switch: dummy,
                slide: dummy,
                hinges: [dummy; 2],
                micro: dummy,
                kettle: RigidBodyHandle::invalid(),
            },
            tasks: Vec::new(),
            remaining: Vec::new(),
            completed: Vec::new(),
            steps: 0,
            seed: 0,
            goal: None,
        };
        env.reset_episode(0)?;
        Ok(env)
    }

    pub fn config(&self) -> &KitchenConfig {
        &self.cfg
    }

    /// The arm's kinematic model (base at [`ROBOT_BASE`]).
    pub fn kinematics(&self) -> &PandaKinematics {
        &self.kin
    }

    pub fn world(&self) -> &PhysicsWorld {
        &self.world
    }

    /// The robot's bodies and joints.
    pub fn robot(&self) -> &Robot {
        &self.robot
    }

    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Actions taken since the reset.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The requested tasks, in [`ALL_TASKS`] order.
    pub fn tasks(&self) -> &[Task] {
        &self.tasks
    }

    /// Requested tasks not done yet.
    pub fn remaining(&self) -> &[Task] {
        &self.remaining
    }

    /// Done tasks, in the order they were completed.
    pub fn completed(&self) -> &[Task] {
        &self.completed
    }

    /// Whether the episode is over: every task done, or the step cap reached.
    pub fn is_done(&self) -> bool {
        self.remaining.is_empty() || self.steps >= self.cfg.episode_len
    }

    /// The episode's goal, if one was recorded ([`Self::reset`] or [`Self::set_goal`]).
    pub fn goal(&self) -> Option<&Goal> {
        self.goal.as_ref()
    }

    /// Sets the goal (e.g. the final observation of a dataset episode, as the original's
    /// evaluation does) and the requested tasks to `goal.tasks`.
    pub fn set_goal(&mut self, goal: Goal) -> Result<(), EnvError> {
        if goal.obs.len() != OBS_DIM || goal.entity_state.len() != NUM_ENTITIES * ENTITY_FEATURES {
            return Err(EnvError::Config(format!(
                "goal needs {OBS_DIM} observation values and {} entity values, got {} and {}",
                NUM_ENTITIES * ENTITY_FEATURES,
                goal.obs.len(),
                goal.entity_state.len()
            )));
        }
        self.set_tasks(&goal.tasks)?;
        self.goal = Some(goal);
        Ok(())
    }

    /// Replaces the requested tasks (before the first step of an episode).
    pub fn set_tasks(&mut self, tasks: &[Task]) -> Result<(), EnvError> {
        if tasks.is_empty() {
            return Err(EnvError::Config("an episode needs at least one task, got none".into()));
        }
        let mut t = tasks.to_vec();
        t.sort();
        t.dedup();
        if t.len() != tasks.len() {
            return Err(EnvError::Config(format!("tasks must be distinct, got {tasks:?}")));
        }
        self.tasks = t.clone();
        self.remaining = t;
        self.completed.clear();
        self.update_tasks();
        Ok(())
    }

    /// Resets to the episode drawn from `seed` and records its goal from a scripted
    /// demonstration of the same tasks ([`crate::expert::goal_demo`]).
    pub fn reset(&mut self, seed: u64) -> Result<(), EnvError> {
        self.reset_episode(seed)?;
        let goal = crate::expert::goal_demo(&self.cfg, seed, &self.tasks)?;
        self.goal = Some(goal);
        Ok(())
    }

    /// Resets to the episode drawn from `seed` without a goal (dataset collection uses the
    /// episode's own final observation as its goal).
    pub fn reset_episode(&mut self, seed: u64) -> Result<(), EnvError> {
        self.seed = seed;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut pool = ALL_TASKS.to_vec();
        for i in 0..self.cfg.tasks_per_episode {
            let k = rng.random_range(i..pool.len());
            pool.swap(i, k);
        }
        let mut tasks = pool[..self.cfg.tasks_per_episode].to_vec();
        tasks.sort();
        let n = &self.cfg.init;
        let home = home_q();
        let mut q = [0.0; NUM_DOFS];
        for i in 0..7 {
            q[i] = home[i] + n.arm_q * (2.0 * rng.random::<f64>() - 1.0);
        }
        q[7] = robot::FINGER_MAX;
        q[8] = robot::FINGER_MAX;
        let kx = n.kettle_xy * (2.0 * rng.random::<f64>() - 1.0);
        let ky = n.kettle_xy * (2.0 * rng.random::<f64>() - 1.0);
        let kyaw = n.kettle_yaw * (2.0 * rng.random::<f64>() - 1.0);
        self.build_world(&q, [kx, ky], kyaw);
        self.steps = 0;
        self.goal = None;
        self.tasks = tasks.clone();
        self.remaining = tasks;
        self.completed.clear();
        Ok(())
    }

    fn build_world(&mut self, q: &[f64; NUM_DOFS], kettle_offset: [f64; 2], kettle_yaw: f64) {
        let p = &self.cfg.physics;
        let mut w =
            PhysicsWorld { gravity: Vec3::new(0.0, 0.0, p.gravity), ..PhysicsWorld::default() };
        w.integration_parameters.dt = p.dt;
        w.integration_parameters.num_solver_iterations = p.solver_iterations;
        // Rapier's soft contacts scale with the effective mass: at the default 30 Hz the 70 N
        // fingers squeeze through a 2 cm handle. Stiff contacts hold a pinch within ~1 mm.
        w.integration_parameters.contact_softness.natural_frequency = p.contact_frequency;
        w.integration_parameters.static_contact_softness.natural_frequency = p.contact_frequency;
        let f = p.kitchen_friction;
        // Fixed kitchen.
        let fixed: [(FixedBox, u128); 9] = [
            (FLOOR, tag::FLOOR),
            (PEDESTAL, tag::PEDESTAL),
            (COUNTER, tag::COUNTER),
            (WALL, tag::WALL),
            (COOKTOP, tag::COOKTOP),
            (SWITCH_PANEL, tag::SWITCH_PANEL),
            (SLIDE_CABINET, tag::CABINET),
            (HINGE_CABINET, tag::CABINET),
            (MICROWAVE, tag::MICROWAVE),
        ];
        for ((c, h), t) in fixed {
            w.insert_collider(cuboid(c, h, f, t), None);
        }
        for (i, b) in BURNERS.iter().enumerate() {
            let c = [b[0], b[1], BURNER_TOP - BURNER_HALF[2]];
            w.insert_collider(cuboid(c, BURNER_HALF, f, tag::BURNER + i as u128), None);
        }
        for k in KNOBS {
            let c = [k[0], k[1], COUNTER_TOP + KNOB_RING_HALF[2]];
            w.insert_collider(
                cuboid(c, KNOB_RING_HALF, f, tag::KNOB_RING).collision_groups(groups_none()),
                None,
            );
        }
        w.insert_collider(
            cuboid(LAMP.0, LAMP.1, f, tag::LAMP).collision_groups(groups_none()),
            None,
        );

        let obj = &self.cfg.objects;
        let x_to_z = DQuat::from_rotation_y(-std::f64::consts::FRAC_PI_2);
        let vertical = |x: f32, y: f32, z: f32| (DVec3::new(x as f64, y as f64, z as f64), x_to_z);
        // Knobs: disc + bar, axis +z through the knob centre at the counter top.
        let mut knobs = Vec::with_capacity(4);
        for k in KNOBS {
            let boxes = [
                ([0.0, 0.0, KNOB_DISC.0], KNOB_DISC.1, tag::KNOB),
                ([0.0, 0.0, KNOB_BAR.0], KNOB_BAR.1, tag::KNOB),
            ];
            knobs.push(add_object(
                &mut w,
                vertical(k[0], k[1], COUNTER_TOP),
                false,
                [-1.57, 0.0],
                &boxes,
                0.4,
                f,
                obj.knob_friction,
                obj.damping * 0.1,
            ));
        }
        // Light switch: lever about +x.
        let switch = add_object(
            &mut w,
            (SWITCH_HINGE.as_dvec3(), DQuat::IDENTITY),
            false,
            [-0.7, 0.0],
            &[(SWITCH_LEVER.0, SWITCH_LEVER.1, tag::SWITCH_LEVER)],
            0.2,
            f,
            obj.switch_friction,
            obj.damping * 0.1,
        );
        // Sliding door along +y, with its handle.
        let (sc, sh) = SLIDE_DOOR;
        let slide = add_object(
            &mut w,
            (
                DVec3::new(sc[0] as f64, sc[1] as f64, sc[2] as f64),
                DQuat::from_rotation_z(std::f64::consts::FRAC_PI_2),
            ),
            true,
            [0.0, 0.44],
            &[
                ([0.0, 0.0, 0.0], sh, tag::SLIDE_DOOR),
                (SLIDE_HANDLE.0, SLIDE_HANDLE.1, tag::HANDLE),
                handle_post(SLIDE_HANDLE.0, SLIDE_HANDLE.1, 1.0),
                handle_post(SLIDE_HANDLE.0, SLIDE_HANDLE.1, -1.0),
            ],
            2.0,
            f,
            obj.slide_friction,
            obj.damping,
        );
        // Hinged doors: left (outer hinge, opens with negative angles) and right.
        let (width, half_t, half_h, cz) = HINGE_DOOR;
        let (hd, hs, hz, hh) = HINGE_HANDLE;
        let mut hinges = Vec::with_capacity(2);
        for (hinge, sign, limits) in
            [(HINGE_LEFT, -1.0f32, [-1.57, 0.0]), (HINGE_RIGHT, 1.0f32, [0.0, 1.57])]
        {
            let handle_c = [-hs, sign * hd, hz];
            hinges.push(add_object(
                &mut w,
                vertical(hinge[0], hinge[1], cz),
                false,
                limits,
                &[
                    (
                        [0.0, sign * (width / 2.0), 0.0],
                        [half_t, width / 2.0 - 0.003, half_h],
                        tag::HINGE_DOOR,
                    ),
                    (handle_c, hh, tag::HANDLE),
                    handle_post(handle_c, hh, 1.0),
                    handle_post(handle_c, hh, -1.0),
                ],
                2.0,
                f,
                obj.door_friction,
                obj.damping,
            ));
        }
        // Microwave door: hinge at its left edge, the door extends along −y.
        let (mw, mt, mh, mz) = MICRO_DOOR;
        let (md, ms, mhz, mhh) = MICRO_HANDLE;
        let handle_c = [-ms, -md, mhz];
        let micro = add_object(
            &mut w,
            vertical(MICRO_HINGE[0], MICRO_HINGE[1], mz),
            false,
            [-2.094, 0.0],
            &[
                ([0.0, -mw / 2.0, 0.0], [mt, mw / 2.0 - 0.003, mh], tag::MICRO_DOOR),
                (handle_c, mhh, tag::HANDLE),
                handle_post(handle_c, mhh, 1.0),
                handle_post(handle_c, mhh, -1.0),
            ],
            1.5,
            f,
            obj.door_friction,
            obj.damping,
        );
        // Kettle: a free body on the bottom-left burner.
        let b = BURNERS[1];
        let kettle = w.insert_body(
            RigidBodyBuilder::dynamic()
                .translation(Vec3::new(
                    b[0] + kettle_offset[0] as f32,
                    b[1] + kettle_offset[1] as f32,
                    BURNER_TOP + 0.0005,
                ))
                .rotation(Vec3::new(0.0, 0.0, kettle_yaw as f32))
                .can_sleep(false),
        );
        let vol: f32 = KETTLE_BOXES.iter().map(|(_, h)| 8.0 * h[0] * h[1] * h[2]).sum();
        for (c, h) in KETTLE_BOXES {
            w.insert_collider(
                cuboid(c, h, p.kettle_friction, tag::KETTLE)
                    .density(KETTLE_MASS / vol)
                    .collision_groups(kettle_groups()),
                Some(kettle),
            );
        }
        self.objects = Objects {
            knobs: [knobs[0], knobs[1], knobs[2], knobs[3]],
            switch,
            slide,
            hinges: [hinges[0], hinges[1]],
            micro,
            kettle,
        };
        let robot_filter =
            InteractionGroups::new(ROBOT_GROUP, Group::ALL, InteractionTestMode::And);
        self.robot = Robot::build(
            &mut w,
            &self.kin,
            q,
            p.robot_friction,
            &self.cfg.control.gains,
            robot_filter,
        );
        self.world = w;
    }

    /// Joint positions of the robot: 7 arm angles (rad), 2 finger openings (m).
    pub fn robot_q(&self) -> [f64; NUM_DOFS] {
        self.robot.q(&self.world)
    }

    /// Joint velocities of the robot.
    pub fn robot_qd(&self) -> [f64; NUM_DOFS] {
        self.robot.qd(&self.world)
    }

    /// The arm joint angles.
    pub fn arm_q(&self) -> [f64; 7] {
        let q = self.robot_q();
        std::array::from_fn(|i| q[i])
    }

    /// Grip-site position and orientation from the measured joint angles.
    pub fn grip_site(&self) -> (DVec3, DQuat) {
        self.kin.grip_site(&self.arm_q())
    }

    fn joint_coord(&self, o: &ObjJoint) -> f64 {
        let (mb, id) = self.world.multibody_joints.get(o.joint).expect("object joint");
        let c = mb.link(id).expect("object link").joint.coords();
        if o.prismatic { c[0] as f64 } else { c[3] as f64 }
    }

    /// Kettle pose in our frame: bottom-centre position and orientation.
    pub fn kettle_pose(&self) -> (DVec3, DQuat) {
        let a = robot::body_affine(&self.world.bodies[self.objects.kettle]);
        let (_, r, t) = a.to_scale_rotation_translation();
        (t, r)
    }

    /// The 16 object joint states (layout in [`crate::tasks`]).
    pub fn object_state(&self) -> [f64; OBJECT_STATE_DIM] {
        let o = &self.objects;
        let mut s = [0.0; OBJECT_STATE_DIM];
        for (v, k) in s.iter_mut().zip(&o.knobs) {
            *v = self.joint_coord(k);
        }
        s[4] = self.joint_coord(&o.switch);
        s[5] = self.joint_coord(&o.slide);
        s[6] = self.joint_coord(&o.hinges[0]);
        s[7] = self.joint_coord(&o.hinges[1]);
        s[8] = self.joint_coord(&o.micro);
        let (p, r) = self.kettle_pose();
        s[9..16].copy_from_slice(&kettle_to_original(p, r));
        s
    }

    /// The ground-truth observation: robot joint positions then object states, `[OBS_DIM]`.
    pub fn obs(&self) -> Vec<f32> {
        self.robot_q().iter().chain(self.object_state().iter()).map(|&v| v as f32).collect()
    }

    /// The entity matrix `[NUM_ENTITIES, ENTITY_FEATURES]` of an observation.
    pub fn entity_state_of(obs: &[f32]) -> Vec<f32> {
        let mut out = vec![0f32; NUM_ENTITIES * ENTITY_FEATURES];
        let mut row = |r: usize, vals: &[f32]| {
            let o = &mut out[r * ENTITY_FEATURES..(r + 1) * ENTITY_FEATURES];
            o[..vals.len()].copy_from_slice(vals);
            o[9 + r] = 1.0;
        };
        row(0, &obs[..NUM_DOFS]);
        for (k, sl) in ENTITY_SLICES.iter().enumerate() {
            row(k + 1, &obs[NUM_DOFS + sl.start..NUM_DOFS + sl.end]);
        }
        out
    }

    /// The current entity matrix.
    pub fn entity_state(&self) -> Vec<f32> {
        Self::entity_state_of(&self.obs())
    }

    /// The goal entity matrix (zeros without a goal).
    pub fn goal_entity_state(&self) -> Vec<f32> {
        match &self.goal {
            Some(g) => g.entity_state.clone(),
            None => vec![0.0; NUM_ENTITIES * ENTITY_FEATURES],
        }
    }

    /// Applies one action (see the module docs). Wrong dimension, non-finite values and
    /// stepping a finished episode are errors; values outside [−1, 1] are clipped.
    pub fn step(&mut self, action: &[f32]) -> Result<(), EnvError> {
        let a = check_action(action)?;
        if self.is_done() {
            return Err(EnvError::Other(format!(
                "the episode is over ({} steps, {} of {} tasks left): reset first",
                self.steps,
                self.remaining.len(),
                self.tasks.len()
            )));
        }
        let c = &self.cfg.control;
        let q0 = self.robot.q(&self.world);
        let mut v = [0.0f64; NUM_DOFS];
        for i in 0..7 {
            v[i] = (a[i].clamp(-1.0, 1.0) as f64 * c.joint_speed)
                .clamp(-VELOCITY_LIMITS[i], VELOCITY_LIMITS[i]);
        }
        for i in 7..NUM_DOFS {
            v[i] = a[i].clamp(-1.0, 1.0) as f64 * c.finger_speed;
        }
        let dt = self.cfg.physics.dt as f64;
        let gains = c.gains;
        for k in 1..=self.cfg.physics.steps_per_action {
            let t = k as f64 * dt;
            let mut pos = [0.0; NUM_DOFS];
            let mut vel = v;
            for i in 0..NUM_DOFS {
                let p = q0[i] + v[i] * t;
                pos[i] = p.clamp(Q_LOWER[i], Q_UPPER[i]);
                if pos[i] != p {
                    vel[i] = 0.0;
                }
            }
            self.robot.set_targets(&mut self.world, &pos, &vel, &gains);
            self.world.step();
        }
        self.steps += 1;
        self.update_tasks();
        Ok(())
    }

    fn update_tasks(&mut self) {
        let s = self.object_state();
        let (done, left): (Vec<Task>, Vec<Task>) =
            self.remaining.iter().partition(|t| t.is_done(&s));
        self.completed.extend(done);
        self.remaining = left;
    }

    /// The paper's kitchen metrics: `tasks_completed` (requested tasks done), `success` (all
    /// of them), `success_frac` (the fraction).
    pub fn metrics(&self) -> EpisodeMetrics {
        let n = self.tasks.len().max(1) as f64;
        let done = self.completed.len() as f64;
        EpisodeMetrics {
            success: self.remaining.is_empty(),
            success_frac: done / n,
            max_obj_dist: None,
            avg_obj_dist: None,
            avg_ori_dist: None,
            tasks_completed: Some(done),
        }
    }

    /// The goal scene (the current scene without a goal).
    pub fn goal_scene(&self) -> Scene {
        match &self.goal {
            Some(g) => g.scene.clone(),
            None => self.scene(),
        }
    }

    /// Takes the current state as the goal (the last frame of a demonstration).
    pub fn snapshot_goal(&self) -> Goal {
        let obs = self.obs();
        Goal {
            tasks: self.tasks.clone(),
            entity_state: Self::entity_state_of(&obs),
            obs,
            scene: self.scene(),
            complete: self.remaining.is_empty(),
        }
    }
}

/// A post joining a handle bar to its door: at the bar's top or bottom (`end` ±1), from the
/// bar back to the door face.
fn handle_post(bar_c: [f32; 3], bar_h: [f32; 3], end: f32) -> ([f32; 3], [f32; 3], u128) {
    let depth = -bar_c[0] - 0.01; // from the bar's back to the door's front face
    (
        [bar_c[0] + bar_h[0] + depth / 2.0 - 0.0005, bar_c[1], bar_c[2] + end * (bar_h[2] - 0.006)],
        [depth / 2.0, 0.006, 0.006],
        tag::HANDLE,
    )
}

/// Adds an articulated object: a fixed anchor at `frame` (position, rotation taking x onto the
/// joint axis) and a dynamic body holding `boxes` (centre, half extents, tag; in a frame at
/// `frame`'s position with world axes), on a 1-DoF multibody joint.
#[allow(clippy::too_many_arguments)]
fn add_object(
    w: &mut PhysicsWorld,
    (origin, axis_rot): (DVec3, DQuat),
    prismatic: bool,
    limits: [f32; 2],
    boxes: &[([f32; 3], [f32; 3], u128)],
    mass: f32,
    friction: f32,
    dry_friction: f32,
    damping: f32,
) -> ObjJoint {
    let pose = robot::pose(origin, DQuat::IDENTITY);
    let anchor = w.insert_body(RigidBodyBuilder::fixed().pose(pose));
    let body = w.insert_body(RigidBodyBuilder::dynamic().pose(pose).can_sleep(false));
    let vol: f32 = boxes.iter().map(|(_, h, _)| 8.0 * h[0] * h[1] * h[2]).sum();
    for &(c, h, t) in boxes {
        w.insert_collider(
            cuboid(c, h, friction, t).density(mass / vol).collision_groups(object_groups()),
            Some(body),
        );
    }
    let frame = robot::pose(DVec3::ZERO, axis_rot);
    let (mask, axis) = if prismatic {
        (JointAxesMask::LOCKED_PRISMATIC_AXES, JointAxis::LinX)
    } else {
        (JointAxesMask::LOCKED_REVOLUTE_AXES, JointAxis::AngX)
    };
    let joint = GenericJointBuilder::new(mask)
        .local_frame1(frame)
        .local_frame2(frame)
        .limits(axis, limits)
        .contacts_enabled(false)
        .build();
    let handle = w.insert_multibody_joint(anchor, body, joint).expect("object joint");
    let (mb, _) = w.multibody_joints.get_mut(handle).expect("object multibody");
    mb.frictions_mut().fill(dry_friction);
    mb.damping_mut().fill(damping);
    ObjJoint { joint: handle, prismatic }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rollout::RandomPolicy;

    fn env(seed: u64) -> KitchenEnv {
        let mut e = KitchenEnv::new(KitchenConfig::default()).expect("env");
        e.reset_episode(seed).expect("reset");
        e
    }

    #[test]
    fn multibody_links_match_the_panda_kinematics() {
        let e = env(3);
        let fk = e.kinematics().forward(&e.arm_q());
        let phys = e.robot().link_poses(e.world());
        for (i, p) in phys.iter().enumerate() {
            let d = (fk.links[i + 1].translation - p.translation).length();
            let r = DQuat::from_mat3(&fk.links[i + 1].matrix3)
                .angle_between(DQuat::from_mat3(&p.matrix3));
            assert!(d < 1e-5 && r < 1e-4, "link {}: {d} m, {r} rad", i + 1);
        }
        // The reset pose is the home pose plus at most the configured noise.
        let home = home_q();
        for (q, h) in e.arm_q().iter().zip(home) {
            assert!((q - h).abs() <= e.config().init.arm_q + 1e-6);
        }
    }

    #[test]
    fn action_one_commands_two_rad_per_second() {
        let mut e = env(4);
        let q0 = e.robot_q();
        for _ in 0..5 {
            e.step(&[0.5, 0.0, 0.0, 0.0, 0.0, 0.0, -0.5, -1.0, -1.0]).expect("step");
        }
        let q1 = e.robot_q();
        // 0.5 · 2 rad/s · 5 · 0.08 s = 0.4 rad; the servo lags by a few mrad.
        assert!((q1[0] - q0[0] - 0.4).abs() < 0.02, "{}", q1[0] - q0[0]);
        assert!((q1[6] - q0[6] + 0.4).abs() < 0.02, "{}", q1[6] - q0[6]);
        for i in 1..6 {
            assert!((q1[i] - q0[i]).abs() < 0.02, "joint {i} moved {}", q1[i] - q0[i]);
        }
        // The fingers close (0.2 m/s for 0.4 s would be 8 cm: they stop at 0).
        assert!(q1[7] < 1e-3 && q1[8] < 1e-3, "{q1:?}");
    }

    #[test]
    fn joint_limits_hold_under_saturated_actions() {
        let mut e = env(5);
        let tol = [0.02; NUM_DOFS];
        for sign in [1.0f32, -1.0] {
            for _ in 0..40 {
                e.step(&[sign; ACTION_DIM]).expect("step");
                let q = e.robot_q();
                for i in 0..NUM_DOFS {
                    assert!(
                        q[i] >= Q_LOWER[i] - tol[i] && q[i] <= Q_UPPER[i] + tol[i],
                        "joint {i} at {} outside [{}, {}]",
                        q[i],
                        Q_LOWER[i],
                        Q_UPPER[i]
                    );
                }
            }
        }
        let s = e.object_state();
        assert!(s.iter().all(|v| v.is_finite()));
        for (v, (lo, hi)) in s[..9].iter().zip([
            (-1.57, 0.0),
            (-1.57, 0.0),
            (-1.57, 0.0),
            (-1.57, 0.0),
            (-0.7, 0.0),
            (0.0, 0.44),
            (-1.57, 0.0),
            (0.0, 1.57),
            (-2.094, 0.0),
        ]) {
            assert!(*v >= lo - 0.02 && *v <= hi + 0.02, "object joint {v} outside [{lo}, {hi}]");
        }
    }

    #[test]
    fn bad_actions_are_errors() {
        let mut e = env(6);
        assert!(matches!(e.step(&[0.0; 8]), Err(EnvError::Action(_))));
        let mut a = [0.0f32; ACTION_DIM];
        a[3] = f32::NAN;
        let err = e.step(&a).expect_err("NaN action");
        assert!(err.to_string().contains("component 3"), "{err}");
        a[3] = f32::INFINITY;
        assert!(e.step(&a).is_err());
        assert_eq!(e.steps(), 0, "a rejected action must not step");
        // Values outside [−1, 1] are clipped, not rejected.
        e.step(&[5.0; ACTION_DIM]).expect("clipped");
        // A finished episode refuses further steps.
        let cfg = KitchenConfig { episode_len: 2, ..Default::default() };
        let mut e = KitchenEnv::new(cfg).expect("env");
        e.step(&[0.0; ACTION_DIM]).expect("1");
        e.step(&[0.0; ACTION_DIM]).expect("2");
        assert!(e.is_done());
        assert!(matches!(e.step(&[0.0; ACTION_DIM]), Err(EnvError::Other(_))));
    }

    #[test]
    fn same_seed_same_trajectory_bitwise() {
        let run = |seed: u64| {
            let mut e = env(seed);
            let mut p = RandomPolicy::new(seed);
            let mut out = Vec::new();
            for _ in 0..25 {
                e.step(&p.act()).expect("step");
                out.extend(e.obs().iter().map(|v| v.to_bits()));
            }
            out
        };
        let a = run(11);
        assert_eq!(a, run(11));
        assert_ne!(a, run(12));
        // Independent of what the environment ran before (the world is rebuilt per reset).
        let mut e = env(99);
        for _ in 0..5 {
            e.step(&[0.3; ACTION_DIM]).expect("step");
        }
        e.reset_episode(11).expect("reset");
        let mut p = RandomPolicy::new(11);
        let mut b = Vec::new();
        for _ in 0..25 {
            e.step(&p.act()).expect("step");
            b.extend(e.obs().iter().map(|v| v.to_bits()));
        }
        assert_eq!(a, b);
    }

    #[test]
    fn no_nan_after_10000_random_steps() {
        let mut e = env(21);
        let mut p = RandomPolicy::new(21);
        let mut episode = 0u64;
        for step in 0..10_000 {
            if e.is_done() {
                episode += 1;
                e.reset_episode(21 + episode).expect("reset");
            }
            e.step(&p.act()).expect("step");
            let obs = e.obs();
            assert!(obs.iter().all(|v| v.is_finite()), "step {step}: {obs:?}");
        }
        assert!(episode >= 30, "{episode} episodes");
    }

    #[test]
    fn tasks_are_sampled_four_of_seven_and_reported() {
        let mut seen = std::collections::HashSet::new();
        for seed in 0..40 {
            let e = env(seed);
            assert_eq!(e.tasks().len(), 4);
            assert!(e.tasks().windows(2).all(|w| w[0] < w[1]), "sorted, distinct");
            assert_eq!(e.remaining(), e.tasks());
            seen.insert(e.tasks().to_vec());
            let m = e.metrics();
            assert_eq!(m.tasks_completed, Some(0.0));
            assert!(!m.success);
        }
        assert!(seen.len() > 15, "only {} task sets in 40 seeds", seen.len());
        assert_eq!(
            KitchenEnv::entity_state_of(&env(0).obs()).len(),
            NUM_ENTITIES * ENTITY_FEATURES
        );
    }
}
