//! `learner::memory::keep_freed_memory` makes libtorch's freed blocks come back without page
//! faults. Its own test binary: the setting is process-wide, and is made while no other thread
//! allocates.

use learner::agent::{Agent, Batch, UpdateConfig};
use tch::Device;

/// Minor page faults of this process so far (`/proc/self/stat`, field 10).
fn minor_faults() -> u64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap();
    // Fields after the command name, which is in parentheses and may hold spaces.
    let rest = &stat[stat.rfind(')').unwrap() + 2..];
    rest.split(' ').nth(7).unwrap().parse().unwrap()
}

/// A batch of 128 as the learner receives it: fresh vectors decoded from the wire.
fn sample(round: u8) -> sim::SampleBatch {
    let n = 128;
    let frames = |offset: u8| (0..n * sim::DEPTH_FRAME_BYTES).map(|i| (i as u8).wrapping_mul(31).wrapping_add(offset)).collect::<Vec<u8>>();
    sim::SampleBatch {
        depth: frames(round),
        next_depth: frames(round.wrapping_add(1)),
        state: vec![0.1; n * sim::STATE_DIM],
        next_state: vec![0.2; n * sim::STATE_DIM],
        action: vec![0.3; n * sim::ACTION_DIM],
        reward: vec![-0.05; n],
        terminated: vec![false; n],
        truncated: vec![false; n],
        is_demo: vec![true; n],
        return_bound: Vec::new(),
    }
}

/// Page faults per TD3fD update at batch 128 (the batch's conversion to tensors, one critic
/// step and one actor step), as the learner's training loop runs them.
fn faults_per_update(agent: &mut Agent) -> f64 {
    let updates = 6;
    let samples: Vec<_> = (0..updates).map(|k| sample(k as u8)).collect();
    let before = minor_faults();
    for s in &samples {
        let batch = Batch::from_sample(s, Device::Cpu);
        agent.critic_step(&batch);
        agent.actor_step(&batch, 0.5);
    }
    (minor_faults() - before) as f64 / updates as f64
}

#[test]
fn freed_tensor_memory_is_reused_without_page_faults() {
    // Two intra-op threads, as the learner runs: much of the churn is in the second thread's
    // allocator arena, whose freed blocks glibc's defaults hand back to the kernel.
    tch::set_num_threads(2);
    tch::manual_seed(0);
    let mut agent = Agent::new(UpdateConfig::default(), Device::Cpu).unwrap();
    let _ = faults_per_update(&mut agent);
    let with_defaults = faults_per_update(&mut agent);
    assert!(learner::memory::keep_freed_memory(), "glibc refused a setting");
    let _ = faults_per_update(&mut agent);
    let kept = faults_per_update(&mut agent);
    eprintln!("page faults per update: {with_defaults} with glibc's defaults, {kept} with freed memory kept");
    assert!(with_defaults > 1000.0, "{with_defaults} faults per update with glibc's defaults");
    assert!(kept < with_defaults / 10.0, "{kept} faults per update with freed memory kept (defaults: {with_defaults})");
}
