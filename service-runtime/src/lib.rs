//! `service_runtime`: what every td3fd process needs around its service (the wire's types and
//! security are `proto`'s):
//!
//! - [`serve_metrics`] and [`prometheus_metric`]: the Prometheus text endpoint (`GET /metrics`)
//!   each service exposes on its metrics port, and the one way to write a metric into it;
//! - [`init_logging`]: the `tracing` subscriber (`RUST_LOG`, human-readable or JSON lines);
//! - [`shutdown_signal`]: SIGTERM or Ctrl-C, which every process answers with a clean shutdown;
//! - [`grpc`]: [`grpc::GrpcServer`], the one way to serve a gRPC service with TLS, the token,
//!   limits, health, reflection, metrics and graceful shutdown;
//! - [`config`]: the cluster's one configuration file, a section per service;
//! - [`machine`]: the machine's CPU time, steal included (`/proc/stat`), for profiles and benchmarks;
//! - [`data_lock`]: [`data_lock::DataLock`], one process per data directory.

pub mod config;
pub mod data_lock;
pub mod grpc;
pub mod machine;

/// Who may read `/metrics`: over TLS when `tls` is set (under mTLS its configuration requires a
/// client certificate), with `Authorization: Bearer <token>` when `token` is set.
#[derive(Clone, Default)]
pub struct MetricsAccess {
    /// TLS for the listener (`None` = plain HTTP).
    pub tls: Option<std::sync::Arc<tokio_rustls::rustls::ServerConfig>>,
    /// The bearer token a scrape must carry (`None` = open).
    pub token: Option<String>,
}

/// Connections the metrics endpoint serves at once; more wait in the listen queue.
pub const MAX_METRICS_CONNECTIONS: usize = 16;
/// Longest request head the metrics endpoint reads (a scrape's is a few hundred bytes).
const MAX_METRICS_REQUEST_BYTES: usize = 8192;

/// Serves Prometheus text exposition at `GET /metrics` (and a short index at `/`) on `listener`
/// until `shutdown` resolves. `render` produces the current metrics text. At most
/// [`MAX_METRICS_CONNECTIONS`] connections are served at once, each for at most 5 s.
pub async fn serve_metrics(
    listener: tokio::net::TcpListener,
    render: std::sync::Arc<dyn Fn() -> String + Send + Sync>,
    access: MetricsAccess,
    shutdown: impl std::future::Future<Output = ()>,
) {
    tokio::pin!(shutdown);
    let tls = access.tls.map(tokio_rustls::TlsAcceptor::from);
    let token: Option<std::sync::Arc<str>> = access.token.map(Into::into);
    let slots = std::sync::Arc::new(tokio::sync::Semaphore::new(MAX_METRICS_CONNECTIONS));
    loop {
        let slot = tokio::select! {
            slot = slots.clone().acquire_owned() => slot.expect("the semaphore is never closed"),
            () = &mut shutdown => return,
        };
        let (socket, _) = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok(s) => s,
                Err(e) => { tracing::warn!(error = %e, "metrics accept failed"); continue; }
            },
            () = &mut shutdown => return,
        };
        let (render, tls, token) = (render.clone(), tls.clone(), token.clone());
        tokio::spawn(async move {
            let _slot = slot;
            let served = async {
                match tls {
                    Some(tls) => match tls.accept(socket).await {
                        Ok(stream) => answer_metrics(stream, &*render, token.as_deref()).await,
                        Err(e) => tracing::debug!(error = %e, "metrics TLS handshake failed"),
                    },
                    None => answer_metrics(socket, &*render, token.as_deref()).await,
                }
            };
            let _ = tokio::time::timeout(std::time::Duration::from_secs(5), served).await;
        });
    }
}

