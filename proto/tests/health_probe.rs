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

/// Under mTLS the probe connects with the environment's CA and client certificate, also when
/// given an `http://` URL (the image's default health check); without them it gets no answer.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_probe_speaks_mtls_with_the_environments_certificates() {
    let pki = tempfile::tempdir().unwrap();
    proto::security::local_ca::generate(&[], 1).unwrap().write_to(pki.path()).unwrap();
    // The replay server's own directory: in its container the probe presents the server's
    // certificate, the one identity mounted there.
    let file = |name: &str| pki.path().join("replay-server").join(name);
    let tls = proto::security::ServerTls::from_files(&file("tls.crt"), &file("tls.key"), Some(&file("ca.crt"))).unwrap();
    let security = proto::security::ServerSecurity { tls: Some(tls), ..Default::default() };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (reporter, health) = proto::serve::health_reporter();
    reporter.set_service_status("td3fd.v1.ReplayService", tonic_health::ServingStatus::Serving).await;
    tokio::spawn(
        proto::serve::server_builder(&security, &Default::default()).unwrap().add_service(health).serve_with_incoming(TcpListenerStream::new(listener)),
    );

    let run = |url: String, with_certs: bool| {
        let env: Vec<(&str, std::path::PathBuf)> = if with_certs {
            vec![
                (proto::security::TLS_CA_ENV, file("ca.crt")),
                (proto::security::TLS_CLIENT_CERT_ENV, file("tls.crt")),
                (proto::security::TLS_CLIENT_KEY_ENV, file("tls.key")),
            ]
        } else {
            Vec::new()
        };
        async move {
            let out = tokio::task::spawn_blocking(move || {
                let mut command = Command::new(PROBE);
                command.args([url.as_str(), "--service", "td3fd.v1.ReplayService", "--timeout-s", "5"]).envs(env);
                tests::process::run_bounded(command, std::time::Duration::from_secs(30), "td3fd-health")
            })
            .await
            .unwrap();
            (out.status.code().unwrap(), format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
        }
    };
    for url in [format!("https://{addr}"), format!("http://{addr}")] {
        let (code, out) = run(url.clone(), true).await;
        assert_eq!(code, 0, "{url}: {out}");
    }
    let (code, out) = run(format!("http://{addr}"), false).await;
    assert_eq!(code, 1, "plain text to an mTLS server: {out}");
    let (code, out) = run(format!("https://{addr}"), false).await;
    assert_eq!(code, 1, "https without a CA: {out}");
    assert!(out.contains("TD3FD_TLS_CA"), "{out}");
}
