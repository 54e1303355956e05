//! A var store's parameters packed into one contiguous buffer.
//!
//! The networks have 14 parameter tensors each (21 k floats for a critic), most of them tiny.
//! Updating them one by one — Adam's eight element-wise operations, Polyak averaging, zeroing
//! gradients — costs more in per-operation overhead than in arithmetic: about 450 libtorch calls
//! per update. Packed, every parameter of a store is a view into one buffer, so Adam and Polyak
//! averaging are a handful of operations on that buffer, and gradients come back from autograd
//! as one flat tensor in the same layout (they are never accumulated into `.grad`).

use tch::{Kind, Tensor, nn};

/// The parameters of one var store, sorted by name, each a view into [`FlatParameters::buffer`].
pub struct FlatParameters {
    names: Vec<String>,
    parameters: Vec<Tensor>,
    buffer: Tensor,
}

impl std::fmt::Debug for FlatParameters {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FlatParameters").field("parameters", &self.names.len()).field("numel", &self.numel()).finish()
    }
}

impl FlatParameters {
    /// Packs every variable of `vs` (values kept) into one buffer on the store's device. The
    /// variables stay the store's own tensors — modules, `freeze`, `copy` and checkpoints see
    /// them as before — but their data now lives in the buffer.
    pub fn pack(vs: &nn::VarStore) -> FlatParameters {
        let mut variables: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        variables.sort_by(|a, b| a.0.cmp(&b.0));
        let buffer = tch::no_grad(|| Tensor::cat(&variables.iter().map(|(_, v)| v.detach().reshape([-1])).collect::<Vec<_>>(), 0).to_kind(Kind::Float));
        let mut offset = 0;
        let (mut names, mut parameters) = (Vec::new(), Vec::new());
        for (name, mut variable) in variables {
            let numel = variable.numel() as i64;
            variable.set_data(&buffer.narrow(0, offset, numel).view(variable.size().as_slice()));
            offset += numel;
            names.push(name);
            parameters.push(variable);
        }
        FlatParameters { names, parameters, buffer }
    }

    /// The same parameters for the variables of `vs`, a store with the same names (e.g. the same
    /// networks built again): each of its variables is made a view into this buffer, so both
    /// stores read what either writes (a replica for another thread, which never writes).
    pub fn share_into(&self, vs: &nn::VarStore) -> FlatParameters {
        let variables = vs.variables();
        assert_eq!(variables.len(), self.names.len(), "a store with the same variables");
        let parameters = tch::no_grad(|| {
            self.names
                .iter()
                .zip(&self.parameters)
                .map(|(name, shared)| {
                    let mut variable = variables.get(name).unwrap_or_else(|| panic!("{name} in both stores")).shallow_clone();
                    assert_eq!(variable.size(), shared.size(), "{name} has the same shape in both stores");
                    variable.set_data(shared);
                    variable
                })
                .collect()
        });
        FlatParameters { names: self.names.clone(), parameters, buffer: self.buffer.shallow_clone() }
    }

    /// The same parameters, buffer and views (handles to the same tensors).
    pub fn shallow_clone(&self) -> FlatParameters {
        FlatParameters {
            names: self.names.clone(),
            parameters: self.parameters.iter().map(Tensor::shallow_clone).collect(),
            buffer: self.buffer.shallow_clone(),
        }
    }

    /// The buffer every parameter is a view into; writing it (under `no_grad`) writes them.
    pub fn buffer(&self) -> &Tensor {
        &self.buffer
    }

    /// Floats in the buffer.
    pub fn numel(&self) -> i64 {
        self.buffer.size()[0]
    }

