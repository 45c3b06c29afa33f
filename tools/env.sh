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
