//! TLS, mTLS and the bearer token on a real `replay-server` process, configured the way
//! operators configure it (environment variables and `--open-*` flags), against clients that
//! get each part wrong: no token, plain text, a CA that did not sign the server, no client
//! certificate, a client certificate from another CA. Health stays open to probes; reflection
//! and `/metrics` need what the API needs unless a flag opens them. A Python `grpcio` client
//! (written from `td3fd.proto`'s method names alone) shows the same for a peer implementation.

use std::path::{Path, PathBuf};
use std::time::Duration;

use proto::auth::AttachBearer;
use proto::security::local_ca::Role;
use proto::security::{self, ClientTls, Credentials};
use tests::process::{Process, free_addr, replay_stats, wait_for};
use tokio_stream::StreamExt;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_client::HealthClient;
use tonic_reflection::pb::v1::ServerReflectionRequest;
use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;

const TOKEN: &str = "tls-test-token";

/// A local CA and its certificates for every role (`td3fd certs`' layout), in a temporary
/// directory.
struct Pki(tempfile::TempDir);

impl Pki {
    fn new() -> Pki {
        let dir = tempfile::tempdir().unwrap();
        security::local_ca::generate(&[], 1).unwrap().write_to(dir.path()).unwrap();
        Pki(dir)
    }

    /// A file of the operator's directory: a client's certificate and key, and the CA's.
    fn file(&self, name: &str) -> PathBuf {
        self.role_file(Role::Operator, name)
    }

    /// A file of `role`'s directory.
    fn role_file(&self, role: Role, name: &str) -> PathBuf {
        self.0.path().join(role.dir_name()).join(name)
    }

    /// Credentials that trust this CA, with `token` and, if given, `client_cert`'s certificate.
    fn credentials(&self, token: Option<&str>, client_cert: Option<&Pki>) -> Credentials {
        let cert = client_cert.map(|p| (p.file("tls.crt"), p.file("tls.key")));
        let tls = ClientTls::from_files(&self.file("ca.crt"), cert.as_ref().map(|(c, k)| (c.as_path(), k.as_path())), None).unwrap();
        Credentials::with_tls(token.map(String::from), tls)
    }
}

/// A `replay-server` with TLS from `pki` (mTLS when `mutual`), the token, metrics on, and
/// `flags`, presenting the replay server's own certificate.
struct Server {
    process: Process,
    url: String,
    metrics: std::net::SocketAddr,
}

async fn start(pki: &Pki, mutual: bool, flags: &[&str]) -> Server {
    let (process, url, metrics) = spawn_as(pki, Role::ReplayServer, mutual, flags);
    // Ready once a correct client is served.
    let good = pki.credentials(Some(TOKEN), mutual.then_some(pki));
    wait_for("the TLS replay server", Duration::from_secs(20), || replay_stats(&url, &good)).await;
    Server { process, url, metrics }
}

/// A `replay-server` presenting `role`'s certificate, otherwise as [`start`]; not waited for.
fn spawn_as(pki: &Pki, role: Role, mutual: bool, flags: &[&str]) -> (Process, String, std::net::SocketAddr) {
    let (addr, metrics) = (free_addr(), free_addr());
    let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_replay-server"));
    command
        .args(["--addr", &addr.to_string(), "--metrics-addr", &metrics.to_string()])
        .args(flags)
        .env("RUST_LOG", "warn")
        .env(proto::auth::TOKEN_ENV, TOKEN)
        .env(security::TLS_CERT_ENV, pki.role_file(role, "tls.crt"))
        .env(security::TLS_KEY_ENV, pki.role_file(role, "tls.key"));
    if mutual {
        command.env(security::TLS_CLIENT_CA_ENV, pki.role_file(role, "ca.crt"));
    }
    (Process::start("replay-server", command), format!("https://127.0.0.1:{}", addr.port()), metrics)
}

