//! The writer side, for actors: batches with sequence numbers, kept until acknowledged, resent
//! after a reconnect.
//!
//! - **Incarnations and sequence numbers**: each writer draws a random non-zero 64-bit
//!   incarnation when it is made ([`new_incarnation`]) and numbers its batches 1, 2, 3, … within
//!   it; the server dedupes per (actor id, incarnation), so two writers under one identity, or a
//!   restarted actor, never shadow each other, whatever the clocks say.
//! - **Nothing acknowledged is lost, nothing is stored twice**: a batch stays in `unacked` until
//!   an ack covers it; after any error the writer reconnects with exponential backoff and resends
//!   every unacknowledged batch in order — the server acks the ones it already has as duplicates.
//!   A batch refused as out of sequence (a server that forgot this incarnation) makes the writer
//!   start a new incarnation and renumber what is unacknowledged from 1. A batch refused as
//!   malformed cannot succeed on a resend: it is dropped and logged as an error.
//! - [`ReplayWriter::flush`] waits until everything sent is acknowledged (used on SIGTERM).
//! - An [`AckLog`] (the actor's `--acked-log`) records every acknowledged batch with the
//!   [digest](sim::transition_digest) of each of its transitions, for audits: what a writer saw
//!   acknowledged can be checked against what the replay server holds.
//!
//! [`Writer`] is what actors hold: this gRPC writer or the iceoryx2
//! [`ShmWriter`](crate::shm::ShmWriter), with one contract. An actor keeps each environment's steps in
//! [`PendingSteps`] ([`Writer::begin`] at an episode's first observation, [`Writer::record`] per
//! step), in the form its transport sends (over iceoryx2: each frame written once into the
//! writer's shared-memory arena, s the previous s' frame itself), and sends them with
//! [`Writer::send_pending`].

use std::collections::VecDeque;
use std::time::Duration;

use proto::domain::InsertBatch;
use proto::v1;
use sim::{Action, Observation, Transition};
use tokio::sync::mpsc;
use tonic::Streaming;
use tracing::{error, info, warn};

use crate::arena::ShmFrame;
use crate::shm::ShmTransition;

/// A batch sent or to be sent, kept in its wire form (its frames moved in once) until an ack
/// covers it; a resend clones the message, which shares the frames.
struct Pending {
    sequence: u64,
    transitions: u64,
    request: v1::InsertRequest,
    /// Digests of the transitions, kept only while an [`AckLog`] is on.
    digests: Vec<u64>,
}

/// An append-only record of what the replay server acknowledged to one writer: one JSON line per
/// acknowledged batch, `{"actor_id", "incarnation" (16 hex digits), "sequence", "digests"}`, the
/// digests ([`sim::transition_digest`], 16 hex digits each) in the batch's order. Each line is
/// written and flushed when its ack arrives, so the log never lists a batch before its ack. A
/// batch acked as a duplicate (stored before, its first ack lost with a connection) is listed
/// once, like any other.
#[derive(Debug)]
pub struct AckLog {
    path: std::path::PathBuf,
    file: std::io::BufWriter<std::fs::File>,
    failed: bool,
}

impl AckLog {
    /// Opens `path` for appending (created if missing).
    pub fn open(path: &std::path::Path) -> anyhow::Result<AckLog> {
        use anyhow::Context;
        let file = std::fs::OpenOptions::new().create(true).append(true).open(path).with_context(|| format!("opening the acked log {}", path.display()))?;
        Ok(AckLog { path: path.to_owned(), file: std::io::BufWriter::new(file), failed: false })
    }

    /// Records one acknowledged batch. A write error is logged once; the writer goes on.
    pub(crate) fn record(&mut self, actor_id: &str, incarnation: u64, sequence: u64, digests: &[u64]) {
        use std::io::Write;
        let line = serde_json::json!({
            "actor_id": actor_id,
            "incarnation": format!("{incarnation:016x}"),
            "sequence": sequence,
            "digests": digests.iter().map(|d| format!("{d:016x}")).collect::<Vec<_>>(),
        });
        let written = writeln!(self.file, "{line}").and_then(|()| self.file.flush());
        if let Err(e) = written
            && !std::mem::replace(&mut self.failed, true)
        {
            error!(path = %self.path.display(), error = %e, "cannot write the acked log; acks go unrecorded from here");
        }
    }
}

