#!/usr/bin/env bash
# Build the ROS 2 interface packages kept in interfaces/ (vision_msgs, tf2_msgs, ...) into a
# virtual environment, from the ROS 2 Jazzy wheels installed there (no ROS install needed).
#
# Usage: bash scripts/build_interfaces.sh [VENV] [PACKAGE...]
#   VENV      default <repo>/.venv
#   PACKAGE   names of folders under interfaces/ (default: every folder with a package.xml)
#   FORCE=1   build even when `import <package>.msg` already works
#   JOBS=N    parallel compile jobs (default: number of CPUs)
#
# A package is built only when `import <package>.msg` fails (another install, e.g. a sourced
# ROS 2, may provide it). What it does per package (SPEC §8):
#   1. Replace the /opt/python/cp3XX-cp3XX/... include paths that the wheels' exported CMake
#      files (share/*/cmake/export_*__rosidl_generator_pyExport.cmake) carry from the machine
#      that built them with this interpreter's Python and NumPy include folders (once).
#   2. Configure with CMAKE_PREFIX_PATH = CMAKE_INSTALL_PREFIX = VENV,
#      Python3_EXECUTABLE = VENV/bin/python, BUILD_TESTING=OFF; build; install.
#   3. Check `VENV/bin/python -c "import <package>.msg"` with no extra environment variables.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$(realpath -m "${1:-$REPO/.venv}")"
PY="$VENV/bin/python"
JOBS="${JOBS:-$(nproc 2>/dev/null || echo 2)}"

log() { echo "[build_interfaces] $*"; }
die() { echo "[build_interfaces] ERROR: $*" >&2; exit 1; }

[[ -x "$PY" ]] || die "no Python at $PY (create the venv first: bash scripts/setup.sh)"
command -v cmake >/dev/null || die "cmake not found (apt-get install cmake)"
command -v c++ >/dev/null || command -v g++ >/dev/null || die "no C++ compiler (apt-get install g++)"

shift || true
if (($#)); then
  PACKAGES=("$@")
else
  PACKAGES=()
  for d in "$REPO"/interfaces/*/; do
    [[ -f "$d/package.xml" ]] && PACKAGES+=("$(basename "$d")")
  done
fi
TODO=()
for pkg in "${PACKAGES[@]}"; do
  [[ -f "$REPO/interfaces/$pkg/CMakeLists.txt" ]] || die "missing interfaces/$pkg/CMakeLists.txt"
  if [[ "${FORCE:-0}" != 1 ]] && "$PY" -c "import $pkg.msg" 2>/dev/null; then
    log "$pkg is already importable from $PY; not building it (FORCE=1 rebuilds)"
  else
    TODO+=("$pkg")
  fi
done
if ((${#TODO[@]} == 0)); then
  log "nothing to build"
  exit 0
fi

[[ -d "$VENV/share/rosidl_default_generators" ]] || \
  die "$VENV has no rosidl_default_generators: pip install -r requirements-ros.txt first"

log "patching exported CMake include paths in $VENV/share"
"$PY" - "$VENV" <<'PYEOF'
"""Point the wheels' exported rosidl_generator_py include dirs at this interpreter."""
import glob
import os
import re
import sys
import sysconfig

import numpy

venv = sys.argv[1]
py_inc = sysconfig.get_paths()["include"]
np_inc = numpy.get_include()
for path in (py_inc, np_inc):
    if not os.path.isfile(os.path.join(path, "Python.h" if path == py_inc else "numpy/arrayobject.h")):
        sys.exit(f"include folder {path} lacks its headers (install the Python dev headers)")
# A foreign interpreter prefix such as /opt/python/cp311-cp311, followed by the rest of the path.
foreign = re.compile(r"/opt/python/cp\d+-cp\d+[^;\"]*")


def local(match: re.Match) -> str:
    text = match.group(0)
    if "numpy" in text:
        return np_inc
    if re.search(r"/include/python3\.\d+$", text):
        return py_inc
    return text


pattern = os.path.join(venv, "share", "*", "cmake", "export_*__rosidl_generator_pyExport.cmake")
changed = 0
for name in sorted(glob.glob(pattern)):
    with open(name, encoding="utf-8") as f:
        old = f.read()
    new = foreign.sub(local, old)
    if new != old:
        with open(name, "w", encoding="utf-8") as f:
            f.write(new)
        changed += 1
left = [n for n in glob.glob(pattern) if "/opt/python/" in open(n, encoding="utf-8").read()]
if left:
    sys.exit(f"unpatched foreign paths remain in: {left}")
print(f"[build_interfaces] patched {changed} file(s); Python {py_inc}; NumPy {np_inc}")
PYEOF

BUILD_ROOT="$(mktemp -d "${TMPDIR:-/tmp}/surfemb_interfaces_build.XXXXXX")"
trap 'rm -rf "$BUILD_ROOT"' EXIT
# Build against the venv only: its interpreter first on PATH, its prefix as the only ament and
# CMake prefix (rosidl finds its type supports through the ament index).
export PATH="$VENV/bin:$PATH"
export AMENT_PREFIX_PATH="$VENV"
unset CMAKE_PREFIX_PATH
for pkg in "${TODO[@]}"; do
  SRC="$REPO/interfaces/$pkg"
  BUILD="$BUILD_ROOT/$pkg"
  mkdir -p "$BUILD"
  log "$pkg: configuring in $BUILD (install prefix $VENV)"
  cmake -S "$SRC" -B "$BUILD" \
    -DCMAKE_BUILD_TYPE=Release \
    -DCMAKE_PREFIX_PATH="$VENV" \
    -DCMAKE_INSTALL_PREFIX="$VENV" \
    -DPython3_EXECUTABLE="$PY" \
    -DPYTHON_EXECUTABLE="$PY" \
    -DBUILD_TESTING=OFF > "$BUILD/configure.log" 2>&1 || {
      tail -n 60 "$BUILD/configure.log" >&2; die "$pkg: cmake configure failed"; }
  log "$pkg: building with $JOBS job(s)"
  cmake --build "$BUILD" -j "$JOBS" > "$BUILD/build.log" 2>&1 || {
    tail -n 60 "$BUILD/build.log" >&2; die "$pkg: build failed"; }
  cmake --install "$BUILD" > "$BUILD/install.log" 2>&1 || {
    tail -n 40 "$BUILD/install.log" >&2; die "$pkg: install failed"; }
  env -u AMENT_PREFIX_PATH -u PYTHONPATH "$PY" -c "import $pkg.msg" || \
    die "$pkg: built, but 'import $pkg.msg' fails in $PY"
  log "$pkg installed into $VENV"
done
