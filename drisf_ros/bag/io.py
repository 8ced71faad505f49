"""Reading and writing bags with ``rosbags``: rosbag2 (mcap, sqlite3) and ROS 1 ``.bag``.

Reading (:class:`BagReader`, :func:`open_bag`) takes a rosbag2 directory (``metadata.yaml``
plus its storage files), a bare ``.mcap`` or ``.db3`` file, or a ROS 1 ``.bag`` file.
Messages come out as :class:`BagMessage` records (topic, type, log time, raw bytes) in time
order; :meth:`BagReader.deserialize` turns one into a rosbags dataclass message, which every
reader in ``msg_adapters`` takes (they read fields only).

Damaged input: when the index or summary at the end of an mcap or ROS 1 file is missing (the
file was truncated, or its writer was killed before closing; a rosbag2 directory then lacks
``metadata.yaml`` too), the reader falls back to a sequential scan of the records. That scan
yields every message that lies in a complete record, in file order, and then raises
:class:`BagTruncatedError` saying at which byte the readable data ends. Any other failure while
reading raises :class:`BagReadError` naming the bag and the last message read. So a consumer
keeps everything before the damage and can report where it is.

Writing (:class:`BagWriter`): rosbag2 mcap (the default), rosbag2 sqlite3, or ROS 1. The
rosbags mcap writer closes a chunk as soon as it holds more than 1 MiB, so every message lies
whole in one chunk whatever its size (the chunk is always larger than its largest message); the
files read with rosbags and with the ``mcap`` package's reader. An existing output is never
replaced unless ``overwrite=True``, and even then only when it looks like a bag.

Types: messages are built with the Jazzy typestore's classes (``writer.typestore.types``), the
``types`` argument of every builder in ``msg_adapters``; ROS 1 output uses the Noetic store.
"""

from __future__ import annotations

import bz2
import shutil
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

from rosbags.highlevel import AnyReader
from rosbags.highlevel.anyreader import AnyReaderError
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, TypesysError, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.msg import normalize_msgtype

from msg_adapters.errors import AdapterError

__all__ = [
    'STORAGES',
    'BagError',
    'BagReadError',
    'BagTruncatedError',
    'BagWriteError',
    'BagMessage',
    'BagReader',
    'BagWriter',
    'open_bag',
    'bag_storage',
    'looks_like_bag',
    'remove_bag',
    'default_typestore',
    'msgtype_of',
]

# Output storages of BagWriter.
STORAGES = ('mcap', 'sqlite3', 'ros1')

_MCAP_MAGIC = b'\x89MCAP0\r\n'
_ROS1_MAGIC = b'#ROSBAG V2.0\n'


class BagError(AdapterError):
    """Base of the bag I/O errors."""


class BagReadError(BagError):
    """A bag cannot be opened or read. ``messages_read``: how many messages came out before."""

    def __init__(self, message: str, *, path: Path | None = None, messages_read: int = 0) -> None:
        super().__init__(message)
        self.path = path
        self.messages_read = messages_read


class BagTruncatedError(BagReadError):
    """The readable data of a bag ends early. ``offset``: byte where the last complete record ends."""

    def __init__(self, message: str, *, path: Path | None = None, messages_read: int = 0, offset: int = 0,
                 size: int = 0) -> None:
        super().__init__(message, path=path, messages_read=messages_read)
        self.offset = offset
        self.size = size


class BagWriteError(BagError):
    """A bag cannot be created or written."""


@dataclass(frozen=True)
class BagMessage:
    """One stored message: raw serialized ``data`` (CDR for rosbag2, ROS 1 wire format for .bag)."""

    topic: str
    msgtype: str
    timestamp: int  # log (receive) time, ns
    data: bytes | memoryview
    index: int  # position in the reader's output, from 0


def default_typestore(ros1: bool = False) -> Any:
    """The rosbags typestore of ROS 2 Jazzy (or ROS 1 Noetic)."""
    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_JAZZY)


def msgtype_of(msg: Any) -> str:
    """Full type name of a rosbags dataclass message, e.g. ``'sensor_msgs/msg/Image'``."""
    name = getattr(msg, '__msgtype__', None)
    if not isinstance(name, str):
        msg_ = f'{type(msg).__name__} is not a rosbags message class (no __msgtype__); build it with types=writer.typestore'
        raise BagWriteError(msg_)
    return name


# ---------------------------------------------------------------- storage detection


