//! The scripted expert: inverse kinematics plus waypoints per subtask.
//!
//! Per episode the expert draws the order of the requested tasks and small pose noise from its
//! own stream (`seed ^ "EXPERT"`). It works on one task at a time with a **skill**: a list of
//! phases, each a grip-site pose (or a pose that follows the object's joint state) and a finger
//! command. Every step it moves a Cartesian target from the measured grip site towards the
//! phase's pose (at most [`ExpertParams::max_step`] m and [`ExpertParams::max_turn`] rad per
//! step), solves damped-least-squares IK for it from the measured joint angles, and commands the
//! joint velocity that reaches the solution in one step (`Δq / (2 rad/s · 0.08 s)`, clipped to
//! [−1, 1]). Fingers get ±1 (open / close; closing keeps squeezing while holding).
//!
//! | task | skill |
//! |---|---|
//! | burners | above the knob, down, close on the bar, turn the wrist until the knob reads ≤ −0.9 rad, open, up |
//! | light switch | fingers closed, beside the lever, push it along +y until it reads ≤ −0.6 rad, back off |
//! | slide cabinet | grasp the door's handle (tool pitched 45° down), pull it along +y by 0.39 m, release |
//! | hinge cabinet, microwave | grasp the handle, then follow the door's arc, the target angle leading the measured one, release when open |
//! | kettle | grasp the handle from above, lift 8 cm, carry to the top-left burner, lower, release, up |
//!
//! Free-space moves (clearing, to a pre-grasp pose, straight up after a release) go at the
//! travel speed ([`ExpertParams::travel_step`], 6 cm and 0.2 rad per step); moves in contact at
//! 3.5 cm and 0.12 rad. A skill ends when its last phase is reached; a phase that stops making
//! progress within a few centimetres of its pose (a handle or door face blocks the fingers)
//! counts as reached, and a phase also ends after a step budget, so the expert never stalls. If
//! the task is still not done, the skill is retried once. The order is random, except that the
//! kettle goes before the slide cabinet: the open sliding door blocks the hand carrying the
//! kettle to the top-left burner.
//!
//! [`Expert::report`] tells, per requested task, how many attempts it took, when it was started
//! and done, and why it was not (gave up after the retry, or the episode's time ran out).

use crate::config::KitchenConfig;
use crate::env::{Goal, KitchenEnv, down_rotation, home_q};
use crate::layout::*;
use crate::robot::{FINGER_MAX, NUM_DOFS};
use crate::tasks::Task;
use ec_data::env::EnvError;
use ec_sim_push::panda::IkOptions;
use glam::{DQuat, DVec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::f64::consts::{FRAC_PI_2, FRAC_PI_4};

/// Tolerances and speeds of the expert.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExpertParams {
    /// Largest move of the Cartesian target per step, m.
    pub max_step: f64,
    /// Largest turn of the target per step, rad.
    pub max_turn: f64,
    /// The same in free-space travel phases, m and rad.
    pub travel_step: f64,
    pub travel_turn: f64,
    /// A waypoint is reached within this distance, m ...
    pub pos_tol: f64,
    /// ... and this angle, rad.
    pub rot_tol: f64,
    /// Uniform noise on every waypoint position, ± m (drawn once per skill).
    pub pose_noise: f64,
    /// Steps a phase may take before the expert moves on.
    pub phase_budget: usize,
    /// Weight of the orientation rows in the IK (position has weight 1).
    pub rot_weight: f64,
    /// A pose phase that has stopped making progress (by less than 1 mm and 0.01 rad per step
    /// for this many steps) while within the stall tolerances counts as reached: the target is
    /// blocked by a contact or a joint limit, and waiting out the budget only wastes time.
    pub stall_steps: usize,
    /// Stall tolerances: position, m, and angle, rad.
    pub stall_pos_tol: f64,
    pub stall_rot_tol: f64,
}

impl Default for ExpertParams {
    fn default() -> Self {
        Self {
            max_step: 0.035,
            max_turn: 0.12,
            travel_step: 0.06,
            travel_turn: 0.2,
            pos_tol: 0.012,
            rot_tol: 0.08,
            pose_noise: 0.004,
            phase_budget: 40,
            rot_weight: 0.6,
            stall_steps: 3,
            stall_pos_tol: 0.04,
            stall_rot_tol: 0.25,
        }
    }
}

