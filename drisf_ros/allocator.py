"""The C allocator's handling of freed memory, set once per process by SceneFlowPipeline.

Every pair allocates and frees ~60 MB of full-resolution arrays (cues, dense outputs, message
buffers). glibc's malloc gives freed blocks above its mmap threshold back to the kernel, and its
dynamic threshold often lags the sizes in use, so the next pair's arrays fault in fresh zeroed
pages: ~17 000 page faults a pair on the shared KITTI sequence, ~10 % of the fast profile's
replay time (docs/results.md, "Freed memory kept"). With a 32 MiB threshold (glibc's largest)
and no trimming, freed blocks stay in the heap and the next pair reuses them; the peak resident
size is the same, as a pair needs all of them at once anyway.

Elsewhere than glibc (musl, macOS) nothing is changed.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging

__all__ = ['MMAP_THRESHOLD_BYTES', 'TRIM_THRESHOLD_BYTES', 'keep_freed_memory']

LOG = logging.getLogger('drisf_ros.allocator')

# glibc's mallopt parameters (malloc.h) and the values set.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
MMAP_THRESHOLD_BYTES = 32 << 20  # glibc refuses more (HEAP_MAX_SIZE / 2 on 64-bit)
TRIM_THRESHOLD_BYTES = 2**31 - 1  # mallopt's largest (an int): the heap's top is kept

_applied: bool | None = None


def keep_freed_memory() -> bool:
    """Keep freed blocks of up to 32 MiB in this process's heap for reuse (glibc ``mallopt``).
    Idempotent; True where it took effect, False where the C library is not glibc or refused."""
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6')
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # noqa: B018 - only glibc has it (and this mallopt)
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    # Each returns 1 on success; the mmap threshold first (setting either turns off glibc's
    # dynamic threshold, which alone would then stay at 128 KiB).
    _applied = bool(mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES))
    if not _applied:
        LOG.debug('mallopt refused the thresholds; freed memory goes back to the kernel as before')
    return _applied
