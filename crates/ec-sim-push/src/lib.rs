//! PushCube and PushT: the tabletop pushing environments of ECRL / EC-Diffuser, simulated with
//! rapier3d, with a Franka Panda end effector and scripted experts.
//!
//! - [`config`]: every knob, with units; [`geometry`]: the scene constants of the original.
//! - [`panda`]: Franka Panda forward/inverse kinematics and link geometry.
//! - [`env`]: one environment (reset with the goal procedure, step, observations, metrics).
//! - [`batch`]: many environments stepped in parallel ([`ec_data::env::BatchEnv`]).
//! - [`expert`]: scripted experts that push every object to its goal, in a random order.
//! - [`random`]: the uniform random policy used for representation-learning images.
//! - [`rollout`]: batched rollouts, expert evaluation and dataset collection.
//! - [`scene`]: the scene description the renderer draws, for the state and the goal.

pub mod batch;
pub mod config;
pub mod env;
pub mod expert;
pub mod geometry;
pub mod panda;
pub mod random;
pub mod rollout;
pub mod scene;

pub use batch::PushBatch;
pub use config::{PushEnvConfig, Task};
pub use env::PushEnv;
