"""The three cue interfaces (paper §3.1). Each provider returns arrays plus a validity mask.

Every provider has a ``name`` (the string the configuration selects it by) and raises
``CueUnavailableError`` at construction when a dependency or its weights are missing.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from typing import Generic, Protocol, TypeVar, runtime_checkable

import numpy as np

from drisf_ros.core.geometry import StereoCamera


class CueError(Exception):
    """A cue provider failed on its input."""


class CueUnavailableError(CueError):
    """A provider cannot be built: its dependency or weights are absent. The message says how to get them."""


class StereoProvider(Protocol):
    name: str

    def disparity(self, left: np.ndarray, right: np.ndarray, camera: StereoCamera) -> tuple[np.ndarray, np.ndarray]:
        """Rectified pair -> (disparity (H, W) float32 px, corrected by ``camera.doffs``; valid (H, W) bool)."""
        ...


class FlowProvider(Protocol):
    name: str

    def flow(self, left0: np.ndarray, left1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Left t0, left t1 -> (flow (H, W, 2) float32 (du, dv) px; valid (H, W) bool)."""
        ...


@runtime_checkable
class SeededFlowProvider(FlowProvider, Protocol):
    """A flow provider whose search can start from a predicted flow (core.motion_prior)."""

    def seeded_flow(self, left0: np.ndarray, left1: np.ndarray, forward: np.ndarray,
                    backward: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """As ``flow``, the search starting from ``forward`` (t0 -> t1) and ``backward`` (t1 -> t0),
        (H, W, 2) float32 px each."""
        ...


class MatchProvider(Protocol):
    name: str

    def matches(self, left0: np.ndarray, left1: np.ndarray) -> np.ndarray:
        """Left t0, left t1 -> (N, 4) float32 rows [u0, v0, u1, v1] of sparse correspondences."""
        ...


@dataclass
class InstanceMap:
    """(H, W) int32 ids on the left t0 image, 0 = background; optional class and score per id."""

    ids: np.ndarray
    classes: dict[int, str] = field(default_factory=dict)
    scores: dict[int, float] = field(default_factory=dict)


@dataclass
class InstanceContext:
    """What an instance provider may look at: the t0 left image and the other cues at t0."""

    left0: np.ndarray
    left1: np.ndarray
    camera: StereoCamera
    disparity0: np.ndarray
    valid0: np.ndarray
    disparity1: np.ndarray
    valid1: np.ndarray
    flow: np.ndarray
    flow_valid: np.ndarray
    external: np.ndarray | None = None
    # (4, 4) the static world's point motion (X1 = T X0) measured another way, if any: the sparse
    # ego motion of a pair that skipped sets (core.sparse_ego).
    static_motion: np.ndarray | None = None


class InstanceProvider(Protocol):
    name: str

    def instances(self, context: InstanceContext) -> InstanceMap:
        ...


V = TypeVar('V')


class RecentCache(dict, Generic[V]):
    """The values of the last ``size`` keys asked for, oldest first (a dict, so it compares and
    clears as one): in a stream each set is t1 of one pair and t0 of the next, so what was computed
    for it is asked for again soon."""

    def __init__(self, size: int) -> None:
        super().__init__()
        self.size = int(size)

    def recall(self, key: Hashable, compute: Callable[[], V], *, trim: bool = True) -> V:
        """The value kept for ``key``, else ``compute()`` kept; then, with ``trim``, the oldest
        keys beyond ``size`` dropped (a caller that needs several keys at once trims after the last)."""
        value = self.pop(key, None)
        if value is None:
            value = compute()
        self[key] = value
        if trim:
            self.trim()
        return value

    def trim(self) -> None:
        """Drop the oldest keys beyond ``size``."""
        while len(self) > self.size:
            del self[next(iter(self))]
