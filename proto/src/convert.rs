//! Conversions between `td3fd.v1` messages and the domain types, with validation.
//!
//! Outgoing conversions (`From<&Domain> for v1::Message`) cannot fail. Incoming ones
//! (`TryFrom<v1::Message> for Domain`) check every field and answer an [`InvalidField`] whose
//! `field` is the dotted path inside the message (`transitions[3].next_observation.depth`), so a
//! server can reject the request with `INVALID_ARGUMENT` before anything is stored.

use std::time::Duration;

use bytes::Bytes;
use contracts::{
    ACTION_DIM, DEPTH_FRAME_BYTES, DEPTH_HEIGHT, DEPTH_WIDTH, EpisodeOutcome, InvalidField, Observation, STATE_DIM, SampleBatch, Transition, TransitionView,
};

use crate::domain::{
    EpisodeReport, InsertAck, InsertBatch, MAX_ACTOR_ID_LEN, MAX_PREFETCH, MAX_SAMPLE_BATCH, MAX_TRANSITIONS_PER_INSERT, PolicyWeights, SampleSpec,
    SampleStreamSpec,
};
use crate::v1;

/// Algorithms a learner can run; policy updates name one of them.
pub const ALGORITHMS: [&str; 3] = ["td3fd", "td3", "bc"];

// ---------------------------------------------------------------------------------------------
// Observations and transitions
// ---------------------------------------------------------------------------------------------

impl From<Observation> for v1::Observation {
    /// The frame moves into the message (no copy).
    fn from(o: Observation) -> Self {
        v1::Observation { depth: Bytes::from(o.depth), width: DEPTH_WIDTH as u32, height: DEPTH_HEIGHT as u32, state: o.state.to_vec() }
    }
}

impl From<&Observation> for v1::Observation {
    fn from(o: &Observation) -> Self {
        o.clone().into()
    }
}

/// Checks an observation that sits at `field` inside its message; its frame stays in the
/// message.
fn check_observation<'a>(o: Option<&'a v1::Observation>, field: &str) -> Result<(&'a [u8], [f32; STATE_DIM]), InvalidField> {
    let o = o.ok_or_else(|| InvalidField::new(field, "missing"))?;
    if o.width as usize != DEPTH_WIDTH || o.height as usize != DEPTH_HEIGHT {
        return Err(InvalidField::new(format!("{field}.width"), format!("camera is {}x{}, this cluster uses {DEPTH_WIDTH}x{DEPTH_HEIGHT}", o.width, o.height)));
    }
    if o.depth.len() != DEPTH_FRAME_BYTES {
        return Err(InvalidField::new(
            format!("{field}.depth"),
            format!("expected {DEPTH_FRAME_BYTES} bytes ({DEPTH_WIDTH}x{DEPTH_HEIGHT}), got {}", o.depth.len()),
        ));
    }
    Ok((&o.depth, fixed::<STATE_DIM>(&o.state, &format!("{field}.state"))?))
}

/// Checks one wire transition; `previous` is the checked transition before it in its request
/// (`None` for the first or a lone one), whose s' a chained transition takes as its s.
fn check_transition<'a>(t: &'a v1::Transition, previous: Option<&TransitionView<'a>>) -> Result<TransitionView<'a>, InvalidField> {
    let (depth, state) = if t.observation_is_previous_next {
        if t.observation.is_some() {
            return Err(InvalidField::new("observation", "must be left out when observation_is_previous_next is set"));
        }
        let previous = previous.ok_or_else(|| InvalidField::new("observation_is_previous_next", "the first transition of a request has no previous one"))?;
        (None, previous.next_state)
    } else {
        let (depth, state) = check_observation(t.observation.as_ref(), "observation")?;
        (Some(depth), state)
    };
    let action = fixed::<ACTION_DIM>(&t.action, "action")?;
    let (next_depth, next_state) = check_observation(t.next_observation.as_ref(), "next_observation")?;
    contracts::validate_fields(&state, &action, t.reward, &next_state, t.terminated, t.truncated)?;
    Ok(TransitionView { depth, state, action, reward: t.reward, next_depth, next_state, terminated: t.terminated, truncated: t.truncated, is_demo: t.is_demo })
}

/// Checks an insert request — actor id, batch size, every transition — without copying a frame.
/// The error names the first bad field (`transitions[3].next_observation.depth`).
pub fn check_insert_request(r: &v1::InsertRequest) -> Result<Vec<TransitionView<'_>>, InvalidField> {
    validate_actor_id(&r.actor_id)?;
    if r.transitions.is_empty() {
        return Err(InvalidField::new("transitions", "empty batch"));
    }
    if r.transitions.len() > MAX_TRANSITIONS_PER_INSERT {
        return Err(InvalidField::new("transitions", format!("{} transitions, at most {MAX_TRANSITIONS_PER_INSERT} per request", r.transitions.len())));
    }
    let mut checked: Vec<TransitionView<'_>> = Vec::with_capacity(r.transitions.len());
    for (i, t) in r.transitions.iter().enumerate() {
        let c = check_transition(t, checked.last()).map_err(|e| e.within(&format!("transitions[{i}]")))?;
        checked.push(c);
    }
    Ok(checked)
}

