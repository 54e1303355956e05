#!/usr/bin/env bash
# One-time (and idempotent) set-up of a checkout, everything the tests and the images need:
#   1. a project-local virtual environment .venv with torch==2.15.0 (libtorch for tch) and the
#      Python packages the tests use (scripts/requirements.txt), and .venv/wheelhouse with the
#      Python package's dependencies as wheels;
#   2. .cargo/config.toml pointing the build at that libtorch and giving every binary an rpath to
#      it, so plain `cargo build`, `cargo test` and the built binaries work with no variables set;
#   3. the Debian packages the image build needs where they are missing (debootstrap: with no
#      image registry, deploy/build.sh makes the base image from Debian packages; prometheus:
#      the binary of compose's monitoring image), installed with apt-get when run as root, else
#      named with the command that installs them.
# Rerunning it changes nothing unless requirements.txt changed or something is missing.
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
venv="$root/.venv"
requirements="$root/scripts/requirements.txt"
python=${PYTHON:-python3}

say() { printf '[setup] %s\n' "$*"; }

if [ ! -x "$venv/bin/python" ]; then
  say "creating virtual environment $venv"
  "$python" -m venv "$venv"
fi

# What the Python package (python/) needs, as wheels: its test installs the built wheel into a
# clean venv from "$venv/wheelhouse", without the network.
wheelhouse_packages=("gymnasium==1.4.0" "numpy>=1.26,<3" "minari[hdf5]==0.5.4" "pillow>=10")
stamp="$venv/.requirements.sha256"
want=$({ cat "$requirements"; printf '%s\n' "${wheelhouse_packages[@]}"; } | sha256sum | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null || true)" != "$want" ] || [ ! -d "$venv/wheelhouse" ]; then
  say "installing $(grep -cvE '^\s*(#|$)' "$requirements") Python requirements (torch is large: a few minutes the first time)"
  "$venv/bin/pip" install --quiet --disable-pip-version-check -r "$requirements"
  say "downloading the Python package's dependencies into $venv/wheelhouse"
  "$venv/bin/pip" download --quiet --disable-pip-version-check --dest "$venv/wheelhouse" "${wheelhouse_packages[@]}"
  echo "$want" > "$stamp"
else
  say "Python requirements already installed"
fi

torch_dir=$("$venv/bin/python" -c 'import pathlib, torch; print(pathlib.Path(torch.__file__).parent)' 2>/dev/null)
torch_version=$("$venv/bin/python" -c 'import torch; print(torch.__version__.split("+")[0])' 2>/dev/null)
if [ "$torch_version" != "2.15.0" ]; then
  echo "[setup] error: .venv has torch $torch_version, tch 0.27 needs 2.15.0 (delete .venv and rerun)" >&2
  exit 1
fi

mkdir -p "$root/.cargo"
config="$root/.cargo/config.toml"
new_config=$(cat <<TOML
# Written by scripts/setup.sh for this checkout; rerun the script instead of editing.
[env]
# libtorch from the project venv (torch==$torch_version).
LIBTORCH = "$torch_dir"

[build]
# Binaries and tests find libtorch (and the CUDA runtime libraries it names) without LD_LIBRARY_PATH.
rustflags = ["-C", "link-arg=-Wl,-rpath,$torch_dir/lib"]
TOML
)
if [ "$(cat "$config" 2>/dev/null || true)" != "$new_config" ]; then
  printf '%s\n' "$new_config" > "$config"
  say "wrote $config"
else
  say "$config is up to date"
fi
# Debian packages for the container images (deploy/build.sh, td3fd/tests/compose.rs).
missing=()
command -v debootstrap >/dev/null 2>&1 || missing+=(debootstrap)
command -v prometheus >/dev/null 2>&1 || missing+=(prometheus)
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    say "installing ${missing[*]} (apt-get)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "[setup] warning: ${missing[*]} missing; the image build and the compose test need it: sudo apt-get install ${missing[*]}" >&2
  fi
else
  say "Debian packages for the images already installed"
fi
if ! docker info >/dev/null 2>&1; then
  echo "[setup] warning: no Docker engine answers; the compose test needs one (or TD3FD_SKIP_DOCKER_TESTS=1)" >&2
fi
say "done: cargo build / cargo test now work in $root"
