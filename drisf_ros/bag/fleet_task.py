"""What a drisf-fleet worker runs: plan a bag (its left-image log times and stamps), replay one chunk
with the replay's own code (drisf_ros.bag.replay, a ReplayWindow), one pipeline per process.

Plain functions: drisf_ros.bag.fleet wraps them as Ray tasks. What they return is a small JSON-able
summary; the chunk's messages go to its bag on disk, never through Ray.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import socket
import time
from pathlib import Path
from typing import Any

from drisf_ros import options as pipeline_options
from drisf_ros.bag.window import ReplayWindow

__all__ = ['plan_bag', 'run_chunk', 'pipeline_for', 'worker_id']

# The pipeline of this worker process, per configuration: the weights are loaded once per
# process, not once per chunk (Ray reuses its worker processes for the tasks it schedules).
_PIPELINES: dict[str, Any] = {}


def worker_id() -> str:
    return f'{socket.gethostname()}:{os.getpid()}'


def plan_bag(path: str, topic_map: dict[str, str]) -> dict[str, Any]:
    """The bag's topics and its left images' log times and stamps (the chunk bounds come from them).

    Raises ReplayError (bad topics) or BagError (unreadable) for a bag that cannot be replayed.
    """
    from drisf_ros.bag.io import BagReader, BagTruncatedError
    from drisf_ros.bag.replay import find_topics
    from msg_adapters.stamps import header_stamp_ns

    log_times: list[int] = []
    stamps: list[int] = []
    truncated = None
    with BagReader(path).open() as reader:
        roles = find_topics(reader.topics, topic_map)
        try:
            for m in reader.messages([roles.left_image]):
                try:
                    stamps.append(header_stamp_ns(reader.deserialize(m)))
                except Exception:  # noqa: BLE001 - an undecodable image: the replay records it; no split here
                    stamps.append(-1)
                log_times.append(m.timestamp)
        except BagTruncatedError as err:
            truncated = str(err)  # the replay of the last chunk records where it ends
    return {'topics': dataclasses.asdict(roles), 'log_times': log_times, 'stamps': stamps, 'truncated': truncated}


def pipeline_for(values: dict[str, Any], *, external_instances: bool, torch_threads: int) -> Any:
    """This process's SceneFlowPipeline for the resolved option values (built on first use)."""
    from drisf_ros.pipeline import SceneFlowPipeline

    cfg = pipeline_options.pipeline_config(values, torch_threads=torch_threads)
    if external_instances:
        cfg = cfg.with_external_instances()  # as the replay does for a bag with masks
    key = repr(cfg)
    pipe = _PIPELINES.get(key)
    if pipe is None:
        pipe = _PIPELINES[key] = SceneFlowPipeline(cfg)
    else:
        pipe.reset()
    return pipe


