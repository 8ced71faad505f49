"""`drisf-bench live`: the node as its own process under a live input stream (a benchmark, not a test).

    drisf-bench live [--data DIR] [--rate 30] [--duration 45] [--runs 5] [--playback pingpong|loop]
                     [--param NAME:=VALUE ...] [--settle 15] [--out DIR] [--json FILE]

Per run: starts ``drisf_node`` as a separate process (its own DDS domain, node defaults unless
``--param``), waits until it subscribes, and publishes the shared KITTI odometry sequence
(``<shared data>/kitti_odometry/sequences/s1``, 51 frames, 1226x370 mono8) as an independent
client would: ``--rate`` sets a second of wall time, stamped ``1/rate`` apart, for
``--duration`` seconds. 51 frames last under two seconds at 30 Hz, so the client plays them
``pingpong`` (0..50..0..; every set is next to the one before it, as a real camera's are) or
``loop`` (0..50, 0..50: a jump back 60 m at each wrap). It reads back the node's odometry and
per-set diagnostics, and when the input stops waits up to ``--settle`` s for the newest set to
be paired. The node is then stopped with SIGINT.

What a run records (``--json`` / ``--out DIR/live.json``; the node logs go to ``DIR/run<k>.log``):
- sets sent and received (the node's ``sets_received``), pairs processed, queue drops, skipped
  sets per pair (p50 / max), pair resets and ego failures by reason, odometry gaps;
- whether every processed set after the first gave odometry, and the seconds from the end of
  the input to the newest set being paired (``newest_paired_s``; None if it never was);
- per-pair ego error against the sequence's poses (translation m, rotation deg: p50 / p95 /
  max) and stamp-to-publish latency of the odometry (p50 / p95, this machine's clock);
- the three worst odometry messages (``worst_odometry``): the frames and stamps each spans, its
  error, how far it says the car moved and how far it did;
- the node's exit code after SIGINT.
A run ``passes`` when it had no pair reset, odometry for every processed set after the first,
and the newest set paired within ``--settle`` s.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from drisf_ros.eval.metrics import rigid_motion_errors
from drisf_ros.paths import shared_sequence

__all__ = ['add_parsers', 'run', 'playback_order', 'pair_errors', 'motion_from_twist', 'interrupt', 'node_command']

COMMAND = 'live'
STATUS_SUFFIX = 'scene flow pair'


def add_parsers(sub: Any) -> None:
    """Register ``live`` on drisf-bench's subparsers."""
    sp = sub.add_parser(COMMAND, help='the node as its own process under a live input stream: pairing, odometry, latency')
    sp.add_argument('--data', type=Path, default=None, help='shared data folder (default: <repo>/../shared/data or $DRISF_SHARED_DATA)')
    sp.add_argument('--rate', type=float, default=30.0, help='input rate (Hz of wall time and of stamps)')
    sp.add_argument('--duration', type=float, default=45.0, help='seconds of input per run')
    sp.add_argument('--runs', type=int, default=5)
    sp.add_argument('--playback', choices=('pingpong', 'loop'), default='pingpong')
    sp.add_argument('--profile', choices=('fast', 'balanced', 'accurate'), default=None, help='the node profile (default: its default)')
    sp.add_argument('--param', action='append', default=[], metavar='NAME:=VALUE', help='node parameter (repeatable)')
    sp.add_argument('--settle', type=float, default=15.0, help='seconds to wait for the newest set to be paired')
    sp.add_argument('--out', type=Path, default=None, help='folder for live.json and the node logs')
    sp.add_argument('--json', type=Path, default=None, help='also write the records here')


