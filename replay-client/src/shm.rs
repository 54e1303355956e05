//! The iceoryx2 intake's contract (batch layout, service settings, acks) and the actors' writer
//! over it, [`ShmWriter`]; the replay server reads the same layout (its `shm_batch` module).
//!
//! One iceoryx2 request-response service, [`SERVICE_NAME`] (or a name given per cluster): actors
//! are clients, the replay server is the server. An actor writes each depth frame once, into a
//! slot of its own shared-memory frame arena ([`crate::arena`]); a batch is a small loaned slice
//! in the fixed little-endian layout below that names those slots (no protobuf, no socket, no
//! kernel copy); the server validates it in place and stores the slots themselves as the
//! frames, copying nothing, and answers with a [`ShmAck`]. A frame with no free slot travels
//! inline in the batch and is copied once. Incarnations, sequence numbers, dedupe and durable
//! acks work exactly as over gRPC (the crate docs): a batch resent after a restart is
//! acknowledged as a duplicate, never stored twice, and with the write-ahead log its frames are
//! copied into the log (compressed) before it is acknowledged.
//!
//! Lossless: requests never overwrite (`enable_safe_overflow_for_requests(false)`), a full
//! server queue makes the client retry until delivered, and the client keeps every unacknowledged
//! batch (its frames held in the arena) and resends them in order when its pending responses
//! lose their server (a restarted replay server maps the same arena).
//!
//! ```text
//! batch   := magic "TDSH" · version u16 (3) · id_len u16 · count u32 · arena_len u16 · reserved u16 ·
//!            sequence u64 · policy_version u64 · incarnation u64 · actor_id (id_len bytes, padded to 8) ·
//!            arena name (arena_len bytes, padded to 8) · record*count
//! record  := flags u8 · pad 3 · state f32×6 · action f32×3 · reward f32 · next_state f32×6 ·
//!            frame (s') · [frame (s) unless flag 8]
//! flags   := 1 terminated · 2 truncated · 4 is_demo · 8 s is the previous record's s' ·
//!            16 s' is in a slot · 32 s is in a slot
//! frame   := slot u32 · 0 u32 (in a slot of the batch's arena) | u8×8000 (inline)
//! ```

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use contracts::{ACTION_DIM, Action, DEPTH_FRAME_BYTES, STATE_DIM, Transition};
use iceoryx2::port::backpressure_strategy::BackpressureStrategy;
use iceoryx2::prelude::*;
use tracing::warn;

use crate::ack_log::{Batch, Event};
use crate::arena::{ARENA_SLOTS, ClientArena, FrameWriter, ShmFrame};
use crate::{AckLog, WriterKey, new_incarnation};

/// Default iceoryx2 service name of the intake.
pub const SERVICE_NAME: &str = "td3fd/replay/intake";
/// A batch's first bytes.
pub const MAGIC: &[u8; 4] = b"TDSH";
/// The layout version in a batch's header.
pub const VERSION: u16 = 3;
/// Bytes of a batch's fixed header.
pub const HEADER: usize = 4 + 2 + 2 + 4 + 2 + 2 + 8 + 8 + 8;
/// Bytes of a record's flags and floats.
pub const META: usize = 4 + 4 * (STATE_DIM + ACTION_DIM + 1 + STATE_DIM);
/// Bytes of a frame sent by slot.
pub const SLOT_REF: usize = 8;
/// Flag: the episode ended in a terminal state.
pub const TERMINATED: u8 = 1;
/// Flag: the episode was cut (time limit).
pub const TRUNCATED: u8 = 2;
/// Flag: a demonstration.
pub const IS_DEMO: u8 = 4;
/// Flag: s is the previous record's s' (not sent again).
pub const CHAINED: u8 = 8;
/// Flag: s' is in a slot.
pub const NEXT_IN_SLOT: u8 = 16;
/// Flag: s is in a slot.
pub const DEPTH_IN_SLOT: u8 = 32;
/// Most actors (clients) one intake serves.
pub const MAX_CLIENTS: usize = 64;
/// Batches one actor may have in flight.
pub const MAX_IN_FLIGHT: usize = 8;

