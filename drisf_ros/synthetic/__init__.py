"""Synthetic stereo sequences with exact ground truth (ray-cast road scenes with moving cars).

``make_sequence`` / ``make_pair`` (``sequence``) are the entry points; ``scene`` holds the cars,
textures and surfaces, ``traffic`` the ego path and where the cars go, ``render`` the ray caster.
"""

from drisf_ros.synthetic.scene import CarSpec
from drisf_ros.synthetic.sequence import (
    CAMERA_HEIGHT,
    CAR_SIZE,
    DT,
    KITTI_CAMERA,
    SyntheticError,
    SyntheticPair,
    SyntheticSequence,
    kitti_camera,
    make_pair,
    make_sequence,
)

__all__ = [
    'CAMERA_HEIGHT',
    'CAR_SIZE',
    'DT',
    'KITTI_CAMERA',
    'CarSpec',
    'SyntheticError',
    'SyntheticPair',
    'SyntheticSequence',
    'kitti_camera',
    'make_pair',
    'make_sequence',
]
