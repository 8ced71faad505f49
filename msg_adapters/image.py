"""sensor_msgs/Image and CompressedImage <-> numpy (a small cv_bridge that reads fields only).

Array conventions (those of ``drisf_ros.core.stereo_set``):
- colour encodings (rgb8, bgr8, rgba8, bgra8 and their 16-bit forms) -> (H, W, 3) **RGB**;
  alpha is dropped;
- mono encodings and any ``<bits><U|S|F>C1`` -> (H, W);
- generic ``<bits><U|S|F>C<n>`` with n > 1 (8UC3, 32FC2, 32FC3, ...) -> (H, W, n) unchanged
  (no colour meaning, as cv_bridge);
- native byte order always; ``is_bigendian`` of the message is honoured on reading.

Reading is zero-copy where the layout allows (padded ``step`` stays a strided view); it copies
for a foreign byte order and for channel reordering or alpha removal (so the result is
contiguous and OpenCV/torch take it). A zero-copy result shares memory with ``msg.data``
(writable for rclpy's ``array.array``): pass ``copy=True`` before writing into it.

Every size is validated before anything is allocated. Builders take ``types`` (see
``msg_adapters.factory``) and a ``header`` built by the caller (``msg_adapters.stamps.make_header``).
"""

from __future__ import annotations

import re
import sys
from dataclasses import dataclass
from typing import Any, NamedTuple

import cv2
import numpy as np

from msg_adapters.errors import (
    CompressedImageEmptyError,
    CompressedImageError,
    CompressedImageSizeError,
    ImageEmptyError,
    ImageEncodingError,
    ImageFormatError,
    ImageLayoutError,
    ImageSizeError,
    NonFiniteImageError,
)
from msg_adapters.factory import RCLPY_TYPES, MsgTypes, new

__all__ = [
    'MAX_SIDE',
    'MAX_PIXELS',
    'ImageFields',
    'supported_encoding',
    'image_to_array',
    'check_finite',
    'array_to_image_fields',
    'array_to_image',
    'compressed_to_array',
    'array_to_compressed',
    'array_to_compressed_image',
]

# Largest accepted width or height (px): beyond it a header is corrupt, not a camera.
MAX_SIDE = 16384
# Default cap on width * height (64 Mpx), checked before any allocation.
MAX_PIXELS = 1 << 26

_HOST_BIG = sys.byteorder == 'big'


@dataclass(frozen=True)
class _Encoding:
    dtype: np.dtype
    channels: int
    # 'mono', 'rgb', 'bgr', 'rgba', 'bgra' or '' for generic (no colour meaning).
    order: str

    @property
    def pixel_bytes(self) -> int:
        return self.dtype.itemsize * self.channels


_NAMED = {
    'mono8': _Encoding(np.dtype(np.uint8), 1, 'mono'),
    'mono16': _Encoding(np.dtype(np.uint16), 1, 'mono'),
    'rgb8': _Encoding(np.dtype(np.uint8), 3, 'rgb'),
    'bgr8': _Encoding(np.dtype(np.uint8), 3, 'bgr'),
    'rgba8': _Encoding(np.dtype(np.uint8), 4, 'rgba'),
    'bgra8': _Encoding(np.dtype(np.uint8), 4, 'bgra'),
    'rgb16': _Encoding(np.dtype(np.uint16), 3, 'rgb'),
    'bgr16': _Encoding(np.dtype(np.uint16), 3, 'bgr'),
    'rgba16': _Encoding(np.dtype(np.uint16), 4, 'rgba'),
    'bgra16': _Encoding(np.dtype(np.uint16), 4, 'bgra'),
}
_GENERIC_RE = re.compile(r'^(8|16|32|64)([USF])C([1-4])$')
_GENERIC_TYPES = {
    ('8', 'U'): np.uint8,
    ('8', 'S'): np.int8,
    ('16', 'U'): np.uint16,
    ('16', 'S'): np.int16,
    ('32', 'S'): np.int32,
    ('32', 'F'): np.float32,
    ('64', 'F'): np.float64,
}
# Colour orders that need a conversion to RGB on reading.
_TO_RGB = {'bgr': cv2.COLOR_BGR2RGB, 'bgra': cv2.COLOR_BGRA2RGB, 'rgba': cv2.COLOR_RGBA2RGB}
_SUPPORTED_TEXT = ', '.join(_NAMED) + ', or <8|16|32|64><U|S|F>C<1-4> (8U 8S 16U 16S 32S 32F 64F)'


