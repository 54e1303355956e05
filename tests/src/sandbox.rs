//! A local cluster of `td3fd` processes on loopback for tests: a replay server (demonstrations
//! recorded first, an iceoryx2 intake of its own), a learner with small budgets, and actors over
//! either transport, each logging to a file in the sandbox's directory and killed when dropped.
//!
//! ```ignore
//! let cluster = Sandbox::new(env!("CARGO_BIN_EXE_td3fd"), dir.path(), "cluster")
//!     .learner_settings(&["imitation_updates=40"])
//!     .actors(2)
//!     .iceoryx2(1)
//!     .start()
//!     .await;
//! cluster.wait_for_learner("the reinforcement phase", |s| s.phase == "reinforcement").await;
//! ```

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use proto::security::local_ca::Role;
use proto::security::{ClientTls, Credentials};
use proto::v1;

use crate::process::{Process, free_port, wait_for_learner, wait_for_replay_stats, wait_until_listening};

/// The learner settings every sandbox starts from (later settings win): batches of 32, a policy
/// broadcast every 5 updates, one update thread, scalars every 10 updates, no evaluations, a
/// reinforcement phase that does not end by itself.
pub const SMALL_BUDGETS: [&str; 6] =
    ["batch_size=32", "policy_broadcast_interval=5", "total_timesteps=1000000", "threads=1", "log_interval=10", "eval_interval=0"];

/// How an actor sends its transitions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Transport {
    /// gRPC to the replay server's port.
    Grpc,
    /// iceoryx2 shared memory to the replay server's intake.
    Iceoryx2,
}

impl Transport {
    fn flag(self) -> &'static str {
        match self {
            Transport::Grpc => "grpc",
            Transport::Iceoryx2 => "iceoryx2",
        }
    }
}

/// What to start; [`start`](Sandbox::start) starts it.
#[derive(Debug, Clone)]
pub struct Sandbox {
    td3fd: PathBuf,
    dir: PathBuf,
    name: String,
    demo_episodes: u32,
    replay_args: Vec<String>,
    learner_settings: Vec<String>,
    actor_args: Vec<String>,
    grpc_actors: usize,
    shm_actors: usize,
    /// Token and mTLS for every process (`secured`).
    security: Option<Security>,
}

/// A secured sandbox's CA directory and what its own clients present (the token with the
/// operator's certificate).
#[derive(Debug, Clone)]
struct Security {
    tls: PathBuf,
    credentials: Credentials,
}

impl Sandbox {
    /// A sandbox of the `td3fd` binary at `td3fd`, its files in `dir`; `name` keeps its iceoryx2
    /// service apart from other tests'.
    pub fn new(td3fd: &str, dir: &Path, name: &str) -> Sandbox {
        Sandbox {
            td3fd: td3fd.into(),
            dir: dir.to_owned(),
            name: name.to_owned(),
            demo_episodes: 2,
            replay_args: Vec::new(),
            learner_settings: Vec::new(),
            actor_args: vec!["--envs".into(), "2".into(), "--batch-transitions".into(), "16".into()],
            grpc_actors: 0,
            shm_actors: 0,
            security: None,
        }
    }

    /// Every process requires and presents a bearer token and speaks mTLS, each with its own
    /// role's certificate from a fresh local CA in `<dir>/tls` (`td3fd certs`' files and
    /// variables); the sandbox's own clients present the operator's.
    pub fn secured(mut self) -> Sandbox {
        let tls = self.dir.join("tls");
        proto::security::local_ca::generate(&[], 1).and_then(|pki| pki.write_to(&tls)).expect("a local CA");
        let client = ClientTls::from_dir(&tls.join(Role::Operator.dir_name())).expect("the CA just written");
        self.security = Some(Security { tls, credentials: Credentials::with_tls(Some("sandbox-token".into()), client) });
        self
    }

    /// Replay-server flags besides the sandbox's (demonstrations, its iceoryx2 intake), in place
    /// of its defaults for the same flags (minimum size 32, no periodic snapshots, limiter off).
    pub fn replay_args(mut self, args: &[&str]) -> Sandbox {
        self.replay_args.extend(args.iter().map(|a| a.to_string()));
        self
    }

    /// Learner settings (`key=value`) on top of [`SMALL_BUDGETS`].
    pub fn learner_settings(mut self, settings: &[&str]) -> Sandbox {
        self.learner_settings.extend(settings.iter().map(|a| a.to_string()));
        self
    }

