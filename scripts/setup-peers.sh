#!/usr/bin/env bash
# Installs the benchmark peers that are too heavy for the test venv into .venv-peers:
# Reverb 0.14 with TensorFlow 2.15 (for `cargo bench -p replay-server --bench replay`), and
# Stable-Baselines3 into the project venv, beside the same torch the learner links (for
# `cargo bench -p learner --bench updates`).
# Idempotent. Not needed for building or testing.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv="$root/.venv-peers"
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
if ! "$venv/bin/python" -c 'import reverb' 2>/dev/null; then
  echo "[setup-peers] installing dm-reverb 0.14.0 and tensorflow 2.15 into $venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check "dm-reverb==0.14.0" "tensorflow==2.15.*"
fi
if ! "$root/.venv/bin/python" -c 'import stable_baselines3' 2>/dev/null; then
  echo "[setup-peers] installing stable-baselines3 2.9.2 into $root/.venv (keeps torch==2.15.0)"
  "$root/.venv/bin/pip" install --quiet --disable-pip-version-check "stable-baselines3==2.9.2" "torch==2.15.0"
fi
echo "[setup-peers] done"
