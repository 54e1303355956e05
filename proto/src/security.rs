//! Transport security of every td3fd listener and client: TLS (optionally mutual, mTLS) and the
//! bearer token, read once per process from the environment.
//!
//! | variable | side | meaning |
//! |---|---|---|
//! | `TD3FD_TOKEN` | both | bearer token every RPC carries and every server requires |
//! | `TD3FD_TLS_CERT`, `TD3FD_TLS_KEY` | server | PEM certificate chain and private key: the gRPC and metrics listeners speak TLS only |
//! | `TD3FD_TLS_CLIENT_CA` | server | PEM CA: clients must present a certificate it signed (mTLS) |
//! | `TD3FD_TLS_CA` | client | PEM CA the servers' certificates are checked against; `https://` URLs need it |
//! | `TD3FD_TLS_CLIENT_CERT`, `TD3FD_TLS_CLIENT_KEY` | client | the certificate presented to an mTLS server |
//! | `TD3FD_TLS_DOMAIN` | client | the name checked in the server's certificate (default: the URL's host) |
//! | `TD3FD_OPEN_REFLECTION`, `TD3FD_OPEN_METRICS` | server | `true`: reflection / `/metrics` answer without the token or a client certificate ([`OpenArgs`], also `--open-reflection`, `--open-metrics`) |
//!
//! `td3fd certs` writes a local CA and a certificate for both roles in the layout of a
//! cert-manager Secret (`ca.crt`, `tls.crt`, `tls.key`). A client refuses to send the token in
//! plain text once TLS is configured (an `http://` URL with `TD3FD_TLS_CA` set is an error), and
//! an `https://` URL without a CA is an error rather than an unchecked connection.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use tonic::transport::{Certificate, ClientTlsConfig, Identity, ServerTlsConfig};

/// Server certificate chain (PEM).
pub const TLS_CERT_ENV: &str = "TD3FD_TLS_CERT";
/// Server private key (PEM).
pub const TLS_KEY_ENV: &str = "TD3FD_TLS_KEY";
/// CA whose client certificates a server requires (mTLS).
pub const TLS_CLIENT_CA_ENV: &str = "TD3FD_TLS_CLIENT_CA";
/// CA a client checks servers' certificates against.
pub const TLS_CA_ENV: &str = "TD3FD_TLS_CA";
/// Certificate a client presents (mTLS).
pub const TLS_CLIENT_CERT_ENV: &str = "TD3FD_TLS_CLIENT_CERT";
/// Private key of the client certificate.
pub const TLS_CLIENT_KEY_ENV: &str = "TD3FD_TLS_CLIENT_KEY";
/// Name checked in the server's certificate instead of the URL's host.
pub const TLS_DOMAIN_ENV: &str = "TD3FD_TLS_DOMAIN";

/// A server's TLS material, read and checked at start.
#[derive(Clone)]
pub struct ServerTls {
    cert_chain: Vec<u8>,
    key: Vec<u8>,
    client_ca: Option<Vec<u8>>,
}

impl std::fmt::Debug for ServerTls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServerTls").field("mutual", &self.client_ca.is_some()).finish_non_exhaustive()
    }
}

impl ServerTls {
    /// From PEM files: certificate chain, key and, for mTLS, the clients' CA.
    pub fn from_files(cert: &Path, key: &Path, client_ca: Option<&Path>) -> Result<Self> {
        let tls = ServerTls {
            cert_chain: read_pem(cert, "certificate")?,
            key: read_pem(key, "private key")?,
            client_ca: client_ca.map(|p| read_pem(p, "client CA")).transpose()?,
        };
        // Built once here, so that a key that does not match or a file that holds no
        // certificate is an error at start that names the file, not at the first handshake.
        tls.rustls_config(true).with_context(|| format!("TLS files {} and {}", cert.display(), key.display()))?;
        Ok(tls)
    }

