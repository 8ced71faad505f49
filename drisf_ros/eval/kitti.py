"""KITTI Scene Flow 2015 and Stereo/Flow 2012 layouts, calibration and the devkit's PNG encodings.

Layout (``ROOT/training/`` or ``ROOT`` itself when it holds ``image_2``)::

    image_2/<id>_10.png, image_2/<id>_11.png     left RGB at t0, t1       (required)
    image_3/<id>_10.png, image_3/<id>_11.png     right RGB at t0, t1      (required)
    calib_cam_to_cam/<id>.txt                    P_rect_02, P_rect_03     (required)
    disp_occ_0, disp_noc_0 /<id>_10.png          GT disparity at t0       (optional)
    disp_occ_1, disp_noc_1 /<id>_10.png          GT disparity at t1 of the t0 pixel (optional)
    flow_occ, flow_noc /<id>_10.png              GT optical flow t0 -> t1 (optional)
    obj_map/<id>_10.png                          0 = background, > 0 = object (optional)

KITTI Stereo/Flow 2012 (``ROOT/training/`` or ``ROOT``; static scenes, so no D2 / SF ground truth
and no obj_map; ``load_frame_2012`` maps its folders to the 2015 keys of ``KittiFrame.gt``)::

    image_0/<id>_10.png, image_0/<id>_11.png     left grey at t0, t1      (required)
    image_1/<id>_10.png, image_1/<id>_11.png     right grey at t0, t1     (required)
    calib/<id>.txt                               P0, P1                   (required)
    disp_occ, disp_noc /<id>_10.png              GT disparity at t0       (optional; gt 'disp_occ_0', 'disp_noc_0')
    flow_occ, flow_noc /<id>_10.png              GT optical flow t0 -> t1 (optional)

Encodings (devkit ``io_disp.h`` / ``io_flow.h``, the same in both):
- disparity: 1 x uint16, d = value / 256, 0 = invalid.
- flow: 3 x uint16 (PNG order R, G, B = u, v, valid; OpenCV reads B, G, R):
  u = (R - 2^15) / 64, v = (G - 2^15) / 64, valid = B > 0.

Every array returned here is on the image grid, (H, W[, C]), row-major; flow channels are
(u, v) in pixels, u to the right, v down.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from drisf_ros.core.geometry import StereoCamera
from drisf_ros.core.stereo_set import StereoFrame

# Ground-truth folders the loader looks for, in the devkit's names (also the keys of KittiFrame.gt).
DISP_GT_KEYS = ('disp_occ_0', 'disp_noc_0', 'disp_occ_1', 'disp_noc_1')
FLOW_GT_KEYS = ('flow_occ', 'flow_noc')
GT_KEYS = DISP_GT_KEYS + FLOW_GT_KEYS
OBJ_MAP_KEY = 'obj_map'
# KITTI 2012 ground-truth folder -> the KittiFrame.gt key it fills (its D1 and Fl GT; no D2).
GT_FOLDERS_2012 = {'disp_occ_0': 'disp_occ', 'disp_noc_0': 'disp_noc', 'flow_occ': 'flow_occ', 'flow_noc': 'flow_noc'}

# Fixed-point scales of the devkit encodings.
DISP_SCALE = 256.0
FLOW_SCALE = 64.0
FLOW_OFFSET = 2.0**15
UINT16_MAX = 65535

# KITTI records t0 and t1 at 10 Hz; used for the stamps of StereoFrame pairs.
FRAME_INTERVAL_S = 0.1


class KittiError(Exception):
    """A KITTI file or folder is missing or malformed."""


Valued = tuple[np.ndarray, np.ndarray]  # (values, valid mask)


@dataclass
class KittiFrame:
    """One KITTI Scene Flow 2015 (or Stereo/Flow 2012) frame.

    Images are (H, W, 3) RGB uint8 (2015) or (H, W) grey uint8 (2012). ``gt`` maps each ground-truth folder that exists
    (``disp_occ_0``, ``disp_noc_0``, ``disp_occ_1``, ``disp_noc_1``, ``flow_occ``, ``flow_noc``)
    to ``(values, valid)``: disparity (H, W) float32 px, flow (H, W, 2) float32 px (u, v);
    valid (H, W) bool. ``obj_map`` is (H, W) int32 (0 = background) or None. ``missing`` names
    the optional folders that are absent (obj_map included).
    """

    frame_id: str
    left0: np.ndarray
    right0: np.ndarray
    left1: np.ndarray
    right1: np.ndarray
    camera: StereoCamera
    gt: dict[str, Valued] = field(default_factory=dict)
    obj_map: np.ndarray | None = None
    missing: list[str] = field(default_factory=list)

    def stereo_frames(self) -> tuple[StereoFrame, StereoFrame]:
        """The two stereo sets (t0, t1) as pipeline inputs, stamped 0 and 0.1 s."""
        f0 = StereoFrame(self.left0, self.right0, self.camera, stamp=0.0, frame_id='camera')
        f1 = StereoFrame(self.left1, self.right1, self.camera, stamp=FRAME_INTERVAL_S, frame_id='camera')
        return f0, f1


# ---------------------------------------------------------------- layout


def resolve_root(root: str | Path, split: str = 'training', *, images: str = 'image_2') -> Path:
    """``root/<split>`` when it exists, else ``root`` itself when it holds ``images`` (the left image folder)."""
    root = Path(root)
    if (root / split / images).is_dir():
        return root / split
    if (root / images).is_dir():
        return root
    what = 'KITTI Scene Flow' if images == 'image_2' else 'KITTI Stereo/Flow 2012'
    msg = f'{root} is not a {what} folder: neither {root / split / images} nor {root / images} exists'
    raise KittiError(msg)


def list_frames(root: str | Path, split: str = 'training', *, images: str = 'image_2') -> list[str]:
    """Sorted frame ids (e.g. ``'000002'``) that have ``<images>/<id>_10.png`` (2012: ``images='image_0'``)."""
    base = resolve_root(root, split, images=images)
    return sorted(p.name[: -len('_10.png')] for p in (base / images).glob('*_10.png'))


def list_frames_2012(root: str | Path, split: str = 'training') -> list[str]:
    """Sorted frame ids of a KITTI Stereo/Flow 2012 folder (``image_0/<id>_10.png``)."""
    return list_frames(root, split, images='image_0')


def _read_images(base: Path, frame_id: str, left: str, right: str, grey: bool) -> list[np.ndarray]:
    """[left t0, right t0, left t1, right t1] of one frame, all of one size."""
    read = read_grey_image if grey else read_image
    imgs = [read(base / folder / f'{frame_id}_{t}.png') for t in ('10', '11') for folder in (left, right)]
    h, w = imgs[0].shape[:2]
    for (folder, t), img in zip(((right, 't0'), (left, 't1'), (right, 't1')), imgs[1:], strict=True):
        if img.shape[:2] != (h, w):
            msg = f'frame {frame_id}: {folder} {t} is {img.shape[1]}x{img.shape[0]} but {left} t0 is {w}x{h}'
            raise KittiError(msg)
    return [imgs[0], imgs[1], imgs[2], imgs[3]]


def _read_ground_truth(base: Path, frame_id: str, folders: dict[str, str], shape: tuple[int, int]) -> tuple[dict[str, Valued], list[str]]:
    """{gt key: folder} -> (gt of the folders that exist, the keys whose folder is absent)."""
    gt: dict[str, Valued] = {}
    missing: list[str] = []
    for key, name in folders.items():
        folder = base / name
        if not folder.is_dir():
            missing.append(key)
            continue
        path = folder / f'{frame_id}_10.png'
        gt[key] = read_disparity_png(path) if key in DISP_GT_KEYS else read_flow_png(path)
        if gt[key][1].shape != shape:
            msg = f'{path} is {gt[key][1].shape[1]}x{gt[key][1].shape[0]} but the images are {shape[1]}x{shape[0]}'
            raise KittiError(msg)
    return gt, missing


def load_frame(root: str | Path, frame_id: str, split: str = 'training') -> KittiFrame:
    """Read the four images, the calibration and whatever ground truth exists for one frame."""
    base = resolve_root(root, split)
    left0, right0, left1, right1 = _read_images(base, frame_id, 'image_2', 'image_3', grey=False)
    h, w = left0.shape[:2]
    camera = read_calib(base / 'calib_cam_to_cam' / f'{frame_id}.txt', image_size=(w, h))
    gt, missing = _read_ground_truth(base, frame_id, {k: k for k in GT_KEYS}, (h, w))
    obj_map = None
    if (base / OBJ_MAP_KEY).is_dir():
        obj_map = read_obj_map(base / OBJ_MAP_KEY / f'{frame_id}_10.png')
        if obj_map.shape != (h, w):
            msg = f'obj_map of frame {frame_id} is {obj_map.shape[1]}x{obj_map.shape[0]} but the images are {w}x{h}'
            raise KittiError(msg)
    else:
        missing.append(OBJ_MAP_KEY)
    return KittiFrame(frame_id, left0, right0, left1, right1, camera, gt, obj_map, missing)


def load_frame_2012(root: str | Path, frame_id: str, split: str = 'training') -> KittiFrame:
    """One KITTI Stereo/Flow 2012 frame: grey images, ``calib/<id>.txt`` (P0, P1), the D1 / Fl ground truth.

    ``gt`` uses the 2015 keys (``disp_occ_0``, ``disp_noc_0``, ``flow_occ``, ``flow_noc``);
    ``missing`` lists only those of them whose folder is absent (2012 has no D2 GT or obj_map by design).
    """
    base = resolve_root(root, split, images='image_0')
    left0, right0, left1, right1 = _read_images(base, frame_id, 'image_0', 'image_1', grey=True)
    h, w = left0.shape[:2]
    camera = read_calib_2012(base / 'calib' / f'{frame_id}.txt', image_size=(w, h))
    gt, missing = _read_ground_truth(base, frame_id, GT_FOLDERS_2012, (h, w))
    return KittiFrame(frame_id, left0, right0, left1, right1, camera, gt, None, missing)


# ---------------------------------------------------------------- calibration


def read_key_values(path: Path) -> dict[str, np.ndarray]:
    """``KEY: v v v ...`` lines -> {KEY: float64 array}; lines that are not numeric are skipped."""
    try:
        text = path.read_text()
    except OSError as err:
        msg = f'cannot read calibration file {path}: {err}'
        raise KittiError(msg) from err
    out: dict[str, np.ndarray] = {}
    for line in text.splitlines():
        key, sep, rest = line.partition(':')
        if not sep:
            continue
        try:
            out[key.strip()] = np.array([float(x) for x in rest.split()], dtype=np.float64)
        except ValueError:
            continue  # e.g. calib_time: 09-Jan-2012 13:57:47
    return out


def _projection(values: dict[str, np.ndarray], key: str, path: Path) -> np.ndarray:
    if key not in values:
        msg = f'{path} has no {key} line'
        raise KittiError(msg)
    if values[key].size != 12:
        msg = f'{path}: {key} has {values[key].size} numbers, expected 12 (3x4 row-major)'
        raise KittiError(msg)
    return values[key].reshape(3, 4)


def stereo_camera_from_projections(
    p_left: np.ndarray, p_right: np.ndarray, width: int, height: int, source: str = 'calibration'
) -> StereoCamera:
    """Rectified 3x4 projections of the left and right camera -> StereoCamera.

    Baseline B = (P_left[0,3] - P_right[0,3]) / fx (both Tx may be non-zero, as in KITTI's
    P_rect_02 / P_rect_03); disparity offset doffs = cx_left - cx_right.
    """
    fx, fy, cx, cy = p_left[0, 0], p_left[1, 1], p_left[0, 2], p_left[1, 2]
    if not (fx > 0 and fy > 0):
        msg = f'{source}: left projection has non-positive focal length fx={fx}, fy={fy}'
        raise KittiError(msg)
    if abs(p_right[0, 0] - fx) > 1e-6 * fx:
        msg = f'{source}: left fx={fx} and right fx={p_right[0, 0]} differ: not a rectified pair'
        raise KittiError(msg)
    baseline = (p_left[0, 3] - p_right[0, 3]) / fx
    if not baseline > 0:
        msg = f'{source}: baseline (P_left[0,3] - P_right[0,3]) / fx = {baseline} m is not positive'
        raise KittiError(msg)
    return StereoCamera(
        fx=float(fx), fy=float(fy), cx=float(cx), cy=float(cy), baseline=float(baseline),
        width=int(width), height=int(height), doffs=float(cx - p_right[0, 2]),
    )


def read_calib(path: str | Path, image_size: tuple[int, int] | None = None, *,
               keys: tuple[str, str] = ('P_rect_02', 'P_rect_03')) -> StereoCamera:
    """``calib_cam_to_cam/<id>.txt`` -> StereoCamera of the rectified pair (image_2, image_3).

    ``image_size`` = (width, height) of the images; when None, ``S_rect_02`` gives it. ``keys``:
    the (left, right) projection lines (2012: ``('P0', 'P1')``, see ``read_calib_2012``).
    """
    path = Path(path)
    values = read_key_values(path)
    p_left = _projection(values, keys[0], path)
    p_right = _projection(values, keys[1], path)
    if image_size is None:
        size = values.get('S_rect_02')
        if size is None or size.size != 2:
            msg = f'{path} has no S_rect_02 line and no image size was given'
            raise KittiError(msg)
        image_size = (int(round(size[0])), int(round(size[1])))
    return stereo_camera_from_projections(p_left, p_right, image_size[0], image_size[1], source=str(path))


def read_calib_2012(path: str | Path, image_size: tuple[int, int]) -> StereoCamera:
    """KITTI 2012 ``calib/<id>.txt`` -> StereoCamera of (image_0, image_1): fx = P0[0,0], cx = P0[0,2],
    fy = P0[1,1], cy = P0[1,2], baseline = (P0[0,3] - P1[0,3]) / fx (= -P1[0,3] / P1[0,0], P0[0,3] = 0)."""
    return read_calib(path, image_size, keys=('P0', 'P1'))


# ---------------------------------------------------------------- images and PNG codecs


def _imread(path: Path, flags: int) -> np.ndarray:
    if not path.is_file():
        msg = f'{path} does not exist'
        raise KittiError(msg)
    img = cv2.imread(str(path), flags)
    if img is None:
        msg = f'{path} could not be decoded as an image'
        raise KittiError(msg)
    return img


def read_image(path: str | Path) -> np.ndarray:
    """A KITTI colour image -> (H, W, 3) RGB uint8."""
    bgr = _imread(Path(path), cv2.IMREAD_COLOR)
    return np.ascontiguousarray(bgr[..., ::-1])


def read_grey_image(path: str | Path) -> np.ndarray:
    """A KITTI grey image (2012 ``image_0`` / ``image_1``) -> (H, W) uint8 (colour files are converted)."""
    return _imread(Path(path), cv2.IMREAD_GRAYSCALE)


def encode_disparity(disp: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(H, W) disparity px -> uint16 devkit code (rounded; valid pixels kept >= 1 so they stay valid)."""
    disp = np.asarray(disp, dtype=np.float64)
    valid = np.isfinite(disp) if valid is None else (np.asarray(valid, dtype=bool) & np.isfinite(disp))
    code = np.clip(np.round(np.where(valid, disp, 0.0) * DISP_SCALE), 1, UINT16_MAX)
    return np.where(valid, code, 0).astype(np.uint16)


