//! Same-host intake over iceoryx2 shared memory, into the same [`Replay`] as gRPC.
//!
//! The batch layout, the service's settings and the frame arenas are the contract both sides
//! share, in [`replay_client::shm`] and [`replay_client::arena`]; the server reads batches with
//! [`crate::shm_batch`] and maps arenas with [`crate::arena`]; this is the server's loop:
//! each batch is validated in place, its frames in slots of the actor's arena stored as they
//! are (the slot held until the buffer lets the frame go, nothing copied), inline frames copied
//! once, and admitted into the core ([`crate::replay`]) like a gRPC batch: incarnations, sequence
//! numbers, dedupe and durable acks work exactly as there. With the write-ahead log a batch's
//! frames are copied into the log (compressed) before it is acknowledged.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Result;
use iceoryx2::port::backpressure_strategy::BackpressureStrategy;
use iceoryx2::prelude::*;
use proto::domain::InsertAck;
use replay_client::WriterKey;
use replay_client::shm::{IntakeService, ShmAck, open_service};
use tracing::{info, warn};

use crate::arena::{self, ServerArenas};
use crate::buffer::{FrameMaker, Stored};
use crate::replay::{Admission, Replay, ReplayError};
use crate::shm_batch::{DecodeError, FrameSource};

/// A batch read out of shared memory, its frames made by the buffer's [`FrameMaker`].
#[derive(Debug)]
pub(crate) struct ShmBatch {
    pub(crate) writer: WriterKey,
    pub(crate) sequence: u64,
    pub(crate) records: Vec<Stored>,
}

/// [`crate::shm_batch::decode`] into records: frames in slots kept there, inline ones copied
/// once into frames from `frames`.
pub(crate) fn decode(bytes: &[u8], frames: &FrameMaker, arenas: &mut ServerArenas) -> Result<ShmBatch, DecodeError> {
    let batch = crate::shm_batch::decode(bytes, arenas, |source| match source {
        FrameSource::Inline(bytes) => frames.frame(bytes),
        FrameSource::Slot(arena, slot) => frames.shared_frame(arena, slot),
    })?;
    let records = batch
        .transitions
        .into_iter()
        .map(|t| Stored {
            depth: t.depth,
            state: t.state,
            action: t.action,
            reward: t.reward,
            next_depth: t.next_depth,
            next_state: t.next_state,
            terminated: t.terminated,
            truncated: t.truncated,
            is_demo: t.is_demo,
        })
        .collect();
    Ok(ShmBatch { writer: batch.writer, sequence: batch.sequence, records })
}

type IntakeServer = iceoryx2::port::server::Server<ipc::Service, [u8], (), ShmAck, ()>;

/// Opens the intake service and its server port, retrying until it opens or `stop` is set (then None). Opening can
/// fail for a while after a replay server was killed: a writer may be re-creating the service
/// at that moment (`HangsInCreation`), or the dead server's node still holds it; each retry
/// first removes what dead nodes left. A server must not run on without its intake, so it
/// keeps trying, and says so.
fn open_until_stopped(node: &Node<ipc::Service>, name: &str, stop: &std::sync::atomic::AtomicBool) -> Option<(IntakeService, IntakeServer)> {
    let mut backoff = Duration::from_millis(10);
    let mut failures = 0u32;
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        let opened = open_service(node, name).and_then(|service| {
            let server = service
                .server_builder()
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                .create()
                .map_err(|e| anyhow::anyhow!("creating iceoryx2 server on {name:?}: {e:?}"))?;
            Ok((service, server))
        });
        match opened {
            Ok(service) => {
                if failures > 0 {
                    info!(service = name, failures, "iceoryx2 intake service opened after retrying");
                }
                return Some(service);
            }
            Err(e) => {
                failures += 1;
                if failures == 1 || failures.is_multiple_of(50) {
                    warn!(service = name, failures, error = %format!("{e:#}"), "cannot open the iceoryx2 intake service yet; retrying");
                }
                node.try_cleanup_dead_nodes();
                std::thread::sleep(backoff);
                backoff = (backoff * 2).min(Duration::from_millis(500));
            }
        }
    }
    None
}

