"""What an evaluation writes besides the KITTI submission: JSON (finite numbers only), per-frame
CSV, the configuration and the cues' training record, timing summaries."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drisf_ros.eval.estimates import METHODS

def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if is_dataclass(obj):
        return asdict(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj)
    return str(obj)


def _finite(obj: Any) -> Any:
    """NaN / inf -> None so the JSON is strict (json.dump would write NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def write_json(path: Path, data: Any) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_finite(json.loads(json.dumps(data, default=_json_default))), indent=2) + '\n')
    return path


def with_density(scores: dict[str, float]) -> dict[str, float]:
    """Add ``density``: the share of valid-GT pixels with an estimate (SF's, else D1's), %."""
    out = dict(scores)
    for key in ('density/SF', 'density/D1', 'density/Fl'):
        if key in out:
            out['density'] = out[key]
            break
    return out


# Datasets whose frames some cue checkpoints were trained on: dataset -> the provider attribute saying so.
TRAINED_ON_ATTR = {'kitti-training': 'trained_on_kitti2015'}


def cue_training(pipeline: Any) -> dict[str, dict[str, Any]]:
    """{'stereo' | 'flow': {'provider': name, 'trained_on_kitti2015': bool}} of the cues that ran.

    The providers say so themselves (``trained_on_kitti2015``); a stereo provider that does not is
    taken as trained on KITTI 2015 when it is PSM-Net (its KITTI 2015 checkpoint was fine-tuned
    on the training images), a flow provider as not trained on it.
    """
    out = {}
    for role in ('stereo', 'flow'):
        obj = getattr(pipeline, role, None)
        name = str(getattr(obj, 'name', None) or pipeline.providers.get(role))
        default = role == 'stereo' and name == 'psmnet'
        out[role] = {'provider': name, 'trained_on_kitti2015': bool(getattr(obj, 'trained_on_kitti2015', default))}
    return out


def trained_on_eval_frames(training: Mapping[str, Mapping[str, Any]], dataset: str) -> list[str]:
    """'role=provider' of every cue (``cue_training``) trained on the frames of ``dataset``."""
    attr = TRAINED_ON_ATTR.get(dataset)
    return [f"{role}={c['provider']}" for role, c in training.items() if attr and c.get(attr)]


def config_record(config: Any, pipeline: Any, dataset: str = '') -> dict[str, Any]:
    """The configuration and the providers that actually ran, for summary.json; ``trained_on_eval_frames``
    lists the cues whose checkpoints were trained on ``dataset``'s frames (their figures are optimistic)."""
    training = cue_training(pipeline)
    rec = {
        'providers': dict(pipeline.providers),
        'stereo': pipeline.providers.get('stereo'),
        'flow': pipeline.providers.get('flow'),
        'matches': pipeline.providers.get('matches'),
        'instances': pipeline.providers.get('instances'),
        'device': pipeline.providers.get('device'),
        'requested_stereo': config.stereo,
        'prefer_accuracy': config.prefer_accuracy,
        'processing_scale': config.processing_scale,
        'dtype': config.dtype,
        'solver': _json_default(config.solver),
        'cue_training': training,
        'trained_on_eval_frames': trained_on_eval_frames(training, dataset),
    }
    return rec


def _csv_rows(frames: Sequence[Mapping[str, Any]]) -> tuple[list[str], list[dict[str, Any]]]:
    metric_keys: list[str] = []
    for f in frames:
        for m in METHODS:
            for k in f.get(m, {}):
                if k not in metric_keys and k != 'frames':
                    metric_keys.append(k)
    rows = []
    for f in frames:
        for m in METHODS:
            row = {'frame_id': f['frame_id'], 'method': m, 'total_ms': f['timings_ms'].get('total')}
            row.update({k: f.get(m, {}).get(k) for k in metric_keys})
            rows.append(row)
    return ['frame_id', 'method', 'total_ms', *metric_keys], rows


def write_frames(out_dir: Path, frames: Sequence[Mapping[str, Any]]) -> None:
    """DIR/frames.json (everything per frame) and DIR/frames.csv (one row per frame and method)."""
    write_json(out_dir / 'frames.json', list(frames))
    header, rows = _csv_rows(frames)
    with (out_dir / 'frames.csv').open('w', newline='') as fh:
        writer = csv.DictWriter(fh, fieldnames=header)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ('' if v is None else (f'{v:.4f}' if isinstance(v, float) else v)) for k, v in row.items()})


def _stage_times(frames: Sequence[Mapping[str, Any]]) -> dict[str, list[float]]:
    """Stage name -> its ``timings_ms`` over the frames that timed it."""
    stages: dict[str, list[float]] = {}
    for f in frames:
        for k, v in f['timings_ms'].items():
            stages.setdefault(k, []).append(float(v))
    return stages


def timing_summary(frames: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """Mean ms per stage."""
    return {k: float(np.mean(v)) for k, v in _stage_times(frames).items()}


def timing_median(frames: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """Median ms per stage."""
    return {k: float(np.median(v)) for k, v in _stage_times(frames).items()}