    /// Whether clients must present a certificate.
    pub fn is_mutual(&self) -> bool {
        self.client_ca.is_some()
    }

    /// tonic's configuration for a gRPC listener.
    pub fn tonic_config(&self) -> ServerTlsConfig {
        let config = ServerTlsConfig::new().identity(Identity::from_pem(&self.cert_chain, &self.key));
        match &self.client_ca {
            Some(ca) => config.client_ca_root(Certificate::from_pem(ca)),
            None => config,
        }
    }

    /// A rustls configuration for the HTTP/1.1 metrics listener; `require_client_cert` = false
    /// drops the mTLS requirement (open metrics).
    pub fn rustls_config(&self, require_client_cert: bool) -> Result<Arc<rustls::ServerConfig>> {
        use rustls::pki_types::pem::PemObject;
        use rustls::pki_types::{CertificateDer, PrivateKeyDer};
        // The ring provider, as tonic's `tls-ring` uses (aws-lc-rs, with post-quantum key
        // exchange, would need cmake and nasm in every build).
        #[allow(deprecated)]
        let provider = Arc::new(rustls::crypto::ring::default_provider());
        let chain: Vec<CertificateDer<'static>> =
            CertificateDer::pem_slice_iter(&self.cert_chain).collect::<Result<_, _>>().context("reading the certificate chain")?;
        if chain.is_empty() {
            bail!("the certificate file holds no PEM certificate");
        }
        let key = PrivateKeyDer::from_pem_slice(&self.key).context("reading the private key (PEM: PKCS#8, PKCS#1 or SEC1)")?;
        let builder = rustls::ServerConfig::builder_with_provider(provider.clone()).with_safe_default_protocol_versions()?;
        let builder = match (&self.client_ca, require_client_cert) {
            (Some(ca), true) => {
                let mut roots = rustls::RootCertStore::empty();
                for cert in CertificateDer::pem_slice_iter(ca) {
                    roots.add(cert.context("reading the client CA")?).context("adding the client CA")?;
                }
                if roots.is_empty() {
                    bail!("the client CA file holds no PEM certificate");
                }
                let verifier = rustls::server::WebPkiClientVerifier::builder_with_provider(Arc::new(roots), provider).build()?;
                builder.with_client_cert_verifier(verifier)
            }
            _ => builder.with_no_client_auth(),
        };
        let mut config = builder.with_single_cert(chain, key).context("the private key does not fit the certificate")?;
        config.alpn_protocols = vec![b"http/1.1".to_vec()];
        Ok(Arc::new(config))
    }
}

/// The flags of every server that open its side services to unauthenticated callers (both off:
/// reflection and `/metrics` need what the service's own API needs).
#[derive(Debug, Clone, Copy, Default, clap::Args)]
pub struct OpenArgs {
    /// Answer gRPC reflection without the bearer token.
    #[arg(long, env = "TD3FD_OPEN_REFLECTION")]
    pub open_reflection: bool,
    /// Answer `/metrics` without the bearer token or, under mTLS, a client certificate.
    #[arg(long, env = "TD3FD_OPEN_METRICS")]
    pub open_metrics: bool,
}

/// What a server requires of its callers.
#[derive(Debug, Clone, Default)]
pub struct ServerSecurity {
    /// Bearer token every call of the service's own API (and, unless open, reflection and
    /// metrics) must carry; `None` = no token.
    pub token: Option<String>,
    /// TLS on every listener; `None` = plain text.
    pub tls: Option<ServerTls>,
    /// Reflection answers without the token.
    pub open_reflection: bool,
    /// `/metrics` answers without the token (and without a client certificate under mTLS).
    pub open_metrics: bool,
}

impl ServerSecurity {
    /// Plain text, no token (tests and the embedded local cluster).
    pub fn open() -> Self {
        Self::default()
    }

