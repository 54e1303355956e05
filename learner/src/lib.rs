//! `learner`: TD3fD on libtorch (tch).
//!
//! - [`networks`]: the actor and twin-critic networks of SPEC §4 with stable parameter names.
//! - [`td3fd`]: the TD3fD update of Algorithm 1 (critics, delayed actor with the decaying BC
//!   term, Polyak targets), and the BC baseline's update.
//!
//! The learner service, policy broadcast, status and checkpoints are built on top of these (see
//! ARCHITECTURE.md for what exists today).

pub mod networks;
pub mod td3fd;

pub use networks::{Actor, Critic, DepthEncoder};
