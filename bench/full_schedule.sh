#!/usr/bin/env bash
# The full TD3fD schedule (the paper's budgets: 5 000 imitation updates, 50 000 env steps with
# one update each, evaluations every 2 500 steps) as `td3fd train` runs it, for two builds side
# by side: wall-clock, updates/s, CPU utilisation of the whole run (`profile.json`), the share
# of the machine the hypervisor took meanwhile (steal time, from /proc/stat before and after
# each run: on a shared cloud VM it slows a run without showing in its CPU time, so a
# before/after pair compares fairly only where the steal was alike) and the final policy's
# noiseless success in world1 (50 episodes, the evaluation `td3fd train` ends with); then
# where each run's time went: per process, the learner's trainer thread by part, and the
# learner's CPU time per update.
#
# Usage: bench/full_schedule.sh <work dir> <label>=<td3fd binary>... [-- seeds, default "0 1"]
#   e.g. bench/full_schedule.sh runs/full before=runs/bin/td3fd-before after=runs/bin/td3fd-after -- 0 1
# Copy each binary out of target/ first (a rebuild must not change a run under way). Runs go
# one after another, labels in the order given for each seed, and never two at once; a run
# whose run.json says finished is kept (the script resumes; with every run finished it only
# prints the table). Run nothing else meanwhile:
# each run takes the whole 2-core machine for 15–60 minutes.
set -euo pipefail
work=${1:?a work directory}; shift
builds=(); seeds=(0 1)
while [ $# -gt 0 ]; do
  if [ "$1" = "--" ]; then shift; seeds=("$@"); break; fi
  builds+=("$1"); shift
done
[ ${#builds[@]} -gt 0 ] || { echo "give at least one <label>=<binary>" >&2; exit 2; }
mkdir -p "$work"
demos="$work/world1-10.safetensors"
# Recorded once, before any run, so that no build's wall-clock includes the expert's flights
# (what `td3fd train` records when the file is missing: world1, seeds 0–9).
first_bin=${builds[0]#*=}
"$first_bin" record-demos --world world1 --episodes 10 --seed 0 --out "$demos" --if-missing >/dev/null
for seed in "${seeds[@]}"; do
  for build in "${builds[@]}"; do
    label=${build%%=*}; bin=${build#*=}
    dir="$work/$label-td3fd-seed$seed"
    if python3 -c "import json,sys; r=json.load(open('$dir/run.json')); sys.exit(0 if r['sessions'][-1].get('outcome')=='finished' else 1)" 2>/dev/null; then
      echo "[full_schedule] $label seed $seed: finished before, kept" >&2; continue
    fi
    echo "[full_schedule] $label seed $seed: training ($(date -u +%H:%M:%S))" >&2
    head -1 /proc/stat >"$dir.procstat"
    "$bin" train --run-dir "$dir" --demos "$demos" --world world1 --demo-episodes 10 --eval-episodes 50 \
      --actors 2 --envs 4 --replay-port 50061 --learner-port 50062 \
      --set algorithm=td3fd --set seed="$seed" --set imitation_updates=5000 --set total_timesteps=50000 \
      --set learning_starts=1000 --set bc_decay_steps=5000 --set eval_interval=2500 --set eval_episodes=20 \
      >"$dir.out" 2>"$dir.err" || { echo "[full_schedule] $label seed $seed failed; see $dir.err" >&2; exit 1; }
    head -1 /proc/stat >>"$dir.procstat"
  done
done
python3 - "$work" "${seeds[*]}" "${builds[@]}" <<'PY'
import json, sys, pathlib
work, seeds, builds = pathlib.Path(sys.argv[1]), sys.argv[2].split(), [b.split("=", 1)[0] for b in sys.argv[3:]]
cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "unknown CPU")
print(f"machine: {cpu}, {__import__('os').cpu_count()} cores (figures differ between host CPU models: compare within one run)")


def steal(d, profile):
    """The hypervisor's share of the machine over the run (a resumed run: its last session):
    /proc/stat's aggregate line before and after (user nice system idle iowait irq softirq
    steal …), else what profile.json says."""
    try:
        a, b = ([int(x) for x in line.split()[1:9]] for line in (d.parent / f"{d.name}.procstat").read_text().splitlines()[:2])
        total = sum(b) - sum(a)
        return (b[7] - a[7]) / total if total > 0 else None
    except (OSError, ValueError):
        return (profile.get("machine") or {}).get("steal")


print("| build | seed | wall-clock | updates | updates/s | cores busy (of 2) | steal | final success, world1 (50 episodes) |")
print("|---|---|---|---|---|---|---|---|")
walls = {}
for seed in seeds:
    for label in builds:
        d = work / f"{label}-td3fd-seed{seed}"
        if not (d / "eval.json").exists():
            print(f"| {label} | {seed} | not run (or not finished) | | | | | |")
            continue
        run = json.loads((d / "run.json").read_text())
        profile = json.loads((d / "profile.json").read_text())
        final = json.loads((d / "eval.json").read_text())
        final = final[0] if isinstance(final, list) else final
        scalars = (d / "tensorboard" / "scalars.csv").read_text().splitlines()
        header = scalars[0].split(",")
        updates = int(float(scalars[-1].split(",")[header.index("step")])) if "step" in header else None
        wall = run["wall_clock_s"]
        walls.setdefault(label, []).append(wall)
        ups = f"{updates / wall:.1f}" if updates else "–"
        stolen = steal(d, profile)
        stolen = f"{100 * stolen:.0f} %" if stolen is not None else "–"
        print(f"| {label} | {seed} | {int(wall // 60)} min {wall % 60:.0f} s | {updates or '–'} | {ups} | {profile['busy_cores']:.2f} | {stolen} | {100 * final['success_rate']:.0f} % |")

# Where each run's time went (profile.json, trainer-time.json): the machine's share of each
# process, the learner's trainer thread by part, and the learner's CPU time per update (its
# work, whatever the parallelism: unlike wall-clock it does not grow when the hypervisor
# takes a core or a thread waits blocking).
print("\n| build | seed | learner | replay server | actors | rest (idle, steal, other) | trainer: updating / converting / waiting | learner CPU ms per update |")
print("|---|---|---|---|---|---|---|---|")
for seed in seeds:
    for label in builds:
        d = work / f"{label}-td3fd-seed{seed}"
        try:
            profile = json.loads((d / "profile.json").read_text())
            trainer = json.loads((d / "trainer-time.json").read_text())
            scalars = (d / "tensorboard" / "scalars.csv").read_text().splitlines()
        except OSError:
            continue
        share = {p["process"]: p["share_of_machine"] for p in profile["processes"]}
        learner_cpu = next((p["cpu_s"] for p in profile["processes"] if p["process"] == "learner"), None)
        header = scalars[0].split(",")
        updates = int(float(scalars[-1].split(",")[header.index("step")])) if "step" in header else None
        whole = sum(v for v in trainer.values() if isinstance(v, (int, float))) or 1.0
        part = lambda key: 100 * trainer.get(key, 0.0) / whole
        per_update = f"{1e3 * learner_cpu / updates:.1f}" if learner_cpu and updates else "–"
        rest = 100 * (1 - sum(share.values()))
        print(f"| {label} | {seed} | {100 * share.get('learner', 0):.1f} % | {100 * share.get('replay-server', 0):.1f} % | {100 * share.get('actors', 0):.1f} % | {rest:.1f} % "
              f"| {part('updating'):.1f} / {part('converting'):.1f} / {part('waiting_for_a_batch'):.1f} % | {per_update} |")
if len(builds) > 1:
    base = builds[0]
    for label in builds[1:]:
        pairs = [(a, b) for a, b in zip(walls.get(base, []), walls.get(label, []))]
        print(f"\nwall-clock {base} / {label}: " + ", ".join(f"{a / b:.2f}x" for a, b in pairs) + " (same seeds, this run)")
PY
