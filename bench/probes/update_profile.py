"""Where one TD3fD update's time goes, operator by operator (torch.profiler, one thread).

The same passes the learner makes for one part of a batch (`learner::td3fd`, half of batch 128
on each of the two update threads), on frames in 4x4 blocks, channels-last
(`policy::networks::frames_in_blocks`): the target pass (target actor and both target critics'
encoders on s' together, no gradient), the critics' pass (both encoders together) with its
backward, then the actor step every second update (actor forward and backward, critic 1's
features without a graph, reused by the Q-filter). `--plain` gives the forms before issue 16's
second change: plain frames, conv1 rearranged (`pixel_unshuffle`) where its weight needs a
gradient, the Q-filter's own passes. Prints the operators by self CPU time.
`.venv/bin/python bench/probes/update_profile.py [--plain] [rows]` (nothing else running).
"""
import sys
import torch
import torch.nn.functional as F
from torch.profiler import profile, ProfilerActivity

torch.set_num_threads(1)
torch.manual_seed(0)
PLAIN = "--plain" in sys.argv
args = [a for a in sys.argv[1:] if a != "--plain"]
B = int(args[0]) if args else 64


def encoder_params(k):
    return dict(w1=torch.randn(8 * k, 1, 8, 8) * .1, b1=torch.zeros(8 * k), w2=torch.randn(8 * k, 8, 4, 4) * .1, b2=torch.zeros(8 * k),
                w3=torch.randn(16 * k, 8, 3, 3) * .1, b3=torch.zeros(16 * k), wf=torch.randn(k, 16, 864) * .03, bf=torch.zeros(k, 16))


def mlp_params(inputs, outputs):
    return [torch.randn(64, inputs) * .1, torch.zeros(64), torch.randn(64, 64) * .1, torch.zeros(64), torch.randn(outputs, 64) * .1, torch.zeros(outputs)]


def grad_on(ps):
    for p in ps:
        p.requires_grad_(True)
    return ps


def conv1(x, w, b, blocks):
    if x.shape[1] == 1 and not blocks:
        return F.conv2d(x, w, b, stride=4)
    o = w.shape[0]
    x = x if x.shape[1] == 16 else F.pixel_unshuffle(x, 4)
    return F.conv2d(x, w.reshape(o, 2, 4, 2, 4).permute(0, 2, 4, 1, 3).reshape(o, 16, 2, 2), b)


def encoders(x, state, p, k, blocks):
    y = torch.relu(conv1(x, p['w1'], p['b1'], blocks))
    y = torch.relu(F.conv2d(y, p['w2'], p['b2'], stride=2, groups=k))
    y = torch.relu(F.conv2d(y, p['w3'], p['b3'], groups=k))
    y = y.reshape(x.shape[0], k, 864).transpose(0, 1)
    f = torch.relu(torch.baddbmm(p['bf'].unsqueeze(1), y, p['wf'].transpose(1, 2)))
    return [torch.cat([fi, state], 1) for fi in f.unbind(0)]


def mlp(x, m):
    return F.linear(torch.relu(F.linear(torch.relu(F.linear(x, m[0], m[1])), m[2], m[3])), m[4], m[5])


actor_enc, actor_mlp = encoder_params(1), mlp_params(22, 3)
critic_enc = encoder_params(2)
critic_mlps = [mlp_params(25, 1), mlp_params(25, 1)]
target_enc, target_actor_mlp, target_critic_mlps = encoder_params(3), mlp_params(22, 3), [mlp_params(25, 1), mlp_params(25, 1)]
actor_params = grad_on(list(actor_enc.values()) + actor_mlp)
critic_params = grad_on(list(critic_enc.values()) + critic_mlps[0] + critic_mlps[1])

def frames():
    x = torch.randint(0, 255, (B, 1, 80, 100), dtype=torch.uint8)
    return x.float() / 255 if PLAIN else F.pixel_unshuffle(x, 4).contiguous(memory_format=torch.channels_last).float() / 255


depth, next_depth = frames(), frames()
critic1_enc = {k: v[:8] if k in ('w1', 'b1', 'w2', 'b2') else v[:16] if k in ('w3', 'b3') else v[:1] for k, v in critic_enc.items()}
state, next_state, action = torch.randn(B, 6), torch.randn(B, 6), torch.rand(B, 3) * 2 - 1
reward, terminated, is_demo = torch.randn(B, 1), torch.zeros(B, 1), (torch.rand(B, 1) < .25).float()


def critic_step():
    with torch.no_grad(), torch.profiler.record_function("target pass"):
        fp, f1, f2 = encoders(next_depth, next_state, target_enc, 3, False)
        pi = torch.tanh(mlp(fp, target_actor_mlp))
        a2 = (pi + (torch.randn_like(pi) * .2).clamp(-.5, .5)).clamp(-1, 1)
        q = torch.min(mlp(torch.cat([f1, a2], 1), target_critic_mlps[0]), mlp(torch.cat([f2, a2], 1), target_critic_mlps[1]))
        y = reward + .99 * (1 - terminated) * q
    with torch.profiler.record_function("critic forward"):
        g1, g2 = encoders(depth, state, critic_enc, 2, True)
        loss = ((mlp(torch.cat([g1, action], 1), critic_mlps[0]) - y).square() + (mlp(torch.cat([g2, action], 1), critic_mlps[1]) - y).square()).sum() / 128
    with torch.profiler.record_function("critic backward"):
        torch.autograd.grad(loss, critic_params)


def actor_step():
    if PLAIN:
        with torch.no_grad(), torch.profiler.record_function("q-filter pass"):
            c1 = encoders(depth, state, critic1_enc, 1, False)[0]
            pi0 = torch.tanh(mlp(encoders(depth, state, actor_enc, 1, False)[0], actor_mlp))
            keep = (mlp(torch.cat([c1, action], 1), critic_mlps[0]) > mlp(torch.cat([c1, pi0], 1), critic_mlps[0])).float()
    with torch.profiler.record_function("actor forward"):
        pi = torch.tanh(mlp(encoders(depth, state, actor_enc, 1, True)[0], actor_mlp))
        with torch.no_grad():
            c1 = encoders(depth, state, critic1_enc, 1, False)[0]
            if not PLAIN:
                keep = (mlp(torch.cat([c1, action], 1), critic_mlps[0]) > mlp(torch.cat([c1, pi.detach()], 1), critic_mlps[0])).float()
        q = mlp(torch.cat([c1, pi], 1), [t.detach() for t in critic_mlps[0]]).sum() / 128
        mask = is_demo * keep
        loss = -q + ((pi - action).square().sum(1, keepdim=True) * mask).sum() / mask.sum().clamp(min=1)
    with torch.profiler.record_function("actor backward"):
        torch.autograd.grad(loss, actor_params)


for _ in range(20):
    critic_step(); actor_step()
with profile(activities=[ProfilerActivity.CPU]) as prof:
    for _ in range(50):
        critic_step()
        critic_step()
        actor_step()
print(f"{B} rows, {'plain frames' if PLAIN else 'frames in blocks, channels-last'}, 100 critic steps + 50 actor steps (= 100 updates), one thread")
print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=30))
