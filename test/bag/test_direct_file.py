"""DirectFile (bag/direct_file.py): the bytes written are the file, with or without O_DIRECT,
and BagWriter's mcap through it is the file rosbags' own buffered writer makes."""

from __future__ import annotations

import ctypes
import errno
import fcntl
import mmap
import os
import random
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer as RosbagsWriter

from drisf_ros.bag import direct_file
from drisf_ros.bag.direct_file import BLOCK, DirectFile
from drisf_ros.bag.writer import BagWriter
from msg_adapters.image import array_to_image
from msg_adapters.stamps import make_header


def _pieces(seed: int) -> list[bytes]:
    """Writes of every size class: empty, a byte, block-sized, odd, and larger than the buffer."""
    rng = random.Random(seed)
    sizes = [0, 1, BLOCK, BLOCK - 1, 3 * BLOCK + 5, 40_000, 70_000, 8 * BLOCK, 1, 130_000] + [rng.randrange(1, 9000)
                                                                                              for _ in range(40)]
    return [rng.randbytes(n) for n in sizes]


def _write_all(path: Path, prefix: bytes, pieces: list[bytes], **kwargs) -> DirectFile:
    path.write_bytes(prefix + b'stale bytes past the prefix are overwritten or cut')
    with DirectFile(path, prefix, buffer_bytes=16 * BLOCK, **kwargs) as out:
        expected = len(prefix)
        for k, piece in enumerate(pieces):
            assert out.write(piece) == len(piece)
            expected += len(piece)
            assert out.tell() == expected
            if k % 7 == 3:
                out.flush()
    return out


