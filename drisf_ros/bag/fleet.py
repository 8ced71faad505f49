"""``drisf-fleet``: replay many bags on a Ray cluster, long ones in chunks, with the replay's own code.

    drisf-fleet BAG_OR_FOLDER... | --manifest FILE  --out DIR [--address ADDR] [--chunk-pairs N] [pipeline options]

Inputs: a bag file (.mcap, .db3, .bag) or a folder with ``metadata.yaml`` is one bag; other
folders are searched for bags. ``--address`` joins an existing Ray cluster (``auto``, or
``HOST:PORT``); by default a local one is started with this machine's cores (``--num-cpus``),
without the dashboard, bound to 127.0.0.1; usage statistics are off (``RAY_USAGE_STATS_ENABLED=0``).
On a cluster, every node needs drisf_ros installed and ``DIR`` (and the inputs) on a shared
filesystem: the workers write the bags themselves, only summaries travel through Ray.

Output: ``DIR/<bag path relative to the bags' common root>/`` holds the merged output in
``drisf-replay --out`` form, or ``error.json`` (input, reason) for a bag that failed;
``DIR/summary.json`` and ``DIR/report.md``; ``DIR/.fleet/`` the state a rerun resumes from (the
chunk outputs while a bag is in work, and each finished bag's record and full replay summary).

A bag with more than ``--chunk-pairs`` pairs is split (drisf_ros.bag.fleet_plan); each chunk is
a Ray task (retried where its worker dies, ``--max-retries``) that runs drisf_ros.bag.replay over
its window; the merge (drisf_ros.bag.fleet_merge) recomposes the odometry into one trajectory.
A rerun skips a bag whose output is complete and verified (it opens, its message counts are those
recorded), and after an interrupted run each finished chunk, for the same fingerprint: input
(path, sizes, mtimes), configuration, package version (with the git commit of a checkout;
uncommitted edits are not seen) and weights (sha256 of the checkpoints the options may load);
the summary says what was skipped and why, and why the others were redone.

Exit status: 0 every bag replayed without error records; 2 some bags failed or have error
records; 1 bad arguments or the cluster could not be used; 130 interrupted (Ctrl-C: the chunks
and bags finished so far are kept, the same command resumes).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from drisf_ros import options as pipeline_options
from drisf_ros.bag import fleet_plan as plan
from drisf_ros.bag.fleet_plan import BagJob, FleetError
from drisf_ros.bag.fleet_report import bag_entry, write_outputs
from drisf_ros.bag.replay_cli import add_pipeline_arguments, add_stream_arguments, stream_config_from_args
from drisf_ros.progress import progress_bar

__all__ = ['main', 'run']

DEFAULT_CHUNK_PAIRS = 300
# How often (s) the wait for the tasks looks for a Ctrl-C.
POLL_S = 0.2


class _CtrlC:
    """While the tasks run, SIGINT only sets ``requested``; the wait loop checks it between Ray
    calls. (A KeyboardInterrupt raised inside ``ray.get`` can come out as a failed task, which
    would mark its bag failed and the run as finished with errors instead of interrupted.) The
    handler it replaced is restored on exit; off the main thread it installs nothing."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: Any = None

    def __enter__(self) -> '_CtrlC':
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum: int, frame: Any) -> None:
        self.requested = True

    def __exit__(self, *exc: object) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='drisf-fleet', description=__doc__.split('\n\n')[0].replace('``', ''),
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog='Exit status 0 all bags clean, 2 some bags failed or have error records, 1 could not run.')
    ap.add_argument('inputs', type=Path, nargs='*', help='bags (rosbag2 folder, .mcap, .db3, .bag) or folders to search')
    ap.add_argument('--manifest', type=Path, action='append', default=[], help='a file with one bag path per line')
    ap.add_argument('--out', '-o', type=Path, required=True, help='output folder')
    ap.add_argument('--address', default=None, help='an existing Ray cluster (auto, or HOST:PORT); default: a local one')
    ap.add_argument('--num-cpus', type=int, default=None, help='CPUs of the local cluster (default: this machine\'s cores)')
    ap.add_argument('--cpus-per-task', type=int, default=1, help='CPUs per chunk (torch threads: one fewer, at least 1)')
    ap.add_argument('--gpus-per-task', type=float, default=None, help='GPUs per chunk (default: 1 where the cluster has GPUs)')
    ap.add_argument('--chunk-pairs', type=int, default=DEFAULT_CHUNK_PAIRS, help=f'pairs per chunk (default {DEFAULT_CHUNK_PAIRS})')
    ap.add_argument('--max-retries', type=int, default=3, help='retries of a task whose worker died (default 3)')
    add_stream_arguments(ap)  # as drisf-replay, applied to every chunk
    add_pipeline_arguments(ap)
    return ap


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    """Everything about the configuration that changes an output (the fingerprint's 'configuration')."""
    from drisf_ros.bag.replay_options import ReplayError
    from drisf_ros.bag.replay_topics import parse_topic_map

    if args.chunk_pairs < 1 or args.cpus_per_task < 1 or args.max_retries < 0:
        msg = '--chunk-pairs and --cpus-per-task must be >= 1, --max-retries >= 0'
        raise FleetError(msg)
    try:
        values = pipeline_options.resolve(pipeline_options.given_values(args))
        topic_map = parse_topic_map(args.topic_map)
        stream = stream_config_from_args(args)  # its checks (--points-stride 0 is a usage error here, not in a chunk)
    except (ValueError, ReplayError) as err:
        raise FleetError(str(err)) from err
    return {
        'options': values,
        'replay': {'topic_map': topic_map, 'sync': args.sync, 'slop': args.slop, 'with_points': not args.no_points,
                   'with_colour': not args.no_colour,
                   'overlap': args.overlap},
        'stream': {'max_gap': stream.max_gap, 'points_stride': stream.points_stride},
        'chunk_pairs': args.chunk_pairs,
    }


