//! `replay_client`: the client side of the TD3fD replay service, and the contracts both sides
//! share. Actors depend on this crate, never on the server; the server uses its shared-memory
//! layout and arenas, so the two ends of the iceoryx2 intake are one code.
//!
//! - [`writer`]: [`Writer`], what an actor holds (either transport, one contract), and the
//!   [`PendingSteps`] of each environment.
//! - [`grpc`]: [`ReplayWriter`], batches over `td3fd.v1.ReplayService/Insert` (any host).
//! - [`shm`]: the iceoryx2 intake's batch layout, service settings and acks, and
//!   [`ShmWriter`] (same host as the replay server).
//! - [`arena`]: the actors' shared-memory frame arenas (both sides); the one module with `unsafe`.
//! - [`ack_log`]: [`AckLog`], an audit record of what was sent and acknowledged.
//!
//! The contract every writer keeps:
//!
//! - **Incarnations and sequence numbers**: each writer draws a random non-zero 64-bit
//!   incarnation when it is made ([`new_incarnation`]) and numbers its batches 1, 2, 3, … within
//!   it; the server dedupes per [`WriterKey`] (actor id, incarnation), so two writers under one
//!   identity, or a restarted actor, never shadow each other, whatever the clocks say.
//! - **Nothing acknowledged is lost, nothing is stored twice**: a batch stays unacknowledged until
//!   an ack covers it; after any error the writer reconnects with exponential backoff and resends
//!   every unacknowledged batch in order — the server acks the ones it already has as duplicates.
//!   A batch refused as out of sequence (a server that forgot this incarnation) makes the writer
//!   start a new incarnation and renumber what is unacknowledged from 1. A batch refused as
//!   malformed cannot succeed on a resend: it is dropped and logged as an error.
//! - `flush` waits until everything sent is acknowledged (actors call it on SIGTERM).
//! - An [`AckLog`] (the actor's `--acked-log`) records every batch when it is sent and when it
//!   is acknowledged, with the [digest](contracts::transition_digest) of each of its transitions,
//!   for audits: what a writer saw acknowledged (and all it sent) can be checked against what the
//!   replay server holds.
//!
//! An actor keeps each environment's steps in [`PendingSteps`] ([`Writer::begin`] at an
//! episode's first observation, [`Writer::record`] per step), in the form its transport sends
//! (over iceoryx2: each frame written once into the writer's shared-memory arena, s the previous
//! s' frame itself), and sends them with [`Writer::send_pending`].

pub mod ack_log;
pub mod arena;
pub mod grpc;
pub mod shm;
pub mod writer;

pub use crate::ack_log::AckLog;
pub use crate::grpc::ReplayWriter;
pub use crate::shm::ShmWriter;
pub use crate::writer::{PendingSteps, Writer};

/// Writer identity of the replay server's own demonstration preload (incarnation 0, which no
/// network writer may use).
pub const DEMO_WRITER: &str = "demonstrations";

/// One writer incarnation: the actor's identity and the random non-zero id its process drew at
/// start (Kafka's producer id and epoch). Sequences count per key.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct WriterKey {
    /// The actor's identity (`actor-3`).
    pub actor_id: String,
    /// The incarnation (0 only for the server's own preloads).
    pub incarnation: u64,
}

impl WriterKey {
    /// The key of incarnation `incarnation` of writer `actor_id`.
    pub fn new(actor_id: &str, incarnation: u64) -> Self {
        WriterKey { actor_id: actor_id.to_owned(), incarnation }
    }

    /// The demonstration preload's key.
    pub fn demonstrations() -> Self {
        WriterKey::new(DEMO_WRITER, 0)
    }
}

impl std::fmt::Display for WriterKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} (incarnation {:016x})", self.actor_id, self.incarnation)
    }
}

/// A random non-zero 64-bit writer incarnation (from the operating system's generator).
pub fn new_incarnation() -> u64 {
    loop {
        let id: u64 = rand::random();
        if id != 0 {
            return id;
        }
    }
}
