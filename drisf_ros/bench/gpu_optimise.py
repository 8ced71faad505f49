"""Trying a learned cue network's speed-ups one by one and keeping what pays (`drisf-bench gpu`).

Each candidate makes a model from the best one so far (``literal_volume``: PSM-Net's cost volume
built in memory, as the paper does, instead of the CPU-chosen fast forms; ``channels_last``: its 3D
volumes and kernels NDHWC; ``compile``: ``torch.compile``, with CUDA graphs for RAFT). It is built and
warmed up under a time limit (SIGALRM, main thread), timed, and compared with the eager output;
one that fails, runs out of time, moves the output or is not faster is dropped with a note, and
the provider keeps the best model. No ROS or bag imports.
"""

from __future__ import annotations

import copy
import signal
import statistics
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from drisf_ros.bench.timing import synchronize, timed

# A candidate whose output differs from the eager one by more than this (median |difference|, px) is refused.
MAX_MEDIAN_DIFF_PX = 0.25
# Fewest seconds worth giving a compile (build plus warm-up).
MIN_COMPILE_S = 20.0


class StepTimeout(BaseException):
    """A guarded step ran past its limit (BaseException: torch's own handlers must not swallow it)."""


@contextmanager
def time_limit(seconds: float | None) -> Iterator[None]:
    """Raise StepTimeout in the block after ``seconds`` (SIGALRM; no limit off the main thread or without SIGALRM)."""
    usable = seconds is not None and hasattr(signal, 'SIGALRM') and threading.current_thread() is threading.main_thread()
    if not usable:
        yield
        return
    assert seconds is not None

    def expire(signum: int, frame: Any) -> None:
        raise StepTimeout(f'ran past its {seconds:.0f} s limit')

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, max(seconds, 0.01))
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


class Budget:
    """Seconds left of the whole check (``total_s`` from construction)."""

    def __init__(self, total_s: float) -> None:
        self.total_s = total_s
        self.start = time.perf_counter()

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def left(self) -> float:
        return self.total_s - self.elapsed()


def time_calls(call: Callable[[], np.ndarray], device: torch.device, warmup: int, repeats: int) -> tuple[float, np.ndarray]:
    """(median ms of ``repeats`` calls after ``warmup`` more, the last output)."""
    for _ in range(warmup):
        call()
    out, times = timed(call, repeats, device)
    return statistics.median(times), out


def median_diff(a: np.ndarray, b: np.ndarray) -> float:
    d = np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))
    d = d[np.isfinite(d)]
    return float(np.median(d)) if d.size else float('inf')


@dataclass
class Candidate:
    """``make(best_model) -> model``; ``compiles``: built under the time limit, with more warm-up calls."""

    name: str
    make: Callable[[torch.nn.Module], torch.nn.Module]
    compiles: bool = False


def channels_last(model: torch.nn.Module) -> torch.nn.Module:
    """A copy of PSM-Net with its 3D volumes and kernels channels-last (cuDNN's fp16 layout for 3D convolutions)."""
    twin = copy.deepcopy(model)
    twin.channels_last_volumes_()  # type: ignore[operator]
    return twin


def literal_volume(model: torch.nn.Module) -> torch.nn.Module:
    """A copy of PSM-Net computing its first 3D layer, classifiers and regression in the literal form
    (``PSMNet.fast = False``: the cost volume in memory; the fast forms were chosen on the CPU)."""
    twin = copy.deepcopy(model)
    twin.fast = False
    return twin


def compiled(mode: str | None) -> Callable[[torch.nn.Module], torch.nn.Module]:
    def make(model: torch.nn.Module) -> torch.nn.Module:
        return torch.compile(model, mode=mode, dynamic=False)  # type: ignore[return-value]

    return make


