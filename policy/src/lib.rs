//! `policy`: the networks of TD3fD and their weight format, the one contract between the learner
//! (which trains and broadcasts them) and the actors and evaluations (which fly them).
//!
//! - [`networks`]: the depth encoder, the actor and the twin critics of the authors' code, with stable
//!   parameter names (`actor.encoder.conv1.weight`, …).
//! - [`weights`]: named tensors as safetensors bytes and back (policy broadcasts, policy files,
//!   the learner's checkpoints).
//! - [`LoadedPolicy`] / [`NetworkPolicy`]: a policy version ready to fly (batched inference, or
//!   TD3's uniform random warm-up), and the same as a [`sim::Policy`].
//!
//! Depends on `sim` (the observation and action types) only: never on the wire (`proto`) or a
//! service crate.

mod inference;
pub mod networks;
pub mod weights;

pub use inference::{IMITATION_PREFIX, LoadedPolicy, NetworkPolicy, choose_by_q};
pub use networks::{ActorNetwork, CriticNetwork, DepthEncoder};
