"""``drisf-bench solver``: Gauss-Newton and RANSAC time vs instances and points.

    drisf-bench solver [--instances 1 4 16 64] [--points 1000 10000 20000 100000]
                       [--iterations 10] [--device cpu] [--kernel eager fused] [--json FILE]
                       [--breakdown INSTANCES POINTS]   (where one solve's time goes, per operator)
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from dataclasses import replace

import torch

from drisf_ros.bench.timing import synchronize
from drisf_ros.core import fused
from drisf_ros.core.gauss_newton import GaussNewtonConfig, solve
from drisf_ros.core.geometry import StereoCamera, se3_exp, transform_points
from drisf_ros.core.problem import InstanceProblem, photometric_image
from drisf_ros.core.ransac import RansacConfig, ransac

KITTI = StereoCamera(fx=721.5377, fy=721.5377, cx=609.5593, cy=172.854, baseline=0.5372, width=1242, height=375)


def random_problem(instances: int, points: int, *, chunk: int = 2048, device: str = 'cpu', seed: int = 0,
                   dtype: torch.dtype = torch.float32) -> tuple[InstanceProblem, torch.Tensor]:
    """A solver problem with ``instances`` x ``points`` synthetic correspondences and its true motions.

    Laid out the way ``build_problem`` lays out a real frame: each instance is a run of pixels in
    raster order (instance i starts ``i * points`` pixels into the image, wrapping), at a depth
    of 10-30 m that varies smoothly across it, so neighbouring points sample neighbouring t1
    pixels. Each instance has its own motion; flow and t1 points follow it exactly; the t1 image
    is a smooth random texture.
    """
    gen = torch.Generator().manual_seed(seed)
    cam = KITTI
    per = -(-points // chunk)
    k = instances * per
    c = chunk
    ci = torch.arange(instances).repeat_interleave(per)
    slot = torch.arange(per * c, dtype=torch.long).repeat(instances).reshape(k, c)
    valid = slot < points
    n_pixels = cam.width * cam.height
    flat = (ci[:, None] * points + slot) % n_pixels
    u = (flat % cam.width).to(torch.float64)
    v = torch.div(flat, cam.width, rounding_mode='floor').to(torch.float64)
    base = 10 + 20 * torch.rand(instances, generator=gen, dtype=torch.float64)
    z = base[ci][:, None] * (1 + 0.05 * torch.sin(u / 40.0) * torch.cos(v / 25.0))
    x0 = torch.stack([(u - cam.cx) * z / cam.fx, (v - cam.cy) * z / cam.fy, z], dim=-1)
    xi = torch.randn(instances, 6, generator=gen, dtype=torch.float64) * torch.tensor([0.3, 0.05, 0.5, 0.01, 0.02, 0.01], dtype=torch.float64)
    motions = se3_exp(xi)
    x1 = transform_points(motions[ci], x0)
    uv1 = torch.stack([cam.fx * x1[..., 0] / x1[..., 2] + cam.cx, cam.fy * x1[..., 1] / x1[..., 2] + cam.cy], dim=-1)
    pixels = torch.stack([u, v], dim=-1)
    small = torch.rand(1, 1, cam.height // 8, cam.width // 8, generator=gen)
    grey1 = torch.nn.functional.interpolate(small, size=(cam.height, cam.width), mode='bicubic', align_corners=True)[0, 0]
    prob = InstanceProblem(
        instance_ids=torch.arange(instances, device=device),
        chunk_instance=ci.to(device),
        pixels=pixels.to(device, dtype),
        points0=x0.to(device, dtype),
        points1=x1.to(device, dtype),
        flow=(uv1 - pixels).to(device, dtype),
        intensity0=torch.rand(k, c, generator=gen).to(device, dtype),
        valid=valid.to(device),
        flow_valid=valid.to(device),
        rigid_valid=valid.to(device),
        image1=photometric_image(grey1).to(device, dtype),
        camera=cam,
    )
    return prob, motions.to(device, dtype)


def _solver_case(n_inst: int, n_pts: int, device: str) -> tuple:
    """The timed problem: the paper's default energies (all three on every instance), RANSAC's
    inliers all points, a start 0.01 (rad, m) off the true motions."""
    prob, truth = random_problem(n_inst, n_pts, device=device)
    weights = torch.ones(n_inst, 3, device=device)
    alpha = prob.valid.to(prob.points0.dtype)
    active = torch.ones(n_inst, dtype=torch.bool, device=device)
    init = se3_exp(torch.full((n_inst, 6), 0.01, device=device)) @ truth
    return prob, init, alpha, weights, active


def bench_solver(instances: list[int], points: list[int], iterations: int, device: str, repeats: int = 3,
                 kernel: str = 'auto') -> list[dict]:
    records = []
    config = GaussNewtonConfig(max_iterations=iterations, fixed_iterations=True, kernel=kernel)
    for n_inst in instances:
        for n_pts in points:
            prob, init, alpha, weights, active = _solver_case(n_inst, n_pts, device)
            rs_cfg = RansacConfig(kernel=kernel)
            ransac(prob, prob.rigid_valid, rs_cfg)  # warm-up
            solve(prob, init, alpha, weights, active, replace(config, max_iterations=1))
            gn_ms, rs_ms = [], []
            for _ in range(repeats):
                synchronize(device)
                t = time.perf_counter()
                ransac(prob, prob.rigid_valid, rs_cfg)
                synchronize(device)
                rs_ms.append((time.perf_counter() - t) * 1e3)
                t = time.perf_counter()
                result = solve(prob, init, alpha, weights, active, config)
                synchronize(device)
                gn_ms.append((time.perf_counter() - t) * 1e3)
            records.append({
                'device': device,
                'kernel': kernel,
                'instances': n_inst,
                'points': n_pts,
                'iterations': int(result.iterations.max()),
                'ms': min(gn_ms),
                'ransac_ms': min(rs_ms),
            })
            print(f"{device:>5} {kernel:>5} {n_inst:>4} inst x {n_pts:>7} pts  GN {records[-1]['iterations']:>2} it "
                  f"{records[-1]['ms']:9.1f} ms   RANSAC {records[-1]['ransac_ms']:9.1f} ms", flush=True)
    return records


@contextlib.contextmanager
def _quiet_stderr():
    """File descriptor 2 to /dev/null for the duration (C++ logging bypasses sys.stderr)."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, 'w') as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def solver_breakdown(n_inst: int, n_pts: int, iterations: int, device: str, kernel: str, *, top: int = 12,
                     repeats: int = 3) -> dict:
    """Self CPU time per solve of the top operators (torch.profiler), the compiled kernel's calls
    counted as the operator ``drisf_kernel``: where the time of ``bench_solver``'s solve goes."""
    from torch.profiler import profile

    prob, init, alpha, weights, active = _solver_case(n_inst, n_pts, device)
    config = GaussNewtonConfig(max_iterations=iterations, fixed_iterations=True, kernel=kernel)
    for runs in (1, repeats):  # the first: warm-up (buffers, the kernel's build, the profiler's first use)
        prof = profile()
        with _quiet_stderr():  # torch's profiler logs its own start and stop there
            prof.start()
        t = time.perf_counter()
        for _ in range(runs):
            solve(prob, init, alpha, weights, active, config)
        synchronize(device)
        wall_ms = (time.perf_counter() - t) * 1e3 / runs
        with _quiet_stderr():
            prof.stop()
    ops = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    rows = [{'op': e.key, 'calls': e.count / repeats, 'self_ms': e.self_cpu_time_total / 1e3 / repeats} for e in ops]
    return {'device': device, 'kernel': kernel, 'instances': n_inst, 'points': n_pts, 'iterations': iterations,
            'profiled_ms': wall_ms, 'ops': rows[:top], 'other_ops_ms': sum(r['self_ms'] for r in rows[top:])}


