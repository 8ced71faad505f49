"""The node's parameters: the pipeline options (drisf_ros.options) and the node's own, their
descriptors (ranges, read-only), the checks behind the on-set callback, and the extrinsic they give.

``PARAMETERS`` is what a node with the default profile declares (config/drisf_node.yaml lists it);
``declared_parameters(profile)`` the same with a profile's pipeline values as defaults.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor

from drisf_ros import options
from drisf_ros.ros.config import MAX_INPUT_PIXELS
from msg_adapters.rotation import quaternion_to_matrix

__all__ = ['NODE_PARAMETERS', 'OPTICAL_IN_BODY_QUATERNION', 'PARAMETERS', 'declared_parameters']

# The default camera optical frame in base_link, as a quaternion [qx, qy, qz, qw].
OPTICAL_IN_BODY_QUATERNION = [-0.5, 0.5, -0.5, 0.5]


def _descriptor(description: str, *, read_only: bool = False, fmin: float | None = None, fmax: float | None = None,
                imin: int | None = None, imax: int | None = None, choices: tuple[str, ...] | None = None) -> ParameterDescriptor:
    d = ParameterDescriptor(description=description, read_only=read_only)
    if choices:
        d.additional_constraints = 'one of: ' + ', '.join(choices)
    if fmin is not None:
        d.floating_point_range = [FloatingPointRange(from_value=float(fmin), to_value=float(fmax), step=0.0)]
    if imin is not None:
        d.integer_range = [IntegerRange(from_value=int(imin), to_value=int(imax), step=1)]
    return d


# name -> (default, descriptor kwargs, restart needed). Read-only ones are set at start only.
_RESTART = ' (read-only: set at start, e.g. -p name:=value)'
NODE_PARAMETERS: dict[str, tuple[Any, dict[str, Any]]] = {
    'rate_cap': (0.0, dict(description='process at most this many sets per second of stamp time (0 = no cap)', fmin=0.0, fmax=1000.0)),
    'sync.mode': ('exact', dict(description='input synchronisation: exact (ExactTime) or approximate' + _RESTART, read_only=True, choices=('exact', 'approximate'))),
    'sync.queue_size': (10, dict(description='synchroniser queue per input' + _RESTART, read_only=True, imin=1, imax=1000)),
    'sync.slop': (0.01, dict(description='approximate sync: a set fires when max - min stamp < slop (s)' + _RESTART, read_only=True, fmin=0.0, fmax=10.0)),
    'compressed': (False, dict(description='subscribe to left/image_rect/compressed and right/image_rect/compressed (CompressedImage)' + _RESTART, read_only=True)),
    'instances_timeout': (0.2, dict(description='external instances: wait this long (s) for the mask of a set before processing it without', fmin=0.0, fmax=10.0)),
    'max_pixels': (MAX_INPUT_PIXELS, dict(description='largest accepted input (width x height), checked before allocation' + _RESTART, read_only=True, imin=1, imax=1 << 28)),
    'max_gap': (1.0, dict(description='largest stamp gap (s) between consecutive input sets; a longer pause in the '
                                      'input resets the pair (the node skipping sets it is too slow for never does)',
                          fmin=1e-3, fmax=3600.0)),
    'keep_t0_on_ego_failure': (True, dict(description='after a failed ego solve pair the next set with the same t0 (once)')),
    'frames.camera': ('', dict(description="frame_id of the dense outputs and object motions and the child of /tf_static "
                                           "(sent at start when set); '' = the left image header's (sent with the first set)")),
    'frames.odom': ('odom', dict(description='odometry frame (REP-105)')),
    'frames.base': ('base_link', dict(description='vehicle body frame (REP-105)')),
    'extrinsic.translation': ([0.0, 0.0, 0.0], dict(description='position [x, y, z] (m) of the left camera optical frame in frames.base (/tf_static); a change restarts odometry')),
    'extrinsic.rotation': (list(OPTICAL_IN_BODY_QUATERNION), dict(description='orientation [qx, qy, qz, qw] of the left camera optical frame in frames.base (default: optical -> body axes); a change restarts odometry')),
    'points_stride': (1, dict(description='~/points keeps every n-th row and column', imin=1, imax=64)),
    'torch_threads': (0, dict(description='torch intra-op threads of the worker; 0 = one less than the CPU count (at least 1), '
                              'so the executor keeps a core' + _RESTART, read_only=True, imin=0, imax=1024)),
    'overlap': (True, dict(description="compute the next set's cues while a pair solves (the newest set waiting when "
                                       "the pair's cues are done becomes the next t1); false: one set at a time")),
    'queue_size': (1, dict(description='sets waiting for the worker (the newest are kept)' + _RESTART, read_only=True, imin=1, imax=100)),
    'log_throttle': (5.0, dict(description='at most one warning per kind every this many seconds', fmin=0.0, fmax=3600.0)),
}


def _option_descriptor(option: options.Option) -> dict[str, Any]:
    """Descriptor kwargs of a pipeline option (drisf_ros.options): read-only, with its range."""
    opts: dict[str, Any] = dict(description=option.help + _RESTART, read_only=True, choices=option.choices)
    if option.low is not None and isinstance(option.default, int) and not isinstance(option.default, bool):
        opts.update(imin=int(option.low), imax=int(option.high))
    elif option.low is not None:
        opts.update(fmin=float(option.low), fmax=float(option.high))
    return opts


def declared_parameters(profile: str = 'balanced') -> dict[str, tuple[Any, dict[str, Any]]]:
    """Every parameter the node declares, name -> (default, descriptor kwargs): the pipeline
    options (drisf_ros.options) with ``profile``'s values as defaults, then the node's own."""
    values = options.profile_defaults(profile)
    pipeline = {o.name: (values[o.name], _option_descriptor(o)) for o in options.OPTIONS}
    return pipeline | NODE_PARAMETERS


PARAMETERS = declared_parameters()


def _check_value(name: str, value: Any) -> str | None:
    """Reason a parameter value is refused, or None."""
    if name in options.BY_NAME:
        return options.check(name, value)
    if name == 'sync.mode' and value not in ('exact', 'approximate'):
        return f"sync.mode must be one of exact, approximate; got '{value}'"
    if name == 'extrinsic.translation':
        t = list(value)
        if len(t) != 3 or not all(math.isfinite(x) for x in t):
            return f'extrinsic.translation must be 3 finite values [x, y, z] (m); got {t}'
    if name == 'extrinsic.rotation':
        q = list(value)
        if len(q) != 4 or not all(math.isfinite(x) for x in q) or math.sqrt(sum(x * x for x in q)) < 1e-6:
            return f'extrinsic.rotation must be a quaternion [qx, qy, qz, qw] with a non-zero norm; got {q}'
    if name in ('frames.odom', 'frames.base') and not str(value):
        return f'{name} must not be empty'
    return None


def _extrinsic(translation: list[float], quaternion: list[float]) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = quaternion_to_matrix(quaternion)
    out[:3, 3] = translation
    return out
