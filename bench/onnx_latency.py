"""ONNX Runtime's side of `cargo bench -p td3fd --bench inference`: batch-1 latency of an exported
policy on one CPU thread.

    python bench/onnx_latency.py MODEL OBSERVATIONS CALLS

OBSERVATIONS: safetensors with depth_m [N,1,80,100] and state [N,6]; calls cycle through them.
Prints {"median_us", "p99_us", "calls"} as JSON.
"""

import json
import sys
import time

import numpy as np
import onnxruntime as ort
from safetensors.numpy import load_file

model, observations, calls = sys.argv[1], sys.argv[2], int(sys.argv[3])
options = ort.SessionOptions()
options.intra_op_num_threads = 1
options.inter_op_num_threads = 1
session = ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])
o = load_file(observations)
inputs = [{"depth": o["depth_m"][k : k + 1], "state": o["state"][k : k + 1]} for k in range(len(o["state"]))]
for k in range(200):
    session.run(["action"], inputs[k % len(inputs)])
times = []
for k in range(calls):
    start = time.perf_counter_ns()
    session.run(["action"], inputs[k % len(inputs)])
    times.append(time.perf_counter_ns() - start)
times = np.array(times) / 1000.0
print(json.dumps({"median_us": float(np.median(times)), "p99_us": float(np.percentile(times, 99)), "calls": calls}))
