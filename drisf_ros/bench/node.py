"""`drisf-bench node`: end-to-end latency and throughput of the ROS node (a benchmark, not a test).

    drisf-bench node [--data DIR] [--sets 6] [--mode paced|rate] [--rate 10] [--scales 1.0 0.5]
                     [--stereo sgbm] [--instances proposals] [--device auto] [--param NAME:=VALUE] [--json FILE]

Runs ``DrisfNode`` in this process beside a publisher node (one private rclpy context, one
executor thread), feeds it a real KITTI odometry sequence (``<shared data>/kitti_odometry/
sequences/s1``, 1226x370 mono8; a rendered 1242x375 rgb8 street when that is absent) at
stamps 1/rate apart, and reads back what the node measured. ``--mode paced`` (default) publishes
the next set when the node has answered the last one, so every pair is two consecutive frames
(the motion of a real 10 Hz camera) and the numbers are the sustainable ones; ``--mode rate``
publishes at ``--rate`` Hz of wall time, whatever the node keeps up with (it drops the sets it
cannot process, newest kept; a pair whose t0 is older than ``max_gap`` resets instead).

- latency: time from the arrival of the message completing set t1 to the last output of the
  pair being published, split into the wait for the worker (the previous pair still running)
  and the service time (pipeline + building the output messages + publishing);
- throughput: processed pairs per second of wall time;
- pipeline time per pair and its split (stereo, flow, instances, solver).

The first pair (warm-up) is left out of the statistics. Python API for drisf-bench:
``add_parsers(sub)`` registers the subcommand, ``run(args)`` runs it.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from drisf_ros.paths import shared_data, shared_sequence

__all__ = ['add_parsers', 'run', 'bench_node']

COMMAND = 'node'


def add_parsers(sub: Any) -> None:
    """Register ``node`` on drisf-bench's subparsers."""
    sp = sub.add_parser(COMMAND, help='end-to-end node latency and throughput at KITTI resolution')
    sp.add_argument('--data', type=Path, default=None, help='shared data folder (default: <repo>/../shared/data or $DRISF_SHARED_DATA)')
    sp.add_argument('--sets', type=int, default=6, help='stereo sets to publish per configuration')
    sp.add_argument('--mode', choices=('paced', 'rate'), default='paced',
                    help='paced: next set once the last is answered; rate: publish at --rate Hz regardless')
    sp.add_argument('--rate', type=float, default=10.0, help='stamp spacing (Hz; KITTI: 10), and the wall rate in --mode rate')
    sp.add_argument('--scales', type=float, nargs='+', default=[1.0, 0.5], help='processing_scale values')
    sp.add_argument('--stereo', default='sgbm', help="stereo provider (sgbm = the fast CPU path; 'auto' = psmnet on CUDA)")
    sp.add_argument('--instances', default='proposals', help='instance provider (default: the node default)')
    sp.add_argument('--device', default='auto')
    sp.add_argument('--profile', choices=('fast', 'balanced', 'accurate'), default=None, help='the node profile (default: its default)')
    sp.add_argument('--param', action='append', default=[], metavar='NAME:=VALUE', help='extra node parameter (repeatable)')
    sp.add_argument('--json', type=Path, default=None, help='also write the records here')


def _frames(data: Path, n: int) -> tuple[list[Any], str]:
    """n StereoFrames at KITTI resolution and a description of where they came from."""
    from drisf_ros.core.stereo_set import StereoFrame

    seq_dir = shared_sequence(data)
    if seq_dir.is_dir():
        from drisf_ros.eval.odometry import load_sequence, read_image

        seq = load_sequence(seq_dir)
        n = min(n, len(seq))
        frames = [StereoFrame(read_image(seq.left[k]), read_image(seq.right[k]), seq.camera, stamp=0.0) for k in range(n)]
        return frames, f'KITTI odometry {seq_dir.name} ({seq.camera.width}x{seq.camera.height} mono8)'
    import cv2

    from drisf_ros.synthetic import make_sequence

    seq = make_sequence(n, width=414, height=125, seed=0)
    cam = seq.camera.scaled(3.0)
    size = (cam.width, cam.height)
    frames = [replace(f, camera=cam, left=cv2.resize(f.left, size, interpolation=cv2.INTER_CUBIC),
                      right=cv2.resize(f.right, size, interpolation=cv2.INTER_CUBIC)) for f in seq.frames]
    return frames, f'synthetic street (upscaled to {cam.width}x{cam.height} rgb8; {seq_dir} not found)'


