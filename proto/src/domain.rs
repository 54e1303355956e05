//! Domain types that exist because of a service boundary.
//!
//! They are plain Rust: services and clients work with these, [`crate::convert`] maps them to and
//! from the wire and validates what arrives.

use std::time::Duration;

use bytes::Bytes;
use contracts::{EpisodeOutcome, Transition};

/// Most transitions one insert request may carry.
pub const MAX_TRANSITIONS_PER_INSERT: usize = 1024;
/// Largest mini-batch a client may ask for.
pub const MAX_SAMPLE_BATCH: usize = 4096;
/// Most batches a streaming sampler may prepare ahead.
pub const MAX_PREFETCH: usize = 64;
/// Longest accepted actor identity, in bytes.
pub const MAX_ACTOR_ID_LEN: usize = 128;
/// Most episode reports one `ReportEpisodes` call may carry.
pub const MAX_EPISODES_PER_REPORT: usize = 1024;

/// Largest encoded transition of an insert request: two full observations (no frame shared
/// with the transition before), the vectors, the flags, and protobuf's tags and lengths.
pub const MAX_INSERT_TRANSITION_BYTES: usize = 2 * (contracts::DEPTH_FRAME_BYTES + 64) + 4 * (contracts::STATE_DIM + contracts::ACTION_DIM) + 64;
/// Largest valid `InsertRequest`: the replay server decodes nothing larger (a test encodes the
/// largest valid request and checks it fits).
pub const MAX_INSERT_REQUEST_BYTES: usize = MAX_TRANSITIONS_PER_INSERT * (MAX_INSERT_TRANSITION_BYTES + 8) + MAX_ACTOR_ID_LEN + 64;
/// Largest valid request to the learner (`ReportEpisodes` with [`MAX_EPISODES_PER_REPORT`]
/// reports of the longest actor identity is ≈ 170 KiB).
pub const MAX_LEARNER_REQUEST_BYTES: usize = 1024 * 1024;

/// A batch of transitions from one actor, with its place in that actor's sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct InsertBatch {
    /// Stable identity of the sending actor (e.g. `actor-3`); sequence numbers are per identity.
    pub actor_id: String,
    /// The sending process's random non-zero id: sequences count per (actor_id, incarnation).
    pub incarnation: u64,
    /// 1, 2, 3, … within the incarnation; a repeated sequence is a retry and is not stored again.
    pub sequence: u64,
    /// Policy version the transitions were collected with (0 = random or expert).
    pub policy_version: u64,
    /// The transitions, in the order they happened.
    pub transitions: Vec<Transition>,
}

/// The replay server's answer to one [`InsertBatch`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InsertAck {
    /// Every batch with a sequence at or below this one is stored.
    pub acked_sequence: u64,
    /// Transitions this batch added (0 for a retry).
    pub stored: u32,
    /// The batch had been stored before.
    pub duplicate: bool,
}

/// A request for one sampled mini-batch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleSpec {
    /// Transitions in the batch, 1..=[`MAX_SAMPLE_BATCH`].
    pub batch_size: usize,
    /// How long to wait for the rate limiter; `None` = the server's default.
    pub timeout: Option<Duration>,
    /// Imitation-phase sampling: not counted against the samples-per-insert ratio.
    pub imitation: bool,
    /// Share of the rows drawn from the demonstrations, in [0, 1] (0: uniform over everything).
    pub demo_share: f32,
    /// γ of the batch's `return_bound`, in (0, 1]; 0: the batch carries none.
    pub return_discount: f32,
}

/// A request for a stream of mini-batches prepared ahead of the consumer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleStreamSpec {
    /// Transitions per batch, 1..=[`MAX_SAMPLE_BATCH`].
    pub batch_size: usize,
    /// Batches prepared ahead, 1..=[`MAX_PREFETCH`] (0 on the wire means 1).
    pub prefetch: usize,
    /// Stop after this many batches; `None` = until the client cancels.
    pub max_batches: Option<u64>,
    /// Imitation-phase sampling: not counted against the samples-per-insert ratio.
    pub imitation: bool,
    /// Share of each batch's rows drawn from the demonstrations, in [0, 1] (0: uniform).
    pub demo_share: f32,
    /// γ of each batch's `return_bound`, in (0, 1]; 0: none.
    pub return_discount: f32,
}

/// One version of the policy network's weights.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyWeights {
    /// Increases with every broadcast; actors report the version they acted with.
    pub version: u64,
    /// Learner update step the weights were taken at.
    pub update_step: u64,
    /// `td3fd`, `td3` or `bc`.
    pub algorithm: String,
    /// The actor network's tensors in safetensors format (names in ARCHITECTURE.md); empty
    /// when `explore_randomly`.
    pub safetensors: Bytes,
    /// TD3's warm-up: act uniformly at random until the next version.
    pub explore_randomly: bool,
}

/// A finished episode, as an actor reports it to the learner.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeReport {
    /// The reporting actor.
    pub actor_id: String,
    /// Policy version the episode was flown with.
    pub policy_version: u64,
    /// Seed the episode was reset with (reproduces it exactly).
    pub seed: u64,
    /// How it ended.
    pub outcome: EpisodeOutcome,
    /// Sum of rewards.
    pub total_reward: f32,
    /// Environment steps taken.
    pub steps: u32,
    /// Distance flown, in metres.
    pub path_length: f32,
}
