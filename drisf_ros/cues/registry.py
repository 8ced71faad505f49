"""Cue providers by name, and the default-provider policy.

Providers are imported lazily, so a heavy or absent dependency (torch weights, a module that is
not written yet) costs nothing until it is asked for. A provider that cannot be built raises
``CueUnavailableError``; the registry never swaps in another one unless the caller names a
``fallback``, and then it logs the swap and the reason on the ``drisf_ros.cues`` logger.

Defaults policy (``best_stereo`` / ``best_flow``): drisf-eval (``prefer_accuracy=True``) uses the
most accurate stereo provider installed (PSM-Net); the node and replay use PSM-Net and RAFT on
CUDA and the fast CPU path (SGBM + DIS) without a GPU. Flow stays DIS on the CPU even when
accuracy is preferred (see ``best_flow``).
"""

from __future__ import annotations

import importlib
import inspect
import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from drisf_ros.cues.base import CueError, CueUnavailableError, FlowProvider, InstanceProvider, MatchProvider, StereoProvider

logger = logging.getLogger('drisf_ros.cues')


@dataclass(frozen=True)
class _Spec:
    module: str
    attr: str

    @property
    def qualname(self) -> str:
        return f'{self.module}.{self.attr}'


# Ordered most accurate first (best_stereo relies on the order).
STEREO: dict[str, _Spec] = {
    'psmnet': _Spec('drisf_ros.cues.psmnet', 'PSMNetStereo'),
    'sgbm': _Spec('drisf_ros.cues.stereo', 'SGBMStereo'),
}
# Ordered most accurate first, like STEREO.
FLOW: dict[str, _Spec] = {
    'raft': _Spec('drisf_ros.cues.raft', 'RAFTFlow'),
    'raft_small': _Spec('drisf_ros.cues.raft', 'RAFTSmallFlow'),
    'dis': _Spec('drisf_ros.cues.flow', 'DISFlow'),
}
# 'none' builds no provider: make_matches returns None.
MATCHES: dict[str, _Spec | None] = {
    'sift': _Spec('drisf_ros.cues.matches', 'SiftMatches'),
    'orb': _Spec('drisf_ros.cues.matches', 'OrbMatches'),
    'none': None,
}
INSTANCES: dict[str, _Spec] = {
    'external': _Spec('drisf_ros.cues.instances', 'ExternalInstances'),
    'none': _Spec('drisf_ros.cues.instances', 'NoInstances'),
    'proposals': _Spec('drisf_ros.cues.proposals', 'MotionProposals'),
}


def _lookup(kind: str, table: Mapping[str, _Spec | None], name: str) -> _Spec | None:
    if name not in table:
        msg = f"unknown {kind} provider '{name}'; choose one of: {', '.join(sorted(table))}"
        raise CueError(msg)
    return table[name]


def _load(kind: str, name: str, spec: _Spec) -> type:
    try:
        module = importlib.import_module(spec.module)
    except ImportError as err:
        msg = f"{kind} provider '{name}' is unavailable: cannot import {spec.qualname} ({err})"
        raise CueUnavailableError(msg) from err
    try:
        return getattr(module, spec.attr)
    except AttributeError as err:
        msg = f"{kind} provider '{name}' is unavailable: {spec.module} has no {spec.attr}"
        raise CueUnavailableError(msg) from err


def _accepts(cls: type, parameter: str) -> bool:
    try:
        params = inspect.signature(cls).parameters
    except (TypeError, ValueError):
        return False
    return parameter in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


def _build(kind: str, table: Mapping[str, _Spec | None], name: str, device: str | None, options: Mapping[str, Any]) -> Any:
    spec = _lookup(kind, table, name)
    if spec is None:
        return None
    cls = _load(kind, name, spec)
    kwargs = dict(options)
    # Learned providers take a device; classic ones run on the CPU and are not given one.
    if device is not None and _accepts(cls, 'device'):
        kwargs['device'] = device
    provider = cls(**kwargs)
    if getattr(provider, 'name', None) != name:
        msg = f"{spec.qualname} reports name {getattr(provider, 'name', None)!r}, registered as '{name}'"
        raise CueError(msg)
    return provider


def _make(
    kind: str,
    table: Mapping[str, _Spec | None],
    name: str,
    device: str | None,
    options: Mapping[str, Any],
    fallback: str | None,
    fallback_options: Mapping[str, Any] | None,
) -> Any:
    # Unknown names are configuration errors: report them before building anything.
    _lookup(kind, table, name)
    if fallback is not None:
        _lookup(kind, table, fallback)
        if fallback == name:
            msg = f"{kind} provider '{name}' names itself as its fallback"
            raise CueError(msg)
    try:
        return _build(kind, table, name, device, options)
    except CueUnavailableError as err:
        if fallback is None:
            raise
        logger.warning("%s provider '%s' is unavailable, falling back to '%s' as configured: %s", kind, name, fallback, err)
        try:
            return _build(kind, table, fallback, device, fallback_options or {})
        except CueUnavailableError as fallback_err:
            msg = f"{kind} provider '{name}' is unavailable ({err}), and so is its fallback '{fallback}' ({fallback_err})"
            raise CueUnavailableError(msg) from fallback_err


