//! The compose cluster of `deploy/` on Docker swarm, as an operator deploys it there: a
//! single-node swarm on loopback (`docker swarm init --advertise-addr 127.0.0.1`, left again at
//! the end; an engine already in a swarm is used as it is and left in it), images built with
//! `deploy/build.sh` from this build's binaries, `deploy/swarm.sh` (the unchanged compose file,
//! rendered for `docker stack deploy`) → the reinforcement phase with rising env steps →
//! `docker service scale <stack>_actor=4`: four distinct actors report episodes → `docker service
//! update --force <stack>_replay-server`: a new task takes over the replay volume, back from the
//! snapshot the old one wrote on SIGTERM and its log, nothing acknowledged lost, training goes on
//! → `docker stack rm` and the stack's volumes removed.
//!
//! Status is read from the host through the swarm's published ports with the operator's
//! certificate and the token. Needs a Docker engine that can run swarm services and
//! `docker compose` or `docker-compose` (for `config`); `TD3FD_SKIP_DOCKER_TESTS=1` leaves it
//! out. Every wait is bounded; the stack, its volumes and the test's images are removed even when
//! it fails.

use std::collections::HashSet;
use std::process::{Command, Stdio};
use std::time::Duration;

use proto::security::Credentials;
use proto::v1;
use tests::deploy::{build_images, deploy_dir, poll_until, small_budget_config};
use tests::process::{free_port, run_bounded};

const TD3FD: &str = env!("CARGO_BIN_EXE_td3fd");
const TOKEN: &str = "swarm-test-token";

