//! Same-host intake over iceoryx2 shared memory, into the same [`Replay`] as gRPC.
//!
//! One iceoryx2 request-response service, [`SERVICE_NAME`] (or a name given per cluster): actors
//! are clients, the replay server is the server. An actor loans a slice in shared memory and writes
//! its batch there in the fixed little-endian layout below (no protobuf, no socket, no kernel
//! copy); the server reads it in place, validates and stores it, and answers with a [`ShmAck`].
//! Per-actor sequence numbers and the replay's dedupe work exactly as over gRPC: a batch resent
//! after a restart is acknowledged as a duplicate, never stored twice.
//!
//! Lossless: requests never overwrite (`enable_safe_overflow_for_requests(false)`), a full
//! server queue makes the client retry until delivered, and the client keeps every unacknowledged
//! batch and resends them in order when its pending responses lose their server (a restarted
//! replay server).
//!
//! ```text
//! batch   := magic "TDSH" · version u16 (1) · id_len u16 · count u32 · reserved u32 ·
//!            sequence u64 · policy_version u64 · actor_id (id_len bytes, padded to 8) · record*count
//! record  := flags u8 (1 terminated, 2 truncated, 4 is_demo, 8 s's frame is the previous s' one) · pad 3 ·
//!            state f32×6 · action f32×3 · reward f32 · next_state f32×6 ·
//!            next_depth u8×8000 · [depth u8×8000 unless flag 8]
//! ```

use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result, bail};
use iceoryx2::port::backpressure_strategy::BackpressureStrategy;
use iceoryx2::prelude::*;
use proto::domain::{InsertAck, InsertBatch};
use sim::{ACTION_DIM, DEPTH_FRAME_BYTES, InvalidField, STATE_DIM, Transition};
use tracing::{info, warn};

use crate::buffer::{FrameMaker, Stored};
use crate::core::{Replay, ReplayError};

/// Default iceoryx2 service name of the intake.
pub const SERVICE_NAME: &str = "td3fd/replay/intake";
const MAGIC: &[u8; 4] = b"TDSH";
const VERSION: u16 = 1;
const HEADER: usize = 4 + 2 + 2 + 4 + 4 + 8 + 8;
const META: usize = 4 + 4 * (STATE_DIM + ACTION_DIM + 1 + STATE_DIM);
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
    /// 0 = stored; 1 = refused as malformed (do not resend); 2 = not stored now (retry).
    pub error: u32,
    /// Reserved.
    pub reserved: u32,
}

fn padded(n: usize) -> usize {
    n.div_ceil(8) * 8
}

/// Which records of `batch` ride on the previous record's s' frame (their s frame has the same
/// bytes), decided once for both [`encoded_len`] and [`encode`].
pub fn chained_frames(batch: &InsertBatch) -> Vec<bool> {
    let mut previous: Option<&[u8]> = None;
    batch
        .transitions
        .iter()
        .map(|t| {
            let chained = previous == Some(t.observation.depth.as_slice());
            previous = Some(&t.next_observation.depth);
            chained
        })
        .collect()
}

/// Bytes [`encode`] writes for `batch` with `chained` from [`chained_frames`].
pub fn encoded_len(batch: &InsertBatch, chained: &[bool]) -> usize {
    let frames = batch.transitions.len() + chained.iter().filter(|c| !**c).count();
    HEADER + padded(batch.actor_id.len()) + batch.transitions.len() * META + frames * DEPTH_FRAME_BYTES
}

/// Writes `batch` into `out` (exactly [`encoded_len`] bytes), straight into the loaned
/// shared-memory slice.
pub fn encode(batch: &InsertBatch, chained: &[bool], out: &mut [u8]) {
    let mut w = Cursor { buf: out, at: 0 };
    w.put(MAGIC);
    w.put(&VERSION.to_le_bytes());
    w.put(&(batch.actor_id.len() as u16).to_le_bytes());
    w.put(&(batch.transitions.len() as u32).to_le_bytes());
    w.put(&0u32.to_le_bytes());
    w.put(&batch.sequence.to_le_bytes());
    w.put(&batch.policy_version.to_le_bytes());
    w.put(batch.actor_id.as_bytes());
    w.pad_to(8);
    for (t, &chained) in batch.transitions.iter().zip(chained) {
        let flags = u8::from(t.terminated) | u8::from(t.truncated) << 1 | u8::from(t.is_demo) << 2 | u8::from(chained) << 3;
        w.put(&[flags, 0, 0, 0]);
        for v in t.observation.state.iter().chain(&t.action).chain(std::iter::once(&t.reward)).chain(&t.next_observation.state) {
            w.put(&v.to_le_bytes());
        }
        w.put(&t.next_observation.depth);
        if !chained {
            w.put(&t.observation.depth);
        }
    }
    debug_assert_eq!(w.at, w.buf.len());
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
}

