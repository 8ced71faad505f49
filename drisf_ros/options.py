"""The pipeline's options, defined once for the node, the replay, the evaluation and the benchmarks.

Each :class:`Option` is one setting of :class:`~drisf_ros.pipeline.PipelineConfig`: its name
(the node parameter, e.g. ``solver.max_iterations``), default, range or choices and help; the
command-line spelling is derived from the name (``--solver-max-iterations``) and older
spellings stay as aliases (``--gn-iterations``, ``--solver-iterations``, ``--scale``, ...).

    add_arguments(parser)                       # every option on an argparse parser or group
    values = given_values(args)                 # only what the command line set
    config = pipeline_config(resolve(values))   # profile, then explicit values, over the defaults

Profiles (``profile``: ``fast``, ``balanced`` (default), ``accurate``) set cues and solver
budget together; explicit values override them; every profile processes at scale 1.0
(``processing_scale`` stays separate). ``balanced`` is the default configuration.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

__all__ = ['Option', 'OPTIONS', 'PROFILES', 'add_arguments', 'check', 'given_values', 'pipeline_config', 'resolve']

STEREO_CHOICES = ('auto', 'psmnet', 'sgbm')
FLOW_CHOICES = ('auto', 'dis', 'raft', 'raft_small')
MATCH_CHOICES = ('none', 'sift', 'orb')
INSTANCE_CHOICES = ('proposals', 'external', 'none')
# drisf_ros.core.fused.KERNELS (spelled out: reading the options imports no torch).
KERNEL_CHOICES = ('auto', 'fused', 'eager')
# SceneFlowPipeline's cue_worker values (pipeline.py takes them from here).
CUE_WORKER_CHOICES = ('auto', 'process', 'thread')
PROFILE_CHOICES = ('fast', 'balanced', 'accurate')


@dataclass(frozen=True)
class Option:
    """One pipeline setting. ``low``/``high``: inclusive range of a number; ``zero_means``: what 0
    stands for where 0 switches a feature off (shown in the help)."""

    name: str
    default: Any
    help: str
    choices: tuple[str, ...] | None = None
    low: float | None = None
    high: float | None = None
    aliases: tuple[str, ...] = ()

    @property
    def flag(self) -> str:
        return '--' + self.name.replace('.', '-').replace('_', '-')

    @property
    def dest(self) -> str:
        return self.name.replace('.', '_')


OPTIONS: tuple[Option, ...] = (
    Option('profile', 'balanced', 'cues and solver budget together: fast, balanced (the default configuration) or accurate; '
           'explicit options override it', choices=PROFILE_CHOICES),
    Option('stereo', 'auto', 'stereo cue provider; auto = psmnet on CUDA (or with prefer_accuracy), sgbm on CPU',
           choices=STEREO_CHOICES),
    Option('flow', 'dis', 'optical-flow provider; auto = raft on CUDA, dis on CPU', choices=FLOW_CHOICES),
    Option('matches', 'none', 'sparse match provider', choices=MATCH_CHOICES),
    Option('instances', 'proposals', 'instance provider; external takes masks from the input', choices=INSTANCE_CHOICES),
    Option('proposals.ransac_restarts', 5, "the proposals' RANSAC restarts (their ego motion and each candidate's)",
           low=1, high=100),
    Option('prefer_accuracy', False, 'auto stereo picks psmnet even on CPU (slow)'),
    Option('device', 'auto', 'torch device: auto, cpu, cuda or cuda:N'),
    Option('dtype', 'float32', 'solver precision', choices=('float32', 'float64')),
    Option('processing_scale', 1.0, 'resize the images by this factor before processing (CPU-only vehicles: 0.5)',
           low=0.05, high=1.0, aliases=('--scale',)),
    Option('cue_worker', 'auto', "where the next pair's cues compute while a pair solves: process (its own "
           'interpreter: both cores really work), thread, or auto (process on the CPU, thread on CUDA)',
           choices=CUE_WORKER_CHOICES),
    Option('motion_prior', True, 'a pair that skipped sets (a node slower than its input) starts its flow search from '
           "the static world's flow under a constant-velocity ego prediction (DIS)"),
    Option('sparse_ego', True, 'a pair that skipped sets also measures its ego motion from SIFT matches and the t0 '
           "depth (PnP): the flow search and the background's solve start from it, and it is the ego motion where the "
           'dense solve fails'),
    Option('sparse_ego_scale', 1.0, "the sparse ego motion's SIFT keypoints are detected on the images scaled by this "
           '(the fast profile: 0.5, about a quarter of the cost; longer spans then lose accuracy)', low=0.1, high=1.0),
    Option('stereo_lr_check', True, "SGBM's left-right consistency check (off: ~40 % faster, slightly more outliers)"),
    Option('flow_preset', '', "DIS preset: ultrafast, fast or medium ('' = the provider's default, medium)",
           choices=('', 'ultrafast', 'fast', 'medium')),
    Option('solver.max_iterations', 50, 'Gauss-Newton steps per instance', low=1, high=1000,
           aliases=('--gn-iterations', '--solver-iterations')),
    Option('solver.extrapolate', True, 'extrapolate the slow IRLS crawl (SQUAREM); false = plain IRLS as in the paper'),
    Option('solver.continuation', 0.0, 'start the IRLS at this Charbonnier epsilon, /10 per stage down to 1e-5 '
           '(e.g. 0.01; 0 = off); helps large inter-frame motion', low=0.0, high=1.0, aliases=('--continuation',)),
    Option('solver.kernel', 'auto', 'energies and RANSAC passes: auto (compiled CPU kernel where it serves, else '
           'eager torch), fused or eager', choices=KERNEL_CHOICES),
    Option('solver.background_points', 0, "the background's points for RANSAC and Gauss-Newton, at most about this "
           'many on a regular pixel grid (0 = all)', low=0, high=100_000_000),
    Option('solver.foreground_weights', [1.0, 1.0, 1.0], 'energy weights [photometric, rigid, flow] of objects'),
    Option('solver.background_weights', [1.0, 0.0, 0.0], 'energy weights [photometric, rigid, flow] of the background'),
    Option('solver.occlusion_threshold', 30.0, 'occlusion test threshold (px)', low=0.0, high=10000.0),
    Option('solver.covariance_block_px', 64.0, 'the reported covariance treats the errors of the pixels in one image '
           'block of this side (px at 1242 px width) as correlated (cluster-robust sandwich; 0 = every pixel independent)',
           low=0.0, high=10000.0),
    Option('solver.max_rotation_sigma_deg', 10.0, 'report an instance degenerate when its rotation standard '
           'deviation exceeds this (deg; 0 = no such test)', low=0.0, high=180.0),
    Option('solver.min_points', 50, 'fewest usable points to solve an instance', low=3, high=10_000_000),
    Option('solver.ransac_restarts', 5, 'RANSAC restarts per instance', low=1, high=100, aliases=('--ransac-restarts',)),
    Option('solver.ransac_hypotheses', 128, 'RANSAC hypotheses per restart', low=1, high=100_000),
)
BY_NAME = {o.name: o for o in OPTIONS}

# What each profile changes from the defaults (docs/results.md, "Profiles" and "Continuation in
# the fast profile" / "... in the balanced profile", has the measurements). The fast and balanced
# profiles' 20 Gauss-Newton steps start at Charbonnier epsilon 0.01 (continuation,
# gauss_newton.py): plain IRLS crawls on the photometric background (fast, 20 plain steps: s1
# per-pair error 1.58 cm, 0.060 deg; 20 continued: 1.19 cm, 0.039 deg), and 20 continued steps
# do what the balanced profile's 50 plain ones did, in ~130 ms less a pair.
PROFILES: dict[str, dict[str, Any]] = {
    'balanced': {'solver.background_points': 40_000, 'solver.max_iterations': 20, 'solver.continuation': 0.01},
    'fast': {'stereo': 'sgbm', 'stereo_lr_check': False, 'flow': 'dis', 'flow_preset': 'fast', 'solver.background_points': 10_000,
             'solver.max_iterations': 20, 'solver.ransac_restarts': 2, 'proposals.ransac_restarts': 2, 'solver.continuation': 0.01,
             'sparse_ego_scale': 0.5},
    'accurate': {'prefer_accuracy': True, 'flow': 'raft'},
}


def check(name: str, value: Any) -> str | None:
    """The reason ``value`` is refused for option ``name``, or None."""
    option = BY_NAME[name]
    if option.choices is not None and value not in option.choices:
        return f"{name} must be one of {', '.join(repr(c) for c in option.choices)}; got {value!r}"
    if name == 'device' and not (value in ('auto', 'cpu', 'cuda') or (str(value).startswith('cuda:') and str(value)[5:].isdigit())):
        return f"device must be auto, cpu, cuda or cuda:N; got '{value}'"
    if name in ('solver.foreground_weights', 'solver.background_weights'):
        w = [float(x) for x in value]
        if len(w) != 3 or not all(math.isfinite(x) and x >= 0 for x in w) or not any(x > 0 for x in w):
            return f'{name} must be 3 finite non-negative weights [photometric, rigid, flow], not all zero; got {w}'
    if option.low is not None and option.high is not None:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            return f'{name} must be a number in [{option.low:g}, {option.high:g}]; got {value!r}'
        if not option.low <= value <= option.high:
            return f'{name} must be in [{option.low:g}, {option.high:g}]; got {value:g}'
    return None


def resolve(given: Mapping[str, Any]) -> dict[str, Any]:
    """Every option's value: the defaults, then the profile's (``given['profile']``), then ``given``.
    Raises ValueError with the reason for an unknown option or a refused value."""
    unknown = sorted(set(given) - set(BY_NAME))
    if unknown:
        msg = f"unknown option(s): {', '.join(unknown)}"
        raise ValueError(msg)
    profile = given.get('profile', BY_NAME['profile'].default)
    reason = check('profile', profile)
    if reason:
        raise ValueError(reason)
    values = {o.name: o.default for o in OPTIONS} | PROFILES[profile] | dict(given)
    for name, value in values.items():
        reason = check(name, value)
        if reason:
            msg = f'{reason} (command line: {BY_NAME[name].flag})'
            raise ValueError(msg)
    return values


def profile_defaults(profile: str) -> dict[str, Any]:
    """Every option's value under ``profile`` (the node declares its parameters with these)."""
    return resolve({'profile': profile})


