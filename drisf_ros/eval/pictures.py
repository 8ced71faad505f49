"""Per-frame pictures of an evaluation: inputs, disparities, flows and errors of each method, and
an overview grid."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

from drisf_ros.eval import colour
from drisf_ros.eval.metrics import SceneFlowEstimate
from drisf_ros.viz.colour import disparity_to_colour, flow_to_colour, instance_colours, write_png
from drisf_ros.eval.estimates import METHOD_LABELS
from drisf_ros.eval.items import EvalItem

_PANEL_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _label(img: np.ndarray, text: str) -> np.ndarray:
    out = np.ascontiguousarray(img.copy())
    cv2.rectangle(out, (0, 0), (min(out.shape[1] - 1, 10 + 9 * len(text)), 20), (0, 0, 0), -1)
    cv2.putText(out, text, (4, 15), _PANEL_FONT, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _grid(rows: Sequence[Sequence[tuple[np.ndarray, str] | None]], scale: float) -> np.ndarray:
    """Rows of (image, label) cells (None: blank) -> one picture; cells resized by ``scale``, then labelled."""
    first = next(c for r in rows for c in r if c is not None)[0]
    h, w = (int(round(first.shape[0] * scale)), int(round(first.shape[1] * scale)))
    blank = np.full((h, w, 3), 255, np.uint8)
    n = max(len(r) for r in rows)
    out_rows = []
    for r in rows:
        cells = []
        for c in r:
            if c is None:
                cells.append(blank)
                continue
            img = c[0] if scale == 1 else cv2.resize(c[0], (w, h), interpolation=cv2.INTER_AREA)
            cells.append(_label(img, c[1]))
        out_rows.append(np.concatenate(cells + [blank] * (n - len(cells)), axis=1))
    return np.concatenate(out_rows, axis=0)


def frame_pictures(
    out_dir: Path, item: EvalItem, estimates: Mapping[str, SceneFlowEstimate], instances: np.ndarray | None
) -> dict[str, str]:
    """Per-frame PNGs under ``out_dir``: error maps (KITTI log scale) of D1, D2, Fl, SF for each
    method, disparity / flow colourings of each method and of the GT, the instance map, and an
    overview grid (rows: left image, D0, D1/D2/Fl/SF errors, flow; columns: raw cues | DRISF).
    Returns {name: file name}. Maps whose GT is absent are skipped."""
    gt = item.gt
    fid = item.frame_id
    written: dict[str, str] = {}

    def save(name: str, img: np.ndarray) -> np.ndarray:
        path = out_dir / f'{fid}_{name}.png'
        write_png(path, img)
        written[name] = path.name
        return img

    left = np.asarray(item.frame0.left)
    left_rgb = left if left.ndim == 3 else np.repeat(left[..., None], 3, axis=-1)
    left_rgb = left_rgb.astype(np.uint8) if left_rgb.dtype == np.uint8 else np.clip(left_rgb * 255, 0, 255).astype(np.uint8)
    max_disp = float(np.max(gt['disp_occ_0'][0][gt['disp_occ_0'][1]])) if 'disp_occ_0' in gt and gt['disp_occ_0'][1].any() else None
    if max_disp is None:
        d = estimates['drisf'].disp0
        max_disp = float(np.nanmax(d)) if d is not None and np.isfinite(d).any() else None
    if 'flow_occ' in gt and gt['flow_occ'][1].any():
        max_flow = float(np.max(np.linalg.norm(gt['flow_occ'][0][gt['flow_occ'][1]], axis=-1)))
    else:
        f = estimates['raw'].flow
        max_flow = float(np.nanmax(np.linalg.norm(f, axis=-1))) if f is not None and np.isfinite(f).any() else None

    panels: dict[str, dict[str, tuple[np.ndarray, str]]] = {m: {} for m in estimates}
    for method, est in estimates.items():
        prefix = '' if method == 'drisf' else 'raw_'
        label = METHOD_LABELS[method]
        panels[method]['disp0'] = (save(f'{prefix}disp0', disparity_to_colour(est.disp0, est.disp0_valid, max_disp)), f'{label}: D0')
        save(f'{prefix}disp1', disparity_to_colour(est.disp1, est.disp1_valid, max_disp))
        panels[method]['flow'] = (save(f'{prefix}flow', flow_to_colour(est.flow, est.flow_valid, max_flow)), f'{label}: flow')
        for metric, key, fn, e, v in (('D1', 'disp_occ_0', colour.disparity_error_image, est.disp0, est.disp0_valid),
                                      ('D2', 'disp_occ_1', colour.disparity_error_image, est.disp1, est.disp1_valid),
                                      ('Fl', 'flow_occ', colour.flow_error_image, est.flow, est.flow_valid)):
            if key in gt:
                noc = gt.get(key.replace('occ', 'noc'))
                img = fn(e, gt[key], noc, est_valid=v)
                panels[method][metric] = (save(f'{prefix}{metric}_error', img), f'{label}: {metric} error')
        if all(k in gt for k in ('disp_occ_0', 'disp_occ_1', 'flow_occ')):
            img = colour.scene_flow_error_image(est.disp0, est.disp1, est.flow, gt, disp0_valid=est.disp0_valid,
                                                disp1_valid=est.disp1_valid, flow_valid=est.flow_valid)
            panels[method]['SF'] = (save(f'{prefix}SF_error', img), f'{label}: SF error')
    if 'disp_occ_0' in gt:
        save('gt_disp0', disparity_to_colour(gt['disp_occ_0'][0], gt['disp_occ_0'][1], max_disp))
    if 'flow_occ' in gt:
        save('gt_flow', flow_to_colour(gt['flow_occ'][0], gt['flow_occ'][1], max_flow))
    inst_panel = None
    if instances is not None:
        inst_panel = (save('instances', instance_colours(instances)), 'DRISF instances')
    rows: list[list[tuple[np.ndarray, str] | None]] = [[(left_rgb, f'{fid} left t0'), inst_panel]]
    for key in ('disp0', 'D1', 'D2', 'Fl', 'SF', 'flow'):
        if key in panels['raw'] and key in panels['drisf']:
            rows.append([panels['raw'][key], panels['drisf'][key]])
    scale = 0.5 if left_rgb.shape[1] > 800 else 1.0
    save('overview', _grid(rows, scale))
    return written
