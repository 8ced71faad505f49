"""Where the shared evaluation data lives (KITTI frames, the odometry sequence)."""

from __future__ import annotations

import os
from pathlib import Path


def shared_data() -> Path:
    """``$DRISF_SHARED_DATA``, else ``../shared/data`` beside the repository checkout.

    Tests that read it skip with a reason where it is absent (a user's fresh clone); in CI it is
    there (``--no-skips``)."""
    env = os.environ.get('DRISF_SHARED_DATA')
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1] / '..' / 'shared' / 'data'


def shared_sequence(data: Path | None = None) -> Path:
    """The shared KITTI odometry sequence (``kitti_odometry/sequences/s1``) under ``data``
    (default :func:`shared_data`)."""
    return (data if data is not None else shared_data()) / 'kitti_odometry' / 'sequences' / 's1'
