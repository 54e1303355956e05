//! `td3fd-health`: a `grpc.health.v1` probe for container health checks (Docker, Kubernetes
//! exec probes) that needs nothing but itself in the image.
//!
//! ```text
//! td3fd-health [URL] [--service NAME] [--timeout-s SECONDS]
//! ```
//!
//! Exit status 0 when the server answers SERVING for `NAME` (default: the server as a whole),
//! 1 when it answers anything else or cannot be reached in time, 2 on a usage error. The health
//! service needs no token, as probes carry none. An `https://` URL is checked with the TLS
//! settings of the environment (`TD3FD_TLS_CA`, and under mTLS `TD3FD_TLS_CLIENT_CERT`/`_KEY`:
//! `proto::security`); with those set, an `http://` URL is probed over TLS too.

use std::process::ExitCode;
use std::time::Duration;

use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

const USAGE: &str = "usage: td3fd-health [URL] [--service NAME] [--timeout-s SECONDS]  (URL default http://127.0.0.1:50051)";

struct Probe {
    url: String,
    service: String,
    timeout: Duration,
}

fn parse(mut args: impl Iterator<Item = String>) -> Result<Probe, String> {
    let mut probe = Probe { url: "http://127.0.0.1:50051".into(), service: String::new(), timeout: Duration::from_secs(3) };
    let mut url_seen = false;
    while let Some(arg) = args.next() {
        match arg.as_str() {
            "--service" => probe.service = args.next().ok_or("--service needs a name")?,
            "--timeout-s" => {
                let value = args.next().ok_or("--timeout-s needs a number of seconds")?;
                let seconds: f64 = value.parse().map_err(|_| format!("--timeout-s: {value:?} is not a number"))?;
                if !(seconds > 0.0 && seconds.is_finite()) {
                    return Err(format!("--timeout-s must be positive, got {value}"));
                }
                probe.timeout = Duration::from_secs_f64(seconds);
            }
            "-h" | "--help" => return Err(String::new()),
            flag if flag.starts_with('-') => return Err(format!("unknown option {flag}")),
            url if !url_seen => {
                probe.url = url.to_owned();
                url_seen = true;
            }
            extra => return Err(format!("unexpected argument {extra}")),
        }
    }
    Ok(probe)
}

async fn check(probe: &Probe) -> Result<ServingStatus, String> {
    let credentials = proto::security::Credentials::from_env().map_err(|e| format!("{e:#}"))?;
    // With TLS configured an `http://` URL is probed over TLS: the probe carries no token, so
    // nothing is at stake, and one image health check then fits both kinds of deployment.
    let url = match probe.url.strip_prefix("http://") {
        Some(rest) if credentials.scheme() == "https" => format!("https://{rest}"),
        _ => probe.url.clone(),
    };
    let channel = credentials.endpoint(&url).map_err(|e| format!("{e:#}"))?.connect().await.map_err(|e| format!("cannot connect to {url}: {e:?}"))?;
    let response = HealthClient::new(channel)
        .check(HealthCheckRequest { service: probe.service.clone() })
        .await
        .map_err(|status| format!("health check failed: {}", status.message()))?;
    Ok(response.into_inner().status())
}

fn main() -> ExitCode {
    let probe = match parse(std::env::args().skip(1)) {
        Ok(probe) => probe,
        Err(message) => {
            if !message.is_empty() {
                eprintln!("td3fd-health: {message}");
            }
            eprintln!("{USAGE}");
            return ExitCode::from(2);
        }
    };
    let runtime = match tokio::runtime::Builder::new_current_thread().enable_all().build() {
        Ok(runtime) => runtime,
        Err(e) => {
            eprintln!("td3fd-health: {e}");
            return ExitCode::FAILURE;
        }
    };
    let answer = runtime.block_on(async { tokio::time::timeout(probe.timeout, check(&probe)).await });
    let name = if probe.service.is_empty() { "server" } else { probe.service.as_str() };
    match answer {
        Ok(Ok(ServingStatus::Serving)) => {
            println!("{} {name}: SERVING", probe.url);
            ExitCode::SUCCESS
        }
        Ok(Ok(status)) => {
            println!("{} {name}: {}", probe.url, status.as_str_name());
            ExitCode::FAILURE
        }
        Ok(Err(message)) => {
            eprintln!("td3fd-health: {message}");
            ExitCode::FAILURE
        }
        Err(_) => {
            eprintln!("td3fd-health: no answer from {} within {:?}", probe.url, probe.timeout);
            ExitCode::FAILURE
        }
    }
}
