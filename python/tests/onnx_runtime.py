"""Runs an exported td3fd policy in ONNX Runtime, for td3fd/tests/onnx_export.rs.

    onnx_runtime.py parity MODEL CASES   CASES: safetensors with depth_m [N,1,80,100], state [N,6],
                                         action [N,3] and command [N,3] from the project's own
                                         inference; prints the largest differences as JSON
    onnx_runtime.py serve MODEL          reads one observation at a time from stdin (80·100
                                         float32 depth in metres, then 6 float32 state) and
                                         writes the 3 float32 of `action` to stdout, until EOF
"""

import json
import sys

import numpy as np
import onnxruntime as ort
from safetensors.numpy import load_file

DEPTH = 80 * 100
STATE = 6


def session(model):
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])


def parity(model, cases):
    s = session(model)
    c = load_file(cases)
    action, command = s.run(["action", "command"], {"depth": c["depth_m"], "state": c["state"]})
    inputs = {i.name: i.shape for i in s.get_inputs()}
    outputs = {o.name: o.shape for o in s.get_outputs()}
    print(json.dumps({
        "rows": int(action.shape[0]),
        "max_abs_action": float(np.abs(action - c["action"]).max()),
        "max_abs_command": float(np.abs(command - c["command"]).max()),
        "inputs": inputs,
        "outputs": outputs,
    }))


def serve(model):
    s = session(model)
    size = 4 * (DEPTH + STATE)
    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    while True:
        data = stdin.read(size)
        if len(data) < size:
            return
        values = np.frombuffer(data, dtype="<f4")
        depth = values[:DEPTH].reshape(1, 1, 80, 100)
        state = values[DEPTH:].reshape(1, STATE)
        (action,) = s.run(["action"], {"depth": depth, "state": state})
        stdout.write(action.astype("<f4").tobytes())
        stdout.flush()


if __name__ == "__main__":
    {"parity": parity, "serve": serve}[sys.argv[1]](*sys.argv[2:])
