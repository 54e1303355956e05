#!/usr/bin/env bash
# Prints the name of a Debian bookworm base image that exists in the local Docker engine, making
# one first when needed:
#   1. the image named by $TD3FD_BASE_IMAGE (default debian:bookworm-slim) is already present;
#   2. or it can be pulled;
#   3. or (no registry, as on an air-gapped build machine) a minimal bookworm root file system is
#      made with debootstrap from this host's own Debian mirror and imported as td3fd-base:bookworm.
# Progress goes to stderr; stdout is only the image name, so `base=$(deploy/base-image.sh)` works.
# Step 3 needs root (or fakeroot-less sudo) and the debootstrap package.
set -euo pipefail

wanted=${TD3FD_BASE_IMAGE:-debian:bookworm-slim}
local_base=td3fd-base:bookworm
say() { printf '[base-image] %s\n' "$*" >&2; }

for image in "$wanted" "$local_base"; do
  if docker image inspect "$image" >/dev/null 2>&1; then
    say "using $image (already present)"
    echo "$image"
    exit 0
  fi
done

if timeout 60 docker pull --quiet "$wanted" >/dev/null 2>&1; then
  say "pulled $wanted"
  echo "$wanted"
  exit 0
fi
say "$wanted is not present and cannot be pulled: making $local_base with debootstrap"

if ! command -v debootstrap >/dev/null; then
  echo "[base-image] error: debootstrap is not installed (apt-get install debootstrap), and no base image can be pulled" >&2
  exit 1
fi
if [ "$(id -u)" != 0 ]; then
  echo "[base-image] error: debootstrap needs root to make $local_base (rerun as root, or load a bookworm image and set TD3FD_BASE_IMAGE)" >&2
  exit 1
fi

# The Debian mirror this host's apt already uses (so nothing outside its reach is asked);
# debootstrap's own default when there is none.
mirror=$(sed -n 's/^URIs:[[:space:]]*\([^[:space:]]*\/debian\)[[:space:]]*$/\1/p' /etc/apt/sources.list.d/*.sources 2>/dev/null | head -n1 || true)
if [ -z "$mirror" ]; then
  mirror=$(awk '$1 == "deb" && $2 ~ /\/debian\/?$/ { print $2; exit }' /etc/apt/sources.list 2>/dev/null || true)
fi

rootfs=$(mktemp -d /tmp/td3fd-rootfs.XXXXXX)
trap 'rm -rf "$rootfs"' EXIT
say "debootstrap --variant=minbase bookworm ${mirror:-(default mirror)} (a few minutes)"
debootstrap --variant=minbase bookworm "$rootfs" ${mirror:+"$mirror"} >&2

# Slim it the way debian:*-slim is slimmed: no apt lists, caches, docs, man pages or locales.
rm -rf "$rootfs"/var/lib/apt/lists/* "$rootfs"/var/cache/apt/* "$rootfs"/var/log/* \
       "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/info/* \
       "$rootfs"/usr/share/locale/* "$rootfs"/tmp/*
tar --numeric-owner -C "$rootfs" -c . | docker import \
  --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'CMD ["bash"]' \
  --message "debootstrap --variant=minbase bookworm (td3fd deploy/base-image.sh)" \
  - "$local_base" >&2
say "made $local_base ($(docker image inspect --format '{{.Size}}' "$local_base" | awk '{ printf "%.0f MB", $1 / 1e6 }'))"
echo "$local_base"
