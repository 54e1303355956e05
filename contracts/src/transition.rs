//! The data every service exchanges: observations, actions, transitions and sampled batches.
//!
//! These are the domain types; `proto` converts them to and from the wire, the replay server
//! stores them, the learner turns [`SampleBatch`] into tensors. Validation lives here, once, so
//! that the gRPC intake, the iceoryx2 intake and the demonstration loader reject the same things
//! with the same messages.

use std::fmt;

/// Depth image width in pixels (the paper's camera: 100 × 80, W × H).
pub const DEPTH_WIDTH: usize = 100;
/// Depth image height in pixels.
pub const DEPTH_HEIGHT: usize = 80;
/// Bytes in one depth frame (one u8 per pixel, row-major).
pub const DEPTH_FRAME_BYTES: usize = DEPTH_WIDTH * DEPTH_HEIGHT;
/// Length of the normalised state vector: horizontal distance to goal / goal distance, Δz to goal,
/// relative yaw / π, horizontal speed, vertical speed, yaw rate.
pub const STATE_DIM: usize = 6;
/// Length of the action vector: forward speed, climb rate, yaw rate, each in [-1, 1].
pub const ACTION_DIM: usize = 3;

/// Largest magnitude a state entry may have. The state is normalised (about [-1, 1] per entry;
/// a vehicle far outside its workspace reaches a few units): a larger value is not a real
/// environment's, and one such value would dominate every network input.
pub const MAX_ABS_STATE: f32 = 100.0;
/// Largest magnitude a reward may have (the paper's: +10 on success, about ±1 per step; a crash
/// penalty adds its own few units).
pub const MAX_ABS_REWARD: f32 = 1000.0;

/// A policy action in [-1, 1]^3 (forward, climb, yaw rate), before mapping to physical units.
pub type Action = [f32; ACTION_DIM];

/// What the agent sees: the depth frame and the state vector.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Row-major depth pixels, [`DEPTH_FRAME_BYTES`] long; 255 = nearest, 0 = at or beyond range.
    pub depth: Vec<u8>,
    /// Normalised state vector (about [-1, 1] per entry).
    pub state: [f32; STATE_DIM],
}

impl Observation {
    /// Checks the frame size and that every state entry is finite; `field` prefixes the error.
    pub fn validate(&self, field: &str) -> Result<(), InvalidField> {
        self.validate_depth(field)?;
        check_state(&format!("{field}.state"), &self.state)
    }

    fn validate_depth(&self, field: &str) -> Result<(), InvalidField> {
        if self.depth.len() != DEPTH_FRAME_BYTES {
            return Err(InvalidField::new(
                format!("{field}.depth"),
                format!("expected {DEPTH_FRAME_BYTES} bytes ({DEPTH_WIDTH}x{DEPTH_HEIGHT}), got {}", self.depth.len()),
            ));
        }
        Ok(())
    }
}

/// One environment step (s, a, r, s') with Gymnasium end flags.
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    /// s: the observation the action was chosen from.
    pub observation: Observation,
    /// a: the action taken, in [-1, 1]^3.
    pub action: Action,
    /// r: the paper's reward (+10 on success, else −Δd − C).
    pub reward: f32,
    /// s': the observation after the step.
    pub next_observation: Observation,
    /// The episode reached a terminal state (success or crash): the TD target does not bootstrap.
    pub terminated: bool,
    /// The episode was cut by the step limit: the TD target still bootstraps from s'.
    pub truncated: bool,
    /// Recorded from the expert; selects the transitions that the BC loss applies to.
    pub is_demo: bool,
}

/// A transition whose frames are borrowed (from a wire message, or from a [`Transition`]), its
/// fields checked: what an intake needs to store it with one copy per frame. Its s may be
/// left out as the previous transition's s' (a chained batch).
#[derive(Debug, Clone, PartialEq)]
pub struct TransitionView<'a> {
    /// s's frame; `None` when the wire left it out (`observation_is_previous_next`): s is then
    /// the previous transition's s', frame and state.
    pub depth: Option<&'a [u8]>,
    /// s's state.
    pub state: [f32; STATE_DIM],
    /// a.
    pub action: [f32; ACTION_DIM],
    /// r.
    pub reward: f32,
    /// s''s frame.
    pub next_depth: &'a [u8],
    /// s''s state.
    pub next_state: [f32; STATE_DIM],
    /// Gymnasium's `terminated`.
    pub terminated: bool,
    /// Gymnasium's `truncated`.
    pub truncated: bool,
    /// A demonstration step.
    pub is_demo: bool,
}

