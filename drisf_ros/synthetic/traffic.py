"""Where the ego vehicle and the cars go: the ego camera's path (a gently weaving heading
integrated at constant speed, a small pitch), and cars rejection-sampled so that they stay on the
street, clear of each other and of the ego vehicle over the whole sequence, and are visible at
frame 0 (frames as in ``drisf_ros.synthetic.sequence``)."""

from __future__ import annotations

import math

import numpy as np

from drisf_ros.core.geometry import MIN_DEPTH, StereoCamera
from drisf_ros.synthetic.scene import CarSpec, SyntheticError, _inv, _rigid, _rot_x, _rot_y

# Clearance (m) kept between cars, between a car and the ego vehicle, and from the facades.
_CLEARANCE = 0.5
# Ego vehicle footprint in the camera's heading frame: x half-width and z range (m).
_EGO_HALF_WIDTH, _EGO_Z = 1.0, (-4.0, 1.5)


def _footprint_rect(pose2d: np.ndarray, half_w: float, z_lo: float, z_hi: float) -> np.ndarray:
    """(4, 2) corners (x, z) of a rectangle given in a frame with (x, z, heading) pose2d."""
    x, z, psi = pose2d
    c, s = math.cos(psi), math.sin(psi)
    loc = np.array([[-half_w, z_lo], [half_w, z_lo], [half_w, z_hi], [-half_w, z_hi]])
    # Heading psi maps body z to (sin psi, cos psi) in world (x, z): same as _rot_y.
    wx = x + c * loc[:, 0] + s * loc[:, 1]
    wz = z - s * loc[:, 0] + c * loc[:, 1]
    return np.stack([wx, wz], axis=1)


def _rects_overlap(a: np.ndarray, b: np.ndarray, margin: float) -> bool:
    """Separating-axis test of two convex (4, 2) rectangles, each grown by margin/2."""
    for poly in (a, b):
        for i in range(4):
            edge = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-edge[1], edge[0]]) / np.linalg.norm(edge)
            pa, pb = a @ axis, b @ axis
            if pa.max() + margin < pb.min() or pb.max() + margin < pa.min():
                return False
    return True


def _pose2d(transform: np.ndarray) -> np.ndarray:
    """(x, z, heading) of a world pose whose rotation is about y."""
    return np.array([transform[0, 3], transform[2, 3], math.atan2(transform[0, 2], transform[2, 2])])


def ego_poses(n: int, dt: float, speed: float, yaw_amp: float, yaw_period: float, pitch_amp: float,
               pitch_period: float, rng: np.random.Generator) -> np.ndarray:
    """(n, 4, 4) camera poses: heading yaw_amp (sin(w t + phase) - sin phase) integrated at ``speed``; pose 0 = I."""
    phase_y, phase_p = rng.uniform(0, 2 * math.pi, size=2)
    wy, wp = 2 * math.pi / yaw_period, 2 * math.pi / pitch_period

    def yaw(t: np.ndarray) -> np.ndarray:
        return yaw_amp * (np.sin(wy * t + phase_y) - math.sin(phase_y))

    poses = np.empty((n, 4, 4))
    steps = 64  # trapezoid steps per frame for the path integral (the poses define the truth)
    x = z = 0.0
    for k in range(n):
        t = k * dt
        if k > 0:
            ts = np.linspace(t - dt, t, steps + 1)
            th = yaw(ts)
            x += speed * np.trapezoid(np.sin(th), ts)
            z += speed * np.trapezoid(np.cos(th), ts)
        pitch = pitch_amp * (math.sin(wp * t + phase_p) - math.sin(phase_p))
        poses[k] = _rigid(_rot_y(float(yaw(np.array(t)))) @ _rot_x(pitch), (x, 0.0, z))
    poses[0] = np.eye(4)
    return poses


def place_cars(rng: np.random.Generator, *, n_cars: int, n_parked: int, poses: np.ndarray, camera: StereoCamera,
                dt: float, car_distance: tuple[float, float], car_speed: tuple[float, float], car_yaw_rate: float,
                car_size: tuple[float, float, float], size_jitter: float, camera_height: float,
                street_half_width: float, z_far: float) -> list[CarSpec]:
    """Rejection-sample cars that stay on the street, clear of each other and of the ego vehicle, visible at frame 0."""
    n = poses.shape[0]
    times = np.arange(n) * dt
    ego_rects = [_footprint_rect(_pose2d(p), _EGO_HALF_WIDTH, *_EGO_Z) for p in poses]
    cars: list[CarSpec] = []
    rects: list[list[np.ndarray]] = []
    lanes = (-3.5, 0.0, 3.5)  # oncoming on the left (right-hand traffic), ego lane, right lane
    for idx in range(n_cars):
        parked = idx < n_parked
        for _ in range(500):
            scale = 1.0 + rng.uniform(-size_jitter, size_jitter, size=3)
            length, width, height = (float(s * c) for s, c in zip(scale, car_size))
            z = rng.uniform(*car_distance)
            if parked:
                side = rng.choice((-1.0, 1.0))
                x = side * (street_half_width - width / 2 - _CLEARANCE - rng.uniform(0.0, 0.6))
                heading = rng.choice((0.0, math.pi)) + rng.normal(0.0, 0.05)
                speed = yaw_rate = 0.0
            else:
                lane = lanes[int(rng.integers(len(lanes)))]
                x = lane + rng.uniform(-0.4, 0.4)
                heading = (math.pi if lane < 0 else 0.0) + rng.uniform(-0.1, 0.1)
                speed = rng.uniform(*car_speed)
                yaw_rate = rng.uniform(-car_yaw_rate, car_yaw_rate)
            car = CarSpec(id=idx + 1, length=length, width=width, height=height,
                          pose0=_rigid(_rot_y(heading), (x, camera_height, z)), speed=speed, yaw_rate=yaw_rate)
            if _car_fits(car, times, ego_rects, rects, camera, poses[0], street_half_width, z_far):
                cars.append(car)
                rects.append([_footprint_rect(_pose2d(car.pose(t)), width / 2, -length / 2, length / 2) for t in times])
                break
        else:
            msg = (f'could not place car {idx + 1} of {n_cars} clear of the others over {n} frames; '
                   'use fewer cars, a wider car_distance range or a shorter sequence')
            raise SyntheticError(msg)
    return cars


def _car_fits(car: CarSpec, times: np.ndarray, ego_rects: list[np.ndarray], others: list[list[np.ndarray]],
              camera: StereoCamera, pose0: np.ndarray, street_half_width: float, z_far: float) -> bool:
    # Visible at frame 0: the box centre projects inside the image, in front of the camera.
    centre = (_inv(pose0) @ car.pose0 @ np.array([0.0, -car.height / 2, 0.0, 1.0]))[:3]
    if centre[2] <= MIN_DEPTH:
        return False
    u = camera.fx * centre[0] / centre[2] + camera.cx
    v = camera.fy * centre[1] / centre[2] + camera.cy
    if not (0 <= u <= camera.width - 1 and 0 <= v <= camera.height - 1):
        return False
    for k, t in enumerate(times):
        rect = _footprint_rect(_pose2d(car.pose(t)), car.width / 2, -car.length / 2, car.length / 2)
        if np.abs(rect[:, 0]).max() > street_half_width - 0.2 or rect[:, 1].max() > z_far - 1.0:
            return False
        if _rects_overlap(rect, ego_rects[k], _CLEARANCE):
            return False
        if any(_rects_overlap(rect, other[k], _CLEARANCE) for other in others):
            return False
    return True