/// The server's answer to one batch.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
pub struct ShmAck {
    /// Highest sequence stored for this actor.
    pub acked_sequence: u64,
    /// Transitions stored from this batch (0 for a duplicate).
    pub stored: u32,
    /// 1 when the batch had been stored before.
    pub duplicate: u32,
    /// 0 = stored; 1 = refused as malformed (do not resend); 2 = not stored now (retry);
    /// 3 = out of sequence (start a new incarnation, renumber from 1, resend).
    pub error: u32,
    /// The answering server's generation: holds of any other generation in an arena are stale.
    pub server_generation: u32,
}

/// A transition as the iceoryx2 intake carries it, its frames of type `F`. The actor's are
/// [`ShmFrame`]s (the default): written in place into its arena and shared between consecutive
/// steps (s of one step is s' of the step before: the same frame). The replay server's decoder gives them with
/// frames as its caller makes them (for a chained record, s is a clone of the previous s').
#[derive(Debug, Clone)]
pub struct ShmTransition<F = ShmFrame> {
    /// s's depth frame.
    pub depth: F,
    /// s's state vector.
    pub state: [f32; STATE_DIM],
    /// The action taken.
    pub action: Action,
    /// The reward received.
    pub reward: f32,
    /// s′'s depth frame.
    pub next_depth: F,
    /// s′'s state vector.
    pub next_state: [f32; STATE_DIM],
    /// The episode ended in a terminal state.
    pub terminated: bool,
    /// The episode was cut (time limit).
    pub truncated: bool,
    /// A demonstration.
    pub is_demo: bool,
}

/// `n` rounded up to the layout's 8-byte alignment.
pub fn padded(n: usize) -> usize {
    n.div_ceil(8) * 8
}

/// How each frame of a batch travels: by slot of `arena`, or inline.
struct Plan<'a> {
    arena: Option<&'a Arc<ClientArena>>,
    /// Per record: (s chained to the previous s', s' slot, s slot).
    records: Vec<(bool, Option<u32>, Option<u32>)>,
}

fn slot_in(frame: &ShmFrame, arena: Option<&Arc<ClientArena>>) -> Option<u32> {
    let (of, slot) = frame.slot()?;
    arena.filter(|a| Arc::ptr_eq(a, of)).map(|_| slot)
}

fn plan<'a>(transitions: &[ShmTransition], arena: Option<&'a Arc<ClientArena>>) -> Plan<'a> {
    let mut previous: Option<&ShmFrame> = None;
    let records = transitions
        .iter()
        .map(|t| {
            let chained = previous.is_some_and(|p| p.same(&t.depth));
            previous = Some(&t.next_depth);
            (chained, slot_in(&t.next_depth, arena), if chained { None } else { slot_in(&t.depth, arena) })
        })
        .collect();
    Plan { arena, records }
}

fn encoded_len(actor_id: &str, plan: &Plan<'_>) -> usize {
    let frame = |slot: Option<u32>| if slot.is_some() { SLOT_REF } else { DEPTH_FRAME_BYTES };
    let arena_len = plan.arena.map_or(0, |a| a.name().len());
    HEADER
        + padded(actor_id.len())
        + padded(arena_len)
        + plan.records.iter().map(|&(chained, next, depth)| META + frame(next) + if chained { 0 } else { frame(depth) }).sum::<usize>()
}