def _parse_encoding(encoding: str) -> _Encoding:
    enc = _NAMED.get(encoding)
    if enc is not None:
        return enc
    found = _GENERIC_RE.match(encoding)
    if found is not None:
        base = _GENERIC_TYPES.get((found.group(1), found.group(2)))
        if base is not None:
            return _Encoding(np.dtype(base), int(found.group(3)), '')
    msg = f'unsupported image encoding {encoding!r}; expected one of {_SUPPORTED_TEXT}'
    raise ImageEncodingError(msg)


def supported_encoding(encoding: str) -> bool:
    """True when :func:`image_to_array` can read ``encoding``."""
    try:
        _parse_encoding(encoding)
    except ImageFormatError:
        return False
    return True


def _byte_buffer(data: Any, what: str) -> np.ndarray:
    """Zero-copy uint8 view of bytes, array.array or a numpy array; lists are copied."""
    if isinstance(data, (list, tuple)):
        return np.asarray(data, dtype=np.uint8)
    try:
        return np.frombuffer(data, dtype=np.uint8)
    except (TypeError, ValueError) as err:
        msg = f'{what} data must be a bytes-like buffer (bytes, array.array, numpy uint8); got {type(data).__name__}'
        raise ImageLayoutError(msg) from err


def _check_size(width: int, height: int, max_pixels: int, what: str, error: type[ImageSizeError] = ImageSizeError) -> None:
    if not (0 < width <= MAX_SIDE and 0 < height <= MAX_SIDE):
        msg = f'{what} size {width}x{height} is out of range; expected width and height in 1..{MAX_SIDE}'
        raise error(msg)
    if width * height > max_pixels:
        msg = f'{what} size {width}x{height} = {width * height} px exceeds max_pixels = {max_pixels}'
        raise error(msg)


def image_to_array(msg: Any, *, max_pixels: int = MAX_PIXELS, copy: bool = False) -> np.ndarray:
    """sensor_msgs/Image -> numpy array (see module docstring for shapes and channel order).

    Reads ``height``, ``width``, ``encoding``, ``is_bigendian``, ``step`` and ``data``.
    Raises ImageFormatError on an unsupported encoding, an absurd size, ``step`` shorter than
    a row or ``len(data) != step * height``.
    """
    encoding = str(msg.encoding)
    enc = _parse_encoding(encoding)
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    _check_size(width, height, max_pixels, f'{encoding} image')
    row_bytes = width * enc.pixel_bytes
    if step < row_bytes:
        msg_ = f'{encoding} image step {step} is shorter than one row; expected step >= width * {enc.pixel_bytes} = {row_bytes}'
        raise ImageLayoutError(msg_)
    buf = _byte_buffer(msg.data, f'{encoding} image')
    if buf.size == 0:
        msg_ = f'{encoding} image {width}x{height} has empty data; expected step * height = {step * height} bytes'
        raise ImageEmptyError(msg_)
    if buf.size != step * height:
        msg_ = f'{encoding} image data has {buf.size} bytes; expected step * height = {step} * {height} = {step * height}'
        raise ImageLayoutError(msg_)

    big = bool(msg.is_bigendian)
    dtype = enc.dtype.newbyteorder('>' if big else '<') if enc.dtype.itemsize > 1 else enc.dtype
    # Strided view over the message buffer: rows `step` apart, padding skipped.
    arr = np.ndarray(
        (height, width, enc.channels),
        dtype=dtype,
        buffer=buf,
        strides=(step, enc.pixel_bytes, enc.dtype.itemsize),
    )
    if enc.dtype.itemsize > 1 and big != _HOST_BIG:
        arr = arr.astype(enc.dtype)  # byte swap into native order (copies)
    if enc.order in _TO_RGB:
        # OpenCV reorders ~10x faster than a numpy fancy copy; it also takes padded rows.
        arr = cv2.cvtColor(arr, _TO_RGB[enc.order])
    elif enc.channels == 1:
        arr = arr[..., 0]
    if copy and np.may_share_memory(arr, buf):
        arr = arr.copy()
    return arr


