"""The replay's set loop: every input message through the node's input path
(``InputAssembler``, with the bag's log time as the clock), every assembled set through a
``StreamProcessor``, its outputs into the output bag; every set that never fired, and every
message that could not be used, becomes an error record (nothing is lost)."""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import nullcontext
from typing import Any

import numpy as np

from drisf_ros.bag.io import BagError, BagReader, BagReadError, BagTruncatedError
from drisf_ros.bag.replay_options import ReplayOptions
from drisf_ros.bag.replay_output import ReplayOutput
from drisf_ros.bag.replay_topics import TopicRoles
from drisf_ros.bag.summary import ReplaySummary, SetRecord, camera_trajectory, evaluate_ground_truth
from drisf_ros.progress import progress_bar
from drisf_ros.ros.assembler import INPUT_NAMES, AssemblerConfig, Dropped, InputAssembler
from drisf_ros.ros.config import StreamConfig
from drisf_ros.ros.outputs import ERROR, WARN
from drisf_ros.ros.stream import StreamProcessor
from msg_adapters.motion import matrix_from_pose
from msg_adapters.stamps import header_stamp_ns, ns_to_sec

__all__ = ['SetBookkeeper', 'run_sets']

LOG = logging.getLogger('drisf_ros.bag.replay')

# Drops the assembler reports that are not a lost set (informational: nothing lost), or whose
# sets the bookkeeper reports one by one as incomplete: counted, not recorded.
# Sets read ahead of the one processed (overlap): the next pair's cues and, where it skips no
# sets, the pair after's compute while a pair solves (SceneFlowPipeline.step's next_frame), so the
# cue worker does not wait for the solve's end between two pairs.
READ_AHEAD = 2
_COUNTED_DROPS = ('time_jump', 'input_gap', 'instances_missing', 'unmatched')


class SetBookkeeper:
    """Which messages of which stamps arrived, to report every set that never fired (nothing lost)."""

    def __init__(self, n_inputs: int, names: list[str]) -> None:
        self.names = names
        self.pending: list[dict[int, int]] = [{} for _ in range(n_inputs)]  # stamp -> log time

    def seen(self, index: int, stamp: int, log_time: int) -> None:
        self.pending[index][stamp] = log_time

    def fired(self, stamps: list[int]) -> list[tuple[int, str]]:
        """Remove the fired stamps; return (stamp, detail) of sets now dead (older than the fired ones)."""
        for q, s in zip(self.pending, stamps):
            q.pop(s, None)
        return self._remove(lambda i, t: t <= stamps[i])

    def forget(self, index: int, stamp: int) -> None:
        """A message dropped on arrival (already reported)."""
        self.pending[index].pop(stamp, None)

    def flush_after(self, stamp: int) -> list[tuple[int, str]]:
        """Time jumped back to ``stamp``: the sets begun after it are dead."""
        return self._remove(lambda i, t: t > stamp)

    def rest(self) -> list[tuple[int, str]]:
        """Every set still pending (the input ended): all dead."""
        return self._remove(lambda i, t: True)

    def _remove(self, dead: Callable[[int, int], bool]) -> list[tuple[int, str]]:
        """Remove the stamps ``dead(input index, stamp)`` picks; (stamp, detail) of their sets, oldest first."""
        have: dict[int, list[str]] = {}
        for i, q in enumerate(self.pending):
            for old in [t for t in q if dead(i, t)]:
                del q[old]
                have.setdefault(old, []).append(self.names[i])
        return [(s, self._detail(s, names)) for s, names in sorted(have.items())]

    def _detail(self, stamp: int, have: list[str]) -> str:
        lacks = [n for n in self.names if n not in have]
        return (f'stereo set at stamp {ns_to_sec(stamp):.9f} s never completed: it has {", ".join(have)} '
                f'but lacks {", ".join(lacks) or "nothing (it arrived after a newer set fired)"}')


def run_sets(reader: BagReader, output: ReplayOutput, roles: TopicRoles, pipeline: Any,
             stream_config: StreamConfig, options: ReplayOptions, summary: ReplaySummary) -> None:
    """Read ``reader`` to its end (or to ``options.max_sets`` sets), writing into ``output``; fills
    ``summary`` (records, counters, trajectory, ground-truth errors)."""
    loop = _SetLoop(output, roles, pipeline, stream_config, options, summary)
    # With overlap, each pair's messages are built on a worker beside the next pair's solve.
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix='drisf-messages') if options.overlap else nullcontext() as executor:
        loop.processor.message_executor = executor
        output.deferred = executor is not None
        try:
            loop.run(reader)
        finally:
            output.flush()


def _error_kind(dropped: str) -> str:
    """The error record kind of an assembler drop: 'bad_input/<case>' -> 'input/<case>', else 'input/<kind>'."""
    return dropped.replace('bad_input/', 'input/') if dropped.startswith('bad_input/') else f'input/{dropped}'


