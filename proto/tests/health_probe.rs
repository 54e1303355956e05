//! `td3fd-health`, the container health probe: exit 0 for a SERVING service, 1 for one that is
//! not serving, unknown, or unreachable, 2 for a usage error.

use std::process::Command;

use tokio_stream::wrappers::TcpListenerStream;

const PROBE: &str = env!("CARGO_BIN_EXE_td3fd-health");

/// Runs the probe to completion (at most 30 s): its exit code and output.
async fn probe(args: Vec<String>) -> (i32, String) {
    let out = tokio::task::spawn_blocking(move || {
        let mut command = Command::new(PROBE);
        command.args(args);
        tests::process::run_bounded(command, std::time::Duration::from_secs(30), "td3fd-health")
    })
    .await
    .unwrap();
    (out.status.code().unwrap(), format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn probe_exit_status_follows_the_health_service() {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    let (reporter, health) = proto::serve::health_reporter();
    reporter.set_service_status("td3fd.v1.ReplayService", tonic_health::ServingStatus::Serving).await;
    reporter.set_service_status("td3fd.v1.LearnerService", tonic_health::ServingStatus::NotServing).await;
    tokio::spawn(tonic::transport::Server::builder().add_service(health).serve_with_incoming(TcpListenerStream::new(listener)));

    for (service, code, shown) in
        [("td3fd.v1.ReplayService", 0, "SERVING"), ("td3fd.v1.LearnerService", 1, "NOT_SERVING"), ("no.such.Service", 1, "health check failed")]
    {
        let (exit, out) = probe(vec![url.clone(), "--service".into(), service.into()]).await;
        assert_eq!(exit, code, "{service}: {out}");
        assert!(out.contains(shown), "{service}: {out}");
    }

    let closed = tests::process::free_addr();
    let (code, out) = probe(vec![format!("http://{closed}"), "--timeout-s".into(), "2".into()]).await;
    assert_eq!(code, 1, "{out}");
    assert!(out.contains("cannot connect") || out.contains("no answer"), "{out}");

    let (code, out) = probe(vec!["--timeout-s".into(), "soon".into()]).await;
    assert_eq!(code, 2, "{out}");
    assert!(out.contains("--timeout-s") && out.contains("usage"), "{out}");
}
