#!/usr/bin/env bash
# Idempotent set-up of the whole project on a Debian 12 / Python 3.11 machine.
#
#   1. .venv with Python 3.11 and the pinned dependencies of requirements/lock.txt
#   2. fix-ups inside .venv that the ROS 2 wheels need to build rosidl packages
#   3. a `ros2` command (tools/ros2) when no real ROS 2 CLI is installed
#   4. colcon build of src/ into ros_ws/{build,install,log}
#   5. env.sh, the one script users source
#
# Every step is skipped when its inputs are unchanged (stamp files in .venv and ros_ws), so
# a second run with nothing changed takes seconds. Set GRAN_SETUP_FORCE=1 to redo all.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
VENV="$ROOT/.venv"
WS="$ROOT/ros_ws"
PY_BIN="${GRAN_PYTHON:-python3.11}"
t0=$(date +%s)
log() { printf '[setup %3ds] %s\n' "$(( $(date +%s) - t0 ))" "$*"; }
hash_of() { cat "$@" 2>/dev/null | sha256sum | cut -d' ' -f1; }
force="${GRAN_SETUP_FORCE:-0}"

# On a machine with a real ROS 2 Jazzy install (e.g. the ros:jazzy Docker image) use it:
# the venv is then created with --system-site-packages so that rclpy & co. come from
# /opt/ros/jazzy and only the non-ROS Python dependencies are installed from PyPI.
# GRAN_ROS_DIR and GRAN_SETUP_DETECT_ONLY=1 (print the decision and the requirement list,
# change nothing) let tests/test_setup_paths.py check this path on a fake ROS install.
ROS_DIR="${GRAN_ROS_DIR:-/opt/ros/jazzy}"
SYSTEM_ROS=0
if [[ -f "$ROS_DIR/setup.bash" && "${GRAN_USE_WHEELS:-0}" != 1 ]]; then SYSTEM_ROS=1; fi
if [[ "${GRAN_SETUP_DETECT_ONLY:-0}" == 1 ]]; then
  echo "SYSTEM_ROS=$SYSTEM_ROS"
  if [[ $SYSTEM_ROS == 1 ]]; then
    "${GRAN_PYTHON:-python3}" "$ROOT/scripts/noros_requirements.py" \
      "${GRAN_REQUIREMENTS_DIR:-$ROOT/requirements}"
  fi
  exit 0
fi

# ---- 1. virtual environment ---------------------------------------------------------
if [[ ! -x "$VENV/bin/python" ]]; then
  command -v "$PY_BIN" >/dev/null || { echo "setup: $PY_BIN not found (Python 3.11 is required)" >&2; exit 1; }
  log "creating .venv with $("$PY_BIN" --version)"
  if [[ $SYSTEM_ROS == 1 ]]; then "$PY_BIN" -m venv --system-site-packages "$VENV"; else "$PY_BIN" -m venv "$VENV"; fi
