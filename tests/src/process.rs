//! Process-level test plumbing: free loopback ports, child processes killed on drop, bounded
//! waits, and the services' status over gRPC.

use std::future::Future;
use std::net::SocketAddr;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use proto::security::Credentials;
use proto::v1;

/// A loopback port free at the time of the call.
pub fn free_port() -> u16 {
    free_addr().port()
}

/// A loopback address (127.0.0.1 and a free port).
pub fn free_addr() -> SocketAddr {
    std::net::TcpListener::bind("127.0.0.1:0").expect("bind 127.0.0.1:0").local_addr().expect("a bound address")
}

/// A child process that is killed (SIGKILL) and reaped when dropped, so a failing test leaves
/// nothing running. Its stdout is piped (the services print their JSON summary there).
#[derive(Debug)]
pub struct Process {
    name: String,
    child: Child,
}

impl Process {
    /// Starts `command` as `name`, its stderr into the file `log`, `RUST_LOG=info` unless the
    /// command sets it.
    pub fn spawn(name: &str, mut command: Command, log: &Path) -> Process {
        let file = std::fs::File::create(log).unwrap_or_else(|e| panic!("creating {}: {e}", log.display()));
        if !command.get_envs().any(|(k, _)| k == "RUST_LOG") {
            command.env("RUST_LOG", "info");
        }
        let child = command.stdout(Stdio::piped()).stderr(file).spawn().unwrap_or_else(|e| panic!("starting {name}: {e}"));
        Process { name: name.to_owned(), child }
    }

    /// Starts `command` as `name` with stdout piped and stderr as `command` has it (by default
    /// the test's own, shown when the test fails).
    pub fn start(name: &str, mut command: Command) -> Process {
        let child = command.stdout(Stdio::piped()).spawn().unwrap_or_else(|e| panic!("starting {name}: {e}"));
        Process { name: name.to_owned(), child }
    }

    /// The process id.
    pub fn id(&self) -> u32 {
        self.child.id()
    }

    /// Whether it is still running.
    pub fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// SIGKILL, and waits until it is gone.
    pub fn kill_9(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    /// SIGSTOP: the process stalls (as under a long GC pause or a frozen VM) until
    /// [`resume`](Self::resume).
    pub fn pause(&self) {
        self.signal("-STOP");
    }

    /// SIGCONT after [`pause`](Self::pause).
    pub fn resume(&self) {
        self.signal("-CONT");
    }

    fn signal(&self, signal: &str) {
        let status = Command::new("kill").args([signal, &self.id().to_string()]).status().expect("kill");
        assert!(status.success(), "kill {signal} {}", self.name);
    }

    /// SIGTERM; waits for it to exit, asserts it exited with success, and returns its stdout.
    pub fn sigterm(&mut self) -> String {
        self.terminate();
        self.wait_for_exit()
    }

    /// SIGTERM without waiting (to stop several processes at once, then
    /// [`wait_for_exit`](Self::wait_for_exit) for each).
    pub fn terminate(&self) {
        self.signal("-TERM");
    }

    /// Waits for the process to exit, asserts it exited with success, and returns its stdout.
    pub fn wait_for_exit(&mut self) -> String {
        let mut out = String::new();
        if let Some(stdout) = self.child.stdout.as_mut() {
            let _ = std::io::Read::read_to_string(stdout, &mut out);
        }
        let status = self.child.wait().expect("wait");
        assert!(status.success(), "{} exited with {status}", self.name);
        out
    }

    /// SIGTERM, and the exit status, whatever it is (for a test of shutdown itself).
    pub fn sigterm_status(&mut self) -> std::process::ExitStatus {
        let pid = self.id().to_string();
        assert!(Command::new("kill").args(["-TERM", &pid]).status().expect("kill").success(), "SIGTERM to {}", self.name);
        self.child.wait().expect("wait")
    }
}

impl Drop for Process {
    fn drop(&mut self) {
        self.kill_9();
    }
}

/// Polls `poll` every 100 ms until it gives `Some`, for at most `limit`; panics naming `what`
/// (and the last value `poll` saw, which `last` keeps) when the time is up.
pub async fn wait_for<T, F, Fut>(what: &str, limit: Duration, mut poll: F) -> T
where
    F: FnMut() -> Fut,
    Fut: Future<Output = Result<T, String>>,
{
    let deadline = Instant::now() + limit;
    loop {
        let last = match poll().await {
            Ok(value) => return value,
            Err(last) => last,
        };
        if Instant::now() > deadline {
            panic!("timed out after {limit:?} waiting for {what}; last seen: {last}");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Waits (at most `limit`) until something accepts TCP connections on `addr`.
pub async fn wait_until_listening(addr: SocketAddr, limit: Duration) {
    wait_for(&format!("a server on {addr}"), limit, || async move { tokio::net::TcpStream::connect(addr).await.map(drop).map_err(|e| e.to_string()) }).await
}

/// The learner's status, or why there is none.
pub async fn learner_status(url: &str, credentials: &Credentials) -> Result<v1::LearnerStatus, String> {
    let mut client = proto::clients::learner(url, credentials).await.map_err(|e| format!("{e:#}"))?;
    client.status(v1::StatusRequest {}).await.map(|r| r.into_inner()).map_err(|e| e.to_string())
}

/// The replay server's stats, or why there are none.
pub async fn replay_stats(url: &str, credentials: &Credentials) -> Result<v1::ReplayStats, String> {
    let mut client = proto::clients::replay(url, credentials).await.map_err(|e| format!("{e:#}"))?;
    client.stats(v1::StatsRequest {}).await.map(|r| r.into_inner()).map_err(|e| e.to_string())
}

/// Polls the learner at `url` until its status satisfies `done` (at most `limit`).
pub async fn wait_for_learner(
    url: &str,
    credentials: &Credentials,
    what: &str,
    limit: Duration,
    done: impl Fn(&v1::LearnerStatus) -> bool,
) -> v1::LearnerStatus {
    wait_for(what, limit, || async {
        match learner_status(url, credentials).await {
            Ok(s) if done(&s) => Ok(s),
            Ok(s) => Err(format!("{s:?}")),
            Err(e) => Err(e),
        }
    })
    .await
}

/// The replay server's stats, waiting (at most a minute) for it to answer.
pub async fn wait_for_replay_stats(url: &str, credentials: &Credentials) -> v1::ReplayStats {
    wait_for(&format!("the replay server at {url} to answer"), Duration::from_secs(60), || replay_stats(url, credentials)).await
}

/// Runs `command` to completion within `limit`, killing it past that; panics naming `what`.
pub fn run_bounded(mut command: Command, limit: Duration, what: &str) -> std::process::Output {
    let mut child = command.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap_or_else(|e| panic!("{what}: {e}"));
    let deadline = Instant::now() + limit;
    while child.try_wait().expect("try_wait").is_none() {
        if Instant::now() > deadline {
            let _ = child.kill();
            let out = child.wait_with_output().expect("wait");
            panic!("{what}: still running after {limit:?}\n{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    child.wait_with_output().expect("wait")
}
