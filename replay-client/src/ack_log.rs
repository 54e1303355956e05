//! An audit record of what one writer sent and what the replay server acknowledged to it.

use tracing::error;

/// An append-only record of what one writer sent and what the replay server acknowledged to it:
/// one JSON line per batch when it is queued, before any of it goes out (`"event": "sent"`), and
/// one when its ack arrives (`"event": "acked"`), each `{"event", "actor_id", "incarnation" (16
/// hex digits), "sequence", "policy_version", "digests"}`, the digests
/// ([`contracts::transition_digest`], 16 hex digits each) in the batch's order. Each line is
/// written and flushed at once, so the log never lists an ack before it arrived, and a writer
/// killed with batches in flight has them all as sent. A batch acked as a duplicate (stored
/// before, its first ack lost with a connection) is listed as acked once, like any other; a
/// batch resent under a new incarnation keeps the sequence it was sent with in its "sent" line.
#[derive(Debug)]
pub struct AckLog {
    path: std::path::PathBuf,
    file: std::io::BufWriter<std::fs::File>,
    failed: bool,
}

/// What an [`AckLog`] line records.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Event {
    /// The batch is queued to go out.
    Sent,
    /// The replay server acknowledged it.
    Acked,
}

/// One batch, as an [`AckLog`] line names it.
pub(crate) struct Batch<'a> {
    pub actor_id: &'a str,
    pub incarnation: u64,
    pub sequence: u64,
    pub policy_version: u64,
    pub digests: &'a [u64],
}

impl AckLog {
    /// Opens `path` for appending (created if missing).
    pub fn open(path: &std::path::Path) -> anyhow::Result<AckLog> {
        use anyhow::Context;
        let file = std::fs::OpenOptions::new().create(true).append(true).open(path).with_context(|| format!("opening the acked log {}", path.display()))?;
        Ok(AckLog { path: path.to_owned(), file: std::io::BufWriter::new(file), failed: false })
    }

    /// Records `event` of one batch. A write error is logged once; the writer goes on.
    pub(crate) fn record(&mut self, event: Event, batch: &Batch<'_>) {
        use std::io::Write;
        let line = serde_json::json!({
            "event": match event { Event::Sent => "sent", Event::Acked => "acked" },
            "actor_id": batch.actor_id,
            "incarnation": format!("{:016x}", batch.incarnation),
            "sequence": batch.sequence,
            "policy_version": batch.policy_version,
            "digests": batch.digests.iter().map(|d| format!("{d:016x}")).collect::<Vec<_>>(),
        });
        let written = writeln!(self.file, "{line}").and_then(|()| self.file.flush());
        if let Err(e) = written
            && !std::mem::replace(&mut self.failed, true)
        {
            error!(path = %self.path.display(), error = %e, "cannot write the acked log; acks go unrecorded from here");
        }
    }
}
