"""The ray caster: nearest hit of camera rays with the scene's planes and boxes, shading by
footprint-filtered textures, supersampled images (conventions in ``drisf_ros.synthetic.sequence``)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drisf_ros.core.geometry import StereoCamera
from drisf_ros.synthetic.scene import (
    _FACE_A,
    _FACE_B,
    _Box,
    _inv,
    _rotate,
    _Scene,
)

# Rays hitting a surface nearer than this (m along the optical axis) ignore it.
_T_EPS = 1e-9


@dataclass
class _Hit:
    """Result of casting rays: depth along the camera z (N,), surface index (N,), box face (N,) or -1."""

    t: np.ndarray
    surface: np.ndarray
    face: np.ndarray


def _camera_rays(camera: StereoCamera, u: np.ndarray, v: np.ndarray, right: bool) -> tuple[np.ndarray, np.ndarray]:
    """Rays of the left (or right) camera through pixels (u, v): origin (3,) and directions (N, 3) with z = 1, in the left frame."""
    cx = camera.cx - camera.doffs if right else camera.cx
    dirs = np.stack([(u - cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], axis=-1)
    origin = np.array([camera.baseline if right else 0.0, 0.0, 0.0])
    return origin, dirs


def _cast(scene: _Scene, k: int, origin_c: np.ndarray, dirs_c: np.ndarray) -> _Hit:
    """Nearest hit of rays given in the left camera frame of frame k. t is the camera-frame depth (dirs have z = 1)."""
    pose = scene.poses[k]
    rot, pos = pose[:3, :3], pose[:3, 3]
    o_w = rot @ origin_c + pos
    n = dirs_c.shape[0]
    best = np.full(n, np.inf)
    surface = np.full(n, -1, dtype=np.int64)
    face = np.full(n, -1, dtype=np.int64)
    dx, dy = np.ascontiguousarray(dirs_c[:, 0]), np.ascontiguousarray(dirs_c[:, 1])
    with np.errstate(divide='ignore', invalid='ignore'):
        for i, plane in enumerate(scene.planes):
            d_axis = dirs_c @ rot[plane.axis]
            t = (plane.offset - o_w[plane.axis]) / d_axis
            hit = (t > _T_EPS) & (t < best)
            best = np.where(hit, t, best)
            surface[hit] = i
        for j, box in enumerate(scene.boxes):
            cand = _box_candidates(box, scene.car_poses[k, j], pose, origin_c, dx, dy)
            if cand is not None and cand.size == 0:
                continue
            d_c = dirs_c if cand is None else dirs_c[cand]
            # Body frame from camera frame.
            body = _inv(scene.car_poses[k, j]) @ pose
            o_l = body[:3, :3] @ origin_c + body[:3, 3]
            d_l = _rotate(body[:3, :3], d_c)
            lo, hi = box.car.lower(), box.car.upper()
            t_near = np.full(d_c.shape[0], -np.inf)
            t_far = np.full(d_c.shape[0], np.inf)
            axis = np.zeros(d_c.shape[0], dtype=np.int64)
            upper = np.zeros(d_c.shape[0], dtype=bool)
            for ax in range(3):
                inv = 1.0 / d_l[:, ax]
                ta = (lo[ax] - o_l[ax]) * inv
                tb = (hi[ax] - o_l[ax]) * inv
                tmin = np.minimum(ta, tb)
                later = tmin > t_near
                t_near = np.where(later, tmin, t_near)
                axis[later] = ax
                # The ray enters through the upper face when it travels -axis.
                upper[later] = d_l[later, ax] < 0
                t_far = np.minimum(t_far, np.maximum(ta, tb))
            idx = np.arange(n) if cand is None else cand
            hit = (t_near <= t_far) & (t_near > _T_EPS) & (t_near < best[idx])
            sel = idx[hit]
            best[sel] = t_near[hit]
            surface[sel] = len(scene.planes) + j
            face[sel] = (axis * 2 + upper)[hit]
    assert np.all(surface >= 0), 'every ray must hit the enclosing planes'
    return _Hit(t=best, surface=surface, face=face)


def _box_candidates(box: _Box, car_pose: np.ndarray, pose: np.ndarray, origin_c: np.ndarray,
                    dx: np.ndarray, dy: np.ndarray) -> np.ndarray | None:
    """Indices of rays inside the box's bounding slopes (a cheap cull); None when all rays must be tested."""
    lo, hi = box.car.lower(), box.car.upper()
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    cam = _inv(pose) @ car_pose
    rel = corners @ cam[:3, :3].T + cam[:3, 3] - origin_c
    if np.any(rel[:, 2] <= 1e-3):
        return None
    sx, sy = rel[:, 0] / rel[:, 2], rel[:, 1] / rel[:, 2]
    pad = 1e-9
    inside = (dx >= sx.min() - pad) & (dx <= sx.max() + pad) & (dy >= sy.min() - pad) & (dy <= sy.max() + pad)
    return np.nonzero(inside)[0]