    /// Flags every actor gets (default `--envs 2 --batch-transitions 16`), replacing the default.
    pub fn actor_args(mut self, args: &[&str]) -> Sandbox {
        self.actor_args = args.iter().map(|a| a.to_string()).collect();
        self
    }

    /// `n` actors over gRPC (`actor-0`, …) started with the cluster.
    pub fn actors(mut self, n: usize) -> Sandbox {
        self.grpc_actors = n;
        self
    }

    /// `n` actors over iceoryx2 (`actor-shm-0`, …) started with the cluster.
    pub fn iceoryx2(mut self, n: usize) -> Sandbox {
        self.shm_actors = n;
        self
    }

    fn credentials(&self) -> Credentials {
        self.security.as_ref().map(|s| s.credentials.clone()).unwrap_or_default()
    }

    /// Records the demonstrations, starts the replay server and waits until it listens, starts
    /// the learner and the actors.
    pub async fn start(self) -> Cluster {
        let demos = self.dir.join("demos.safetensors");
        let status = Command::new(&self.td3fd)
            .args(["record-demos", "--episodes", &self.demo_episodes.to_string(), "--out"])
            .arg(&demos)
            .status()
            .expect("td3fd record-demos");
        assert!(status.success(), "td3fd record-demos: {status}");
        let (replay_port, learner_port) = (free_port(), free_port());
        let shm_service = format!("td3fd-test/{}/{}", std::process::id(), self.name);
        let mut replay_args: Vec<String> = ["replay-server", "--addr", &format!("127.0.0.1:{replay_port}"), "--metrics-addr", ""].map(String::from).to_vec();
        replay_args.extend(["--demos".into(), demos.display().to_string(), "--iceoryx2".into(), shm_service.clone()]);
        // The limiter would pace the actors to the learner (one update per env step): off, so
        // that shutdown flushes are not held back by a learner sharing the cores with the actors.
        for (flag, value) in [("--min-size-to-sample", "32"), ("--snapshot-interval-s", "0"), ("--samples-per-insert", "0")] {
            if !self.replay_args.iter().any(|a| a == flag) {
                replay_args.extend([flag.to_string(), value.to_string()]);
            }
        }
        replay_args.extend(self.replay_args.iter().cloned());
        let scheme = self.credentials().scheme();
        let mut cluster = Cluster {
            replay_url: format!("{scheme}://127.0.0.1:{replay_port}"),
            learner_url: format!("{scheme}://127.0.0.1:{learner_port}"),
            shm_service,
            replay: None,
            learner: None,
            actors: Vec::new(),
            replay_starts: 0,
            replay_args,
            learner_starts: 0,
            learner_args: Vec::new(),
            sandbox: self,
        };
        cluster.replay = Some(cluster.spawn_replay());
        wait_until_listening(format!("127.0.0.1:{replay_port}").parse().expect("an address"), Duration::from_secs(60)).await;
        let run_dir = cluster.sandbox.dir.join("run").display().to_string();
        let mut learner: Vec<String> =
            ["learner", "--addr", &format!("127.0.0.1:{learner_port}"), "--metrics-addr", "", "--replay", &cluster.replay_url, "--run-dir", &run_dir]
                .map(String::from)
                .to_vec();
        for setting in SMALL_BUDGETS.iter().map(|s| s.to_string()).chain(cluster.sandbox.learner_settings.iter().cloned()) {
            learner.extend(["--set".into(), setting]);
        }
        cluster.learner_args = learner;
        cluster.learner = Some(cluster.spawn_learner());
        for k in 0..cluster.sandbox.grpc_actors {
            let actor = cluster.spawn_actor(&format!("actor-{k}"), Transport::Grpc, &[]);
            cluster.actors.push(actor);
        }
        for k in 0..cluster.sandbox.shm_actors {
            let actor = cluster.spawn_actor(&format!("actor-shm-{k}"), Transport::Iceoryx2, &[]);
            cluster.actors.push(actor);
        }
        cluster
    }
}

/// A started [`Sandbox`]: everything in it is killed when it is dropped.
#[derive(Debug)]
pub struct Cluster {
    sandbox: Sandbox,
    /// The replay server's gRPC URL.
    pub replay_url: String,
    /// The learner's gRPC URL.
    pub learner_url: String,
    /// The replay server's iceoryx2 intake service.
    pub shm_service: String,
    replay: Option<Process>,
    learner: Option<Process>,
    /// The actors started with the cluster, in order (gRPC ones first).
    pub actors: Vec<Process>,
    replay_starts: u32,
    replay_args: Vec<String>,
    learner_starts: u32,
    learner_args: Vec<String>,
}

