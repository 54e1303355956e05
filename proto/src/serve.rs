//! What every td3fd service serves besides its own API, and the shared server limits.
//!
//! - [`reflection_service`] and [`reflection_service_v1alpha`]: gRPC server reflection (v1, and
//!   the v1alpha that Python's `grpcio-reflection` and Postman speak) for `td3fd.v1` and
//!   `grpc.health.v1`, so `grpcurl -H 'authorization: Bearer …' HOST:PORT list` works without
//!   .proto files.
//! - [`server_builder`]: tonic's server with the td3fd transport settings and TLS.
//! - [`health_reporter`]: the standard `grpc.health.v1` service; each server marks its own
//!   service serving once it is ready (docker and Kubernetes probe it).
//! - [`invalid_argument`]: the one mapping from a rejected field to a gRPC status.

use contracts::InvalidField;
use tonic::Status;
use tonic::service::interceptor::InterceptedService;

use crate::auth::RequireBearer;
use crate::limits::ServerLimits;
use crate::security::ServerSecurity;

pub use tonic_health::server::{HealthReporter, health_reporter};

/// Largest message a td3fd client decodes and a server encodes: policy weights and large sample
/// batches exceed tonic's 4 MiB default (a batch of `MAX_SAMPLE_BATCH` transitions is ≈ 66 MB).
/// What a server decodes is bounded tighter, by its largest valid request
/// (`domain::MAX_INSERT_REQUEST_BYTES`, `domain::MAX_LEARNER_REQUEST_BYTES`).
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024 * 1024;

/// HTTP/2 flow-control windows for every td3fd server and client. The 64 KiB default stalls a
/// stream of megabyte batches (64 transitions of two depth frames each) on round trips.
pub const STREAM_WINDOW_BYTES: u32 = 8 * 1024 * 1024;
/// Connection-level window (several streams share a connection).
pub const CONNECTION_WINDOW_BYTES: u32 = 32 * 1024 * 1024;

/// A td3fd server: tonic's, with [`crate::limits::OversizeLayer`] around every service.
pub type TdServer = tonic::transport::Server<tower_layer::Stack<crate::limits::OversizeLayer, tower_layer::Identity>>;

/// A server builder with the td3fd transport settings, the connection limits of `limits` and,
/// when `security` has it, TLS (handshakes bounded by [`crate::limits::TLS_HANDSHAKE_TIMEOUT`]).
/// Serve it on [`ServerLimits::incoming`] for the connection cap and idle timeout.
pub fn server_builder(security: &ServerSecurity, limits: &ServerLimits) -> Result<TdServer, tonic::transport::Error> {
    let builder = limits.apply(
        tonic::transport::Server::builder()
            .initial_stream_window_size(STREAM_WINDOW_BYTES)
            .initial_connection_window_size(CONNECTION_WINDOW_BYTES)
            .tcp_nodelay(true),
    );
    let builder = match &security.tls {
        Some(tls) => builder.tls_config(tls.tonic_config().timeout(crate::limits::TLS_HANDSHAKE_TIMEOUT))?,
        None => builder,
    };
    Ok(builder.layer(crate::limits::OversizeLayer))
}

/// A client endpoint with the td3fd transport settings (TLS and the token:
/// [`crate::security::Credentials::endpoint`]).
pub(crate) fn endpoint(url: &str) -> Result<tonic::transport::Endpoint, tonic::transport::Error> {
    Ok(tonic::transport::Endpoint::from_shared(url.to_owned())?
        .initial_stream_window_size(STREAM_WINDOW_BYTES)
        .initial_connection_window_size(CONNECTION_WINDOW_BYTES)
        .tcp_nodelay(true)
        .connect_timeout(std::time::Duration::from_secs(5)))
}

/// The reflection service for everything a td3fd server exposes, behind the bearer token
/// unless `security.open_reflection`.
pub fn reflection_service(
    security: &ServerSecurity,
) -> InterceptedService<tonic_reflection::server::v1::ServerReflectionServer<impl tonic_reflection::server::v1::ServerReflection>, RequireBearer> {
    let reflection = reflection_builder().build_v1().expect("the embedded descriptor sets are valid");
    InterceptedService::new(reflection, reflection_access(security))
}