/// One batch read out of shared memory: its frames already copied into the replay's frame
/// store (each frame once: a chained s shares the previous s'), validated, ready to be stored.
#[derive(Debug)]
pub struct ShmBatch {
    /// Writer identity.
    pub actor_id: String,
    /// Per-actor batch sequence.
    pub sequence: u64,
    /// Policy version the batch was collected with.
    pub policy_version: u64,
    records: Vec<Stored>,
}

/// Reads and validates a batch in the layout above, copying each distinct frame once, straight
/// from `bytes` into frames made by `frames`. The error names the first bad field.
pub fn decode(bytes: &[u8], frames: &FrameMaker) -> Result<ShmBatch, InvalidField> {
    let take = |at: usize, n: usize| bytes.get(at..at + n).ok_or_else(|| InvalidField::new("batch", format!("truncated at byte {at} of {}", bytes.len())));
    if take(0, 4)? != MAGIC {
        return Err(InvalidField::new("batch", "not a td3fd shared-memory batch (bad magic)"));
    }
    let u16_at = |at| take(at, 2).map(|b| u16::from_le_bytes([b[0], b[1]]));
    let u32_at = |at| take(at, 4).map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")));
    let u64_at = |at| take(at, 8).map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")));
    let version = u16_at(4)?;
    if version != VERSION {
        return Err(InvalidField::new("version", format!("layout version {version} is not {VERSION}")));
    }
    let id_len = u16_at(6)? as usize;
    let count = u32_at(8)? as usize;
    if count > proto::domain::MAX_TRANSITIONS_PER_INSERT {
        return Err(InvalidField::new("transitions", format!("{count} transitions, at most {}", proto::domain::MAX_TRANSITIONS_PER_INSERT)));
    }
    let sequence = u64_at(16)?;
    let policy_version = u64_at(24)?;
    let actor_id = std::str::from_utf8(take(HEADER, id_len)?).map_err(|_| InvalidField::new("actor_id", "not UTF-8"))?.to_string();
    proto::convert::validate_actor_id(&actor_id)?;
    let mut at = HEADER + padded(id_len);
    let mut records: Vec<Stored> = Vec::with_capacity(count);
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
        let (terminated, truncated, is_demo) = (flags & 1 != 0, flags & 2 != 0, flags & 4 != 0);
        sim::validate_fields(&state, &action, reward, &next_state, terminated, truncated).map_err(field)?;
        at += META;
        let next_bytes = take(at, DEPTH_FRAME_BYTES).map_err(field)?;
        at += DEPTH_FRAME_BYTES;
        let depth = if flags & 8 != 0 {
            records.last().map(|p| p.next_depth.clone()).ok_or_else(|| field(InvalidField::new("flags", "chained to a previous transition, but this is the first")))?
        } else {
            let d = frames.frame(take(at, DEPTH_FRAME_BYTES).map_err(field)?);
            at += DEPTH_FRAME_BYTES;
            d
        };
        records.push(Stored { depth, state, action, reward, next_depth: frames.frame(next_bytes), next_state, terminated, truncated, is_demo });
    }
    if at != bytes.len() {
        return Err(InvalidField::new("batch", format!("{} trailing bytes", bytes.len() - at)));
    }
    Ok(ShmBatch { actor_id, sequence, policy_version, records })
}

type IntakeService = iceoryx2::service::port_factory::request_response::PortFactory<ipc::Service, [u8], (), ShmAck, ()>;

