"""What a replay writes into its output bag: the typestore and QoS of the bag, one error record
per problem on ``<prefix>/errors``, every set's output messages, and ``/diagnostics`` at ~1 Hz of
bag time, all without the wall-clock ``time_ms.*`` values (they would break determinism)."""

from __future__ import annotations

import dataclasses
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from drisf_ros.bag.base import default_typestore
from drisf_ros.bag.io import BagError, BagWriter
from drisf_ros.bag.replay_options import ReplayError
from drisf_ros.bag.summary import ReplaySummary, SetRecord
from drisf_ros.bag.writer import offered_qos
from drisf_ros.ros.config import Topics
from drisf_ros.ros.outputs import ERROR, diagnostic_array, diagnostic_status
from msg_adapters.interfaces import register_drisf_types
from msg_adapters.stamps import make_header

__all__ = ['ERROR_STATUS_NAME', 'ReplayOutput', 'diagnostics_due', 'diagnostics_message', 'open_output_bag', 'output_typestore', 'strip_timings']

ERROR_STATUS_NAME = 'drisf_ros replay'
DIAGNOSTICS_PERIOD_NS = 1_000_000_000  # /diagnostics at ~1 Hz of bag time, the node's rate


def diagnostics_due(last: int | None, stamp: int) -> bool:
    """Whether a /diagnostics message is due at bag time ``stamp`` (the first set, then ~1 Hz;
    ``last``: the stamp of the last one, None before any)."""
    return last is None or stamp - last >= DIAGNOSTICS_PERIOD_NS


def diagnostics_message(stamp: int, statuses: list[Any], types: Any) -> Any:
    """The /diagnostics DiagnosticArray at bag time ``stamp``."""
    return diagnostic_array(make_header(stamp, '', types=types), statuses, types=types)


def output_typestore() -> Any:
    """The output bag's typestore: ROS 2 Jazzy's (tf2_msgs included) with drisf_msgs registered."""
    store = default_typestore()
    register_drisf_types(store)
    return store


def open_output_bag(output_path: Path, *, overwrite: bool) -> BagWriter:
    """The output mcap bag, open; /tf_static offers transient-local QoS so ``ros2 bag play`` latches it."""
    writer = BagWriter(output_path, storage='mcap', overwrite=overwrite, typestore=output_typestore(),
                       qos={'/tf_static': [offered_qos(1, transient_local=True)], '/tf': [offered_qos(100)]})
    try:
        writer.open()
    except BagError as err:
        raise ReplayError(str(err)) from err
    return writer


def strip_timings(msg: Any) -> Any:
    """A DiagnosticArray without its wall-clock ``time_ms.*`` values (they would break determinism)."""
    statuses = [dataclasses.replace(s, values=[kv for kv in s.values if not str(kv.key).startswith('time_ms.')])
                for s in msg.status]
    return dataclasses.replace(msg, status=statuses)


class ReplayOutput:
    """The output side of one replay: writes into ``writer`` and records problems in ``summary``.

    Writes go out in the order they are asked for. With ``deferred`` (the replay's output stage:
    a pair's messages are built beside the next pair's solve) they wait in a queue: each processed
    set's write lets out everything queued before it, ``flush`` the rest; records go into the
    summary at once either way."""

    def __init__(self, writer: BagWriter, topics: Topics, summary: ReplaySummary) -> None:
        self.writer = writer
        self.topics = topics
        self.summary = summary
        self.types = writer.typestore.types
        self.error_topic = topics.prefix.rstrip('/') + '/errors'  # ERROR_TOPIC with the default prefix
        self._last_diagnostics: int | None = None  # bag stamp of the last /diagnostics message
        self.deferred = False
        self._queue: deque[Callable[[], None]] = deque()

    def _enqueue(self, write: Callable[[], None], *, processed: bool = False) -> None:
        self._queue.append(write)
        if not self.deferred:
            self.flush()
        elif processed:
            while len(self._queue) > 1:
                self._queue.popleft()()

    def flush(self) -> None:
        """Every queued write, in order (waits for messages still being built)."""
        while self._queue:
            self._queue.popleft()()

    def error(self, kind: str, stamp: int | None, detail: str, log_time: int | None = None,
              level: int = ERROR) -> SetRecord:
        """One error record: in the summary, and a DiagnosticStatus on the error topic (at ``log_time``,
        else at the set's stamp)."""
        rec = SetRecord(stamp, kind, detail, log_time_ns=log_time)
        self.summary.records.append(rec)
        values = {'kind': kind, 'stamp_ns': '' if stamp is None else stamp, 'detail': detail}
        status = diagnostic_status(f'{ERROR_STATUS_NAME}: {kind}', level, detail, values, types=self.types)
        self._enqueue(lambda: self.writer.write(self.error_topic, status, rec.written_at))
        return rec

    def write(self, messages: Mapping[str, Any], stamp: int) -> None:
        """Messages as they are, at ``stamp`` (e.g. the /tf_static due on any set)."""
        def write() -> None:
            for topic, msg in messages.items():
                self.writer.write(topic, msg, stamp)
        self._enqueue(write)

    def write_processed(self, messages: Mapping[str, Any] | Callable[[], Mapping[str, Any]], status: Any, stamp: int) -> None:
        """A processed set's messages (or a function that gives them once built; its status
        without timings), then /diagnostics when one is due."""
        self._enqueue(lambda: self._write_processed(messages() if callable(messages) else messages, status, stamp),
                      processed=True)

    def _write_processed(self, messages: Mapping[str, Any], status: Any, stamp: int) -> None:
        status_topic = self.topics.name('status')
        for topic, msg in messages.items():
            self.writer.write(topic, strip_timings(msg) if topic == status_topic else msg, stamp)
        if diagnostics_due(self._last_diagnostics, stamp):
            self._last_diagnostics = stamp
            self.writer.write(self.topics.diagnostics, strip_timings(diagnostics_message(stamp, [status], self.types)), stamp)