def candidates_for(network: str, device: torch.device, compile_models: bool) -> list[Candidate]:
    """What is tried after the eager model: the literal cost volume and channels-last (PSM-Net on CUDA), then torch.compile
    (PSM-Net: inductor; RAFT: 'reduce-overhead', i.e. CUDA graphs over the GRU iterations)."""
    out = []
    if network == 'psmnet' and device.type == 'cuda':
        out += [Candidate('literal_volume', literal_volume), Candidate('channels_last', channels_last)]
    if compile_models:
        mode = 'reduce-overhead' if network.startswith('raft') and device.type == 'cuda' else None
        out.append(Candidate(f"compile({mode or 'default'})", compiled(mode), compiles=True))
    return out


def _reset_compiler() -> None:
    try:
        torch._dynamo.reset()
    except Exception:  # noqa: BLE001 - best effort after a failed compile
        pass


def try_candidate(provider: Any, best: torch.nn.Module, cand: Candidate, call: Callable[[], np.ndarray], reference: np.ndarray,
                  device: torch.device, *, limit_s: float | None, repeats: int) -> tuple[dict[str, Any], torch.nn.Module | None]:
    """Build, warm up (under ``limit_s``), time and check one candidate; (record, its model or None when refused).

    The provider's model is the candidate's while it runs and ``best`` again afterwards."""
    record: dict[str, Any] = {'name': cand.name}
    t = time.perf_counter()
    try:
        with time_limit(limit_s if cand.compiles else None):
            model = cand.make(best)
            provider.model = model
            for _ in range(3 if cand.compiles else 1):
                call()
            synchronize(device)
        record['build_s'] = round(time.perf_counter() - t, 2)
        ms, out = time_calls(call, device, 0, repeats)
    except (Exception, StepTimeout) as err:  # noqa: BLE001 - any failure means: keep the eager model
        if cand.compiles:
            _reset_compiler()
        record.update(build_s=round(time.perf_counter() - t, 2), ok=False, note=f'fell back: {type(err).__name__}: {str(err)[:300]}')
        return record, None
    finally:
        provider.model = best
    diff = median_diff(out, reference)
    record.update(ms=round(ms, 3), median_diff_px=diff, ok=diff <= MAX_MEDIAN_DIFF_PX)
    if not record['ok']:
        record['note'] = f'refused: output moved by {diff:.3f} px (median) > {MAX_MEDIAN_DIFF_PX} px'
        return record, None
    return record, model


def optimise(provider: Any, network: str, call: Callable[[], np.ndarray], device: torch.device, budget: Budget, *,
             compile_models: bool, reserve_s: float, compile_timeout_s: float, repeats: int,
             candidates: Sequence[Candidate] | None = None) -> dict[str, Any]:
    """Time the provider's eager model, try each candidate, leave the fastest model in ``provider.model``.

    Returns {'eager_ms', 'tried': [records], 'chosen', 'ms', 'speedup'}; a compile is skipped
    (noted) when less than ``reserve_s`` + MIN_COMPILE_S of the budget is left.
    """
    eager = provider.model
    warm_t = time.perf_counter()
    eager_ms, reference = time_calls(call, device, 1, repeats)
    result: dict[str, Any] = {'eager_ms': round(eager_ms, 3), 'eager_first_call_s': round(time.perf_counter() - warm_t, 2), 'tried': []}
    best, best_ms, chosen = eager, eager_ms, 'eager'
    for cand in candidates if candidates is not None else candidates_for(network, device, compile_models):
        limit = min(compile_timeout_s, budget.left() - reserve_s)
        if cand.compiles and limit < MIN_COMPILE_S:
            result['tried'].append({'name': cand.name, 'ok': False, 'note': f'skipped: {budget.left():.0f} s of the budget left'})
            continue
        record, model = try_candidate(provider, best, cand, call, reference, device, limit_s=limit, repeats=repeats)
        result['tried'].append(record)
        if model is not None and record['ms'] < best_ms:
            best, best_ms, chosen = model, record['ms'], cand.name
        elif model is not None:
            record['note'] = f"not kept: {record['ms']:.1f} ms against {best_ms:.1f} ms"
    provider.model = best
    result.update(chosen=chosen, ms=round(best_ms, 3), speedup=round(eager_ms / best_ms, 3) if best_ms > 0 else None)
    return result
