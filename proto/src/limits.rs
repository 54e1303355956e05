//! Server limits: what one caller may hold of a td3fd server, with documented defaults and a
//! flag each ([`ServerLimits`], flattened into the replay server's and the learner's command
//! lines, so also keys of their cluster-file sections). Crossing a limit that belongs to a call
//! is `RESOURCE_EXHAUSTED` naming the limit and its flag; the server goes on serving everyone
//! else.
//!
//! | limit | default | crossing it |
//! |---|---|---|
//! | `--max-streams-per-connection` | 64 | HTTP/2 `SETTINGS_MAX_CONCURRENT_STREAMS`: further calls on that connection wait for one to end |
//! | `--max-streams` | 1024 | a streaming call beyond it (insert, sample or policy stream, any connection) is refused |
//! | `--keepalive-interval-s`, `--keepalive-timeout-s` | 30, 10 | a peer that answers no HTTP/2 ping within the timeout is disconnected (its streams end) |
//! | message sizes | the largest valid request of each service | tonic refuses a larger message before decoding it (`OUT_OF_RANGE`, naming the size and the limit) |
//!
//! The replay server's own limits on sampling memory and unary waits are in its command line.

use std::sync::Arc;
use std::time::Duration;

use tonic::Status;

/// The limits every td3fd gRPC server takes from its command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::Args)]
pub struct ServerLimits {
    /// Concurrent calls one connection may have open (HTTP/2 SETTINGS_MAX_CONCURRENT_STREAMS);
    /// further calls on it wait until one ends.
    #[arg(long, env = "TD3FD_MAX_STREAMS_PER_CONNECTION", default_value_t = 64, value_parser = clap::value_parser!(u32).range(1..))]
    pub max_streams_per_connection: u32,
    /// Streaming calls open at once over all connections; more are refused with
    /// RESOURCE_EXHAUSTED.
    #[arg(long, env = "TD3FD_MAX_STREAMS", default_value_t = 1024, value_parser = clap::value_parser!(u32).range(1..))]
    pub max_streams: u32,
    /// Seconds between HTTP/2 keepalive pings the server sends.
    #[arg(long, default_value_t = 30, value_parser = clap::value_parser!(u64).range(1..))]
    pub keepalive_interval_s: u64,
    /// Seconds a peer has to answer a ping before its connection is closed.
    #[arg(long, default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..))]
    pub keepalive_timeout_s: u64,
}

impl Default for ServerLimits {
    fn default() -> Self {
        ServerLimits { max_streams_per_connection: 64, max_streams: 1024, keepalive_interval_s: 30, keepalive_timeout_s: 10 }
    }
}

impl ServerLimits {
    /// Applies the connection-level limits to a tonic server.
    pub fn apply(&self, server: tonic::transport::Server) -> tonic::transport::Server {
        server
            .max_concurrent_streams(self.max_streams_per_connection)
            .http2_keepalive_interval(Some(Duration::from_secs(self.keepalive_interval_s)))
            .http2_keepalive_timeout(Some(Duration::from_secs(self.keepalive_timeout_s)))
            .tcp_keepalive(Some(Duration::from_secs(60)))
    }

    /// The server-wide count of open streams these limits allow.
    pub fn stream_slots(&self) -> StreamSlots {
        StreamSlots { slots: Arc::new(tokio::sync::Semaphore::new(self.max_streams as usize)), limit: self.max_streams }
    }
}

/// The streaming calls a server has open; each holds a [`StreamSlot`] until it ends.
#[derive(Debug, Clone)]
pub struct StreamSlots {
    slots: Arc<tokio::sync::Semaphore>,
    limit: u32,
}

/// One open stream's share of [`StreamSlots`], given back when dropped.
#[derive(Debug)]
pub struct StreamSlot(#[allow(dead_code)] tokio::sync::OwnedSemaphorePermit);

impl StreamSlots {
    /// A slot for one more stream, or `RESOURCE_EXHAUSTED` naming the limit.
    pub fn open(&self) -> Result<StreamSlot, Status> {
        self.slots
            .clone()
            .try_acquire_owned()
            .map(StreamSlot)
            .map_err(|_| Status::resource_exhausted(format!("{} streams are open, the most this server allows (--max-streams); retry later", self.limit)))
    }
}
