"""test/ros on sys.path: these tests make their rclpy contexts as the node tests do (node_harness.ros_context)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'ros'))
