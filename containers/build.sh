#!/usr/bin/env bash
# Build the isapf image for podman without an image registry (containers/README.md):
#   1. a Debian bookworm base image from debootstrap (cached: built once per machine),
#   2. the project wheel and its dependencies' wheels, fetched on the host with pip,
#   3. containers/Containerfile.local: a venv in the base, installed with --no-index.
# Usage: containers/build.sh [--base-only]   (from anywhere; env knobs below)
#   ISAPF_IMAGE=isapf:latest            the image tag docker-compose.yml names
#   ISAPF_BASE_IMAGE=localhost/isapf-base:bookworm
#   ISAPF_REBUILD_BASE=1                debootstrap again even if the base image exists
#   ISAPF_DEBIAN_MIRROR=...             default: the first URI of the host's apt sources
#   PYTHON=...                          the Python that runs pip (default: .venv/bin/python)
# Prints the time of each stage. Needs root (debootstrap), podman and debootstrap
# (apt-get install -y podman podman-compose debootstrap).
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/.." && pwd)"
export CONTAINERS_CONF="${CONTAINERS_CONF:-$here/containers.conf}"
image="${ISAPF_IMAGE:-isapf:latest}"
base="${ISAPF_BASE_IMAGE:-localhost/isapf-base:bookworm}"
stage="$root/build/containers"
py="${PYTHON:-$root/.venv/bin/python}"
[ -x "$py" ] || py="$(command -v python3)"

mkdir -p "$stage"
for tool in podman debootstrap; do
  command -v "$tool" >/dev/null || {
    echo "build.sh: $tool is missing: apt-get install -y podman podman-compose debootstrap" >&2
    exit 2
  }
done

t_all=$SECONDS
stamp() { printf 'build.sh: %-28s %4ss\n' "$1" "$(( SECONDS - $2 ))"; }

# 1. the base image ---------------------------------------------------------------------------
t=$SECONDS
if [ -n "${ISAPF_REBUILD_BASE:-}" ] || ! podman image exists "$base"; then
  mirror="${ISAPF_DEBIAN_MIRROR:-}"
  if [ -z "$mirror" ]; then
    mirror="$( (grep -h '^URIs:' /etc/apt/sources.list.d/*.sources 2>/dev/null || true) \
      | awk '{print $2}' | grep -v security | head -n1)"
  fi
  mirror="${mirror:-http://deb.debian.org/debian}"
  rootfs="$(mktemp -d /var/tmp/isapf-rootfs.XXXXXX)"
  trap 'rm -rf "$rootfs"' EXIT
  echo "build.sh: debootstrap bookworm from $mirror into $rootfs"
  debootstrap --variant=minbase --include=python3,python3-venv,python3-pip \
    bookworm "$rootfs" "$mirror" >"$stage/debootstrap.log" 2>&1 \
    || { tail -n 20 "$stage/debootstrap.log" >&2; exit 3; }
  rm -rf "$rootfs"/var/cache/apt/archives/*.deb "$rootfs"/var/lib/apt/lists/* \
    "$rootfs"/usr/share/doc/* "$rootfs"/usr/share/man/* "$rootfs"/usr/share/locale/*
  tar -C "$rootfs" -c . | podman import \
    --change 'CMD ["/bin/bash"]' --change 'ENV LANG=C.UTF-8' - "$base" >/dev/null
  rm -rf "$rootfs"
  trap - EXIT
  stamp "base image (debootstrap)" "$t"
else
  stamp "base image (cached)" "$t"
fi
[ "${1:-}" = "--base-only" ] && exit 0

# 2. wheels -----------------------------------------------------------------------------------
t=$SECONDS
rm -rf "$stage/wheels"
mkdir -p "$stage/wheels"
"$py" -m pip wheel -q --no-deps -w "$stage/wheels" "$root"
whl="$(ls "$stage"/wheels/isapf-*.whl)"
# the image's Python is Debian bookworm's 3.11 on this machine's architecture
"$py" -m pip download -q -d "$stage/wheels" --only-binary=:all: --python-version 3.11 \
  --implementation cp "$whl" 2> >(grep -v "is ignored: it is neither" >&2)
stamp "wheels ($(ls "$stage/wheels" | wc -l) files)" "$t"

# 3. the image ----------------------------------------------------------------------------------
t=$SECONDS
cp "$here/Containerfile.local" "$stage/Containerfile"
old="$(podman image inspect --format '{{.Id}}' "$image" 2>/dev/null || true)"
sha="$(cd "$stage/wheels" && sha256sum -- * | sha256sum | cut -d' ' -f1)"
podman build -q --network=none --build-arg "BASE=$base" --build-arg "WHEELS_SHA256=$sha" \
  -t "$image" -f "$stage/Containerfile" "$stage" >/dev/null
# the image must hold these wheels (a stale layer from the cache would not)
got="$(podman image inspect --format '{{index .Labels "org.isapf.wheels-sha256"}}' "$image")"
[ "$got" = "$sha" ] || { echo "build.sh: $image holds wheels $got, not $sha" >&2; exit 4; }
new="$(podman image inspect --format '{{.Id}}' "$image")"
# the previous build of this tag, now untagged (unless a container still uses it)
if [ -n "$old" ] && [ "$old" != "$new" ]; then podman rmi "$old" >/dev/null 2>&1 || true; fi
stamp "image $image" "$t"
podman image ls --format '{{.Repository}}:{{.Tag}} {{.Size}}' | grep -E "isapf" || true
stamp "total" "$t_all"
