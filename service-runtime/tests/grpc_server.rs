//! `GrpcServer` hosts a service the way every td3fd server does: over TLS, with the token in
//! front of the API and reflection, health open to probes, reflection in v1 and v1alpha, and the
//! service marked SERVING. The hosted service here is a stand-in `td3fd.v1.LearnerService` that
//! answers `Status` only.

use std::pin::Pin;

use proto::auth::AttachBearer;
use proto::limits::ServerLimits;
use proto::security::{ClientTls, Credentials, ServerSecurity, ServerTls};
use proto::v1;
use proto::v1::learner_service_server::{LearnerService, LearnerServiceServer};
use service_runtime::grpc::GrpcServer;
use tokio_stream::StreamExt;
use tonic::{Request, Response, Status};
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

const TOKEN: &str = "grpc-server-test-token";

/// A learner that answers `Status` with one field set, and nothing else.
struct StatusOnly;

#[tonic::async_trait]
impl LearnerService for StatusOnly {
    type StreamPolicyStream = Pin<Box<dyn tokio_stream::Stream<Item = Result<v1::PolicyUpdate, Status>> + Send>>;

    async fn stream_policy(&self, _: Request<v1::PolicyRequest>) -> Result<Response<Self::StreamPolicyStream>, Status> {
        Err(Status::unimplemented("not in this test"))
    }

    async fn report_episodes(&self, _: Request<v1::ReportEpisodesRequest>) -> Result<Response<v1::ReportEpisodesResponse>, Status> {
        Err(Status::unimplemented("not in this test"))
    }

    async fn status(&self, _: Request<v1::StatusRequest>) -> Result<Response<v1::LearnerStatus>, Status> {
        Ok(Response::new(v1::LearnerStatus { phase: "test".into(), ..Default::default() }))
    }
}

/// The service names reflection lists in the protocol module `$pb` (`v1` or `v1alpha`: the same
/// messages under two packages), or the refusal's code.
macro_rules! reflected_services {
    ($pb:ident, $channel:expr, $token:expr) => {{
        use tonic_reflection::pb::$pb as pb;
        let mut client = pb::server_reflection_client::ServerReflectionClient::with_interceptor($channel, AttachBearer::new($token).unwrap());
        let request = pb::ServerReflectionRequest {
            host: String::new(),
            message_request: Some(pb::server_reflection_request::MessageRequest::ListServices(String::new())),
        };
        match client.server_reflection_info(tokio_stream::iter([request])).await {
            Err(s) => Err(s.code()),
            Ok(answers) => match answers.into_inner().next().await {
                Some(Ok(pb::ServerReflectionResponse {
                    message_response: Some(pb::server_reflection_response::MessageResponse::ListServicesResponse(list)),
                    ..
                })) => Ok(list.service.into_iter().map(|s| s.name).collect::<Vec<String>>()),
                Some(Err(s)) => Err(s.code()),
                other => panic!("not a service list: {other:?}"),
            },
        }
    }};
}

#[tokio::test]
async fn a_service_is_served_with_tls_the_token_health_and_both_reflections() {
    let pki = tempfile::tempdir().unwrap();
    proto::security::local_ca::generate(&[], 1).unwrap().write_to(pki.path()).unwrap();
    let server = pki.path().join("replay-server");
    let tls = ServerTls::from_files(&server.join("tls.crt"), &server.join("tls.key"), None).unwrap();
    let security = ServerSecurity { tls: Some(tls), ..ServerSecurity::with_token(Some(TOKEN.into())) };
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("https://127.0.0.1:{}", listener.local_addr().unwrap().port());
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(GrpcServer::new(security, ServerLimits::default()).serve(listener, LearnerServiceServer::new(StatusOnly), async move {
        let _ = stopped.await;
    }));

    let client_tls = || ClientTls::from_files(&pki.path().join("ca/ca.crt"), None, None).unwrap();
    let connect = |token: Option<&str>| {
        let (credentials, url) = (Credentials::with_tls(token.map(String::from), client_tls()), url.clone());
        async move { credentials.endpoint(&url).unwrap().connect().await.unwrap() }
    };

    // Health answers without the token, and says the hosted service is serving.
    let mut health = None;
    for _ in 0..100 {
        let channel = Credentials::with_tls(None, client_tls()).endpoint(&url).unwrap().connect().await;
        if let Ok(channel) = channel {
            health =
                Some(HealthClient::new(channel).check(HealthCheckRequest { service: "td3fd.v1.LearnerService".into() }).await.unwrap().into_inner().status);
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    assert_eq!(health, Some(ServingStatus::Serving as i32), "health of the hosted service");

    // The API with the token answers; without it, it is refused.
    let with_token = connect(Some(TOKEN)).await;
    let mut learner = v1::learner_service_client::LearnerServiceClient::with_interceptor(with_token.clone(), AttachBearer::new(Some(TOKEN)).unwrap());
    assert_eq!(learner.status(v1::StatusRequest {}).await.unwrap().into_inner().phase, "test");
    let without = connect(None).await;
    let refused = v1::learner_service_client::LearnerServiceClient::new(without.clone()).status(v1::StatusRequest {}).await.unwrap_err();
    assert_eq!(refused.code(), tonic::Code::Unauthenticated, "{refused:?}");

    // Reflection in both protocols lists the API and health, with the token only.
    let listed = [("v1", reflected_services!(v1, with_token.clone(), Some(TOKEN))), ("v1alpha", reflected_services!(v1alpha, with_token.clone(), Some(TOKEN)))];
    let refused = [("v1", reflected_services!(v1, without.clone(), None)), ("v1alpha", reflected_services!(v1alpha, without.clone(), None))];
    for (protocol, services) in listed {
        let services = services.unwrap();
        for expected in ["td3fd.v1.LearnerService", "grpc.health.v1.Health"] {
            assert!(services.iter().any(|s| s == expected), "{protocol} lists {services:?}, not {expected}");
        }
    }
    for (protocol, answer) in refused {
        assert_eq!(answer.unwrap_err(), tonic::Code::Unauthenticated, "{protocol} without the token");
    }

    // Plain text to a TLS server gets nowhere.
    let plain = tonic::transport::Endpoint::from_shared(url.replace("https://", "http://")).unwrap().connect().await;
    if let Ok(channel) = plain {
        assert!(HealthClient::new(channel).check(HealthCheckRequest::default()).await.is_err(), "a plain-text call to a TLS server");
    }

    stop.send(()).unwrap();
    server.await.unwrap().unwrap();
}
