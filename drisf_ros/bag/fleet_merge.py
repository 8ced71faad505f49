"""drisf-fleet's merge: a bag's chunk outputs -> one bag equal to its serial replay, and its summary.

Every chunk's odometry starts at the identity at its overlap set. With G the odom -> base_link
pose of the bag at that set (the end of the chunks before) and Σ_G its covariance (right
tangent, base_link axes, as drisf_ros.core.odometry keeps it), a chunk pose L with covariance
Σ_L becomes G L with Ad_{L^-1} Σ_G Ad_{L^-1}^T + Σ_L: the integrator's recursion is linear in Σ,
so this is the serial result up to rounding (the serial run re-orthonormalises each step).
Rewritten with it: ``~/odom``, ``/tf`` and ``~/objects/motion_array`` (in odom). The status
value ``odometry_gaps`` counts from the bag's start. ``/diagnostics`` (~1 Hz of bag time, the
latest pair's status) is rebuilt from ``~/status`` by the replay's rule, across the joins.
Every other message is copied byte for byte.

Where a join can differ from the serial replay (docs/results.md, "Fleet replay on Ray"): a set
lost (incomplete, undecodable) exactly at the overlap set loses the pair that spans it; a failed
ego solve at the overlap set is not kept as t0 across the join; a set whose messages' log
times straddle a chunk's read bound (half-way between two left images) is incomplete in the
chunk that owns it. Error records are not doubled: the chunks' write windows partition the
output's log times.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from drisf_ros.bag.io import open_bag
from drisf_ros.bag.replay_output import diagnostics_due, diagnostics_message, open_output_bag
from drisf_ros.bag.summary import ReplaySummary, SetRecord, camera_trajectory, evaluate_ground_truth
from drisf_ros.core.compose import UNKNOWN_VARIANCE
from drisf_ros.core.odometry import OPTICAL_TO_BODY, adjoint_of, rotate_covariance
from drisf_ros.ros.config import Topics
from drisf_ros.ros.outputs import odom_tf_message
from msg_adapters.motion import odometry_msg, read_odometry
from msg_adapters.objects import object_motion_array, read_object_motion_array
from msg_adapters.tf import read_tf_message

__all__ = ['Recomposer', 'merge_chunks', 'bag_summary']


def _sym(m: np.ndarray) -> np.ndarray:
    return (m + m.T) / 2


class Recomposer:
    """Carries the bag's odometry across the joins: G, Σ_G and the gaps before the current chunk."""

    def __init__(self) -> None:
        self.g = np.eye(4)
        self.cov = np.zeros((6, 6))
        self.gaps = 0
        self.start_chunk()

    def start_chunk(self) -> None:
        self.last_pose = np.eye(4)
        self.last_cov = np.zeros((6, 6))  # the chunk's own, right tangent
        self.last_stamp: int | None = None
        self.status_gaps: dict[int, int] = {}

    @property
    def identity(self) -> bool:
        return self.gaps == 0 and np.array_equal(self.g, np.eye(4)) and not self.cov.any()

    def pose(self, local: np.ndarray, local_cov_odom: np.ndarray, stamp: int) -> tuple[np.ndarray, np.ndarray]:
        """A chunk pose and its published covariance (odom axes) -> the bag's."""
        local_cov = rotate_covariance(local[:3, :3].T, local_cov_odom)
        self.last_pose, self.last_cov, self.last_stamp = local, local_cov, stamp
        ad = adjoint_of(np.linalg.inv(local))
        cov = _sym(ad @ self.cov @ ad.T + local_cov)
        pose = self.g @ local
        return pose, rotate_covariance(pose[:3, :3], cov)

    def end_chunk(self, chunk_gaps: int) -> None:
        """The chunk is done: its end pose (and the gaps after its last odometry) move G and Σ_G."""
        before = self.status_gaps.get(self.last_stamp, 0) if self.last_stamp is not None else 0
        end_cov = self.last_cov + (chunk_gaps - before) * UNKNOWN_VARIANCE * np.eye(6)
        ad = adjoint_of(np.linalg.inv(self.last_pose))
        self.cov = _sym(ad @ self.cov @ ad.T + end_cov)
        self.g = self.g @ self.last_pose
        self.gaps += chunk_gaps
        self.start_chunk()