    /// Plain text with a token.
    pub fn with_token(token: Option<String>) -> Self {
        ServerSecurity { token, ..Self::default() }
    }

    /// From the environment (see the module docs) and the service's `--open-*` flags; a file
    /// that cannot be read or a half-set pair is an error naming the variable.
    pub fn from_env(open: &OpenArgs) -> Result<Self> {
        let tls = match (env_path(TLS_CERT_ENV), env_path(TLS_KEY_ENV)) {
            (Some(cert), Some(key)) => Some(ServerTls::from_files(&cert, &key, env_path(TLS_CLIENT_CA_ENV).as_deref())?),
            (None, None) => {
                if env_path(TLS_CLIENT_CA_ENV).is_some() {
                    bail!("{TLS_CLIENT_CA_ENV} is set but {TLS_CERT_ENV} and {TLS_KEY_ENV} are not: mTLS needs a server certificate");
                }
                None
            }
            (Some(_), None) => bail!("{TLS_CERT_ENV} is set but {TLS_KEY_ENV} is not"),
            (None, Some(_)) => bail!("{TLS_KEY_ENV} is set but {TLS_CERT_ENV} is not"),
        };
        Ok(ServerSecurity { token: crate::auth::token_from_env(), tls, open_reflection: open.open_reflection, open_metrics: open.open_metrics })
    }

    /// A one-line description for the start-up log (never the secrets).
    pub fn describe(&self) -> String {
        let tls = match &self.tls {
            None => "plain text",
            Some(t) if t.is_mutual() => "mTLS",
            Some(_) => "TLS",
        };
        let token = if self.token.is_some() { "token required" } else { "no token" };
        format!("{tls}, {token}")
    }

    /// The metrics listener's TLS (`None` without TLS).
    pub fn metrics_tls(&self) -> Result<Option<Arc<rustls::ServerConfig>>> {
        self.tls.as_ref().map(|t| t.rustls_config(!self.open_metrics)).transpose()
    }

    /// The token `/metrics` requires (`None` when metrics are open or no token is set).
    pub fn metrics_token(&self) -> Option<String> {
        if self.open_metrics { None } else { self.token.clone() }
    }
}

/// A client's TLS material.
#[derive(Clone)]
pub struct ClientTls {
    ca: Vec<u8>,
    identity: Option<(Vec<u8>, Vec<u8>)>,
    domain: Option<String>,
}

impl std::fmt::Debug for ClientTls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ClientTls").field("client_cert", &self.identity.is_some()).field("domain", &self.domain).finish_non_exhaustive()
    }
}

impl ClientTls {
    /// From PEM files: the CA to check servers against and, for mTLS, this client's certificate
    /// and key.
    pub fn from_files(ca: &Path, client: Option<(&Path, &Path)>, domain: Option<String>) -> Result<Self> {
        let identity = client.map(|(cert, key)| Ok::<_, anyhow::Error>((read_pem(cert, "client certificate")?, read_pem(key, "client key")?))).transpose()?;
        Ok(ClientTls { ca: read_pem(ca, "CA")?, identity, domain })
    }

    fn tonic_config(&self) -> ClientTlsConfig {
        let mut config = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(&self.ca));
        if let Some((cert, key)) = &self.identity {
            config = config.identity(Identity::from_pem(cert, key));
        }
        if let Some(domain) = &self.domain {
            config = config.domain_name(domain.clone());
        }
        config
    }
}

/// What a client presents: the token and, with TLS, the CA it trusts and its own certificate.
/// Cheap to clone.
#[derive(Debug, Clone, Default)]
pub struct Credentials {
    token: Option<String>,
    tls: Option<Arc<ClientTls>>,
}

impl Credentials {
    /// Plain text, no token.
    pub fn none() -> Self {
        Self::default()
    }

    /// Plain text with a token.
    pub fn with_token(token: Option<String>) -> Self {
        Credentials { token, tls: None }
    }

