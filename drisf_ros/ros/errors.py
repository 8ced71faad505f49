"""Errors of the ROS layer: a stereo set that cannot be used, by case (``kind`` = counter key)."""

from __future__ import annotations

__all__ = [
    'StreamError',
    'InputError',
    'EncodingError',
    'ImageLayoutError',
    'EmptyImageError',
    'DimensionError',
    'NonFiniteError',
    'SizeMismatchError',
    'CameraInfoInputError',
    'StampMismatchError',
    'InstancesInputError',
]


class StreamError(Exception):
    """Base of the errors raised by the stream core."""


class InputError(StreamError):
    """A stereo set cannot be used; ``kind`` names the case (a counter key)."""

    kind = 'input'


class EncodingError(InputError):
    kind = 'encoding'


class ImageLayoutError(InputError):
    """``step`` shorter than a row, or ``len(data) != step * height``."""

    kind = 'layout'


class EmptyImageError(InputError):
    kind = 'empty'


class DimensionError(InputError):
    """Width or height zero or absurd (checked before anything is allocated)."""

    kind = 'dimensions'


class NonFiniteError(InputError):
    kind = 'non_finite'


class SizeMismatchError(InputError):
    """Left and right (or image and camera_info, or instances) differ in size."""

    kind = 'size_mismatch'


class CameraInfoInputError(InputError):
    """camera_info missing or unusable (zero focal length, right P[0,3] not negative, ...)."""

    kind = 'camera_info'


class StampMismatchError(InputError):
    kind = 'stamp_mismatch'


class InstancesInputError(InputError):
    kind = 'instances'
