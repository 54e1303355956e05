//! `actor`: the simulator side of the cluster.
//!
//! - [`cli`]: the command line (the binary and `td3fd actor`).
//! - [`run`]: the actor loop: environments, exploration noise, writer (gRPC or iceoryx2), policy
//!   stream, episode reports, flush on shutdown.

pub mod cli;
pub mod run;

pub use run::{ActorOptions, ActorSummary, Transport};
