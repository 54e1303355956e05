#!/usr/bin/env bash
# Screens learner recipes at a reduced budget before any of them earns a full 3-seed run: for
# each `<name>=<overrides>` variant and seed, one `td3fd train` (TD3fD, world1, 10 expert
# episodes, the paper's 5 000 imitation updates and N_decay 5 000, then `--steps` env steps,
# evaluations of 20 noiseless episodes every 2 500 steps), one after another, and at the end
# every run's evaluation curve side by side with its area under the curve.
#
# Usage: bench/screen.sh <td3fd binary> <work dir> [--steps N] [--seeds "0 1"] [--port P] [--keep DIR] <name>=<k=v,k=v>...
#   e.g. bench/screen.sh ./td3fd-screen runs/screen --steps 15000 paper= share=demo_share=0.5
# Two screens can run side by side with different --port (the replay server's; the learner's is
# the next one; default 50071). --keep DIR copies each run's record (run.json, config.toml,
# policies/evaluations.jsonl, eval.md) to DIR/<name>-seed<k>/, small enough to commit. A run whose `policies/evaluations.jsonl` reaches the budget is kept (the script resumes).
# Copy the binary out of target/ first, so that a rebuild does not change a run under way.
set -euo pipefail
bin=${1:?a td3fd binary}; work=${2:?a work directory}; shift 2
steps=15000; seeds=(0); port=50071; keep=
variants=()
while [ $# -gt 0 ]; do
  case "$1" in
    --steps) steps=$2; shift 2 ;;
    --seeds) read -r -a seeds <<<"$2"; shift 2 ;;
    --port) port=$2; shift 2 ;;
    --keep) keep=$2; shift 2 ;;
    *) variants+=("$1"); shift ;;
  esac
done
[ ${#variants[@]} -gt 0 ] || { echo "give at least one <name>=<overrides> variant" >&2; exit 2; }
mkdir -p "$work"
demos="$work/world1-10.safetensors"
"$bin" record-demos --world world1 --episodes 10 --seed 0 --out "$demos" --if-missing >/dev/null
reached() { python3 -c "import json,sys; r=[json.loads(l) for l in open('$1/policies/evaluations.jsonl')]; sys.exit(0 if r and r[-1]['env_steps']>=$steps else 1)" 2>/dev/null; }
for seed in "${seeds[@]}"; do
  for variant in "${variants[@]}"; do
    name=${variant%%=*}; overrides=${variant#*=}
    dir="$work/$name-seed$seed"
    if reached "$dir"; then echo "[screen] $name seed $seed: done before, kept" >&2; continue; fi
    sets=()
    IFS=',' read -r -a pairs <<<"$overrides"
    for p in "${pairs[@]}"; do [ -n "$p" ] && sets+=(--set "$p"); done
    echo "[screen] $name seed $seed (${overrides:-paper recipe}): training ($(date -u +%H:%M:%S))" >&2
    "$bin" train --run-dir "$dir" --demos "$demos" --world world1 --demo-episodes 10 --eval-episodes 20 \
      --actors 2 --envs 4 --replay-port "$port" --learner-port "$((port + 1))" \
      --set algorithm=td3fd --set seed="$seed" --set imitation_updates=5000 --set total_timesteps="$steps" \
      --set bc_decay_steps=5000 --set eval_interval=2500 --set eval_episodes=20 "${sets[@]}" \
      >"$dir.out" 2>"$dir.err" || { echo "[screen] $name seed $seed failed; see $dir.err" >&2; exit 1; }
  done
done
if [ -n "$keep" ]; then
  for seed in "${seeds[@]}"; do
    for variant in "${variants[@]}"; do
      name=${variant%%=*}; dir="$work/$name-seed$seed"; out="$keep/$name-seed$seed"
      mkdir -p "$out"
      cp "$dir/run.json" "$dir/config.toml" "$dir/policies/evaluations.jsonl" "$dir/eval.md" "$out/"
    done
  done
fi
python3 - "$work" "$steps" "${seeds[*]}" "${variants[@]}" <<'PY'
import json, sys, pathlib
work, steps, seeds, variants = pathlib.Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3].split(), sys.argv[4:]
print(f"noiseless success (%) in world1, 20 episodes per point; area = mean success over the points")
for v in variants:
    name, overrides = v.split("=", 1)
    for seed in seeds:
        path = work / f"{name}-seed{seed}" / "policies" / "evaluations.jsonl"
        if not path.exists():
            continue
        rows = [json.loads(l) for l in open(path)]
        curve = " ".join(f"{r['env_steps'] / 1000:g}k:{round(r['success_rate'] * 100)}" for r in rows)
        area = 100 * sum(r["success_rate"] for r in rows) / len(rows)
        floor = min(r["success_rate"] for r in rows[1:]) if len(rows) > 1 else float("nan")
        print(f"{name:<14} seed {seed}  area {area:5.1f}  after-imitation min {100 * floor:3.0f}  {curve}   [{overrides or 'paper recipe'}]")
PY
