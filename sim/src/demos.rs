//! Recording demonstrations: a policy (normally the [`crate::Expert`]) flown for one episode per
//! seed, every transition kept. The file they are saved in, and its reader, are
//! [`contracts::demos`] (re-exported here).

use std::collections::HashMap;

pub use contracts::demos::{DemoError, Demonstrations, FORMAT, FORMAT_VERSION};

use crate::env::{Env, EnvConfig};
use crate::episode::{EpisodeRecord, Policy, run_episode};
use crate::suite::Layouts;
use crate::transition::{EpisodeOutcome, Transition};

/// Flies `policy` (normally the [`crate::Expert`]) for one episode per seed and keeps every
/// transition; `on_episode` is called after each episode (progress display).
pub fn record(env: &mut Env, policy: &mut dyn Policy, seeds: &[u64], on_episode: impl FnMut(&EpisodeRecord)) -> Demonstrations {
    let mut demos = record_with(env, policy, seeds, |_, _| {}, on_episode);
    demos.metadata.insert("world".into(), env.world().name().to_string());
    demos
}

/// [`record`] across a pool of layouts: each episode flies the layout
/// `layouts` gives its seed (what the actors of a run on the same pool would fly), and the
/// metadata's `layouts` key lists them (`kind:seed`, one per episode).
pub fn record_layouts(
    layouts: &mut Layouts,
    config: EnvConfig,
    policy: &mut dyn Policy,
    seeds: &[u64],
    on_episode: impl FnMut(&EpisodeRecord),
) -> Demonstrations {
    let mut env = Env::new(layouts.world_for(seeds.first().copied().unwrap_or(0)), config);
    let mut flown = Vec::with_capacity(seeds.len());
    let demos = record_with(
        &mut env,
        policy,
        seeds,
        |env, seed| {
            let world = layouts.world_for(seed);
            flown.push(world.name().to_string());
            env.set_world(world);
        },
        on_episode,
    );
    let mut kinds: Vec<&str> = flown.iter().map(String::as_str).collect();
    kinds.sort_unstable();
    kinds.dedup();
    let mut demos = demos;
    // `world` names every kind flown, e.g. `forest+world1`.
    demos.metadata.insert("world".into(), kinds.join("+"));
    if let Layouts::Pool { pool, run_seed, .. } = layouts {
        let list: Vec<String> = seeds.iter().map(|&s| pool.layout_for_episode(*run_seed, s)).map(|(k, seed)| format!("{}:{seed}", k.name())).collect();
        demos.metadata.insert("layouts".into(), list.join(","));
    }
    demos
}

/// The episodes of [`record`], `before` called with each seed before its
/// episode; the caller adds the `world` metadata key.
fn record_with(
    env: &mut Env,
    policy: &mut dyn Policy,
    seeds: &[u64],
    mut before: impl FnMut(&mut Env, u64),
    mut on_episode: impl FnMut(&EpisodeRecord),
) -> Demonstrations {
    let mut transitions = Vec::new();
    let mut episode = Vec::new();
    let mut successes = 0;
    for (k, &seed) in seeds.iter().enumerate() {
        before(env, seed);
        let record = run_episode(env, policy, seed, |s, a, result| {
            transitions.push(Transition {
                observation: s.clone(),
                action: *a,
                reward: result.reward,
                next_observation: result.observation.clone(),
                terminated: result.terminated,
                truncated: result.truncated,
                is_demo: true,
            });
            episode.push(k as u32);
        });
        successes += usize::from(record.outcome == EpisodeOutcome::Success);
        on_episode(&record);
    }
    let seed_list = seeds.iter().map(u64::to_string).collect::<Vec<_>>().join(",");
    let metadata = HashMap::from([
        ("episodes".to_string(), seeds.len().to_string()),
        ("seeds".to_string(), seed_list),
        ("policy".to_string(), policy.name().to_string()),
        ("success_rate".to_string(), format!("{:.3}", successes as f64 / seeds.len().max(1) as f64)),
    ]);
    Demonstrations { transitions, episode, metadata }
}
