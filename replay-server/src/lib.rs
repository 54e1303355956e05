//! `replay_server`: the TD3fD replay service.
//!
//! - [`cli`]: the command line (the binary and `td3fd replay-server`).
//! - [`buffer`]: FIFO ring with shared depth frames, demo pinning and per-writer dedupe.
//! - [`limiter`]: Reverb-style rate limiting (minimum size, samples-per-insert with error buffer).
//! - [`limits`]: what gRPC callers may hold (sampling memory, unary waits; connection limits are
//!   `proto::limits`).
//! - [`snapshot`]: atomic, checksummed, versioned snapshots.
//! - [`wal`]: the write-ahead log with group commit that makes an ack durable.
//! - [`replay`]: the shared core every intake and sampler uses ([`Replay`]), with deadlines.
//! - [`grpc`]: `td3fd.v1.ReplayService` over tonic.
//! - [`shm`]: same-host intake over iceoryx2 shared memory into the same core, frames stored in
//!   place from the actors' arenas.
//!
//! The actors' side (writers over both transports, the shared-memory batch layout and frame
//! arenas, [`WriterKey`]) is the `replay_client` crate, which this one uses for the contracts
//! both ends share.
//!
//! [`run`] serves it all (plus health, reflection and Prometheus metrics) until shutdown, then
//! writes a final snapshot. The binary in `main.rs` only parses arguments and calls it.

pub mod arena;
pub mod buffer;
pub mod cli;
pub mod grpc;
pub mod limiter;
pub mod limits;
pub mod replay;
pub mod shm;
pub mod shm_batch;
pub mod snapshot;
pub mod wal;

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Result;
use proto::security::ServerSecurity;
use proto::serve::MAX_MESSAGE_BYTES;
use proto::v1::replay_service_server::ReplayServiceServer;
use service_runtime::grpc::GrpcServer;
use tokio::net::TcpListener;
use tracing::{info, warn};

pub use crate::limiter::RateLimiterConfig;
pub use crate::limits::ReplayLimits;
pub use crate::replay::{Durability, Replay, ReplayConfig, ReplayError};
pub use replay_client::WriterKey;

/// How long shutdown waits for open streams to end before it drops their connections.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(10);

/// Serves the replay service on `listener` (and metrics on `metrics`) until `shutdown`
/// resolves; then stops accepting, lets in-flight calls end (for at most 10 s), and writes a final snapshot.
pub async fn run(
    listener: TcpListener,
    metrics: Option<TcpListener>,
    config: ReplayConfig,
    security: ServerSecurity,
    limits: ReplayLimits,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<()> {
    let replay = Arc::new(Replay::open(config)?);
    serve(listener, metrics, replay, security, limits, shutdown).await
}

/// As [`run`], for an already opened core (tests keep a handle on it).
pub async fn serve(
    listener: TcpListener,
    metrics: Option<TcpListener>,
    replay: Arc<Replay>,
    security: ServerSecurity,
    limits: ReplayLimits,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<()> {
    let (stop_tx, _) = tokio::sync::broadcast::channel::<()>(1);
    let r = replay.clone();
    let mut server = GrpcServer::new(security, limits.server).metrics(metrics, Arc::new(move || r.metrics()));
    if let Some(period) = replay.config().snapshot_interval.filter(|_| replay.config().snapshot_path.is_some()) {
        let r = replay.clone();
        let mut stop = stop_tx.subscribe();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(period);
            tick.tick().await;
            loop {
                tokio::select! {
                    _ = tick.tick() => if let Err(e) = r.snapshot().await { warn!(error = %e, "periodic snapshot failed") },
                    _ = stop.recv() => return,
                }
            }
        });
    }

    if let Some(expiry) = replay.config().writer_idle_expiry {
        let r = replay.clone();
        let mut stop = stop_tx.subscribe();
        tokio::spawn(async move {
            let mut tick = tokio::time::interval((expiry / 10).clamp(Duration::from_secs(1), Duration::from_secs(60)));
            loop {
                tokio::select! {
                    _ = tick.tick() => { r.forget_idle_writers(); }
                    _ = stop.recv() => return,
                }
            }
        });
    }

    let shm_stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let shm = match replay.config().iceoryx2_service.clone() {
        Some(name) => {
            // Health follows the intake: NOT_SERVING until it takes batches and again if its
            // thread ends (an error, a panic) before shutdown, so that probes see a server
            // that runs without the intake it was asked for.
            server = server.health_set_by_service();
            server.health().set_not_serving::<ReplayServiceServer<grpc::ReplayGrpc>>().await;
            let (state_tx, state) = tokio::sync::watch::channel(false);
            tokio::spawn(follow_intake(state, server.health(), shm_stop.clone()));
            let (r, stop, handle) = (replay.clone(), shm_stop.clone(), tokio::runtime::Handle::current());
            Some(std::thread::Builder::new().name("iceoryx2-intake".into()).spawn(move || {
                /// Reports the intake gone however its thread ends.
                struct Gone(tokio::sync::watch::Sender<bool>);
                impl Drop for Gone {
                    fn drop(&mut self) {
                        self.0.send_replace(false);
                    }
                }
                let gone = Gone(state_tx);
                shm::serve(r, &name, handle, stop, || {
                    gone.0.send_replace(true);
                })
            })?)
        }
        None => None,
    };
    let (closing_tx, closing) = tokio::sync::watch::channel(false);
    let (began_tx, began) = tokio::sync::oneshot::channel::<()>();
    let shutdown = async move {
        shutdown.await;
        info!("shutting down: closing open streams");
        let _ = closing_tx.send(true);
        let _ = began_tx.send(());
    };
    let service = ReplayServiceServer::new(grpc::ReplayGrpc::new(replay.clone(), closing, &limits))
        .max_decoding_message_size(proto::domain::MAX_INSERT_REQUEST_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES);
    // Graceful shutdown waits for every open stream to finish sending, which a client that keeps
    // a stream open without reading it (a learner that finished its schedule) never lets happen:
    // past the grace period the connections are dropped, and the snapshot is written all the same.
    let grace = async {
        if began.await.is_ok() {
            tokio::time::sleep(SHUTDOWN_GRACE).await;
        } else {
            std::future::pending::<()>().await;
        }
    };
    tokio::select! {
        served = server.serve(listener, service, shutdown) => served?,
        () = grace => warn!(grace_s = SHUTDOWN_GRACE.as_secs(), "streams still open after the grace period (clients not reading them); closing their connections"),
    }
    let _ = stop_tx.send(());
    shm_stop.store(true, std::sync::atomic::Ordering::Relaxed);
    if let Some(thread) = shm {
        let r = tokio::task::spawn_blocking(move || thread.join()).await?;
        match r {
            Ok(Err(e)) => warn!(error = %e, "iceoryx2 intake failed"),
            Err(_) => warn!("iceoryx2 intake thread panicked"),
            Ok(Ok(())) => {}
        }
    }
    if replay.config().snapshot_path.is_some() {
        replay.snapshot().await?;
    }
    info!("replay server stopped");
    Ok(())
}

