//! `actor`: the simulator side of the cluster (SPEC §5).
//!
//! - [`cli`]: the command line (the binary and `td3fd actor`).
//! - [`policy`]: the policy an actor flies (the learner's network with batched no_grad
//!   inference, or uniform random actions during TD3's warm-up), also usable by `td3fd eval`.
//! - [`run`]: the actor loop: environments, exploration noise, writer (gRPC or iceoryx2), policy
//!   stream, episode reports, flush on shutdown.

pub mod cli;
pub mod policy;
pub mod run;

pub use policy::{LoadedPolicy, NetworkPolicy};
pub use run::{ActorOptions, ActorSummary, Transport};
