"""What every benchmark times with: wait for the device, and time a call a few times."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import torch

__all__ = ['synchronize', 'timed']


def synchronize(device: str | torch.device) -> None:
    """Wait for the queued work of a CUDA ``device`` (nothing to wait for on the CPU)."""
    if torch.device(device).type == 'cuda':
        torch.cuda.synchronize(device)


def timed(fn: Callable[[], Any], repeats: int, device: str | torch.device) -> tuple[Any, list[float]]:
    """(the last output, ms of each of ``repeats`` calls of ``fn``, at least one), the device synchronised around each."""
    times = []
    out = None
    for _ in range(max(repeats, 1)):
        synchronize(device)
        t = time.perf_counter()
        out = fn()
        synchronize(device)
        times.append((time.perf_counter() - t) * 1e3)
    return out, times
