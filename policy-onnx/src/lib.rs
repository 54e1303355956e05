//! A td3fd policy file as an ONNX model, for the drone's companion computer (ONNX Runtime,
//! TensorRT) rather than this cluster and libtorch.
//!
//! The graph holds everything between the sensors and the command, so that a user feeds what
//! the vehicle measures:
//!
//! ```text
//! depth  float32 [batch, 1, 80, 100], metres ─ the simulator's u8 encoding ─ /255 ─ encoder ─┐
//! state  float32 [batch, 6], normalised (see the card) ─────────────────────────────────────┤ actor
//! action  float32 [batch, 3] in [-1, 1]   (forward, climb, yaw rate: what `Env::step` takes)
//! command float32 [batch, 3]              (forward m/s, climb m/s, yaw rate rad/s)
//! ```
//!
//! The depth encoding is the simulator's own ([`sim::camera::DepthCamera::encode`]): a pixel at
//! d < 20 m becomes `clip(round(255 · (1 − d/20)), 1, 255)`, one at or beyond the range (or NaN,
//! a hole) 0, and the network sees that value / 255; so a frame the simulator rendered gives
//! the network exactly the input it trained on. A mixed policy (IBRL: an RL actor, a frozen
//! imitation actor and one or two critics) exports as one graph that flies, row by row, the
//! action its critics value higher (the smaller of two critics' values), as
//! `policy::LoadedPolicy` does. Batch is a dynamic dimension.
//!
//! Beside the model, [`Export::card`] describes it as JSON (`policy.json`): the inputs with
//! shapes, units and the state's six entries, the outputs and their ranges, the camera, the
//! opset and the source file.

mod onnx_proto;

use anyhow::{Context, Result, bail, ensure};
use onnx_proto::{
    ATTRIBUTE_FLOAT, ATTRIBUTE_INT, ATTRIBUTE_INTS, AttributeProto, Dimension, DimensionValue, FLOAT, GraphProto, ModelProto, NodeProto, OperatorSetIdProto,
    StringStringEntryProto, TensorProto, TensorShapeProto, TensorTypeProto, TypeProto, ValueInfoProto,
};
use prost::Message;
use safetensors::SafeTensors;
use sim::{ACTION_DIM, DEPTH_HEIGHT, DEPTH_WIDTH, EnvConfig, STATE_DIM};

/// The ONNX operator set the graph uses (17: the first with `LayerNormalization`).
pub const OPSET: i64 = 17;
/// The ONNX IR version that goes with opset 17.
pub const IR_VERSION: i64 = 8;
/// Strides of the encoder's three convolutions (`policy::networks::DepthEncoder`).
const CONV_STRIDES: [i64; 3] = [4, 2, 1];
/// `tch::nn::LayerNorm`'s default ε, which the critics' LayerNorms use.
const LAYER_NORM_EPS: f32 = 1e-5;
/// Width of the encoder's depth features (`policy::networks::DEPTH_FEATURES`).
const DEPTH_FEATURES: usize = 16;
/// Width of the MLPs' hidden layers (`policy::networks::HIDDEN`).
const HIDDEN: usize = 64;
/// Where a mixed policy file holds its frozen imitation actor (`policy::IMITATION_PREFIX`).
const IMITATION: &str = "imitation.actor";

/// An exported policy: the ONNX model's bytes and its card.
#[derive(Debug, Clone)]
pub struct Export {
    /// The serialised `onnx.ModelProto`.
    pub model: Vec<u8>,
    /// What the model takes and gives, as JSON (written as `policy.json` beside the model).
    pub card: serde_json::Value,
}

/// What an exported graph flies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flies {
    /// Whatever the file holds: the actor, or the mixed policy of a file with an imitation actor.
    AsTrained,
    /// The RL actor alone, even of a mixed policy.
    RlActorOnly,
}

