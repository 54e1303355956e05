//! The replay core shared by every intake (gRPC, iceoryx2) and the sampling paths: the buffer,
//! the rate limiter, the write-ahead log, counters, and the waits with deadlines.
//!
//! **The insert contract** (both transports): a writer incarnation ([`WriterKey`]) numbers its
//! batches 1, 2, 3, …; the core admits only the next one ([`Replay::admit`]): a sequence at or
//! below the stored one is a retry of a batch that really was stored and is acknowledged as a
//! duplicate; one being logged right now is acknowledged once it is stored; sequence 0 or
//! incarnation 0 is invalid; a gap or a jump ahead is refused as out of sequence. With
//! `Durability::Wal` an admitted batch goes into the log first and is stored and acknowledged
//! only once the log is synced, in log order, on the log's thread; recovery is the snapshot plus
//! every logged batch after the position it covers.

use std::collections::{BTreeMap, HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use contracts::{DEPTH_FRAME_BYTES, InvalidField, SampleBatch, Transition};
use proto::domain::{InsertAck, InsertBatch, SampleSpec};
use proto::v1;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tokio::sync::{Notify, oneshot};
use tracing::{info, warn};

use crate::buffer::{FrameMaker, ReplayBuffer, Stored, WriterKey};
use crate::limiter::{RateLimiter, RateLimiterConfig};
use crate::snapshot::{self, Counters, Exported, SnapshotError};
use crate::wal::{self, Wal, WalError};

/// When an acknowledgement is given.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum Durability {
    /// Once the batch is in the write-ahead log and the log is synced (group commit): a crash
    /// loses nothing acknowledged. Needs a snapshot path (the log lives beside it and snapshots
    /// truncate it); without one nothing is durable.
    #[default]
    Wal,
    /// Once the batch is in memory: a crash loses what came after the last snapshot.
    Snapshot,
}

impl Durability {
    /// The name used on the command line and in stats.
    pub fn name(self) -> &'static str {
        match self {
            Durability::Wal => "wal",
            Durability::Snapshot => "snapshot",
        }
    }
}

/// Replay-server configuration (defaults: the paper's buffer, Reverb's limiter).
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
    /// When an ack is given.
    pub durability: Durability,
    /// The write-ahead log's directory (default: `<snapshot path>.wal`).
    pub wal_dir: Option<PathBuf>,
    /// What recovery does with corruption (not a torn tail) in the log's last segment.
    pub wal_recovery: wal::WalRecovery,
    /// Most writer incarnations whose dedupe state is kept.
    pub max_writers: usize,
    /// A writer incarnation that stores nothing for this long is forgotten (`None`: never).
    pub writer_idle_expiry: Option<Duration>,
}

