#!/usr/bin/env bash
# Kept for existing instructions: builds interfaces/vision_msgs only, through the general
# scripts/build_interfaces.sh (which builds every package under interfaces/).
#
# Usage: bash scripts/build_vision_msgs.sh [VENV]      (FORCE=1, JOBS=N as build_interfaces.sh)
set -euo pipefail
REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
exec bash "$REPO/scripts/build_interfaces.sh" "${1:-$REPO/.venv}" vision_msgs
