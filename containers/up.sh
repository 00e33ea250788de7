#!/usr/bin/env bash
# Run the compose deployment with podman-compose, wait for the world to finish the mission,
# keep every container's log, and tear everything down (containers/README.md).
# Usage: containers/up.sh [COMPOSE_FILE]        (default: docker-compose.yml at the root)
#   ISAPF_PROJECT=isapf       compose project name (container names <project>_<service>_1)
#   ISAPF_RUNS=DIR            host directory of the run directory (default ./runs/compose
#                             beside the compose file); logs go to DIR/logs/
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
runs="${ISAPF_RUNS:-$(dirname "$file")/runs/compose}"
export ISAPF_RUNS="$runs"
timeout_s="${ISAPF_UP_TIMEOUT:-600}"
pc=(podman-compose -p "$project" -f "$file")

command -v podman-compose >/dev/null || {
  echo "up.sh: podman-compose is missing: apt-get install -y podman podman-compose" >&2
  exit 2
}
mkdir -p "$runs"
world="${project}_world_1"

down() {
  local t=$SECONDS
  mkdir -p "$runs/logs"
  # SIGTERM to every node (SIGKILL after 10 s), then keep how each one ended and its log
  "${pc[@]}" stop -t 10 >/dev/null 2>&1 || true
  podman ps -a --filter "label=io.podman.compose.project=$project" \
    --format '{{.Names}} {{.ExitCode}}' >"$runs/exit-codes.txt" 2>/dev/null || true
  for c in $(podman ps -a --filter "label=io.podman.compose.project=$project" \
    --format '{{.Names}}'); do
    podman logs "$c" >"$runs/logs/${c#"${project}"_}.log" 2>&1 || true
  done
  "${pc[@]}" down -t 10 >/dev/null 2>&1 || true
  # podman-compose 1.0.3 leaves the project's network behind
  for n in $(podman network ls -q --filter "label=io.podman.compose.project=$project"); do
    podman network rm "$n" >/dev/null 2>&1 || true
  done
  echo "up.sh: torn down in $((SECONDS - t)) s (exit codes: $runs/exit-codes.txt)"
}
trap down EXIT
trap 'exit 130' INT TERM

t0=$SECONDS
"${pc[@]}" down -t 2 >/dev/null 2>&1 || true # leftovers of an interrupted run
"${pc[@]}" up -d --no-build >"$runs/compose-up.log" 2>&1 || {
  tail -n 30 "$runs/compose-up.log" >&2
  exit 3
}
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
