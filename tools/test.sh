#!/usr/bin/env bash
# Set up (if needed) and run every test.
set -eu
source "$(dirname "$0")/env.sh"
cd "$ROOT"
# The ros2 command line and launch for the tests of test/ros/test_launch.py and
# test_ros2_cli.py: added once from ../shared/ros2 (a few minutes: pip, then a colcon build
# of two message packages in $VENV/../ros2_ws). Without that folder those tests skip.
ROS2_TOOLS="$ROOT/../shared/ros2"
if [ -f "$ROS2_TOOLS/setup.sh" ] && [ ! -f "$VENV/.kc_ros2_tools" ]; then
  echo "== adding the ros2 tools of $ROS2_TOOLS to $VENV"
  # a workspace built for an earlier venv at the same place is built again
  rm -f "$VENV/../ros2_ws/install/.kc_ros2_tools"
  if ! bash "$ROS2_TOOLS/setup.sh" "$VENV" >"$VENV/ros2_tools_setup.log" 2>&1; then
    grep -v "^WARNING: Location" "$VENV/ros2_tools_setup.log" | tail -20 >&2
    echo "kc_ros: adding the ros2 tools failed (log: $VENV/ros2_tools_setup.log)" >&2
    exit 1
  fi
  touch "$VENV/.kc_ros2_tools"
  source "$ROOT/tools/env.sh"   # again: now with the workspace
fi
# Two workers (pytest-xdist), each test file on one of them: the DDS tests of a file keep
# their domains to themselves. KC_TEST_WORKERS=0 runs everything in this process.
python -m pytest -q -n "${KC_TEST_WORKERS:-2}" --dist loadfile "$@"
