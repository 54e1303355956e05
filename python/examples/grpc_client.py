"""A gRPC client in Python, generated from td3fd.proto alone: reads a replay server's stats and
(optionally) a learner's status, and samples a batch of transitions as NumPy arrays.

    pip install grpcio==1.76.0 grpcio-tools==1.76.0 numpy
    python -m grpc_tools.protoc -I proto/proto/td3fd/v1 --python_out=gen --grpc_python_out=gen td3fd.proto
    PYTHONPATH=gen python python/examples/grpc_client.py --replay localhost:50051 [--learner localhost:50052] \\
        [--token TOKEN] [--ca ca.crt [--cert tls.crt --key tls.key]] [--batch-size 32]

The token (``TD3FD_TOKEN`` of the servers) goes as ``authorization: Bearer …`` metadata on every
call; with ``--ca`` the channel is TLS (``--cert``/``--key`` for mTLS: a client role's files as
``td3fd certs`` writes them, e.g. ``tls/operator/``). Prints one JSON object.
`replay-server/tests/tls.rs` runs it over mTLS.
"""

import argparse
import json

import grpc
import numpy as np
# Generated flat (td3fd_pb2, not td3fd.v1.td3fd_pb2), so that it does not clash with the td3fd
# package of python/ when both are installed.
import td3fd_pb2
import td3fd_pb2_grpc


def channel(target, ca=None, cert=None, key=None):
    if ca is None:
        return grpc.insecure_channel(target)
    read = lambda path: open(path, "rb").read() if path else None  # noqa: E731
    return grpc.secure_channel(target, grpc.ssl_channel_credentials(read(ca), read(key), read(cert)))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--replay", required=True, help="host:port of the replay server")
    ap.add_argument("--learner", help="host:port of the learner")
    ap.add_argument("--token", default="")
    ap.add_argument("--ca")
    ap.add_argument("--cert")
    ap.add_argument("--key")
    ap.add_argument("--batch-size", type=int, default=32)
    a = ap.parse_args()
    metadata = [("authorization", f"Bearer {a.token}")] if a.token else []
    out = {}

    replay = td3fd_pb2_grpc.ReplayServiceStub(channel(a.replay, a.ca, a.cert, a.key))
    stats = replay.Stats(td3fd_pb2.StatsRequest(), metadata=metadata, timeout=10)
    out["replay"] = {"size": stats.size, "capacity": stats.capacity, "demos_held": stats.demos_held, "inserts_total": stats.inserts_total}

    # Imitation sampling skips the samples-per-insert limiter (the learner's own calls use it).
    request = td3fd_pb2.SampleRequest(batch_size=a.batch_size, timeout_ms=10_000, imitation=True)
    batch = replay.Sample(request, metadata=metadata, timeout=20)
    n, h, w = batch.batch_size, batch.depth_height, batch.depth_width
    depth = np.frombuffer(batch.depth, np.uint8).reshape(n, h, w)
    state = np.asarray(batch.state, np.float32).reshape(n, -1)
    action = np.asarray(batch.action, np.float32).reshape(n, -1)
    reward = np.asarray(batch.reward, np.float32)
    terminated = np.frombuffer(batch.terminated, np.uint8).astype(bool)
    out["batch"] = {
        "n": int(n),
        "depth": list(depth.shape),
        "state": list(state.shape),
        "action": list(action.shape),
        "reward_sum": float(reward.astype(np.float64).sum()),
        "terminated": int(terminated.sum()),
        "depth_checksum": int(depth.astype(np.int64).sum()),
    }

    if a.learner:
        learner = td3fd_pb2_grpc.LearnerServiceStub(channel(a.learner, a.ca, a.cert, a.key))
        status = learner.Status(td3fd_pb2.StatusRequest(), metadata=metadata, timeout=10)
        out["learner"] = {"phase": status.phase, "algorithm": status.algorithm, "update_step": status.update_step, "policy_version": status.policy_version}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
