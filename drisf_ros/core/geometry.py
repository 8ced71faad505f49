"""SE(3) and the pinhole stereo camera, batched in torch.

Layouts, fixed for the whole package:
- transform: a (..., 4, 4) homogeneous matrix; batch shape = ``shape[:-2]``.
- tangent: (..., 6) as ``[tau, phi]`` (translation part first, then rotation).
- quaternion: (..., 4) as ``[qx, qy, qz, qw]`` (geometry_msgs order); only the log map makes one
  (pose/quaternion conversions for messages are ``msg_adapters.rotation``, numpy).
- points: (..., 3) in a REP-103 optical frame (x right, y down, z forward).

Perturbations are on the left: ``T <- exp(delta^) @ T``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import numpy as np
import torch

# Below this rotation angle (rad) the closed forms are replaced by their Taylor series.
SMALL_ANGLE = 1e-4
# Points closer than this (m) to the camera plane project to nothing.
MIN_DEPTH = 0.1
# Disparities of points farther than this (m) have no finite depth (backproject).
MAX_DEPTH = 1e4


def flat_nonzero(mask: torch.Tensor) -> torch.Tensor:
    """The flat (row-major) indices of ``mask``'s True entries, in order: torch.nonzero of the
    flattened mask, on the CPU by numpy's flatnonzero (~4x faster on a 450 000-pixel mask)."""
    flat = mask.reshape(-1)
    if flat.device.type == 'cpu':
        return torch.from_numpy(np.flatnonzero(flat.numpy()))
    return torch.nonzero(flat, as_tuple=False)[:, 0]


def lower_median(values: np.ndarray) -> float:
    """torch.median's value of a non-empty array: the lower of the two middle ones, NaN where any
    is NaN; by numpy's partial sort (a torch median of a masked strided view cost twice as much)."""
    if np.isnan(values).any():
        return float('nan')
    lower = (values.size - 1) // 2
    return float(np.partition(values, lower)[lower])


@functools.lru_cache(maxsize=32)
def _constants(dtype: torch.dtype, device: torch.device) -> dict[str, torch.Tensor]:
    """Small constant tensors per dtype and device, made once: the Gauss-Newton loop calls
    se3_exp every step on (B, 6) tangents, where each extra tiny tensor op is most of the cost."""
    with torch.inference_mode(False), torch.no_grad():
        hat_basis = torch.zeros(3, 9, dtype=dtype, device=device)  # phi @ hat_basis = hat(phi) row-major
        for axis, (plus, minus) in enumerate([(7, 5), (2, 6), (3, 1)]):
            hat_basis[axis, plus], hat_basis[axis, minus] = 1.0, -1.0
        # Taylor coefficients of A, B, C (columns) in 1, theta^2, theta^4 (rows).
        series = torch.tensor(
            [[1.0, 0.5, 1.0 / 6], [-1.0 / 6, -1.0 / 24, -1.0 / 120], [1.0 / 120, 1.0 / 720, 1.0 / 5040]], dtype=dtype, device=device
        )
        return {
            'hat_basis': hat_basis,
            'series': series,
            'eye3': torch.eye(3, dtype=dtype, device=device),
            'bottom': torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=dtype, device=device),
        }


