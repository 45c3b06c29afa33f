"""Test set-up shared by every test: the project root on sys.path, ROS environment."""

import os
from pathlib import Path
import sys
import tempfile

ROOT = Path(__file__).resolve().parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
# rclpy needs a writable log folder and ament_index a prefix (the venv root works).
os.environ.setdefault('ROS_LOG_DIR', os.path.join(tempfile.gettempdir(), 'kc_ros_test_logs'))
os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
