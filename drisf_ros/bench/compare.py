"""``drisf-bench compare``: this checkout's cue and solve stages against another checkout's, pair by
pair, in the same seconds.

On a shared machine whose speed swings by tens of percent from one minute to the next, two runs
of ``drisf-bench stages`` one after the other cannot show a change worth a few percent. Here two
worker processes, one per checkout, each compute the cues of the same ``--pairs`` pairs once and
then time one stage of one pair at a time on one thread, taking turns (the order alternates), so
a slow moment of the machine falls on both alike. Per pair and round, the ratio of the two
times pairs them up; the record gives each checkout's median ms and the median of those ratios.

    git worktree add ../base <commit>
    drisf-bench compare ../base [--pairs 10] [--rounds 8] [--profile fast] [--json F]

The other checkout is any folder holding a ``drisf_ros`` package of this project; its workers
run the same worker code (sent on their command line), so an older commit needs no part of this
command. Options such as ``--profile`` go to both sides as given; one the other checkout does not
know stops its worker with that checkout's message.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from drisf_ros.bench import publish, sequence_folder

COMMAND = 'compare'
STAGES = ('cues', 'solve')

# The worker both checkouts run (as `python -c`): its own drisf_ros on the path, one thread,
# cues of the pairs computed once, then a stage of a pair timed per request.
WORKER = r'''
import json, sys, time
import cv2, torch
from dataclasses import replace
torch.set_num_threads(1)
cv2.setNumThreads(1)
setup = json.loads(sys.argv[1])
try:
    from drisf_ros import options
    from drisf_ros.eval import odometry
    from drisf_ros.pipeline import SceneFlowPipeline
except ImportError as err:
    sys.exit(f"{setup['root'].rstrip('/')} is no whole checkout of drisf_ros: {err}")
try:
    config = options.pipeline_config(options.resolve(setup['options']))
except ValueError as err:
    sys.exit(f'this checkout refuses the options: {err}')
seq = odometry.load_sequence(setup['sequence'])
frames = [seq.frame(k) for k in setup['frames']]
pipe = SceneFlowPipeline(replace(config, cue_worker='thread', torch_threads=1))
pairs = list(zip(frames, frames[1:]))
cues = [pipe.compute_cues(f0, f1, pipe.ego_prior(f0, f1)) for f0, f1 in pairs]
pipe.solve_scene(seq.camera, cues[0])  # the first solve builds what later ones reuse
# An editable install elsewhere may supply a module this checkout lacks: refuse the mixture.
strays = sorted(name for name, m in list(sys.modules.items()) if name.split('.')[0] in ('drisf_ros', 'msg_adapters')
                and getattr(m, '__file__', None) and not m.__file__.startswith(setup['root']))
if strays:
    more = f' and {len(strays) - 3} more' if len(strays) > 3 else ''
    sys.exit(f"{setup['root'].rstrip('/')} is no whole checkout: {', '.join(strays[:3])}{more} came from elsewhere")
print('ready', flush=True)
for line in sys.stdin:
    stage, k = line.split()
    k = int(k)
    t = time.perf_counter()
    if stage == 'solve':
        pipe.solve_scene(seq.camera, cues[k])
    else:
        pipe.compute_cues(*pairs[k], pipe.ego_prior(*pairs[k]))
    print(f'{(time.perf_counter() - t) * 1e3:.4f}', flush=True)
pipe.close()
'''


class CompareError(RuntimeError):
    """A checkout that cannot be compared, or a worker that stopped; the message says which."""


def add_parsers(sub: Any) -> None:
    """Register ``compare`` on drisf-bench's subparsers."""
    from drisf_ros import options

    sp = sub.add_parser(COMMAND, help="this checkout's cue and solve stages against another checkout's, pair by pair")
    sp.add_argument('baseline', type=Path, help='the other checkout: a folder with a drisf_ros package (e.g. a git worktree)')
    sp.add_argument('--sequence', type=Path, default=None,
                    help='KITTI odometry layout folder (default: the shared s1, <repo>/../shared/data/kitti_odometry/sequences/s1)')
    sp.add_argument('--pairs', type=int, default=10, help='consecutive pairs to time')
    sp.add_argument('--rounds', type=int, default=8, help='times each stage of each pair is timed on each side')
    sp.add_argument('--stages', nargs='+', choices=STAGES, default=list(STAGES), help='the stages to compare')
    sp.add_argument('--json', type=Path, default=None, help='also write the record here')
    options.add_arguments(sp, skip=('cue_worker',))


def this_checkout() -> Path:
    """The folder holding the drisf_ros package this command runs from."""
    return Path(__file__).resolve().parents[2]


def _checkout(path: Path) -> Path:
    root = path.expanduser().resolve()
    if not (root / 'drisf_ros' / '__init__.py').is_file():
        msg = f'{path} holds no drisf_ros package (give the root of a checkout, e.g. one made by git worktree add)'
        raise CompareError(msg)
    return root