/// Serves the iceoryx2 intake on the calling thread until `stop` is set. Idle, it sleeps between
/// polls (50 µs doubling to 2 ms), so an idle intake costs next to nothing and a busy one
/// answers within microseconds.
/// `listening` is called once the intake takes batches.
pub fn serve(
    replay: Arc<Replay>,
    name: &str,
    runtime: tokio::runtime::Handle,
    stop: Arc<std::sync::atomic::AtomicBool>,
    listening: impl FnOnce(),
) -> Result<()> {
    let node = NodeBuilder::new().create::<ipc::Service>().map_err(|e| anyhow::anyhow!("creating iceoryx2 node: {e:?}"))?;
    let Some((_service, server)) = open_until_stopped(&node, name, &stop) else {
        return Ok(());
    };
    listening();
    let generation = arena::new_generation();
    let mut arenas = ServerArenas::new(replay_client::arena::arena_dir(), generation);
    info!(service = name, generation, "iceoryx2 intake listening");
    let frames = replay.frame_maker();
    let mut idle = Duration::from_micros(50);
    replay_client::arena::remove_abandoned(replay_client::arena::arena_dir());
    let mut last_sweep = Instant::now();
    let mut waiting: std::collections::VecDeque<(ActiveRequest, tokio::sync::oneshot::Receiver<Result<InsertAck, ReplayError>>)> = Default::default();
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        if last_sweep.elapsed() > Duration::from_secs(60) {
            // Arenas no batch named for a minute are unmapped (stored frames keep theirs), and
            // those of actors that died without removing theirs are removed.
            arenas.forget_idle(Duration::from_secs(60));
            replay_client::arena::remove_abandoned(replay_client::arena::arena_dir());
            last_sweep = Instant::now();
        }
        // Acks of logged batches, in the order they were admitted, as their syncs complete.
        while let Some((_, acked)) = waiting.front_mut() {
            let result = match acked.try_recv() {
                Ok(r) => r,
                Err(tokio::sync::oneshot::error::TryRecvError::Empty) => break,
                Err(tokio::sync::oneshot::error::TryRecvError::Closed) => Err(ReplayError::Unavailable("the write-ahead log stopped".into())),
            };
            let (request, _) = waiting.pop_front().expect("front exists");
            respond(request, ack_of(result), generation);
        }
        let request = match server.receive() {
            Ok(Some(r)) => r,
            Ok(None) => {
                // With acks outstanding, look again soon: a sync takes about a millisecond.
                let wait = if waiting.is_empty() { idle } else { Duration::from_micros(20) };
                std::thread::sleep(wait);
                idle = (idle * 2).min(Duration::from_millis(2));
                continue;
            }
            Err(e) => {
                warn!(error = ?e, "iceoryx2 receive failed");
                std::thread::sleep(Duration::from_millis(10));
                continue;
            }
        };
        idle = Duration::from_micros(50);
        match decode(request.payload(), &frames, &mut arenas) {
            Err(DecodeError::Invalid(field)) => {
                replay.record_reject(&field.field);
                warn!(%field, "iceoryx2 batch refused");
                respond(request, ShmAck { error: 1, ..Default::default() }, generation);
            }
            Err(DecodeError::Unavailable(why)) => {
                warn!(reason = %why, "iceoryx2 batch not taken for now; the actor resends it");
                respond(request, ShmAck { error: 2, ..Default::default() }, generation);
            }
            Ok(batch) => match runtime.block_on(replay.admit(&batch.writer, batch.sequence, batch.records, None)) {
                Ok(Admission::Acked(ack)) => respond(request, ack_of(Ok(ack)), generation),
                Ok(Admission::Logged(acked)) => waiting.push_back((request, acked)),
                Err(e) => {
                    if let ReplayError::Invalid(field) = &e {
                        replay.record_reject(&field.field);
                    }
                    respond(request, ack_of(Err(e)), generation);
                }
            },
        }
    }
    // What was admitted is acknowledged before the intake stops.
    for (request, acked) in waiting {
        let result = acked.blocking_recv().unwrap_or_else(|_| Err(ReplayError::Unavailable("the write-ahead log stopped".into())));
        respond(request, ack_of(result), generation);
    }
    info!("iceoryx2 intake stopped");
    Ok(())
}

