//! `td3fd certs`: a local certificate authority and one certificate that every td3fd process
//! uses as server and as client (mTLS), in the layout of a cert-manager Secret:
//!
//! ```text
//! ca.crt   the CA's certificate: TD3FD_TLS_CA (clients) and TD3FD_TLS_CLIENT_CA (mTLS servers)
//! ca.key   the CA's key, kept to sign more certificates (mode 0600; never mounted anywhere)
//! tls.crt  the certificate: TD3FD_TLS_CERT and TD3FD_TLS_CLIENT_CERT
//! tls.key  its key (mode 0600): TD3FD_TLS_KEY and TD3FD_TLS_CLIENT_KEY
//! ```
//!
//! For a cluster whose CA is someone else's (cert-manager, a company PKI), nothing here is
//! needed: point the variables at those files. The generation itself is
//! `proto::security::local_ca` (the tests make their certificates with it too).

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::Args;
use proto::security::local_ca::{DEFAULT_HOSTS, FILES, generate};

/// `td3fd certs`.
#[derive(Debug, Args)]
pub struct Certs {
    /// Directory for ca.crt, ca.key, tls.crt and tls.key (created if missing).
    #[arg(long, default_value = "tls")]
    out: PathBuf,
    /// A DNS name or IP address the certificate is valid for; repeatable. Default: localhost,
    /// 127.0.0.1, ::1, replay-server, learner and their `.td3fd.svc` names.
    #[arg(long = "host", value_name = "NAME")]
    hosts: Vec<String>,
    /// Days the certificates are valid.
    #[arg(long, default_value_t = 365, value_parser = clap::value_parser!(u32).range(1..=3650))]
    days: u32,
    /// Do nothing when all four files exist (one-shot containers); a partial set is an error.
    #[arg(long, conflicts_with = "force")]
    if_missing: bool,
    /// Replace existing files (every certificate signed by the old CA stops being trusted).
    #[arg(long)]
    force: bool,
}

/// Writes the CA and the certificate `args` ask for.
pub fn certs(args: &Certs) -> Result<()> {
    let present: Vec<&str> = FILES.iter().copied().filter(|f| args.out.join(f).exists()).collect();
    if !present.is_empty() && !args.force {
        if args.if_missing && present.len() == FILES.len() {
            eprintln!("td3fd: certificates already in {}; left as they are", args.out.display());
            return Ok(());
        }
        bail!(
            "{} already holds {}: pass --force to replace them{}",
            args.out.display(),
            present.join(", "),
            if args.if_missing { " (--if-missing leaves only a complete set alone)" } else { "" }
        );
    }
    let hosts: Vec<String> = if args.hosts.is_empty() { DEFAULT_HOSTS.iter().map(|h| h.to_string()).collect() } else { args.hosts.clone() };
    generate(&hosts, args.days)?.write_to(&args.out)?;
    eprintln!("td3fd: wrote a local CA and a certificate for {} to {} (valid {} days)", hosts.join(", "), args.out.display(), args.days);
    let out = args.out.display();
    eprintln!(
        "  servers: TD3FD_TLS_CERT={out}/tls.crt TD3FD_TLS_KEY={out}/tls.key TD3FD_TLS_CLIENT_CA={out}/ca.crt\n  clients: TD3FD_TLS_CA={out}/ca.crt TD3FD_TLS_CLIENT_CERT={out}/tls.crt TD3FD_TLS_CLIENT_KEY={out}/tls.key"
    );
    Ok(())
}
