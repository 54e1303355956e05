#!/usr/bin/env bash
# Deploys the compose cluster (deploy/docker-compose.yml, unchanged) on Docker swarm as a stack:
#   deploy/swarm.sh [--profile P]... [STACK]      # STACK: td3fd unless named
#   docker service scale td3fd_actor=4             # more actors
#   docker service update --force td3fd_replay-server   # restart the replay server (SIGTERM: snapshot)
#   docker stack rm td3fd                          # stop (volumes stay: docker volume rm to forget)
# On one node: `docker swarm init --advertise-addr 127.0.0.1` first. The images must be on every
# node that runs a task (deploy/build.sh on each; there is no registry). Environment and
# deploy/.env as for compose (TD3FD_TOKEN, TD3FD_IMAGE_TAG, TD3FD_CONFIG_FILE, the ports, ...).
# `docker stack deploy` reads the Compose file format 3, not the Compose specification: the file
# is rendered by `docker compose config` and converted by deploy/swarm-stack.py, whose header says
# what changes (no start order, restart policies, published ports on every interface).
set -euo pipefail
deploy=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
profiles=()
while [ $# -gt 0 ]; do
  case "$1" in
    --profile) profiles+=(--profile "${2:?--profile needs a name}"); shift 2 ;;
    -h|--help) sed -n '2,13p' "${BASH_SOURCE[0]}"; exit 0 ;;
    -*) echo "[swarm] error: unknown flag $1 (see --help)" >&2; exit 2 ;;
    *) break ;;
  esac
done
stack=${1:-td3fd}
if docker compose version >/dev/null 2>&1; then compose=(docker compose); else compose=(docker-compose); fi
cd "$deploy"
# The profiles are named to `config` too, so that their services are rendered (compose v2 leaves
# them out otherwise); swarm-stack.py keeps only those.
"${compose[@]}" "${profiles[@]}" -f docker-compose.yml config \
  | python3 "$deploy/swarm-stack.py" "${profiles[@]}" \
  | docker stack deploy --resolve-image never --compose-file - "$stack"
