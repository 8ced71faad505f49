"""Pairing and processing of a stream of stereo sets, shared by the node and the replay (no rclpy).

    processor = StreamProcessor(pipeline, config, *, topics=Topics('/drisf'), types=typestore.types)
    out = processor.process(frame, stamp_ns=header_stamp_ns(left_msg),
                            with_points=True, with_colour=True) -> ProcessOutput
    out.kind        'primed' (first set: becomes t0, no outputs) | 'reset' (pair reset, the
                    set becomes t0, no outputs) | 'processed' | 'failed' (the pipeline
                    raised; the set becomes t0)
    out.reason      reset / failure reason ('' when processed)
    out.messages    {topic name: message} — every output of the pair (drisf_ros.ros.outputs),
                    and of any set the ``/tf_static`` message when it is due (below)
    out.status      diagnostic_msgs/DiagnosticStatus for the set (always built)
    out.result      SceneFlowResult or None; out.odometry OdometryState or None
    out.timings_ms  {'pipeline': ms, 'messages': ms} of a processed pair
    processor.counters   Counter: sets, pairs, skipped_sets, resets, reset/<reason>, failed,
                         ego_failed, ego_failed/<reason>, ego_sparse, odometry_gaps, odometry_gap/<why>,
                         objects_failed, sets_without_instances, service_resets
    processor.reset()    forget t0 and restart odometry (the ~/reset service)
    processor.static_transform(frame_id, stamp_ns)   the /tf_static TFMessage base -> camera
                         when it is due, else None (the node calls it at start)

Transforms: a processed pair with odometry carries ``/tf`` (odom -> base_link at t1). The static
transform base -> camera (the extrinsic; child ``camera_frame``, or the left image's frame_id
where that is '') is due whenever it differs from the last one built: on the first set, when
the left frame_id changes (camera_frame ''), or after ``configure`` changed the extrinsic or
the frames.

Pairing (docs/conventions.md): t0 is the last processed set, t1 the newest received; dt from
the stamps. A stamp at or before t0 (``stamp_backwards`` / ``stamp_repeated``), a gap in the
input (``gap``) or a size change (``size_change``) resets the pair: the new set becomes t0.
The gap is judged on the input stream: callers that know it (node and replay, from
``InputAssembler``) pass each set's ``segment`` and ``sequence``; two sets of one segment pair
however far apart their stamps are (the node skipped sets it was too slow for: it still has the
whole input) and ``sequence`` says how many sets t0 -> t1 skipped. Without ``segment`` a pair
more than ``max_gap`` apart is a gap. A failed ego solve publishes no odometry (never fabricated
motion); with ``keep_t0_on_ego_failure`` t0 is kept once, so that the next pair spans the failed
one. Where a stretch of motion is lost (a reset with a t0, a pipeline error, a second failure in
a row) the odometry pose covariance is inflated (``OdometryIntegrator.mark_gap``), counted in
``odometry_gaps`` and said in the status: the held pose never pretends the car stood still.
"""

from __future__ import annotations

import inspect
import logging
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Any

import numpy as np

from drisf_ros.core.odometry import OdometryIntegrator, OdometryState
from drisf_ros.core.stereo_set import StereoFrame
from drisf_ros.core.sparse_ego import SPARSE_EGO
from drisf_ros.cues.base import CueError
from drisf_ros.ros.config import StreamConfig, Topics
from drisf_ros.ros.outputs import ERROR, OK, WARN, diagnostic_status, disparity_range, result_messages, static_tf_message
from msg_adapters.errors import MotionError
from msg_adapters.factory import RCLPY_TYPES, MsgTypes
from msg_adapters.stamps import make_header, ns_to_sec, sec_to_ns

__all__ = ['PairTracker', 'ProcessOutput', 'StreamProcessor']

LOG = logging.getLogger('drisf_ros.ros.stream')


@dataclass(frozen=True)
class _Set:
    frame: StereoFrame
    stamp_ns: int
    segment: int | None = None
    sequence: int | None = None