def _objects(msg: Any, g: np.ndarray, types: Any) -> Any:
    """An ObjectMotionArray in a chunk's odom -> in the bag's (object_records' quantities moved by G)."""
    fields = read_object_motion_array(msg)
    rot, ad = g[:3, :3], adjoint_of(g)
    records = []
    for r in fields.objects:
        if r.world_motion_covariance is not None:
            pose = np.eye(4)
            pose[:3, 3] = rot @ r.pose[:3, 3] + g[:3, 3]
            r = dataclasses.replace(
                r, pose=pose, world_motion=g @ r.world_motion @ np.linalg.inv(g),
                world_motion_covariance=_sym(ad @ r.world_motion_covariance @ ad.T),
                twist=np.concatenate([rot @ r.twist[:3], rot @ r.twist[3:]]),
                twist_covariance=None if r.twist_covariance is None else rotate_covariance(rot, r.twist_covariance))
        records.append(r)
    return object_motion_array(msg.header, records, types=types)


def _status(msg: Any, rec: Recomposer, stamp: int) -> Any:
    """Record the chunk's odometry_gaps value at this pair; the value counted from the bag's start."""
    statuses = []
    for s in msg.status:
        values = []
        for kv in s.values:
            if kv.key == 'odometry_gaps':
                rec.status_gaps[stamp] = int(kv.value)
                if rec.gaps:
                    kv = dataclasses.replace(kv, value=str(int(kv.value) + rec.gaps))
            values.append(kv)
        statuses.append(dataclasses.replace(s, values=values))
    return dataclasses.replace(msg, status=statuses)


class _Merger:
    """Copies the chunks' messages into the merged bag, re-composing what depends on the odometry."""

    def __init__(self, writer: Any, topics: Topics) -> None:
        self.writer, self.topics, self.types = writer, topics, writer.typestore.types
        self.odom, self.status, self.array, self.tf = (topics.name(k) for k in ('odom', 'status', 'object_motion_array', 'tf'))
        self.rec = Recomposer()
        self.poses: list[tuple[int, list[float]]] = []  # the bag's odom -> base_link poses
        self.last_diagnostics: int | None = None

    def chunk(self, reader: Any) -> None:
        moved = not self.rec.identity  # chunk 0: nothing to re-compose, copied as it is
        for m in reader.messages():
            if m.topic == self.topics.diagnostics:
                continue  # rebuilt from the status
            msg = None
            if m.topic == self.status:
                msg = _status(reader.deserialize(m), self.rec, m.timestamp)
                self.diagnostics(msg, m.timestamp)
            elif m.topic == self.odom:
                msg = self.odometry(reader.deserialize(m), m.timestamp)
            elif moved and m.topic == self.tf:
                (t,) = read_tf_message(reader.deserialize(m))
                msg = odom_tf_message(self.rec.g @ t.matrix, t.parent, t.child, t.stamp_ns, types=self.types)
            elif moved and m.topic == self.array:
                msg = _objects(reader.deserialize(m), self.rec.g, self.types)
            if moved and msg is not None:
                self.writer.write(m.topic, msg, m.timestamp)
            else:
                self.writer.write_raw(m.topic, m.msgtype, m.timestamp, m.data)

    def odometry(self, msg: Any, stamp: int) -> Any:
        f = read_odometry(msg)
        pose, cov = self.rec.pose(f.pose, f.pose_covariance, stamp)
        self.poses.append((stamp, pose.reshape(-1).tolist()))
        return odometry_msg(msg.header, pose, f.twist, pose_covariance=cov, twist_covariance=f.twist_covariance,
                            child_frame_id=f.child_frame_id, types=self.types)

    def diagnostics(self, status: Any, stamp: int) -> None:
        """/diagnostics by the replay's rule (~1 Hz of bag time, the latest pair's status), across the joins."""
        if diagnostics_due(self.last_diagnostics, stamp):
            self.last_diagnostics = stamp
            self.writer.write(self.topics.diagnostics, diagnostics_message(stamp, list(status.status), self.types), stamp)


