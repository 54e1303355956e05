//! `learner`: TD3fD on libtorch (tch), training the networks of the `policy` crate.
//!
//! - [`agent`]: the networks under training and the TD3fD update of Algorithm 1 (critics, delayed actor with the decaying BC
//!   term, Polyak targets), and the BC baseline's update.
//! - [`augment`]: DrQ's random shift of the sampled frames (`random_shift`).
//! - [`adam`]: Adam with readable state (checkpoints hold the moments).
//! - [`flat`]: a store's parameters packed into one buffer (Adam and Polyak averaging in a few operations).
//! - [`config`]: the one TOML configuration of `td3fd`, `td3` and `bc`, and the schedule (phases, λ).
//! - [`checkpoint`]: atomic safetensors checkpoints with the schedule's counters.
//! - [`scalars`]: TensorBoard event files and a CSV of the same scalars.
//! - [`evaluation`]: the noiseless evaluation during training, the kept policies and the best;
//!   [`NetworkPolicy`], a loaded policy flying in the simulator (also for `td3fd eval`).
//! - [`service`]: `td3fd.v1.LearnerService` (policy broadcast, episode reports, status).
//! - [`memory`]: allocator settings that keep freed tensor memory for the next update.
//! - [`cli`]: the command line (the binary and `td3fd learner`).
//! - [`train`]: the learner process: sampler, trainer thread, checkpoints, resume.

pub mod adam;
pub mod agent;
pub mod augment;
pub mod checkpoint;
pub mod cli;
pub mod config;
pub mod evaluation;
pub mod flat;
pub mod memory;
pub mod scalars;
pub mod service;
pub mod train;

pub use evaluation::NetworkPolicy;
