"""drisf_ros.allocator: a pair's freed full-resolution arrays are reused, not faulted in afresh."""

from __future__ import annotations

import platform
import subprocess
import sys

import pytest

from drisf_ros import allocator

# One "pair" of full-resolution temporaries as the pipeline and the message builders make them
# (torch maps, a numpy copy, a picture's bytes), repeated; prints the minor page faults a round.
_ROUNDS = r'''
import resource, sys, numpy as np, torch
torch.set_num_threads(1)
if sys.argv[1] == 'keep':
    from drisf_ros.allocator import keep_freed_memory
    assert keep_freed_memory()
faults = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_minflt
d = torch.rand(370, 1226) * 100
def one_round():
    z = 400.0 / d.clamp_min(0.1)
    x = torch.stack([z * 2, z * 3, z], -1)
    y = (x @ torch.eye(3)).numpy().copy()
    return len(np.clip(y * 3, 0, 255).astype(np.uint8).tobytes())
one_round()
before = faults()
for _ in range(10):
    one_round()
print((faults() - before) / 10)
'''


def _faults_per_round(mode: str) -> float:
    done = subprocess.run([sys.executable, '-c', _ROUNDS, mode], capture_output=True, text=True, timeout=120, check=True)
    return float(done.stdout.strip())


@pytest.mark.skipif(platform.libc_ver()[0] != 'glibc', reason='mallopt thresholds are glibc-only; elsewhere nothing is set')
def test_a_pair_of_full_resolution_arrays_reuses_the_last_pairs_memory() -> None:
    assert allocator.keep_freed_memory() is True
    assert allocator.keep_freed_memory() is True  # idempotent
    default, kept = _faults_per_round('default'), _faults_per_round('keep')
    # Measured here: ~2900 faults a round by default (11 MB of fresh pages), ~200 kept.
    assert kept < default / 4, (default, kept)


def test_every_pipeline_sets_the_thresholds_in_its_process(monkeypatch) -> None:
    import drisf_ros.pipeline as pipeline_module

    calls = []
    monkeypatch.setattr(pipeline_module, 'keep_freed_memory', lambda: calls.append(1) or True)
    pipeline_module.SceneFlowPipeline(pipeline_module.PipelineConfig(stereo='sgbm', flow='dis', cue_worker='thread')).close()
    assert calls == [1]
