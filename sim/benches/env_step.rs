//! Environment steps per second on one core, depth rendering included (world1).
//!
//! `cargo bench -p sim --bench env_step` — prints one JSON line.

use std::sync::Arc;
use std::time::Instant;

use sim::{Env, EnvConfig, World, WorldKind};

fn main() {
    let world = Arc::new(World::generate(WorldKind::World1, 0));
    let mut env = Env::new(world, EnvConfig::default());
    let steps: u64 = std::env::var("BENCH_STEPS").ok().and_then(|s| s.parse().ok()).unwrap_or(30_000);
    // A fixed, smooth action sequence: wander at mixed speeds, climbing and turning.
    let action = |k: u64| {
        let t = k as f32 * 0.05;
        [0.6 + 0.4 * (t * 0.7).sin(), 0.3 * (t * 0.3).sin(), 0.5 * (t * 1.3).sin()]
    };
    let mut episodes = 1;
    env.reset(0);
    let start = Instant::now();
    for k in 0..steps {
        let r = env.step(&action(k));
        if r.terminated || r.truncated {
            env.reset(episodes);
            episodes += 1;
        }
    }
    let seconds = start.elapsed().as_secs_f64();
    println!(
        "{{\"bench\":\"env_step\",\"world\":\"world1\",\"steps\":{steps},\"episodes\":{episodes},\"seconds\":{seconds:.3},\"steps_per_second\":{:.0}}}",
        steps as f64 / seconds
    );
}