class _Run:
    """One drisf-fleet run: the jobs, what Ray is doing for them, and what came back."""

    def __init__(self, args: argparse.Namespace, settings: dict[str, Any], jobs: list[BagJob]) -> None:
        self.args, self.settings, self.jobs = args, settings, jobs
        self.common = {'configuration': settings, 'version': plan.package_version(),
                       'weights': plan.weights_fingerprint(settings['options'])}
        self.entries: dict[str, dict[str, Any]] = {}  # rel -> the summary's entry for the bag
        self.chunk_results: dict[str, dict[int, dict[str, Any]]] = {}
        self.chunks: dict[str, list[plan.Chunk]] = {}
        self.plans: dict[str, dict[str, Any]] = {}
        self.pending: dict[Any, tuple[str, str, int]] = {}  # ObjectRef -> (kind, rel, chunk index)
        self.workers: dict[str, dict[str, float]] = {}
        self.failed: set[str] = set()
        self.wall_s = 0.0

    def parts(self, job: BagJob) -> dict[str, Any]:
        return {'input': plan.input_identity(job.input), **self.common}

    # ------------------------------------------------------------ resume

    def resumable(self, job: BagJob) -> tuple[bool, str]:
        """Whether the bag's output is complete and verified for this fingerprint; why (not)."""
        record = job.state / 'done.json'
        if not record.is_file():
            return False, 'no finished output'
        done = json.loads(record.read_text())
        parts = self.parts(job)
        if done.get('fingerprint') != plan.fingerprint(parts):
            changed = [k for k in parts if plan.fingerprint({k: parts[k]}) != plan.fingerprint({k: done['parts'].get(k)})]
            detail = _changed_options(done['parts'], parts) if changed == ['configuration'] else ''
            return False, f'{", ".join(changed) or "fingerprint"} changed{detail}: redone'
        if not _verified(job.output, done['entry'].get('written', {})):
            return False, 'the output is missing or incomplete: redone'
        return True, 'complete and verified for the same input, configuration, package version and weights'

    # ------------------------------------------------------------ Ray

    def triage(self) -> list[tuple[BagJob, str]]:
        """Skip the bags that are done (their recorded entry), fail those whose output path holds
        something else; the bags to replay, with why."""
        todo = []
        for job in self.jobs:
            ok, why = self.resumable(job)
            if ok:
                entry = json.loads((job.state / 'done.json').read_text())['entry']
                self.entries[job.rel] = {**entry, 'skipped': why}
            elif not _clear_output(job.output):
                self.fail(job, f'{job.output} exists and is not a drisf-fleet output (a bag or an error.json); not replacing it',
                          kind='output in the way')
            else:
                todo.append((job, why))
        return todo

    def submit(self, todo: list[tuple[BagJob, str]], tasks: dict[str, Any]) -> None:
        for job, why in todo:
            self.entries[job.rel] = {'input': str(job.input), 'output': str(job.output), 'redone': why}
            ref = tasks['plan'].remote(str(job.input), self.settings['replay']['topic_map'])
            self.pending[ref] = ('plan', job.rel, -1)

    def wait(self, ray: Any, tasks: dict[str, Any], ctrl_c: _CtrlC) -> None:
        """Collect the tasks' results as they come; KeyboardInterrupt once ``ctrl_c`` is requested."""
        by_rel = {j.rel: j for j in self.jobs}
        bar = progress_bar(0, 'fleet', enabled=False if self.args.quiet else self.args.progress)
        try:
            while self.pending:
                if ctrl_c.requested:
                    raise KeyboardInterrupt
                ready, _ = ray.wait(list(self.pending), num_returns=1, timeout=POLL_S)
                if not ready:
                    continue
                kind, rel, index = self.pending.pop(ready[0])
                try:
                    result = ray.get(ready[0])
                except Exception as err:  # noqa: BLE001 - a task error (or retries spent) fails its bag, not the run
                    if ctrl_c.requested:  # the interrupt's doing, not the bag's
                        raise KeyboardInterrupt from err
                    self.fail(by_rel[rel], f'{kind} task failed: {type(err).__name__}: {_first_line(err)}',
                              kind=f'{kind} task failed ({type(err).__name__})')
                    continue
                job = by_rel[rel]
                if kind == 'plan':
                    self.planned(job, result, ray, tasks, bar)
                elif kind == 'chunk':
                    self.chunk_done(job, index, result, tasks, bar)
                else:
                    self.entries[rel] = {**self.entries[rel], **result}
        finally:
            bar.close()

    def planned(self, job: BagJob, result: dict[str, Any], ray: Any, tasks: dict[str, Any], bar: Any) -> None:
        if 'error' in result:
            self.fail(job, result['error'], kind='cannot be replayed')
            return
        self.plans[job.rel] = result
        chunks = plan.chunks_of(result['log_times'], result['stamps'], self.settings['chunk_pairs'])
        self.chunks[job.rel], self.chunk_results[job.rel] = chunks, {}
        bar.total = (bar.total or 0) + max(0, len(result['log_times']) - 1)
        bar.refresh()
        for c in chunks:
            stored = self.stored_chunk(job, c)
            if stored is not None:
                self.chunk_results[job.rel][c.index] = {**stored, 'reused': True}
                bar.update(stored['pairs'])
                continue
            spec = self.chunk_spec(job, c, external=result['topics'].get('instances') is not None)
            Path(spec['attempts']).unlink(missing_ok=True)
            self.pending[tasks['chunk'].remote(spec)] = ('chunk', job.rel, c.index)
        self.maybe_merge(job, tasks)

    def chunk_print(self, job: BagJob, c: plan.Chunk) -> str:
        return plan.fingerprint({**self.parts(job), 'chunk': c.to_json()})

    def stored_chunk(self, job: BagJob, c: plan.Chunk) -> dict[str, Any] | None:
        """The result of a chunk an interrupted run finished, when complete and verified for this fingerprint."""
        record = job.state / f'chunk-{c.index:04d}.json'
        if not record.is_file():
            return None
        stored = json.loads(record.read_text())
        if stored.get('fingerprint') != self.chunk_print(job, c):
            return None
        return stored['result'] if _verified(job.state / f'chunk-{c.index:04d}', stored['result']['written']) else None

    def chunk_spec(self, job: BagJob, c: plan.Chunk, *, external: bool) -> dict[str, Any]:
        s = self.settings
        return {'input': str(job.input), 'output': str(job.state / f'chunk-{c.index:04d}'),
                'attempts': str(job.state / f'chunk-{c.index:04d}.attempts'),
                'window': c.to_json()['window'], 'values': s['options'], 'replay': s['replay'], 'stream': s['stream'],
                'external_instances': external, 'torch_threads': max(1, self.args.cpus_per_task - 1)}

    def chunk_done(self, job: BagJob, index: int, result: dict[str, Any], tasks: dict[str, Any], bar: Any) -> None:
        if 'error' in result:
            self.fail(job, f'chunk {index}: {result["error"]}', kind='chunk replay refused')
            return
        w = self.workers.setdefault(result['worker'], {'pairs': 0, 'busy_s': 0.0, 'chunks': 0})
        w['pairs'] += result['pairs']
        w['busy_s'] += result['task_s']
        w['chunks'] += 1
        bar.update(result['pairs'])
        results = self.chunk_results.get(job.rel)
        if results is None:
            return  # the bag failed already
        results[index] = result
        chunk = self.chunks[job.rel][index]
        record = {'fingerprint': self.chunk_print(job, chunk), 'result': result}
        (job.state / f'chunk-{index:04d}.json').write_text(json.dumps(record, default=str) + '\n')
        self.maybe_merge(job, tasks)

    def maybe_merge(self, job: BagJob, tasks: dict[str, Any]) -> None:
        """Once every chunk of the bag is done, its merge task."""
        results = self.chunk_results.get(job.rel)
        if results is None or len(results) < len(self.chunks[job.rel]):
            return
        chunks = [c.to_json() for c in self.chunks[job.rel]]
        spec = {'input': str(job.input), 'output': str(job.output), 'state': str(job.state), 'chunks': chunks,
                'results': [results[c.index] for c in self.chunks[job.rel]], 'plan': self.plans[job.rel],
                'parts': self.parts(job)}
        self.pending[tasks['merge'].remote(spec)] = ('merge', job.rel, -1)

    def fail(self, job: BagJob, reason: str, *, kind: str) -> None:
        """The bag gets an error.json (input, reason) instead of an output; ``kind`` groups the failures."""
        if job.rel in self.failed:
            return  # a second chunk of a failed bag: the first reason stands
        self.failed.add(job.rel)
        self.chunk_results.pop(job.rel, None)
        where = job.output
        if not _clear_output(where):
            where = where.with_name(where.name + '.error')  # beside what is in the way
            _clear_output(where)
        where.mkdir(parents=True)
        (where / 'error.json').write_text(json.dumps({'input': str(job.input), 'reason': reason, 'kind': kind}, indent=1) + '\n')
        (job.state / 'done.json').unlink(missing_ok=True)
        entry = bag_entry(str(job.input), str(where), reason=reason, plan=self.plans.get(job.rel))
        self.entries[job.rel] = {**self.entries.get(job.rel, {}), **entry, 'failure': kind}


