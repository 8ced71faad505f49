"""`drisf-bench cues`: accuracy and time of each cue provider on KITTI and synthetic frames.

    drisf-bench cues [--kitti ROOT] [--synthetic N] [--size WxH] [--json FILE] [--device D ...]
                     [--stereo psmnet sgbm] [--flow dis] [--matches sift] [--repeats 3]

Per provider and dataset one record (JSON list): ``kind`` ('stereo' | 'flow' | 'matches'),
``provider``, ``dataset`` ('kitti' | 'synthetic'), ``device``, ``frames``, ``ms`` (median time per
pair: one left/right pair for stereo, one t0/t1 pair for flow and matches; PSM-Net and RAFT run once per
frame, the others ``--repeats`` times), and:

- stereo: ``D1-all`` (% outliers over valid ``disp_occ_0`` GT, devkit rule, the estimate's holes
  filled by the devkit's background interpolation), ``est/D1-all`` (only where the estimate is
  valid), ``noc/D1-all``, ``density`` (%), ``EPE`` and ``est/EPE`` (mean absolute error, px);
- flow: the same with ``Fl-all`` (the provider's validity mask applied, holes filled as the
  devkit does), ``dense/Fl-all`` and ``dense/EPE`` (the dense output wherever finite, mask not applied);
- matches: ``matches`` (mean count per pair), ``with_gt`` (matches whose t0 pixel has valid GT
  flow), ``outliers`` (% of those with an error > 3 px and > 5 %), ``EPE`` (mean px), ``median_EPE``.

KITTI frames here are training frames; PSM-Net's and RAFT's KITTI 2015 weights were fine-tuned on them.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from drisf_ros.bench.timing import timed
from drisf_ros.core.geometry import StereoCamera
from drisf_ros.eval.kitti import Valued

CPU_ONLY = ('sgbm', 'dis', 'sift', 'orb')  # classical providers: run once, on the CPU
SLOW = ('psmnet', 'raft', 'raft_small')  # timed once per frame


@dataclass
class CueFrame:
    """One pair of stereo sets with the ground truth the cue metrics need (``KittiFrame.gt`` layout)."""

    dataset: str
    frame_id: str
    left0: np.ndarray
    right0: np.ndarray
    left1: np.ndarray
    camera: StereoCamera
    gt: dict[str, Valued]


def kitti_frames(root: str | Path) -> list[CueFrame]:
    from drisf_ros.eval import kitti

    out = []
    for fid in kitti.list_frames(root):
        f = kitti.load_frame(root, fid)
        out.append(CueFrame('kitti', fid, f.left0, f.right0, f.left1, f.camera, dict(f.gt)))
    return out


def synthetic_frames(n: int, width: int, height: int, seed: int = 0) -> list[CueFrame]:
    from drisf_ros import synthetic
    from drisf_ros.eval.items import synthetic_ground_truth

    if n <= 0:
        return []
    seq = synthetic.make_sequence(n + 1, width=width, height=height, seed=seed)
    out = []
    for k in range(n):
        pair = seq.pair(k)
        gt, _ = synthetic_ground_truth(pair)
        out.append(CueFrame('synthetic', f'{k:06d}', pair.frame0.left, pair.frame0.right, pair.frame1.left, pair.camera, gt))
    return out


def _gt_subset(gt: dict[str, Valued], keys: Sequence[str]) -> dict[str, Valued]:
    return {k: gt[k] for k in keys if k in gt}


def provider_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """'dis:preset=fast,fb_check=false' -> ('dis', {'preset': 'fast', 'fb_check': False}): a
    provider and its constructor options (ints, floats, true/false and words)."""
    name, _, rest = spec.partition(':')
    options: dict[str, Any] = {}
    for item in filter(None, rest.split(',')):
        key, sep, raw = item.partition('=')
        if not sep or not key:
            msg = f"provider options are key=value pairs after ':', e.g. dis:preset=fast; got {item!r} in {spec!r}"
            raise ValueError(msg)
        value: Any = raw
        if raw in ('true', 'false'):
            value = raw == 'true'
        else:
            for cast in (int, float):
                try:
                    value = cast(raw)
                    break
                except ValueError:
                    pass
        options[key] = value
    return name, options


def bench_stereo(spec: str, frames: Sequence[CueFrame], device: str, repeats: int, log=None) -> dict[str, Any]:
    from drisf_ros.cues import registry
    from drisf_ros.eval.metrics import SceneFlowEstimate, SceneFlowScores

    name, options = provider_spec(spec)
    provider = registry.make_stereo(name, device=None if name in CPU_ONLY else device, **options)
    scores = SceneFlowScores()
    times: list[float] = []
    reps = 1 if name in SLOW else repeats
    with torch.inference_mode():
        for f in frames:
            (disp, valid), t = timed(lambda f=f: provider.disparity(f.left0, f.right0, f.camera), reps, device)
            times += t
            gt = _gt_subset(f.gt, ('disp_occ_0', 'disp_noc_0'))
            if gt:
                scores.add(SceneFlowEstimate(disp0=disp, disp0_valid=valid), gt)
            if log:
                log(f'stereo {name} {device} {f.dataset} {f.frame_id}: {statistics.median(t):.0f} ms')
    s = scores.summary() if scores.frames else {}
    return {'kind': 'stereo', 'provider': spec, 'dataset': frames[0].dataset, 'device': device, 'frames': len(frames),
            'D1-all': s.get('D1-all'), 'est/D1-all': s.get('est/D1-all'), 'noc/D1-all': s.get('noc/D1-all'),
            'density': s.get('density/D1'), 'EPE': s.get('EPE/D1'), 'est/EPE': s.get('est/EPE/D1'),
            'ms': statistics.median(times), 'runs': len(times)}


def bench_flow(spec: str, frames: Sequence[CueFrame], device: str, repeats: int, log=None) -> dict[str, Any]:
    from drisf_ros.cues import registry
    from drisf_ros.eval.metrics import SceneFlowEstimate, SceneFlowScores

    name, options = provider_spec(spec)
    provider = registry.make_flow(name, device=None if name in CPU_ONLY else device, **options)
    scores, dense = SceneFlowScores(), SceneFlowScores()
    times: list[float] = []
    reps = 1 if name in SLOW else repeats
    with torch.inference_mode():
        for f in frames:
            (flow, valid), t = timed(lambda f=f: provider.flow(f.left0, f.left1), reps, device)
            times += t
            gt = _gt_subset(f.gt, ('flow_occ', 'flow_noc'))
            if gt:
                scores.add(SceneFlowEstimate(flow=flow, flow_valid=valid), gt)
                dense.add(SceneFlowEstimate(flow=flow, flow_valid=np.isfinite(flow).all(-1)), gt)
            if log:
                log(f'flow {name} {device} {f.dataset} {f.frame_id}: {statistics.median(t):.0f} ms')
    s = scores.summary() if scores.frames else {}
    d = dense.summary() if dense.frames else {}
    return {'kind': 'flow', 'provider': spec, 'dataset': frames[0].dataset, 'device': device, 'frames': len(frames),
            'Fl-all': s.get('Fl-all'), 'est/Fl-all': s.get('est/Fl-all'), 'noc/Fl-all': s.get('noc/Fl-all'),
            'dense/Fl-all': d.get('Fl-all'), 'density': s.get('density/Fl'), 'EPE': s.get('EPE/Fl'),
            'est/EPE': s.get('est/EPE/Fl'), 'dense/EPE': d.get('EPE/Fl'), 'ms': statistics.median(times), 'runs': len(times)}


def match_errors(matches: np.ndarray, gt_flow: Valued) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) [u0, v0, u1, v1] matches and (flow (H, W, 2), valid) GT -> (end-point errors, outlier) of
    the matches whose rounded t0 pixel has valid GT (devkit rule: > 3 px and > 5 % of |GT|)."""
    flow, valid = gt_flow
    h, w = valid.shape
    if len(matches) == 0:
        return np.zeros(0), np.zeros(0, bool)
    u = np.clip(np.rint(matches[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.rint(matches[:, 1]).astype(int), 0, h - 1)
    ok = valid[v, u]
    est = matches[ok, 2:4] - matches[ok, 0:2]
    ref = flow[v[ok], u[ok]]
    err = np.linalg.norm(est - ref, axis=1)
    mag = np.linalg.norm(ref, axis=1)
    with np.errstate(divide='ignore', invalid='ignore'):
        out = (err > 3.0) & (err / mag > 0.05)
    return err, out


def bench_matches(name: str, frames: Sequence[CueFrame], device: str, repeats: int, log=None) -> dict[str, Any]:
    from drisf_ros.cues import registry

    times: list[float] = []
    counts: list[int] = []
    errs: list[np.ndarray] = []
    outs: list[np.ndarray] = []
    for f in frames:
        m = np.zeros((0, 4), np.float32)
        t: list[float] = []
        for _ in range(max(repeats, 1)):
            # A fresh provider each run: providers cache per-image features across calls.
            provider = registry.make_matches(name)
            start = time.perf_counter()
            m = provider.matches(f.left0, f.left1)
            t.append((time.perf_counter() - start) * 1e3)
        times += t
        counts.append(len(m))
        if 'flow_occ' in f.gt:
            e, o = match_errors(m, f.gt['flow_occ'])
            errs.append(e)
            outs.append(o)
        if log:
            log(f'matches {name} {f.dataset} {f.frame_id}: {len(m)} matches, {statistics.median(t):.0f} ms')
    e = np.concatenate(errs) if errs else np.zeros(0)
    o = np.concatenate(outs) if outs else np.zeros(0, bool)
    return {'kind': 'matches', 'provider': name, 'dataset': frames[0].dataset, 'device': 'cpu', 'frames': len(frames),
            'matches': float(np.mean(counts)), 'with_gt': int(len(e)),
            'outliers': 100.0 * float(o.mean()) if len(o) else None,
            'EPE': float(e.mean()) if len(e) else None, 'median_EPE': float(np.median(e)) if len(e) else None,
            'ms': statistics.median(times), 'runs': len(times)}


def bench_cues(frames_by_dataset: dict[str, list[CueFrame]], *, stereo: Sequence[str], flow: Sequence[str],
               matches: Sequence[str], devices: Sequence[str], repeats: int = 3, log=None) -> list[dict[str, Any]]:
    """Every requested provider on every dataset (and device, for learned providers) -> records."""
    from drisf_ros.cues.base import CueUnavailableError

    records: list[dict[str, Any]] = []
    jobs = [('stereo', n, bench_stereo) for n in stereo] + [('flow', n, bench_flow) for n in flow] \
        + [('matches', n, bench_matches) for n in matches if n != 'none']
    for kind, name, fn in jobs:
        for device in (['cpu'] if provider_spec(name)[0] in CPU_ONLY else devices):
            for dataset, frames in frames_by_dataset.items():
                if not frames:
                    continue
                try:
                    records.append(fn(name, frames, device, repeats, log))
                except CueUnavailableError as err:
                    records.append({'kind': kind, 'provider': name, 'dataset': dataset, 'device': device,
                                    'unavailable': str(err)})
                    if log:
                        log(f'{kind} {name} on {device}: unavailable: {err}')
    return records


def _f(v: Any, digits: int = 2) -> str:
    return '-' if v is None else f'{v:.{digits}f}'


def format_table(records: Sequence[dict[str, Any]]) -> str:
    """A plain-text table of the records."""
    head = f"{'kind':<8} {'provider':<28} {'dataset':<9} {'device':<6} {'outl. %':>8} {'est/ %':>7} {'EPE px':>7} {'density':>7} {'ms':>9}  extra"
    lines = [head, '-' * len(head)]
    for r in records:
        if 'unavailable' in r:
            lines.append(f"{r['kind']:<8} {r['provider']:<28} {r['dataset']:<9} {r['device']:<6} unavailable: {r['unavailable']}")
            continue
        if r['kind'] == 'matches':
            lines.append(f"{r['kind']:<8} {r['provider']:<28} {r['dataset']:<9} {r['device']:<6} {_f(r['outliers']):>8} {'':>7} "
                         f"{_f(r['EPE']):>7} {'':>7} {_f(r['ms'], 1):>9}  {r['matches']:.0f} matches, {r['with_gt']} with GT, median EPE {_f(r['median_EPE'])}")
            continue
        key = 'D1-all' if r['kind'] == 'stereo' else 'Fl-all'
        extra = f"noc {_f(r.get('noc/' + key))}"
        if r['kind'] == 'flow':
            extra += f", dense {_f(r.get('dense/Fl-all'))} % / {_f(r.get('dense/EPE'))} px"
        lines.append(f"{r['kind']:<8} {r['provider']:<28} {r['dataset']:<9} {r['device']:<6} {_f(r.get(key)):>8} "
                     f"{_f(r.get('est/' + key)):>7} {_f(r.get('EPE')):>7} {_f(r.get('density'), 1):>7} {_f(r['ms'], 1):>9}  {extra}")
    return '\n'.join(lines)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split('x'))
    except ValueError as err:
        msg = f"size must be WIDTHxHEIGHT, got '{text}'"
        raise argparse.ArgumentTypeError(msg) from err
    return w, h


def add_parsers(sub) -> None:
    """Register ``cues`` on drisf-bench's subparsers."""
    p = sub.add_parser('cues', help='accuracy and time of the cue providers on KITTI and synthetic frames')
    p.add_argument('--kitti', default=None, help='KITTI Scene Flow folder (e.g. ../shared/data/kitti_sf15)')
    p.add_argument('--synthetic', type=int, default=2, help='number of synthetic pairs (0: none)')
    p.add_argument('--size', type=_size, default=(1242, 375), help='synthetic image size WxH (default KITTI 1242x375)')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--stereo', nargs='*', default=['psmnet', 'sgbm'], help="providers, each optionally with options: sgbm:block_size=3,mode=hh")
    p.add_argument('--flow', nargs='*', default=['dis'], help='providers, each optionally with options: dis:preset=fast')
    p.add_argument('--matches', nargs='*', default=['sift'])
    p.add_argument('--device', nargs='+', default=None, help='cpu and/or cuda for learned providers (default: cpu, plus cuda when present)')
    p.add_argument('--repeats', type=int, default=3, help='timed runs per frame of the fast providers (median reported)')
    p.add_argument('--json', default=None, help='write the records here')


def run(args: argparse.Namespace) -> int:
    if args.command != 'cues':
        print(f'drisf-bench: unknown command {args.command!r}', file=sys.stderr)
        return 2

    def log(text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    devices = args.device or (['cpu', 'cuda'] if torch.cuda.is_available() else ['cpu'])
    datasets: dict[str, list[CueFrame]] = {}
    if args.kitti:
        datasets['kitti'] = kitti_frames(args.kitti)
    w, h = args.size
    datasets['synthetic'] = synthetic_frames(args.synthetic, w, h, args.seed)
    if not any(datasets.values()):
        print('drisf-bench cues: no frames (give --kitti ROOT and/or --synthetic N > 0)', file=sys.stderr)
        return 1
    log('frames: ' + ', '.join(f'{k} {len(v)}' for k, v in datasets.items())
        + f'; torch threads {torch.get_num_threads()}; devices {devices}')
    records = bench_cues(datasets, stereo=args.stereo, flow=args.flow, matches=args.matches, devices=devices,
                         repeats=args.repeats, log=log)
    print(format_table(records))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(records, indent=2) + '\n')
    return 0
