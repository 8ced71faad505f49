"""KITTI Odometry layout, poses, and the drift metric (relative pose error per distance travelled).

Layout: ``sequences/<name>/image_0/*.png`` (left grey), ``image_1/*.png`` (right grey),
``calib.txt`` (``P0:`` ... ``P3:`` 3x4 row-major), optional ``poses.txt`` (one 3x4 row-major pose
per line: the left camera at frame k in the coordinates of the left camera at frame 0) and
``times.txt`` (seconds).

Poses here are (N, 4, 4) float64 camera-to-world transforms (world = first camera frame,
REP-103 optical axes: x right, y down, z forward).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from drisf_ros.core.geometry import StereoCamera
from drisf_ros.core.stereo_set import StereoFrame
from drisf_ros.eval.kitti import FRAME_INTERVAL_S, KittiError, read_key_values, stereo_camera_from_projections
from drisf_ros.eval.metrics import rigid_motion_errors

DEFAULT_SEGMENT_M = 10.0


class OdometryError(Exception):
    """A KITTI odometry file is missing or malformed, or trajectories do not fit together."""


@dataclass
class OdometrySequence:
    """One odometry sequence: image paths (sorted, index-aligned), camera, optional poses and stamps."""

    name: str
    path: Path
    left: list[Path]
    right: list[Path]
    camera: StereoCamera
    poses: np.ndarray | None = None   # (N, 4, 4)
    times: np.ndarray | None = None   # (N,) s

    def __len__(self) -> int:
        return len(self.left)

    def frame(self, k: int) -> StereoFrame:
        """Set k: its images, its stamp (times.txt, else k frame intervals), frame id 'camera'
        and sequence number k (so pairs that skip sets know it)."""
        stamp = float(self.times[k]) if self.times is not None else k * FRAME_INTERVAL_S
        return StereoFrame(read_image(self.left[k]), read_image(self.right[k]), self.camera, stamp=stamp,
                           frame_id='camera', sequence=k)


def read_image(path: str | Path) -> np.ndarray:
    """An odometry image -> (H, W) uint8 grey (colour images are converted)."""
    path = Path(path)
    if not path.is_file():
        msg = f'{path} does not exist'
        raise OdometryError(msg)
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        msg = f'{path} could not be decoded as an image'
        raise OdometryError(msg)
    return img


def read_poses(path: str | Path) -> np.ndarray:
    """``poses.txt`` (12 numbers a line, 3x4 row-major) -> (N, 4, 4) float64."""
    path = Path(path)
    try:
        lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    except OSError as err:
        msg = f'cannot read poses file {path}: {err}'
        raise OdometryError(msg) from err
    poses = np.tile(np.eye(4), (len(lines), 1, 1))
    for k, line in enumerate(lines):
        try:
            vals = np.array([float(x) for x in line.split()], dtype=np.float64)
        except ValueError as err:
            msg = f'{path}:{k + 1}: not a list of numbers'
            raise OdometryError(msg) from err
        if vals.size != 12:
            msg = f'{path}:{k + 1}: {vals.size} numbers, expected 12 (3x4 row-major)'
            raise OdometryError(msg)
        poses[k, :3, :] = vals.reshape(3, 4)
    return poses


def write_poses(path: str | Path, poses: np.ndarray) -> Path:
    """(N, 4, 4) -> ``poses.txt`` in the KITTI format (the devkit's input for estimates too)."""
    path = Path(path)
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        msg = f'poses must be (N, 4, 4), got {poses.shape}'
        raise OdometryError(msg)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(''.join(' '.join(f'{x:.6e}' for x in p[:3].reshape(-1)) + '\n' for p in poses))
    return path


def read_odometry_calib(path: str | Path, width: int, height: int) -> StereoCamera:
    """``calib.txt`` (P0 left grey, P1 right grey) -> StereoCamera; baseline = (P0[0,3] - P1[0,3]) / fx."""
    path = Path(path)
    try:
        mats = read_key_values(path)
    except KittiError as err:
        raise OdometryError(str(err)) from err
    for key in ('P0', 'P1'):
        if key not in mats or mats[key].size != 12:
            msg = f'{path}: missing or malformed {key}: line (expected 12 numbers)'
            raise OdometryError(msg)
    try:
        return stereo_camera_from_projections(mats['P0'].reshape(3, 4), mats['P1'].reshape(3, 4), width, height, str(path))
    except KittiError as err:
        raise OdometryError(str(err)) from err


def paired_images(path: Path, left_dir: str, right_dir: str) -> tuple[list[Path], list[Path]]:
    """The PNGs of ``path/left_dir`` and ``path/right_dir``, sorted; they must pair up by name."""
    left = sorted((path / left_dir).glob('*.png'))
    right = sorted((path / right_dir).glob('*.png'))
    if not left:
        msg = f'{path / left_dir} holds no PNG images'
        raise OdometryError(msg)
    if [p.name for p in left] != [p.name for p in right]:
        msg = f'{path}: {left_dir} has {len(left)} images and {right_dir} {len(right)}, or their names differ'
        raise OdometryError(msg)
    return left, right


def list_sequences(root: str | Path) -> list[str]:
    """Names of the sequences under ``root/sequences`` (or ``root`` itself when it is that folder)."""
    root = Path(root)
    seqs = root / 'sequences' if (root / 'sequences').is_dir() else root
    return sorted(p.name for p in seqs.iterdir() if (p / 'image_0').is_dir())


def load_sequence(root: str | Path, name: str | None = None) -> OdometrySequence:
    """``root/sequences/<name>`` (or ``root`` itself when ``name`` is None) -> OdometrySequence."""
    root = Path(root)
    if name is None:
        path = root
    else:
        path = root / 'sequences' / name if (root / 'sequences').is_dir() else root / name
    left, right = paired_images(path, 'image_0', 'image_1')
    h, w = read_image(left[0]).shape[:2]
    camera = read_odometry_calib(path / 'calib.txt', w, h)
    poses = read_poses(path / 'poses.txt') if (path / 'poses.txt').is_file() else None
    if poses is not None and len(poses) != len(left):
        msg = f'{path}: poses.txt has {len(poses)} poses for {len(left)} images'
        raise OdometryError(msg)
    times = None
    if (path / 'times.txt').is_file():
        times = np.loadtxt(path / 'times.txt', dtype=np.float64, ndmin=1)
        if len(times) != len(left):
            msg = f'{path}: times.txt has {len(times)} stamps for {len(left)} images'
            raise OdometryError(msg)
    return OdometrySequence(path.name, path, left, right, camera, poses, times)


def path_lengths(poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) -> (N,) distance travelled from frame 0 along the camera centres (m)."""
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def trajectory_drift(est_poses: np.ndarray, gt_poses: np.ndarray, length: float = DEFAULT_SEGMENT_M) -> dict[str, float]:
    """Relative pose error over every sub-trajectory of ``length`` metres of GT path.

    For each start i, j is the first index whose GT path length from i is >= ``length``
    (starts without such j are skipped). Error E = (Gt_i^-1 Gt_j)^-1 (Est_i^-1 Est_j);
    translation error |t(E)| (m), rotation error angle(R(E)) (deg).

    Returns: ``t_err_m``, ``r_err_deg`` (means), ``t_err_max_m``, ``r_err_max_deg``,
    ``t_err_pct`` (100 t_err_m / length, the KITTI "%" figure), ``t_err_m_per_m``,
    ``r_err_deg_per_m`` (means / length), ``segments`` (count; 0 and NaN errors when the GT path is
    shorter than ``length``), ``length_m``, ``path_m`` (GT path length), ``ate_rmse_m`` (RMSE of
    camera positions, no alignment) and ``final_t_err_m`` (position error at the last frame).
    """
    est = np.asarray(est_poses, dtype=np.float64)
    gt = np.asarray(gt_poses, dtype=np.float64)
    if est.ndim != 3 or est.shape[1:] != (4, 4) or est.shape != gt.shape:
        msg = f'estimate {est.shape} and ground truth {gt.shape} must both be (N, 4, 4)'
        raise OdometryError(msg)
    if not length > 0:
        msg = f'segment length must be positive, got {length}'
        raise OdometryError(msg)
    dist = path_lengths(gt)
    starts, ends = [], []
    for i in range(len(gt)):
        j = int(np.searchsorted(dist, dist[i] + length, side='left'))
        if j < len(gt):
            starts.append(i)
            ends.append(j)
    i_idx, j_idx = np.array(starts, dtype=int), np.array(ends, dtype=int)
    if len(i_idx):
        gt_rel = np.linalg.inv(gt[i_idx]) @ gt[j_idx]
        est_rel = np.linalg.inv(est[i_idx]) @ est[j_idx]
        t_err, r_err = rigid_motion_errors(est_rel, gt_rel)
        t_err, r_err = np.atleast_1d(t_err), np.atleast_1d(r_err)
    else:
        t_err = r_err = np.array([np.nan])
    pos_err = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    t_mean, r_mean = float(np.mean(t_err)), float(np.mean(r_err))
    return {
        't_err_m': t_mean,
        'r_err_deg': r_mean,
        't_err_max_m': float(np.max(t_err)),
        'r_err_max_deg': float(np.max(r_err)),
        't_err_pct': 100.0 * t_mean / length,
        't_err_m_per_m': t_mean / length,
        'r_err_deg_per_m': r_mean / length,
        'segments': float(len(i_idx)),
        'length_m': float(length),
        'path_m': float(dist[-1]),
        'ate_rmse_m': float(np.sqrt(np.mean(pos_err**2))),
        'final_t_err_m': float(pos_err[-1]),
    }


# ---------------------------------------------------------------- picture

_GT_BGR = (170, 100, 20)      # blue
_EST_BGR = (40, 90, 230)      # orange-red
_AXIS_BGR = (150, 150, 150)


def _nice_step(span: float, target: int = 6) -> float:
    """A 1/2/5 x 10^k step giving about ``target`` ticks over ``span``."""
    raw = max(span, 1e-9) / target
    mag = 10 ** np.floor(np.log10(raw))
    for m in (1, 2, 5, 10):
        if raw <= m * mag:
            return float(m * mag)
    return float(10 * mag)


@dataclass(frozen=True)
class _PlotArea:
    """Where metres land on the picture: a square plot of ``plot`` px at (left, top), ``scale``
    px per metre around ``centre`` (x, z); x right, z forward up."""

    left: int
    top: int
    plot: int
    scale: float
    centre: np.ndarray

    @property
    def box(self) -> tuple[int, int, int, int]:
        return self.left, self.top, self.left + self.plot, self.top + self.plot

    def x_px(self, x: float | np.ndarray) -> float | np.ndarray:
        return self.left + self.plot / 2 + (x - self.centre[0]) * self.scale

    def y_px(self, z: float | np.ndarray) -> float | np.ndarray:
        return self.top + self.plot / 2 - (z - self.centre[1]) * self.scale  # z forward is up

    def to_px(self, pts: np.ndarray) -> np.ndarray:
        return np.stack([self.x_px(pts[:, 0]), self.y_px(pts[:, 1])], axis=1)


_FONT = cv2.FONT_HERSHEY_SIMPLEX


def plot_trajectory(
    est: np.ndarray | None,
    gt: np.ndarray | None,
    path_png: str | Path | None = None,
    *,
    size: int = 800,
    title: str = '',
) -> np.ndarray:
    """Top-down (x right, z up the picture) plot of (N, 4, 4) trajectories -> (size, size, 3) RGB uint8.

    Equal scale on both axes, grid ticks labelled in metres, a scale bar and a legend; GT blue,
    estimate orange-red, start marked with a circle. Written to ``path_png`` when given.
    """
    tracks = [(name, np.asarray(p, dtype=np.float64)[:, :3, 3], colour)
              for name, p, colour in (('ground truth', gt, _GT_BGR), ('estimate', est, _EST_BGR)) if p is not None]
    if not tracks:
        msg = 'plot_trajectory needs at least one of est and gt'
        raise OdometryError(msg)
    xz = np.concatenate([t[1][:, [0, 2]] for t in tracks])
    lo, hi = xz.min(axis=0), xz.max(axis=0)
    span = float(max(hi[0] - lo[0], hi[1] - lo[1], 1.0))
    margin_l, margin_r, margin_t, margin_b = 70, 20, 60, 50
    plot = size - max(margin_l + margin_r, margin_t + margin_b)
    area = _PlotArea(margin_l, margin_t, plot, plot / (span * 1.05), (lo + hi) / 2)  # scale: px per metre

    img = np.full((size, size, 3), 255, np.uint8)
    step = _nice_step(span * 1.05)
    _draw_grid(img, area, step, span * 1.05 / 2)
    for k, (_, pts, colour) in enumerate(tracks):
        px = np.round(area.to_px(pts[:, [0, 2]])).astype(np.int32)
        # Ground truth wider, so an estimate on top of it leaves it visible.
        cv2.polylines(img, [px.reshape(-1, 1, 2)], False, colour, 4 if k == 0 and len(tracks) > 1 else 2, cv2.LINE_AA)
        cv2.circle(img, tuple(int(v) for v in px[0]), 5, colour, 1, cv2.LINE_AA)
    _draw_scale_bar(img, area, step)
    x0, y0 = area.left, area.top
    for k, (name, _, colour) in enumerate(tracks):
        ly = y0 + 20 + 20 * k
        cv2.line(img, (x0 + 10, ly - 4), (x0 + 35, ly - 4), colour, 3)
        cv2.putText(img, name, (x0 + 42, ly), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    if title:
        cv2.putText(img, title, (margin_l, 30), _FONT, 0.6, (0, 0, 0), 1, cv2.LINE_AA)

    rgb = np.ascontiguousarray(img[..., ::-1])
    if path_png is not None:
        path = Path(path_png)
        path.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(path), img):
            msg = f'could not write {path}'
            raise OdometryError(msg)
    return rgb


def _draw_grid(img: np.ndarray, area: _PlotArea, step: float, half: float) -> None:
    """Grid lines every ``step`` m over ``half`` m either side of the centre, labelled; the frame, axis names."""
    x0, y0, x1, y1 = area.box
    for axis in (0, 1):
        first = np.ceil((area.centre[axis] - half) / step) * step
        for val in np.arange(first, area.centre[axis] + half + 1e-9, step):
            label = f'{round(float(val), 9) + 0.0:g}'  # + 0.0 turns -0 into 0
            if axis == 0:
                px = int(round(area.x_px(val)))
                cv2.line(img, (px, y0), (px, y1), (235, 235, 235), 1)
                cv2.putText(img, label, (px - 10, y1 + 18), _FONT, 0.4, (80, 80, 80), 1, cv2.LINE_AA)
            else:
                py = int(round(area.y_px(val)))
                cv2.line(img, (x0, py), (x1, py), (235, 235, 235), 1)
                cv2.putText(img, label, (5, py + 4), _FONT, 0.4, (80, 80, 80), 1, cv2.LINE_AA)
    cv2.rectangle(img, (x0, y0), (x1, y1), _AXIS_BGR, 1)
    cv2.putText(img, 'x [m]', (x1 - 40, y1 + 38), _FONT, 0.45, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.putText(img, 'z [m]', (5, y0 - 8), _FONT, 0.45, (60, 60, 60), 1, cv2.LINE_AA)


def _draw_scale_bar(img: np.ndarray, area: _PlotArea, step: float) -> None:
    """One tick step, bottom-right inside the plot."""
    bar = int(round(step * area.scale))
    _, _, x1, y1 = area.box
    bx1, by = x1 - 15, y1 - 15
    cv2.line(img, (bx1 - bar, by), (bx1, by), (0, 0, 0), 2)
    for bx in (bx1 - bar, bx1):
        cv2.line(img, (bx, by - 4), (bx, by + 4), (0, 0, 0), 2)
    cv2.putText(img, f'{step:g} m', (bx1 - bar, by - 8), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