def pipeline_config(values: Mapping[str, Any], *, torch_threads: int | None = None) -> Any:
    """A PipelineConfig from resolved option values (see :func:`resolve`)."""
    from drisf_ros.core.solver import SolverConfig
    from drisf_ros.core.sparse_ego import SparseEgoConfig
    from drisf_ros.pipeline import PipelineConfig

    v = values
    base = SolverConfig()
    solver = replace(
        base,
        foreground_weights=tuple(float(x) for x in v['solver.foreground_weights']),
        background_weights=tuple(float(x) for x in v['solver.background_weights']),
        occlusion_threshold=float(v['solver.occlusion_threshold']),
        min_points=int(v['solver.min_points']),
        background_points=int(v['solver.background_points']) or None,
        ransac=replace(base.ransac, restarts=int(v['solver.ransac_restarts']), hypotheses=int(v['solver.ransac_hypotheses']),
                       kernel=v['solver.kernel']),
        gauss_newton=replace(base.gauss_newton, max_iterations=int(v['solver.max_iterations']),
                             extrapolate=bool(v['solver.extrapolate']), continuation=float(v['solver.continuation']) or None,
                             kernel=v['solver.kernel'], max_rotation_sigma_deg=float(v['solver.max_rotation_sigma_deg']) or None,
                             covariance_block_px=float(v['solver.covariance_block_px'])),
    )
    flow_options = {'preset': v['flow_preset']} if v['flow_preset'] and v['flow'] in ('dis', 'auto') else {}
    stereo_options = {'lr_check': False} if v['stereo'] == 'sgbm' and not v['stereo_lr_check'] else {}
    instances_options = {'ransac_restarts': int(v['proposals.ransac_restarts'])} if v['instances'] == 'proposals' else {}
    return PipelineConfig(
        stereo=v['stereo'], flow=v['flow'], matches=v['matches'], instances=v['instances'],
        prefer_accuracy=bool(v['prefer_accuracy']), device=v['device'], dtype=v['dtype'],
        processing_scale=float(v['processing_scale']), stereo_options=stereo_options, flow_options=flow_options,
        instances_options=instances_options,
        torch_threads=torch_threads, solver=solver, cue_worker=v['cue_worker'], motion_prior=bool(v['motion_prior']),
        sparse_ego=SparseEgoConfig(enabled=bool(v['sparse_ego']), feature_scale=float(v['sparse_ego_scale'])),
    )