/// [`reflection_service`] in reflection's older `v1alpha` protocol, which Python's
/// `grpcio-reflection`, Postman and other clients still speak; the same services and access.
pub fn reflection_service_v1alpha(
    security: &ServerSecurity,
) -> InterceptedService<tonic_reflection::server::v1alpha::ServerReflectionServer<impl tonic_reflection::server::v1alpha::ServerReflection>, RequireBearer> {
    let reflection = reflection_builder().build_v1alpha().expect("the embedded descriptor sets are valid");
    InterceptedService::new(reflection, reflection_access(security))
}

/// What both reflection protocols describe: our services and gRPC health.
fn reflection_builder() -> tonic_reflection::server::Builder<'static> {
    tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(crate::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
}

/// Who may ask: anyone with `--open-reflection`, else bearers of the token.
fn reflection_access(security: &ServerSecurity) -> RequireBearer {
    RequireBearer::new(if security.open_reflection { None } else { security.token.clone() })
}

/// `INVALID_ARGUMENT` whose message starts with the offending field's path.
pub fn invalid_argument(e: &InvalidField) -> Status {
    Status::invalid_argument(e.to_string())
}

#[cfg(test)]
mod tests {
    use tokio_stream::StreamExt;
    use tokio_stream::wrappers::TcpListenerStream;
    use tonic::transport::{Channel, Server};
    use tonic_health::pb::HealthCheckRequest;
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::health_client::HealthClient;
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;

    use super::*;

    #[tokio::test]
    async fn health_and_reflection_are_served() {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (reporter, health) = health_reporter();
        reporter.set_service_status("td3fd.v1.ReplayService", tonic_health::ServingStatus::Serving).await;
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(
            Server::builder()
                .add_service(health)
                .add_service(reflection_service(&ServerSecurity::open()))
                .add_service(reflection_service_v1alpha(&ServerSecurity::open()))
                .serve_with_incoming_shutdown(TcpListenerStream::new(listener), async {
                    stopped.await.ok();
                }),
        );

        let channel = Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
        let status =
            HealthClient::new(channel.clone()).check(HealthCheckRequest { service: "td3fd.v1.ReplayService".into() }).await.unwrap().into_inner().status;
        assert_eq!(status, ServingStatus::Serving as i32);

        let request = ServerReflectionRequest { host: String::new(), message_request: Some(MessageRequest::ListServices(String::new())) };
        let mut responses = ServerReflectionClient::new(channel).server_reflection_info(tokio_stream::iter([request])).await.unwrap().into_inner();
        let Some(MessageResponse::ListServicesResponse(list)) = responses.next().await.unwrap().unwrap().message_response else {
            panic!("expected a service list")
        };
        let names: Vec<_> = list.service.into_iter().map(|s| s.name).collect();
        for expected in ["td3fd.v1.ReplayService", "td3fd.v1.LearnerService", "grpc.health.v1.Health"] {
            assert!(names.iter().any(|n| n == expected), "{expected} missing from {names:?}");
        }

        // The same list in v1alpha.
        use tonic_reflection::pb::v1alpha as alpha;
        let request = alpha::ServerReflectionRequest {
            host: String::new(),
            message_request: Some(alpha::server_reflection_request::MessageRequest::ListServices(String::new())),
        };
        let channel = Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
        let mut responses = alpha::server_reflection_client::ServerReflectionClient::new(channel)
            .server_reflection_info(tokio_stream::iter([request]))
            .await
            .unwrap()
            .into_inner();
        let Some(alpha::server_reflection_response::MessageResponse::ListServicesResponse(list)) = responses.next().await.unwrap().unwrap().message_response
        else {
            panic!("expected a v1alpha service list")
        };
        let alpha_names: Vec<_> = list.service.into_iter().map(|s| s.name).collect();
        for expected in ["td3fd.v1.ReplayService", "td3fd.v1.LearnerService", "grpc.health.v1.Health", "grpc.reflection.v1alpha.ServerReflection"] {
            assert!(alpha_names.iter().any(|n| n == expected), "{expected} missing from the v1alpha list {alpha_names:?}");
        }
        stop.send(()).unwrap();
        server.await.unwrap().unwrap();
    }

    #[test]
    fn invalid_argument_carries_the_field() {
        let status = invalid_argument(&InvalidField::new("transitions[0].action", "entry 0 is NaN, not a finite number"));
        assert_eq!(status.code(), tonic::Code::InvalidArgument);
        assert!(status.message().starts_with("transitions[0].action:"));
    }
}
