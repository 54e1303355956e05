"""Checks an installed td3fd package: Gymnasium's env_checker on every environment, seeding,
the expert, the native vector environment, a demonstration file read as NumPy arrays, and the
same file exported as a Minari dataset that Minari loads (and its CLI shows) and that holds the
demonstrations exactly.

    MINARI_DATASETS_PATH=DIR python python/tests/check_package.py SCENE_FILE DEMOS_FILE POLICY_FILE OUT_DIR

It also exports POLICY_FILE as an ONNX model into OUT_DIR (td3fd/tests/onnx_export.rs runs such
models in ONNX Runtime) and checks that depth_to_metres gives the metres the model's input takes.

Prints one JSON object (what it checked and measured) for the caller to compare; exits non-zero
on the first failed check. `cargo test -p tests --test python_package` runs it in a clean venv.
"""

import json
import os
import subprocess
import sys
import warnings

import gymnasium
import numpy as np
from gymnasium.utils.env_checker import check_env

import td3fd

scene, demos_path, policy_path, out_dir = sys.argv[1:5]
report = {"check_env": {}}

for env_id in list(td3fd.WORLDS) + ["td3fd/Scene-v0"]:
    kwargs = {"scene": scene} if env_id == "td3fd/Scene-v0" else {}
    env = gymnasium.make(env_id, **kwargs)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=False)
    # The only warnings allowed: the state vector's unbounded Box (it is normalised, not bounded).
    other = [str(w.message) for w in caught if "infinity" not in str(w.message)]
    assert not other, f"{env_id}: {other}"
    report["check_env"][env_id] = "passed"
    assert env.observation_space["depth"].shape == (80, 100) and env.action_space.shape == (3,)
    frame = env.unwrapped.render()
    assert frame.shape == (80, 100) and frame.dtype == np.uint8, (frame.shape, frame.dtype)
    env.close()

# Seeding the Gymnasium way: the same seed, the same episode.
env = gymnasium.make("td3fd/World1-v0")
a, _ = env.reset(seed=7)
b, _ = env.reset(seed=7)
assert np.array_equal(a["depth"], b["depth"]) and np.array_equal(a["state"], b["state"])
c, _ = env.reset(seed=8)
assert not np.array_equal(a["state"], c["state"]), "another seed, another goal"

# The expert flies an episode to its end.
obs, info = env.reset(seed=3)
expert = td3fd.ExpertPolicy(env)
done, steps, total = False, 0, 0.0
while not done:
    obs, reward, terminated, truncated, info = env.step(expert(obs))
    total += reward
    steps += 1
    done = terminated or truncated
report["expert"] = {"outcome": info["outcome"], "steps": steps, "return": total}

# Stepping a finished episode is an error, not a crash.
try:
    env.step([0.0, 0.0, 0.0])
    raise AssertionError("a step after the end was accepted")
except RuntimeError:
    pass

# Domain randomisation: the same seed, the same noisy episode; another camera than the plain one;
# an unknown or out-of-range switch is refused by name.
noisy = gymnasium.make("td3fd/World1-v0", randomisation={"depth_noise": 0.05, "depth_dropout": 0.1, "takeoff_offset": 2.0})
x, _ = noisy.reset(seed=7)
y, _ = noisy.reset(seed=7)
assert np.array_equal(x["depth"], y["depth"]), "randomisation is seeded"
assert not np.array_equal(x["depth"], a["depth"]), "the randomised camera differs from the plain one"
for bad, named in [({"depth_nose": 0.1}, "depth_nose"), ({"depth_noise": 2.0}, "depth_noise")]:
    try:
        gymnasium.make("td3fd/World1-v0", randomisation=bad)
        raise AssertionError(f"{bad} was accepted")
    except ValueError as e:
        assert named in str(e), e
report["randomisation"] = "passed"

