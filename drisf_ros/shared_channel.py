"""A duplex multiprocessing Connection whose large arrays travel through shared memory.

The cue process sends ~16 MB of cues a pair (two disparity maps, the flow, masks, the instance
map, two grey images) and gets ~5 MB of images. Through the pipe itself, 16 MB cost up to ~30 ms
of the sender's CPU and ~8 ms of the receiver's (64 KiB at a time, a wake-up per piece, copies
on both sides; docs/results.md, "The cue process's pipe"). Here each object is pickled
with protocol 5: the small pickle goes through the pipe, and its out-of-band buffers (contiguous
numpy arrays) are copied into a memfd mapping that both processes share, one per direction, and
copied out by the receiver (~2 ms for 16 MB). Requests and replies alternate (the cue process
answers one request at a time), so a mapping is never written while its last message is being
read.

Where ``os.memfd_create`` is missing (not Linux) the channel sends everything through the pipe,
as multiprocessing does.
"""

from __future__ import annotations

import io
import mmap
import os
import pickle
from multiprocessing.reduction import DupFd, ForkingPickler
from typing import Any

__all__ = ['SharedChannel', 'shared_memory_available']

_ALIGN = 64  # each buffer starts on a cache line


def shared_memory_available() -> bool:
    return hasattr(os, 'memfd_create')


class _InheritedFd:
    """A file descriptor that a spawned child inherits (pickled with ``DupFd`` while spawning)."""

    def __init__(self, fd: int) -> None:
        self.fd = fd

    def __reduce__(self) -> tuple[Any, tuple[Any]]:
        return _rebuild_fd, (DupFd(self.fd),)


def _rebuild_fd(dup: Any) -> _InheritedFd:
    return _InheritedFd(dup.detach())


class _Mapping:
    """One direction's shared file and this process's mapping of it (grown on demand)."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.map: mmap.mmap | None = None

    def ensure(self, size: int, *, grow: bool) -> mmap.mmap:
        """A mapping of at least ``size`` bytes: the writer (``grow``) enlarges the file, the
        reader maps what the writer made."""
        if self.map is None or len(self.map) < size:
            if self.map is not None:
                self.map.close()
                self.map = None
            if grow:
                os.ftruncate(self.fd, max(size, os.fstat(self.fd).st_size))
            self.map = mmap.mmap(self.fd, os.fstat(self.fd).st_size)
        return self.map

    def close(self) -> None:
        if self.map is not None:
            self.map.close()
            self.map = None
        try:
            os.close(self.fd)
        except OSError:
            pass


class SharedChannel:
    """``send(obj)`` / ``recv()`` over ``conn`` (a duplex multiprocessing Connection), with the
    arrays in shared memory. Build the parent's end with :meth:`create`, hand
    :meth:`child_arguments` to the spawned child and build its end with :meth:`attach`."""

    def __init__(self, conn: Any, outgoing: _Mapping | None, incoming: _Mapping | None) -> None:
        self.conn = conn
        self._out = outgoing
        self._in = incoming

    @classmethod
    def create(cls, conn: Any) -> SharedChannel:
        """The parent's end; shared memory where the system has memfd."""
        if not shared_memory_available():
            return cls(conn, None, None)
        return cls(conn, _Mapping(os.memfd_create('drisf_to_child')), _Mapping(os.memfd_create('drisf_to_parent')))

    def child_arguments(self) -> tuple[Any, Any]:
        """What the child's :meth:`attach` takes, as Process arguments (spawn start method)."""
        if self._out is None or self._in is None:
            return None, None
        return _InheritedFd(self._out.fd), _InheritedFd(self._in.fd)

    @classmethod
    def attach(cls, conn: Any, to_child: Any, to_parent: Any) -> SharedChannel:
        """The child's end, from the parent's :meth:`child_arguments`."""
        if to_child is None or to_parent is None:
            return cls(conn, None, None)
        return cls(conn, _Mapping(to_parent.fd), _Mapping(to_child.fd))

    def send(self, obj: Any) -> None:
        """Pickle ``obj`` (raising before anything is sent if it cannot be) and send it."""
        if self._out is None:
            self.conn.send(obj)
            return
        buffers: list[pickle.PickleBuffer] = []
        head = io.BytesIO()
        ForkingPickler(head, 5, True, buffers.append).dump(obj)
        views = [b.raw() for b in buffers]
        layout, end = [], 0
        for view in views:
            layout.append((end, view.nbytes))
            end += -(-view.nbytes // _ALIGN) * _ALIGN
        if views:
            target = memoryview(self._out.ensure(end, grow=True))
            try:
                for (offset, size), view in zip(layout, views):
                    target[offset : offset + size] = view
            finally:
                target.release()
        self.conn.send_bytes(pickle.dumps((head.getvalue(), layout), protocol=5))

    def recv(self) -> Any:
        """The next object (EOFError / OSError as Connection.recv raises them)."""
        if self._in is None:
            return self.conn.recv()
        head, layout = pickle.loads(self.conn.recv_bytes())
        if not layout:
            return pickle.loads(head)
        end = max(offset + size for offset, size in layout)
        source = memoryview(self._in.ensure(end, grow=False))
        try:
            buffers = [bytearray(source[offset : offset + size]) for offset, size in layout]
        finally:
            source.release()
        return pickle.loads(head, buffers=buffers)

    def close(self) -> None:
        """Close the connection (a thread waiting in :meth:`recv` gets an error, not a hang)."""
        self.conn.close()

    def release(self) -> None:
        """Close this process's side of the shared memory (once nothing reads it any more)."""
        for mapping in (self._out, self._in):
            if mapping is not None:
                try:
                    mapping.close()
                except BufferError:  # a reader still holds a view: the mapping goes with it
                    pass