/// Writes the batch into `out` (exactly [`encoded_len`] bytes), straight into the loaned
/// shared-memory slice: slots by number, other frames inline.
fn encode(writer: &WriterKey, sequence: u64, policy_version: u64, transitions: &[ShmTransition], plan: &Plan<'_>, out: &mut [u8]) {
    let actor_id = writer.actor_id.as_str();
    let arena_name = plan.arena.map_or("", |a| a.name());
    let mut w = Cursor { buf: out, at: 0 };
    w.put(MAGIC);
    w.put(&VERSION.to_le_bytes());
    w.put(&(actor_id.len() as u16).to_le_bytes());
    w.put(&(transitions.len() as u32).to_le_bytes());
    w.put(&(arena_name.len() as u16).to_le_bytes());
    w.put(&0u16.to_le_bytes());
    w.put(&sequence.to_le_bytes());
    w.put(&policy_version.to_le_bytes());
    w.put(&writer.incarnation.to_le_bytes());
    w.put(actor_id.as_bytes());
    w.pad_to(8);
    w.put(arena_name.as_bytes());
    w.pad_to(8);
    for (t, &(chained, next_slot, depth_slot)) in transitions.iter().zip(&plan.records) {
        let bit = |on: bool, flag: u8| if on { flag } else { 0 };
        let flags = bit(t.terminated, TERMINATED)
            | bit(t.truncated, TRUNCATED)
            | bit(t.is_demo, IS_DEMO)
            | bit(chained, CHAINED)
            | bit(next_slot.is_some(), NEXT_IN_SLOT)
            | bit(depth_slot.is_some(), DEPTH_IN_SLOT);
        w.put(&[flags, 0, 0, 0]);
        for v in t.state.iter().chain(&t.action).chain(std::iter::once(&t.reward)).chain(&t.next_state) {
            w.put(&v.to_le_bytes());
        }
        w.frame(&t.next_depth, next_slot);
        if !chained {
            w.frame(&t.depth, depth_slot);
        }
    }
    debug_assert_eq!(w.at, w.buf.len());
}

/// A batch's bytes in the layout above, frames in slots of `arena` by number (those in it), the
/// others inline: what [`ShmWriter`] writes into a loaned slice, as a vector (tests, fuzzing).
pub fn encode_batch(writer: &WriterKey, sequence: u64, policy_version: u64, transitions: &[ShmTransition], arena: Option<&Arc<ClientArena>>) -> Vec<u8> {
    let plan = plan(transitions, arena);
    let mut out = vec![0u8; encoded_len(&writer.actor_id, &plan)];
    encode(writer, sequence, policy_version, transitions, &plan, &mut out);
    out
}

struct Cursor<'a> {
    buf: &'a mut [u8],
    at: usize,
}

impl Cursor<'_> {
    fn put(&mut self, bytes: &[u8]) {
        self.buf[self.at..self.at + bytes.len()].copy_from_slice(bytes);
        self.at += bytes.len();
    }
    fn pad_to(&mut self, align: usize) {
        let end = self.at.div_ceil(align) * align;
        self.buf[self.at..end].fill(0);
        self.at = end;
    }
    fn frame(&mut self, frame: &ShmFrame, slot: Option<u32>) {
        match slot {
            Some(slot) => {
                self.put(&slot.to_le_bytes());
                self.put(&0u32.to_le_bytes());
            }
            None => self.put(frame.bytes()),
        }
    }
}

/// The intake's iceoryx2 service: byte-slice requests, [`ShmAck`] responses.
pub type IntakeService = iceoryx2::service::port_factory::request_response::PortFactory<ipc::Service, [u8], (), ShmAck, ()>;

/// Opens (or creates) the intake service `name` with the settings both sides must agree on:
/// at most [`MAX_CLIENTS`] actors, one server, [`MAX_IN_FLIGHT`] batches in flight per actor,
/// nothing ever overwritten.
pub fn open_service(node: &Node<ipc::Service>, name: &str) -> Result<IntakeService> {
    let service_name: ServiceName = name.try_into().map_err(|e| anyhow::anyhow!("iceoryx2 service name {name:?}: {e:?}"))?;
    node.service_builder(&service_name)
        .request_response::<[u8], ShmAck>()
        .max_clients(MAX_CLIENTS)
        .max_servers(1)
        .max_active_requests_per_client(MAX_IN_FLIGHT)
        .max_response_buffer_size(MAX_IN_FLIGHT)
        .enable_safe_overflow_for_requests(false)
        .enable_safe_overflow_for_responses(false)
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("opening iceoryx2 service {name:?}: {e:?}"))
}

