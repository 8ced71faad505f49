"""What a replay is asked to do: its options (``ReplayOptions``), its output namespace, and the
error that stops it before it starts (``ReplayError``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from drisf_ros.bag.window import ReplayWindow

__all__ = ['OUTPUT_PREFIX', 'ReplayError', 'ReplayOptions']

OUTPUT_PREFIX = '/drisf'


class ReplayError(Exception):
    """The replay cannot start: bad arguments, topics not found, output exists, input unreadable."""


@dataclass
class ReplayOptions:
    """How the replay reads and writes (the pipeline and stream have their own configs)."""

    topic_map: dict[str, str] = field(default_factory=dict)
    sync: str = 'exact'  # or 'approximate'
    slop: float = 0.01  # s, approximate sync
    queue_size: int = 100  # sets per input the synchroniser holds
    with_points: bool = True
    with_colour: bool = True
    force: bool = False
    progress: bool | None = None  # None: when stderr is a terminal
    max_sets: int | None = None  # stop after this many sets (None: all)
    prefix: str = OUTPUT_PREFIX  # output topic namespace (the node's is its name, /drisf_node)
    instances_timeout: float = 0.2  # s of log time a set waits for its instances mask (the node's parameter)
    # Read two sets ahead and compute their pairs' cues in a second process while the current pair
    # solves (SceneFlowPipeline.step's next_frame); the outputs are the same as without.
    overlap: bool = True
    # Only a part of the input (drisf-fleet's chunks; drisf_ros.bag.window); None: all of it.
    window: ReplayWindow | None = None
