#!/usr/bin/env bash
# The project's test command: set up (fast when nothing changed), then run pytest in .venv.
#
# Usage: bash scripts/test.sh [PYTEST ARGS...]     e.g. bash scripts/test.sh -q -m slow
# Every rclpy process the tests start stays on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=
# LOCALHOST) and on a domain of its own (ROS_DOMAIN_ID random in 10..99 unless already set).
#
# The tests run in SURFEMB_TEST_WORKERS (default 2, at most the CPU count) pytest-xdist worker
# processes, whole files per worker (--dist loadfile: module fixtures are built once, the tests
# of one file run in order; the longest files first); worker N uses ROS domains
# ROS_DOMAIN_ID + 2N and + 2N + 1 (test/conftest.py). Your arguments come after these, so `-n 0`
# runs everything in one process (needed for -s / pdb), and `-p no:xdist` turns the plug-in off.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO"
VENV="$(realpath -m "${VENV:-$REPO/.venv}")"
export VENV

bash "$REPO/scripts/setup.sh"

if [[ -n "${ROS_AUTOMATIC_DISCOVERY_RANGE:-}" && "$ROS_AUTOMATIC_DISCOVERY_RANGE" != LOCALHOST ]]; then
  echo "[test] overriding ROS_AUTOMATIC_DISCOVERY_RANGE=$ROS_AUTOMATIC_DISCOVERY_RANGE with LOCALHOST"
fi
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$((RANDOM % 90 + 10))}"
export NO_ALBUMENTATIONS_UPDATE=1
echo "[test] ROS_DOMAIN_ID=$ROS_DOMAIN_ID ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST"

workers="${SURFEMB_TEST_WORKERS:-2}"
ncpu="$(nproc 2>/dev/null || echo 1)"
((workers <= ncpu)) || workers=$ncpu
xdist=()
if [[ "$*" != *no:xdist* ]] && "$VENV/bin/python" -c "import xdist" 2>/dev/null; then
  # --no-loadscope-reorder: files in collection order, which test/conftest.py makes longest first
  if ((workers > 1)); then xdist=(-n "$workers" --dist loadfile --no-loadscope-reorder)
  else xdist=(-n 0); fi
  echo "[test] $workers pytest-xdist worker(s) (SURFEMB_TEST_WORKERS; -n 0 for one process)"
fi

set +e
"$VENV/bin/python" -m pytest "${xdist[@]}" "$@"
rc=$?
set -e
if [[ $rc == 5 ]]; then
  echo "[test] pytest collected no tests (exit 5): treated as success"
  rc=0
fi
exit $rc
