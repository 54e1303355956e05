"""conv1 two ways, forward and weight gradient (one thread, 64 rows, frames in 4x4 blocks,
channels-last as the learner feeds them): oneDNN's convolution as the learner runs it, against
one GEMM (torch.addmm, MKL) on im2col columns built beforehand, for the first convolutions of
1, 2 and 3 encoders side by side (the actor; both critics; the three targets). Prints ms per
call and the cost of building the columns with torch ops. Checks that both give the same output.
`.venv/bin/python bench/probes/conv1_gemm.py` (nothing else running; compare within one run).
"""
import torch, time, torch.nn.functional as F
torch.set_num_threads(1)
B=64
x8 = torch.randint(0,255,(B,1,80,100),dtype=torch.uint8)
xb = F.pixel_unshuffle(x8,4).contiguous(memory_format=torch.channels_last).float()/255  # [B,16,20,25] CL
def t(f, n=30):
    for _ in range(5): f()
    s=time.perf_counter()
    for _ in range(n): f()
    return (time.perf_counter()-s)/n*1e3
for k in (1,2,3):
    w = (torch.randn(8*k,16,2,2)*.1); b=torch.zeros(8*k)
    fwd = t(lambda: F.conv2d(xb,w,b))
    # im2col: [B,19,24,64]
    cols = torch.cat([xb[:,:,dy:dy+19,dx:dx+24] for dy in (0,1) for dx in (0,1)],1)  # [B,64,19,24]
    colsm = cols.permute(0,2,3,1).reshape(-1,64).contiguous()
    wm = torch.cat([w[:,:,dy,dx] for dy in (0,1) for dx in (0,1)],1)  # [8k,64]
    ref = F.conv2d(xb,w,b).permute(0,2,3,1).reshape(-1,8*k)
    got = torch.addmm(b, colsm, wm.t())
    assert torch.allclose(ref,got,atol=1e-4), (ref-got).abs().max()
    gemm = t(lambda: torch.addmm(b, colsm, wm.t()))
    mk = t(lambda: torch.cat([xb[:,:,dy:dy+19,dx:dx+24] for dy in (0,1) for dx in (0,1)],1).permute(0,2,3,1).reshape(-1,64).contiguous())
    # weight grad
    wg = w.clone().requires_grad_(True)
    go = torch.randn(B,8*k,19,24).contiguous(memory_format=torch.channels_last)
    def bwd():
        out = F.conv2d(xb,wg,b); torch.autograd.grad(out,[wg],go)
    bw = t(bwd)-fwd
    gom = go.permute(0,2,3,1).reshape(-1,8*k)
    gb = t(lambda: gom.t().mm(colsm))
    print(f"k={k}: oneDNN fwd {fwd:.2f} ms, wgrad {bw:.2f} ms | gemm fwd {gemm:.2f} ms, wgrad {gb:.2f} ms, im2col build {mk:.2f} ms (torch ops)")