def playback_order(n_frames: int, n_sets: int, mode: str) -> list[int]:
    """Frame index of each published set: 0..n-1 then back (pingpong) or again from 0 (loop)."""
    if n_frames < 2:
        msg = f'a playback needs at least two frames; got {n_frames}'
        raise ValueError(msg)
    if mode == 'loop':
        return [k % n_frames for k in range(n_sets)]
    if mode != 'pingpong':
        msg = f"playback must be 'pingpong' or 'loop'; got {mode!r}"
        raise ValueError(msg)
    period = 2 * (n_frames - 1)
    return [k % period if k % period < n_frames else period - k % period for k in range(n_sets)]


def pair_errors(base_motions: list[np.ndarray], frame_pairs: list[tuple[int, int]], gt_poses: np.ndarray,
                camera_to_base: np.ndarray) -> list[tuple[float, float]]:
    """(translation m, rotation deg) error of each pair's base motion (pose of base1 in base0)
    against the ground-truth camera poses of the pair's two frames (k0, k1)."""
    x, x_inv = camera_to_base, np.linalg.inv(camera_to_base)
    out = []
    for motion, (k0, k1) in zip(base_motions, frame_pairs):
        est = x_inv @ motion @ x  # camera motion, cam1 in cam0
        t_err, r_err = rigid_motion_errors(est, np.linalg.inv(gt_poses[k0]) @ gt_poses[k1])
        out.append((float(t_err), float(r_err)))
    return out


def motion_from_twist(twist: np.ndarray, dt: float) -> np.ndarray:
    """The base motion of a pair from its odometry twist ([v, w] over dt: log(M) / dt)."""
    import torch

    from drisf_ros.core.geometry import se3_exp

    return se3_exp(torch.from_numpy(np.asarray(twist, dtype=np.float64) * dt)).numpy()


def node_command(params: list[str]) -> list[str]:
    """``drisf_node --ros-args -p P ...``: the console script `make setup` installs, or the module."""
    script = Path(sys.executable).with_name('drisf_node')
    cmd = [str(script)] if script.is_file() else [sys.executable, '-m', 'drisf_ros.ros.node']
    cmd += ['--ros-args']
    for p in params:
        cmd += ['-p', p]
    return cmd