/// Exports the policy in `safetensors` (a policy file the learner wrote); `source` names it
/// in the model's metadata and card. Every tensor the graph needs must be there, as float32,
/// with the shape the network has; else the error names the tensor.
pub fn export(safetensors: &[u8], source: &str, flies: Flies) -> Result<Export> {
    let weights = SafeTensors::deserialize(safetensors).map_err(|e| anyhow::anyhow!("{source} is not a safetensors file: {e:?}"))?;
    let has = |prefix: &str| weights.names().iter().any(|n| n.starts_with(prefix));
    ensure!(has("actor."), "{source} holds no actor (no actor.* tensors): not a td3fd policy file");
    let mixed = flies == Flies::AsTrained && has(&format!("{IMITATION}.")) && has("critic1.");
    let critics: Vec<&str> = if mixed { ["critic1", "critic2"].into_iter().filter(|c| *c == "critic1" || has(&format!("{c}."))).collect() } else { Vec::new() };
    let env = EnvConfig::default();

    let mut g = Graph { weights: &weights, graph: GraphProto { name: "td3fd_policy".into(), ..Default::default() }, next: 0 };
    let network_depth = g.depth_encoding(env.camera.max_range);
    let action = if mixed {
        let rl = g.actor("actor", &network_depth)?;
        let il = g.actor(IMITATION, &network_depth)?;
        let critics = critics.iter().map(|c| Ok((*c, g.encoder(c, &network_depth)?))).collect::<Result<Vec<_>>>()?;
        let (q_rl, q_il) = (g.value(&critics, &rl)?, g.value(&critics, &il)?);
        let rl_wins = g.node("GreaterOrEqual", &[&q_rl, &q_il], vec![]);
        g.node("Where", &[&rl_wins, &rl, &il], vec![])
    } else {
        g.actor("actor", &network_depth)?
    };
    let action = g.named("Identity", &[&action], "action");
    // command = action · scale + offset: forward 0…max, climb ±max, yaw rate ±max (rad/s).
    let forward = env.max_forward_speed / 2.0;
    let scale = g.constant(&[ACTION_DIM as i64], &[forward, env.max_climb_rate, env.max_yaw_rate_deg.to_radians()]);
    let offset = g.constant(&[ACTION_DIM as i64], &[forward, 0.0, 0.0]);
    let scaled = g.node("Mul", &[&action, &scale], vec![]);
    g.named("Add", &[&scaled, &offset], "command");

    let batch = || Dimension { value: Some(DimensionValue::DimParam("batch".into())) };
    let value_info = |name: &str, dims: &[i64], doc: &str| {
        let mut dim = vec![batch()];
        dim.extend(dims.iter().map(|&d| Dimension { value: Some(DimensionValue::DimValue(d)) }));
        ValueInfoProto {
            name: name.into(),
            r#type: Some(TypeProto { tensor_type: Some(TensorTypeProto { elem_type: FLOAT, shape: Some(TensorShapeProto { dim }) }) }),
            doc_string: doc.into(),
        }
    };
    g.graph.input = vec![
        value_info(
            "depth",
            &[1, DEPTH_HEIGHT as i64, DEPTH_WIDTH as i64],
            "forward depth image, metres along the ray; NaN or ≥ the range: nothing within range",
        ),
        value_info("state", &[STATE_DIM as i64], "the six normalised state entries of policy.json"),
    ];
    g.graph.output = vec![
        value_info("action", &[ACTION_DIM as i64], "normalised action in [-1, 1]: forward, climb, yaw rate"),
        value_info("command", &[ACTION_DIM as i64], "forward speed m/s, climb rate m/s, yaw rate rad/s"),
    ];
    let kind = match critics.as_slice() {
        [] => "actor".to_string(),
        [_] => "mixed (IBRL: RL actor and imitation actor, chosen by critic1)".to_string(),
        _ => "mixed (IBRL: RL actor and imitation actor, chosen by min(critic1, critic2))".to_string(),
    };
    let card = card(source, &kind, &env);
    let model = ModelProto {
        ir_version: IR_VERSION,
        producer_name: "td3fd".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        domain: "td3fd".into(),
        model_version: 1,
        doc_string: format!("td3fd obstacle-avoidance policy ({kind}) exported from {source}; inputs and outputs in policy.json"),
        graph: Some(g.graph),
        opset_import: vec![OperatorSetIdProto { domain: String::new(), version: OPSET }],
        metadata_props: vec![
            StringStringEntryProto { key: "td3fd.source".into(), value: source.into() },
            StringStringEntryProto { key: "td3fd.policy".into(), value: kind },
            StringStringEntryProto { key: "td3fd.card".into(), value: card.to_string() },
        ],
    };
    Ok(Export { model: model.encode_to_vec(), card })
}