def check_finite(array: np.ndarray, name: str) -> None:
    """Raise ImageFormatError when a float image holds NaN or inf (integer arrays always pass)."""
    if not np.issubdtype(array.dtype, np.floating):
        return
    bad = ~np.isfinite(array)
    count = int(bad.sum())
    if count:
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        msg = f'{name}: {count} of {array.size} values are NaN or inf (first at index {first}); expected finite values'
        raise NonFiniteImageError(msg)


class ImageFields(NamedTuple):
    """The fields of a sensor_msgs/Image, header excluded."""

    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: bytes


def _cast_to(array: np.ndarray, dtype: np.dtype, encoding: str) -> np.ndarray:
    """Cast ``array`` to ``dtype``: any real input to float, integers only in range to integers."""
    if array.dtype == dtype:
        return array
    if np.issubdtype(dtype, np.floating):
        if not (np.issubdtype(array.dtype, np.number) or array.dtype == np.bool_) or np.iscomplexobj(array):
            msg = f'{encoding} needs a real array; got dtype {array.dtype}'
            raise ImageFormatError(msg)
        return array.astype(dtype)
    if not (np.issubdtype(array.dtype, np.integer) or array.dtype == np.bool_):
        msg = f'{encoding} needs an integer array of dtype {dtype}; got dtype {array.dtype} (round it first)'
        raise ImageFormatError(msg)
    info = np.iinfo(dtype)
    if array.size and (int(array.min()) < info.min or int(array.max()) > info.max):
        msg = (
            f'{encoding} holds values in [{info.min}, {info.max}]; got values in '
            f'[{int(array.min())}, {int(array.max())}] (dtype {array.dtype})'
        )
        raise ImageFormatError(msg)
    return array.astype(dtype)


def array_to_image_fields(array: np.ndarray, encoding: str) -> ImageFields:
    """numpy array -> Image fields in ``encoding`` (little-endian, unpadded rows).

    Shapes as on reading: mono and C1 encodings take (H, W) (or (H, W, 1)); colour encodings
    take an **RGB** (H, W, 3) array (or RGBA (H, W, 4) for rgba/bgra; a 3-channel array gets
    opaque alpha), reordered here into the encoding's byte order; generic C<n> take (H, W, n).
    Integer targets accept integer arrays whose values fit; float targets accept any real array.
    """
    enc = _parse_encoding(encoding)
    arr = np.asarray(array)
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3:
        msg = f'{encoding} needs an (H, W) or (H, W, C) array; got shape {np.shape(array)}'
        raise ImageFormatError(msg)
    height, width, channels = arr.shape
    _check_size(width, height, MAX_PIXELS, f'{encoding} array')
    arr = _cast_to(arr, enc.dtype, encoding)
    if enc.order in ('rgba', 'bgra') and channels == 3:
        alpha_value = np.iinfo(enc.dtype).max
        arr = np.concatenate([arr, np.full((height, width, 1), alpha_value, enc.dtype)], axis=-1)
        channels = 4
    if channels != enc.channels:
        msg = f'{encoding} needs {enc.channels} channel(s); got an array of shape {np.shape(array)}'
        raise ImageFormatError(msg)
    if enc.order == 'bgr':
        arr = cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_RGB2BGR)
    elif enc.order == 'bgra':
        arr = cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_RGBA2BGRA)
    data = np.ascontiguousarray(arr, dtype=enc.dtype.newbyteorder('<')).tobytes()
    return ImageFields(height, width, encoding, 0, width * enc.pixel_bytes, data)


