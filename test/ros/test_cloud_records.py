"""The scene-flow cloud's records (ros/outputs.py _points): the compiled kernel gives numpy's records."""

from types import SimpleNamespace

import numpy as np
import pytest

from drisf_ros.core.geometry import MAX_DEPTH, StereoCamera
from drisf_ros.ros.outputs import _points
from msg_adapters.pointcloud2 import SCENE_FLOW_DTYPE

CAM = StereoCamera(fx=721.5, fy=721.5, cx=609.6, cy=172.9, baseline=0.54, width=123, height=37)


def _result(seed: int) -> SimpleNamespace:
    rng = np.random.default_rng(seed)
    h, w = CAM.height, CAM.width
    d = (rng.random((h, w)) * 90).astype(np.float32)
    sf = rng.normal(0, 0.5, (h, w, 3)).astype(np.float32)
    d.flat[rng.choice(d.size, 200, replace=False)] = np.nan
    d.flat[:6] = [0.0, -3.0, np.inf, np.float32(CAM.fxb / MAX_DEPTH), np.nextafter(np.float32(CAM.fxb / MAX_DEPTH), 1), 1e-30]
    for k in range(3):
        sf[..., k].flat[rng.choice(d.size, 100, replace=False)] = [np.nan, np.inf, -np.inf, 1.0][k]
    ids = rng.integers(-1, 6, (h, w)).astype(np.int32)
    return SimpleNamespace(camera=CAM, disparity0=d, scene_flow=sf, instances=ids)


@pytest.mark.parametrize('stride', [1, 2, 5])
def test_compiled_records_are_numpy_s(monkeypatch, stride):
    result = _result(stride)
    got = _points(result, stride)
    monkeypatch.setenv('DRISF_KERNEL', 'eager')
    want = _points(result, stride)
    assert got.dtype == want.dtype == SCENE_FLOW_DTYPE
    assert 0 < len(want) < result.disparity0[::stride, ::stride].size
    assert got.tobytes() == want.tobytes()
    assert want['instance'].min() == 0  # the -1 ids (no instance) clipped
