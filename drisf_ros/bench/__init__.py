"""Benchmarks (not tests): ``drisf-bench solver | cues | node``, one module per subcommand."""

from __future__ import annotations

import sys
from pathlib import Path


def sequence_folder(given: Path | None, command: str) -> Path | None:
    """``given``, else the shared odometry sequence; None (and why, on stderr) where it is not a folder."""
    from drisf_ros.paths import shared_sequence

    sequence = given or shared_sequence()
    if not sequence.is_dir():
        print(f'drisf-bench {command}: no sequence folder at {sequence} (give --sequence)', file=sys.stderr)
        return None
    return sequence
