//! The replay core shared by every intake (gRPC today) and the sampling paths: the buffer, the
//! rate limiter, counters, and the waits with deadlines.

use std::collections::{BTreeMap, VecDeque};
use std::path::PathBuf;
use std::sync::Mutex;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use proto::domain::{InsertAck, InsertBatch, SampleSpec};
use proto::v1;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sim::{DEPTH_FRAME_BYTES, InvalidField, SampleBatch, Transition};
use tokio::sync::Notify;
use tracing::info;

use crate::buffer::{DEMO_WRITER, FrameMaker, Inserted, ReplayBuffer, Stored};
use crate::limiter::{RateLimiter, RateLimiterConfig};
use crate::snapshot::{self, Counters, Exported, SnapshotError};

/// Replay-server configuration (SPEC §3 defaults).
#[derive(Debug, Clone, PartialEq)]
pub struct ReplayConfig {
    /// FIFO capacity in transitions (the paper: 50 000).
    pub buffer_size: usize,
    /// Keep demonstrations forever instead of evicting them like any transition.
    pub pin_demos: bool,
    /// Rate limiting.
    pub rate_limiter: RateLimiterConfig,
    /// How long a sample or insert waits for the rate limiter by default.
    pub default_timeout: Duration,
    /// Demonstration file preloaded at start (when there is no snapshot to restore).
    pub demos: Option<PathBuf>,
    /// Snapshot file: restored at start, written on request, periodically and at shutdown.
    pub snapshot_path: Option<PathBuf>,
    /// Period of automatic snapshots; `None` = only on request and at shutdown.
    pub snapshot_interval: Option<Duration>,
    /// Seed of the sampling generator.
    pub seed: u64,
    /// Also take inserts over iceoryx2 shared memory under this service name (same host).
    pub iceoryx2_service: Option<String>,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        ReplayConfig {
            buffer_size: 50_000,
            pin_demos: false,
            rate_limiter: RateLimiterConfig::default(),
            default_timeout: Duration::from_secs(10),
            demos: None,
            snapshot_path: None,
            snapshot_interval: Some(Duration::from_secs(300)),
            seed: 0,
            iceoryx2_service: None,
        }
    }
}