impl<'a> TransitionView<'a> {
    /// The view of an already validated transition (s in full).
    pub fn of(t: &'a Transition) -> Self {
        TransitionView {
            depth: Some(&t.observation.depth),
            state: t.observation.state,
            action: t.action,
            reward: t.reward,
            next_depth: &t.next_observation.depth,
            next_state: t.next_observation.state,
            terminated: t.terminated,
            truncated: t.truncated,
            is_demo: t.is_demo,
        }
    }
}

impl Transition {
    /// Checks every invariant a stored transition must hold; the error names the first bad field.
    pub fn validate(&self) -> Result<(), InvalidField> {
        self.observation.validate_depth("observation")?;
        self.next_observation.validate_depth("next_observation")?;
        validate_fields(&self.observation.state, &self.action, self.reward, &self.next_observation.state, self.terminated, self.truncated)
    }
}

impl Transition {
    /// A 64-bit fingerprint of the transition's content (see [`transition_digest`]).
    pub fn digest(&self) -> u64 {
        transition_digest(
            &self.observation.depth,
            &self.observation.state,
            &self.action,
            self.reward,
            &self.next_observation.depth,
            &self.next_observation.state,
            self.terminated,
            self.truncated,
            self.is_demo,
        )
    }
}

/// A 64-bit fingerprint of a transition given by its parts: FNV-1a over both frames, both
/// states, the action, the reward (as their little-endian bits) and the three flags. Equal
/// transitions have equal digests on every machine and in every process, so an actor's record of
/// what was acknowledged (its `--acked-log`) can be checked against what a replay server holds.
/// Not a cryptographic hash: it detects loss and duplication, not tampering.
#[allow(clippy::too_many_arguments)]
pub fn transition_digest(
    depth: &[u8],
    state: &[f32; STATE_DIM],
    action: &Action,
    reward: f32,
    next_depth: &[u8],
    next_state: &[f32; STATE_DIM],
    terminated: bool,
    truncated: bool,
    is_demo: bool,
) -> u64 {
    const OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
    const PRIME: u64 = 0x0000_0100_0000_01b3;
    let mut h = OFFSET;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            h = (h ^ u64::from(b)).wrapping_mul(PRIME);
        }
    };
    eat(depth);
    state.iter().chain(action).chain([&reward]).for_each(|x| eat(&x.to_bits().to_le_bytes()));
    eat(next_depth);
    next_state.iter().for_each(|x| eat(&x.to_bits().to_le_bytes()));
    eat(&[u8::from(terminated), u8::from(truncated), u8::from(is_demo)]);
    h
}

/// The checks of [`Transition::validate`] on everything but the depth frames, for an intake
/// whose layout fixes the frames' length and that reads them in place.
pub fn validate_fields(
    state: &[f32; STATE_DIM],
    action: &Action,
    reward: f32,
    next_state: &[f32; STATE_DIM],
    terminated: bool,
    truncated: bool,
) -> Result<(), InvalidField> {
    check_state("observation.state", state)?;
    check_finite("action", action)?;
    if let Some((i, a)) = action.iter().enumerate().find(|(_, a)| !(-1.0..=1.0).contains(*a)) {
        return Err(InvalidField::new("action", format!("entry {i} is {a}, outside [-1, 1]")));
    }
    check_finite("reward", &[reward])?;
    if reward.abs() > MAX_ABS_REWARD {
        return Err(InvalidField::new("reward", format!("{reward} is beyond ±{MAX_ABS_REWARD} (MAX_ABS_REWARD)")));
    }
    check_state("next_observation.state", next_state)?;
    if terminated && truncated {
        return Err(InvalidField::new("truncated", "a step cannot be both terminated and truncated"));
    }
    Ok(())
}

/// Finite and within ±[`MAX_ABS_STATE`].
fn check_state(field: &str, state: &[f32; STATE_DIM]) -> Result<(), InvalidField> {
    check_finite(field, state)?;
    if let Some((i, x)) = state.iter().enumerate().find(|(_, x)| x.abs() > MAX_ABS_STATE) {
        return Err(InvalidField::new(field, format!("entry {i} is {x}, beyond ±{MAX_ABS_STATE} (MAX_ABS_STATE)")));
    }
    Ok(())
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum EpisodeOutcome {
    /// Reached within the success radius of the goal.
    Success,
    /// Touched an obstacle or the ground, or left the workspace.
    Crash,
    /// Cut by the step limit.
    Timeout,
}

impl EpisodeOutcome {
    /// Lower-case name, as printed in tables and logs.
    pub fn as_str(self) -> &'static str {
        match self {
            EpisodeOutcome::Success => "success",
            EpisodeOutcome::Crash => "crash",
            EpisodeOutcome::Timeout => "timeout",
        }
    }
}

impl serde::Serialize for EpisodeOutcome {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.as_str())
    }
}