def decode_disparity(code: np.ndarray) -> Valued:
    """uint16 devkit code -> (disparity (H, W) float32 px, 0 where invalid; valid (H, W) bool)."""
    valid = code > 0
    return (code.astype(np.float32) / np.float32(DISP_SCALE)), valid


def encode_flow(flow: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 2) flow (u, v) px -> (H, W, 3) uint16 in OpenCV order (B, G, R) = (valid, v, u)."""
    flow = np.asarray(flow, dtype=np.float64)
    finite = np.isfinite(flow).all(axis=-1)
    valid = finite if valid is None else (np.asarray(valid, dtype=bool) & finite)
    code = np.clip(np.round(np.where(valid[..., None], flow, 0.0) * FLOW_SCALE + FLOW_OFFSET), 0, UINT16_MAX)
    out = np.zeros((*flow.shape[:2], 3), dtype=np.uint16)
    out[..., 0] = valid
    out[..., 1] = np.where(valid, code[..., 1], 0)
    out[..., 2] = np.where(valid, code[..., 0], 0)
    return out


def decode_flow(code: np.ndarray) -> Valued:
    """(H, W, 3) uint16 (B, G, R) -> (flow (H, W, 2) float32 (u, v), 0 where invalid; valid bool)."""
    valid = code[..., 0] > 0
    u = (code[..., 2].astype(np.float32) - np.float32(FLOW_OFFSET)) / np.float32(FLOW_SCALE)
    v = (code[..., 1].astype(np.float32) - np.float32(FLOW_OFFSET)) / np.float32(FLOW_SCALE)
    flow = np.stack([u, v], axis=-1)
    flow[~valid] = 0.0
    return flow, valid


def read_disparity_png(path: str | Path) -> Valued:
    """Devkit disparity PNG -> (disparity (H, W) float32 px, valid (H, W) bool)."""
    path = Path(path)
    code = _imread(path, cv2.IMREAD_UNCHANGED)
    if code.dtype != np.uint16 or code.ndim != 2:
        msg = f'{path} is {code.dtype} with shape {code.shape}; a KITTI disparity PNG is 1-channel uint16'
        raise KittiError(msg)
    return decode_disparity(code)


def read_flow_png(path: str | Path) -> Valued:
    """Devkit flow PNG -> (flow (H, W, 2) float32 (u, v) px, valid (H, W) bool)."""
    path = Path(path)
    code = _imread(path, cv2.IMREAD_UNCHANGED)
    if code.dtype != np.uint16 or code.ndim != 3 or code.shape[2] != 3:
        msg = f'{path} is {code.dtype} with shape {code.shape}; a KITTI flow PNG is 3-channel uint16'
        raise KittiError(msg)
    return decode_flow(code)


def read_obj_map(path: str | Path) -> np.ndarray:
    """``obj_map`` PNG -> (H, W) int32 (0 = background, > 0 = object index)."""
    path = Path(path)
    img = _imread(path, cv2.IMREAD_UNCHANGED)
    if img.ndim != 2:
        msg = f'{path} has shape {img.shape}; an obj_map PNG is 1-channel'
        raise KittiError(msg)
    return img.astype(np.int32)


def _imwrite(path: Path, img: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        msg = f'could not write {path}'
        raise KittiError(msg)
    return path


def write_disparity_png(path: str | Path, disp: np.ndarray, valid: np.ndarray | None = None) -> Path:
    """(H, W) disparity px (+ valid mask; default: finite) -> devkit PNG; parent folders are created."""
    disp = np.asarray(disp)
    if disp.ndim != 2:
        msg = f'disparity must be (H, W), got shape {disp.shape} for {path}'
        raise KittiError(msg)
    return _imwrite(Path(path), encode_disparity(disp, valid))


def write_flow_png(path: str | Path, flow: np.ndarray, valid: np.ndarray | None = None) -> Path:
    """(H, W, 2) flow (u, v) px (+ valid mask; default: finite) -> devkit PNG."""
    flow = np.asarray(flow)
    if flow.ndim != 3 or flow.shape[2] != 2:
        msg = f'flow must be (H, W, 2), got shape {flow.shape} for {path}'
        raise KittiError(msg)
    return _imwrite(Path(path), encode_flow(flow, valid))


def write_submission(
    out_dir: str | Path,
    frame_id: str,
    disp0: np.ndarray | None,
    disp1: np.ndarray | None,
    flow: np.ndarray | None,
    *,
    disp0_valid: np.ndarray | None = None,
    disp1_valid: np.ndarray | None = None,
    flow_valid: np.ndarray | None = None,
) -> dict[str, Path]:
    """Write ``disp_0/<id>_10.png``, ``disp_1/<id>_10.png``, ``flow/<id>_10.png`` (those not None).

    disp0: D0, (H, W) px on the t0 left grid; disp1: disparity at t1 of each t0 pixel (D_warp);
    flow: (H, W, 2) px. Returns {'disp_0' | 'disp_1' | 'flow': path written}.
    """
    out = Path(out_dir)
    written: dict[str, Path] = {}
    name = f'{frame_id}_10.png'
    if disp0 is not None:
        written['disp_0'] = write_disparity_png(out / 'disp_0' / name, disp0, disp0_valid)
    if disp1 is not None:
        written['disp_1'] = write_disparity_png(out / 'disp_1' / name, disp1, disp1_valid)
    if flow is not None:
        written['flow'] = write_flow_png(out / 'flow' / name, flow, flow_valid)
    return written

