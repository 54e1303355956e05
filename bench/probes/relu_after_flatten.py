"""Where the third convolution's ReLU goes: on its channels-last output, as the learner had it,
or after the flatten that feeds the fully connected layer (the same values: ReLU is elementwise).

On channels-last maps the flatten copies the maps into (channel, row, column) order, so the
gradient reaching the ReLU's backward (`threshold_backward`) is in the other memory order than
its output, and ATen's elementwise loop then strides across memory (bench/probes/convs.py: 30×
slower than matching orders at conv1's size). After the flatten both are plain rows. Times the
encoders' forward and backward (k = 1, 2 side by side, 64 rows, one thread, frames in blocks,
channels-last), the two forms in turn, and checks that they give the same features and
gradients. `.venv/bin/python bench/probes/relu_after_flatten.py` (nothing else running).
"""
import time
import torch
import torch.nn.functional as F

torch.set_num_threads(1)
torch.manual_seed(0)
B = 64


def run(k, after_flatten, xb, p, g):
    c1 = torch.relu(F.conv2d(xb, p["w1"], p["b1"]))
    c2 = torch.relu(F.conv2d(c1, p["w2"], p["b2"], stride=2, groups=k))
    c3 = F.conv2d(c2, p["w3"], p["b3"], groups=k)
    if after_flatten:
        y = torch.relu(c3.reshape(B, k, 864)).transpose(0, 1)
    else:
        y = torch.relu(c3).reshape(B, k, 864).transpose(0, 1)
    f = torch.relu(torch.baddbmm(p["bf"].unsqueeze(1), y, p["wf"].transpose(1, 2)))
    return f, torch.autograd.grad(f, list(p.values()), g)


for k in (1, 2):
    xb = F.pixel_unshuffle(torch.randint(0, 255, (B, 1, 80, 100), dtype=torch.uint8), 4).contiguous(memory_format=torch.channels_last).float() / 255
    p = dict(w1=torch.randn(8 * k, 16, 2, 2) * .1, b1=torch.zeros(8 * k), w2=torch.randn(8 * k, 8, 4, 4) * .1, b2=torch.zeros(8 * k),
             w3=torch.randn(16 * k, 8, 3, 3) * .1, b3=torch.randn(16 * k) * .1, wf=torch.randn(k, 16, 864) * .03, bf=torch.zeros(k, 16))
    p = {n: v.requires_grad_(True) for n, v in p.items()}
    g = torch.randn(k, B, 16)
    (fa, ga), (fb, gb) = run(k, False, xb, p, g), run(k, True, xb, p, g)
    assert torch.equal(fa, fb) and all(torch.allclose(a, b, rtol=1e-4, atol=1e-6) for a, b in zip(ga, gb)), "the two forms differ"
    times = {False: [], True: []}
    for _ in range(5):
        for form in (False, True):
            for _ in range(3):
                run(k, form, xb, p, g)
            start = time.perf_counter()
            for _ in range(20):
                run(k, form, xb, p, g)
            times[form].append((time.perf_counter() - start) / 20 * 1e3)
    print(f"k={k}: ReLU on the maps {' '.join(f'{t:.2f}' for t in times[False])} ms, after the flatten {' '.join(f'{t:.2f}' for t in times[True])} ms (forward + backward, 5 rounds in turn)")
