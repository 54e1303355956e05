//! `learner`: TD3fD on libtorch (tch).
//!
//! - [`networks`]: the actor and twin-critic networks of SPEC §4 with stable parameter names.
//!
//! The TD3fD update, the learner service, policy broadcast, status and checkpoints are built on
//! top of these (see ARCHITECTURE.md for what exists today).

pub mod networks;

pub use networks::{Actor, Critic, DepthEncoder};