fi
ver=$("$VENV/bin/python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
# The PyPI ROS wheels are cp311 only; a system ROS brings its own Python (3.12 on Noble).
if [[ $SYSTEM_ROS == 0 && "$ver" != 3.11 ]]; then
  echo "setup: .venv has Python $ver, 3.11 is required for the ROS 2 wheels (delete .venv)" >&2
  exit 1
fi

if [[ $SYSTEM_ROS == 1 ]]; then
  LOCK="$ROOT/requirements/lock-noros.txt"
  "$VENV/bin/python" "$ROOT/scripts/noros_requirements.py" "$ROOT/requirements" > "$LOCK"
else
  LOCK="$ROOT/requirements/lock.txt"
fi
want=$(hash_of "$LOCK")
if [[ $force == 1 || "$(cat "$VENV/.gran_lock_hash" 2>/dev/null)" != "$want" ]]; then
  log "installing pinned dependencies from ${LOCK#$ROOT/} (first time: a few minutes)"
  "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check -r "$LOCK"
  echo "$want" > "$VENV/.gran_lock_hash"
  rm -f "$VENV/.gran_fixups_done"
else
  log "dependencies up to date"
fi

# ---- 2. fix-ups of the ROS 2 wheels (inside .venv only) -----------------------------
# The exported CMake targets *__rosidl_generator_py of the message wheels carry two include
# paths of the machine the wheels were built on (/opt/python/cp311-cp311/...). CMake refuses
# imported targets with non-existent include paths, so building any interface package fails.
# Rewrite them to this venv's Python include dir and numpy include dir.
if [[ $SYSTEM_ROS == 0 && ( $force == 1 || ! -f "$VENV/.gran_fixups_done" ) ]]; then
  py_inc=$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')
  np_inc=$("$VENV/bin/python" -c 'import numpy; print(numpy.get_include())')
  n=0
  while IFS= read -r -d '' f; do
    sed -i -e "s#/opt/python/cp311-cp311/include/python3.11#${py_inc}#g" \
           -e "s#/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include#${np_inc}#g" "$f"
    n=$((n + 1))
  done < <(grep -lZ -r '/opt/python/cp311-cp311' "$VENV/share" --include='*.cmake' || true)
  log "patched $n CMake export files of the ROS wheels (baked-in build paths)"
  touch "$VENV/.gran_fixups_done"
fi

# ---- 3. ros2 command ----------------------------------------------------------------
if [[ $SYSTEM_ROS == 0 ]]; then
  install -m 0755 "$ROOT/tools/ros2" "$VENV/bin/ros2"
fi

# ---- 4. colcon build ---------------------------------------------------------------
mkdir -p "$WS"
# Inputs of the build: with --symlink-install, Python modules are linked, not copied, so
# only package manifests, setup files, interfaces, config and resource markers matter.
src_hash=$( (cd "$ROOT" && find src -type f \( -name package.xml -o -name setup.py \
  -o -name setup.cfg -o -name CMakeLists.txt -o -name '*.msg' -o -name '*.srv' \
  -o -name '*.action' -o -path '*/config/*' -o -path '*/resource/*' \) | LC_ALL=C sort \
  | xargs -d '\n' sha256sum; echo "$want $SYSTEM_ROS") | sha256sum | cut -d' ' -f1)
if [[ $force == 1 || "$(cat "$WS/.gran_build_hash" 2>/dev/null)" != "$src_hash" || ! -f "$WS/install/setup.bash" ]]; then
  log "colcon build into ros_ws/"
  (
    set +u
    if [[ $SYSTEM_ROS == 1 ]]; then source "$ROS_DIR/setup.bash"; fi
    export AMENT_PREFIX_PATH="$VENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
    export CMAKE_PREFIX_PATH="$VENV${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}"
    export PATH="$VENV/bin:$PATH"
    cd "$ROOT"
    COLCON="$VENV/bin/colcon"; [[ -x "$COLCON" ]] || COLCON=colcon
    # src/tf2_msgs stands in for the ros-jazzy-tf2-msgs wheel that PyPI lacks; a system
    # ROS 2 (docker/) brings the real package
    skip=()
    [[ $SYSTEM_ROS == 1 && -d "$ROS_DIR/share/tf2_msgs" ]] && skip=(--packages-skip tf2_msgs)
    "$COLCON" --log-base "$WS/log" build --base-paths src "${skip[@]}" \
      --build-base "$WS/build" --install-base "$WS/install" --symlink-install \
      --event-handlers console_cohesion- summary+ status- \
      --cmake-args -DPython3_EXECUTABLE="$VENV/bin/python" -DBUILD_TESTING=OFF
  )
  echo "$src_hash" > "$WS/.gran_build_hash"
else
  log "workspace build up to date"
fi

# ---- 5. env.sh ------------------------------------------------------------------------
"$VENV/bin/python" "$ROOT/scripts/write_env.py" --root "$ROOT" --system-ros "$SYSTEM_ROS"
log "done. Use it with:  source $ROOT/env.sh"
