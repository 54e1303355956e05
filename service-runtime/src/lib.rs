//! `service_runtime`: what every td3fd process needs around its service, and nothing of the
//! wire (that is `proto`):
//!
//! - [`serve_metrics`] and [`prometheus_metric`]: the Prometheus text endpoint (`GET /metrics`)
//!   each service exposes on its metrics port, and the one way to write a metric into it;
//! - [`init_logging`]: the `tracing` subscriber (`RUST_LOG`, human-readable or JSON lines);
//! - [`shutdown_signal`]: SIGTERM or Ctrl-C, which every process answers with a clean shutdown;
//! - [`config`]: the cluster's one configuration file, a section per service.

pub mod config;

/// Serves Prometheus text exposition at `GET /metrics` (and a short index at `/`) on `listener`
/// until `shutdown` resolves. `render` produces the current metrics text.
pub async fn serve_metrics(
    listener: tokio::net::TcpListener,
    render: std::sync::Arc<dyn Fn() -> String + Send + Sync>,
    shutdown: impl std::future::Future<Output = ()>,
) {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    tokio::pin!(shutdown);
    loop {
        let (mut socket, _) = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok(s) => s,
                Err(e) => { tracing::warn!(error = %e, "metrics accept failed"); continue; }
            },
            () = &mut shutdown => return,
        };
        let render = render.clone();
        tokio::spawn(async move {
            let mut request = [0u8; 2048];
            let n = match tokio::time::timeout(std::time::Duration::from_secs(5), socket.read(&mut request)).await {
                Ok(Ok(n)) => n,
                _ => return,
            };
            let line = String::from_utf8_lossy(&request[..n]);
            let (status, kind, body) = if line.starts_with("GET /metrics") {
                ("200 OK", "text/plain; version=0.0.4", render())
            } else if line.starts_with("GET / ") {
                ("200 OK", "text/plain", "td3fd metrics: GET /metrics\n".to_string())
            } else {
                ("404 Not Found", "text/plain", "not found\n".to_string())
            };
            let response = format!("HTTP/1.1 {status}\r\nContent-Type: {kind}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}", body.len());
            let _ = socket.write_all(response.as_bytes()).await;
        });
    }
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

    async fn get(addr: std::net::SocketAddr, path: &str) -> String {
        let mut socket = tokio::net::TcpStream::connect(addr).await.unwrap();
        socket.write_all(format!("GET {path} HTTP/1.1\r\nHost: x\r\n\r\n").as_bytes()).await.unwrap();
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
        let server = tokio::spawn(serve_metrics(listener, render, async {
            stopped.await.ok();
        }));
        let metrics = get(addr, "/metrics").await;
        assert!(metrics.starts_with("HTTP/1.1 200 OK"), "{metrics}");
        assert!(metrics.contains("# TYPE td3fd_test_total counter\ntd3fd_test_total 3"), "{metrics}");
        assert!(get(addr, "/nothing").await.starts_with("HTTP/1.1 404"));
        stop.send(()).unwrap();
        server.await.unwrap();
    }
}