impl Cluster {
    /// The sandbox's directory (logs, demonstrations, the learner's run directory `run/`).
    pub fn dir(&self) -> &Path {
        &self.sandbox.dir
    }

    /// A path in the sandbox's directory.
    pub fn path(&self, name: &str) -> PathBuf {
        self.sandbox.dir.join(name)
    }

    /// The text of log `name` (`learner.log`, `replay-0.log`, `<actor id>.log`), empty if none.
    pub fn log(&self, name: &str) -> String {
        std::fs::read_to_string(self.path(name)).unwrap_or_default()
    }

    /// What a client of this cluster presents (none, or the token and a client certificate).
    pub fn credentials(&self) -> Credentials {
        self.sandbox.credentials()
    }

    fn spawn(&self, name: &str, role: Role, args: &[String], log: &str) -> Process {
        let mut command = Command::new(&self.sandbox.td3fd);
        command.args(args);
        if let Some(security) = &self.sandbox.security {
            command.envs(security.credentials.token().map(|t| (proto::auth::TOKEN_ENV, t)));
            command.envs(proto::security::local_ca::env(role, &security.tls.join(role.dir_name())));
        }
        Process::spawn(name, command, &self.path(log))
    }

    fn spawn_replay(&mut self) -> Process {
        let log = format!("replay-{}.log", self.replay_starts);
        self.replay_starts += 1;
        self.spawn("replay-server", Role::ReplayServer, &self.replay_args, &log)
    }

    fn spawn_learner(&mut self) -> Process {
        let log = if self.learner_starts == 0 { "learner.log".to_owned() } else { format!("learner-{}.log", self.learner_starts) };
        self.learner_starts += 1;
        self.spawn("learner", Role::Learner, &self.learner_args, &log)
    }

    /// The replay server process.
    pub fn replay(&mut self) -> &mut Process {
        self.replay.as_mut().expect("started")
    }

    /// The learner process.
    pub fn learner(&mut self) -> &mut Process {
        self.learner.as_mut().expect("started")
    }

    /// `kill -9` of the replay server, then the same server again (same flags and port; its log
    /// is `replay-<n>.log`, n = 1, 2, …). Returns without waiting for it to listen.
    pub fn kill_9_and_restart_replay(&mut self) {
        self.replay().kill_9();
        let replay = self.spawn_replay();
        self.replay = Some(replay);
    }

    /// The same learner again (same flags, port and run directory, so it resumes from its last
    /// checkpoint; its log is `learner-<n>.log`, n = 1, 2, …), after `kill -9` of the running
    /// one if it still runs. Returns without waiting for it to listen.
    pub fn restart_learner(&mut self) {
        self.learner().kill_9();
        let learner = self.spawn_learner();
        self.learner = Some(learner);
    }

    /// The learner's checkpoint (what a restarted learner resumes from).
    pub fn learner_checkpoint(&self) -> PathBuf {
        self.path("run").join("checkpoints").join("learner.safetensors")
    }

    /// An actor `id` over `transport` with the sandbox's actor flags and `extra` ones, logging
    /// to `<id>.log`.
    pub fn spawn_actor(&self, id: &str, transport: Transport, extra: &[&str]) -> Process {
        self.spawn_actor_at(id, transport, &self.replay_url, extra, &format!("{id}.log"))
    }

    /// [`spawn_actor`](Self::spawn_actor) writing over gRPC to `replay_url` (a proxy in front of
    /// the replay server, say) and logging to `log`.
    pub fn spawn_actor_at(&self, id: &str, transport: Transport, replay_url: &str, extra: &[&str], log: &str) -> Process {
        let mut args: Vec<String> =
            ["actor", "--id", id, "--replay", replay_url, "--learner", &self.learner_url, "--transport", transport.flag()].map(String::from).to_vec();
        args.extend(["--iceoryx2-service".into(), self.shm_service.clone()]);
        args.extend(self.sandbox.actor_args.iter().cloned());
        args.extend(extra.iter().map(|a| a.to_string()));
        self.spawn(id, Role::Actor, &args, log)
    }

    /// Polls the learner until its status satisfies `done` (at most 5 minutes).
    pub async fn wait_for_learner(&self, what: &str, done: impl Fn(&v1::LearnerStatus) -> bool) -> v1::LearnerStatus {
        wait_for_learner(&self.learner_url, &self.credentials(), what, Duration::from_secs(300), done).await
    }

    /// The replay server's stats (waiting at most a minute for it to answer).
    pub async fn replay_stats(&self) -> v1::ReplayStats {
        wait_for_replay_stats(&self.replay_url, &self.credentials()).await
    }
}
