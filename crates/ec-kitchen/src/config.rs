//! Configuration of the kitchen environment: every tunable knob, with units.

use crate::robot::MotorGains;
use ec_data::env::EnvError;
use serde::{Deserialize, Serialize};

/// Physics settings: the original's MuJoCo timestep and frame skip.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhysicsParams {
    /// Rapier step, seconds (the original's `timestep` 0.002).
    pub dt: f32,
    /// Rapier steps per action (the original's `frame_skip` 40: 0.08 s per action).
    pub steps_per_action: usize,
    /// Solver iterations per step.
    pub solver_iterations: usize,
    /// Gravity along z, m/s² (does not act on the arm, see `robot`).
    pub gravity: f32,
    /// Natural frequency of rapier's soft contact constraints, Hz (rapier's default is 30).
    pub contact_frequency: f32,
    /// Friction of the robot's colliders (average combine rule).
    pub robot_friction: f32,
    /// Friction of the kitchen's fixed boxes and articulated objects.
    pub kitchen_friction: f32,
    /// Friction of the kettle.
    pub kettle_friction: f32,
}

impl Default for PhysicsParams {
    fn default() -> Self {
        Self {
            dt: 0.002,
            steps_per_action: 40,
            solver_iterations: 4,
            gravity: -9.81,
            contact_frequency: 200.0,
            robot_friction: 1.0,
            kitchen_friction: 0.6,
            kettle_friction: 0.8,
        }
    }
}

/// Dry friction (MuJoCo `frictionloss`) and viscous damping of the articulated objects: enough
/// that a door stays where it was left.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectJointParams {
    /// Knobs: dry friction torque (N·m).
    pub knob_friction: f32,
    /// Light switch: dry friction torque (N·m).
    pub switch_friction: f32,
    /// Sliding door: dry friction force (N).
    pub slide_friction: f32,
    /// Hinged doors (cabinet and microwave): dry friction torque (N·m).
    pub door_friction: f32,
    /// Viscous damping of every object joint (N·m·s/rad or N·s/m).
    pub damping: f32,
}

impl Default for ObjectJointParams {
    fn default() -> Self {
        Self {
            knob_friction: 0.1,
            switch_friction: 0.05,
            slide_friction: 2.0,
            door_friction: 0.4,
            damping: 0.5,
        }
    }
}

/// Action scaling and actuation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControlParams {
    /// Arm joint velocity commanded by action 1.0, rad/s (the original's `act_amp` 2).
    pub joint_speed: f64,
    /// Finger opening velocity commanded by action 1.0, m/s (clipped to the opening range).
    pub finger_speed: f64,
    /// Motor gains of the arm and fingers.
    pub gains: MotorGains,
}

impl Default for ControlParams {
    fn default() -> Self {
        Self { joint_speed: 2.0, finger_speed: 0.2, gains: MotorGains::default() }
    }
}

/// Randomisation of the initial state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InitNoise {
    /// Uniform noise on each arm joint of the initial pose, ± rad.
    pub arm_q: f64,
    /// Uniform noise on the kettle's initial x and y, ± m.
    pub kettle_xy: f64,
    /// Uniform noise on the kettle's initial yaw, ± rad.
    pub kettle_yaw: f64,
}

impl Default for InitNoise {
    fn default() -> Self {
        Self { arm_q: 0.03, kettle_xy: 0.01, kettle_yaw: 0.05 }
    }
}

/// A kitchen environment configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KitchenConfig {
    /// Episode cap in steps (`kitchen-v0`'s `max_episode_steps`, 280). Episodes end earlier
    /// once every requested task is done.
    pub episode_len: usize,
    /// Tasks requested per episode (4 of 7 in the original's data and evaluation).
    pub tasks_per_episode: usize,
    pub physics: PhysicsParams,
    pub objects: ObjectJointParams,
    pub control: ControlParams,
    pub init: InitNoise,
}

impl Default for KitchenConfig {
    fn default() -> Self {
        Self {
            episode_len: 280,
            tasks_per_episode: 4,
            physics: PhysicsParams::default(),
            objects: ObjectJointParams::default(),
            control: ControlParams::default(),
            init: InitNoise::default(),
        }
    }
}

impl KitchenConfig {
    /// Checks the configuration; errors say what is wrong and what is expected.
    pub fn validate(&self) -> Result<(), EnvError> {
        let bad = |m: String| Err(EnvError::Config(m));
        if self.episode_len == 0 {
            return bad("episode_len must be ≥ 1, got 0".into());
        }
        if !(1..=7).contains(&self.tasks_per_episode) {
            return bad(format!(
                "tasks_per_episode must be in 1..=7, got {}",
                self.tasks_per_episode
            ));
        }
        let p = &self.physics;
        if !(p.dt > 0.0 && p.dt.is_finite()) || p.steps_per_action == 0 || p.solver_iterations == 0
        {
            return bad(format!(
                "physics needs dt > 0, steps_per_action ≥ 1 and solver_iterations ≥ 1, got {p:?}"
            ));
        }
        let c = &self.control;
        if !(c.joint_speed > 0.0 && c.finger_speed > 0.0) {
            return bad(format!("control needs joint_speed > 0 and finger_speed > 0, got {c:?}"));
        }
        let i = &self.init;
        if !(i.arm_q >= 0.0 && i.kettle_xy >= 0.0 && i.kettle_yaw >= 0.0) {
            return bad(format!("init noise must be ≥ 0, got {i:?}"));
        }
        Ok(())
    }

    /// Seconds per action.
    pub fn control_period(&self) -> f64 {
        self.physics.dt as f64 * self.physics.steps_per_action as f64
    }
}
