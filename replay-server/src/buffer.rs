//! The replay buffer: a FIFO ring of transitions with depth frames stored once.
//!
//! - **FIFO**: at capacity the oldest transition goes (the paper: "overwriting oldest transition").
//!   Demonstrations are ordinary transitions unless `pin_demos` is set, in which case they live in
//!   a separate region that is never evicted (and counts towards capacity).
//! - **Demonstration share**: a batch may take a fixed share of its rows from the demonstrations
//!   held and the rest from everything else ([`ReplayBuffer::sample_with_demo_share`]; RLPD's
//!   symmetric sampling), so that the demos' weight in an update does not fall as the ring fills.
//!   Demos in the ring are found by their insert ordinals, kept in order beside it.
//! - **Frames once**: s' of step t is s of step t+1. Each writer (an actor, or the demonstration
//!   preload) remembers the last s' frame it stored; when the next transition's s has the same
//!   bytes the frame is shared, not copied. A frame is freed when no transition holds it.
//! - **Dedupe**: per writer incarnation ([`WriterKey`]: actor id and the random id the writer
//!   picked at its start), the highest stored batch sequence. Batches are numbered 1, 2, 3, … within
//!   an incarnation and the intake admits only the next one, so a batch at or below it is a retry
//!   that really was stored, and is acknowledged without being stored again.
//! - **Bounded writer state**: at most [`MAX_WRITERS`] incarnations are remembered; beyond that the
//!   least recently used one is forgotten, and one idle for longer than the server's expiry
//!   (`--writer-idle-expiry-s`, a day by default: Kafka's producer-id expiry) is forgotten too
//!   ([`ReplayBuffer::forget_idle`]). A writer that comes back after that is told so and starts a
//!   new incarnation.
//!
//! Everything here is synchronous; the service holds it behind a mutex and never across an await.

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use contracts::{ACTION_DIM, Action, DEPTH_FRAME_BYTES, STATE_DIM, SampleBatch, Transition, TransitionView};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::arena::ServerArena;
pub use replay_client::{DEMO_WRITER, WriterKey};

/// A depth frame shared by the transitions that contain it. It counts itself in and out of its
/// [`FramePool`] (so the buffer knows how many frames are alive) and, when the last transition
/// holding it goes, hands its allocation back to the pool for the next frame: at capacity every
/// insert evicts, and reusing the evicted frame's memory saves an allocation and a free per frame.
///
/// A frame lives on the heap (gRPC, demonstrations, snapshots) or, from the iceoryx2 intake, in
/// the slot of an actor's shared-memory arena where the actor wrote it ([`replay_client::arena`]): the
/// buffer keeps that slot, holding it against reuse until the frame goes.
#[derive(Debug)]
pub(crate) struct Frame {
    storage: FrameStorage,
    pool: Arc<FramePool>,
}

#[derive(Debug)]
enum FrameStorage {
    Heap(Box<[u8]>),
    Shared { arena: Arc<ServerArena>, slot: u32 },
}

/// Live-frame count and the allocations of dropped frames, shared by one buffer's frames.
#[derive(Debug, Default)]
pub(crate) struct FramePool {
    alive: AtomicUsize,
    free: Mutex<Vec<Box<[u8]>>>,
}

/// Dropped frames' allocations kept for reuse (8 MiB of 100 × 80 frames).
const POOLED_FRAMES: usize = 1024;

impl Frame {
    fn new(bytes: &[u8], pool: &Arc<FramePool>) -> Arc<Frame> {
        pool.alive.fetch_add(1, Ordering::Relaxed);
        let reused = pool.free.lock().unwrap_or_else(std::sync::PoisonError::into_inner).pop();
        let storage = match reused {
            Some(mut b) if b.len() == bytes.len() => {
                b.copy_from_slice(bytes);
                b
            }
            _ => bytes.into(),
        };
        Arc::new(Frame { storage: FrameStorage::Heap(storage), pool: pool.clone() })
    }

    /// The frame's bytes.
    pub(crate) fn bytes(&self) -> &[u8] {
        match &self.storage {
            FrameStorage::Heap(b) => b,
            FrameStorage::Shared { arena, slot } => arena.frame(*slot),
        }
    }

    /// Whether the frame is a slot of an actor's arena (stored without a copy).
    #[cfg(test)]
    pub(crate) fn in_shared_memory(&self) -> bool {
        matches!(self.storage, FrameStorage::Shared { .. })
    }
}

/// Makes frames that count towards one buffer's live frames, so that an intake can copy frames
/// straight out of its wire buffer (or keep them in an actor's arena), outside the replay lock,
/// and hand the buffer finished `Stored` records (`ReplayBuffer::insert_prepared`).
#[derive(Debug, Clone)]
pub struct FrameMaker(Arc<FramePool>);

impl FrameMaker {
    /// A frame holding a copy of `bytes`.
    pub(crate) fn frame(&self, bytes: &[u8]) -> Arc<Frame> {
        Frame::new(bytes, &self.0)
    }

    /// The frame an actor wrote into `slot` of its `arena`, kept there (no copy); the slot is
    /// held against reuse until the frame goes.
    pub(crate) fn shared_frame(&self, arena: &Arc<ServerArena>, slot: u32) -> Arc<Frame> {
        arena.hold(slot);
        self.0.alive.fetch_add(1, Ordering::Relaxed);
        Arc::new(Frame { storage: FrameStorage::Shared { arena: arena.clone(), slot }, pool: self.0.clone() })
    }

