//! The policy and value networks of the authors' published TD3fD code.
//!
//! Every network has its own depth encoder (Stable-Baselines3's TD3 default, no sharing):
//!
//! ```text
//! depth u8 1×80×100 ─/255─ conv 8@8×8 s4 ─ReLU─ conv 8@4×4 s2 ─ReLU─ conv 16@3×3 s1 ─ReLU─ FC 16 ─ReLU─┐
//! state 6 ──────────────────────────────────────────────────────────────────────────────────────────┤ concat (22)
//! actor:  features ─ FC 64 ─ReLU─ FC 64 ─ReLU─ FC 3 ─ tanh                → action in [-1, 1]^3
//! critic: features ⊕ action ─ FC 64 ─ReLU─ FC 64 ─ReLU─ FC 1             → Q(s, a)
//! ```
//!
//! A critic may put a LayerNorm between each hidden layer and its ReLU
//! ([`CriticNetwork::with_layer_norm`]; RLPD, Ball et al. 2023): it bounds how far Q can extrapolate to
//! actions the data never showed (`mlp.ln1.*`, `mlp.ln2.*`).
//!
//! Parameter names are stable: they are the safetensors names actors receive and checkpoints
//! hold, and they match a PyTorch module with the same attribute names
//! (`encoder.conv1.weight`, …, `mlp.fc1.weight`, `mlp.fc2.weight`, `mlp.head.weight`), under the
//! prefix the network was built at (`actor`, `critic1`, `critic2`, `actor_target`, …).

use contracts::{ACTION_DIM, DEPTH_HEIGHT, DEPTH_WIDTH, STATE_DIM};
use tch::nn::{self, Module};
use tch::{Kind, Tensor};

/// Width of the depth features after the CNN's fully connected layer.
pub const DEPTH_FEATURES: usize = 16;
/// Hidden layer widths of the actor and critic MLPs.
pub const HIDDEN: [usize; 2] = [64, 64];

/// Spatial size after the three convolutions: (80, 100) → (19, 24) → (8, 11) → (6, 9).
const fn conv_out(size: usize) -> usize {
    let after1 = (size - 8) / 4 + 1;
    let after2 = (after1 - 4) / 2 + 1;
    after2 - 3 + 1
}
const CONV_FLAT: usize = 16 * conv_out(DEPTH_HEIGHT) * conv_out(DEPTH_WIDTH);

/// The depth CNN plus state concatenation: (depth, state) → features of width
/// `DEPTH_FEATURES + STATE_DIM`.
#[derive(Debug)]
pub struct DepthEncoder {
    conv1: nn::Conv2D,
    conv2: nn::Conv2D,
    conv3: nn::Conv2D,
    fc: nn::Linear,
}

impl DepthEncoder {
    /// Width of the features this encoder produces.
    pub const OUT: usize = DEPTH_FEATURES + STATE_DIM;

    /// Builds the encoder's parameters under `p` (`p / "conv1"`, …, `p / "fc"`).
    pub fn new(p: &nn::Path<'_>) -> Self {
        let conv = |name: &str, c_in, c_out, k, stride| nn::conv2d(p / name, c_in, c_out, k, nn::ConvConfig { stride, ..Default::default() });
        DepthEncoder {
            conv1: conv("conv1", 1, 8, 8, 4),
            conv2: conv("conv2", 8, 8, 4, 2),
            conv3: conv("conv3", 8, 16, 3, 1),
            fc: nn::linear(p / "fc", CONV_FLAT as i64, DEPTH_FEATURES as i64, Default::default()),
        }
    }

    /// `depth`: `[B, 1, H, W]` u8 or float already in [0, 1], or the same frames in blocks
    /// (`[B, 16, H/4, W/4]`, [`frames_in_blocks`], u8 or float); `state`: `[B, STATE_DIM]` float.
    pub fn forward(&self, depth: &Tensor, state: &Tensor) -> Tensor {
        let conv1 = first_conv(&normalised(depth), &self.conv1.ws, self.conv1.bs.as_ref().expect("layers have biases"));
        let x = relu_in_place(conv1).apply(&self.conv2);
        let x = relu_in_place(x).apply(&self.conv3);
        // conv3's ReLU after the flatten: the same values, and its backward on the flat
        // (contiguous) gradient rather than on channels-last maps.
        let x = relu_in_place(relu_in_place(x.flatten(1, -1)).apply(&self.fc));
        Tensor::cat(&[x, state.shallow_clone()], 1)
    }

