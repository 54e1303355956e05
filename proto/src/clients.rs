//! Connected clients with the td3fd transport settings, message limits and bearer token: the one
//! way every process (actors, learner, CLI) opens a channel to a td3fd service, over TLS when
//! its [`Credentials`] have it.

use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

use crate::auth::AttachBearer;
use crate::security::Credentials;
use crate::serve::MAX_MESSAGE_BYTES;
use crate::v1::learner_service_client::LearnerServiceClient;
use crate::v1::replay_service_client::ReplayServiceClient;

/// A replay-service client that sends the bearer token.
pub type ReplayClient = ReplayServiceClient<InterceptedService<Channel, AttachBearer>>;
/// A learner-service client that sends the bearer token.
pub type LearnerClient = LearnerServiceClient<InterceptedService<Channel, AttachBearer>>;

/// Connects to the replay server at `url`.
pub async fn replay(url: &str, credentials: &Credentials) -> anyhow::Result<ReplayClient> {
    let channel = credentials.endpoint(url)?.connect().await?;
    Ok(ReplayServiceClient::with_interceptor(channel, AttachBearer::new(credentials.token())?)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
        .max_decoding_message_size(MAX_MESSAGE_BYTES))
}

/// Connects to the learner at `url`.
pub async fn learner(url: &str, credentials: &Credentials) -> anyhow::Result<LearnerClient> {
    let channel = credentials.endpoint(url)?.connect().await?;
    Ok(LearnerServiceClient::with_interceptor(channel, AttachBearer::new(credentials.token())?)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
        .max_decoding_message_size(MAX_MESSAGE_BYTES))
}