def _parse_param(text: str) -> tuple[str, Any]:
    name, _, raw = text.partition(':=')
    for cast in (int, float):
        try:
            return name, cast(raw)
        except ValueError:
            pass
    if raw in ('true', 'false'):
        return name, raw == 'true'
    return name, raw


def bench_node(frames: list[Any], *, scale: float, rate: float, stereo: str, instances: str, device: str,
               paced: bool = True, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Publish ``frames`` (stamps 1/rate apart) into a fresh node; return the measured record."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from drisf_ros.ros.node import DrisfNode
    from msg_adapters.camera_info import camera_info_msgs_from_stereo
    from msg_adapters.factory import RCLPY_TYPES
    from msg_adapters.image import array_to_image
    from msg_adapters.stamps import make_header, sec_to_ns

    encoding = 'mono8' if frames[0].left.ndim == 2 else 'rgb8'
    msgs = []
    for k, f in enumerate(frames):
        header = make_header(sec_to_ns(100.0 + k / rate), 'camera')
        info_l, info_r = camera_info_msgs_from_stereo(f.camera, header)
        msgs.append((array_to_image(f.left, encoding, header), array_to_image(f.right, encoding, header), info_l, info_r))

    params = {'stereo': stereo, 'instances': instances, 'device': device, 'processing_scale': float(scale), **(extra or {})}
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    node = DrisfNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in params.items()])
    source = rclpy.create_node('drisf_bench_source', context=ctx)
    image, info = RCLPY_TYPES['sensor_msgs/msg/Image'], RCLPY_TYPES['sensor_msgs/msg/CameraInfo']
    pubs = [source.create_publisher(t, name, 10) for t, name in (
        (image, 'left/image_rect'), (image, 'right/image_rect'), (info, 'left/camera_info'), (info, 'right/camera_info'))]
    odoms: list[Any] = []
    source.create_subscription(RCLPY_TYPES['nav_msgs/msg/Odometry'], '/drisf_node/odom', odoms.append, 10)
    executor.add_node(node)
    executor.add_node(source)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        deadline = time.monotonic() + 10.0
        while not all(p.get_subscription_count() for p in pubs) and time.monotonic() < deadline:
            time.sleep(0.05)
        start = time.monotonic()
        t_next = start
        for k, m in enumerate(msgs):
            for pub, msg in zip(pubs, m):
                pub.publish(msg)
            if paced:
                answered = lambda: sum(node.counter(f'sets/{kind}') for kind in ('primed', 'processed', 'reset', 'failed'))  # noqa: E731
                while answered() < k + 1 and time.monotonic() - start < 3600:
                    time.sleep(0.01)
            else:
                t_next += 1.0 / rate
                time.sleep(max(0.0, t_next - time.monotonic()))
        feed_end = time.monotonic()
        deadline = feed_end + 600.0
        while not node.idle() and time.monotonic() < deadline:
            time.sleep(0.05)
        elapsed = time.monotonic() - start
        log = list(node.latency_log)
        processed = len(log)
        dropped = node.queue.dropped
        providers = dict(node.pipeline.providers)
        threads = node.torch_threads
    finally:
        executor.shutdown()
        node.destroy_node()
        source.destroy_node()
        rclpy.try_shutdown(context=ctx)
        spinner.join(timeout=5.0)

    return _record(log, frames, scale=scale, rate=rate, paced=paced, processed=processed, dropped=dropped,
                   elapsed=elapsed, odometry_messages=len(odoms), providers=providers, threads=threads)