type ActiveRequest = iceoryx2::active_request::ActiveRequest<ipc::Service, [u8], (), ShmAck, ()>;

/// The ack of an admitted batch, or the error code its writer acts on.
fn ack_of(result: Result<InsertAck, ReplayError>) -> ShmAck {
    match result {
        Ok(InsertAck { acked_sequence, stored, duplicate }) => ShmAck { acked_sequence, stored, duplicate: u32::from(duplicate), ..Default::default() },
        Err(ReplayError::Invalid(field)) => {
            warn!(%field, "iceoryx2 batch refused");
            ShmAck { error: 1, ..Default::default() }
        }
        Err(e @ ReplayError::OutOfSequence(_)) => {
            warn!(error = %e, "iceoryx2 batch refused; the writer starts a new incarnation");
            ShmAck { error: 3, ..Default::default() }
        }
        Err(e) => {
            warn!(error = %e, "iceoryx2 batch not stored; the actor retries");
            ShmAck { error: 2, ..Default::default() }
        }
    }
}

fn respond(request: ActiveRequest, ack: ShmAck, generation: u32) {
    let ack = ShmAck { server_generation: generation, ..ack };
    match request.loan_uninit() {
        Ok(response) => {
            if let Err(e) = response.write_payload(ack).send() {
                warn!(error = ?e, "iceoryx2 ack not sent");
            }
        }
        Err(e) => warn!(error = ?e, "iceoryx2 ack not loaned"),
    }
}

#[cfg(test)]
mod tests {
    use replay_client::arena::{ClientArena, FrameWriter};
    use replay_client::shm::{encode_batch, shm_transitions};

    use super::*;
    use crate::shm_batch::tests::transitions;

    #[test]
    fn frames_in_slots_are_stored_in_place_and_chained() {
        let dir = tempfile::tempdir().unwrap();
        let arena = ClientArena::create_in(dir.path(), "shm-actor", 16).unwrap();
        let frames = crate::buffer::ReplayBuffer::new(8, false).frame_maker();
        let sent = shm_transitions(transitions(), || arena.frame().unwrap_or_else(FrameWriter::heap));
        let bytes = encode_batch(&WriterKey::new("shm-actor", 5), 42, 7, &sent, Some(&arena));
        let decoded = decode(&bytes, &frames, &mut ServerArenas::new(dir.path(), 5)).unwrap();
        assert_eq!((decoded.writer.actor_id.as_str(), decoded.sequence), ("shm-actor", 42));
        assert_eq!(decoded.records.iter().map(Stored::to_transition).collect::<Vec<_>>(), transitions());
        assert!(decoded.records.iter().all(|r| r.depth.in_shared_memory() && r.next_depth.in_shared_memory()), "no frame copied");
        assert!(Arc::ptr_eq(&decoded.records[1].depth, &decoded.records[0].next_depth), "a chained s is the previous s' frame");
        drop(sent);
        assert_eq!(arena.free_slots(), 12, "the 4 stored slots stay held while the buffer keeps them");
        drop(decoded);
        assert_eq!(arena.free_slots(), 16, "and come back when it lets them go");
    }

    #[test]
    fn inline_frames_are_copied_into_the_buffers_memory() {
        let dir = tempfile::tempdir().unwrap();
        let frames = crate::buffer::ReplayBuffer::new(8, false).frame_maker();
        let sent = shm_transitions(transitions(), FrameWriter::heap);
        let bytes = encode_batch(&WriterKey::new("shm-actor", 5), 1, 0, &sent, None);
        let decoded = decode(&bytes, &frames, &mut ServerArenas::new(dir.path(), 5)).unwrap();
        assert_eq!(decoded.records.iter().map(Stored::to_transition).collect::<Vec<_>>(), transitions());
        assert!(decoded.records.iter().all(|r| !r.next_depth.in_shared_memory()));
    }
}