    /// What [`DepthEncoder::forward`] of each encoder gives on the same input, in one pass:
    /// their first convolutions as one convolution with all their filters, the next two as
    /// grouped convolutions (group i = encoder i), the fully connected layers as one batched
    /// matrix product. The same arithmetic as separate passes, in fewer and wider libtorch calls,
    /// which oneDNN runs faster; gradients reach each encoder's own parameters.
    pub fn forward_together(encoders: &[&DepthEncoder], depth: &Tensor, state: &Tensor) -> Vec<Tensor> {
        let k = encoders.len() as i64;
        let weights = |layer: fn(&DepthEncoder) -> (&Tensor, &Option<Tensor>)| {
            let (ws, bs): (Vec<&Tensor>, Vec<&Tensor>) = encoders.iter().map(|e| layer(e)).map(|(w, b)| (w, b.as_ref().expect("layers have biases"))).unzip();
            (ws, bs)
        };
        let conv = |x: &Tensor, layer: fn(&DepthEncoder) -> (&Tensor, &Option<Tensor>), stride: i64, groups: i64| {
            let (ws, bs) = weights(layer);
            x.conv2d(&Tensor::cat(&ws, 0), Some(Tensor::cat(&bs, 0)), [stride, stride], [0, 0], [1, 1], groups)
        };
        let (ws, bs) = weights(|e| (&e.conv1.ws, &e.conv1.bs));
        let x = relu_in_place(first_conv(&normalised(depth), &Tensor::cat(&ws, 0), &Tensor::cat(&bs, 0)));
        let x = relu_in_place(conv(&x, |e| (&e.conv2.ws, &e.conv2.bs), 2, k));
        let x = conv(&x, |e| (&e.conv3.ws, &e.conv3.bs), 1, k);
        // [B, k·16, 6, 9] → [k, B, 864]: encoder i's flattened maps, in `forward`'s order, with
        // conv3's ReLU after the reshape (as in `forward`).
        let batch = x.size()[0];
        let x = relu_in_place(x.reshape([batch, k, CONV_FLAT as i64])).transpose(0, 1);
        let (ws, bs) = weights(|e| (&e.fc.ws, &e.fc.bs));
        let features = relu_in_place(Tensor::stack(&bs, 0).unsqueeze(1).baddbmm(&x, &Tensor::stack(&ws, 0).transpose(1, 2), 1, 1));
        features.unbind(0).into_iter().map(|f| Tensor::cat(&[f, state.shallow_clone()], 1)).collect()
    }
}

/// ReLU written over `x` itself. For the output of a convolution or a matrix product only:
/// their backward reads their inputs, never their output, so overwriting it leaves every
/// gradient as the out-of-place ReLU gives it (ReLU's own backward reads the result), and saves
/// a tensor's allocation and a pass over fresh memory per layer.
fn relu_in_place(mut x: Tensor) -> Tensor {
    let _ = x.relu_();
    x
}

/// Side of the pixel blocks of the first convolution's block form ([`first_conv`]).
pub const BLOCK: usize = 4;
const _: () = assert!(DEPTH_HEIGHT.is_multiple_of(BLOCK) && DEPTH_WIDTH.is_multiple_of(BLOCK), "frames split into whole blocks");

