//! `td3fd eval --suite`: a policy on the held-out suite ([`sim::suite`]), beside the expert and
//! the two scripted baselines, as a table (stdout, markdown) and a JSON report.

use std::path::Path;
use std::sync::Arc;

use anyhow::{Context, Result};
use sim::suite::{SuiteReport, SuiteSpec, run_suite};
use sim::{ClimbThenStraight, EnvConfig, Expert, Policy, StraightLine};
use tracing::info;

/// What flies the suite: a policy made afresh for each worker thread.
pub(crate) type PolicyFactory = Arc<dyn Fn() -> Box<dyn Policy> + Send + Sync>;

/// The expert and the two scripted baselines, as the suite table shows them beside a policy.
pub(crate) fn baselines() -> Vec<PolicyFactory> {
    vec![
        Arc::new(|| Box::new(Expert::default()) as Box<dyn Policy>),
        Arc::new(|| Box::new(StraightLine) as Box<dyn Policy>),
        Arc::new(|| Box::new(ClimbThenStraight::default()) as Box<dyn Policy>),
    ]
}

/// A learned policy file as a factory (each worker loads its own copy; libtorch uses one
/// intra-op thread per worker, the workers are the parallelism); with `rl_actor_only`, the RL
/// actor of a mixed policy alone.
pub(crate) fn learned(path: &Path, label: &str, rl_actor_only: bool) -> Result<PolicyFactory> {
    // Fail here, with the file's name, rather than in a worker.
    let loaded = policy::LoadedPolicy::from_file(path, tch::Device::Cpu)?;
    anyhow::ensure!(!rl_actor_only || loaded.is_mixed(), "--rl-actor-only: {} is not a mixed policy (it has no imitation actor)", path.display());
    let (path, label) = (path.to_path_buf(), label.to_string());
    Ok(Arc::new(move || {
        let loaded = policy::LoadedPolicy::from_file(&path, tch::Device::Cpu).expect("the policy file loaded a moment ago");
        let loaded = if rl_actor_only { loaded.rl_actor_only() } else { loaded };
        Box::new(learner::NetworkPolicy::new(loaded, label.clone())) as Box<dyn Policy>
    }))
}

/// Flies every policy on `spec` with `threads` workers, one after another, with a progress bar.
pub(crate) fn fly(spec: &SuiteSpec, policies: &[PolicyFactory], threads: usize) -> Vec<SuiteReport> {
    tch::set_num_threads(1);
    let layouts = (spec.kinds.len() * spec.layout_seeds.len()) as u64;
    policies
        .iter()
        .map(|make| {
            let name = make().name().to_string();
            let bar = crate::progress(layouts, "suite");
            bar.set_prefix(format!("({name}; layouts × {} episodes)", spec.episodes_per_layout));
            let report = run_suite(spec, EnvConfig::default(), threads, make.as_ref(), &|| bar.inc(1));
            bar.finish_and_clear();
            info!(policy = %report.policy, success = report.overall.success.rate, "suite flown");
            report
        })
        .collect()
}

/// The suite table: one row per report.
pub(crate) fn markdown(reports: &[SuiteReport]) -> String {
    let Some(first) = reports.first() else { return String::new() };
    let spec = &first.spec;
    let mut out = format!(
        "Held-out suite: {} layouts per kind (seeds {}…{}, never trained on) × {} episodes, noiseless; success with its 95 % Wilson interval.\n\n{}\n",
        spec.layout_seeds.len(),
        spec.layout_seeds.first().unwrap_or(&0),
        spec.layout_seeds.last().unwrap_or(&0),
        spec.episodes_per_layout,
        SuiteReport::markdown_header(&spec.kinds)
    );
    for r in reports {
        out.push_str(&r.markdown_row());
        out.push('\n');
    }
    out
}

/// Writes `reports` as JSON (every episode included) to `path`.
pub(crate) fn write_json(reports: &[SuiteReport], path: &Path) -> Result<()> {
    let mut json = serde_json::json!({ "reports": reports });
    json["command"] = serde_json::Value::String(crate::run_record::invocation().join(" "));
    crate::write(path, serde_json::to_string_pretty(&json).context("suite report as JSON")?.as_bytes())
}
