"""Building outgoing messages for either rclpy or rosbags, from one code path.

Every builder in ``msg_adapters`` takes a keyword-only ``types`` argument: a mapping from a
full ROS type name (``'sensor_msgs/msg/Image'``) to its message class.

- rclpy (the node): the default, :data:`RCLPY_TYPES`, imports ``sensor_msgs.msg.Image`` etc.
  lazily, so this package imports without rclpy installed.
- rosbags (the replay): pass ``typestore.types`` of
  ``rosbags.typesys.get_typestore(Stores.ROS2_JAZZY)``, a plain dict of dataclasses; a
  Typestore object itself is accepted too.

:func:`new` hides the two differences that matter: rosbags dataclasses need every field
(missing scalar, string, list and nested fields get ROS defaults here; fixed-size arrays must be
given by the builder), and byte sequences are ``np.ndarray[uint8]`` for rosbags but are passed
to rclpy as ``bytes`` (its setter copies bytes ~150x faster than it walks a numpy array).
Reading needs none of this: readers use fields only.
"""

from __future__ import annotations

import dataclasses
import importlib
import re
from typing import Any

import numpy as np

from msg_adapters.errors import MessageTypeError

__all__ = ['RCLPY_TYPES', 'RclpyTypes', 'MsgTypes', 'new', 'resolve', 'is_rosbags_class']


class RclpyTypes:
    """``types['pkg/msg/Name']`` -> the rclpy class ``pkg.msg.Name`` (imported on first use)."""

    def __init__(self) -> None:
        self._cache: dict[str, type] = {}

    def __getitem__(self, name: str) -> type:
        cls = self._cache.get(name)
        if cls is not None:
            return cls
        parts = name.split('/')
        if len(parts) != 3:
            msg = f"message type name must look like 'pkg/msg/Name'; got {name!r}"
            raise MessageTypeError(msg)
        pkg, sub, leaf = parts
        try:
            cls = getattr(importlib.import_module(f'{pkg}.{sub}'), leaf)
        except (ImportError, AttributeError) as err:
            msg = f'cannot import rclpy message class {pkg}.{sub}.{leaf} for {name!r}: {err}'
            raise MessageTypeError(msg) from err
        self._cache[name] = cls
        return cls


RCLPY_TYPES = RclpyTypes()

# What builders accept: a name -> class mapping, or a rosbags Typestore (has ``.types``).
MsgTypes = Any

_DTYPE_RE = re.compile(r'np\.dtype\[np\.(\w+)\]')


def resolve(types: MsgTypes, name: str) -> type:
    """The class for ``name`` in ``types`` (see module docstring), or MessageTypeError."""
    mapping: Any = getattr(types, 'types', types)
    try:
        return mapping[name]
    except MessageTypeError:
        raise
    except KeyError as err:
        msg = f'message type {name!r} is not in the given type source {type(types).__name__}'
        raise MessageTypeError(msg) from err


def is_rosbags_class(cls: type) -> bool:
    """True for rosbags' dataclass messages, False for rclpy's generated classes."""
    return dataclasses.is_dataclass(cls)


def _default(types: MsgTypes, annotation: str) -> Any:
    """ROS default value for a rosbags field annotation (given as a string)."""
    if annotation == 'int':
        return 0
    if annotation == 'float':
        return 0.0
    if annotation == 'str':
        return ''
    if annotation == 'bool':
        return False
    if annotation.startswith('list['):
        return []
    if annotation.startswith('np.ndarray'):
        found = _DTYPE_RE.search(annotation)
        return np.zeros(0, dtype=found.group(1) if found else np.uint8)
    # A nested message: 'std_msgs__msg__Header' -> 'std_msgs/msg/Header'.
    return new(types, annotation.replace('__', '/'))


def new(types: MsgTypes, name: str, /, **fields: Any) -> Any:
    """Construct message ``name`` from ``types`` with ``fields``.

    For rosbags classes, fields left out get ROS defaults and ``bytes`` become uint8 arrays;
    for rclpy classes, uint8 arrays become ``bytes``.
    """
    cls = resolve(types, name)
    if is_rosbags_class(cls):
        for f in dataclasses.fields(cls):
            if f.name in fields:
                if isinstance(fields[f.name], (bytes, bytearray, memoryview)):
                    fields[f.name] = np.frombuffer(fields[f.name], np.uint8)
                continue
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                fields[f.name] = _default(types, str(f.type))
    else:
        for key, value in fields.items():
            if isinstance(value, np.ndarray) and value.dtype == np.uint8:
                fields[key] = value.tobytes()
    try:
        return cls(**fields)
    except (TypeError, AssertionError, ValueError) as err:
        msg = f'cannot build {name} from fields {sorted(fields)}: {err}'
        raise MessageTypeError(msg) from err
