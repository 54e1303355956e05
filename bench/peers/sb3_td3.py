"""Stable-Baselines3 TD3 updates per second with the network of SPEC §4 (the peer of
`cargo bench -p learner --bench updates`).

The network mirrors ours exactly: a depth CNN (conv 8@8x8 s4, conv 8@4x4 s2, conv 16@3x3 s1,
FC 16, ReLU; input u8 / 255) concatenated with the 6 state floats, MLP [64, 64]; actor head tanh(3);
two critics, each with its own encoder (SB3's ContinuousCritic shares one encoder between its Q
heads, so `TwinEncoderCritic` gives the second head its own, as ours has). Everything else is
SB3's own TD3: its `train()` loop, DictReplayBuffer, Adam, Polyak update, target smoothing.

Prints one JSON line: updates_per_second and per-update sample/critic ms, actor ms per actor step.
"""

import argparse
import json
import time

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import TD3
from stable_baselines3.common.logger import configure
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.td3.policies import MultiInputPolicy

H, W, STATE, ACTION = 80, 100, 6, 3


class DepthStateExtractor(BaseFeaturesExtractor):
    def __init__(self, observation_space):
        super().__init__(observation_space, features_dim=16 + STATE)
        self.conv1 = th.nn.Conv2d(1, 8, 8, stride=4)
        self.conv2 = th.nn.Conv2d(8, 8, 4, stride=2)
        self.conv3 = th.nn.Conv2d(8, 16, 3, stride=1)
        self.fc = th.nn.Linear(16 * 6 * 9, 16)

    def forward(self, obs):
        x = th.relu(self.conv1(obs["depth"]))  # SB3 already divided the u8 image by 255
        x = th.relu(self.conv2(x))
        x = th.relu(self.conv3(x))
        x = th.relu(self.fc(x.flatten(1)))
        return th.cat([x, obs["state"]], dim=1)


class TwinEncoderCritic(ContinuousCritic):
    """Q1 and Q2 each on their own encoder (ContinuousCritic shares one)."""

    def forward(self, obs, actions):
        f1 = self.extract_features(obs, self.features_extractor)
        f2 = self.extract_features(obs, self.features_extractor2)
        return (self.q_networks[0](th.cat([f1, actions], dim=1)), self.q_networks[1](th.cat([f2, actions], dim=1)))

    def q1_forward(self, obs, actions):
        with th.no_grad():
            f1 = self.extract_features(obs, self.features_extractor)
        return self.q_networks[0](th.cat([f1, actions], dim=1))


class TwinEncoderPolicy(MultiInputPolicy):
    def make_critic(self, features_extractor=None):
        kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        critic = TwinEncoderCritic(**kwargs).to(self.device)
        critic.features_extractor2 = self.make_features_extractor().to(self.device)
        return critic


class SpacesOnly(gym.Env):
    """An environment that only declares the spaces (the benchmark never steps it)."""

    observation_space = gym.spaces.Dict({
        "depth": gym.spaces.Box(0, 255, (1, H, W), np.uint8),
        "state": gym.spaces.Box(-np.inf, np.inf, (STATE,), np.float32),
    })
    action_space = gym.spaces.Box(-1.0, 1.0, (ACTION,), np.float32)

    def reset(self, seed=None, options=None):
        return self.observation_space.sample(), {}

    def step(self, action):
        raise NotImplementedError


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--updates", type=int, default=300)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--fill", type=int, default=5000)
    p.add_argument("--batch", type=int, default=128)
    a = p.parse_args()
    th.set_num_threads(a.threads)
    th.manual_seed(0)
    env = SpacesOnly()
    model = TD3(TwinEncoderPolicy, env, buffer_size=a.fill, batch_size=a.batch, learning_rate=3e-4, tau=0.005, gamma=0.99,
                policy_delay=2, target_policy_noise=0.2, target_noise_clip=0.5, device="cpu", seed=0,
                policy_kwargs=dict(features_extractor_class=DepthStateExtractor, net_arch=[64, 64], share_features_extractor=False))
    model.set_logger(configure(None, []))
    rng = np.random.default_rng(0)
    rb = model.replay_buffer
    for k in range(a.fill):
        obs = {"depth": rng.integers(0, 256, (1, 1, H, W), dtype=np.uint8), "state": np.full((1, STATE), 0.1, np.float32)}
        nxt = {"depth": rng.integers(0, 256, (1, 1, H, W), dtype=np.uint8), "state": np.full((1, STATE), 0.2, np.float32)}
        rb.add(obs, nxt, np.array([[0.2, -0.3, 0.1]], np.float32), np.array([-0.05]), np.array([k % 100 == 99]), [{}])

    marks = []
    sample = rb.sample
    def timed_sample(*args, **kwargs):
        marks.append(("s0", time.perf_counter()))
        out = sample(*args, **kwargs)
        marks.append(("s1", time.perf_counter()))
        return out
    rb.sample = timed_sample
    critic_step = model.critic.optimizer.step
    def timed_critic_step(*args, **kwargs):
        out = critic_step(*args, **kwargs)
        marks.append(("c", time.perf_counter()))
        return out
    model.critic.optimizer.step = timed_critic_step

    model.train(gradient_steps=20, batch_size=a.batch)  # warm-up, not timed
    marks.clear()
    model._n_updates = 0  # SB3 counts updates for the policy delay: start the timed run at 0 like ours
    model.train(gradient_steps=a.updates, batch_size=a.batch)
    marks.append(("s0", time.perf_counter()))

    starts = [t for k, t in marks if k == "s0"]
    ends = [t for k, t in marks if k == "s1"]
    crit = [t for k, t in marks if k == "c"]
    sample_s = sum(e - s for s, e in zip(starts, ends))
    critic_s, actor_s, actor_steps = 0.0, 0.0, 0
    for i in range(a.updates):
        rest = starts[i + 1] - crit[i]
        critic_s += crit[i] - ends[i]
        if (i + 1) % 2 == 0:
            actor_s += rest
            actor_steps += 1
        else:
            critic_s += rest
    total = starts[-1] - starts[0]
    print(json.dumps({"updates_per_second": a.updates / total, "sample_ms": 1e3 * sample_s / a.updates,
                      "critic_ms": 1e3 * critic_s / a.updates, "actor_ms": 1e3 * actor_s / max(actor_steps, 1),
                      "torch": th.__version__, "threads": th.get_num_threads()}))


if __name__ == "__main__":
    main()
