"""Image and CompressedImage adapters, with rclpy and rosbags message classes."""

from __future__ import annotations

from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from msg_adapters.errors import CompressedImageError, ImageFormatError
from msg_adapters.factory import RCLPY_TYPES
from msg_adapters.image import (
    MAX_SIDE,
    array_to_compressed,
    array_to_compressed_image,
    array_to_image,
    array_to_image_fields,
    check_finite,
    compressed_to_array,
    image_to_array,
    supported_encoding,
)
from msg_adapters.stamps import make_header

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
BACKENDS = {'rclpy': RCLPY_TYPES, 'rosbags': TYPESTORE.types}


def raw_image(backend: str, *, encoding: str, width: int, height: int, step: int, data: bytes, big: bool = False):
    """An Image built field by field, as a camera driver would."""
    types = BACKENDS[backend]
    header = make_header(0, 'cam', types=types)
    cls = types['sensor_msgs/msg/Image']
    payload = np.frombuffer(data, np.uint8).copy() if backend == 'rosbags' else data
    return cls(header=header, height=height, width=width, encoding=encoding, is_bigendian=int(big), step=step, data=payload)


# encoding -> (shape of the array it reads to, dtype)
ENCODINGS = {
    'mono8': ((3, 5), np.uint8),
    'mono16': ((3, 5), np.uint16),
    'rgb8': ((3, 5, 3), np.uint8),
    'bgr8': ((3, 5, 3), np.uint8),
    'rgba8': ((3, 5, 4), np.uint8),
    'bgra8': ((3, 5, 4), np.uint8),
    'rgb16': ((3, 5, 3), np.uint16),
    'bgr16': ((3, 5, 3), np.uint16),
    'rgba16': ((3, 5, 4), np.uint16),
    'bgra16': ((3, 5, 4), np.uint16),
    '8UC1': ((3, 5), np.uint8),
    '8UC3': ((3, 5, 3), np.uint8),
    '16UC1': ((3, 5), np.uint16),
    '16SC1': ((3, 5), np.int16),
    '32SC1': ((3, 5), np.int32),
    '32FC1': ((3, 5), np.float32),
    '32FC2': ((3, 5, 2), np.float32),
    '32FC3': ((3, 5, 3), np.float32),
    '64FC1': ((3, 5), np.float64),
}


def sample(shape: tuple[int, ...], dtype: type) -> np.ndarray:
    rng = np.random.default_rng(7)
    if np.issubdtype(dtype, np.floating):
        return rng.normal(size=shape).astype(dtype)
    info = np.iinfo(dtype)
    return rng.integers(info.min, info.max, size=shape, endpoint=True, dtype=dtype)


@pytest.mark.parametrize('backend', BACKENDS)
@pytest.mark.parametrize('encoding', ENCODINGS)
def test_round_trip_every_encoding(backend: str, encoding: str) -> None:
    shape, dtype = ENCODINGS[encoding]
    array = sample(shape, dtype)
    types = BACKENDS[backend]
    msg = array_to_image(array, encoding, make_header(5, 'cam', types=types), types=types)
    assert (msg.height, msg.width, msg.encoding, msg.is_bigendian) == (3, 5, encoding, 0)
    assert msg.step == 5 * array.dtype.itemsize * (shape[2] if len(shape) == 3 else 1)
    back = image_to_array(msg)
    expected = array[..., :3] if encoding.startswith(('rgba', 'bgra')) else array  # alpha is dropped
    assert back.dtype == dtype
    np.testing.assert_array_equal(back, expected)


def test_bgr_bytes_read_as_rgb_on_a_known_pixel() -> None:
    # One bgr8 pixel with blue=10, green=20, red=30.
    msg = raw_image('rclpy', encoding='bgr8', width=1, height=1, step=3, data=bytes([10, 20, 30]))
    np.testing.assert_array_equal(image_to_array(msg)[0, 0], [30, 20, 10])


def test_bgra_and_rgba_drop_alpha_and_give_rgb() -> None:
    bgra = raw_image('rclpy', encoding='bgra8', width=1, height=1, step=4, data=bytes([10, 20, 30, 40]))
    rgba = raw_image('rosbags', encoding='rgba8', width=1, height=1, step=4, data=bytes([10, 20, 30, 40]))
    np.testing.assert_array_equal(image_to_array(bgra), [[[30, 20, 10]]])
    np.testing.assert_array_equal(image_to_array(rgba), [[[10, 20, 30]]])
    assert image_to_array(rgba).flags.c_contiguous