/// `rows` u8 depth frames (`DEPTH_HEIGHT × DEPTH_WIDTH` each, row-major, one after another) in
/// the form the encoders read fastest: as floats in [0, 1] (the u8 value / 255), split into
/// 4×4 pixel blocks, a `[rows, 16, 20, 25]` tensor (channel `4·dy + dx` holds pixel
/// `(4·by + dy, 4·bx + dx)`, as `pixel_unshuffle(4)` gives) laid out channels-last (the 16
/// pixels of a block side by side in memory), which oneDNN's convolutions run faster than the
/// plain frames, forward and backward (BENCHMARKS.md). Every [`DepthEncoder`] pass
/// accepts it in place of `[rows, 1, H, W]` frames and gives the same features. Made here in
/// one pass over the bytes, written straight into the tensor: libtorch's `pixel_unshuffle` is a
/// strided gather, and its u8 → float division runs several times slower than this table lookup
/// (the same correctly rounded quotients).
///
/// Panics if `frames` does not hold `rows` frames.
pub fn frames_in_blocks(frames: &[u8], rows: usize) -> Tensor {
    const B: usize = BLOCK;
    let (bh, bw) = (DEPTH_HEIGHT / B, DEPTH_WIDTH / B);
    assert_eq!(frames.len(), rows * DEPTH_HEIGHT * DEPTH_WIDTH, "{rows} frames of {DEPTH_HEIGHT}×{DEPTH_WIDTH}");
    let scaled: [f32; 256] = std::array::from_fn(|v| v as f32 / 255.0);
    let blocked = Tensor::empty([rows as i64, bh as i64, bw as i64, (B * B) as i64], (Kind::Float, tch::Device::Cpu));
    if rows == 0 {
        return blocked.permute([0, 3, 1, 2]);
    }
    // SAFETY: `blocked` was just allocated by libtorch as a contiguous CPU float tensor of
    // `frames.len()` elements, and nothing else refers to its storage while this slice lives.
    #[allow(unsafe_code)]
    let out = unsafe { std::slice::from_raw_parts_mut(blocked.data_ptr().cast::<f32>(), frames.len()) };
    // Written in output order (frame, block row, block column, then the block's 16 pixels
    // dy, dx), straight into the tensor: a frame's rows are read from cache.
    let mut out = out.iter_mut();
    for frame in frames.chunks_exact(DEPTH_HEIGHT * DEPTH_WIDTH) {
        for by in 0..bh {
            for bx in 0..bw {
                for dy in 0..B {
                    let start = (by * B + dy) * DEPTH_WIDTH + bx * B;
                    // The block's pixels first: zip stops on them without taking a 5th slot.
                    for (&p, o) in frame[start..start + B].iter().zip(out.by_ref()) {
                        *o = scaled[usize::from(p)];
                    }
                }
            }
        }
    }
    blocked.permute([0, 3, 1, 2])
}

/// The first convolution (8×8, stride 4, one input channel), in whichever of two equal forms
/// suits the pass. Split into 4×4 pixel blocks (16 channels of 20×25), the same convolution is a
/// 2×2 one with stride 1 over the blocks, with the weight rearranged,
/// `w'[o, 4·dy + dx, ky, kx] = w[o, 0, 4·ky + dy, 4·kx + dx]`: the same products and sums (in
/// another order) and the same gradient for `w`. Frames already in blocks
/// ([`frames_in_blocks`]) always take the block form. Plain frames take it only where the
/// weight needs a gradient — with one input channel, oneDNN's backward kernel for the plain
/// form is several times slower — and are rearranged first; otherwise (inference, targets,
/// frozen critics) the plain form, whose forward is quicker than rearranging.
fn first_conv(depth: &Tensor, weight: &Tensor, bias: &Tensor) -> Tensor {
    const B: i64 = BLOCK as i64;
    let in_blocks = depth.size()[1] == B * B;
    if !in_blocks && !weight.requires_grad() {
        return depth.conv2d(weight, Some(bias), [B, B], [0, 0], [1, 1], 1);
    }
    let filters = weight.size()[0];
    let blocked_weight = weight.reshape([filters, 2, B, 2, B]).permute([0, 2, 4, 1, 3]).reshape([filters, B * B, 2, 2]);
    let blocks = if in_blocks { depth.shallow_clone() } else { depth.pixel_unshuffle(B) };
    blocks.conv2d(&blocked_weight, Some(bias), [1, 1], [0, 0], [1, 1], 1)
}

/// Depth as floats in [0, 1]: u8 frames are divided by 255 (keeping their memory layout),
/// floats are taken as they are.
fn normalised(depth: &Tensor) -> Tensor {
    if depth.kind() == Kind::Uint8 { depth / 255.0 } else { depth.shallow_clone() }
}

/// Two hidden ReLU layers and a linear head, optionally with a LayerNorm before each ReLU.
#[derive(Debug)]
struct Mlp {
    fc1: nn::Linear,
    fc2: nn::Linear,
    head: nn::Linear,
    norms: Option<[nn::LayerNorm; 2]>,
}

impl Mlp {
    fn new(p: &nn::Path<'_>, inputs: usize, outputs: usize, layer_norm: bool) -> Self {
        let norm = |name: &str, width: usize| nn::layer_norm(p / name, vec![width as i64], Default::default());
        Mlp {
            fc1: nn::linear(p / "fc1", inputs as i64, HIDDEN[0] as i64, Default::default()),
            fc2: nn::linear(p / "fc2", HIDDEN[0] as i64, HIDDEN[1] as i64, Default::default()),
            head: nn::linear(p / "head", HIDDEN[1] as i64, outputs as i64, Default::default()),
            norms: layer_norm.then(|| [norm("ln1", HIDDEN[0]), norm("ln2", HIDDEN[1])]),
        }
    }