fn open_service(node: &Node<ipc::Service>, name: &str) -> Result<IntakeService> {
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

/// Serves the iceoryx2 intake on the calling thread until `stop` is set. Idle, it sleeps between
/// polls (50 µs doubling to 2 ms), so an idle intake costs next to nothing and a busy one
/// answers within microseconds.
pub fn serve(replay: Arc<Replay>, name: &str, runtime: tokio::runtime::Handle, stop: Arc<std::sync::atomic::AtomicBool>) -> Result<()> {
    let node = NodeBuilder::new().create::<ipc::Service>().map_err(|e| anyhow::anyhow!("creating iceoryx2 node: {e:?}"))?;
    let service = open_service(&node, name)?;
    let server = service.server_builder().backpressure_strategy(BackpressureStrategy::RetryUntilDelivered).create().map_err(|e| anyhow::anyhow!("creating iceoryx2 server on {name:?}: {e:?}"))?;
    info!(service = name, "iceoryx2 intake listening");
    let frames = replay.frame_maker();
    let mut idle = Duration::from_micros(50);
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        let request = match server.receive() {
            Ok(Some(r)) => r,
            Ok(None) => {
                std::thread::sleep(idle);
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
        let ack = match decode(request.payload(), &frames) {
            Err(field) => {
                replay.record_reject(&field.field);
                warn!(%field, "iceoryx2 batch refused");
                ShmAck { error: 1, ..Default::default() }
            }
            Ok(batch) => match runtime.block_on(replay.insert_prepared(&batch.actor_id, batch.sequence, batch.records, None)) {
                Ok(InsertAck { acked_sequence, stored, duplicate }) => ShmAck { acked_sequence, stored, duplicate: u32::from(duplicate), ..Default::default() },
                Err(ReplayError::Invalid(field)) => {
                    warn!(%field, "iceoryx2 batch refused");
                    ShmAck { error: 1, ..Default::default() }
                }
                Err(e) => {
                    warn!(error = %e, "iceoryx2 batch not stored; the actor retries");
                    ShmAck { error: 2, ..Default::default() }
                }
            },
        };
        match request.loan_uninit() {
            Ok(response) => {
                if let Err(e) = response.write_payload(ack).send() {
                    warn!(error = ?e, "iceoryx2 ack not sent");
                }
            }
            Err(e) => warn!(error = ?e, "iceoryx2 ack not loaned"),
        }
    }
    info!("iceoryx2 intake stopped");
    Ok(())
}

struct InFlight {
    batch: InsertBatch,
    pending: Option<iceoryx2::pending_response::PendingResponse<ipc::Service, [u8], (), ShmAck, ()>>,
}

/// The actors' side of the iceoryx2 intake: the same contract as the gRPC
/// [`ReplayWriter`](crate::client::ReplayWriter) (sequence numbers, acks, resend, flush).
pub struct ShmWriter {
    node: Node<ipc::Service>,
    name: String,
    client: Option<iceoryx2::port::client::Client<ipc::Service, [u8], (), ShmAck, ()>>,
    service: Option<IntakeService>,
    actor_id: String,
    next_sequence: u64,
    in_flight: std::collections::VecDeque<InFlight>,
    acked_transitions: u64,
}

impl std::fmt::Debug for ShmWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ShmWriter").field("actor_id", &self.actor_id).field("service", &self.name).field("unacked", &self.in_flight.len()).finish()
    }
}

impl ShmWriter {
    /// A writer for `actor_id` to the intake service `name` on this host.
    pub fn new(name: &str, actor_id: &str) -> Result<ShmWriter> {
        proto::convert::validate_actor_id(actor_id)?;
        let node = NodeBuilder::new().create::<ipc::Service>().map_err(|e| anyhow::anyhow!("creating iceoryx2 node: {e:?}"))?;
        let start = SystemTime::now().duration_since(UNIX_EPOCH).map_or(1, |d| d.as_micros() as u64);
        Ok(ShmWriter { node, name: name.to_string(), client: None, service: None, actor_id: actor_id.to_string(), next_sequence: start, in_flight: Default::default(), acked_transitions: 0 })
    }

    /// Transitions the server has acknowledged.
    pub fn acked_transitions(&self) -> u64 {
        self.acked_transitions
    }

    /// Batches waiting for an ack.
    pub fn unacked(&self) -> usize {
        self.in_flight.len()
    }

    /// Queues a batch, sends it, and waits for acks only while [`MAX_IN_FLIGHT`] are out.
    pub async fn send(&mut self, transitions: Vec<Transition>, policy_version: u64) {
        if transitions.is_empty() {
            return;
        }
        let batch = InsertBatch { actor_id: self.actor_id.clone(), sequence: self.next_sequence, policy_version, transitions };
        self.next_sequence += 1;
        self.in_flight.push_back(InFlight { batch, pending: None });
        self.pump(MAX_IN_FLIGHT - 1).await;
    }

