"""This project's interface definitions for rosbags: the replay registers them in its typestore.

The ``.msg`` files of ``interfaces/drisf_msgs/msg`` ship inside this package
(``msg_adapters/msg/drisf_msgs``, package data), so an installed ``msg_adapters`` reads them
without the repository or a ROS share directory. rosbags' Jazzy typestore already holds
``tf2_msgs/msg/TFMessage``; only ``drisf_msgs`` is registered here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ['MSG_DIR', 'DRISF_MSG_TYPES', 'drisf_msg_definitions', 'register_drisf_types']

MSG_DIR = Path(__file__).resolve().parent / 'msg'
# In dependency order (ObjectMotionArray holds ObjectMotion).
DRISF_MSG_TYPES = ('drisf_msgs/msg/ObjectMotion', 'drisf_msgs/msg/ObjectMotionArray')


def drisf_msg_definitions() -> dict[str, str]:
    """Full type name -> the text of its ``.msg`` file, for every type in DRISF_MSG_TYPES."""
    out = {}
    for name in DRISF_MSG_TYPES:
        package, _, leaf = name.split('/')
        out[name] = (MSG_DIR / package / f'{leaf}.msg').read_text()
    return out


def register_drisf_types(typestore: Any) -> None:
    """Register drisf_msgs' types with a rosbags Typestore (e.g. ``get_typestore(Stores.ROS2_JAZZY)``).

    Afterwards ``typestore.types['drisf_msgs/msg/ObjectMotionArray']`` builds messages (pass
    ``typestore`` as ``types`` to :mod:`msg_adapters.objects`) and the typestore serialises
    them; a writer's ``add_connection(..., typestore=typestore)`` stores the definition in the
    bag. Registering twice is harmless (the same definitions).
    """
    from rosbags.typesys import get_types_from_msg

    types: dict[str, Any] = {}
    for name, text in drisf_msg_definitions().items():
        types.update(get_types_from_msg(text, name))
    typestore.register(types)
