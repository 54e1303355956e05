//! Policy weights (safetensors) as an actor loads a broadcast or `--policy FILE`: any bytes must
//! be refused naming what is wrong, or give a policy whose actions are finite and in range.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    tch::set_num_threads(1);
    let Ok(policy) = policy::LoadedPolicy::from_bytes(data, tch::Device::Cpu) else { return };
    let observation = sim::Observation { depth: vec![128; sim::DEPTH_FRAME_BYTES], state: [0.1; sim::STATE_DIM] };
    if let Some(actions) = policy.act_batch(&[&observation]) {
        for a in actions {
            assert!(a.iter().all(|v| v.is_finite() && (-1.0..=1.0).contains(v)), "action {a:?} from loaded weights");
        }
    }
});
