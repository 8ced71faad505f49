"""A write-only file that bypasses the page cache (``O_DIRECT``), for bags written once and not read back soon.

A replay writes ~30 MB of outputs a pair. Through the page cache each MB takes fresh pages: ~0.2
ms of kernel CPU a MB where freed pages are at hand, and ~2 ms on a virtual machine whose guest
pages are backed on first touch (this project's machine: ~45 ms a pair on the main thread). With
``O_DIRECT`` the device reads the data from one reused, page-aligned buffer: ~0.02 ms of CPU a MB,
and the cache keeps what it held.

``O_DIRECT`` needs block-aligned offsets, lengths and memory. Writes are copied into the buffer
and go out in whole blocks at the end of every write of a block or more (an mcap chunk) and when
the buffer is full; only the last partial block waits, and ``close`` writes it padded to a block
and truncates the file to its true length. So a process that dies loses at most that block, as a
buffered file loses its buffer. Where the file system refuses ``O_DIRECT`` (older kernels' tmpfs,
some network and FUSE file systems, platforms without it) the same writes go through an ordinary
descriptor.
"""

from __future__ import annotations

import errno
import mmap
import os
from pathlib import Path

__all__ = ['DirectFile']

# Alignment for offsets, lengths and memory: a page, which covers 512- and 4096-byte sector disks.
BLOCK = 4096


class DirectFile:
    """Append-only binary file for ``write``/``tell``/``flush``/``close`` (what rosbags' mcap
    writer uses). It continues the existing file ``path`` after its first ``len(prefix)`` bytes,
    which must be ``prefix``; ``buffer_bytes`` (a multiple of BLOCK) is the buffer the small
    writes collect in."""

    def __init__(self, path: str | Path, prefix: bytes = b'', *, buffer_bytes: int = 1 << 22) -> None:
        if buffer_bytes <= 0 or buffer_bytes % BLOCK:
            msg = f'buffer_bytes must be a positive multiple of {BLOCK}, got {buffer_bytes}'
            raise ValueError(msg)
        self.path = Path(path)
        self.direct = False
        self._fd = self._open_direct()
        if self._fd < 0:
            self._fd = os.open(self.path, os.O_WRONLY)
        self._buffer = mmap.mmap(-1, buffer_bytes)  # anonymous mappings are page-aligned
        self._view = memoryview(self._buffer)
        self._start = 0  # file offset of the buffer's first byte
        self._fill = 0
        self.closed = False
        self.write(prefix)

    def _open_direct(self) -> int:
        flag = getattr(os, 'O_DIRECT', 0)
        if not flag:
            return -1
        try:
            fd = os.open(self.path, os.O_WRONLY | flag)
        except OSError as err:
            if err.errno in (errno.EINVAL, errno.EOPNOTSUPP):
                return -1
            raise
        self.direct = True
        return fd

    def write(self, data: bytes | bytearray | memoryview) -> int:
        if self.closed:
            raise ValueError(f'write to closed file {self.path}')
        src = memoryview(data).cast('B')
        size = len(src)
        room = len(self._buffer) - self._fill
        while len(src) >= room:
            self._view[self._fill:] = src[:room]
            src = src[room:]
            self._fill = len(self._buffer)
            self._write_out(len(self._buffer))
            room = len(self._buffer)
        self._view[self._fill:self._fill + len(src)] = src
        self._fill += len(src)
        if size >= BLOCK:
            self.flush()  # a record's bytes go out with it: a crash loses at most the last partial block
        return size

    def tell(self) -> int:
        return self._start + self._fill

    def flush(self) -> None:
        """Write the whole blocks held back (the last partial block stays until close)."""
        whole = self._fill - self._fill % BLOCK
        if whole:
            self._write_out(whole)

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            end = self.tell()
            if self._fill:
                padded = -(-self._fill // BLOCK) * BLOCK
                self._view[self._fill:padded] = bytes(padded - self._fill)
                self._fill = padded
                self._write_out(padded)
            os.ftruncate(self._fd, end)
        finally:
            os.close(self._fd)
            self._view.release()
            self._buffer.close()

    def _write_out(self, length: int) -> None:
        """Write the buffer's first ``length`` bytes (a multiple of BLOCK) at its file offset and
        keep the rest at the buffer's start."""
        done = 0
        while done < length:
            try:
                with self._view[done:length] as rest:  # released even on errors: close releases the buffer
                    done += os.pwrite(self._fd, rest, self._start + done)
            except OSError as err:
                if err.errno != errno.EINVAL or not self.direct:
                    raise
                # The device wants a larger alignment than BLOCK: go on without O_DIRECT.
                os.close(self._fd)
                self._fd = os.open(self.path, os.O_WRONLY)
                self.direct = False
        rest = self._fill - length
        if rest:
            self._view[:rest] = self._view[length:self._fill]
        self._start += length
        self._fill = rest

    def __enter__(self) -> DirectFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
