"""Writing bags (:class:`BagWriter`): rosbag2 mcap (default) or sqlite3, or ROS 1 (see
``drisf_ros.bag.io`` for the chunking and overwrite rules). An mcap file is written around the
page cache (``direct_file.DirectFile``), its chunks without rosbags' intermediate copies
(``mcap_chunks``)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2

from drisf_ros.bag.base import STORAGES, BagWriteError, default_typestore, msgtype_of, remove_bag
from drisf_ros.bag.direct_file import DirectFile
from drisf_ros.bag.mcap_chunks import stream_chunks

__all__ = ['BagWriter', 'offered_qos']

_INFINITE = QosTime(9223372036, 854775807)  # RMW_DURATION_INFINITE, as rosbag2 (Jazzy) records it


def offered_qos(depth: int, *, transient_local: bool = False) -> Qos:
    """A reliable keep-last QoS profile of a recorded publisher (volatile, or transient-local:
    ``ros2 bag play`` then offers it latched, as ``/tf_static`` is)."""
    return Qos(QosHistory.KEEP_LAST, int(depth), QosReliability.RELIABLE,
               QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
               _INFINITE, _INFINITE, QosLiveliness.AUTOMATIC, _INFINITE, False)


def _write_around_the_page_cache(storage: Any) -> None:
    """Give rosbags' mcap storage a DirectFile in place of its buffered file, after the header it
    has written (the mcap writer only appends, with ``write`` and ``tell``)."""
    buffered = storage.bio
    buffered.flush()
    written = buffered.tell()
    buffered.close()
    with open(storage.path, 'rb') as file:
        header = file.read(written)
    storage.bio = DirectFile(storage.path, header)


class BagWriter:
    """Write messages to a new bag: rosbag2 ``mcap`` (default) or ``sqlite3``, or ``ros1``.

    ``write(topic, msg, timestamp_ns)`` serializes a rosbags dataclass message (build it with
    ``types=writer.typestore``); the first message of a topic registers the topic.
    ``overwrite=True`` deletes an existing bag at ``path`` first (never anything else).
    ``qos``: topic -> the offered QoS profiles stored in a rosbag2 topic's metadata (others: none).
    """

    def __init__(self, path: str | Path, *, storage: str = 'mcap', typestore: Any | None = None,
                 overwrite: bool = False, version: int = 9, qos: Mapping[str, Sequence[Qos]] | None = None) -> None:
        if storage not in STORAGES:
            msg = f'unknown bag storage {storage!r}; expected one of {", ".join(STORAGES)}'
            raise BagWriteError(msg)
        self.path = Path(path)
        self.storage = storage
        self.ros1 = storage == 'ros1'
        self.typestore = typestore or default_typestore(self.ros1)
        self.version = version
        self.overwrite = overwrite
        self.qos = dict(qos or {})
        self.counts: dict[str, int] = {}
        self.largest_message = 0
        self._connections: dict[str, Any] = {}
        self._writer: Any = None
        self._streaming = False  # mcap_chunks installed (mcap without compression)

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
            if self.storage == 'mcap':
                _write_around_the_page_cache(self._writer.storage)
                self._streaming = stream_chunks(self._writer.storage)
        except Exception as err:  # noqa: BLE001 - rosbags WriterError, OSError
            msg = f'cannot create bag {self.path}: {err}'
            raise BagWriteError(msg) from err
        return self

    def _connection(self, topic: str, msgtype: str) -> Any:
        conn = self._connections.get(topic)
        if conn is None:
            if self.ros1:
                conn = self._writer.add_connection(topic, msgtype, typestore=self.typestore)
            else:
                conn = self._writer.add_connection(topic, msgtype, typestore=self.typestore,
                                                   offered_qos_profiles=self.qos.get(topic, ()))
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
        return self._store(topic, msgtype, timestamp, self.serialize(msg, msgtype), owned=True)

    def write_raw(self, topic: str, msgtype: str, timestamp: int, data: bytes | memoryview) -> int:
        """Store already serialized bytes (copied: the caller may reuse its buffer)."""
        return self._store(topic, msgtype, timestamp, data, owned=False)

    def _store(self, topic: str, msgtype: str, timestamp: int, data: bytes | memoryview, *, owned: bool) -> int:
        """``owned``: ``data`` is this writer's own serialization, which the mcap chunk may keep
        by reference until it is written."""
        if self._writer is None:
            msg = f'bag {self.path} is not open for writing'
            raise BagWriteError(msg)
        conn = self._connection(topic, msgtype)
        if owned and self._streaming:
            self._writer.storage.owned = data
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
