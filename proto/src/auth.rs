//! Bearer-token authentication for every td3fd RPC.
//!
//! Servers wrap their services with [`RequireBearer`]; clients add the header with
//! [`AttachBearer`]. With no token configured both are pass-through, so a local cluster works
//! without set-up and a deployed one (the compose file sets `TD3FD_TOKEN`) is closed.
//! Health checks stay open so orchestrators can probe without the secret.

use std::sync::Arc;

use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::{Request, Status};

/// Environment variable that holds the shared token in every process of the cluster.
pub const TOKEN_ENV: &str = "TD3FD_TOKEN";

/// Reads the token from [`TOKEN_ENV`]; empty or unset means authentication is off.
pub fn token_from_env() -> Option<String> {
    std::env::var(TOKEN_ENV).ok().filter(|t| !t.is_empty())
}

/// Server-side interceptor: rejects a request whose `authorization` header is not
/// `Bearer <token>` with `UNAUTHENTICATED`.
#[derive(Clone, Default)]
pub struct RequireBearer {
    expected: Option<Arc<str>>,
}

impl RequireBearer {
    /// Requires `token` when it is `Some`; lets everything through otherwise.
    pub fn new(token: Option<String>) -> Self {
        RequireBearer { expected: token.map(Into::into) }
    }
}

impl Interceptor for RequireBearer {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let Some(expected) = &self.expected else { return Ok(request) };
        let header =
            request.metadata().get("authorization").ok_or_else(|| Status::unauthenticated("missing authorization header (expected \"Bearer <token>\")"))?;
        let presented = header
            .to_str()
            .ok()
            .and_then(|v| v.strip_prefix("Bearer "))
            .ok_or_else(|| Status::unauthenticated("authorization header is not \"Bearer <token>\""))?;
        if constant_time_eq(presented.as_bytes(), expected.as_bytes()) { Ok(request) } else { Err(Status::unauthenticated("wrong bearer token")) }
    }
}

/// Client-side interceptor: adds `authorization: Bearer <token>` when a token is configured.
#[derive(Clone, Default)]
pub struct AttachBearer {
    header: Option<MetadataValue<Ascii>>,
}

impl AttachBearer {
    /// Attaches `token` when it is `Some`; fails if the token is not a valid header value.
    pub fn new(token: Option<&str>) -> Result<Self, Status> {
        let header =
            token.map(|t| format!("Bearer {t}").parse().map_err(|_| Status::invalid_argument("token has characters a header cannot carry"))).transpose()?;
        Ok(AttachBearer { header })
    }
}

impl Interceptor for AttachBearer {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        if let Some(h) = &self.header {
            request.metadata_mut().insert("authorization", h.clone());
        }
        Ok(request)
    }
}

/// Compares without an early exit on the first differing byte, so timing reveals only the length.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use tonic::Code;

    use super::*;

    fn with_header(value: Option<&str>) -> Request<()> {
        let mut r = Request::new(());
        if let Some(v) = value {
            r.metadata_mut().insert("authorization", v.parse().unwrap());
        }
        r
    }

    #[test]
    fn no_token_configured_lets_everything_through() {
        let mut auth = RequireBearer::new(None);
        auth.call(with_header(None)).unwrap();
        auth.call(with_header(Some("Bearer whatever"))).unwrap();
    }

    #[test]
    fn missing_or_wrong_token_is_unauthenticated() {
        let mut auth = RequireBearer::new(Some("s3cret".into()));
        for header in [None, Some("s3cret"), Some("Bearer s3cre"), Some("Bearer s3cret2"), Some("Basic s3cret")] {
            let err = auth.call(with_header(header)).unwrap_err();
            assert_eq!(err.code(), Code::Unauthenticated, "header {header:?}");
        }
        auth.call(with_header(Some("Bearer s3cret"))).unwrap();
    }

    #[test]
    fn client_attaches_what_the_server_expects() {
        let mut client = AttachBearer::new(Some("tok-1")).unwrap();
        let mut server = RequireBearer::new(Some("tok-1".into()));
        server.call(client.call(Request::new(())).unwrap()).unwrap();
        let mut other = AttachBearer::new(Some("tok-2")).unwrap();
        assert_eq!(server.call(other.call(Request::new(())).unwrap()).unwrap_err().code(), Code::Unauthenticated);
    }
}
