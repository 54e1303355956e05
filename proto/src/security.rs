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
//! `td3fd certs` writes a local CA and one certificate per kind of process ([`local_ca`]), each
//! in the layout of a cert-manager Secret (`ca.crt`, `tls.crt`, `tls.key`). A client refuses to send the token in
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

    /// From a directory in a cert-manager Secret's layout (`ca.crt`, `tls.crt`, `tls.key`, as
    /// `td3fd certs` writes one per role): the CA and this client's certificate.
    pub fn from_dir(dir: &Path) -> Result<Self> {
        Self::from_files(&dir.join("ca.crt"), Some((&dir.join("tls.crt"), &dir.join("tls.key"))), None)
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

/// A local certificate authority for a cluster without a PKI (`td3fd certs`, and the tests): one
/// CA and one certificate per kind of process, each allowed only what that process does.
///
/// ```text
/// ca/ca.crt, ca/ca.key          the CA; its key signs certificates and belongs to no service
/// replay-server/                server (and its own health probe's client)
/// learner/                      server, and the replay server's client
/// actor/                        client only: it cannot serve as the replay server or the learner
/// operator/                     client only: `td3fd status`, grpcurl, Prometheus on the host
/// ```
///
/// Each identity directory holds `ca.crt`, `tls.crt` and `tls.key`, the layout of a cert-manager
/// Secret, so that one directory is what one service mounts.
pub mod local_ca {
    use std::io::Write;
    use std::path::{Path, PathBuf};

    use anyhow::{Context, Result};
    use rcgen::{BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, KeyPair, KeyUsagePurpose};

    /// The directory of the CA's certificate and key.
    pub const CA_DIR: &str = "ca";

    /// The names every server certificate is valid for besides its service's own: loopback, for
    /// health probes inside the container and for a cluster on one host.
    pub const LOOPBACK_HOSTS: [&str; 3] = ["localhost", "127.0.0.1", "::1"];

    /// The kind of process a certificate is for.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum Role {
        /// The replay server: serves; a client only of itself (its health probe).
        ReplayServer,
        /// The learner: serves status and weights, and is the replay server's client.
        Learner,
        /// A simulator actor: a client of both services, never a server.
        Actor,
        /// A person or tool outside the cluster (status, grpcurl, Prometheus): a client only.
        Operator,
    }

    impl Role {
        /// Every role, in the order [`Pki::write_to`] writes them.
        pub const ALL: [Role; 4] = [Role::ReplayServer, Role::Learner, Role::Actor, Role::Operator];

        /// The role's directory name (also the compose volume's and the Kubernetes Secret's suffix).
        pub fn dir_name(self) -> &'static str {
            match self {
                Role::ReplayServer => "replay-server",
                Role::Learner => "learner",
                Role::Actor => "actor",
                Role::Operator => "operator",
            }
        }

        /// Whether its certificate may authenticate a server (extended key usage serverAuth).
        pub fn serves(self) -> bool {
            matches!(self, Role::ReplayServer | Role::Learner)
        }

        /// The service names of a serving role in the compose file and the Kubernetes manifests.
        fn service_names(self) -> &'static [&'static str] {
            match self {
                Role::ReplayServer => &["replay-server", "replay-server.td3fd.svc"],
                Role::Learner => &["learner", "learner.td3fd.svc"],
                Role::Actor | Role::Operator => &[],
            }
        }
    }

    /// One role's certificate and key, PEM.
    pub struct Identity {
        /// Whose it is.
        pub role: Role,
        /// The certificate, signed by the CA.
        pub cert: String,
        /// Its private key.
        pub key: String,
    }

    /// A CA and one certificate per role, all PEM.
    pub struct Pki {
        /// The CA's certificate.
        pub ca_cert: String,
        /// The CA's private key.
        pub ca_key: String,
        /// One per [`Role::ALL`], in that order.
        pub identities: Vec<Identity>,
    }

    /// Every file [`Pki::write_to`] writes, relative to its directory.
    pub fn files() -> Vec<PathBuf> {
        let mut files = vec![Path::new(CA_DIR).join("ca.crt"), Path::new(CA_DIR).join("ca.key")];
        for role in Role::ALL {
            files.extend(["ca.crt", "tls.crt", "tls.key"].map(|f| Path::new(role.dir_name()).join(f)));
        }
        files
    }

    /// A fresh CA (ECDSA P-256) and a certificate for each role. The serving roles' certificates
    /// are valid for loopback, their service names and every name in `hosts`; the clients'
    /// carry no name (a server checks only that the CA signed them).
    pub fn generate(hosts: &[String], days: u32) -> Result<Pki> {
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

        let identities = Role::ALL
            .into_iter()
            .map(|role| {
                let names: Vec<String> = if role.serves() {
                    let mut names: Vec<String> = LOOPBACK_HOSTS.iter().chain(role.service_names()).map(|h| h.to_string()).collect();
                    names.extend(hosts.iter().filter(|h| !names.contains(h)).cloned().collect::<Vec<_>>());
                    names
                } else {
                    Vec::new()
                };
                let mut leaf = CertificateParams::new(names).context("the --host names (each a DNS name or an IP address)")?;
                leaf.distinguished_name.push(DnType::CommonName, format!("td3fd {}", role.dir_name()));
                leaf.key_usages = vec![KeyUsagePurpose::DigitalSignature];
                leaf.extended_key_usages = if role.serves() {
                    vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth]
                } else {
                    vec![ExtendedKeyUsagePurpose::ClientAuth]
                };
                leaf.use_authority_key_identifier_extension = true;
                (leaf.not_before, leaf.not_after) = (not_before, not_after);
                let key = KeyPair::generate().context("generating a certificate's key")?;
                let cert = leaf.signed_by(&key, &ca_cert, &ca_key).with_context(|| format!("signing the {} certificate", role.dir_name()))?;
                Ok(Identity { role, cert: cert.pem(), key: key.serialize_pem() })
            })
            .collect::<Result<_>>()?;
        Ok(Pki { ca_cert: ca_cert.pem(), ca_key: ca_key.serialize_pem(), identities })
    }

    impl Pki {
        /// Writes [`files`] under `dir` (directories created if missing), keys readable by the
        /// owner only.
        pub fn write_to(&self, dir: &Path) -> Result<()> {
            let ca = dir.join(CA_DIR);
            create_dir(&ca)?;
            write_file(&ca.join("ca.crt"), self.ca_cert.as_bytes(), false)?;
            write_file(&ca.join("ca.key"), self.ca_key.as_bytes(), true)?;
            for identity in &self.identities {
                let own = dir.join(identity.role.dir_name());
                create_dir(&own)?;
                write_file(&own.join("ca.crt"), self.ca_cert.as_bytes(), false)?;
                write_file(&own.join("tls.crt"), identity.cert.as_bytes(), false)?;
                write_file(&own.join("tls.key"), identity.key.as_bytes(), true)?;
            }
            Ok(())
        }
    }

    /// The variables (the module's table) with which a process of `role` reads its files from
    /// `identity_dir` (`<dir>/<role>` of [`Pki::write_to`]): a serving role presents its
    /// certificate on its listeners, requires clients signed by the CA, and presents the same
    /// certificate as a client; a client role only trusts the CA and presents its own.
    pub fn env(role: Role, identity_dir: &Path) -> Vec<(&'static str, PathBuf)> {
        let file = |name: &str| identity_dir.join(name);
        let mut env = vec![(super::TLS_CA_ENV, file("ca.crt")), (super::TLS_CLIENT_CERT_ENV, file("tls.crt")), (super::TLS_CLIENT_KEY_ENV, file("tls.key"))];
        if role.serves() {
            env.extend([(super::TLS_CERT_ENV, file("tls.crt")), (super::TLS_KEY_ENV, file("tls.key")), (super::TLS_CLIENT_CA_ENV, file("ca.crt"))]);
        }
        env
    }

    fn create_dir(dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))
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
