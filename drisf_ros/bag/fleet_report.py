"""drisf-fleet's records: one entry per bag (counts, chunks, drift, speed) and the run's
``summary.json`` and ``report.md``.

Counts: ``sets_in`` (left images of the input), ``pairs_in`` (sets_in - 1), ``pairs`` (pairs
processed), ``error_records`` (on /drisf/errors; a failed bag counts its error.json as one);
``unaccounted`` = sets_in - primed - pairs - error records of a set, 0 when every set is
accounted for (the replay's "nothing is lost"). Totals are the sums over the bags.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

__all__ = ['bag_entry', 'write_outputs']

COUNTS = ('sets_in', 'pairs_in', 'pairs', 'error_records', 'unaccounted')


def bag_entry(input_path: str, output: str, summary: Any = None, *, reason: str | None = None, plan: dict[str, Any] | None = None,
              chunks: list[dict[str, Any]] | None = None, results: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """The summary's entry for one bag: failed (``reason``, error.json) or replayed (``summary``)."""
    sets_in = len(plan['log_times']) if plan else 0
    base = {'input': input_path, 'output': output, 'sets_in': sets_in, 'pairs_in': max(0, sets_in - 1)}
    if summary is None:
        return {**base, 'status': 'failed', 'reason': reason, 'pairs': 0, 'error_records': 1, 'error_kinds': {'failed': 1},
                'unaccounted': 0, 'output': str(Path(output) / 'error.json')}
    errors = summary.errors
    primed = sum(r.kind == 'primed' for r in summary.records)
    set_errors = sum(r.stamp_ns is not None for r in errors)
    busy = sum(r['task_s'] for r in results or [])
    clean = not errors and not summary.truncated
    return {
        **base,
        'status': 'ok' if clean else 'errors',
        'pairs': summary.pairs,
        'error_records': len(errors),
        'error_kinds': dict(Counter(r.kind for r in errors)),
        'unaccounted': sets_in - primed - summary.pairs - set_errors,
        'truncated': summary.truncated,
        'providers': summary.providers,
        'drift': summary.drift,
        'ego_error_mean': _ego_means(summary.ego_errors),
        'written': summary.written,
        'busy_s': busy,
        'pairs_per_s': summary.pairs / busy if busy > 0 else 0.0,
        'chunks': [{**c, 'worker': r['worker'], 'attempt': r['attempt'], 'pairs_done': r['pairs'], 'task_s': r['task_s'],
                    'reused': bool(r.get('reused'))} for c, r in zip(chunks or [], results or [])],
    }


def _ego_means(errors: list[dict[str, float]]) -> dict[str, float] | None:
    if not errors:
        return None
    return {k: sum(e[k] for e in errors) / len(errors) for k in ('t_err_m', 'r_err_deg')}


def write_outputs(out: Path, entries: list[dict[str, Any]], *, workers: dict[str, dict[str, float]], wall_s: float,
                  common: dict[str, Any]) -> str:
    """DIR/summary.json and DIR/report.md; the report's text."""
    totals = {k: sum(int(e.get(k, 0)) for e in entries) for k in COUNTS}
    status = Counter(e['status'] for e in entries)
    failures: Counter[str] = Counter()
    for e in entries:
        if e['status'] == 'failed':
            failures[str(e.get('failure', 'failed'))] += 1
        for kind, n in e.get('error_kinds', {}).items():
            if e['status'] != 'failed':
                failures[f'error record: {kind}'] += n
    done = sum(w['pairs'] for w in workers.values())
    speed = {wid: {**w, 'pairs_per_s': w['pairs'] / w['busy_s'] if w['busy_s'] > 0 else 0.0} for wid, w in sorted(workers.items())}
    summary = {
        'bags': len(entries), 'ok': status['ok'], 'with_error_records': status['errors'], 'failed': status['failed'],
        'skipped': sum('skipped' in e for e in entries),
        'chunks_reused': sum(c.get('reused', False) for e in entries if 'skipped' not in e for c in e.get('chunks', [])),
        'totals': totals, 'failures_by_reason': dict(failures),
        'pairs_this_run': done, 'wall_s': wall_s, 'pairs_per_s': done / wall_s if wall_s > 0 else 0.0, 'workers': speed,
        'configuration': common['configuration'], 'version': common['version'], 'weights': common['weights'],
        'entries': entries,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / 'summary.json').write_text(json.dumps(summary, indent=1, default=str) + '\n')
    text = _report(summary)
    (out / 'report.md').write_text(text + '\n')
    return text


def _report(s: dict[str, Any]) -> str:
    t = s['totals']
    lines = ['# drisf-fleet report', '',
             f"{s['bags']} bags: {s['ok']} clean, {s['with_error_records']} with error records, {s['failed']} failed; "
             f"{s['skipped']} skipped (complete and verified for the same fingerprint); "
             f"{s['chunks_reused']} chunks reused from an interrupted run.",
             f"Pairs: {t['pairs']} of {t['pairs_in']} in ({t['sets_in']} sets), {t['error_records']} error records, "
             f"{t['unaccounted']} sets unaccounted.",
             f"This run: {s['pairs_this_run']} pairs in {s['wall_s']:.1f} s, {s['pairs_per_s']:.2f} pairs/s in total "
             f"(package {s['version']}).", '',
             '| bag | status | pairs / in | errors | chunks | pairs/s | drift per 10 m |', '|---|---|---:|---:|---:|---:|---|']
    for e in s['entries']:
        d = e.get('drift')
        drift = f"{d['t_err_m']:.3f} m, {d['r_err_deg']:.3f} deg" if d and d.get('segments', 0) > 0 else ''
        note = e.get('reason') or e.get('skipped') or ''
        lines.append(f"| {e['input']} | {e['status']}{f' ({note})' if note else ''} | {e['pairs']} / {e.get('pairs_in', '?')} | "
                     f"{e['error_records']} | {len(e.get('chunks', []))} | {e.get('pairs_per_s', 0.0):.2f} | {drift} |")
    if s['workers']:
        lines += ['', '| worker | chunks | pairs | busy s | pairs/s |', '|---|---:|---:|---:|---:|']
        lines += [f"| {w} | {v['chunks']} | {v['pairs']} | {v['busy_s']:.1f} | {v['pairs_per_s']:.2f} |" for w, v in s['workers'].items()]
    if s['failures_by_reason']:
        lines += ['', 'Failures by reason:'] + [f'- {k}: {n}' for k, n in s['failures_by_reason'].items()]
    return '\n'.join(lines)