def _cached_pages(path: Path) -> int:
    """How many of the file's pages are in the page cache (mincore on a mapping of it)."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.mmap.restype = ctypes.c_void_p
    libc.mmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_long]
    libc.munmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t]
    libc.mincore.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p]
    size = path.stat().st_size
    pages = -(-size // mmap.PAGESIZE)
    vec = (ctypes.c_ubyte * pages)()
    fd = os.open(path, os.O_RDONLY)
    try:
        address = libc.mmap(None, size, mmap.PROT_READ, mmap.MAP_SHARED, fd, 0)
        assert address not in (None, ctypes.c_void_p(-1).value), os.strerror(ctypes.get_errno())
        try:
            assert libc.mincore(address, size, vec) == 0, os.strerror(ctypes.get_errno())
        finally:
            libc.munmap(address, size)
    finally:
        os.close(fd)
    return sum(v & 1 for v in vec)


@pytest.mark.parametrize('seed', [0, 1])
def test_the_file_holds_exactly_the_prefix_and_what_was_written(tmp_path, seed):
    prefix = b'\x89MCAP0\r\n' + bytes(range(40))
    pieces = _pieces(seed)
    path = tmp_path / 'out.bin'
    out = _write_all(path, prefix, pieces)
    assert path.read_bytes() == prefix + b''.join(pieces)
    assert out.closed
    with pytest.raises(ValueError, match='closed file'):
        out.write(b'x')


def test_written_around_the_page_cache_where_the_file_system_takes_o_direct(tmp_path):
    pieces = _pieces(4)
    direct, buffered = tmp_path / 'direct.bin', tmp_path / 'buffered.bin'
    out = _write_all(direct, b'', pieces)
    buffered.write_bytes(b''.join(pieces))
    pages = -(-buffered.stat().st_size // mmap.PAGESIZE)
    assert _cached_pages(buffered) == pages
    # Through the cache only where this file system refuses O_DIRECT itself.
    assert out.direct == _takes_o_direct(tmp_path)
    if out.direct:
        assert _cached_pages(direct) == 0
    assert direct.read_bytes() == buffered.read_bytes()


def test_where_o_direct_is_refused_the_same_bytes_go_through_an_ordinary_descriptor(tmp_path, monkeypatch):
    real_open = os.open

    def refusing_open(path, flags, *args):
        if flags & getattr(os, 'O_DIRECT', 0):
            raise OSError(errno.EINVAL, 'Invalid argument')
        return real_open(path, flags, *args)

    monkeypatch.setattr(direct_file.os, 'open', refusing_open)
    pieces = _pieces(2)
    path = tmp_path / 'out.bin'
    out = _write_all(path, b'head', pieces)
    assert not out.direct
    assert path.read_bytes() == b'head' + b''.join(pieces)


def test_a_device_that_wants_more_alignment_mid_file_loses_nothing(tmp_path, monkeypatch):
    real_pwrite = os.pwrite
    refused = []

    def pwrite(fd, data, offset):
        if fcntl.fcntl(fd, fcntl.F_GETFL) & getattr(os, 'O_DIRECT', 0) and offset >= 32 * BLOCK:
            refused.append(offset)
            raise OSError(errno.EINVAL, 'Invalid argument')
        return real_pwrite(fd, data, offset)

    monkeypatch.setattr(direct_file.os, 'pwrite', pwrite)
    pieces = _pieces(3)
    path = tmp_path / 'out.bin'
    out = _write_all(path, b'', pieces)
    assert not out.direct
    assert len(refused) == (1 if _takes_o_direct(tmp_path) else 0)
    assert path.read_bytes() == b''.join(pieces)


def _takes_o_direct(folder: Path) -> bool:
    probe = folder / 'probe'
    probe.write_bytes(b'')
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_DIRECT))
    except (OSError, AttributeError):
        return False
    return True


def test_the_buffer_must_be_whole_blocks(tmp_path):
    (tmp_path / 'f').write_bytes(b'')
    with pytest.raises(ValueError, match='multiple of 4096'):
        DirectFile(tmp_path / 'f', buffer_bytes=BLOCK + 1)


def _messages(writer_types):
    image = array_to_image(np.arange(120 * 200 * 3, dtype=np.uint8).reshape(120, 200, 3) % 251, 'rgb8',
                           make_header(5, 'cam'), types=writer_types)
    return [(k * 1000, image) for k in range(30)]  # ~2 MB: chunks close mid-bag


def test_bag_writer_mcap_is_byte_for_byte_the_buffered_writer_s(tmp_path):
    ours = BagWriter(tmp_path / 'a' / 'bag')
    with ours:
        assert isinstance(ours._writer.storage.bio, DirectFile)
        msgtype = 'sensor_msgs/msg/Image'
        for stamp, msg in _messages(ours.typestore):
            ours.write('/img', msg, stamp)
    (tmp_path / 'b').mkdir()
    theirs = RosbagsWriter(tmp_path / 'b' / 'bag', version=9, storage_plugin=StoragePlugin.MCAP)
    theirs.open()
    conn = theirs.add_connection('/img', msgtype, typestore=ours.typestore)
    for stamp, msg in _messages(ours.typestore):
        theirs.write(conn, stamp, ours.typestore.serialize_cdr(msg, msgtype))
    theirs.close()
    a, b = (tmp_path / d / 'bag' / 'bag.mcap' for d in 'ab')
    assert a.stat().st_size > 2_000_000
    assert a.read_bytes() == b.read_bytes()


def test_a_record_is_on_disk_before_close_but_for_its_last_partial_block(tmp_path):
    """What a process that dies mid-bag leaves: every whole block of what it wrote."""
    path = tmp_path / 'out.bin'
    path.write_bytes(b'')
    data = random.Random(5).randbytes(100_000)
    out = DirectFile(path, buffer_bytes=16 * BLOCK)
    out.write(b'op')
    out.write(data)
    on_disk = path.read_bytes()
    whole = (len(data) + 2) // BLOCK * BLOCK
    assert len(on_disk) == whole and on_disk == (b'op' + data)[:whole]
    out.close()
    assert path.read_bytes() == b'op' + data


def test_a_failed_write_raises_where_it_fails_and_the_file_still_closes(tmp_path, monkeypatch):
    def full_disk(fd, data, offset):
        raise OSError(errno.ENOSPC, 'No space left on device')

    monkeypatch.setattr(direct_file.os, 'pwrite', full_disk)
    path = tmp_path / 'out.bin'
    path.write_bytes(b'')
    out = DirectFile(path, buffer_bytes=4 * BLOCK)
    with pytest.raises(OSError, match='No space left'):
        out.write(bytes(3 * BLOCK))
    with pytest.raises(OSError, match='No space left'):  # the rest cannot be written either
        out.close()
    assert out.closed  # and the file and buffer are released all the same
    out.close()
