"""``drisf-bench spans``: how a node slower than its camera pairs a stream, offline and repeatable.

A node that takes N input periods a pair pairs t0 with a set N sets later (the overload issue's
live case: 30 Hz input, ~2 pairs/s). ``drisf-bench live`` measures that through DDS, where the
span of each pair depends on the machine's moment; this command fixes the span. It plays a
KITTI-odometry-layout sequence as the live client does (``pingpong`` or ``loop``, stamps
``1/rate`` apart), hands every ``span``-th set to the node's own stream processor
(``ros/stream.py``: its pairing, its keep-t0-once rule after a failed ego solve, its odometry),
and compares each pair's ego motion with the sequence's poses.

    drisf-bench spans [--sequence SEQ] [--span 13 17 21] [--sets 600] [--rate 30] [--playback pingpong]
                      [--profile fast] [pipeline options] [--json F]

Per span: processed pairs, those with odometry, ego failures by reason, odometry gaps (a second
failure in a row moves t0 on), how many pairs had a sparse ego motion (and how many solved from the
t1 depth, and from guided matches), the per-pair ego error (p50 / p95 / max, m and deg) and the mean ms a pair (one
process, cues and solve in turn). Pairs whose two sets show the same frame (a ping-pong span
symmetric about the turn) are counted but left out of the errors. A span that shares a factor with
the ping-pong period (2 (frames - 1): 100 sets for s1) revisits the same few pairs: the default
spans are prime to it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from drisf_ros.bench import sequence_folder

COMMAND = 'spans'


def add_parsers(sub: Any) -> None:
    """Register ``spans`` on drisf-bench's subparsers."""
    from drisf_ros import options

    sp = sub.add_parser(COMMAND, help="the node's pairing at a fixed span of sets (a node slower than its input), offline")
    sp.add_argument('--sequence', type=Path, default=None,
                    help='KITTI odometry layout folder (default: the shared s1, <repo>/../shared/data/kitti_odometry/sequences/s1)')
    sp.add_argument('--span', type=int, nargs='+', default=[13, 17, 21], help='sets from one processed set to the next')
    sp.add_argument('--sets', type=int, default=600, help='sets of input played (the pairs are sets // span)')
    sp.add_argument('--rate', type=float, default=30.0, help='input rate (Hz of stamps)')
    sp.add_argument('--playback', choices=('pingpong', 'loop'), default='pingpong', help='as drisf-bench live plays it')
    sp.add_argument('--json', type=Path, default=None, help='also write the records here')
    options.add_arguments(sp, skip=('cue_worker',))


def _quantiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {'p50': float('nan'), 'p95': float('nan'), 'max': float('nan')}
    a = np.asarray(values, dtype=np.float64)
    return {'p50': float(np.median(a)), 'p95': float(np.percentile(a, 95)), 'max': float(a.max())}


