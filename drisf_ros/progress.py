"""The one progress bar of the command-line tools (drisf-replay, drisf-eval, drisf-demo): tqdm.

One line on stderr: label, count/total, rate, elapsed and remaining time, and what the last step
reported (``bar.set_postfix_str``). ``enabled=None`` draws only on a terminal.
"""

from __future__ import annotations

import sys
from typing import TextIO

from tqdm import tqdm

__all__ = ['progress_bar']


def progress_bar(total: int | None, label: str = '', *, unit: str = 'pair', enabled: bool | None = None,
                 stream: TextIO | None = None, min_interval: float = 0.2) -> tqdm:
    """A tqdm bar over ``total`` steps (None: a count without ETA) on ``stream`` (stderr)."""
    return tqdm(total=total, desc=label or None, unit=unit, file=stream if stream is not None else sys.stderr,
                disable=None if enabled is None else not enabled, mininterval=min_interval, dynamic_ncols=True)
