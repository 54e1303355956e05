//! Each limit of the replay server crossed on a real process (`replay-server` with the limit set
//! low where the default would take too long to reach): the call that crosses it gets
//! `RESOURCE_EXHAUSTED` naming the limit and its flag (a message too large: naming its size and
//! the limit, refused before anything is decoded), and the server goes on serving the calls
//! within the limits — the same client's next one included. Connections beyond the cap, and
//! connections that say nothing, are closed.

use std::time::{Duration, Instant};

use proto::clients::ReplayClient;
use proto::security::Credentials;
use proto::v1;
use tests::process::{Process, free_addr, wait_until_listening};
use tokio_stream::StreamExt;
use tonic::Code;

/// A `replay-server` with `flags` (metrics off, the limiter out of the way, an empty buffer, so
/// that sample calls wait).
async fn start(flags: &[&str]) -> (Process, String) {
    let addr = free_addr();
    let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_replay-server"));
    command.args(["--addr", &addr.to_string(), "--metrics-addr", "", "--samples-per-insert", "0"]).args(flags).env("RUST_LOG", "warn");
    let process = Process::start("replay-server", command);
    wait_until_listening(addr, Duration::from_secs(20)).await;
    (process, format!("http://{addr}"))
}

async fn client(url: &str) -> ReplayClient {
    proto::clients::replay(url, &Credentials::none()).await.unwrap()
}

fn stream_request(batch_size: u32, prefetch: u32) -> v1::SampleStreamRequest {
    v1::SampleStreamRequest { batch_size, prefetch, ..Default::default() }
}

/// Opens a sample stream and keeps it open (the buffer is empty, so it waits).
async fn open_stream(client: &mut ReplayClient, batch_size: u32, prefetch: u32) -> Result<tonic::Streaming<v1::SampleBatch>, tonic::Status> {
    client.sample_stream(stream_request(batch_size, prefetch)).await.map(|r| r.into_inner())
}

fn assert_refused(status: tonic::Status, code: Code, names: &str) {
    assert_eq!(status.code(), code, "{status:?}");
    assert!(status.message().contains(names), "the refusal names {names}: {}", status.message());
}

#[tokio::test]
async fn sampling_memory_is_bounded_per_stream_and_in_total() {
    let (_server, url) = start(&["--max-sample-stream-mib", "64", "--max-sample-mib", "100"]).await;
    let mut c = client(&url).await;

    // A hostile client's worst case: 4096 × (64 + 1) batches ≈ 4.3 GB.
    let e = open_stream(&mut c, 4096, 64).await.unwrap_err();
    assert_refused(e, Code::ResourceExhausted, "--max-sample-stream-mib");

    // 1000 × 3 batches ≈ 46 MiB each: two fit in 100 MiB, a third does not.
    let first = open_stream(&mut c, 1000, 2).await.unwrap();
    let second = open_stream(&mut c, 1000, 2).await.unwrap();
    let e = open_stream(&mut c, 1000, 2).await.unwrap_err();
    assert_refused(e, Code::ResourceExhausted, "--max-sample-mib");
    // A unary Sample of the same size counts too.
    let e = c.sample(v1::SampleRequest { batch_size: 4000, timeout_ms: 100, imitation: false, ..Default::default() }).await.unwrap_err();
    assert_refused(e, Code::ResourceExhausted, "--max-sample-mib");

    // A stream that ends gives its memory back.
    drop(first);
    let third = tests::process::wait_for("the first stream's memory to be given back", Duration::from_secs(10), || {
        let mut c = c.clone();
        async move { open_stream(&mut c, 1000, 2).await.map_err(|e| e.to_string()) }
    })
    .await;
    c.stats(v1::StatsRequest {}).await.unwrap();
    drop((second, third));
}

#[tokio::test]
async fn open_streams_are_bounded_over_all_connections() {
    let (_server, url) = start(&["--max-streams", "2"]).await;
    let (mut a, mut b) = (client(&url).await, client(&url).await);
    let first = open_stream(&mut a, 8, 1).await.unwrap();
    let _second = open_stream(&mut b, 8, 1).await.unwrap();
    // The third, on either connection: refused by name; insert streams count too.
    let e = open_stream(&mut a, 8, 1).await.unwrap_err();
    assert_refused(e, Code::ResourceExhausted, "--max-streams");
    let e = b.insert(tokio_stream::iter(Vec::<v1::InsertRequest>::new())).await.unwrap_err();
    assert_refused(e, Code::ResourceExhausted, "--max-streams");
    // Unary calls are not streams: still served.
    a.stats(v1::StatsRequest {}).await.unwrap();
    drop(first);
    tests::process::wait_for("a stream slot to free up", Duration::from_secs(10), || {
        let mut a = a.clone();
        async move { open_stream(&mut a, 8, 1).await.map(drop).map_err(|e| e.to_string()) }
    })
    .await;
}