    /// This token over TLS.
    pub fn with_tls(token: Option<String>, tls: ClientTls) -> Self {
        Credentials { token, tls: Some(Arc::new(tls)) }
    }

    /// From the environment (see the module docs).
    pub fn from_env() -> Result<Self> {
        let client = match (env_path(TLS_CLIENT_CERT_ENV), env_path(TLS_CLIENT_KEY_ENV)) {
            (Some(cert), Some(key)) => Some((cert, key)),
            (None, None) => None,
            (Some(_), None) => bail!("{TLS_CLIENT_CERT_ENV} is set but {TLS_CLIENT_KEY_ENV} is not"),
            (None, Some(_)) => bail!("{TLS_CLIENT_KEY_ENV} is set but {TLS_CLIENT_CERT_ENV} is not"),
        };
        let tls = match env_path(TLS_CA_ENV) {
            Some(ca) => Some(Arc::new(ClientTls::from_files(
                &ca,
                client.as_ref().map(|(c, k)| (c.as_path(), k.as_path())),
                std::env::var(TLS_DOMAIN_ENV).ok().filter(|d| !d.is_empty()),
            )?)),
            None if client.is_some() => bail!("{TLS_CLIENT_CERT_ENV} is set but {TLS_CA_ENV} is not: a client certificate is only sent over TLS"),
            None => None,
        };
        Ok(Credentials { token: crate::auth::token_from_env(), tls })
    }

    /// The bearer token, if any.
    pub fn token(&self) -> Option<&str> {
        self.token.as_deref()
    }

    /// `https` with TLS configured, else `http`: what URLs to these credentials' servers start with.
    pub fn scheme(&self) -> &'static str {
        if self.tls.is_some() { "https" } else { "http" }
    }

    /// An endpoint for `url` with these credentials' TLS, refusing the combinations that would
    /// send the token unprotected or trust an unchecked server.
    pub fn endpoint(&self, url: &str) -> Result<tonic::transport::Endpoint> {
        let endpoint = crate::serve::endpoint(url).with_context(|| format!("{url:?} is not a URL"))?;
        let https = endpoint.uri().scheme_str() == Some("https");
        match (&self.tls, https) {
            (Some(tls), true) => endpoint.tls_config(tls.tonic_config()).with_context(|| format!("TLS settings for {url}")),
            (None, false) => Ok(endpoint),
            (Some(_), false) => {
                bail!("{TLS_CA_ENV} is set but {url} is http://: use https:// (refusing to send the token and data in plain text)")
            }
            (None, true) => bail!("{url} is https:// but {TLS_CA_ENV} is not set: name the CA that signed the server's certificate"),
        }
    }
}

fn env_path(name: &str) -> Option<PathBuf> {
    std::env::var_os(name).filter(|v| !v.is_empty()).map(PathBuf::from)
}

fn read_pem(path: &Path, what: &str) -> Result<Vec<u8>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading the TLS {what} {}", path.display()))?;
    if !bytes.windows(11).any(|w| w == b"-----BEGIN ") {
        bail!("the TLS {what} {} is not PEM (no \"-----BEGIN\" line)", path.display());
    }
    Ok(bytes)
}

/// A local certificate authority for a cluster without a PKI (`td3fd certs`, and the tests).
pub mod local_ca {
    use std::io::Write;
    use std::path::Path;

    use anyhow::{Context, Result};
    use rcgen::{BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, KeyPair, KeyUsagePurpose};

    /// The files [`Bundle::write_to`] writes, in order (a cert-manager Secret's names plus the
    /// CA's key).
    pub const FILES: [&str; 4] = ["ca.crt", "ca.key", "tls.crt", "tls.key"];

    /// The names a certificate is valid for unless others are given: loopback, and the service
    /// names of the compose file and the Kubernetes manifests.
    pub const DEFAULT_HOSTS: [&str; 7] = ["localhost", "127.0.0.1", "::1", "replay-server", "learner", "replay-server.td3fd.svc", "learner.td3fd.svc"];

