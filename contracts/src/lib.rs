//! `contracts`: what the services exchange and store, and nothing else.
//!
//! The replay server, its clients, the wire (`proto`) and the learner agree on these types;
//! none of them needs the simulator for it. No simulator, no collision library, no tch, no
//! async, no protobuf: the replay server's image holds only what it serves.
//!
//! - [`transition`]: [`Observation`], [`Action`], [`Transition`], [`SampleBatch`],
//!   [`EpisodeOutcome`], the observation's dimensions, and their validation ([`InvalidField`]
//!   names the offending field) — once, so that the gRPC intake, the shared-memory intake and the
//!   demonstration loader reject the same things with the same messages.
//! - [`demos`]: the demonstration file (safetensors) and its reader (`sim::demos` records them).
//! - [`files`]: crash-safe writes for every file a process must never leave half-written.

pub mod demos;
pub mod files;
pub mod transition;

pub use demos::{DemoError, Demonstrations};
pub use transition::{
    ACTION_DIM, Action, DEPTH_FRAME_BYTES, DEPTH_HEIGHT, DEPTH_WIDTH, EpisodeOutcome, InvalidField, MAX_ABS_REWARD, MAX_ABS_STATE, Observation, STATE_DIM,
    SampleBatch, Transition, TransitionView, transition_digest, validate_fields,
};
