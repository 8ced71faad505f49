"""Plain data the pipeline passes between layers (numpy arrays, no ROS types).

Images are numpy arrays in row-major (H, W[, C]) layout. Colour images are RGB.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drisf_ros.core.geometry import StereoCamera
from drisf_ros.core.sparse_ego import SparseEgo


@dataclass
class StereoFrame:
    """One rectified stereo set at one time.

    ``left``/``right``: (H, W) grey or (H, W, 3) RGB, uint8, uint16 or float (float in [0, 1]).
    ``stamp``: seconds (float), from the left image header.
    ``instances``: optional (H, W) integer ids on the left image (0 = background) from an
    external detector.
    ``sequence``: the set's number in its input stream, every received set counted (the node's
    and the replay's input assembler number them); a pair whose two numbers are more than one
    apart skipped sets (None: not known).
    """

    left: np.ndarray
    right: np.ndarray
    camera: StereoCamera
    stamp: float = 0.0
    instances: np.ndarray | None = None
    frame_id: str = 'camera'
    sequence: int | None = None

    def __post_init__(self) -> None:
        if self.left.shape[:2] != self.right.shape[:2]:
            msg = f'left image is {self.left.shape[1]}x{self.left.shape[0]} but right is {self.right.shape[1]}x{self.right.shape[0]}'
            raise ValueError(msg)
        h, w = self.left.shape[:2]
        if (w, h) != (self.camera.width, self.camera.height):
            msg = f'images are {w}x{h} but the camera model is {self.camera.width}x{self.camera.height}'
            raise ValueError(msg)
        if self.instances is not None and self.instances.shape != (h, w):
            msg = f'instance map is {self.instances.shape[::-1]} but the images are {w}x{h}'
            raise ValueError(msg)


def to_grey(image: np.ndarray) -> np.ndarray:
    """(H, W) or (H, W, 3) image of any supported dtype -> float32 grey in [0, 1]."""
    img = image.astype(np.float32)
    if image.dtype == np.uint8:
        img /= 255.0
    elif image.dtype == np.uint16:
        img /= 65535.0
    if img.ndim == 3:
        # ITU-R BT.601 luma, the weights OpenCV uses for RGB -> grey.
        img = img[..., 0] * 0.299 + img[..., 1] * 0.587 + img[..., 2] * 0.114
    return np.ascontiguousarray(img)


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Any supported image -> uint8 with the same channels (for OpenCV matchers)."""
    if image.dtype == np.uint8:
        return image
    if image.dtype == np.uint16:
        return (image >> 8).astype(np.uint8)
    return np.clip(np.rint(image * 255.0), 0, 255).astype(np.uint8)


@dataclass
class Cues:
    """The visual cues for one pair of stereo sets (paper §3.1), all on the t0 left grid except D1.

    ``disparity0``: D0, (H, W) float32 px, on the t0 left grid.
    ``disparity1``: D1, (H, W) float32 px, on the **t1** left grid (sampled at p + F_L(p) by the solver).
    ``flow``: F_L, (H, W, 2) float32 (du, dv) px, left t0 -> left t1.
    ``instances``: (H, W) int64, 0 = background, object ids > 0.
    ``grey0``/``grey1``: left images as float32 grey in [0, 1] for the photometric term.
    ``matches``: optional sparse correspondences (N, 4) float32 [u0, v0, u1, v1] (left t0 -> left t1).
    """

    disparity0: np.ndarray
    valid0: np.ndarray
    disparity1: np.ndarray
    valid1: np.ndarray
    flow: np.ndarray
    flow_valid: np.ndarray
    instances: np.ndarray
    grey0: np.ndarray
    grey1: np.ndarray
    matches: np.ndarray | None = None
    instance_classes: dict[int, str] = field(default_factory=dict)
    instance_scores: dict[int, float] = field(default_factory=dict)
    providers: dict[str, str] = field(default_factory=dict)
    timings_ms: dict[str, float] = field(default_factory=dict)
    # The flow search started from a predicted ego motion's flow (core.motion_prior).
    flow_seeded: bool = False
    # A pair that skipped sets: its ego motion from sparse matches (core.sparse_ego), or None.
    sparse_ego: SparseEgo | None = None
    # What the solve takes from the pair alone (core.solver.pair_masks: the occlusion mask and the
    # smoothed D1), computed with the cues so that it runs beside the previous pair's solve; None:
    # the solve computes them.
    occluded: np.ndarray | None = None
    smoothed_disparity1: np.ndarray | None = None
    # D0 smoothed within each instance of ``instances`` (core.solver.smoothed_disparity0: the first
    # solve's), likewise.
    smoothed_disparity0: np.ndarray | None = None
    # core.assign.road_pixels of D0 on the camera of the t0 set the cues came from, likewise.
    road: np.ndarray | None = None

    @property
    def measured_ego(self) -> SparseEgo | None:
        """The sparse ego motion where it was measured and succeeded, else None."""
        return self.sparse_ego if self.sparse_ego is not None and self.sparse_ego.ok else None
