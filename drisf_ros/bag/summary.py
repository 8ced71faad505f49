"""What a replay came to: one record per set, the summary (counts, speed, drift against a
ground-truth pose topic) and its report; the camera trajectory from the odometry."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from drisf_ros.bag.replay_topics import TopicRoles

__all__ = ['ERROR_TOPIC', 'ReplaySummary', 'SetRecord', 'camera_trajectory', 'evaluate_ground_truth']

# Where the replay writes one DiagnosticStatus per problem (the summary's report names it).
ERROR_TOPIC = '/drisf/errors'


@dataclass
class SetRecord:
    """What one stereo set (or one problem) came to. ``kind``: 'primed', 'processed', or an error kind."""

    stamp_ns: int | None
    kind: str
    detail: str = ''
    stamp0_ns: int | None = None
    ego_ok: bool | None = None
    objects: list[int] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)
    log_time_ns: int | None = None  # where a record without a set stamp was logged (a message's log time)

    @property
    def is_error(self) -> bool:
        return self.kind not in ('primed', 'processed')

    @property
    def written_at(self) -> int:
        """Where its error record goes in the output bag: its log time if it has one, else the set's stamp."""
        if self.log_time_ns is not None:
            return self.log_time_ns
        return self.stamp_ns if self.stamp_ns is not None else 0


@dataclass
class ReplaySummary:
    input: str
    output: str
    topics: TopicRoles | None = None
    records: list[SetRecord] = field(default_factory=list)
    sets: int = 0  # complete stereo sets out of the synchroniser
    messages_read: int = 0
    written: dict[str, int] = field(default_factory=dict)
    largest_message: int = 0
    wall_s: float = 0.0
    process_s: float = 0.0
    # From the first message read to the last output written (model loading and bag opening excluded).
    stream_s: float = 0.0
    first_read_at: float | None = field(default=None, repr=False)  # time.perf_counter() then
    providers: dict[str, str] = field(default_factory=dict)
    counters: dict[str, int] = field(default_factory=dict)
    truncated: str | None = None
    interrupted: bool = False
    trajectory: list[tuple[int, np.ndarray]] = field(default_factory=list)  # (stamp_ns, camera pose in cam of set 0)
    gt_poses: dict[int, np.ndarray] = field(default_factory=dict)
    drift: dict[str, float] | None = None
    ego_errors: list[dict[str, float]] = field(default_factory=list)

    @property
    def pairs(self) -> int:
        return sum(r.kind == 'processed' for r in self.records)

    @property
    def errors(self) -> list[SetRecord]:
        return [r for r in self.records if r.is_error]

    @property
    def pairs_per_s(self) -> float:
        """Processed pairs per second of ``stream_s`` (first message read to last output written)."""
        return self.pairs / self.stream_s if self.stream_s > 0 else 0.0

    def to_json(self) -> dict[str, Any]:
        def rec(r: SetRecord) -> dict[str, Any]:
            return {k: v for k, v in dataclasses.asdict(r).items() if v not in (None, '', [], {})}

        return {
            'input': self.input,
            'output': self.output,
            'topics': dataclasses.asdict(self.topics) if self.topics else None,
            'sets': self.sets,
            'pairs': self.pairs,
            'errors': len(self.errors),
            'error_kinds': _count(r.kind for r in self.errors),
            'ego_failed': sum(r.kind == 'processed' and r.ego_ok is False for r in self.records),
            'messages_read': self.messages_read,
            'written': self.written,
            'largest_message_bytes': self.largest_message,
            'wall_s': self.wall_s,
            'process_s': self.process_s,
            'stream_s': self.stream_s,
            'pairs_per_s': self.pairs_per_s,
            'mean_timings_ms': _mean_timings(self.records),
            'providers': self.providers,
            'counters': self.counters,
            'truncated': self.truncated,
            'interrupted': self.interrupted,
            'drift': self.drift,
            'ego_errors': self.ego_errors,
            'trajectory': [{'stamp_ns': s, 'pose': p.reshape(-1).tolist()} for s, p in self.trajectory],
            'records': [rec(r) for r in self.records],
        }

    def report(self) -> str:
        lines = [f'replayed {self.input} -> {self.output}']
        if self.topics:
            t = self.topics
            lines.append(f'  inputs: {t.left_image}, {t.right_image}, {t.left_info}, {t.right_info}'
                         + (f'; instances {t.instances}' if t.instances else '')
                         + (f'; ground truth {t.gt_pose}' if t.gt_pose else ''))
        if self.providers:
            lines.append('  providers: ' + ', '.join(f'{k}={v}' for k, v in self.providers.items()))
        ego_failed = sum(r.kind == 'processed' and r.ego_ok is False for r in self.records)
        lines.append(f'  {self.sets} stereo sets, {self.pairs} pairs processed ({ego_failed} with a failed ego solve), '
                     f'{len(self.errors)} error records on {ERROR_TOPIC}')
        for kind, n in _count(r.kind for r in self.errors).items():
            first = next(r for r in self.errors if r.kind == kind)
            lines.append(f'    {kind}: {n} (first: {first.detail[:160]})')
        lines.append(f'  {sum(self.written.values())} messages written on {len(self.written)} topics; '
                     f'largest {self.largest_message / 1e6:.2f} MB')
        timing = _mean_timings(self.records)
        if self.pairs:
            lines.append(f'  speed: {self.pairs_per_s:.2f} pairs/s ({self.stream_s:.1f} s from the first message read to the last '
                         f'output written, {self.process_s:.1f} s of it processing, {self.wall_s:.1f} s in all); '
                         'mean ms: ' + ', '.join(f'{k} {v:.0f}' for k, v in timing.items()))
        if self.drift is not None:
            d = self.drift
            if d.get('segments', 0) > 0:
                lines.append(f'  ego odometry drift per {d["length_m"]:.0f} m: {d["t_err_m"]:.3f} m ({d["t_err_pct"]:.2f} %), '
                             f'{d["r_err_deg"]:.3f} deg over {int(d["segments"])} segments of a {d["path_m"]:.1f} m path')
            else:
                lines.append(f'  ego odometry: path {d["path_m"]:.1f} m is shorter than {d["length_m"]:.0f} m: no drift '
                             f'segment; final position error {d["final_t_err_m"]:.3f} m')
            if self.ego_errors:
                t_err = np.array([e['t_err_m'] for e in self.ego_errors])
                r_err = np.array([e['r_err_deg'] for e in self.ego_errors])
                lines.append(f'  per-pair ego motion error: mean {t_err.mean():.4f} m, {r_err.mean():.4f} deg; '
                             f'max {t_err.max():.4f} m, {r_err.max():.4f} deg ({len(t_err)} pairs)')
        if self.truncated:
            lines.append(f'  INPUT TRUNCATED: {self.truncated}')
        if self.interrupted:
            lines.append('  INTERRUPTED: the output holds what was processed before')
        return '\n'.join(lines)