def make_stereo(
    name: str,
    *,
    device: str | None = None,
    fallback: str | None = None,
    fallback_options: Mapping[str, Any] | None = None,
    **options: Any,
) -> StereoProvider:
    """Build the stereo provider ``name`` ('psmnet', 'sgbm') with ``options``.

    ``device`` ('cpu', 'cuda', 'cuda:1') goes to providers that take one. Without ``fallback``
    a ``CueUnavailableError`` propagates; with it, the swap is logged and ``fallback`` is built
    with ``fallback_options``. Only construction-time unavailability falls back.
    """
    return _make('stereo', STEREO, name, device, options, fallback, fallback_options)


def make_flow(
    name: str,
    *,
    device: str | None = None,
    fallback: str | None = None,
    fallback_options: Mapping[str, Any] | None = None,
    **options: Any,
) -> FlowProvider:
    """Build the flow provider ``name`` ('raft', 'raft_small', 'dis'); ``device`` and ``fallback`` as in ``make_stereo``."""
    return _make('flow', FLOW, name, device, options, fallback, fallback_options)


def make_matches(
    name: str,
    *,
    device: str | None = None,
    fallback: str | None = None,
    fallback_options: Mapping[str, Any] | None = None,
    **options: Any,
) -> MatchProvider | None:
    """Build the sparse-match provider ``name`` ('sift', 'orb'), or None for 'none'."""
    return _make('matches', MATCHES, name, device, options, fallback, fallback_options)


def make_instances(
    name: str,
    *,
    device: str | None = None,
    fallback: str | None = None,
    fallback_options: Mapping[str, Any] | None = None,
    **options: Any,
) -> InstanceProvider:
    """Build the instance provider ``name`` ('external', 'none', 'proposals')."""
    return _make('instances', INSTANCES, name, device, options, fallback, fallback_options)


def _is_cuda(device: str) -> bool:
    kind = device.split(':', 1)[0]
    if kind not in ('cpu', 'cuda'):
        msg = f"device must be 'cpu', 'cuda' or 'cuda:N', got '{device}'"
        raise CueError(msg)
    return kind == 'cuda'


def _unavailable_reason(kind: str, table: Mapping[str, _Spec | None], name: str, device: str) -> str | None:
    """None when provider ``name`` can be built with its defaults on ``device``, else why not."""
    try:
        _build(kind, table, name, device, {})
    except CueUnavailableError as err:
        return str(err)
    return None


def available_stereo(device: str) -> list[str]:
    """Stereo providers that can be built with default options on ``device``, most accurate first.

    Probing builds each provider once (PSM-Net loads its weights).
    """
    _is_cuda(device)
    return [name for name in STEREO if _unavailable_reason('stereo', STEREO, name, device) is None]


def best_stereo(device: str, prefer_accuracy: bool) -> str:
    """The default stereo provider for ``device`` ('cpu', 'cuda[:N]').

    ``prefer_accuracy`` (drisf-eval): the most accurate installed provider, whatever it costs.
    Otherwise (node, replay): PSM-Net on CUDA, SGBM on the CPU. When the preferred provider
    cannot be built, the next one is chosen and a warning gives the reason.
    """
    cuda = _is_cuda(device)
    if not (prefer_accuracy or cuda):
        logger.info("stereo: 'sgbm' (fast CPU path on %s)", device)
        return 'sgbm'
    reasons = []
    for name in STEREO:
        reason = _unavailable_reason('stereo', STEREO, name, device)
        if reason is None:
            if reasons:
                logger.warning("stereo: using '%s' on %s; more accurate providers are unavailable: %s", name, device, '; '.join(reasons))
            else:
                logger.info("stereo: '%s' on %s", name, device)
            return name
        reasons.append(reason)
    msg = f"no stereo provider can be built on {device}: {'; '.join(reasons)}"
    raise CueUnavailableError(msg)


def best_flow(device: str, prefer_accuracy: bool) -> str:
    """The default flow provider for ``device``: RAFT (KITTI weights) on CUDA, DIS on the CPU.

    On CUDA, when RAFT cannot be built, a warning gives the reason and DIS is chosen. On the CPU
    DIS is chosen even with ``prefer_accuracy``: RAFT takes tens of seconds per KITTI pair there,
    and drisf-eval keeps DIS as its explicit default anyway, because the RAFT 'kitti' weights
    were fine-tuned on the KITTI 2015 training frames it scores.
    """
    if not _is_cuda(device):
        logger.info("flow: 'dis' (CPU path on %s; 'raft' is the CUDA default)", device)
        return 'dis'
    reason = _unavailable_reason('flow', FLOW, 'raft', device)
    if reason is None:
        logger.info("flow: 'raft' on %s", device)
        return 'raft'
    logger.warning("flow: using 'dis' on %s; 'raft' is unavailable: %s", device, reason)
    return 'dis'