def test_writing_bgr8_puts_blue_first() -> None:
    rgb = np.array([[[30, 20, 10]]], np.uint8)
    fields = array_to_image_fields(rgb, 'bgr8')
    assert fields.data == bytes([10, 20, 30])
    # An RGB array written as rgba8 gets opaque alpha.
    assert array_to_image_fields(rgb, 'rgba8').data == bytes([30, 20, 10, 255])


@pytest.mark.parametrize('backend', BACKENDS)
def test_padded_step_is_honoured(backend: str) -> None:
    # mono16 2x3 with 4 bytes of padding per row; the padding bytes are 0xEE.
    rows = [np.array([1, 2, 3], '<u2'), np.array([400, 500, 65535], '<u2')]
    data = b''.join(r.tobytes() + b'\xee' * 4 for r in rows)
    msg = raw_image(backend, encoding='mono16', width=3, height=2, step=10, data=data)
    np.testing.assert_array_equal(image_to_array(msg), [[1, 2, 3], [400, 500, 65535]])


@pytest.mark.parametrize('backend', BACKENDS)
def test_padded_step_rgb8_is_a_view(backend: str) -> None:
    data = bytes([1, 2, 3, 4, 5, 6, 0, 0, 7, 8, 9, 10, 11, 12, 0, 0])
    msg = raw_image(backend, encoding='rgb8', width=2, height=2, step=8, data=data)
    arr = image_to_array(msg)
    np.testing.assert_array_equal(arr[1, 1], [10, 11, 12])
    assert np.shares_memory(arr, np.frombuffer(msg.data, np.uint8))


@pytest.mark.parametrize('backend', BACKENDS)
@pytest.mark.parametrize(
    ('encoding', 'dtype', 'values'),
    [('mono16', '>u2', [1, 258, 65534]), ('32FC1', '>f4', [1.5, -2.25, 1e-3]), ('16UC1', '>u2', [7, 0, 4096]), ('32SC1', '>i4', [-5, 1 << 20, 3])],
)
def test_big_endian_is_swapped(backend: str, encoding: str, dtype: str, values: list[float]) -> None:
    data = np.array(values, dtype).tobytes()
    item = np.dtype(dtype).itemsize
    msg = raw_image(backend, encoding=encoding, width=3, height=1, step=3 * item, data=data, big=True)
    out = image_to_array(msg)
    assert out.dtype.isnative
    np.testing.assert_array_equal(out[0], np.array(values, dtype).astype(np.dtype(dtype).newbyteorder('=')))


def test_padded_bgr8_from_read_only_bytes() -> None:
    data = bytes([1, 2, 3, 4, 5, 6, 0, 0, 7, 8, 9, 10, 11, 12, 0, 0])
    msg = SimpleNamespace(height=2, width=2, encoding='bgr8', is_bigendian=0, step=8, data=data)
    np.testing.assert_array_equal(image_to_array(msg), [[[3, 2, 1], [6, 5, 4]], [[9, 8, 7], [12, 11, 10]]])
    big = SimpleNamespace(height=1, width=1, encoding='bgra16', is_bigendian=1, step=10, data=np.array([1, 2, 3, 4], '>u2').tobytes() + bytes(2))
    np.testing.assert_array_equal(image_to_array(big), [[[3, 2, 1]]])


def test_big_endian_with_padding() -> None:
    data = np.array([1.0, 2.0], '>f4').tobytes() + b'\x00\x00' + np.array([3.0, 4.0], '>f4').tobytes() + b'\x00\x00'
    msg = raw_image('rclpy', encoding='32FC1', width=2, height=2, step=10, data=data, big=True)
    np.testing.assert_array_equal(image_to_array(msg), [[1.0, 2.0], [3.0, 4.0]])


@pytest.mark.parametrize('backend', BACKENDS)
def test_zero_copy_and_copy_flag(backend: str) -> None:
    msg = raw_image(backend, encoding='mono8', width=4, height=2, step=4, data=bytes(range(8)))
    buf = np.frombuffer(msg.data, np.uint8)
    assert np.shares_memory(image_to_array(msg), buf)
    copied = image_to_array(msg, copy=True)
    assert not np.shares_memory(copied, buf)
    np.testing.assert_array_equal(copied, [[0, 1, 2, 3], [4, 5, 6, 7]])


def test_duck_typed_message_with_list_data() -> None:
    msg = SimpleNamespace(height=1, width=2, encoding='mono8', is_bigendian=0, step=2, data=[9, 8])
    np.testing.assert_array_equal(image_to_array(msg), [[9, 8]])


def bad(**over):
    fields = dict(height=2, width=3, encoding='mono8', is_bigendian=0, step=3, data=bytes(6))
    fields.update(over)
    return SimpleNamespace(**fields)


