"""Environment steps per second from Python: td3fd's Gymnasium environment (one, and the native
vector environment) against pybullet's `getCameraImage` depth rendering at 100 x 80 (what
gym-pybullet-drones renders with), in the same scene, each on one pinned core.

    python bench/peers/python_env.py SCENE_OBJ [--seconds S] [--num-envs N]

SCENE_OBJ is world1 as a mesh (`td3fd export-scene --world world1 --out x.toml --obj x.obj`):
pybullet loads it as one static mesh; its camera flies the same kind of path our UAV flies
(forward at take-off altitude, turning), one `stepSimulation` and one depth image per step.
The vector environment is also measured on every core first (its threads), then everything on
one pinned core. Prints one JSON object.
"""

import argparse
import json
import math
import os
import time

import gymnasium
import numpy as np

import td3fd  # noqa: F401  (registers the environments)


def timed(seconds, step):
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        steps += step()
    return steps / (time.perf_counter() - start)


def td3fd_single(seconds):
    env = gymnasium.make("td3fd/World1-v0")
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def step():
        action = rng.uniform(-1, 1, 3).astype(np.float32)
        action[0] = 0.6  # mostly forward, as a policy flies
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
        return 1

    return timed(seconds, step)


def td3fd_vector(seconds, n, threads=None):
    env = gymnasium.make_vec("td3fd/World1-v0", num_envs=n, vectorization_mode="vector_entry_point", threads=threads)
    env.reset(seed=0)
    rng = np.random.default_rng(0)

    def step():
        actions = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
        actions[:, 0] = 0.6
        env.step(actions)
        return n

    return timed(seconds, step)


def pybullet_depth(seconds, obj):
    import pybullet as p

    client = p.connect(p.DIRECT)
    shape = p.createCollisionShape(p.GEOM_MESH, fileName=obj, flags=p.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=client)
    visual = p.createVisualShape(p.GEOM_MESH, fileName=obj, physicsClientId=client)
    p.createMultiBody(0, shape, visual, physicsClientId=client)
    # A drone's body, as gym-pybullet-drones has one in the scene; the camera rides on it.
    body = p.createMultiBody(0.027, p.createCollisionShape(p.GEOM_SPHERE, radius=0.1, physicsClientId=client), basePosition=[0, 0, 2], physicsClientId=client)
    p.setGravity(0, 0, 0, physicsClientId=client)
    # Our camera: 100 x 80, 90 degrees horizontal field of view, 0.1 to 20 m.
    fov_v = math.degrees(2 * math.atan(math.tan(math.radians(45)) * 80 / 100))
    projection = p.computeProjectionMatrixFOV(fov_v, 100 / 80, 0.1, 20.0, physicsClientId=client)
    state = {"k": 0}

    def step():
        k = state["k"]
        state["k"] += 1
        t = (k % 600) * 0.1
        yaw = 0.3 * math.sin(t * 0.5)
        x, y, z = 1.5 * t * math.cos(yaw), 1.5 * t * math.sin(yaw), 2.0
        p.resetBasePositionAndOrientation(body, [x, y, z], p.getQuaternionFromEuler([0, 0, yaw]), physicsClientId=client)
        p.stepSimulation(physicsClientId=client)
        view = p.computeViewMatrix([x, y, z], [x + math.cos(yaw), y + math.sin(yaw), z], [0, 0, 1], physicsClientId=client)
        _, _, _, depth, _ = p.getCameraImage(100, 80, view, projection, renderer=p.ER_TINY_RENDERER, physicsClientId=client)
        assert np.asarray(depth).size == 8000
        return 1

    return timed(seconds, step)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("obj")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--num-envs", type=int, default=16)
    a = ap.parse_args()
    cores = len(os.sched_getaffinity(0))
    vector_all = td3fd_vector(a.seconds, a.num_envs)
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    single = td3fd_single(a.seconds)
    vector = td3fd_vector(a.seconds, a.num_envs, threads=1)
    bullet = pybullet_depth(a.seconds, a.obj)
    print(
        json.dumps(
            {
                "td3fd_python_steps_per_second": single,
                "td3fd_python_vector_steps_per_second": vector,
                "num_envs": a.num_envs,
                "td3fd_python_vector_all_cores_steps_per_second": vector_all,
                "cores": cores,
                "pybullet_depth_steps_per_second": bullet,
                "ratio_single": single / bullet,
                "ratio_vector": vector / bullet,
            }
        )
    )


if __name__ == "__main__":
    main()
