"""`drisf-bench gpu`: the GPU profile's whole check in one run and one JSON (docs/gpu.md).

    python -m drisf_ros.bench.gpu --kit gpu_kit --out $OUT/gpu_bench.json     (on the GPU machine)
    drisf-bench gpu --kit gpu_kit --device cpu --small                        (the CPU path CI runs)

Reads the kit that ``drisf-bench gpu-kit`` writes (fp16 weights, two KITTI 2015 frames) and runs
the pipeline with PSM-Net (fp16 autocast) and RAFT ('kitti' weights, fp16; also RAFT-small) on
the device, instances (motion proposals) on the CPU, and the eager torch solver on the device:

1. each network alone: eager time, then channels-last 3D volumes (PSM-Net) and ``torch.compile``
   (RAFT with CUDA graphs) each tried under a time limit and kept only where faster with the same
   output (``gpu_optimise``); cuDNN autotuning is on for CUDA;
2. the pipeline per pair: eager networks, then the chosen ones, then RAFT-small: per-stage ms
   (stereo = two PSM-Net maps a pair; flow; instances; solve), pairs/s (and the streaming rate,
   where a sequence reuses t0's map), peak GPU memory, and KITTI accuracy on the kit's frames
   (devkit D1/D2/Fl/SF, all/bg/fg, for the pipeline's rigid outputs and the raw cues).

Everything the check did is in the JSON: device, torch, which optimisations took effect and why
others did not, errors of a stage that failed (the rest still runs). The whole check keeps to
``--budget-s`` (default 270 s); the last lines printed are a table. Imports no ROS or bag package
(test/bench/test_bench_gpu.py runs it with those blocked).
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import torch

from drisf_ros.bench.gpu_kit import read_kit
from drisf_ros.bench.gpu_optimise import Budget, optimise
from drisf_ros.bench.timing import synchronize

SCHEMA = 'drisf-bench-gpu/1'
STAGES = ('stereo', 'flow', 'instances', 'solver')  # the pipeline's own timing names
ACCURACY_KEYS = tuple(f'{m}-{r}' for m in ('D1', 'D2', 'Fl', 'SF') for r in ('all', 'bg', 'fg')) + ('EPE/D1', 'EPE/Fl')
FLOWS = ('raft', 'raft_small')
TRAINED_NOTE = ("PSM-Net's KITTI 2015 and RAFT's 'kitti' weights were fine-tuned on KITTI 2015 training, which holds "
                "these frames: their D1/Fl here are optimistic; raft_small (synthetic data only) did not see them")


@dataclass
class Settings:
    kit: Path
    out: Path
    device: str
    small: bool
    scale: float
    repeats: int
    warmup: int
    flows: tuple[str, ...]
    frames: tuple[str, ...] | None
    raft_iterations: int
    solver_iterations: int | None
    max_disparity: int
    compile: bool
    budget_s: float
    compile_timeout_s: float
    reserve_s: float


def add_arguments(parser: Any) -> None:
    parser.add_argument('--kit', type=Path, default=Path('gpu_kit'), help='the folder drisf-bench gpu-kit wrote (default: gpu_kit)')
    parser.add_argument('--out', type=Path, default=None, help='JSON file (default: $OUT/gpu_bench.json when $OUT is set, else gpu_bench.json)')
    parser.add_argument('--device', default=None, help='cuda, cuda:N or cpu (default: cuda where torch sees one)')
    parser.add_argument('--small', action='store_true', help='the CPU check: --scale 0.25, RAFT 4 iterations, 10 Gauss-Newton steps, '
                        'one timed pair a frame, no warm-up')
    parser.add_argument('--scale', type=float, default=None, help='processing scale (default 1.0; --small 0.25)')
    parser.add_argument('--repeats', type=int, default=None, help='timed pairs a frame (default 3; --small 1)')
    parser.add_argument('--warmup', type=int, default=None, help='untimed pairs a frame before them (default 1; --small 0)')
    parser.add_argument('--frames', nargs='+', default=None, help="the kit's frames to run (default: all)")
    parser.add_argument('--flows', nargs='+', default=list(FLOWS), choices=FLOWS, help='flow networks timed in the pipeline')
    parser.add_argument('--raft-iterations', type=int, default=None, help='RAFT GRU iterations (default 12; --small 4)')
    parser.add_argument('--solver-iterations', type=int, default=None, help="Gauss-Newton steps (default: the profile's; --small 10)")
    parser.add_argument('--compile', action=argparse.BooleanOptionalAction, default=None,
                        help='try torch.compile on the networks (default: on for CUDA, off for the CPU)')
    parser.add_argument('--budget-s', type=float, default=270.0, help='the whole check, compiles included (default 270)')
    parser.add_argument('--compile-timeout-s', type=float, default=120.0, help='at most this per compile (default 120)')
    parser.add_argument('--reserve-s', type=float, default=90.0, help='budget kept for the pipeline runs when compiling (default 90)')


def add_parsers(sub: Any) -> None:
    sp = sub.add_parser('gpu', help='the GPU profile: PSM-Net + RAFT fp16, eager solver, one JSON (docs/gpu.md)')
    add_arguments(sp)


def settings(args: argparse.Namespace) -> Settings:
    device = args.device or ('cuda' if torch.cuda.is_available() else 'cpu')
    small = bool(args.small)

    def pick(value: Any, normal: Any, if_small: Any) -> Any:
        return value if value is not None else (if_small if small else normal)

    scale = float(pick(args.scale, 1.0, 0.25))
    out = args.out
    if out is None:
        out = Path(os.environ['OUT']) / 'gpu_bench.json' if os.environ.get('OUT') else Path('gpu_bench.json')
    return Settings(
        kit=Path(args.kit), out=Path(out), device=device, small=small, scale=scale,
        repeats=int(pick(args.repeats, 3, 1)), warmup=int(pick(args.warmup, 1, 0)), flows=tuple(args.flows),
        frames=tuple(args.frames) if args.frames else None,
        raft_iterations=int(pick(args.raft_iterations, 12, 4)), solver_iterations=pick(args.solver_iterations, None, 10),
        # 192 px at full resolution (the trained range), scaled with the images.
        max_disparity=max(16, 4 * math.ceil(192 * scale / 4)),
        compile=bool(args.compile) if args.compile is not None else device.startswith('cuda'),
        budget_s=float(args.budget_s), compile_timeout_s=float(args.compile_timeout_s),
        reserve_s=float(args.reserve_s),
    )


# --------------------------------------------------------------------------- records


def device_record(device: torch.device) -> dict[str, Any]:
    rec: dict[str, Any] = {'type': device.type, 'torch': torch.__version__, 'python': platform.python_version(),
                           'cpu_threads': torch.get_num_threads(), 'cpu_count': os.cpu_count()}
    try:
        import cv2

        rec['opencv'] = cv2.__version__
    except ImportError:
        rec['opencv'] = None
    if device.type == 'cuda':
        props = torch.cuda.get_device_properties(device)
        rec.update(name=props.name, capability=f'{props.major}.{props.minor}', memory_gb=round(props.total_memory / 2**30, 1),
                   multiprocessors=props.multi_processor_count, cuda=torch.version.cuda, cudnn=torch.backends.cudnn.version())
    else:
        rec['name'] = platform.processor() or platform.machine()
    return rec


def cpu_kernel_available() -> bool:
    """Whether the compiled CPU kernel (core.fused, built with the machine's C compiler) serves the proposals' RANSAC."""
    from drisf_ros.core import fused

    return fused.available('auto', torch.float32, torch.device('cpu'))


def accuracy(results: dict[str, Any], frames: Sequence[Any]) -> dict[str, dict[str, float]]:
    """Devkit scores pooled over the frames: 'drisf' (the rigid outputs) and 'raw' (the cues alone), on the GT grid."""
    from drisf_ros.eval.estimates import drisf_estimate, raw_estimate, resample_estimate
    from drisf_ros.eval.metrics import SceneFlowScores

    scores = {'drisf': SceneFlowScores(), 'raw': SceneFlowScores()}
    for frame in frames:
        result = results[frame.frame_id]
        shape = frame.left0.shape[:2]
        scores['drisf'].add_frame(resample_estimate(drisf_estimate(result), shape), frame)
        scores['raw'].add_frame(resample_estimate(raw_estimate(result.cues), shape), frame)
    return {m: {k: round(v, 3) for k, v in s.summary().items() if k in ACCURACY_KEYS} for m, s in scores.items()}


# --------------------------------------------------------------------------- the runs


def build_pipeline(checkpoints: dict[str, Path], s: Settings) -> Any:
    """The balanced profile with PSM-Net and RAFT from the kit on ``s.device`` and the eager solver."""
    from drisf_ros import options
    from drisf_ros.pipeline import SceneFlowPipeline

    given: dict[str, Any] = {'profile': 'balanced', 'stereo': 'psmnet', 'flow': 'raft', 'device': s.device,
                             'processing_scale': s.scale, 'solver.kernel': 'eager'}
    if s.solver_iterations is not None:
        given['solver.max_iterations'] = s.solver_iterations
    fp16 = s.device.startswith('cuda')
    config = replace(options.pipeline_config(options.resolve(given)),
                     stereo_options={'checkpoint': checkpoints['psmnet'], 'fp16': fp16, 'max_disparity': s.max_disparity},
                     flow_options={'checkpoint': checkpoints['raft'], 'half': fp16, 'iterations': s.raft_iterations})
    return SceneFlowPipeline(config)


def timed_run(pipe: Any, frames: Sequence[Any], s: Settings, device: torch.device) -> dict[str, Any]:
    """``s.warmup`` + ``s.repeats`` pairs of each frame through ``pipe.step``: stage medians, rates, memory, accuracy."""
    from drisf_ros.eval.records import timing_median

    if device.type == 'cuda':
        torch.cuda.reset_peak_memory_stats(device)
    timings: list[dict[str, Any]] = []
    pair_ms: list[float] = []
    results = {}
    start = time.perf_counter()
    for frame in frames:
        f0, f1 = frame.stereo_frames()
        for k in range(s.warmup + s.repeats):
            pipe.reset()  # two PSM-Net maps a pair, every time
            synchronize(device)
            t = time.perf_counter()
            result = pipe.step(f0, f1)
            synchronize(device)
            if k < s.warmup:
                continue
            pair_ms.append((time.perf_counter() - t) * 1e3)
            timings.append({'timings_ms': result.timings_ms})
        results[frame.frame_id] = result
    med = {k: round(v, 2) for k, v in timing_median(timings).items()}
    pair = statistics.median(pair_ms)
    rec: dict[str, Any] = {
        'stage_ms': {k: med.get(k) for k in STAGES},
        'solve_parts_ms': {k.removeprefix('solver_'): v for k, v in med.items() if k.startswith('solver_')},
        'pair_ms': round(pair, 2), 'pairs_per_s': round(1e3 / pair, 3),
        # A sequence reuses t0's disparity map: one PSM-Net map a pair instead of two.
        'pairs_per_s_streaming': round(1e3 / max(pair - med.get('stereo', 0.0) / 2, 1e-6), 3),
        'pairs_timed': len(pair_ms), 'run_s': round(time.perf_counter() - start, 2),
        'providers': dict(pipe.providers),
        'accuracy': accuracy(results, frames),
    }
    if device.type == 'cuda':
        rec['peak_gpu_mb'] = round(torch.cuda.max_memory_allocated(device) / 2**20, 1)
        rec['peak_gpu_reserved_mb'] = round(torch.cuda.max_memory_reserved(device) / 2**20, 1)
    return rec


def guarded(name: str, notes: list[str], fn: Any, *args: Any) -> dict[str, Any]:
    """``fn(*args)``, or {'error': ..., 'traceback': ...} with a note when it raises (the check goes on)."""
    try:
        return fn(*args)
    except Exception as err:  # noqa: BLE001 - one failed stage must not lose the others' numbers
        notes.append(f'{name} failed: {type(err).__name__}: {err}')
        return {'error': f'{type(err).__name__}: {err}', 'traceback': traceback.format_exc()[-3000:]}


def optimise_networks(pipe: Any, small_flow: Any, frames: Sequence[Any], s: Settings, device: torch.device,
                      budget: Budget) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """Each network that will run, alone on the first frame: (records, {name: provider}, {name:
    eager model}); the providers keep the fastest model."""
    from drisf_ros.pipeline import resize_frame

    f0, f1 = (resize_frame(f, s.scale) for f in frames[0].stereo_frames())
    flows = {'raft': pipe.flow, 'raft_small': small_flow}
    networks: dict[str, tuple[Any, Callable[[], Any]]] = {
        'psmnet': (pipe.stereo, lambda: pipe.stereo.disparity(f0.left, f0.right, f0.camera)[0])}
    for name in s.flows:
        networks[name] = (flows[name], lambda flow=flows[name]: flow.flow(f0.left, f1.left)[0])
    providers = {name: provider for name, (provider, _) in networks.items()}
    eager = {name: p.model for name, p in providers.items()}
    records = {}
    for name, (provider, call) in networks.items():
        records[name] = optimise(provider, name, call, device, budget, compile_models=s.compile, reserve_s=s.reserve_s,
                                 compile_timeout_s=s.compile_timeout_s, repeats=max(s.repeats, 1))
    return records, providers, eager


def pipeline_runs(pipe: Any, providers: dict[str, Any], eager: dict[str, Any], chosen: dict[str, str], frames: Sequence[Any],
                  s: Settings, device: torch.device, budget: Budget, notes: list[str]) -> list[dict[str, Any]]:
    """'eager' (RAFT), 'optimised' (RAFT, when any network's choice is not eager), then RAFT-small."""
    best = {name: p.model for name, p in providers.items()}
    plan = [('eager', 'raft', eager)] if 'raft' in s.flows else []
    optimised = any(c != 'eager' for c in chosen.values())
    if optimised and plan:
        plan.append(('optimised', 'raft', best))
    if 'raft_small' in s.flows:
        plan.append(('optimised' if optimised else 'eager', 'raft_small', best))
    runs: list[dict[str, Any]] = []
    for label, flow, models in plan:
        last = max((r.get('run_s', 0.0) for r in runs), default=0.0)
        if runs and budget.left() < last + 5:
            notes.append(f'run {label}/{flow} skipped: {budget.left():.0f} s of the budget left, the last run took {last:.0f} s')
            continue
        for name, provider in providers.items():
            provider.model = models[name]
        pipe.flow = providers[flow]
        pipe.providers['flow'] = flow
        record = guarded(f'run {label}/{flow}', notes, timed_run, pipe, frames, s, device)
        picked = chosen if label == 'optimised' else {}
        runs.append({'name': f'{label}/{flow}', 'models': {n: picked.get(n, 'eager') for n in ('psmnet', flow)}, **record})
    return runs


def run_check(s: Settings) -> dict[str, Any]:
    """The whole check; the JSON record (also on a failure, with 'error')."""
    budget = Budget(s.budget_s)
    notes: list[str] = [TRAINED_NOTE]
    device = torch.device(s.device)
    record: dict[str, Any] = {'schema': SCHEMA, 'command': sys.argv, 'settings': asdict(s), 'notes': notes}
    record['device'] = guarded('device', notes, device_record, device)
    try:
        kit = read_kit(s.kit)
        if s.frames is not None:
            unknown = sorted(set(s.frames) - {f.frame_id for f in kit['frames']})
            if unknown:
                raise ValueError(f"frames {unknown} are not in the kit ({[f.frame_id for f in kit['frames']]})")
            kit['frames'] = [f for f in kit['frames'] if f.frame_id in s.frames]
        record['kit'] = {'path': s.kit, 'size_mb': kit['size_mb'], 'frames': [f.frame_id for f in kit['frames']],
                         'size': list(kit['frames'][0].left0.shape[1::-1]), 'verify': kit.get('verify')}
        if device.type == 'cuda':
            torch.backends.cudnn.benchmark = True
        t = time.perf_counter()
        pipe = build_pipeline(kit['checkpoints'], s)
        small_flow = None
        if 'raft_small' in s.flows:
            from drisf_ros.cues.raft import RAFTSmallFlow

            small_flow = RAFTSmallFlow(checkpoint=kit['checkpoints']['raft_small'], iterations=s.raft_iterations, device=device,
                                       half=device.type == 'cuda')
        record['setup_s'] = round(time.perf_counter() - t, 2)
        networks, providers, eager = optimise_networks(pipe, small_flow, kit['frames'], s, device, budget)
    except Exception as err:  # noqa: BLE001 - the JSON says what broke
        record.update(error=f'{type(err).__name__}: {err}', traceback=traceback.format_exc()[-3000:])
        record['total_s'] = round(budget.elapsed(), 1)
        return record
    chosen = {name: r['chosen'] for name, r in networks.items()}
    record['optimisations'] = {
        'cudnn_benchmark': device.type == 'cuda',
        'fp16': {'psmnet': bool(pipe.stereo.fp16), 'raft': bool(pipe.flow.half), 'weights': 'fp16 copies (kit)'},
        'networks': networks, 'chosen': chosen,
        'solver': f'eager torch on {device} (kernel eager; data-dependent control flow and host syncs: not compiled or captured)',
        'instances': 'motion proposals on the CPU (numpy, OpenCV; RANSAC in the compiled C kernel: '
                     f'{cpu_kernel_available()})',
    }
    record['runs'] = pipeline_runs(pipe, providers, eager, chosen, kit['frames'], s, device, budget, notes)
    timed = [r for r in record['runs'] if 'pair_ms' in r]
    if timed:
        best = min(timed, key=lambda r: r['pair_ms'])
        record['best'] = {k: best[k] for k in ('name', 'pair_ms', 'pairs_per_s', 'pairs_per_s_streaming')}
    record['total_s'] = round(budget.elapsed(), 1)
    record['within_5_min'] = record['total_s'] < 300
    return record


def table(record: dict[str, Any]) -> str:
    """The runs as a short text table (printed last: the device tool returns the end of the output)."""
    dev = record.get('device', {})
    lines = [f"drisf-bench gpu on {dev.get('name')} ({dev.get('type')}, torch {dev.get('torch')}), "
             f"total {record.get('total_s')} s; chosen {record.get('optimisations', {}).get('chosen')}"]
    if 'error' in record:
        lines.append(f"ERROR {record['error']}")
    lines.append(f"{'run':24s} {'stereo':>8s} {'flow':>8s} {'inst':>8s} {'solve':>8s} {'pair ms':>8s} {'pairs/s':>8s} "
                 f"{'stream/s':>8s} {'D1-all':>7s} {'Fl-all':>7s} {'SF-all':>7s} {'SF-fg':>7s} {'peak MB':>8s}")
    for run in record.get('runs', []):
        if 'error' in run:
            lines.append(f"{run['name']:24s} ERROR {run['error'][:100]}")
            continue
        st, acc = run['stage_ms'], run['accuracy']['drisf']

        def num(v: Any, width: int = 8, digits: int = 1) -> str:
            return f'{v:{width}.{digits}f}' if isinstance(v, (int, float)) else f"{'-':>{width}s}"

        lines.append(f"{run['name']:24s} " + ' '.join(num(st.get(k)) for k in STAGES) + f" {num(run['pair_ms'])} "
                     f"{num(run['pairs_per_s'], 8, 2)} {num(run['pairs_per_s_streaming'], 8, 2)} "
                     + ' '.join(num(acc.get(k), 7, 2) for k in ('D1-all', 'Fl-all', 'SF-all', 'SF-fg')) + f" {num(run.get('peak_gpu_mb'))}")
    return '\n'.join(lines)


def run(args: argparse.Namespace) -> int:
    s = settings(args)
    from drisf_ros.eval.records import write_json

    record = run_check(s)
    write_json(s.out, record)  # strict JSON: NaN -> null, numpy numbers and paths converted
    print(table(record))
    print(f'wrote {s.out}')
    failed = 'error' in record or not record.get('runs') or any('error' in r for r in record['runs'])
    return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog='python -m drisf_ros.bench.gpu', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())
