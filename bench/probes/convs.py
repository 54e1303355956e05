"""The second and third convolutions of 1, 2 and 3 encoders side by side (grouped, as the
learner runs them), forward and backward, one thread, 64 rows, channels-last: ms per call and
GFLOP/s; then ReLU's backward (`threshold_backward`) with the gradient and the output in the
same memory format and in different ones.
`.venv/bin/python bench/probes/convs.py` (nothing else running; compare within one run).
"""
import torch, time, torch.nn.functional as F
torch.set_num_threads(1)
B=64
def t(f, n=40):
    for _ in range(5): f()
    s=time.perf_counter()
    for _ in range(n): f()
    return (time.perf_counter()-s)/n*1e3
for k in (1,2,3):
    x1 = torch.relu(torch.randn(B,8*k,19,24)).contiguous(memory_format=torch.channels_last)
    w2=torch.randn(8*k,8,4,4)*.1; b2=torch.zeros(8*k)
    x2 = torch.relu(F.conv2d(x1,w2,b2,stride=2,groups=k))
    w3=torch.randn(16*k,8,3,3)*.1; b3=torch.zeros(16*k)
    f2=t(lambda: F.conv2d(x1,w2,b2,stride=2,groups=k)); f3=t(lambda: F.conv2d(x2,w3,b3,groups=k))
    mac2=B*88*128*8*k; mac3=B*54*72*16*k
    x1g=x1.clone().requires_grad_(True); w2g=w2.clone().requires_grad_(True)
    go2=torch.randn_like(F.conv2d(x1,w2,b2,stride=2,groups=k))
    bw2=t(lambda: torch.autograd.grad(F.conv2d(x1g,w2g,b2,stride=2,groups=k),[x1g,w2g],go2))-f2
    x2g=x2.detach().clone().requires_grad_(True); w3g=w3.clone().requires_grad_(True)
    go3=torch.randn_like(F.conv2d(x2,w3,b3,groups=k))
    bw3=t(lambda: torch.autograd.grad(F.conv2d(x2g,w3g,b3,groups=k),[x2g,w3g],go3))-f3
    print(f"k={k} conv2 fwd {f2:.3f} ms ({2*mac2/f2/1e6:.0f} GFLOP/s) bwd {bw2:.3f} ({4*mac2/bw2/1e6:.0f}) | conv3 fwd {f3:.3f} ({2*mac3/f3/1e6:.0f}) bwd {bw3:.3f} ({4*mac3/bw3/1e6:.0f}) | fmt out2 CL={x2.is_contiguous(memory_format=torch.channels_last)}")
# relu backward formats
y = torch.relu(torch.randn(B,16,19,24)).contiguous(memory_format=torch.channels_last)
g_cl = torch.randn(B,16,19,24).contiguous(memory_format=torch.channels_last); g_nc = torch.randn(B,16,19,24); y_nc = y.contiguous()
print("threshold_backward CL/CL %.3f ms, NCHW grad/CL out %.3f ms, NCHW/NCHW %.3f ms" % (t(lambda: torch.ops.aten.threshold_backward(g_cl,y,0)), t(lambda: torch.ops.aten.threshold_backward(g_nc,y,0)), t(lambda: torch.ops.aten.threshold_backward(g_nc,y_nc,0))))
print("relu fwd CL %.3f ms" % t(lambda: torch.relu(g_cl)))