/// Exports `weights` to `onnx` and writes the card beside it (`onnx` with the extension
/// `.json`); returns the card's path.
pub fn export_file(weights: &std::path::Path, onnx: &std::path::Path, flies: Flies) -> Result<std::path::PathBuf> {
    let bytes = std::fs::read(weights).with_context(|| format!("reading policy weights {}", weights.display()))?;
    let export = export(&bytes, &weights.display().to_string(), flies)?;
    std::fs::write(onnx, &export.model).with_context(|| format!("writing {}", onnx.display()))?;
    let card = onnx.with_extension("json");
    std::fs::write(&card, serde_json::to_string_pretty(&export.card)? + "\n").with_context(|| format!("writing {}", card.display()))?;
    Ok(card)
}

/// The model card: what goes in, what comes out, in which units.
fn card(source: &str, kind: &str, env: &EnvConfig) -> serde_json::Value {
    let c = &env.camera;
    serde_json::json!({
        "format": "onnx",
        "opset": OPSET,
        "ir_version": IR_VERSION,
        "producer": format!("td3fd {}", env!("CARGO_PKG_VERSION")),
        "source": source,
        "policy": kind,
        "inputs": {
            "depth": {
                "shape": ["batch", 1, DEPTH_HEIGHT, DEPTH_WIDTH],
                "dtype": "float32",
                "units": "metres along each pixel's ray, row-major, row 0 at the top",
                "camera": { "width": c.width, "height": c.height, "horizontal_fov_deg": c.hfov_deg, "max_range_m": c.max_range, "mounting": "forward, level with the body" },
                "no_return": format!("NaN, inf or ≥ {} m: nothing within range (a hole of a stereo or ToF camera counts as that)", c.max_range),
                "in_graph": format!("p = clip(round(255·(1 − d/{r})), 1, 255) where d < {r}, else 0; the network sees p/255 (the simulator's u8 encoding, so its frames give the training input exactly)", r = c.max_range),
            },
            "state": {
                "shape": ["batch", STATE_DIM],
                "dtype": "float32",
                "entries": [
                    "horizontal distance to the goal / the episode's initial horizontal goal distance",
                    format!("(goal altitude − altitude) / ({} m − {} m)", env.ceiling, env.takeoff_altitude),
                    "bearing of the goal relative to the heading, radians / π, in [-1, 1]",
                    format!("forward speed / {} m/s", env.max_forward_speed),
                    format!("vertical speed / {} m/s", env.max_climb_rate),
                    format!("yaw rate / {}°/s (in rad/s / {:.6})", env.max_yaw_rate_deg, env.max_yaw_rate_deg.to_radians()),
                ],
            },
        },
        "outputs": {
            "action": { "shape": ["batch", ACTION_DIM], "dtype": "float32", "range": [-1.0, 1.0], "entries": ["forward", "climb", "yaw rate"], "meaning": "what the simulator's Env::step and the Gymnasium envs take" },
            "command": {
                "shape": ["batch", ACTION_DIM],
                "dtype": "float32",
                "entries": [
                    format!("forward speed, m/s, 0…{}", env.max_forward_speed),
                    format!("climb rate, m/s, ±{}", env.max_climb_rate),
                    format!("yaw rate, rad/s, ±{:.6} ({}°/s)", env.max_yaw_rate_deg.to_radians(), env.max_yaw_rate_deg),
                ],
                "meaning": format!("body-frame velocity set-points at {} Hz, for the flight controller", (1.0 / env.dt).round()),
            },
        },
    })
}

/// A graph under construction, reading its weights from a policy file.
struct Graph<'a> {
    weights: &'a SafeTensors<'a>,
    graph: GraphProto,
    next: usize,
}

