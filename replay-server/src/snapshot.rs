//! Replay snapshots: the whole buffer, its dedupe state and its counters in one checksummed file.
//!
//! Layout (little-endian):
//!
//! ```text
//! magic      8 bytes  "TD3FDRPL"
//! version    u32      2 (1 is still read: its writer table, keyed by actor id alone, is dropped)
//! length     u64      payload bytes
//! payload    ...      see `encode`
//! crc32      u32      CRC-32 of everything before it
//! ```
//!
//! Writing is atomic: the file is written to `<path>.tmp`, synced, and renamed over `<path>`, then
//! the directory is synced. A crash (or `kill -9`) at any point leaves the previous snapshot whole.
//! Reading checks magic, version, length and checksum before parsing, validates every field, and
//! builds a fresh buffer: a corrupt or foreign file is an error, never a half-loaded buffer.

use std::path::{Path, PathBuf};

use contracts::{ACTION_DIM, DEPTH_FRAME_BYTES, STATE_DIM};

use crate::buffer::{ReplayBuffer, StoredFields, WriterKey};

const MAGIC: &[u8; 8] = b"TD3FDRPL";
/// Snapshot format version this build writes (it also reads 1).
pub const VERSION: u32 = 2;

/// Why a snapshot could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum SnapshotError {
    /// The file system refused.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The file is not a snapshot this build can read.
    #[error("{path}: {message}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

/// What a snapshot holds besides the buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Counters {
    /// Rate-limiter inserts.
    pub limiter_inserts: u64,
    /// Rate-limiter samples.
    pub limiter_samples: u64,
    /// Batches sampled in total (imitation included).
    pub samples_total: u64,
    /// The write-ahead log position the snapshot holds everything up to (0: none).
    pub wal_lsn: u64,
}

/// Everything a snapshot holds, taken from the buffer under its lock (cheap: frames are shared,
/// not copied) so that encoding and writing happen after the lock is released.
#[derive(Debug)]
pub struct Exported {
    capacity: u64,
    pin_demos: bool,
    inserts_total: u64,
    duplicates_total: u64,
    writers: Vec<(WriterKey, u64)>,
    frames: Vec<std::sync::Arc<crate::buffer::Frame>>,
    transitions: Vec<crate::buffer::IndexedTransition>,
    counters: Counters,
}

impl Exported {
    /// Takes the contents of `buffer`.
    pub fn of(buffer: &ReplayBuffer, counters: Counters) -> Self {
        let (frames, transitions) = buffer.export();
        Exported {
            capacity: buffer.capacity() as u64,
            pin_demos: buffer.pins_demos(),
            inserts_total: buffer.inserts_total(),
            duplicates_total: buffer.duplicates_total(),
            writers: buffer.writer_sequences(),
            frames,
            transitions,
            counters,
        }
    }

    /// Transitions in the snapshot.
    pub fn len(&self) -> usize {
        self.transitions.len()
    }

    /// True when the snapshot holds no transition.
    pub fn is_empty(&self) -> bool {
        self.transitions.is_empty()
    }
}

/// Serialises an export.
pub fn encode(e: &Exported) -> Vec<u8> {
    let Exported { capacity, pin_demos, inserts_total, duplicates_total, writers, frames, transitions, counters } = e;
    let mut p = Vec::with_capacity(frames.len() * DEPTH_FRAME_BYTES + transitions.len() * 80 + 1024);
    put_u64(&mut p, *capacity);
    p.push(u8::from(*pin_demos));
    put_u64(&mut p, *inserts_total);
    put_u64(&mut p, *duplicates_total);
    put_u64(&mut p, counters.limiter_inserts);
    put_u64(&mut p, counters.limiter_samples);
    put_u64(&mut p, counters.samples_total);
    put_u64(&mut p, counters.wal_lsn);
    put_u32(&mut p, writers.len() as u32);
    for (w, seq) in writers {
        put_u32(&mut p, w.actor_id.len() as u32);
        p.extend_from_slice(w.actor_id.as_bytes());
        put_u64(&mut p, w.incarnation);
        put_u64(&mut p, *seq);
    }
    put_u32(&mut p, frames.len() as u32);
    for f in frames {
        p.extend_from_slice(f.bytes());
    }
    put_u32(&mut p, transitions.len() as u32);
    for (d, n, s) in transitions {
        put_u32(&mut p, *d);
        put_u32(&mut p, *n);
        s.state.iter().chain(&s.action).chain(std::iter::once(&s.reward)).chain(&s.next_state).for_each(|x| put_f32(&mut p, *x));
        p.push(u8::from(s.terminated) | (u8::from(s.truncated) << 1) | (u8::from(s.is_demo) << 2));
    }
    let mut out = Vec::with_capacity(p.len() + 24);
    out.extend_from_slice(MAGIC);
    put_u32(&mut out, VERSION);
    put_u64(&mut out, p.len() as u64);
    out.extend_from_slice(&p);
    let crc = crc32fast::hash(&out);
    put_u32(&mut out, crc);
    out
}

