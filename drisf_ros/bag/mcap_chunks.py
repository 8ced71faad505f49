"""rosbags' mcap chunks without its copies: the same file, byte for byte, with each message's
bytes copied once on its way to the file instead of five times.

rosbags' ``McapWriter`` (0.11) builds every message record in a fresh ``BytesIO``, copies it
into the chunk's ``BytesIO``, copies the chunk out with ``getvalue`` when it closes (past 1 MiB),
copies that into the chunk record's ``BytesIO`` and writes that. A replayed pair writes ~30 MB
(its images and point cloud), so that is ~150 MB of copying a pair, each large buffer freshly
allocated (on this project's VM, first-touched pages cost kernel time too).

``stream_chunks(storage)`` gives one uncompressed ``McapWriter`` a ``write`` and ``close_chunk``
that do the same records in the same order: a chunk is a list of pieces (small writes gathered
into one ``bytearray``; a message's serialized bytes kept by reference where the bag writer says
it owns them, copied otherwise) and its record is written as header + pieces. The rest of
rosbags' writer (schemas, channels, the summary at ``close``) is left as it is.
"""

from __future__ import annotations

import struct
from collections import defaultdict
from typing import Any

from rosbags.rosbag2.storage_mcap import PendingChunk, write_string, write_uint16, write_uint32, write_uint64

__all__ = ['ChunkPieces', 'stream_chunks']

# rosbags closes a chunk once it holds more than this many bytes (storage_mcap.McapWriter.write).
CHUNK_BYTES = 2**20
_MESSAGE_HEADER = struct.Struct('<BQHIQQ')  # opcode, record length, channel id, sequence, log time, publish time
_CHUNK_HEADER = struct.Struct('<BQQQQIIQ')  # opcode, length, start, end, size, crc, compression '' (length 0), size


class ChunkPieces:
    """A chunk's bytes as pieces: ``write`` copies (rosbags' schema and channel records go here);
    ``keep`` holds a buffer by reference; ``tell`` is the length so far."""

    def __init__(self) -> None:
        self.pieces: list[Any] = []
        self._small = bytearray()
        self._length = 0

    def write(self, data: bytes | bytearray | memoryview) -> int:
        self._small += data
        self._length += len(data)
        return len(data)

    def keep(self, data: bytes | memoryview) -> None:
        if self._small:
            self.pieces.append(self._small)
            self._small = bytearray()
        self.pieces.append(data)
        self._length += len(data)

    def tell(self) -> int:
        return self._length

    def all_pieces(self) -> list[Any]:
        return [*self.pieces, self._small] if self._small else list(self.pieces)

    def getvalue(self) -> bytes:
        return b''.join(self.all_pieces())


def stream_chunks(storage: Any) -> bool:
    """Give rosbags' mcap ``storage`` (an open ``McapWriter``) the piecewise chunks; False, and
    nothing changed, where it compresses (its chunk record then holds the compressed bytes)."""
    if storage.compression:
        return False
    pieces = ChunkPieces()
    if storage.chunk.bio.tell():
        pieces.write(storage.chunk.bio.getbuffer())
    storage.chunk.bio = pieces
    storage.owned = None  # the buffer BagWriter serialized itself and hands over (kept, not copied)

    def write(connection: Any, timestamp: int, data: bytes | memoryview) -> None:
        # McapWriter.write's bookkeeping, then its message record (opcode 0x05) as two pieces.
        storage.message_start_time = min(timestamp, storage.message_start_time)
        storage.message_end_time = max(timestamp, storage.message_end_time)
        storage.channel_stats[connection.id] += 1
        chunk = storage.chunk
        chunk.message_start_time = min(timestamp, chunk.message_start_time)
        chunk.message_end_time = max(timestamp, chunk.message_end_time)
        chunk.msgs[connection.id].append((timestamp, chunk.bio.tell()))
        chunk.bio.write(_MESSAGE_HEADER.pack(0x05, 22 + len(data), connection.id, 0, timestamp, timestamp))
        if data is storage.owned or isinstance(data, bytes):
            chunk.bio.keep(data)
        else:  # another's buffer (a reader's, say) may change once this returns
            chunk.bio.write(data)
        storage.owned = None
        if chunk.bio.tell() > CHUNK_BYTES:
            close_chunk()

    def close_chunk() -> None:
        # McapWriter.close_chunk's records: the chunk (0x06), its message indexes (0x07), and the
        # chunk index kept for the summary.
        chunk = storage.chunk
        size = chunk.bio.tell()
        chunk_start = storage.bio.tell()
        storage.bio.write(_CHUNK_HEADER.pack(0x06, 40 + size, chunk.message_start_time, chunk.message_end_time, size, 0, 0,
                                             size))
        for piece in chunk.bio.all_pieces():
            storage.bio.write(piece)
        chunk_end = storage.bio.tell()

        offsets: list[tuple[int, int]] = []
        for cid, msgs in chunk.msgs.items():
            offsets.append((cid, storage.bio.tell()))
            rec = ChunkPieces()
            write_uint16(rec, cid)
            write_uint32(rec, len(msgs) * 16)
            for ts, offset in msgs:
                write_uint64(rec, ts)
                write_uint64(rec, offset)
            _write_record(storage.bio, 0x07, rec)

        index = _IndexRecord()
        write_uint64(index, chunk.message_start_time)
        write_uint64(index, chunk.message_end_time)
        write_uint64(index, chunk_start)
        write_uint64(index, chunk_end - chunk_start)
        write_uint32(index, len(offsets) * 10)
        for cid, offset in offsets:
            write_uint16(index, cid)
            write_uint64(index, offset)
        write_uint64(index, storage.bio.tell() - chunk_end)
        write_string(index, storage.compression)
        write_uint64(index, size)
        write_uint64(index, size)
        storage.chunks.append(index)
        storage.chunk = PendingChunk(2**63 - 1, 0, ChunkPieces(), defaultdict(list))

    storage.write = write
    storage.close_chunk = close_chunk
    return True


def _write_record(bio: Any, opcode: int, record: ChunkPieces) -> None:
    bio.write(opcode.to_bytes(1, 'little') + record.tell().to_bytes(8, 'little'))
    for piece in record.all_pieces():
        bio.write(piece)


class _IndexRecord(ChunkPieces):
    """A chunk index record as rosbags keeps them for ``close`` (it calls ``write_record`` on
    each, which reads ``tell`` and ``getbuffer``)."""

    def getbuffer(self) -> memoryview:
        return memoryview(self.getvalue())