def merge_chunks(chunks: list[tuple[Path, int]], output: Path, *, prefix: str = '/drisf') -> dict[str, Any]:
    """Merge the chunk bags (path, the chunk's odometry_gaps counter), in order, into ``output``.

    Returns the written counts, the largest message and the bag's odom -> base_link poses.
    """
    topics = Topics(prefix=prefix)
    if len(chunks) == 1:
        return _take_whole(chunks[0][0], output, topics.name('odom'))
    tmp = chunks[0][0].parent / 'merging'  # beside the chunks, in the state folder
    if tmp.exists():
        shutil.rmtree(tmp)
    writer = open_output_bag(tmp, overwrite=False)  # as the replay's: the same typestore and QoS
    merger = _Merger(writer, topics)
    try:
        for path, chunk_gaps in chunks:
            with open_bag(path) as reader:
                merger.chunk(reader)
            merger.rec.end_chunk(chunk_gaps)
    finally:
        writer.close()
    poses = merger.poses
    if output.exists():
        shutil.rmtree(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp.rename(output)
    return {'written': dict(writer.counts), 'largest_message': writer.largest_message, 'odom_poses': poses}


def _take_whole(chunk: Path, output: Path, odom: str) -> dict[str, Any]:
    """A bag replayed in one chunk is its serial replay already: moved into place, its poses read."""
    with open_bag(chunk) as reader:
        poses = [(m.timestamp, read_odometry(reader.deserialize(m)).pose.reshape(-1).tolist()) for m in reader.messages([odom])]
        written = {k: v for k, v in reader.counts.items() if v}
        largest = 0
    if output.exists():
        shutil.rmtree(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    chunk.rename(output)
    return {'written': written, 'largest_message': largest, 'odom_poses': poses}


def bag_summary(input_path: str, output: str, topics: Any, chunks: list[dict[str, Any]], merged: dict[str, Any],
                camera_to_base: np.ndarray = OPTICAL_TO_BODY) -> ReplaySummary:
    """The replay summary of the whole bag from its chunks' (records, counters, timings, ground truth)
    and the merged poses; drift by the replay's own evaluate_ground_truth."""
    s = ReplaySummary(input_path, output, topics=topics)
    for c in chunks:
        s.records.extend(SetRecord(**r) for r in c['records'])
        s.messages_read += c['messages_read']
        s.wall_s += c['wall_s']
        s.process_s += c['process_s']
        s.stream_s += c['stream_s']
        s.providers = s.providers or dict(c['providers'])
        for k, v in c['counters'].items():
            s.counters[k] = s.counters.get(k, 0) + v
        s.truncated = s.truncated or c['truncated']
        s.interrupted = s.interrupted or c['interrupted']
        s.gt_poses.update({int(k): np.asarray(v).reshape(4, 4) for k, v in c['gt_poses'].items()})
        s.ego_errors.extend(c['ego_errors'])
    joins = len(chunks) - 1  # every chunk after the first re-reads its overlap set
    s.sets = sum(c['sets'] for c in chunks) - joins
    if 'sets' in s.counters:
        s.counters['sets'] -= joins
    s.written = dict(merged['written'])
    s.largest_message = int(merged['largest_message']) or max(int(c['largest_message']) for c in chunks)
    primed = [r.stamp_ns for r in s.records if r.kind == 'primed']
    first = primed[0] if primed else None
    odom_poses = ([(first, np.eye(4))] if first is not None else []) + \
        [(int(t), np.asarray(p).reshape(4, 4)) for t, p in merged['odom_poses']]
    s.trajectory = camera_trajectory(odom_poses, camera_to_base)
    evaluate_ground_truth(s, first, [])  # the drift; each chunk's ego errors are in already
    return s