class _Worker:
    """One checkout's worker process (see WORKER)."""

    def __init__(self, root: Path, setup: dict[str, Any]) -> None:
        self.root = root
        env = dict(os.environ, PYTHONPATH=str(root))
        mine = json.dumps(setup | {'root': str(root) + os.sep})
        # Its stderr to a file: a pipe nobody reads until the end would stall a chatty worker.
        self.errors = tempfile.TemporaryFile(mode='w+')
        self.proc = subprocess.Popen([sys.executable, '-c', WORKER, mine], cwd=root, env=env, text=True,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.errors)

    def _line(self) -> str:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            self.proc.wait()
            self.errors.seek(0)
            tail = '\n'.join(self.errors.read().strip().splitlines()[-5:])
            msg = f'the worker of {self.root} stopped (exit {self.proc.returncode}): {tail}'
            raise CompareError(msg)
        return line.strip()

    def wait_ready(self) -> None:
        while self._line() != 'ready':
            pass

    def time(self, stage: str, pair: int) -> float:
        assert self.proc.stdin is not None
        self.proc.stdin.write(f'{stage} {pair}\n')
        self.proc.stdin.flush()
        return float(self._line())

    def close(self) -> None:
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self.errors.close()


def summarise(this: list[list[float]], other: list[list[float]]) -> dict[str, Any]:
    """One stage's times (per pair, per round; ms) on this and the other checkout -> each side's
    median over the pairs of its per-pair medians and minima, and the paired ratio this / other:
    per pair the median over the rounds of the ratio of the two times taken in one turn, then the
    median (and quartiles) of those over the pairs."""
    per_pair = [statistics.median(a / b for a, b in zip(mine, theirs)) for mine, theirs in zip(this, other)]
    quartiles = statistics.quantiles(per_pair, n=4) if len(per_pair) > 1 else [per_pair[0]] * 3
    side = lambda times: {'median_ms': statistics.median(statistics.median(t) for t in times),  # noqa: E731
                          'min_ms': statistics.median(min(t) for t in times)}
    return {'this': side(this), 'other': side(other), 'ratio': statistics.median(per_pair),
            'ratio_quartiles': [quartiles[0], quartiles[2]], 'ratio_per_pair': per_pair}


def measure(baseline: Path, sequence: Path, given: dict[str, Any], *, pairs: int, rounds: int,
            stages: tuple[str, ...] = STAGES, progress: Any = None) -> dict[str, Any]:
    """The record ``drisf-bench compare`` prints (see the module docstring)."""
    from drisf_ros.eval import odometry

    if pairs < 1 or rounds < 1:
        msg = f'need --pairs and --rounds of at least 1, got {pairs} and {rounds}'
        raise ValueError(msg)
    roots = (this_checkout(), _checkout(baseline))
    seq = odometry.load_sequence(sequence)
    frames = list(range(min(pairs + 1, len(seq))))
    if len(frames) < 2:
        msg = f'{sequence}: {len(seq)} frames give no pair'
        raise ValueError(msg)
    setup = {'sequence': str(sequence), 'frames': frames, 'options': given}
    workers = [_Worker(root, setup) for root in roots]
    times = {s: ([[] for _ in frames[1:]], [[] for _ in frames[1:]]) for s in stages}
    try:
        for w in workers:
            w.wait_ready()
        for r in range(rounds):
            for k in range(len(frames) - 1):
                for stage in stages:
                    # Who goes first alternates, so neither side always meets the other's caches.
                    order = (0, 1) if (r + k) % 2 == 0 else (1, 0)
                    for side in order:
                        times[stage][side][k].append(workers[side].time(stage, k))
            if progress is not None:
                progress(r + 1, rounds)
    finally:
        for w in workers:
            w.close()
    return {'this': str(roots[0]), 'other': str(roots[1]), 'sequence': str(sequence), 'pairs': len(frames) - 1,
            'rounds': rounds, 'options': given, 'threads': 1,
            'stages': {s: summarise(*times[s]) for s in stages},
            'times_ms': {s: {'this': times[s][0], 'other': times[s][1]} for s in stages}}


def report(record: dict[str, Any]) -> str:
    lines = [f"{record['this']} (this) against {record['other']} (other): {record['pairs']} pairs of {record['sequence']}, "
             f"{record['rounds']} rounds, one thread, turns taken pair by pair"]
    for stage, s in record['stages'].items():
        low, high = s['ratio_quartiles']
        lines.append(f"{stage} stage, ms a pair (median; per-pair best): this {s['this']['median_ms']:.1f} "
                     f"({s['this']['min_ms']:.1f}), other {s['other']['median_ms']:.1f} ({s['other']['min_ms']:.1f}); "
                     f"this / other {s['ratio']:.3f} (pairs' quartiles {low:.3f}-{high:.3f})")
    return '\n'.join(lines)


def run(args: argparse.Namespace) -> int:
    from drisf_ros import options
    from drisf_ros.eval.odometry import OdometryError

    sequence = sequence_folder(args.sequence, COMMAND)
    if sequence is None:
        return 2
    given = options.given_values(args)
    try:
        options.resolve(given)
        record = measure(args.baseline, sequence, given, pairs=args.pairs, rounds=args.rounds, stages=tuple(args.stages),
                         progress=lambda done, total: print(f'round {done} of {total}', file=sys.stderr, flush=True))
    except (ValueError, OdometryError, CompareError) as err:
        print(f'drisf-bench compare: {err}', file=sys.stderr)
        return 2
    return publish(report(record), record, args.json)