fn int(name: &str, i: i64) -> AttributeProto {
    AttributeProto { name: name.into(), i, r#type: ATTRIBUTE_INT, ..Default::default() }
}

fn ints(name: &str, ints: &[i64]) -> AttributeProto {
    AttributeProto { name: name.into(), ints: ints.to_vec(), r#type: ATTRIBUTE_INTS, ..Default::default() }
}

fn float(name: &str, f: f32) -> AttributeProto {
    AttributeProto { name: name.into(), f, r#type: ATTRIBUTE_FLOAT, ..Default::default() }
}

impl Graph<'_> {
    /// Adds `op` on `inputs`; returns its output's (fresh) name.
    fn node(&mut self, op: &str, inputs: &[&str], attribute: Vec<AttributeProto>) -> String {
        self.next += 1;
        let output = format!("{}_{}", op.to_lowercase(), self.next);
        self.push(op, inputs, attribute, &output);
        output
    }

    /// Adds `op` on `inputs` with the output `name` (a graph output).
    fn named(&mut self, op: &str, inputs: &[&str], name: &str) -> String {
        self.push(op, inputs, vec![], name);
        name.to_string()
    }

    fn push(&mut self, op: &str, inputs: &[&str], attribute: Vec<AttributeProto>, output: &str) {
        let node = NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![output.to_string()],
            name: output.to_string(),
            op_type: op.into(),
            attribute,
        };
        self.graph.node.push(node);
    }

    /// A float32 initializer; returns its name.
    fn constant(&mut self, dims: &[i64], values: &[f32]) -> String {
        self.next += 1;
        let name = format!("const_{}", self.next);
        self.initializer(&name, dims, values.iter().flat_map(|v| v.to_le_bytes()).collect());
        name
    }

    fn initializer(&mut self, name: &str, dims: &[i64], raw_data: Vec<u8>) {
        self.graph.initializer.push(TensorProto { dims: dims.to_vec(), data_type: FLOAT, name: name.into(), raw_data });
    }

    /// The policy file's tensor `name`, checked to be float32 of shape `dims`, as an
    /// initializer of the same name.
    fn weight(&mut self, name: &str, dims: &[usize]) -> Result<String> {
        let t = self.weights.tensor(name).map_err(|_| anyhow::anyhow!("the policy file has no tensor {name} (expected shape {dims:?})"))?;
        if t.dtype() != safetensors::Dtype::F32 {
            bail!("{name} is {:?}, expected float32", t.dtype());
        }
        ensure!(t.shape() == dims, "{name} has shape {:?}, expected {dims:?}", t.shape());
        if !self.graph.initializer.iter().any(|i| i.name == name) {
            let dims: Vec<i64> = dims.iter().map(|&d| d as i64).collect();
            self.initializer(name, &dims, t.data().to_vec());
        }
        Ok(name.to_string())
    }

    /// Metric depth → the network's input (the simulator's u8 encoding, / 255).
    fn depth_encoding(&mut self, max_range: f32) -> String {
        let (range, one, full, nearest, nothing) = (
            self.constant(&[], &[max_range]),
            self.constant(&[], &[1.0]),
            self.constant(&[], &[255.0]),
            self.constant(&[], &[1.0]),
            self.constant(&[], &[0.0]),
        );
        let within = self.node("Less", &["depth", &range], vec![]);
        let relative = self.node("Div", &["depth", &range], vec![]);
        let closeness = self.node("Sub", &[&one, &relative], vec![]);
        let scaled = self.node("Mul", &[&closeness, &full], vec![]);
        let rounded = self.node("Round", &[&scaled], vec![]);
        let pixel = self.node("Clip", &[&rounded, &nearest, &full], vec![]);
        let pixel = self.node("Where", &[&within, &pixel, &nothing], vec![]);
        self.node("Div", &[&pixel, &full], vec![])
    }

    /// `DepthEncoder` under `prefix` on `depth` and the `state` input: the features.
    fn encoder(&mut self, prefix: &str, depth: &str) -> Result<String> {
        const CHANNELS: [usize; 4] = [1, 8, 8, 16];
        const KERNELS: [usize; 3] = [8, 4, 3];
        let (mut height, mut width) = (DEPTH_HEIGHT, DEPTH_WIDTH);
        let mut x = depth.to_string();
        for layer in 0..3 {
            let name = format!("{prefix}.encoder.conv{}", layer + 1);
            let (k, c_in, c_out) = (KERNELS[layer], CHANNELS[layer], CHANNELS[layer + 1]);
            let w = self.weight(&format!("{name}.weight"), &[c_out, c_in, k, k])?;
            let b = self.weight(&format!("{name}.bias"), &[c_out])?;
            let stride = CONV_STRIDES[layer];
            let conv = self.node("Conv", &[&x, &w, &b], vec![ints("kernel_shape", &[k as i64, k as i64]), ints("strides", &[stride, stride])]);
            x = self.node("Relu", &[&conv], vec![]);
            (height, width) = ((height - k) / stride as usize + 1, (width - k) / stride as usize + 1);
        }
        let flat = self.node("Flatten", &[&x], vec![int("axis", 1)]);
        let fc = self.linear(&format!("{prefix}.encoder.fc"), &flat, CHANNELS[3] * height * width, DEPTH_FEATURES)?;
        let fc = self.node("Relu", &[&fc], vec![]);
        Ok(self.node("Concat", &[&fc, "state"], vec![int("axis", 1)]))
    }

    /// `x · Wᵀ + b` of the linear layer `name` (`name.weight` `[outputs, inputs]`).
    fn linear(&mut self, name: &str, x: &str, inputs: usize, outputs: usize) -> Result<String> {
        let w = self.weight(&format!("{name}.weight"), &[outputs, inputs])?;
        let b = self.weight(&format!("{name}.bias"), &[outputs])?;
        Ok(self.node("Gemm", &[x, &w, &b], vec![int("transB", 1)]))
    }

    /// The MLP under `prefix.mlp` (with its LayerNorms when the file has them).
    fn mlp(&mut self, prefix: &str, x: &str, inputs: usize, outputs: usize) -> Result<String> {
        let hidden = HIDDEN;
        let mut x = x.to_string();
        for (layer, width_in) in [(1, inputs), (2, hidden)] {
            x = self.linear(&format!("{prefix}.mlp.fc{layer}"), &x, width_in, hidden)?;
            let norm = format!("{prefix}.mlp.ln{layer}");
            if self.weights.names().iter().any(|n| n.starts_with(&format!("{norm}."))) {
                let scale = self.weight(&format!("{norm}.weight"), &[hidden])?;
                let bias = self.weight(&format!("{norm}.bias"), &[hidden])?;
                x = self.node("LayerNormalization", &[&x, &scale, &bias], vec![int("axis", -1), float("epsilon", LAYER_NORM_EPS)]);
            }
            x = self.node("Relu", &[&x], vec![]);
        }
        self.linear(&format!("{prefix}.mlp.head"), &x, hidden, outputs)
    }

    /// The action of the actor under `prefix` (tanh-squashed).
    fn actor(&mut self, prefix: &str, depth: &str) -> Result<String> {
        let features = self.encoder(prefix, depth)?;
        let head = self.mlp(prefix, &features, DEPTH_FEATURES + STATE_DIM, ACTION_DIM)?;
        Ok(self.node("Tanh", &[&head], vec![]))
    }

    /// The value of `action` by the critics (name, features of s): the smallest of their Q values.
    fn value(&mut self, critics: &[(&str, String)], action: &str) -> Result<String> {
        let mut low: Option<String> = None;
        for (critic, features) in critics {
            let input = self.node("Concat", &[features, action], vec![int("axis", 1)]);
            let q = self.mlp(critic, &input, DEPTH_FEATURES + STATE_DIM + ACTION_DIM, 1)?;
            low = Some(match low {
                None => q,
                Some(l) => self.node("Min", &[&l, &q], vec![]),
            });
        }
        low.context("a mixed policy has a critic")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The tensors of one network under `prefix` (zeros), with their shapes.
    fn network(prefix: &str, inputs: usize, outputs: usize) -> Vec<(String, Vec<usize>)> {
        let mut t = vec![
            (format!("{prefix}.encoder.conv1.weight"), vec![8, 1, 8, 8]),
            (format!("{prefix}.encoder.conv1.bias"), vec![8]),
            (format!("{prefix}.encoder.conv2.weight"), vec![8, 8, 4, 4]),
            (format!("{prefix}.encoder.conv2.bias"), vec![8]),
            (format!("{prefix}.encoder.conv3.weight"), vec![16, 8, 3, 3]),
            (format!("{prefix}.encoder.conv3.bias"), vec![16]),
            (format!("{prefix}.encoder.fc.weight"), vec![16, 16 * 6 * 9]),
            (format!("{prefix}.encoder.fc.bias"), vec![16]),
        ];
        for (layer, width_in, width_out) in [("fc1", inputs, HIDDEN), ("fc2", HIDDEN, HIDDEN), ("head", HIDDEN, outputs)] {
            t.push((format!("{prefix}.mlp.{layer}.weight"), vec![width_out, width_in]));
            t.push((format!("{prefix}.mlp.{layer}.bias"), vec![width_out]));
        }
        t
    }

    fn file(tensors: &[(String, Vec<usize>)]) -> Vec<u8> {
        let data: Vec<Vec<u8>> = tensors.iter().map(|(_, s)| vec![0u8; 4 * s.iter().product::<usize>()]).collect();
        let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
            .iter()
            .zip(&data)
            .map(|((name, shape), bytes)| (name.clone(), safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), bytes).unwrap()))
            .collect();
        safetensors::serialize(views, &None).unwrap()
    }

    fn actor() -> Vec<(String, Vec<usize>)> {
        network("actor", DEPTH_FEATURES + STATE_DIM, ACTION_DIM)
    }

    /// The model is opset 17, IR 8, with the named, shaped inputs and outputs and a dynamic
    /// batch; a mixed file exports the choice (both actors, the critics, `Where`), and the RL
    /// actor alone when asked.
    #[test]
    fn models_have_named_inputs_outputs_a_dynamic_batch_and_opset_17() {
        let plain = ModelProto::decode(export(&file(&actor()), "plain", Flies::AsTrained).unwrap().model.as_slice()).unwrap();
        assert_eq!((plain.ir_version, plain.opset_import[0].version, plain.opset_import[0].domain.as_str()), (8, 17, ""));
        let graph = plain.graph.as_ref().unwrap();
        let names = |v: &[ValueInfoProto]| v.iter().map(|i| i.name.clone()).collect::<Vec<_>>();
        assert_eq!((names(&graph.input), names(&graph.output)), (vec!["depth".to_string(), "state".into()], vec!["action".to_string(), "command".into()]));
        let dims = |v: &ValueInfoProto| {
            v.r#type.as_ref().unwrap().tensor_type.as_ref().unwrap().shape.as_ref().unwrap().dim.iter().map(|d| d.value.clone().unwrap()).collect::<Vec<_>>()
        };
        assert_eq!(
            dims(&graph.input[0]),
            [DimensionValue::DimParam("batch".into()), DimensionValue::DimValue(1), DimensionValue::DimValue(80), DimensionValue::DimValue(100)]
        );
        assert!(!graph.node.iter().any(|n| n.op_type == "Where" && n.input.len() == 3 && n.input[1].starts_with("tanh")), "a plain actor has no choice");

        let mut mixed = actor();
        mixed.extend(network(IMITATION, DEPTH_FEATURES + STATE_DIM, ACTION_DIM));
        mixed.extend(network("critic1", DEPTH_FEATURES + STATE_DIM + ACTION_DIM, 1));
        mixed.extend(network("critic2", DEPTH_FEATURES + STATE_DIM + ACTION_DIM, 1));
        let bytes = file(&mixed);
        let export_mixed = export(&bytes, "mixed", Flies::AsTrained).unwrap();
        assert!(export_mixed.card["policy"].as_str().unwrap().contains("min(critic1, critic2)"), "{}", export_mixed.card);
        let m = ModelProto::decode(export_mixed.model.as_slice()).unwrap();
        let ops: Vec<&str> = m.graph.as_ref().unwrap().node.iter().map(|n| n.op_type.as_str()).collect();
        assert_eq!(ops.iter().filter(|o| **o == "Tanh").count(), 2, "two actors");
        assert_eq!(ops.iter().filter(|o| **o == "Min").count(), 2, "each action valued by the smaller of two critics");
        assert!(ops.contains(&"GreaterOrEqual"));
        let alone = ModelProto::decode(export(&bytes, "mixed", Flies::RlActorOnly).unwrap().model.as_slice()).unwrap();
        assert_eq!(alone.graph.unwrap().node.iter().filter(|n| n.op_type == "Tanh").count(), 1, "the RL actor alone");
    }

    /// A file without an actor, a tensor missing, of the wrong shape or not float32: an error
    /// that names it.
    #[test]
    fn a_file_that_is_not_a_policy_is_refused_naming_what_is_wrong() {
        let e = format!("{:#}", export(b"not safetensors", "junk.safetensors", Flies::AsTrained).unwrap_err());
        assert!(e.contains("junk.safetensors") && e.contains("not a safetensors"), "{e}");
        let e = format!("{:#}", export(&file(&network("critic1", 25, 1)), "critic.safetensors", Flies::AsTrained).unwrap_err());
        assert!(e.contains("no actor"), "{e}");
        let mut missing = actor();
        missing.retain(|(n, _)| n != "actor.mlp.fc2.bias");
        let e = format!("{:#}", export(&file(&missing), "p", Flies::AsTrained).unwrap_err());
        assert!(e.contains("actor.mlp.fc2.bias"), "{e}");
        let mut wrong = actor();
        wrong[0].1 = vec![8, 1, 5, 5];
        let e = format!("{:#}", export(&file(&wrong), "p", Flies::AsTrained).unwrap_err());
        assert!(e.contains("actor.encoder.conv1.weight") && e.contains("[8, 1, 5, 5]"), "{e}");
    }
}
