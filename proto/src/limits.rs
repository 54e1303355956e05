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
//! | `--max-connections` | 1024 | a connection beyond it is closed as soon as it is accepted (the client sees `UNAVAILABLE`), and logged |
//! | `--idle-timeout-s` | 300 | a connection from which nothing at all was read for that long (one that never spoke HTTP/2, or went silent; a live client answers the keepalive pings) is closed |
//! | TLS handshake | 10 s | a TLS connection that has not finished its handshake by then is closed |
//! | message sizes | the largest valid request of each service | a larger message is refused before it is decoded: `RESOURCE_EXHAUSTED` naming its size and the limit ([`OversizeLayer`], [`oversize_as_exhausted`]) |
//!
//! The replay server's own limits on sampling memory and unary waits are in its command line.

use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tonic::Status;
use tonic::codegen::http;
use tonic::transport::server::{Connected, TcpConnectInfo};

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
    /// Connections open at once; one more is closed as soon as it is accepted.
    #[arg(long, env = "TD3FD_MAX_CONNECTIONS", default_value_t = 1024, value_parser = clap::value_parser!(u32).range(1..))]
    pub max_connections: u32,
    /// Seconds a connection may send nothing at all before it is closed; longer than the
    /// keepalive interval and timeout together, so live clients (which answer the pings) are
    /// never idle.
    #[arg(long, default_value_t = 300, value_parser = clap::value_parser!(u64).range(1..))]
    pub idle_timeout_s: u64,
}

impl Default for ServerLimits {
    fn default() -> Self {
        ServerLimits {
            max_streams_per_connection: 64,
            max_streams: 1024,
            keepalive_interval_s: 30,
            keepalive_timeout_s: 10,
            max_connections: 1024,
            idle_timeout_s: 300,
        }
    }
}

/// Seconds a TLS connection has to finish its handshake.
pub const TLS_HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

impl ServerLimits {
    /// Applies the connection-level limits to a tonic server.
    pub fn apply(&self, server: tonic::transport::Server) -> tonic::transport::Server {
        server
            .max_concurrent_streams(self.max_streams_per_connection)
            .http2_keepalive_interval(Some(Duration::from_secs(self.keepalive_interval_s)))
            .http2_keepalive_timeout(Some(Duration::from_secs(self.keepalive_timeout_s)))
            .tcp_keepalive(Some(Duration::from_secs(60)))
    }

    /// Checks that the limits fit together: the idle timeout must be longer than a keepalive
    /// round (interval + timeout), or live but quiet clients would be cut off.
    pub fn check(&self) -> Result<(), String> {
        let round = self.keepalive_interval_s + self.keepalive_timeout_s;
        if self.idle_timeout_s <= round {
            return Err(format!(
                "--idle-timeout-s {} must be longer than --keepalive-interval-s + --keepalive-timeout-s ({round}): a live client is quiet for up to that long",
                self.idle_timeout_s
            ));
        }
        Ok(())
    }