@pytest.mark.parametrize(
    ('msg', 'pattern'),
    [
        (bad(encoding='yuv422'), r"unsupported image encoding 'yuv422'; expected one of mono8"),
        (bad(encoding='16FC1'), r"unsupported image encoding '16FC1'"),
        (bad(width=0), r'mono8 image size 0x2 is out of range; expected width and height in 1\.\.16384'),
        (bad(height=MAX_SIDE + 1), r'size 3x16385 is out of range'),
        (bad(step=2), r'step 2 is shorter than one row; expected step >= width \* 1 = 3'),
        (bad(encoding='rgb8', step=8, data=bytes(16)), r'step 8 is shorter than one row; expected step >= width \* 3 = 9'),
        (bad(data=bytes(5)), r'data has 5 bytes; expected step \* height = 3 \* 2 = 6'),
        (bad(data=bytes(7)), r'data has 7 bytes; expected step \* height = 3 \* 2 = 6'),
        (bad(data=b''), r'has empty data; expected step \* height = 6 bytes'),
        (bad(data='abcdef'), r'data must be a bytes-like buffer'),
    ],
)
def test_malformed_images_raise_with_what_was_received(msg, pattern: str) -> None:
    with pytest.raises(ImageFormatError, match=pattern):
        image_to_array(msg)


def test_max_pixels_is_checked_before_reading_data() -> None:
    # 10000 x 10000 with no data: rejected on the size alone, nothing allocated.
    msg = bad(width=10000, height=10000, step=10000, data=b'')
    with pytest.raises(ImageFormatError, match=r'10000x10000 = 100000000 px exceeds max_pixels = 67108864'):
        image_to_array(msg)
    with pytest.raises(ImageFormatError, match=r'exceeds max_pixels = 5'):
        image_to_array(bad(), max_pixels=5)


def test_check_finite() -> None:
    check_finite(np.ones((2, 2), np.float32), 'disparity')
    check_finite(np.full((2, 2), 7, np.uint16), 'instances')
    arr = np.zeros((2, 3), np.float32)
    arr[1, 2] = np.nan
    arr[0, 1] = np.inf
    with pytest.raises(ImageFormatError, match=r'left: 2 of 6 values are NaN or inf \(first at index \(0, 1\)\); expected finite'):
        check_finite(arr, 'left')


def test_writer_validation() -> None:
    with pytest.raises(ImageFormatError, match=r'16UC1 holds values in \[0, 65535\]; got values in \[-1, 70000\]'):
        array_to_image_fields(np.array([[-1, 70000]]), '16UC1')
    with pytest.raises(ImageFormatError, match=r'rgb8 needs 3 channel\(s\); got an array of shape \(2, 2\)'):
        array_to_image_fields(np.zeros((2, 2), np.uint8), 'rgb8')
    with pytest.raises(ImageFormatError, match=r'mono8 needs an integer array of dtype uint8; got dtype float64'):
        array_to_image_fields(np.zeros((2, 2)), 'mono8')
    # float64 and int64 inputs are cast when the values fit.
    f = array_to_image_fields(np.array([[0.5, -1.0]]), '32FC1')
    assert (f.step, np.frombuffer(f.data, '<f4').tolist()) == (8, [0.5, -1.0])
    ids = array_to_image_fields(np.array([[0, 3, 65535]], np.int64), '16UC1')
    assert np.frombuffer(ids.data, '<u2').tolist() == [0, 3, 65535]


def test_supported_encoding() -> None:
    assert supported_encoding('bgra8') and supported_encoding('32FC3') and supported_encoding('8SC2')
    assert not supported_encoding('bayer_rggb8') and not supported_encoding('32UC1')


# --- CompressedImage ---------------------------------------------------------------------


def smooth_rgb(h: int = 24, w: int = 32) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x * 255 // (w - 1), y * 255 // (h - 1), np.full_like(x, 40)], -1).astype(np.uint8)


@pytest.mark.parametrize('backend', BACKENDS)
def test_png_round_trips_exactly(backend: str) -> None:
    types = BACKENDS[backend]
    header = make_header(0, 'cam', types=types)
    rgb = smooth_rgb()
    msg = array_to_compressed_image(rgb, header, 'png', types=types)
    assert msg.format == 'rgb8; png compressed bgr8'
    np.testing.assert_array_equal(compressed_to_array(msg), rgb)
    mono = rgb[..., 0].copy()
    msg = array_to_compressed_image(mono, header, 'png', types=types)
    assert msg.format == 'mono8; png compressed mono8'
    np.testing.assert_array_equal(compressed_to_array(msg), mono)
    depth = (np.arange(12, dtype=np.uint16).reshape(3, 4) * 5000).astype(np.uint16)
    msg = array_to_compressed_image(depth, header, 'png', types=types)
    out = compressed_to_array(msg)
    assert out.dtype == np.uint16
    np.testing.assert_array_equal(out, depth)


