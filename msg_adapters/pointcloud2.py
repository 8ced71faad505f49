"""sensor_msgs/PointCloud2 <-> numpy structured arrays (a small sensor_msgs_py.point_cloud2).

Reading honours ``point_step``, ``row_step`` (padded rows), field offsets, ``count`` > 1
(sub-arrays) and ``is_bigendian``; it returns a packed structured array in native byte order,
one row per point in row-major (height, width) order. Writing packs the fields in the order
given, without padding, little-endian (``is_bigendian`` False), ``row_step = width·point_step``.

The product's cloud (DESIGN.md, ``~/points``): float32 x y z (cam0, m), float32 dx dy dz
(scene flow, m) and uint32 instance; see :func:`scene_flow_points`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np

from msg_adapters.errors import PointCloudError
from msg_adapters.factory import RCLPY_TYPES, MsgTypes, new

__all__ = [
    'INT8',
    'UINT8',
    'INT16',
    'UINT16',
    'INT32',
    'UINT32',
    'FLOAT32',
    'FLOAT64',
    'CloudField',
    'CloudFields',
    'SCENE_FLOW_DTYPE',
    'fields_to_dtype',
    'dtype_to_fields',
    'read_points',
    'read_points_numpy',
    'create_cloud_fields',
    'create_cloud',
    'scene_flow_points',
]

# sensor_msgs/PointField datatype codes.
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
_CODE_TO_DTYPE = {
    INT8: np.dtype(np.int8),
    UINT8: np.dtype(np.uint8),
    INT16: np.dtype(np.int16),
    UINT16: np.dtype(np.uint16),
    INT32: np.dtype(np.int32),
    UINT32: np.dtype(np.uint32),
    FLOAT32: np.dtype(np.float32),
    FLOAT64: np.dtype(np.float64),
}
_DTYPE_TO_CODE = {(dt.kind, dt.itemsize): code for code, dt in _CODE_TO_DTYPE.items()}

SCENE_FLOW_DTYPE = np.dtype(
    [('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('dx', '<f4'), ('dy', '<f4'), ('dz', '<f4'), ('instance', '<u4')]
)


class CloudField(NamedTuple):
    """The fields of one sensor_msgs/PointField."""

    name: str
    offset: int
    datatype: int
    count: int


class CloudFields(NamedTuple):
    """The fields of a sensor_msgs/PointCloud2, header excluded."""

    height: int
    width: int
    fields: list[CloudField]
    is_bigendian: bool
    point_step: int
    row_step: int
    data: bytes
    is_dense: bool


def fields_to_dtype(fields: Sequence[Any], point_step: int, *, is_bigendian: bool = False) -> np.dtype:
    """PointField-like objects (name, offset, datatype, count) -> structured dtype of itemsize point_step."""
    names, formats, offsets = [], [], []
    order = '>' if is_bigendian else '<'
    for f in fields:
        name, offset, code = str(f.name), int(f.offset), int(f.datatype)
        count = max(1, int(f.count))  # some publishers leave count 0 for scalars
        base = _CODE_TO_DTYPE.get(code)
        if base is None:
            msg = f'PointField {name!r} has datatype {code}; expected 1..8 (INT8..FLOAT64)'
            raise PointCloudError(msg)
        if name in names:
            msg = f'PointCloud2 has the field {name!r} twice; expected unique names'
            raise PointCloudError(msg)
        base = base.newbyteorder(order) if base.itemsize > 1 else base
        if offset < 0 or offset + base.itemsize * count > point_step:
            msg = f'PointField {name!r} spans bytes {offset}..{offset + base.itemsize * count} but point_step is {point_step}'
            raise PointCloudError(msg)
        names.append(name)
        formats.append(base if count == 1 else (base, (count,)))
        offsets.append(offset)
    return np.dtype({'names': names, 'formats': formats, 'offsets': offsets, 'itemsize': point_step})


def dtype_to_fields(dtype: np.dtype) -> list[CloudField]:
    """Structured dtype -> CloudField list with its offsets (sub-arrays become count)."""
    out = []
    for name in dtype.names or ():
        sub, offset = dtype.fields[name][:2]
        base, count = (sub.base, int(np.prod(sub.shape))) if sub.shape else (sub, 1)
        code = _DTYPE_TO_CODE.get((base.kind, base.itemsize))
        if code is None:
            msg = f'field {name!r} has dtype {base}; PointCloud2 holds only int8/16/32, uint8/16/32, float32/64'
            raise PointCloudError(msg)
        out.append(CloudField(name, int(offset), code, count))
    return out


def _cloud_view(cloud: Any) -> tuple[np.ndarray, list[str]]:
    """Zero-copy (height, width) structured view over ``cloud.data``, and its field names."""
    height, width = int(cloud.height), int(cloud.width)
    point_step, row_step = int(cloud.point_step), int(cloud.row_step)
    if height < 0 or width < 0:
        msg = f'PointCloud2 size is {width}x{height}; expected non-negative'
        raise PointCloudError(msg)
    dtype = fields_to_dtype(list(cloud.fields), point_step, is_bigendian=bool(cloud.is_bigendian))
    try:
        buf = np.frombuffer(cloud.data, dtype=np.uint8)
    except (TypeError, ValueError) as err:
        msg = f'PointCloud2 data must be a bytes-like buffer; got {type(cloud.data).__name__}'
        raise PointCloudError(msg) from err
    if height * width == 0:
        return np.zeros((0, 0), dtype=dtype), list(dtype.names)
    if point_step <= 0 or row_step < width * point_step:
        msg = f'PointCloud2 row_step {row_step} with point_step {point_step}; expected row_step >= width * point_step = {width * point_step} > 0'
        raise PointCloudError(msg)
    if buf.size != row_step * height:
        msg = f'PointCloud2 data has {buf.size} bytes; expected row_step * height = {row_step} * {height} = {row_step * height}'
        raise PointCloudError(msg)
    view = np.ndarray((height, width), dtype=dtype, buffer=buf, strides=(row_step, point_step))
    return view, list(dtype.names)


def read_points(cloud: Any, field_names: Sequence[str] | None = None, *, skip_nans: bool = False) -> np.ndarray:
    """PointCloud2 -> (N,) packed structured array (native byte order) of ``field_names`` (all by default).

    ``skip_nans`` drops points with a NaN in any selected float field.
    """
    view, names = _cloud_view(cloud)
    wanted = list(field_names) if field_names is not None else names
    missing = [n for n in wanted if n not in names]
    if missing:
        msg = f'PointCloud2 has no field(s) {missing}; it has {names}'
        raise PointCloudError(msg)
    flat = view.reshape(-1) if view.size else view.reshape(0)
    out_dtype = np.dtype([(n, view.dtype.fields[n][0].newbyteorder('=')) for n in wanted])
    out = np.empty(flat.shape[0], dtype=out_dtype)
    for n in wanted:
        out[n] = flat[n]  # copies, packing and byte-swapping
    if skip_nans and out.size:
        keep = np.ones(out.shape[0], dtype=bool)
        for n in wanted:
            col = out[n]
            if np.issubdtype(col.dtype, np.floating):
                keep &= ~np.isnan(col).reshape(col.shape[0], -1).any(axis=1)
        out = out[keep]
    return out


def read_points_numpy(cloud: Any, field_names: Sequence[str] | None = None, *, skip_nans: bool = False) -> np.ndarray:
    """PointCloud2 -> (N, K) array of K scalar fields that share one datatype."""
    points = read_points(cloud, field_names, skip_nans=skip_nans)
    dtypes = {points.dtype.fields[n][0] for n in points.dtype.names}
    if len(dtypes) != 1 or any(points.dtype.fields[n][0].shape for n in points.dtype.names):
        msg = f'read_points_numpy needs scalar fields of one datatype; got {points.dtype}'
        raise PointCloudError(msg)
    return np.stack([points[n] for n in points.dtype.names], axis=-1)


def _as_structured(points: np.ndarray | Mapping[str, np.ndarray]) -> np.ndarray:
    """Structured array or dict of columns ((N,) or (N, count)) -> (N,) packed little-endian array."""
    if isinstance(points, Mapping):
        cols = {str(k): np.asarray(v) for k, v in points.items()}
        if not cols:
            msg = 'a point cloud needs at least one field; got an empty dict'
            raise PointCloudError(msg)
        lengths = {k: (v.shape[0] if v.ndim else -1) for k, v in cols.items()}
        if len(set(lengths.values())) != 1 or any(v.ndim not in (1, 2) for v in cols.values()):
            msg = f'point fields must be (N,) or (N, count) arrays of one length N; got shapes { {k: v.shape for k, v in cols.items()} }'
            raise PointCloudError(msg)
        n = next(iter(lengths.values()))
        descr = [(k, v.dtype.newbyteorder('<'), v.shape[1:]) for k, v in cols.items()]
        out = np.empty(n, dtype=descr)
        for k, v in cols.items():
            out[k] = v
        return out
    arr = np.asarray(points)
    if arr.dtype.names is None:
        msg = f'points must be a structured array or a dict of columns; got dtype {arr.dtype}'
        raise PointCloudError(msg)
    arr = arr.reshape(-1)
    descr = [(n, arr.dtype.fields[n][0].base.newbyteorder('<'), arr.dtype.fields[n][0].shape) for n in arr.dtype.names]
    if arr.dtype == np.dtype(descr) and arr.flags.c_contiguous:
        return arr  # packed and little-endian already (a cloud every pair: no copy)
    out = np.empty(arr.shape[0], dtype=descr)
    for n in arr.dtype.names:
        out[n] = arr[n]
    return out


def create_cloud_fields(
    points: np.ndarray | Mapping[str, np.ndarray], *, height: int = 1, width: int | None = None
) -> CloudFields:
    """Points (structured array, or dict name -> (N,) / (N, count) column) -> PointCloud2 fields.

    Fields are packed in the given order; N must equal height * width (width defaults to N / height).
    """
    packed, layout = _cloud_layout(points, height, width, None)
    return layout._replace(data=packed.tobytes())


def _cloud_layout(points: np.ndarray | Mapping[str, np.ndarray], height: int, width: int | None,
                  is_dense: bool | None) -> tuple[np.ndarray, CloudFields]:
    """(the packed contiguous points, their CloudFields without data); ``is_dense`` None: whether
    every float is finite."""
    packed = np.ascontiguousarray(_as_structured(points))
    n = packed.shape[0]
    if width is None:
        width = n // height if height > 0 else 0
    if height < 0 or width < 0 or height * width != n:
        msg = f'a {width}x{height} cloud needs height * width = {n} points; got {n} with height={height}, width={width}'
        raise PointCloudError(msg)
    fields = dtype_to_fields(packed.dtype)
    if is_dense is None:
        is_dense = True
        for name in packed.dtype.names:
            col = packed[name]
            if np.issubdtype(col.dtype, np.floating) and not np.isfinite(col).all():
                is_dense = False
    step = packed.dtype.itemsize
    return packed, CloudFields(int(height), int(width), fields, False, step, step * int(width), b'', bool(is_dense))


def create_cloud(
    header: Any,
    points: np.ndarray | Mapping[str, np.ndarray],
    *,
    height: int = 1,
    width: int | None = None,
    is_dense: bool | None = None,
    types: MsgTypes = RCLPY_TYPES,
) -> Any:
    """Points -> sensor_msgs/PointCloud2 of ``types`` with the caller's ``header``. ``is_dense``:
    the caller's word that no float is NaN or infinite (None: every value is tested, ~3 ms for a
    400 000-point cloud). A rosbags message's data is a view of the packed points, not a copy."""
    packed, c = _cloud_layout(points, height, width, is_dense)
    fields = [
        new(types, 'sensor_msgs/msg/PointField', name=f.name, offset=f.offset, datatype=f.datatype, count=f.count)
        for f in c.fields
    ]
    return new(
        types,
        'sensor_msgs/msg/PointCloud2',
        header=header,
        height=c.height,
        width=c.width,
        fields=fields,
        is_bigendian=c.is_bigendian,
        point_step=c.point_step,
        row_step=c.row_step,
        data=packed.reshape(-1).view(np.uint8),
        is_dense=c.is_dense,
    )


def scene_flow_points(xyz: np.ndarray, flow: np.ndarray, instance: np.ndarray) -> np.ndarray:
    """(N, 3) points in cam0 (m), (N, 3) scene flow (m), (N,) instance ids -> (N,) SCENE_FLOW_DTYPE."""
    xyz, flow, instance = np.asarray(xyz), np.asarray(flow), np.asarray(instance)
    n = xyz.shape[0] if xyz.ndim == 2 else -1
    if xyz.shape != (n, 3) or flow.shape != (n, 3) or instance.shape != (n,):
        msg = f'scene flow points need xyz (N, 3), flow (N, 3), instance (N,); got {xyz.shape}, {flow.shape}, {instance.shape}'
        raise PointCloudError(msg)
    if instance.size and (not np.issubdtype(instance.dtype, np.integer) or instance.min() < 0 or instance.max() > 2**32 - 1):
        msg = f'instance ids must be integers in [0, 2^32); got dtype {instance.dtype}'
        raise PointCloudError(msg)
    out = np.empty(n, dtype=SCENE_FLOW_DTYPE)
    for i, name in enumerate(('x', 'y', 'z')):
        out[name] = xyz[:, i]
        out['d' + name] = flow[:, i]
    out['instance'] = instance
    return out

