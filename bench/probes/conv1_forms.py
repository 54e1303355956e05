"""The encoder's first convolution in two equal forms, forward alone and forward + backward.

SPEC §4's encoder stack for k encoders side by side (k = 3: the target networks on s', 2: the
critics, 1: the actor), batch 128, one thread: conv1 as the plain 8x8 stride-4 convolution over
one channel, or as a 2x2 stride-1 convolution over 4x4 pixel blocks (`pixel_unshuffle`, weight
rearranged; checked equal first), each also in channels-last memory. Run with the project venv:
`.venv/bin/python bench/probes/conv1_forms.py` (nothing else running).
"""
import torch, time, sys
import torch.nn.functional as F
torch.set_num_threads(1)
torch.manual_seed(0)
B = 128
def params(k):
    p = dict(w1=torch.randn(8*k,1,8,8)*.1, b1=torch.zeros(8*k), w2=torch.randn(8*k,8,4,4)*.1, b2=torch.zeros(8*k),
             w3=torch.randn(16*k,8,3,3)*.1, b3=torch.zeros(16*k), wf=torch.randn(k,16,864)*.03, bf=torch.zeros(k,16))
    for v in p.values(): v.requires_grad_(True)
    return p
def conv1_plain(x, p): return F.conv2d(x, p['w1'], p['b1'], stride=4)
def conv1_s2d(x, p):
    # x [B,1,80,100] -> [B,16,20,25]; channel c = dy*4+dx ; w1 [o,1,8,8] -> [o,16,2,2]: w'[o,dy*4+dx,ky,kx] = w[o,0,ky*4+dy,kx*4+dx]
    xs = F.pixel_unshuffle(x, 4)
    o = p['w1'].shape[0]
    w = p['w1'].reshape(o, 2, 4, 2, 4).permute(0, 2, 4, 1, 3).reshape(o, 16, 2, 2)
    return F.conv2d(xs, w, p['b1'], stride=1)
def enc(x, p, k, c1, cl=False):
    if cl: x = x.contiguous(memory_format=torch.channels_last)
    y = torch.relu(c1(x, p))
    y = torch.relu(F.conv2d(y, p['w2'], p['b2'], stride=2, groups=k))
    y = torch.relu(F.conv2d(y, p['w3'], p['b3'], stride=1, groups=k))
    y = y.reshape(B, k, 864).transpose(0, 1)
    return torch.relu(torch.baddbmm(p['bf'].unsqueeze(1), y, p['wf'].transpose(1, 2)))
x = torch.randint(0, 255, (B,1,80,100), dtype=torch.uint8).float() / 255
# equality check
p = params(2)
a = enc(x, p, 2, conv1_plain); b = enc(x, p, 2, conv1_s2d)
print("max diff s2d vs plain", (a-b).abs().max().item())
ga = torch.autograd.grad(a.sum(), [p['w1']])[0]; gb = torch.autograd.grad(b.sum(), [p['w1']])[0]
print("grad diff", (ga-gb).abs().max().item(), ga.abs().max().item())
def bench(name, fn, secs=4):
    for _ in range(3): fn()
    t = time.time(); n = 0
    while time.time() - t < secs: fn(); n += 1
    dt = (time.time() - t) / n * 1000
    print(f"{name:50s} {dt:7.2f} ms"); return dt
for k in (3, 2, 1):
    p = params(k)
    for c1name, c1 in (("plain", conv1_plain), ("s2d", conv1_s2d)):
        for cl in (False, True):
            bench(f"k={k} fwd nograd {c1name} cl={cl}", lambda: torch.no_grad()(lambda: enc(x, p, k, c1, cl))())
            bench(f"k={k} fwd+bwd {c1name} cl={cl}", lambda: torch.autograd.grad(enc(x, p, k, c1, cl).sum(), list(p.values())))