def measure(sequence: Path, config: Any, *, span: int, sets: int, rate: float = 30.0,
            playback: str = 'pingpong') -> dict[str, Any]:
    """One span's record (the module docstring lists what it holds)."""
    from drisf_ros.bag.replay_output import output_typestore
    from drisf_ros.bench.live import playback_order
    from drisf_ros.eval import odometry
    from drisf_ros.eval.metrics import rigid_motion_errors
    from drisf_ros.pipeline import SceneFlowPipeline
    from drisf_ros.ros.stream import StreamProcessor

    if span < 1 or sets <= span or not rate > 0:
        msg = f'need --span >= 1, --sets > span and --rate > 0, got {span}, {sets}, {rate}'
        raise ValueError(msg)
    seq = odometry.load_sequence(sequence)
    order = playback_order(len(seq), sets, playback)
    # One process, cues then solve: the pairs, not the overlap of two stages, are measured.
    pipe = SceneFlowPipeline(replace(config, cue_worker='thread'))
    processor = StreamProcessor(pipe, types=output_typestore().types)
    period_ns = round(1e9 / rate)
    pairs: list[dict[str, Any]] = []
    elapsed = []
    try:
        for n in range(0, sets, span):
            frame = replace(seq.frame(order[n]), stamp=n * period_ns / 1e9, sequence=n)
            t0 = processor.t0_stamp_ns
            start = time.perf_counter()
            out = processor.process(frame, stamp_ns=n * period_ns, segment=0, sequence=n)
            if out.kind == 'primed':
                continue
            elapsed.append(time.perf_counter() - start)
            n0 = round(t0 / period_ns)
            k0, k1 = order[n0], order[n]
            result = out.result
            sparse = result.cues.sparse_ego if result is not None else None
            record: dict[str, Any] = {'sets': [n0, n], 'frames': [k0, k1], 'kind': out.kind,
                                      'odometry': bool(result is not None and result.ego.ok),
                                      'reason': result.ego.status.reason if result is not None else out.reason,
                                      'sparse': None if sparse is None else {'ok': sparse.ok, 'reason': sparse.reason,
                                                                             'inliers': sparse.inliers,
                                                                             'reverse': sparse.reverse, 'guided': sparse.guided}}
            if record['odometry'] and k0 != k1:
                truth = np.linalg.inv(seq.poses[k0]) @ seq.poses[k1]
                t_err, r_err = rigid_motion_errors(np.asarray(result.ego.motion), truth)
                record.update(error_m=float(t_err), error_deg=float(r_err), moved_m=float(np.linalg.norm(truth[:3, 3])))
            pairs.append(record)
    finally:
        pipe.close()
    failures = Counter(p['reason'] for p in pairs if not p['odometry'])
    with_sparse = [p['sparse'] for p in pairs if p['sparse'] is not None]
    return {
        'sequence': str(sequence), 'span': span, 'sets': sets, 'rate_hz': rate, 'playback': playback,
        'providers': dict(pipe.providers),
        'pairs': len(pairs), 'with_odometry': sum(p['odometry'] for p in pairs), 'ego_failures': dict(failures),
        'odometry_gaps': int(processor.counters['odometry_gaps']),
        'sparse_ok': sum(s['ok'] for s in with_sparse), 'sparse_reverse': sum(s['ok'] and s['reverse'] for s in with_sparse),
        'sparse_guided': sum(s['ok'] and s['guided'] for s in with_sparse),
        'error_m': _quantiles([p['error_m'] for p in pairs if 'error_m' in p]),
        'error_deg': _quantiles([p['error_deg'] for p in pairs if 'error_deg' in p]),
        'ms_per_pair': float(1e3 * np.mean(elapsed)) if elapsed else float('nan'),
        'per_pair': pairs,
    }


def report(record: dict[str, Any]) -> str:
    fails = ', '.join(f'{k} {v}' for k, v in sorted(record['ego_failures'].items())) or 'none'
    e, d = record['error_m'], record['error_deg']
    return (f"span {record['span']}: {record['with_odometry']} of {record['pairs']} pairs with odometry "
            f"(failures: {fails}; gaps {record['odometry_gaps']}); sparse ego {record['sparse_ok']} "
            f"({record['sparse_reverse']} from the t1 depth, {record['sparse_guided']} from guided matches); error p50 {e['p50']:.3f} / p95 {e['p95']:.3f} / max {e['max']:.3f} m, "
            f"{d['p50']:.3f} / {d['p95']:.3f} / {d['max']:.3f} deg; {record['ms_per_pair']:.0f} ms a pair")


def run(args: argparse.Namespace) -> int:
    from drisf_ros import options
    from drisf_ros.eval.odometry import OdometryError

    sequence = sequence_folder(args.sequence, COMMAND)
    if sequence is None:
        return 2
    config = options.pipeline_config(options.resolve(options.given_values(args)))
    records = []
    print(f'{sequence}: every span-th of {args.sets} sets ({args.playback} at {args.rate:g} Hz) through the stream processor',
          flush=True)
    for span in args.span:
        try:
            record = measure(sequence, config, span=span, sets=args.sets, rate=args.rate, playback=args.playback)
        except (ValueError, OdometryError) as err:
            print(f'drisf-bench spans: {err}', file=sys.stderr)
            return 2
        print(report(record), flush=True)
        records.append(record)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(records, indent=1))
    return 0