    fn forward(&self, x: &Tensor) -> Tensor {
        match &self.norms {
            None => relu_in_place(relu_in_place(x.apply(&self.fc1)).apply(&self.fc2)).apply(&self.head),
            Some([ln1, ln2]) => x.apply(&self.fc1).apply(ln1).relu().apply(&self.fc2).apply(ln2).relu().apply(&self.head),
        }
    }
}

/// The deterministic policy π(s) → a ∈ [-1, 1]^3.
#[derive(Debug)]
pub struct ActorNetwork {
    encoder: DepthEncoder,
    mlp: Mlp,
}

impl ActorNetwork {
    /// Builds the actor under `p` (`p / "encoder"`, `p / "mlp"`).
    pub fn new(p: &nn::Path<'_>) -> Self {
        ActorNetwork { encoder: DepthEncoder::new(&(p / "encoder")), mlp: Mlp::new(&(p / "mlp"), DepthEncoder::OUT, ACTION_DIM, false) }
    }

    /// Actions `[B, ACTION_DIM]` for depth `[B, 1, H, W]` and state `[B, STATE_DIM]`.
    pub fn forward(&self, depth: &Tensor, state: &Tensor) -> Tensor {
        self.action_from_features(&self.encoder.forward(depth, state))
    }

    /// The depth encoder.
    pub fn encoder(&self) -> &DepthEncoder {
        &self.encoder
    }

    /// The MLP half of [`ActorNetwork::forward`], on the encoder's features.
    pub fn action_from_features(&self, features: &Tensor) -> Tensor {
        self.mlp.forward(features).tanh()
    }
}

/// A state-action value network Q(s, a).
#[derive(Debug)]
pub struct CriticNetwork {
    encoder: DepthEncoder,
    mlp: Mlp,
}

impl CriticNetwork {
    /// Builds the critic under `p` (`p / "encoder"`, `p / "mlp"`).
    pub fn new(p: &nn::Path<'_>) -> Self {
        CriticNetwork::with_layer_norm(p, false)
    }

    /// [`CriticNetwork::new`], with a LayerNorm before each hidden ReLU when `layer_norm` is set.
    pub fn with_layer_norm(p: &nn::Path<'_>, layer_norm: bool) -> Self {
        CriticNetwork { encoder: DepthEncoder::new(&(p / "encoder")), mlp: Mlp::new(&(p / "mlp"), DepthEncoder::OUT + ACTION_DIM, 1, layer_norm) }
    }

    /// Q-values `[B, 1]`.
    pub fn forward(&self, depth: &Tensor, state: &Tensor, action: &Tensor) -> Tensor {
        self.q_from_features(&self.encoder.forward(depth, state), action)
    }

    /// The depth encoder (it does not see the action).
    pub fn encoder(&self) -> &DepthEncoder {
        &self.encoder
    }

    /// The MLP half of [`CriticNetwork::forward`], on the encoder's features.
    pub fn q_from_features(&self, features: &Tensor, action: &Tensor) -> Tensor {
        self.mlp.forward(&Tensor::cat(&[features.shallow_clone(), action.shallow_clone()], 1))
    }
}

impl Module for ActorNetwork {
    /// Convenience for a packed input `[B, H*W + STATE_DIM]` of floats (depth already in [0, 1]).
    fn forward(&self, xs: &Tensor) -> Tensor {
        let b = xs.size()[0];
        let depth = xs.narrow(1, 0, (DEPTH_HEIGHT * DEPTH_WIDTH) as i64).reshape([b, 1, DEPTH_HEIGHT as i64, DEPTH_WIDTH as i64]);
        let state = xs.narrow(1, (DEPTH_HEIGHT * DEPTH_WIDTH) as i64, STATE_DIM as i64);
        ActorNetwork::forward(self, &depth, &state)
    }
}

#[cfg(test)]
mod tests {
    use tch::nn::OptimizerConfig;
    use tch::{Device, Kind};

    use super::*;

