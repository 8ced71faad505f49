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

This module is the public face of bag I/O and holds the reader; the errors, ``BagMessage`` and
storage detection are in ``base``, the recovery scan in ``scan``, the writer in ``writer``, all
re-exported here (``__all__``).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rosbags.highlevel import AnyReader
from rosbags.highlevel.anyreader import AnyReaderError
from rosbags.serde import SerdeError
from rosbags.typesys import TypesysError

from drisf_ros.bag.base import (
    STORAGES,
    BagError,
    BagMessage,
    BagReadError,
    BagTruncatedError,
    BagWriteError,
    bag_storage,
    default_typestore,
    looks_like_bag,
    msgtype_of,
    remove_bag,
)
from drisf_ros.bag.scan import _McapScan, _Ros1Scan, _store_from_definitions
from drisf_ros.bag.writer import BagWriter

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