def bag_storage(path: str | Path) -> str:
    """'mcap', 'sqlite3' or 'ros1' for a bag path (rosbag2 directory or single file)."""
    path = Path(path)
    if path.is_dir():
        meta = path / 'metadata.yaml'
        if meta.is_file():
            text = meta.read_text(errors='replace')
            for name in ('mcap', 'sqlite3'):
                if f'storage_identifier: {name}' in text:
                    return name
        if any(path.glob('*.mcap')):
            return 'mcap'
        if any(path.glob('*.db3')):
            return 'sqlite3'
        msg = f'{path} is a directory but holds neither metadata.yaml nor an .mcap or .db3 file: not a rosbag2 bag'
        raise BagReadError(msg, path=path)
    if not path.exists():
        msg = f'{path} does not exist'
        raise BagReadError(msg, path=path)
    with path.open('rb') as f:
        head = f.read(16)
    if head.startswith(_MCAP_MAGIC):
        return 'mcap'
    if head.startswith(_ROS1_MAGIC):
        return 'ros1'
    if head.startswith(b'SQLite format 3'):
        return 'sqlite3'
    msg = f'{path}: unknown bag format (starts with {head[:13]!r}); expected an mcap, sqlite3 (.db3) or ROS 1 (.bag) file'
    raise BagReadError(msg, path=path)


def looks_like_bag(path: str | Path) -> bool:
    """True when ``path`` is a bag file, or a directory holding only bag files (metadata.yaml, .mcap, .db3)."""
    path = Path(path)
    if path.is_file():
        try:
            bag_storage(path)
        except BagReadError:
            return False
        return True
    if path.is_dir():
        entries = list(path.iterdir())
        allowed = {'.mcap', '.db3', '.yaml', '.db3-shm', '.db3-wal', '.zstd'}
        return bool(entries) and all(e.is_file() and (e.suffix in allowed or e.name == 'metadata.yaml') for e in entries)
    return False


def remove_bag(path: str | Path) -> None:
    """Delete an existing bag; refuses anything that does not look like one."""
    path = Path(path)
    if not path.exists():
        return
    if not looks_like_bag(path):
        msg = f'{path} exists and does not look like a bag (only metadata.yaml, .mcap and .db3 files); not deleting it'
        raise BagWriteError(msg)
    if path.is_dir():
        shutil.rmtree(path)
    else:
        path.unlink()


# ---------------------------------------------------------------- reading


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


@dataclass
class _TopicInfo:
    msgtype: str
    count: int | None = None
    definitions: list[tuple[str, str]] = field(default_factory=list)