def _count(items: Iterable[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for k in items:
        out[k] = out.get(k, 0) + 1
    return out


def _mean_timings(records: list[SetRecord]) -> dict[str, float]:
    keys: dict[str, list[float]] = {}
    for r in records:
        for k, v in r.timings_ms.items():
            keys.setdefault(k, []).append(v)
    return {k: float(np.mean(v)) for k, v in keys.items()}


def camera_trajectory(odom_poses: list[tuple[int, np.ndarray]], camera_to_base: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """odom -> base_link poses (odom = base_link of the first set) -> left camera poses in the first camera.

    C_k = X^-1 O_k X with X the pose of the camera in base_link (O_0 = I gives C_0 = I).
    """
    x = np.asarray(camera_to_base, dtype=np.float64)
    x_inv = np.linalg.inv(x)
    return [(s, x_inv @ p @ x) for s, p in odom_poses]


def evaluate_ground_truth(summary: ReplaySummary, first_stamp: int | None,
                           ego_motions: list[tuple[SetRecord, np.ndarray]]) -> None:
    """Drift per 10 m over the frames that have both an estimate and a GT pose; per-pair ego errors."""
    from drisf_ros.eval.metrics import rigid_motion_errors
    from drisf_ros.eval.odometry import trajectory_drift

    gt = summary.gt_poses
    if not gt or first_stamp is None or first_stamp not in gt:
        return
    est = [(s, p) for s, p in summary.trajectory if s in gt]
    if len(est) < 2:
        return
    # GT re-based on the first replayed set, where the estimate starts at the identity.
    base = np.linalg.inv(gt[first_stamp])
    est_poses = np.stack([p for _, p in est])
    gt_poses = np.stack([base @ gt[s] for s, _ in est])
    summary.drift = trajectory_drift(est_poses, gt_poses, length=10.0)
    summary.drift['frames'] = float(len(est))
    # Per pair: the estimate E against the GT relative pose between the pair's stamps.
    for rec, motion in ego_motions:
        if rec.stamp0_ns in gt and rec.stamp_ns in gt:
            e_gt = np.linalg.inv(gt[rec.stamp0_ns]) @ gt[rec.stamp_ns]
            t_err, r_err = rigid_motion_errors(motion, e_gt)
            summary.ego_errors.append({'stamp0_ns': rec.stamp0_ns, 'stamp1_ns': rec.stamp_ns, 't_err_m': float(t_err),
                                       'r_err_deg': float(r_err), 'gt_step_m': float(np.linalg.norm(e_gt[:3, 3]))})