/// The fingers' command in a phase.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Fingers {
    Open,
    Close,
}

/// Where the grip site should go in a phase.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Target {
    /// A fixed pose.
    Pose(DVec3, DQuat),
    /// A pose relative to the grip site when the phase starts.
    Offset(DVec3),
    /// Turn a knob (index) to the angle, about its axis, holding it.
    TurnKnob(usize, f64),
    /// Follow a door's handle: door, angle to reach, lead of the target over the measured angle.
    Door(Door, f64, f64),
    /// The grasp pose of the kettle's handle, plus an offset.
    KettleHandle(DVec3),
    /// Stay (fingers act).
    Hold,
}

/// The doors the expert opens by their handle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Door {
    HingeRight,
    Microwave,
    Slide,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Phase {
    target: Target,
    fingers: Fingers,
    /// Phase ends when the target is reached; for `Hold` after this many steps.
    min_steps: usize,
    /// Ends early when this predicate on the object state holds.
    until: Option<Until>,
    /// Free-space travel (clearing, to a pre-grasp pose, straight up after a release): moves
    /// at the travel speed ([`ExpertParams::travel_step`], [`ExpertParams::travel_turn`]).
    fast: bool,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Until {
    /// Object state index ≤ value.
    Below(usize, f64),
    /// Object state index ≥ value.
    Above(usize, f64),
}

impl Until {
    fn holds(self, s: &[f64]) -> bool {
        match self {
            Until::Below(i, v) => s[i] <= v,
            Until::Above(i, v) => s[i] >= v,
        }
    }
}

fn phase(target: Target, fingers: Fingers) -> Phase {
    Phase { target, fingers, min_steps: 0, until: None, fast: false }
}

/// A free-space move at the travel speed.
fn travel(target: Target, fingers: Fingers) -> Phase {
    Phase { fast: true, ..phase(target, fingers) }
}

fn hold(fingers: Fingers, steps: usize) -> Phase {
    Phase { target: Target::Hold, fingers, min_steps: steps, until: None, fast: false }
}

/// The tool pitched 45° from straight down towards +x, turned by `yaw` about z (fingers travel
/// horizontally, perpendicular to the approach).
fn pitched(yaw: f64) -> DQuat {
    DQuat::from_rotation_z(yaw) * DQuat::from_rotation_y(-FRAC_PI_4) * down_rotation()
}

/// Straight down, turned by `yaw` about z.
fn down(yaw: f64) -> DQuat {
    DQuat::from_rotation_z(yaw) * down_rotation()
}

/// World position of a door's handle-bar centre and the door's inward normal, at door state
/// `angle` (rad; metres for the sliding door).
fn handle_of(door: Door, angle: f64) -> (DVec3, DVec3) {
    match door {
        Door::HingeRight => {
            let (d, s, hz, _) = HINGE_HANDLE;
            let r = DQuat::from_rotation_z(angle);
            let h = DVec3::new(HINGE_RIGHT[0] as f64, HINGE_RIGHT[1] as f64, HINGE_DOOR.3 as f64);
            (h + r * DVec3::new(-s as f64, d as f64, hz as f64), r * DVec3::X)
        }
        Door::Microwave => {
            let (d, s, hz, _) = MICRO_HANDLE;
            let r = DQuat::from_rotation_z(angle);
            let h = DVec3::new(MICRO_HINGE[0] as f64, MICRO_HINGE[1] as f64, MICRO_DOOR.3 as f64);
            (h + r * DVec3::new(-s as f64, -d as f64, hz as f64), r * DVec3::X)
        }
        Door::Slide => {
            let (c, _) = SLIDE_DOOR;
            let (hc, _) = SLIDE_HANDLE;
            let p = DVec3::new(
                (c[0] + hc[0]) as f64,
                (c[1] + hc[1]) as f64 + angle,
                (c[2] + hc[2]) as f64,
            );
            (p, DVec3::X)
        }
    }
}

/// Grip-site pose grasping a vertical handle bar at `bar` with the tool pitched 45° into the
/// door (inward normal `n`), the bar `depth` behind the fingertips, backed off by `back` m.
fn grasp_pose(bar: DVec3, n: DVec3, back: f64) -> (DVec3, DQuat) {
    let yaw = n.y.atan2(n.x);
    let rot = pitched(yaw);
    let tool = rot * DVec3::Z;
    (bar + tool * (crate::robot::GRASP_DEPTH - back), rot)
}

fn door_state_index(door: Door) -> usize {
    match door {
        Door::HingeRight => 7,
        Door::Microwave => 8,
        Door::Slide => 5,
    }
}

/// The phases of the skill for `task`, with waypoint noise from `rng`.
fn skill(task: Task, env: &KitchenEnv, rng: &mut ChaCha8Rng, p: &ExpertParams) -> Vec<Phase> {
    // Noise and random targets are drawn up front so the closure does not hold the rng.
    let draws: [f64; 4] = std::array::from_fn(|_| rng.random::<f64>());
    let e3: [f64; 3] = std::array::from_fn(|_| p.pose_noise * (2.0 * rng.random::<f64>() - 1.0));
    let noise = || DVec3::from_array(e3);
    let (grip, _) = env.grip_site();
    // First clear the area: back towards the robot and up, so travel does not sweep objects.
    let clear = DVec3::new(grip.x.min(0.45), grip.y, grip.z.max(1.15));
    let clear_rot = env.grip_site().1;
    let mut v = vec![travel(Target::Pose(clear, clear_rot), Fingers::Open)];
    match task {
        Task::BottomBurner | Task::TopBurner => {
            let k = if task == Task::BottomBurner { 1 } else { 3 };
            let c = KNOBS[k];
            let e = noise();
            let at = DVec3::new(c[0] as f64 + e.x, c[1] as f64 + e.y * 0.5, 0.916);
            let angle = -0.95 - 0.05 * draws[0];
            v.extend([
                travel(Target::Pose(at + DVec3::Z * 0.10, down(0.0)), Fingers::Open),
                phase(Target::Pose(at, down(0.0)), Fingers::Open),
                hold(Fingers::Close, 3),
                Phase {
                    target: Target::TurnKnob(k, angle),
                    fingers: Fingers::Close,
                    min_steps: 0,
                    until: Some(Until::Below(k, angle + 0.04)),
                    fast: false,
                },
                hold(Fingers::Open, 3),
                travel(Target::Offset(DVec3::Z * 0.10), Fingers::Open),
            ]);
        }
        Task::LightSwitch => {
            let h = SWITCH_HINGE.as_dvec3();
            let e = noise();
            let z = h.z + 0.055 + e.z;
            let start = DVec3::new(h.x - 0.008, h.y - 0.007 - 0.012 - 0.012, z);
            v.extend([
                travel(
                    Target::Pose(start + DVec3::new(0.0, -0.03, 0.10), down(0.0)),
                    Fingers::Close,
                ),
                phase(Target::Pose(start + DVec3::new(0.0, -0.01, 0.0), down(0.0)), Fingers::Close),
                Phase {
                    target: Target::Pose(start + DVec3::new(0.0, 0.075, 0.0), down(0.0)),
                    fingers: Fingers::Close,
                    min_steps: 0,
                    until: Some(Until::Below(4, -0.62)),
                    fast: false,
                },
                phase(Target::Offset(DVec3::new(0.0, -0.04, 0.0)), Fingers::Close),
                phase(Target::Offset(DVec3::new(0.0, 0.0, 0.10)), Fingers::Open),
            ]);
        }
        Task::SlideCabinet | Task::HingeCabinet | Task::Microwave => {
            let (door, goal, lead) = match task {
                Task::SlideCabinet => (Door::Slide, 0.40 + 0.02 * draws[1], 0.06),
                Task::HingeCabinet => (Door::HingeRight, 1.45 + 0.05 * draws[2], 0.15),
                _ => (Door::Microwave, -0.80 - 0.05 * draws[3], -0.15),
            };
            let (bar, n) = handle_of(door, 0.0);
            let bar = bar + noise() * DVec3::new(0.5, 1.0, 1.0);
            let (pre, rot) = grasp_pose(bar, n, 0.08);
            let (at, _) = grasp_pose(bar, n, 0.0);
            let i = door_state_index(door);
            let until = if goal > 0.0 {
                Until::Above(i, goal - 0.03)
            } else {
                Until::Below(i, goal + 0.03)
            };
            v.extend([
                travel(Target::Pose(pre, rot), Fingers::Open),
                phase(Target::Pose(at, rot), Fingers::Open),
                hold(Fingers::Close, 3),
                Phase {
                    target: Target::Door(door, goal, lead),
                    fingers: Fingers::Close,
                    min_steps: 0,
                    until: Some(until),
                    fast: false,
                },
                hold(Fingers::Open, 3),
                phase(Target::Offset(DVec3::ZERO), Fingers::Open), // replaced by the back-off below
            ]);
            // Back off along the tool axis of the last door pose.
            v.pop();
            v.push(Phase {
                target: Target::Door(door, f64::NAN, -0.09),
                fingers: Fingers::Open,
                min_steps: 0,
                until: None,
                fast: false,
            });
        }
        Task::Kettle => {
            let tl = BURNERS[3];
            let (kp, _) = env.kettle_pose();
            let e = noise();
            let lift = DVec3::Z * (0.08 + e.z.abs());
            let over = DVec3::new(tl[0] as f64 + e.x, tl[1] as f64 + e.y, 0.0);
            v.extend([
                travel(Target::KettleHandle(DVec3::Z * 0.10), Fingers::Open),
                phase(Target::KettleHandle(DVec3::ZERO), Fingers::Open),
                hold(Fingers::Close, 4),
                phase(Target::KettleHandle(lift), Fingers::Close),
                phase(
                    Target::KettleHandle(over - DVec3::new(kp.x, kp.y, 0.0) + lift),
                    Fingers::Close,
                ),
                phase(
                    Target::KettleHandle(over - DVec3::new(kp.x, kp.y, 0.0) + DVec3::Z * 0.004),
                    Fingers::Close,
                ),
                hold(Fingers::Open, 3),
                // Not at the travel speed: the arm is near its reach over the back burner.
                phase(Target::Offset(DVec3::Z * 0.10), Fingers::Open),
            ]);
        }
    }
    v
}

/// How a requested task ended in an expert episode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TaskOutcome {
    /// Done (by its own skill, on the first attempt or the retry, or by another task's motion).
    Completed,
    /// Both attempts of its skill ran to their end without getting it done.
    GaveUp,
    /// The episode hit its step cap while the expert was working on it.
    TimeoutInProgress,
    /// The episode hit its step cap before the expert got to it.
    TimeoutNotStarted,
}

