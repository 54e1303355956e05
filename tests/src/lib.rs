//! The shared test harness, and the cross-crate tests in `tests/tests/`.
//!
//! - [`audit`]: an actor's `--acked-log` read back (what it sent, what was acknowledged).
//! - [`deploy`]: what the compose and swarm tests share: images from this build, the
//!   deployed cluster file with small budgets, a poll of a status that may not answer yet.
//! - [`faults`]: faults a test causes: a small disk it fills, a TCP proxy it partitions.
//! - [`process`]: free loopback ports, child processes killed on drop, bounded waits, the
//!   services' status over gRPC — what every process-level test in the workspace uses.
//! - [`sandbox`]: [`Sandbox`](sandbox::Sandbox), a local cluster of `td3fd` processes
//!   (replay server, learner, actors over either transport) for tests.
//! - [`load`]: a load run of many writers (gRPC and iceoryx2) and a sampler against one
//!   replay server, with ack latencies, the server's memory and the loss/duplicate check.
//! - [`repo_root`] and [`venv_python`]: where the checkout and its project venv are.
//! - [`run_python`]: runs a Python snippet with the venv's interpreter and returns its stdout.

pub mod audit;
pub mod deploy;
pub mod faults;
pub mod load;
pub mod process;
pub mod sandbox;

use std::path::PathBuf;
use std::process::Command;

use anyhow::{Context, Result, bail};

/// The repository root.
pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The project venv's Python (made by `scripts/setup.sh`).
pub fn venv_python() -> Result<PathBuf> {
    let python = repo_root().join(".venv/bin/python");
    if !python.exists() {
        bail!("{} is missing: run scripts/setup.sh first", python.display());
    }
    Ok(python)
}

/// Runs `code` with the venv's Python and `args` as `sys.argv[1:]`; fails with its stderr.
pub fn run_python(code: &str, args: &[&str]) -> Result<String> {
    let python = venv_python()?;
    let out = Command::new(&python).arg("-c").arg(code).args(args).output().with_context(|| format!("running {}", python.display()))?;
    if !out.status.success() {
        bail!("python failed ({}):\n{}", out.status, String::from_utf8_lossy(&out.stderr));
    }
    Ok(String::from_utf8(out.stdout)?)
}
