//! The iceoryx2 intake's contract (batch layout, service settings, acks) and the actors' writer
//! over it, [`ShmWriter`]; the replay server's intake loop decodes with [`decode`].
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
use contracts::{ACTION_DIM, Action, DEPTH_FRAME_BYTES, InvalidField, STATE_DIM, Transition};
use iceoryx2::port::backpressure_strategy::BackpressureStrategy;
use iceoryx2::prelude::*;
use tracing::warn;

use crate::arena::{ARENA_SLOTS, ArenaError, ClientArena, FrameWriter, ServerArena, ServerArenas, ShmFrame};
use crate::{AckLog, WriterKey, new_incarnation};

/// Default iceoryx2 service name of the intake.
pub const SERVICE_NAME: &str = "td3fd/replay/intake";
const MAGIC: &[u8; 4] = b"TDSH";
const VERSION: u16 = 3;
/// Bytes of a batch's fixed header.
pub const HEADER: usize = 4 + 2 + 2 + 4 + 2 + 2 + 8 + 8 + 8;
/// Bytes of a record's flags and floats.
pub const META: usize = 4 + 4 * (STATE_DIM + ACTION_DIM + 1 + STATE_DIM);
/// Bytes of a frame sent by slot.
pub const SLOT_REF: usize = 8;
const TERMINATED: u8 = 1;
const TRUNCATED: u8 = 2;
const IS_DEMO: u8 = 4;
const CHAINED: u8 = 8;
const NEXT_IN_SLOT: u8 = 16;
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
/// steps (s of one step is s' of the step before: the same frame). [`decode`] gives them with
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

/// Where one frame of a batch being decoded is: inline in the batch's bytes, or in a slot
/// (already checked to exist) of the arena the batch names.
#[derive(Debug)]
pub enum FrameSource<'a> {
    /// The frame's bytes, inside the batch.
    Inline(&'a [u8]),
    /// A slot of the writer's arena, mapped by the server.
    Slot(&'a Arc<ServerArena>, u32),
}

/// One batch read out of shared memory and validated.
#[derive(Debug)]
pub struct DecodedBatch<F> {
    /// Writer incarnation.
    pub writer: WriterKey,
    /// Batch sequence within the incarnation.
    pub sequence: u64,
    /// Policy version the batch was collected with.
    pub policy_version: u64,
    /// The transitions, in order.
    pub transitions: Vec<ShmTransition<F>>,
}

/// Why a batch was not taken: refused for good, or not now.
#[derive(Debug, Clone, PartialEq)]
pub enum DecodeError {
    /// The batch is malformed; the field names the first bad part (answered with error 1: do
    /// not resend).
    Invalid(InvalidField),
    /// The batch may be fine but its arena cannot be mapped now (answered with error 2: the
    /// writer resends it).
    Unavailable(String),
}

impl From<InvalidField> for DecodeError {
    fn from(field: InvalidField) -> Self {
        DecodeError::Invalid(field)
    }
}

impl From<ArenaError> for DecodeError {
    fn from(e: ArenaError) -> Self {
        match e {
            ArenaError::Invalid(field) => DecodeError::Invalid(field),
            ArenaError::Unavailable(why) => DecodeError::Unavailable(why),
        }
    }
}

impl DecodeError {
    /// The bad field, for a malformed batch.
    pub fn invalid(&self) -> Option<&InvalidField> {
        match self {
            DecodeError::Invalid(field) => Some(field),
            DecodeError::Unavailable(_) => None,
        }
    }
}

impl std::fmt::Display for DecodeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DecodeError::Invalid(field) => field.fmt(f),
            DecodeError::Unavailable(why) => write!(f, "not taken for now: {why}"),
        }
    }
}

impl std::error::Error for DecodeError {}

