"""``drisf-bench stages``: each stage's cost on one thread, on a real sequence, with CPU time beside
wall time.

The replay's and the node's pairs/s vary by +-20 % between back-to-back runs on a shared 2-core
machine (two stages, two processes, bag I/O): a change worth 5 % of a stage cannot be seen there.
This command computes the cues of ``--pairs`` pairs of a KITTI-odometry-layout sequence one at a
time on one thread (torch and OpenCV, as in the cue process), then solves each pair ``--repeats`` times (rounds over all pairs, so a slow
moment of the machine hits every pair alike), and reports per stage the median over the pairs of
the median over the repeats, wall and process CPU milliseconds.

    drisf-bench stages [--sequence SEQ] [--pairs 10] [--repeats 3] [--stride 1] [--profile fast] [--json F]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from drisf_ros.bench import publish, sequence_folder

COMMAND = 'stages'
# The cue stage's parts as the pipeline times them (Cues.timings_ms), in the order they run.
CUE_PARTS = ('stereo', 'matches', 'sparse_ego', 'flow_prior', 'flow', 'instances', 'solve_inputs')


def add_parsers(sub: Any) -> None:
    """Register ``stages`` on drisf-bench's subparsers."""
    from drisf_ros import options

    sp = sub.add_parser(COMMAND, help='per-stage wall and CPU time on one thread over a real sequence')
    sp.add_argument('--sequence', type=Path, default=None,
                    help='KITTI odometry layout folder (default: the shared s1, <repo>/../shared/data/kitti_odometry/sequences/s1)')
    sp.add_argument('--pairs', type=int, default=10, help='pairs to time (consecutive frames, or --stride apart)')
    sp.add_argument('--repeats', type=int, default=3, help='solves of each pair (rounds over all pairs)')
    sp.add_argument('--stride', type=int, default=1, help='pair every stride-th frame (a node that skips sets)')
    sp.add_argument('--json', type=Path, default=None, help='also write the record here')
    options.add_arguments(sp, skip=('cue_worker',))


def _median(values: list[float]) -> float:
    return float(statistics.median(values)) if values else float('nan')


def measure(sequence: Path, config: Any, *, pairs: int, repeats: int, stride: int = 1) -> dict[str, Any]:
    """The record ``drisf-bench stages`` prints (see the module docstring)."""
    from drisf_ros.eval import odometry
    from drisf_ros.pipeline import SceneFlowPipeline

    if pairs < 1 or repeats < 1 or stride < 1:
        msg = f'need --pairs, --repeats and --stride of at least 1, got {pairs}, {repeats}, {stride}'
        raise ValueError(msg)
    seq = odometry.load_sequence(sequence)
    used = list(range(0, len(seq), stride))[: pairs + 1]
    if len(used) < 2:
        msg = f'{sequence}: {len(seq)} frames give no pair at stride {stride}'
        raise ValueError(msg)
    import cv2

    pipe = SceneFlowPipeline(replace(config, cue_worker='thread', torch_threads=1))
    # OpenCV on one thread too, as in the cue process (its SGBM would otherwise split each map
    # over the cores: half the wall time, the same CPU). The CPU column counts what still runs
    # beside the stage's thread: DIS's backward pass, and the sparse matcher of a pair that skips sets.
    cv2_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        frames = [seq.frame(k) for k in used]
        cues, cue_wall, cue_cpu = [], [], []
        for f0, f1 in zip(frames, frames[1:]):
            t, cpu = time.perf_counter(), time.process_time()
            cues.append(pipe.compute_cues(f0, f1, pipe.ego_prior(f0, f1)))
            cue_wall.append((time.perf_counter() - t) * 1e3)
            cue_cpu.append((time.process_time() - cpu) * 1e3)
        pipe.solve_scene(seq.camera, cues[0])  # the first solve builds what later ones reuse
        wall: list[list[float]] = [[] for _ in cues]
        cpu_ms: list[list[float]] = [[] for _ in cues]
        parts: list[dict[str, list[float]]] = [{} for _ in cues]
        for _ in range(repeats):
            for i, c in enumerate(cues):
                t, cpu = time.perf_counter(), time.process_time()
                scene = pipe.solve_scene(seq.camera, c)
                wall[i].append((time.perf_counter() - t) * 1e3)
                cpu_ms[i].append((time.process_time() - cpu) * 1e3)
                for k, v in scene.timings_ms.items():
                    parts[i].setdefault(k, []).append(v)
    finally:
        pipe.close()
        cv2.setNumThreads(cv2_threads)
    cue_stage = {k: _median([c.timings_ms[k] for c in cues if k in c.timings_ms]) for k in CUE_PARTS
                 if any(k in c.timings_ms for c in cues)}
    solve = {'wall': _median([_median(w) for w in wall]), 'cpu': _median([_median(c) for c in cpu_ms])}
    for k in sorted({k for p in parts for k in p}):
        solve[k] = _median([_median(p[k]) for p in parts if k in p])
    return {
        'sequence': str(sequence), 'frames': [seq.left[k].name for k in used], 'pairs': len(cues), 'repeats': repeats,
        'stride': stride, 'providers': dict(pipe.providers), 'threads': 1,
        'cue_ms': cue_stage | {'total_wall': _median(cue_wall), 'total_cpu': _median(cue_cpu)},
        'solve_ms': solve,
        'per_pair': [{'cue_ms': dict(c.timings_ms), 'solve_wall_ms': w, 'solve_cpu_ms': p} for c, w, p in zip(cues, wall, cpu_ms)],
    }


def report(record: dict[str, Any]) -> str:
    cue, solve = record['cue_ms'], record['solve_ms']
    lines = [f"{record['sequence']}: {record['pairs']} pairs (stride {record['stride']}), {record['repeats']} solves each, "
             f"one thread; providers " + ', '.join(f'{k}={v}' for k, v in record['providers'].items()),
             'cue stage, median ms a pair: ' + ' / '.join(f'{k} {v:.0f}' for k, v in cue.items() if not k.startswith('total'))
             + f" (whole stage: wall {cue['total_wall']:.0f}, CPU {cue['total_cpu']:.0f})",
             f"solve stage, median ms a pair: wall {solve['wall']:.0f}, CPU {solve['cpu']:.0f}"
             + ''.join(f'; {k} {v:.0f}' for k, v in solve.items() if k not in ('wall', 'cpu'))]
    return '\n'.join(lines)


def run(args: argparse.Namespace) -> int:
    from drisf_ros import options

    sequence = sequence_folder(args.sequence, COMMAND)
    if sequence is None:
        return 2
    from drisf_ros.eval.odometry import OdometryError

    config = options.pipeline_config(options.resolve(options.given_values(args)))
    try:
        record = measure(sequence, config, pairs=args.pairs, repeats=args.repeats, stride=args.stride)
    except (ValueError, OdometryError) as err:
        print(f'drisf-bench stages: {err}', file=sys.stderr)
        return 2
    return publish(report(record), record, args.json)