def _clear_output(path: Path) -> bool:
    """Remove an earlier output (a bag, or a folder with only error.json); False for anything else there."""
    from drisf_ros.bag.io import looks_like_bag

    if not path.exists():
        return True
    if path.is_dir() and (looks_like_bag(path) or {p.name for p in path.iterdir()} <= {'error.json'}):
        shutil.rmtree(path)
        return True
    return False


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return (text[-1] if text else '')[:300]


def _changed_options(old: dict[str, Any], new: dict[str, Any]) -> str:
    a, b = old.get('configuration', {}).get('options', {}), new['configuration']['options']
    diff = [f'{k} {a.get(k)!r} -> {b[k]!r}' for k in sorted(b) if a.get(k) != b[k]]
    return f' ({"; ".join(diff)})' if diff else ''


def _verified(output: Path, written: dict[str, int]) -> bool:
    from drisf_ros.bag.io import BagError, open_bag

    if not (output / 'metadata.yaml').is_file() or not written:
        return False
    try:
        with open_bag(output) as bag:
            return bag.recovered is None and {k: v for k, v in bag.counts.items() if v} == written
    except BagError:
        return False


def _start_ray(args: argparse.Namespace) -> Any:
    """Join ``--address``, or start a local Ray bound to 127.0.0.1 (Ray's local-only mode: its
    servers listen on the loopback address, not on every interface) without the dashboard."""
    os.environ['RAY_USAGE_STATS_ENABLED'] = '0'
    if not args.address:
        os.environ['RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER'] = '0'  # read by Ray's processes at start
    try:
        import ray
        from ray._private import ray_constants
    except ImportError as err:
        msg = f'Ray is not installed ({err}); install it with `pip install -r requirements.txt` (make setup)'
        raise FleetError(msg) from err

    ray_constants.ENABLE_RAY_CLUSTER = bool(args.address)  # and by this one (ray may be imported already)
    try:
        if args.address:
            ray.init(address=args.address, include_dashboard=False, log_to_driver=not args.quiet)
        else:
            ray.init(num_cpus=args.num_cpus or os.cpu_count(), include_dashboard=False, _node_ip_address='127.0.0.1',
                     log_to_driver=not args.quiet)
    except Exception as err:  # noqa: BLE001 - ConnectionError, RuntimeError, ValueError of ray.init
        msg = f'cannot start or reach the Ray cluster{f" at {args.address}" if args.address else ""}: {err}'
        raise FleetError(msg) from err
    return ray