    /// Records for checked transitions (the gRPC intake; `insert_batch`): each frame copied
    /// once, straight out of the message. An s shares the previous record's s' frame when the
    /// wire chained it, or when a client that does not chain sent the same bytes again.
    pub(crate) fn records(&self, checked: &[TransitionView<'_>]) -> Vec<Stored> {
        let mut records: Vec<Stored> = Vec::with_capacity(checked.len());
        for c in checked {
            let previous = records.last().map(|p| &p.next_depth);
            let depth = match (c.depth, previous) {
                (None, Some(p)) => p.clone(),
                (Some(bytes), Some(p)) if p.bytes() == bytes => p.clone(),
                (Some(bytes), _) => self.frame(bytes),
                (None, None) => unreachable!("check_insert_request refuses a chained first transition"),
            };
            records.push(Stored {
                depth,
                state: c.state,
                action: c.action,
                reward: c.reward,
                next_depth: self.frame(c.next_depth),
                next_state: c.next_state,
                terminated: c.terminated,
                truncated: c.truncated,
                is_demo: c.is_demo,
            });
        }
        records
    }
}

impl Drop for Frame {
    fn drop(&mut self) {
        self.pool.alive.fetch_sub(1, Ordering::Relaxed);
        match &mut self.storage {
            FrameStorage::Heap(bytes) => {
                let mut free = self.pool.free.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                if free.len() < POOLED_FRAMES {
                    free.push(std::mem::take(bytes));
                }
            }
            FrameStorage::Shared { arena, slot } => arena.release(*slot),
        }
    }
}

/// One stored transition; the two frames may be shared with neighbours.
#[derive(Debug, Clone)]
pub(crate) struct Stored {
    pub(crate) depth: Arc<Frame>,
    pub(crate) state: [f32; STATE_DIM],
    pub(crate) action: Action,
    pub(crate) reward: f32,
    pub(crate) next_depth: Arc<Frame>,
    pub(crate) next_state: [f32; STATE_DIM],
    pub(crate) terminated: bool,
    pub(crate) truncated: bool,
    pub(crate) is_demo: bool,
}

impl Stored {
    pub(crate) fn to_transition(&self) -> Transition {
        Transition {
            observation: contracts::Observation { depth: self.depth.bytes().to_vec(), state: self.state },
            action: self.action,
            reward: self.reward,
            next_observation: contracts::Observation { depth: self.next_depth.bytes().to_vec(), state: self.next_state },
            terminated: self.terminated,
            truncated: self.truncated,
            is_demo: self.is_demo,
        }
    }
}

/// A stored transition with the indices of its two frames in an exported frame list.
pub(crate) type IndexedTransition = (u32, u32, Stored);

/// Most writer incarnations whose dedupe state is kept (least recently used ones go first).
pub const MAX_WRITERS: usize = 4096;

/// What the buffer keeps per writer incarnation.
#[derive(Debug, Clone, Default)]
struct WriterState {
    /// The s' frame of its last stored transition (frame sharing across batches).
    last_frame: Option<Arc<Frame>>,
    /// Highest stored sequence.
    sequence: u64,
    /// When it last stored, in stores since start (for least-recently-used eviction).
    last_used: u64,
    /// When it last stored (or, restored from a snapshot, when the server started): for expiry.
    last_seen: Option<Instant>,
}

/// The outcome of [`ReplayBuffer::insert_batch`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Inserted {
    /// Highest sequence stored for this writer after the call.
    pub acked_sequence: u64,
    /// Transitions this call stored (0 for a duplicate).
    pub stored: u32,
    /// The batch had been stored before.
    pub duplicate: bool,
}

/// FIFO replay storage with frame sharing and per-writer dedupe.
#[derive(Debug)]
pub struct ReplayBuffer {
    capacity: usize,
    pin_demos: bool,
    ring: VecDeque<Stored>,
    pinned: Vec<Stored>,
    /// Per writer incarnation: last frame, highest stored sequence, last use.
    writers: HashMap<WriterKey, WriterState>,
    /// Most writers remembered.
    max_writers: usize,
    /// Stores so far (the clock of `last_used`).
    stores: u64,
    frames: Arc<FramePool>,
    /// Insert ordinals of the demonstrations in `ring`, oldest first: the ring's element `i`
    /// has ordinal `ring_pushed − ring.len() + i`, so these locate them without a scan.
    demo_ordinals: VecDeque<u64>,
    /// Transitions ever pushed into `ring`.
    ring_pushed: u64,
    /// [`ReplayBuffer::demo_returns`] for the last γ asked, until the demonstrations held
    /// change: the returns are a scan of every demonstration, and every batch that carries a
    /// return bound needs them.
    demo_returns_cache: Mutex<Option<(u64, Arc<Vec<f32>>)>>,
    inserts_total: u64,
    duplicates_total: u64,
}

impl ReplayBuffer {
    /// An empty buffer holding at most `capacity` transitions.
    pub fn new(capacity: usize, pin_demos: bool) -> Self {
        ReplayBuffer {
            capacity: capacity.max(1),
            pin_demos,
            ring: VecDeque::with_capacity(capacity.min(1 << 20)),
            pinned: Vec::new(),
            writers: HashMap::new(),
            max_writers: MAX_WRITERS,
            stores: 0,
            frames: Arc::default(),
            demo_ordinals: VecDeque::new(),
            ring_pushed: 0,
            demo_returns_cache: Mutex::new(None),
            inserts_total: 0,
            duplicates_total: 0,
        }
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.ring.len() + self.pinned.len()
    }