/// Runs `docker args` (at most `limit`); its stdout, or a panic with both streams.
fn docker(args: &[&str], limit: Duration) -> String {
    let mut c = Command::new("docker");
    c.args(args);
    let what = format!("docker {}", args.join(" "));
    let out = run_bounded(c, limit, &what);
    assert!(out.status.success(), "{what} failed:\n{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn swarm_state() -> String {
    let out = Command::new("docker").args(["info", "--format", "{{.Swarm.LocalNodeState}}"]).output().expect("docker info");
    String::from_utf8_lossy(&out.stdout).trim().to_owned()
}

/// The single-node swarm: made on loopback for the test unless the engine is in one already;
/// left when dropped if the test made it.
struct Swarm {
    made: bool,
}

impl Swarm {
    fn join() -> Swarm {
        if swarm_state() == "active" {
            eprintln!("the engine is in a swarm already: the stack is deployed there and the swarm is kept");
            return Swarm { made: false };
        }
        docker(&["swarm", "init", "--advertise-addr", "127.0.0.1", "--listen-addr", "127.0.0.1:2377"], Duration::from_secs(120));
        Swarm { made: true }
    }
}

impl Drop for Swarm {
    fn drop(&mut self) {
        if self.made {
            let _ = run_bounded(
                {
                    let mut c = Command::new("docker");
                    c.args(["swarm", "leave", "--force"]);
                    c
                },
                Duration::from_secs(120),
                "docker swarm leave",
            );
        }
    }
}

/// One stack, removed with its volumes (and the test's images) when dropped.
struct Stack {
    name: String,
    tag: String,
    env: Vec<(&'static str, String)>,
}

impl Stack {
    fn service(&self, service: &str) -> String {
        format!("{}_{service}", self.name)
    }

    /// The containers of `service` on this node, exited ones too.
    fn containers(&self, service: &str, all: bool) -> Vec<String> {
        let filter = format!("label=com.docker.swarm.service.name={}", self.service(service));
        let mut args = vec!["ps", "-q", "--filter", &filter];
        if all {
            args.insert(1, "-a");
        }
        docker(&args, Duration::from_secs(60)).lines().map(str::trim).filter(|l| !l.is_empty()).map(String::from).collect()
    }

    fn logs(&self, service: &str) -> String {
        let mut c = Command::new("docker");
        c.args(["service", "logs", "--raw", "--tail", "40", &self.service(service)]);
        let out = run_bounded(c, Duration::from_secs(60), "docker service logs");
        format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
    }
}

impl Drop for Stack {
    fn drop(&mut self) {
        if std::thread::panicking() {
            for service in ["certs", "demos", "replay-server", "learner", "actor"] {
                eprintln!("--- {service} ---\n{}", self.logs(service));
            }
            let mut c = Command::new("docker");
            c.args(["stack", "ps", "--no-trunc", &self.name]);
            if let Ok(out) = c.output() {
                eprintln!("{}", String::from_utf8_lossy(&out.stdout));
            }
        }
        let mut rm = Command::new("docker");
        rm.args(["stack", "rm", &self.name]);
        let _ = run_bounded(rm, Duration::from_secs(120), "docker stack rm");
        // The tasks' containers stop after the stack is gone (each gets its grace period); the
        // volumes can only be removed once no container uses them.
        let namespace = format!("label=com.docker.stack.namespace={}", self.name);
        for _ in 0..180 {
            let out = Command::new("docker").args(["ps", "-aq", "--filter", &namespace]).output();
            if out.is_ok_and(|o| o.stdout.iter().all(u8::is_ascii_whitespace)) {
                break;
            }
            std::thread::sleep(Duration::from_secs(1));
        }
        if let Ok(out) = Command::new("docker").args(["volume", "ls", "-q", "--filter", &namespace]).output() {
            for volume in String::from_utf8_lossy(&out.stdout).split_whitespace() {
                let _ = Command::new("docker").args(["volume", "rm", "-f", volume]).stdout(Stdio::null()).stderr(Stdio::null()).status();
            }
        }
        for image in ["td3fd", "td3fd-replay-server", "td3fd-prometheus"] {
            let _ = Command::new("docker").args(["rmi", &format!("{image}:{}", self.tag)]).stdout(Stdio::null()).stderr(Stdio::null()).status();
        }
    }
}

async fn learner_status(url: &str, credentials: &Credentials) -> Option<v1::LearnerStatus> {
    tests::process::learner_status(url, credentials).await.ok()
}

async fn replay_stats(url: &str, credentials: &Credentials) -> Option<v1::ReplayStats> {
    tests::process::replay_stats(url, credentials).await.ok()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_compose_cluster_deploys_on_swarm_scales_and_survives_a_forced_update() {
    if std::env::var("TD3FD_SKIP_DOCKER_TESTS").is_ok_and(|v| v == "1") {
        eprintln!("TD3FD_SKIP_DOCKER_TESTS=1: swarm test left out");
        return;
    }
    let tag = format!("swarm-test-{}", std::process::id());
    build_images(TD3FD, &tag);

    // The deployed cluster file with small budgets on top (as the compose test does).
    let config_dir = tempfile::tempdir().unwrap();
    let config_file = small_budget_config(config_dir.path(), 1, &[]);

    let swarm = Swarm::join();
    let (learner_port, replay_port) = (free_port(), free_port());
    let stack = Stack {
        name: format!("td3fd-swarm-{}", std::process::id()),
        tag: tag.clone(),
        env: vec![
            ("TD3FD_TOKEN", TOKEN.to_string()),
            ("TD3FD_IMAGE_TAG", tag),
            ("TD3FD_LEARNER_PORT", learner_port.to_string()),
            ("TD3FD_REPLAY_PORT", replay_port.to_string()),
            ("TD3FD_LEARNER_METRICS_PORT", free_port().to_string()),
            ("TD3FD_REPLAY_METRICS_PORT", free_port().to_string()),
            ("TD3FD_DEMO_EPISODES", "3".into()),
            ("TD3FD_CONFIG_FILE", config_file.display().to_string()),
        ],
    };
    let mut deploy = Command::new(deploy_dir().join("swarm.sh"));
    deploy.arg(&stack.name).envs(stack.env.iter().map(|(k, v)| (*k, v.as_str())));
    let out = run_bounded(deploy, Duration::from_secs(300), "deploy/swarm.sh");
    assert!(out.status.success(), "deploy/swarm.sh failed:\n{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));

    // The operator's certificate out of the certs job's volume, once the job has run.
    let tls = config_dir.path().join("tls");
    let finished = |id: &String| docker(&["inspect", "--format", "{{.State.Status}} {{.State.ExitCode}}", id], Duration::from_secs(30)).trim() == "exited 0";
    let certs = tests::process::wait_for("the certs job to finish", Duration::from_secs(300), || {
        let done = stack.containers("certs", true).into_iter().find(|id| finished(id));
        async move { done.ok_or_else(|| "not yet".to_owned()) }
    })
    .await;
    docker(&["cp", &format!("{certs}:/data/tls/operator"), &tls.display().to_string()], Duration::from_secs(60));
    let credentials = Credentials::with_tls(Some(TOKEN.into()), proto::security::ClientTls::from_dir(&tls).unwrap());
    let learner_url = format!("https://127.0.0.1:{learner_port}");
    let replay_url = format!("https://127.0.0.1:{replay_port}");
    let learner = || learner_status(&learner_url, &credentials);
    let replay = || replay_stats(&replay_url, &credentials);

    // Services start in any order on swarm: each waits for (or restarts until) what it needs.
    let s = poll_until(Duration::from_secs(480), "the reinforcement phase with env steps", learner, |s| s.phase == "reinforcement" && s.env_steps > 0).await;
    poll_until(Duration::from_secs(180), "env steps to rise", learner, |t| t.env_steps > s.env_steps + 50).await;

    // Four actors.
    docker(&["service", "scale", "--detach=false", &format!("{}=4", stack.service("actor"))], Duration::from_secs(300));
    let s = poll_until(Duration::from_secs(300), "four actors reporting episodes", learner, |s| s.actors.iter().filter(|a| a.episodes > 0).count() >= 4).await;
    let ids: HashSet<&str> = s.actors.iter().map(|a| a.actor_id.as_str()).collect();
    assert_eq!(ids.len(), s.actors.len(), "actor identities are distinct: {ids:?}");

    // A forced update of the replay server: a new task on the same volume, nothing acked lost.
    let before = poll_until(Duration::from_secs(60), "replay stats", replay, |_| true).await;
    let old_task = stack.containers("replay-server", false);
    docker(&["service", "update", "--force", "--detach=false", &stack.service("replay-server")], Duration::from_secs(400));
    let after = poll_until(Duration::from_secs(240), "the new replay server task answering", replay, |_| true).await;
    let new_task = stack.containers("replay-server", false);
    assert!(!new_task.is_empty() && new_task != old_task, "a new task: {old_task:?} → {new_task:?}");
    assert!(after.size >= before.size && after.actor_inserts_total >= before.actor_inserts_total, "before {before:?}\nafter {after:?}");
    let log = stack.logs("replay-server");
    assert!(log.contains("restored replay snapshot"), "replay-server log:\n{log}");
    let s = poll_until(Duration::from_secs(60), "learner status", learner, |_| true).await;
    poll_until(Duration::from_secs(240), "training to go on after the update", learner, |t| {
        t.update_step > s.update_step + 50 && t.env_steps > s.env_steps + 50
    })
    .await;
    let later: v1::ReplayStats = poll_until(Duration::from_secs(60), "replay stats", replay, |_| true).await;
    assert!(later.actor_inserts_total > after.actor_inserts_total, "actors insert into the new task: {after:?} → {later:?}");

    drop(stack);
    drop(swarm);
}
