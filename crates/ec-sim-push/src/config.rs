//! Configuration of a PushCube / PushT environment: every tunable knob, with units.

use ec_data::env::EnvError;
use serde::{Deserialize, Serialize};

/// Which tabletop task.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Task {
    /// Push cubes to goal positions (success: xy distance < 0.04 m).
    PushCube,
    /// Push T-blocks to goal orientations (position is ignored).
    PushT,
}

impl Task {
    /// The name used on the command line and in dataset metadata.
    pub fn name(self) -> &'static str {
        match self {
            Task::PushCube => "push-cube",
            Task::PushT => "push-t",
        }
    }

    /// Parses the command-line name.
    pub fn from_name(name: &str) -> Result<Self, EnvError> {
        match name {
            "push-cube" => Ok(Task::PushCube),
            "push-t" => Ok(Task::PushT),
            other => Err(EnvError::Config(format!(
                "unknown task '{other}', expected 'push-cube' or 'push-t'"
            ))),
        }
    }

    /// The paper's episode length for `n` objects (cubes 30/50/100/150/200/200, T 50·n).
    pub fn default_episode_len(self, n: usize) -> usize {
        match self {
            Task::PushCube => match n {
                0 | 1 => 30,
                2 => 50,
                3 => 100,
                4 => 150,
                _ => 200,
            },
            Task::PushT => 50 * n.max(1),
        }
    }
}

/// Physics settings. The original runs PhysX at 60 Hz with 2 substeps and 19 sim steps per
/// action; we run rapier at the substep rate directly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhysicsParams {
    /// Rapier step (seconds): 1/120, i.e. PhysX's 1/60 s with 2 substeps.
    pub dt: f32,
    /// Rapier steps per action: 19 sim steps × 2 substeps = 38 (0.3167 s per action).
    pub steps_per_action: usize,
    /// Rapier steps taken by `reset` before the first observation (one 1/60 s sim step).
    pub steps_on_reset: usize,
    /// Solver iterations per step.
    pub solver_iterations: usize,
    /// Friction coefficient of objects and table (dimensionless, average combine rule).
    pub object_friction: f32,
    /// Friction coefficient of the hand and fingers.
    pub finger_friction: f32,
    /// Gravity along z (m/s²).
    pub gravity: f32,
}

impl Default for PhysicsParams {
    fn default() -> Self {
        Self {
            dt: 1.0 / 120.0,
            steps_per_action: 38,
            steps_on_reset: 2,
            solver_iterations: 4,
            object_friction: 0.8,
            finger_friction: 0.5,
            gravity: -9.81,
        }
    }
}

/// End-effector control, following the original OSC controller's closed-loop response.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControlParams {
    /// Target displacement per unit action (metres): a ∈ [−1, 1]³ moves the target ±0.125 m.
    pub action_scale: f64,
    /// Natural frequency of the critically damped tracking response (rad/s): √150 (OSC kp = 150).
    pub omega: f64,
}

impl Default for ControlParams {
    fn default() -> Self {
        Self { action_scale: 0.125, omega: 150f64.sqrt() }
    }
}

/// A PushCube / PushT environment configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PushEnvConfig {
    pub task: Task,
    /// Number of objects (≥ 1).
    pub num_objects: usize,
    /// Number of distinct colours; object j gets colour `j % num_colors`. For PushT this is also
    /// the number of goal orientations: objects sharing a colour share a goal (the original's
    /// `numGoalObjects`, tiled cyclically).
    pub num_colors: usize,
    /// Random-colour mode: at every reset draw `num_objects` distinct colours out of the first 6.
    pub rand_color: bool,
    /// Steps per episode (no early termination).
    pub episode_len: usize,
    pub physics: PhysicsParams,
    pub control: ControlParams,
}

impl PushEnvConfig {
    /// The paper's setting for `task` with `n` objects: one colour (and goal) per object.
    pub fn new(task: Task, n: usize) -> Self {
        Self {
            task,
            num_objects: n,
            num_colors: n,
            rand_color: false,
            episode_len: task.default_episode_len(n),
            physics: PhysicsParams::default(),
            control: ControlParams::default(),
        }
    }

    /// Checks the configuration; errors say what is wrong and what is expected.
    pub fn validate(&self) -> Result<(), EnvError> {
        let bad = |m: String| Err(EnvError::Config(m));
        if self.num_objects == 0 {
            return bad("num_objects must be ≥ 1, got 0".into());
        }
        if self.num_colors == 0 || self.num_colors > self.num_objects {
            return bad(format!(
                "num_colors must be in 1..={} (num_objects), got {}",
                self.num_objects, self.num_colors
            ));
        }
        if self.num_colors > crate::geometry::PALETTE.len() {
            return bad(format!(
                "num_colors must be ≤ {} (palette size), got {}",
                crate::geometry::PALETTE.len(),
                self.num_colors
            ));
        }
        if self.rand_color && self.num_objects > crate::geometry::RAND_COLOR_POOL {
            return bad(format!(
                "rand_color draws distinct colours from {}, so num_objects must be ≤ {}, got {}",
                crate::geometry::RAND_COLOR_POOL,
                crate::geometry::RAND_COLOR_POOL,
                self.num_objects
            ));
        }
        if self.episode_len == 0 {
            return bad("episode_len must be ≥ 1, got 0".into());
        }
        let p = &self.physics;
        if !(p.dt > 0.0 && p.dt.is_finite()) || p.steps_per_action == 0 || p.solver_iterations == 0
        {
            return bad(format!(
                "physics needs dt > 0, steps_per_action ≥ 1 and solver_iterations ≥ 1, got {p:?}"
            ));
        }
        if !(self.control.omega > 0.0 && self.control.action_scale > 0.0) {
            return bad(format!(
                "control needs omega > 0 and action_scale > 0, got {:?}",
                self.control
            ));
        }
        Ok(())
    }

    /// Number of goal objects: PushT places one goal T per colour; cubes have one goal each.
    pub fn num_goal_objects(&self) -> usize {
        match self.task {
            Task::PushCube => self.num_objects,
            Task::PushT => self.num_colors,
        }
    }

    /// Features per ground-truth entity: `[x, y, one_hot(N+1)]` or `[x, y, yaw, one_hot(N+1)]`.
    pub fn entity_features(&self) -> usize {
        let pose = match self.task {
            Task::PushCube => 2,
            Task::PushT => 3,
        };
        pose + self.num_objects + 1
    }
}