    /// True when nothing is held.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Maximum transitions held.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Whether demonstrations are pinned.
    pub fn pins_demos(&self) -> bool {
        self.pin_demos
    }

    /// Demonstration transitions held.
    pub fn demos_held(&self) -> usize {
        self.pinned.len() + self.demo_ordinals.len()
    }

    /// Transitions stored since start (retries excluded).
    pub fn inserts_total(&self) -> u64 {
        self.inserts_total
    }

    /// Retried batches acknowledged without storing.
    pub fn duplicates_total(&self) -> u64 {
        self.duplicates_total
    }

    /// Writer incarnations (actors, the demonstration preload) remembered.
    pub fn writers(&self) -> usize {
        self.writers.len()
    }

    /// Remember at most `max` writer incarnations (at least 1).
    pub fn set_max_writers(&mut self, max: usize) {
        self.max_writers = max.max(1);
    }

    /// Highest stored sequence of `writer` (0 = none, or forgotten).
    pub fn acked_sequence(&self, writer: &WriterKey) -> u64 {
        self.writers.get(writer).map_or(0, |w| w.sequence)
    }

    /// Depth frames alive (shared ones counted once).
    pub fn frames_alive(&self) -> usize {
        self.frames.alive.load(Ordering::Relaxed)
    }

    /// Memory per held transition: its share of frames plus the fixed-size fields.
    pub fn bytes_per_transition(&self) -> f64 {
        if self.is_empty() {
            return 0.0;
        }
        let small = std::mem::size_of::<Stored>() as f64;
        (self.frames_alive() * DEPTH_FRAME_BYTES) as f64 / self.len() as f64 + small
    }

    /// The maker of frames that count as this buffer's.
    pub fn frame_maker(&self) -> FrameMaker {
        FrameMaker(self.frames.clone())
    }

    /// Stores `transitions` from `writer` as batch `sequence`, unless that sequence is already
    /// stored. Transitions must be validated by the caller (the intake does it). Frames are
    /// shared as in `FrameMaker::records` and `insert_prepared`.
    pub fn insert_batch(&mut self, writer: &WriterKey, sequence: u64, transitions: &[Transition]) -> Inserted {
        if let Some(duplicate) = self.duplicate(writer, sequence) {
            return duplicate;
        }
        let views: Vec<TransitionView<'_>> = transitions.iter().map(TransitionView::of).collect();
        let records = self.frame_maker().records(&views);
        self.insert_prepared(writer, sequence, records)
    }

    /// [`insert_batch`](Self::insert_batch) for records whose frames an intake already made with
    /// [`frame_maker`](Self::frame_maker) (frames within the batch shared by the intake). The
    /// first record's s is shared with the writer's last s' when the bytes match. Records must
    /// be validated by the caller.
    pub(crate) fn insert_prepared(&mut self, writer: &WriterKey, sequence: u64, mut records: Vec<Stored>) -> Inserted {
        if let Some(duplicate) = self.duplicate(writer, sequence) {
            return duplicate;
        }
        if let (Some(first), Some(Some(last))) = (records.first_mut(), self.writers.get(writer).map(|w| &w.last_frame))
            && (std::ptr::eq(first.depth.bytes(), last.bytes()) || first.depth.bytes() == last.bytes())
        {
            first.depth = last.clone();
        }
        self.store(writer, sequence, records)
    }

    /// Counts a retried batch acknowledged without storing.
    pub(crate) fn record_duplicate(&mut self) {
        self.duplicates_total += 1;
    }

    /// The acknowledgement of a batch at or below `writer`'s stored sequence (counted), or None.
    fn duplicate(&mut self, writer: &WriterKey, sequence: u64) -> Option<Inserted> {
        let acked = self.acked_sequence(writer);
        (sequence <= acked).then(|| {
            self.duplicates_total += 1;
            Inserted { acked_sequence: acked, stored: 0, duplicate: true }
        })
    }

    fn store(&mut self, writer: &WriterKey, sequence: u64, records: Vec<Stored>) -> Inserted {
        let count = records.len();
        self.stores += 1;
        if !self.writers.contains_key(writer) {
            self.forget_least_recent(self.max_writers.saturating_sub(1));
        }
        let entry = self.writers.entry(writer.clone()).or_default();
        if let Some(last) = records.last() {
            entry.last_frame = Some(last.next_depth.clone());
        }
        entry.sequence = sequence;
        entry.last_used = self.stores;
        entry.last_seen = Some(Instant::now());
        for s in records {
            self.push(s);
        }
        self.inserts_total += count as u64;
        Inserted { acked_sequence: sequence, stored: count as u32, duplicate: false }
    }

    /// Forgets every writer incarnation that has stored nothing for longer than `idle` before
    /// `now` (the preload's stays); returns how many. One restored from a snapshot counts as seen
    /// when it was restored.
    pub fn forget_idle(&mut self, now: Instant, idle: Duration) -> usize {
        let before = self.writers.len();
        self.writers.retain(|k, w| {
            let keep = k.incarnation == 0 || w.last_seen.is_none_or(|seen| now.saturating_duration_since(seen) <= idle);
            if !keep {
                tracing::info!(writer = %k, idle_s = idle.as_secs(), "forgetting an idle writer incarnation");
            }
            keep
        });
        before - self.writers.len()
    }