def _parse_bool(text: str) -> bool:
    if text.lower() in ('1', 'true', 'yes', 'on'):
        return True
    if text.lower() in ('0', 'false', 'no', 'off'):
        return False
    msg = f"expected true or false; got '{text}'"
    raise argparse.ArgumentTypeError(msg)


def add_arguments(parser: Any, *, skip: tuple[str, ...] = ()) -> None:
    """Every option (but ``skip``) as ``--flag`` (and its aliases) on an argparse parser or group;
    nothing is set unless given (``argparse.SUPPRESS``), so profiles apply under explicit values."""
    balanced = profile_defaults('balanced')
    for o in OPTIONS:
        if o.name in skip:
            continue
        others = [f'{p} {v[o.name]}' for p, v in PROFILES.items() if p != 'balanced' and o.name in v]
        shown = f"default: {balanced[o.name]!r}" + (f"; profile {', '.join(others)}" if others else '')
        # argparse %-formats help texts: a literal '%' must be doubled.
        text = f'{o.help} ({shown})'.replace('%', '%%')
        kwargs: dict[str, Any] = {'dest': o.dest, 'default': argparse.SUPPRESS, 'help': text}
        if isinstance(o.default, bool):
            # '--prefer-accuracy' alone means true; '--solver-extrapolate false' turns one off.
            kwargs.update(type=_parse_bool, nargs='?', const=True, metavar='BOOL')
        elif isinstance(o.default, list):
            kwargs.update(type=float, nargs=len(o.default), metavar='W')
        elif isinstance(o.default, (int, float)):
            kwargs.update(type=type(o.default), metavar='N' if isinstance(o.default, int) else 'X')
        if o.choices is not None:
            kwargs['choices'] = o.choices
        parser.add_argument(o.flag, *o.aliases, **kwargs)


def given_values(args: argparse.Namespace) -> dict[str, Any]:
    """The options the command line set, by option name."""
    return {o.name: getattr(args, o.dest) for o in OPTIONS if hasattr(args, o.dest)}