/// The services reflection lists, or the error.
async fn list_services(url: &str, credentials: &Credentials) -> Result<Vec<String>, String> {
    let channel = credentials.endpoint(url).map_err(|e| format!("{e:#}"))?.connect().await.map_err(|e| format!("{e:?}"))?;
    let mut client = ServerReflectionClient::with_interceptor(channel, AttachBearer::new(credentials.token()).unwrap());
    let request = ServerReflectionRequest { host: String::new(), message_request: Some(MessageRequest::ListServices(String::new())) };
    let mut responses =
        client.server_reflection_info(tokio_stream::iter([request])).await.map_err(|s| format!("{:?}: {}", s.code(), s.message()))?.into_inner();
    match responses.next().await {
        Some(Ok(r)) => match r.message_response {
            Some(MessageResponse::ListServicesResponse(list)) => Ok(list.service.into_iter().map(|s| s.name).collect()),
            other => Err(format!("not a service list: {other:?}")),
        },
        Some(Err(s)) => Err(format!("{:?}: {}", s.code(), s.message())),
        None => Err("no answer".into()),
    }
}

/// The health service's answer for the replay service.
async fn health(url: &str, credentials: &Credentials) -> Result<i32, String> {
    let channel = credentials.endpoint(url).map_err(|e| format!("{e:#}"))?.connect().await.map_err(|e| format!("{e:?}"))?;
    let request = HealthCheckRequest { service: "td3fd.v1.ReplayService".into() };
    HealthClient::new(channel).check(request).await.map(|r| r.into_inner().status).map_err(|s| format!("{:?}: {}", s.code(), s.message()))
}

/// `GET /metrics` with Python's `ssl` and `urllib` (a client that is not ours): the status code,
/// or the error's class name.
fn scrape(metrics: std::net::SocketAddr, scheme: &str, ca: &Path, client: Option<&Pki>, token: Option<&str>) -> String {
    let code = r#"
import ssl, sys, urllib.request, urllib.error
url, ca, cert, key, token = sys.argv[1:6]
context = ssl.create_default_context(cafile=ca)
if cert:
    context.load_cert_chain(cert, key)
request = urllib.request.Request(url, headers={"Authorization": "Bearer " + token} if token else {})
try:
    with urllib.request.urlopen(request, context=context if url.startswith("https") else None, timeout=10) as r:
        body = r.read().decode()
        print(r.status, "td3fd_replay" in body)
except urllib.error.HTTPError as e:
    print(e.code)
except Exception as e:
    print(type(e).__name__)
"#;
    let url = format!("{scheme}://127.0.0.1:{}/metrics", metrics.port());
    let (cert, key) = client.map(|p| (p.file("tls.crt").display().to_string(), p.file("tls.key").display().to_string())).unwrap_or_default();
    tests::run_python(code, &[&url, &ca.display().to_string(), &cert, &key, token.unwrap_or("")]).unwrap().trim().to_string()
}

fn refused(result: Result<impl std::fmt::Debug, String>, what: &str) -> String {
    match result {
        Ok(v) => panic!("{what} was served: {v:?}"),
        Err(e) => e,
    }
}