def print_breakdown(record: dict) -> None:
    print(f"{record['device']} {record['kernel']}: one solve of {record['instances']} inst x {record['points']} pts x "
          f"{record['iterations']} steps, {record['profiled_ms']:.1f} ms under the profiler; self time per solve:")
    for row in record['ops']:
        print(f"  {row['op']:<36} {row['calls']:8.0f} calls {row['self_ms']:9.2f} ms")
    print(f"  {'(all other operators)':<36} {'':>14} {record['other_ops_ms']:9.2f} ms")


def default_kernels(device: str) -> list[str]:
    """Eager torch, and the fused kernel where it serves this device (float32 problems)."""
    try:
        return ['eager', 'fused'] if fused.available('fused', torch.float32, torch.device(device)) else ['eager']
    except fused.KernelUnavailable as err:
        print(f'drisf-bench: the fused kernel is not timed on {device}: {err}', file=sys.stderr)
        return ['eager']


def streaming_floor_ms(device: str, repeats: int = 5) -> float:
    """Time of ten sums over a 16 x 20000 x 16 float32 tensor: the memory-streaming floor."""
    x = torch.rand(16, 20000, 16, device=device)
    best = float('inf')
    for _ in range(repeats):
        synchronize(device)
        t = time.perf_counter()
        for _ in range(10):
            x.sum(dim=1)
        synchronize(device)
        best = min(best, (time.perf_counter() - t) * 1e3)
    return best


COMMAND = 'solver'


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """The ``solver`` subcommand of drisf-bench."""
    sp = sub.add_parser('solver', help='Gauss-Newton and RANSAC time vs instances and points')
    sp.add_argument('--instances', type=int, nargs='+', default=[1, 4, 16, 64])
    sp.add_argument('--points', type=int, nargs='+', default=[1000, 10000, 20000, 100000])
    sp.add_argument('--iterations', type=int, default=10)
    sp.add_argument('--device', nargs='+', default=None, help='cpu and/or cuda (default: cpu, plus cuda when present)')
    sp.add_argument('--kernel', nargs='+', choices=fused.KERNELS, default=None,
                    help='energy evaluation (default: eager, and fused where the compiled kernel serves the device)')
    sp.add_argument('--json', type=str, default=None)
    sp.add_argument('--breakdown', type=int, nargs=2, metavar=('INSTANCES', 'POINTS'), default=None,
                    help='also profile one solve of this size per kernel: self time of the top operators')


def run(args: argparse.Namespace) -> int:
    devices = args.device or (['cpu', 'cuda'] if torch.cuda.is_available() else ['cpu'])
    records = []
    for device in devices:
        floor = streaming_floor_ms(device)
        print(f'{device}: streaming floor (10 x sum of 16x20000x16 float32): {floor:.2f} ms  threads={torch.get_num_threads()}')
        kernels = args.kernel or default_kernels(device)
        for kernel in kernels:
            records += bench_solver(args.instances, args.points, args.iterations, device, kernel=kernel)
        records.append({'device': device, 'floor_ms': floor})
        if args.breakdown:
            for kernel in kernels:
                records.append({'breakdown': solver_breakdown(*args.breakdown, args.iterations, device, kernel)})
                print_breakdown(records[-1]['breakdown'])
    if args.json:
        with open(args.json, 'w') as fh:
            json.dump(records, fh, indent=2)
    return 0