/// What happened to one requested task in an expert episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskRecord {
    pub task: Task,
    /// Position in the expert's order (0 first).
    pub position: usize,
    /// Attempts of its skill started (0: never worked on).
    pub attempts: usize,
    /// Episode step at which the expert started working on it.
    pub started_at: Option<usize>,
    /// Number of actions after which it counted as done.
    pub done_at: Option<usize>,
    /// Episode step at which the expert moved on from it (None: still on it, or never on it).
    pub left_at: Option<usize>,
    pub outcome: TaskOutcome,
}

/// The scripted expert of one episode.
pub struct Expert {
    params: ExpertParams,
    rng: ChaCha8Rng,
    order: Vec<Task>,
    /// Index into `order` of the task being worked on.
    current: usize,
    attempts: usize,
    phases: Vec<Phase>,
    phase: usize,
    phase_steps: usize,
    phase_start: DVec3,
    /// Best position / angle error of the phase so far and steps since either improved.
    best_err: (f64, f64),
    stalled: usize,
    /// Kettle handle grasp pose when its skill started (the carry is planned from it).
    kettle_grasp: Option<(DVec3, DQuat)>,
    ik: IkOptions,
    last_ik_err: f64,
    last_goal_err: f64,
    last_goal_ang: f64,
    /// Per position in `order`: skill attempts started, first start step, done step, gave up.
    log_attempts: Vec<usize>,
    log_started: Vec<Option<usize>>,
    log_done: Vec<Option<usize>>,
    log_gave_up: Vec<bool>,
    log_left: Vec<Option<usize>>,
}