#[tokio::test]
async fn tls_with_the_ca_and_the_token_is_served_and_nothing_less_is() {
    let pki = Pki::new();
    let mut server = start(&pki, false, &[]).await;
    let good = pki.credentials(Some(TOKEN), None);

    replay_stats(&server.url, &good).await.unwrap();
    let services = list_services(&server.url, &good).await.unwrap();
    assert!(services.iter().any(|s| s == "td3fd.v1.ReplayService"), "{services:?}");
    assert_eq!(health(&server.url, &good).await.unwrap(), 1, "SERVING");

    // No token: the API and reflection refuse; health answers (probes carry no token).
    let no_token = pki.credentials(None, None);
    let e = refused(replay_stats(&server.url, &no_token).await, "Stats without the token");
    assert!(e.contains("missing authorization"), "{e}");
    let e = refused(list_services(&server.url, &no_token).await, "reflection without the token");
    assert!(e.contains("Unauthenticated"), "{e}");
    assert_eq!(health(&server.url, &no_token).await.unwrap(), 1);

    // Plain text to the TLS port, with the token: no answer.
    let plain_url = server.url.replace("https://", "http://");
    refused(replay_stats(&plain_url, &Credentials::with_token(Some(TOKEN.into()))).await, "a plain-text call");
    // A client with TLS configured will not send the token to an http:// URL at all.
    let e = refused(replay_stats(&plain_url, &good).await, "an http:// URL with TLS configured");
    assert!(e.contains("use https://"), "{e}");
    // A client that trusts another CA does not accept this server.
    let other = Pki::new();
    let e = refused(replay_stats(&server.url, &other.credentials(Some(TOKEN), None)).await, "a server the client's CA did not sign");
    assert!(e.to_lowercase().contains("certificate") || e.contains("transport error"), "{e}");

    // Metrics: over TLS, with the token.
    let ca = pki.file("ca.crt");
    assert_eq!(scrape(server.metrics, "https", &ca, None, Some(TOKEN)), "200 True");
    assert_eq!(scrape(server.metrics, "https", &ca, None, None), "401");
    assert_eq!(scrape(server.metrics, "https", &ca, None, Some("wrong")), "401");
    assert_ne!(scrape(server.metrics, "http", &ca, None, Some(TOKEN)).split(' ').next(), Some("200"), "plain-text metrics on a TLS server");

    // Everything refused above left the server serving.
    replay_stats(&server.url, &good).await.unwrap();
    assert!(server.process.alive());
}

#[tokio::test]
async fn an_mtls_server_refuses_a_client_without_a_certificate_of_its_ca() {
    let pki = Pki::new();
    let mut server = start(&pki, true, &[]).await;
    replay_stats(&server.url, &pki.credentials(Some(TOKEN), Some(&pki))).await.unwrap();

    refused(replay_stats(&server.url, &pki.credentials(Some(TOKEN), None)).await, "a client without a certificate");
    let other = Pki::new();
    refused(replay_stats(&server.url, &pki.credentials(Some(TOKEN), Some(&other))).await, "a client certificate of another CA");
    refused(health(&server.url, &pki.credentials(None, None)).await, "health without a client certificate");
    // The certificate does not replace the token.
    let e = refused(replay_stats(&server.url, &pki.credentials(None, Some(&pki))).await, "a certificate without the token");
    assert!(e.contains("missing authorization"), "{e}");

    let ca = pki.file("ca.crt");
    assert_eq!(scrape(server.metrics, "https", &ca, Some(&pki), Some(TOKEN)), "200 True");
    assert_ne!(scrape(server.metrics, "https", &ca, None, Some(TOKEN)).split(' ').next(), Some("200"), "metrics without a client certificate");

    replay_stats(&server.url, &pki.credentials(Some(TOKEN), Some(&pki))).await.unwrap();
    assert!(server.process.alive());
}

/// Each role's certificate does only what the role does: an actor's or the operator's key
/// (client-only) cannot serve as the replay server to any client of the cluster's CA, while
/// the learner's and the actor's certificates are accepted as clients of an mTLS server.
#[tokio::test]
async fn a_client_roles_certificate_is_refused_as_a_server_and_accepted_as_a_client() {
    let pki = Pki::new();
    for role in [Role::Actor, Role::Operator] {
        let (mut process, url, _) = spawn_as(&pki, role, true, &[]);
        let good = pki.credentials(Some(TOKEN), Some(&pki));
        // Up once its port accepts connections; then the handshake itself is what fails.
        let addr: std::net::SocketAddr = url.trim_start_matches("https://").parse().unwrap();
        wait_for("the replay server's port", Duration::from_secs(20), || async move {
            tokio::net::TcpStream::connect(addr).await.map(drop).map_err(|e| e.to_string())
        })
        .await;
        let e = refused(replay_stats(&url, &good).await, &format!("a replay server with the {} certificate", role.dir_name()));
        assert!(e.to_lowercase().contains("certificate"), "{}: {e}", role.dir_name());
        assert!(process.alive(), "a refused handshake left the server up");
        drop(process);
    }
    // The server's own certificate, and every role as its client.
    let mut server = start(&pki, true, &[]).await;
    for role in Role::ALL {
        let dir = pki.0.path().join(role.dir_name());
        let credentials = Credentials::with_tls(Some(TOKEN.into()), ClientTls::from_dir(&dir).unwrap());
        replay_stats(&server.url, &credentials).await.unwrap_or_else(|e| panic!("{} as a client: {e}", role.dir_name()));
    }
    assert!(server.process.alive());
}