/// Writes a snapshot atomically; returns its size in bytes.
pub fn write(path: &Path, exported: &Exported) -> Result<u64, SnapshotError> {
    contracts::files::write_atomic(path, &encode(exported)).map_err(|source| SnapshotError::Io { path: path.to_owned(), source })
}

/// Where a snapshot is staged before its rename.
pub fn tmp_path(path: &Path) -> PathBuf {
    contracts::files::staging_path(path)
}

/// Reads a snapshot into a new buffer with the given capacity and pinning (the snapshot's own are
/// reported but the running configuration wins; at a smaller capacity the oldest go first).
pub fn read(path: &Path, capacity: usize, pin_demos: bool) -> Result<(ReplayBuffer, Counters), SnapshotError> {
    let bytes = std::fs::read(path).map_err(|source| SnapshotError::Io { path: path.to_owned(), source })?;
    decode(&bytes, capacity, pin_demos).map_err(|message| SnapshotError::Invalid { path: path.to_owned(), message })
}

/// Parses and validates a snapshot.
pub fn decode(bytes: &[u8], capacity: usize, pin_demos: bool) -> Result<(ReplayBuffer, Counters), String> {
    if bytes.len() < 24 || &bytes[..8] != MAGIC {
        return Err("not a td3fd replay snapshot (bad magic)".into());
    }
    let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
    if !(1..=VERSION).contains(&version) {
        return Err(format!("snapshot version {version} is not supported (this build reads 1 to {VERSION})"));
    }
    let len = u64::from_le_bytes(bytes[12..20].try_into().expect("8 bytes")) as usize;
    if bytes.len() != 20 + len + 4 {
        return Err(format!("truncated or padded: header says {} bytes, file has {}", 24 + len, bytes.len()));
    }
    let stored_crc = u32::from_le_bytes(bytes[20 + len..].try_into().expect("4 bytes"));
    if crc32fast::hash(&bytes[..20 + len]) != stored_crc {
        return Err("checksum mismatch: the file is corrupt".into());
    }
    let mut r = Reader { bytes: &bytes[20..20 + len], at: 0 };
    let _capacity = r.u64()?;
    let _pinned = r.u8()?;
    let inserts_total = r.u64()?;
    let duplicates_total = r.u64()?;
    let mut counters = Counters { limiter_inserts: r.u64()?, limiter_samples: r.u64()?, samples_total: r.u64()?, wal_lsn: 0 };
    if version >= 2 {
        counters.wal_lsn = r.u64()?;
    }
    let n_writers = r.u32()? as usize;
    let mut writers = Vec::with_capacity(n_writers.min(1 << 16));
    for _ in 0..n_writers {
        let n = r.u32()? as usize;
        let name = String::from_utf8(r.take(n)?.to_vec()).map_err(|_| "writer name is not UTF-8".to_string())?;
        let incarnation = if version >= 2 { r.u64()? } else { 0 };
        let sequence = r.u64()?;
        // Version 1 keyed writers by actor id alone (time-based sequences): no writer of this
        // build can continue one of those, so only the preload's entry is kept.
        if version >= 2 || name == crate::buffer::DEMO_WRITER {
            writers.push((WriterKey { actor_id: name, incarnation }, sequence));
        }
    }
    let n_frames = r.u32()? as usize;
    let frames: Vec<Vec<u8>> = (0..n_frames).map(|_| r.take(DEPTH_FRAME_BYTES).map(<[u8]>::to_vec)).collect::<Result<_, _>>()?;
    let n = r.u32()? as usize;
    let mut transitions = Vec::with_capacity(n.min(1 << 22));
    for k in 0..n {
        let d = r.u32()?;
        let nx = r.u32()?;
        if d as usize >= n_frames || nx as usize >= n_frames {
            return Err(format!("transition {k} names frame {} of {n_frames}", d.max(nx)));
        }
        let mut floats = [0f32; 2 * STATE_DIM + ACTION_DIM + 1];
        for f in &mut floats {
            *f = r.f32()?;
        }
        let flags = r.u8()?;
        let fields = StoredFields {
            state: floats[..STATE_DIM].try_into().expect("sized"),
            action: floats[STATE_DIM..STATE_DIM + ACTION_DIM].try_into().expect("sized"),
            reward: floats[STATE_DIM + ACTION_DIM],
            next_state: floats[STATE_DIM + ACTION_DIM + 1..].try_into().expect("sized"),
            terminated: flags & 1 != 0,
            truncated: flags & 2 != 0,
            is_demo: flags & 4 != 0,
        };
        if !floats.iter().all(|f| f.is_finite()) || fields.action.iter().any(|a| a.abs() > 1.0) || flags > 7 {
            return Err(format!("transition {k} has invalid values"));
        }
        transitions.push((d, nx, fields));
    }
    if r.at != r.bytes.len() {
        return Err(format!("{} trailing bytes after the last transition", r.bytes.len() - r.at));
    }
    let buffer = ReplayBuffer::restore(capacity, pin_demos, frames, transitions, writers, inserts_total, duplicates_total);
    Ok((buffer, counters))
}

