//! A FrankaKitchen-style environment in rapier3d (the third environment of EC-Diffuser; the
//! original is D4RL's `kitchen-v0` in MuJoCo).
//!
//! - [`config`]: every knob, with units; [`layout`]: the kitchen's geometry and colours.
//! - [`robot`]: the 7-DoF Franka Panda with its two-finger gripper as a rapier multibody.
//! - [`tasks`]: the 7 subtasks and the original's success test.
//! - [`env`]: one environment (reset, joint-velocity control, observations, metrics).
//! - [`batch`]: many environments stepped in parallel ([`ec_data::env::BatchEnv`]).
//! - [`expert`]: the scripted expert (IK + waypoints per subtask) and goal demonstrations.
//! - [`rollout`]: batched rollouts, expert evaluation and dataset collection.
//! - [`scene`]: the scene description the renderer draws.

pub mod batch;
pub mod config;
pub mod env;
pub mod expert;
pub mod layout;
pub mod robot;
pub mod rollout;
pub mod scene;
pub mod tasks;

pub use batch::KitchenBatch;
pub use config::KitchenConfig;
pub use env::KitchenEnv;
pub use tasks::{ALL_TASKS, Task};
