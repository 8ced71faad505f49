"""drisf-bench solver: its records, and the per-operator breakdown of one solve."""

from __future__ import annotations

import json
from pathlib import Path

from drisf_ros.bench import cli as bench
from drisf_ros.bench.solver import solver_breakdown


def test_bench_solver_records_and_breakdown(tmp_path: Path, capsys) -> None:
    out = tmp_path / 'solver.json'
    rc = bench.main(['solver', '--instances', '2', '--points', '1000', '--iterations', '2', '--kernel', 'eager', 'fused',
                     '--breakdown', '1', '1000', '--json', str(out)])
    assert rc == 0
    records = json.loads(out.read_text())
    timed = [r for r in records if 'ms' in r]
    assert [(r['kernel'], r['instances'], r['points'], r['iterations']) for r in timed] == [
        ('eager', 2, 1000, 2), ('fused', 2, 1000, 2)]
    assert all(r['device'] == 'cpu' and r['ms'] > 0 and r['ransac_ms'] > 0 for r in timed)
    assert [r['floor_ms'] > 0 for r in records if 'floor_ms' in r] == [True]
    breakdowns = [r['breakdown'] for r in records if 'breakdown' in r]
    assert [b['kernel'] for b in breakdowns] == ['eager', 'fused']
    for b in breakdowns:
        assert (b['instances'], b['points'], b['iterations']) == (1, 1000, 2) and b['profiled_ms'] > 0
        assert len(b['ops']) == 12 and all(row['self_ms'] >= 0 and row['calls'] > 0 for row in b['ops'])
    text = capsys.readouterr().out
    assert 'eager: one solve of 1 inst x 1000 pts x 2 steps' in text and 'fused: one solve' in text


def test_breakdown_counts_each_evaluation() -> None:
    """Three evaluations for two steps (the start, each candidate): three bilinear samplings in
    eager torch; in the compiled kernel one call each, plus the covariance's statistics pass."""
    ops = {kernel: {row['op']: row for row in solver_breakdown(1, 1000, 2, 'cpu', kernel, top=10_000, repeats=1)['ops']}
           for kernel in ('eager', 'fused')}
    assert ops['eager']['aten::grid_sampler_2d']['calls'] == 3
    assert 'drisf_kernel' not in ops['eager']
    assert ops['fused']['drisf_kernel']['calls'] == 4
    assert 'aten::grid_sampler_2d' not in ops['fused']