/// An open insert stream.
struct Link {
    requests: mpsc::Sender<v1::InsertRequest>,
    acks: Streaming<v1::InsertAck>,
    /// Index into `unacked` of the first batch not yet sent on this link.
    sent: usize,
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

/// Writes transitions to a replay server over gRPC, with acks, retries and dedupe.
pub struct ReplayWriter {
    url: String,
    token: Option<String>,
    actor_id: String,
    incarnation: u64,
    next_sequence: u64,
    unacked: VecDeque<Pending>,
    link: Option<Link>,
    acked_transitions: u64,
    max_in_flight: usize,
    ack_log: Option<AckLog>,
}

impl std::fmt::Debug for ReplayWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ReplayWriter").field("actor_id", &self.actor_id).field("unacked", &self.unacked.len()).finish()
    }
}

impl ReplayWriter {
    /// A writer for `actor_id` to the server at `url` (e.g. `http://127.0.0.1:50051`). It
    /// connects lazily, on the first send.
    pub fn new(url: &str, token: Option<String>, actor_id: &str) -> anyhow::Result<Self> {
        proto::convert::validate_actor_id(actor_id)?;
        proto::serve::endpoint(url)?; // a malformed URL is refused here, not at first send
        Ok(ReplayWriter {
            url: url.to_owned(),
            token,
            actor_id: actor_id.to_owned(),
            incarnation: new_incarnation(),
            next_sequence: 1,
            unacked: VecDeque::new(),
            link: None,
            acked_transitions: 0,
            max_in_flight: 8,
            ack_log: None,
        })
    }

    /// Records every acknowledged batch in `log` from now on.
    pub fn set_ack_log(&mut self, log: AckLog) {
        self.ack_log = Some(log);
    }

    /// Transitions the server has acknowledged (stored now or before).
    pub fn acked_transitions(&self) -> u64 {
        self.acked_transitions
    }

    /// Batches waiting for an ack.
    pub fn unacked(&self) -> usize {
        self.unacked.len()
    }

    /// The incarnation this writer numbers its batches in now.
    pub fn incarnation(&self) -> u64 {
        self.incarnation
    }

    /// Queues a batch and sends what the in-flight window allows; waits for acks only when the
    /// window is full. Never drops a batch: errors are retried with backoff.
    pub async fn send(&mut self, transitions: Vec<Transition>, policy_version: u64) {
        if transitions.is_empty() {
            return;
        }
        let sequence = self.next_sequence;
        self.next_sequence += 1;
        let count = transitions.len() as u64;
        let digests = if self.ack_log.is_some() { transitions.iter().map(Transition::digest).collect() } else { Vec::new() };
        let request =
            v1::InsertRequest::from(InsertBatch { actor_id: self.actor_id.clone(), incarnation: self.incarnation, sequence, policy_version, transitions });
        self.unacked.push_back(Pending { sequence, transitions: count, request, digests });
        self.pump(self.max_in_flight).await;
    }

    /// Waits until every queued batch is acknowledged.
    pub async fn flush(&mut self) {
        self.pump(0).await;
    }

    /// Sends unsent batches and reads acks until at most `in_flight` remain unacknowledged.
    async fn pump(&mut self, in_flight: usize) {
        let mut backoff = Duration::from_millis(100);
        loop {
            match self.try_pump(in_flight).await {
                Ok(()) => return,
                Err(e) => {
                    warn!(actor = %self.actor_id, error = %e, unacked = self.unacked.len(), retry_in_ms = backoff.as_millis() as u64, "replay link failed; reconnecting");
                    self.link = None;
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(Duration::from_secs(5));
                }
            }
        }
    }

