"""What the bag reader and writer share: the errors, ``BagMessage``, the typestores, and telling
a bag's storage from its files (see ``drisf_ros.bag.io`` for the whole picture)."""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rosbags.typesys import Stores, get_typestore

from msg_adapters.errors import AdapterError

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
