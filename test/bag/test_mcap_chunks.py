"""BagWriter's mcap chunks (bag/mcap_chunks.py) against rosbags' own writer: the same file byte
for byte over every way a chunk fills and closes, buffers the caller reuses copied, and rosbags'
own path kept where it compresses."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer as RosbagsWriter

from drisf_ros.bag.io import BagReader
from drisf_ros.bag.mcap_chunks import CHUNK_BYTES, ChunkPieces, stream_chunks
from drisf_ros.bag.writer import BagWriter
from msg_adapters.image import array_to_image
from msg_adapters.stamps import make_header

IMAGE = 'sensor_msgs/msg/Image'
STRING = 'std_msgs/msg/String'


def _mix(typestore, seed: int):
    """(topic, msgtype, stamp, message): small strings between images of sizes that land below,
    on and past the 1 MiB chunk limit, on two topics."""
    rng = np.random.default_rng(seed)
    out = []
    stamp = 1_000_000_000
    # Rows of 3 * 640 bytes: ~0.2, ~0.98, ~1.01 and ~2.9 MiB images.
    for k, rows in enumerate([100, 511, 524, 1500, 3, 0, 800]):
        stamp += 50_000_000
        pixels = rng.integers(0, 256, (max(rows, 1), 640, 3), dtype=np.uint8)
        image = array_to_image(pixels, 'rgb8', make_header(stamp * 1e-9, 'cam'), types=typestore.types)
        out.append(('/left' if k % 2 else '/right', IMAGE, stamp, image))
        for j in range(int(rng.integers(0, 4))):
            out.append(('/note', STRING, stamp + j, typestore.types[STRING](data='x' * int(rng.integers(0, 3000)))))
    return out


def _theirs(path, typestore, items):
    writer = RosbagsWriter(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    conns = {}
    for topic, msgtype, stamp, msg in items:
        if topic not in conns:
            conns[topic] = writer.add_connection(topic, msgtype, typestore=typestore)
        writer.write(conns[topic], stamp, typestore.serialize_cdr(msg, msgtype))
    writer.close()


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_chunks_are_byte_for_byte_rosbags_own(tmp_path, seed):
    ours = BagWriter(tmp_path / 'a' / 'bag')
    with ours:
        assert isinstance(ours._writer.storage.chunk.bio, ChunkPieces)
        items = _mix(ours.typestore, seed)
        for topic, _, stamp, msg in items:
            ours.write(topic, msg, stamp)
    (tmp_path / 'b').mkdir()
    _theirs(tmp_path / 'b' / 'bag', ours.typestore, items)
    a, b = (tmp_path / d / 'bag' / 'bag.mcap' for d in 'ab')
    assert a.stat().st_size > 3 * CHUNK_BYTES  # several chunks, closed by size and at the end
    assert a.read_bytes() == b.read_bytes()


def test_raw_bytes_from_a_reused_buffer_are_copied(tmp_path):
    """write_raw's data may be the caller's buffer, reused for the next message: the chunk must
    hold what it was at the call."""
    ours = BagWriter(tmp_path / 'a' / 'bag')
    typestore = ours.typestore
    messages = [typestore.types[STRING](data=text) for text in ('first', 'second!', 'third..')]
    serialized = [bytes(typestore.serialize_cdr(m, STRING)) for m in messages]
    buffer = bytearray(max(len(s) for s in serialized))
    with ours:
        for k, data in enumerate(serialized):
            buffer[: len(data)] = data
            ours.write_raw('/note', STRING, 10 + k, memoryview(buffer)[: len(data)])
        buffer[:] = b'\0' * len(buffer)  # before the chunk is written, at close
    with BagReader(tmp_path / 'a' / 'bag') as reader:
        got = [typestore.deserialize_cdr(m.data, STRING).data for m in reader.messages()]
    assert got == ['first', 'second!', 'third..']


def test_a_compressing_writer_keeps_rosbags_path(tmp_path):
    writer = RosbagsWriter(tmp_path / 'bag', version=9, storage_plugin=StoragePlugin.MCAP)
    writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
    writer.open()
    write, close_chunk = writer.storage.write, writer.storage.close_chunk
    assert stream_chunks(writer.storage) is False
    assert (writer.storage.write, writer.storage.close_chunk) == (write, close_chunk)
    writer.close()