/// Reads and validates a batch in the layout above. Each frame is handed to `frame` where it is
/// (inline bytes, or a slot of the batch's arena, opened through `arenas`), which makes the
/// caller's frame of it (the server keeps slots in place and copies inline frames once); a
/// chained s is a clone of the previous s'. The error names the first bad field, or says why
/// the batch's arena cannot be used now; nothing from the bytes can make it panic.
pub fn decode<F: Clone>(bytes: &[u8], arenas: &mut ServerArenas, mut frame: impl FnMut(FrameSource<'_>) -> F) -> Result<DecodedBatch<F>, DecodeError> {
    let take = |at: usize, n: usize| bytes.get(at..at + n).ok_or_else(|| InvalidField::new("batch", format!("truncated at byte {at} of {}", bytes.len())));
    if take(0, 4)? != MAGIC {
        return Err(InvalidField::new("batch", "not a td3fd shared-memory batch (bad magic)").into());
    }
    let u16_at = |at| take(at, 2).map(|b| u16::from_le_bytes([b[0], b[1]]));
    let u32_at = |at| take(at, 4).map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")));
    let u64_at = |at| take(at, 8).map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")));
    let version = u16_at(4)?;
    if version != VERSION {
        return Err(InvalidField::new("version", format!("layout version {version} is not {VERSION}")).into());
    }
    let id_len = u16_at(6)? as usize;
    let count = u32_at(8)? as usize;
    if count > proto::domain::MAX_TRANSITIONS_PER_INSERT {
        return Err(InvalidField::new("transitions", format!("{count} transitions, at most {}", proto::domain::MAX_TRANSITIONS_PER_INSERT)).into());
    }
    let arena_len = u16_at(12)? as usize;
    let sequence = u64_at(16)?;
    let policy_version = u64_at(24)?;
    let incarnation = u64_at(32)?;
    let actor_id = std::str::from_utf8(take(HEADER, id_len)?).map_err(|_| InvalidField::new("actor_id", "not UTF-8"))?.to_string();
    proto::convert::validate_actor_id(&actor_id)?;
    let mut at = HEADER + padded(id_len);
    let arena_name = std::str::from_utf8(take(at, arena_len)?).map_err(|_| InvalidField::new("arena", "not UTF-8"))?;
    if !arena_name.is_empty() && !crate::arena::is_arena_of(arena_name, &actor_id) {
        return Err(
            InvalidField::new("arena", format!("{arena_name:?} is not an arena of writer {actor_id:?}: a batch may name only its own writer's arena")).into()
        );
    }
    at += padded(arena_len);
    let mut arena = None;
    let mut records: Vec<ShmTransition<F>> = Vec::with_capacity(count);
    for i in 0..count {
        let field = |e: InvalidField| e.within(&format!("transitions[{i}]"));
        let meta = take(at, META).map_err(field)?;
        let flags = meta[0];
        let mut floats = [0f32; STATE_DIM + ACTION_DIM + 1 + STATE_DIM];
        for (v, b) in floats.iter_mut().zip(meta[4..].chunks_exact(4)) {
            *v = f32::from_le_bytes(b.try_into().expect("4 bytes"));
        }
        let state: [f32; STATE_DIM] = floats[..STATE_DIM].try_into().expect("state");
        let action: [f32; ACTION_DIM] = floats[STATE_DIM..STATE_DIM + ACTION_DIM].try_into().expect("action");
        let reward = floats[STATE_DIM + ACTION_DIM];
        let next_state: [f32; STATE_DIM] = floats[STATE_DIM + ACTION_DIM + 1..].try_into().expect("next state");
        let (terminated, truncated, is_demo) = (flags & TERMINATED != 0, flags & TRUNCATED != 0, flags & IS_DEMO != 0);
        contracts::validate_fields(&state, &action, reward, &next_state, terminated, truncated).map_err(field)?;
        if flags & CHAINED != 0 && flags & DEPTH_IN_SLOT != 0 {
            return Err(field(InvalidField::new("flags", "s both chained and in a slot")).into());
        }
        at += META;
        let mut read_frame = |in_slot: bool, name: &str| -> Result<F, DecodeError> {
            let within = |e: InvalidField| field(e.within(name));
            if !in_slot {
                let bytes = take(at, DEPTH_FRAME_BYTES).map_err(within)?;
                at += DEPTH_FRAME_BYTES;
                return Ok(frame(FrameSource::Inline(bytes)));
            }
            let slot = u32_at(at).map_err(within)?;
            at += SLOT_REF;
            if arena.is_none() {
                if arena_name.is_empty() {
                    return Err(within(InvalidField::new("slot", "a frame in a slot, but the batch names no arena")).into());
                }
                arena = Some(arenas.get(arena_name)?);
            }
            let a = arena.as_ref().expect("opened above");
            if slot >= a.slots() {
                return Err(within(InvalidField::new("slot", format!("slot {slot}, the arena has {}", a.slots()))).into());
            }
            Ok(frame(FrameSource::Slot(a, slot)))
        };
        let next_depth = read_frame(flags & NEXT_IN_SLOT != 0, "next_depth")?;
        let depth = if flags & CHAINED != 0 {
            records
                .last()
                .map(|p| p.next_depth.clone())
                .ok_or_else(|| field(InvalidField::new("flags", "chained to a previous transition, but this is the first")))?
        } else {
            read_frame(flags & DEPTH_IN_SLOT != 0, "depth")?
        };
        records.push(ShmTransition { depth, state, action, reward, next_depth, next_state, terminated, truncated, is_demo });
    }
    if at != bytes.len() {
        return Err(InvalidField::new("batch", format!("{} trailing bytes", bytes.len() - at)).into());
    }
    Ok(DecodedBatch { writer: WriterKey { actor_id, incarnation }, sequence, policy_version, transitions: records })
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
                                log.record(&self.writer.actor_id, self.writer.incarnation, done.sequence, &done.digests);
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

#[cfg(test)]
mod tests {
    use contracts::Observation;

    use super::*;

    struct Fixture {
        dir: tempfile::TempDir,
        arena: Arc<ClientArena>,
    }

    fn fixture() -> Fixture {
        let dir = tempfile::tempdir().unwrap();
        let arena = ClientArena::create_in(dir.path(), "shm-actor", 16).unwrap();
        Fixture { dir, arena }
    }

    fn transitions() -> Vec<Transition> {
        let obs = |v: u8| Observation { depth: vec![v; DEPTH_FRAME_BYTES], state: [0.25; STATE_DIM] };
        let t = |k: u8| Transition {
            observation: obs(k),
            action: [0.5, -0.5, 0.0],
            reward: -0.1,
            next_observation: obs(k + 1),
            terminated: k == 2,
            truncated: false,
            is_demo: false,
        };
        vec![t(0), t(1), t(2)]
    }

    /// The batch's bytes with frames in slots of `arena` where it has any free, inline otherwise.
    fn encoded(arena: Option<&Arc<ClientArena>>) -> (Vec<u8>, Vec<ShmTransition>) {
        let t = shm_transitions(transitions(), || arena.and_then(|a| a.frame()).unwrap_or_else(FrameWriter::heap));
        (encode_batch(&WriterKey::new("shm-actor", 5), 42, 7, &t, arena), t)
    }

    /// Decodes with each frame copied out (and whether it was in a slot).
    fn decode_in(f: &Fixture, bytes: &[u8]) -> Result<DecodedBatch<(Vec<u8>, bool)>, InvalidField> {
        decode(bytes, &mut ServerArenas::new(f.dir.path(), 5), |source| match source {
            FrameSource::Inline(bytes) => (bytes.to_vec(), false),
            FrameSource::Slot(arena, slot) => (arena.frame(slot).to_vec(), true),
        })
        .map_err(|e| e.invalid().cloned().unwrap_or_else(|| panic!("not a refusal: {e}")))
    }

    fn as_transitions(batch: &DecodedBatch<(Vec<u8>, bool)>) -> Vec<Transition> {
        let obs = |frame: &(Vec<u8>, bool), state| Observation { depth: frame.0.clone(), state };
        batch
            .transitions
            .iter()
            .map(|t| Transition {
                observation: obs(&t.depth, t.state),
                action: t.action,
                reward: t.reward,
                next_observation: obs(&t.next_depth, t.next_state),
                terminated: t.terminated,
                truncated: t.truncated,
                is_demo: t.is_demo,
            })
            .collect()
    }

    #[test]
    fn a_batch_may_name_only_its_own_writers_arena() {
        let f = fixture();
        // Writer "intruder" names the arena of "shm-actor" (whose frames it could then make the
        // server store under its own name, and hold).
        let t = shm_transitions(transitions(), || f.arena.frame().unwrap_or_else(FrameWriter::heap));
        let bytes = encode_batch(&WriterKey::new("intruder", 5), 1, 0, &t, Some(&f.arena));
        let e = decode_in(&f, &bytes).unwrap_err();
        assert_eq!(e.field, "arena", "{e}");
        assert!(e.reason.contains("only its own writer's arena"), "{e}");
        // Nor an actor whose name is a prefix of the owner's.
        let other = ClientArena::create_in(f.dir.path(), "shm-actor.2", 4).unwrap();
        let t = shm_transitions(transitions(), || other.frame().unwrap_or_else(FrameWriter::heap));
        let bytes = encode_batch(&WriterKey::new("shm-actor", 5), 1, 0, &t, Some(&other));
        assert_eq!(decode_in(&f, &bytes).unwrap_err().field, "arena");
        // Its own arena is fine.
        let (bytes, _) = encoded(Some(&f.arena));
        decode_in(&f, &bytes).unwrap();
    }

    #[test]
    fn frames_in_slots_travel_by_number_and_chained_frames_once() {
        let f = fixture();
        let (buf, _sent) = encoded(Some(&f.arena));
        assert_eq!(buf.len(), HEADER + 16 + padded(f.arena.name().len()) + 3 * (META + SLOT_REF) + SLOT_REF, "4 frames, each an 8-byte slot number");
        let decoded = decode_in(&f, &buf).unwrap();
        assert_eq!((decoded.writer.actor_id.as_str(), decoded.writer.incarnation, decoded.sequence, decoded.policy_version), ("shm-actor", 5, 42, 7));
        assert_eq!(as_transitions(&decoded), transitions());
        assert!(decoded.transitions.iter().all(|t| t.depth.1 && t.next_depth.1), "every frame read from its slot");
    }

    #[test]
    fn frames_without_a_slot_travel_inline() {
        let f = fixture();
        let (buf, _) = encoded(None);
        assert_eq!(buf.len(), HEADER + 16 + 3 * (META + DEPTH_FRAME_BYTES) + DEPTH_FRAME_BYTES);
        let decoded = decode_in(&f, &buf).unwrap();
        assert_eq!(as_transitions(&decoded), transitions());
        assert!(decoded.transitions.iter().all(|t| !t.next_depth.1));
    }

    #[test]
    fn malformed_batches_name_the_field() {
        let f = fixture();
        let (buf, _held) = encoded(None);
        let decode = |bytes: &[u8]| decode_in(&f, bytes);
        assert_eq!(decode(&buf[..buf.len() - 1]).unwrap_err().field, "transitions[2].next_depth.batch");
        let mut bad = buf.clone();
        bad[0] = b'X';
        assert_eq!(decode(&bad).unwrap_err().field, "batch");
        let mut nan = buf.clone();
        let action_at = HEADER + 16 + 4 + 4 * STATE_DIM;
        nan[action_at..action_at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(decode(&nan).unwrap_err().field.starts_with("transitions[0].action"));

        let (slots, _held) = encoded(Some(&f.arena));
        let first_frame = HEADER + 16 + padded(f.arena.name().len()) + META;
        let mut out_of_range = slots.clone();
        out_of_range[first_frame..first_frame + 4].copy_from_slice(&16u32.to_le_bytes());
        let e = decode(&out_of_range).unwrap_err();
        assert_eq!(e.field, "transitions[0].next_depth.slot");
        assert!(e.reason.contains("slot 16, the arena has 16"), "{e}");
        let mut foreign = slots.clone();
        let name_at = HEADER + 16;
        foreign[name_at..name_at + 5].copy_from_slice(b"../..");
        assert_eq!(decode(&foreign).unwrap_err().field, "arena");
        let mut gone = slots.clone();
        let last = name_at + f.arena.name().len() - 1;
        gone[last] = if gone[last] == b'9' { b'8' } else { b'9' };
        let e = decode(&gone).unwrap_err();
        assert_eq!(e.field, "arena");
        assert!(e.reason.contains("opening"), "{e}");
        let mut both = slots.clone();
        let second_flags = first_frame + SLOT_REF + SLOT_REF;
        both[second_flags] |= DEPTH_IN_SLOT;
        assert_eq!(decode(&both).unwrap_err().field, "transitions[1].flags");
    }
}
