//! Reading a batch of the iceoryx2 intake: the layout of [`replay_client::shm`] (its module docs
//! draw it), validated in place, frames handed over where they are (inline in the batch, or in
//! a slot of the writer's arena, mapped through [`ServerArenas`]). Nothing from the bytes can
//! panic the server; a malformed batch is refused naming its first bad field.

use std::sync::Arc;

use contracts::{ACTION_DIM, DEPTH_FRAME_BYTES, InvalidField, STATE_DIM};
use replay_client::WriterKey;
use replay_client::shm::{CHAINED, DEPTH_IN_SLOT, HEADER, IS_DEMO, MAGIC, META, NEXT_IN_SLOT, SLOT_REF, ShmTransition, TERMINATED, TRUNCATED, VERSION, padded};

use crate::arena::{ArenaError, ServerArena, ServerArenas};

/// Where one frame of a batch being decoded is: inline in the batch's bytes, or in a slot
/// (already checked to exist) of the arena the batch names.
#[derive(Debug)]
pub enum FrameSource<'a> {
    /// The frame's bytes, inside the batch.
    Inline(&'a [u8]),
    /// A slot of the writer's arena, mapped by the server.
    Slot(&'a Arc<ServerArena>, u32),
}

/// One batch read out of shared memory and validated.
#[derive(Debug)]
pub struct DecodedBatch<F> {
    /// Writer incarnation.
    pub writer: WriterKey,
    /// Batch sequence within the incarnation.
    pub sequence: u64,
    /// Policy version the batch was collected with.
    pub policy_version: u64,
    /// The transitions, in order.
    pub transitions: Vec<ShmTransition<F>>,
}

/// Why a batch was not taken: refused for good, or not now.
#[derive(Debug, Clone, PartialEq)]
pub enum DecodeError {
    /// The batch is malformed; the field names the first bad part (answered with error 1: do
    /// not resend).
    Invalid(InvalidField),
    /// The batch may be fine but its arena cannot be mapped now (answered with error 2: the
    /// writer resends it).
    Unavailable(String),
}

impl From<InvalidField> for DecodeError {
    fn from(field: InvalidField) -> Self {
        DecodeError::Invalid(field)
    }
}

impl From<ArenaError> for DecodeError {
    fn from(e: ArenaError) -> Self {
        match e {
            ArenaError::Invalid(field) => DecodeError::Invalid(field),
            ArenaError::Unavailable(why) => DecodeError::Unavailable(why),
        }
    }
}

impl DecodeError {
    /// The bad field, for a malformed batch.
    pub fn invalid(&self) -> Option<&InvalidField> {
        match self {
            DecodeError::Invalid(field) => Some(field),
            DecodeError::Unavailable(_) => None,
        }
    }
}

impl std::fmt::Display for DecodeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DecodeError::Invalid(field) => field.fmt(f),
            DecodeError::Unavailable(why) => write!(f, "not taken for now: {why}"),
        }
    }
}

impl std::error::Error for DecodeError {}