class PairTracker:
    """t0 = the last processed set, t1 = the newest received one.

    :meth:`check` says whether a new set forms a pair with t0: None when it does, else the
    reason it cannot ('no_t0', 'stamp_repeated', 'stamp_backwards', 'gap', 'size_change').
    """

    def __init__(self, max_gap: float) -> None:
        self.max_gap = float(max_gap)
        self.t0: _Set | None = None

    @property
    def t0_stamp_ns(self) -> int | None:
        return None if self.t0 is None else self.t0.stamp_ns

    def check(self, stamp_ns: int, shape: tuple[int, ...], segment: int | None = None) -> str | None:
        """``segment``: the set's input segment (module docstring); None judges gaps by dt."""
        if self.t0 is None:
            return 'no_t0'
        dt_ns = stamp_ns - self.t0.stamp_ns
        if dt_ns == 0:
            return 'stamp_repeated'
        if dt_ns < 0:
            return 'stamp_backwards'
        if segment is not None and self.t0.segment is not None:
            if segment != self.t0.segment:
                return 'gap'
        elif dt_ns > sec_to_ns(self.max_gap):
            return 'gap'
        if tuple(shape) != self.t0.frame.left.shape:
            return 'size_change'
        return None

    def describe(self, reason: str, stamp_ns: int, shape: tuple[int, ...]) -> str:
        """A log line for a reset reason."""
        t0 = self.t0
        if t0 is None:
            return 'no previous set'
        dt = ns_to_sec(stamp_ns - t0.stamp_ns)
        if reason in ('stamp_repeated', 'stamp_backwards'):
            return f'stamp {ns_to_sec(stamp_ns):.9f} s is not after t0 {ns_to_sec(t0.stamp_ns):.9f} s (dt {dt:+.6f} s); pair reset'
        if reason == 'gap':
            return (f'the input had a gap longer than max_gap {self.max_gap:.3f} s between t0 and this set '
                    f'({dt:.3f} s apart); pair reset')
        if reason == 'size_change':
            return f'image size changed from {t0.frame.left.shape} to {tuple(shape)}; pair reset'
        return reason

    def set_t0(self, frame: StereoFrame, stamp_ns: int, segment: int | None = None, sequence: int | None = None) -> None:
        self.t0 = _Set(frame, int(stamp_ns), segment, sequence)

    def skipped(self, sequence: int | None) -> int:
        """Input sets received between t0 and a set numbered ``sequence`` (0 when unknown)."""
        if sequence is None or self.t0 is None or self.t0.sequence is None:
            return 0
        return max(0, int(sequence) - self.t0.sequence - 1)

    def clear(self) -> None:
        self.t0 = None


@dataclass
class ProcessOutput:
    """What one set produced (see the module docstring)."""

    kind: str
    messages: dict[str, Any]
    status: Any
    reason: str = ''
    result: Any = None
    odometry: OdometryState | None = None
    stamp0_ns: int | None = None
    stamp1_ns: int = 0
    timings_ms: dict[str, float] = field(default_factory=dict)
    # The pair's messages still being built (a Future, when the processor has a
    # ``message_executor``): ``messages`` then holds only what was added beside them (/tf_static).
    pending: Any = None

    def all_messages(self) -> dict[str, Any]:
        """Every message of the set, in the order a processor without an executor gives them
        (waits for the pending ones)."""
        if self.pending is None:
            return self.messages
        return {**self.pending.result(), **self.messages}


STATUS_NAME = 'drisf_ros: scene flow pair'


def _takes_next_frame(step: Any) -> bool:
    """Whether a pipeline's ``step`` takes ``next_frame`` (SceneFlowPipeline's does; doubles,
    wrappers and patched steps in tests and benchmarks need not)."""
    try:
        return 'next_frame' in inspect.signature(step).parameters
    except (TypeError, ValueError):
        return False


def _stamp_text(stamp_ns: int) -> str:
    # Full precision: the diagnostics format floats with 6 significant digits.
    return f'{ns_to_sec(stamp_ns):.9f}'


def _pair_text(stamp0: int, stamp1: int) -> str:
    """'t0 -> t1 s', for the log and the status text."""
    return f'{ns_to_sec(stamp0):.6f} -> {ns_to_sec(stamp1):.6f} s'


def _ego_check_values(agreement: Any) -> dict[str, Any]:
    if agreement is None:
        return {}
    return {'ego_check.residual': agreement.residual, 'ego_check.still_residual': agreement.still_residual,
            'ego_check.pixels': agreement.pixels}


