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

use tch::{Tensor, nn};

use crate::flat::FlatParameters;

/// First-moment decay β₁.
pub const BETA1: f64 = 0.9;
/// Second-moment decay β₂.
pub const BETA2: f64 = 0.999;
/// ε added to the denominator.
pub const EPS: f64 = 1e-8;

/// One Adam optimiser over every variable of one var store, packed into one buffer
/// ([`FlatParameters`]): a step is eight element-wise operations on the whole store.
pub struct Adam {
    learning_rate: f64,
    step: u64,
    parameters: FlatParameters,
    /// m and v, laid out like the parameter buffer.
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
}

impl std::fmt::Debug for Adam {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Adam").field("learning_rate", &self.learning_rate).field("step", &self.step).field("parameters", &self.parameters).finish()
    }
}

impl Adam {
    /// An optimiser for every variable of `vs`, with zero moments. Packs the store's variables
    /// into one buffer ([`FlatParameters::pack`]).
    pub fn for_store(vs: &nn::VarStore, learning_rate: f64) -> Adam {
        Adam::new(FlatParameters::pack(vs), learning_rate)
    }

    /// An optimiser for `parameters`, with zero moments.
    pub fn new(parameters: FlatParameters, learning_rate: f64) -> Adam {
        let exp_avg = parameters.buffer().zeros_like();
        let exp_avg_sq = parameters.buffer().zeros_like();
        Adam { learning_rate, step: 0, parameters, exp_avg, exp_avg_sq }
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// The parameters this optimiser moves.
    pub fn parameters(&self) -> &FlatParameters {
        &self.parameters
    }

    /// Back-propagates `loss` to the parameters and takes one step. Every loss of this crate
    /// reaches every parameter of its store; one that did not would get a zero gradient (and
    /// still move by its momentum), where `torch.optim.Adam` would leave it.
    ///
    /// Returns false, and changes nothing, when the loss or any gradient entry is not finite: one
    /// such step would write NaN into every parameter and the moments for good.
    #[must_use = "a skipped step must be counted"]
    pub fn backward_step(&mut self, loss: &Tensor) -> bool {
        if !loss.double_value(&[]).is_finite() {
            return false;
        }
        self.step_if_finite(&self.parameters.gradient(loss))
    }

    /// One step with `gradient` (laid out like the parameter buffer) if every entry is finite;
    /// returns whether it was taken.
    #[must_use = "a skipped step must be counted"]
    pub fn step_if_finite(&mut self, gradient: &Tensor) -> bool {
        if !tch::no_grad(|| gradient.isfinite().all().int64_value(&[]) != 0) {
            return false;
        }
        self.step(gradient);
        true
    }

    /// One Adam step with `gradient`, laid out like the parameter buffer.
    pub fn step(&mut self, gradient: &Tensor) {
        self.step += 1;
        let t = self.step as f64;
        let step_size = self.learning_rate / (1.0 - BETA1.powf(t));
        let bias_correction2_sqrt = (1.0 - BETA2.powf(t)).sqrt();
        tch::no_grad(|| {
            let _ = self.exp_avg.lerp_(gradient, 1.0 - BETA1);
            let _ = self.exp_avg_sq.lerp_(&gradient.square(), 1.0 - BETA2);
            let mut denom = self.exp_avg_sq.sqrt();
            let _ = denom.g_div_scalar_(bias_correction2_sqrt).g_add_scalar_(EPS);
            let _ = self.parameters.buffer().shallow_clone().addcdiv_(&(&self.exp_avg * -step_size), &denom);
        });
    }

    /// The state as named tensors: `<prefix>.<parameter>.exp_avg`, `….exp_avg_sq`, and
    /// `<prefix>.step` (a 1-element i64 tensor).
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = vec![(format!("{prefix}.step"), Tensor::from_slice(&[self.step as i64]))];
        for ((name, m), (_, v)) in self.parameters.split(&self.exp_avg).zip(self.parameters.split(&self.exp_avg_sq)) {
            out.push((format!("{prefix}.{name}.exp_avg"), m));
            out.push((format!("{prefix}.{name}.exp_avg_sq"), v));
        }
        out
    }

    /// Restores the state written by [`Adam::state`]; `get` looks a tensor up by name.
    pub fn load_state(&mut self, prefix: &str, get: &dyn Fn(&str) -> anyhow::Result<Tensor>) -> anyhow::Result<()> {
        let step = crate::checkpoint::counter(&get(&format!("{prefix}.step"))?, &format!("{prefix}.step"))?;
        // Everything is read and checked before anything is written: a bad checkpoint leaves
        // the optimiser as it was.
        let mut values = Vec::new();
        for (suffix, moments) in [("exp_avg", &self.exp_avg), ("exp_avg_sq", &self.exp_avg_sq)] {
            for (name, target) in self.parameters.split(moments) {
                let full = format!("{prefix}.{name}.{suffix}");
                let value = get(&full)?;
                anyhow::ensure!(value.size() == target.size(), "{full} has shape {:?}, expected {:?}", value.size(), target.size());
                crate::checkpoint::ensure_finite(&value, &full)?;
                values.push((target, value));
            }
        }
        tch::no_grad(|| {
            for (mut target, value) in values {
                target.copy_(&value.to_device(target.device()));
            }
        });
        self.step = step;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use tch::{Device, Kind, nn::OptimizerConfig};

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
        let mut ours = Adam::for_store(&vs_a, 1e-2);
        let mut theirs = nn::Adam::default().build(&vs_b, 1e-2).unwrap();
        let x = Tensor::randn([8, 4], (Kind::Float, Device::Cpu));
        for _ in 0..20 {
            use tch::nn::Module;
            assert!(ours.backward_step(&lin_a.forward(&x).square().mean(Kind::Float)));
            theirs.backward_step(&lin_b.forward(&x).square().mean(Kind::Float));
        }
        for (name, a) in vs_a.variables() {
            let b = &vs_b.variables()[&name];
            let diff = (&a - b).abs().max().double_value(&[]);
            assert!(diff < 1e-6, "{name} differs by {diff}");
        }
    }
}
