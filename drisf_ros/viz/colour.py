"""Colour pictures of the outputs: disparity, optical flow and scene flow maps, instance ids.

RGB uint8 everywhere. Used by the node's ``~/scene_flow_colour``, the replay, the demo and the
evaluation pictures (which add the devkit error maps, ``drisf_ros.eval.colour``).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

__all__ = [
    'BACKGROUND_RGB',
    'disparity_to_colour',
    'flow_to_colour',
    'flow_to_colour_kitti',
    'id_colours',
    'instance_colours',
    'scene_flow_to_colour',
    'write_png',
]

# Instance id 0 (background) and negative ids (none) in pictures.
BACKGROUND_RGB = (40, 40, 40)
_GOLDEN = 0.618033988749895


def id_colours(ids: np.ndarray) -> np.ndarray:
    """(...,) integer ids -> (..., 3) float RGB in [0, 1]: the one palette of the package.

    A stable, distinct colour per id (golden-ratio hue steps, saturation 0.8, value 1); ids <= 0
    are the background grey."""
    ids = np.asarray(ids, dtype=np.int64)
    h = np.mod(ids * _GOLDEN, 1.0) * 6.0
    s, v = 0.8, 1.0
    sector = np.floor(h).astype(np.int64) % 6
    f = h - np.floor(h)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    table = np.stack([
        np.stack([np.full_like(f, v), t, np.full_like(f, p)], -1),
        np.stack([q, np.full_like(f, v), np.full_like(f, p)], -1),
        np.stack([np.full_like(f, p), np.full_like(f, v), t], -1),
        np.stack([np.full_like(f, p), q, np.full_like(f, v)], -1),
        np.stack([t, np.full_like(f, p), np.full_like(f, v)], -1),
        np.stack([np.full_like(f, v), np.full_like(f, p), q], -1),
    ], 0)
    rgb = np.take_along_axis(table, sector[None, ..., None].repeat(3, -1), 0)[0]
    rgb[ids <= 0] = np.array(BACKGROUND_RGB) / 255.0
    return rgb


def _finite_vectors(x: np.ndarray, valid: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(..., C) -> (float32 values with invalid ones zeroed, (...,) bool mask of the valid ones).
    float32: pictures need no more, and a full-resolution picture is built every pair."""
    v = np.asarray(x, dtype=np.float32)
    ok = np.asarray(np.isfinite(v).all(-1), dtype=bool)
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    return np.where(ok[..., None], v, 0.0), ok


