//! `td3fd.v1.ReplayService` over tonic, on top of [`Replay`].

use std::pin::Pin;
use std::sync::Arc;

use proto::domain::{SampleSpec, SampleStreamSpec};
use proto::v1;
use proto::v1::replay_service_server::ReplayService;
use std::future::Future;

use futures_util::stream::FuturesOrdered;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};
use tracing::{debug, warn};

use crate::buffer::WriterKey;
use crate::limits::{ReplayLimits, SampleMemory};
use crate::replay::{Replay, ReplayError};

/// Batches of one insert stream that may wait for the log's sync at once.
const PIPELINE: usize = 32;

/// The one mapping from replay errors to gRPC statuses.
impl From<ReplayError> for Status {
    fn from(e: ReplayError) -> Status {
        match e {
            ReplayError::Invalid(field) => proto::serve::invalid_argument(&field),
            ReplayError::DeadlineExceeded(m) => Status::deadline_exceeded(m),
            ReplayError::FailedPrecondition(m) => Status::failed_precondition(m),
            e @ ReplayError::OutOfSequence(_) => Status::failed_precondition(e.to_string()),
            e @ (ReplayError::Wal(_) | ReplayError::Unavailable(_)) => Status::unavailable(e.to_string()),
            e @ (ReplayError::Snapshot(_) | ReplayError::Demos(_)) => Status::internal(e.to_string()),
        }
    }
}

/// The gRPC face of the replay core.
#[derive(Debug, Clone)]
pub struct ReplayGrpc {
    replay: Arc<Replay>,
    /// Becomes true at shutdown: open insert and sample streams end so the server can stop
    /// (graceful shutdown waits for every open stream).
    closing: tokio::sync::watch::Receiver<bool>,
    /// Open insert and sample streams, bounded by `--max-streams`.
    streams: proto::limits::StreamSlots,
    /// Sampling memory in flight, bounded per stream and in total.
    sample_memory: SampleMemory,
    max_sample_wait: std::time::Duration,
}

impl ReplayGrpc {
    /// Serves `replay` within `limits` until `closing` turns true.
    pub fn new(replay: Arc<Replay>, closing: tokio::sync::watch::Receiver<bool>, limits: &ReplayLimits) -> Self {
        ReplayGrpc { replay, closing, streams: limits.server.stream_slots(), sample_memory: SampleMemory::new(limits), max_sample_wait: limits.max_sample_wait }
    }

    fn reject(&self, e: contracts::InvalidField) -> Status {
        self.replay.record_reject(&e.field);
        proto::serve::invalid_argument(&e)
    }
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

/// Decrements the connected-writer count however an insert stream ends.
struct WriterGuard(Arc<Replay>);

impl Drop for WriterGuard {
    fn drop(&mut self) {
        self.0.writer_connected(false);
    }
}

#[tonic::async_trait]
impl ReplayService for ReplayGrpc {
    type InsertStream = BoxStream<v1::InsertAck>;
    type SampleStreamStream = BoxStream<v1::SampleBatch>;

