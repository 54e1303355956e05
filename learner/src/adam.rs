//! Adam with its state in the open, so that checkpoints hold it and a resumed learner continues
//! with the same moments.
//!
//! tch's `nn::Optimizer` wraps libtorch's C++ optimiser, whose state cannot be read or written
//! from Rust. This is the same algorithm as `torch.optim.Adam` with its defaults (β₁ 0.9,
//! β₂ 0.999, ε 1e-8, no weight decay, bias-corrected):
//!
//! ```text
//! m ← β₁ m + (1 − β₁) g        v ← β₂ v + (1 − β₂) g²
//! θ ← θ − lr / (1 − β₁ᵗ) · m / (√v / √(1 − β₂ᵗ) + ε)
//! ```

use tch::{Kind, Tensor, nn};

/// First-moment decay β₁.
pub const BETA1: f64 = 0.9;
/// Second-moment decay β₂.
pub const BETA2: f64 = 0.999;
/// ε added to the denominator.
pub const EPS: f64 = 1e-8;

/// One Adam optimiser over the trainable variables of one var store.
pub struct Adam {
    learning_rate: f64,
    step: u64,
    /// (name, parameter, m, v), sorted by name.
    slots: Vec<Slot>,
}

struct Slot {
    name: String,
    param: Tensor,
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
}

impl std::fmt::Debug for Adam {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Adam").field("learning_rate", &self.learning_rate).field("step", &self.step).field("parameters", &self.slots.len()).finish()
    }
}

impl Adam {
    /// An optimiser for every variable of `vs`, with zero moments.
    pub fn new(vs: &nn::VarStore, learning_rate: f64) -> Adam {
        let mut variables: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        variables.sort_by(|a, b| a.0.cmp(&b.0));
        let slots = variables
            .into_iter()
            .map(|(name, param)| Slot { exp_avg: param.zeros_like(), exp_avg_sq: param.zeros_like(), name, param })
            .collect();
        Adam { learning_rate, step: 0, slots }
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// Clears every parameter's gradient.
    pub fn zero_grad(&mut self) {
        for slot in &mut self.slots {
            slot.param.zero_grad();
        }
    }

    /// Zeroes the gradients, back-propagates `loss` and takes one step.
    pub fn backward_step(&mut self, loss: &Tensor) {
        self.zero_grad();
        loss.backward();
        self.step();
    }

    /// One Adam step with the gradients the parameters hold (parameters without one are left).
    pub fn step(&mut self) {
        self.step += 1;
        let t = self.step as f64;
        let step_size = self.learning_rate / (1.0 - BETA1.powf(t));
        let bias_correction2_sqrt = (1.0 - BETA2.powf(t)).sqrt();
        tch::no_grad(|| {
            for slot in &mut self.slots {
                let grad = slot.param.grad();
                if !grad.defined() {
                    continue;
                }
                let _ = slot.exp_avg.lerp_(&grad, 1.0 - BETA1);
                let _ = slot.exp_avg_sq.lerp_(&grad.square(), 1.0 - BETA2);
                let mut denom = slot.exp_avg_sq.sqrt();
                let _ = denom.g_div_scalar_(bias_correction2_sqrt).g_add_scalar_(EPS);
                let _ = slot.param.addcdiv_(&(&slot.exp_avg * -step_size), &denom);
            }
        });
    }

    /// The state as named tensors: `<prefix>.<parameter>.exp_avg`, `….exp_avg_sq`, and
    /// `<prefix>.step` (a 1-element i64 tensor).
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = vec![(format!("{prefix}.step"), Tensor::from_slice(&[self.step as i64]))];
        for slot in &self.slots {
            out.push((format!("{prefix}.{}.exp_avg", slot.name), slot.exp_avg.shallow_clone()));
            out.push((format!("{prefix}.{}.exp_avg_sq", slot.name), slot.exp_avg_sq.shallow_clone()));
        }
        out
    }

    /// Restores the state written by [`Adam::state`]; `get` looks a tensor up by name.
    pub fn load_state(&mut self, prefix: &str, get: &dyn Fn(&str) -> anyhow::Result<Tensor>) -> anyhow::Result<()> {
        let step = get(&format!("{prefix}.step"))?;
        self.step = u64::try_from(step.to_kind(Kind::Int64).int64_value(&[0])).map_err(|_| anyhow::anyhow!("{prefix}.step is negative"))?;
        tch::no_grad(|| {
            for slot in &mut self.slots {
                for (suffix, target) in [("exp_avg", &mut slot.exp_avg), ("exp_avg_sq", &mut slot.exp_avg_sq)] {
                    let name = format!("{prefix}.{}.{suffix}", slot.name);
                    let value = get(&name)?;
                    anyhow::ensure!(value.size() == target.size(), "{name} has shape {:?}, expected {:?}", value.size(), target.size());
                    target.copy_(&value.to_device(target.device()));
                }
            }
            Ok(())
        })
    }
}

#[cfg(test)]
mod tests {
    use tch::{Device, nn::OptimizerConfig};

    use super::*;

    /// The same steps as libtorch's own Adam, to float precision.
    #[test]
    fn matches_libtorch_adam() {
        tch::manual_seed(3);
        let make = || {
            let vs = nn::VarStore::new(Device::Cpu);
            let lin = nn::linear(vs.root() / "fc", 4, 2, Default::default());
            (vs, lin)
        };
        let (vs_a, lin_a) = make();
        let (mut vs_b, lin_b) = make();
        vs_b.copy(&vs_a).unwrap();
        let mut ours = Adam::new(&vs_a, 1e-2);
        let mut theirs = nn::Adam::default().build(&vs_b, 1e-2).unwrap();
        let x = Tensor::randn([8, 4], (Kind::Float, Device::Cpu));
        for _ in 0..20 {
            use tch::nn::Module;
            ours.backward_step(&lin_a.forward(&x).square().mean(Kind::Float));
            theirs.backward_step(&lin_b.forward(&x).square().mean(Kind::Float));
        }
        for (name, a) in vs_a.variables() {
            let b = &vs_b.variables()[&name];
            let diff = (&a - b).abs().max().double_value(&[]);
            assert!(diff < 1e-6, "{name} differs by {diff}");
        }
    }
}