    async fn try_pump(&mut self, in_flight: usize) -> anyhow::Result<()> {
        if self.link.is_none() {
            let mut client = proto::clients::replay(&self.url, self.token.as_deref()).await?;
            let (tx, rx) = mpsc::channel(64);
            let acks = client.insert(tokio_stream::wrappers::ReceiverStream::new(rx)).await?.into_inner();
            info!(actor = %self.actor_id, resending = self.unacked.len(), "connected to the replay server");
            self.link = Some(Link { requests: tx, acks, sent: 0 });
        }
        let link = self.link.as_mut().expect("connected above");
        while link.sent < self.unacked.len() {
            let request = self.unacked[link.sent].request.clone();
            link.requests.send(request).await.map_err(|_| anyhow::anyhow!("insert stream closed"))?;
            link.sent += 1;
        }
        while self.unacked.len() > in_flight {
            let ack = match link.acks.message().await {
                Ok(Some(ack)) => ack,
                Ok(None) => anyhow::bail!("insert stream ended"),
                Err(status) if status.code() == tonic::Code::InvalidArgument => {
                    // The oldest unacknowledged batch is the one refused; resending it cannot help.
                    let dropped = self.unacked.pop_front();
                    error!(actor = %self.actor_id, %status, sequence = dropped.map(|b| b.sequence), "replay server refused a batch as malformed; dropped it");
                    anyhow::bail!("batch refused: {status}");
                }
                Err(status) if status.code() == tonic::Code::FailedPrecondition => {
                    self.reincarnate();
                    warn!(actor = %self.actor_id, %status, incarnation = format!("{:016x}", self.incarnation), unacked = self.unacked.len(), "replay server refused a batch as out of sequence; resending under a new incarnation");
                    anyhow::bail!("out of sequence: {status}");
                }
                Err(status) => return Err(status.into()),
            };
            while self.unacked.front().is_some_and(|b| b.sequence <= ack.acked_sequence) {
                let done = self.unacked.pop_front().expect("front exists");
                self.acked_transitions += done.transitions;
                link.sent -= 1;
                if let Some(log) = &mut self.ack_log {
                    log.record(&self.actor_id, self.incarnation, done.sequence, &done.digests);
                }
            }
        }
        Ok(())
    }
}

impl ReplayWriter {
    /// A new incarnation, every unacknowledged batch renumbered from 1 (sent again on the next link).
    fn reincarnate(&mut self) {
        self.incarnation = new_incarnation();
        for (k, p) in self.unacked.iter_mut().enumerate() {
            p.sequence = k as u64 + 1;
            p.request.sequence = p.sequence;
            p.request.incarnation = self.incarnation;
        }
        self.next_sequence = self.unacked.len() as u64 + 1;
    }
}

/// An actor's writer over either transport.
#[derive(Debug)]
pub enum Writer {
    /// gRPC (any host).
    Grpc(ReplayWriter),
    /// iceoryx2 shared memory (same host as the replay server).
    Iceoryx2(crate::shm::ShmWriter),
}

/// Steps of one environment not sent yet, in the form its writer sends, and the observation the
/// environment is at. gRPC: ordinary transitions. iceoryx2: transitions whose frames are already
/// in the writer's arena, each s the very frame of the step before's s'. An episode is begun at
/// its first observation ([`Writer::begin`]), then each step recorded ([`Writer::record`]).
#[derive(Debug, Default)]
pub struct PendingSteps {
    transitions: Vec<Transition>,
    in_place: Vec<ShmTransition>,
    /// The observation the environment is at (s of the next step), and over iceoryx2 its frame.
    current: Option<(Observation, Option<ShmFrame>)>,
}

impl PendingSteps {
    /// Steps recorded and not sent.
    pub fn len(&self) -> usize {
        self.transitions.len() + self.in_place.len()
    }

    /// True when nothing waits to be sent.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The observation the environment is at: the episode's first, or the last step's s'. None
    /// before [`Writer::begin`] and after an episode's last step.
    pub fn observation(&self) -> Option<&Observation> {
        self.current.as_ref().map(|(o, _)| o)
    }
}

