"""Stereo image sequences with exact ground truth, rendered by analytic ray casting.

Frames (REP-103 optical everywhere: x right, y down, z forward):
- world: the left optical frame of frame 0 ("cam0" of the first pair). Poses are (4, 4) float64.
- ``poses[k]``: pose of the left camera of frame k in the world (``poses[0]`` = identity).
- car body frame: origin at the centre of the box's bottom face, z forward (length), x right
  (width), y down (the box spans y in [-height, 0]).

Scene: a flat road ``y = camera_height`` (world), facades ``x = +-street_half_width``, a far wall
``z = z_far``, and box cars driving on the road at constant speed and yaw rate (parked cars do
not move). Every ray hits a surface, so ground truth is dense and finite at t0.

Textures are functions of surface coordinates (metres), so they move rigidly with their surface:
band-limited periodic noise, sampled bilinearly from a pre-blurred stack chosen by the pixel's
footprint on the surface (mip-mapping without resolution change) so distant surfaces do not alias.
Shading is constant per face, so brightness constancy holds up to that footprint filtering and
image interpolation.

Ground truth is evaluated at pixel centres (u = column, v = row) in float64:
``X_cam1 = T_i X_cam0`` with ``T_i = P1^-1 C_i(t1) C_i(t0)^-1 P0`` for car i and ``T_0 = E^-1`` for
the background, ``E = P0^-1 P1`` (docs/conventions.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drisf_ros.core.geometry import MIN_DEPTH, StereoCamera
from drisf_ros.core.stereo_set import StereoFrame
from drisf_ros.synthetic.render import _camera_rays, _cast, _render
from drisf_ros.synthetic.traffic import ego_poses, place_cars
from drisf_ros.synthetic.scene import (
    CarSpec,
    SyntheticError,
    _Box,
    _inv,
    _make_texture,
    _Plane,
    _rotate,
    _Scene,
    _Texture,
)

# KITTI Scene Flow 2015 colour rig: P_rect_02 / P_rect_03, baseline (44.85728 + 339.5242) / fx = 0.5327 m
# (0.5372 m is the grey odometry pair's).
KITTI_CAMERA = StereoCamera(
    fx=721.5377, fy=721.5377, cx=609.5593, cy=172.854, baseline=(44.85728 + 339.5242) / 721.5377, width=1242, height=375
)
DT = 0.1  # s between frames (KITTI's 10 Hz)
CAMERA_HEIGHT = 1.65  # m, camera above the road
CAR_SIZE = (4.2, 1.6, 1.5)  # length, width, height (m)

DEFAULT_WIDTH, DEFAULT_HEIGHT = 320, 96

# A t0 point counts as visible at t1 when the t1 ray through its projection hits within this relative depth.
_VISIBLE_RTOL = 1e-6


def kitti_camera(width: int = KITTI_CAMERA.width, height: int = KITTI_CAMERA.height) -> StereoCamera:
    """The KITTI rig resampled to ``width`` x ``height`` (per-axis scale, pixel centres consistent)."""
    if width <= 0 or height <= 0:
        msg = f'image size must be positive, got {width}x{height}'
        raise SyntheticError(msg)
    k = KITTI_CAMERA
    sx, sy = width / k.width, height / k.height
    return StereoCamera(
        fx=k.fx * sx, fy=k.fy * sy, cx=(k.cx + 0.5) * sx - 0.5, cy=(k.cy + 0.5) * sy - 0.5,
        baseline=k.baseline, width=width, height=height, doffs=k.doffs * sx,
    )


@dataclass(eq=False)
class SyntheticPair:
    """Two stereo sets and their exact ground truth, all dense maps on the **t0 left grid** unless said.

    ``disparity0``: (H, W) float64 disparity at t0. ``disparity1``: (H, W) disparity at t1 on the
    **t1** grid. ``disparity_warp``: (H, W) disparity at t1 of each t0 pixel's point (KITTI disp_1).
    ``flow``: (H, W, 2) (du, dv) px, left t0 -> left t1. ``scene_flow``: (H, W, 3) X_cam1 - X_cam0 (m).
    ``occluded``: (H, W) bool, the t0 point is not visible in left t1 (outside [0, W-1] x [0, H-1],
    behind the camera, or hidden); ``flow``/``disparity_warp`` are NaN where the point is behind cam1.
    ``instances``: (H, W) int32 car ids on t0 (0 = road, facades, far wall); ids are the cars'
    stable sequence ids (``CarSpec.id``), not necessarily contiguous. ``instances1``: same on t1.
    ``object_motions``: id -> (4, 4) T_i, X_cam1 = T_i X_cam0, for the ids visible in ``instances``.
    ``ego_motion``: (4, 4) E, pose of cam1 in cam0 (background motion is E^-1).
    ``object_world_motions``: id -> E @ T_i (identity for parked cars).
    """

    frame0: StereoFrame
    frame1: StereoFrame
    camera: StereoCamera
    disparity0: np.ndarray
    disparity1: np.ndarray
    disparity_warp: np.ndarray
    flow: np.ndarray
    scene_flow: np.ndarray
    occluded: np.ndarray
    instances: np.ndarray
    instances1: np.ndarray
    object_motions: dict[int, np.ndarray]
    ego_motion: np.ndarray
    object_world_motions: dict[int, np.ndarray]
    parked_ids: frozenset[int] = frozenset()

    @property
    def instance_motions(self) -> dict[int, np.ndarray]:
        """id -> T_i including the background 0 -> E^-1."""
        return {0: _inv(self.ego_motion), **self.object_motions}


@dataclass(eq=False)
class SyntheticSequence:
    """A rendered sequence. ``poses``: (N, 4, 4) left camera in world (``poses[0]`` = I).

    ``car_poses``: (N, K, 4, 4) body frames in world, index j for ``cars[j]`` (id j + 1).
    ``disparities``: (N, H, W) float64 GT disparity of each frame on its own left grid;
    ``instances``: (N, H, W) int32. ``ego_motions``: (N-1, 4, 4), ``E_k = poses[k]^-1 poses[k+1]``.
    ``object_motions[k]`` / ``object_world_motions[k]``: id -> (4, 4) for every car, pair k -> k+1.
    ``pair(k)`` gives the dense ground truth of frames k, k+1. Scene planes (world): road
    ``y = camera_height``, facades ``x = +-street_half_width``, far wall ``z = z_far``.
    """

    frames: list[StereoFrame]
    camera: StereoCamera
    stamps: np.ndarray
    poses: np.ndarray
    cars: tuple[CarSpec, ...]
    car_poses: np.ndarray
    disparities: np.ndarray
    instances: np.ndarray
    ego_motions: np.ndarray
    object_motions: list[dict[int, np.ndarray]]
    object_world_motions: list[dict[int, np.ndarray]]
    camera_height: float
    street_half_width: float
    z_far: float
    _scene: _Scene = field(repr=False)
    _depths: np.ndarray = field(repr=False)

    def __len__(self) -> int:
        return len(self.frames)

    def pair(self, k: int) -> SyntheticPair:
        """Frames k and k + 1 with dense ground truth (see SyntheticPair)."""
        if not 0 <= k < len(self.frames) - 1:
            msg = f'pair index {k} out of range for a sequence of {len(self.frames)} frames'
            raise IndexError(msg)
        cam = self.camera
        h, w = cam.height, cam.width
        vv, uu = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing='ij')
        z0 = self._depths[k]
        ids0 = self.instances[k]
        x0 = np.stack([(uu - cam.cx) / cam.fx * z0, (vv - cam.cy) / cam.fy * z0, z0], axis=-1)
        ego = self.ego_motions[k]
        motions = self.object_motions[k]
        x0 = x0.reshape(-1, 3)
        ids_flat = ids0.reshape(-1)
        x1 = _rotate(_inv(ego)[:3, :3], x0) + _inv(ego)[:3, 3]
        for cid in np.unique(ids0):
            if cid == 0:
                continue
            m = ids_flat == cid
            tr = motions[int(cid)]
            x1[m] = _rotate(tr[:3, :3], x0[m]) + tr[:3, 3]
        x0, x1 = x0.reshape(h, w, 3), x1.reshape(h, w, 3)
        z1 = x1[..., 2]
        front = z1 > MIN_DEPTH
        zs = np.where(front, z1, 1.0)
        u1 = cam.fx * x1[..., 0] / zs + cam.cx
        v1 = cam.fy * x1[..., 1] / zs + cam.cy
        flow = np.stack([u1 - uu, v1 - vv], axis=-1)
        disp_warp = cam.fxb / zs
        flow[~front] = np.nan
        disp_warp[~front] = np.nan
        inside = front & (u1 >= 0) & (u1 <= w - 1) & (v1 >= 0) & (v1 <= h - 1)
        # Visibility at t1: cast the cam1 ray through the exact projection and compare depths.
        visible = np.zeros((h, w), dtype=bool)
        if inside.any():
            origin, dirs = _camera_rays(cam, u1[inside], v1[inside], right=False)
            hit = _cast(self._scene, k + 1, origin, dirs)
            visible[inside] = np.abs(hit.t - z1[inside]) <= _VISIBLE_RTOL * z1[inside]
        visible_ids = sorted(int(i) for i in np.unique(ids0) if i != 0)
        parked = frozenset(c.id for c in self.cars if c.parked and c.id in visible_ids)
        return SyntheticPair(
            frame0=self.frames[k],
            frame1=self.frames[k + 1],
            camera=cam,
            disparity0=self.disparities[k].copy(),
            disparity1=self.disparities[k + 1].copy(),
            disparity_warp=disp_warp,
            flow=flow,
            scene_flow=x1 - x0,
            occluded=~visible,
            instances=ids0.copy(),
            instances1=self.instances[k + 1].copy(),
            object_motions={i: motions[i].copy() for i in visible_ids},
            ego_motion=ego.copy(),
            object_world_motions={i: self.object_world_motions[k][i].copy() for i in visible_ids},
            parked_ids=parked,
        )


def _finish_image(rgb: np.ndarray, rng: np.random.Generator, *, colour: bool, float_images: bool, noise_std: float) -> np.ndarray:
    img = rgb if colour else rgb @ np.array([0.299, 0.587, 0.114])
    if noise_std > 0:
        img = img + rng.normal(0.0, noise_std, size=img.shape)
    img = np.clip(img, 0.0, 1.0)
    if float_images:
        return img.astype(np.float32)
    return np.rint(img * 255.0).astype(np.uint8)


def make_sequence(
    n_frames: int = 2,
    *,
    width: int | None = None,
    height: int | None = None,
    camera: StereoCamera | None = None,
    seed: int = 0,
    n_cars: int = 4,
    n_parked: int | None = None,
    dt: float = DT,
    car_distance: tuple[float, float] = (10.0, 30.0),
    car_speed: tuple[float, float] = (4.0, 14.0),
    car_yaw_rate: float = 0.15,
    car_size: tuple[float, float, float] = CAR_SIZE,
    size_jitter: float = 0.1,
    ego_speed: float = 10.0,
    ego_yaw_amplitude: float = 0.05,
    ego_yaw_period: float = 4.0,
    ego_pitch_amplitude: float = 0.003,
    ego_pitch_period: float = 1.5,
    camera_height: float = CAMERA_HEIGHT,
    street_half_width: float = 9.0,
    far_wall_distance: float = 80.0,
    supersample: int = 1,
    texture_blur: float = 0.5,
    colour: bool = True,
    float_images: bool = False,
    noise_std: float = 0.0,
    frame_instances: bool = False,
    start_stamp: float = 0.0,
) -> SyntheticSequence:
    """Render ``n_frames`` stereo sets of a street scene with exact ground truth; deterministic per ``seed``.

    Camera: ``camera`` if given, else the KITTI rig resampled to ``width`` x ``height``
    (default 320 x 96). Ego: ``ego_speed`` m/s forward, heading
    ``ego_yaw_amplitude (sin(2 pi t / ego_yaw_period + phase) - sin(phase))`` (and a small pitch
    the same way), at ``camera_height`` above the road. Cars: ``n_cars`` boxes of ``car_size``
    (length, width, height, each jittered by +-``size_jitter``), starting ``car_distance`` m ahead;
    the first ``n_parked`` (default ``n_cars // 2``) are parked along the facades (world motion
    identity), the others drive in the lanes x = -3.5 (oncoming), 0, +3.5 m at a speed drawn from
    ``car_speed`` (m/s) and a yaw rate from +-``car_yaw_rate`` (rad/s). Images: uint8 RGB (H, W, 3) by
    default, grey (H, W) when ``colour`` is False, float32 in [0, 1] when ``float_images``;
    ``supersample`` s renders s x s rays per pixel (ground truth stays at pixel centres);
    ``texture_blur``: std of the texture prefilter in pixel footprints (0 = point sampling, which
    aliases on distant surfaces; 0.5 keeps bilinear warping of the images accurate);
    ``noise_std`` adds Gaussian noise (intensity units). Stamps: ``start_stamp + k dt``.
    ``frame_instances`` puts the GT instance maps into the StereoFrames.
    """
    if n_frames < 1:
        msg = f'n_frames must be at least 1, got {n_frames}'
        raise SyntheticError(msg)
    camera = _sequence_camera(camera, width, height)
    n_parked = n_cars // 2 if n_parked is None else n_parked
    _check_arguments(n_cars=n_cars, n_parked=n_parked, car_distance=car_distance,
                     car_speed=car_speed, supersample=supersample, texture_blur=texture_blur, dt=dt,
                     camera_height=camera_height, street_half_width=street_half_width,
                     far_wall_distance=far_wall_distance)

    rng = np.random.default_rng(seed)
    poses = ego_poses(n_frames, dt, ego_speed, ego_yaw_amplitude, ego_yaw_period, ego_pitch_amplitude,
                       ego_pitch_period, rng)
    z_far = float(poses[:, 2, 3].max()) + far_wall_distance
    cars = place_cars(rng, n_cars=n_cars, n_parked=n_parked, poses=poses, camera=camera, dt=dt,
                       car_distance=car_distance, car_speed=car_speed, car_yaw_rate=car_yaw_rate, car_size=car_size,
                       size_jitter=size_jitter, camera_height=camera_height, street_half_width=street_half_width,
                       z_far=z_far)
    times = np.arange(n_frames) * dt
    car_poses = np.stack([np.stack([c.pose(t) for c in cars]) if cars else np.zeros((0, 4, 4)) for t in times])
    scene = _street_scene(rng, camera, cars, poses, car_poses, z_far=z_far, camera_height=camera_height,
                          street_half_width=street_half_width, texture_blur=texture_blur)
    frames, depths, instances = _render_frames(
        scene, rng, cars, stamps=start_stamp + times, supersample=supersample, frame_instances=frame_instances,
        finish=dict(colour=colour, float_images=float_images, noise_std=noise_std))
    ego, obj, obj_world = _true_motions(poses, car_poses, cars)
    return SyntheticSequence(
        frames=frames, camera=camera, stamps=start_stamp + times, poses=poses, cars=tuple(cars), car_poses=car_poses,
        disparities=camera.fxb / depths, instances=instances, ego_motions=ego, object_motions=obj,
        object_world_motions=obj_world, camera_height=camera_height, street_half_width=street_half_width,
        z_far=z_far, _scene=scene, _depths=depths,
    )


def _sequence_camera(camera: StereoCamera | None, width: int | None, height: int | None) -> StereoCamera:
    """``camera``, else the KITTI rig at ``width`` x ``height`` (defaults 320 x 96)."""
    if camera is None:
        return kitti_camera(width or DEFAULT_WIDTH, height or DEFAULT_HEIGHT)
    if (width is not None and width != camera.width) or (height is not None and height != camera.height):
        msg = f'width/height {width}x{height} disagree with the camera model {camera.width}x{camera.height}'
        raise SyntheticError(msg)
    return camera


def _check_arguments(*, n_cars: int, n_parked: int, car_distance: tuple[float, float],
                     car_speed: tuple[float, float], supersample: int, texture_blur: float, dt: float,
                     camera_height: float, street_half_width: float, far_wall_distance: float) -> None:
    """SyntheticError for an argument of make_sequence (the scene's and the cars') out of its range."""
    if n_cars < 0 or not 0 <= n_parked <= n_cars:
        msg = f'need 0 <= n_parked <= n_cars, got n_parked={n_parked}, n_cars={n_cars}'
        raise SyntheticError(msg)
    if not 0 < car_distance[0] <= car_distance[1]:
        msg = f'car_distance must be an increasing positive range (m), got {car_distance}'
        raise SyntheticError(msg)
    if not 0 <= car_speed[0] <= car_speed[1]:
        msg = f'car_speed must be an increasing non-negative range (m/s), got {car_speed}'
        raise SyntheticError(msg)
    if supersample < 1 or texture_blur < 0:
        msg = f'need supersample >= 1 and texture_blur >= 0, got {supersample} and {texture_blur}'
        raise SyntheticError(msg)
    if dt <= 0 or camera_height <= 0 or street_half_width <= 2.0 or far_wall_distance <= car_distance[1]:
        msg = (f'bad scene size: dt={dt}, camera_height={camera_height}, street_half_width={street_half_width}, '
               f'far_wall_distance={far_wall_distance} (must exceed car_distance {car_distance[1]})')
        raise SyntheticError(msg)


def _street_scene(rng: np.random.Generator, camera: StereoCamera, cars: list[CarSpec], poses: np.ndarray,
                  car_poses: np.ndarray, *, z_far: float, camera_height: float, street_half_width: float,
                  texture_blur: float) -> _Scene:
    """The road, two facades and the far wall, and a textured box per car (textures and tints from ``rng``)."""

    def tex(wavelengths: tuple[float, float], texel: float = 0.04, contrast: float = 1.0) -> _Texture:
        return _make_texture(rng, texel, wavelengths, contrast)

    def tint(grey: float, saturation: float) -> np.ndarray:
        # A grey level with a random hue of the given strength, kept inside [0, 1].
        return np.clip(grey * (1.0 + saturation * (rng.uniform(size=3) - 0.5)), 0.0, 1.0)

    w_half = street_half_width
    planes = [
        _Plane(1, camera_height, (0, 2), tuple(rng.uniform(0, 10, 2)), tex((0.25, 3.0), contrast=0.8), tint(0.9, 0.1), 1.0),
        _Plane(0, -w_half, (2, 1), tuple(rng.uniform(0, 10, 2)), tex((0.3, 4.0)), tint(0.95, 0.4), 0.9),
        _Plane(0, w_half, (2, 1), tuple(rng.uniform(0, 10, 2)), tex((0.3, 4.0)), tint(0.95, 0.4), 0.8),
        _Plane(2, z_far, (0, 1), tuple(rng.uniform(0, 10, 2)), tex((1.0, 12.0), texel=0.16), tint(0.9, 0.3), 0.75),
    ]
    # Face brightness: top (y lower face) brightest, sides darker, a fixed "sun" in the body frame.
    boxes = [
        _Box(car=c, texture=tex((0.3, 2.0), contrast=1.2), tint=tint(0.9, 1.2),
             shades=np.array([0.7, 0.8, 1.0, 0.5, 0.9, 0.85]), tex_offsets=rng.uniform(0, 10, (6, 2)))
        for c in cars
    ]
    return _Scene(camera=camera, planes=planes, boxes=boxes, poses=poses, car_poses=car_poses, z_far=z_far,
                  texture_blur=texture_blur)


def _render_frames(scene: _Scene, rng: np.random.Generator, cars: list[CarSpec], *, stamps: np.ndarray,
                   supersample: int, frame_instances: bool,
                   finish: dict[str, Any]) -> tuple[list[StereoFrame], np.ndarray, np.ndarray]:
    """Every frame's stereo images (``finish``: _finish_image's options, noise from ``rng``), depth and instance map."""
    camera = scene.camera
    n_frames = len(stamps)
    h, w = camera.height, camera.width
    frames: list[StereoFrame] = []
    depths = np.empty((n_frames, h, w))
    instances = np.empty((n_frames, h, w), dtype=np.int32)
    ids_of_surface = np.array([0] * len(scene.planes) + [c.id for c in cars], dtype=np.int32)
    for k in range(n_frames):
        left, hit = _render(scene, k, right=False, supersample=supersample)
        right, _ = _render(scene, k, right=True, supersample=supersample)
        if hit is None:
            vv, uu = np.meshgrid(np.arange(h, dtype=np.float64), np.arange(w, dtype=np.float64), indexing='ij')
            origin, dirs = _camera_rays(camera, uu.reshape(-1), vv.reshape(-1), right=False)
            hit = _cast(scene, k, origin, dirs)
        depths[k] = hit.t.reshape(h, w)
        instances[k] = ids_of_surface[hit.surface].reshape(h, w)
        frames.append(StereoFrame(
            left=_finish_image(left, rng, **finish), right=_finish_image(right, rng, **finish), camera=camera,
            stamp=float(stamps[k]), instances=instances[k].copy() if frame_instances else None,
        ))
    return frames, depths, instances


def _true_motions(poses: np.ndarray, car_poses: np.ndarray,
                  cars: list[CarSpec]) -> tuple[np.ndarray, list[dict[int, np.ndarray]], list[dict[int, np.ndarray]]]:
    """Per pair k -> k+1: the ego motion, and each car's motion in camera k coordinates and composed with the ego's."""
    n_frames = len(poses)
    ego = np.stack([_inv(poses[k]) @ poses[k + 1] for k in range(n_frames - 1)]) if n_frames > 1 else np.zeros((0, 4, 4))
    obj: list[dict[int, np.ndarray]] = []
    obj_world: list[dict[int, np.ndarray]] = []
    for k in range(n_frames - 1):
        o: dict[int, np.ndarray] = {}
        ow: dict[int, np.ndarray] = {}
        for j, c in enumerate(cars):
            world_step = car_poses[k + 1, j] @ _inv(car_poses[k, j])  # world frame motion of the car
            o[c.id] = _inv(poses[k + 1]) @ world_step @ poses[k]
            ow[c.id] = ego[k] @ o[c.id]
        obj.append(o)
        obj_world.append(ow)
    return ego, obj, obj_world


def make_pair(**kwargs: Any) -> SyntheticPair:
    """Two-frame case: ``make_sequence(2, **kwargs).pair(0)`` (same keyword options)."""
    return make_sequence(2, **kwargs).pair(0)