/// Ordinary transitions as [`ShmTransition`]s: each distinct frame copied once into a frame from
/// `frame`; an s with the previous s' bytes shares that frame.
pub fn shm_transitions(transitions: Vec<Transition>, mut frame: impl FnMut() -> FrameWriter) -> Vec<ShmTransition> {
    let mut previous: Option<(Vec<u8>, ShmFrame)> = None;
    let mut out = Vec::with_capacity(transitions.len());
    for t in transitions {
        let mut copy = |bytes: &[u8]| {
            let mut f = frame();
            f.copy_from(bytes);
            f.freeze()
        };
        let depth = match previous.take() {
            Some((bytes, shared)) if bytes == t.observation.depth => shared,
            _ => copy(&t.observation.depth),
        };
        let next_depth = copy(&t.next_observation.depth);
        out.push(ShmTransition {
            depth,
            state: t.observation.state,
            action: t.action,
            reward: t.reward,
            next_depth: next_depth.clone(),
            next_state: t.next_observation.state,
            terminated: t.terminated,
            truncated: t.truncated,
            is_demo: t.is_demo,
        });
        previous = Some((t.next_observation.depth, next_depth));
    }
    out
}

struct InFlight {
    sequence: u64,
    policy_version: u64,
    transitions: Vec<ShmTransition>,
    /// Digests of the transitions, kept only while an ack log is on.
    digests: Vec<u64>,
    pending: Option<iceoryx2::pending_response::PendingResponse<ipc::Service, [u8], (), ShmAck, ()>>,
}

/// The actors' side of the iceoryx2 intake: the same contract as the gRPC
/// [`ReplayWriter`](crate::ReplayWriter) (sequence numbers, acks, resend, flush), with
/// frames written once into the actor's arena.
///
/// Two ways in: [`send`](Self::send) takes ordinary [`Transition`]s and copies each distinct
/// frame once into the arena; [`send_frames`](Self::send_frames) takes [`ShmTransition`]s whose
/// frames were written in place ([`frame`](Self::frame): render straight into it), so a frame
/// costs one write in all, by the actor.
pub struct ShmWriter {
    node: Node<ipc::Service>,
    name: String,
    client: Option<iceoryx2::port::client::Client<ipc::Service, [u8], (), ShmAck, ()>>,
    service: Option<IntakeService>,
    arena: Option<Arc<ClientArena>>,
    writer: WriterKey,
    next_sequence: u64,
    in_flight: std::collections::VecDeque<InFlight>,
    acked_transitions: u64,
    ack_log: Option<AckLog>,
}

impl std::fmt::Debug for ShmWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShmWriter")
            .field("writer", &self.writer)
            .field("service", &self.name)
            .field("arena", &self.arena.as_ref().map(|a| a.name()))
            .field("unacked", &self.in_flight.len())
            .finish()
    }
}

impl ShmWriter {
    /// A writer for `actor_id` to the intake service `name` on this host, with a frame arena of
    /// [`ARENA_SLOTS`] slots. Without an arena (no writable `/dev/shm`) it still works, with
    /// every frame inline; the reason is logged.
    pub fn new(name: &str, actor_id: &str) -> Result<ShmWriter> {
        Self::with_arena_slots(name, actor_id, ARENA_SLOTS)
    }

    /// [`new`](Self::new) with an arena of `slots` frame slots (0: no arena, frames inline).
    pub fn with_arena_slots(name: &str, actor_id: &str, slots: u32) -> Result<ShmWriter> {
        proto::convert::validate_actor_id(actor_id)?;
        let node = NodeBuilder::new().create::<ipc::Service>().map_err(|e| anyhow::anyhow!("creating iceoryx2 node: {e:?}"))?;
        let arena = match slots {
            0 => None,
            _ => ClientArena::create(actor_id, slots)
                .map_err(|e| warn!(actor = actor_id, error = %format!("{e:#}"), "no frame arena; frames go inline (one copy more)"))
                .ok(),
        };
        let writer = WriterKey::new(actor_id, new_incarnation());
        Ok(ShmWriter {
            node,
            name: name.to_string(),
            client: None,
            service: None,
            arena,
            writer,
            next_sequence: 1,
            in_flight: Default::default(),
            acked_transitions: 0,
            ack_log: None,
        })
    }