    /// A CA and a certificate it signed, all PEM.
    pub struct Bundle {
        /// The CA's certificate.
        pub ca_cert: String,
        /// The CA's private key.
        pub ca_key: String,
        /// The certificate (server and client).
        pub cert: String,
        /// Its private key.
        pub key: String,
    }

    /// A fresh CA (ECDSA P-256) and a certificate for `hosts` usable as server and client.
    pub fn generate(hosts: &[String], days: u32) -> Result<Bundle> {
        anyhow::ensure!(!hosts.is_empty(), "a certificate needs at least one host name or address");
        for host in hosts {
            check_host(host)?;
        }
        let now = time::OffsetDateTime::now_utc();
        // An hour of slack for clocks a little behind the one that made the certificates.
        let (not_before, not_after) = (now - time::Duration::hours(1), now + time::Duration::days(days.into()));

        let ca_key = KeyPair::generate().context("generating the CA key")?;
        let mut ca = CertificateParams::default();
        ca.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
        ca.distinguished_name.push(DnType::CommonName, "td3fd local CA");
        ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign, KeyUsagePurpose::DigitalSignature];
        (ca.not_before, ca.not_after) = (not_before, not_after);
        let ca_cert = ca.self_signed(&ca_key).context("signing the CA certificate")?;

        let mut leaf = CertificateParams::new(hosts.to_vec()).context("the --host names (each a DNS name or an IP address)")?;
        leaf.distinguished_name.push(DnType::CommonName, "td3fd");
        leaf.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        leaf.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
        leaf.use_authority_key_identifier_extension = true;
        (leaf.not_before, leaf.not_after) = (not_before, not_after);
        let key = KeyPair::generate().context("generating the certificate's key")?;
        let cert = leaf.signed_by(&key, &ca_cert, &ca_key).context("signing the certificate")?;
        Ok(Bundle { ca_cert: ca_cert.pem(), ca_key: ca_key.serialize_pem(), cert: cert.pem(), key: key.serialize_pem() })
    }

    impl Bundle {
        /// Writes [`FILES`] into `dir` (created if missing), keys readable by the owner only.
        pub fn write_to(&self, dir: &Path) -> Result<()> {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            for (name, contents) in FILES.iter().zip([&self.ca_cert, &self.ca_key, &self.cert, &self.key]) {
                write_file(&dir.join(name), contents.as_bytes(), name.ends_with(".key"))?;
            }
            Ok(())
        }
    }

    /// A host is an IP address or a DNS name (letters, digits and `-` in dot-separated labels of
    /// at most 63 characters, a leading `*.` allowed); anything else could not be matched by a
    /// client and is refused here rather than found out at the first handshake.
    fn check_host(host: &str) -> Result<()> {
        if host.parse::<std::net::IpAddr>().is_ok() {
            return Ok(());
        }
        let name = host.strip_prefix("*.").unwrap_or(host);
        let label_ok =
            |l: &str| !l.is_empty() && l.len() <= 63 && !l.starts_with('-') && !l.ends_with('-') && l.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-');
        anyhow::ensure!(
            host.len() <= 253 && name.split('.').all(label_ok),
            "host {host:?} is neither an IP address nor a DNS name (letters, digits, '-' and '.')"
        );
        Ok(())
    }

    /// Writes `path` whole or not at all; keys readable by the owner only.
    fn write_file(path: &Path, contents: &[u8], secret: bool) -> Result<()> {
        use std::os::unix::fs::OpenOptionsExt;
        let tmp = path.with_extension("tmp");
        let mut file = std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .mode(if secret { 0o600 } else { 0o644 })
            .open(&tmp)
            .with_context(|| format!("creating {}", tmp.display()))?;
        file.write_all(contents)?;
        file.sync_all()?;
        std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
    }
}
