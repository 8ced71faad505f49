"""Benchmarks (not tests): ``drisf-bench solver | cues | node``, one module per subcommand."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any


def sequence_folder(given: Path | None, command: str) -> Path | None:
    """``given``, else the shared odometry sequence; None (and why, on stderr) where it is not a folder."""
    from drisf_ros.paths import shared_sequence

    sequence = given or shared_sequence()
    if not sequence.is_dir():
        print(f'drisf-bench {command}: no sequence folder at {sequence} (give --sequence)', file=sys.stderr)
        return None
    return sequence


def publish(text: str, record: Any, json_path: Path | None) -> int:
    """Print a command's report and write its record to ``json_path`` (if given); exit code 0."""
    print(text)
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(record, indent=1))
    return 0
