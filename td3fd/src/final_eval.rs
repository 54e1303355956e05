//! The evaluation at the end of `td3fd train`: the final and the best policy, noiseless, in the
//! training world, with their tables and trajectory plots in the run directory.

use std::path::Path;
use std::sync::Arc;

use anyhow::Result;
use learner::config::{Algorithm, TrainConfig};
use sim::World;

/// The final evaluation of a finished run: its final policy, its RL actor alone when the policy
/// is mixed (`ibrl`), and (when the run kept one) its best, `episodes` noiseless episodes each
/// from `td3fd eval`'s seeds.
pub(crate) fn evaluate(world: &Arc<World>, run_dir: &Path, episodes: usize, config: &TrainConfig) -> Result<()> {
    let algorithm = config.algorithm;
    let mut rows = Vec::new();
    let best = learner::evaluation::read_log(run_dir)?;
    let best = learner::evaluation::best_of(&best);
    let final_policy = run_dir.join("policy.safetensors");
    let mut policies = vec![(final_policy.clone(), format!("{} (final)", algorithm.name()), "", false)];
    if policy::LoadedPolicy::from_file(&final_policy, tch::Device::Cpu)?.is_mixed() {
        policies.push((final_policy, format!("{} (final, RL actor alone)", algorithm.name()), "-rl-actor", true));
    }
    // The best is worth its own row unless it is the final policy itself.
    let final_point = if algorithm == Algorithm::Bc { 0 } else { config.total_timesteps };
    if let Some(b) = best.filter(|b| b.env_steps != final_point) {
        let label = format!("{} (best: {:.0} % at {} env steps)", algorithm.name(), 100.0 * b.success_rate, b.env_steps);
        policies.push((learner::evaluation::policies_dir(run_dir).join("best.safetensors"), label, "-best", false));
    }
    for (path, label, suffix, rl_actor_only) in policies {
        let report = crate::eval::evaluate_weights(world, &path, &label, rl_actor_only, episodes, crate::eval::EVAL_FIRST_SEED)?;
        rows.push(report.markdown_row());
        std::fs::write(run_dir.join(format!("eval{suffix}.json")), serde_json::to_string_pretty(&report)?)?;
        let title = format!("{label} in {}: {:.0} % success over {} episodes", report.world, report.success_rate * 100.0, report.episodes);
        crate::plot::trajectories(world, &report.records, &title, &run_dir.join(format!("trajectories{suffix}.png")))?;
    }
    let table = format!("{}\n{}\n", sim::EvalReport::MARKDOWN_HEADER, rows.join("\n"));
    std::fs::write(run_dir.join("eval.md"), &table)?;
    println!("{table}");
    eprintln!("td3fd: finished; evaluation in {}", run_dir.join("eval.md").display());
    Ok(())
}
