//! `td3fd certs`: a local certificate authority and one certificate per kind of process, each
//! directory in the layout of a cert-manager Secret (`proto::security::local_ca` has the layout):
//!
//! ```text
//! ca/ca.crt, ca/ca.key          the CA; its key signs certificates (mode 0600; mounted nowhere)
//! replay-server/, learner/      ca.crt, tls.crt, tls.key: server and client
//! actor/, operator/             ca.crt, tls.crt, tls.key: client only
//! ```
//!
//! A process reads its directory through the `TD3FD_TLS_*` variables
//! (`proto::security::local_ca::env` lists them per role). For a cluster whose CA is someone
//! else's (cert-manager, a company PKI), nothing here is needed: point the variables at those
//! files.

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::Args;
use proto::security::local_ca::{self, LOOPBACK_HOSTS, Role, generate};

/// `td3fd certs`.
#[derive(Debug, Args)]
pub struct Certs {
    /// Directory for ca/ and one directory per role (created if missing).
    #[arg(long, default_value = "tls")]
    out: PathBuf,
    /// A further DNS name or IP address the replay server's and the learner's certificates are
    /// valid for; repeatable. They always hold localhost, 127.0.0.1, ::1 and their service names
    /// (replay-server, learner and their `.td3fd.svc` names).
    #[arg(long = "host", value_name = "NAME")]
    hosts: Vec<String>,
    /// Days the certificates are valid.
    #[arg(long, default_value_t = 365, value_parser = clap::value_parser!(u32).range(1..=3650))]
    days: u32,
    /// Do nothing when every file exists (one-shot containers); a partial set is an error.
    #[arg(long, conflicts_with = "force")]
    if_missing: bool,
    /// Replace existing files (every certificate signed by the old CA stops being trusted).
    #[arg(long)]
    force: bool,
}

/// Writes the CA and the certificates `args` ask for.
pub fn certs(args: &Certs) -> Result<()> {
    let files = local_ca::files();
    let present: Vec<String> = files.iter().filter(|f| args.out.join(f).exists()).map(|f| f.display().to_string()).collect();
    if !present.is_empty() && !args.force {
        if args.if_missing && present.len() == files.len() {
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
    generate(&args.hosts, args.days)?.write_to(&args.out)?;
    let mut names: Vec<&str> = LOOPBACK_HOSTS.to_vec();
    names.extend(args.hosts.iter().map(String::as_str));
    let out = args.out.display();
    eprintln!("td3fd: wrote a local CA and the certificates of every role to {out} (valid {} days; servers for {})", args.days, names.join(", "));
    for role in Role::ALL {
        let env: Vec<String> = local_ca::env(role, &args.out.join(role.dir_name())).into_iter().map(|(k, v)| format!("{k}={}", v.display())).collect();
        eprintln!("  {}: {}", role.dir_name(), env.join(" "));
    }
    eprintln!("  {out}/ca/ca.key signs certificates: keep it off every service");
    Ok(())
}
