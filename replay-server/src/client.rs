//! The writer side, for actors: batches with sequence numbers, kept until acknowledged, resent
//! after a reconnect.
//!
//! - **Sequence numbers** start at the writer's creation time in microseconds, so a restarted
//!   actor with the same identity never collides with what it stored before (the server dedupes
//!   per identity on "sequence ≤ highest stored").
//! - **Nothing acknowledged is lost, nothing is stored twice**: a batch stays in `unacked` until
//!   an ack covers it; after any error the writer reconnects with exponential backoff and resends
//!   every unacknowledged batch in order — the server acks the ones it already has as duplicates.
//! - [`ReplayWriter::flush`] waits until everything sent is acknowledged (used on SIGTERM).
//!
//! [`Writer`] is what actors hold: this gRPC writer or the iceoryx2
//! [`ShmWriter`](crate::shm::ShmWriter), with one contract. An actor records each step into
//! [`PendingSteps`] with [`Writer::record`], which keeps it in the form its transport sends (over
//! iceoryx2: each frame written once into the writer's shared-memory arena, s the previous s'
//! frame), and sends them with [`Writer::send_pending`].

use std::collections::VecDeque;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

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
}

/// An open insert stream.
struct Link {
    requests: mpsc::Sender<v1::InsertRequest>,
    acks: Streaming<v1::InsertAck>,
    /// Index into `unacked` of the first batch not yet sent on this link.
    sent: usize,
}

/// Writes transitions to a replay server over gRPC, with acks, retries and dedupe.
pub struct ReplayWriter {
    url: String,
    token: Option<String>,
    actor_id: String,
    next_sequence: u64,
    unacked: VecDeque<Pending>,
    link: Option<Link>,
    acked_transitions: u64,
    max_in_flight: usize,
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
        let start = SystemTime::now().duration_since(UNIX_EPOCH).map_or(1, |d| d.as_micros() as u64);
        Ok(ReplayWriter {
            url: url.to_owned(),
            token,
            actor_id: actor_id.to_owned(),
            next_sequence: start,
            unacked: VecDeque::new(),
            link: None,
            acked_transitions: 0,
            max_in_flight: 8,
        })
    }

    /// Transitions the server has acknowledged (stored now or before).
    pub fn acked_transitions(&self) -> u64 {
        self.acked_transitions
    }

    /// Batches waiting for an ack.
    pub fn unacked(&self) -> usize {
        self.unacked.len()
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
        let request = v1::InsertRequest::from(InsertBatch { actor_id: self.actor_id.clone(), sequence, policy_version, transitions });
        self.unacked.push_back(Pending { sequence, transitions: count, request });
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
                    error!(actor = %self.actor_id, %status, sequence = dropped.map(|b| b.sequence), "replay server refused a batch; dropped it");
                    anyhow::bail!("batch refused: {status}");
                }
                Err(status) => return Err(status.into()),
            };
            while self.unacked.front().is_some_and(|b| b.sequence <= ack.acked_sequence) {
                let done = self.unacked.pop_front().expect("front exists");
                self.acked_transitions += done.transitions;
                link.sent -= 1;
            }
        }
        Ok(())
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

/// Steps of one environment not sent yet, in the form its writer sends: ordinary transitions
/// for gRPC; for iceoryx2, transitions whose frames are already in the arena, each s the frame of
/// the step before's s'.
#[derive(Debug, Default)]
pub struct PendingSteps {
    transitions: Vec<Transition>,
    in_place: Vec<ShmTransition>,
    /// s' of the last recorded step (iceoryx2): the next step's s when it has the same bytes.
    last: Option<ShmFrame>,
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
}

impl Writer {
    /// Records one step (s = `observation`, s' = `next`) into `pending`. Over iceoryx2 the new
    /// frame is copied once, into the arena, and s is the last step's s' frame when the bytes are
    /// the same (as they are within an episode); nothing else is copied.
    #[allow(clippy::too_many_arguments)]
    pub fn record(&self, pending: &mut PendingSteps, observation: Observation, action: Action, reward: f32, next: &Observation, terminated: bool, truncated: bool) {
        match self {
            Writer::Grpc(_) => pending.transitions.push(Transition { observation, action, reward, next_observation: next.clone(), terminated, truncated, is_demo: false }),
            Writer::Iceoryx2(w) => {
                let copy = |bytes: &[u8]| {
                    let mut frame = w.frame();
                    frame.copy_from(bytes);
                    frame.freeze()
                };
                let depth = match pending.last.take() {
                    Some(last) if last.bytes() == observation.depth.as_slice() => last,
                    _ => copy(&observation.depth),
                };
                let next_depth = copy(&next.depth);
                pending.last = Some(next_depth.clone());
                pending.in_place.push(ShmTransition { depth, state: observation.state, action, reward, next_depth, next_state: next.state, terminated, truncated, is_demo: false });
            }
        }
    }

    /// Sends what `pending` holds as one batch (see [`send`](Self::send)); `pending` keeps the last
    /// s' to chain the next step on.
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
}
