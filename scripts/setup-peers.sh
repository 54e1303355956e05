#!/usr/bin/env bash
# Installs the benchmark peers that are too heavy for the test venv into .venv-peers:
# Reverb 0.14 with TensorFlow 2.15 (for `cargo bench -p replay-server --bench replay`).
# Idempotent. Not needed for building or testing.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv="$root/.venv-peers"
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
if ! "$venv/bin/python" -c 'import reverb' 2>/dev/null; then
  echo "[setup-peers] installing dm-reverb 0.14.0 and tensorflow 2.15 into $venv"
  "$venv/bin/pip" install --quiet --disable-pip-version-check "dm-reverb==0.14.0" "tensorflow==2.15.*"
fi
echo "[setup-peers] done"
