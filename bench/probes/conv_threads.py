"""Does this machine's second core help a convolution update, and in which form?

The SPEC §4 encoder's two convolutions, forward and backward, on a batch of 128 depth frames,
for 8 s each: on one thread; split into two batches of 64 on two Python threads (torch releases
the GIL; each thread one intra-op thread; gradients summed, the same step); on libtorch's own two
intra-op threads. Run with the project venv: `.venv/bin/python bench/probes/conv_threads.py`
(twice at once, `& ... & wait`, to see whether two processes slow each other).
"""
import torch, time, threading
torch.set_num_threads(1)
w = torch.nn.Conv2d(1, 32, 5, stride=2); w2 = torch.nn.Conv2d(32, 64, 3, stride=2)
def step(x):
    y = w2(torch.relu(w(x))); return torch.autograd.grad(y.sum(), list(w.parameters()) + list(w2.parameters()))
full = torch.randn(128, 1, 80, 100); halves = full.split(64)
def run(name, fn):
    t = time.time(); n = 0
    while time.time() - t < 8: fn(); n += 1
    print(f"{name}: {n / (time.time() - t):.2f} updates/s")
run("1 thread, batch 128", lambda: step(full))
def two():
    out = [None, None]
    def h(i): out[i] = step(halves[i])
    ts = [threading.Thread(target=h, args=(i,)) for i in range(2)]
    [t.start() for t in ts]; [t.join() for t in ts]
    return [a + b for a, b in zip(*out)]
run("2 threads x batch 64", two)
torch.set_num_threads(2)
run("intra-op 2 threads, batch 128", lambda: step(full))