    /// Forgets least recently used writers until at most `keep` remain (the preload's stays).
    fn forget_least_recent(&mut self, keep: usize) {
        while self.writers.len() > keep {
            let oldest = self.writers.iter().filter(|(k, _)| k.incarnation != 0).min_by_key(|(_, w)| w.last_used).map(|(k, _)| k.clone());
            match oldest {
                Some(k) => {
                    tracing::info!(writer = %k, "forgetting the least recently used writer incarnation");
                    self.writers.remove(&k);
                }
                None => break,
            }
        }
    }

    fn push(&mut self, s: Stored) {
        if self.pin_demos && s.is_demo {
            if self.pinned.len() < self.capacity {
                self.pinned.push(s);
                self.forget_demo_returns();
            }
            return;
        }
        while self.len() >= self.capacity {
            match self.ring.pop_front() {
                Some(evicted) => {
                    if evicted.is_demo {
                        self.demo_ordinals.pop_front();
                        self.forget_demo_returns();
                    }
                }
                None => break,
            }
        }
        if self.len() < self.capacity {
            if s.is_demo {
                self.demo_ordinals.push_back(self.ring_pushed);
                self.forget_demo_returns();
            }
            self.ring.push_back(s);
            self.ring_pushed += 1;
        }
    }

    /// The demonstrations held changed: their returns are computed again when next asked.
    fn forget_demo_returns(&mut self) {
        *self.demo_returns_cache.get_mut().unwrap_or_else(std::sync::PoisonError::into_inner) = None;
    }

    /// [`ReplayBuffer::demo_returns`], computed once per γ while the demonstrations held stay
    /// the same.
    fn cached_demo_returns(&self, gamma: f64) -> Arc<Vec<f32>> {
        let mut cache = self.demo_returns_cache.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        match &*cache {
            Some((bits, returns)) if *bits == gamma.to_bits() => returns.clone(),
            _ => {
                let returns = Arc::new(self.demo_returns(gamma));
                *cache = Some((gamma.to_bits(), returns.clone()));
                returns
            }
        }
    }

    /// The `k`-th demonstration held (pinned ones first), `k < demos_held()`.
    fn demo(&self, k: usize) -> &Stored {
        if k < self.pinned.len() {
            return &self.pinned[k];
        }
        let first_ordinal = self.ring_pushed - self.ring.len() as u64;
        &self.ring[(self.demo_ordinals[k - self.pinned.len()] - first_ordinal) as usize]
    }

    /// The index among the demonstrations held of the transition held at `k`, which is one.
    fn demo_index(&self, k: usize) -> usize {
        if k < self.pinned.len() {
            return k;
        }
        let ordinal = self.ring_pushed - self.ring.len() as u64 + (k - self.pinned.len()) as u64;
        self.pinned.len() + self.demo_ordinals.binary_search(&ordinal).expect("a demonstration's ordinal is listed")
    }

    /// For each demonstration held, in order, the discounted return of the rest of its episode,
    /// `G_t = r_t + γ G_{t+1}` back from a terminal step (`G = r` there): under the
    /// demonstrator's own actions that is what the episode achieved, so Q*(s, a) ≥ G. An
    /// episode that ended by truncation, or whose end is not held, has no such bound (−∞).
    /// Demonstrations are held in the order they were inserted, each episode's steps
    /// consecutive; the ring evicts an episode's first steps first, which leaves the later
    /// steps' returns as they were.
    pub fn demo_returns(&self, gamma: f64) -> Vec<f32> {
        let demos = self.demos_held();
        let mut returns = vec![f32::NEG_INFINITY; demos];
        let mut next = f64::NEG_INFINITY;
        for k in (0..demos).rev() {
            let s = self.demo(k);
            next = if s.terminated {
                f64::from(s.reward)
            } else if s.truncated {
                f64::NEG_INFINITY
            } else {
                f64::from(s.reward) + gamma * next
            };
            returns[k] = next as f32;
        }
        returns
    }

    /// The `k`-th transition held (pinned ones first), `k < len()`.
    fn held(&self, k: usize) -> &Stored {
        if k < self.pinned.len() { &self.pinned[k] } else { &self.ring[k - self.pinned.len()] }
    }

    /// `batch_size` transitions drawn uniformly with replacement.
    ///
    /// # Panics
    /// If the buffer is empty.
    pub fn sample(&self, batch_size: usize, rng: &mut ChaCha8Rng) -> SampleBatch {
        self.sample_with_demo_share(batch_size, 0.0, 0.0, rng)
    }

