"""Reverb 0.14 peer of `cargo bench -p replay-server --bench replay`.

Starts a Reverb server in its own process (uniform sampler, FIFO remover, 50 000 items, no rate
limiting beyond a minimum size of 1), inserts one item per environment step from 1 and from 4
client processes (one 80×100 u8 frame, 6 state floats, 3 action floats), then samples batches of
128 with the Python client over gRPC. Prints one JSON line.

    .venv-peers/bin/python bench/peers/reverb_replay.py
"""

import json
import multiprocessing as mp
import socket
import time

import numpy as np

SECONDS = 5.0


def free_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def serve(port, ready):
    import reverb

    table = reverb.Table(
        name="replay",
        sampler=reverb.selectors.Uniform(),
        remover=reverb.selectors.Fifo(),
        max_size=50_000,
        rate_limiter=reverb.rate_limiters.MinSize(1),
    )
    server = reverb.Server(tables=[table], port=port)
    ready.set()
    server.wait()


def insert(port, out):
    import reverb

    client = reverb.Client(f"localhost:{port}")
    depth = np.random.randint(0, 255, size=(80, 100), dtype=np.uint8)
    state = np.zeros(6, dtype=np.float32)
    action = np.zeros(3, dtype=np.float32)
    n = 0
    start = time.perf_counter()
    with client.trajectory_writer(num_keep_alive_refs=1) as writer:
        while time.perf_counter() - start < SECONDS:
            writer.append({"depth": depth, "state": state, "action": action})
            writer.create_item(
                "replay",
                priority=1.0,
                trajectory={k: writer.history[k][-1] for k in ("depth", "state", "action")},
            )
            n += 1
        writer.flush()
    out.put((n, time.perf_counter() - start))


def insert_rate(port, processes):
    out = mp.Queue()
    procs = [mp.Process(target=insert, args=(port, out)) for _ in range(processes)]
    for p in procs:
        p.start()
    results = [out.get() for _ in procs]
    for p in procs:
        p.join()
    return sum(n for n, _ in results) / max(t for _, t in results)


def sample_rate(port):
    import reverb

    client = reverb.Client(f"localhost:{port}")
    batches = 0
    start = time.perf_counter()
    while time.perf_counter() - start < SECONDS:
        got = sum(1 for _ in client.sample("replay", num_samples=128, emit_timesteps=False))
        assert got == 128
        batches += 1
    return batches / (time.perf_counter() - start)


def main():
    mp.set_start_method("spawn")
    port = free_port()
    ready = mp.Event()
    server = mp.Process(target=serve, args=(port, ready), daemon=True)
    server.start()
    ready.wait(60)
    time.sleep(1.0)
    result = {
        "peer": "reverb 0.14",
        "insert_items_per_second_1_process": round(insert_rate(port, 1)),
        "insert_items_per_second_4_processes": round(insert_rate(port, 4)),
        "sample_batches_of_128_per_second": round(sample_rate(port), 1),
    }
    server.terminate()
    print(json.dumps(result))


if __name__ == "__main__":
    main()