impl Writer {
    /// `observation`'s frame in the arena (iceoryx2: copied once), or None (gRPC).
    fn frame_of(&self, observation: &Observation) -> Option<ShmFrame> {
        match self {
            Writer::Grpc(_) => None,
            Writer::Iceoryx2(w) => {
                let mut frame = w.frame();
                frame.copy_from(&observation.depth);
                Some(frame.freeze())
            }
        }
    }

    /// Begins an episode in `pending` at its first `observation`.
    pub fn begin(&self, pending: &mut PendingSteps, observation: Observation) {
        let frame = self.frame_of(&observation);
        pending.current = Some((observation, frame));
    }

    /// Records one step of `pending`'s episode, from the observation it is at to `next`, which it
    /// is at afterwards. gRPC: s' is copied once (a transition owns both observations). iceoryx2:
    /// `next`'s frame is copied once, into the arena, and s is the previous s' frame itself. A
    /// step that ends the episode ends `pending`'s: [`begin`](Self::begin) the next one.
    ///
    /// # Panics
    /// If no episode was begun.
    pub fn record(&self, pending: &mut PendingSteps, action: Action, reward: f32, next: Observation, terminated: bool, truncated: bool) {
        let (observation, frame) = pending.current.take().expect("Writer::record before Writer::begin (or after the episode's last step)");
        let next_frame = self.frame_of(&next);
        match (frame, &next_frame) {
            (Some(depth), Some(next_depth)) => pending.in_place.push(ShmTransition {
                depth,
                state: observation.state,
                action,
                reward,
                next_depth: next_depth.clone(),
                next_state: next.state,
                terminated,
                truncated,
                is_demo: false,
            }),
            _ => pending.transitions.push(Transition { observation, action, reward, next_observation: next.clone(), terminated, truncated, is_demo: false }),
        }
        if !(terminated || truncated) {
            pending.current = Some((next, next_frame));
        }
    }

    /// Sends the steps `pending` holds as one batch (see [`send`](Self::send)); the episode goes on
    /// from where it was.
    pub async fn send_pending(&mut self, pending: &mut PendingSteps, policy_version: u64) {
        let transitions = std::mem::take(&mut pending.transitions);
        let in_place = std::mem::take(&mut pending.in_place);
        match self {
            Writer::Grpc(w) => w.send(transitions, policy_version).await,
            Writer::Iceoryx2(w) => {
                w.send(transitions, policy_version).await;
                w.send_frames(in_place, policy_version).await;
            }
        }
    }

    /// Queues and sends a batch; waits for acks only when the in-flight window is full.
    pub async fn send(&mut self, transitions: Vec<Transition>, policy_version: u64) {
        match self {
            Writer::Grpc(w) => w.send(transitions, policy_version).await,
            Writer::Iceoryx2(w) => w.send(transitions, policy_version).await,
        }
    }

    /// Waits until every queued batch is acknowledged.
    pub async fn flush(&mut self) {
        match self {
            Writer::Grpc(w) => w.flush().await,
            Writer::Iceoryx2(w) => w.flush().await,
        }
    }

    /// Transitions the server has acknowledged.
    pub fn acked_transitions(&self) -> u64 {
        match self {
            Writer::Grpc(w) => w.acked_transitions(),
            Writer::Iceoryx2(w) => w.acked_transitions(),
        }
    }

    /// Batches waiting for an ack.
    pub fn unacked(&self) -> usize {
        match self {
            Writer::Grpc(w) => w.unacked(),
            Writer::Iceoryx2(w) => w.unacked(),
        }
    }

    /// Records every acknowledged batch in `log` from now on.
    pub fn set_ack_log(&mut self, log: AckLog) {
        match self {
            Writer::Grpc(w) => w.set_ack_log(log),
            Writer::Iceoryx2(w) => w.set_ack_log(log),
        }
    }
}