    /// `batch_size` transitions with replacement: `round(batch_size · demo_share)` of them
    /// drawn uniformly from the demonstrations held, the rest uniformly from the other
    /// transitions, demonstration rows first. Where one of the two groups is empty every row
    /// comes from the other; a share of 0 is [`sample`](Self::sample)'s uniform draw over
    /// everything held. With a `return_discount` γ > 0 the batch carries `return_bound`
    /// ([`ReplayBuffer::demo_returns`] for demonstration rows, −∞ for the others).
    ///
    /// # Panics
    /// If the buffer is empty.
    pub fn sample_with_demo_share(&self, batch_size: usize, demo_share: f64, return_discount: f64, rng: &mut ChaCha8Rng) -> SampleBatch {
        let n = self.len();
        assert!(n > 0, "sample from an empty buffer");
        let demos = self.demos_held();
        let returns = (return_discount > 0.0).then(|| self.cached_demo_returns(return_discount));
        let mut batch = SampleBatch::with_capacity(batch_size);
        // Each row with the index of its demonstration among those held, if it is one.
        let mut push = |s: &Stored, demo: Option<usize>| {
            batch.push_parts(s.depth.bytes(), &s.state, &s.action, s.reward, s.next_depth.bytes(), &s.next_state, s.terminated, s.truncated, s.is_demo);
            if let Some(returns) = &returns {
                batch.return_bound.push(demo.map_or(f32::NEG_INFINITY, |k| returns[k]));
            }
        };
        if demo_share <= 0.0 {
            for _ in 0..batch_size {
                let k = rng.gen_range(0..n);
                let s = self.held(k);
                push(s, s.is_demo.then(|| self.demo_index(k)));
            }
        } else {
            let others = n - demos;
            let from_demos = match (demos, others) {
                (0, _) => 0,
                (_, 0) => batch_size,
                _ => ((batch_size as f64 * demo_share.min(1.0)).round() as usize).min(batch_size),
            };
            for _ in 0..from_demos {
                let k = rng.gen_range(0..demos);
                push(self.demo(k), Some(k));
            }
            for _ in from_demos..batch_size {
                // Uniform over the non-demonstrations: draws that hit a demonstration are
                // redrawn (at least one non-demonstration is held here).
                let s = loop {
                    let s = self.held(rng.gen_range(0..n));
                    if !s.is_demo {
                        break s;
                    }
                };
                push(s, None);
            }
        }
        debug_assert_eq!(batch.action.len(), batch_size * ACTION_DIM);
        batch
    }

    /// Copies of every held transition, oldest first (pinned demonstrations first): for tools
    /// and tests that read a snapshot back.
    pub fn transitions(&self) -> Vec<Transition> {
        self.pinned.iter().chain(self.ring.iter()).map(Stored::to_transition).collect()
    }

    /// Every held transition, oldest first (pinned demonstrations first), with frame sharing
    /// visible as equal frame indices: `(frames, transitions as (depth index, next index, stored))`.
    pub(crate) fn export(&self) -> (Vec<Arc<Frame>>, Vec<IndexedTransition>) {
        let mut index: HashMap<*const Frame, u32> = HashMap::new();
        let mut frames = Vec::new();
        let mut id = |f: &Arc<Frame>, frames: &mut Vec<Arc<Frame>>| {
            *index.entry(Arc::as_ptr(f)).or_insert_with(|| {
                frames.push(f.clone());
                (frames.len() - 1) as u32
            })
        };
        let mut out = Vec::with_capacity(self.len());
        for s in self.pinned.iter().chain(self.ring.iter()) {
            let d = id(&s.depth, &mut frames);
            let n = id(&s.next_depth, &mut frames);
            out.push((d, n, s.clone()));
        }
        (frames, out)
    }

    /// Per-writer stored sequences, least recently used first (for snapshots: restoring them
    /// in this order keeps the eviction order).
    pub(crate) fn writer_sequences(&self) -> Vec<(WriterKey, u64)> {
        let mut v: Vec<_> = self.writers.iter().map(|(k, w)| (w.last_used, k.clone(), w.sequence)).collect();
        v.sort();
        v.into_iter().map(|(_, k, s)| (k, s)).collect()
    }

    /// Rebuilds a buffer from snapshot parts.
    pub(crate) fn restore(
        capacity: usize,
        pin_demos: bool,
        frames: Vec<Vec<u8>>,
        transitions: Vec<(u32, u32, StoredFields)>,
        writers: Vec<(WriterKey, u64)>,
        inserts_total: u64,
        duplicates_total: u64,
    ) -> Self {
        let mut buffer = ReplayBuffer::new(capacity, pin_demos);
        let frames: Vec<Arc<Frame>> = frames.iter().map(|f| Frame::new(f, &buffer.frames)).collect();
        for (d, n, f) in transitions {
            buffer.push(Stored {
                depth: frames[d as usize].clone(),
                state: f.state,
                action: f.action,
                reward: f.reward,
                next_depth: frames[n as usize].clone(),
                next_state: f.next_state,
                terminated: f.terminated,
                truncated: f.truncated,
                is_demo: f.is_demo,
            });
        }
        drop(frames);
        for (k, (w, sequence)) in writers.into_iter().enumerate() {
            buffer.writers.insert(w, WriterState { last_frame: None, sequence, last_used: k as u64 + 1, last_seen: Some(Instant::now()) });
        }
        buffer.stores = buffer.writers.len() as u64;
        buffer.inserts_total = inserts_total;
        buffer.duplicates_total = duplicates_total;
        buffer
    }
}

/// The fixed-size fields of a stored transition, as a snapshot holds them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct StoredFields {
    pub(crate) state: [f32; STATE_DIM],
    pub(crate) action: Action,
    pub(crate) reward: f32,
    pub(crate) next_state: [f32; STATE_DIM],
    pub(crate) terminated: bool,
    pub(crate) truncated: bool,
    pub(crate) is_demo: bool,
}

#[cfg(test)]
pub(crate) mod tests {
    use contracts::Observation;
    use proto::domain::InsertBatch;
    use proto::v1;
    use rand::SeedableRng;

    use super::*;

    /// A writer key for tests (incarnation 1).
    pub(crate) fn w(actor_id: &str) -> WriterKey {
        WriterKey::new(actor_id, 1)
    }