def array_to_image(array: np.ndarray, encoding: str, header: Any, *, types: MsgTypes = RCLPY_TYPES) -> Any:
    """numpy array -> sensor_msgs/Image of ``types`` with the caller's ``header``."""
    f = array_to_image_fields(array, encoding)
    return new(
        types,
        'sensor_msgs/msg/Image',
        header=header,
        height=f.height,
        width=f.width,
        encoding=f.encoding,
        is_bigendian=f.is_bigendian,
        step=f.step,
        data=f.data,
    )


# --- CompressedImage ---------------------------------------------------------------------

_PNG_MAGIC = b'\x89PNG\r\n\x1a\n'
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
# image_transport's compressedDepth prefixes the PNG with a 12-byte ConfigHeader.
_DEPTH_HEADER_BYTES = 12


def _probe(data: np.ndarray) -> tuple[str, int, int] | None:
    """(kind, width, height) read from a PNG IHDR or a JPEG SOF segment, without decoding."""
    raw = data[:65536].tobytes() if data.size > 65536 else data.tobytes()
    if raw.startswith(_PNG_MAGIC) and len(raw) >= 24 and raw[12:16] == b'IHDR':
        return 'png', int.from_bytes(raw[16:20], 'big'), int.from_bytes(raw[20:24], 'big')
    if raw.startswith(b'\xff\xd8'):
        i = 2
        # Walk the marker segments up to the first start-of-frame.
        while i + 4 <= len(raw):
            if raw[i] != 0xFF:
                return None
            marker = raw[i + 1]
            if marker == 0xFF:  # fill byte
                i += 1
                continue
            if marker in (0x01, *range(0xD0, 0xD8)):  # standalone markers carry no length
                i += 2
                continue
            length = int.from_bytes(raw[i + 2 : i + 4], 'big')
            if marker in _JPEG_SOF:
                if i + 9 > len(raw):
                    return None
                return 'jpeg', int.from_bytes(raw[i + 7 : i + 9], 'big'), int.from_bytes(raw[i + 5 : i + 7], 'big')
            i += 2 + length
    return None


def _parse_format(fmt: str) -> tuple[str | None, bool, bool]:
    """CompressedImage.format -> (original encoding or None, compressedDepth?, stored as RGB?).

    image_transport writes ``'<original>; <png|jpeg> compressed <stored>'``; the stored
    encoding is bgr8 for colour (OpenCV's order) unless a publisher says rgb.
    """
    text = fmt.strip()
    original: str | None = None
    rest = text
    if ';' in text:
        original, rest = (part.strip() for part in text.split(';', 1))
    tokens = rest.lower().split()
    depth = 'compresseddepth' in tokens
    if text and not depth and not {'png', 'jpeg', 'jpg'} & set(tokens):
        msg = f"unsupported CompressedImage format {fmt!r}; expected 'png', 'jpeg' or image_transport's '<enc>; <png|jpeg> compressed <enc>'"
        raise CompressedImageError(msg)
    stored_rgb = 'compressed' in tokens and tokens[-1].startswith('rgb')
    return original or None, depth, stored_rgb


