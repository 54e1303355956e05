"""The td3fd simulator for Python.

    import gymnasium, td3fd
    env = gymnasium.make("td3fd/World1-v0")
    observation, info = env.reset(seed=0)

Environments (one per built-in world, and one from a scene file):
``td3fd/World1-v0``, ``td3fd/World2-v0``, ``td3fd/Rocks-v0``, ``td3fd/Neighborhood-v0`` (the
paper's), ``td3fd/Forest-v0``, ``td3fd/Walls-v0``, ``td3fd/Poles-v0`` (obstacles above the ceiling),
``td3fd/Scene-v0`` (``gymnasium.make("td3fd/Scene-v0", scene="my.toml")``). Each has a native
vectorised form: ``gymnasium.make_vec("td3fd/World1-v0", num_envs=16)`` steps all of them in
Rust with the GIL released. ``td3fd.ExpertPolicy(env)`` is the classical planner that records
demonstrations; ``td3fd.load_demos(path)`` reads a demonstration file as NumPy arrays.
``td3fd.export_onnx(weights, "policy.onnx")`` writes a trained policy as an ONNX model (and its
card, ``policy.json``) for ONNX Runtime on the drone; its ``depth`` input is in metres, which
``td3fd.depth_to_metres(observation["depth"])`` gives from a simulator frame.
"""

import json

import gymnasium
import numpy as np

from . import _native
from ._native import ACTION_DIM, DEPTH_HEIGHT, DEPTH_MAX_RANGE, DEPTH_WIDTH, STATE_DIM, load_demos
from .envs import ExpertPolicy, Td3fdEnv, Td3fdVectorEnv

__all__ = [
    "ACTION_DIM",
    "DEPTH_HEIGHT",
    "DEPTH_MAX_RANGE",
    "DEPTH_WIDTH",
    "STATE_DIM",
    "ExpertPolicy",
    "Td3fdEnv",
    "Td3fdVectorEnv",
    "depth_to_metres",
    "export_onnx",
    "load_demos",
    "WORLDS",
]


def export_onnx(weights, onnx, rl_actor_only=False):
    """Writes the policy file ``weights`` as an ONNX model (opset 17) at ``onnx`` and its card
    beside it (``.json``); returns the card (inputs, outputs, units) as a dict."""
    return json.loads(_native.export_onnx(str(weights), str(onnx), rl_actor_only))


def depth_to_metres(depth):
    """A simulator depth frame (u8, 255 = nearest, 0 = nothing within range) in metres, NaN
    where nothing is within range: what the exported model's ``depth`` input takes."""
    p = np.asarray(depth, dtype=np.float32)
    return np.where(p > 0, (1.0 - p / 255.0) * DEPTH_MAX_RANGE, np.nan).astype(np.float32)

#: Gymnasium id → built-in world.
WORLDS = {
    "td3fd/World1-v0": "world1",
    "td3fd/World2-v0": "world2",
    "td3fd/Rocks-v0": "rocks",
    "td3fd/Neighborhood-v0": "neighborhood",
    "td3fd/Forest-v0": "forest",
    "td3fd/Walls-v0": "walls",
    "td3fd/Poles-v0": "poles",
}

for _id, _world in WORLDS.items():
    if _id not in gymnasium.registry:
        gymnasium.register(id=_id, entry_point="td3fd.envs:Td3fdEnv", vector_entry_point="td3fd.envs:Td3fdVectorEnv", kwargs={"world": _world})
if "td3fd/Scene-v0" not in gymnasium.registry:
    gymnasium.register(id="td3fd/Scene-v0", entry_point="td3fd.envs:Td3fdEnv", vector_entry_point="td3fd.envs:Td3fdVectorEnv")