/// Sets the replay service's health from the iceoryx2 intake's state (`true`: taking batches)
/// until the intake thread is gone.
async fn follow_intake(mut state: tokio::sync::watch::Receiver<bool>, reporter: proto::serve::HealthReporter, stopping: Arc<std::sync::atomic::AtomicBool>) {
    loop {
        if *state.borrow_and_update() {
            reporter.set_serving::<ReplayServiceServer<grpc::ReplayGrpc>>().await;
        } else {
            reporter.set_not_serving::<ReplayServiceServer<grpc::ReplayGrpc>>().await;
        }
        if state.changed().await.is_err() {
            break;
        }
    }
    reporter.set_not_serving::<ReplayServiceServer<grpc::ReplayGrpc>>().await;
    if !stopping.load(std::sync::atomic::Ordering::Relaxed) {
        warn!("the iceoryx2 intake thread ended before shutdown; health is NOT_SERVING");
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;
    use std::sync::atomic::AtomicBool;
    use std::time::Duration;

    use tonic_health::pb::health_check_response::ServingStatus;

    use super::*;

    /// The intake thread's end (an error, a panic: its `Gone` guard drops the sender) turns the
    /// replay service's health NOT_SERVING, whatever it was.
    #[tokio::test]
    async fn health_turns_not_serving_when_the_intake_thread_ends() {
        let (reporter, health) = proto::serve::health_reporter();
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        tokio::spawn(tonic::transport::Server::builder().add_service(health).serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)));
        let status = || async move {
            let channel = tonic::transport::Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
            let request = tonic_health::pb::HealthCheckRequest { service: "td3fd.v1.ReplayService".into() };
            tonic_health::pb::health_client::HealthClient::new(channel).check(request).await.unwrap().into_inner().status
        };
        let wait_for = |want: ServingStatus| async move {
            ::tests::process::wait_for(&format!("health {want:?}"), Duration::from_secs(10), || async move {
                let now = status().await;
                if now == want as i32 { Ok(()) } else { Err(format!("{now}")) }
            })
            .await
        };

        let (intake, state) = tokio::sync::watch::channel(false);
        tokio::spawn(follow_intake(state, reporter, Arc::new(AtomicBool::new(false))));
        wait_for(ServingStatus::NotServing).await;
        intake.send_replace(true);
        wait_for(ServingStatus::Serving).await;
        drop(intake); // the thread is gone
        wait_for(ServingStatus::NotServing).await;
    }
}