impl Expert {
    /// The expert for the episode `env` was reset to with `seed`.
    pub fn new(env: &KitchenEnv, seed: u64, params: ExpertParams) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x4558_5045_5254);
        let mut order = env.tasks().to_vec();
        for i in (1..order.len()).rev() {
            let j = rng.random_range(0..=i);
            order.swap(i, j);
        }
        // The open sliding door hangs in front of the top-left burner at the height of the
        // hand carrying the kettle (it blocked every such carry), so the kettle goes first.
        let pos = |t: Task| order.iter().position(|&x| x == t);
        if let (Some(k), Some(sl)) = (pos(Task::Kettle), pos(Task::SlideCabinet))
            && sl < k
        {
            order.swap(sl, k);
        }
        let ik = IkOptions {
            max_iters: 30,
            pos_tol: 5e-4,
            rot_tol: 5e-3,
            q_rest: home_q(),
            null_gain: 0.02,
            ..IkOptions::default()
        };
        Self {
            params,
            rng,
            current: 0,
            attempts: 0,
            phases: Vec::new(),
            phase: 0,
            phase_steps: 0,
            phase_start: DVec3::ZERO,
            best_err: (f64::INFINITY, f64::INFINITY),
            stalled: 0,
            kettle_grasp: None,
            ik,
            last_ik_err: 0.0,
            last_goal_err: 0.0,
            last_goal_ang: 0.0,
            log_attempts: vec![0; order.len()],
            log_started: vec![None; order.len()],
            log_done: vec![None; order.len()],
            log_gave_up: vec![false; order.len()],
            log_left: vec![None; order.len()],
            order,
        }
    }

    /// Notes the tasks `env` counts as done (call after every step; `act` does it too).
    pub fn observe(&mut self, env: &KitchenEnv) {
        for (i, t) in self.order.iter().enumerate() {
            if self.log_done[i].is_none() && env.completed().contains(t) {
                self.log_done[i] = Some(env.steps());
            }
        }
    }

    /// What happened to each requested task so far, in the expert's order. At the end of an
    /// episode a task not done is [`TaskOutcome::GaveUp`] if both attempts ran out, otherwise
    /// it timed out (in progress if it is the current task).
    pub fn report(&self, env: &KitchenEnv) -> Vec<TaskRecord> {
        self.order
            .iter()
            .enumerate()
            .map(|(i, &task)| {
                let done_at = self.log_done[i]
                    .or_else(|| env.completed().contains(&task).then(|| env.steps()));
                let outcome = if done_at.is_some() {
                    TaskOutcome::Completed
                } else if self.log_gave_up[i] {
                    TaskOutcome::GaveUp
                } else if self.log_attempts[i] > 0 {
                    TaskOutcome::TimeoutInProgress
                } else {
                    TaskOutcome::TimeoutNotStarted
                };
                TaskRecord {
                    task,
                    position: i,
                    attempts: self.log_attempts[i],
                    started_at: self.log_started[i],
                    done_at,
                    left_at: self.log_left[i],
                    outcome,
                }
            })
            .collect()
    }

    /// The order in which the expert does the tasks.
    pub fn order(&self) -> &[Task] {
        &self.order
    }

    /// `phase/phases` of the current skill, for debugging.
    pub fn debug_phase(&self) -> String {
        format!(
            "{}/{} ik_err={:.3} goal_err={:.3} ang_err={:.3}",
            self.phase,
            self.phases.len(),
            self.last_ik_err,
            self.last_goal_err,
            self.last_goal_ang
        )
    }

    /// The task being worked on, if any.
    pub fn current_task(&self) -> Option<Task> {
        self.order.get(self.current).copied()
    }

    fn start_skill(&mut self, env: &KitchenEnv) {
        if let Some(t) = self.current_task() {
            self.log_attempts[self.current] += 1;
            self.log_started[self.current].get_or_insert(env.steps());
            self.phases = skill(t, env, &mut self.rng, &self.params);
            self.phase = 0;
            self.phase_steps = 0;
            self.best_err = (f64::INFINITY, f64::INFINITY);
            self.stalled = 0;
            self.phase_start = env.grip_site().0;
            self.kettle_grasp = None;
            if t == Task::Kettle {
                let (kp, kr) = env.kettle_pose();
                let yaw = {
                    let x = kr * DVec3::X;
                    x.y.atan2(x.x)
                };
                let bar = kp + kr * DVec3::Z * KETTLE_HANDLE_Z as f64;
                let grip = bar - DVec3::Z * crate::robot::GRASP_DEPTH;
                self.kettle_grasp = Some((grip, down(yaw + FRAC_PI_2)));
            }
        }
    }

    /// The phase's goal pose (None for `Hold`).
    fn phase_goal(&self, env: &KitchenEnv, ph: &Phase) -> Option<(DVec3, DQuat)> {
        let (grip, rot) = env.grip_site();
        let s = env.object_state();
        match ph.target {
            Target::Pose(p, r) => Some((p, r)),
            Target::Offset(d) => Some((self.phase_start + d, rot)),
            Target::Hold => None,
            Target::TurnKnob(k, angle) => {
                let cur = s[k];
                let cmd = (cur - 0.25).max(angle);
                let c = KNOBS[k];
                let at = DVec3::new(c[0] as f64, c[1] as f64, grip.z);
                // Keep the grip site on the knob axis; turn the wrist by the commanded angle.
                let xy = DVec3::new(grip.x, grip.y, grip.z).lerp(at, 0.5);
                Some((xy, down(cmd)))
            }
            Target::Door(door, goal, lead) => {
                let i = door_state_index(door);
                let cur = s[i];
                let cmd = if goal.is_nan() {
                    cur
                } else if lead > 0.0 {
                    (cur + lead).min(goal + lead * 0.5)
                } else {
                    (cur + lead).max(goal + lead * 0.5)
                };
                let (bar, n) = handle_of(door, cmd);
                let back = if goal.is_nan() { -lead } else { 0.0 };
                Some(grasp_pose(bar, n, back))
            }
            Target::KettleHandle(d) => {
                let (g, r) = self.kettle_grasp.unwrap_or((grip, rot));
                Some((g + d, r))
            }
        }
    }

    /// The action for the current state of `env`: 9 values in [−1, 1].
    pub fn act(&mut self, env: &KitchenEnv) -> [f32; NUM_DOFS] {
        self.observe(env);
        // Move on when the skill is over.
        loop {
            let Some(task) = self.current_task() else { return [0.0; NUM_DOFS] };
            if self.phases.is_empty() {
                if env.completed().contains(&task) {
                    self.current += 1;
                    continue;
                }
                self.start_skill(env);
            }
            if self.phase < self.phases.len() {
                break;
            }
            // Skill finished.
            self.phases.clear();
            if env.completed().contains(&task) || self.attempts >= 1 {
                if !env.completed().contains(&task) {
                    self.log_gave_up[self.current] = true;
                }
                self.log_left[self.current] = Some(env.steps());
                self.current += 1;
                self.attempts = 0;
            } else {
                self.attempts += 1;
            }
        }
        let ph = self.phases[self.phase];
        let goal = self.phase_goal(env, &ph);
        let (grip, rot) = env.grip_site();
        let s = env.object_state();
        // Phase completion.
        let reached = match goal {
            Some((p, r)) => {
                let (pe, ae) = ((p - grip).length(), r.angle_between(rot));
                let (bp, ba) = self.best_err;
                if pe < bp - 1e-3 || ae < ba - 0.01 {
                    self.best_err = (pe.min(bp), ae.min(ba));
                    self.stalled = 0;
                } else {
                    self.stalled += 1;
                }
                let stalled = ph.until.is_none()
                    && self.stalled >= self.params.stall_steps
                    && pe < self.params.stall_pos_tol
                    && ae < self.params.stall_rot_tol;
                (pe < self.params.pos_tol && ae < self.params.rot_tol) || stalled
            }
            None => true,
        };
        let until = ph.until.map(|u| u.holds(&s));
        let done = match until {
            Some(u) => u,
            None => reached && self.phase_steps >= ph.min_steps,
        } || self.phase_steps >= self.params.phase_budget;
        if done {
            self.phase += 1;
            self.phase_steps = 0;
            self.best_err = (f64::INFINITY, f64::INFINITY);
            self.stalled = 0;
            self.phase_start = grip;
            return self.act(env);
        }
        self.phase_steps += 1;
        let q = env.robot_q();
        let arm_q: [f64; 7] = std::array::from_fn(|i| q[i]);
        let mut a = [0.0f32; NUM_DOFS];
        if let Some((p, r)) = goal {
            let d = p - grip;
            let (max_step, max_turn) = if ph.fast {
                (self.params.travel_step, self.params.travel_turn)
            } else {
                (self.params.max_step, self.params.max_turn)
            };
            let step = if d.length() > max_step { d * (max_step / d.length()) } else { d };
            let ang = r.angle_between(rot);
            let t = if ang > max_turn { max_turn / ang } else { 1.0 };
            let target_rot = rot.slerp(r, t);
            let sol = env.kinematics().solve_ik_weighted(
                &arm_q,
                grip + step,
                target_rot,
                &self.ik,
                self.params.rot_weight,
            );
            self.last_ik_err = sol.pos_err;
            self.last_goal_err = d.length();
            self.last_goal_ang = ang;
            let per_step = env.config().control.joint_speed * env.config().control_period();
            for i in 0..7 {
                a[i] = ((sol.q[i] - arm_q[i]) / per_step).clamp(-1.0, 1.0) as f32;
            }
        }
        let f = match ph.fingers {
            Fingers::Open => {
                if q[7] < FINGER_MAX - 1e-3 || q[8] < FINGER_MAX - 1e-3 {
                    1.0
                } else {
                    0.0
                }
            }
            Fingers::Close => -1.0,
        };
        a[7] = f;
        a[8] = f;
        a
    }
}

