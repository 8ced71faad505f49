"""stereo_msgs/DisparityImage for D0, with rclpy and rosbags message classes."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from msg_adapters.camera_info import StereoIntrinsics
from msg_adapters.disparity import INVALID_BELOW, disparity_from_msg, disparity_to_msg
from msg_adapters.errors import DisparityImageError
from msg_adapters.factory import RCLPY_TYPES
from msg_adapters.image import array_to_image
from msg_adapters.stamps import header_stamp_ns, make_header

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
BACKENDS = {'rclpy': RCLPY_TYPES, 'rosbags': TYPESTORE.types}
CAMERA = StereoIntrinsics(fx=700.0, fy=700.0, cx=3.0, cy=2.0, baseline=0.5, width=6, height=4)


def sample_disparity() -> np.ndarray:
    d = np.linspace(1.0, 60.0, 24, dtype=np.float64).reshape(4, 6)
    d[0, 0] = np.nan
    d[1, 2] = np.inf
    d[3, 5] = -2.0  # below min_disparity
    return d


@pytest.mark.parametrize('backend', BACKENDS)
def test_disparity_round_trip(backend: str) -> None:
    types = BACKENDS[backend]
    header = make_header(1_234_567_890_123, 'cam0', types=types)
    d = sample_disparity()
    mask = np.ones_like(d, bool)
    mask[2, 3] = False
    msg = disparity_to_msg(
        d, header, CAMERA, min_disparity=0.0, max_disparity=192.0, delta_d=1 / 16, valid=mask, valid_window=(1, 0, 5, 4), types=types
    )
    assert (msg.f, msg.t) == (700.0, 0.5)
    assert (msg.min_disparity, msg.max_disparity, msg.delta_d) == (0.0, 192.0, 0.0625)
    assert msg.image.encoding == '32FC1'
    assert header_stamp_ns(msg.image) == 1_234_567_890_123 and msg.image.header.frame_id == 'cam0'
    back = disparity_from_msg(msg)
    invalid = np.zeros((4, 6), bool)
    invalid[0, 0] = invalid[1, 2] = invalid[3, 5] = invalid[2, 3] = True
    np.testing.assert_array_equal(back.valid, ~invalid)
    np.testing.assert_array_equal(back.image[invalid], np.full(4, -INVALID_BELOW, np.float32))
    np.testing.assert_array_equal(back.image[~invalid], d[~invalid].astype(np.float32))
    assert back.valid_window == (1, 0, 5, 4)
    assert (back.f, back.t, back.min_disparity, back.delta_d) == (700.0, 0.5, 0.0, 0.0625)
    # Depth from the published fields: Z = f * T / d.
    assert back.f * back.t / back.image[3, 0] == pytest.approx(CAMERA.fx * CAMERA.baseline / d[3, 0], rel=1e-6)
    if backend == 'rosbags':
        raw = TYPESTORE.serialize_cdr(msg, msg.__msgtype__)
        again = disparity_from_msg(TYPESTORE.deserialize_cdr(raw, msg.__msgtype__))
        np.testing.assert_array_equal(again.image, back.image)


def test_invalid_value_is_below_a_nonzero_min() -> None:
    msg = disparity_to_msg(sample_disparity(), make_header(0, 'c'), CAMERA, min_disparity=4.0, max_disparity=64.0, delta_d=0.25)
    back = disparity_from_msg(msg)
    assert back.image[0, 0] == 3.0
    assert back.valid_window == (0, 0, 6, 4)
    assert not back.valid[0, 0] and back.valid[3, 4]


def test_disparity_errors() -> None:
    header = make_header(0, 'c')
    good = dict(min_disparity=0.0, max_disparity=10.0, delta_d=1.0)
    with pytest.raises(DisparityImageError, match=r'disparity is 5x4 but the camera model is 6x4'):
        disparity_to_msg(np.zeros((4, 5)), header, CAMERA, **good)
    with pytest.raises(DisparityImageError, match=r'must be an \(H, W\) array; got shape \(4, 6, 1\)'):
        disparity_to_msg(np.zeros((4, 6, 1)), header, CAMERA, **good)
    with pytest.raises(DisparityImageError, match=r'min < max \(finite\); got min=5.0, max=5.0'):
        disparity_to_msg(np.zeros((4, 6)), header, CAMERA, min_disparity=5.0, max_disparity=5.0, delta_d=1.0)
    with pytest.raises(DisparityImageError, match=r'delta_d .* must be positive; got 0.0'):
        disparity_to_msg(np.zeros((4, 6)), header, CAMERA, min_disparity=0.0, max_disparity=5.0, delta_d=0.0)
    with pytest.raises(DisparityImageError, match=r'valid_window \(x=2, y=0, w=5, h=4\) does not fit in the 6x4 image'):
        disparity_to_msg(np.zeros((4, 6)), header, CAMERA, valid_window=(2, 0, 5, 4), **good)
    with pytest.raises(DisparityImageError, match=r'valid mask has shape \(4, 5\); expected \(4, 6\)'):
        disparity_to_msg(np.zeros((4, 6)), header, CAMERA, valid=np.ones((4, 5), bool), **good)
    not_float = SimpleNamespace(image=array_to_image(np.zeros((2, 2), np.uint16), '16UC1', header), min_disparity=0.0)
    with pytest.raises(DisparityImageError, match=r"image encoding is '16UC1'; expected 32FC1"):
        disparity_from_msg(not_float)
    broken = SimpleNamespace(image=SimpleNamespace(encoding='32FC1', height=2, width=2, step=8, is_bigendian=0, data=bytes(4)))
    with pytest.raises(DisparityImageError, match=r'image is malformed: .*data has 4 bytes'):
        disparity_from_msg(broken)
