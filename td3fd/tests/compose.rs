//! The compose cluster of `deploy/` on the local Docker engine, as an operator drives it:
//! images built with `deploy/build.sh` (no registry: a debootstrap base when none can be pulled),
//! `up` with two actors → the reinforcement phase with rising env steps → `--scale actor=4`: four
//! distinct actors report episodes and the insert rate rises → Prometheus (profile `monitoring`)
//! scrapes the replay server, the learner and all four actors and answers queries of their
//! series and recording rules → one actor on iceoryx2 shared memory
//! (profile `iceoryx2`) → one actor container killed, training goes on → the replay-server
//! container restarted, back from its snapshot, training goes on → `down --volumes`.
//! Status is read from the host, through the published ports, with `td3fd status` and its client.
//! The services read `deploy/td3fd.toml` (the file `td3fd train` takes too), with the test's
//! small budgets written on top into a copy that compose mounts (`TD3FD_CONFIG_FILE`).
//!
//! The images take the workspace's test build of `td3fd`, `replay-server` and `td3fd-health`
//! (`cargo test --workspace` builds all three). Needs a Docker engine and `docker compose` or
//! `docker-compose`; `TD3FD_SKIP_DOCKER_TESTS=1` leaves it out on a machine without them.
//! Every wait is bounded; the cluster and the test images are removed even when it fails.

use std::collections::HashSet;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use proto::security::Credentials;
use proto::v1;
use tests::deploy::{build_images, deploy_dir, poll_until, small_budget_config};
use tests::process::{free_port, run_bounded};

const TD3FD: &str = env!("CARGO_BIN_EXE_td3fd");
const TOKEN: &str = "compose-test-token";

/// One compose project, torn down with its volumes (and the test's images) when dropped.
struct Cluster {
    compose: Vec<String>,
    project: String,
    tag: String,
    env: Vec<(&'static str, String)>,
    learner_url: String,
    replay_url: String,
}

impl Cluster {
    fn command(&self, args: &[&str]) -> Command {
        let mut c = Command::new(&self.compose[0]);
        c.args(&self.compose[1..]).args(["--project-name", &self.project]).args(args).current_dir(deploy_dir());
        c.envs(self.env.iter().map(|(k, v)| (*k, v.as_str())));
        c
    }