    /// Connections accepted from `listener` under these limits: at most
    /// [`max_connections`](Self::max_connections) open at once, each closed after
    /// [`idle_timeout_s`](Self::idle_timeout_s) without a byte read. Serve it with tonic's
    /// `serve_with_incoming_shutdown`.
    pub fn incoming(&self, listener: TcpListener) -> Result<LimitedIncoming, String> {
        self.check()?;
        Ok(LimitedIncoming {
            listener,
            slots: Arc::new(tokio::sync::Semaphore::new(self.max_connections as usize)),
            limit: self.max_connections,
            idle: Duration::from_secs(self.idle_timeout_s),
            refused: 0,
            backoff: None,
        })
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

/// The connections a server accepts under [`ServerLimits`] (see [`ServerLimits::incoming`]).
#[derive(Debug)]
pub struct LimitedIncoming {
    listener: TcpListener,
    slots: Arc<tokio::sync::Semaphore>,
    limit: u32,
    idle: Duration,
    refused: u64,
    /// After an accept error (out of descriptors, say), a pause before accepting again, so the
    /// error does not spin.
    backoff: Option<Pin<Box<tokio::time::Sleep>>>,
}

impl tokio_stream::Stream for LimitedIncoming {
    type Item = std::io::Result<LimitedConnection>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        loop {
            if let Some(backoff) = &mut self.backoff {
                std::task::ready!(backoff.as_mut().poll(cx));
                self.backoff = None;
            }
            match std::task::ready!(self.listener.poll_accept(cx)) {
                Ok((stream, peer)) => match self.slots.clone().try_acquire_owned() {
                    Ok(permit) => {
                        let _ = stream.set_nodelay(true);
                        return Poll::Ready(Some(Ok(LimitedConnection::new(stream, permit, self.idle))));
                    }
                    Err(_) => {
                        self.refused += 1;
                        if self.refused.is_power_of_two() {
                            tracing::warn!(%peer, limit = self.limit, refused = self.refused, "connection closed: the server has --max-connections open");
                        }
                    }
                },
                Err(e) => {
                    tracing::warn!(error = %e, "accepting a connection failed; accepting again in 100 ms");
                    self.backoff = Some(Box::pin(tokio::time::sleep(Duration::from_millis(100))));
                }
            }
        }
    }
}

/// One accepted connection: its share of `--max-connections`, given back when it closes, and
/// its idle deadline, pushed back by every read.
#[derive(Debug)]
pub struct LimitedConnection {
    stream: TcpStream,
    _slot: tokio::sync::OwnedSemaphorePermit,
    idle: Duration,
    deadline: Pin<Box<tokio::time::Sleep>>,
}

impl LimitedConnection {
    fn new(stream: TcpStream, slot: tokio::sync::OwnedSemaphorePermit, idle: Duration) -> Self {
        LimitedConnection { stream, _slot: slot, idle, deadline: Box::pin(tokio::time::sleep(idle)) }
    }
}

impl AsyncRead for LimitedConnection {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<std::io::Result<()>> {
        let before = buf.filled().len();
        match Pin::new(&mut self.stream).poll_read(cx, buf) {
            Poll::Ready(result) => {
                if buf.filled().len() > before {
                    let next = tokio::time::Instant::now() + self.idle;
                    self.deadline.as_mut().reset(next);
                }
                Poll::Ready(result)
            }
            Poll::Pending => match self.deadline.as_mut().poll(cx) {
                Poll::Ready(()) => Poll::Ready(Err(std::io::Error::new(
                    std::io::ErrorKind::TimedOut,
                    format!("nothing read for {} s (--idle-timeout-s)", self.idle.as_secs()),
                ))),
                Poll::Pending => Poll::Pending,
            },
        }
    }
}

impl AsyncWrite for LimitedConnection {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.stream).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.stream).poll_shutdown(cx)
    }

    fn poll_write_vectored(mut self: Pin<&mut Self>, cx: &mut Context<'_>, bufs: &[std::io::IoSlice<'_>]) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }
}

impl Connected for LimitedConnection {
    type ConnectInfo = TcpConnectInfo;

    fn connect_info(&self) -> TcpConnectInfo {
        self.stream.connect_info()
    }
}

/// Whether `status` is tonic's refusal of a message over the decoding limit.
fn is_oversize(code: tonic::Code, message: &str) -> bool {
    code == tonic::Code::OutOfRange && message.contains("message length too large")
}

/// tonic's refusal of a message over a server's decoding limit (`OUT_OF_RANGE`) as the
/// `RESOURCE_EXHAUSTED` gRPC specifies for it, naming the size and the limit; any other status
/// unchanged. Streaming handlers map the errors of their incoming stream with it; unary calls
/// get it from [`OversizeLayer`].
pub fn oversize_as_exhausted(status: Status) -> Status {
    if is_oversize(status.code(), status.message()) { Status::resource_exhausted(format!("{} (the largest valid request)", status.message())) } else { status }
}

/// A tower layer for every td3fd server: a unary call refused because its message is over the
/// decoding limit is answered `RESOURCE_EXHAUSTED` instead of tonic's `OUT_OF_RANGE` (tonic
/// refuses it before the handler runs, in the response's headers).
#[derive(Debug, Clone, Copy, Default)]
pub struct OversizeLayer;

impl<S> tower_layer::Layer<S> for OversizeLayer {
    type Service = Oversize<S>;

    fn layer(&self, inner: S) -> Oversize<S> {
        Oversize(inner)
    }
}

/// The service of [`OversizeLayer`].
#[derive(Debug, Clone)]
pub struct Oversize<S>(S);

impl<S, ReqBody, ResBody> tower_service::Service<http::Request<ReqBody>> for Oversize<S>
where
    S: tower_service::Service<http::Request<ReqBody>, Response = http::Response<ResBody>>,
    S::Future: Send + 'static,
{
    type Response = http::Response<ResBody>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.0.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<ReqBody>) -> Self::Future {
        let response = self.0.call(request);
        Box::pin(async move {
            let mut response = response.await?;
            if response.headers().get("grpc-status").is_some_and(|v| v.as_bytes() == b"11")
                && let Some(status) = Status::from_header_map(response.headers())
                && is_oversize(status.code(), status.message())
            {
                let _ = oversize_as_exhausted(status).add_header(response.headers_mut());
            }
            Ok(response)
        })
    }
}