def interrupt(proc: subprocess.Popen, timeout: float) -> int:
    """Stop a node process as Ctrl-C does (SIGINT), killing it after ``timeout`` s; its exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return int(proc.returncode)


def _quantiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {'p50': None, 'p95': None, 'max': None}
    arr = np.asarray(values, dtype=np.float64)
    return {'p50': float(np.percentile(arr, 50)), 'p95': float(np.percentile(arr, 95)), 'max': float(arr.max())}


def _status_values(status: Any) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def _outcome(statuses: list[dict[str, str]], received: list[tuple[float, Any]], final: dict[str, str],
             frame_of: Any, publish_wall: dict[int, float], gt_poses: np.ndarray) -> dict[str, Any]:
    """What a run's pair statuses, odometry and last node status say (the module docstring's list)."""
    from drisf_ros.core.odometry import OPTICAL_TO_BODY
    from msg_adapters.stamps import ns_to_sec

    processed = [s for s in statuses if 'dt' in s]
    resets: dict[str, int] = {}
    for s in statuses:
        if 'reason' in s:
            resets[s['reason']] = resets.get(s['reason'], 0) + 1
    ego_failures: dict[str, int] = {}
    for s in processed:
        if s.get('ego_ok') != 'True':
            ego_failures[s.get('ego_reason', '?')] = ego_failures.get(s.get('ego_reason', '?'), 0) + 1
    # Each odometry message's own pair (its status: stamp0, dt) against the frames it spans.
    by_stamp1 = {int(round(float(s['stamp1']) * 1e6)): s for s in processed}  # by microsecond
    motions, frame_pairs, spans = [], [], []
    for _, o in received:
        s = by_stamp1.get(int(round(o.stamp_ns / 1e3)))
        if s is None:
            continue
        k0, k1 = frame_of(float(s['stamp0'])), frame_of(ns_to_sec(o.stamp_ns))
        if k0 is not None and k1 is not None:
            motions.append(motion_from_twist(o.twist, float(s['dt'])))
            frame_pairs.append((k0, k1))
            spans.append((float(s['stamp0']), ns_to_sec(o.stamp_ns)))
    errors = pair_errors(motions, frame_pairs, gt_poses, OPTICAL_TO_BODY)
    # The worst odometry messages, to look at: their frames, stamps, and how far each says it moved.
    worst = sorted(range(len(errors)), key=lambda i: -errors[i][0])[:3]
    latencies = [(t - publish_wall[o.stamp_ns]) * 1e3 for t, o in received if o.stamp_ns in publish_wall]
    return {
        'sets_received': int(final.get('sets_received', -1)),
        'pairs_processed': len(processed),
        'odometry_messages': len(received),
        'queue_dropped': int(final.get('queue_dropped', -1)),
        'skipped_sets': _quantiles([float(s.get('skipped_sets', 0)) for s in processed]),
        'resets': resets,
        'ego_failures': ego_failures,
        'odometry_gaps': int(final.get('odometry_gaps', -1)),
        'odometry_for_every_processed_set': len(received) == len(processed) and not ego_failures,
        'error_translation_m': _quantiles([e[0] for e in errors]),
        'error_rotation_deg': _quantiles([e[1] for e in errors]),
        'latency_ms': _quantiles(latencies),
        'worst_odometry': [{'frames': list(frame_pairs[i]), 'stamps': list(spans[i]),
                            'error_m': errors[i][0], 'error_deg': errors[i][1],
                            'moved_m': float(np.linalg.norm(motions[i][:3, 3])),
                            'truth_m': float(np.linalg.norm((np.linalg.inv(gt_poses[frame_pairs[i][0]])
                                                             @ gt_poses[frame_pairs[i][1]])[:3, 3]))} for i in worst],
    }


def _frame_messages(seq: Any) -> list[tuple[Any, Any, Any, Any]]:
    """(left image, right image, left info, right info) of every frame, ready to stamp and publish."""
    from drisf_ros.eval.odometry import read_image
    from msg_adapters.camera_info import camera_info_msgs_from_stereo
    from msg_adapters.image import array_to_image
    from msg_adapters.stamps import make_header

    header = make_header(0, 'camera')
    frame_msgs = []
    for k in range(len(seq)):
        info_l, info_r = camera_info_msgs_from_stereo(seq.camera, header)
        frame_msgs.append((array_to_image(read_image(seq.left[k]), 'mono8', header),
                           array_to_image(read_image(seq.right[k]), 'mono8', header), info_l, info_r))
    return frame_msgs


class _LiveClient:
    """The independent client of a run, in its own rclpy context on ``domain``: publishes the four
    stereo topics and collects the node's odometry, per-set statuses and node statuses."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        from msg_adapters.factory import RCLPY_TYPES

        self._rclpy = rclpy
        self.ctx = rclpy.context.Context()
        rclpy.init(args=[], context=self.ctx, domain_id=domain)  # not this command line (rcl would read its :=)
        self.node = rclpy.create_node('drisf_live_client', context=self.ctx)
        image, info = RCLPY_TYPES['sensor_msgs/msg/Image'], RCLPY_TYPES['sensor_msgs/msg/CameraInfo']
        self.pubs = [self.node.create_publisher(t, name, 10) for t, name in (
            (image, '/left/image_rect'), (image, '/right/image_rect'), (info, '/left/camera_info'), (info, '/right/camera_info'))]
        self.lock = threading.Lock()
        self.odoms: list[tuple[float, Any]] = []
        self.pair_statuses: list[Any] = []
        self.node_statuses: list[Any] = []
        array = RCLPY_TYPES['diagnostic_msgs/msg/DiagnosticArray']
        self.node.create_subscription(RCLPY_TYPES['nav_msgs/msg/Odometry'], '/drisf_node/odom', self._on_odom, 100)
        self.node.create_subscription(array, '/diagnostics', self._on_diagnostics, 100)
        self.node.create_subscription(array, '/drisf_node/status', self._on_status, 100)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.spinner = threading.Thread(target=self.executor.spin, daemon=True)
        self.spinner.start()

    def _on_odom(self, msg: Any) -> None:
        with self.lock:
            self.odoms.append((time.time(), msg))

    def _on_diagnostics(self, msg: Any) -> None:  # /diagnostics (1 Hz, the node's own)
        with self.lock:
            for s in msg.status:
                if s.name.endswith(': node'):
                    self.node_statuses.append(s)

    def _on_status(self, msg: Any) -> None:  # ~/status (per set)
        with self.lock:
            self.pair_statuses.extend(s for s in msg.status if s.name.endswith(STATUS_SUFFIX))

    def wait_subscribed(self, proc: subprocess.Popen, log_path: Path, timeout: float = 120.0) -> None:
        """Until the node subscribes to all four topics; RuntimeError if it exits or ``timeout`` s pass."""
        deadline = time.monotonic() + timeout
        while not all(p.get_subscription_count() for p in self.pubs):
            if proc.poll() is not None or time.monotonic() > deadline:
                msg = f'the node did not subscribe (exit code {proc.poll()}); see {log_path}'
                raise RuntimeError(msg)
            time.sleep(0.1)

    def play(self, frame_msgs: list[tuple[Any, ...]], stamps: list[int], order: list[int], rate: float) -> dict[int, float]:
        """Publish frame ``order[i]`` stamped ``stamps[i]``, ``rate`` sets per wall second; {stamp: wall time}."""
        publish_wall: dict[int, float] = {}
        t_next = time.monotonic()
        for stamp, k in zip(stamps, order):
            sec, nanosec = divmod(stamp, 10**9)
            for pub, msg in zip(self.pubs, frame_msgs[k]):
                msg.header.stamp.sec, msg.header.stamp.nanosec = int(sec), int(nanosec)
                pub.publish(msg)
            publish_wall[stamp] = time.time()
            t_next += 1.0 / rate
            time.sleep(max(0.0, t_next - time.monotonic()))
        return publish_wall

    def newest_paired(self, stamp_s: float, settle: float) -> float | None:
        """Seconds until a pair status has t1 = ``stamp_s`` (None if none within ``settle`` s)."""
        ended = time.monotonic()
        while time.monotonic() - ended < settle:
            with self.lock:
                done = [s for s in self.pair_statuses
                        if abs(float(_status_values(s).get('stamp1', 'nan')) - stamp_s) < 1e-4]
            if done:
                return time.monotonic() - ended
            time.sleep(0.05)
        return None

    def results(self) -> tuple[list[dict[str, str]], list[tuple[float, Any]], dict[str, str]]:
        """(pair status values, (wall time, odometry) received, the last node status's values)."""
        from msg_adapters.motion import read_odometry

        with self.lock:
            statuses = [_status_values(s) | {'_message': s.message} for s in self.pair_statuses]
            received = [(t, read_odometry(m)) for t, m in self.odoms]
            final = _status_values(self.node_statuses[-1]) if self.node_statuses else {}
        return statuses, received, final

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.ctx)
        self.spinner.join(timeout=5.0)