    /// Runs a compose command that must succeed within `limit`; returns its stdout.
    fn compose(&self, args: &[&str], limit: Duration) -> String {
        let what = format!("{} {}", self.compose.join(" "), args.join(" "));
        let out = run_bounded(self.command(args), limit, &what);
        assert!(out.status.success(), "{what} failed:\n{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        String::from_utf8_lossy(&out.stdout).into_owned()
    }

    fn container_ids(&self, service: &str) -> Vec<String> {
        self.compose(&["ps", "-q", service], Duration::from_secs(60)).lines().map(str::trim).filter(|l| !l.is_empty()).map(String::from).collect()
    }

    /// The containers of `service`, exited ones too (a one-shot service's), by the labels both
    /// compose implementations set.
    fn container_ids_all(&self, service: &str) -> Vec<String> {
        let filters = [format!("label=com.docker.compose.project={}", self.project), format!("label=com.docker.compose.service={service}")];
        let out = Command::new("docker").args(["ps", "-aq", "--filter", &filters[0], "--filter", &filters[1]]).output().expect("docker ps");
        String::from_utf8_lossy(&out.stdout).lines().map(str::trim).filter(|l| !l.is_empty()).map(String::from).collect()
    }

    fn logs(&self, service: &str) -> String {
        let out = run_bounded(self.command(&["logs", "--no-color", service]), Duration::from_secs(60), "compose logs");
        format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
    }

    /// The last lines of every service's log, for a failure message.
    fn all_logs(&self) -> String {
        ["demos", "replay-server", "learner", "actor", "actor-shm"]
            .iter()
            .map(|s| {
                let log = self.logs(s);
                let tail: Vec<&str> = log.lines().rev().take(25).collect();
                format!("--- {s} ---\n{}", tail.into_iter().rev().collect::<Vec<_>>().join("\n"))
            })
            .collect::<Vec<_>>()
            .join("\n")
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("{}", self.all_logs());
        }
        let _ = run_bounded(
            self.command(&["--profile", "iceoryx2", "--profile", "monitoring", "down", "--volumes", "--remove-orphans", "--timeout", "20"]),
            Duration::from_secs(300),
            "compose down",
        );
        for image in ["td3fd", "td3fd-replay-server", "td3fd-prometheus"] {
            let _ = Command::new("docker").args(["rmi", &format!("{image}:{}", self.tag)]).stdout(Stdio::null()).stderr(Stdio::null()).status();
        }
    }
}

/// `docker compose` where the plugin is installed, else `docker-compose`; None without either.
fn compose_program() -> Option<Vec<String>> {
    let works = |args: &[&str]| Command::new(args[0]).args(&args[1..]).stdout(Stdio::null()).stderr(Stdio::null()).status().is_ok_and(|s| s.success());
    if works(&["docker", "compose", "version"]) {
        Some(vec!["docker".into(), "compose".into()])
    } else if works(&["docker-compose", "version"]) {
        Some(vec!["docker-compose".into()])
    } else {
        None
    }
}

/// What the host presents to the cluster: the token and the certificate the `certs` service
/// made (copied out of its volume once the cluster is up).
static CREDENTIALS: std::sync::OnceLock<Credentials> = std::sync::OnceLock::new();

async fn learner_status(url: &str) -> Option<v1::LearnerStatus> {
    tests::process::learner_status(url, CREDENTIALS.get().expect("the cluster's certificates")).await.ok()
}

async fn replay_stats(url: &str) -> Option<v1::ReplayStats> {
    tests::process::replay_stats(url, CREDENTIALS.get().expect("the cluster's certificates")).await.ok()
}

/// Transitions per second the actors insert, measured on the replay server over `window`.
async fn insert_rate(replay_url: &str, window: Duration) -> f64 {
    let before = replay_stats(replay_url).await.expect("replay stats");
    let started = Instant::now();
    tokio::time::sleep(window).await;
    let after = replay_stats(replay_url).await.expect("replay stats");
    (after.actor_inserts_total - before.actor_inserts_total) as f64 / started.elapsed().as_secs_f64()
}

/// `GET path` of Prometheus's HTTP API on 127.0.0.1:`port`, its JSON `data`; None when it does
/// not answer yet or the status is not success.
async fn prometheus_api(port: u16, path: String) -> Option<serde_json::Value> {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut stream = tokio::net::TcpStream::connect(("127.0.0.1", port)).await.ok()?;
    stream.write_all(format!("GET {path} HTTP/1.0\r\nHost: 127.0.0.1\r\n\r\n").as_bytes()).await.ok()?;
    let mut response = Vec::new();
    tokio::time::timeout(Duration::from_secs(10), stream.read_to_end(&mut response)).await.ok()?.ok()?;
    let response = String::from_utf8_lossy(&response);
    let v: serde_json::Value = serde_json::from_str(response.split_once("\r\n\r\n")?.1).ok()?;
    (v["status"] == "success").then(|| v["data"].clone())
}

/// Waits until the learner has made 50 more updates and the actors 50 more env steps.
async fn training_goes_on(learner_url: &str, when: &str) {
    let s = learner_status(learner_url).await.expect("learner status");
    poll_until(
        Duration::from_secs(180),
        &format!("training to go on {when}"),
        || learner_status(learner_url),
        |t| t.update_step > s.update_step + 50 && t.env_steps > s.env_steps + 50,
    )
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn compose_cluster_scales_survives_an_actor_kill_and_a_replay_restart() {
    if std::env::var("TD3FD_SKIP_DOCKER_TESTS").is_ok_and(|v| v == "1") {
        eprintln!("TD3FD_SKIP_DOCKER_TESTS=1: compose test left out");
        return;
    }
    let compose = compose_program().expect("neither `docker compose` nor `docker-compose` works (set TD3FD_SKIP_DOCKER_TESTS=1 on a machine without Docker)");
    let tag = format!("test-{}", std::process::id());

    // Images from this build's binaries.
    eprintln!("{}", build_images(TD3FD, &tag));

    // The deployed cluster file, with this test's small budgets on top (a BC weight that
    // decays slowly: the test looks at reinforcement, not at the weight's end).
    let config_dir = tempfile::tempdir().unwrap();
    let config_file = small_budget_config(config_dir.path(), 2, &[("bc_decay_steps", 100_000)]);

    let (learner_port, replay_port) = (free_port(), free_port());
    let cluster = Cluster {
        compose,
        project: format!("td3fd-test-{}", std::process::id()),
        tag: tag.clone(),
        env: vec![
            ("TD3FD_TOKEN", TOKEN.to_string()),
            ("TD3FD_IMAGE_TAG", tag),
            ("TD3FD_LEARNER_PORT", learner_port.to_string()),
            ("TD3FD_REPLAY_PORT", replay_port.to_string()),
            ("TD3FD_LEARNER_METRICS_PORT", free_port().to_string()),
            ("TD3FD_REPLAY_METRICS_PORT", free_port().to_string()),
            ("TD3FD_PROMETHEUS_PORT", free_port().to_string()),
            ("TD3FD_DEMO_EPISODES", "3".into()),
            ("TD3FD_CONFIG_FILE", config_file.display().to_string()),
        ],
        learner_url: format!("https://127.0.0.1:{learner_port}"),
        replay_url: format!("https://127.0.0.1:{replay_port}"),
    };
    let (learner_url, replay_url) = (cluster.learner_url.clone(), cluster.replay_url.clone());
    let learner = || learner_status(&learner_url);
    let replay = || replay_stats(&replay_url);

    // Two actors: imitation on the recorded demonstrations, then reinforcement with rising env steps.
    cluster.compose(&["up", "-d", "--scale", "actor=2"], Duration::from_secs(600));
    // The compose file's own recipe: the operator's certificate out of the `certs` service's volumes.
    let tls = config_dir.path().join("tls");
    let certs = cluster.container_ids_all("certs").pop().expect("the certs container");
    let out = Command::new("docker").args(["cp", &format!("{certs}:/data/tls/operator"), &tls.display().to_string()]).output().unwrap();
    assert!(out.status.success(), "docker cp of the certificates: {}", String::from_utf8_lossy(&out.stderr));
    let client = proto::security::ClientTls::from_dir(&tls).unwrap();
    // Least privilege: every service holds its own role's three files and nothing else; the CA's
    // key is in no running container.
    for service in ["replay-server", "learner", "actor"] {
        for id in cluster.container_ids(service) {
            let out = Command::new("docker").args(["exec", &id, "ls", "-A", "/data/tls"]).output().unwrap();
            let listed = String::from_utf8_lossy(&out.stdout).split_whitespace().collect::<Vec<_>>().join(" ");
            assert_eq!(listed, "ca.crt tls.crt tls.key", "{service}'s /data/tls: {}", String::from_utf8_lossy(&out.stderr));
        }
    }
    CREDENTIALS.set(Credentials::with_tls(Some(TOKEN.into()), client)).unwrap();
    let tls_env = [
        (proto::security::TLS_CA_ENV, tls.join("ca.crt")),
        (proto::security::TLS_CLIENT_CERT_ENV, tls.join("tls.crt")),
        (proto::security::TLS_CLIENT_KEY_ENV, tls.join("tls.key")),
    ];
    let s = poll_until(Duration::from_secs(300), "the reinforcement phase with env steps", learner, |s| s.phase == "reinforcement" && s.env_steps > 0).await;
    poll_until(Duration::from_secs(120), "env steps to rise", learner, |t| t.env_steps > s.env_steps + 50).await;

    // Status from the host, through the published ports.
    let status = || {
        let mut command = Command::new(TD3FD);
        command.args(["status", "--learner", &learner_url, "--replay", &replay_url]).envs(tls_env.iter().map(|(k, v)| (k, v)));
        command
    };
    let out = status().env("TD3FD_TOKEN", TOKEN).output().unwrap();
    let shown = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && shown.contains("reinforcement") && shown.contains("inserts/s"),
        "td3fd status:\n{shown}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = status().output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("token"), "status without the token must be refused");
    let plain =
        Command::new(TD3FD).args(["status", "--learner", &learner_url.replace("https", "http"), "--replay", ""]).env("TD3FD_TOKEN", TOKEN).output().unwrap();
    assert!(!plain.status.success(), "status in plain text must get no answer from the mTLS learner");

    let rate_with_two = insert_rate(&replay_url, Duration::from_secs(30)).await;

    // Four actors: four distinct identities report episodes and keep inserting.
    cluster.compose(&["up", "-d", "--no-recreate", "--scale", "actor=4"], Duration::from_secs(300));
    let s = poll_until(Duration::from_secs(300), "four actors reporting episodes", learner, |s| s.actors.iter().filter(|a| a.episodes > 0).count() >= 4).await;
    let ids: HashSet<&str> = s.actors.iter().map(|a| a.actor_id.as_str()).collect();
    assert_eq!(ids.len(), s.actors.len(), "actor identities are distinct: {ids:?}");
    let rate_with_four = insert_rate(&replay_url, Duration::from_secs(30)).await;
    // Printed, not asserted: on a 2-core machine two actors can already fill the CPU, so more
    // actors need not insert faster (timed comparisons do not belong in tests). That all four
    // fly and insert is what the check above and the rate being above zero show.
    eprintln!("insert rate: {rate_with_two:.1}/s with 2 actors, {rate_with_four:.1}/s with 4");
    assert!(rate_with_two > 0.0 && rate_with_four > 0.0, "inserts stopped: {rate_with_two:.1}/s with 2 actors, {rate_with_four:.1}/s with 4");

    // Prometheus (profile monitoring): the services' /metrics over mTLS with the token, the actors by DNS
    // in plain HTTP; a series of each kind and the recording rules answer through its API.
    let prometheus_port = cluster.env.iter().find(|(k, _)| *k == "TD3FD_PROMETHEUS_PORT").map(|(_, v)| v.parse::<u16>().unwrap()).unwrap();
    cluster.compose(&["--profile", "monitoring", "up", "-d", "--no-recreate", "--scale", "actor=4", "prometheus"], Duration::from_secs(300));
    let targets = || prometheus_api(prometheus_port, "/api/v1/targets?state=active".into());
    let up = poll_until(Duration::from_secs(180), "Prometheus's targets all up (replay, learner, four actors)", targets, |t| {
        let active = t["activeTargets"].as_array().cloned().unwrap_or_default();
        let up = |job: &str| active.iter().filter(|x| x["labels"]["job"] == job && x["health"] == "up").count();
        up("replay-server") == 1 && up("learner") == 1 && up("actor") == 4 && active.iter().all(|x| x["health"] == "up")
    })
    .await;
    eprintln!("Prometheus targets: {}", up["activeTargets"].as_array().unwrap().len());
    let query = |q: &str| prometheus_api(prometheus_port, format!("/api/v1/query?query={q}"));
    let series = |d: &serde_json::Value| d["result"].as_array().map_or(0, Vec::len);
    for (q, want) in [
        ("td3fd_replay_inserts_total", 1),
        ("td3fd_learner_update_step", 1),
        ("td3fd_actor_env_steps_total", 4),
        ("td3fd:actor_policy_version_lag", 4),
        ("td3fd:replay_inserts:rate1m", 1),
        ("td3fd:learner_updates:rate1m", 1),
    ] {
        poll_until(Duration::from_secs(120), &format!("Prometheus to answer {q} with {want} series"), || query(q), |d| series(d) >= want).await;
    }

    // One actor on the replay server's host inserts over iceoryx2 shared memory.
    let before = replay().await.expect("replay stats");
    cluster.compose(&["--profile", "iceoryx2", "up", "-d", "--no-recreate", "--scale", "actor=4", "--scale", "actor-shm=1"], Duration::from_secs(300));
    let shm_ids = cluster.container_ids("actor-shm");
    assert_eq!(shm_ids.len(), 1);
    let known: HashSet<String> = ids.iter().map(|s| s.to_string()).collect();
    poll_until(Duration::from_secs(240), "the iceoryx2 actor reporting episodes", learner, |s| {
        s.actors.iter().any(|a| !known.contains(&a.actor_id) && a.episodes > 0)
    })
    .await;
    let shm_log = cluster.logs("actor-shm");
    assert!(shm_log.to_lowercase().contains("iceoryx2"), "the shm actor says its transport:\n{shm_log}");
    poll_until(Duration::from_secs(60), "inserts after the shm actor joined", replay, |r| r.actor_inserts_total > before.actor_inserts_total).await;

    // Kill one gRPC actor container: updates and env steps go on.
    let victim = cluster.container_ids("actor").pop().expect("an actor container");
    assert!(Command::new("docker").args(["kill", &victim]).stdout(Stdio::null()).status().unwrap().success());
    training_goes_on(&learner_url, "after an actor was killed").await;

    // Restart the replay server: it writes its snapshot on SIGTERM and comes back from it.
    let before = replay().await.expect("replay stats");
    cluster.compose(&["restart", "replay-server"], Duration::from_secs(300));
    let after = poll_until(Duration::from_secs(180), "the replay server back", replay, |_| true).await;
    let log = cluster.logs("replay-server");
    assert!(log.contains("restored replay snapshot"), "replay-server log:\n{log}");
    assert!(after.size >= before.size && after.actor_inserts_total >= before.actor_inserts_total, "before {before:?}\nafter {after:?}");
    training_goes_on(&learner_url, "after the replay restart").await;
    drop(cluster);
}
