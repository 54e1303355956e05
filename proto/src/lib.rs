//! `proto`: the one crate that knows the wire.
//!
//! - [`v1`]: the generated `td3fd.v1` messages, clients and servers (tonic + prost, generated
//!   with a vendored protoc from `proto/td3fd/v1/td3fd.proto`).
//! - [`convert`]: conversions between the generated types and the domain types of [`contracts`] and
//!   [`domain`]; every incoming message is validated there, once.
//! - [`domain`]: domain types that exist only because of a service boundary (an insert batch,
//!   policy weights, an episode report, a sample request).
//! - [`auth`]: bearer-token interceptors, server side and client side.
//! - [`security`]: TLS (and mTLS) and the token as each process reads them from the
//!   environment: [`security::ServerSecurity`] for listeners, [`security::Credentials`] for clients.
//! - [`limits`]: what one caller may hold of a server (streams, keepalive, message sizes), with
//!   their flags and defaults.
//! - [`clients`]: connected replay and learner clients (transport settings, limits, token).
//! - [`serve`]: what every service serves beside its own API (health, reflection), message
//!   size limits and transport settings, and the single mapping from a rejected field to
//!   `INVALID_ARGUMENT`. (Process plumbing — metrics endpoint, logging, signals — is the
//!   `service_runtime` crate.)
//!
//! Nothing outside this crate names a prost type except through these modules.

pub mod auth;
pub mod clients;
pub mod convert;
pub mod domain;
pub mod limits;
pub mod security;
pub mod serve;

/// Generated `td3fd.v1` API.
#[allow(missing_docs, unreachable_pub, clippy::all)]
pub mod v1 {
    tonic::include_proto!("td3fd.v1");
}

/// Encoded file descriptor set of `td3fd.v1`, served by gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("td3fd_descriptor");

pub use contracts::InvalidField;