#[tokio::test]
async fn open_flags_open_reflection_and_metrics_and_nothing_else() {
    let pki = Pki::new();
    let server = start(&pki, true, &["--open-reflection", "--open-metrics"]).await;
    let anonymous = pki.credentials(None, Some(&pki));
    let services = list_services(&server.url, &anonymous).await.unwrap();
    assert!(services.iter().any(|s| s == "td3fd.v1.ReplayService"), "{services:?}");
    // Open metrics: no token and no client certificate, still over TLS.
    assert_eq!(scrape(server.metrics, "https", &pki.file("ca.crt"), None, None), "200 True");
    // The API is as closed as before.
    let e = refused(replay_stats(&server.url, &anonymous).await, "Stats without the token");
    assert!(e.contains("missing authorization"), "{e}");
}

#[test]
fn half_a_tls_configuration_is_an_error_that_names_the_missing_variable() {
    let pki = Pki::new();
    for (set, missing) in [(security::TLS_CERT_ENV, security::TLS_KEY_ENV), (security::TLS_KEY_ENV, security::TLS_CERT_ENV)] {
        let file = if set == security::TLS_CERT_ENV { "tls.crt" } else { "tls.key" };
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_replay-server"))
            .args(["--addr", &free_addr().to_string(), "--metrics-addr", ""])
            .env(set, pki.role_file(Role::ReplayServer, file))
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && stderr.contains(missing), "{set} alone: {stderr}");
    }
    // A key that is not the certificate's.
    let other = Pki::new();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_replay-server"))
        .args(["--addr", &free_addr().to_string(), "--metrics-addr", ""])
        .env(security::TLS_CERT_ENV, pki.role_file(Role::ReplayServer, "tls.crt"))
        .env(security::TLS_KEY_ENV, other.role_file(Role::ReplayServer, "tls.key"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("does not fit the certificate"), "{stderr}");
}

#[tokio::test]
async fn a_python_grpcio_client_calls_the_api_over_mtls_with_the_token() {
    let pki = Pki::new();
    let server = start(&pki, true, &[]).await;
    let code = r#"
import sys, grpc
target, ca, cert, key, token = sys.argv[1:6]
read = lambda p: open(p, "rb").read()
channel = grpc.secure_channel(target, grpc.ssl_channel_credentials(read(ca), read(key), read(cert)))
stats = channel.unary_unary("/td3fd.v1.ReplayService/Stats", request_serializer=lambda b: b, response_deserializer=lambda b: b)
try:
    stats(b"", metadata=[("authorization", "Bearer wrong")], timeout=10)
    print("wrong token accepted")
except grpc.RpcError as e:
    print(e.code().name)
stats(b"", metadata=[("authorization", "Bearer " + token)], timeout=10)
print("OK")
"#;
    let target = server.url.trim_start_matches("https://").to_string();
    let file = |n: &str| pki.file(n).display().to_string();
    let out = tests::run_python(code, &[&target, &file("ca.crt"), &file("tls.crt"), &file("tls.key"), TOKEN]).unwrap();
    assert_eq!(out.split_whitespace().collect::<Vec<_>>(), ["UNAUTHENTICATED", "OK"], "{out}");
}

