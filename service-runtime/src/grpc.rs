//! One way to serve a td3fd gRPC service, for every process that has one.
//!
//! [`GrpcServer`] puts around a service's own API what every td3fd server serves: TLS or mTLS
//! and the transport settings ([`proto::serve::server_builder`]), the connection limits
//! ([`ServerLimits::incoming`]), the bearer token in front of the API, `grpc.health.v1`, server
//! reflection in its v1 and v1alpha protocols, the Prometheus `/metrics` endpoint, and graceful
//! shutdown (in-flight calls end, then the metrics endpoint stops). A service is then one call:
//!
//! ```ignore
//! GrpcServer::new(security, limits).metrics(listener, render).serve(listener, MyServiceServer::new(api), shutdown).await?
//! ```

use std::convert::Infallible;
use std::future::Future;
use std::sync::Arc;

use anyhow::{Context, Result};
use proto::auth::RequireBearer;
use proto::limits::ServerLimits;
use proto::security::ServerSecurity;
use proto::serve::{HealthReporter, reflection_service, reflection_service_v1alpha, server_builder};
use tokio::net::TcpListener;
use tonic::body::Body;
use tonic::codegen::Service;
use tonic::codegen::http::{Request, Response};
use tonic::server::NamedService;
use tonic::service::interceptor::InterceptedService;
use tonic_health::pb::health_server::HealthServer;
use tonic_health::server::HealthService;
use tracing::info;

use crate::{MetricsAccess, serve_metrics};

/// What `/metrics` shows: the Prometheus text of the moment it is asked.
pub type MetricsText = Arc<dyn Fn() -> String + Send + Sync>;

/// A td3fd gRPC server for one service, with everything every td3fd server serves beside it.
pub struct GrpcServer {
    security: ServerSecurity,
    limits: ServerLimits,
    health: HealthReporter,
    serving_at_start: bool,
    metrics: Option<(TcpListener, MetricsText)>,
}

impl GrpcServer {
    /// A server with `security` (TLS, mTLS, the token, what is open) and `limits`.
    pub fn new(security: ServerSecurity, limits: ServerLimits) -> GrpcServer {
        GrpcServer { security, limits, health: HealthReporter::new(), serving_at_start: true, metrics: None }
    }

    /// The service's `grpc.health.v1` status, for a service whose readiness changes while it
    /// runs (with [`GrpcServer::health_set_by_service`]).
    pub fn health(&self) -> HealthReporter {
        self.health.clone()
    }

    /// The service's health is the service's to set through [`GrpcServer::health`], from before
    /// the server listens; by default it is SERVING once the server listens.
    pub fn health_set_by_service(mut self) -> GrpcServer {
        self.serving_at_start = false;
        self
    }

    /// Also serve `/metrics` on `listener` (none: no metrics endpoint), behind the same TLS and
    /// token as the API unless the security opens it.
    pub fn metrics(mut self, listener: Option<TcpListener>, text: MetricsText) -> GrpcServer {
        self.metrics = listener.map(|l| (l, text));
        self
    }

    /// Serves `service` behind the token on `listener` until `shutdown` resolves, then lets
    /// in-flight calls end and stops the metrics endpoint.
    pub async fn serve<S>(self, listener: TcpListener, service: S, shutdown: impl Future<Output = ()> + Send + 'static) -> Result<()>
    where
        S: Service<Request<Body>, Response = Response<Body>, Error = Infallible> + NamedService + Clone + Send + Sync + 'static,
        S::Future: Send + 'static,
    {
        self.start(listener, service, shutdown)?.await
    }

    /// [`GrpcServer::serve`] in two steps, for a process that goes on with other work while it
    /// serves: what can be checked at once (TLS, limits, the metrics endpoint's TLS) fails here;
    /// the future serves.
    pub fn start<S>(
        self,
        listener: TcpListener,
        service: S,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<impl Future<Output = Result<()>> + Send + 'static>
    where
        S: Service<Request<Body>, Response = Response<Body>, Error = Infallible> + NamedService + Clone + Send + Sync + 'static,
        S::Future: Send + 'static,
    {
        let addr = listener.local_addr()?;
        let incoming = self.limits.incoming(listener).map_err(anyhow::Error::msg)?;
        let metrics = match self.metrics {
            Some((listener, text)) => Some((listener, text, MetricsAccess { tls: self.security.metrics_tls()?, token: self.security.metrics_token() })),
            None => None,
        };
        let router = server_builder(&self.security, &self.limits)?
            .add_service(HealthServer::new(HealthService::from_health_reporter(self.health.clone())))
            .add_service(reflection_service(&self.security))
            .add_service(reflection_service_v1alpha(&self.security))
            .add_service(InterceptedService::new(service, RequireBearer::new(self.security.token.clone())));
        let describe = self.security.describe();
        let (health, serving_at_start) = (self.health, self.serving_at_start);
        Ok(async move {
            if serving_at_start {
                health.set_serving::<S>().await;
            }
            let (metrics_stop, metrics_stopped) = tokio::sync::oneshot::channel::<()>();
            if let Some((listener, text, access)) = metrics {
                info!(addr = %listener.local_addr()?, "metrics at /metrics");
                tokio::spawn(serve_metrics(listener, text, access, async move {
                    let _ = metrics_stopped.await;
                }));
            }
            info!(%addr, service = S::NAME, security = %describe, "listening");
            let served = router.serve_with_incoming_shutdown(incoming, shutdown).await.with_context(|| format!("serving {} on {addr}", S::NAME));
            let _ = metrics_stop.send(());
            served
        })
    }
}
