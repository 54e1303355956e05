//! The local cluster's child processes: spawned from this executable with their logs in the run
//! directory, waited for, restarted, and stopped with SIGTERM (a straggler is killed).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use tracing::{info, warn};

/// The `--metrics-addr` of a service: the port asked for (0 = off), else the default port moved
/// by as much as the service's gRPC port is moved from its default (two clusters on other gRPC
/// ports get other metrics ports); off when that leaves the port range.
pub(crate) fn metrics_addr(asked: Option<u16>, default: u16, grpc_port: u16, default_grpc_port: u16) -> String {
    let port = asked.or_else(|| u16::try_from(i32::from(default) + i32::from(grpc_port) - i32::from(default_grpc_port)).ok());
    port.filter(|p| *p > 0).map_or(String::new(), |p| format!("127.0.0.1:{p}"))
}

/// A child process of the cluster: this executable with a service's subcommand, its output in
/// `<logs>/<name>.log`.
pub(crate) struct Proc {
    pub(crate) name: String,
    args: Vec<String>,
    child: Child,
    pub(crate) log: PathBuf,
    restarts: u32,
    next_restart: Instant,
}

impl Proc {
    /// Starts `td3fd <args>` as the process `name`, logging into `logs`.
    pub(crate) fn spawn(name: &str, args: Vec<String>, logs: &Path) -> Result<Proc> {
        let log = logs.join(format!("{name}.log"));
        let child = spawn_child(&args, &log)?;
        Ok(Proc { name: name.to_string(), args, child, log, restarts: 0, next_restart: Instant::now() })
    }

    /// Its operating-system process id.
    pub(crate) fn pid(&self) -> u32 {
        self.child.id()
    }

    pub(crate) fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// Starts it again if it has exited, backing off when it keeps dying: 1 s, 2 s, 4 s, … up to
    /// a minute between starts.
    pub(crate) fn restart_if_exited(&mut self) {
        if self.alive() || Instant::now() < self.next_restart {
            return;
        }
        self.restarts += 1;
        self.next_restart = Instant::now() + Duration::from_secs(1 << self.restarts.min(6));
        warn!(process = %self.name, restarts = self.restarts, "exited; restarting it");
        match spawn_child(&self.args, &self.log) {
            Ok(c) => self.child = c,
            Err(e) => warn!(process = %self.name, error = %e, "restart failed"),
        }
    }

    /// Waits until it accepts connections on `port` (120 s at most), failing if it exits first.
    pub(crate) fn wait_for_port(&mut self, port: u16) -> Result<()> {
        let deadline = Instant::now() + Duration::from_secs(120);
        while Instant::now() < deadline {
            if std::net::TcpStream::connect(("127.0.0.1", port)).is_ok() {
                return Ok(());
            }
            if !self.alive() {
                bail!("{} exited during start-up; see {}", self.name, self.log.display());
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        bail!("{} did not listen on port {port} within 120 s; see {}", self.name, self.log.display())
    }

    fn signal_term(&self) {
        let _ = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status();
    }

    /// SIGTERM, then up to `grace` for it to exit; killed after that.
    pub(crate) fn terminate(&mut self, grace: Duration) {
        if !self.alive() {
            return;
        }
        self.signal_term();
        let deadline = Instant::now() + grace;
        while Instant::now() < deadline {
            if !self.alive() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        info!(process = %self.name, "did not stop within its grace period; killing it");
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn spawn_child(args: &[String], log: &Path) -> Result<Child> {
    let exe = std::env::current_exe().context("locating the td3fd executable")?;
    let file = std::fs::File::options().create(true).append(true).open(log).with_context(|| format!("opening {}", log.display()))?;
    Command::new(exe)
        .args(args)
        .stdin(Stdio::null())
        .stdout(file.try_clone()?)
        .stderr(file)
        .env("RUST_LOG", std::env::var("RUST_LOG").unwrap_or_else(|_| "info".into()))
        .spawn()
        .with_context(|| format!("starting td3fd {}", args.join(" ")))
}

/// SIGTERM to every one of `procs` at once, then waits up to `grace` for all of them (a
/// straggler is killed).
pub(crate) fn stop_all(procs: &mut [Proc], grace: Duration) {
    for p in procs.iter() {
        p.signal_term();
    }
    let deadline = Instant::now() + grace;
    for p in procs.iter_mut() {
        p.terminate(deadline.saturating_duration_since(Instant::now()));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_ports_follow_the_grpc_ports_or_are_off() {
        assert_eq!(metrics_addr(None, 9151, 50051, 50051), "127.0.0.1:9151");
        assert_eq!(metrics_addr(None, 9151, 50061, 50051), "127.0.0.1:9161");
        assert_eq!(metrics_addr(None, 9151, 40000, 50051), "", "below the range: off, not another cluster's port");
        assert_eq!(metrics_addr(Some(0), 9151, 50051, 50051), "");
        assert_eq!(metrics_addr(Some(9999), 9151, 50051, 50051), "127.0.0.1:9999");
    }
}
