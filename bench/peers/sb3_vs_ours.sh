#!/usr/bin/env bash
# Stable-Baselines3's TD3 on our Gymnasium environment beside our cluster's TD3, one after the
# other in one run: our `td3fd train --set algorithm=td3` (the paper's TD3 baseline budget:
# 50 000 env steps with one update each after 1 000 random ones, 2 actors × 4 environments,
# evaluations every 2 500 steps, the final one over 50 episodes) and
# `bench/peers/sb3_on_our_env.py` (the same budget and settings on `td3fd/World1-v0`, the same
# 50 final episodes), then a table of wall-clock, updates, updates/s and the final noiseless
# success in world1.
#
# Usage: bench/peers/sb3_vs_ours.sh <work dir> <td3fd binary> [seed, default 0]
# Copy the binary out of target/ first. A finished part is kept (the script resumes; with both
# finished it only prints the table). Needs the project venv with stable-baselines3
# (scripts/setup-peers.sh) and the td3fd wheel installed in it (bench/python_env.sh does both).
# Run nothing else meanwhile: each part takes the whole 2-core machine for 20–60 minutes.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
work=${1:?a work directory}; td3fd=${2:?a td3fd binary}; seed=${3:-0}
mkdir -p "$work"
ours="$work/ours-td3-seed$seed"
if ! python3 -c "import json,sys; r=json.load(open('$ours/run.json')); sys.exit(0 if r['sessions'][-1].get('outcome')=='finished' else 1)" 2>/dev/null; then
  echo "[sb3_vs_ours] our td3 seed $seed: training ($(date -u +%H:%M:%S))" >&2
  "$td3fd" train --run-dir "$ours" --demos "$work/world1-10.safetensors" --world world1 --demo-episodes 10 --eval-episodes 50 \
    --actors 2 --envs 4 --replay-port 50061 --learner-port 50062 --replay-metrics-port 0 --learner-metrics-port 0 \
    --set algorithm=td3 --set seed="$seed" --set total_timesteps=50000 --set learning_starts=1000 \
    --set eval_interval=2500 --set eval_episodes=20 >"$ours.out" 2>"$ours.err" || { echo "[sb3_vs_ours] our run failed; see $ours.err" >&2; exit 1; }
fi
sb3="$work/sb3-td3-seed$seed.json"
if [ ! -s "$sb3" ]; then
  echo "[sb3_vs_ours] SB3 td3 seed $seed: training ($(date -u +%H:%M:%S))" >&2
  "$root/.venv/bin/python" "$root/bench/peers/sb3_on_our_env.py" --seed "$seed" >"$sb3.part" 2>"$work/sb3-td3-seed$seed.err" || { echo "[sb3_vs_ours] SB3 failed; see $work/sb3-td3-seed$seed.err" >&2; exit 1; }
  mv "$sb3.part" "$sb3"
fi
python3 - "$ours" "$sb3" <<'PY'
import json, sys, pathlib
ours, sb3 = pathlib.Path(sys.argv[1]), json.loads(pathlib.Path(sys.argv[2]).read_text())
run = json.loads((ours / "run.json").read_text())
final = json.loads((ours / "eval.json").read_text())
final = final[0] if isinstance(final, list) else final
scalars = (ours / "tensorboard" / "scalars.csv").read_text().splitlines()
header = scalars[0].split(",")
updates = int(float(scalars[-1].split(",")[header.index("step")]))
wall = run["wall_clock_s"]
fmt = lambda s: f"{int(s // 60)} min {s % 60:.0f} s"
cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "unknown CPU")
print(f"machine: {cpu}, {__import__('os').cpu_count()} cores")
print("| run | wall-clock | updates | updates/s | final noiseless success, world1 (50 episodes) | average reward |")
print("|---|---|---|---|---|---|")
f = sb3["final_world1"]
print(f"| SB3 {sb3.get('sb3', '(version not recorded)')} TD3 on `td3fd/World1-v0`, one process | {fmt(sb3['train_seconds'])} (training) | {sb3['updates']} | {sb3['updates_per_second']:.1f} | {100 * f['success_rate']:.0f} % | {f['average_reward']:.2f} |")
print(f"| our cluster, `td3` (2 actors × 4 envs, replay server, learner) | {fmt(wall)} (all of `td3fd train`) | {updates} | {updates / wall:.1f} | {100 * final['success_rate']:.0f} % | {final['average_reward']:.2f} |")
print(f"\nwall-clock SB3 / ours: {sb3['train_seconds'] / wall:.2f}x (one after the other)")
PY