    fn random_inputs(b: i64) -> (Tensor, Tensor) {
        let depth = Tensor::randint(256, [b, 1, DEPTH_HEIGHT as i64, DEPTH_WIDTH as i64], (Kind::Uint8, Device::Cpu));
        let state = Tensor::rand([b, STATE_DIM as i64], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
        (depth, state)
    }

    #[test]
    fn shapes_and_ranges() {
        let _rng = crate::torch_rng();
        let vs = nn::VarStore::new(Device::Cpu);
        let actor = ActorNetwork::new(&(vs.root() / "actor"));
        let critic = CriticNetwork::new(&(vs.root() / "critic1"));
        let (depth, state) = random_inputs(5);
        let a = actor.forward(&depth, &state);
        assert_eq!(a.size(), [5, ACTION_DIM as i64]);
        assert!(a.abs().max().double_value(&[]) <= 1.0);
        assert_eq!(critic.forward(&depth, &state, &a).size(), [5, 1]);
    }

    /// With LayerNorm, each hidden layer is `relu(γ ⊙ (h − mean h) / √(var h + 1e-5) + β)` over
    /// its 64 units, and the critic has `mlp.ln1.*`, `mlp.ln2.*` besides the plain critic's.
    #[test]
    fn critic_layer_norm_normalises_each_hidden_layer() {
        let _rng = crate::torch_rng();
        let vs = nn::VarStore::new(Device::Cpu);
        let critic = CriticNetwork::with_layer_norm(&(vs.root() / "critic1"), true);
        let plain_vs = nn::VarStore::new(Device::Cpu);
        let _plain = CriticNetwork::new(&(plain_vs.root() / "critic1"));
        let mut extra: Vec<String> = vs.variables().into_keys().filter(|k| !plain_vs.variables().contains_key(k)).collect();
        extra.sort();
        assert_eq!(extra, ["critic1.mlp.ln1.bias", "critic1.mlp.ln1.weight", "critic1.mlp.ln2.bias", "critic1.mlp.ln2.weight"]);
        let v = vs.variables();
        // Scales and shifts away from LayerNorm's initial 1 and 0, so that they are tested too.
        tch::no_grad(|| {
            for (k, t) in &v {
                if k.contains(".ln") {
                    t.shallow_clone().copy_(&(Tensor::rand(t.size(), (Kind::Float, Device::Cpu)) + 0.5));
                }
            }
        });
        let (depth, state) = random_inputs(7);
        let action = Tensor::rand([7, ACTION_DIM as i64], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
        let got = critic.forward(&depth, &state, &action);
        let norm = |h: Tensor, name: &str| {
            let mean = h.mean_dim(-1, true, Kind::Float);
            let var = (&h - &mean).square().mean_dim(-1, true, Kind::Float);
            ((&h - mean) / (var + 1e-5).sqrt() * &v[&format!("critic1.mlp.{name}.weight")] + &v[&format!("critic1.mlp.{name}.bias")]).relu()
        };
        let linear = |x: &Tensor, name: &str| x.matmul(&v[&format!("critic1.mlp.{name}.weight")].tr()) + &v[&format!("critic1.mlp.{name}.bias")];
        let x = Tensor::cat(&[critic.encoder().forward(&depth, &state), action], 1);
        let expected = linear(&norm(linear(&norm(linear(&x, "fc1"), "ln1"), "fc2"), "ln2"), "head");
        let diff = (got - expected).abs().max().double_value(&[]);
        assert!(diff < 1e-5, "LayerNorm critic differs from the formula by {diff}");
    }

    #[test]
    fn parameter_names_are_stable() {
        let _rng = crate::torch_rng();
        let vs = nn::VarStore::new(Device::Cpu);
        let _actor = ActorNetwork::new(&(vs.root() / "actor"));
        let mut names: Vec<_> = vs.variables().into_keys().collect();
        names.sort();
        let expected: Vec<String> = ["conv1", "conv2", "conv3", "fc"]
            .iter()
            .map(|l| format!("encoder.{l}"))
            .chain(["fc1", "fc2", "head"].iter().map(|l| format!("mlp.{l}")))
            .flat_map(|l| [format!("actor.{l}.bias"), format!("actor.{l}.weight")])
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .collect();
        assert_eq!(names, expected);
        assert_eq!(vs.variables()["actor.encoder.fc.weight"].size(), [DEPTH_FEATURES as i64, CONV_FLAT as i64]);
    }

    /// The first convolution's block form gives the plain form's output and weight gradient.
    #[test]
    fn first_conv_block_form_equals_the_plain_convolution() {
        let _rng = crate::torch_rng();
        tch::manual_seed(9);
        let vs = nn::VarStore::new(Device::Cpu);
        let encoder = DepthEncoder::new(&(vs.root() / "e"));
        let (w, b) = (&encoder.conv1.ws, encoder.conv1.bs.as_ref().unwrap());
        let depth = normalised(&random_inputs(3).0);
        let plain = depth.conv2d(w, Some(b), [4, 4], [0, 0], [1, 1], 1);
        let blocks = first_conv(&depth, w, b);
        assert_eq!(blocks.size(), plain.size());
        assert!((&blocks - &plain).abs().max().double_value(&[]) < 1e-5, "same output");
        let grad = |y: &Tensor| Tensor::run_backward(&[(y * y).sum(Kind::Float)], &[w], false, false).remove(0);
        let (g_plain, g_blocks) = (grad(&plain), grad(&blocks));
        let scale = g_plain.abs().max().double_value(&[]);
        assert!(scale > 0.0 && (&g_blocks - &g_plain).abs().max().double_value(&[]) < 1e-5 * scale, "same weight gradient");
    }

    /// Frames in blocks are `pixel_unshuffle(4)` of the frames, channels-last, and every
    /// encoder pass gives on them the features and gradients it gives on the plain frames.
    #[test]
    fn frames_in_blocks_give_the_plain_frames_features_and_gradients() {
        let _rng = crate::torch_rng();
        tch::manual_seed(5);
        let rows = 3;
        let frames: Vec<u8> = (0..rows * DEPTH_HEIGHT * DEPTH_WIDTH).map(|i| (i * 7 % 251) as u8).collect();
        let plain = Tensor::from_slice(&frames).reshape([rows as i64, 1, DEPTH_HEIGHT as i64, DEPTH_WIDTH as i64]);
        let blocks = frames_in_blocks(&frames, rows);
        assert_eq!(blocks.size(), [rows as i64, 16, 20, 25]);
        assert_eq!(blocks.kind(), Kind::Float);
        // Bit for bit what libtorch's division gives.
        assert!(blocks.equal(&(plain.pixel_unshuffle(BLOCK as i64) / 255.0)), "the blocks are pixel_unshuffle's, / 255");
        assert_eq!(blocks.stride()[1], 1, "channels-last: a block's pixels side by side");
        assert_eq!(frames_in_blocks(&[], 0).size(), [0, 16, 20, 25]);

        let vs = nn::VarStore::new(Device::Cpu);
        let encoders: Vec<DepthEncoder> = (0..2).map(|i| DepthEncoder::new(&(vs.root() / format!("e{i}")))).collect();
        let refs: Vec<&DepthEncoder> = encoders.iter().collect();
        let state = Tensor::rand([rows as i64, STATE_DIM as i64], (Kind::Float, Device::Cpu));
        let close = |a: &Tensor, b: &Tensor| a.allclose(b, 1e-5, 1e-6, false);
        // Forward only (the weight's gradient not needed: the plain frames take the plain form).
        tch::no_grad(|| {
            let (on_plain, on_blocks) = (DepthEncoder::forward_together(&refs, &plain, &state), DepthEncoder::forward_together(&refs, &blocks, &state));
            assert!(on_plain.iter().zip(&on_blocks).all(|(a, b)| close(a, b)), "forward_together differs");
        });
        assert!(close(&encoders[0].forward(&plain, &state), &encoders[0].forward(&blocks, &state)), "forward differs");
        // Gradients of every parameter.
        let params: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        let inputs: Vec<&Tensor> = params.iter().map(|(_, p)| p).collect();
        let loss = |depth: &Tensor| {
            let features = DepthEncoder::forward_together(&refs, depth, &state);
            features[0].square().sum(Kind::Float) - features[1].sum(Kind::Float) * 3.0
        };
        let (on_plain, on_blocks) =
            (Tensor::run_backward(&[loss(&plain)], &inputs, false, false), Tensor::run_backward(&[loss(&blocks)], &inputs, false, false));
        for (((name, _), a), b) in params.iter().zip(&on_plain).zip(&on_blocks) {
            assert!(a.allclose(b, 1e-4, 1e-5, false), "gradient of {name} differs");
        }
    }

    /// The encoder's features and gradients are those of the textbook layers (each ReLU out of
    /// place, conv3's before the flatten): the in-place ReLUs and their placement change no
    /// value.
    #[test]
    fn encoder_matches_the_textbook_layers() {
        let _rng = crate::torch_rng();
        tch::manual_seed(11);
        let vs = nn::VarStore::new(Device::Cpu);
        let actor = ActorNetwork::new(&(vs.root() / "actor"));
        let (depth, state) = random_inputs(4);
        let e = &actor.encoder;
        let textbook = || {
            let x = (&depth / 255.0).apply(&e.conv1).relu().apply(&e.conv2).relu().apply(&e.conv3).relu();
            let features = Tensor::cat(&[x.flatten(1, -1).apply(&e.fc).relu(), state.shallow_clone()], 1);
            features.apply(&actor.mlp.fc1).relu().apply(&actor.mlp.fc2).relu().apply(&actor.mlp.head).tanh()
        };
        let params: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        let inputs: Vec<&Tensor> = params.iter().map(|(_, p)| p).collect();
        let loss = |a: Tensor| (a * Tensor::from_slice(&[1.0f32, -2.0, 0.5])).sum(Kind::Float);
        let (ours, reference) = (actor.forward(&depth, &state), textbook());
        assert!(ours.allclose(&reference, 1e-5, 1e-6, false), "actions differ");
        let (ours, reference) = (Tensor::run_backward(&[loss(ours)], &inputs, false, false), Tensor::run_backward(&[loss(reference)], &inputs, false, false));
        for (((name, _), a), b) in params.iter().zip(&ours).zip(&reference) {
            assert!(a.allclose(b, 1e-4, 1e-6, false), "gradient of {name} differs");
        }
    }

    /// One pass through several encoders gives each one's own features and gradients.
    #[test]
    fn encoders_together_match_separate_passes() {
        let _rng = crate::torch_rng();
        tch::manual_seed(4);
        let vs = nn::VarStore::new(Device::Cpu);
        let encoders: Vec<DepthEncoder> = (0..3).map(|i| DepthEncoder::new(&(vs.root() / format!("e{i}")))).collect();
        let refs: Vec<&DepthEncoder> = encoders.iter().collect();
        let (depth, state) = random_inputs(6);
        let together = DepthEncoder::forward_together(&refs, &depth, &state);
        assert_eq!(together.len(), 3);
        for (encoder, joint) in encoders.iter().zip(&together) {
            assert!(joint.allclose(&encoder.forward(&depth, &state), 1e-5, 1e-6, false), "features differ");
        }
        // The same loss of all three encoders' features, through the joint and separate passes.
        let loss_of = |features: Vec<Tensor>| {
            features
                .iter()
                .zip([1.0, -2.0, 0.5])
                .map(|(f, w)| f.square().sum(Kind::Float) * w)
                .fold(Tensor::zeros([], (Kind::Float, Device::Cpu)), |a, b| a + b)
        };
        let params: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        let inputs: Vec<&Tensor> = params.iter().map(|(_, p)| p).collect();
        let joint_grads = Tensor::run_backward(&[loss_of(together)], &inputs, false, false);
        let separate_grads = Tensor::run_backward(&[loss_of(encoders.iter().map(|e| e.forward(&depth, &state)).collect())], &inputs, false, false);
        for (((name, _), a), b) in params.iter().zip(&joint_grads).zip(&separate_grads) {
            assert!(a.allclose(b, 1e-4, 1e-5, false), "gradient of {name} differs");
        }
    }

    /// libtorch works end to end: forward, backward and an Adam step on CPU reduce a loss.
    #[test]
    fn adam_step_on_cpu_reduces_the_loss() {
        let _rng = crate::torch_rng();
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let actor = ActorNetwork::new(&(vs.root() / "actor"));
        let mut opt = nn::Adam::default().build(&vs, 3e-4).unwrap();
        let (depth, state) = random_inputs(16);
        let target = Tensor::full([16, ACTION_DIM as i64], 0.5, (Kind::Float, Device::Cpu));
        let loss_of = || (actor.forward(&depth, &state) - &target).square().mean(Kind::Float);
        let before = loss_of().double_value(&[]);
        let weight_before = vs.variables()["actor.mlp.head.weight"].copy();
        for _ in 0..20 {
            opt.backward_step(&loss_of());
        }
        let after = loss_of().double_value(&[]);
        assert!(after < before, "loss did not fall: {before} -> {after}");
        assert!(!vs.variables()["actor.mlp.head.weight"].allclose(&weight_before, 1e-9, 1e-9, false));
    }
}
