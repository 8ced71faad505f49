"""The ``drisf-replay`` command line: its parser, and the replay's, stream's and pipeline's
settings read from the parsed arguments (``drisf_ros.bag.replay.main`` runs them)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from drisf_ros import options as pipeline_options
from drisf_ros.bag.replay_options import OUTPUT_PREFIX, ReplayError, ReplayOptions
from drisf_ros.bag.replay_topics import parse_topic_map
from drisf_ros.bag.summary import ERROR_TOPIC
from drisf_ros.ros.config import StreamConfig

__all__ = ['DESCRIPTION', 'add_pipeline_arguments', 'add_stream_arguments', 'build_parser', 'options_from_args', 'pipeline_config_from_args',
           'stream_config_from_args']

DESCRIPTION = 'drisf-replay: run the scene-flow pipeline over a bag, bag in, bag out.'


def add_pipeline_arguments(ap: argparse.ArgumentParser) -> None:
    """The pipeline options shared by drisf-replay and drisf-demo."""
    g = ap.add_argument_group('pipeline (drisf_ros.options: the node parameters as --flags)')
    pipeline_options.add_arguments(g)


def add_stream_arguments(ap: argparse.ArgumentParser) -> None:
    """The flags of how a bag is read and written, shared by drisf-replay and drisf-fleet."""
    ap.add_argument('--topic-map', action='append', default=[], metavar='ROLE=TOPIC[,ROLE=TOPIC...]',
                    help=('name input topics (repeatable, or comma-separated); roles: left_image, right_image, '
                          'left_info, right_info, instances, gt_pose'))
    ap.add_argument('--sync', choices=('exact', 'approximate'), default='exact', help='synchroniser policy (as the node)')
    ap.add_argument('--slop', type=float, default=0.01, help='approximate sync slop (s)')
    ap.add_argument('--max-gap', type=float, default=1.0, help='largest stamp gap (s) between consecutive input sets; a longer one resets the pair')
    ap.add_argument('--no-points', action='store_true', help='do not write /drisf/points (the largest output)')
    ap.add_argument('--points-stride', type=int, default=1, help='keep every n-th row/column in /drisf/points')
    ap.add_argument('--no-colour', action='store_true', help='do not write the rgb8 pictures (/drisf/scene_flow_colour, flow_colour, instances_colour, disparity_colour)')
    ap.add_argument('--progress', dest='progress', action='store_true', default=None, help='progress bar even without a terminal')
    ap.add_argument('--no-progress', dest='progress', action='store_false', help='no progress bar')
    ap.add_argument('--no-overlap', dest='overlap', action='store_false',
                    help="one set at a time (default: the next two pairs' cues are computed while a pair solves)")
    ap.add_argument('--quiet', '-q', action='store_true', help='print only errors')


def pipeline_config_from_args(args: argparse.Namespace) -> Any:
    """The PipelineConfig the pipeline flags ask for (profile, then explicit flags, over the defaults)."""
    try:
        return pipeline_options.pipeline_config(pipeline_options.resolve(pipeline_options.given_values(args)))
    except ValueError as err:
        raise ReplayError(str(err)) from err


def options_from_args(args: argparse.Namespace) -> ReplayOptions:
    """The ReplayOptions the replay's own flags ask for."""
    return ReplayOptions(topic_map=parse_topic_map(args.topic_map), sync=args.sync, slop=args.slop,
                         queue_size=args.queue_size, with_points=not args.no_points,
                         with_colour=not args.no_colour, force=args.force, progress=args.progress,
                         max_sets=args.max_sets, prefix=args.prefix,
                         instances_timeout=args.instances_timeout, overlap=args.overlap)


def stream_config_from_args(args: argparse.Namespace) -> StreamConfig:
    """The StreamConfig of ``--max-gap`` and ``--points-stride`` (the rest: the node's defaults)."""
    try:
        return StreamConfig(max_gap=args.max_gap, points_stride=args.points_stride)
    except ValueError as err:
        raise ReplayError(str(err)) from err


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='drisf-replay', description=DESCRIPTION,
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=f'Error records: diagnostic_msgs/DiagnosticStatus on {ERROR_TOPIC}. '
                                        'Exit status 0 all processed, 1 error records or truncated input, 2 could not run.')
    ap.add_argument('input', type=Path, help='input bag: rosbag2 folder, .mcap, .db3 or ROS 1 .bag')
    ap.add_argument('--out', '-o', type=Path, required=True, help='output rosbag2 mcap folder (must not exist)')
    ap.add_argument('--force', action='store_true', help='replace an existing output bag')
    add_stream_arguments(ap)
    ap.add_argument('--queue-size', type=int, default=100, help='synchroniser queue per input (sets)')
    ap.add_argument('--instances-timeout', type=float, default=0.2,
                    help='s of log time a set waits for its instances mask (as the node parameter)')
    ap.add_argument('--max-sets', type=int, default=None, help='stop after this many stereo sets')
    ap.add_argument('--prefix', default=OUTPUT_PREFIX, help=f'output topic namespace (default {OUTPUT_PREFIX}; the node publishes under /drisf_node)')
    ap.add_argument('--summary-json', type=Path, default=None, help='also write the summary as JSON here')
    add_pipeline_arguments(ap)
    return ap
