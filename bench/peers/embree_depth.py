"""Depth frames per second with Embree (PyPI `embreex`), the peer of `cargo bench -p sim --bench depth`.

Reads the scene mesh (OBJ) and camera rays that the Rust bench wrote, renders every pose on one
core, and prints one JSON line: frames per second, rays per second, and the depth of every pixel
(so the Rust side can check that both renderers saw the same scene).

    python bench/peers/embree_depth.py SCENE.obj POSES.json OUT_DEPTH.npy
"""

import json
import os
import sys
import time

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh


def load_obj(path):
    vertices, faces = [], []
    with open(path) as f:
        for line in f:
            if line.startswith("v "):
                vertices.append([float(x) for x in line.split()[1:4]])
            elif line.startswith("f "):
                faces.append([int(x) - 1 for x in line.split()[1:4]])
    return np.asarray(vertices, dtype=np.float32), np.asarray(faces, dtype=np.int32)


def main():
    obj, poses_path, out_path = sys.argv[1:4]
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core, like the Rust side
    vertices, faces = load_obj(obj)
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene, vertices[faces])
    poses = json.load(open(poses_path))
    # Pixel directions at unit depth in the camera frame (x forward, y left, z up), as in sim::camera.
    w, h, max_range = poses["width"], poses["height"], poses["max_range"]
    focal = (w / 2) / np.tan(np.radians(poses["hfov_deg"]) / 2)
    xs = (np.arange(w) + 0.5 - w / 2) / focal
    ys = (h / 2 - (np.arange(h) + 0.5)) / focal
    X, Y = np.meshgrid(xs, ys)
    frames = []
    for p in poses["poses"]:
        yaw = p["yaw"]
        s, c = np.sin(yaw), np.cos(yaw)
        d = np.stack([c + X * s, s - X * c, Y], axis=-1).reshape(-1, 3).astype(np.float32)
        o = np.tile(np.asarray(p["eye"], dtype=np.float32), (d.shape[0], 1))
        frames.append((o, d))
    # Warm up, then time every pose (rays built beforehand, as the Rust side builds them once).
    scene.run(frames[0][0], frames[0][1], query="DISTANCE")
    depth = np.empty((len(frames), h, w), dtype=np.float32)
    start = time.perf_counter()
    for k, (o, d) in enumerate(frames):
        t = scene.run(o, d, query="DISTANCE")
        depth[k] = np.minimum(t, max_range).reshape(h, w)
    elapsed = time.perf_counter() - start
    np.save(out_path, depth)
    n = len(frames)
    print(json.dumps({"frames": n, "seconds": elapsed, "frames_per_second": n / elapsed,
                      "rays_per_second": n * w * h / elapsed, "triangles": int(len(faces))}))


if __name__ == "__main__":
    main()