impl ReplayConfig {
    /// Where the write-ahead log lives, when there is one.
    pub fn wal_dir(&self) -> Option<PathBuf> {
        if self.durability != Durability::Wal {
            return None;
        }
        self.wal_dir.clone().or_else(|| {
            self.snapshot_path.as_ref().map(|p| {
                let mut name = p.file_name().unwrap_or_default().to_os_string();
                name.push(".wal");
                p.with_file_name(name)
            })
        })
    }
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
            durability: Durability::Wal,
            wal_dir: None,
            wal_recovery: wal::WalRecovery::Refuse,
            max_writers: crate::buffer::MAX_WRITERS,
            writer_idle_expiry: Some(Duration::from_secs(24 * 3600)),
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
    Demos(#[from] contracts::demos::DemoError),
    /// The batch is not the next one of its writer incarnation; nothing was stored.
    #[error("out of sequence: {0}")]
    OutOfSequence(String),
    /// The write-ahead log cannot be read or written.
    #[error(transparent)]
    Wal(#[from] WalError),
    /// Not stored now, for a reason a retry may not have.
    #[error("{0}")]
    Unavailable(String),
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
    /// Per writer incarnation with batches in the log but not stored yet: the highest such
    /// sequence.
    admitted: HashMap<WriterKey, u64>,
    /// The last log record stored (what a snapshot taken now covers).
    applied_lsn: u64,
    /// Acknowledged transitions `--wal-recovery truncate` dropped at start (0 normally).
    wal_dropped_transitions: u64,
    /// Transitions admitted (and counted by the limiter) but not stored yet: a snapshot counts
    /// only what it holds, recovery counts the rest as it stores them.
    pending_inserts: u64,
    limiter: RateLimiter,
    rng: ChaCha8Rng,
    samples_total: u64,
    rejects: BTreeMap<String, u64>,
    insert_rate: RateMeter,
    sample_rate: RateMeter,
    last_snapshot_unix_ms: u64,
    connected_writers: u32,
}

/// The state and its change signal, shared with the log thread (which stores what it synced).
#[derive(Debug)]
struct Shared {
    state: Mutex<State>,
    changed: Notify,
}

impl Shared {
    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Runs on the log thread for each batch, in log order: store it once it is durable, then
    /// acknowledge it.
    fn logged(&self, result: Result<u64, WalError>, batch: LoggedInsert) {
        let LoggedInsert { writer, sequence, records, ack } = batch;
        let mut s = self.lock();
        s.pending_inserts = s.pending_inserts.saturating_sub(records.len() as u64);
        if s.admitted.get(&writer).is_some_and(|&a| a <= sequence) {
            s.admitted.remove(&writer);
        }
        let reply = match result {
            Ok(lsn) => {
                let r = s.buffer.insert_prepared(&writer, sequence, records);
                s.applied_lsn = lsn;
                s.insert_rate.record(u64::from(r.stored));
                Ok(InsertAck { acked_sequence: r.acked_sequence, stored: r.stored, duplicate: r.duplicate })
            }
            Err(e) => {
                // Nothing of this writer from `sequence` on is logged (the log refuses what was
                // queued behind a failed write): its next admission is `sequence` again.
                if let Some(admitted) = s.admitted.get_mut(&writer).filter(|a| **a >= sequence) {
                    *admitted = sequence - 1;
                }
                s.limiter.withdraw_inserts(records.len() as u64);
                Err(ReplayError::Wal(e))
            }
        };
        drop(s);
        self.changed.notify_waiters();
        let _ = ack.send(reply);
    }
}

/// A batch in the log's queue: stored and acknowledged by [`Shared::logged`].
struct LoggedInsert {
    writer: WriterKey,
    sequence: u64,
    records: Vec<Stored>,
    ack: oneshot::Sender<Result<InsertAck, ReplayError>>,
}

/// What [`Replay::admit`] did with a batch.
#[derive(Debug)]
pub enum Admission {
    /// Answered now: a duplicate, or (without a log) stored.
    Acked(InsertAck),
    /// In the log's queue: the ack comes once it is synced and stored.
    Logged(oneshot::Receiver<Result<InsertAck, ReplayError>>),
}

impl Admission {
    /// The acknowledgement, once there is one.
    pub async fn acked(self) -> Result<InsertAck, ReplayError> {
        match self {
            Admission::Acked(a) => Ok(a),
            Admission::Logged(rx) => {
                rx.await.unwrap_or_else(|_| Err(ReplayError::Unavailable("the write-ahead log stopped before the batch was synced; retry".into())))
            }
        }
    }
}

/// The shared replay core. Cheap calls hold the lock briefly and never across an await.
#[derive(Debug)]
pub struct Replay {
    config: ReplayConfig,
    shared: Arc<Shared>,
    wal: Option<Wal<LoggedInsert>>,
    /// Serialises snapshot writers (a periodic one and a requested one never interleave).
    snapshotting: tokio::sync::Mutex<()>,
}

impl std::fmt::Debug for LoggedInsert {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LoggedInsert").field("writer", &self.writer).field("sequence", &self.sequence).finish_non_exhaustive()
    }
}

impl Replay {
    /// Builds the core: restores the snapshot if one exists, otherwise preloads the
    /// demonstrations; then stores every logged batch the snapshot does not hold.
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
                    let demos = contracts::Demonstrations::load(path)?;
                    buffer.insert_batch(&WriterKey::demonstrations(), 1, &demos.transitions);
                    info!(path = %path.display(), transitions = demos.transitions.len(), "preloaded demonstrations");
                }
                (buffer, Counters::default())
            }
        };
        let mut buffer = buffer;
        buffer.set_max_writers(config.max_writers);
        let state = State {
            buffer,
            admitted: HashMap::new(),
            applied_lsn: counters.wal_lsn,
            wal_dropped_transitions: 0,
            pending_inserts: 0,
            limiter: RateLimiter::with_counts(config.rate_limiter, counters.limiter_inserts, counters.limiter_samples),
            rng: ChaCha8Rng::seed_from_u64(config.seed),
            samples_total: counters.samples_total,
            rejects: BTreeMap::new(),
            insert_rate: RateMeter::default(),
            sample_rate: RateMeter::default(),
            last_snapshot_unix_ms: 0,
            connected_writers: 0,
        };
        let shared = Arc::new(Shared { state: Mutex::new(state), changed: Notify::new() });
        let wal = match config.wal_dir() {
            Some(dir) => {
                let on_durable = {
                    let shared = shared.clone();
                    Box::new(move |result, batch| shared.logged(result, batch)) as wal::OnDurable<LoggedInsert>
                };
                let (wal, recovered) = Wal::open(&dir, counters.wal_lsn, config.wal_recovery, on_durable)?;
                let mut s = shared.lock();
                s.wal_dropped_transitions = recovered.dropped_transitions;
                let frames = s.buffer.frame_maker();
                let (mut batches, mut transitions) = (0u64, 0u64);
                for (lsn, body) in recovered.records {
                    let batch = wal::decode_batch(&body, &frames)
                        .map_err(|message| WalError::Corrupt { path: dir.clone(), message: format!("record LSN {lsn}: {message}") })?;
                    let r = s.buffer.insert_prepared(&batch.writer, batch.sequence, batch.records);
                    if !r.duplicate {
                        s.limiter.record_inserts(u64::from(r.stored));
                    }
                    s.applied_lsn = lsn;
                    batches += 1;
                    transitions += u64::from(r.stored);
                }
                let credited = s.limiter.resume_after_log();
                if batches > 0 || recovered.torn_bytes > 0 {
                    info!(
                        dir = %dir.display(),
                        batches,
                        transitions,
                        torn_bytes = recovered.torn_bytes,
                        limiter_samples = s.limiter.samples(),
                        credited_samples = credited,
                        "replayed the write-ahead log; the rate limiter resumes within its error buffer"
                    );
                }
                drop(s);
                Some(wal)
            }
            None => {
                if config.durability == Durability::Wal {
                    warn!("no --snapshot: acknowledged batches live in memory only and a crash loses them");
                }
                None
            }
        };
        Ok(Replay { config, shared, wal, snapshotting: tokio::sync::Mutex::new(()) })
    }

    /// The configuration.
    pub fn config(&self) -> &ReplayConfig {
        &self.config
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.shared.lock()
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

    /// Stores a validated batch once the rate limiter admits it and (with a log) it is durable;
    /// a retry is acknowledged at once. See [`admit`](Self::admit).
    pub async fn insert(&self, batch: &InsertBatch, timeout: Option<Duration>) -> Result<InsertAck, ReplayError> {
        let views: Vec<contracts::TransitionView<'_>> = batch.transitions.iter().map(contracts::TransitionView::of).collect();
        let records = self.frame_maker().records(&views);
        self.admit(&WriterKey::new(&batch.actor_id, batch.incarnation), batch.sequence, records, timeout).await?.acked().await
    }

    /// The maker of frames that count as the buffer's, for intakes that decode in place.
    pub fn frame_maker(&self) -> FrameMaker {
        self.lock().buffer.frame_maker()
    }

    /// Admits batch `sequence` of `writer` (records validated, frames made with
    /// [`frame_maker`](Self::frame_maker)) by the module's contract: waits (up to the deadline)
    /// for the rate limiter, or for an earlier copy of the same batch that is being logged. With
    /// a log, the returned admission is already in the log's queue, so batches admitted one
    /// after another are logged, stored and acknowledged in that order; the caller may admit
    /// the next before this one is acknowledged (pipelining).
    pub(crate) async fn admit(&self, writer: &WriterKey, sequence: u64, records: Vec<Stored>, timeout: Option<Duration>) -> Result<Admission, ReplayError> {
        if writer.incarnation == 0 {
            return Err(InvalidField::new("incarnation", "0: a writer draws a random non-zero 64-bit incarnation when it starts").into());
        }
        if sequence == 0 {
            return Err(InvalidField::new("sequence", "0: batches are numbered 1, 2, 3, … within an incarnation").into());
        }
        let count = records.len() as u64;
        // Encoded (frames compressed) before taking the lock; wasted only on a duplicate.
        let mut body = self.wal.as_ref().map(|_| wal::encode_batch(writer, sequence, &records));
        let mut records = Some(records);
        let deadline = tokio::time::Instant::now() + timeout.unwrap_or(self.config.default_timeout);
        loop {
            let notified = self.shared.changed.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            {
                let mut s = self.lock();
                let stored = s.buffer.acked_sequence(writer);
                if sequence <= stored {
                    s.buffer.record_duplicate();
                    return Ok(Admission::Acked(InsertAck { acked_sequence: stored, stored: 0, duplicate: true }));
                }
                let admitted = s.admitted.get(writer).copied().unwrap_or(0).max(stored);
                if sequence > admitted + 1 {
                    return Err(ReplayError::OutOfSequence(if admitted == 0 {
                        format!(
                            "batch {sequence} of {writer}, which has stored nothing here: an incarnation starts at sequence 1 (a writer the server forgot starts a new incarnation)"
                        )
                    } else {
                        format!("batch {sequence} of {writer}: the next is {} (sequences have no gaps)", admitted + 1)
                    }));
                }
                // sequence == admitted + 1 is new; below it, a copy is being logged: wait for it.
                if sequence == admitted + 1 && s.limiter.can_insert() {
                    s.limiter.record_inserts(count);
                    let records = records.take().expect("a batch is admitted at most once");
                    match (&self.wal, body.take()) {
                        (Some(wal), Some(body)) => {
                            let (ack, acked) = oneshot::channel();
                            // Queued under the lock: the log's order is the admission order.
                            wal.append(body, LoggedInsert { writer: writer.clone(), sequence, records, ack })?;
                            s.admitted.insert(writer.clone(), sequence);
                            s.pending_inserts += count;
                            return Ok(Admission::Logged(acked));
                        }
                        _ => {
                            let r = s.buffer.insert_prepared(writer, sequence, records);
                            s.insert_rate.record(u64::from(r.stored));
                            drop(s);
                            self.shared.changed.notify_waiters();
                            return Ok(Admission::Acked(InsertAck { acked_sequence: r.acked_sequence, stored: r.stored, duplicate: r.duplicate }));
                        }
                    }
                }
            }
            if tokio::time::timeout_at(deadline, notified).await.is_err() {
                return Err(ReplayError::DeadlineExceeded("insert: the rate limiter held the batch past its deadline (the learner is behind); retry".into()));
            }
        }
    }

    /// Preloads transitions from a writer without rate limiting (demonstrations, tests).
    /// Not logged: a preload is the server's own data (it comes back with the next snapshot, or
    /// from its source).
    pub fn preload(&self, writer: &str, transitions: &[Transition]) -> Result<(), ReplayError> {
        for (i, t) in transitions.iter().enumerate() {
            t.validate().map_err(|e| e.within(&format!("transitions[{i}]")))?;
        }
        let key = WriterKey::new(writer, 0);
        let mut s = self.lock();
        let next = s.buffer.acked_sequence(&key) + 1;
        s.buffer.insert_batch(&key, next, transitions);
        drop(s);
        self.shared.changed.notify_waiters();
        Ok(())
    }

    /// Draws one batch (uniform, or with the spec's demonstration share) once the rate limiter
    /// allows it.
    pub async fn sample(&self, spec: SampleSpec) -> Result<SampleBatch, ReplayError> {
        let deadline = tokio::time::Instant::now() + spec.timeout.unwrap_or(self.config.default_timeout);
        loop {
            let notified = self.shared.changed.notified();
            tokio::pin!(notified);
            notified.as_mut().enable();
            {
                let mut s = self.lock();
                if s.limiter.can_sample(s.buffer.len(), spec.imitation) {
                    let State { buffer, rng, .. } = &mut *s;
                    let batch = buffer.sample_with_demo_share(spec.batch_size, f64::from(spec.demo_share), f64::from(spec.return_discount), rng);
                    s.limiter.record_sample(spec.imitation);
                    s.samples_total += 1;
                    s.sample_rate.record(1);
                    drop(s);
                    self.shared.changed.notify_waiters();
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
        let wal_stats = self.wal.as_ref().map(Wal::stats).unwrap_or_default();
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
            durability: match (&self.wal, self.config.durability) {
                (Some(_), _) => "wal",
                (None, _) if self.config.snapshot_path.is_none() => "memory",
                (None, d) => d.name(),
            }
            .into(),
            wal_lsn: s.applied_lsn,
            wal_records: wal_stats.records,
            wal_bytes: wal_stats.bytes,
            wal_syncs: wal_stats.syncs,
            writers: s.buffer.writers() as u64,
        }
    }

    /// Forgets the writer incarnations idle for longer than the configured expiry; returns how
    /// many (0 when expiry is off).
    pub fn forget_idle_writers(&self) -> usize {
        match self.config.writer_idle_expiry {
            Some(idle) => self.lock().buffer.forget_idle(std::time::Instant::now(), idle),
            None => 0,
        }
    }

    /// Writes a snapshot to the configured path (atomically, off the async threads).
    pub async fn snapshot(&self) -> Result<v1::SnapshotResponse, ReplayError> {
        let path = self.config.snapshot_path.clone().ok_or_else(|| ReplayError::FailedPrecondition("no snapshot path configured (--snapshot)".into()))?;
        let _one_at_a_time = self.snapshotting.lock().await;
        let started = Instant::now();
        // A new log segment first: every record before it is then stored, and the segments
        // before it can go once the snapshot is written.
        if let Some(wal) = &self.wal {
            wal.rotate().await?;
        }
        let (exported, covered_lsn) = {
            let s = self.lock();
            let counters = Counters {
                limiter_inserts: s.limiter.inserts() - s.pending_inserts,
                limiter_samples: s.limiter.samples(),
                samples_total: s.samples_total,
                wal_lsn: s.applied_lsn,
            };
            (Exported::of(&s.buffer, counters), s.applied_lsn)
        };
        let transitions = exported.len() as u64;
        let target = path.clone();
        let bytes = tokio::task::spawn_blocking(move || snapshot::write(&target, &exported))
            .await
            .map_err(|e| ReplayError::FailedPrecondition(format!("snapshot task failed: {e}")))??;
        if let Some(wal) = &self.wal {
            let removed = wal.truncate_through(covered_lsn).await?;
            tracing::debug!(removed, covered_lsn, "write-ahead log truncated");
        }
        let now_ms = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64);
        self.lock().last_snapshot_unix_ms = now_ms;
        let duration_ms = started.elapsed().as_millis() as u64;
        info!(path = %path.display(), transitions, bytes, duration_ms, covered_lsn, "snapshot written");
        Ok(v1::SnapshotResponse { path: path.display().to_string(), transitions, bytes, duration_ms })
    }

    /// Prometheus text for `/metrics`.
    pub fn metrics(&self) -> String {
        use service_runtime::prometheus_metric as m;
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
        m(&mut out, "td3fd_replay_writers", "gauge", "Writer incarnations whose dedupe state is kept.", st.writers as f64);
        if self.wal.is_some() {
            m(&mut out, "td3fd_replay_wal_records_total", "counter", "Write-ahead log records written.", st.wal_records as f64);
            m(&mut out, "td3fd_replay_wal_bytes_total", "counter", "Write-ahead log bytes written.", st.wal_bytes as f64);
            m(&mut out, "td3fd_replay_wal_syncs_total", "counter", "Write-ahead log syncs (group commits).", st.wal_syncs as f64);
            m(
                &mut out,
                "td3fd_replay_wal_write_failures_total",
                "counter",
                "Write-ahead log writes that failed (a full disk): their batches were refused, not acknowledged.",
                self.wal.as_ref().map_or(0, |w| w.stats().write_failures) as f64,
            );
            m(
                &mut out,
                "td3fd_replay_wal_dropped_transitions",
                "gauge",
                "Acknowledged transitions in damaged write-ahead log records that --wal-recovery truncate dropped at start.",
                self.lock().wal_dropped_transitions as f64,
            );
        }
        m(
            &mut out,
            "td3fd_replay_arena_faults_total",
            "counter",
            "Reads of an actor's frame arena that faulted because its file shrank (that arena's frames read as zeros).",
            replay_client::arena::fault::faults() as f64,
        );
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
        InsertBatch { actor_id: actor.into(), incarnation: 7, sequence, policy_version: 0, transitions: episode(tag, len, false) }
    }

    fn spec(imitation: bool, timeout_ms: u64) -> SampleSpec {
        SampleSpec { batch_size: 8, timeout: Some(Duration::from_millis(timeout_ms)), imitation, demo_share: 0.0, return_discount: 0.0 }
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
