"""CameraInfo pair <-> StereoIntrinsics (and the core's StereoCamera, which has the same fields), with rclpy and rosbags message classes."""

from __future__ import annotations

from dataclasses import asdict
from types import SimpleNamespace

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from drisf_ros.core.geometry import StereoCamera
from msg_adapters.camera_info import (
    camera_info_msgs_from_stereo,
    camera_infos_from_stereo,
    intrinsics_from_info,
    stereo_intrinsics_from_infos,
)
from msg_adapters.errors import CameraInfoError
from msg_adapters.factory import RCLPY_TYPES
from msg_adapters.stamps import make_header

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
BACKENDS = {'rclpy': RCLPY_TYPES, 'rosbags': TYPESTORE.types}

# KITTI 2015 rectified intrinsics (P_rect_02).
FX, CX, CY = 721.5377, 609.5593, 172.854
W, H = 1242, 375


def projection(fx: float = FX, cx: float = CX, cy: float = CY, tx: float = 0.0, fy: float | None = None) -> list[float]:
    fy = fx if fy is None else fy
    return [fx, 0.0, cx, tx, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]


def info(backend: str, p: list[float], *, width: int = W, height: int = H, binning=(0, 0), roi=(0, 0, 0, 0)):
    types = BACKENDS[backend]
    cls = types['sensor_msgs/msg/CameraInfo']
    roi_msg = types['sensor_msgs/msg/RegionOfInterest'](x_offset=roi[0], y_offset=roi[1], width=roi[2], height=roi[3], do_rectify=False)
    return cls(
        header=make_header(0, 'cam', types=types),
        height=height,
        width=width,
        distortion_model='plumb_bob',
        d=np.zeros(5),
        k=np.array([p[0], 0, p[2], 0, p[5], p[6], 0, 0, 1], float),
        r=np.eye(3).reshape(-1),
        p=np.array(p, float),
        binning_x=binning[0],
        binning_y=binning[1],
        roi=roi_msg,
    )


@pytest.mark.parametrize('backend', BACKENDS)
def test_kitti_like_ros_infos_give_the_baseline(backend: str) -> None:
    cam = stereo_intrinsics_from_infos(info(backend, projection()), info(backend, projection(tx=-FX * 0.54)))
    assert cam.baseline == pytest.approx(0.54, abs=1e-12)
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height, cam.doffs) == (FX, FX, CX, CY, W, H, 0.0)


@pytest.mark.parametrize('backend', BACKENDS)
def test_kitti_raw_projections_with_both_tx_nonzero(backend: str) -> None:
    # P_rect_02 and P_rect_03 of KITTI: both Tx are non-zero; B uses their difference.
    left = info(backend, projection(tx=44.85728))
    right = info(backend, projection(tx=-339.5242))
    cam = stereo_intrinsics_from_infos(left, right)
    assert cam.baseline == pytest.approx((44.85728 + 339.5242) / FX, rel=1e-12)
    assert cam.baseline == pytest.approx(0.53272, abs=1e-5)  # not 0.471 (left Tx forgotten)


