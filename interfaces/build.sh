#!/usr/bin/env bash
# Builds the interface packages in interfaces/ (tf2_msgs, drisf_msgs) with the PyPI rosidl
# toolchain and installs them into the venv's own prefix (VENV/lib, VENV/lib/python3.X/
# site-packages, VENV/share), beside the PyPI ROS wheels. Nothing needs sourcing afterwards: the
# ros-wheels-bootstrapper .pth those wheels install re-executes the venv's python with
# VENV/lib on LD_LIBRARY_PATH, which is where the built libraries go.
#
# Usage: interfaces/build.sh VENV [BUILD_DIR]   (run by `make setup`)
# A tf2_msgs that already imports from outside VENV (a ROS install) is used, not built.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
venv="$(cd "${1:?usage: build.sh VENV [BUILD_DIR]}" && pwd)"
build="${2:-$here/../build/interfaces}"
py="$venv/bin/python"
jobs="$(nproc 2>/dev/null || echo 2)"

packages=(drisf_msgs)
if "$py" -c "
import sys, tf2_msgs.msg
sys.exit(0 if tf2_msgs.__file__.startswith(sys.prefix) else 1)" 2>/dev/null \
   || ! "$py" -c 'import tf2_msgs.msg' 2>/dev/null; then
  packages=(tf2_msgs drisf_msgs)
else
  echo "interfaces: tf2_msgs imports from $("$py" -c 'import tf2_msgs; print(tf2_msgs.__file__)'); not building it"
fi

for pkg in "${packages[@]}"; do
  rm -rf "${build:?}/$pkg"  # a fresh configure: a cache from another venv or source would not do
  echo "interfaces: building $pkg into $venv"
  "$venv/bin/cmake" -S "$here/$pkg" -B "$build/$pkg" -Wno-dev --log-level=WARNING \
    -DCMAKE_BUILD_TYPE=Release \
    -DBUILD_TESTING=OFF \
    -DCMAKE_INSTALL_PREFIX="$venv" \
    -DCMAKE_PREFIX_PATH="$venv" \
    -DPython3_EXECUTABLE="$py" \
    -DCMAKE_PROJECT_INCLUDE="$here/cmake/pypi_wheel_fixes.cmake"
  "$venv/bin/cmake" --build "$build/$pkg" --parallel "$jobs" -- --no-print-directory > "$build/$pkg/build.log" 2>&1 \
    || { tail -n 60 "$build/$pkg/build.log"; exit 1; }
  "$venv/bin/cmake" --install "$build/$pkg" > "$build/$pkg/install.log"
done
"$py" -c "import tf2_msgs.msg, drisf_msgs.msg; print('interfaces: tf2_msgs and drisf_msgs import')"
