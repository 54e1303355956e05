use std::sync::Arc;
use sim::*;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let kind: WorldKind = args[1].parse().unwrap();
    let n: u64 = args[2].parse().unwrap();
    let world = Arc::new(World::generate(kind, 0));
    let mut env = Env::new(world, EnvConfig::default());
    let mut expert = Expert::default();
    for seed in 1000..1000 + n {
        let rec = sim::policy::run_episode(&mut env, &mut expert, seed, |_, _, _| {});
        let last = rec.trajectory.last().unwrap();
        println!("seed {seed} {:?} steps {} end ({:.1},{:.1},{:.1}) goal ({:.1},{:.1})", rec.outcome, rec.steps, last.x, last.y, last.z, env.goal().x, env.goal().y);
        if rec.outcome != EpisodeOutcome::Success && args.len() > 3 {
            for (i, p) in rec.trajectory.iter().enumerate().step_by(10) { println!("   {i}: ({:.1},{:.1},{:.1})", p.x, p.y, p.z); }
        }
    }
}