#[tokio::test]
async fn streams_beyond_the_per_connection_limit_wait_on_that_connection_only() {
    let (_server, url) = start(&["--max-streams-per-connection", "2"]).await;
    let mut one = client(&url).await;
    let first = open_stream(&mut one, 8, 1).await.unwrap();
    let _second = open_stream(&mut one, 8, 1).await.unwrap();
    // The third call on this connection waits for HTTP/2 stream credit …
    let mut waiting = one.clone();
    let third = tokio::spawn(async move { waiting.stats(v1::StatsRequest {}).await.map(drop) });
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert!(!third.is_finished(), "a third stream on a connection limited to two was served at once");
    // … while another connection is served …
    client(&url).await.stats(v1::StatsRequest {}).await.unwrap();
    // … and it goes through once one of the two ends.
    drop(first);
    tokio::time::timeout(Duration::from_secs(20), third).await.expect("the waiting call to be served").unwrap().unwrap();
}

#[tokio::test]
async fn a_unary_sample_waits_at_most_the_cap_and_shutdown_ends_the_wait() {
    let (mut server, url) = start(&["--max-sample-wait-s", "30"]).await;
    let mut c = client(&url).await;
    let e = c.sample(v1::SampleRequest { batch_size: 8, timeout_ms: 86_400_000, imitation: false, ..Default::default() }).await.unwrap_err();
    assert_refused(e, Code::ResourceExhausted, "--max-sample-wait-s");
    // Within the cap, an empty buffer is a deadline, as before.
    let e = c.sample(v1::SampleRequest { batch_size: 8, timeout_ms: 200, imitation: false, ..Default::default() }).await.unwrap_err();
    assert_eq!(e.code(), Code::DeadlineExceeded, "{e:?}");

    // A call waiting (up to 25 s) when the server is told to stop ends then, and the server exits.
    let mut waiting = c.clone();
    let call =
        tokio::spawn(async move { waiting.sample(v1::SampleRequest { batch_size: 8, timeout_ms: 25_000, imitation: false, ..Default::default() }).await });
    tokio::time::sleep(Duration::from_millis(300)).await;
    let stopped = Instant::now();
    let status = tokio::task::spawn_blocking(move || server.sigterm_status()).await.unwrap();
    assert!(status.success(), "replay-server exited with {status}");
    let e = call.await.unwrap().unwrap_err();
    assert!(stopped.elapsed() < Duration::from_secs(20), "shutdown waited {:?} for the Sample call", stopped.elapsed());
    assert!(matches!(e.code(), Code::Unavailable | Code::Cancelled | Code::Unknown), "{e:?}");
}

#[tokio::test]
async fn a_message_larger_than_the_largest_valid_request_is_refused_before_decoding() {
    let (_server, url) = start(&[]).await;
    let mut c = client(&url).await;
    let observation =
        || Some(v1::Observation { depth: vec![7; contracts::DEPTH_FRAME_BYTES].into(), width: 100, height: 80, state: vec![0.0; contracts::STATE_DIM] });
    let transition =
        v1::Transition { observation: observation(), action: vec![0.0; contracts::ACTION_DIM], next_observation: observation(), ..Default::default() };
    let n = proto::domain::MAX_INSERT_REQUEST_BYTES / (2 * contracts::DEPTH_FRAME_BYTES) + 16;
    let request = v1::InsertRequest { actor_id: "big".into(), sequence: 1, incarnation: 1, transitions: vec![transition; n], policy_version: 0 };
    let mut acks = c.insert(tokio_stream::iter([request])).await.unwrap().into_inner();
    let e = acks.next().await.expect("a status").unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains(&proto::domain::MAX_INSERT_REQUEST_BYTES.to_string()), "names the limit: {}", e.message());
    let stats = client(&url).await.stats(v1::StatsRequest {}).await.unwrap().into_inner();
    assert_eq!(stats.actor_inserts_total, 0, "nothing of the refused message was stored");

    // A unary call too: the insert's bytes sent to Sample (refused before they are decoded).
    let channel = tonic::transport::Channel::from_shared(url.clone()).unwrap().connect().await.unwrap();
    let mut raw = tonic::client::Grpc::new(channel).max_encoding_message_size(proto::serve::MAX_MESSAGE_BYTES);
    raw.ready().await.unwrap();
    let request = v1::InsertRequest {
        actor_id: "big".into(),
        sequence: 1,
        incarnation: 1,
        transitions: vec![v1::Transition { action: vec![0.0; 1 << 20], ..Default::default() }; 4],
        policy_version: 0,
    };
    let path = tonic::codegen::http::uri::PathAndQuery::from_static("/td3fd.v1.ReplayService/Sample");
    let e = raw.unary::<_, v1::SampleBatch, _>(tonic::Request::new(request), path, tonic_prost::ProstCodec::default()).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains(&proto::domain::MAX_INSERT_REQUEST_BYTES.to_string()), "names the limit: {}", e.message());
    client(&url).await.stats(v1::StatsRequest {}).await.expect("the server serves on");
}