class BagReader:
    """Read one bag (see module doc). Use as a context manager; ``topics`` maps topic -> type name."""

    def __init__(self, path: str | Path, *, typestore: Any | None = None) -> None:
        self.path = Path(path)
        self.storage = bag_storage(self.path)
        self.ros1 = self.storage == 'ros1'
        self._fallback_store = typestore or default_typestore(self.ros1)
        self.typestore: Any = self._fallback_store
        self.recovered: str | None = None  # why the sequential scan is used, None when the index is fine
        self._any: AnyReader | None = None
        self._scan_file: Path | None = None
        self._topics: dict[str, _TopicInfo] = {}

    # -- opening

    def _storage_file(self) -> Path:
        if self.path.is_file():
            return self.path
        files = sorted(self.path.glob('*.mcap'))
        if len(files) != 1:
            msg = f'{self.path}: cannot scan without metadata.yaml: expected one .mcap file, found {len(files)}'
            raise BagReadError(msg, path=self.path)
        return files[0]

    def open(self) -> BagReader:
        """Open (idempotent, so ``with open_bag(path) as bag`` works)."""
        if self._any is not None or self._scan_file is not None:
            return self
        opened_any = False
        needs_scan = self.path.is_dir() and not (self.path / 'metadata.yaml').is_file()
        if not needs_scan:
            try:
                reader = AnyReader([self.path], default_typestore=self._fallback_store)
                reader.open()
                opened_any = True
            except Exception as err:  # noqa: BLE001 - rosbags, sqlite (apsw) and OS errors alike
                if self.storage in ('mcap', 'ros1'):
                    # The summary/index at the end is what failed most often (a cut file): scan instead.
                    self.recovered = f'index unreadable ({type(err).__name__}: {err}); scanning the records in file order'
                else:
                    msg = f'cannot open bag {self.path}: {err}'
                    raise BagReadError(msg, path=self.path) from err
        else:
            self.recovered = 'no metadata.yaml (the writer did not finish); scanning the records in file order'
        if opened_any:
            self._any = reader
            self.typestore = reader.typestore
            for name, info in reader.topics.items():
                self._topics[name] = _TopicInfo(info.msgtype or '', info.msgcount)
            return self
        self._scan_file = self._storage_file() if self.storage == 'mcap' else self.path
        self._index_scan()
        return self

    def _scanner(self) -> _McapScan | _Ros1Scan:
        assert self._scan_file is not None
        return _Ros1Scan(self._scan_file) if self.ros1 else _McapScan(self._scan_file)

    def _index_scan(self) -> None:
        """First pass of the scan: topics, types, definitions and counts."""
        defs: list[tuple[str, str, str]] = []
        schemas: dict[int, tuple[str, str, str]] = {}
        channels: dict[int, str] = {}
        for kind, rec, _ in self._scanner().records():
            if kind == 'schema':
                schemas[rec.id] = (rec.name, rec.encoding, rec.data.decode(errors='replace'))
            elif kind == 'channel':
                msgtype, enc, text = schemas.get(rec.schema_id, ('', '', ''))
                channels[rec.id] = rec.topic
                self._topics.setdefault(rec.topic, _TopicInfo(msgtype, 0))
                defs.append((msgtype, enc, text))
            elif kind == 'connection':
                conn, topic, msgtype, text = rec
                channels[conn] = topic
                self._topics.setdefault(topic, _TopicInfo(msgtype, 0))
                defs.append((msgtype, 'msg', text))
            elif kind == 'message':
                cid = rec.channel_id if not self.ros1 else rec[0]
                topic = channels.get(cid)
                if topic is not None:
                    self._topics[topic].count = (self._topics[topic].count or 0) + 1
        try:
            self.typestore = _store_from_definitions(defs, self._fallback_store)
        except TypesysError as err:
            msg = f'{self.path}: the message definitions stored in the bag do not parse: {err}'
            raise BagReadError(msg, path=self.path) from err

    def close(self) -> None:
        if self._any is not None:
            self._any.close()
            self._any = None
        self._scan_file = None
        self._topics = {}

    def __enter__(self) -> BagReader:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- contents

    @property
    def topics(self) -> dict[str, str]:
        """topic -> full message type name."""
        return {name: info.msgtype for name, info in sorted(self._topics.items())}

    @property
    def counts(self) -> dict[str, int | None]:
        """topic -> number of stored messages (as far as the index or scan tells)."""
        return {name: info.count for name, info in sorted(self._topics.items())}

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """Messages of ``topics`` (all when None) in log-time order (file order when scanning).

        Raises BagTruncatedError after the last complete message of a damaged file, and
        BagReadError for any other read failure.
        """
        wanted = None if topics is None else set(topics)
        if self._any is None and self._scan_file is None:
            msg = f'bag {self.path} is not open'
            raise BagReadError(msg, path=self.path)
        if self._any is not None:
            yield from self._messages_indexed(wanted)
        else:
            yield from self._messages_scanned(wanted)

    def _messages_indexed(self, wanted: set[str] | None) -> Iterator[BagMessage]:
        assert self._any is not None
        conns = [c for c in self._any.connections if wanted is None or c.topic in wanted]
        if not conns:
            return
        n = 0
        last = ''
        it = self._any.messages(connections=conns)
        while True:
            try:
                conn, stamp, data = next(it)
            except StopIteration:
                return
            except Exception as err:  # noqa: BLE001 - storage errors of sqlite, mcap and ROS 1 alike
                msg = f'{self.path}: reading failed after {n} messages{last}: {type(err).__name__}: {err}'
                raise BagReadError(msg, path=self.path, messages_read=n) from err
            yield BagMessage(conn.topic, conn.msgtype, int(stamp), data, n)
            n += 1
            last = f' (last: {conn.topic} at log time {stamp} ns)'

    def _messages_scanned(self, wanted: set[str] | None) -> Iterator[BagMessage]:
        channels: dict[int, tuple[str, str]] = {}
        schemas: dict[int, str] = {}
        n = 0
        scanner = self._scanner()
        for kind, rec, offset in scanner.records():
            if kind == 'schema':
                schemas[rec.id] = rec.name
            elif kind == 'channel':
                channels[rec.id] = (rec.topic, schemas.get(rec.schema_id, ''))
            elif kind == 'connection':
                channels[rec[0]] = (rec[1], rec[2])
            elif kind == 'message':
                cid, stamp, data = (rec.channel_id, rec.log_time, rec.data) if not self.ros1 else rec
                if cid not in channels:
                    continue
                topic, msgtype = channels[cid]
                if wanted is None or topic in wanted:
                    yield BagMessage(topic, msgtype, int(stamp), data, n)
                    n += 1
            elif kind == 'end':
                if rec is None:
                    return  # the mcap footer, or the end of an unindexed ROS 1 bag: complete
                why = str(rec) or 'unexpected end of file'
                msg = (f'{scanner.path}: the bag is truncated or damaged: its readable data ends at byte {offset} '
                       f'of {scanner.size} ({type(rec).__name__}: {why}); {n} messages were read before that')
                raise BagTruncatedError(msg, path=scanner.path, messages_read=n, offset=offset, size=scanner.size)

    def deserialize(self, message: BagMessage) -> Any:
        """Raw message -> rosbags dataclass (BagReadError when the bytes do not decode)."""
        try:
            if self._any is not None:
                return self._any.deserialize(message.data, message.msgtype)
            if self.ros1:
                return self.typestore.deserialize_ros1(message.data, message.msgtype)
            return self.typestore.deserialize_cdr(message.data, message.msgtype)
        except (AnyReaderError, SerdeError, TypesysError, KeyError, ValueError) as err:
            msg = (f'{self.path}: message {message.index} on {message.topic} ({message.msgtype}, log time '
                   f'{message.timestamp} ns) does not decode: {err}')
            raise BagReadError(msg, path=self.path, messages_read=message.index) from err


