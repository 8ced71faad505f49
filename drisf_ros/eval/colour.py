"""Pictures for people: KITTI error maps, disparity / flow / scene-flow colourings, bar charts.

Every function returns (H, W, 3) RGB uint8; ``write_png`` (and the ``path`` arguments) write
through OpenCV, converting to its BGR order.

The error maps and the disparity colouring follow the devkit (``io_disp.h``, ``io_flow.h``,
``log_colormap.h``, ``writeSceneFlowErrorImage``); the flow colouring is the Middlebury colour
wheel (Baker et al., IJCV 2011), normalised by the largest magnitude.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np

from drisf_ros.eval.kitti import KittiError, Valued
from drisf_ros.viz.colour import write_png
from drisf_ros.eval.metrics import DISP_UNFILLED, FLOW_UNFILLED, interpolate_background

# Devkit log colour scale: normalised error n = min(err / 3 px, 20 err / |true|) in [lo, hi) -> RGB.
# n = 1 is the outlier threshold (3 px and 5 %): blue below, yellow-red above.
KITTI_LOG_COLOURS = np.array(
    [
        [0.0, 0.0625, 49, 54, 149],
        [0.0625, 0.125, 69, 117, 180],
        [0.125, 0.25, 116, 173, 209],
        [0.25, 0.5, 171, 217, 233],
        [0.5, 1.0, 224, 243, 248],
        [1.0, 2.0, 254, 224, 144],
        [2.0, 4.0, 253, 174, 97],
        [4.0, 8.0, 244, 109, 67],
        [8.0, 16.0, 215, 48, 39],
        [16.0, 1e9, 165, 0, 38],
    ]
)

# ---------------------------------------------------------------- error maps


def _std_min(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """C++ std::min(a, b) = (b < a) ? b : a (a NaN in b loses)."""
    return np.where(b < a, b, a)


def log_error_colours(n_err: np.ndarray) -> np.ndarray:
    """Normalised errors (any shape) -> (..., 3) uint8 RGB of the devkit log scale; NaN -> black."""
    n = np.asarray(n_err, dtype=np.float64)
    lo, hi = KITTI_LOG_COLOURS[:, 0], KITTI_LOG_COLOURS[:, 1]
    idx = np.searchsorted(lo, n, side='right') - 1
    ok = (idx >= 0) & (n < hi[np.clip(idx, 0, len(lo) - 1)])
    rgb = KITTI_LOG_COLOURS[np.clip(idx, 0, len(lo) - 1), 2:].astype(np.uint8)
    rgb[~ok] = 0
    return rgb


def _normalised_error(err: np.ndarray, mag: np.ndarray) -> np.ndarray:
    with np.errstate(divide='ignore', invalid='ignore'):
        return _std_min(err.astype(np.float64) / 3.0, 20.0 * err.astype(np.float64) / mag.astype(np.float64))


def _paint(colours: np.ndarray, mask: np.ndarray, dilate: bool) -> np.ndarray:
    """Place per-pixel colours where ``mask``; with ``dilate`` as the devkit: each interior pixel
    paints its 3x3 block, in raster order (later pixels overwrite), borders skipped."""
    h, w = mask.shape
    out = np.zeros((h, w, 3), np.uint8)
    if not dilate:
        out[mask] = colours[mask]
        return out
    src = mask.copy()
    src[0, :] = src[-1, :] = False
    src[:, 0] = src[:, -1] = False
    # Target (y, x) takes source (y + dy, x + dx); ascending (dy, dx) is the sources' raster order.
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            ys = slice(max(0, -dy), h - max(0, dy))
            xs = slice(max(0, -dx), w - max(0, dx))
            ys_src = slice(ys.start + dy, ys.stop + dy)
            xs_src = slice(xs.start + dx, xs.stop + dx)
            m = src[ys_src, xs_src]
            out[ys, xs][m] = colours[ys_src, xs_src][m]
    return out


def _halve_outside(colours: np.ndarray, noc_valid: np.ndarray | None) -> np.ndarray:
    if noc_valid is None:
        return colours
    out = colours.copy()
    out[~noc_valid] = (out[~noc_valid].astype(np.float64) * 0.5).astype(np.uint8)
    return out


def _filled(est: np.ndarray, est_valid: np.ndarray | None, unfilled: float) -> np.ndarray:
    if est_valid is None:
        return np.asarray(est, dtype=np.float32)
    return interpolate_background(np.asarray(est, dtype=np.float32), est_valid, invalid_value=unfilled)


def disparity_error_image(
    est: np.ndarray,
    gt_occ: Valued,
    gt_noc: Valued | None = None,
    *,
    est_valid: np.ndarray | None = None,
    log_colours: bool = True,
    dilate: bool = True,
) -> np.ndarray:
    """Devkit disparity error map of (H, W) ``est`` against ``gt_occ`` = (values, valid).

    Log colours: the devkit scale, halved where ``gt_noc`` is invalid (occluded). Linear: grey
    min(err, 5 px) / 5, red where occluded. Black where the GT is invalid. ``est`` should be the
    interpolated estimate, or give ``est_valid`` and it is interpolated here.
    """
    gt_values, gt_valid = gt_occ
    e = _filled(est, est_valid, DISP_UNFILLED)
    err = np.abs(e - gt_values.astype(np.float32))
    noc = None if gt_noc is None else gt_noc[1]
    return _error_picture(err, np.abs(gt_values.astype(np.float32)), gt_valid, noc, log_colours, dilate)


def flow_error_image(
    est: np.ndarray,
    gt_occ: Valued,
    gt_noc: Valued | None = None,
    *,
    est_valid: np.ndarray | None = None,
    log_colours: bool = True,
    dilate: bool = True,
) -> np.ndarray:
    """Devkit flow error map of (H, W, 2) ``est`` (end-point error), as ``disparity_error_image``."""
    gt_values, gt_valid = gt_occ
    e = _filled(est, est_valid, FLOW_UNFILLED)
    g = gt_values.astype(np.float32)
    d = e - g
    err = np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)
    mag = np.sqrt(g[..., 0] ** 2 + g[..., 1] ** 2)
    noc = None if gt_noc is None else gt_noc[1]
    return _error_picture(err, mag, gt_valid, noc, log_colours, dilate)


def _error_picture(
    err: np.ndarray, mag: np.ndarray, gt_valid: np.ndarray, noc: np.ndarray | None, log_colours: bool, dilate: bool
) -> np.ndarray:
    if log_colours:
        colours = _halve_outside(log_error_colours(_normalised_error(err, mag)), noc)
    else:
        grey = (np.minimum(err.astype(np.float64), 5.0) / 5.0 * 255.0).astype(np.uint8)
        colours = np.repeat(grey[..., None], 3, axis=-1)
        if noc is not None:
            colours[~noc, 1:] = 0
    return _paint(colours, np.asarray(gt_valid, dtype=bool), dilate)


def scene_flow_error_image(
    disp0: np.ndarray,
    disp1: np.ndarray,
    flow: np.ndarray,
    gt: Mapping[str, Valued],
    *,
    disp0_valid: np.ndarray | None = None,
    disp1_valid: np.ndarray | None = None,
    flow_valid: np.ndarray | None = None,
    dilate: bool = True,
) -> np.ndarray:
    """Devkit scene-flow error map: the worst normalised error of D1, D2, Fl, on the log scale.

    ``gt`` needs ``disp_occ_0``, ``disp_occ_1``, ``flow_occ`` (``flow_noc`` optional: halves the
    colour where occluded). Painted where ``flow_occ`` is valid, as the devkit does.
    """
    for key in ('disp_occ_0', 'disp_occ_1', 'flow_occ'):
        if key not in gt:
            msg = f'scene_flow_error_image needs ground truth {key!r}; have {sorted(gt)}'
            raise KittiError(msg)
    n = np.zeros(gt['flow_occ'][1].shape, np.float64)
    for est, valid, key in ((disp0, disp0_valid, 'disp_occ_0'), (disp1, disp1_valid, 'disp_occ_1')):
        g_values, g_valid = gt[key]
        # The devkit holds -1 at invalid GT disparities and uses it here.
        g = np.where(g_valid, g_values, DISP_UNFILLED).astype(np.float32)
        err = np.abs(_filled(est, valid, DISP_UNFILLED) - g)
        cand = _normalised_error(err, np.abs(g))
        n = np.where(n < cand, cand, n)  # std::max
    g = gt['flow_occ'][0].astype(np.float32)
    d = _filled(flow, flow_valid, FLOW_UNFILLED) - g
    cand = _normalised_error(np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2), np.sqrt(g[..., 0] ** 2 + g[..., 1] ** 2))
    n = np.where(n < cand, cand, n)
    noc = gt['flow_noc'][1] if 'flow_noc' in gt else None
    colours = _halve_outside(log_error_colours(n), noc)
    return _paint(colours, np.asarray(gt['flow_occ'][1], dtype=bool), dilate)


# ---------------------------------------------------------------- value colourings


_PALETTE_BGR = ((180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148), (75, 86, 140))


def bar_chart(
    groups: Mapping[str, Mapping[str, float]],
    path: str | Path | None = None,
    title: str = '',
    *,
    unit: str = '%',
    width: int = 900,
    height: int = 480,
) -> np.ndarray:
    """Grouped bars: ``{group: {series: value}}`` (e.g. {'D1-all': {'raw cues': 14.4, 'DRISF': 3.1}})
    -> (height, width, 3) RGB, written to ``path`` when given. Series keep their first-seen order
    and one colour each; every bar carries its value; NaN bars are left out."""
    series: list[str] = []
    for vals in groups.values():
        for name in vals:
            if name not in series:
                series.append(name)
    if not groups or not series:
        msg = 'bar_chart needs at least one group with one value'
        raise ValueError(msg)
    values = [v for vals in groups.values() for v in vals.values() if np.isfinite(v)]
    vmax = max([*values, 0.0])
    vmin = min([*values, 0.0])
    img = np.full((height, width, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    left, right, top, bottom = 70, 20, 50, 70
    x0, x1, y0, y1 = left, width - right, top, height - bottom
    span = max(vmax - vmin, 1e-9)
    raw = span / 5
    mag = 10 ** np.floor(np.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if raw <= m * mag)
    lo = np.floor(vmin / step) * step
    hi = max(np.ceil(vmax / step) * step, lo + step)
    if hi - vmax < 0.08 * (hi - lo):
        hi += step  # room for the value labels

    def y_of(v: float) -> int:
        return int(round(y1 - (v - lo) / (hi - lo) * (y1 - y0)))

    for tick in np.arange(lo, hi + step / 2, step):
        y = y_of(tick)
        cv2.line(img, (x0, y), (x1, y), (230, 230, 230), 1)
        cv2.putText(img, f'{tick:g}', (5, y + 4), font, 0.45, (80, 80, 80), 1, cv2.LINE_AA)
    cv2.line(img, (x0, y0), (x0, y1), (120, 120, 120), 1)
    cv2.line(img, (x0, y_of(0.0)), (x1, y_of(0.0)), (120, 120, 120), 1)
    if unit:
        cv2.putText(img, f'[{unit}]', (5, y0 - 12), font, 0.45, (80, 80, 80), 1, cv2.LINE_AA)

    n_groups, n_series = len(groups), len(series)
    slot = (x1 - x0) / n_groups
    bar_w = max(2, int(slot * 0.8 / n_series))
    for g, (gname, vals) in enumerate(groups.items()):
        gx = x0 + slot * g + (slot - bar_w * n_series) / 2
        for s, name in enumerate(series):
            v = vals.get(name)
            if v is None or not np.isfinite(v):
                continue
            bx = int(round(gx + s * bar_w))
            colour = _PALETTE_BGR[s % len(_PALETTE_BGR)]
            cv2.rectangle(img, (bx, min(y_of(v), y_of(0.0))), (bx + bar_w - 2, max(y_of(v), y_of(0.0))), colour, -1)
            label = f'{v:.2f}' if abs(v) < 100 else f'{v:.0f}'
            (tw, _), _ = cv2.getTextSize(label, font, 0.4, 1)
            ty = y_of(v) - 5 if v >= 0 else y_of(v) + 14
            cv2.putText(img, label, (bx + (bar_w - 2 - tw) // 2, ty), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        (tw, _), _ = cv2.getTextSize(gname, font, 0.5, 1)
        cv2.putText(img, gname, (int(x0 + slot * g + (slot - tw) / 2), y1 + 22), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)

    lx = x0
    for s, name in enumerate(series):
        colour = _PALETTE_BGR[s % len(_PALETTE_BGR)]
        cv2.rectangle(img, (lx, height - 28), (lx + 16, height - 14), colour, -1)
        cv2.putText(img, name, (lx + 22, height - 15), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        (tw, _), _ = cv2.getTextSize(name, font, 0.45, 1)
        lx += tw + 50
    if title:
        cv2.putText(img, title, (x0, 30), font, 0.65, (0, 0, 0), 1, cv2.LINE_AA)
    rgb = np.ascontiguousarray(img[..., ::-1])
    if path is not None:
        write_png(path, rgb)
    return rgb
