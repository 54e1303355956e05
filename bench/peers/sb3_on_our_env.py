"""Stable-Baselines3's TD3 trained on td3fd's Gymnasium environment (``td3fd/World1-v0``) with the
budget and settings of our cluster's TD3 baseline, then evaluated as ``td3fd eval`` evaluates:
the noiseless policy over the same 50 episodes (seeds 10000, 10001, …) of world1.

    python bench/peers/sb3_on_our_env.py [--timesteps 50000] [--seed 0] [--threads 2]

Same as our ``td3`` run (``td3fd train --set algorithm=td3``): the network of SPEC §4 (the
encoder classes of ``sb3_td3.py``: a depth CNN per network, twin critics each on its own
encoder), 50 000 environment steps with one update each after 1 000 uniformly random ones,
batch 128, Adam 3e-4, τ 0.005, γ 0.99, policy delay 2, target noise 0.2 clipped at 0.5,
Gaussian exploration σ 0.1, a 50 000-transition buffer. What differs is SB3's own loop: one
environment stepped between updates on one process (ours: 2 actors × 4 environments beside
the learner). Prints one JSON object.
"""

import argparse
import json
import os
import sys
import time

import gymnasium
import numpy as np
import torch as th
import stable_baselines3
from stable_baselines3 import TD3
from stable_baselines3.common.noise import NormalActionNoise

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from sb3_td3 import DepthStateExtractor, TwinEncoderPolicy  # noqa: E402

import td3fd  # noqa: E402,F401  (registers the environments)


class ChannelFirstDepth(gymnasium.ObservationWrapper):
    """The depth image as SB3's image convention wants it: (1, 80, 100)."""

    def __init__(self, env):
        super().__init__(env)
        depth = env.observation_space["depth"]
        self.observation_space = gymnasium.spaces.Dict(
            {"depth": gymnasium.spaces.Box(0, 255, (1,) + depth.shape, np.uint8), "state": env.observation_space["state"]}
        )

    def observation(self, observation):
        return {"depth": observation["depth"][None], "state": observation["state"]}


def evaluate(model, episodes, first_seed=10000):
    env = ChannelFirstDepth(gymnasium.make("td3fd/World1-v0"))
    outcomes, returns = [], []
    for k in range(episodes):
        obs, _ = env.reset(options={"episode_seed": first_seed + k})
        done, total = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = env.step(action)
            total += reward
            done = terminated or truncated
        outcomes.append(info["outcome"])
        returns.append(total)
    return {
        "episodes": episodes,
        "success_rate": outcomes.count("success") / episodes,
        "crash_rate": outcomes.count("crash") / episodes,
        "timeout_rate": outcomes.count("timeout") / episodes,
        "average_reward": float(np.mean(returns)),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--timesteps", type=int, default=50_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--eval-episodes", type=int, default=50)
    a = ap.parse_args()
    th.set_num_threads(a.threads)
    env = ChannelFirstDepth(gymnasium.make("td3fd/World1-v0"))
    model = TD3(
        TwinEncoderPolicy,
        env,
        buffer_size=50_000,
        learning_starts=1_000,
        batch_size=128,
        learning_rate=3e-4,
        tau=0.005,
        gamma=0.99,
        train_freq=1,
        gradient_steps=1,
        policy_delay=2,
        target_policy_noise=0.2,
        target_noise_clip=0.5,
        action_noise=NormalActionNoise(np.zeros(3), 0.1 * np.ones(3)),
        device="cpu",
        seed=a.seed,
        policy_kwargs=dict(features_extractor_class=DepthStateExtractor, net_arch=[64, 64], share_features_extractor=False),
    )
    start = time.perf_counter()
    model.learn(total_timesteps=a.timesteps)
    train_s = time.perf_counter() - start
    start = time.perf_counter()
    report = evaluate(model, a.eval_episodes)
    print(
        json.dumps(
            {
                "timesteps": a.timesteps,
                "seed": a.seed,
                "train_seconds": train_s,
                "updates": int(model._n_updates),
                "updates_per_second": model._n_updates / train_s,
                "eval_seconds": time.perf_counter() - start,
                "final_world1": report,
                "torch": th.__version__,
                "sb3": stable_baselines3.__version__,
                "threads": th.get_num_threads(),
            }
        )
    )


if __name__ == "__main__":
    main()