/// A bounds-checked little-endian reader over a byte payload (snapshots and log records).
pub(crate) struct Reader<'a> {
    pub(crate) bytes: &'a [u8],
    pub(crate) at: usize,
}

impl<'a> Reader<'a> {
    pub(crate) fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self.at.checked_add(n).filter(|&e| e <= self.bytes.len()).ok_or("payload ends early")?;
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }
    pub(crate) fn u8(&mut self) -> Result<u8, String> {
        Ok(self.take(1)?[0])
    }
    pub(crate) fn u32(&mut self) -> Result<u32, String> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }
    pub(crate) fn u64(&mut self) -> Result<u64, String> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().expect("8 bytes")))
    }
    pub(crate) fn f32(&mut self) -> Result<f32, String> {
        Ok(f32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }
}

fn put_u32(v: &mut Vec<u8>, x: u32) {
    v.extend_from_slice(&x.to_le_bytes());
}
fn put_u64(v: &mut Vec<u8>, x: u64) {
    v.extend_from_slice(&x.to_le_bytes());
}
fn put_f32(v: &mut Vec<u8>, x: f32) {
    v.extend_from_slice(&x.to_le_bytes());
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::buffer::tests::{episode, w};

    fn filled() -> ReplayBuffer {
        let mut b = ReplayBuffer::new(100, false);
        b.insert_batch(&w("demonstrations"), 1, &episode(1, 30, true));
        b.insert_batch(&w("actor-1"), 1, &episode(2, 20, false));
        b.insert_batch(&w("actor-1"), 2, &episode(3, 10, false));
        b.insert_batch(&w("actor-1"), 2, &episode(3, 10, false));
        b
    }

    fn contents(b: &ReplayBuffer) -> Vec<contracts::Transition> {
        b.export().1.iter().map(|(_, _, s)| s.to_transition()).collect()
    }

    #[test]
    fn round_trip_keeps_transitions_sharing_dedupe_and_counters() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("replay.snap");
        let b = filled();
        let counters = Counters { limiter_inserts: 30, limiter_samples: 7, samples_total: 12, wal_lsn: 41 };
        write(&path, &Exported::of(&b, counters)).unwrap();
        let (back, c) = read(&path, 100, false).unwrap();
        assert_eq!(c, counters);
        assert_eq!(contents(&back), contents(&b));
        assert_eq!(back.acked_sequence(&w("actor-1")), 2);
        assert_eq!(back.inserts_total(), b.inserts_total());
        assert_eq!(back.duplicates_total(), 1);
        assert_eq!(back.frames_alive(), b.export().0.len(), "shared frames stay shared");
        assert!(!tmp_path(&path).exists());
    }

    #[test]
    fn corrupt_or_foreign_files_are_rejected() {
        let b = filled();
        let good = encode(&Exported::of(&b, Counters::default()));
        let check = |bytes: &[u8], needle: &str| {
            let e = decode(bytes, 100, false).unwrap_err();
            assert!(e.contains(needle), "{e:?} should mention {needle:?}");
        };
        check(b"PK\x03\x04 definitely a zip file ...", "bad magic");
        let mut flipped = good.clone();
        flipped[5000] ^= 0x40;
        check(&flipped, "checksum");
        check(&good[..good.len() - 10], "truncated");
        let mut future = good.clone();
        future[8] = 9;
        check(&future, "version 9");
    }

    #[test]
    fn an_interrupted_write_leaves_the_previous_snapshot_loadable() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("replay.snap");
        let b = filled();
        write(&path, &Exported::of(&b, Counters::default())).unwrap();
        // A writer killed mid-way leaves a partial staging file and never renames it.
        let partial = encode(&Exported::of(&b, Counters::default()));
        std::fs::write(tmp_path(&path), &partial[..partial.len() / 3]).unwrap();
        let (back, _) = read(&path, 100, false).unwrap();
        assert_eq!(contents(&back), contents(&b));
        // The next write replaces the stale staging file.
        write(&path, &Exported::of(&back, Counters::default())).unwrap();
        assert!(!tmp_path(&path).exists());
    }
}
