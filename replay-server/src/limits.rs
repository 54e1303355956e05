//! What gRPC callers may hold of the replay server, beyond the connection limits every td3fd
//! server has (`proto::limits::ServerLimits`): sampling memory and unary waits. Crossing one is
//! `RESOURCE_EXHAUSTED` naming the limit and its flag; nothing stored changes and everyone else
//! is served as before.
//!
//! | limit | default | what it bounds |
//! |---|---|---|
//! | `--max-sample-stream-mib` | 256 | one `SampleStream`'s batches in flight: `batch_size × (prefetch + 1)` transitions |
//! | `--max-sample-mib` | 1024 | the same summed over every open `SampleStream` and `Sample` call |
//! | `--max-sample-wait-s` | 60 | how long a unary `Sample` may wait for the rate limiter (`timeout_ms` above it is refused; none means the server's default, at most this) |
//!
//! A transition counts [`SAMPLED_TRANSITION_BYTES`] (two depth frames and the vectors, as
//! encoded). The defaults hold the learner's own stream (256 transitions × 5 batches ≈ 20 MiB)
//! many times over; a `batch_size = 4096, prefetch = 64` stream (≈ 4 GiB) is refused.

use std::sync::Arc;
use std::time::Duration;

use proto::limits::ServerLimits;
use tonic::Status;

/// Bytes one sampled transition takes on the wire, at most.
pub const SAMPLED_TRANSITION_BYTES: u64 = (2 * contracts::DEPTH_FRAME_BYTES + 4 * (2 * contracts::STATE_DIM + contracts::ACTION_DIM) + 64) as u64;

const MIB: u64 = 1024 * 1024;

/// The replay server's limits (see the module docs for each one's meaning and flag).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReplayLimits {
    /// Connection limits, as every td3fd server has them.
    pub server: ServerLimits,
    /// Longest wait of a unary `Sample`.
    pub max_sample_wait: Duration,
    /// Bytes one sample stream may have in flight.
    pub max_sample_stream_bytes: u64,
    /// Bytes all sampling calls together may have in flight.
    pub max_sample_bytes: u64,
}

impl Default for ReplayLimits {
    fn default() -> Self {
        ReplayLimits {
            server: ServerLimits::default(),
            max_sample_wait: Duration::from_secs(60),
            max_sample_stream_bytes: 256 * MIB,
            max_sample_bytes: 1024 * MIB,
        }
    }
}

/// The sampling memory every call reserves before it samples, counted in KiB.
#[derive(Debug, Clone)]
pub(crate) struct SampleMemory {
    free_kib: Arc<tokio::sync::Semaphore>,
    per_stream: u64,
    total: u64,
}

impl SampleMemory {
    pub(crate) fn new(limits: &ReplayLimits) -> Self {
        let total_kib = (limits.max_sample_bytes / 1024).min(u32::MAX as u64);
        SampleMemory {
            free_kib: Arc::new(tokio::sync::Semaphore::new(total_kib as usize)),
            per_stream: limits.max_sample_stream_bytes,
            total: limits.max_sample_bytes,
        }
    }

    /// Reserves `batches` batches of `batch_size` transitions for one call (`stream`: a
    /// `SampleStream`, bounded by the per-stream limit too), or refuses naming the limit.
    pub(crate) fn reserve(&self, batch_size: usize, batches: usize, stream: bool) -> Result<tokio::sync::OwnedSemaphorePermit, Status> {
        let bytes = batch_size as u64 * batches as u64 * SAMPLED_TRANSITION_BYTES;
        if stream && bytes > self.per_stream {
            return Err(Status::resource_exhausted(format!(
                "batch_size {batch_size} × {batches} batches in flight (prefetch + 1) ≈ {} MiB, above the {} MiB one sample stream may hold (--max-sample-stream-mib)",
                bytes.div_ceil(MIB),
                self.per_stream / MIB
            )));
        }
        let kib = u32::try_from(bytes.div_ceil(1024)).unwrap_or(u32::MAX);
        self.free_kib.clone().try_acquire_many_owned(kib).map_err(|_| {
            let held = (self.total / 1024).saturating_sub(self.free_kib.available_permits() as u64) * 1024;
            Status::resource_exhausted(format!(
                "this call needs ≈ {} MiB of sampling memory; open sampling calls hold {} MiB of the {} MiB allowed (--max-sample-mib)",
                bytes.div_ceil(MIB),
                held / MIB,
                self.total / MIB
            ))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_bounded_alone_and_together_and_give_back_what_they_hold() {
        let limits = ReplayLimits { max_sample_stream_bytes: 100 * MIB, max_sample_bytes: 150 * MIB, ..ReplayLimits::default() };
        let memory = SampleMemory::new(&limits);
        // 4096 × 65 batches ≈ 4.3 GB: above one stream's limit, named.
        let e = memory.reserve(4096, 65, true).unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().contains("--max-sample-stream-mib"), "{}", e.message());
        // Two streams of ≈ 62 MiB fit, a third does not; one ending makes room again.
        let a = memory.reserve(1000, 4, true).unwrap();
        let _b = memory.reserve(1000, 4, true).unwrap();
        let e = memory.reserve(1000, 4, true).unwrap_err();
        assert!(e.message().contains("--max-sample-mib"), "{}", e.message());
        drop(a);
        let _c = memory.reserve(1000, 4, true).unwrap();
    }
}
