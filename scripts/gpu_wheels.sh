#!/usr/bin/env bash
# Download, here, the wheels that the GPU machine lacks for the CUDA checks (scripts/gpu_check.sh).
# That machine runs Python 3.12 with torch, numpy, scipy, numba, OpenCV, PyYAML and pytest, but
# not trimesh or point-cloud-utils, and it cannot reach a package index. The wheels go to .whl/
# (git-ignored, about 11 MB), which the device call carries: carry [".whl"].
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
  --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 --platform manylinux1_x86_64 \
  -d .whl trimesh==5.2.4 point-cloud-utils==0.34.0
ls -l .whl
