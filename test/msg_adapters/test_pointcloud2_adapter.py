"""PointCloud2 packing and reading, with rclpy and rosbags message classes."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from msg_adapters.errors import PointCloudError
from msg_adapters.factory import RCLPY_TYPES
from msg_adapters.pointcloud2 import (
    FLOAT32,
    FLOAT64,
    INT32,
    UINT8,
    UINT32,
    CloudField,
    create_cloud,
    create_cloud_fields,
    read_points,
    read_points_numpy,
    scene_flow_points,
)
from msg_adapters.stamps import make_header

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
BACKENDS = {'rclpy': RCLPY_TYPES, 'rosbags': TYPESTORE.types}


def scene_points(n: int = 5) -> np.ndarray:
    rng = np.random.default_rng(3)
    xyz = rng.normal(size=(n, 3)) + [0, 0, 10]
    flow = rng.normal(scale=0.1, size=(n, 3))
    return scene_flow_points(xyz, flow, np.arange(n) % 3)


# rclpy.serialization imports lark, which imports the deprecated sre_parse.
@pytest.mark.filterwarnings('ignore::DeprecationWarning')
@pytest.mark.parametrize('backend', BACKENDS)
def test_scene_flow_cloud_round_trip(backend: str) -> None:
    types = BACKENDS[backend]
    pts = scene_points()
    msg = create_cloud(make_header(7, 'cam0', types=types), pts, types=types)
    layout = [(f.name, f.offset, f.datatype, f.count) for f in msg.fields]
    assert layout == [('x', 0, FLOAT32, 1), ('y', 4, FLOAT32, 1), ('z', 8, FLOAT32, 1), ('dx', 12, FLOAT32, 1),
                      ('dy', 16, FLOAT32, 1), ('dz', 20, FLOAT32, 1), ('instance', 24, UINT32, 1)]
    assert (msg.height, msg.width, msg.point_step, msg.row_step, bool(msg.is_bigendian), bool(msg.is_dense)) == (1, 5, 28, 140, False, True)
    back = read_points(msg)
    assert back.dtype.names == pts.dtype.names
    for name in pts.dtype.names:
        np.testing.assert_array_equal(back[name], pts[name])
    xyz = read_points_numpy(msg, ['x', 'y', 'z'])
    assert xyz.shape == (5, 3) and xyz.dtype == np.float32
    np.testing.assert_array_equal(xyz[:, 2], pts['z'])
    if backend == 'rosbags':
        raw = TYPESTORE.serialize_cdr(msg, msg.__msgtype__)
        again = read_points(TYPESTORE.deserialize_cdr(raw, msg.__msgtype__))
        np.testing.assert_array_equal(again, back)
    else:
        from rclpy.serialization import deserialize_message, serialize_message
        from sensor_msgs.msg import PointCloud2

        again = read_points(deserialize_message(serialize_message(msg), PointCloud2))
        np.testing.assert_array_equal(again, back)


def big_endian_cloud(backend: str):
    """2x2 cloud, big-endian, point_step 16 (4 bytes padding), row_step 40 (8 bytes padding)."""
    types = BACKENDS[backend]
    dtype = np.dtype({'names': ['x', 'y', 'instance'], 'formats': ['>f4', '>f4', '>i4'], 'offsets': [0, 4, 8], 'itemsize': 16})
    rows = []
    values = [[(1.5, -2.0, 7), (3.25, 4.0, -1)], [(5.0, 6.5, 2), (-7.75, 8.0, 1 << 20)]]
    for row in values:
        rows.append(np.array(row, dtype=dtype).tobytes() + b'\xab' * 8)
    fields = [
        types['sensor_msgs/msg/PointField'](name='x', offset=0, datatype=FLOAT32, count=1),
        types['sensor_msgs/msg/PointField'](name='y', offset=4, datatype=FLOAT32, count=1),
        types['sensor_msgs/msg/PointField'](name='instance', offset=8, datatype=INT32, count=1),
    ]
    data = b''.join(rows)
    payload = np.frombuffer(data, np.uint8).copy() if backend == 'rosbags' else data
    msg = types['sensor_msgs/msg/PointCloud2'](
        header=make_header(0, 'cam0', types=types), height=2, width=2, fields=fields, is_bigendian=True,
        point_step=16, row_step=40, data=payload, is_dense=True,
    )
    return msg, values


@pytest.mark.parametrize('backend', BACKENDS)
def test_big_endian_padded_cloud_is_read(backend: str) -> None:
    msg, values = big_endian_cloud(backend)
    pts = read_points(msg)
    assert all(pts.dtype.fields[n][0].isnative for n in pts.dtype.names)
    flat = [p for row in values for p in row]
    np.testing.assert_array_equal(pts['x'], [p[0] for p in flat])
    np.testing.assert_array_equal(pts['y'], [p[1] for p in flat])
    np.testing.assert_array_equal(pts['instance'], [p[2] for p in flat])
    only = read_points(msg, ['instance'])
    assert only.dtype.names == ('instance',) and only['instance'].tolist() == [7, -1, 2, 1 << 20]


def test_dict_input_multi_count_and_int32_instance() -> None:
    n = 4
    cloud = create_cloud_fields(
        {'xyz': np.arange(12, dtype=np.float64).reshape(n, 3), 'instance': np.array([0, -1, 5, 2], np.int32), 'rgb': np.full(n, 9, np.uint8)},
        height=2,
    )
    assert cloud.fields == [CloudField('xyz', 0, FLOAT64, 3), CloudField('instance', 24, INT32, 1), CloudField('rgb', 28, UINT8, 1)]
    assert (cloud.height, cloud.width, cloud.point_step, cloud.row_step) == (2, 2, 29, 58)
    msg = SimpleNamespace(**cloud._asdict())
    back = read_points(msg)
    np.testing.assert_array_equal(back['xyz'], np.arange(12).reshape(n, 3))
    assert back['instance'].tolist() == [0, -1, 5, 2]


def test_nans_mark_not_dense_and_can_be_skipped() -> None:
    pts = scene_points(4)
    pts['z'][1] = np.nan
    cloud = create_cloud_fields(pts)
    assert cloud.is_dense is False
    kept = read_points(SimpleNamespace(**cloud._asdict()), skip_nans=True)
    assert kept.shape == (3,)
    np.testing.assert_array_equal(kept['instance'], pts['instance'][[0, 2, 3]])


@pytest.mark.parametrize('backend', BACKENDS)
def test_a_caller_that_knows_its_cloud_is_dense_says_so_and_the_bytes_are_the_same(backend: str) -> None:
    types = BACKENDS[backend]
    pts = scene_points(6)
    header = make_header(7, 'cam0', types=types)
    tested, told = create_cloud(header, pts, types=types), create_cloud(header, pts, is_dense=True, types=types)
    assert bool(tested.is_dense) and bool(told.is_dense)
    assert bytes(told.data) == bytes(tested.data) == pts.tobytes() == create_cloud_fields(pts).data
    pts['dz'][2] = np.inf
    assert not bool(create_cloud(header, pts, types=types).is_dense)
    assert not bool(create_cloud(header, pts, is_dense=False, types=types).is_dense)
    if backend == 'rosbags':  # the packed points themselves, not a copy
        assert np.shares_memory(create_cloud(header, pts, types=types).data, pts)


def test_empty_cloud() -> None:
    cloud = create_cloud_fields(scene_points(0))
    assert (cloud.width, cloud.data) == (0, b'')
    assert read_points(SimpleNamespace(**cloud._asdict())).shape == (0,)


def test_reading_errors() -> None:
    msg, _ = big_endian_cloud('rclpy')

    def variant(**over):
        fields = {k: getattr(msg, k) for k in ('height', 'width', 'fields', 'is_bigendian', 'point_step', 'row_step', 'data')}
        fields.update(over)
        return SimpleNamespace(**fields)

    with pytest.raises(PointCloudError, match=r'data has 79 bytes; expected row_step \* height = 40 \* 2 = 80'):
        read_points(variant(data=bytes(79)))
    with pytest.raises(PointCloudError, match=r'row_step 20 with point_step 16; expected row_step >= width \* point_step = 32'):
        read_points(variant(row_step=20, data=bytes(40)))
    with pytest.raises(PointCloudError, match=r"PointField 'instance' spans bytes 8..12 but point_step is 10"):
        read_points(variant(point_step=10))
    with pytest.raises(PointCloudError, match=r"PointField 'x' has datatype 9; expected 1..8"):
        read_points(variant(fields=[SimpleNamespace(name='x', offset=0, datatype=9, count=1)]))
    with pytest.raises(PointCloudError, match=r"has no field\(s\) \['rgb'\]; it has \['x', 'y', 'instance'\]"):
        read_points(msg, ['x', 'rgb'])
    dup = [SimpleNamespace(name='x', offset=0, datatype=FLOAT32, count=1)] * 2
    with pytest.raises(PointCloudError, match=r"has the field 'x' twice"):
        read_points(variant(fields=dup))
    with pytest.raises(PointCloudError, match=r'needs scalar fields of one datatype'):
        read_points_numpy(msg)


def test_packing_errors() -> None:
    with pytest.raises(PointCloudError, match=r"field 'id' has dtype int64; PointCloud2 holds only"):
        create_cloud_fields({'id': np.arange(3)})
    with pytest.raises(PointCloudError, match=r'one length N'):
        create_cloud_fields({'x': np.zeros(3, np.float32), 'y': np.zeros(4, np.float32)})
    with pytest.raises(PointCloudError, match=r'a 2x2 cloud needs height \* width = 5 points'):
        create_cloud_fields({'x': np.zeros(5, np.float32)}, height=2, width=2)
    with pytest.raises(PointCloudError, match=r'structured array or a dict'):
        create_cloud_fields(np.zeros((3, 3), np.float32))
    with pytest.raises(PointCloudError, match=r'xyz \(N, 3\), flow \(N, 3\), instance \(N,\); got \(3, 3\), \(2, 3\), \(3,\)'):
        scene_flow_points(np.zeros((3, 3)), np.zeros((2, 3)), np.zeros(3, int))
    with pytest.raises(PointCloudError, match=r'instance ids must be integers in \[0, 2\^32\)'):
        scene_flow_points(np.zeros((1, 3)), np.zeros((1, 3)), np.array([-1]))
