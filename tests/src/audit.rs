//! An actor's `--acked-log` read back: every batch it sent and every one the replay server
//! acknowledged, with a digest of each transition, for the checks that compare them with what
//! the server holds.

use std::path::Path;

/// What the log says happened to a batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Event {
    /// Queued to go out.
    Sent,
    /// Acknowledged by the replay server.
    Acked,
}

/// One line of the log.
#[derive(Debug, Clone)]
pub struct Entry {
    /// Sent or acknowledged.
    pub event: Event,
    /// The writer's incarnation (16 hex digits).
    pub incarnation: String,
    /// The batch's sequence number within it.
    pub sequence: u64,
    /// The policy version the batch's steps were flown with.
    pub policy_version: u64,
    /// A digest per transition, in the batch's order.
    pub digests: Vec<u64>,
}

/// Every line of the log at `path`, in order (none if it does not exist); panics on a line that
/// is not one, naming the file.
pub fn read(path: &Path) -> Vec<Entry> {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    text.lines()
        .map(|line| {
            let v: serde_json::Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("{}: {e}: {line}", path.display()));
            let event = match v["event"].as_str() {
                Some("sent") => Event::Sent,
                Some("acked") => Event::Acked,
                other => panic!("{}: event {other:?}: {line}", path.display()),
            };
            let digests = v["digests"].as_array().unwrap_or_else(|| panic!("{}: no digests: {line}", path.display()));
            Entry {
                event,
                incarnation: v["incarnation"].as_str().unwrap_or_default().to_owned(),
                sequence: v["sequence"].as_u64().unwrap_or_default(),
                policy_version: v["policy_version"].as_u64().unwrap_or_default(),
                digests: digests.iter().map(|d| u64::from_str_radix(d.as_str().unwrap_or_default(), 16).expect("16 hex digits")).collect(),
            }
        })
        .collect()
}

/// Every digest the log at `path` lists as `event`.
pub fn digests(path: &Path, event: Event) -> Vec<u64> {
    read(path).into_iter().filter(|e| e.event == event).flat_map(|e| e.digests).collect()
}

/// What a replay server's snapshot at `path` holds of the actors' transitions (demonstrations
/// left out): their digests, sorted and each once, and how many were stored more than once.
pub fn stored_actor_digests(path: &Path) -> (Vec<u64>, usize) {
    let (buffer, _) = replay_server::snapshot::read(path, 10_000_000, false).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
    let mut stored: Vec<u64> = buffer.transitions().iter().filter(|t| !t.is_demo).map(contracts::Transition::digest).collect();
    stored.sort_unstable();
    let held = stored.len();
    stored.dedup();
    let duplicated = held - stored.len();
    (stored, duplicated)
}
