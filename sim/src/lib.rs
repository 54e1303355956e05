//! `sim`: the pure core of the TD3fD cluster.
//!
//! Everything here is deterministic, synchronous and free of I/O frameworks: no tch, no async,
//! no protobuf, so it builds and tests in seconds and every other crate can depend on it.
//!
//! - [`transition`]: the reinforcement-learning vocabulary shared by every service —
//!   [`Observation`], [`Action`], [`Transition`], [`SampleBatch`], [`EpisodeOutcome`] — and
//!   their validation ([`InvalidField`] names the offending field).

pub mod transition;

pub use transition::{
    ACTION_DIM, Action, DEPTH_FRAME_BYTES, DEPTH_HEIGHT, DEPTH_WIDTH, EpisodeOutcome, InvalidField,
    Observation, STATE_DIM, SampleBatch, Transition,
};