/// Python's `grpcio-reflection` (which speaks reflection v1alpha) lists the services over mTLS
/// with the token, and is refused without it.
#[tokio::test]
async fn python_grpcio_reflection_lists_the_services_over_mtls_with_the_token() {
    let pki = Pki::new();
    let server = start(&pki, true, &[]).await;
    let code = r#"
import collections, sys, grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase
target, ca, cert, key, token = sys.argv[1:6]
read = lambda p: open(p, "rb").read()

class Details(collections.namedtuple("Details", ("method", "timeout", "metadata", "credentials", "wait_for_ready", "compression")), grpc.ClientCallDetails):
    pass

class Bearer(grpc.StreamStreamClientInterceptor):
    def __init__(self, token):
        self.token = token
    def intercept_stream_stream(self, continuation, d, requests):
        metadata = list(d.metadata or []) + [("authorization", "Bearer " + self.token)]
        return continuation(Details(d.method, d.timeout, metadata, d.credentials, d.wait_for_ready, d.compression), requests)

def services(token):
    channel = grpc.secure_channel(target, grpc.ssl_channel_credentials(read(ca), read(key), read(cert)))
    return ProtoReflectionDescriptorDatabase(grpc.intercept_channel(channel, Bearer(token))).get_services()

try:
    services("wrong")
    print("listed with a wrong token")
except grpc.RpcError as e:
    print(e.code().name)
print(" ".join(sorted(services(token))))
"#;
    let target = server.url.trim_start_matches("https://").to_string();
    let file = |n: &str| pki.file(n).display().to_string();
    let out = tests::run_python(code, &[&target, &file("ca.crt"), &file("tls.crt"), &file("tls.key"), TOKEN]).unwrap();
    let words: Vec<&str> = out.split_whitespace().collect();
    assert_eq!(words.first(), Some(&"UNAUTHENTICATED"), "{out}");
    for service in ["td3fd.v1.ReplayService", "grpc.health.v1.Health", "grpc.reflection.v1alpha.ServerReflection"] {
        assert!(words.contains(&service), "{service} not listed: {out}");
    }
}

/// The Python client example of the docs (`python/examples/grpc_client.py`), its stubs generated
/// from `td3fd.proto` alone by grpcio-tools, reads the stats and samples a batch over mTLS with
/// the token; what it reads is what was inserted.
#[tokio::test]
async fn the_python_client_generated_from_the_proto_reads_stats_and_samples() {
    let pki = Pki::new();
    let server = start(&pki, true, &["--min-size-to-sample", "1", "--samples-per-insert", "0"]).await;
    let transitions: Vec<contracts::Transition> = (0..40u8)
        .map(|k| contracts::Transition {
            observation: contracts::Observation { depth: vec![k; contracts::DEPTH_FRAME_BYTES], state: [0.1; contracts::STATE_DIM] },
            action: [0.5, 0.0, -0.5],
            reward: -0.25,
            next_observation: contracts::Observation { depth: vec![k + 1; contracts::DEPTH_FRAME_BYTES], state: [0.2; contracts::STATE_DIM] },
            terminated: k == 39,
            truncated: false,
            is_demo: false,
        })
        .collect();
    let mut writer = replay_client::ReplayWriter::new(&server.url, pki.credentials(Some(TOKEN), Some(&pki)), "python-example").unwrap();
    writer.send(transitions, 1).await;
    writer.flush().await;
    assert_eq!(writer.acked_transitions(), 40);

    let root = tests::repo_root();
    let generated = tempfile::tempdir().unwrap();
    let python = tests::venv_python().unwrap();
    let protoc = std::process::Command::new(&python)
        .args(["-m", "grpc_tools.protoc", "-I"])
        .arg(root.join("proto/proto/td3fd/v1"))
        .arg(format!("--python_out={}", generated.path().display()))
        .arg(format!("--grpc_python_out={}", generated.path().display()))
        .arg("td3fd.proto")
        .output()
        .unwrap();
    assert!(protoc.status.success(), "grpc_tools.protoc: {}", String::from_utf8_lossy(&protoc.stderr));
    let target = server.url.trim_start_matches("https://").to_string();
    let file = |n: &str| pki.file(n).display().to_string();
    let out = std::process::Command::new(&python)
        .arg(root.join("python/examples/grpc_client.py"))
        .args(["--replay", &target, "--token", TOKEN, "--ca", &file("ca.crt"), "--cert", &file("tls.crt"), "--key", &file("tls.key"), "--batch-size", "16"])
        .env("PYTHONPATH", generated.path())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(v["replay"]["size"], 40);
    assert_eq!(v["batch"]["n"], 16);
    assert_eq!(v["batch"]["depth"], serde_json::json!([16, 80, 100]));
    assert_eq!(v["batch"]["action"], serde_json::json!([16, 3]));
    assert_eq!(v["batch"]["reward_sum"], -4.0, "16 rewards of -0.25");
}