/// A checked transition as a domain one; `previous` is the transition before it (for a chained s).
fn transition_from_checked(c: &TransitionView<'_>, previous: Option<&Transition>) -> Transition {
    let observation = match (c.depth, previous) {
        (Some(depth), _) => Observation { depth: depth.to_vec(), state: c.state },
        (None, Some(p)) => p.next_observation.clone(),
        (None, None) => unreachable!("check_transition refuses a chained transition without a previous one"),
    };
    Transition {
        observation,
        action: c.action,
        reward: c.reward,
        next_observation: Observation { depth: c.next_depth.to_vec(), state: c.next_state },
        terminated: c.terminated,
        truncated: c.truncated,
        is_demo: c.is_demo,
    }
}

impl From<&Transition> for v1::Transition {
    fn from(t: &Transition) -> Self {
        transition_to_wire(t.clone(), false)
    }
}

/// The wire form, frames moved in; `chained` leaves s out (it is the previous transition's s').
fn transition_to_wire(t: Transition, chained: bool) -> v1::Transition {
    v1::Transition {
        observation: (!chained).then(|| t.observation.into()),
        action: t.action.to_vec(),
        reward: t.reward,
        next_observation: Some(t.next_observation.into()),
        terminated: t.terminated,
        truncated: t.truncated,
        is_demo: t.is_demo,
        observation_is_previous_next: chained,
    }
}

impl TryFrom<v1::Transition> for Transition {
    type Error = InvalidField;

    fn try_from(t: v1::Transition) -> Result<Self, InvalidField> {
        Ok(transition_from_checked(&check_transition(&t, None)?, None))
    }
}

// ---------------------------------------------------------------------------------------------
// Insert
// ---------------------------------------------------------------------------------------------

impl From<InsertBatch> for v1::InsertRequest {
    /// Consecutive steps of an episode send their shared frame once
    /// (`observation_is_previous_next`); the frames move into the message (no copy).
    fn from(b: InsertBatch) -> Self {
        let mut transitions: Vec<v1::Transition> = Vec::with_capacity(b.transitions.len());
        for t in b.transitions {
            let chained = transitions
                .last()
                .and_then(|p| p.next_observation.as_ref())
                .is_some_and(|p| *p.depth == *t.observation.depth && p.state == t.observation.state);
            transitions.push(transition_to_wire(t, chained));
        }
        v1::InsertRequest { actor_id: b.actor_id, sequence: b.sequence, transitions, policy_version: b.policy_version, incarnation: b.incarnation }
    }
}

impl From<&InsertBatch> for v1::InsertRequest {
    fn from(b: &InsertBatch) -> Self {
        b.clone().into()
    }
}

impl TryFrom<v1::InsertRequest> for InsertBatch {
    type Error = InvalidField;

    /// [`check_insert_request`], then copies the frames out (a server stores straight from the
    /// checked form instead).
    fn try_from(r: v1::InsertRequest) -> Result<Self, InvalidField> {
        let checked = check_insert_request(&r)?;
        let mut transitions: Vec<Transition> = Vec::with_capacity(checked.len());
        for c in &checked {
            let t = transition_from_checked(c, transitions.last());
            transitions.push(t);
        }
        Ok(InsertBatch { actor_id: r.actor_id, incarnation: r.incarnation, sequence: r.sequence, policy_version: r.policy_version, transitions })
    }
}

/// The wire form of an acknowledgement for `actor_id`.
pub fn insert_ack_to_wire(actor_id: &str, ack: InsertAck) -> v1::InsertAck {
    v1::InsertAck { actor_id: actor_id.to_owned(), acked_sequence: ack.acked_sequence, stored: ack.stored, duplicate: ack.duplicate }
}

impl From<v1::InsertAck> for InsertAck {
    fn from(a: v1::InsertAck) -> Self {
        InsertAck { acked_sequence: a.acked_sequence, stored: a.stored, duplicate: a.duplicate }
    }
}