def live_run(seq: Any, *, rate: float, duration: float, playback: str, params: list[str], settle: float,
             log_path: Path, domain: int) -> dict[str, Any]:
    """One run (module docstring); returns its record."""
    from msg_adapters.stamps import ns_to_sec, sec_to_ns

    frame_msgs = _frame_messages(seq)
    n_sets = int(round(duration * rate))
    order = playback_order(len(seq), n_sets, playback)
    base_s = 1000.0
    stamps = [sec_to_ns(base_s) + sec_to_ns(k / rate) for k in range(n_sets)]

    def frame_of(stamp_s: float) -> int | None:
        """The frame published at a stamp (as the node reports it, in seconds)."""
        k = int(round((stamp_s - base_s) * rate))
        return order[k] if 0 <= k < n_sets else None

    env = {**os.environ, 'ROS_DOMAIN_ID': str(domain)}
    with log_path.open('w') as log:
        proc = subprocess.Popen(node_command(params), env=env, stdout=log, stderr=subprocess.STDOUT)
    client = _LiveClient(domain)
    record: dict[str, Any] = {'sets_sent': n_sets, 'playback': playback, 'rate_hz': rate, 'duration_s': duration}
    publish_wall: dict[int, float] = {}
    try:
        client.wait_subscribed(proc, log_path)
        publish_wall = client.play(frame_msgs, stamps, order, rate)
        newest_paired = client.newest_paired(ns_to_sec(stamps[-1]), settle)
        time.sleep(1.5)  # the node's 1 Hz diagnostics with the final counters
    finally:
        interrupt(proc, timeout=20.0)
        client.close()

    statuses, received, final = client.results()
    record.update(_outcome(statuses, received, final, frame_of, publish_wall, seq.poses))
    record.update(newest_paired_s=newest_paired, exit_code=proc.returncode)
    record['passes'] = bool(not record['resets'] and record['odometry_for_every_processed_set'] and newest_paired is not None)
    return record


