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
``/drisf/instances_colour``, ``/drisf/disparity_colour``, ``/drisf/camera_info``, ``/drisf/status`` (every set's status), ``/drisf/objects``,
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

The code is split along its jobs: ``replay_options`` (ReplayOptions, ReplayError),
``replay_topics`` (which input topic plays which role), ``replay_loop`` (the set loop),
``replay_output`` (what goes into the output bag), ``replay_cli`` (the command line) and
``summary`` (records, summary, report). This module holds the entry points, ``replay()`` and
``main()``, and re-exports the names the others offer.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from drisf_ros import options as pipeline_options  # (replay() has a parameter named options)
from drisf_ros.bag.io import BagError, BagReader, looks_like_bag
from drisf_ros.bag.replay_cli import (
    add_pipeline_arguments,
    build_parser,
    options_from_args,
    pipeline_config_from_args,
    stream_config_from_args,
)
from drisf_ros.bag.replay_loop import run_sets
from drisf_ros.bag.replay_options import OUTPUT_PREFIX, ReplayError, ReplayOptions
from drisf_ros.bag.replay_output import ReplayOutput, open_output_bag, output_typestore
from drisf_ros.bag.replay_topics import DEFAULT_SUFFIXES, GT_POSE_TOPIC, ROLES, TopicRoles, find_topics
from drisf_ros.bag.summary import ERROR_TOPIC, ReplaySummary, SetRecord, camera_trajectory
from drisf_ros.bag.window import WindowedWriter
from drisf_ros.cues.base import CueError
from drisf_ros.ros.config import StreamConfig, Topics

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
    'add_pipeline_arguments',
    'pipeline_config_from_args',
    'main',
]

_parser = build_parser  # the name tests and older callers use


def replay(input_path: str | Path, output_path: str | Path, *, pipeline_config: Any = None,
           stream_config: StreamConfig | None = None, options: ReplayOptions | None = None,
           pipeline: Any = None, log: Callable[[str], None] | None = None) -> ReplaySummary:
    """Replay ``input_path`` into a new mcap bag ``output_path`` (see the module doc).

    ``pipeline``: an existing SceneFlowPipeline (else one is built from ``pipeline_config``).
    Raises ReplayError when it cannot start; per-set problems become error records.
    """
    options = options or ReplayOptions()
    stream_config = stream_config or StreamConfig()
    log = log or (lambda text: print(text, file=sys.stderr))
    input_path, output_path = Path(input_path), Path(output_path)
    wall0 = time.perf_counter()
    _check_paths(input_path, output_path, options)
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
        built = pipeline is None
        if pipeline is None:
            pipeline = _build_pipeline(pipeline_config, roles)
        summary.providers = dict(pipeline.providers)
        writer = open_output_bag(output_path, overwrite=options.force)
        try:
            bag = WindowedWriter(writer, options.window) if options.window is not None else writer  # a chunk
            output = ReplayOutput(bag, Topics(prefix=options.prefix), summary)
            if hasattr(pipeline, 'start_workers'):
                # The cue process (~1.5 s to import and build its providers) is ready before the
                # first message is read, as the node's is: otherwise the first pairs wait for it
                # inside the timed stream, and the first pair's cues are computed in this process.
                pipeline.start_workers()
            run_sets(reader, output, roles, pipeline, stream_config, options, summary)
        finally:
            if built:
                pipeline.close()  # its cue process
            writer.close()
            if summary.first_read_at is not None:
                summary.stream_s = time.perf_counter() - summary.first_read_at
            summary.written = dict(writer.counts)
            summary.largest_message = writer.largest_message
    finally:
        reader.close()
    summary.wall_s = time.perf_counter() - wall0
    return summary


def _check_paths(input_path: Path, output_path: Path, options: ReplayOptions) -> None:
    """ReplayError unless the input exists and the output may be written (and the sync policy is known)."""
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


def _build_pipeline(pipeline_config: Any, roles: TopicRoles) -> Any:
    """The SceneFlowPipeline of ``pipeline_config`` (None: the default profile); with an instances
    topic, external masks replace the proposals."""
    from drisf_ros.pipeline import SceneFlowPipeline

    cfg = pipeline_config or pipeline_options.pipeline_config(pipeline_options.resolve({}))  # the default profile
    if roles.instances:
        cfg = cfg.with_external_instances()
    try:
        return SceneFlowPipeline(cfg)
    except (CueError, ValueError, RuntimeError, KeyError) as err:
        msg = f'cannot build the pipeline ({cfg.stereo}/{cfg.flow}/{cfg.instances} on {cfg.device}): {err}'
        raise ReplayError(msg) from err


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.ERROR if args.quiet else logging.WARNING, format='%(levelname)s %(name)s: %(message)s')
    try:
        options = options_from_args(args)
        stream_config = stream_config_from_args(args)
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