def instance_colours(ids: np.ndarray) -> np.ndarray:
    """(H, W) instance ids -> (H, W, 3) RGB uint8 picture (:func:`id_colours` per id)."""
    ids = np.asarray(ids, dtype=np.int64)
    if ids.size == 0:
        return np.zeros((*ids.shape, 3), np.uint8)
    lo, hi = int(ids.min()), int(ids.max())
    if hi - lo < 1 << 16:  # the usual few small ids: one table row per id in range, no sort
        table = np.rint(id_colours(np.arange(lo, hi + 1)) * 255.0).astype(np.uint8)
        from drisf_ros.core.fused import table_picture  # torch: only when a picture is drawn

        fast = table_picture(ids, lo, table)
        return fast if fast is not None else table[ids - lo]
    uniq, inverse = np.unique(ids, return_inverse=True)
    table = np.rint(id_colours(uniq) * 255.0).astype(np.uint8)
    return table[inverse.reshape(ids.shape)]


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB (or grey) uint8 image as PNG (parent folders created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    img = rgb[..., ::-1] if rgb.ndim == 3 else rgb
    if not cv2.imwrite(str(path), np.ascontiguousarray(img)):
        msg = f'could not write {path}'
        raise OSError(msg)
    return path


# Devkit disparity false colours: (r, g, b, weight) knots of a piecewise-linear map.
_DISP_MAP = np.array(
    [[0, 0, 0, 114], [0, 0, 1, 185], [1, 0, 0, 114], [1, 0, 1, 174],
     [0, 1, 0, 114], [0, 1, 1, 185], [1, 1, 0, 114], [1, 1, 1, 0]],
    dtype=np.float64,
)


def disparity_to_colour(disp: np.ndarray, valid: np.ndarray | None = None, max_disp: float | None = None) -> np.ndarray:
    """Devkit false colours of (H, W) disparity: black (0) -> blue -> red -> ... -> white (max_disp).

    ``max_disp`` None (or <= 1): the largest valid value, at least 1. Invalid pixels are black.
    """
    d = np.asarray(disp, dtype=np.float32)  # float32, a channel at a time: a picture every pair
    ok = np.isfinite(d) if valid is None else (np.asarray(valid, dtype=bool) & np.isfinite(d))
    if max_disp is None or max_disp <= 1.0:
        max_disp = max(float(d[ok].max()) if ok.any() else 0.0, 1.0)
    cum, starts, scales, knots = _DISP_TABLES
    # The compiled kernel (core/fused_pictures.c) paints the same colours in one pass.
    from drisf_ros.core.fused import disparity_picture  # torch: only when a picture is drawn

    fast = disparity_picture(d, ok, max_disp, (cum[1:], starts, scales, knots))
    if fast is not None:
        return fast
    val = np.clip(np.where(ok, d, np.float32(0.0)) / np.float32(max_disp), 0.0, 1.0)
    i = np.clip(np.searchsorted(cum[1:], val, side='right'), 0, 6)
    w = 1 - (val - starts[i]) * scales[i]
    out = np.empty((*d.shape, 3), np.uint8)
    for c in range(3):
        out[..., c] = np.clip((w * knots[i, c] + (1 - w) * knots[i + 1, c]) * 255, 0, 255).astype(np.uint8)
    out[~ok] = 0
    return out


def _disparity_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """_DISP_MAP as disparity_to_colour uses it: the 8 float64 bin edges, the float32 bin starts
    and reciprocal widths (times the weights' total) and the (8, 3) float32 knot colours."""
    weights_raw = _DISP_MAP[:-1, 3]
    total = _DISP_MAP[:, 3].sum()
    cum = np.concatenate([[0.0], np.cumsum(weights_raw / total)])
    starts = cum.astype(np.float32)
    scales = (total / weights_raw).astype(np.float32)
    return cum, starts, scales, np.ascontiguousarray(_DISP_MAP[:, :3], dtype=np.float32)


_DISP_TABLES = _disparity_tables()


def _middlebury_wheel() -> np.ndarray:
    """(55, 3) colour wheel: red, yellow, green, cyan, blue, magenta with 15/6/4/11/13/6 steps."""
    ry, yg, gc, cb, bm, mr = 15, 6, 4, 11, 13, 6
    wheel = np.zeros((ry + yg + gc + cb + bm + mr, 3))
    col = 0
    for n, rising, channel_full, channel_vary in ((ry, True, 0, 1), (yg, False, 1, 0), (gc, True, 1, 2),
                                                 (cb, False, 2, 1), (bm, True, 2, 0), (mr, False, 0, 2)):
        ramp = np.floor(255 * np.arange(n) / n)
        wheel[col : col + n, channel_full] = 255
        wheel[col : col + n, channel_vary] = ramp if rising else 255 - ramp
        col += n
    return wheel


MIDDLEBURY_WHEEL = _middlebury_wheel()


_WHEEL01 = (MIDDLEBURY_WHEEL / 255.0).astype(np.float32)


def _wheel_colour(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Unit-normalised (u, v) -> (..., 3) uint8 wheel colour; radius > 1 is darkened by 0.75.
    In float32, one channel at a time (a full-resolution picture every pair)."""
    u, v = np.asarray(u, np.float32), np.asarray(v, np.float32)
    ncols = len(_WHEEL01)
    rad = np.sqrt(u * u + v * v)
    # -(v + 0.0): a signed zero v gives -pi either way, so exact rightward motion is wheel entry 0.
    a = np.arctan2(-(v + np.float32(0.0)), -u) / np.float32(np.pi)
    fk = (a + np.float32(1.0)) * np.float32((ncols - 1) / 2.0)
    k0 = fk.astype(np.intp)  # fk >= 0: truncation is the floor
    f = fk - k0
    k1 = k0 + 1
    k1[k1 == ncols] = 0
    inside = rad <= 1
    out = np.empty((*u.shape, 3), np.uint8)
    for c in range(3):
        wheel = _WHEEL01[:, c]
        col = wheel[k0] * (1 - f) + wheel[k1] * f
        col = np.where(inside, 1 - rad * (1 - col), col * np.float32(0.75))
        out[..., c] = (np.clip(col, 0, 1) * 255).astype(np.uint8)  # >= 0: truncation is the floor
    return out


def _kernel_picture(vectors: np.ndarray, valid: np.ndarray | None, components: int,
                    max_norm: float | None) -> np.ndarray | None:
    """flow_to_colour (``components`` 2) or scene_flow_to_colour (3) by the compiled kernel
    (``core/fused_pictures.c``: two passes around numpy's arctan2 instead of ~25 full-size numpy
    temporaries), or None where the kernel cannot serve (no compiler, ``DRISF_KERNEL=eager``, an
    unusual shape): the numpy code below is then used, for exactly the same colours."""
    x = np.asarray(vectors)
    if x.ndim < 1 or x.shape[-1] != components:
        return None
    from drisf_ros.core.fused import wheel_picture  # torch: only when a picture is drawn

    return wheel_picture(x, valid, max_norm, _WHEEL01)


def flow_to_colour(flow: np.ndarray, valid: np.ndarray | None = None, max_flow: float | None = None) -> np.ndarray:
    """(H, W, 2) flow (u, v) -> Middlebury colours: hue = direction (right red, down yellow,
    left cyan, up blue-violet), saturation = magnitude / ``max_flow`` (default: largest valid
    magnitude); zero flow is white, invalid pixels black."""
    fast = _kernel_picture(flow, valid, 2, max_flow)
    if fast is not None:
        return fast
    f, ok = _finite_vectors(flow, valid)
    mag = np.sqrt((f**2).sum(-1))
    if max_flow is None or max_flow <= 0:
        max_flow = float(mag[ok].max()) if ok.any() else 1.0
    max_flow = max(max_flow, 1e-9)
    out = _wheel_colour(f[..., 0] / max_flow, f[..., 1] / max_flow)
    out[~ok] = 0
    return out


def flow_to_colour_kitti(flow: np.ndarray, valid: np.ndarray | None = None, max_flow: float | None = None) -> np.ndarray:
    """(H, W, 2) flow -> the devkit's HSV false colours (``writeFalseColors``: hue = direction,
    saturation = min(8 |f| / max_flow, 1), value 1, and, as in the devkit's hsvToRgb, no
    lightness offset: small motions fade to black, like invalid pixels). ``max_flow`` None (or <= 1):
    the largest valid magnitude, at least 1."""
    f, ok = _finite_vectors(flow, valid)
    mag = np.sqrt((f**2).sum(-1))
    if max_flow is None or max_flow <= 1.0:
        max_flow = max(float(mag[ok].max()) if ok.any() else 0.0, 1.0)
    n = 8.0
    hue = np.mod(np.arctan2(f[..., 1], f[..., 0]) / (2 * np.pi) + 1.0, 1.0)
    s = np.clip(mag * n / max_flow, 0.0, 1.0)
    val = np.clip(n - s, 0.0, 1.0)
    c = val * s
    h2 = 6.0 * hue
    x = c * (1.0 - np.abs(np.mod(h2, 2.0) - 1.0))
    sector = np.clip(np.floor(h2).astype(int), 0, 5)
    z = np.zeros_like(c)
    table = np.stack([np.stack(t, -1) for t in ((c, x, z), (x, c, z), (z, c, x), (z, x, c), (x, z, c), (c, z, x))], 0)
    rgb = np.take_along_axis(table, sector[None, ..., None].repeat(3, -1), 0)[0]
    out = (rgb * 255.0).astype(np.uint8)
    out[~ok] = 0
    return out


def scene_flow_to_colour(
    scene_flow: np.ndarray, valid: np.ndarray | None = None, max_magnitude: float | None = None
) -> np.ndarray:
    """(H, W, 3) scene flow (dx, dy, dz) in m (cam0 optical frame) -> colours.

    Hue = direction of the ground-plane motion (dx right, dz forward) on the Middlebury wheel
    (right red, backwards towards the camera yellow, left cyan, forwards blue-violet);
    saturation = full 3D magnitude / ``max_magnitude`` (default: largest valid), so a still
    point is white. Invalid (or non-finite) pixels are black.
    """
    fast = _kernel_picture(scene_flow, valid, 3, max_magnitude)
    if fast is not None:
        return fast
    s, ok = _finite_vectors(scene_flow, valid)
    mag = np.sqrt((s**2).sum(-1))
    if max_magnitude is None or max_magnitude <= 0:
        max_magnitude = float(mag[ok].max()) if ok.any() else 1.0
    max_magnitude = max(max_magnitude, 1e-9)
    ground = np.sqrt(s[..., 0] ** 2 + s[..., 2] ** 2)
    with np.errstate(divide='ignore', invalid='ignore'):
        scale = np.where(ground > 0, mag / (ground * max_magnitude), 0.0)
    # Wheel direction from (dx, -dz): "v" of the wheel points down the picture, i.e. towards the camera.
    out = _wheel_colour(s[..., 0] * scale, -s[..., 2] * scale)
    still = ok & (ground == 0) & (mag > 0)
    if still.any():  # purely vertical motion: grey by magnitude
        g = (255 * (1 - np.clip(mag[still] / max_magnitude, 0, 1))).astype(np.uint8)
        out[still] = g[:, None]
    out[~ok] = 0
    return out


# ---------------------------------------------------------------- bar chart
