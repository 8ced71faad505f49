"""The torch thread policy, one place for the node, the replay, the benchmarks and the evaluation.

Torch intra-op threads default to one fewer than the CPU cores (at least 1). Measured on the
2-core development machine: a solve took 0.4 s with 1 intra-op thread beside a spinning executor
and 3-20 s with 2, the OpenMP team fighting the other threads (executor, OpenCV, DDS, a second
process) for the cores; the many mid-sized ops are dominated by thread hand-offs.
"""

from __future__ import annotations

import os

import torch

__all__ = ['resolve_torch_threads', 'set_torch_threads']


def resolve_torch_threads(requested: int | None) -> int:
    """``requested`` when positive; None or 0: one fewer than the CPU cores, at least 1."""
    if requested is not None and requested < 0:
        msg = f'torch threads must be >= 0 (0 = the default), got {requested}'
        raise ValueError(msg)
    return requested or max(1, (os.cpu_count() or 2) - 1)


def set_torch_threads(requested: int | None = None) -> int:
    """Apply the policy to the calling thread's torch (a no-op when already so); returns the count.

    The count is per OS thread for OpenMP, so a worker thread that runs torch calls this itself.
    """
    n = resolve_torch_threads(requested)
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n
