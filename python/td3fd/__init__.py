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
"""

import gymnasium

from ._native import ACTION_DIM, DEPTH_HEIGHT, DEPTH_WIDTH, STATE_DIM, load_demos
from .envs import ExpertPolicy, Td3fdEnv, Td3fdVectorEnv

__all__ = ["ACTION_DIM", "DEPTH_HEIGHT", "DEPTH_WIDTH", "STATE_DIM", "ExpertPolicy", "Td3fdEnv", "Td3fdVectorEnv", "load_demos", "WORLDS"]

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