/// Runs the expert on `env` (already reset with `seed`) until the episode is over.
pub fn run_expert(env: &mut KitchenEnv, seed: u64) -> Result<(), EnvError> {
    let mut ex = Expert::new(env, seed, ExpertParams::default());
    while !env.is_done() {
        let a = ex.act(env);
        env.step(&a)?;
    }
    Ok(())
}

/// The goal of an episode with `tasks`: the final observation of a scripted demonstration of
/// them from another seed (derived from `seed`), as the original evaluation takes the last frame
/// of a dataset episode. Up to 4 seeds are tried until one completes every task.
pub fn goal_demo(cfg: &KitchenConfig, seed: u64, tasks: &[Task]) -> Result<Goal, EnvError> {
    let mut env = KitchenEnv::new(cfg.clone())?;
    let mut last = None;
    for attempt in 0..4u64 {
        let s = seed ^ 0x474f_414c_0000 ^ attempt.wrapping_mul(0x9e37_79b9);
        env.reset_episode(s)?;
        env.set_tasks(tasks)?;
        run_expert(&mut env, s)?;
        let g = env.snapshot_goal();
        if g.complete {
            return Ok(g);
        }
        last = Some(g);
    }
    Ok(last.expect("at least one attempt ran"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use ec_data::seeds::{SeedDomain, episode_seed};

    #[test]
    fn expert_completes_most_tasks_and_is_deterministic() {
        let cfg = KitchenConfig::default();
        let mut total = 0.0;
        let mut orders = std::collections::HashSet::new();
        for i in 0..4 {
            let seed = episode_seed(SeedDomain::Eval, 7, i);
            let mut e = KitchenEnv::new(cfg.clone()).expect("env");
            e.reset_episode(seed).expect("reset");
            orders.insert(Expert::new(&e, seed, ExpertParams::default()).order().to_vec());
            run_expert(&mut e, seed).expect("expert");
            total += e.metrics().tasks_completed.expect("kitchen metric");
            if i == 0 {
                let first = e.obs();
                let mut again = KitchenEnv::new(cfg.clone()).expect("env");
                again.reset_episode(seed).expect("reset");
                run_expert(&mut again, seed).expect("expert");
                assert_eq!(first, again.obs(), "same seed, same final observation");
            }
        }
        assert!(total >= 12.0, "expert completed {total} of 16 tasks in 4 episodes");
        assert_eq!(orders.len(), 4, "task orders vary");
    }
}