    /// Past the cap, the least recently used incarnation is forgotten; the preload never is.
    #[test]
    fn writer_state_is_bounded_least_recently_used_first() {
        let mut b = ReplayBuffer::new(1000, false);
        b.set_max_writers(3);
        b.insert_batch(&WriterKey::demonstrations(), 1, &episode(1, 1, true));
        b.insert_batch(&w("a"), 1, &episode(2, 1, false));
        b.insert_batch(&w("b"), 1, &episode(3, 1, false));
        b.insert_batch(&w("a"), 2, &episode(4, 1, false));
        b.insert_batch(&w("c"), 1, &episode(5, 1, false));
        assert_eq!(b.writers(), 3);
        assert_eq!(b.acked_sequence(&w("b")), 0, "b was the least recently used");
        assert_eq!(b.acked_sequence(&w("a")), 2);
        assert_eq!(b.acked_sequence(&WriterKey::demonstrations()), 1);
        let order: Vec<String> = b.writer_sequences().into_iter().map(|(k, _)| k.actor_id).collect();
        assert_eq!(order, ["demonstrations", "a", "c"], "least recently used first");
    }

    /// An incarnation idle for longer than the expiry is forgotten; a busy one and the preload stay.
    #[test]
    fn idle_writer_incarnations_expire() {
        let mut b = ReplayBuffer::new(1000, false);
        b.insert_batch(&WriterKey::demonstrations(), 1, &episode(1, 1, true));
        b.insert_batch(&w("idle"), 1, &episode(2, 1, false));
        let later = Instant::now() + Duration::from_secs(3600);
        assert_eq!(b.forget_idle(later, Duration::from_secs(7200)), 0, "within the expiry");
        assert_eq!(b.forget_idle(later, Duration::from_secs(600)), 1);
        assert_eq!(b.acked_sequence(&w("idle")), 0, "forgotten: its next batch is out of sequence");
        assert_eq!(b.acked_sequence(&WriterKey::demonstrations()), 1, "the preload stays");
        assert_eq!(b.len(), 2, "only writer state goes, never data");
    }

    /// An episode of `len` transitions whose frames chain (s' of t is s of t+1); `tag`
    /// distinguishes frames of different episodes, `reward` encodes the step for order checks.
    pub(crate) fn episode(tag: u8, len: usize, is_demo: bool) -> Vec<Transition> {
        let frame = |k: usize| vec![tag.wrapping_mul(31).wrapping_add(k as u8); DEPTH_FRAME_BYTES];
        (0..len)
            .map(|k| Transition {
                observation: Observation { depth: frame(k), state: [k as f32 * 0.01; STATE_DIM] },
                action: [0.1, 0.2, -0.3],
                reward: k as f32,
                next_observation: Observation { depth: frame(k + 1), state: [(k + 1) as f32 * 0.01; STATE_DIM] },
                terminated: k + 1 == len,
                truncated: false,
                is_demo,
            })
            .collect()
    }

    /// The gRPC intake's records: a frame chained on the wire and one sent again by a client
    /// that does not chain are both stored once; a different frame gets its own.
    #[test]
    fn records_from_the_wire_share_repeated_frames() {
        let buffer = ReplayBuffer::new(100, false);
        let frames = buffer.frame_maker();
        let mut steps = episode(4, 3, false);
        steps[2].observation.depth[0] ^= 1; // s of step 2 differs from s' of step 1
        let mut chained =
            v1::InsertRequest::from(InsertBatch { actor_id: "a".into(), incarnation: 7, sequence: 1, policy_version: 0, transitions: steps.clone() });
        assert!(chained.transitions[1].observation_is_previous_next && !chained.transitions[2].observation_is_previous_next);
        let records = frames.records(&proto::convert::check_insert_request(&chained).unwrap());
        assert!(Arc::ptr_eq(&records[0].next_depth, &records[1].depth), "chained on the wire");
        assert!(!Arc::ptr_eq(&records[1].next_depth, &records[2].depth), "different bytes");
        assert_eq!(records.iter().map(Stored::to_transition).collect::<Vec<_>>(), steps);
        // The same steps with every s sent in full.
        for t in &mut chained.transitions[1..] {
            t.observation_is_previous_next = false;
        }
        chained.transitions[1].observation = Some((&steps[1].observation).into());
        let resent = frames.records(&proto::convert::check_insert_request(&chained).unwrap());
        assert!(Arc::ptr_eq(&resent[0].next_depth, &resent[1].depth), "same bytes sent again");
        drop((records, resent));
        assert_eq!(buffer.frames_alive(), 0, "records made but not stored release their frames");
    }

    #[test]
    fn a_dropped_frames_memory_holds_the_next_frame() {
        let b = ReplayBuffer::new(4, false);
        let maker = b.frame_maker();
        let first = maker.frame(&[1u8; DEPTH_FRAME_BYTES]);
        let address = first.bytes().as_ptr();
        assert_eq!(b.frames_alive(), 1);
        drop(first);
        assert_eq!(b.frames_alive(), 0);
        let second = maker.frame(&[2u8; DEPTH_FRAME_BYTES]);
        assert_eq!(second.bytes().as_ptr(), address, "the allocation is reused");
        assert!(second.bytes().iter().all(|&x| x == 2), "with the new frame's bytes");
        assert_eq!(b.frames_alive(), 1);
    }

    #[test]
    fn retried_batches_are_stored_once() {
        let mut b = ReplayBuffer::new(100, false);
        let e = episode(1, 5, false);
        assert_eq!(b.insert_batch(&w("actor-1"), 1, &e), Inserted { acked_sequence: 1, stored: 5, duplicate: false });
        assert_eq!(b.insert_batch(&w("actor-1"), 1, &e), Inserted { acked_sequence: 1, stored: 0, duplicate: true });
        assert_eq!(b.len(), 5);
        // Another actor's sequence 1 is its own.
        assert!(!b.insert_batch(&w("actor-2"), 1, &e).duplicate);
        assert_eq!(b.len(), 10);
        // An older sequence after a newer one is a retry too.
        b.insert_batch(&w("actor-1"), 2, &e);
        assert!(b.insert_batch(&w("actor-1"), 1, &e).duplicate);
        assert_eq!(b.duplicates_total(), 2);
        assert_eq!(b.acked_sequence(&w("actor-1")), 2);
    }