def _line(k: int, r: dict[str, Any]) -> str:
    et, er, lat = r['error_translation_m'], r['error_rotation_deg'], r['latency_ms']

    def f(v: float | None, spec: str) -> str:
        return '-' if v is None else format(v, spec)

    return (f"run {k}: {'PASS' if r['passes'] else 'FAIL'} sent {r['sets_sent']} received {r['sets_received']} "
            f"pairs {r['pairs_processed']} odom {r['odometry_messages']} skipped p50 {f(r['skipped_sets']['p50'], '.0f')} "
            f"resets {r['resets'] or 0} ego failures {r['ego_failures'] or 0} newest paired after "
            f"{f(r['newest_paired_s'], '.1f')} s; error p50 {f(et['p50'], '.3f')} m {f(er['p50'], '.2f')} deg, "
            f"max {f(et['max'], '.3f')} m; latency p50 {f(lat['p50'], '.0f')} p95 {f(lat['p95'], '.0f')} ms; exit {r['exit_code']}")


def run(args: argparse.Namespace) -> int:
    """Run the ``live`` subcommand: prints one line per run, a summary and the JSON records."""
    from drisf_ros.eval.odometry import load_sequence

    seq_dir = shared_sequence(args.data)
    if not seq_dir.is_dir():
        print(f'drisf-bench live: the odometry sequence {seq_dir} is not there (the shared data)', file=sys.stderr)
        return 1
    seq = load_sequence(seq_dir)
    if args.profile:
        args.param = [f'profile:={args.profile}', *args.param]
    out = args.out or Path('out/bench_live')
    out.mkdir(parents=True, exist_ok=True)
    print(f'input: {seq_dir} ({len(seq)} frames) at {args.rate} Hz for {args.duration} s, {args.playback}; node params: '
          f"{' '.join(args.param) or 'defaults'}; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs", flush=True)
    records = []
    for k in range(args.runs):
        rec = live_run(seq, rate=args.rate, duration=args.duration, playback=args.playback, params=list(args.param),
                       settle=args.settle, log_path=out / f'run{k}.log', domain=100 + (os.getpid() + k) % 100)
        records.append(rec)
        print(_line(k, rec), flush=True)
    passed = sum(r['passes'] for r in records)
    print(f'{passed} of {len(records)} runs passed')
    summary = {'params': list(args.param), 'sequence': str(seq_dir), 'runs': records, 'passed': passed,
               'median_pairs_per_s': statistics.median(r['pairs_processed'] / r['duration_s'] for r in records)}
    text = json.dumps(summary, indent=2)
    (out / 'live.json').write_text(text)
    if args.json:
        args.json.write_text(text)
    return 0