def _shade(scene: _Scene, k: int, origin_c: np.ndarray, dirs_c: np.ndarray, hit: _Hit, focal: float) -> np.ndarray:
    """RGB radiance (N, 3) in [0, 1] of the hit points; ``focal``: px per unit image-plane length (footprint)."""
    pose = scene.poses[k]
    rot, pos = pose[:3, :3], pose[:3, 3]
    n = dirs_c.shape[0]
    out = np.empty((n, 3))
    dnorm = np.sqrt(np.einsum('ij,ij->i', dirs_c, dirs_c))
    n_planes = len(scene.planes)
    # Group rays by surface once (stable sort) instead of one full-size mask per surface.
    order = np.argsort(hit.surface, kind='stable')
    bounds = np.searchsorted(hit.surface[order], np.arange(n_planes + len(scene.boxes) + 1))
    for s in range(n_planes + len(scene.boxes)):
        m = order[bounds[s]:bounds[s + 1]]
        if m.size == 0:
            continue
        t = hit.t[m]
        d_c = dirs_c[m]
        p_c = origin_c + t[:, None] * d_c
        rows = np.arange(m.size)
        if s < n_planes:
            plane = scene.planes[s]
            ia, ib = plane.coord_axes
            cos_i = np.abs(d_c @ rot[plane.axis]) / dnorm[m]
            a = p_c @ rot[ia] + (pos[ia] + plane.tex_offset[0])
            b = p_c @ rot[ib] + (pos[ib] + plane.tex_offset[1])
            texture, tint = plane.texture, plane.tint
            shade: np.ndarray | float = plane.shade
        else:
            box = scene.boxes[s - n_planes]
            body = _inv(scene.car_poses[k, s - n_planes]) @ pose
            p_l = _rotate(body[:3, :3], p_c) + body[:3, 3]
            d_l = _rotate(body[:3, :3], d_c)
            f = hit.face[m]
            ax = f // 2
            cos_i = np.abs(d_l[rows, ax]) / dnorm[m]
            a = p_l[rows, _FACE_A[ax]] + box.tex_offsets[f, 0]
            b = p_l[rows, _FACE_B[ax]] + box.tex_offsets[f, 1]
            texture, tint = box.texture, box.tint
            shade = box.shades[f]
        # Pixel footprint on the surface: sqrt of the pixel's area there, z / (f sqrt(|d| cos i)).
        footprint = t / (focal * np.sqrt(dnorm[m] * np.maximum(cos_i, 1e-3)))
        lum = texture.sample(a, b, scene.texture_blur * footprint) * shade
        out[m] = lum[:, None] * tint[None, :]
    return out


def _render(scene: _Scene, k: int, right: bool, supersample: int) -> tuple[np.ndarray, _Hit | None]:
    """(H, W, 3) float64 image of camera left/right at frame k; also the pixel-centre hits when supersample == 1."""
    cam = scene.camera
    h, w = cam.height, cam.width
    offs = (np.arange(supersample) + 0.5) / supersample - 0.5
    vv, uu = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing='ij')
    # Sub-samples last so that the mean over them is a reshape.
    u = (uu[:, :, None, None] + offs[None, None, None, :]).repeat(supersample, axis=2)
    v = (vv[:, :, None, None] + offs[None, None, :, None]).repeat(supersample, axis=3)
    origin, dirs = _camera_rays(cam, u.reshape(-1), v.reshape(-1), right)
    hit = _cast(scene, k, origin, dirs)
    rgb = _shade(scene, k, origin, dirs, hit, math.sqrt(cam.fx * cam.fy) * supersample)
    img = rgb.reshape(h, w, supersample * supersample, 3).mean(axis=2)
    return img, (hit if supersample == 1 else None)