/// Reads one request head from `stream` and answers it.
async fn answer_metrics(
    mut stream: impl tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin,
    render: &(dyn Fn() -> String + Send + Sync),
    token: Option<&str>,
) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut head = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    while !head.windows(4).any(|w| w == b"\r\n\r\n") && head.len() < MAX_METRICS_REQUEST_BYTES {
        match stream.read(&mut chunk).await {
            Ok(0) | Err(_) => break,
            Ok(n) => head.extend_from_slice(&chunk[..n]),
        }
    }
    let head = String::from_utf8_lossy(&head);
    let authorized = token.is_none_or(|expected| {
        head.lines().skip(1).filter_map(|l| l.split_once(':')).any(|(name, value)| {
            name.trim().eq_ignore_ascii_case("authorization")
                && value.trim().strip_prefix("Bearer ").is_some_and(|presented| constant_time_eq(presented.trim().as_bytes(), expected.as_bytes()))
        })
    });
    let (status, kind, body) = if !authorized {
        ("401 Unauthorized", "text/plain", "missing or wrong bearer token (Authorization: Bearer <token>)\n".to_string())
    } else if head.starts_with("GET /metrics") {
        ("200 OK", "text/plain; version=0.0.4", render())
    } else if head.starts_with("GET / ") {
        ("200 OK", "text/plain", "td3fd metrics: GET /metrics\n".to_string())
    } else {
        ("404 Not Found", "text/plain", "not found\n".to_string())
    };
    let challenge = if authorized { "" } else { "WWW-Authenticate: Bearer\r\n" };
    let response = format!("HTTP/1.1 {status}\r\nContent-Type: {kind}\r\nContent-Length: {}\r\n{challenge}Connection: close\r\n\r\n{body}", body.len());
    let _ = stream.write_all(response.as_bytes()).await;
    let _ = stream.shutdown().await;
}

/// Compares without an early exit on the first differing byte, so timing reveals only the length.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Appends one Prometheus metric (HELP, TYPE and a sample) to `out`.
pub fn prometheus_metric(out: &mut String, name: &str, kind: &str, help: &str, value: f64) {
    use std::fmt::Write;
    let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}\n{name} {value}");
}

/// Resolves on SIGTERM or Ctrl-C (every td3fd process shuts down on either).
pub async fn shutdown_signal() {
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).expect("install SIGTERM handler");
    tokio::select! {
        _ = term.recv() => tracing::info!("SIGTERM: shutting down"),
        _ = tokio::signal::ctrl_c() => tracing::info!("Ctrl-C: shutting down"),
    }
}

/// Installs the `tracing` subscriber every td3fd process uses: `RUST_LOG` filter (default
/// `info`), human-readable or JSON lines.
pub fn init_logging(json: bool) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let logs = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).with_ansi(ansi);
    if json { logs.json().init() } else { logs.init() }
}

#[cfg(test)]
mod tests {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    use super::*;

    async fn get(addr: std::net::SocketAddr, path: &str, token: Option<&str>) -> String {
        let mut socket = tokio::net::TcpStream::connect(addr).await.unwrap();
        let auth = token.map(|t| format!("authorization: Bearer {t}\r\n")).unwrap_or_default();
        socket.write_all(format!("GET {path} HTTP/1.1\r\nHost: x\r\n{auth}\r\n").as_bytes()).await.unwrap();
        let mut response = String::new();
        socket.read_to_string(&mut response).await.unwrap();
        response
    }

    #[tokio::test]
    async fn metrics_are_served_in_prometheus_text_and_other_paths_are_not_found() {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let render = std::sync::Arc::new(|| {
            let mut out = String::new();
            prometheus_metric(&mut out, "td3fd_test_total", "counter", "A test counter.", 3.0);
            out
        });
        let server = tokio::spawn(serve_metrics(listener, render, MetricsAccess::default(), async {
            stopped.await.ok();
        }));
        let metrics = get(addr, "/metrics", None).await;
        assert!(metrics.starts_with("HTTP/1.1 200 OK"), "{metrics}");
        assert!(metrics.contains("# TYPE td3fd_test_total counter\ntd3fd_test_total 3"), "{metrics}");
        assert!(get(addr, "/nothing", None).await.starts_with("HTTP/1.1 404"));
        stop.send(()).unwrap();
        server.await.unwrap();
    }

    #[tokio::test]
    async fn a_token_guards_the_metrics() {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let render = std::sync::Arc::new(|| "td3fd_up 1\n".to_string());
        let access = MetricsAccess { tls: None, token: Some("s3cret".into()) };
        let server = tokio::spawn(serve_metrics(listener, render, access, async {
            stopped.await.ok();
        }));
        for wrong in [None, Some("s3cre"), Some("s3cret2")] {
            let answer = get(addr, "/metrics", wrong).await;
            assert!(answer.starts_with("HTTP/1.1 401") && !answer.contains("td3fd_up"), "{wrong:?}: {answer}");
        }
        assert!(get(addr, "/metrics", Some("s3cret")).await.contains("td3fd_up 1"));
        stop.send(()).unwrap();
        server.await.unwrap();
    }
}