def test_jpeg_keeps_channel_order() -> None:
    red = np.zeros((16, 16, 3), np.uint8)
    red[..., 0] = 250
    fmt, data = array_to_compressed(red, 'jpeg')
    assert fmt == 'rgb8; jpeg compressed bgr8'
    out = compressed_to_array(SimpleNamespace(format=fmt, data=data))
    assert out.shape == (16, 16, 3)
    assert out[..., 0].min() > 230 and out[..., 2].max() < 20
    smooth = smooth_rgb()
    out = compressed_to_array(SimpleNamespace(format='jpeg', data=array_to_compressed(smooth, 'jpg')[1]))
    assert np.abs(out.astype(int) - smooth).mean() < 3.0


def test_plain_and_mono_formats_and_compressed_depth() -> None:
    mono = np.arange(64, dtype=np.uint8).reshape(8, 8)
    _, data = array_to_compressed(mono, 'png')
    np.testing.assert_array_equal(compressed_to_array(SimpleNamespace(format='png', data=data)), mono)
    # compressedDepth: a 12-byte config header, then a 16-bit PNG.
    depth = np.array([[0, 1000], [2000, 65535]], np.uint16)
    _, png = array_to_compressed(depth, 'png')
    msg = SimpleNamespace(format='16UC1; compressedDepth png', data=bytes(12) + png)
    np.testing.assert_array_equal(compressed_to_array(msg), depth)


def test_stored_channel_order_in_the_format_is_honoured() -> None:
    # A publisher that compressed RGB bytes as they were says so: 'rgb8; png compressed rgb8'.
    rgb = smooth_rgb(4, 6)
    _, as_bgr = array_to_compressed(rgb, 'png')  # stored BGR, as image_transport does
    _, as_rgb = array_to_compressed(rgb[..., ::-1], 'png')  # stored RGB
    np.testing.assert_array_equal(compressed_to_array(SimpleNamespace(format='rgb8; png compressed bgr8', data=as_bgr)), rgb)
    np.testing.assert_array_equal(compressed_to_array(SimpleNamespace(format='rgb8; png compressed rgb8', data=as_rgb)), rgb)
    grey = compressed_to_array(SimpleNamespace(format='mono8; png compressed bgr8', data=as_bgr))
    np.testing.assert_array_equal(grey, cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))


def test_compressed_errors() -> None:
    _, png = array_to_compressed(np.zeros((4, 4), np.uint8), 'png')
    with pytest.raises(CompressedImageError, match=r"unsupported CompressedImage format 'tiff'"):
        compressed_to_array(SimpleNamespace(format='tiff', data=png))
    with pytest.raises(CompressedImageError, match=r"\('png'\) has empty data; expected a PNG or JPEG stream"):
        compressed_to_array(SimpleNamespace(format='png', data=b''))
    with pytest.raises(CompressedImageError, match=r"data starts with b'GIF89a"):
        compressed_to_array(SimpleNamespace(format='png', data=b'GIF89a\x00\x00\x00\x00'))
    with pytest.raises(CompressedImageError, match=r'could not decode the png'):
        compressed_to_array(SimpleNamespace(format='png', data=png[:40]))
    with pytest.raises(CompressedImageError, match=r"compressedDepth image of encoding '32FC1' is not supported"):
        compressed_to_array(SimpleNamespace(format='32FC1; compressedDepth', data=bytes(12) + png))
    with pytest.raises(CompressedImageError, match=r"unsupported compression 'bmp'"):
        array_to_compressed(np.zeros((2, 2), np.uint8), 'bmp')
    with pytest.raises(CompressedImageError, match=r'jpeg compression needs uint8 pixels; got dtype uint16'):
        array_to_compressed(np.zeros((2, 2), np.uint16), 'jpeg')


@pytest.mark.parametrize('fmt', ['png', 'jpeg'])
def test_compressed_size_checked_before_decoding(fmt: str) -> None:
    _, data = array_to_compressed(np.zeros((30, 40), np.uint8), fmt)
    with pytest.raises(ImageFormatError, match=rf'CompressedImage \({fmt}\) size 40x30 = 1200 px exceeds max_pixels = 1000'):
        compressed_to_array(SimpleNamespace(format=fmt, data=data), max_pixels=1000)