    /// Transitions the server has acknowledged.
    pub fn acked_transitions(&self) -> u64 {
        self.acked_transitions
    }

    /// Batches waiting for an ack.
    pub fn unacked(&self) -> usize {
        self.in_flight.len()
    }

    /// The incarnation this writer numbers its batches in now.
    pub fn writer(&self) -> &WriterKey {
        &self.writer
    }

    /// The writer's frame arena, if it has one.
    pub fn arena(&self) -> Option<&Arc<ClientArena>> {
        self.arena.as_ref()
    }

    /// A frame to write a depth image into: a free slot of the arena (sent by reference, never
    /// copied), or heap memory when every slot is held.
    pub fn frame(&self) -> FrameWriter {
        self.arena.as_ref().and_then(ClientArena::frame).unwrap_or_else(FrameWriter::heap)
    }

    /// Queues a batch of ordinary transitions, each distinct frame copied once into the arena
    /// (an s with the previous s' bytes shares its frame), then as [`send_frames`](Self::send_frames).
    pub async fn send(&mut self, transitions: Vec<Transition>, policy_version: u64) {
        let frames = shm_transitions(transitions, || self.frame());
        self.send_frames(frames, policy_version).await;
    }

    /// Queues a batch whose frames are already in place, sends it, and waits for acks only while
    /// [`MAX_IN_FLIGHT`] are out. Frames stay held until the batch is acknowledged.
    pub async fn send_frames(&mut self, transitions: Vec<ShmTransition>, policy_version: u64) {
        if transitions.is_empty() {
            return;
        }
        let digests = if self.ack_log.is_some() {
            transitions
                .iter()
                .map(|t| {
                    contracts::transition_digest(
                        t.depth.bytes(),
                        &t.state,
                        &t.action,
                        t.reward,
                        t.next_depth.bytes(),
                        &t.next_state,
                        t.terminated,
                        t.truncated,
                        t.is_demo,
                    )
                })
                .collect()
        } else {
            Vec::new()
        };
        if let Some(log) = &mut self.ack_log {
            let batch = Batch {
                actor_id: &self.writer.actor_id,
                incarnation: self.writer.incarnation,
                sequence: self.next_sequence,
                policy_version,
                digests: &digests,
            };
            log.record(Event::Sent, &batch);
        }
        self.in_flight.push_back(InFlight { sequence: self.next_sequence, policy_version, transitions, digests, pending: None });
        self.next_sequence += 1;
        self.pump(MAX_IN_FLIGHT - 1).await;
    }

    /// Waits until every queued batch is acknowledged.
    pub async fn flush(&mut self) {
        self.pump(0).await;
    }

    /// Records every acknowledged batch in `log` from now on.
    pub fn set_ack_log(&mut self, log: AckLog) {
        self.ack_log = Some(log);
    }

    fn connect(&mut self) -> Result<()> {
        if self.client.is_none() {
            let service = open_service(&self.node, &self.name)?;
            let client = service
                .client_builder()
                .initial_max_slice_len(HEADER + 64 + 256 + 64 * (META + 2 * SLOT_REF))
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
                .create()
                .map_err(|e| anyhow::anyhow!("creating iceoryx2 client on {:?}: {e:?}", self.name))?;
            self.client = Some(client);
            self.service = Some(service);
        }
        Ok(())
    }

    fn send_one(&mut self, index: usize) -> Result<()> {
        self.connect()?;
        let client = self.client.as_ref().expect("connected");
        let batch = &self.in_flight[index];
        let plan = plan(&batch.transitions, self.arena.as_ref());
        let len = encoded_len(&self.writer.actor_id, &plan);
        let mut request = client.loan_slice(len).map_err(|e| anyhow::anyhow!("loaning {len} bytes: {e:?}"))?;
        encode(&self.writer, batch.sequence, batch.policy_version, &batch.transitions, &plan, request.payload_mut());
        let pending = request.send().map_err(|e| anyhow::anyhow!("sending a batch: {e:?}"))?;
        if pending.number_of_server_connections() == 0 {
            bail!("no replay server is serving {:?}", self.name);
        }
        self.in_flight[index].pending = Some(pending);
        Ok(())
    }