/// `buf curl` (the Buf CLI, written in Go, from PyPI's `buf-bin`: a second gRPC client written
/// elsewhere, beside grpcurl in `td3fd/tests/grpcurl.rs`, that also speaks reflection v1alpha)
/// with the local CA, a client certificate and the token lists the services through reflection
/// (v1 and v1alpha) and calls `Stats`; without the token, without a client certificate, or
/// without TLS it is refused.
#[tokio::test]
async fn buf_curl_is_served_over_mtls_with_the_token_and_refused_otherwise() {
    let pki = Pki::new();
    let server = start(&pki, true, &[]).await;
    let buf = tests::repo_root().join(".venv/bin/buf");
    let file = |n: &str| pki.file(n).display().to_string();
    let (ca, cert, key) = (file("ca.crt"), file("tls.crt"), file("tls.key"));
    let auth = format!("authorization: Bearer {TOKEN}");
    let stats = format!("{}/td3fd.v1.ReplayService/Stats", server.url);
    let run = |args: &[&str]| -> (bool, String) {
        let out = std::process::Command::new(&buf).args(["curl", "--protocol", "grpc"]).args(args).output().expect("buf (scripts/setup.sh installs buf-bin)");
        (out.status.success(), format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
    };
    let mtls = ["--cacert", ca.as_str(), "--cert", cert.as_str(), "--key", key.as_str()];
    let with_token = ["-H", auth.as_str(), "--reflect-header", "*"];

    for protocol in ["grpc-v1", "grpc-v1alpha"] {
        let (ok, out) = run(&[&mtls[..], &with_token[..], &["--reflect-protocol", protocol, "--list-services", &server.url]].concat());
        assert!(ok && out.contains("td3fd.v1.ReplayService"), "{protocol}: {out}");
    }
    let (ok, out) = run(&[&mtls[..], &with_token[..], &[stats.as_str()]].concat());
    assert!(ok && out.contains("capacity"), "Stats over mTLS with the token: {out}");

    // The token for reflection only: the call itself goes without it.
    let (ok, out) = run(&[&mtls[..], &["--reflect-header", auth.as_str(), stats.as_str()]].concat());
    let unauthenticated = |out: &str| out.to_lowercase().contains("unauthenticated") || out.contains("not authenticated");
    assert!(!ok && unauthenticated(&out), "no token: {out}");
    let (ok, out) = run(&[&mtls[..], &["--list-services", server.url.as_str()]].concat());
    assert!(!ok && unauthenticated(&out), "reflection without the token (buf words UNAUTHENTICATED as `not authenticated`): {out}");
    let (ok, out) = run(&[&["--cacert", ca.as_str()][..], &with_token[..], &[stats.as_str()]].concat());
    assert!(!ok, "no client certificate: {out}");
    let plain = stats.replacen("https://", "http://", 1);
    let (ok, out) = run(&[&["--http2-prior-knowledge"][..], &with_token[..], &[plain.as_str()]].concat());
    assert!(!ok, "no TLS: {out}");
}