# The native vector environment: stacked observations, next-step autoreset.
vec = gymnasium.make_vec("td3fd/World1-v0", num_envs=4, vectorization_mode="vector_entry_point")
assert type(vec).__name__ == "Td3fdVectorEnv", type(vec)
obs, _ = vec.reset(seed=1)
assert obs["depth"].shape == (4, 80, 100) and obs["state"].shape == (4, 6)
ended = np.zeros(4, bool)
for _ in range(400):
    obs, reward, terminated, truncated, infos = vec.step(vec.action_space.sample())
    assert reward.shape == (4,) and terminated.dtype == np.bool_
    ended |= terminated | truncated
assert ended.any(), "random flight ends episodes within 400 steps"
report["vector"] = "passed"

# A demonstration file as NumPy arrays.
d = td3fd.load_demos(demos_path)
report["demos"] = {
    "n": int(d["reward"].shape[0]),
    "shapes": {k: list(v.shape) for k, v in d.items() if k != "metadata"},
    "dtypes": {k: str(v.dtype) for k, v in d.items() if k != "metadata"},
    "reward_sum": float(d["reward"].astype(np.float64).sum()),
    "first_action": d["action"][0].tolist(),
    "depth_checksum": int(d["depth"].astype(np.int64).sum()),
    "next_depth_checksum": int(d["next_depth"].astype(np.int64).sum()),
    "terminated": int(d["terminated"].sum()),
    "episodes": sorted(set(d["episode"].tolist())),
}
# The same file as a Minari dataset: loaded by Minari, shown by its CLI, exactly the demonstrations.
import minari

from td3fd import minari_export

with warnings.catch_warnings():
    warnings.simplefilter("ignore")  # Minari's advice to give an author e-mail
    minari_export.export(demos_path, "td3fd/world1/check-v0", world="world1")
dataset = minari.load_dataset("td3fd/world1/check-v0")
assert dataset.total_steps == len(d["reward"]), (dataset.total_steps, len(d["reward"]))
at = 0
for episode in dataset.iterate_episodes():
    n = len(episode.actions)
    rows = slice(at, at + n)
    assert np.array_equal(episode.observations["depth"][:-1], d["depth"][rows]) and np.array_equal(episode.observations["depth"][1:], d["next_depth"][rows])
    assert np.array_equal(episode.observations["state"][:-1], d["state"][rows]) and np.array_equal(episode.observations["state"][1:], d["next_state"][rows])
    assert np.array_equal(episode.actions, d["action"][rows])
    assert np.array_equal(episode.rewards.astype(np.float32), d["reward"][rows])
    assert np.array_equal(episode.terminations, d["terminated"][rows]) and np.array_equal(episode.truncations, d["truncated"][rows])
    at += n
assert at == len(d["reward"])
assert dataset.recover_environment().spec.id == "td3fd/World1-v0"
shown = subprocess.run([os.path.join(os.path.dirname(sys.executable), "minari"), "show", "td3fd/world1/check-v0"], capture_output=True, text=True)
assert shown.returncode == 0 and "Total Episodes" in shown.stdout, shown.stdout + shown.stderr
report["minari"] = {"episodes": dataset.total_episodes, "steps": dataset.total_steps, "exact": True}

# A trained policy as ONNX, from Python; its card; the depth conversion its input expects.
onnx_path = os.path.join(out_dir, "policy.onnx")
card = td3fd.export_onnx(policy_path, onnx_path)
with open(os.path.join(out_dir, "policy.json")) as f:
    assert json.load(f) == card
frame = d["depth"][0]
metres = td3fd.depth_to_metres(frame)
assert metres.dtype == np.float32 and metres.shape == (80, 100)
assert np.array_equal(np.isnan(metres), frame == 0), "no return is NaN"
back = np.where(np.isnan(metres), 0, np.clip(np.round(255 * (1 - metres / td3fd.DEPTH_MAX_RANGE)), 1, 255)).astype(np.uint8)
assert np.array_equal(back, frame), "the model's in-graph encoding gives the frame back"
try:
    td3fd.export_onnx(demos_path, os.path.join(out_dir, "not-a-policy.onnx"))
    raise AssertionError("a demonstration file exported as a policy")
except ValueError as e:
    refused = str(e)
report["onnx"] = {"bytes": os.path.getsize(onnx_path), "inputs": card["inputs"]["depth"]["shape"], "opset": card["opset"], "refused": refused}
print(json.dumps(report))