class _SetLoop:
    """One pass over the input: messages -> assembler -> StreamProcessor -> output bag."""

    def __init__(self, output: ReplayOutput, roles: TopicRoles, pipeline: Any, stream_config: StreamConfig,
                 options: ReplayOptions, summary: ReplaySummary) -> None:
        self.output = output
        self.roles = roles
        self.stream_config = stream_config
        self.options = options
        self.summary = summary
        self.processor = StreamProcessor(pipeline, stream_config, topics=output.topics, types=output.types,
                                         logger=LOG)
        self.index_of = {t: i for i, t in enumerate(roles.inputs())}
        # The node's input path; the clock is the bag's log time, so masks logged late are waited for.
        self.assembler = InputAssembler(AssemblerConfig(
            sync=options.sync, queue_size=options.queue_size, slop=options.slop, max_gap=stream_config.max_gap,
            use_instances=roles.instances is not None, instances_timeout=options.instances_timeout,
            max_pixels=stream_config.max_pixels))
        self.book = SetBookkeeper(4, list(INPUT_NAMES))
        self.assembler_counts: Counter[str] = Counter()
        self.odom_poses: list[tuple[int, np.ndarray]] = []
        self.ego_motions: list[tuple[SetRecord, np.ndarray]] = []
        self.first_stamp: int | None = None  # of the first primed set
        self.sets_done = 0
        self.held: list[Any] = []  # the sets read ahead (overlap)
        self.progress: Any = None  # the progress bar, while run() reads

    # ------------------------------------------------------------ reading

    def run(self, reader: BagReader) -> None:
        """Every wanted message of ``reader`` in log order (to max_sets sets); damage and Ctrl-C end
        the reading with a record, and what was read is still finished."""
        wanted = self.roles.inputs() + [t for t in (self.roles.instances, self.roles.gt_pose) if t]
        total = reader.counts.get(self.roles.left_image)
        if self.options.max_sets is not None and total is not None:
            total = min(total, self.options.max_sets)
        self.progress = progress_bar(max(0, total - 1) if total else None, enabled=self.options.progress)
        try:
            for m in reader.messages(wanted):
                window = self.options.window
                if window is not None and window.before(m.timestamp):
                    continue
                if window is not None and window.after(m.timestamp):
                    break
                self._read(reader, m)
                if self._enough():
                    break
        except BagTruncatedError as err:
            self.summary.truncated = str(err)
            self.output.error('truncated', None, str(err), log_time=self._last_stamp())
        except BagReadError as err:
            self.summary.truncated = str(err)
            self.output.error('unreadable', None, str(err), log_time=self._last_stamp())
        except KeyboardInterrupt:
            self.summary.interrupted = True
            self.output.error('interrupted', None, 'the replay was interrupted (Ctrl-C)', log_time=self._last_stamp())
        finally:
            self.progress.close()
        self._finish()

    def _enough(self) -> bool:
        return self.options.max_sets is not None and self.sets_done >= self.options.max_sets

    def _last_stamp(self) -> int:
        """The log time of a record about the input as a whole: the newest odometry stamp (0 if none)."""
        return max((s for s, _ in self.odom_poses), default=0)

    def _read(self, reader: BagReader, m: Any) -> None:
        """One input message: a ground-truth pose is kept for the summary, the others fed to the assembler."""
        summary, output = self.summary, self.output
        if summary.first_read_at is None:
            summary.first_read_at = time.perf_counter()
        summary.messages_read += 1
        try:
            msg = reader.deserialize(m)
        except BagReadError as err:
            output.error('decode', None, str(err), log_time=m.timestamp)
            return
        if m.topic == self.roles.gt_pose:
            try:
                summary.gt_poses[header_stamp_ns(msg)] = matrix_from_pose(msg.pose)
            except Exception as err:  # noqa: BLE001 - a bad GT message is reported, not fatal
                output.error('decode', None, f'ground-truth pose on {m.topic}: {err}', log_time=m.timestamp)
            return
        try:
            stamp = header_stamp_ns(msg)
        except Exception as err:  # noqa: BLE001
            output.error('decode', None, f'{m.topic}: message {m.index} has no usable header stamp: {err}',
                         log_time=m.timestamp)
            return
        now = ns_to_sec(m.timestamp)
        if m.topic == self.roles.instances:
            self._handle(self.assembler.add_instances(msg, now))
        else:
            idx = self.index_of[m.topic]
            self.book.seen(idx, stamp, m.timestamp)
            self._handle(self.assembler.add(idx, msg, now), idx, stamp)
        self._handle(self.assembler.expire(now))

    def _finish(self) -> None:
        """The input ended (or max_sets was reached): the rest of the sets, then the summary's totals."""
        if not self._enough():
            self._handle(self.assembler.flush())
            self._incomplete(self.book.rest())
        while self.held and not self.summary.interrupted:
            event = self.held.pop(0)
            self._process(event, tuple(e.frame for e in self.held) or None)
        summary = self.summary
        summary.counters = {**self.processor.counters, **{f'assembler/{k}': v for k, v in self.assembler_counts.items()}}
        summary.sets = self.sets_done
        summary.trajectory = camera_trajectory(self.odom_poses, self.stream_config.camera_to_base)
        evaluate_ground_truth(summary, self.first_stamp, self.ego_motions)

    # ------------------------------------------------------------ assembler events

    def _handle(self, events: list[Any], idx: int | None = None, stamp: int | None = None) -> None:
        """Assembled sets are processed; what the assembler dropped becomes error records."""
        for event in events:
            if isinstance(event, Dropped) and not event.input_stamps and self._counted(event, idx, stamp):
                continue
            if event.input_stamps:
                self.sets_done += 1
                self._incomplete(self.book.fired(list(event.input_stamps)))
            if isinstance(event, Dropped):
                self.output.error(_error_kind(event.kind), event.stamp_ns, event.detail)
                continue
            self._queue(event)

    def _counted(self, event: Dropped, idx: int | None, stamp: int | None) -> bool:
        """A drop that is no set: tell the bookkeeper; True when it is only counted (no record of its own)."""
        if event.kind in ('stamp_repeated', 'stamp_backwards') and idx is not None and stamp is not None:
            self.book.forget(idx, stamp)  # reported here, not again as incomplete
        if event.kind == 'time_jump' and stamp is not None:
            self._incomplete(self.book.flush_after(stamp))
        if event.kind in _COUNTED_DROPS:
            self.assembler_counts[event.kind] += event.count
            return True
        return False

    def _incomplete(self, dead: list[tuple[int, str]]) -> None:
        for dead_stamp, detail in dead:
            self.output.error('incomplete', dead_stamp, detail)

    def _queue(self, event: Any) -> None:
        """Process an assembled set; with overlap, the oldest held set once READ_AHEAD sets after
        it are known (their pairs' cues compute while it solves)."""
        if not self.options.overlap:
            self._process(event, None)
            return
        self.held.append(event)
        if len(self.held) > READ_AHEAD:
            first = self.held.pop(0)
            self._process(first, tuple(e.frame for e in self.held))

    # ------------------------------------------------------------ sets

    def _process(self, event: Any, next_frame: Any) -> None:
        try:
            self._process_set(event.frame, event.stamp_ns, event.segment, event.sequence, next_frame)
        except BagError:
            raise
        except Exception as err:  # noqa: BLE001 - recorded in the bag and the summary, replay goes on
            LOG.exception('internal error on the set at %s', event.stamp_ns)
            self.output.error('internal', event.stamp_ns, f'{type(err).__name__}: {err}')

    def _process_set(self, frame: Any, stamp: int, segment: int, sequence: int, next_frame: Any) -> None:
        t = time.perf_counter()
        out = self.processor.process(frame, stamp_ns=stamp, segment=segment, sequence=sequence,
                                     next_frame=next_frame, with_points=self.options.with_points,
                                     with_colour=self.options.with_colour)
        self.summary.process_s += time.perf_counter() - t
        if out.kind != 'processed':
            self.output.write(out.messages, stamp)  # /tf_static, due on any set
        if out.kind == 'primed':
            self.summary.records.append(SetRecord(stamp, 'primed'))
            if self.first_stamp is None:
                self.first_stamp = stamp
            self.odom_poses.append((stamp, np.eye(4)))
            return
        if out.kind in ('reset', 'failed'):
            if out.kind == 'reset':
                rec = self.output.error(f'reset/{out.reason}', stamp, str(out.status.message), level=WARN)
            else:
                rec = self.output.error('failed', stamp, out.reason, level=ERROR)
            rec.stamp0_ns = out.stamp0_ns
        else:
            self._processed(out, stamp)
        self.progress.update()

    def _processed(self, out: Any, stamp: int) -> None:
        """A pair's result: its record, ego motion and odometry pose for the summary, its messages."""
        result = out.result
        rec = SetRecord(stamp, 'processed', stamp0_ns=out.stamp0_ns, ego_ok=bool(result.ego.ok),
                        objects=[int(o.instance_id) for o in result.objects if o.ok],
                        timings_ms={k: float(v) for k, v in result.timings_ms.items()})
        self.summary.records.append(rec)
        if result.ego.ok:
            self.ego_motions.append((rec, np.asarray(result.ego.motion, dtype=np.float64)))
        if out.odometry is not None:
            self.odom_poses.append((stamp, np.asarray(out.odometry.pose, dtype=np.float64)))
        self.output.write_processed(out.all_messages, out.status, stamp)
