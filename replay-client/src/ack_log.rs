//! An audit record of what the replay server acknowledged to one writer.

use tracing::error;

/// An append-only record of what the replay server acknowledged to one writer: one JSON line per
/// acknowledged batch, `{"actor_id", "incarnation" (16 hex digits), "sequence", "digests"}`, the
/// digests ([`contracts::transition_digest`], 16 hex digits each) in the batch's order. Each line is
/// written and flushed when its ack arrives, so the log never lists a batch before its ack. A
/// batch acked as a duplicate (stored before, its first ack lost with a connection) is listed
/// once, like any other.
#[derive(Debug)]
pub struct AckLog {
    path: std::path::PathBuf,
    file: std::io::BufWriter<std::fs::File>,
    failed: bool,
}

impl AckLog {
    /// Opens `path` for appending (created if missing).
    pub fn open(path: &std::path::Path) -> anyhow::Result<AckLog> {
        use anyhow::Context;
        let file = std::fs::OpenOptions::new().create(true).append(true).open(path).with_context(|| format!("opening the acked log {}", path.display()))?;
        Ok(AckLog { path: path.to_owned(), file: std::io::BufWriter::new(file), failed: false })
    }

    /// Records one acknowledged batch. A write error is logged once; the writer goes on.
    pub(crate) fn record(&mut self, actor_id: &str, incarnation: u64, sequence: u64, digests: &[u64]) {
        use std::io::Write;
        let line = serde_json::json!({
            "actor_id": actor_id,
            "incarnation": format!("{incarnation:016x}"),
            "sequence": sequence,
            "digests": digests.iter().map(|d| format!("{d:016x}")).collect::<Vec<_>>(),
        });
        let written = writeln!(self.file, "{line}").and_then(|()| self.file.flush());
        if let Err(e) = written
            && !std::mem::replace(&mut self.failed, true)
        {
            error!(path = %self.path.display(), error = %e, "cannot write the acked log; acks go unrecorded from here");
        }
    }
}
