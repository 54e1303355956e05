//! The exported policy weights load into an equivalent PyTorch module (the venv's torch), which
//! gives the same actions as the Rust policy on the same inputs.

use learner::agent::{Agent, UpdateConfig};
use tch::{Device, Kind, Tensor};

const TORCH_MODULE: &str = r#"
import sys, json
import torch
from torch import nn
from safetensors.torch import load_file

class Encoder(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(1, 8, 8, stride=4)
        self.conv2 = nn.Conv2d(8, 8, 4, stride=2)
        self.conv3 = nn.Conv2d(8, 16, 3, stride=1)
        self.fc = nn.Linear(16 * 6 * 9, 16)
    def forward(self, depth, state):
        x = depth.float() / 255.0
        x = torch.relu(self.conv3(torch.relu(self.conv2(torch.relu(self.conv1(x))))))
        x = torch.relu(self.fc(torch.flatten(x, 1)))
        return torch.cat([x, state], 1)

class Mlp(nn.Module):
    def __init__(self, inputs, outputs):
        super().__init__()
        self.fc1 = nn.Linear(inputs, 64)
        self.fc2 = nn.Linear(64, 64)
        self.head = nn.Linear(64, outputs)
    def forward(self, x):
        return self.head(torch.relu(self.fc2(torch.relu(self.fc1(x)))))

class Actor(nn.Module):
    def __init__(self):
        super().__init__()
        self.encoder = Encoder()
        self.mlp = Mlp(22, 3)
    def forward(self, depth, state):
        return torch.tanh(self.mlp(self.encoder(depth, state)))

weights = load_file(sys.argv[1])
actor = Actor()
actor.load_state_dict({k.removeprefix("actor."): v for k, v in weights.items()}, strict=True)
inputs = load_file(sys.argv[2])
with torch.no_grad():
    ours = actor(inputs["depth"], inputs["state"])
print(json.dumps({"max_abs_diff": float((ours - inputs["rust_action"]).abs().max())}))
"#;

#[test]
fn pytorch_module_gives_the_rust_policys_actions() {
    tch::manual_seed(7);
    let agent = Agent::new(UpdateConfig::default(), Device::Cpu).unwrap();
    let dir = std::env::temp_dir().join(format!("td3fd-torch-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let weights = dir.join("policy.safetensors");
    std::fs::write(&weights, agent.policy_safetensors().unwrap()).unwrap();

    let depth = Tensor::randint(256, [16, 1, 80, 100], (Kind::Uint8, Device::Cpu));
    let state = Tensor::rand([16, 6], (Kind::Float, Device::Cpu)) * 2.0 - 1.0;
    let action = tch::no_grad(|| agent.actor().forward(&depth, &state));
    let inputs = dir.join("inputs.safetensors");
    Tensor::write_safetensors(&[("depth", &depth), ("state", &state), ("rust_action", &action)], &inputs).unwrap();

    let out = tests::run_python(TORCH_MODULE, &[weights.to_str().unwrap(), inputs.to_str().unwrap()]).unwrap();
    let v: serde_json::Value = serde_json::from_str(out.trim().lines().last().unwrap()).unwrap();
    let diff = v["max_abs_diff"].as_f64().unwrap();
    assert!(diff < 1e-5, "PyTorch and Rust actions differ by {diff}");
    std::fs::remove_dir_all(dir).ok();
}
