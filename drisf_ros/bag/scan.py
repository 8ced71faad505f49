"""Recovery scanning of damaged bags: a sequential walk over the records of an mcap or ROS 1 file
whose index or summary is missing, yielding every complete record (``drisf_ros.bag.io``'s reader
falls back to it)."""

from __future__ import annotations

import bz2
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, BinaryIO

from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.msg import normalize_msgtype

from drisf_ros.bag.base import _MCAP_MAGIC, _ROS1_MAGIC, BagReadError


def _types_from_definition(msgtype: str, encoding: str, text: str) -> dict:
    """rosbags type dictionary from an embedded definition (ros2msg, ros2idl, or ROS 1 msg)."""
    if not text:
        return {}
    if encoding == 'ros2idl':
        sep = '=' * 80 + '\n'
        types: dict = {}
        if text.startswith(f'{sep}IDL: '):
            for part in text.split(sep)[1:]:
                _, idl = part.split('\n', 1)
                types.update(get_types_from_idl(idl))
            return types
        return get_types_from_idl(text)
    return get_types_from_msg(text, msgtype)


def _store_from_definitions(defs: Iterable[tuple[str, str, str]], fallback: Any) -> Any:
    """Typestore from (msgtype, encoding, definition) triples; the fallback store when none is given."""
    types: dict = {}
    for msgtype, encoding, text in defs:
        types.update(_types_from_definition(msgtype, encoding, text))
    if not types:
        return fallback
    store = get_typestore(Stores.EMPTY)
    store.register(types)
    return store


class _McapScan:
    """Sequential reading of an mcap file without its summary (a truncated or unfinished file)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.size = path.stat().st_size

    def records(self) -> Iterator[tuple[str, Any, int]]:
        """('schema' | 'channel' | 'message', record, byte offset after its enclosing record).

        Stops at the footer or at the first incomplete record; then yields ('end', exc or None, offset).
        """
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader

        with self.path.open('rb') as f:
            reader = StreamReader(f, emit_chunks=False, validate_crcs=True, record_size_limit=self.size)
            good = len(_MCAP_MAGIC)
            it = iter(reader.records)
            while True:
                try:
                    rec = next(it)
                except StopIteration:
                    yield 'end', None, f.tell()
                    return
                except Exception as err:  # noqa: BLE001 - any decoding failure ends the readable part
                    yield 'end', err, good
                    return
                good = f.tell()
                if isinstance(rec, Schema):
                    yield 'schema', rec, good
                elif isinstance(rec, Channel):
                    yield 'channel', rec, good
                elif isinstance(rec, Message):
                    yield 'message', rec, good


class _Ros1Scan:
    """Sequential reading of a ROS 1 bag without its index (truncated, or its writer never closed it)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.size = path.stat().st_size

    @staticmethod
    def _header(raw: bytes) -> dict[str, bytes]:
        out: dict[str, bytes] = {}
        pos = 0
        while pos + 4 <= len(raw):
            (n,) = struct.unpack_from('<I', raw, pos)
            name, _, value = raw[pos + 4 : pos + 4 + n].partition(b'=')
            out[name.decode()] = value
            pos += 4 + n
        return out

    @staticmethod
    def _read_record(f: BinaryIO) -> tuple[dict[str, bytes], bytes] | None:
        head = f.read(4)
        if not head:
            return None
        if len(head) < 4:
            raise EOFError('record header length cut off')
        (hlen,) = struct.unpack('<I', head)
        hraw = f.read(hlen)
        dlen_raw = f.read(4)
        if len(hraw) < hlen or len(dlen_raw) < 4:
            raise EOFError('record header cut off')
        (dlen,) = struct.unpack('<I', dlen_raw)
        data = f.read(dlen)
        if len(data) < dlen:
            raise EOFError(f'record data cut off ({len(data)} of {dlen} bytes)')
        return _Ros1Scan._header(hraw), data

    def records(self) -> Iterator[tuple[str, Any, int]]:
        """('connection', (conn_id, topic, msgtype, msgdef), offset) / ('message', (conn_id, t_ns, data), offset) / ('end', exc, offset)."""
        import io

        with self.path.open('rb') as f:
            if f.read(len(_ROS1_MAGIC)) != _ROS1_MAGIC:
                yield 'end', BagReadError('not a ROS 1 bag (magic)'), 0
                return
            good = f.tell()
            index_pos = 0
            while True:
                try:
                    rec = self._read_record(f)
                    if rec is None:
                        if index_pos > good:
                            # The header promises an index beyond the end: the cut fell on a record boundary.
                            raise EOFError(f'the file ends before the index the bag header points to (byte {index_pos})')
                        yield 'end', None, good
                        return
                    header, data = rec
                    op = header.get('op', b'\x00')[0]
                    inner: list[tuple[dict[str, bytes], bytes]] = []
                    if op == 0x03:  # bag header
                        index_pos = struct.unpack('<Q', header['index_pos'])[0] if 'index_pos' in header else 0
                    elif op == 0x05:  # chunk: connection and message records inside
                        comp = header.get('compression', b'none').decode()
                        if comp == 'bz2':
                            data = bz2.decompress(data)
                        elif comp == 'lz4':
                            import lz4.frame

                            data = lz4.frame.decompress(data)
                        elif comp != 'none':
                            raise BagReadError(f'unsupported ROS 1 chunk compression {comp!r}')
                        sub = io.BytesIO(data)
                        while (r := self._read_record(sub)) is not None:
                            inner.append(r)
                    elif op in (0x02, 0x07):
                        inner.append((header, data))
                except Exception as err:  # noqa: BLE001 - any decoding failure ends the readable part
                    yield 'end', err, good
                    return
                good = f.tell()
                for h, d in inner:
                    iop = h.get('op', b'\x00')[0]
                    if iop == 0x07:
                        ch = self._header(d)
                        conn = struct.unpack('<I', h['conn'])[0]
                        yield 'connection', (conn, h['topic'].decode(), normalize_msgtype(ch['type'].decode()),
                                             ch.get('message_definition', b'').decode()), good
                    elif iop == 0x02:
                        sec, nsec = struct.unpack('<II', h['time'])
                        yield 'message', (struct.unpack('<I', h['conn'])[0], sec * 1_000_000_000 + nsec, d), good
