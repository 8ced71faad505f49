"""Errors raised by the message adapters.

Every error message states what was received and what was expected, so a log line alone
tells which publisher to fix.
"""

from __future__ import annotations


class AdapterError(Exception):
    """Base of every error raised by ``msg_adapters``."""


class MessageTypeError(AdapterError):
    """A message class could not be found in the given type source."""


class StampError(AdapterError):
    """A time stamp is out of range (``nanosec`` not in [0, 1e9), a non-finite time)."""


class ImageFormatError(AdapterError):
    """An Image is malformed: encoding, size, ``step``, data length or non-finite values."""


class ImageEncodingError(ImageFormatError):
    """The encoding (or CompressedImage format) is not one this package reads."""


class ImageSizeError(ImageFormatError):
    """Width or height zero or absurd, or more pixels than allowed (checked before allocation)."""


class ImageEmptyError(ImageFormatError):
    """The image has no data."""


class ImageLayoutError(ImageFormatError):
    """``step`` shorter than a row, ``len(data) != step * height``, or data not a byte buffer."""


class NonFiniteImageError(ImageFormatError):
    """A float image holds NaN or inf."""


class CompressedImageError(ImageFormatError):
    """A CompressedImage has an unsupported format or could not be decoded."""


class CompressedImageSizeError(CompressedImageError, ImageSizeError):
    """A CompressedImage whose PNG/JPEG header gives an absurd or too large size."""


class CompressedImageEmptyError(CompressedImageError, ImageEmptyError):
    """A CompressedImage with no data."""


class CameraInfoError(AdapterError):
    """A CameraInfo pair does not describe a usable rectified stereo rig."""


class DisparityImageError(AdapterError):
    """A stereo_msgs/DisparityImage is malformed or its inputs are inconsistent."""


class PointCloudError(AdapterError):
    """A PointCloud2 is malformed, or points cannot be packed into one."""


class MotionError(AdapterError):
    """A transform, twist or covariance has the wrong shape or non-finite values."""