def hat(phi: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) skew-symmetric matrix with hat(a) @ b = a x b."""
    basis = _constants(phi.dtype, phi.device)['hat_basis']
    return (phi.unsqueeze(-2) @ basis).reshape(*phi.shape[:-1], 3, 3)  # (1-D @ 2-D breaks forward-mode AD)


def _exp_coefficients(theta_sq: torch.Tensor) -> torch.Tensor:
    """(...,) squared angle -> (..., 3) [A, B, C] = [sin t / t, (1 - cos t) / t^2, (t - sin t) / t^3],
    by their Taylor series below SMALL_ANGLE (where the closed forms lose their digits)."""
    small = theta_sq < SMALL_ANGLE**2
    t_sq = torch.where(small, 1.0, theta_sq)  # the closed forms only ever see safe angles
    t = t_sq.sqrt()
    sin = t.sin()
    closed = torch.stack([sin / t, (1 - t.cos()) / t_sq, (t - sin) / (t_sq * t)], dim=-1)
    powers = torch.stack([torch.ones_like(theta_sq), theta_sq, theta_sq * theta_sq], dim=-1)
    series = (powers.unsqueeze(-2) @ _constants(theta_sq.dtype, theta_sq.device)['series']).squeeze(-2)
    return torch.where(small[..., None], series, closed)


def _safe_norm(v: torch.Tensor) -> torch.Tensor:
    """Euclidean norm over the last axis whose gradient stays finite at zero."""
    sq = (v * v).sum(-1)
    tiny = sq < 1e-30
    return torch.where(tiny, torch.zeros_like(sq), torch.sqrt(torch.where(tiny, torch.ones_like(sq), sq)))


def _rodrigues(phi: torch.Tensor, with_v: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
    """R = I + A K + B K^2 and (with_v) V = I + B K + C K^2, K = hat(phi)."""
    abc = _exp_coefficients((phi * phi).sum(-1))[..., None, None]
    k = hat(phi)
    k2 = k @ k
    eye = _constants(phi.dtype, phi.device)['eye3']
    rot = (eye + abc[..., 0, :, :] * k).addcmul_(abc[..., 1, :, :], k2)
    if not with_v:
        return rot, None
    v = (eye + abc[..., 1, :, :] * k).addcmul_(abc[..., 2, :, :], k2)
    return rot, v


def so3_exp(phi: torch.Tensor) -> torch.Tensor:
    """Rodrigues: (..., 3) rotation vector -> (..., 3, 3) rotation matrix."""
    return _rodrigues(phi, with_v=False)[0]


def matrix_to_quaternion(rot: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 4) unit quaternion [qx, qy, qz, qw] with qw >= 0 (Shepperd's method)."""
    m = rot
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    # Four candidate formulas; each is well conditioned where its denominator is the largest.
    cands = torch.stack(
        [
            torch.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1], 1 + trace], -1),
            torch.stack([1 + m00 - m11 - m22, m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0], m[..., 2, 1] - m[..., 1, 2]], -1),
            torch.stack([m[..., 0, 1] + m[..., 1, 0], 1 - m00 + m11 - m22, m[..., 1, 2] + m[..., 2, 1], m[..., 0, 2] - m[..., 2, 0]], -1),
            torch.stack([m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1], 1 - m00 - m11 + m22, m[..., 1, 0] - m[..., 0, 1]], -1),
        ],
        dim=-2,
    )
    diag = torch.stack([trace, m00, m11, m22], -1)
    best = diag.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / _safe_norm(q)[..., None].clamp_min(1e-30)
    return torch.where(q[..., 3:4] < 0, -q, q)