    /// Parameter names, in buffer order.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// `flat` (a tensor laid out like the buffer) as one view per parameter, with its name.
    pub fn split<'a>(&'a self, flat: &'a Tensor) -> impl Iterator<Item = (&'a str, Tensor)> + 'a {
        let mut offset = 0;
        self.names.iter().zip(&self.parameters).map(move |(name, p)| {
            let numel = p.numel() as i64;
            let view = flat.narrow(0, offset, numel).view(p.size().as_slice());
            offset += numel;
            (name.as_str(), view)
        })
    }

    /// ∂loss/∂parameters as one tensor laid out like the buffer (zeros for a parameter the loss
    /// does not reach). Nothing is accumulated into the parameters' `.grad`.
    pub fn gradient(&self, loss: &Tensor) -> Tensor {
        let grads = Tensor::run_backward(&[loss], &self.parameters, false, false);
        let flat: Vec<Tensor> =
            grads.iter().zip(&self.parameters).map(|(g, p)| if g.defined() { g.reshape([-1]) } else { p.zeros_like().reshape([-1]) }).collect();
        Tensor::cat(&flat, 0)
    }
}

#[cfg(test)]
mod tests {
    use tch::Device;
    use tch::nn::Module;

    use super::*;

    fn store() -> (nn::VarStore, nn::Linear, nn::Linear) {
        let vs = nn::VarStore::new(Device::Cpu);
        let a = nn::linear(vs.root() / "b_layer", 3, 2, Default::default());
        let b = nn::linear(vs.root() / "a_layer", 2, 1, Default::default());
        (vs, a, b)
    }

    #[test]
    fn packing_keeps_values_and_writes_through() {
        tch::manual_seed(0);
        let (vs, first, second) = store();
        let x = Tensor::randn([4, 3], (Kind::Float, Device::Cpu));
        let before = second.forward(&first.forward(&x));
        let flat = FlatParameters::pack(&vs);
        assert_eq!(flat.names(), ["a_layer.bias", "a_layer.weight", "b_layer.bias", "b_layer.weight"]);
        assert_eq!(flat.numel(), 1 + 2 + 2 + 6);
        assert!(second.forward(&first.forward(&x)).equal(&before), "same values after packing");
        // The modules' own tensors are views of the buffer.
        tch::no_grad(|| {
            let _ = flat.buffer().shallow_clone().fill_(0.5);
        });
        assert!(vs.variables()["b_layer.weight"].equal(&Tensor::full([2, 3], 0.5, (Kind::Float, Device::Cpu))));
        let views: Vec<_> = flat.split(flat.buffer()).map(|(n, v)| (n.to_string(), v.size())).collect();
        assert_eq!(views[3], ("b_layer.weight".to_string(), vec![2, 3]));
    }

    #[test]
    fn the_flat_gradient_is_autograds() {
        tch::manual_seed(1);
        let (vs, first, second) = store();
        let (vs_ref, first_ref, second_ref) = store();
        let mut vs_ref = vs_ref;
        vs_ref.copy(&vs).unwrap();
        let x = Tensor::randn([4, 3], (Kind::Float, Device::Cpu));
        let flat = FlatParameters::pack(&vs);
        let g = flat.gradient(&second.forward(&first.forward(&x)).square().sum(Kind::Float));
        second_ref.forward(&first_ref.forward(&x)).square().sum(Kind::Float).backward();
        for (name, view) in flat.split(&g) {
            assert!(view.allclose(&vs_ref.variables()[name].grad(), 1e-6, 1e-6, false), "{name}");
        }
        // Nothing went into .grad, and a loss that misses a layer gives it zeros.
        assert!(!vs.variables()["a_layer.weight"].grad().defined());
        let g = flat.gradient(&first.forward(&x).sum(Kind::Float));
        let parts: std::collections::HashMap<_, _> = flat.split(&g).map(|(n, v)| (n.to_string(), v)).collect();
        assert_eq!(parts["a_layer.weight"].abs().sum(Kind::Float).double_value(&[]), 0.0);
        assert!(parts["b_layer.weight"].abs().sum(Kind::Float).double_value(&[]) > 0.0);
    }
}
