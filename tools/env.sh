# Create (once) and activate the project's virtual environment, with the ROS variables set.
# The scripts source it; so can a shell (`source tools/env.sh`): it changes neither the
# shell's options nor its working folder, and returns 1 if the set-up fails.
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
VENV=${KC_VENV:-$ROOT/.venv}
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
if [ ! -x "$VENV/bin/python" ]; then
  echo "== creating $VENV"
  "$PY" -m venv "$VENV" || { echo "kc_ros: cannot create $VENV with $PY" >&2; return 1; }
fi
if [ ! -f "$VENV/.kc_ros_installed" ] || [ "$ROOT/setup.py" -nt "$VENV/.kc_ros_installed" ]; then
  echo "== installing kc_ros and its dependencies into $VENV"
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check -e "$ROOT[test]" 2>&1 \
    | grep -v -e "^WARNING: Location" -e "is ignored: it is neither a file nor a directory" \
    || true   # grep finds nothing to show: fine (the import below tells)
  "$VENV/bin/python" -c "import kc_ros, rclpy, numba" \
    || { echo "kc_ros: the installation into $VENV failed (see above)" >&2; return 1; }
  touch "$VENV/.kc_ros_installed"
  rm -f "$VENV/.kc_ros_warm"   # a new install: compile the kernels again (below)
fi
export PATH="$VENV/bin:$PATH"
# rclpy and ament_index need these outside a sourced ROS workspace.
export AMENT_PREFIX_PATH="${AMENT_PREFIX_PATH:-$VENV}"
export ROS_LOG_DIR="${ROS_LOG_DIR:-${TMPDIR:-/tmp}/kc_ros_logs}"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
# The ROS 2 tools that PyPI lacks (the ros2 command line, launch, launch_ros, mocap4r2_msgs),
# once tools/test.sh has added them from ../shared/ros2: their colcon workspace in front.
# Its setup script reads unset variables: sourced with `set +u`, the caller's -u restored.
if [ -f "$VENV/.kc_ros2_tools" ] && [ -f "$VENV/../ros2_ws/install/local_setup.bash" ]; then
  case $- in
    *u*) set +u; source "$VENV/../ros2_ws/install/local_setup.bash"; set -u ;;
    *) source "$VENV/../ros2_ws/install/local_setup.bash" ;;
  esac
fi
# numba's compiled kernels (cache=True) go to a folder of the venv: writable wherever the
# package is installed; `kc_bag warm` fills it once per install, so no first run compiles.
# numba checks a cached kernel against its own file only, not the kernels it calls from
# other modules: the cache is keyed here by the sources of kc_ros/core, and a folder of
# ours is emptied when they change (a folder given in NUMBA_CACHE_DIR is left alone).
if [ -z "${NUMBA_CACHE_DIR:-}" ]; then
  export NUMBA_CACHE_DIR="$VENV/numba_cache"
  KC_OWN_CACHE=1
fi
KC_SOURCES_ID=$(cat "$ROOT"/kc_ros/core/*.py "$ROOT"/kc_ros/core/estimators/*.py | cksum)
if [ "$(cat "$VENV/.kc_ros_warm" 2>/dev/null)" != "$KC_SOURCES_ID" ]; then
  [ -n "${KC_OWN_CACHE:-}" ] && rm -rf "$NUMBA_CACHE_DIR"
  echo "== compiling the kernels once (kc_bag warm, into $NUMBA_CACHE_DIR; about 2 minutes)"
  "$VENV/bin/python" -m kc_ros.bag warm && echo "$KC_SOURCES_ID" > "$VENV/.kc_ros_warm" \
    || echo "kc_ros: kc_bag warm failed: the first run will compile the kernels" >&2
fi
unset KC_OWN_CACHE KC_SOURCES_ID
