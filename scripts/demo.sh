#!/usr/bin/env bash
# The project's main job: set up (fast when nothing changed), then the demo on the embedded
# default model: held-out synthetic test scenes -> a rosbag2 (MCAP) bag -> replayed through the
# ROS 2 node surfemb_node over DDS on loopback -> BOP19 AR -> output bag and pictures, in out/demo.
#
# Usage: bash scripts/demo.sh [surfemb demo ARGS...]
#   e.g. bash scripts/demo.sh --images 4 --depth        (see: .venv/bin/surfemb demo --help)
# What it shows and how to read its output: docs/demo.md.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$REPO"
VENV="$(realpath -m "${VENV:-$REPO/.venv}")"
export VENV

bash "$REPO/scripts/setup.sh"

# albumentations (imported by the training code) must not call the internet
export NO_ALBUMENTATIONS_UPDATE=1
# DDS discovery stays on this machine; a domain of its own unless the caller chose one
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( $$ % 90 + 10 ))}"
exec "$VENV/bin/surfemb" demo "$@"
