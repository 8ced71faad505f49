"""Instance providers that need no model: an external mask topic, or none at all.

The geometric + motion proposals live in ``drisf_ros.cues.proposals``.
"""

from __future__ import annotations

import numpy as np

from drisf_ros.cues.base import CueError, InstanceContext, InstanceMap

_INT32_MAX = np.iinfo(np.int32).max


def validate_instance_ids(ids: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Check an external (H, W) instance-id image and return it as int32 (0 = background)."""
    if not isinstance(ids, np.ndarray):
        msg = f'instance map must be a numpy array, got {type(ids).__name__}'
        raise CueError(msg)
    if ids.dtype == np.bool_ or not np.issubdtype(ids.dtype, np.integer):
        msg = f'instance map must have an integer dtype (e.g. 16UC1 / 32SC1 ids), got {ids.dtype}'
        raise CueError(msg)
    if ids.shape != shape:
        msg = f'instance map is {ids.shape} but the left image is {shape} (H, W)'
        raise CueError(msg)
    if ids.size:
        lo, hi = int(ids.min()), int(ids.max())
        if lo < 0:
            msg = f'instance ids must be >= 0 (0 = background), got a minimum of {lo}'
            raise CueError(msg)
        if hi > _INT32_MAX:
            msg = f'instance ids must fit in int32, got a maximum of {hi}'
            raise CueError(msg)
    return np.ascontiguousarray(ids, dtype=np.int32)


class ExternalInstances:
    """Passes on the instance ids that came with the frame (``InstanceContext.external``)."""

    name = 'external'

    def instances(self, context: InstanceContext) -> InstanceMap:
        if context.external is None:
            msg = (
                "instance provider 'external' needs an instance map with the frame "
                '(the instances topic or StereoFrame.instances), and this frame has none'
            )
            raise CueError(msg)
        return InstanceMap(ids=validate_instance_ids(context.external, context.left0.shape[:2]))


class NoInstances:
    """Everything is background (one rigid motion for the whole image)."""

    name = 'none'

    def instances(self, context: InstanceContext) -> InstanceMap:
        return InstanceMap(ids=np.zeros(context.left0.shape[:2], dtype=np.int32))