    #[test]
    fn fifo_eviction_drops_the_oldest() {
        let mut b = ReplayBuffer::new(10, false);
        b.insert_batch(&w("a"), 1, &episode(1, 8, true));
        b.insert_batch(&w("a"), 2, &episode(2, 8, false));
        assert_eq!(b.len(), 10);
        let (_, held) = b.export();
        // The first 6 of episode 1 went; 2 of it and all 8 of episode 2 remain, in order.
        let rewards: Vec<f32> = held.iter().map(|(_, _, s)| s.reward).collect();
        assert_eq!(rewards, vec![6.0, 7.0, 0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]);
        assert_eq!(b.demos_held(), 2, "demos are evicted like any transition");
    }

    #[test]
    fn pinned_demos_survive_eviction() {
        let mut b = ReplayBuffer::new(10, true);
        b.insert_batch(&WriterKey::demonstrations(), 1, &episode(1, 4, true));
        for seq in 1..=5 {
            b.insert_batch(&w("actor"), seq, &episode(seq as u8 + 1, 8, false));
        }
        assert_eq!(b.len(), 10);
        assert_eq!(b.demos_held(), 4);
        let (_, held) = b.export();
        assert!(held[..4].iter().all(|(_, _, s)| s.is_demo));
        assert!(held[4..].iter().all(|(_, _, s)| !s.is_demo));
    }

    #[test]
    fn chained_frames_are_stored_once() {
        let mut b = ReplayBuffer::new(1000, false);
        // Two batches of one episode: the chain continues across the batch boundary.
        let e = episode(3, 100, false);
        b.insert_batch(&w("a"), 1, &e[..50]);
        b.insert_batch(&w("a"), 2, &e[50..]);
        assert_eq!(b.frames_alive(), 101, "100 transitions of one episode need 101 frames");
        let per = b.bytes_per_transition();
        let limit = 1.2 * DEPTH_FRAME_BYTES as f64 + (2 * STATE_DIM + ACTION_DIM + 1) as f64 * 4.0 + 3.0;
        assert!(per <= limit, "{per} bytes per transition, limit {limit}");
        // Eviction frees frames.
        let mut small = ReplayBuffer::new(10, false);
        small.insert_batch(&w("a"), 1, &e);
        assert_eq!(small.frames_alive(), 11, "10 held in a chain (the writer's last s' is the newest one's)");
    }

    #[test]
    fn sampling_is_uniform_over_what_is_held() {
        let mut b = ReplayBuffer::new(100, false);
        b.insert_batch(&w("a"), 1, &episode(1, 4, true));
        b.insert_batch(&w("b"), 1, &episode(2, 4, false));
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let batch = b.sample(4000, &mut rng);
        batch.validate().unwrap();
        let demos = batch.is_demo.iter().filter(|d| **d).count();
        assert!((1800..2200).contains(&demos), "{demos} demos of 4000");
        let t = batch.get(0);
        assert_eq!(t.next_observation.depth.len(), DEPTH_FRAME_BYTES);
    }

    /// A demo share of 0.25 gives 32 of 128 rows from the demonstrations in every batch (±2 %
    /// over many batches, exact per batch), uniform within each group, pinned or in the ring,
    /// and after the ring has evicted some demonstrations.
    #[test]
    fn a_demo_share_fixes_the_demonstrations_part_of_every_batch() {
        for pin in [false, true] {
            let mut b = ReplayBuffer::new(60, pin);
            b.insert_batch(&WriterKey::demonstrations(), 1, &episode(1, 20, true));
            b.insert_batch(&w("a"), 1, &episode(2, 30, false));
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let mut counts = HashMap::new();
            let batches = 400;
            for _ in 0..batches {
                let batch = b.sample_with_demo_share(128, 0.25, 0.0, &mut rng);
                batch.validate().unwrap();
                assert_eq!(batch.is_demo.iter().filter(|d| **d).count(), 32, "pinned {pin}");
                for k in 0..batch.len() {
                    *counts.entry((batch.is_demo[k], batch.reward[k].to_bits())).or_insert(0u32) += 1;
                }
            }
            let demo_rows: u32 = counts.iter().filter(|((d, _), _)| *d).map(|(_, c)| c).sum();
            let share = f64::from(demo_rows) / f64::from(batches * 128);
            assert!((share - 0.25).abs() <= 0.02 * 0.25, "share {share}");
            // 20 distinct demonstrations and 30 other transitions, each drawn about equally often.
            for (is_demo, group) in [(true, 20.0), (false, 30.0)] {
                let rows = if is_demo { f64::from(demo_rows) } else { f64::from(batches * 128 - demo_rows) };
                let seen: Vec<u32> = counts.iter().filter(|((d, _), _)| *d == is_demo).map(|(_, c)| *c).collect();
                assert_eq!(seen.len() as f64, group, "distinct rows drawn, demos {is_demo}");
                for c in seen {
                    assert!((f64::from(c) - rows / group).abs() < 0.25 * rows / group, "{c} draws of one row; expected {}", rows / group);
                }
            }
        }
        // Unpinned demonstrations leave the ring first; the share comes from those still held.
        let mut b = ReplayBuffer::new(30, false);
        b.insert_batch(&WriterKey::demonstrations(), 1, &episode(1, 20, true));
        b.insert_batch(&w("a"), 1, &episode(2, 25, false));
        assert_eq!(b.demos_held(), 5);
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let batch = b.sample_with_demo_share(64, 0.5, 0.0, &mut rng);
        assert_eq!(batch.is_demo.iter().filter(|d| **d).count(), 32);
        let held: Vec<u32> = b.transitions().iter().filter(|t| t.is_demo).map(|t| t.reward.to_bits()).collect();
        assert!((0..64).filter(|&k| batch.is_demo[k]).all(|k| held.contains(&batch.reward[k].to_bits())), "a demo row that was evicted");
        // With no other transitions (the imitation phase), every row is a demonstration; with no
        // demonstrations (TD3), none is.
        let mut only_demos = ReplayBuffer::new(100, false);
        only_demos.insert_batch(&WriterKey::demonstrations(), 1, &episode(1, 10, true));
        assert!(only_demos.sample_with_demo_share(50, 0.25, 0.0, &mut rng).is_demo.iter().all(|d| *d));
        let mut no_demos = ReplayBuffer::new(100, false);
        no_demos.insert_batch(&w("a"), 1, &episode(1, 10, false));
        assert!(no_demos.sample_with_demo_share(50, 0.25, 0.0, &mut rng).is_demo.iter().all(|d| !*d));
    }