class StreamProcessor:
    """SceneFlowPipeline + pairing + odometry + output messages, for a stream of stereo sets.

    ``pipeline``: a SceneFlowPipeline (or anything with ``step(f0, f1)``, ``reset()``,
    ``providers`` and ``stereo``). Not thread-safe: call it from one thread.
    """

    def __init__(
        self,
        pipeline: Any,
        config: StreamConfig | None = None,
        *,
        topics: Topics | None = None,
        types: MsgTypes = RCLPY_TYPES,
        logger: logging.Logger | None = None,
        status_name: str = STATUS_NAME,
    ) -> None:
        self.pipeline = pipeline
        self.status_name = status_name  # the node's: '<node name>: scene flow pair' (two nodes never collide)
        # Where a pair's messages are built (an executor with one worker: the replay's output
        # stage); None: at once, in process().
        self.message_executor: Any = None
        self.config = config or StreamConfig()
        self.topics = topics or Topics()
        self.types = types
        self.log = logger or LOG
        self.pairing = PairTracker(self.config.max_gap)
        self.odometry = OdometryIntegrator(self.config.camera_to_base)
        self.counters: Counter[str] = Counter()
        self.last_output: ProcessOutput | None = None
        self._kept_t0 = False  # t0 was kept after a failed ego solve
        self._static_key: tuple[str, str, bytes] | None = None  # the last /tf_static transform built

    @property
    def t0_stamp_ns(self) -> int | None:
        return self.pairing.t0_stamp_ns

    def configure(self, config: StreamConfig) -> None:
        """Swap the stream options (frames, max_gap, ...); a new extrinsic restarts odometry."""
        changed_x = not np.array_equal(config.camera_to_base, self.config.camera_to_base)
        self.config = config
        self.pairing.max_gap = float(config.max_gap)
        if changed_x:
            self.odometry = OdometryIntegrator(config.camera_to_base)

    def reset(self) -> None:
        """Forget t0 and restart odometry at the identity (the ``~/reset`` service)."""
        self.pairing.clear()
        self.odometry.reset()
        self.pipeline.reset()
        self._kept_t0 = False
        self.counters['service_resets'] += 1

    def static_transform(self, frame_id: str, stamp_ns: int) -> Any | None:
        """The ``/tf_static`` TFMessage base -> camera (the extrinsic) when it differs from the last
        one built, else None. The child is ``config.camera_frame``, or ``frame_id`` (the left
        image's) where that is ''. A child that tf2 would refuse ('' or the base frame) is logged
        once and gives None."""
        child = self.config.camera_frame or str(frame_id)
        key = (self.config.base_frame, child, self.config.camera_to_base.tobytes())
        if key == self._static_key:
            return None
        self._static_key = key
        try:
            return static_tf_message(self.config.camera_to_base, self.config.base_frame, child, stamp_ns, types=self.types)
        except MotionError as err:
            self.counters['tf_static_skipped'] += 1
            self.log.warning(f'no /tf_static transform for the camera: {err} (set frames.camera)', extra={'key': 'tf_static'})
            return None

    def _headers(self, frame: StereoFrame, stamp0: int, stamp1: int) -> tuple[Any, Any, Any]:
        cam = self.config.camera_frame or frame.frame_id
        t = self.types
        return (
            make_header(stamp0, cam, types=t),
            make_header(stamp1, cam, types=t),
            make_header(stamp1, self.config.odom_frame, types=t),
        )

    def _status(self, level: int, message: str, values: dict[str, Any]) -> Any:
        return diagnostic_status(self.status_name, level, message, values, types=self.types)

    def process(
        self,
        frame: StereoFrame,
        *,
        stamp_ns: int | None = None,
        segment: int | None = None,
        sequence: int | None = None,
        with_points: bool = False,
        with_colour: bool = False,
        next_frame: Any = None,
    ) -> ProcessOutput:
        """Pair ``frame`` (t1) with t0 and build every output; ``stamp_ns`` defaults to frame.stamp;
        ``segment`` / ``sequence``: the set's place in the input stream (module docstring);
        ``next_frame``: the set that will come next, if known, or a tuple of the sets that will
        (the replay reads two ahead), or a function that gives it once this pair's cues are done
        (the node): its cues with this set are computed while this pair solves
        (SceneFlowPipeline.step)."""
        stamp1 = sec_to_ns(frame.stamp) if stamp_ns is None else int(stamp_ns)
        static = self.static_transform(frame.frame_id, stamp1)
        out = self._process(frame, stamp1, segment, sequence, with_points, with_colour, next_frame)
        if static is not None:
            out.messages[self.topics.name('tf_static')] = static
        return out

    def _process(self, frame: StereoFrame, stamp1: int, segment: int | None, sequence: int | None, with_points: bool,
                 with_colour: bool, next_frame: Any = None) -> ProcessOutput:
        """Pair the set (t1) with t0: solve, judge, move t0 on and build the messages."""
        self.counters['sets'] += 1
        reason = self.pairing.check(stamp1, frame.left.shape, segment)
        if reason is not None:
            return self._restart(frame, stamp1, reason, segment, sequence)
        t0 = self.pairing.t0
        assert t0 is not None
        skipped = self.pairing.skipped(sequence)
        self.counters['skipped_sets'] += skipped
        frame0 = self._with_instances(t0.frame)
        start = time.perf_counter()
        try:
            result = self._step(frame0, frame, next_frame)
        except (CueError, ValueError, RuntimeError) as err:
            return self._failed(err, t0.stamp_ns, frame, stamp1, segment, sequence, skipped)
        self.counters['pairs'] += 1
        dt = ns_to_sec(stamp1 - t0.stamp_ns)
        odom = self.odometry.update(result.ego, dt, stamp1)
        failed_objects = [o for o in result.objects if not o.ok]
        self.counters['objects_failed'] += len(failed_objects)
        values = self._pair_values(result, t0.stamp_ns, stamp1, dt, skipped, failed_objects)
        level, message = self._judge(result, failed_objects, t0.stamp_ns, stamp1, skipped, values,
                                     lambda: self.pairing.set_t0(frame, stamp1, segment, sequence))
        status = self._status(level, message, values)
        return self._done(self._processed(result, odom, status, frame, t0.stamp_ns, stamp1, with_points, with_colour, start))

    def _with_instances(self, frame0: StereoFrame) -> StereoFrame:
        """t0 as the pipeline gets it: with external masks and none for t0, an all-background mask."""
        if getattr(getattr(self.pipeline, 'instance_provider', None), 'name', '') == 'external' and frame0.instances is None:
            # "Processed without it": no external mask means no objects, all background.
            frame0 = replace(frame0, instances=np.zeros(frame0.left.shape[:2], dtype=np.int32))
            self.counters['sets_without_instances'] += 1
        return frame0

    def _step(self, frame0: StereoFrame, frame: StereoFrame, next_frame: Any) -> Any:
        if next_frame is not None and _takes_next_frame(self.pipeline.step):
            return self.pipeline.step(frame0, frame, next_frame=next_frame)
        return self.pipeline.step(frame0, frame)

    def _failed(self, err: Exception, stamp0: int, frame: StereoFrame, stamp1: int, segment: int | None,
                sequence: int | None, skipped: int) -> ProcessOutput:
        """The pipeline raised on the pair: the motion since t0 is lost, this set becomes t0."""
        self.counters['failed'] += 1
        text = f'processing the pair {_pair_text(stamp0, stamp1)} failed: {err}'
        text += self._lose_motion('failed')
        self.log.warning(text, extra={'key': 'failed'})
        self.pairing.set_t0(frame, stamp1, segment, sequence)
        self._kept_t0 = False
        status = self._status(ERROR, text, {'stamp1': _stamp_text(stamp1), 'skipped_sets': skipped})
        return self._done(ProcessOutput('failed', {}, status, text, stamp0_ns=stamp0, stamp1_ns=stamp1))

    def _pair_values(self, result: Any, stamp0: int, stamp1: int, dt: float, skipped: int,
                     failed_objects: list[Any]) -> dict[str, Any]:
        """The values of a solved pair's DiagnosticStatus."""
        return {
            'stamp0': _stamp_text(stamp0),
            'stamp1': _stamp_text(stamp1),
            'dt': dt,
            'skipped_sets': skipped,
            # The flow search started from a predicted ego motion (core.motion_prior).
            'flow_seeded': bool(getattr(result.cues, 'flow_seeded', False)),
            'ego_ok': result.ego.ok,
            'ego_reason': result.ego.status.reason,
            'ego_iterations': result.ego.status.iterations,
            'objects_ok': ' '.join(str(o.instance_id) for o in result.objects if o.ok),
            'objects_failed': ' '.join(f'{o.instance_id}:{o.status.reason}' for o in failed_objects),
            'valid_fraction': float(np.mean(result.valid)) if result.valid.size else 0.0,
            'odometry_gaps': self.odometry.gaps,
            **_ego_check_values(getattr(result, 'ego_agreement', None)),
            **{f'provider.{k}': v for k, v in result.providers.items()},
            **{f'time_ms.{k}': float(v) for k, v in result.timings_ms.items()},
        }

    def _judge(self, result: Any, failed_objects: list[Any], stamp0: int, stamp1: int, skipped: int, values: dict[str, Any],
               advance_t0: Callable[[], None]) -> tuple[int, str]:
        """The level and message of a solved pair; t0 moves on to this set (``advance_t0``), but
        is kept once after a failed ego solve when keep_t0_on_ego_failure is set."""
        if result.ego.ok:
            advance_t0()
            self._kept_t0 = False
            if result.ego.status.reason == SPARSE_EGO:
                # The dense solve failed; the odometry is the sparse matches' motion (core.sparse_ego).
                self.counters['ego_sparse'] += 1
                return WARN, ('ego motion from sparse matches only (the dense solve failed; the background is '
                              'composed with that motion)' + (f'; {len(failed_objects)} object solve(s) failed' if failed_objects else ''))
            return (WARN, f'{len(failed_objects)} object solve(s) failed') if failed_objects else (OK, 'ok')
        self.counters['ego_failed'] += 1
        self.counters[f'ego_failed/{result.ego.status.reason}'] += 1
        # Keep t0 once: a second failure in a row (e.g. a span too long to solve, which
        # only grows) moves on and says that the motion in between is lost.
        keep = self.config.keep_t0_on_ego_failure and not self._kept_t0
        message = f'ego motion solve failed ({result.ego.status.reason}); odometry withheld'
        if keep:
            message += '; t0 kept for the next pair'
        else:
            message += self._lose_motion('ego_failed')
            advance_t0()
            values['odometry_gaps'] = self.odometry.gaps
        self._kept_t0 = keep
        self.log.warning(f'pair {_pair_text(stamp0, stamp1)} ({skipped} set(s) skipped): ' + message,
                         extra={'key': f'ego_failed/{result.ego.status.reason}'})
        return WARN, message

    def _processed(self, result: Any, odom: Any, status: Any, frame: StereoFrame, stamp0: int, stamp1: int,
                   with_points: bool, with_colour: bool, start: float) -> ProcessOutput:
        """A solved pair's output: every message of its result (``start``: when the pipeline began)."""
        header0, header1, odom_header = self._headers(frame, stamp0, stamp1)
        built = time.perf_counter()
        build = partial(
            result_messages,
            result,
            header0,
            header1,
            stereo=disparity_range(self.pipeline.stereo),
            odometry=odom,
            odom_header=odom_header,
            base_frame=self.config.base_frame,
            camera_to_base=self.config.camera_to_base,
            topics=self.topics,
            status=status,
            with_points=with_points,
            with_colour=with_colour,
            points_stride=self.config.points_stride,
            types=self.types,
        )
        if self.message_executor is not None:
            # Built beside the next pair's solve; the messages read only this pair's result,
            # headers, status and odometry snapshot, none of which changes afterwards.
            return ProcessOutput('processed', {}, status, '', result, odom, stamp0, stamp1,
                                 {'pipeline': (built - start) * 1e3}, pending=self.message_executor.submit(build))
        messages = build()
        timings = {'pipeline': (built - start) * 1e3, 'messages': (time.perf_counter() - built) * 1e3}
        return ProcessOutput('processed', messages, status, '', result, odom, stamp0, stamp1, timings)
    def _lose_motion(self, reason: str) -> str:
        """The motion since t0 will never be integrated: mark the odometry gap; text for the status."""
        self.odometry.mark_gap()
        self.counters['odometry_gaps'] += 1
        self.counters[f'odometry_gap/{reason}'] += 1
        return '; the motion since t0 is lost: odometry gap, pose covariance inflated'

    def _restart(self, frame: StereoFrame, stamp1: int, reason: str, segment: int | None,
                 sequence: int | None) -> ProcessOutput:
        if reason == 'no_t0':
            self.pairing.set_t0(frame, stamp1, segment, sequence)
            status = self._status(OK, 'first set: waiting for the next one to form a pair', {'stamp1': _stamp_text(stamp1)})
            return self._done(ProcessOutput('primed', {}, status, 'no_t0', stamp1_ns=stamp1))
        text = self.pairing.describe(reason, stamp1, frame.left.shape) + self._lose_motion(f'reset/{reason}')
        self.log.warning(text, extra={'key': f'reset/{reason}'})
        self.counters['resets'] += 1
        self.counters[f'reset/{reason}'] += 1
        stamp0 = self.pairing.t0_stamp_ns
        self.pairing.set_t0(frame, stamp1, segment, sequence)
        self._kept_t0 = False
        self.pipeline.reset()
        status = self._status(WARN, text, {'reason': reason, 'stamp1': _stamp_text(stamp1)})
        return self._done(ProcessOutput('reset', {}, status, reason, stamp0_ns=stamp0, stamp1_ns=stamp1))

    def _done(self, out: ProcessOutput) -> ProcessOutput:
        self.last_output = out
        return out