def _record_attempt(path: Path) -> int:
    """Append this worker to the chunk's attempts file; the attempt's number (1 = first)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open('a') as f:
        f.write(worker_id() + '\n')
    return len(path.read_text().splitlines())


def run_chunk(spec: dict[str, Any]) -> dict[str, Any]:
    """Replay one chunk of a bag into ``spec['output']`` (a fresh rosbag2 folder); its summary.

    ``spec``: input, output, attempts (file), window (ReplayWindow fields), values (resolved
    pipeline options), replay (ReplayOptions fields), stream (StreamConfig fields),
    external_instances, torch_threads.
    """
    from drisf_ros.bag.replay import ReplayError, ReplayOptions, replay
    from drisf_ros.core.threads import set_torch_threads
    from drisf_ros.ros.config import StreamConfig

    start = time.perf_counter()
    attempt = _record_attempt(Path(spec['attempts']))
    out = Path(spec['output'])
    if out.exists():
        shutil.rmtree(out)  # a partial chunk of an attempt whose worker died
    set_torch_threads(spec['torch_threads'])
    window = ReplayWindow(**spec['window'])
    notes: list[str] = []
    try:
        pipe = pipeline_for(spec['values'], external_instances=spec['external_instances'], torch_threads=spec['torch_threads'])
        options = ReplayOptions(**spec['replay'], progress=False, window=window)
        summary = replay(spec['input'], out, pipeline=pipe, stream_config=StreamConfig(**spec['stream']), options=options,
                         log=notes.append)
    except ReplayError as err:
        return {'error': str(err), 'worker': worker_id(), 'attempt': attempt}
    return _chunk_result(summary, window, attempt, time.perf_counter() - start, notes)


def _chunk_result(summary: Any, window: ReplayWindow, attempt: int, task_s: float, notes: list[str]) -> dict[str, Any]:
    """The chunk's summary: the records it owns (none of the overlap set's), counts, timings, ground truth."""
    # A chunk owns the records its window writes: where each record went into its bag.
    owned = [r for r in summary.records if window.writes(r.written_at)]
    return {
        'worker': worker_id(),
        'attempt': attempt,
        'notes': notes,
        'records': [dataclasses.asdict(r) for r in owned],
        'sets': summary.sets,
        'pairs': sum(r.kind == 'processed' for r in owned),
        'messages_read': summary.messages_read,
        'written': dict(summary.written),
        'largest_message': summary.largest_message,
        'counters': dict(summary.counters),
        'providers': dict(summary.providers),
        'truncated': summary.truncated,
        'interrupted': summary.interrupted,
        'wall_s': summary.wall_s,
        'task_s': task_s,
        'process_s': summary.process_s,
        'stream_s': summary.stream_s,
        'gt_poses': {str(k): v.reshape(-1).tolist() for k, v in summary.gt_poses.items()},
        'ego_errors': [e for e in summary.ego_errors if window.writes(int(e['stamp1_ns']))],
    }


def plan_task(path: str, topic_map: dict[str, str]) -> dict[str, Any]:
    """plan_bag, with a bag that cannot be replayed as ``{'error': reason}``."""
    from drisf_ros.bag.io import BagError
    from drisf_ros.bag.replay import ReplayError

    try:
        return plan_bag(path, topic_map)
    except (BagError, ReplayError) as err:
        return {'error': f'{path} cannot be replayed: {err}'}


def merge_task(spec: dict[str, Any]) -> dict[str, Any]:
    """Merge a bag's chunks into its output, record it for resuming (state/done.json, the full
    replay summary in state/summary.json), remove the chunks; the bag's summary entry."""
    import json

    from drisf_ros.bag.fleet_merge import bag_summary, merge_chunks
    from drisf_ros.bag.fleet_plan import fingerprint
    from drisf_ros.bag.fleet_report import bag_entry
    from drisf_ros.bag.replay import TopicRoles

    start = time.perf_counter()
    state = Path(spec['state'])
    results = spec['results']
    paths = [(state / f'chunk-{c["index"]:04d}', int(r['counters'].get('odometry_gaps', 0))) for c, r in zip(spec['chunks'], results)]
    merged = merge_chunks(paths, Path(spec['output']), prefix=spec.get('prefix', '/drisf'))
    summary = bag_summary(spec['input'], spec['output'], TopicRoles(**spec['plan']['topics']), results, merged)
    entry = bag_entry(spec['input'], spec['output'], summary, plan=spec['plan'], chunks=spec['chunks'], results=results)
    entry['merge_s'] = time.perf_counter() - start
    (state / 'summary.json').write_text(json.dumps(summary.to_json(), indent=1) + '\n')
    done = {'fingerprint': fingerprint(spec['parts']), 'parts': spec['parts'], 'entry': entry}
    (state / 'done.json').write_text(json.dumps(done, indent=1, default=str) + '\n')
    for path, _ in paths:
        shutil.rmtree(path, ignore_errors=True)
        for suffix in ('.attempts', '.json'):
            path.with_name(path.name + suffix).unlink(missing_ok=True)
    return entry