def _tasks(ray: Any, args: argparse.Namespace) -> dict[str, Any]:
    from drisf_ros.bag import fleet_task

    gpus = args.gpus_per_task
    if gpus is None:
        gpus = 1.0 if ray.cluster_resources().get('GPU', 0) > 0 else 0.0
    return {
        'plan': ray.remote(num_cpus=1, max_retries=args.max_retries)(fleet_task.plan_task),
        'chunk': ray.remote(num_cpus=args.cpus_per_task, num_gpus=gpus, max_retries=args.max_retries)(fleet_task.run_chunk),
        'merge': ray.remote(num_cpus=1, max_retries=args.max_retries)(fleet_task.merge_task),
    }


def run(args: argparse.Namespace) -> int:
    settings = _settings(args)
    inputs = list(args.inputs)
    for manifest in args.manifest:
        inputs += plan.read_manifest(manifest)
    if not inputs:
        msg = 'no inputs: give bags or folders, or --manifest FILE'
        raise FleetError(msg)
    out = args.out.resolve()
    bags = [b for b in plan.find_bags(inputs) if out != b and out not in b.parents]  # not our own outputs
    jobs = plan.jobs_for(bags, out)
    r = _Run(args, settings, jobs)
    start = time.perf_counter()
    interrupted = False
    todo = r.triage()
    if todo:  # else nothing to do: no cluster needed
        ray = _start_ray(args)
        try:
            with _CtrlC() as ctrl_c:
                tasks = _tasks(ray, args)
                r.submit(todo, tasks)
                r.wait(ray, tasks, ctrl_c)
        except KeyboardInterrupt:
            interrupted = True  # the finished chunks and bags are kept: a rerun resumes from them
        finally:
            ray.shutdown()
    r.wall_s = time.perf_counter() - start
    entries = [r.entries[j.rel] for j in jobs]
    for e in entries:
        if 'status' not in e:
            e.update(status='interrupted', pairs=0, error_records=0, unaccounted=0)
    report = write_outputs(args.out, entries, workers=r.workers, wall_s=r.wall_s, common=r.common)
    if not args.quiet:
        print(report)
    if interrupted:
        print('drisf-fleet: interrupted; run the same command again to resume', file=sys.stderr)
        return 130
    return 0 if all(e['status'] == 'ok' for e in entries) else 2


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return run(args)
    except FleetError as err:
        print(f'drisf-fleet: error: {err}', file=sys.stderr)
        return 1


if __name__ == '__main__':
    sys.exit(main())