impl<'de> serde::Deserialize<'de> for EpisodeOutcome {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let name = String::deserialize(d)?;
        [EpisodeOutcome::Success, EpisodeOutcome::Crash, EpisodeOutcome::Timeout]
            .into_iter()
            .find(|o| o.as_str() == name)
            .ok_or_else(|| serde::de::Error::custom(format!("unknown episode outcome {name:?} (expected success, crash or timeout)")))
    }
}

impl fmt::Display for EpisodeOutcome {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A sampled mini-batch in columnar layout, ready to become tensors without copying per item.
///
/// Entry `k` of a field with per-item size `d` is `field[k * d..(k + 1) * d]`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SampleBatch {
    /// `len * DEPTH_FRAME_BYTES` bytes of s depth frames.
    pub depth: Vec<u8>,
    /// `len * DEPTH_FRAME_BYTES` bytes of s' depth frames.
    pub next_depth: Vec<u8>,
    /// `len * STATE_DIM` floats.
    pub state: Vec<f32>,
    /// `len * STATE_DIM` floats.
    pub next_state: Vec<f32>,
    /// `len * ACTION_DIM` floats.
    pub action: Vec<f32>,
    /// `len` floats.
    pub reward: Vec<f32>,
    /// `len` flags.
    pub terminated: Vec<bool>,
    /// `len` flags.
    pub truncated: Vec<bool>,
    /// `len` flags.
    pub is_demo: Vec<bool>,
    /// Empty, or `len` lower bounds of Q(s, a): the discounted return of the rest of a
    /// demonstration episode that ended in termination, −∞ for every other row (see the
    /// replay server's `sample_with_demo_share`).
    pub return_bound: Vec<f32>,
}

impl SampleBatch {
    /// An empty batch with room for `capacity` transitions.
    pub fn with_capacity(capacity: usize) -> Self {
        SampleBatch {
            depth: Vec::with_capacity(capacity * DEPTH_FRAME_BYTES),
            next_depth: Vec::with_capacity(capacity * DEPTH_FRAME_BYTES),
            state: Vec::with_capacity(capacity * STATE_DIM),
            next_state: Vec::with_capacity(capacity * STATE_DIM),
            action: Vec::with_capacity(capacity * ACTION_DIM),
            reward: Vec::with_capacity(capacity),
            terminated: Vec::with_capacity(capacity),
            truncated: Vec::with_capacity(capacity),
            is_demo: Vec::with_capacity(capacity),
            return_bound: Vec::new(),
        }
    }

    /// Number of transitions in the batch.
    pub fn len(&self) -> usize {
        self.reward.len()
    }

    /// True when the batch holds no transition.
    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }

    /// Appends one transition given by its parts (the replay server stores frames separately).
    #[allow(clippy::too_many_arguments)]
    pub fn push_parts(
        &mut self,
        depth: &[u8],
        state: &[f32; STATE_DIM],
        action: &Action,
        reward: f32,
        next_depth: &[u8],
        next_state: &[f32; STATE_DIM],
        terminated: bool,
        truncated: bool,
        is_demo: bool,
    ) {
        self.depth.extend_from_slice(depth);
        self.next_depth.extend_from_slice(next_depth);
        self.state.extend_from_slice(state);
        self.next_state.extend_from_slice(next_state);
        self.action.extend_from_slice(action);
        self.reward.push(reward);
        self.terminated.push(terminated);
        self.truncated.push(truncated);
        self.is_demo.push(is_demo);
    }

    /// Appends one transition.
    pub fn push(&mut self, t: &Transition) {
        self.push_parts(
            &t.observation.depth,
            &t.observation.state,
            &t.action,
            t.reward,
            &t.next_observation.depth,
            &t.next_observation.state,
            t.terminated,
            t.truncated,
            t.is_demo,
        );
    }

    /// Transition `k` as an owned value.
    ///
    /// # Panics
    /// If `k >= self.len()`.
    pub fn get(&self, k: usize) -> Transition {
        let frame = k * DEPTH_FRAME_BYTES..(k + 1) * DEPTH_FRAME_BYTES;
        let state = k * STATE_DIM..(k + 1) * STATE_DIM;
        let action = k * ACTION_DIM..(k + 1) * ACTION_DIM;
        Transition {
            observation: Observation {
                depth: self.depth[frame.clone()].to_vec(),
                state: self.state[state.clone()].try_into().expect("state slice has STATE_DIM entries"),
            },
            action: self.action[action].try_into().expect("action slice has ACTION_DIM entries"),
            reward: self.reward[k],
            next_observation: Observation {
                depth: self.next_depth[frame].to_vec(),
                state: self.next_state[state].try_into().expect("state slice has STATE_DIM entries"),
            },
            terminated: self.terminated[k],
            truncated: self.truncated[k],
            is_demo: self.is_demo[k],
        }
    }

    /// Checks that every column has the length `len()` implies and every value is valid.
    pub fn validate(&self) -> Result<(), InvalidField> {
        let n = self.len();
        let expect = |field: &str, got: usize, per_item: usize| {
            if got == n * per_item {
                Ok(())
            } else {
                Err(InvalidField::new(field, format!("expected {} entries for {n} transitions, got {got}", n * per_item)))
            }
        };
        expect("depth", self.depth.len(), DEPTH_FRAME_BYTES)?;
        expect("next_depth", self.next_depth.len(), DEPTH_FRAME_BYTES)?;
        expect("state", self.state.len(), STATE_DIM)?;
        expect("next_state", self.next_state.len(), STATE_DIM)?;
        expect("action", self.action.len(), ACTION_DIM)?;
        expect("terminated", self.terminated.len(), 1)?;
        expect("truncated", self.truncated.len(), 1)?;
        expect("is_demo", self.is_demo.len(), 1)?;
        if !self.return_bound.is_empty() {
            expect("return_bound", self.return_bound.len(), 1)?;
            if let Some((i, b)) = self.return_bound.iter().enumerate().find(|(_, b)| !(b.is_finite() || **b == f32::NEG_INFINITY)) {
                return Err(InvalidField::new("return_bound", format!("entry {i} is {b}, neither a finite number nor -inf")));
            }
        }
        check_finite("state", &self.state)?;
        check_finite("next_state", &self.next_state)?;
        check_finite("action", &self.action)?;
        check_finite("reward", &self.reward)?;
        if let Some((i, a)) = self.action.iter().enumerate().find(|(_, a)| !(-1.0..=1.0).contains(*a)) {
            return Err(InvalidField::new("action", format!("entry {i} is {a}, outside [-1, 1]")));
        }
        Ok(())
    }
}

