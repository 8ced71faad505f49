"""``drisf-replay``: run the scene-flow pipeline over a bag, bag in, bag out.

    drisf-replay INPUT --out OUTPUT [--force] [--topic-map role=/topic[,role=/topic]] [pipeline options]

INPUT: a rosbag2 bag (mcap or sqlite3 directory, or a bare .mcap/.db3 file) or a ROS 1 ``.bag``,
with raw ``sensor_msgs/Image`` or ``sensor_msgs/CompressedImage`` (png, jpeg). The stereo topics
are found by suffix: by default the topics ending in ``left/image_rect``, ``right/image_rect``
(or those plus ``/compressed``), ``left/camera_info`` and ``right/camera_info``; ``--topic-map``
names them instead (roles ``left_image``, ``right_image``, ``left_info``, ``right_info``, and the
optional ``instances`` and ``gt_pose``).

It runs the same code as the node: every input message goes through the node's input path
(``drisf_ros.ros.assembler.InputAssembler``: stamp order, jump-back restart, ExactTime sync by
default or ``--sync approximate --slop S``, instances-mask pairing with ``--instances-timeout``
of log time, decoding) and every set through a ``drisf_ros.ros.stream.StreamProcessor``
(pairing, odometry, output messages). Replay never drops a set: the queue is large and nothing
is rate-capped; after a stamp jump back (a looped log) the synchroniser restarts as the node's.

OUTPUT: a new rosbag2 mcap holding every output topic of the node under ``/drisf``
(``/drisf/scene_flow``, ``/drisf/disparity``, ``/drisf/disparity_warped``, ``/drisf/flow``,
``/drisf/instances``, ``/drisf/points``, ``/drisf/scene_flow_colour``, ``/drisf/flow_colour``,
``/drisf/instances_colour``, ``/drisf/camera_info``, ``/drisf/status`` (every set's status), ``/drisf/objects``,
``/drisf/objects/motions``, ``/drisf/objects/markers``, ``/drisf/objects/motion_array``
(drisf_msgs/ObjectMotionArray, every object in odom), ``/drisf/odom``), ``/diagnostics`` (the
latest set's status at ~1 Hz of bag time, as the node publishes it),
``/tf`` (odom -> base_link, one per odometry message) and ``/tf_static`` (base_link -> the
camera frame, written on the first set and again when the left image's frame_id changes; its
topic metadata offers transient-local QoS, so ``ros2 bag play`` latches it), each logged at the
t1 stamp of its pair. Differences from the live node, for reproducibility: the wall-clock
``time_ms.*`` values are left out of the diagnostics (they are in the summary).

Nothing is lost: every set that does not yield outputs gets an error record, a
``diagnostic_msgs/DiagnosticStatus`` on **``/drisf/errors``** (level WARN or ERROR; ``name`` says
what: ``drisf_ros replay: <kind>``; values ``kind``, ``stamp_ns``, ``detail``), logged at the
set's stamp, and a line in the summary. Kinds: ``decode`` (a message does not deserialize),
``input/<case>`` (frame_from_messages rejected the set: encoding, size_mismatch, camera_info,
...; or ``input/stamp_backwards`` / ``input/stamp_repeated``: a message not after the last set
of its input), ``incomplete`` (a set whose four messages never all arrived, or came too late for the
monotonic synchroniser), ``reset/<reason>`` (the pair could not be formed: gap,
stamp_backwards, size_change), ``failed`` (the pipeline raised), ``internal`` (an unexpected
exception: a bug, with its type and message), ``truncated`` (the input ends early: the record
says at which byte), ``unreadable`` (the input fails to read further for another reason, e.g.
corrupt bytes: the record names the last message read), ``interrupted`` (Ctrl-C).

An existing OUTPUT is never replaced without ``--force``. On a damaged input, or on Ctrl-C, the
output bag is still closed properly, so everything processed before stays readable.
Same input and settings give byte-identical message data (seeded RANSAC, no wall-clock values).

When the input holds ground-truth camera poses (``/ground_truth/camera_pose``, written by
``drisf-bags``), the summary also gives the ego-odometry drift per 10 m
(``drisf_ros.eval.odometry.trajectory_drift``) and per-pair ego motion errors.

Exit status: 0 every set processed; 1 some sets produced error records, or the input was
truncated; 2 nothing could be done (bad arguments, existing output, unreadable input).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drisf_ros import options as pipeline_options  # (replay() has a parameter named options)
from drisf_ros.ros.assembler import INPUT_NAMES, AssemblerConfig, Dropped, InputAssembler
from drisf_ros.ros.config import StreamConfig, Topics
from drisf_ros.ros.outputs import ERROR, WARN, diagnostic_array, diagnostic_status
from drisf_ros.ros.stream import StreamProcessor
from drisf_ros.cues.base import CueError
from drisf_ros.bag.base import default_typestore
from drisf_ros.bag.io import BagError, BagReader, BagReadError, BagTruncatedError, BagWriter, looks_like_bag
from drisf_ros.bag.summary import ERROR_TOPIC, ReplaySummary, SetRecord, evaluate_ground_truth, camera_trajectory
from drisf_ros.bag.window import ReplayWindow, WindowedWriter
from drisf_ros.bag.writer import offered_qos
from drisf_ros.progress import progress_bar
from msg_adapters.interfaces import register_drisf_types
from msg_adapters.motion import matrix_from_pose
from msg_adapters.stamps import header_stamp_ns, make_header, ns_to_sec

__all__ = [
    'OUTPUT_PREFIX',
    'ERROR_TOPIC',
    'GT_POSE_TOPIC',
    'DEFAULT_SUFFIXES',
    'ROLES',
    'ReplayError',
    'ReplayOptions',
    'TopicRoles',
    'find_topics',
    'SetRecord',
    'ReplaySummary',
    'replay',
    'output_typestore',
    'camera_trajectory',
    'main',
]

LOG = logging.getLogger('drisf_ros.bag.replay')

OUTPUT_PREFIX = '/drisf'
GT_POSE_TOPIC = '/ground_truth/camera_pose'
ERROR_STATUS_NAME = 'drisf_ros replay'

# Role -> default topic suffix (images also match '<suffix>/compressed').
DEFAULT_SUFFIXES: dict[str, str] = {
    'left_image': 'left/image_rect',
    'right_image': 'right/image_rect',
    'left_info': 'left/camera_info',
    'right_info': 'right/camera_info',
}
ROLES = ('left_image', 'right_image', 'left_info', 'right_info')
OPTIONAL_ROLES = ('instances', 'gt_pose')
_IMAGE_TYPES = ('sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage')
_ROLE_TYPES = {
    'left_image': _IMAGE_TYPES,
    'right_image': _IMAGE_TYPES,
    'left_info': ('sensor_msgs/msg/CameraInfo',),
    'right_info': ('sensor_msgs/msg/CameraInfo',),
    'instances': ('sensor_msgs/msg/Image',),
    'gt_pose': ('geometry_msgs/msg/PoseStamped',),
}


class ReplayError(Exception):
    """The replay cannot start: bad arguments, topics not found, output exists, input unreadable."""


# ---------------------------------------------------------------- topics


@dataclass(frozen=True)
class TopicRoles:
    left_image: str
    right_image: str
    left_info: str
    right_info: str
    instances: str | None = None
    gt_pose: str | None = None

    def inputs(self) -> list[str]:
        """The four synchronised topics, in sync input order."""
        return [self.left_image, self.right_image, self.left_info, self.right_info]


def _matches(topic: str, suffix: str) -> bool:
    suffix = suffix.strip('/')
    return topic.strip('/') == suffix or topic.endswith('/' + suffix)


def find_topics(topics: dict[str, str], topic_map: dict[str, str] | None = None, *,
                suffixes: dict[str, str] | None = None) -> TopicRoles:
    """Pick the topic of every role from a bag's ``{topic: type}``.

    ``topic_map`` gives a role's topic explicitly; otherwise a role takes the one topic of the
    right type whose name ends in its suffix (for images also suffix + '/compressed'; raw Image
    is preferred when both exist in one namespace). ``gt_pose`` defaults to
    ``/ground_truth/camera_pose`` when present; ``instances`` is only used when mapped.
    """
    topic_map = dict(topic_map or {})
    suffixes = {**DEFAULT_SUFFIXES, **(suffixes or {})}
    unknown = sorted(set(topic_map) - set(ROLES) - set(OPTIONAL_ROLES))
    if unknown:
        msg = f'unknown --topic-map role(s) {unknown}; roles are {", ".join(ROLES + OPTIONAL_ROLES)}'
        raise ReplayError(msg)
    listing = ', '.join(f'{t} ({ty})' for t, ty in sorted(topics.items())) or 'none'
    chosen: dict[str, str | None] = {}
    for role in ROLES + OPTIONAL_ROLES:
        if role in topic_map:
            name = topic_map[role]
            if name not in topics:
                msg = f'--topic-map {role}={name}: the bag has no such topic; its topics: {listing}'
                raise ReplayError(msg)
            if topics[name] not in _ROLE_TYPES[role]:
                msg = f'--topic-map {role}={name}: topic has type {topics[name]}; expected {" or ".join(_ROLE_TYPES[role])}'
                raise ReplayError(msg)
            chosen[role] = name
            continue
        if role == 'instances':
            chosen[role] = None
            continue
        if role == 'gt_pose':
            chosen[role] = GT_POSE_TOPIC if topics.get(GT_POSE_TOPIC) in _ROLE_TYPES[role] else None
            continue
        suffix = suffixes[role]
        raw = [t for t, ty in topics.items() if ty in _ROLE_TYPES[role] and _matches(t, suffix)]
        comp = [t for t, ty in topics.items()
                if ty in _ROLE_TYPES[role] and role.endswith('image') and _matches(t, suffix + '/compressed')]
        # Raw preferred over the compressed twin of the same namespace.
        cands = sorted(raw) + [c for c in sorted(comp) if c[: -len('/compressed')] not in raw]
        if len(cands) != 1:
            what = 'no topic' if not cands else f'{len(cands)} topics ({", ".join(cands)})'
            msg = (f'{role}: {what} of type {" or ".join(_ROLE_TYPES[role])} ending in {suffix!r}; '
                   f'name it with --topic-map {role}=/topic. The bag holds: {listing}')
            raise ReplayError(msg)
        chosen[role] = cands[0]
    return TopicRoles(**chosen)  # type: ignore[arg-type]


def _parse_topic_map(items: Iterable[str]) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items:
        for part in item.split(','):
            if not part.strip():
                continue
            role, sep, topic = part.partition('=')
            if not sep or not topic.strip():
                msg = f"--topic-map entries look like role=/topic (e.g. left_image=/cam/left/image_rect); got {part!r}"
                raise ReplayError(msg)
            out[role.strip()] = topic.strip()
    return out


# ---------------------------------------------------------------- replay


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
    # Read one set ahead and compute its cues on a second thread while the current pair solves
    # (SceneFlowPipeline.step's next_frame); the outputs are the same as without.
    overlap: bool = True
    # Only a part of the input (drisf-fleet's chunks; drisf_ros.bag.window); None: all of it.
    window: ReplayWindow | None = None


def _strip_timings(msg: Any) -> Any:
    """A DiagnosticArray without its wall-clock ``time_ms.*`` values (they would break determinism)."""
    statuses = [dataclasses.replace(s, values=[kv for kv in s.values if not str(kv.key).startswith('time_ms.')])
                for s in msg.status]
    return dataclasses.replace(msg, status=statuses)


class _Bookkeeper:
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
        dead: dict[int, list[str]] = {}
        for i, (q, s) in enumerate(zip(self.pending, stamps)):
            for old in [t for t in q if t <= s]:
                del q[old]
                dead.setdefault(old, []).append(self.names[i])
        return [(s, self._detail(s, have)) for s, have in sorted(dead.items())]

    def forget(self, index: int, stamp: int) -> None:
        """A message dropped on arrival (already reported)."""
        self.pending[index].pop(stamp, None)

    def flush_after(self, stamp: int) -> list[tuple[int, str]]:
        """Time jumped back to ``stamp``: the sets begun after it are dead."""
        dead: dict[int, list[str]] = {}
        for i, q in enumerate(self.pending):
            for old in [t for t in q if t > stamp]:
                del q[old]
                dead.setdefault(old, []).append(self.names[i])
        return [(s, self._detail(s, have)) for s, have in sorted(dead.items())]

    def rest(self) -> list[tuple[int, str]]:
        left: dict[int, list[str]] = {}
        for i, q in enumerate(self.pending):
            for s in q:
                left.setdefault(s, []).append(self.names[i])
            q.clear()
        return [(s, self._detail(s, have)) for s, have in sorted(left.items())]

    def _detail(self, stamp: int, have: list[str]) -> str:
        lacks = [n for n in self.names if n not in have]
        return (f'stereo set at stamp {ns_to_sec(stamp):.9f} s never completed: it has {", ".join(have)} '
                f'but lacks {", ".join(lacks) or "nothing (it arrived after a newer set fired)"}')


def output_typestore() -> Any:
    """The output bag's typestore: ROS 2 Jazzy's (tf2_msgs included) with drisf_msgs registered."""
    store = default_typestore()
    register_drisf_types(store)
    return store


def replay(input_path: str | Path, output_path: str | Path, *, pipeline_config: Any = None,
           stream_config: StreamConfig | None = None, options: ReplayOptions | None = None,
           pipeline: Any = None, log: Callable[[str], None] | None = None) -> ReplaySummary:
    """Replay ``input_path`` into a new mcap bag ``output_path`` (see the module doc).

    ``pipeline``: an existing SceneFlowPipeline (else one is built from ``pipeline_config``).
    Raises ReplayError when it cannot start; per-set problems become error records.
    """
    from drisf_ros.pipeline import SceneFlowPipeline

    options = options or ReplayOptions()
    stream_config = stream_config or StreamConfig()
    log = log or (lambda text: print(text, file=sys.stderr))
    input_path, output_path = Path(input_path), Path(output_path)
    wall0 = time.perf_counter()
    if not input_path.exists():
        msg = f'input {input_path} does not exist'
        raise ReplayError(msg)
    if output_path.resolve() == input_path.resolve():
        msg = f'output {output_path} is the input bag'
        raise ReplayError(msg)
    if output_path.exists() and not options.force:
        msg = f'output {output_path} exists already; not overwriting it (use --force to replace it)'
        raise ReplayError(msg)
    if output_path.exists() and not looks_like_bag(output_path):
        msg = f'output {output_path} exists and is not a bag; refusing to replace it even with --force'
        raise ReplayError(msg)
    if options.sync not in ('exact', 'approximate'):
        msg = f"sync must be 'exact' or 'approximate'; got {options.sync!r}"
        raise ReplayError(msg)

    try:
        reader = BagReader(input_path).open()
    except BagError as err:
        raise ReplayError(str(err)) from err
    summary = ReplaySummary(str(input_path), str(output_path))
    try:
        roles = find_topics(reader.topics, options.topic_map)
        summary.topics = roles
        if reader.recovered:
            log(f'drisf-replay: {input_path}: {reader.recovered}')
        if pipeline is None:
            cfg = pipeline_config or pipeline_options.pipeline_config(pipeline_options.resolve({}))  # the default profile
            if roles.instances and cfg.instances == 'proposals':
                cfg = dataclasses.replace(cfg, instances='external')
            try:
                pipeline = SceneFlowPipeline(cfg)
            except (CueError, ValueError, RuntimeError, KeyError) as err:
                msg = f'cannot build the pipeline ({cfg.stereo}/{cfg.flow}/{cfg.instances} on {cfg.device}): {err}'
                raise ReplayError(msg) from err
        summary.providers = dict(pipeline.providers)
        writer = BagWriter(output_path, storage='mcap', overwrite=options.force, typestore=output_typestore(),
                           qos={'/tf_static': [offered_qos(1, transient_local=True)], '/tf': [offered_qos(100)]})
        try:
            writer.open()
        except BagError as err:
            raise ReplayError(str(err)) from err
        try:
            out = WindowedWriter(writer, options.window) if options.window is not None else writer
            _run(reader, out, roles, pipeline, stream_config, options, summary, log)
        finally:
            writer.close()
            if summary.first_read_at is not None:
                summary.stream_s = time.perf_counter() - summary.first_read_at
            summary.written = dict(writer.counts)
            summary.largest_message = writer.largest_message
    finally:
        reader.close()
    summary.wall_s = time.perf_counter() - wall0
    return summary


def _run(reader: BagReader, writer: BagWriter, roles: TopicRoles, pipeline: Any, stream_config: StreamConfig,
         options: ReplayOptions, summary: ReplaySummary, log: Callable[[str], None]) -> None:
    types = writer.typestore.types
    topics = Topics(prefix=options.prefix)
    error_topic = options.prefix.rstrip('/') + '/errors'  # ERROR_TOPIC with the default prefix
    processor = StreamProcessor(pipeline, stream_config, topics=topics, types=types, logger=LOG)
    inputs = roles.inputs()
    index_of = {t: i for i, t in enumerate(inputs)}
    # The node's input path; the clock is the bag's log time, so masks logged late are waited for.
    assembler = InputAssembler(AssemblerConfig(
        sync=options.sync, queue_size=options.queue_size, slop=options.slop, max_gap=stream_config.max_gap,
        use_instances=roles.instances is not None, instances_timeout=options.instances_timeout,
        max_pixels=stream_config.max_pixels))
    book = _Bookkeeper(4, list(INPUT_NAMES))
    assembler_counts: Counter[str] = Counter()
    wanted = inputs + [t for t in (roles.instances, roles.gt_pose) if t]
    total = reader.counts.get(roles.left_image)
    if options.max_sets is not None and total is not None:
        total = min(total, options.max_sets)
    progress = progress_bar(max(0, total - 1) if total else None, enabled=options.progress)
    odom_poses: list[tuple[int, np.ndarray]] = []
    ego_motions: list[tuple[SetRecord, np.ndarray]] = []
    first_stamp: list[int] = []
    sets_done = 0

    def error(kind: str, stamp: int | None, detail: str, log_time: int | None = None, level: int = ERROR) -> None:
        rec = SetRecord(stamp, kind, detail, log_time_ns=log_time)
        summary.records.append(rec)
        values = {'kind': kind, 'stamp_ns': '' if stamp is None else stamp, 'detail': detail}
        status = diagnostic_status(f'{ERROR_STATUS_NAME}: {kind}', level, detail, values, types=types)
        when = log_time if log_time is not None else (stamp if stamp is not None else 0)
        writer.write(error_topic, status, when)

    def handle_set(frame: Any, stamp: int, segment: int, sequence: int, next_frame: Any = None) -> None:
        t = time.perf_counter()
        out = processor.process(frame, stamp_ns=stamp, segment=segment, sequence=sequence, next_frame=next_frame,
                                with_points=options.with_points,
                                with_colour=options.with_colour)
        summary.process_s += time.perf_counter() - t
        if out.kind != 'processed':
            for topic, msg in out.messages.items():  # /tf_static, due on any set
                writer.write(topic, msg, stamp)
        if out.kind == 'primed':
            summary.records.append(SetRecord(stamp, 'primed'))
            first_stamp.append(stamp)
            odom_poses.append((stamp, np.eye(4)))
            return
        if out.kind in ('reset', 'failed'):
            kind = f'reset/{out.reason}' if out.kind == 'reset' else 'failed'
            error(kind, stamp, out.reason if out.kind == 'failed' else str(out.status.message),
                  level=WARN if out.kind == 'reset' else ERROR)
            summary.records[-1].stamp0_ns = out.stamp0_ns
            progress.update()
            return
        result = out.result
        rec = SetRecord(stamp, 'processed', stamp0_ns=out.stamp0_ns, ego_ok=bool(result.ego.ok),
                        objects=[int(o.instance_id) for o in result.objects if o.ok],
                        timings_ms={k: float(v) for k, v in result.timings_ms.items()})
        summary.records.append(rec)
        if result.ego.ok:
            ego_motions.append((rec, np.asarray(result.ego.motion, dtype=np.float64)))
        if out.odometry is not None:
            odom_poses.append((stamp, np.asarray(out.odometry.pose, dtype=np.float64)))
        for topic, msg in out.messages.items():
            if topic == topics.name('status'):
                msg = _strip_timings(msg)
            writer.write(topic, msg, stamp)
        # /diagnostics at ~1 Hz of bag time (the node's rate), with the latest set's status.
        if not last_diagnostics or stamp - last_diagnostics[-1] >= 1_000_000_000:
            last_diagnostics[:] = [stamp]
            writer.write(topics.diagnostics, _strip_timings(diagnostic_array(make_header(stamp, '', types=types), [out.status],
                                                                             types=types)), stamp)
        progress.update()

    def handle(events: list[Any], idx: int | None = None, stamp: int | None = None) -> None:
        """Assembled sets are processed; what the assembler dropped becomes error records."""
        nonlocal sets_done
        for event in events:
            if isinstance(event, Dropped) and not event.input_stamps:
                if event.kind in ('stamp_repeated', 'stamp_backwards') and idx is not None and stamp is not None:
                    book.forget(idx, stamp)  # reported here, not again as incomplete
                if event.kind == 'time_jump' and stamp is not None:
                    for dead_stamp, detail in book.flush_after(stamp):
                        error('incomplete', dead_stamp, detail)
                if event.kind in ('time_jump', 'input_gap', 'instances_missing', 'unmatched'):
                    # Informational (nothing lost) or reported per set by the bookkeeper.
                    assembler_counts[event.kind] += event.count
                    continue
            if event.input_stamps:
                sets_done += 1
                for dead_stamp, detail in book.fired(list(event.input_stamps)):
                    error('incomplete', dead_stamp, detail)
            if isinstance(event, Dropped):
                kind = event.kind.replace('bad_input/', 'input/') if event.kind.startswith('bad_input/') else f'input/{event.kind}'
                error(kind, event.stamp_ns, event.detail)
                continue
            if not options.overlap:
                process(event, None)
                continue
            # One set read ahead: the held set is processed once the next one is known.
            if held:
                process(held.pop(), event.frame)
            held.append(event)

    def process(event: Any, next_frame: Any) -> None:
        try:
            handle_set(event.frame, event.stamp_ns, event.segment, event.sequence, next_frame)
        except BagError:
            raise
        except Exception as err:  # noqa: BLE001 - recorded in the bag and the summary, replay goes on
            LOG.exception('internal error on the set at %s', event.stamp_ns)
            error('internal', event.stamp_ns, f'{type(err).__name__}: {err}')

    held: list[Any] = []  # the set read ahead (overlap)
    last_diagnostics: list[int] = []  # bag stamp of the last /diagnostics message

    try:
        for m in reader.messages(wanted):
            if options.window is not None and options.window.before(m.timestamp):
                continue
            if options.window is not None and options.window.after(m.timestamp):
                break
            if summary.first_read_at is None:
                summary.first_read_at = time.perf_counter()
            summary.messages_read += 1
            try:
                msg = reader.deserialize(m)
            except BagReadError as err:
                error('decode', None, str(err), log_time=m.timestamp)
                continue
            if m.topic == roles.gt_pose:
                try:
                    summary.gt_poses[header_stamp_ns(msg)] = matrix_from_pose(msg.pose)
                except Exception as err:  # noqa: BLE001 - a bad GT message is reported, not fatal
                    error('decode', None, f'ground-truth pose on {m.topic}: {err}', log_time=m.timestamp)
                continue
            try:
                stamp = header_stamp_ns(msg)
            except Exception as err:  # noqa: BLE001
                error('decode', None, f'{m.topic}: message {m.index} has no usable header stamp: {err}',
                      log_time=m.timestamp)
                continue
            now = ns_to_sec(m.timestamp)
            if m.topic == roles.instances:
                handle(assembler.add_instances(msg, now))
            else:
                idx = index_of[m.topic]
                book.seen(idx, stamp, m.timestamp)
                handle(assembler.add(idx, msg, now), idx, stamp)
            handle(assembler.expire(now))
            if options.max_sets is not None and sets_done >= options.max_sets:
                break
    except BagTruncatedError as err:
        summary.truncated = str(err)
        error('truncated', None, str(err), log_time=max((s for s, _ in odom_poses), default=0))
    except BagReadError as err:
        summary.truncated = str(err)
        error('unreadable', None, str(err), log_time=max((s for s, _ in odom_poses), default=0))
    except KeyboardInterrupt:
        summary.interrupted = True
        error('interrupted', None, 'the replay was interrupted (Ctrl-C)', log_time=max((s for s, _ in odom_poses), default=0))
    finally:
        progress.close()
    if options.max_sets is None or sets_done < options.max_sets:
        handle(assembler.flush())
        for stamp, detail in book.rest():
            error('incomplete', stamp, detail)
    if held and not summary.interrupted:
        process(held.pop(), None)
    summary.counters = {**processor.counters, **{f'assembler/{k}': v for k, v in assembler_counts.items()}}
    summary.sets = sets_done
    summary.trajectory = camera_trajectory(odom_poses, stream_config.camera_to_base)
    evaluate_ground_truth(summary, first_stamp[0] if first_stamp else None, ego_motions)


# ---------------------------------------------------------------- CLI


def add_pipeline_arguments(ap: argparse.ArgumentParser) -> None:
    """The pipeline options shared by drisf-replay and drisf-demo."""
    g = ap.add_argument_group('pipeline (drisf_ros.options: the node parameters as --flags)')
    pipeline_options.add_arguments(g)


def pipeline_config_from_args(args: argparse.Namespace) -> Any:
    """The PipelineConfig the pipeline flags ask for (profile, then explicit flags, over the defaults)."""
    try:
        return pipeline_options.pipeline_config(pipeline_options.resolve(pipeline_options.given_values(args)))
    except ValueError as err:
        raise ReplayError(str(err)) from err


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='drisf-replay', description=__doc__.split('\n\n')[0].replace('``', ''),
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=f'Error records: diagnostic_msgs/DiagnosticStatus on {ERROR_TOPIC}. '
                                        'Exit status 0 all processed, 1 error records or truncated input, 2 could not run.')
    ap.add_argument('input', type=Path, help='input bag: rosbag2 folder, .mcap, .db3 or ROS 1 .bag')
    ap.add_argument('--out', '-o', type=Path, required=True, help='output rosbag2 mcap folder (must not exist)')
    ap.add_argument('--force', action='store_true', help='replace an existing output bag')
    ap.add_argument('--topic-map', action='append', default=[], metavar='ROLE=TOPIC[,ROLE=TOPIC...]',
                    help=('name input topics (repeatable, or comma-separated); roles: left_image, right_image, '
                          'left_info, right_info, instances, gt_pose'))
    ap.add_argument('--sync', choices=('exact', 'approximate'), default='exact', help='synchroniser policy (as the node)')
    ap.add_argument('--slop', type=float, default=0.01, help='approximate sync slop (s)')
    ap.add_argument('--queue-size', type=int, default=100, help='synchroniser queue per input (sets)')
    ap.add_argument('--max-gap', type=float, default=1.0, help='largest stamp gap (s) between consecutive input sets; a longer one resets the pair')
    ap.add_argument('--instances-timeout', type=float, default=0.2,
                    help='s of log time a set waits for its instances mask (as the node parameter)')
    ap.add_argument('--no-points', action='store_true', help='do not write /drisf/points (the largest output)')
    ap.add_argument('--points-stride', type=int, default=1, help='keep every n-th row/column in /drisf/points')
    ap.add_argument('--no-colour', action='store_true', help='do not write the rgb8 pictures (/drisf/scene_flow_colour, flow_colour, instances_colour)')
    ap.add_argument('--max-sets', type=int, default=None, help='stop after this many stereo sets')
    ap.add_argument('--prefix', default=OUTPUT_PREFIX, help=f'output topic namespace (default {OUTPUT_PREFIX}; the node publishes under /drisf_node)')
    ap.add_argument('--summary-json', type=Path, default=None, help='also write the summary as JSON here')
    ap.add_argument('--progress', dest='progress', action='store_true', default=None, help='progress bar even without a terminal')
    ap.add_argument('--no-progress', dest='progress', action='store_false', help='no progress bar')
    ap.add_argument('--no-overlap', dest='overlap', action='store_false',
                    help="one set at a time (default: the next set's cues are computed while a pair solves)")
    ap.add_argument('--quiet', '-q', action='store_true', help='print only errors')
    add_pipeline_arguments(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.ERROR if args.quiet else logging.WARNING, format='%(levelname)s %(name)s: %(message)s')
    try:
        options = ReplayOptions(topic_map=_parse_topic_map(args.topic_map), sync=args.sync, slop=args.slop,
                                queue_size=args.queue_size, with_points=not args.no_points,
                                with_colour=not args.no_colour, force=args.force, progress=args.progress,
                                max_sets=args.max_sets, prefix=args.prefix,
                                instances_timeout=args.instances_timeout, overlap=args.overlap)
        try:
            stream_config = StreamConfig(max_gap=args.max_gap, points_stride=args.points_stride)
        except ValueError as err:
            raise ReplayError(str(err)) from err
        summary = replay(args.input, args.out, pipeline_config=pipeline_config_from_args(args),
                         stream_config=stream_config, options=options)
    except ReplayError as err:
        print(f'drisf-replay: error: {err}', file=sys.stderr)
        return 2
    if not args.quiet:
        print(summary.report())
    if args.summary_json:
        args.summary_json.parent.mkdir(parents=True, exist_ok=True)
        args.summary_json.write_text(json.dumps(summary.to_json(), indent=1) + '\n')
    if summary.truncated or summary.interrupted or summary.errors:
        if args.quiet:
            print(f'drisf-replay: {len(summary.errors)} error records (see {ERROR_TOPIC})', file=sys.stderr)
        return 130 if summary.interrupted else 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