    async fn pump(&mut self, keep: usize) {
        let mut backoff = Duration::from_millis(50);
        let mut last_warning = Instant::now() - Duration::from_secs(60);
        loop {
            match self.try_pump(keep) {
                Ok(true) => return,
                Ok(false) => tokio::time::sleep(Duration::from_micros(50)).await,
                Err(e) => {
                    if last_warning.elapsed() > Duration::from_secs(5) {
                        warn!(writer = %self.writer, error = %e, unacked = self.in_flight.len(), "iceoryx2 intake unavailable; retrying");
                        last_warning = Instant::now();
                    }
                    for f in &mut self.in_flight {
                        f.pending = None;
                    }
                    self.client = None;
                    self.service = None;
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(Duration::from_secs(2));
                }
            }
        }
    }

    /// Sends what is unsent and collects acks; true when at most `keep` remain unacknowledged.
    fn try_pump(&mut self, keep: usize) -> Result<bool> {
        for i in 0..self.in_flight.len() {
            if self.in_flight[i].pending.is_none() {
                self.send_one(i).context("iceoryx2 send")?;
            }
        }
        while let Some(front) = self.in_flight.front_mut() {
            let pending = front.pending.as_ref().expect("sent above");
            let receive = || pending.receive().map_err(|e| anyhow::anyhow!("receiving an ack: {e:?}"));
            let mut response = receive()?;
            if response.is_none() && !pending.is_connected() {
                // The server answers, then lets the request go: an ack can land between the two
                // calls above. Only no ack from a disconnected request means the server is gone
                // (resending a batch it had stored would count a duplicate).
                response = receive()?;
                if response.is_none() {
                    bail!("the replay server went away");
                }
            }
            match response {
                Some(response) => {
                    let ack = *response.payload();
                    drop(response);
                    if let Some(arena) = &self.arena {
                        arena.set_server_generation(ack.server_generation);
                    }
                    let mut done = self.in_flight.pop_front().expect("front exists");
                    match ack.error {
                        0 => {
                            self.acked_transitions += done.transitions.len() as u64;
                            if let Some(log) = &mut self.ack_log {
                                let batch = Batch {
                                    actor_id: &self.writer.actor_id,
                                    incarnation: self.writer.incarnation,
                                    sequence: done.sequence,
                                    policy_version: done.policy_version,
                                    digests: &done.digests,
                                };
                                log.record(Event::Acked, &batch);
                            }
                        }
                        1 => tracing::error!(writer = %self.writer, sequence = done.sequence, "replay server refused a batch as malformed; dropped it"),
                        3 => {
                            // The server has no record of this incarnation's earlier batches
                            // (it forgot it): a new incarnation, everything unacknowledged renumbered.
                            self.in_flight.push_front(done);
                            let fresh = WriterKey::new(&self.writer.actor_id, new_incarnation());
                            let previous = std::mem::replace(&mut self.writer, fresh);
                            warn!(from = %previous, to = %self.writer, unacked = self.in_flight.len(), "replay server refused a batch as out of sequence; starting a new incarnation");
                            for (k, f) in self.in_flight.iter_mut().enumerate() {
                                f.sequence = k as u64 + 1;
                                f.pending = None;
                            }
                            self.next_sequence = self.in_flight.len() as u64 + 1;
                            bail!("out of sequence; resending under a new incarnation");
                        }
                        _ => {
                            // Not stored (e.g. the server is shutting down): resend it first.
                            done.pending = None;
                            self.in_flight.push_front(done);
                            bail!("the replay server did not store a batch");
                        }
                    }
                }
                None => break,
            }
        }
        Ok(self.in_flight.len() <= keep)
    }
}
