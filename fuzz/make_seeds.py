#!/usr/bin/env python3
"""Writes the seed corpora of the fuzz targets that take files td3fd itself writes.

    .venv/bin/python fuzz/make_seeds.py --td3fd target/release/td3fd --run RUN_DIR

RUN_DIR is a finished `td3fd train` run (any budget: its checkpoint and policy file are the
seeds, e.g. `td3fd train --quick --set imitation_updates=20 --set total_timesteps=200
--set checkpoint_interval=10 --demo-episodes 1 --eval-episodes 1 --actors 1 --run-dir RUN_DIR`).
Scenes come from `td3fd export-scene`, demonstrations from `td3fd record-demos` (cut to two
transitions), the cluster file from deploy/; the batch layouts are built here from their
documented formats (replay_client::shm, td3fd.proto). Seeds that take a mode byte (arena,
scene) get it prepended as the target reads it.
"""

import argparse
import json
import pathlib
import struct
import subprocess
import tempfile

import numpy as np
from safetensors.numpy import load_file, save_file

FUZZ = pathlib.Path(__file__).resolve().parent
REPO = FUZZ.parent
FRAME = 100 * 80
STATE, ACTION = 6, 3


def write(target, name, data):
    d = FUZZ / "seeds" / target
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(data)
    print(f"seeds/{target}/{name}: {len(data)} bytes")


def varint(v):
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def field(number, wire, payload):
    key = varint(number << 3 | wire)
    if wire == 2:
        return key + varint(len(payload)) + payload
    return key + payload


def packed_floats(number, values):
    return field(number, 2, struct.pack(f"<{len(values)}f", *values))


def observation(value):
    return field(1, 2, bytes([value]) * FRAME) + field(2, 0, varint(100)) + field(3, 0, varint(80)) + packed_floats(4, [0.1] * STATE)


def insert_request():
    """Two chained transitions of one episode, as an actor sends them."""
    first = field(1, 2, observation(1)) + packed_floats(2, [0.5, 0.0, -0.5]) + field(3, 5, struct.pack("<f", -0.1)) + field(4, 2, observation(2))
    second = packed_floats(2, [0.5, 0.0, -0.5]) + field(3, 5, struct.pack("<f", 1.0)) + field(4, 2, observation(3)) + field(5, 0, varint(1)) + field(8, 0, varint(1))
    return field(1, 2, b"seed-actor") + field(2, 0, varint(1)) + field(3, 2, first) + field(3, 2, second) + field(4, 0, varint(1)) + field(5, 0, varint(7))


def shm_batch():
    """The iceoryx2 batch layout (replay_client::shm) with two inline, chained frames."""
    actor = b"seed-actor"
    pad = lambda b: b + bytes(-len(b) % 8)
    header = b"TDSH" + struct.pack("<HHIHHQQQ", 3, len(actor), 2, 0, 0, 1, 1, 7) + pad(actor)
    floats = lambda reward: struct.pack(f"<{2 * STATE + ACTION + 1}f", *([0.1] * STATE + [0.5, 0.0, -0.5] + [reward] + [0.2] * STATE))
    first = bytes([0, 0, 0, 0]) + floats(-0.1) + bytes([2]) * FRAME + bytes([1]) * FRAME
    second = bytes([8 | 1, 0, 0, 0]) + floats(1.0) + bytes([3]) * FRAME
    return header + first + second


def arena_header(slots):
    return b"TDFA" + struct.pack("<III", 1, FRAME, slots) + bytes(48)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--td3fd", required=True, help="the td3fd binary")
    ap.add_argument("--run", required=True, type=pathlib.Path, help="a finished td3fd train run directory")
    a = ap.parse_args()

    write("insert_request", "two-chained-transitions", insert_request())
    write("shm_batch", "two-inline-chained-frames", shm_batch())
    write("arena", "one-slot-sized", b"\x01" + arena_header(1))
    write("arena", "two-slots-unsized", b"\x00" + arena_header(2))
    write("config", "deploy-td3fd.toml", (REPO / "deploy" / "td3fd.toml").read_bytes())
    write("policy_weights", "trained", (a.run / "policy.safetensors").read_bytes())
    write("checkpoint", "trained", (a.run / "checkpoints" / "learner.safetensors").read_bytes())
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        for world, ext, mode in [("world1", "toml", b"\x00"), ("rocks", "json", b"\x01")]:
            out = tmp / f"{world}.{ext}"
            subprocess.run([a.td3fd, "export-scene", "--world", world, "--out", str(out)], check=True, capture_output=True)
            write("scene", f"{world}-{ext}", mode + out.read_bytes())
        demos = tmp / "demos.safetensors"
        subprocess.run([a.td3fd, "record-demos", "--episodes", "1", "--out", str(demos)], check=True, capture_output=True)
        tensors = load_file(str(demos))
        with open(demos, "rb") as f:
            (n,) = struct.unpack("<Q", f.read(8))
            metadata = json.loads(f.read(n)).get("__metadata__", {})
        cut = {k: np.ascontiguousarray(v[:2]) for k, v in tensors.items()}
        cut["terminated"][1] = 1
        metadata["transitions"] = "2"
        small = tmp / "small.safetensors"
        save_file(cut, str(small), metadata=metadata)
        write("demos", "two-transitions", small.read_bytes())


if __name__ == "__main__":
    main()
