//! The gRPC writer: batches in `td3fd.v1.ReplayService/Insert` streams to a replay server on
//! any host, each kept until acknowledged and resent after a reconnect (the contract is in the
//! crate docs).

use std::collections::VecDeque;
use std::time::Duration;

use contracts::Transition;
use proto::domain::InsertBatch;
use proto::v1;
use tokio::sync::mpsc;
use tonic::Streaming;
use tracing::{error, info, warn};

use crate::AckLog;
use crate::ack_log::{Batch, Event};
use crate::new_incarnation;

/// A batch sent or to be sent, kept in its wire form (its frames moved in once) until an ack
/// covers it; a resend clones the message, which shares the frames.
struct Pending {
    sequence: u64,
    transitions: u64,
    request: v1::InsertRequest,
    /// Digests of the transitions, kept only while an [`AckLog`] is on.
    digests: Vec<u64>,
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
    credentials: proto::security::Credentials,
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
    pub fn new(url: &str, credentials: proto::security::Credentials, actor_id: &str) -> anyhow::Result<Self> {
        proto::convert::validate_actor_id(actor_id)?;
        // A malformed URL, or one that does not fit the TLS settings, is refused here, not at
        // the first send.
        credentials.endpoint(url)?;
        Ok(ReplayWriter {
            url: url.to_owned(),
            credentials,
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
        let digests: Vec<u64> = if self.ack_log.is_some() { transitions.iter().map(Transition::digest).collect() } else { Vec::new() };
        if let Some(log) = &mut self.ack_log {
            log.record(Event::Sent, &Batch { actor_id: &self.actor_id, incarnation: self.incarnation, sequence, policy_version, digests: &digests });
        }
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
            let mut client = proto::clients::replay(&self.url, &self.credentials).await?;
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
                    let batch = Batch {
                        actor_id: &self.actor_id,
                        incarnation: self.incarnation,
                        sequence: done.sequence,
                        policy_version: done.request.policy_version,
                        digests: &done.digests,
                    };
                    log.record(Event::Acked, &batch);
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