@pytest.mark.parametrize('backend', BACKENDS)
def test_binning_two_halves_focal_length_and_size(backend: str) -> None:
    plain = stereo_intrinsics_from_infos(info(backend, projection()), info(backend, projection(tx=-FX * 0.54)))
    binned = stereo_intrinsics_from_infos(
        info(backend, projection(), binning=(2, 2)), info(backend, projection(tx=-FX * 0.54), binning=(2, 2))
    )
    assert binned.fx == pytest.approx(FX / 2) and binned.fy == pytest.approx(FX / 2)
    assert (binned.cx, binned.cy) == pytest.approx((CX / 2, CY / 2))
    assert (binned.width, binned.height) == (W // 2, H // 2)
    assert binned.baseline == pytest.approx(plain.baseline)
    only_x = intrinsics_from_info(info(backend, projection(), binning=(2, 1)))
    assert (only_x.fx, only_x.fy, only_x.width, only_x.height) == pytest.approx((FX / 2, FX, W // 2, H))
    # Binning 0 and 1 both mean none.
    assert intrinsics_from_info(info(backend, projection(), binning=(1, 1))) == intrinsics_from_info(info(backend, projection()))


@pytest.mark.parametrize('backend', BACKENDS)
def test_roi_offset_shifts_principal_point_and_sets_size(backend: str) -> None:
    roi = (100, 40, 800, 300)
    cam = stereo_intrinsics_from_infos(
        info(backend, projection(), roi=roi), info(backend, projection(tx=-FX * 0.54), roi=roi)
    )
    assert (cam.cx, cam.cy) == pytest.approx((CX - 100, CY - 40))
    assert (cam.width, cam.height) == (800, 300)
    assert cam.fx == FX
    # roi then binning, as image_geometry: offsets are in full-resolution pixels.
    both = intrinsics_from_info(info(backend, projection(), roi=roi, binning=(2, 2)))
    assert (both.cx, both.cy, both.width, both.height) == pytest.approx(((CX - 100) / 2, (CY - 40) / 2, 400, 150))


def test_principal_point_offset_gives_doffs() -> None:
    cam = stereo_intrinsics_from_infos(info('rclpy', projection(cx=610.0)), info('rclpy', projection(cx=600.0, tx=-FX * 0.5)))
    assert cam.doffs == pytest.approx(10.0)


@pytest.mark.parametrize('backend', BACKENDS)
@pytest.mark.parametrize('right_tx', [386.0, 0.0])
def test_non_negative_right_tx_raises(backend: str, right_tx: float) -> None:
    with pytest.raises(CameraInfoError, match=rf'right camera_info P\[0,3\] must be negative \(-fx\*baseline\); got {right_tx}'):
        stereo_intrinsics_from_infos(info(backend, projection()), info(backend, projection(tx=right_tx)))


def test_swapped_kitti_infos_raise() -> None:
    with pytest.raises(CameraInfoError, match=r'baseline .* m; expected a positive value .*swapped'):
        stereo_intrinsics_from_infos(info('rclpy', projection(tx=-339.5242)), info('rclpy', projection(tx=44.85728)))


@pytest.mark.parametrize('backend', BACKENDS)
def test_uncalibrated_zero_projection_raises(backend: str) -> None:
    with pytest.raises(CameraInfoError, match=r'left camera_info P has focal lengths P\[0,0\]=0.0, P\[1,1\]=0.0; expected both positive'):
        stereo_intrinsics_from_infos(info(backend, [0.0] * 12), info(backend, projection(tx=-FX * 0.54)))
    with pytest.raises(CameraInfoError, match=r'right camera_info P has focal lengths'):
        stereo_intrinsics_from_infos(info(backend, projection()), info(backend, [0.0] * 12))


def test_size_and_rectification_mismatches_raise() -> None:
    right = projection(tx=-FX * 0.54)
    with pytest.raises(CameraInfoError, match=r'left camera_info describes a 1242x375 image but right 1240x375'):
        stereo_intrinsics_from_infos(info('rclpy', projection()), info('rclpy', right, width=1240))
    with pytest.raises(CameraInfoError, match=r'focal lengths differ \(fx 721.5377 vs 700.0'):
        stereo_intrinsics_from_infos(info('rclpy', projection()), info('rclpy', projection(fx=700.0, tx=-378.0)))
    with pytest.raises(CameraInfoError, match=r'left and right cy differ \(172.854 vs 180.0 px\)'):
        stereo_intrinsics_from_infos(info('rclpy', projection()), info('rclpy', projection(cy=180.0, tx=-378.0)))
    with pytest.raises(CameraInfoError, match=r'left camera_info image size is 0x0'):
        stereo_intrinsics_from_infos(info('rclpy', projection(), width=0, height=0), info('rclpy', right))
    with pytest.raises(CameraInfoError, match=r'roi \(x_offset=1200, y_offset=0, width=100, height=375\) does not fit'):
        intrinsics_from_info(info('rclpy', projection(), roi=(1200, 0, 100, 375)), name='left camera_info')


def test_bad_p_fields_raise() -> None:
    short = SimpleNamespace(p=[1.0] * 9, width=10, height=10)
    with pytest.raises(CameraInfoError, match=r'camera_info P has 9 values; expected 12'):
        intrinsics_from_info(short)
    with pytest.raises(CameraInfoError, match=r'P holds NaN or inf'):
        intrinsics_from_info(SimpleNamespace(p=projection(tx=float('nan')), width=10, height=10))
    with pytest.raises(CameraInfoError, match=r"none of the fields \('p', 'P'\)"):
        intrinsics_from_info(SimpleNamespace(width=10, height=10))


def test_ros1_style_upper_case_fields_are_read() -> None:
    left = SimpleNamespace(P=projection(), width=W, height=H, binning_x=0, binning_y=0)
    right = SimpleNamespace(P=projection(tx=-FX * 0.54), width=W, height=H)
    assert stereo_intrinsics_from_infos(left, right).baseline == pytest.approx(0.54)


@pytest.mark.parametrize('backend', BACKENDS)
def test_stereo_to_infos_and_back(backend: str) -> None:
    camera = StereoCamera(fx=FX, fy=FX * 1.001, cx=CX, cy=CY, baseline=0.54, width=W, height=H, doffs=3.5)
    left_fields, right_fields = camera_infos_from_stereo(camera)
    assert left_fields['p'][3] == 0.0
    assert right_fields['p'][3] == pytest.approx(-FX * 0.54)
    assert right_fields['p'][2] == pytest.approx(CX - 3.5)
    np.testing.assert_array_equal(left_fields['r'], np.eye(3).reshape(-1))
    np.testing.assert_array_equal(right_fields['d'], np.zeros(5))
    assert left_fields['distortion_model'] == 'plumb_bob'
    assert (left_fields['width'], left_fields['height']) == (W, H)
    types = BACKENDS[backend]
    left, right = camera_info_msgs_from_stereo(camera, make_header(10, 'left', types=types), make_header(10, 'right', types=types), types=types)
    assert (left.header.frame_id, right.header.frame_id) == ('left', 'right')
    back = stereo_intrinsics_from_infos(left, right)
    for name in ('fx', 'fy', 'cx', 'cy', 'baseline', 'doffs'):
        assert getattr(back, name) == pytest.approx(getattr(camera, name), rel=1e-12), name
    assert (back.width, back.height) == (W, H)
    # The fields are the core camera's: a caller builds its model from them as they are.
    assert StereoCamera(**asdict(back)).fxb == pytest.approx(camera.fxb, rel=1e-12)
    if backend == 'rosbags':
        raw = TYPESTORE.serialize_cdr(right, right.__msgtype__)
        again = TYPESTORE.deserialize_cdr(raw, right.__msgtype__)
        assert stereo_intrinsics_from_infos(left, again).baseline == pytest.approx(0.54)