    /// The return bound of a demonstration row is Σ γ^k r_{t+k} to its episode's terminal step;
    /// rows of a truncated episode, of an episode whose end is not held, and of actors get −∞.
    #[test]
    fn demonstration_returns_bound_q_from_below() {
        let gamma = 0.9_f64;
        // Rewards k = 0, 1, 2, 3 with a terminal last step: G_3 = 3, G_2 = 2 + 0.9·3, …
        let mut terminal = episode(1, 4, true);
        let mut cut = episode(2, 3, true);
        cut.last_mut().unwrap().terminated = false;
        cut.last_mut().unwrap().truncated = true;
        terminal.extend(cut);
        let expected = |t: usize| (t..4).map(|k| gamma.powi((k - t) as i32) * k as f64).sum::<f64>() as f32;
        for pin in [false, true] {
            let mut b = ReplayBuffer::new(100, pin);
            b.insert_batch(&WriterKey::demonstrations(), 1, &terminal);
            b.insert_batch(&w("a"), 1, &episode(3, 5, false));
            let returns = b.demo_returns(gamma);
            assert_eq!(returns.len(), 7);
            for (t, g) in returns[..4].iter().enumerate() {
                assert!((*g - expected(t)).abs() <= 1e-5 * expected(t).abs().max(1.0), "G_{t} = {g}, expected {}", expected(t));
            }
            assert!(returns[4..].iter().all(|g| *g == f32::NEG_INFINITY), "a truncated episode has no bound: {returns:?}");
            // In sampled batches: each demo row carries its own return (rewards identify rows).
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            for share in [0.0, 0.5] {
                let batch = b.sample_with_demo_share(200, share, gamma, &mut rng);
                batch.validate().unwrap();
                assert_eq!(batch.return_bound.len(), 200);
                for k in 0..200 {
                    let (demo, r, bound) = (batch.is_demo[k], batch.reward[k], batch.return_bound[k]);
                    // The truncated episode's rows are tagged 2 in their frames.
                    let truncated_episode = batch.depth[k * DEPTH_FRAME_BYTES] == 2u8.wrapping_mul(31).wrapping_add(r as u8);
                    if demo && !truncated_episode {
                        assert!(
                            (bound - expected(r as usize)).abs() <= 1e-5 * bound.abs().max(1.0),
                            "row {k}: bound {bound}, expected {}",
                            expected(r as usize)
                        );
                    } else {
                        assert_eq!(bound, f32::NEG_INFINITY, "row {k}: demo {demo}, reward {r}");
                    }
                }
            }
            assert!(b.sample_with_demo_share(10, 0.5, 0.0, &mut rng).return_bound.is_empty(), "no bound asked, none sent");
        }
        // Batches after more demonstrations arrive carry the new returns, not the earlier ones.
        let mut b = ReplayBuffer::new(100, false);
        b.insert_batch(&WriterKey::demonstrations(), 1, &episode(1, 2, true));
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        assert!(b.sample_with_demo_share(20, 1.0, gamma, &mut rng).return_bound.iter().all(|g| *g <= 1.0), "G of a 2-step episode is at most 1");
        b.insert_batch(&WriterKey::demonstrations(), 2, &episode(1, 4, true));
        assert_eq!(b.demo_returns(gamma).len(), 6);
        let bounds = b.sample_with_demo_share(200, 1.0, gamma, &mut rng).return_bound;
        assert!(bounds.iter().any(|g| (*g - expected(0)).abs() <= 1e-5 * expected(0)), "the second episode's first step: {bounds:?}");
        // The ring evicts the first steps of the episode: the rest keep their returns.
        let mut b = ReplayBuffer::new(3, false);
        b.insert_batch(&WriterKey::demonstrations(), 1, &episode(1, 4, true));
        let returns = b.demo_returns(gamma);
        assert_eq!(returns.len(), 3);
        for (i, g) in returns.iter().enumerate() {
            assert!((*g - expected(i + 1)).abs() <= 1e-5 * g.abs().max(1.0), "G_{} = {g} after eviction", i + 1);
        }
    }
}