    async fn insert(&self, request: Request<Streaming<v1::InsertRequest>>) -> Result<Response<Self::InsertStream>, Status> {
        let slot = self.streams.open()?;
        let mut incoming = request.into_inner();
        let replay = self.replay.clone();
        let this = self.clone();
        let (tx, rx) = tokio::sync::mpsc::channel(16);
        replay.writer_connected(true);
        let mut closing = self.closing.clone();
        let frames = replay.frame_maker();
        tokio::spawn(async move {
            let (_guard, _slot) = (WriterGuard(replay.clone()), slot);
            // Batches are admitted in the order they arrive and their acks sent in that order;
            // up to PIPELINE of them wait for the log's sync at once, so one stream gets the
            // benefit of group commit too.
            let mut waiting: FuturesOrdered<Pin<Box<dyn Future<Output = Result<v1::InsertAck, Status>> + Send>>> = FuturesOrdered::new();
            let mut ended = false;
            enum Event {
                Ack(Result<v1::InsertAck, Status>),
                Message(Option<Result<v1::InsertRequest, Status>>),
                Close,
            }
            loop {
                if ended && waiting.is_empty() {
                    break;
                }
                let event = tokio::select! {
                    biased;
                    Some(reply) = waiting.next(), if !waiting.is_empty() => Event::Ack(reply),
                    m = incoming.next(), if !ended && waiting.len() < PIPELINE => Event::Message(m),
                    _ = closing.wait_for(|c| *c) => Event::Close,
                    else => Event::Close,
                };
                let message = match event {
                    Event::Ack(reply) => {
                        let failed = reply.is_err();
                        if tx.send(reply).await.is_err() || failed {
                            break;
                        }
                        continue;
                    }
                    Event::Message(Some(m)) => m,
                    Event::Message(None) => {
                        ended = true;
                        continue;
                    }
                    Event::Close => break,
                };
                let wire = match message {
                    Err(status) => {
                        // The client went away, or a message could not be taken (larger than
                        // the largest valid request, not protobuf): what was admitted before is
                        // still acknowledged, then the client hears why the stream ends.
                        debug!(%status, "insert stream ended by an incoming error");
                        while let Some(reply) = waiting.next().await {
                            if tx.send(reply).await.is_err() {
                                return;
                            }
                        }
                        let _ = tx.send(Err(proto::limits::oversize_as_exhausted(status))).await;
                        return;
                    }
                    Ok(wire) => wire,
                };
                // Checked in place; each frame is copied once, from the message into the
                // buffer's frame, outside the replay lock.
                let admitted = match proto::convert::check_insert_request(&wire) {
                    Err(e) => Err(this.reject(e)),
                    Ok(checked) => {
                        let records = frames.records(&checked);
                        let writer = WriterKey::new(&wire.actor_id, wire.incarnation);
                        replay.admit(&writer, wire.sequence, records, None).await.map_err(|e| {
                            if let ReplayError::Invalid(field) = &e {
                                replay.record_reject(&field.field);
                            }
                            Status::from(e)
                        })
                    }
                };
                match admitted {
                    Ok(admission) => {
                        let actor_id = wire.actor_id;
                        waiting.push_back(Box::pin(async move {
                            admission.acked().await.map(|ack| proto::convert::insert_ack_to_wire(&actor_id, ack)).map_err(Status::from)
                        }));
                    }
                    Err(status) => {
                        // Acks of what was admitted before come first, then the refusal.
                        while let Some(reply) = waiting.next().await {
                            if tx.send(reply).await.is_err() {
                                return;
                            }
                        }
                        let _ = tx.send(Err(status)).await;
                        return;
                    }
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn sample(&self, request: Request<v1::SampleRequest>) -> Result<Response<v1::SampleBatch>, Status> {
        let mut spec = SampleSpec::try_from(request.into_inner()).map_err(|e| self.reject(e))?;
        if let Some(asked) = spec.timeout.filter(|t| *t > self.max_sample_wait) {
            return Err(Status::resource_exhausted(format!(
                "timeout_ms {} is above the {} ms a Sample call may wait (--max-sample-wait-s); use SampleStream to wait longer",
                asked.as_millis(),
                self.max_sample_wait.as_millis()
            )));
        }
        spec.timeout = Some(spec.timeout.unwrap_or(self.replay.config().default_timeout).min(self.max_sample_wait));
        let _memory = self.sample_memory.reserve(spec.batch_size, 1, false)?;
        let mut closing = self.closing.clone();
        let batch = tokio::select! {
            batch = self.replay.sample(spec) => batch?,
            _ = closing.wait_for(|c| *c) => return Err(Status::unavailable("the replay server is shutting down")),
        };
        Ok(Response::new(v1::SampleBatch::from(&batch)))
    }

    async fn sample_stream(&self, request: Request<v1::SampleStreamRequest>) -> Result<Response<Self::SampleStreamStream>, Status> {
        let spec = SampleStreamSpec::try_from(request.into_inner()).map_err(|e| self.reject(e))?;
        // The channel holds `prefetch` batches and one more is being built.
        let memory = self.sample_memory.reserve(spec.batch_size, spec.prefetch + 1, true)?;
        let slot = self.streams.open()?;
        let (tx, rx) = tokio::sync::mpsc::channel(spec.prefetch);
        let replay = self.replay.clone();
        let mut closing = self.closing.clone();
        tokio::spawn(async move {
            let _held = (memory, slot);
            let mut sent = 0u64;
            while spec.max_batches.is_none_or(|m| sent < m) {
                let one = SampleSpec {
                    batch_size: spec.batch_size,
                    timeout: None,
                    imitation: spec.imitation,
                    demo_share: spec.demo_share,
                    return_discount: spec.return_discount,
                };
                // A client that hangs up ends the stream at once (its memory and slot given back),
                // not at the next batch or deadline.
                let sampled = tokio::select! {
                    r = replay.sample(one) => r,
                    _ = closing.wait_for(|c| *c) => break,
                    () = tx.closed() => break,
                };
                let item = match sampled {
                    Ok(batch) => Ok(v1::SampleBatch::from(&batch)),
                    // A slow producer is normal for a stream: keep waiting unless the client left.
                    Err(ReplayError::DeadlineExceeded(_)) if !tx.is_closed() => continue,
                    Err(e) => Err(Status::from(e)),
                };
                let failed = item.is_err();
                // A client that keeps the stream open but stops reading (a learner that has
                // finished its schedule) must not hold up shutdown on a full channel.
                let delivered = tokio::select! {
                    r = tx.send(item) => r.is_ok(),
                    _ = closing.wait_for(|c| *c) => false,
                };
                if !delivered || failed {
                    break;
                }
                sent += 1;
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn stats(&self, _request: Request<v1::StatsRequest>) -> Result<Response<v1::ReplayStats>, Status> {
        Ok(Response::new(self.replay.stats()))
    }

    async fn snapshot(&self, _request: Request<v1::SnapshotRequest>) -> Result<Response<v1::SnapshotResponse>, Status> {
        match self.replay.snapshot().await {
            Ok(r) => Ok(Response::new(r)),
            Err(e) => {
                warn!(error = %e, "snapshot failed");
                Err(e.into())
            }
        }
    }
}
