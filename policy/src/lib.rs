//! `policy`: the networks of TD3fD and their weight format, the one contract between the learner
//! (which trains and broadcasts them) and the actors and evaluations (which fly them).
//!
//! - [`networks`]: the depth encoder, the actor and the twin critics of the authors' code, with stable
//!   parameter names (`actor.encoder.conv1.weight`, …).
//! - [`weights`]: named tensors as safetensors bytes and back (policy broadcasts, policy files,
//!   the learner's checkpoints).
//! - [`LoadedPolicy`]: a policy version ready to fly (batched inference, or TD3's uniform random
//!   warm-up); `learner::NetworkPolicy` flies it in the simulator.
//!
//! Depends on `contracts` (the observation and action types) only: never on the simulator, the
//! wire (`proto`) or a service crate.

mod inference;
pub mod networks;
pub mod weights;

pub use inference::{IMITATION_PREFIX, LoadedPolicy, choose_by_q};
pub use networks::{ActorNetwork, CriticNetwork, DepthEncoder};

/// Held by every test that initialises networks: libtorch's random generator is one per process
/// and the test harness runs tests on parallel threads, so a test that seeds it (`manual_seed`)
/// and then draws its weights would see another test's draws in between.
#[cfg(test)]
pub(crate) fn torch_rng() -> std::sync::MutexGuard<'static, ()> {
    static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());
    TORCH_RNG.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}