    /// Waits until every queued batch is acknowledged.
    pub async fn flush(&mut self) {
        self.pump(0).await;
    }

    fn connect(&mut self) -> Result<()> {
        if self.client.is_none() {
            let service = open_service(&self.node, &self.name)?;
            let client = service
                .client_builder()
                .initial_max_slice_len(HEADER + 64 + 64 * (META + 2 * DEPTH_FRAME_BYTES))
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
        let batch = &self.in_flight[index].batch;
        let chained = chained_frames(batch);
        let len = encoded_len(batch, &chained);
        let mut request = client.loan_slice(len).map_err(|e| anyhow::anyhow!("loaning {len} bytes: {e:?}"))?;
        encode(batch, &chained, request.payload_mut());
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
                        warn!(actor = %self.actor_id, error = %e, unacked = self.in_flight.len(), "iceoryx2 intake unavailable; retrying");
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
            match pending.receive().map_err(|e| anyhow::anyhow!("receiving an ack: {e:?}"))? {
                Some(response) => {
                    let ack = *response.payload();
                    drop(response);
                    let done = self.in_flight.pop_front().expect("front exists");
                    match ack.error {
                        0 => self.acked_transitions += done.batch.transitions.len() as u64,
                        1 => tracing::error!(actor = %self.actor_id, sequence = done.batch.sequence, "replay server refused a batch; dropped it"),
                        _ => {
                            // Not stored (e.g. the server is shutting down): resend it first.
                            self.in_flight.push_front(InFlight { batch: done.batch, pending: None });
                            bail!("the replay server did not store a batch");
                        }
                    }
                }
                None if !pending.is_connected() => bail!("the replay server went away"),
                None => break,
            }
        }
        Ok(self.in_flight.len() <= keep)
    }
}

#[cfg(test)]
mod tests {
    use sim::Observation;

    use super::*;

    fn frames() -> FrameMaker {
        crate::buffer::ReplayBuffer::new(8, false).frame_maker()
    }

    fn batch() -> InsertBatch {
        let obs = |v: u8| Observation { depth: vec![v; DEPTH_FRAME_BYTES], state: [0.25; STATE_DIM] };
        let t = |k: u8| Transition { observation: obs(k), action: [0.5, -0.5, 0.0], reward: -0.1, next_observation: obs(k + 1), terminated: k == 2, truncated: false, is_demo: false };
        InsertBatch { actor_id: "shm-actor".into(), sequence: 42, policy_version: 7, transitions: vec![t(0), t(1), t(2)] }
    }

    #[test]
    fn layout_round_trip_chains_frames() {
        let b = batch();
        let chained = chained_frames(&b);
        assert_eq!(chained, [false, true, true], "s of steps 2 and 3 ride on the previous s'");
        let len = encoded_len(&b, &chained);
        assert_eq!(len, HEADER + 16 + 3 * (META + DEPTH_FRAME_BYTES) + DEPTH_FRAME_BYTES);
        let mut buf = vec![0u8; len];
        encode(&b, &chained, &mut buf);
        let decoded = decode(&buf, &frames()).unwrap();
        assert_eq!((decoded.actor_id.as_str(), decoded.sequence, decoded.policy_version), ("shm-actor", 42, 7));
        let transitions: Vec<Transition> = decoded.records.iter().map(Stored::to_transition).collect();
        assert_eq!(transitions, b.transitions);
        assert!(Arc::ptr_eq(&decoded.records[1].depth, &decoded.records[0].next_depth), "a chained s is the previous s' frame, not a copy");
    }

    #[test]
    fn malformed_batches_name_the_field() {
        let b = batch();
        let chained = chained_frames(&b);
        let mut buf = vec![0u8; encoded_len(&b, &chained)];
        encode(&b, &chained, &mut buf);
        let decode = |bytes: &[u8]| decode(bytes, &frames());
        assert_eq!(decode(&buf[..buf.len() - 1]).unwrap_err().field, "transitions[2].batch");
        let mut bad = buf.clone();
        bad[0] = b'X';
        assert_eq!(decode(&bad).unwrap_err().field, "batch");
        let mut nan = buf.clone();
        let action_at = HEADER + 16 + 4 + 4 * STATE_DIM;
        nan[action_at..action_at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(decode(&nan).unwrap_err().field.starts_with("transitions[0].action"));
    }
}