def _record(log: list[dict[str, Any]], frames: list[Any], *, scale: float, rate: float, paced: bool, processed: int,
            dropped: int, elapsed: float, odometry_messages: int, providers: dict[str, str], threads: int) -> dict[str, Any]:
    """The benchmark record from the node's per-pair latency log (the first pair, warm-up, left out)."""
    steady = log[1:] if len(log) > 1 else log

    def mean(key: str) -> float:
        values = [x.get(key, 0.0) for x in steady]
        return statistics.mean(values) if values else float('nan')

    lat = [x['latency_ms'] for x in steady]
    split = {k: mean(f'pipeline.{k}_ms') for k in ('stereo', 'flow', 'instances', 'solver')}
    service = [x['latency_ms'] - x['wait_ms'] for x in steady]
    h, w = frames[0].left.shape[:2]
    return {
        'mode': 'paced' if paced else 'rate',
        'width': w,
        'height': h,
        'processing_scale': scale,
        'input_rate_hz': rate,
        'sets': len(frames),
        'pairs_processed': processed,
        'sets_dropped': dropped,
        'wall_s': elapsed,
        'throughput_hz': processed / elapsed if elapsed > 0 else 0.0,
        'latency_ms_mean': statistics.mean(lat) if lat else float('nan'),
        'latency_ms_median': statistics.median(lat) if lat else float('nan'),
        'latency_ms_max': max(lat) if lat else float('nan'),
        'queue_wait_ms_mean': mean('wait_ms'),
        'service_ms_mean': statistics.mean(service) if service else float('nan'),
        'pipeline_ms_mean': mean('pipeline_ms'),
        'messages_ms_mean': mean('messages_ms'),
        'publish_ms_mean': mean('publish_ms'),
        'pipeline_split_ms': split,
        'max_rate_hz': 1e3 / statistics.mean(service) if service else float('nan'),
        'ego_failures': sum(not x['ego_ok'] for x in log),
        'odometry_messages': odometry_messages,
        'providers': providers,
        'torch_threads': threads,
    }



def _table(records: list[dict[str, Any]]) -> str:
    head = (f"{'scale':>5} {'size':>9} {'in Hz':>5} {'pairs':>5} {'drop':>4} {'lat mean':>9} {'lat med':>8} {'lat max':>8} "
            f"{'wait':>6} {'service':>7} {'thru Hz':>7} {'stereo':>7} {'flow':>6} {'inst':>6} {'solver':>7} {'msgs':>5} {'pub':>4}  providers")
    lines = [head]
    for r in records:
        s = r['pipeline_split_ms']
        prov = ', '.join(f'{k}={v}' for k, v in r['providers'].items())
        lines.append(
            f"{r['processing_scale']:>5.2f} {r['width']:>4}x{r['height']:<4} {r['input_rate_hz']:>5.1f} {r['pairs_processed']:>5} "
            f"{r['sets_dropped']:>4} {r['latency_ms_mean']:>7.0f}ms {r['latency_ms_median']:>6.0f}ms {r['latency_ms_max']:>6.0f}ms "
            f"{r['queue_wait_ms_mean']:>4.0f}ms {r['service_ms_mean']:>5.0f}ms {r['throughput_hz']:>7.2f} {s.get('stereo', 0):>5.0f}ms "
            f"{s.get('flow', 0):>4.0f}ms {s.get('instances', 0):>4.0f}ms {s.get('solver', 0):>5.0f}ms {r['messages_ms_mean']:>3.0f}ms "
            f"{r['publish_ms_mean']:>2.0f}ms  {prov}"
        )
    return '\n'.join(lines)


def run(args: argparse.Namespace) -> int:
    """Run the ``node`` subcommand; prints a table and the JSON records."""
    if args.command != COMMAND:
        msg = f'drisf_ros.bench.node runs only the {COMMAND!r} subcommand, got {args.command!r}'
        raise SystemExit(msg)
    frames, source = _frames(args.data or shared_data(), args.sets)
    how = 'each once the last is answered' if args.mode == 'paced' else f'at {args.rate} Hz'
    print(f'input: {len(frames)} sets of {source}, stamps {1 / args.rate:.3f} s apart, {how}; '
          f'load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs', flush=True)
    extra = dict(_parse_param(p) for p in args.param)
    if args.profile:
        extra = {'profile': args.profile, **extra}
    records = []
    for scale in args.scales:
        rec = bench_node(frames, scale=scale, rate=args.rate, stereo=args.stereo, instances=args.instances,
                         device=args.device, paced=args.mode == 'paced', extra=extra)
        rec['source'] = source
        records.append(rec)
        print(f"scale {scale}: {rec['pairs_processed']} pairs, latency {rec['latency_ms_mean']:.0f} ms", flush=True)
    print(_table(records))
    text = json.dumps(records, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text)
    return 0
