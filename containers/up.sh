#!/usr/bin/env bash
# Run the compose deployment with podman-compose, wait for the world to finish the mission,
# keep every container's log, and tear everything down (containers/README.md).
# Usage: containers/up.sh [COMPOSE_FILE]        (default: docker-compose.yml at the root)
#   ISAPF_PROJECT=isapf       compose project name (container names <project>_<service>_1)
#   ISAPF_RUNS=DIR            host directory of the run directory (default: the compose
#                             file's, ./runs/compose beside docker-compose.yml); up.sh adds
#                             logs/, containers.txt, exit-codes.txt, compose-up.log to it
#   ISAPF_UP_TIMEOUT=600      seconds to wait for the world before giving up
#   ISAPF_SEED, ISAPF_ZIS, ISAPF_MODE, ISAPF_SWARM, ISAPF_HOST_PORT ...  compose variables
# Exit code: the world's (0 = the mission ran; summary.json says whether it completed),
# 124 if the world did not finish in time. Needs the image: containers/build.sh.
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/.." && pwd)"
export CONTAINERS_CONF="${CONTAINERS_CONF:-$here/containers.conf}"
file="$(realpath "${1:-$root/docker-compose.yml}")"
project="${ISAPF_PROJECT:-isapf}"
if [ -n "${ISAPF_RUNS:-}" ]; then
  mkdir -p "$ISAPF_RUNS"
  export ISAPF_RUNS="$(realpath "$ISAPF_RUNS")"
fi
timeout_s="${ISAPF_UP_TIMEOUT:-600}"
pc=(podman-compose -p "$project" -f "$file")

command -v podman-compose >/dev/null || {
  echo "up.sh: podman-compose is missing: apt-get install -y podman podman-compose" >&2
  exit 2
}
image="${ISAPF_IMAGE:-isapf:latest}" # what files made by `isapf compose` run
podman image exists "$image" || {
  echo "up.sh: no image $image here: containers/build.sh builds it" >&2
  exit 2
}
world="${project}_world_1"
uplog="$(mktemp /tmp/isapf-up.XXXXXX.log)"
runs="" # the host side of the world's /runs, known once the world container exists

down() {
  local t=$SECONDS label="label=io.podman.compose.project=$project"
  # SIGTERM to every node (SIGKILL after 10 s), then keep how each one ended and its log
  "${pc[@]}" stop -t 10 >/dev/null 2>&1 || true
  if [ -n "$runs" ]; then
    mkdir -p "$runs/logs"
    podman ps -a --filter "$label" --format '{{.Names}} {{.ExitCode}}' \
      >"$runs/exit-codes.txt" 2>/dev/null || true
    for c in $(podman ps -a --filter "$label" --format '{{.Names}}'); do
      podman logs "$c" >"$runs/logs/${c#"${project}"_}.log" 2>&1 || true
    done
  fi
  "${pc[@]}" down -t 10 >/dev/null 2>&1 || true
  # podman-compose 1.0.3 leaves the project's network behind
  for n in $(podman network ls -q --filter "$label"); do
    podman network rm "$n" >/dev/null 2>&1 || true
  done
  rm -f "$uplog"
  echo "up.sh: torn down in $((SECONDS - t)) s${runs:+ (exit codes: $runs/exit-codes.txt)}"
}
trap down EXIT
trap 'exit 130' INT TERM

t0=$SECONDS
"${pc[@]}" down -t 2 >/dev/null 2>&1 || true # leftovers of an interrupted run
"${pc[@]}" up -d --no-build >"$uplog" 2>&1 || {
  tail -n 30 "$uplog" >&2
  exit 3
}
runs="$(podman inspect --format \
  '{{range .Mounts}}{{if eq .Destination "/runs"}}{{.Source}}{{end}}{{end}}' "$world")" || {
  tail -n 30 "$uplog" >&2
  exit 3
}
mv "$uplog" "$runs/compose-up.log"
# which container runs which service (the hostnames in the recording's hello messages)
podman ps -a --filter "label=io.podman.compose.project=$project" \
  --format '{{.ID}} {{.Names}}' >"$runs/containers.txt"
echo "up.sh: $(podman ps --filter "label=io.podman.compose.project=$project" -q | wc -l)" \
  "containers up in $((SECONDS - t0)) s; waiting for $world"
if ! code="$(timeout "$timeout_s" podman wait "$world")"; then
  echo "up.sh: the world did not finish within $timeout_s s" >&2
  exit 124
fi
echo "up.sh: world exited $code after $((SECONDS - t0)) s; run directory: $runs"
exit "$code"
