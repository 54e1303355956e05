#!/usr/bin/env bash
# Builds the td3fd container images on this machine, with no registry needed:
#   1. a base image (deploy/base-image.sh: debian:bookworm-slim if present or pullable, else one
#      made with debootstrap), or $TD3FD_BASE_IMAGE;
#   2. the binaries: `cargo build --release` of td3fd, replay-server and td3fd-health, unless
#      --binaries DIR names a folder that holds them already (a test build, say);
#   3. a build context in target/docker-context: the binaries and the libtorch libraries the td3fd
#      binary loads (found with ldd, nothing else from the venv);
#   4. the images td3fd-replay-server:$TAG and td3fd:$TAG (TAG: --tag, or $TD3FD_IMAGE_TAG, or
#      latest), and td3fd-prometheus:$TAG from Debian's prometheus package on this machine
#      (scripts/setup.sh installs it) for compose's monitoring profile;
#   5. deploy/.env with a random TD3FD_TOKEN for the compose file, unless it exists.
# Then: cd deploy && docker compose up -d   (or docker-compose up -d)
set -euo pipefail

deploy=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
root=$(dirname "$deploy")
tag=${TD3FD_IMAGE_TAG:-latest}
binaries=""
say() { printf '[build] %s\n' "$*" >&2; }

while [ $# -gt 0 ]; do
  case "$1" in
    --binaries) binaries=${2:?--binaries needs a folder}; shift 2 ;;
    --tag) tag=${2:?--tag needs a tag}; shift 2 ;;
    -h|--help) sed -n '2,12p' "${BASH_SOURCE[0]}"; exit 0 ;;
    *) echo "[build] error: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done

base=$("$deploy/base-image.sh")

if [ -z "$binaries" ]; then
  say "cargo build --release (td3fd, replay-server, td3fd-health)"
  (cd "$root" && cargo build --release --locked -p td3fd -p replay-server -p proto --bins)
  binaries="$root/target/release"
fi
for bin in td3fd replay-server td3fd-health; do
  if [ ! -x "$binaries/$bin" ]; then
    echo "[build] error: $binaries/$bin is missing (build it, or leave --binaries out to build a release)" >&2
    exit 1
  fi
done

context="$root/target/docker-context"
rm -rf "$context"
mkdir -p "$context/bin" "$context/lib"
cp "$binaries/td3fd" "$binaries/replay-server" "$binaries/td3fd-health" "$context/bin/"
strip --strip-debug "$context"/bin/* 2>/dev/null || true

# Every shared library the td3fd binary loads that is not the base system's own: libtorch and the
# few CUDA runtime libraries libtorch_cpu names even on CPU (SPEC §9), copied flat into lib/.
torch_lib=$("$root/.venv/bin/python" -c 'import pathlib, torch; print(pathlib.Path(torch.__file__).parent / "lib")')
libs=$(LD_LIBRARY_PATH="$torch_lib" ldd "$context/bin/td3fd" | awk '$2 == "=>" && $3 ~ /^\// { print $3 }' | grep -v -E '^/(usr/)?lib(64)?/' || true)
if [ -z "$libs" ] && ldd "$context/bin/td3fd" | grep -q 'not found'; then
  echo "[build] error: the td3fd binary's libraries are not found (run scripts/setup.sh)" >&2
  exit 1
fi
for lib in $libs; do cp -L "$lib" "$context/lib/"; done
if LD_LIBRARY_PATH="$context/lib" ldd "$context/bin/td3fd" | grep 'not found' >&2; then
  echo "[build] error: the staged libraries leave the td3fd binary with unresolved libraries (above)" >&2
  exit 1
fi
say "staged $(ls "$context/lib" | wc -l) libraries ($(du -sh "$context/lib" | cut -f1)) from the venv's torch"
cp "$deploy/Dockerfile" "$context/Dockerfile"
targets=(replay-server td3fd)
if prometheus=$(command -v prometheus); then
  cp "$prometheus" "$context/bin/"
  targets+=(prometheus)
else
  echo "[build] warning: no prometheus binary (apt-get install prometheus): the monitoring profile's image is not built" >&2
fi

for target in "${targets[@]}"; do
  image=$([ "$target" = td3fd ] && echo td3fd || echo "td3fd-$target")
  say "docker build --target $target (FROM $base) -> $image:$tag"
  if ! log=$(docker build --quiet --build-arg BASE_IMAGE="$base" --target "$target" --tag "$image:$tag" "$context" 2>&1); then
    printf '%s\n' "$log" >&2
    echo "[build] error: docker build of $image:$tag failed (above)" >&2
    exit 1
  fi
done

env_file="$deploy/.env"
if [ ! -f "$env_file" ]; then
  umask 077
  printf '# Written by deploy/build.sh; read by docker compose in this folder.\nCOMPOSE_PROJECT_NAME=td3fd\nTD3FD_TOKEN=%s\n' \
    "$(od -An -N24 -tx1 /dev/urandom | tr -d ' \n')" > "$env_file"
  say "wrote $env_file (a fresh bearer token for every service)"
fi

say "images:"
docker image ls --format '{{.Repository}}:{{.Tag}}  {{.Size}}' | grep -E "^(td3fd|td3fd-replay-server|td3fd-prometheus):$tag " | sed 's/^/  /' >&2
say "next: cd deploy && docker compose up -d"
