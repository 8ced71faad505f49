"""test/ros on sys.path: the replay tests share node_harness's checks with the node tests."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'ros'))