def open_bag(path: str | Path, *, typestore: Any | None = None) -> BagReader:
    """Open a bag for reading (a context manager; see BagReader)."""
    return BagReader(path, typestore=typestore).open()


# ---------------------------------------------------------------- writing


class BagWriter:
    """Write messages to a new bag: rosbag2 ``mcap`` (default) or ``sqlite3``, or ``ros1``.

    ``write(topic, msg, timestamp_ns)`` serializes a rosbags dataclass message (build it with
    ``types=writer.typestore``); the first message of a topic registers the topic.
    ``overwrite=True`` deletes an existing bag at ``path`` first (never anything else).
    """

    def __init__(self, path: str | Path, *, storage: str = 'mcap', typestore: Any | None = None,
                 overwrite: bool = False, version: int = 9) -> None:
        if storage not in STORAGES:
            msg = f'unknown bag storage {storage!r}; expected one of {", ".join(STORAGES)}'
            raise BagWriteError(msg)
        self.path = Path(path)
        self.storage = storage
        self.ros1 = storage == 'ros1'
        self.typestore = typestore or default_typestore(self.ros1)
        self.version = version
        self.overwrite = overwrite
        self.counts: dict[str, int] = {}
        self.largest_message = 0
        self._connections: dict[str, Any] = {}
        self._writer: Any = None

    def open(self) -> BagWriter:
        if self.path.exists() or self.path.is_symlink():
            if not self.overwrite:
                msg = f'{self.path} exists already; not overwriting it (pass --force / overwrite=True to replace it)'
                raise BagWriteError(msg)
            remove_bag(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            if self.ros1:
                self._writer = Writer1(self.path)
            else:
                plugin = StoragePlugin.MCAP if self.storage == 'mcap' else StoragePlugin.SQLITE3
                self._writer = Writer2(self.path, version=self.version, storage_plugin=plugin)
            self._writer.open()
        except Exception as err:  # noqa: BLE001 - rosbags WriterError, OSError
            msg = f'cannot create bag {self.path}: {err}'
            raise BagWriteError(msg) from err
        return self

    def _connection(self, topic: str, msgtype: str) -> Any:
        conn = self._connections.get(topic)
        if conn is None:
            conn = self._writer.add_connection(topic, msgtype, typestore=self.typestore)
            self._connections[topic] = conn
            self.counts[topic] = 0
        elif conn.msgtype != msgtype:
            msg = f'topic {topic} was registered as {conn.msgtype}; cannot write a {msgtype} to it'
            raise BagWriteError(msg)
        return conn

    def serialize(self, msg: Any, msgtype: str | None = None) -> memoryview:
        msgtype = msgtype or msgtype_of(msg)
        try:
            if self.ros1:
                return self.typestore.serialize_ros1(msg, msgtype)
            return self.typestore.serialize_cdr(msg, msgtype)
        except Exception as err:  # noqa: BLE001 - rosbags raises assorted errors on bad field values
            msg_ = f'cannot serialize a {msgtype}: {type(err).__name__}: {err}'
            raise BagWriteError(msg_) from err

    def write(self, topic: str, msg: Any, timestamp: int, *, msgtype: str | None = None) -> int:
        """Serialize and store ``msg`` at log time ``timestamp`` (ns); returns its size in bytes."""
        msgtype = msgtype or msgtype_of(msg)
        return self.write_raw(topic, msgtype, timestamp, self.serialize(msg, msgtype))

    def write_raw(self, topic: str, msgtype: str, timestamp: int, data: bytes | memoryview) -> int:
        """Store already serialized bytes."""
        if self._writer is None:
            msg = f'bag {self.path} is not open for writing'
            raise BagWriteError(msg)
        conn = self._connection(topic, msgtype)
        self._writer.write(conn, int(timestamp), data)
        self.counts[topic] += 1
        self.largest_message = max(self.largest_message, len(data))
        return len(data)

    def close(self) -> None:
        if self._writer is not None:
            writer, self._writer = self._writer, None
            writer.close()

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        # Close (write index and metadata) on errors too: whatever was written stays readable.
        self.close()