def compressed_to_array(msg: Any, *, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """sensor_msgs/CompressedImage (PNG or JPEG; image_transport formats) -> numpy array.

    Colour -> (H, W, 3) RGB uint8 (or uint16 for 16-bit PNG); mono -> (H, W). A
    ``compressedDepth`` 16UC1 image -> (H, W) uint16. The size in the PNG/JPEG header is
    checked against ``max_pixels`` before decoding.
    """
    fmt = str(msg.format)
    original, depth, stored_rgb = _parse_format(fmt)
    buf = _byte_buffer(msg.data, 'CompressedImage')
    if depth:
        if original not in (None, '16UC1', 'mono16'):
            msg_ = f'compressedDepth image of encoding {original!r} is not supported; expected 16UC1'
            raise CompressedImageError(msg_)
        buf = buf[_DEPTH_HEADER_BYTES:]
    if buf.size == 0:
        msg_ = f'CompressedImage ({fmt!r}) has empty data; expected a PNG or JPEG stream'
        raise CompressedImageEmptyError(msg_)
    probed = _probe(buf)
    if probed is None:
        head = buf[:8].tobytes()
        msg_ = f'CompressedImage ({fmt!r}) data starts with {head!r}; expected a PNG or JPEG header'
        raise CompressedImageError(msg_)
    kind, width, height = probed
    _check_size(width, height, max_pixels, f'CompressedImage ({kind})', CompressedImageSizeError)
    image = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if image is None:
        msg_ = f'OpenCV could not decode the {kind} CompressedImage ({fmt!r}, {buf.size} bytes, header says {width}x{height})'
        raise CompressedImageError(msg_)
    if image.ndim == 3:
        want_mono = original in ('mono8', 'mono16', '8UC1', '16UC1')
        # OpenCV hands back the stored channel order, BGR(A) unless the format says rgb.
        if want_mono:
            to_grey = {
                (False, 3): cv2.COLOR_BGR2GRAY,
                (False, 4): cv2.COLOR_BGRA2GRAY,
                (True, 3): cv2.COLOR_RGB2GRAY,
                (True, 4): cv2.COLOR_RGBA2GRAY,
            }
            image = cv2.cvtColor(image, to_grey[(stored_rgb, image.shape[2])])
        elif image.shape[2] == 4:
            image = cv2.cvtColor(image, cv2.COLOR_RGBA2RGB if stored_rgb else cv2.COLOR_BGRA2RGB)
        elif not stored_rgb:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return image


def array_to_compressed(
    array: np.ndarray, fmt: str = 'png', *, jpeg_quality: int = 95, png_level: int = 3
) -> tuple[str, bytes]:
    """(H, W) mono or (H, W, 3) RGB uint8 (uint16 for PNG) -> (format string, compressed bytes).

    The format string follows image_transport, e.g. ``'rgb8; jpeg compressed bgr8'``.
    """
    kind = fmt.lower()
    if kind == 'jpg':
        kind = 'jpeg'
    if kind not in ('png', 'jpeg'):
        msg = f"unsupported compression {fmt!r}; expected 'png' or 'jpeg'"
        raise CompressedImageError(msg)
    arr = np.asarray(array)
    if arr.dtype not in (np.uint8, np.uint16) or (kind == 'jpeg' and arr.dtype != np.uint8):
        msg = f'{kind} compression needs uint8{" or uint16" if kind == "png" else ""} pixels; got dtype {arr.dtype}'
        raise CompressedImageError(msg)
    bits = 8 * arr.dtype.itemsize
    if arr.ndim == 2:
        encoding = compressed_encoding = f'mono{bits}'
        bgr = arr
    elif arr.ndim == 3 and arr.shape[2] == 3:
        encoding, compressed_encoding = f'rgb{bits}', f'bgr{bits}'
        bgr = cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_RGB2BGR)
    else:
        msg = f'compression needs an (H, W) mono or (H, W, 3) RGB array; got shape {arr.shape}'
        raise CompressedImageError(msg)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if kind == 'jpeg' else [cv2.IMWRITE_PNG_COMPRESSION, int(png_level)]
    ok, encoded = cv2.imencode('.jpg' if kind == 'jpeg' else '.png', bgr, params)
    if not ok:
        msg = f'OpenCV could not encode a {arr.shape} {arr.dtype} array as {kind}'
        raise CompressedImageError(msg)
    return f'{encoding}; {kind} compressed {compressed_encoding}', encoded.tobytes()


def array_to_compressed_image(
    array: np.ndarray, header: Any, fmt: str = 'png', *, types: MsgTypes = RCLPY_TYPES, jpeg_quality: int = 95
) -> Any:
    """numpy array -> sensor_msgs/CompressedImage of ``types`` with the caller's ``header``."""
    format_string, data = array_to_compressed(array, fmt, jpeg_quality=jpeg_quality)
    return new(types, 'sensor_msgs/msg/CompressedImage', header=header, format=format_string, data=data)