/// `--max-connections`: a connection beyond the cap is closed at once (its calls fail
/// `UNAVAILABLE`) while those within it are served, and a freed place is taken again.
#[tokio::test]
async fn connections_beyond_the_cap_are_closed_and_the_rest_served() {
    let (_server, url) = start(&["--max-connections", "2"]).await;
    let mut first = client(&url).await;
    let mut second = client(&url).await;
    first.stats(v1::StatsRequest {}).await.unwrap();
    second.stats(v1::StatsRequest {}).await.unwrap();
    let e = match proto::clients::replay(&url, &Credentials::none()).await {
        Err(e) => format!("{e:#}"),
        Ok(mut third) => format!("{:?}", third.stats(v1::StatsRequest {}).await.expect_err("a third connection is not served")),
    };
    assert!(!e.is_empty());
    first.stats(v1::StatsRequest {}).await.expect("the first connection is still served");
    drop(first);
    // The freed place is taken by the next connection (the server notices the close at once).
    tests::process::wait_for("a connection in the freed place", Duration::from_secs(10), || {
        let url = url.clone();
        async move {
            let mut c = proto::clients::replay(&url, &Credentials::none()).await.map_err(|e| format!("{e:#}"))?;
            c.stats(v1::StatsRequest {}).await.map_err(|e| e.to_string())
        }
    })
    .await;
    second.stats(v1::StatsRequest {}).await.unwrap();
}

/// `--idle-timeout-s`: a connection that never says anything is closed; a live client, quiet
/// for longer than that but answering keepalive pings, is not.
#[tokio::test]
async fn a_silent_connection_is_closed_and_a_quiet_live_client_kept() {
    use tokio::io::AsyncReadExt;
    let (_server, url) = start(&["--idle-timeout-s", "3", "--keepalive-interval-s", "1", "--keepalive-timeout-s", "1"]).await;
    let mut live = client(&url).await;
    live.stats(v1::StatsRequest {}).await.unwrap();
    let mut silent = tokio::net::TcpStream::connect(url.trim_start_matches("http://")).await.unwrap();
    let opened = Instant::now();
    let mut byte = [0u8; 64];
    // The server's side of HTTP/2 may write its preface; then the connection is closed.
    let closed = tokio::time::timeout(Duration::from_secs(20), async {
        loop {
            match silent.read(&mut byte).await {
                Ok(0) | Err(_) => return,
                Ok(_) => continue,
            }
        }
    })
    .await;
    assert!(closed.is_ok(), "a silent connection was kept for 20 s");
    assert!(opened.elapsed() >= Duration::from_secs(2), "closed after {:?}, before the idle timeout", opened.elapsed());
    tokio::time::sleep(Duration::from_secs(2)).await;
    live.stats(v1::StatsRequest {}).await.expect("the quiet live client's connection is kept");
}

#[test]
fn an_idle_timeout_shorter_than_a_keepalive_round_is_refused_at_start() {
    let addr = free_addr();
    let output = tests::process::run_bounded(
        {
            let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_replay-server"));
            c.args(["--addr", &addr.to_string(), "--metrics-addr", "", "--idle-timeout-s", "20"]);
            c
        },
        Duration::from_secs(20),
        "replay-server with a short idle timeout",
    );
    assert!(!output.status.success());
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("--idle-timeout-s 20 must be longer"), "{stderr}");
}

/// A sample stream whose client keeps it open but stops reading (a learner that has finished its
/// schedule) does not hold up shutdown once its channel is full: SIGTERM ends it and the server
/// exits.
#[tokio::test]
async fn a_sample_stream_nobody_reads_does_not_hold_up_shutdown() {
    let (mut server, url) = start(&["--min-size-to-sample", "1"]).await;
    let mut c = client(&url).await;
    let observation =
        || Some(v1::Observation { depth: vec![7; contracts::DEPTH_FRAME_BYTES].into(), width: 100, height: 80, state: vec![0.0; contracts::STATE_DIM] });
    let transition =
        v1::Transition { observation: observation(), action: vec![0.0; contracts::ACTION_DIM], next_observation: observation(), ..Default::default() };
    let request = v1::InsertRequest { actor_id: "writer".into(), sequence: 1, incarnation: 1, transitions: vec![transition; 16], policy_version: 0 };
    let mut acks = c.insert(tokio_stream::iter([request])).await.unwrap().into_inner();
    acks.next().await.expect("an ack").unwrap();
    let unread = open_stream(&mut c, 8, 1).await.unwrap();
    // The stream's one prefetched batch fills its channel and the next waits to be sent.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let stopped = Instant::now();
    let status = tokio::task::spawn_blocking(move || server.sigterm_status()).await.unwrap();
    assert!(status.success(), "replay-server exited with {status}");
    assert!(stopped.elapsed() < Duration::from_secs(20), "shutdown waited {:?} for a stream nobody reads", stopped.elapsed());
    drop(unread);
}