def so3_log(rot: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation -> (..., 3) rotation vector, stable near 0 and near pi (via quaternion)."""
    q = matrix_to_quaternion(rot)
    v, w = q[..., :3], q[..., 3]
    s = _safe_norm(v)
    theta = 2 * torch.atan2(s, w)
    small = s < 1e-7
    # phi = theta * v / s; for tiny s, theta / s -> 2 / w.
    scale = torch.where(small, 2 / w.clamp_min(1e-30), theta / torch.where(small, torch.ones_like(s), s))
    return v * scale[..., None]


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """(..., 6) tangent [tau, phi] -> (..., 4, 4) transform."""
    rot, v = _rodrigues(xi[..., 3:], with_v=True)
    return from_rotation_translation(rot, (v @ xi[..., :3, None])[..., 0])


def se3_log(transform: torch.Tensor) -> torch.Tensor:
    """(..., 4, 4) transform -> (..., 6) tangent [tau, phi]."""
    rot, t = transform[..., :3, :3], transform[..., :3, 3]
    phi = so3_log(rot)
    theta = _safe_norm(phi)
    small = theta < 1e-3
    th = torch.where(small, torch.ones_like(theta), theta)
    half = th / 2
    # V^-1 = I - K/2 + coef K^2 with coef = (1 - (t/2) cot(t/2)) / t^2, finite up to and at pi.
    coef = torch.where(
        small,
        1.0 / 12 + theta**2 / 720 + theta**4 / 30240,
        (1 - half * torch.cos(half) / torch.sin(half)) / (th * th),
    )
    k = hat(phi)
    eye = torch.eye(3, dtype=transform.dtype, device=transform.device).expand(k.shape)
    v_inv = eye - 0.5 * k + coef[..., None, None] * (k @ k)
    tau = (v_inv @ t[..., None])[..., 0]
    return torch.cat([tau, phi], dim=-1)


def from_rotation_translation(rot: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) and (..., 3) -> (..., 4, 4)."""
    bottom = _constants(rot.dtype, rot.device)['bottom'].expand(*rot.shape[:-2], 1, 4)
    return torch.cat([torch.cat([rot, t[..., None]], dim=-1), bottom], dim=-2)


def se3_inverse(transform: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse of (..., 4, 4) rigid transforms."""
    rot_t = transform[..., :3, :3].transpose(-1, -2)
    t = transform[..., :3, 3]
    return from_rotation_translation(rot_t, -(rot_t @ t[..., None])[..., 0])


def transform_points(transform: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply (B..., 4, 4) to (B..., N, 3) points: R p + t."""
    rot, t = transform[..., :3, :3], transform[..., :3, 3]
    return points @ rot.transpose(-1, -2) + t[..., None, :]


def adjoint(transform: torch.Tensor) -> torch.Tensor:
    """(..., 6, 6) adjoint for tangent order [tau, phi]: Ad_T xi = log(T exp(xi) T^-1)."""
    rot, t = transform[..., :3, :3], transform[..., :3, 3]
    top = torch.cat([rot, hat(t) @ rot], dim=-1)
    bottom = torch.cat([torch.zeros_like(rot), rot], dim=-1)
    return torch.cat([top, bottom], dim=-2)


def rotation_angle(transform: torch.Tensor) -> torch.Tensor:
    """Rotation angle (rad) of (..., 4, 4) transforms."""
    return _safe_norm(so3_log(transform[..., :3, :3]))


@dataclass(frozen=True)
class StereoCamera:
    """Rectified pinhole stereo rig, left camera as reference.

    ``baseline`` (m) is positive; disparities used everywhere in this package are
    corrected ones, ``d = x_l - x_r - doffs`` with ``doffs = cx_left - cx_right``, so that
    depth ``z = fx * baseline / d``.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float
    width: int
    height: int
    doffs: float = 0.0

    def __post_init__(self) -> None:
        if not (self.fx > 0 and self.fy > 0):
            msg = f'focal lengths must be positive, got fx={self.fx}, fy={self.fy}'
            raise ValueError(msg)
        if not self.baseline > 0:
            msg = f'baseline must be positive, got {self.baseline} m'
            raise ValueError(msg)
        if self.width <= 0 or self.height <= 0:
            msg = f'image size must be positive, got {self.width}x{self.height}'
            raise ValueError(msg)

    @property
    def fxb(self) -> float:
        """fx * baseline: disparity (px) times depth (m)."""
        return self.fx * self.baseline

    def scaled(self, scale: float) -> 'StereoCamera':
        """The same rig for images resized by ``scale`` (pixel centres kept consistent)."""
        w, h = max(1, round(self.width * scale)), max(1, round(self.height * scale))
        sx, sy = w / self.width, h / self.height
        return replace(
            self,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            doffs=self.doffs * sx,
            width=w,
            height=h,
        )


def finite_vectors(x: torch.Tensor) -> torch.Tensor:
    """(..., C) -> (...,) bool: every component finite; ``torch.isfinite(x).all(-1)``, one
    component at a time for the short vectors of dense maps (a reduction over a 2- or 3-long
    last axis costs about twice as much at full resolution)."""
    if x.shape[-1] > 3 or x.shape[-1] == 0:
        return torch.isfinite(x).all(-1)
    out = torch.isfinite(x[..., 0])
    for k in range(1, x.shape[-1]):
        out &= torch.isfinite(x[..., k])
    return out


def backproject(
    camera: StereoCamera, u: torch.Tensor, v: torch.Tensor, disparity: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel (u, v) with disparity d -> (..., 3) point in the left optical frame, and validity (d > 0).

    Many points (a whole image) in float32 on the CPU without a recorded gradient go through the
    compiled kernel of fused.py (the same points to the bit; ``DRISF_KERNEL=eager`` turns it off)."""
    if _compiled_backproject(u, v, disparity):
        from drisf_ros.core import fused  # here: fused imports this module

        return fused.backproject(camera, u, v, disparity, camera.fxb / MAX_DEPTH)
    valid = torch.isfinite(disparity) & (disparity > camera.fxb / MAX_DEPTH)
    d = torch.where(valid, disparity, torch.ones_like(disparity))
    z = camera.fxb / d
    x = (u - camera.cx) * z / camera.fx
    y = (v - camera.cy) * z / camera.fy
    return torch.stack([x, y, z], dim=-1), valid


# Below this many points the eager version's few passes cost less than the call.
_COMPILED_BACKPROJECT_MIN = 16384


def _compiled_backproject(u: torch.Tensor, v: torch.Tensor, disparity: torch.Tensor) -> bool:
    if disparity.numel() < _COMPILED_BACKPROJECT_MIN or not (u.shape == v.shape == disparity.shape):
        return False
    return _fused_serves(u, v, disparity)


def project(
    camera: StereoCamera, points: torch.Tensor, check_bounds: bool = True
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(..., 3) points -> pixels (..., 2), disparity (...), validity (depth > MIN_DEPTH, inside image)."""
    x, y, z = points.unbind(-1)
    valid = z > MIN_DEPTH
    zs = torch.where(valid, z, torch.ones_like(z))
    u = camera.fx * x / zs + camera.cx
    v = camera.fy * y / zs + camera.cy
    if check_bounds:
        valid = valid & (u >= 0) & (u <= camera.width - 1) & (v >= 0) & (v <= camera.height - 1)
    return torch.stack([u, v], dim=-1), camera.fxb / zs, valid


def pixel_grid(height: int, width: int, dtype: torch.dtype = torch.float32, device: str | torch.device = 'cpu') -> tuple[torch.Tensor, torch.Tensor]:
    """(u, v) coordinate images of shape (H, W): u = column, v = row."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device), torch.arange(width, dtype=dtype, device=device), indexing='ij'
    )
    return u, v


def fit_ground_plane(points: torch.Tensor, ok: torch.Tensor, tolerance_m: float,
                     seed: int = 0) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The road plane (unit normal n, offset: n . X = offset) of (H, W, 3) ``points`` where ``ok``:
    the RANSAC plane through the lower image half's points with most points within
    ``tolerance_m`` whose normal is close to the camera's y axis (the road is roughly level in
    the camera frame). None: too few points or no such plane."""
    h, w = points.shape[:2]
    # The lower half's usable pixels by index: only ~4000 of their points are ever read.
    lower = flat_nonzero(ok[h // 2:]) + (h // 2) * w
    n = int(lower.numel())
    if n < 50:
        return None
    flat = points.reshape(-1, 3)
    gen = torch.Generator().manual_seed(seed)
    idx = torch.randint(0, n, (200, 3), generator=gen)
    tri = flat[lower[idx]]
    normal = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], dim=-1)
    norm = normal.norm(dim=-1, keepdim=True)
    good = norm[:, 0] > 1e-6
    normal = normal / norm.clamp_min(1e-12)
    offset = (normal * tri[:, 0]).sum(-1)
    sub = flat[lower[torch.randint(0, n, (min(4000, n),), generator=gen)]]
    if _fused_serves(sub, normal, offset):
        from drisf_ros.core import fused

        counts = fused.plane_counts(sub, normal, offset, tolerance_m)
    else:
        counts = ((sub @ normal.T - offset).abs() < tolerance_m).sum(0)
    upright = normal[:, 1].abs() > 0.8
    counts = torch.where(good & upright, counts, torch.full_like(counts, -1))
    best = int(counts.argmax())
    if int(counts[best]) <= 0:
        return None
    return normal[best], offset[best]


def ground_pixels(points: torch.Tensor, ok: torch.Tensor, tolerance_m: float, seed: int = 0) -> torch.Tensor:
    """(H, W) bool: the ``ok`` pixels whose (H, W, 3) ``points`` lie within ``tolerance_m`` of the
    road plane (``fit_ground_plane``); all False where there is none."""
    plane = fit_ground_plane(points, ok, tolerance_m, seed)
    if plane is None:
        return torch.zeros_like(ok)
    normal, offset = plane
    if _fused_serves(points, normal, offset) and ok.shape == points.shape[:-1]:
        from drisf_ros.core import fused

        return fused.plane_band(points, ok, normal, float(offset), tolerance_m)
    return ok & ((points @ normal - offset).abs() < tolerance_m)


def _fused_serves(*tensors: torch.Tensor) -> bool:
    """Whether the compiled kernel of fused.py takes these float32 CPU tensors (no gradient)."""
    from drisf_ros.core import fused  # here: fused imports this module

    return fused.serves_cpu_float32(*tensors)