/// Why a replay operation failed; mapped to a gRPC status in `grpc.rs`, and nowhere else.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// Malformed input; nothing was stored.
    #[error("{0}")]
    Invalid(#[from] InvalidField),
    /// The rate limiter did not admit the call before its deadline.
    #[error("{0}")]
    DeadlineExceeded(String),
    /// A snapshot could not be written or read.
    #[error(transparent)]
    Snapshot(#[from] SnapshotError),
    /// The server is not configured for this (e.g. no snapshot path).
    #[error("{0}")]
    FailedPrecondition(String),
    /// A demonstration file could not be loaded.
    #[error(transparent)]
    Demos(#[from] sim::demos::DemoError),
}

/// Events per second over a sliding 10 s window.
#[derive(Debug, Default)]
struct RateMeter {
    events: VecDeque<(Instant, u64)>,
}

impl RateMeter {
    const WINDOW: Duration = Duration::from_secs(10);

    fn record(&mut self, n: u64) {
        let now = Instant::now();
        self.events.push_back((now, n));
        self.trim(now);
    }

    fn trim(&mut self, now: Instant) {
        while self.events.front().is_some_and(|(t, _)| now.duration_since(*t) > Self::WINDOW) {
            self.events.pop_front();
        }
    }

    fn rate(&mut self) -> f64 {
        self.trim(Instant::now());
        self.events.iter().map(|(_, n)| *n).sum::<u64>() as f64 / Self::WINDOW.as_secs_f64()
    }
}

#[derive(Debug)]
struct State {
    buffer: ReplayBuffer,
    limiter: RateLimiter,
    rng: ChaCha8Rng,
    samples_total: u64,
    rejects: BTreeMap<String, u64>,
    insert_rate: RateMeter,
    sample_rate: RateMeter,
    last_snapshot_unix_ms: u64,
    connected_writers: u32,
}

/// The shared replay core. Cheap calls hold the lock briefly and never across an await.
#[derive(Debug)]
pub struct Replay {
    config: ReplayConfig,
    state: Mutex<State>,
    changed: Notify,
    /// Serialises snapshot writers (a periodic one and a requested one never interleave).
    snapshotting: tokio::sync::Mutex<()>,
}

impl Replay {
    /// Builds the core: restores the snapshot if one exists, otherwise preloads the demonstrations.
    pub fn open(config: ReplayConfig) -> Result<Replay, ReplayError> {
        let restored = match &config.snapshot_path {
            Some(path) if path.exists() => Some(snapshot::read(path, config.buffer_size, config.pin_demos)?),
            _ => None,
        };
        let (buffer, counters) = match restored {
            Some((buffer, counters)) => {
                info!(transitions = buffer.len(), demos = buffer.demos_held(), "restored replay snapshot");
                (buffer, counters)
            }
            None => {
                let mut buffer = ReplayBuffer::new(config.buffer_size, config.pin_demos);
                if let Some(path) = &config.demos {
                    let demos = sim::Demonstrations::load(path)?;
                    buffer.insert_batch(DEMO_WRITER, 1, &demos.transitions);
                    info!(path = %path.display(), transitions = demos.transitions.len(), "preloaded demonstrations");
                }
                (buffer, Counters::default())
            }
        };
        let state = State {
            buffer,
            limiter: RateLimiter::with_counts(config.rate_limiter, counters.limiter_inserts, counters.limiter_samples),
            rng: ChaCha8Rng::seed_from_u64(config.seed),
            samples_total: counters.samples_total,
            rejects: BTreeMap::new(),
            insert_rate: RateMeter::default(),
            sample_rate: RateMeter::default(),
            last_snapshot_unix_ms: 0,
            connected_writers: 0,
        };
        Ok(Replay { config, state: Mutex::new(state), changed: Notify::new(), snapshotting: tokio::sync::Mutex::new(()) })
    }

    /// The configuration.
    pub fn config(&self) -> &ReplayConfig {
        &self.config
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Counts a rejected request under `reason` (its field path without indices).
    pub fn record_reject(&self, reason: &str) {
        let reason: String = {
            let mut out = String::with_capacity(reason.len());
            let mut depth = 0;
            for c in reason.chars() {
                match c {
                    '[' => depth += 1,
                    ']' => depth -= 1,
                    _ if depth == 0 => out.push(c),
                    _ => {}
                }
            }
            out
        };
        *self.lock().rejects.entry(reason).or_default() += 1;
    }

    /// Tracks open insert streams for the stats.
    pub fn writer_connected(&self, connected: bool) {
        let mut s = self.lock();
        if connected {
            s.connected_writers += 1;
        } else {
            s.connected_writers = s.connected_writers.saturating_sub(1);
        }
    }

    /// Stores a validated batch once the rate limiter admits it (a retry is acknowledged at once).
    pub async fn insert(&self, batch: &InsertBatch, timeout: Option<Duration>) -> Result<InsertAck, ReplayError> {
        self.insert_with(&batch.actor_id, batch.sequence, timeout, |buffer| buffer.insert_batch(&batch.actor_id, batch.sequence, &batch.transitions)).await
    }

    /// [`insert`](Self::insert) for records an intake decoded in place with
    /// [`frame_maker`](Self::frame_maker) (the gRPC and iceoryx2 intakes): same dedupe, limiter
    /// and acks.
    pub(crate) async fn insert_prepared(&self, actor_id: &str, sequence: u64, records: Vec<Stored>, timeout: Option<Duration>) -> Result<InsertAck, ReplayError> {
        let mut records = Some(records);
        self.insert_with(actor_id, sequence, timeout, |buffer| buffer.insert_prepared(actor_id, sequence, records.take().expect("a batch is stored at most once"))).await
    }

    /// The maker of frames that count as the buffer's, for intakes that decode in place.
    pub fn frame_maker(&self) -> FrameMaker {
        self.lock().buffer.frame_maker()
    }

    /// Waits (up to the deadline) until the rate limiter admits the batch, then stores it with
    /// `store`, which runs at most once; a retried sequence is acknowledged at once.
    async fn insert_with(&self, actor_id: &str, sequence: u64, timeout: Option<Duration>, mut store: impl FnMut(&mut ReplayBuffer) -> Inserted) -> Result<InsertAck, ReplayError> {
        let deadline = tokio::time::Instant::now() + timeout.unwrap_or(self.config.default_timeout);
        loop {
            let notified = self.changed.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            {
                let mut s = self.lock();
                let acked = s.buffer.acked_sequence(actor_id);
                if sequence <= acked {
                    let r = store(&mut s.buffer);
                    return Ok(InsertAck { acked_sequence: r.acked_sequence, stored: r.stored, duplicate: r.duplicate });
                }
                if s.limiter.can_insert() {
                    let r = store(&mut s.buffer);
                    s.limiter.record_inserts(u64::from(r.stored));
                    s.insert_rate.record(u64::from(r.stored));
                    drop(s);
                    self.changed.notify_waiters();
                    return Ok(InsertAck { acked_sequence: r.acked_sequence, stored: r.stored, duplicate: r.duplicate });
                }
            }
            if tokio::time::timeout_at(deadline, notified).await.is_err() {
                return Err(ReplayError::DeadlineExceeded(
                    "insert: the rate limiter held the batch past its deadline (the learner is behind); retry".into(),
                ));
            }
        }
    }

    /// Preloads transitions from a writer without rate limiting (demonstrations, tests).
    pub fn preload(&self, writer: &str, transitions: &[Transition]) -> Result<(), ReplayError> {
        for (i, t) in transitions.iter().enumerate() {
            t.validate().map_err(|e| e.within(&format!("transitions[{i}]")))?;
        }
        let mut s = self.lock();
        let next = s.buffer.acked_sequence(writer) + 1;
        s.buffer.insert_batch(writer, next, transitions);
        drop(s);
        self.changed.notify_waiters();
        Ok(())
    }

    /// Draws one uniformly sampled batch once the rate limiter allows it.
    pub async fn sample(&self, spec: SampleSpec) -> Result<SampleBatch, ReplayError> {
        let deadline = tokio::time::Instant::now() + spec.timeout.unwrap_or(self.config.default_timeout);
        loop {
            let notified = self.changed.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            {
                let mut s = self.lock();
                if s.limiter.can_sample(s.buffer.len(), spec.imitation) {
                    let State { buffer, rng, .. } = &mut *s;
                    let batch = buffer.sample(spec.batch_size, rng);
                    s.limiter.record_sample(spec.imitation);
                    s.samples_total += 1;
                    s.sample_rate.record(1);
                    drop(s);
                    self.changed.notify_waiters();
                    return Ok(batch);
                }
            }
            if tokio::time::timeout_at(deadline, notified).await.is_err() {
                let s = self.lock();
                return Err(ReplayError::DeadlineExceeded(format!(
                    "sample: not admitted before the deadline (size {} of min {}, rate-limiter diff {:.1}, error buffer {})",
                    s.buffer.len(),
                    s.limiter.config().min_size_to_sample,
                    s.limiter.diff(),
                    s.limiter.config().error_buffer
                )));
            }
        }
    }

    /// The statistics message.
    pub fn stats(&self) -> v1::ReplayStats {
        let mut s = self.lock();
        let limiter = s.limiter;
        let size = s.buffer.len();
        v1::ReplayStats {
            size: size as u64,
            capacity: s.buffer.capacity() as u64,
            demos_held: s.buffer.demos_held() as u64,
            inserts_total: s.buffer.inserts_total(),
            samples_total: s.samples_total,
            duplicates_total: s.buffer.duplicates_total(),
            rejects: s.rejects.iter().map(|(reason, count)| v1::RejectCount { reason: reason.clone(), count: *count }).collect(),
            insert_rate: s.insert_rate.rate(),
            sample_rate: s.sample_rate.rate(),
            rate_limiter: Some(v1::RateLimiterState {
                min_size_to_sample: limiter.config().min_size_to_sample as u64,
                samples_per_insert: limiter.config().samples_per_insert,
                error_buffer: limiter.config().error_buffer,
                diff: limiter.diff(),
                can_sample: limiter.can_sample(size, false),
                can_insert: limiter.can_insert(),
            }),
            bytes_per_transition: s.buffer.bytes_per_transition(),
            depth_frame_bytes: DEPTH_FRAME_BYTES as u32,
            demos_pinned: s.buffer.pins_demos(),
            last_snapshot_unix_ms: s.last_snapshot_unix_ms,
            connected_writers: s.connected_writers,
            actor_inserts_total: limiter.inserts(),
        }
    }

    /// Writes a snapshot to the configured path (atomically, off the async threads).
    pub async fn snapshot(&self) -> Result<v1::SnapshotResponse, ReplayError> {
        let path = self
            .config
            .snapshot_path
            .clone()
            .ok_or_else(|| ReplayError::FailedPrecondition("no snapshot path configured (--snapshot)".into()))?;
        let _one_at_a_time = self.snapshotting.lock().await;
        let started = Instant::now();
        let exported = {
            let s = self.lock();
            let counters = Counters {
                limiter_inserts: s.limiter.inserts(),
                limiter_samples: s.limiter.samples(),
                samples_total: s.samples_total,
            };
            Exported::of(&s.buffer, counters)
        };
        let transitions = exported.len() as u64;
        let target = path.clone();
        let bytes = tokio::task::spawn_blocking(move || snapshot::write(&target, &exported))
            .await
            .map_err(|e| ReplayError::FailedPrecondition(format!("snapshot task failed: {e}")))??;
        let now_ms = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64);
        self.lock().last_snapshot_unix_ms = now_ms;
        let duration_ms = started.elapsed().as_millis() as u64;
        info!(path = %path.display(), transitions, bytes, duration_ms, "snapshot written");
        Ok(v1::SnapshotResponse { path: path.display().to_string(), transitions, bytes, duration_ms })
    }

    /// Prometheus text for `/metrics`.
    pub fn metrics(&self) -> String {
        use proto::serve::prometheus_metric as m;
        let st = self.stats();
        let mut out = String::new();
        m(&mut out, "td3fd_replay_size", "gauge", "Transitions held.", st.size as f64);
        m(&mut out, "td3fd_replay_capacity", "gauge", "Maximum transitions held.", st.capacity as f64);
        m(&mut out, "td3fd_replay_demos_held", "gauge", "Demonstration transitions held.", st.demos_held as f64);
        m(&mut out, "td3fd_replay_inserts_total", "counter", "Transitions stored.", st.inserts_total as f64);
        m(&mut out, "td3fd_replay_actor_inserts_total", "counter", "Transitions inserted by actors (env steps).", st.actor_inserts_total as f64);
        m(&mut out, "td3fd_replay_samples_total", "counter", "Mini-batches sampled.", st.samples_total as f64);
        m(&mut out, "td3fd_replay_duplicates_total", "counter", "Retried batches acknowledged without storing.", st.duplicates_total as f64);
        m(&mut out, "td3fd_replay_rejects_total", "counter", "Rejected requests.", st.rejects.iter().map(|r| r.count).sum::<u64>() as f64);
        m(&mut out, "td3fd_replay_insert_rate", "gauge", "Transitions stored per second (10 s window).", st.insert_rate);
        m(&mut out, "td3fd_replay_sample_rate", "gauge", "Batches sampled per second (10 s window).", st.sample_rate);
        m(&mut out, "td3fd_replay_bytes_per_transition", "gauge", "Memory per held transition.", st.bytes_per_transition);
        m(&mut out, "td3fd_replay_connected_writers", "gauge", "Open insert streams.", f64::from(st.connected_writers));
        if let Some(l) = st.rate_limiter {
            m(&mut out, "td3fd_replay_rate_limiter_diff", "gauge", "samples_per_insert * inserts - samples.", l.diff);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::buffer::tests::episode;

    fn replay(min: usize, spi: f64, err: f64) -> Arc<Replay> {
        let config = ReplayConfig {
            rate_limiter: RateLimiterConfig { min_size_to_sample: min, samples_per_insert: spi, error_buffer: err, ..Default::default() },
            default_timeout: Duration::from_secs(5),
            ..ReplayConfig::default()
        };
        Arc::new(Replay::open(config).unwrap())
    }

    fn batch(actor: &str, sequence: u64, tag: u8, len: usize) -> InsertBatch {
        InsertBatch { actor_id: actor.into(), sequence, policy_version: 0, transitions: episode(tag, len, false) }
    }

    fn spec(imitation: bool, timeout_ms: u64) -> SampleSpec {
        SampleSpec { batch_size: 8, timeout: Some(Duration::from_millis(timeout_ms)), imitation }
    }

    /// A sampler blocks (without spinning) until inserts reach the minimum size, then proceeds.
    #[tokio::test(start_paused = true)]
    async fn sample_waits_for_the_minimum_size() {
        let r = replay(10, 0.0, 0.0);
        let waiting = tokio::spawn({
            let r = r.clone();
            async move { r.sample(spec(false, 60_000)).await }
        });
        tokio::time::sleep(Duration::from_secs(30)).await;
        assert!(!waiting.is_finished(), "sampled from 0 of 10");
        r.insert(&batch("a", 1, 1, 5), None).await.unwrap();
        tokio::time::sleep(Duration::from_secs(1)).await;
        assert!(!waiting.is_finished(), "sampled from 5 of 10");
        r.insert(&batch("a", 2, 2, 5), None).await.unwrap();
        let sampled = waiting.await.unwrap().unwrap();
        assert_eq!(sampled.len(), 8);
    }

    /// The deadline is honoured, with a message that says why.
    #[tokio::test(start_paused = true)]
    async fn sample_deadline_expires_with_a_reason() {
        let r = replay(10, 0.0, 0.0);
        let started = tokio::time::Instant::now();
        let e = r.sample(spec(false, 250)).await.unwrap_err();
        assert_eq!(started.elapsed(), Duration::from_millis(250));
        assert!(e.to_string().contains("size 0 of min 10"), "{e}");
    }

    /// With samples_per_insert = 1 and an error buffer of 4, the learner runs at most 4 batches
    /// ahead of the actors, and actors at most 4 transitions ahead of the learner.
    #[tokio::test(start_paused = true)]
    async fn ratio_and_error_buffer_pace_both_sides() {
        let r = replay(1, 1.0, 4.0);
        r.preload("demonstrations", &episode(9, 20, true)).unwrap();
        // Demonstrations do not count as inserts: the learner gets the error buffer's worth.
        for _ in 0..4 {
            r.sample(spec(false, 10)).await.unwrap();
        }
        assert!(matches!(r.sample(spec(false, 100)).await, Err(ReplayError::DeadlineExceeded(_))));
        // Imitation batches are not limited.
        for _ in 0..50 {
            r.sample(spec(true, 10)).await.unwrap();
        }
        // One insert of 3 transitions buys three batches.
        r.insert(&batch("a", 1, 1, 3), None).await.unwrap();
        for _ in 0..3 {
            r.sample(spec(false, 10)).await.unwrap();
        }
        assert!(r.sample(spec(false, 10)).await.is_err());
        // Actors run ahead until diff exceeds the buffer, then wait for the learner.
        r.insert(&batch("a", 2, 2, 9), None).await.unwrap();
        let blocked = tokio::spawn({
            let r = r.clone();
            async move { r.insert(&batch("a", 3, 3, 1), Some(Duration::from_secs(60))).await }
        });
        tokio::time::sleep(Duration::from_secs(10)).await;
        assert!(!blocked.is_finished(), "insert admitted at diff 5, above the error buffer of 4");
        for _ in 0..4 {
            r.sample(spec(false, 10)).await.unwrap();
        }
        let ack = blocked.await.unwrap().unwrap();
        assert_eq!(ack.acked_sequence, 3);
        // A retry is acknowledged at once even when the limiter is closed.
        let retry = r.insert(&batch("a", 2, 2, 9), Some(Duration::from_millis(1))).await.unwrap();
        assert!(retry.duplicate);
    }

    #[tokio::test(start_paused = true)]
    async fn insert_deadline_expires() {
        let r = replay(1, 1.0, 0.0);
        r.insert(&batch("a", 1, 1, 2), None).await.unwrap();
        let e = r.insert(&batch("a", 2, 2, 2), Some(Duration::from_millis(300))).await.unwrap_err();
        assert!(matches!(e, ReplayError::DeadlineExceeded(_)), "{e}");
        assert_eq!(r.stats().size, 2, "the refused batch is not stored");
    }

    #[test]
    fn reject_reasons_drop_indices() {
        let r = replay(1, 0.0, 0.0);
        r.record_reject("transitions[3].action");
        r.record_reject("transitions[7].action");
        let stats = r.stats();
        assert_eq!(stats.rejects, vec![v1::RejectCount { reason: "transitions.action".into(), count: 2 }]);
    }
}