/// Reads and validates a batch in the layout above. Each frame is handed to `frame` where it is
/// (inline bytes, or a slot of the batch's arena, opened through `arenas`), which makes the
/// caller's frame of it (the server keeps slots in place and copies inline frames once); a
/// chained s is a clone of the previous s'. The error names the first bad field, or says why
/// the batch's arena cannot be used now; nothing from the bytes can make it panic.
pub fn decode<F: Clone>(bytes: &[u8], arenas: &mut ServerArenas, mut frame: impl FnMut(FrameSource<'_>) -> F) -> Result<DecodedBatch<F>, DecodeError> {
    let take = |at: usize, n: usize| bytes.get(at..at + n).ok_or_else(|| InvalidField::new("batch", format!("truncated at byte {at} of {}", bytes.len())));
    if take(0, 4)? != MAGIC {
        return Err(InvalidField::new("batch", "not a td3fd shared-memory batch (bad magic)").into());
    }
    let u16_at = |at| take(at, 2).map(|b| u16::from_le_bytes([b[0], b[1]]));
    let u32_at = |at| take(at, 4).map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")));
    let u64_at = |at| take(at, 8).map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")));
    let version = u16_at(4)?;
    if version != VERSION {
        return Err(InvalidField::new("version", format!("layout version {version} is not {VERSION}")).into());
    }
    let id_len = u16_at(6)? as usize;
    let count = u32_at(8)? as usize;
    if count > proto::domain::MAX_TRANSITIONS_PER_INSERT {
        return Err(InvalidField::new("transitions", format!("{count} transitions, at most {}", proto::domain::MAX_TRANSITIONS_PER_INSERT)).into());
    }
    let arena_len = u16_at(12)? as usize;
    let sequence = u64_at(16)?;
    let policy_version = u64_at(24)?;
    let incarnation = u64_at(32)?;
    let actor_id = std::str::from_utf8(take(HEADER, id_len)?).map_err(|_| InvalidField::new("actor_id", "not UTF-8"))?.to_string();
    proto::convert::validate_actor_id(&actor_id)?;
    let mut at = HEADER + padded(id_len);
    let arena_name = std::str::from_utf8(take(at, arena_len)?).map_err(|_| InvalidField::new("arena", "not UTF-8"))?;
    if !arena_name.is_empty() && !replay_client::arena::is_arena_of(arena_name, &actor_id) {
        return Err(
            InvalidField::new("arena", format!("{arena_name:?} is not an arena of writer {actor_id:?}: a batch may name only its own writer's arena")).into()
        );
    }
    at += padded(arena_len);
    let mut arena = None;
    let mut records: Vec<ShmTransition<F>> = Vec::with_capacity(count);
    for i in 0..count {
        let field = |e: InvalidField| e.within(&format!("transitions[{i}]"));
        let meta = take(at, META).map_err(field)?;
        let flags = meta[0];
        let mut floats = [0f32; STATE_DIM + ACTION_DIM + 1 + STATE_DIM];
        for (v, b) in floats.iter_mut().zip(meta[4..].chunks_exact(4)) {
            *v = f32::from_le_bytes(b.try_into().expect("4 bytes"));
        }
        let state: [f32; STATE_DIM] = floats[..STATE_DIM].try_into().expect("state");
        let action: [f32; ACTION_DIM] = floats[STATE_DIM..STATE_DIM + ACTION_DIM].try_into().expect("action");
        let reward = floats[STATE_DIM + ACTION_DIM];
        let next_state: [f32; STATE_DIM] = floats[STATE_DIM + ACTION_DIM + 1..].try_into().expect("next state");
        let (terminated, truncated, is_demo) = (flags & TERMINATED != 0, flags & TRUNCATED != 0, flags & IS_DEMO != 0);
        contracts::validate_fields(&state, &action, reward, &next_state, terminated, truncated).map_err(field)?;
        if flags & CHAINED != 0 && flags & DEPTH_IN_SLOT != 0 {
            return Err(field(InvalidField::new("flags", "s both chained and in a slot")).into());
        }
        at += META;
        let mut read_frame = |in_slot: bool, name: &str| -> Result<F, DecodeError> {
            let within = |e: InvalidField| field(e.within(name));
            if !in_slot {
                let bytes = take(at, DEPTH_FRAME_BYTES).map_err(within)?;
                at += DEPTH_FRAME_BYTES;
                return Ok(frame(FrameSource::Inline(bytes)));
            }
            let slot = u32_at(at).map_err(within)?;
            at += SLOT_REF;
            if arena.is_none() {
                if arena_name.is_empty() {
                    return Err(within(InvalidField::new("slot", "a frame in a slot, but the batch names no arena")).into());
                }
                arena = Some(arenas.get(arena_name)?);
            }
            let a = arena.as_ref().expect("opened above");
            if slot >= a.slots() {
                return Err(within(InvalidField::new("slot", format!("slot {slot}, the arena has {}", a.slots()))).into());
            }
            Ok(frame(FrameSource::Slot(a, slot)))
        };
        let next_depth = read_frame(flags & NEXT_IN_SLOT != 0, "next_depth")?;
        let depth = if flags & CHAINED != 0 {
            records
                .last()
                .map(|p| p.next_depth.clone())
                .ok_or_else(|| field(InvalidField::new("flags", "chained to a previous transition, but this is the first")))?
        } else {
            read_frame(flags & DEPTH_IN_SLOT != 0, "depth")?
        };
        records.push(ShmTransition { depth, state, action, reward, next_depth, next_state, terminated, truncated, is_demo });
    }
    if at != bytes.len() {
        return Err(InvalidField::new("batch", format!("{} trailing bytes", bytes.len() - at)).into());
    }
    Ok(DecodedBatch { writer: WriterKey { actor_id, incarnation }, sequence, policy_version, transitions: records })
}

#[cfg(test)]
pub(crate) mod tests {
    use contracts::{Observation, Transition};
    use replay_client::arena::{ClientArena, FrameWriter};
    use replay_client::shm::{encode_batch, shm_transitions};

    use super::*;

    struct Fixture {
        dir: tempfile::TempDir,
        arena: Arc<ClientArena>,
    }

    fn fixture() -> Fixture {
        let dir = tempfile::tempdir().unwrap();
        let arena = ClientArena::create_in(dir.path(), "shm-actor", 16).unwrap();
        Fixture { dir, arena }
    }

    /// Three chained transitions with constant frames 0…3, the last one terminal: what the
    /// intake's tests send (here and in [`crate::shm`]).
    pub(crate) fn transitions() -> Vec<Transition> {
        let obs = |v: u8| Observation { depth: vec![v; DEPTH_FRAME_BYTES], state: [0.25; STATE_DIM] };
        let t = |k: u8| Transition {
            observation: obs(k),
            action: [0.5, -0.5, 0.0],
            reward: -0.1,
            next_observation: obs(k + 1),
            terminated: k == 2,
            truncated: false,
            is_demo: false,
        };
        vec![t(0), t(1), t(2)]
    }

    /// The batch's bytes with frames in slots of `arena` where it has any free, inline otherwise.
    fn encoded(arena: Option<&Arc<ClientArena>>) -> (Vec<u8>, Vec<ShmTransition>) {
        let t = shm_transitions(transitions(), || arena.and_then(|a| a.frame()).unwrap_or_else(FrameWriter::heap));
        (encode_batch(&WriterKey::new("shm-actor", 5), 42, 7, &t, arena), t)
    }

    /// Decodes with each frame copied out (and whether it was in a slot).
    fn decode_in(f: &Fixture, bytes: &[u8]) -> Result<DecodedBatch<(Vec<u8>, bool)>, InvalidField> {
        decode(bytes, &mut ServerArenas::new(f.dir.path(), 5), |source| match source {
            FrameSource::Inline(bytes) => (bytes.to_vec(), false),
            FrameSource::Slot(arena, slot) => (arena.frame(slot).to_vec(), true),
        })
        .map_err(|e| e.invalid().cloned().unwrap_or_else(|| panic!("not a refusal: {e}")))
    }

    fn as_transitions(batch: &DecodedBatch<(Vec<u8>, bool)>) -> Vec<Transition> {
        let obs = |frame: &(Vec<u8>, bool), state| Observation { depth: frame.0.clone(), state };
        batch
            .transitions
            .iter()
            .map(|t| Transition {
                observation: obs(&t.depth, t.state),
                action: t.action,
                reward: t.reward,
                next_observation: obs(&t.next_depth, t.next_state),
                terminated: t.terminated,
                truncated: t.truncated,
                is_demo: t.is_demo,
            })
            .collect()
    }

    #[test]
    fn a_batch_may_name_only_its_own_writers_arena() {
        let f = fixture();
        // Writer "intruder" names the arena of "shm-actor" (whose frames it could then make the
        // server store under its own name, and hold).
        let t = shm_transitions(transitions(), || f.arena.frame().unwrap_or_else(FrameWriter::heap));
        let bytes = encode_batch(&WriterKey::new("intruder", 5), 1, 0, &t, Some(&f.arena));
        let e = decode_in(&f, &bytes).unwrap_err();
        assert_eq!(e.field, "arena", "{e}");
        assert!(e.reason.contains("only its own writer's arena"), "{e}");
        // Nor an actor whose name is a prefix of the owner's.
        let other = ClientArena::create_in(f.dir.path(), "shm-actor.2", 4).unwrap();
        let t = shm_transitions(transitions(), || other.frame().unwrap_or_else(FrameWriter::heap));
        let bytes = encode_batch(&WriterKey::new("shm-actor", 5), 1, 0, &t, Some(&other));
        assert_eq!(decode_in(&f, &bytes).unwrap_err().field, "arena");
        // Its own arena is fine.
        let (bytes, _) = encoded(Some(&f.arena));
        decode_in(&f, &bytes).unwrap();
    }

    #[test]
    fn frames_in_slots_travel_by_number_and_chained_frames_once() {
        let f = fixture();
        let (buf, _sent) = encoded(Some(&f.arena));
        assert_eq!(buf.len(), HEADER + 16 + padded(f.arena.name().len()) + 3 * (META + SLOT_REF) + SLOT_REF, "4 frames, each an 8-byte slot number");
        let decoded = decode_in(&f, &buf).unwrap();
        assert_eq!((decoded.writer.actor_id.as_str(), decoded.writer.incarnation, decoded.sequence, decoded.policy_version), ("shm-actor", 5, 42, 7));
        assert_eq!(as_transitions(&decoded), transitions());
        assert!(decoded.transitions.iter().all(|t| t.depth.1 && t.next_depth.1), "every frame read from its slot");
    }

    #[test]
    fn frames_without_a_slot_travel_inline() {
        let f = fixture();
        let (buf, _) = encoded(None);
        assert_eq!(buf.len(), HEADER + 16 + 3 * (META + DEPTH_FRAME_BYTES) + DEPTH_FRAME_BYTES);
        let decoded = decode_in(&f, &buf).unwrap();
        assert_eq!(as_transitions(&decoded), transitions());
        assert!(decoded.transitions.iter().all(|t| !t.next_depth.1));
    }

    #[test]
    fn malformed_batches_name_the_field() {
        let f = fixture();
        let (buf, _held) = encoded(None);
        let decode = |bytes: &[u8]| decode_in(&f, bytes);
        assert_eq!(decode(&buf[..buf.len() - 1]).unwrap_err().field, "transitions[2].next_depth.batch");
        let mut bad = buf.clone();
        bad[0] = b'X';
        assert_eq!(decode(&bad).unwrap_err().field, "batch");
        let mut nan = buf.clone();
        let action_at = HEADER + 16 + 4 + 4 * STATE_DIM;
        nan[action_at..action_at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(decode(&nan).unwrap_err().field.starts_with("transitions[0].action"));

        let (slots, _held) = encoded(Some(&f.arena));
        let first_frame = HEADER + 16 + padded(f.arena.name().len()) + META;
        let mut out_of_range = slots.clone();
        out_of_range[first_frame..first_frame + 4].copy_from_slice(&16u32.to_le_bytes());
        let e = decode(&out_of_range).unwrap_err();
        assert_eq!(e.field, "transitions[0].next_depth.slot");
        assert!(e.reason.contains("slot 16, the arena has 16"), "{e}");
        let mut foreign = slots.clone();
        let name_at = HEADER + 16;
        foreign[name_at..name_at + 5].copy_from_slice(b"../..");
        assert_eq!(decode(&foreign).unwrap_err().field, "arena");
        let mut gone = slots.clone();
        let last = name_at + f.arena.name().len() - 1;
        gone[last] = if gone[last] == b'9' { b'8' } else { b'9' };
        let e = decode(&gone).unwrap_err();
        assert_eq!(e.field, "arena");
        assert!(e.reason.contains("opening"), "{e}");
        let mut both = slots.clone();
        let second_flags = first_frame + SLOT_REF + SLOT_REF;
        both[second_flags] |= DEPTH_IN_SLOT;
        assert_eq!(decode(&both).unwrap_err().field, "transitions[1].flags");
    }
}
