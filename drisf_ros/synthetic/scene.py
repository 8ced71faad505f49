"""The synthetic scene: rigid-motion helpers, box cars (``CarSpec``), band-limited textures, and the
planes and boxes the ray caster intersects (see ``drisf_ros.synthetic.sequence`` for the frames)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drisf_ros.core.geometry import StereoCamera

# Texture stack: texture side (texels, a power of two), texel size scale, blur levels.
_TEX_SIZE = 256
_TEX_LEVELS = 7


class SyntheticError(ValueError):
    """The requested synthetic scene cannot be built (bad option, or cars do not fit)."""


def _rot_y(angle: float) -> np.ndarray:
    """Rotation about +y (down): maps +z towards +x for a positive angle."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rigid(rot: np.ndarray, t: np.ndarray | tuple[float, float, float]) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = t
    return out


def _rotate(rot: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(3, 3) rotation applied to (N, 3) points; written as R @ P^T because numpy's (N, 3) @ (3, 3) is ~10x slower."""
    return (rot @ points.T).T


def _inv(transform: np.ndarray) -> np.ndarray:
    """Closed-form inverse of (..., 4, 4) rigid transforms."""
    rot_t = np.swapaxes(transform[..., :3, :3], -1, -2)
    out = np.zeros_like(transform)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -(rot_t @ transform[..., :3, 3, None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


@dataclass(frozen=True, eq=False)
class CarSpec:
    """One box car. ``pose0``: (4, 4) world pose of its body frame at t = 0 (see module doc).

    Motion: constant body-frame twist, ``speed`` (m/s) along body z and ``yaw_rate`` (rad/s)
    about body y (vertical), i.e. a circular arc on the road.
    """

    id: int
    length: float
    width: float
    height: float
    pose0: np.ndarray
    speed: float = 0.0
    yaw_rate: float = 0.0

    @property
    def parked(self) -> bool:
        return self.speed == 0.0 and self.yaw_rate == 0.0

    def pose(self, t: float) -> np.ndarray:
        """(4, 4) world pose of the body frame at time ``t`` (s): pose0 @ exp(t [0, 0, v, 0, w, 0])."""
        theta = self.yaw_rate * t
        if abs(theta) < 1e-9:
            local = (0.0, 0.0, self.speed * t)
        else:
            r = self.speed / self.yaw_rate
            local = (r * (1.0 - math.cos(theta)), 0.0, r * math.sin(theta))
        return self.pose0 @ _rigid(_rot_y(theta), local)

    def lower(self) -> np.ndarray:
        return np.array([-self.width / 2, -self.height, -self.length / 2])

    def upper(self) -> np.ndarray:
        return np.array([self.width / 2, 0.0, self.length / 2])


@dataclass(frozen=True)
class _Texture:
    """Periodic luminance texture stack: levels (L, N, N) float32, level 0 sharp, level k >= 1 blurred by sigma1 2^(k-1)."""

    levels: np.ndarray
    texel: float  # m per texel

    def sample(self, a: np.ndarray, b: np.ndarray, blur: np.ndarray) -> np.ndarray:
        """Luminance at surface coordinates (a, b) (m), prefiltered by a Gaussian of std ``blur`` (m): (N,) in (0, 1)."""
        n = self.levels.shape[1]
        mask = n - 1
        sigma1 = self.texel
        want = blur
        lv = np.where(want <= sigma1, want / sigma1, 1.0 + np.log2(np.maximum(want, sigma1) / sigma1))
        lv = np.clip(lv, 0.0, self.levels.shape[0] - 1.0)
        l0 = np.minimum(np.floor(lv).astype(np.intp), self.levels.shape[0] - 2)
        wl = lv - l0
        x, y = a / self.texel, b / self.texel
        x0f, y0f = np.floor(x), np.floor(y)
        fx, fy = x - x0f, y - y0f
        # Integer wrap with a power-of-two side: the texture tiles the plane.
        x0 = x0f.astype(np.int64) & mask
        y0 = y0f.astype(np.int64) & mask
        x1, y1 = (x0 + 1) & mask, (y0 + 1) & mask
        # Flat indexing into the stack: one gather per corner and level.
        flat = self.levels.reshape(-1)
        out = np.zeros_like(a)
        for dl, wgt in ((0, 1.0 - wl), (1, wl)):
            lvl = (l0 + dl) * n * n
            v00 = flat[lvl + y0 * n + x0]
            v01 = flat[lvl + y0 * n + x1]
            v10 = flat[lvl + y1 * n + x0]
            v11 = flat[lvl + y1 * n + x1]
            val = (v00 * (1 - fx) + v01 * fx) * (1 - fy) + (v10 * (1 - fx) + v11 * fx) * fy
            out += wgt * val
        return out


def _make_texture(rng: np.random.Generator, texel: float, wavelengths: tuple[float, float], contrast: float) -> _Texture:
    """Band-limited periodic noise with a 1/f amplitude spectrum between the two wavelengths (m)."""
    n = _TEX_SIZE
    freq = np.fft.fftfreq(n, d=texel)  # cycles per metre
    f = np.hypot(freq[:, None], np.fft.rfftfreq(n, d=texel)[None, :])
    f_hi, f_lo = 1.0 / wavelengths[0], 1.0 / wavelengths[1]
    amp = np.exp(-((f / f_hi) ** 2)) * (1.0 - np.exp(-((f / f_lo) ** 2))) / np.maximum(f, 1e-12)
    amp[0, 0] = 0.0
    noise = np.fft.irfft2(np.fft.rfft2(rng.standard_normal((n, n))) * amp, s=(n, n))
    noise = (noise - noise.mean()) / noise.std()
    # tanh keeps the luminance in (0.15, 0.85) smoothly (no clipping kinks).
    lum = 0.5 + 0.35 * np.tanh(contrast * noise)
    spec = np.fft.rfft2(lum)
    levels = [lum]
    for k in range(1, _TEX_LEVELS):
        sigma = texel * 2.0 ** (k - 1)
        levels.append(np.fft.irfft2(spec * np.exp(-2.0 * (math.pi * sigma * f) ** 2), s=(n, n)))
    return _Texture(levels=np.stack(levels).astype(np.float32), texel=texel)


@dataclass(frozen=True)
class _Plane:
    """World plane X[axis] = offset, textured in world coordinates (coord_axes) plus an offset."""

    axis: int
    offset: float
    coord_axes: tuple[int, int]
    tex_offset: tuple[float, float]
    texture: _Texture
    tint: np.ndarray  # (3,) RGB
    shade: float


@dataclass(frozen=True)
class _Box:
    car: CarSpec
    texture: _Texture
    tint: np.ndarray  # (3,)
    # Per face (index axis * 2 + (0 lower, 1 upper)): brightness and texture offsets (m).
    shades: np.ndarray  # (6,)
    tex_offsets: np.ndarray  # (6, 2)


# Texture coordinates on a box face with normal along axis k: the other two body axes.
_FACE_A = np.array([2, 0, 0])
_FACE_B = np.array([1, 2, 1])


@dataclass
class _Scene:
    camera: StereoCamera
    planes: list[_Plane]
    boxes: list[_Box]
    poses: np.ndarray  # (N, 4, 4) camera in world
    car_poses: np.ndarray  # (N, K, 4, 4) body frames in world
    z_far: float
    texture_blur: float  # prefilter std per pixel footprint