/// Checks an actor identity: non-empty, at most [`MAX_ACTOR_ID_LEN`] bytes of `[A-Za-z0-9._:-]`.
pub fn validate_actor_id(id: &str) -> Result<(), InvalidField> {
    if id.is_empty() {
        return Err(InvalidField::new("actor_id", "empty"));
    }
    if id.len() > MAX_ACTOR_ID_LEN {
        return Err(InvalidField::new("actor_id", format!("{} bytes, at most {MAX_ACTOR_ID_LEN}", id.len())));
    }
    if let Some(c) = id.chars().find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | ':' | '-'))) {
        return Err(InvalidField::new("actor_id", format!("character {c:?} not allowed (use [A-Za-z0-9._:-])")));
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Sampling
// ---------------------------------------------------------------------------------------------

impl From<SampleSpec> for v1::SampleRequest {
    fn from(s: SampleSpec) -> Self {
        v1::SampleRequest {
            batch_size: s.batch_size as u32,
            timeout_ms: s.timeout.map_or(0, |t| t.as_millis().clamp(1, u32::MAX as u128) as u32),
            imitation: s.imitation,
            demo_share: s.demo_share,
            return_discount: s.return_discount,
        }
    }
}

impl TryFrom<v1::SampleRequest> for SampleSpec {
    type Error = InvalidField;

    fn try_from(r: v1::SampleRequest) -> Result<Self, InvalidField> {
        Ok(SampleSpec {
            batch_size: validate_batch_size(r.batch_size)?,
            timeout: (r.timeout_ms > 0).then(|| Duration::from_millis(r.timeout_ms.into())),
            imitation: r.imitation,
            demo_share: validate_unit("demo_share", r.demo_share)?,
            return_discount: validate_unit("return_discount", r.return_discount)?,
        })
    }
}

impl From<SampleStreamSpec> for v1::SampleStreamRequest {
    fn from(s: SampleStreamSpec) -> Self {
        v1::SampleStreamRequest {
            batch_size: s.batch_size as u32,
            prefetch: s.prefetch as u32,
            max_batches: s.max_batches.unwrap_or(0),
            imitation: s.imitation,
            demo_share: s.demo_share,
            return_discount: s.return_discount,
        }
    }
}

impl TryFrom<v1::SampleStreamRequest> for SampleStreamSpec {
    type Error = InvalidField;

    fn try_from(r: v1::SampleStreamRequest) -> Result<Self, InvalidField> {
        let prefetch = r.prefetch.max(1) as usize;
        if prefetch > MAX_PREFETCH {
            return Err(InvalidField::new("prefetch", format!("{prefetch}, at most {MAX_PREFETCH}")));
        }
        Ok(SampleStreamSpec {
            batch_size: validate_batch_size(r.batch_size)?,
            prefetch,
            max_batches: (r.max_batches > 0).then_some(r.max_batches),
            imitation: r.imitation,
            demo_share: validate_unit("demo_share", r.demo_share)?,
            return_discount: validate_unit("return_discount", r.return_discount)?,
        })
    }
}

fn validate_unit(field: &str, value: f32) -> Result<f32, InvalidField> {
    if (0.0..=1.0).contains(&value) { Ok(value) } else { Err(InvalidField::new(field, format!("{value}, must be a number in [0, 1]"))) }
}

fn validate_batch_size(n: u32) -> Result<usize, InvalidField> {
    match n as usize {
        0 => Err(InvalidField::new("batch_size", "must be at least 1")),
        n if n > MAX_SAMPLE_BATCH => Err(InvalidField::new("batch_size", format!("{n}, at most {MAX_SAMPLE_BATCH}"))),
        n => Ok(n),
    }
}

impl From<&SampleBatch> for v1::SampleBatch {
    fn from(b: &SampleBatch) -> Self {
        let flags = |v: &[bool]| Bytes::from(v.iter().map(|&f| u8::from(f)).collect::<Vec<u8>>());
        v1::SampleBatch {
            batch_size: b.len() as u32,
            depth_width: DEPTH_WIDTH as u32,
            depth_height: DEPTH_HEIGHT as u32,
            depth: Bytes::copy_from_slice(&b.depth),
            next_depth: Bytes::copy_from_slice(&b.next_depth),
            state: b.state.clone(),
            next_state: b.next_state.clone(),
            action: b.action.clone(),
            reward: b.reward.clone(),
            terminated: flags(&b.terminated),
            truncated: flags(&b.truncated),
            is_demo: flags(&b.is_demo),
            return_bound: b.return_bound.clone(),
        }
    }
}

impl TryFrom<v1::SampleBatch> for SampleBatch {
    type Error = InvalidField;

    fn try_from(b: v1::SampleBatch) -> Result<Self, InvalidField> {
        if b.depth_width as usize != DEPTH_WIDTH || b.depth_height as usize != DEPTH_HEIGHT {
            return Err(InvalidField::new(
                "depth_width",
                format!("camera is {}x{}, this cluster uses {DEPTH_WIDTH}x{DEPTH_HEIGHT}", b.depth_width, b.depth_height),
            ));
        }
        let n = b.batch_size as usize;
        if b.reward.len() != n {
            return Err(InvalidField::new("reward", format!("{} entries for batch_size {n}", b.reward.len())));
        }
        let batch = SampleBatch {
            depth: b.depth.into(),
            next_depth: b.next_depth.into(),
            state: b.state,
            next_state: b.next_state,
            action: b.action,
            reward: b.reward,
            terminated: flags_from_wire(&b.terminated, "terminated")?,
            truncated: flags_from_wire(&b.truncated, "truncated")?,
            is_demo: flags_from_wire(&b.is_demo, "is_demo")?,
            return_bound: b.return_bound,
        };
        batch.validate()?;
        Ok(batch)
    }
}

fn flags_from_wire(bytes: &[u8], field: &str) -> Result<Vec<bool>, InvalidField> {
    bytes
        .iter()
        .enumerate()
        .map(|(i, &b)| match b {
            0 => Ok(false),
            1 => Ok(true),
            other => Err(InvalidField::new(field, format!("entry {i} is {other}, expected 0 or 1"))),
        })
        .collect()
}

// ---------------------------------------------------------------------------------------------
// Policy updates
// ---------------------------------------------------------------------------------------------

impl From<&PolicyWeights> for v1::PolicyUpdate {
    fn from(p: &PolicyWeights) -> Self {
        v1::PolicyUpdate {
            version: p.version,
            update_step: p.update_step,
            algorithm: p.algorithm.clone(),
            safetensors: p.safetensors.clone(),
            explore_randomly: p.explore_randomly,
        }
    }
}

impl TryFrom<v1::PolicyUpdate> for PolicyWeights {
    type Error = InvalidField;

    fn try_from(p: v1::PolicyUpdate) -> Result<Self, InvalidField> {
        if p.version == 0 {
            return Err(InvalidField::new("version", "must be at least 1"));
        }
        if !ALGORITHMS.contains(&p.algorithm.as_str()) {
            return Err(InvalidField::new("algorithm", format!("unknown algorithm {:?} (expected one of {})", p.algorithm, ALGORITHMS.join(", "))));
        }
        if p.explore_randomly {
            if !p.safetensors.is_empty() {
                return Err(InvalidField::new("safetensors", "must be empty when explore_randomly is set"));
            }
        } else if let Err(e) = safetensors::SafeTensors::deserialize(&p.safetensors) {
            return Err(InvalidField::new("safetensors", format!("not a safetensors payload: {e:?}")));
        }
        Ok(PolicyWeights {
            version: p.version,
            update_step: p.update_step,
            algorithm: p.algorithm,
            safetensors: p.safetensors,
            explore_randomly: p.explore_randomly,
        })
    }
}

// ---------------------------------------------------------------------------------------------
// Episode reports
// ---------------------------------------------------------------------------------------------

impl From<EpisodeOutcome> for v1::EpisodeOutcome {
    fn from(o: EpisodeOutcome) -> Self {
        match o {
            EpisodeOutcome::Success => v1::EpisodeOutcome::Success,
            EpisodeOutcome::Crash => v1::EpisodeOutcome::Crash,
            EpisodeOutcome::Timeout => v1::EpisodeOutcome::Timeout,
        }
    }
}

impl From<&EpisodeReport> for v1::EpisodeReport {
    fn from(e: &EpisodeReport) -> Self {
        v1::EpisodeReport {
            actor_id: e.actor_id.clone(),
            policy_version: e.policy_version,
            seed: e.seed,
            outcome: v1::EpisodeOutcome::from(e.outcome) as i32,
            total_reward: e.total_reward,
            steps: e.steps,
            path_length: e.path_length,
        }
    }
}

impl TryFrom<v1::EpisodeReport> for EpisodeReport {
    type Error = InvalidField;

    fn try_from(e: v1::EpisodeReport) -> Result<Self, InvalidField> {
        validate_actor_id(&e.actor_id)?;
        let outcome = match v1::EpisodeOutcome::try_from(e.outcome) {
            Ok(v1::EpisodeOutcome::Success) => EpisodeOutcome::Success,
            Ok(v1::EpisodeOutcome::Crash) => EpisodeOutcome::Crash,
            Ok(v1::EpisodeOutcome::Timeout) => EpisodeOutcome::Timeout,
            Ok(v1::EpisodeOutcome::Unspecified) | Err(_) => {
                return Err(InvalidField::new("outcome", format!("unknown outcome {} (expected 1, 2 or 3)", e.outcome)));
            }
        };
        if !e.total_reward.is_finite() {
            return Err(InvalidField::new("total_reward", format!("{} is not a finite number", e.total_reward)));
        }
        if !(e.path_length.is_finite() && e.path_length >= 0.0) {
            return Err(InvalidField::new("path_length", format!("{} is not a finite length", e.path_length)));
        }
        Ok(EpisodeReport {
            actor_id: e.actor_id,
            policy_version: e.policy_version,
            seed: e.seed,
            outcome,
            total_reward: e.total_reward,
            steps: e.steps,
            path_length: e.path_length,
        })
    }
}

/// Decodes a list of episode reports; errors name the entry (`episodes[2].outcome`).
pub fn episode_reports_from_wire(r: v1::ReportEpisodesRequest) -> Result<Vec<EpisodeReport>, InvalidField> {
    if r.episodes.len() > crate::domain::MAX_EPISODES_PER_REPORT {
        return Err(InvalidField::new("episodes", format!("{} reports, at most {} per request", r.episodes.len(), crate::domain::MAX_EPISODES_PER_REPORT)));
    }
    r.episodes.into_iter().enumerate().map(|(i, e)| EpisodeReport::try_from(e).map_err(|err| err.within(&format!("episodes[{i}]")))).collect()
}

fn fixed<const N: usize>(v: &[f32], field: &str) -> Result<[f32; N], InvalidField> {
    v.try_into().map_err(|_| InvalidField::new(field, format!("expected {N} floats, got {}", v.len())))
}

#[cfg(test)]
mod tests {
    use prost::Message;

    use super::*;

    fn obs(fill: u8, s: f32) -> Observation {
        Observation { depth: (0..DEPTH_FRAME_BYTES).map(|i| (i as u8).wrapping_add(fill)).collect(), state: [s; STATE_DIM] }
    }

    fn transition(k: u8) -> Transition {
        Transition {
            observation: obs(k, 0.25),
            action: [1.0, -1.0, 0.125 * f32::from(k % 8)],
            reward: -0.1 * f32::from(k),
            next_observation: obs(k + 1, -0.5),
            terminated: k % 3 == 1,
            truncated: k % 3 == 2,
            is_demo: k.is_multiple_of(2),
        }
    }

    fn insert_batch() -> InsertBatch {
        InsertBatch { actor_id: "actor-7".into(), incarnation: 7, sequence: 42, policy_version: 3, transitions: (0..5).map(transition).collect() }
    }

    /// Encodes to bytes and decodes again, as the network would.
    fn through_wire<M: Message + Default>(m: M) -> M {
        M::decode(m.encode_to_vec().as_slice()).expect("decodes what it encoded")
    }

    fn rejected_field<T, W>(w: W) -> String
    where
        T: TryFrom<W, Error = InvalidField> + std::fmt::Debug,
    {
        T::try_from(w).expect_err("should be rejected").field
    }

    fn safetensors_payload() -> Bytes {
        let data: Vec<u8> = [1.0f32, 2.0, 3.0].iter().flat_map(|f| f.to_le_bytes()).collect();
        let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![3], &data).unwrap();
        Bytes::from(safetensors::serialize([("actor.head.weight", view)], &None).unwrap())
    }

    // --- round trips ------------------------------------------------------------------------

    #[test]
    fn transition_round_trip() {
        for k in 0..6 {
            let t = transition(k);
            assert_eq!(Transition::try_from(through_wire(v1::Transition::from(&t))).unwrap(), t);
        }
    }

    #[test]
    fn insert_batch_round_trip() {
        let b = insert_batch();
        assert_eq!(InsertBatch::try_from(through_wire(v1::InsertRequest::from(&b))).unwrap(), b);
    }

    #[test]
    fn chained_steps_send_each_frame_once() {
        let first = transition(0);
        let mut second = transition(1);
        second.observation = first.next_observation.clone();
        let b = InsertBatch { actor_id: "a".into(), incarnation: 7, sequence: 1, policy_version: 0, transitions: vec![first, second] };
        let wire = v1::InsertRequest::from(&b);
        assert!(wire.transitions[1].observation.is_none() && wire.transitions[1].observation_is_previous_next);
        assert!(wire.transitions[0].observation.is_some());
        assert_eq!(InsertBatch::try_from(through_wire(wire)).unwrap(), b);
    }

    #[test]
    fn insert_ack_round_trip() {
        let ack = InsertAck { acked_sequence: 9, stored: 128, duplicate: false };
        let wire = through_wire(insert_ack_to_wire("actor-1", ack));
        assert_eq!(wire.actor_id, "actor-1");
        assert_eq!(InsertAck::from(wire), ack);
    }

    #[test]
    fn sample_requests_round_trip() {
        let s = SampleSpec { batch_size: 128, timeout: Some(Duration::from_millis(250)), imitation: true, demo_share: 0.25, return_discount: 0.99 };
        assert_eq!(SampleSpec::try_from(through_wire(v1::SampleRequest::from(s))).unwrap(), s);
        let s = SampleSpec { batch_size: 1, timeout: None, imitation: false, demo_share: 0.0, return_discount: 0.0 };
        assert_eq!(SampleSpec::try_from(through_wire(v1::SampleRequest::from(s))).unwrap(), s);
        let s = SampleStreamSpec { batch_size: 256, prefetch: 4, max_batches: Some(10), imitation: true, demo_share: 0.5, return_discount: 1.0 };
        assert_eq!(SampleStreamSpec::try_from(through_wire(v1::SampleStreamRequest::from(s))).unwrap(), s);
        let s = SampleStreamSpec { batch_size: 256, prefetch: 1, max_batches: None, imitation: false, demo_share: 0.0, return_discount: 0.0 };
        assert_eq!(SampleStreamSpec::try_from(through_wire(v1::SampleStreamRequest::from(s))).unwrap(), s);
    }

    #[test]
    fn sample_batch_round_trip() {
        let mut b = SampleBatch::with_capacity(4);
        (0..4).for_each(|k| b.push(&transition(k)));
        assert_eq!(SampleBatch::try_from(through_wire(v1::SampleBatch::from(&b))).unwrap(), b);
    }

    #[test]
    fn policy_update_round_trip() {
        let p = PolicyWeights { version: 5, update_step: 1000, algorithm: "td3fd".into(), safetensors: safetensors_payload(), explore_randomly: false };
        assert_eq!(PolicyWeights::try_from(through_wire(v1::PolicyUpdate::from(&p))).unwrap(), p);
    }

    #[test]
    fn episode_report_round_trip() {
        for outcome in [EpisodeOutcome::Success, EpisodeOutcome::Crash, EpisodeOutcome::Timeout] {
            let e = EpisodeReport { actor_id: "actor-0".into(), policy_version: 2, seed: 77, outcome, total_reward: 31.5, steps: 120, path_length: 44.0 };
            let request = v1::ReportEpisodesRequest { episodes: vec![(&e).into()] };
            assert_eq!(episode_reports_from_wire(through_wire(request)).unwrap(), vec![e]);
        }
    }

    #[test]
    fn status_messages_survive_the_wire() {
        // Output-only messages have no domain type; they still must encode and decode losslessly.
        let status = v1::LearnerStatus {
            phase: "reinforcement".into(),
            algorithm: "td3fd".into(),
            update_step: 6000,
            env_steps: 1000,
            bc_lambda: 0.8,
            episodes: Some(v1::EpisodeStats { window: 100, episodes: 10, success_rate: 0.5, ..Default::default() }),
            actors: vec![v1::ActorInfo { actor_id: "actor-0".into(), policy_version: 3, episodes: 4, last_seen_unix_ms: 1 }],
            ..Default::default()
        };
        assert_eq!(through_wire(status.clone()), status);
        let stats = v1::ReplayStats {
            size: 10,
            capacity: 50_000,
            rejects: vec![v1::RejectCount { reason: "transitions.action".into(), count: 2 }],
            rate_limiter: Some(v1::RateLimiterState { min_size_to_sample: 128, samples_per_insert: 1.0, ..Default::default() }),
            ..Default::default()
        };
        assert_eq!(through_wire(stats.clone()), stats);
        let snap = v1::SnapshotResponse { path: "/data/replay.snap".into(), transitions: 5, bytes: 100, duration_ms: 3 };
        assert_eq!(through_wire(snap.clone()), snap);
    }

    // --- rejections -------------------------------------------------------------------------

    /// Mutates a valid message into an invalid one.
    type Breaker<T> = Box<dyn Fn(&mut T)>;

    fn wire_insert() -> v1::InsertRequest {
        v1::InsertRequest::from(&insert_batch())
    }

    #[test]
    fn malformed_inserts_name_the_field() {
        let cases: Vec<(&str, Breaker<v1::InsertRequest>)> = vec![
            ("actor_id", Box::new(|r| r.actor_id.clear())),
            ("actor_id", Box::new(|r| r.actor_id = "x".repeat(MAX_ACTOR_ID_LEN + 1))),
            ("actor_id", Box::new(|r| r.actor_id = "actor 1".into())),
            ("transitions", Box::new(|r| r.transitions.clear())),
            (
                "transitions",
                Box::new(|r| {
                    let t = r.transitions[0].clone();
                    r.transitions = vec![t; MAX_TRANSITIONS_PER_INSERT + 1];
                }),
            ),
            ("transitions[2].observation", Box::new(|r| r.transitions[2].observation = None)),
            (
                "transitions[0].observation_is_previous_next",
                Box::new(|r| {
                    r.transitions[0].observation = None;
                    r.transitions[0].observation_is_previous_next = true;
                }),
            ),
            ("transitions[1].observation", Box::new(|r| r.transitions[1].observation_is_previous_next = true)),
            (
                "transitions[1].observation.depth",
                Box::new(|r| {
                    r.transitions[1].observation.as_mut().unwrap().depth = Bytes::from(vec![0u8; 10]);
                }),
            ),
            ("transitions[0].observation.width", Box::new(|r| r.transitions[0].observation.as_mut().unwrap().width = 64)),
            (
                "transitions[3].next_observation.depth",
                Box::new(|r| {
                    r.transitions[3].next_observation.as_mut().unwrap().depth = Bytes::new();
                }),
            ),
            ("transitions[0].observation.state", Box::new(|r| r.transitions[0].observation.as_mut().unwrap().state.pop().map(drop).unwrap())),
            ("transitions[4].observation.state", Box::new(|r| r.transitions[4].observation.as_mut().unwrap().state[0] = f32::NAN)),
            ("transitions[1].next_observation.state", Box::new(|r| r.transitions[1].next_observation.as_mut().unwrap().state[5] = f32::INFINITY)),
            ("transitions[0].action", Box::new(|r| r.transitions[0].action.push(0.0))),
            ("transitions[2].action", Box::new(|r| r.transitions[2].action[1] = -1.01)),
            ("transitions[2].action", Box::new(|r| r.transitions[2].action[0] = f32::NAN)),
            ("transitions[3].reward", Box::new(|r| r.transitions[3].reward = f32::NAN)),
            (
                "transitions[0].truncated",
                Box::new(|r| {
                    r.transitions[0].terminated = true;
                    r.transitions[0].truncated = true;
                }),
            ),
        ];
        for (field, break_it) in cases {
            let mut r = wire_insert();
            break_it(&mut r);
            assert_eq!(rejected_field::<InsertBatch, _>(r), field);
        }
    }

    #[test]
    fn malformed_sample_requests_name_the_field() {
        assert_eq!(rejected_field::<SampleSpec, _>(v1::SampleRequest { batch_size: 0, ..Default::default() }), "batch_size");
        let too_big = MAX_SAMPLE_BATCH as u32 + 1;
        assert_eq!(rejected_field::<SampleSpec, _>(v1::SampleRequest { batch_size: too_big, ..Default::default() }), "batch_size");
        let r = v1::SampleStreamRequest { batch_size: 128, prefetch: MAX_PREFETCH as u32 + 1, ..Default::default() };
        assert_eq!(rejected_field::<SampleStreamSpec, _>(r), "prefetch");
        for share in [-0.1, 1.5, f32::NAN, f32::INFINITY] {
            assert_eq!(rejected_field::<SampleSpec, _>(v1::SampleRequest { batch_size: 8, demo_share: share, ..Default::default() }), "demo_share");
            let r = v1::SampleStreamRequest { batch_size: 8, demo_share: share, ..Default::default() };
            assert_eq!(rejected_field::<SampleStreamSpec, _>(r), "demo_share");
            let r = v1::SampleStreamRequest { batch_size: 8, return_discount: share, ..Default::default() };
            assert_eq!(rejected_field::<SampleStreamSpec, _>(r), "return_discount");
        }
        let r = v1::SampleStreamRequest { batch_size: 0, prefetch: 2, ..Default::default() };
        assert_eq!(rejected_field::<SampleStreamSpec, _>(r), "batch_size");
    }

    #[test]
    fn malformed_sample_batches_name_the_field() {
        let mut b = SampleBatch::with_capacity(3);
        (0..3).for_each(|k| b.push(&transition(k)));
        let good = v1::SampleBatch::from(&b);
        let cases: Vec<(&str, Breaker<v1::SampleBatch>)> = vec![
            ("depth_width", Box::new(|w| w.depth_height = 60)),
            ("reward", Box::new(|w| w.batch_size = 4)),
            ("depth", Box::new(|w| w.depth = w.depth.slice(1..))),
            (
                "next_state",
                Box::new(|w| {
                    w.next_state.pop();
                }),
            ),
            ("action", Box::new(|w| w.action[4] = 2.0)),
            ("terminated", Box::new(|w| w.terminated = Bytes::from_static(&[0, 2, 0]))),
            ("is_demo", Box::new(|w| w.is_demo = Bytes::from_static(&[0, 1]))),
            ("reward", Box::new(|w| w.reward[0] = f32::INFINITY)),
        ];
        for (field, break_it) in cases {
            let mut w = good.clone();
            break_it(&mut w);
            assert_eq!(rejected_field::<SampleBatch, _>(w), field);
        }
    }

    #[test]
    fn malformed_policy_updates_name_the_field() {
        let good = v1::PolicyUpdate { version: 1, update_step: 0, algorithm: "bc".into(), safetensors: safetensors_payload(), explore_randomly: false };
        assert_eq!(rejected_field::<PolicyWeights, _>(v1::PolicyUpdate { version: 0, ..good.clone() }), "version");
        assert_eq!(rejected_field::<PolicyWeights, _>(v1::PolicyUpdate { algorithm: "ppo".into(), ..good.clone() }), "algorithm");
        let garbage = v1::PolicyUpdate { safetensors: Bytes::from_static(b"\x10\0\0\0\0\0\0\0not json"), ..good.clone() };
        assert_eq!(rejected_field::<PolicyWeights, _>(garbage), "safetensors");
        let random_with_weights = v1::PolicyUpdate { explore_randomly: true, ..good.clone() };
        assert_eq!(rejected_field::<PolicyWeights, _>(random_with_weights), "safetensors");
        PolicyWeights::try_from(v1::PolicyUpdate { explore_randomly: true, safetensors: Bytes::new(), ..good.clone() }).unwrap();
        PolicyWeights::try_from(good).unwrap();
    }

    #[test]
    fn malformed_episode_reports_name_the_field() {
        let good =
            v1::EpisodeReport { actor_id: "a".into(), outcome: v1::EpisodeOutcome::Crash as i32, total_reward: -3.0, path_length: 2.0, ..Default::default() };
        let cases: Vec<(&str, v1::EpisodeReport)> = vec![
            ("episodes[1].outcome", v1::EpisodeReport { outcome: 0, ..good.clone() }),
            ("episodes[1].outcome", v1::EpisodeReport { outcome: 9, ..good.clone() }),
            ("episodes[1].total_reward", v1::EpisodeReport { total_reward: f32::NAN, ..good.clone() }),
            ("episodes[1].path_length", v1::EpisodeReport { path_length: -1.0, ..good.clone() }),
            ("episodes[1].actor_id", v1::EpisodeReport { actor_id: String::new(), ..good.clone() }),
        ];
        for (field, bad) in cases {
            let r = v1::ReportEpisodesRequest { episodes: vec![good.clone(), bad] };
            assert_eq!(episode_reports_from_wire(r).unwrap_err().field, field);
        }
    }

    #[test]
    fn error_message_names_field_and_reason() {
        let mut r = wire_insert();
        r.transitions[2].action[1] = 1.5;
        let e = InsertBatch::try_from(r).unwrap_err();
        assert_eq!(e.to_string(), "transitions[2].action: entry 1 is 1.5, outside [-1, 1]");
    }

    #[test]
    fn the_largest_valid_requests_fit_the_decoding_limits() {
        use crate::domain::{MAX_EPISODES_PER_REPORT, MAX_INSERT_REQUEST_BYTES, MAX_LEARNER_REQUEST_BYTES};
        let observation =
            || Some(v1::Observation { depth: vec![255; DEPTH_FRAME_BYTES].into(), width: u32::MAX, height: u32::MAX, state: vec![f32::MAX; STATE_DIM] });
        let transition = v1::Transition {
            observation: observation(),
            action: vec![-1.0; ACTION_DIM],
            reward: f32::MAX,
            next_observation: observation(),
            terminated: true,
            truncated: true,
            is_demo: true,
            observation_is_previous_next: true,
        };
        let insert = v1::InsertRequest {
            actor_id: "a".repeat(MAX_ACTOR_ID_LEN),
            sequence: u64::MAX,
            transitions: vec![transition; MAX_TRANSITIONS_PER_INSERT],
            policy_version: u64::MAX,
            incarnation: u64::MAX,
        };
        assert!(insert.encoded_len() <= MAX_INSERT_REQUEST_BYTES, "{} > {MAX_INSERT_REQUEST_BYTES}", insert.encoded_len());
        let episode = v1::EpisodeReport {
            actor_id: "a".repeat(MAX_ACTOR_ID_LEN),
            policy_version: u64::MAX,
            seed: u64::MAX,
            outcome: i32::MIN,
            total_reward: f32::MAX,
            steps: u32::MAX,
            path_length: f32::MAX,
        };
        let report = v1::ReportEpisodesRequest { episodes: vec![episode; MAX_EPISODES_PER_REPORT] };
        assert!(report.encoded_len() <= MAX_LEARNER_REQUEST_BYTES, "{} > {MAX_LEARNER_REQUEST_BYTES}", report.encoded_len());
        assert!(episode_reports_from_wire(v1::ReportEpisodesRequest { episodes: vec![Default::default(); MAX_EPISODES_PER_REPORT + 1] }).is_err());
    }
}