/// A value that breaks an invariant; `field` is the dotted path of the offending field.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{field}: {reason}")]
pub struct InvalidField {
    /// Dotted path of the field, e.g. `transitions[3].action`.
    pub field: String,
    /// What is wrong with it, in lower case.
    pub reason: String,
}

impl InvalidField {
    /// A new error for `field`.
    pub fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        InvalidField { field: field.into(), reason: reason.into() }
    }

    /// The same error with `prefix.` put in front of the field path.
    pub fn within(mut self, prefix: &str) -> Self {
        self.field = format!("{prefix}.{}", self.field);
        self
    }
}

fn check_finite(field: &str, values: &[f32]) -> Result<(), InvalidField> {
    match values.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        Some((i, v)) => Err(InvalidField::new(field, format!("entry {i} is {v}, not a finite number"))),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_transition() -> Transition {
        Transition {
            observation: Observation { depth: vec![7; DEPTH_FRAME_BYTES], state: [0.1; STATE_DIM] },
            action: [0.5, -0.5, 1.0],
            reward: -0.3,
            next_observation: Observation { depth: vec![9; DEPTH_FRAME_BYTES], state: [0.2; STATE_DIM] },
            terminated: false,
            truncated: true,
            is_demo: true,
        }
    }

    fn field_of(t: Transition) -> String {
        t.validate().expect_err("transition should be rejected").field
    }

    #[test]
    fn a_well_formed_transition_is_valid() {
        sample_transition().validate().unwrap();
    }

    #[test]
    fn each_invariant_names_its_field() {
        let mut t = sample_transition();
        t.observation.depth.pop();
        assert_eq!(field_of(t), "observation.depth");

        let mut t = sample_transition();
        t.next_observation.state[2] = f32::NAN;
        assert_eq!(field_of(t), "next_observation.state");

        let mut t = sample_transition();
        t.action[1] = 1.5;
        assert_eq!(field_of(t), "action");

        let mut t = sample_transition();
        t.action[0] = f32::INFINITY;
        assert_eq!(field_of(t), "action");

        let mut t = sample_transition();
        t.reward = f32::NEG_INFINITY;
        assert_eq!(field_of(t), "reward");

        let mut t = sample_transition();
        t.terminated = true;
        assert_eq!(field_of(t), "truncated");
    }

    #[test]
    fn batch_round_trips_its_transitions() {
        let a = sample_transition();
        let mut b = sample_transition();
        b.reward = 10.0;
        b.terminated = true;
        b.truncated = false;
        let mut batch = SampleBatch::with_capacity(2);
        batch.push(&a);
        batch.push(&b);
        batch.validate().unwrap();
        assert_eq!(batch.len(), 2);
        assert_eq!(batch.get(0), a);
        assert_eq!(batch.get(1), b);
    }

    #[test]
    fn batch_with_ragged_columns_is_rejected() {
        let mut batch = SampleBatch::default();
        batch.push(&sample_transition());
        batch.next_state.pop();
        assert_eq!(batch.validate().unwrap_err().field, "next_state");
    }
}
