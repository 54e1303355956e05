//! `sim`: the pure core of the TD3fD cluster.
//!
//! Everything here is deterministic, synchronous and free of I/O frameworks: no tch, no async,
//! no protobuf, so it builds and tests in seconds and every other crate can depend on it.
//!
//! - [`transition`] and [`files`]: the `contracts` crate's vocabulary — [`Observation`],
//!   [`Action`], [`Transition`], [`EpisodeOutcome`], … — re-exported, since every environment
//!   step speaks it.
//! - [`math`]: the scalar type and vector aliases (nalgebra).
//! - [`shapes`]: obstacle shapes, analytic ray casts, parry3d colliders.
//! - [`world`]: the built-in worlds (the paper's four and three above the ceiling) and scene files.
//! - [`suite`]: layout seeds, training pools and the held-out evaluation suite.
//! - [`camera`]: the level depth camera and its fast renderer.
//! - [`env`]: the Gymnasium-like environment (dynamics, collisions, reward, episode end).
//! - [`randomise`]: domain randomisation (depth noise and holes, take-off pose, goal distance,
//!   obstacle size and density), all off by default.
//! - [`episode`]: the `Policy` trait, scripted baselines, episode runner and evaluation report.
//! - [`expert`]: the 3DVFH*-style expert planner that records the demonstrations.
//! - [`demos`]: recording demonstrations (the file itself is `contracts::demos`).

pub mod camera;
pub mod demos;
pub mod env;
pub mod episode;
pub mod expert;
pub mod math;
pub mod randomise;
pub mod shapes;
pub mod suite;
pub mod world;

pub use contracts::{files, transition};

pub use demos::Demonstrations;
pub use env::{Env, EnvConfig, StepInfo, StepResult, VehicleState};
pub use episode::{ClimbThenStraight, EvalReport, NoisyPolicy, Policy, StraightLine, UniformRandom, evaluate};
pub use expert::{Expert, ExpertConfig};
pub use randomise::{ObstacleVariation, Randomisation};
pub use transition::{
    ACTION_DIM, Action, DEPTH_FRAME_BYTES, DEPTH_HEIGHT, DEPTH_WIDTH, EpisodeOutcome, InvalidField, Observation, STATE_DIM, SampleBatch, Transition,
    TransitionView, transition_digest, validate_fields,
};
pub use world::{World, WorldKind};
