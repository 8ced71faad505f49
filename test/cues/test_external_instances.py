"""ExternalInstances validation and NoInstances."""

from __future__ import annotations

import numpy as np
import pytest

from drisf_ros.core.geometry import StereoCamera
from drisf_ros.cues.base import CueError, InstanceContext
from drisf_ros.cues.instances import ExternalInstances, NoInstances

H, W = 6, 8


def context(external: np.ndarray | None) -> InstanceContext:
    image = np.zeros((H, W, 3), dtype=np.uint8)
    disp = np.zeros((H, W), dtype=np.float32)
    mask = np.zeros((H, W), dtype=bool)
    cam = StereoCamera(fx=10.0, fy=10.0, cx=4.0, cy=3.0, baseline=0.5, width=W, height=H)
    return InstanceContext(
        left0=image, left1=image, camera=cam, disparity0=disp, valid0=mask, disparity1=disp, valid1=mask,
        flow=np.zeros((H, W, 2), dtype=np.float32), flow_valid=mask, external=external,
    )


@pytest.mark.parametrize('dtype', [np.uint8, np.uint16, np.int32, np.int64, np.uint32])
def test_external_ids_passed_through_as_int32(dtype: type) -> None:
    ids = np.zeros((H, W), dtype=dtype)
    ids[1:3, 2:5] = 7
    ids[4:, :2] = 2
    result = ExternalInstances().instances(context(ids))
    assert result.ids.dtype == np.int32
    np.testing.assert_array_equal(result.ids, ids.astype(np.int64))
    assert result.classes == {} and result.scores == {}


def test_absent_external_map_is_a_clear_error() -> None:
    with pytest.raises(CueError, match="'external' needs an instance map"):
        ExternalInstances().instances(context(None))


@pytest.mark.parametrize(
    ('ids', 'message'),
    [
        (np.zeros((H, W), dtype=np.float32), 'integer dtype'),
        (np.zeros((H, W), dtype=bool), 'integer dtype'),
        (np.zeros((H, W + 1), dtype=np.uint16), r'is \(6, 9\) but the left image is \(6, 8\)'),
        (np.zeros((H, W, 1), dtype=np.uint16), 'but the left image is'),
        (np.full((H, W), -1, dtype=np.int32), 'must be >= 0'),
        (np.full((H, W), 2**31, dtype=np.uint32), 'fit in int32'),
        ([[0] * W] * H, 'numpy array'),
    ],
)
def test_invalid_external_maps_raise(ids: object, message: str) -> None:
    with pytest.raises(CueError, match=message):
        ExternalInstances().instances(context(ids))  # type: ignore[arg-type]


def test_no_instances_is_all_background() -> None:
    ids = np.full((H, W), 3, dtype=np.int32)
    result = NoInstances().instances(context(ids))
    assert result.ids.dtype == np.int32 and result.ids.shape == (H, W)
    assert not result.ids.any()


def test_provider_names() -> None:
    assert ExternalInstances.name == 'external'
    assert NoInstances.name == 'none'
