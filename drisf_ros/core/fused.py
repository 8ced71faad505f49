"""The compiled CPU kernels behind ``EnergyEvaluator`` (when no gradient is recorded) and RANSAC.

``fused_energies.c`` computes the same sums as the eager torch code in ``energies.py``, but in
one pass per chunk with every per-point quantity in registers (the eager version streams ~60
full-size intermediate tensors through memory per evaluation; on a 2-core CPU that, not
arithmetic, is its cost). It is plain C99 with no Python or torch headers, compiled on first use
with the system C compiler (``$CC``, default ``cc``; a ROS 2 machine has one) into a per-user
cache and called through ctypes. Chunks are split, by work, among the threads of torch's own
OpenMP pool (the kernel links libgomp, which resolves to the copy torch has loaded).
``fused_ransac.c`` does the same for RANSAC's hypothesis scoring and refinement passes, its
minimal fits and refit rotations (``ransac.py``), which are not differentiated and use it
whenever it serves, and
``fused_problem.c`` for ``problem.smooth_disparity`` (when no gradient is recorded),
``fused_compose.c`` for ``compose.dense_scene_flow`` (likewise), ``fused_residuals.c`` for the
proposals' ego-motion residuals, ``fused_gn.c`` for the per-instance control of the Gauss-Newton
loop (the damped step, the SQUAREM jump, acceptance and damping: ``GaussNewtonControl``) where
the energies run in the kernel,
``fused_pictures.c`` for the flow and scene-flow pictures of ``viz/colour.py``,
``fused_layout.c`` for the per-pixel and per-point passes of ``problem.build_problem`` (dense
pixels), ``ransac.ransac``, ``ransac.occlusion_mask``, ``geometry.backproject``,
``compose.sample_disparity``, the proposals' same-as-ego test, the ground plane of ``geometry``,
``assign``'s motion costs, ``scene``'s raw flow without depth and the energy kernel's interleaved image, ``fused_cloud.c`` for the point cloud of ``ros/outputs.py`` and
``fused_prior.c`` for the static-world flow of ``motion_prior.py`` (float32, no gradient; these
last give the eager or numpy results to the bit), and ``fused_sgbm.c`` for OpenCV's three-way
semi-global matching in ``cues/stereo.py`` (OpenCV's disparities to the bit, on 32 or 16 lanes where
OpenCV's wheels use 8), its speckle filter and the step to float disparities (OpenCV's and numpy's to
the bit), and ``fused_flow.c`` for the forward-backward check of ``cues/flow.py``, its sample of
the backward flow as OpenCV's remap makes it (numpy's mask to the bit).

Kernels: ``'auto'`` (default) uses it when it is available, the problem is on the CPU in
float32/float64 and no gradient is recorded, and falls back to eager torch otherwise (with one
warning saying why, when the compiler is missing or fails); ``'fused'`` raises instead of falling
back; ``'eager'`` never uses it. The environment variable ``DRISF_KERNEL`` overrides ``'auto'``
(e.g. ``DRISF_KERNEL=eager``); ``DRISF_KERNEL_CACHE`` moves the cache (default
``$XDG_CACHE_HOME/drisf_ros`` or ``~/.cache/drisf_ros``), where each new build deletes the
builds older than 30 days.
"""

from __future__ import annotations

import copy
import ctypes
import hashlib
import math
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import time
import warnings
from pathlib import Path

import torch

from drisf_ros.core.geometry import MIN_DEPTH
from drisf_ros.core import problem as _problem  # a module import: problem.py imports this one

KERNELS = ('auto', 'fused', 'eager')
SOURCES = [Path(__file__).with_name(name) for name in ('fused_energies.c', 'fused_ransac.c', 'fused_problem.c', 'fused_compose.c',
                                                       'fused_residuals.c', 'fused_pictures.c', 'fused_gn.c',
                                                       'fused_layout.c', 'fused_cloud.c', 'fused_prior.c', 'fused_sgbm.c',
                                                       'fused_flow.c')]
# Sources whose arithmetic must follow IEEE rules exactly (each gives eager torch's or numpy's
# results to the bit, NaN and infinities included): compiled without -ffast-math. Their
# "#pragma GCC optimize" lines cannot undo it alone: gcc folds isfinite and negated comparisons
# under the command line's no-NaN assumption before the pragma applies, so a NaN passed as
# finite (and an index computed from it could read outside an image). Multiply-adds stay
# contracted as -ffast-math had them, where a file does not turn that off itself, and no errno
# is set (sqrtf then vectorises; no value changes).
IEEE_SOURCES = frozenset({'fused_cloud.c', 'fused_compose.c', 'fused_flow.c', 'fused_layout.c', 'fused_pictures.c',
                          'fused_prior.c', 'fused_residuals.c'})
ABI_VERSION = 26
# 256-bit vectors where gcc's tuning would pick 128 (x86 only: other targets reject the flag).
_X86 = platform.machine().lower() in ('x86_64', 'amd64', 'i686', 'i386')
FLAGS = ['-O3', '-march=native', *(['-mprefer-vector-width=256'] if _X86 else []), '-ffast-math', '-fopenmp', '-fPIC',
         '-shared', '-std=c99']
# Row layout of the kernel's per-chunk output (fused_energies.c).
OUT_PLAIN, OUT_COV = 28, 72
# Entry (i, j) of a 6 x 6 symmetric matrix in its row-major upper triangle of 21.
_FULL_FROM_UPPER = torch.tensor([[i * 6 - i * (i - 1) // 2 + (j - i) if j >= i else j * 6 - j * (j - 1) // 2 + (i - j)
                                  for j in range(6)] for i in range(6)]).reshape(36)


class KernelUnavailable(RuntimeError):
    """The compiled kernel cannot be built or loaded here (the message says why)."""


class _Problem(ctypes.Structure):
    _fields_ = [
        ('n_chunks', ctypes.c_int64), ('chunk', ctypes.c_int64),
        ('width', ctypes.c_int64), ('height', ctypes.c_int64),
        ('fx', ctypes.c_double), ('fy', ctypes.c_double), ('cx', ctypes.c_double), ('cy', ctypes.c_double),
        ('alpha', ctypes.c_double), ('eps2', ctypes.c_double), ('min_depth', ctypes.c_double),
        ('motion', ctypes.c_void_p), ('points0', ctypes.c_void_p), ('term_row', ctypes.c_void_p),
        ('photo_scale', ctypes.c_void_p), ('intensity0', ctypes.c_void_p), ('image1', ctypes.c_void_p),
        ('rigid_scale', ctypes.c_void_p), ('points1', ctypes.c_void_p),
        ('flow_scale', ctypes.c_void_p), ('neg_target_u', ctypes.c_void_p), ('neg_target_v', ctypes.c_void_p),
        ('floor', ctypes.c_void_p), ('pixel_scores', ctypes.c_void_p),
    ]


# GNState's arrays (fused_gn.c), in its order: each is the GaussNewtonControl tensor of that name.
_GN_ARRAYS = ('motion', 'energy', 'hess', 'grad', 'damping', 'older', 'newer', 'in_a_row', 'iterations', 'running',
              'solve_failed', 'candidate', 'delta', 'good', 'jump', 'accept')


class _GNState(ctypes.Structure):
    _fields_ = [
        ('n', ctypes.c_int64),
        ('epsilon', ctypes.c_double), ('max_extrapolation', ctypes.c_double), ('damping0', ctypes.c_double),
        ('rejected_damping', ctypes.c_double), ('max_damping', ctypes.c_double), ('plateau', ctypes.c_double),
        ('extrapolate', ctypes.c_int64), ('fixed_iterations', ctypes.c_int64),
        *((name, ctypes.c_void_p) for name in _GN_ARRAYS),
    ]


def resolve_kernel(kernel: str) -> str:
    """The kernel setting in effect: ``DRISF_KERNEL`` replaces 'auto'."""
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {', '.join(KERNELS)}, not {kernel!r}")
    if kernel == 'auto':
        env = os.environ.get('DRISF_KERNEL', '').strip() or 'auto'
        if env not in KERNELS:
            raise ValueError(f"DRISF_KERNEL must be one of {', '.join(KERNELS)}, not {env!r}")
        return env
    return kernel


def cache_dir() -> Path:
    if os.environ.get('DRISF_KERNEL_CACHE'):
        return Path(os.environ['DRISF_KERNEL_CACHE'])
    base = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache')
    return Path(base) / 'drisf_ros'


def _machine_identity() -> str:
    """What -march=native depends on: a cached build is only reused on the same kind of CPU."""
    ident = [platform.machine()]
    try:
        with open('/proc/cpuinfo') as fh:
            for line in fh:
                if line.startswith(('model name', 'flags')):
                    ident.append(line.strip())
                if len(ident) >= 3:
                    break
    except OSError:
        pass
    return '\n'.join(ident)


def flags_for(path: Path, double: bool = False) -> list[str]:
    """The compiler flags of one kernel source (FLAGS, and -DDRISF_DOUBLE for the float64 build)."""
    flags = FLAGS + (['-DDRISF_DOUBLE'] if double else [])
    if path.name in IEEE_SOURCES:
        flags = [f for f in flags if f != '-ffast-math'] + ['-ffp-contract=fast', '-fno-math-errno']
    return flags


def _compile(compiler: str, double: bool) -> Path:
    source = b'\0'.join(path.read_bytes() for path in SOURCES)
    flag_sets = [flags_for(path, double) for path in SOURCES]
    version = subprocess.run([compiler, '--version'], capture_output=True, text=True, timeout=30).stdout
    key = hashlib.sha256(b'\0'.join([source, ' | '.join(' '.join(f) for f in flag_sets).encode(), version.encode(),
                                     _machine_identity().encode()]))
    name = f"fused_energies_{'f64' if double else 'f32'}_{key.hexdigest()[:16]}.so"
    target = cache_dir() / name
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    # Build next to the target and rename: concurrent first uses never load a half-written file.
    fd, tmp = tempfile.mkstemp(suffix='.so', dir=target.parent)
    os.close(fd)
    objects = tempfile.mkdtemp(dir=target.parent)
    try:
        # One object per source (each with its own flags), then one library.
        steps = [[compiler, *[f for f in flags if f != '-shared'], '-c', '-o', os.path.join(objects, f'{k}.o'), str(path)]
                 for k, (path, flags) in enumerate(zip(SOURCES, flag_sets))]
        steps.append([compiler, '-shared', '-fopenmp', '-o', tmp, *(os.path.join(objects, f'{k}.o') for k in range(len(SOURCES))),
                      '-lm'])
        for cmd in steps:
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
            if done.returncode != 0:
                names = ' + '.join(path.name for path in SOURCES)
                raise KernelUnavailable(f"compiling {names} failed ({' '.join(cmd)}):\n{done.stderr.strip()}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
        shutil.rmtree(objects, ignore_errors=True)
    _prune(target)
    return target


# A new build removes the builds made more than this long ago (other source versions, compilers
# or CPUs); one still in use elsewhere is simply rebuilt there on its next start.
PRUNE_AFTER_S = 30 * 24 * 3600


def _prune(keep: Path) -> None:
    now = time.time()
    for old in keep.parent.glob('fused_energies_*.so'):
        try:
            if old != keep and now - old.stat().st_mtime > PRUNE_AFTER_S:
                old.unlink()
        except OSError:
            pass  # another process pruned it, or the cache is shared read-only: not our business


_libraries: dict[bool, ctypes.CDLL | KernelUnavailable] = {}
_lock = threading.Lock()


def library(double: bool = False) -> ctypes.CDLL:
    """The loaded kernel for float64 (``double``) or float32, built on first use.

    Raises KernelUnavailable with the reason (no compiler, compile error, unwritable cache).
    """
    with _lock:
        got = _libraries.get(double)
        if got is None:
            try:
                got = _load(double)
            except KernelUnavailable as err:
                got = err
            except (OSError, subprocess.SubprocessError) as err:
                got = KernelUnavailable(f'building the fused energy kernel failed: {err}')
            _libraries[double] = got
    if isinstance(got, KernelUnavailable):
        raise got
    return got


def _load(double: bool) -> ctypes.CDLL:
    compiler = os.environ.get('CC', 'cc')
    if shutil.which(compiler) is None:
        raise KernelUnavailable(f'no C compiler {compiler!r} on PATH (set CC, or install gcc)')
    lib = ctypes.CDLL(str(_compile(compiler, double)))
    if lib.drisf_abi_version() != ABI_VERSION:
        raise KernelUnavailable('the cached kernel is from another version; clear ' + str(cache_dir()))
    for fn in (lib.drisf_sums, lib.drisf_statistics, lib.drisf_covariance_sums):
        fn.argtypes = [ctypes.POINTER(_Problem), ctypes.c_void_p, ctypes.c_int, ctypes.c_void_p]
        fn.restype = ctypes.c_int
    i64, ptr, cint = ctypes.c_int64, ctypes.c_void_p, ctypes.c_int
    lib.drisf_ransac_score.argtypes = [i64, i64, i64, ptr, ptr, ptr, ptr, ptr, ptr, cint]
    lib.drisf_ransac_refine.argtypes = [i64, i64, i64, ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, ptr, cint]
    lib.drisf_rigid_fit3.argtypes = [i64, ptr, ptr, ptr, ptr, cint]
    lib.drisf_smooth_disparity.argtypes = [i64, i64, ptr, ptr, ptr, i64, ctypes.c_double, ptr, cint]
    lib.drisf_smooth_disparity.restype = cint
    dbl = ctypes.c_double
    lib.drisf_dense_compose.argtypes = [i64, i64, ptr, ptr, ptr, ptr, ptr, ptr, dbl, dbl, dbl, dbl, dbl, dbl,
                                        ptr, ptr, ptr, ptr, ptr, ptr, cint]
    lib.drisf_dense_compose.restype = None
    lib.drisf_ego_residuals.argtypes = [i64, i64, ptr, ptr, ptr, ptr, ptr, ptr, dbl, dbl, dbl, dbl, dbl, dbl, ptr, ptr, cint]
    lib.drisf_ego_residuals.restype = None
    lib.drisf_gather_pixels.argtypes = [i64, i64, i64, *[ptr] * 8, *[dbl] * 7, *[ptr] * 8, cint]
    lib.drisf_gather_pixels.restype = cint
    lib.drisf_ransac_layout.argtypes = [i64, i64, ptr, ptr, cint, *[ptr] * 3, *[dbl] * 5, *[ptr] * 7, cint]
    lib.drisf_ransac_layout.restype = None
    lib.drisf_ransac_centres.argtypes = [i64, i64, ptr, ptr, cint, ptr, ptr, i64, ptr, ptr]
    lib.drisf_ransac_centres.restype = None
    lib.drisf_sample_disparity.argtypes = [i64, i64, i64, ptr, ptr, ptr, ptr, ptr, cint]
    lib.drisf_sample_disparity.restype = None
    lib.drisf_motion_disagreement.argtypes = [i64, ptr, ptr, ptr, ptr, dbl, dbl, dbl, ptr]
    lib.drisf_motion_disagreement.restype = i64
    lib.drisf_static_apart.argtypes = [i64, ptr, ptr, ptr, *[dbl] * 7, ptr, ptr, ptr, ptr]
    lib.drisf_static_apart.restype = i64
    lib.drisf_rigid_fit3_lanes.argtypes = lib.drisf_rigid_fit3.argtypes
    lib.drisf_rigid_fit3_lanes.restype = cint
    lib.drisf_plane_counts.argtypes = [i64, i64, ptr, ptr, ptr, dbl, ptr]
    lib.drisf_plane_counts.restype = None
    lib.drisf_plane_band.argtypes = [i64, ptr, ptr, ptr, dbl, dbl, ptr, cint]
    lib.drisf_plane_band.restype = None
    lib.drisf_motion_costs.argtypes = [i64, i64, i64, *[ptr] * 11, *[dbl] * 12, ptr, cint]
    lib.drisf_motion_costs.restype = None
    lib.drisf_raw_without_depth.argtypes = [i64, ptr, ptr, ptr, ptr, ptr, cint]
    lib.drisf_raw_without_depth.restype = None
    lib.drisf_rotation_from_covariance.argtypes = [i64, ptr, ptr, cint]
    lib.drisf_rotation_from_covariance.restype = cint
    lib.drisf_backproject.argtypes = [i64, ptr, ptr, ptr, *[dbl] * 6, ptr, ptr, cint]
    lib.drisf_backproject.restype = None
    lib.drisf_select_pixels.argtypes = [i64, ptr, ptr, ptr, ptr, i64, i64, ptr, i64, ptr, ptr, ptr, ptr]
    lib.drisf_select_pixels.restype = None
    lib.drisf_interleave_image.argtypes = [i64, ptr, dbl, dbl, ptr, cint]
    lib.drisf_interleave_image.restype = None
    lib.drisf_occlusion_mask.argtypes = [i64, i64, ptr, ptr, ptr, dbl, ptr, cint]
    lib.drisf_occlusion_mask.restype = None
    lib.drisf_static_flow.argtypes = [i64, i64, ptr, ptr, ptr, ptr, *[dbl] * 5, ptr, cint]
    lib.drisf_static_flow.restype = None
    lib.drisf_flow_targets.argtypes = [i64, i64, ptr, ptr, ptr, ptr, cint]
    lib.drisf_flow_targets.restype = None
    lib.drisf_ego_samples.argtypes = [i64, i64, ptr, ptr, ptr, ptr, i64, ptr, ptr]
    lib.drisf_ego_samples.restype = i64
    lib.drisf_road_band.argtypes = [i64, i64, ptr, ptr, ptr, ptr, *[dbl] * 4, ptr, cint]
    lib.drisf_road_band.restype = None
    lib.drisf_forward_backward.argtypes = [i64, i64, ptr, ptr, dbl, ptr, cint]
    lib.drisf_forward_backward.restype = None
    lib.drisf_sgbm_3way.argtypes = [i64, i64, ptr, ptr, *[cint] * 8, ptr, cint]
    lib.drisf_sgbm_3way.restype = lib.drisf_sgbm_lanes.restype = cint
    lib.drisf_sgbm_lanes.argtypes = []
    lib.drisf_sgbm_disparity.argtypes = [i64, i64, i64, ptr, cint, dbl, ptr, ptr, ptr]
    lib.drisf_sgbm_disparity.restype = None
    lib.drisf_filter_speckles.argtypes = [i64, i64, i64, ptr, *[cint] * 3, ptr, ptr, ptr]
    lib.drisf_filter_speckles.restype = None
    lib.drisf_cloud_records.argtypes = [i64, i64, i64, ptr, ptr, ptr, *[dbl] * 6, ptr]
    lib.drisf_cloud_records.restype = i64
    lib.drisf_max_norm.argtypes = [i64, i64, ptr, ptr]
    lib.drisf_max_norm.restype = ctypes.c_double
    lib.drisf_wheel_vectors.argtypes = [i64, i64, ptr, ptr, cint, ctypes.c_double, ptr, ptr, ptr, cint]
    lib.drisf_wheel_vectors.restype = None
    lib.drisf_wheel_colours.argtypes = [i64, ptr, ptr, ptr, ptr, ptr, i64, ptr, cint]
    lib.drisf_wheel_colours.restype = None
    lib.drisf_disparity_picture.argtypes = [i64, ptr, ptr, ctypes.c_float, ptr, ptr, ptr, ptr, ptr, cint]
    lib.drisf_disparity_picture.restype = None
    lib.drisf_table_picture.argtypes = [i64, ptr, i64, ptr, ptr, cint]
    lib.drisf_table_picture.restype = None
    lib.drisf_component_stats.argtypes = lib.drisf_component_stats64.argtypes = [i64, i64, ptr, i64, ptr]
    lib.drisf_component_stats.restype = lib.drisf_component_stats64.restype = None
    lib.drisf_id_counts.argtypes = [i64, ptr, ptr, i64, i64, ptr]
    lib.drisf_id_counts.restype = None
    lib.drisf_ransac_score.restype = lib.drisf_ransac_refine.restype = lib.drisf_rigid_fit3.restype = cint
    lib.drisf_gn_propose.argtypes = [ctypes.POINTER(_GNState)]
    lib.drisf_gn_update.argtypes = [ctypes.POINTER(_GNState), ptr, ptr, ptr]
    lib.drisf_gn_propose.restype = lib.drisf_gn_update.restype = None
    return lib


_warned: set[str] = set()


def available(kernel: str, dtype: torch.dtype, device: torch.device) -> bool:
    """Whether the fused kernel serves a problem of this dtype and device under ``kernel``."""
    kernel = resolve_kernel(kernel)
    if kernel == 'eager':
        return False
    usable_here = device.type == 'cpu' and dtype in (torch.float32, torch.float64)
    if not usable_here:
        if kernel == 'fused':
            raise KernelUnavailable(f'the fused kernel runs on the CPU in float32/float64, not {device} {dtype}')
        return False
    try:
        library(dtype == torch.float64)
    except KernelUnavailable as err:
        if kernel == 'fused':
            raise
        if str(err) not in _warned:
            _warned.add(str(err))
            warnings.warn(f'using the eager torch energies (several times slower): {err}', RuntimeWarning, stacklevel=3)
        return False
    return True


def serves_cpu_float32(*tensors: torch.Tensor) -> bool:
    """Whether the compiled kernel takes over a helper that has no kernel setting of its own
    (``'auto'``: ``DRISF_KERNEL`` decides): all ``tensors`` float32 on the CPU, no gradient
    recorded through them, and the kernel available."""
    if any(t.dtype != torch.float32 or t.device.type != 'cpu' for t in tensors):
        return False
    return not records_gradient(*tensors) and available('auto', torch.float32, torch.device('cpu'))


def _run(fn, problem: ctypes.Structure, bounds: torch.Tensor, out: torch.Tensor) -> None:
    with torch.profiler.record_function('drisf_kernel'):  # named in profiles (drisf-bench solver --breakdown)
        code = fn(ctypes.byref(problem), bounds.data_ptr(), bounds.numel() - 1, out.data_ptr())
    if code != 0:
        raise MemoryError('the fused energy kernel could not allocate its scratch memory')


class FusedSums:
    """The kernel's view of one EnergyEvaluator: pointers into the evaluator's own term arrays
    (each term keeps the rows of the chunks that use it), so building it copies nothing large."""

    def __init__(self, evaluator) -> None:
        from drisf_ros.core.energies import FLOW, PHOTO, RIGID
        from drisf_ros.core.energy_rows import scaled_image

        problem = evaluator.problem
        # Not the evaluator itself: it owns this object, and a cycle would outlive its last use.
        self.chunk_instance = evaluator.chunk_instance
        self.n_instances = evaluator.n_instances
        dtype = problem.points0.dtype
        self.lib = library(dtype == torch.float64)
        k, c = problem.valid.shape
        cam = problem.camera
        self.n_chunks = k
        self.chunk = c
        self.dtype = dtype
        slots = {'photo': PHOTO, 'rigid': RIGID, 'flow': FLOW}
        term_row = torch.full((k, 3), -1, dtype=torch.int64)
        arrays: dict[str, torch.Tensor] = {}
        cont = lambda t: t.detach().contiguous()  # noqa: E731
        for term in evaluator.terms:
            term_row[term.chunks, slots[term.name]] = torch.arange(term.chunks.numel())
            arrays[f'{term.name}_scale'] = cont(term.sqrt_scale)
            for name, value in term.data.items():
                if isinstance(value, torch.Tensor):
                    arrays[name] = cont(value)
            if term.name == 'photo':
                arrays['image1'] = scaled_image(problem.image1, cam.fx, cam.fy, interleaved=True).to(dtype)
        arrays['points0'] = cont(evaluator.points0)
        arrays['term_row'] = term_row
        self._keep = arrays  # the struct holds raw pointers into these
        ptr = lambda name: arrays[name].data_ptr() if name in arrays else None  # noqa: E731
        rb = evaluator.robust
        self.problem = _Problem(
            n_chunks=k, chunk=c, width=cam.width, height=cam.height,
            fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy,
            alpha=rb.alpha, eps2=rb.eps**2, min_depth=MIN_DEPTH,
            points0=ptr('points0'), term_row=ptr('term_row'),
            photo_scale=ptr('photo_scale'), intensity0=ptr('intensity0'), image1=ptr('image1'),
            rigid_scale=ptr('rigid_scale'), points1=ptr('points1'),
            flow_scale=ptr('flow_scale'), neg_target_u=ptr('neg_target_u'), neg_target_v=ptr('neg_target_v'),
        )
        # Split chunks between threads by work (terms per chunk), not by count.
        work = torch.cumsum((term_row >= 0).sum(1).to(torch.float64), 0)
        parts = max(1, min(torch.get_num_threads(), k))
        total = float(work[-1]) if k else 0.0
        cuts = [int(torch.searchsorted(work, total * i / parts)) for i in range(1, parts)]
        self.bounds = torch.tensor([0, *sorted(min(max(cut, 0), k) for cut in cuts), k], dtype=torch.int64)

    def at_eps(self, eps: float) -> FusedSums:
        """The same view under another Charbonnier epsilon (the arrays are shared)."""
        other = copy.copy(self)
        other.problem = _Problem.from_buffer_copy(self.problem)
        other.problem.eps2 = eps**2
        return other

    def _motion(self, motion: torch.Tensor) -> torch.Tensor:
        mc = motion.detach().to(self.dtype)[self.chunk_instance]
        return torch.cat([mc[:, :3, :3].reshape(-1, 9), mc[:, :3, 3]], dim=1).contiguous()

    def evaluate(self, motion: torch.Tensor, covariance: bool):
        from drisf_ros.core.energy_rows import InstanceSums

        b = self.n_instances
        # A non-finite motion gets non-finite sums, as in eager torch (the solve then rejects the
        # step); the kernel itself only ever sees finite motions.
        bad = None
        if not bool(torch.isfinite(motion.detach()).all()):
            bad = ~torch.isfinite(motion.detach()).all(-1).all(-1)
            motion = torch.where(bad[:, None, None], torch.eye(4, dtype=motion.dtype, device=motion.device), motion)
        motion_rows = self._motion(motion)
        self.problem.motion = motion_rows.data_ptr()
        floor = None
        if covariance:
            stats = torch.zeros(self.n_chunks, 3, 2, dtype=self.dtype)
            _run(self.lib.drisf_statistics, self.problem, self.bounds, stats)
            per_instance = _problem.segment_sum(stats, self.chunk_instance, b)
            floor = (0.01 * per_instance[..., 0] / per_instance[..., 1].clamp_min(1))[self.chunk_instance].contiguous()
            self.problem.floor = floor.data_ptr()
        out = torch.zeros(self.n_chunks, OUT_COV if covariance else OUT_PLAIN, dtype=self.dtype)
        pixel_scores = None
        if covariance:
            pixel_scores = torch.zeros(self.n_chunks, 6, self.chunk, dtype=self.dtype)
            self.problem.pixel_scores = pixel_scores.data_ptr()
        _run(self.lib.drisf_covariance_sums if covariance else self.lib.drisf_sums, self.problem, self.bounds, out)
        self.problem.motion = None
        self.problem.floor = None
        self.problem.pixel_scores = None
        del motion_rows, floor
        sums = _problem.segment_sum(out, self.chunk_instance, b)
        if bad is not None:
            sums[bad] = float('nan')
        result = InstanceSums(sums[:, 27], _symmetric(sums[:, :21]), sums[:, 21:27].contiguous())
        if covariance:
            result.residual_count = sums[:, 28]
            result.weighted_sq = sums[:, 29]
            result.curvature = _symmetric(sums[:, 30:51])
            result.score_outer = _symmetric(sums[:, 51:72])
            result.pixel_scores = pixel_scores
        return result


def _symmetric(upper: torch.Tensor) -> torch.Tensor:
    """(B, 21) row-major upper triangles -> (B, 6, 6) symmetric matrices (one gather)."""
    return upper.index_select(1, _FULL_FROM_UPPER).view(-1, 6, 6)


class GaussNewtonControl:
    """The per-instance state of one Gauss-Newton stage (gauss_newton._solve_stage) and its two
    compiled steps: ``propose`` (the damped step or SQUAREM jump, ``candidate``) and ``update``
    (acceptance, extrapolation history, damping, stopping). The tensors are the kernel's own,
    changed in place; the loop reads them (``running`` after each update, the rest at the end).
    For CPU float32/float64 problems whose energies run in the kernel (no gradient recorded)."""

    def __init__(self, init: torch.Tensor, active: torch.Tensor, energy: torch.Tensor, hess: torch.Tensor,
                 grad: torch.Tensor, config) -> None:
        dtype = hess.dtype
        b = init.shape[0]
        own = lambda t, dt=dtype: t.detach().to(dt).contiguous().clone()  # noqa: E731
        self.motion, self.energy, self.hess, self.grad = own(init), own(energy), own(hess), own(grad)
        self.damping = torch.full((b,), config.damping, dtype=dtype)
        self.older, self.newer = torch.zeros(b, 6, dtype=dtype), torch.zeros(b, 6, dtype=dtype)
        self.in_a_row, self.iterations = torch.zeros(b, dtype=torch.int64), torch.zeros(b, dtype=torch.int64)
        self.running, self.solve_failed = own(active, torch.bool), torch.zeros(b, dtype=torch.bool)
        self.candidate, self.delta = torch.empty(b, 4, 4, dtype=dtype), torch.empty(b, 6, dtype=dtype)
        self.good, self.jump, self.accept = (torch.zeros(b, dtype=torch.bool) for _ in range(3))
        self._lib = library(dtype == torch.float64)
        fields = {name: getattr(self, name).data_ptr() for name in _GN_ARRAYS}
        self._state = _GNState(n=b, epsilon=config.epsilon, max_extrapolation=config.max_extrapolation,
                               damping0=config.damping, rejected_damping=config.rejected_damping,
                               max_damping=config.max_damping, plateau=config.plateau,
                               extrapolate=int(config.extrapolate and not config.fixed_iterations),
                               fixed_iterations=int(config.fixed_iterations), **fields)

    def propose(self) -> torch.Tensor:
        """This step's candidate motions (B, 4, 4)."""
        self._lib.drisf_gn_propose(ctypes.byref(self._state))
        return self.candidate

    def update(self, energy: torch.Tensor, hess: torch.Tensor, grad: torch.Tensor) -> torch.Tensor:
        """Take the sums at the candidates; the accepted instances (B,) bool."""
        dtype = self.hess.dtype
        e, h, g = (t.detach().to(dtype).contiguous() for t in (energy, hess, grad))
        self._lib.drisf_gn_update(ctypes.byref(self._state), e.data_ptr(), h.data_ptr(), g.data_ptr())
        return self.accept


def _f32(t: torch.Tensor) -> torch.Tensor:
    if t.dtype != torch.float32 or not t.is_contiguous() or t.device.type != 'cpu':
        raise ValueError(f'the RANSAC kernel takes contiguous float32 CPU tensors, not {t.dtype} on {t.device}')
    return t


def ransac_score(hypotheses: torch.Tensor, points: torch.Tensor, a: torch.Tensor, b: torch.Tensor,
                 ray: torch.Tensor) -> torch.Tensor:
    """Mean MSAC cost of every hypothesis on its group's point subset (ransac.py, float32).

    hypotheses (G, H, 3, 4) [R | t]; points (G, 7, m) rows [X0c; 1; X1c]; a, b (G, m) error
    weights; ray (G, 3, m) -> (G, H).
    """
    g, h = hypotheses.shape[:2]
    m = points.shape[-1]
    hyp = _f32(hypotheses.reshape(g, h, 12).contiguous())
    args = [_f32(points), _f32(a), _f32(b), _f32(ray)]
    score = torch.empty(g, h, dtype=torch.float32)
    library().drisf_ransac_score(g, h, m, hyp.data_ptr(), *(t.data_ptr() for t in args), score.data_ptr(),
                                 torch.get_num_threads())
    return score


def ransac_refine(motion: torch.Tensor, points: torch.Tensor, a: torch.Tensor, b: torch.Tensor, ray: torch.Tensor,
                  mask: torch.Tensor, precision: torch.Tensor, *, inliers: bool = False):
    """One refinement pass of every restart's motion over all points (ransac.py, float32).

    motion (K, R, 3, 4) per chunk and restart; points (K, 7, C); a, b, mask (0/1), precision
    (K, C); ray (K, 3, C) -> (K, R, 18) rows [sum mask min(e, 1), inlier count, the 16 moments
    sum w [X0c; 1][1; X1c]^T row-major, w = inlier * precision], and with ``inliers`` (R = 1)
    also the (K, C) bool inlier flags.
    """
    k, r = motion.shape[:2]
    c = points.shape[-1]
    if inliers and r != 1:
        raise ValueError('inlier flags are for one motion per chunk')
    mo = _f32(motion.reshape(k, r, 12).contiguous())
    args = [_f32(points), _f32(a), _f32(b), _f32(ray), _f32(mask), _f32(precision)]
    out = torch.empty(k, r, 18, dtype=torch.float32)
    flags = torch.empty(k, c, dtype=torch.uint8) if inliers else None
    library().drisf_ransac_refine(k, r, c, mo.data_ptr(), *(t.data_ptr() for t in args), out.data_ptr(),
                                  flags.data_ptr() if flags is not None else None, torch.get_num_threads())
    return out, (flags.bool() if flags is not None else None)


def backproject(camera, u: torch.Tensor, v: torch.Tensor, disparity: torch.Tensor,
                min_disparity: float) -> tuple[torch.Tensor, torch.Tensor]:
    """geometry.backproject, compiled (float32 CPU tensors of one shape, no gradient; the eager
    result to the bit) -> points (..., 3), valid (...)."""
    inputs = [t.detach().contiguous() for t in (u, v, disparity)]
    points = torch.empty(*disparity.shape, 3, dtype=torch.float32)
    ok = torch.empty(disparity.shape, dtype=torch.bool)
    library(False).drisf_backproject(disparity.numel(), *(t.data_ptr() for t in inputs), camera.fx, camera.fy, camera.cx,
                                     camera.cy, camera.fxb, float(min_disparity), points.data_ptr(), ok.data_ptr(),
                                     torch.get_num_threads())
    return points, ok


def plane_counts(points: torch.Tensor, normals: torch.Tensor, offsets: torch.Tensor, tolerance: float) -> torch.Tensor:
    """geometry.fit_ground_plane's support counts, compiled (float32 CPU tensors, no gradient; the
    eager counts): points (N, 3), plane normals (M, 3) and offsets (M,) -> (M,) int64, the points
    within ``tolerance`` of each plane."""
    xs, nrm, off = (t.detach().contiguous() for t in (points, normals, offsets))
    counts = torch.empty(nrm.shape[0], dtype=torch.int64)
    library(False).drisf_plane_counts(xs.shape[0], nrm.shape[0], xs.data_ptr(), nrm.data_ptr(), off.data_ptr(),
                                      float(tolerance), counts.data_ptr())
    return counts


def plane_band(points: torch.Tensor, ok: torch.Tensor, normal: torch.Tensor, offset: float,
               tolerance: float) -> torch.Tensor:
    """geometry.ground_pixels' band, compiled (float32 CPU tensors, no gradient; the eager mask):
    points (..., 3), ok (...) -> (...) bool, ok and within ``tolerance`` of the plane."""
    xs, flags, nrm = points.detach().contiguous(), ok.to(torch.bool).contiguous(), normal.detach().contiguous()
    out = torch.empty(flags.shape, dtype=torch.bool)
    library(False).drisf_plane_band(flags.numel(), xs.data_ptr(), flags.data_ptr(), nrm.data_ptr(), float(offset),
                                    float(tolerance), out.data_ptr(), torch.get_num_threads())
    return out


def motion_costs(camera, motion: torch.Tensor, u: torch.Tensor, v: torch.Tensor, points0: torch.Tensor,
                 ok0: torch.Tensor, flow: torch.Tensor, flow_valid: torch.Tensor, grey0: torch.Tensor,
                 disparity1: torch.Tensor, valid1: torch.Tensor, grey1: torch.Tensor, min_depth: float, config) -> torch.Tensor:
    """assign._costs, compiled (float32 CPU tensors, no gradient; the eager costs to the bit):
    pixels (u, v) (...), their t0 points (..., 3), flags ok0 and flow_valid, flow (..., 2) and
    grey0 (...), one (4, 4) motion, the (H, W) t1 maps and ``config``'s bounds and weights ->
    (...) costs in [0, 1]."""
    shape = u.shape
    f32 = lambda t: t.detach().to(torch.float32).contiguous()  # noqa: E731
    flag = lambda t: t.to(torch.bool).contiguous()  # noqa: E731
    h, w = disparity1.shape
    inputs = [f32(u), f32(v), f32(points0), flag(ok0), f32(flow), flag(flow_valid), f32(grey0), f32(disparity1),
              flag(valid1), f32(grey1), f32(motion[:3, :].reshape(12))]
    out = torch.empty(shape, dtype=torch.float32)
    wf, wd, wb = config.weights
    library(False).drisf_motion_costs(u.numel(), h, w, *(t.data_ptr() for t in inputs), camera.fx, camera.fy, camera.cx,
                                      camera.cy, camera.fxb, float(min_depth), float(config.flow_px),
                                      float(config.disparity_px), float(config.brightness), float(wf), float(wd),
                                      float(wb), out.data_ptr(), torch.get_num_threads())
    return out


def raw_without_depth(raw: torch.Tensor, source: torch.Tensor, flow_rigid: torch.Tensor, flow_valid: torch.Tensor,
                      flow: torch.Tensor) -> None:
    """scene.solve_scene's pixels that keep their measured flow for want of depth, compiled: raw
    (H, W) bool (contiguous, updated in place) |= source >= 0 (int64) without a finite rigid flow
    (H, W, 2) float32, where the measured flow (H, W, 2) float32 is valid and finite."""
    src, fr, fl = source.contiguous(), flow_rigid.detach().contiguous(), flow.detach().contiguous()
    ok = flow_valid.to(torch.bool).contiguous()
    library(False).drisf_raw_without_depth(raw.numel(), src.data_ptr(), fr.data_ptr(), ok.data_ptr(), fl.data_ptr(),
                                           raw.data_ptr(), torch.get_num_threads())


def _points_in_place(points: torch.Tensor) -> tuple[torch.Tensor, int]:
    """A (K, C, 3) point tensor as the layout kernels read it: contiguous float32 (single = 1)
    or float64 (0), without a copy where it is one already."""
    t = points.detach()
    if t.dtype not in (torch.float32, torch.float64):
        t = t.to(torch.float64)
    return t.contiguous(), int(t.dtype == torch.float32)


def ransac_centres(points0: torch.Tensor, points1: torch.Tensor, usable: torch.Tensor, chunk_instance: torch.Tensor,
                   n_instances: int) -> tuple[torch.Tensor, torch.Tensor]:
    """ransac's centre sums, compiled: per instance (B, 3) float64 segment_sum((usable[..., None] *
    X).sum(1)) of points0 and of points1 (K, C, 3) in float64 to the bit, without float64 copies
    of the points (float32 ones are read as they are)."""
    k, c = usable.shape
    (p0, single), (p1, _) = _points_in_place(points0), _points_in_place(points1.to(points0.dtype))
    flags = usable.to(torch.uint8).contiguous()
    sums = [torch.empty(n_instances, 3, dtype=torch.float64) for _ in range(2)]
    library(False).drisf_ransac_centres(k, c, p0.data_ptr(), p1.data_ptr(), single, flags.data_ptr(),
                                        chunk_instance.to(torch.int64).contiguous().data_ptr(), n_instances,
                                        sums[0].data_ptr(), sums[1].data_ptr())
    return sums[0], sums[1]


def sample_disparity(disparity1: torch.Tensor, valid1: torch.Tensor, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """compose.sample_disparity, compiled (float32 CPU tensors, no gradient; the eager values to
    the bit): the (H, W) t1 disparity read bilinearly at the points (x, y) (one shape, px)."""
    h, w = disparity1.shape
    d1 = disparity1.detach().contiguous()
    flags = valid1.to(torch.bool).contiguous()
    xs, ys = x.detach().contiguous(), y.detach().contiguous()
    out = torch.empty(xs.shape, dtype=torch.float32)
    library(False).drisf_sample_disparity(xs.numel(), h, w, d1.data_ptr(), flags.data_ptr(), xs.data_ptr(), ys.data_ptr(),
                                          out.data_ptr(), torch.get_num_threads())
    return out


def motion_disagreement(camera, points: torch.Tensor, valid: torch.Tensor, motion_a: torch.Tensor,
                        motion_b: torch.Tensor) -> torch.Tensor:
    """proposals.MotionProposals._same_as_ego's per-point disagreement, compiled (float32 CPU
    tensors, no gradient; the eager values to the bit): points (..., 3) where valid (...), two
    (4, 4) motions -> (M,) for the M valid points in order, the norm of the difference (px) of
    their (fx x / z, fy y / z, fxb / z) under the two motions."""
    xs = points.detach().to(torch.float32).contiguous()
    flags = valid.to(torch.bool).contiguous()
    if flags.numel() * 3 != xs.numel():
        raise ValueError(f'points {tuple(points.shape)} and valid {tuple(valid.shape)} do not match')
    a, b = (m.detach().to(torch.float32)[:3, :].contiguous() for m in (motion_a, motion_b))
    out = torch.empty(flags.numel(), dtype=torch.float32)
    n = library(False).drisf_motion_disagreement(flags.numel(), xs.data_ptr(), flags.data_ptr(), a.data_ptr(),
                                                 b.data_ptr(), camera.fx, camera.fy, camera.fxb, out.data_ptr())
    return out[:n]


def static_apart(camera, u: torch.Tensor, v: torch.Tensor, disparity: torch.Tensor, motion_a: torch.Tensor,
                 motion_b: torch.Tensor, min_disparity: float, min_depth: float) -> torch.Tensor:
    """scene._merge_static's disagreement of two motions, compiled (float32 CPU tensors, no
    gradient; the eager values to the bit): pixels (u, v) (N,) with t0 disparity (N,), two (4, 4)
    motions -> (M,) for the M pixels with a point (backproject), in order, the larger of the
    difference of their rigid flows' norm and of their t1 disparities (px)."""
    us, vs, ds = (t.detach().to(torch.float32).contiguous() for t in (u, v, disparity))
    if not us.numel() == vs.numel() == ds.numel():
        raise ValueError(f'u {tuple(u.shape)}, v {tuple(v.shape)} and disparity {tuple(disparity.shape)} do not match')
    a, b = (m.detach().to(torch.float32)[:3, :].contiguous() for m in (motion_a, motion_b))
    out = torch.empty(us.numel(), dtype=torch.float32)
    kept = torch.empty(us.numel(), dtype=torch.uint8)
    n = library(False).drisf_static_apart(us.numel(), us.data_ptr(), vs.data_ptr(), ds.data_ptr(), camera.fx, camera.fy,
                                          camera.cx, camera.cy, camera.fxb, float(min_disparity), float(min_depth),
                                          a.data_ptr(), b.data_ptr(), out.data_ptr(), kept.data_ptr())
    return out[:n]


def ransac_layout(points0: torch.Tensor, points1: torch.Tensor, chunk_instance: torch.Tensor, ref0: torch.Tensor,
                  ref1: torch.Tensor, camera, config) -> tuple[torch.Tensor, ...]:
    """ransac.layout_points, compiled (the eager layout to the bit): points0/points1 (K, C, 3)
    (float32 or float64; read as float64, as the eager layout centres them), chunk_instance (K,),
    ref0/ref1 (B, 3) float64 centres, the thresholds of ``config`` (RansacConfig) -> points
    (K, 7, C) and flat (K * C, 7) [X0c; 1; X1c], ray_t (K, 3, C) and ray (K * C, 3), and the error
    weights a, b and precision (K, C), all float32."""
    k, c = points0.shape[:2]
    (p0, single), (p1, _) = _points_in_place(points0), _points_in_place(points1.to(points0.dtype))
    f64 = lambda t: t.detach().to(torch.float64).contiguous()  # noqa: E731
    inputs = [chunk_instance.to(torch.int64).contiguous(), f64(ref0), f64(ref1)]
    shapes = [(k, 7, c), (k * c, 7), (k, 3, c), (k * c, 3), (k, c), (k, c), (k, c)]
    outputs = [torch.empty(shape, dtype=torch.float32) for shape in shapes]
    library(False).drisf_ransac_layout(k, c, p0.data_ptr(), p1.data_ptr(), single, *(t.data_ptr() for t in inputs),
                                       camera.fx, camera.fxb, float(config.threshold_m), float(config.threshold_disparity_px),
                                       float(config.threshold_pixel_px), *(t.data_ptr() for t in outputs),
                                       torch.get_num_threads())
    return tuple(outputs)


def rigid_fit3(src: torch.Tensor, dst: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Least-squares rigid fits dst ~ R src + t of point triples: (..., 3, 3) float64 point-major
    -> R (..., 3, 3), t (..., 3); the result of ransac.kabsch, by Horn's closed form."""
    lead = src.shape[:-2]
    n = math.prod(lead)
    s, d = (x.detach().to(torch.float64).reshape(n, 3, 3).contiguous() for x in (src, dst))
    rot = torch.empty(n, 3, 3, dtype=torch.float64)
    trans = torch.empty(n, 3, dtype=torch.float64)
    library().drisf_rigid_fit3_lanes(n, s.data_ptr(), d.data_ptr(), rot.data_ptr(), trans.data_ptr(), torch.get_num_threads())
    return rot.view(*lead, 3, 3), trans.view(*lead, 3)


def rotation_from_covariance(cov: torch.Tensor) -> torch.Tensor:
    """ransac's refit rotations, compiled: cross-covariances (..., 3, 3) sum (s - cs)(d - cd)^T ->
    the proper rotations (..., 3, 3) float64 maximising their alignment (Horn's closed form, as
    rigid_fit3; Kabsch's SVD with its reflection fix gives the same rotation)."""
    lead = cov.shape[:-2]
    n = math.prod(lead)
    c = cov.detach().to(torch.float64).reshape(n, 3, 3).contiguous()
    rot = torch.empty(n, 3, 3, dtype=torch.float64)
    library().drisf_rotation_from_covariance(n, c.data_ptr(), rot.data_ptr(), torch.get_num_threads())
    return rot.view(*lead, 3, 3)


def smooth_disparity(disparity: torch.Tensor, valid: torch.Tensor, radius: int, tolerance: float,
                     segments: torch.Tensor | None = None) -> torch.Tensor:
    """problem.smooth_disparity, compiled (float32/float64 CPU tensors, no gradient)."""
    h, w = disparity.shape
    dtype = disparity.dtype
    d = disparity.contiguous()
    flags = valid.to(torch.uint8).contiguous()
    seg = segments.to(torch.int64).contiguous() if segments is not None else None
    out = torch.empty(h, w, dtype=dtype)
    code = library(dtype == torch.float64).drisf_smooth_disparity(
        h, w, d.data_ptr(), flags.data_ptr(), seg.data_ptr() if seg is not None else None, radius, float(tolerance),
        out.data_ptr(), torch.get_num_threads())
    if code != 0:
        raise MemoryError('the disparity smoothing kernel could not allocate its row buffers')
    return out


def dense_compose(camera, instances: torch.Tensor, rows_of: torch.Tensor, motions: torch.Tensor, ids: torch.Tensor,
                  disparity0: torch.Tensor, valid0: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """compose.dense_scene_flow's per-pixel part, compiled (CPU float32/float64, no gradient).

    instances (H, W) and rows_of (L,), longer than every id of ``instances``: pixel p's row in
    ``motions`` (K, 4, 4) is rows_of[max(instances[p], 0)], -1 where it has no usable motion; ids
    (K,) -> disparity0 (NaN where invalid), disparity_warp, flow_rigid (H, W, 2), scene_flow
    (H, W, 3), valid (bool), motion_source (the pixel's instance id, -1 without a motion)."""
    h, w = disparity0.shape
    dtype = disparity0.dtype
    d = disparity0.detach().contiguous()
    flags = valid0.to(torch.bool).contiguous()
    id_map = instances.to(torch.int64).contiguous()
    table = rows_of.to(torch.int64).contiguous()
    rt = motions.detach()[:, :3, :].reshape(-1, 12).to(dtype).contiguous()
    id_list = ids.to(torch.int64).contiguous()
    d0_out, d_warp = torch.empty(h, w, dtype=dtype), torch.empty(h, w, dtype=dtype)
    flow, scene_flow = torch.empty(h, w, 2, dtype=dtype), torch.empty(h, w, 3, dtype=dtype)
    valid, source = torch.empty(h, w, dtype=torch.bool), torch.empty(h, w, dtype=torch.int64)
    library(dtype == torch.float64).drisf_dense_compose(
        h, w, d.data_ptr(), flags.data_ptr(), id_map.data_ptr(), table.data_ptr(), rt.data_ptr(), id_list.data_ptr(),
        camera.fx, camera.fy, camera.cx, camera.cy, camera.fxb, MIN_DEPTH,
        d0_out.data_ptr(), d_warp.data_ptr(), flow.data_ptr(), scene_flow.data_ptr(), valid.data_ptr(), source.data_ptr(),
        torch.get_num_threads())
    return d0_out, d_warp, flow, scene_flow, valid, source


def ego_residuals(camera, ego: torch.Tensor, points0: torch.Tensor, flow: torch.Tensor, disparity1: torch.Tensor,
                  valid1: torch.Tensor, hidden_px: float,
                  wanted: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The proposals' flow and t1-disparity residuals against the ego motion, compiled (float32
    CPU tensors, no gradient): points0 (H, W, 3), flow (H, W, 2), ego (4, 4) -> two (H, W); with
    ``wanted`` (H, W) bool, only there (0 elsewhere, and mostly not computed)."""
    h, w = disparity1.shape
    f32 = lambda t: t.detach().to(torch.float32).contiguous()  # noqa: E731
    x0, fl, d1 = f32(points0), f32(flow), f32(disparity1)
    flags = valid1.to(torch.bool).contiguous()
    want = wanted.to(torch.bool).contiguous() if wanted is not None else None
    rt = f32(ego[:3, :].reshape(12))
    flow_res, disp_res = torch.empty(h, w, dtype=torch.float32), torch.empty(h, w, dtype=torch.float32)
    library(False).drisf_ego_residuals(h, w, x0.data_ptr(), fl.data_ptr(), d1.data_ptr(), flags.data_ptr(),
                                       want.data_ptr() if want is not None else None, rt.data_ptr(),
                                       camera.fx, camera.fy, camera.cx, camera.cy, camera.fxb, float(hidden_px),
                                       flow_res.data_ptr(), disp_res.data_ptr(), torch.get_num_threads())
    return flow_res, disp_res


# Wanted instance ids spanning more than this take the eager selection (the kernel maps ids by a table).
_SELECT_MAX_SPAN = 1 << 16


def select_pixels(instance_map: torch.Tensor, instance_ids: list[int], valid0: torch.Tensor, disparity0: torch.Tensor,
                  keep: torch.Tensor | None, chunk: int) -> tuple[torch.Tensor, torch.Tensor, list[int]] | None:
    """problem.build_problem's pixels, compiled: the usable pixels of each wanted instance in scan
    order, each instance padded to whole chunks of ``chunk`` -> (gather (K * chunk,) pixel index,
    real (K * chunk,) bool, chunks per instance), the eager layout exactly; None where it cannot
    serve (ids repeated or spread too widely, not int64, float32 and bool, or an image of 2^31
    pixels or more: the gather indexes pixels in 32 bits)."""
    if (len(set(instance_ids)) != len(instance_ids) or instance_map.dtype != torch.int64 or instance_map.numel() >= 1 << 31
            or disparity0.dtype != torch.float32 or valid0.dtype != torch.bool or (keep is not None and keep.dtype != torch.bool)):
        return None
    lo = min(instance_ids) if instance_ids else 0
    span = (max(instance_ids) - lo + 1) if instance_ids else 1
    if span > _SELECT_MAX_SPAN:
        return None
    slot_of = torch.full((span,), -1, dtype=torch.int64)
    for slot, inst in enumerate(instance_ids):
        slot_of[inst - lo] = slot
    ids, v0, d0 = instance_map.contiguous(), valid0.contiguous(), disparity0.detach().contiguous()
    kp = keep.contiguous() if keep is not None else None
    n_slots = len(instance_ids)
    counts = torch.empty(n_slots, dtype=torch.int64)
    lib = library(False)
    args = [ids.numel(), ids.data_ptr(), v0.data_ptr(), d0.data_ptr(), kp.data_ptr() if kp is not None else None, lo, span,
            slot_of.data_ptr(), n_slots, counts.data_ptr()]
    lib.drisf_select_pixels(*args, None, None, None)
    n_chunks = [max(1, -(-int(c) // chunk)) for c in counts.tolist()]
    starts = torch.tensor([0, *n_chunks[:-1]], dtype=torch.int64).cumsum(0) * chunk
    gather = torch.zeros(sum(n_chunks) * chunk, dtype=torch.int64)
    real = torch.zeros(gather.shape, dtype=torch.bool)
    lib.drisf_select_pixels(*args, starts.data_ptr(), gather.data_ptr(), real.data_ptr())
    return gather, real, n_chunks


def occlusion_mask(disparity0: torch.Tensor, disparity1: torch.Tensor, flow: torch.Tensor, threshold: float) -> torch.Tensor:
    """ransac.occlusion_mask, compiled (float32 CPU tensors; the same mask): (H, W) D0 and D1,
    (H, W, 2) flow -> (H, W) bool."""
    h, w = disparity0.shape
    d0, d1, fl = (t.detach().contiguous() for t in (disparity0, disparity1, flow))
    out = torch.empty(h, w, dtype=torch.bool)
    library(False).drisf_occlusion_mask(h, w, d0.data_ptr(), d1.data_ptr(), fl.data_ptr(), float(threshold), out.data_ptr(),
                                        torch.get_num_threads())
    return out


def interleave_image(image1: torch.Tensor, fx: float, fy: float) -> torch.Tensor:
    """energy_rows.scaled_image(interleaved=True), compiled (float32 CPU, no gradient; the same
    values): (1, 3, H, W) [L1, Ix, Iy] -> (H, W, 4) [L1, fx Ix, fy Iy, 0]."""
    planes = image1.detach().contiguous()
    h, w = planes.shape[-2:]
    out = torch.empty(h, w, 4, dtype=torch.float32)
    library(False).drisf_interleave_image(h * w, planes.data_ptr(), float(fx), float(fy), out.data_ptr(),
                                          torch.get_num_threads())
    return out


def gather_pixels(camera, index: torch.Tensor, real: torch.Tensor, disparity0: torch.Tensor, grey0: torch.Tensor,
                  flow: torch.Tensor, flow_valid: torch.Tensor, disparity1: torch.Tensor, valid1: torch.Tensor,
                  min_disparity: float, d1_edge_px: float) -> tuple[torch.Tensor, ...]:
    """problem.build_problem's per-point quantities for dense pixels, compiled (float32 CPU
    tensors, no gradient; the eager ones to the bit): index (N,) pixel of each slot, real (N,)
    whether the slot holds one; dense (H, W) inputs (flow (H, W, 2)) -> pixels (N, 2), points0
    (N, 3), points1 (N, 3), flow (N, 2), intensity0 (N,) and the bool flags valid, flow_valid and
    rigid_valid (N,)."""
    h, w = disparity1.shape
    n = int(index.numel())
    f32 = lambda t: t.detach().to(torch.float32).contiguous()  # noqa: E731
    flag = lambda t: t.to(torch.bool).contiguous()  # noqa: E731
    inputs = [index.to(torch.int64).contiguous(), flag(real), f32(disparity0), f32(grey0), f32(flow), flag(flow_valid),
              f32(disparity1), flag(valid1)]
    floats = [torch.empty(n, k, dtype=torch.float32) for k in (2, 3, 3, 2)] + [torch.empty(n, dtype=torch.float32)]
    flags = [torch.empty(n, dtype=torch.bool) for _ in range(3)]
    failed = library(False).drisf_gather_pixels(n, h, w, *(t.data_ptr() for t in inputs), camera.fx, camera.fy,
                                                camera.cx, camera.cy, camera.fxb, float(min_disparity),
                                                float(d1_edge_px), *(t.data_ptr() for t in floats + flags),
                                                torch.get_num_threads())
    if failed:
        raise MemoryError(f'the gather kernel could not allocate the flags of a {h} x {w} image')
    return (*floats, *flags)


def static_flow(camera, disparity, ray_u, ray_v, motion):
    """motion_prior.static_flow's per-pixel part, compiled (numpy's flow to the bit): (H, W)
    float32 disparity (> 0), the float32 ray components ray_u (W,) and ray_v (H,), and the point
    motion (4, 4) as float32 -> (H, W, 2) float32 flow, or None where the kernel cannot serve."""
    import numpy as np

    lib = _numpy_library()
    if lib is None:
        return None
    d = np.ascontiguousarray(disparity, dtype=np.float32)
    ru, rv = (np.ascontiguousarray(r, dtype=np.float32).reshape(-1) for r in (ray_u, ray_v))
    rt = np.ascontiguousarray(np.asarray(motion)[:3, :4], dtype=np.float32)
    h, w = d.shape
    flow = np.empty((h, w, 2), np.float32)
    lib.drisf_static_flow(h, w, d.ctypes.data, ru.ctypes.data, rv.ctypes.data, rt.ctypes.data, camera.fx, camera.fy,
                          camera.cx, camera.cy, camera.fxb, flow.ctypes.data, torch.get_num_threads())
    return flow


def flow_targets(flow):
    """flow.forward_backward_valid's first pass, compiled (numpy's to the bit): an (H, W, 2)
    float32 forward flow -> its targets u, v (H, W) float32 (x + F_u, y + F_v, the maps remap
    takes) and inside (H, W) bool (both finite and in the image); or None where the kernel cannot
    serve (``DRISF_KERNEL=eager``, no compiler)."""
    import numpy as np

    lib = _numpy_library()
    if lib is None:
        return None
    f = np.ascontiguousarray(flow, dtype=np.float32)
    h, w = f.shape[:2]
    u, v = np.empty((h, w), np.float32), np.empty((h, w), np.float32)
    inside = np.empty((h, w), np.bool_)
    lib.drisf_flow_targets(h, w, f.ctypes.data, u.ctypes.data, v.ctypes.data, inside.ctypes.data, torch.get_num_threads())
    return u, v, inside


def ego_samples(grey0: torch.Tensor, grey1: torch.Tensor, flow_rigid: torch.Tensor, mask: torch.Tensor,
                stride: int) -> tuple[torch.Tensor, torch.Tensor] | None:
    """scene.ego_samples, compiled (its values to the bit): the absolute differences
    grey1(p + F(p)) - grey0(p) and grey1(p) - grey0(p) at the ``mask`` pixels on every
    ``stride``-th row and column whose target is inside the image, in row-major order; (H, W)
    float32 greys and mask, (H, W, 2) float32 flow on the CPU. None where the kernel cannot serve."""
    if not (serves_cpu_float32(grey0, grey1, flow_rigid) and mask.dtype == torch.bool and mask.device.type == 'cpu'):
        return None
    lib = library(False)
    h, w = mask.shape
    g0, g1, fl = grey0.contiguous(), grey1.contiguous(), flow_rigid.detach().contiguous()
    flags = mask.contiguous().view(torch.uint8)
    moved = torch.empty(h * w, dtype=torch.float32)
    still = torch.empty(h * w, dtype=torch.float32)
    n = lib.drisf_ego_samples(h, w, flags.data_ptr(), fl.data_ptr(), g0.data_ptr(), g1.data_ptr(), int(stride),
                              moved.data_ptr(), still.data_ptr())
    return moved[:n], still[:n]


def road_band(disparity, has_depth, ray_x, ray_y, ray_z: float, fxb: float, offset: float, tolerance: float):
    """assign._road's last step, compiled (numpy's float32 to the bit): (H, W) bool ``has_depth``
    & |fxb / D * ray - offset| < ``tolerance``, the ray of pixel (x, y) ``(ray_x[x] + ray_y[y]) +
    ray_z`` ((W,) and (H,) float32); or None where the kernel cannot serve."""
    import numpy as np

    lib = _numpy_library()
    if lib is None:
        return None
    d = np.ascontiguousarray(disparity, dtype=np.float32)
    h, w = d.shape
    flags = np.ascontiguousarray(has_depth, dtype=np.bool_)
    rx = np.ascontiguousarray(ray_x, dtype=np.float32)
    ry = np.ascontiguousarray(ray_y, dtype=np.float32)
    if flags.shape != (h, w) or rx.shape != (w,) or ry.shape != (h,):
        msg = f'road_band needs (H, W) disparity and depth flags, (W,) and (H,) rays, not {d.shape}, {flags.shape}, {rx.shape}, {ry.shape}'
        raise ValueError(msg)
    out = np.empty((h, w), np.bool_)
    lib.drisf_road_band(h, w, d.ctypes.data, flags.ctypes.data, rx.ctypes.data, ry.ctypes.data, float(ray_z), float(fxb),
                        float(offset), float(tolerance), out.ctypes.data, torch.get_num_threads())
    return out


def forward_backward(flow, backward, tolerance: float):
    """flow.forward_backward_valid with one tolerance, compiled in one pass (its mask to the bit):
    the (H, W) bool mask where the target p + F(p) is inside the image and |F(p) + B(p + F(p))|
    <= ``tolerance``, with the backward flow sampled at the target as cv2.remap (INTER_LINEAR,
    BORDER_REPLICATE) samples it; both flows (H, W, 2) float32. None where the kernel cannot serve."""
    import numpy as np

    lib = _numpy_library()
    if lib is None:
        return None
    f = np.ascontiguousarray(flow, dtype=np.float32)
    b = np.ascontiguousarray(backward, dtype=np.float32)
    if f.ndim != 3 or f.shape[2] != 2 or b.shape != f.shape:
        msg = f'forward_backward needs two (H, W, 2) flows of one size, not {f.shape} and {b.shape}'
        raise ValueError(msg)
    h, w = f.shape[:2]
    inside = np.empty((h, w), np.bool_)
    lib.drisf_forward_backward(h, w, f.ctypes.data, b.ctypes.data, float(tolerance), inside.ctypes.data,
                               torch.get_num_threads())
    return inside


def sgbm_3way(left, right, *, min_disparity: int, num_disparities: int, block_size: int, p1: int, p2: int,
              pre_filter_cap: int, uniqueness: int, disp12_max_diff: int, threads: int):
    """OpenCV's StereoSGBM matching in MODE_SGBM_3WAY before its median and speckle filters,
    compiled (core/fused_sgbm.c; OpenCV's to the bit): two (H, W) uint8 grey images and the
    matcher's parameters as cv2.StereoSGBM_create takes them -> (H, W) int16 disparities in 1/16
    px, (min_disparity - 1) * 16 where there is none; or None where the kernel cannot serve
    (``DRISF_KERNEL=eager``, no compiler, a CPU without AVX2, a number of disparities that is no
    multiple of ``sgbm_lanes()``, P2 past int16, an image no wider than the search range and half
    the block)."""
    import numpy as np

    left = np.ascontiguousarray(left, dtype=np.uint8)
    right = np.ascontiguousarray(right, dtype=np.uint8)
    if left.ndim != 2 or left.shape != right.shape:
        msg = f'sgbm_3way takes two grey images of one size, not {left.shape} and {right.shape}'
        raise ValueError(msg)
    lib = _numpy_library()
    if lib is None:
        return None
    h, w = left.shape
    out = np.empty((h, w), np.int16)
    code = lib.drisf_sgbm_3way(h, w, left.ctypes.data, right.ctypes.data, int(min_disparity), int(num_disparities),
                               int(block_size), int(p1), int(p2), int(pre_filter_cap), int(uniqueness),
                               int(disp12_max_diff), out.ctypes.data, max(int(threads), 1))
    if code == 2:
        raise MemoryError('the SGBM kernel could not allocate its row buffers')
    return out if code == 0 else None


def sgbm_disparity(fixed, min_fixed: int, doffs: float, keep=None):
    """stereo.py's disparity from the matcher's (H, W) int16 output (rows may be a padded image's,
    any row stride), compiled (numpy's float32 steps to the bit): fixed / 16 - float32(doffs)
    where fixed >= ``min_fixed``, ``keep`` (H, W) bool if given, and the result is above 0 ->
    ((H, W) float32 disparity, 0.0 elsewhere; (H, W) bool valid), or None where the kernel cannot
    serve."""
    import numpy as np

    lib = _numpy_library()
    if lib is None:
        return None
    if fixed.dtype != np.int16 or fixed.ndim != 2 or fixed.strides[1] != 2 or fixed.strides[0] % 2:
        fixed = np.ascontiguousarray(fixed, dtype=np.int16)
    h, w = fixed.shape
    kept = None
    if keep is not None:
        if keep.shape != (h, w):
            msg = f'sgbm_disparity: keep is {keep.shape}, the disparities {fixed.shape}'
            raise ValueError(msg)
        kept = np.ascontiguousarray(keep, dtype=np.bool_)
    disp = np.empty((h, w), np.float32)
    valid = np.empty((h, w), np.bool_)
    lib.drisf_sgbm_disparity(h, w, fixed.strides[0] // 2, fixed.ctypes.data, int(min_fixed), float(doffs),
                             None if kept is None else kept.ctypes.data, disp.ctypes.data, valid.ctypes.data)
    return disp, valid


def filter_speckles(image, new_val: int, max_size: int, max_diff: int) -> bool:
    """cv2.filterSpeckles(image, new_val, max_size, max_diff) on a C-contiguous (H, W) int16
    image in place, compiled (OpenCV's pixels to the bit, in ~2/3 of its time). False
    (the image untouched) where the kernel cannot serve."""
    import numpy as np

    if image.dtype != np.int16 or image.ndim != 2 or not image.flags.c_contiguous or not image.flags.writeable:
        msg = f'filter_speckles takes a writable C-contiguous (H, W) int16 image, not {image.dtype} {image.shape}'
        raise ValueError(msg)
    lib = _numpy_library()
    if lib is None:
        return False
    h, w = image.shape
    labels = np.empty(h * w, np.int32)
    parent = np.empty(h * w + 1, np.int32)
    size = np.empty(h * w + 1, np.int32)
    lib.drisf_filter_speckles(h, w, w, image.ctypes.data, int(new_val), int(max_size), int(max_diff), labels.ctypes.data,
                              parent.ctypes.data, size.ctypes.data)
    return True


def sgbm_lanes() -> int:
    """The int16 lanes of the SGBM kernel's vectors here (32 with AVX-512BW, 16 with AVX2), or 0
    where it cannot serve."""
    lib = _numpy_library()
    return 0 if lib is None else int(lib.drisf_sgbm_lanes())


def cloud_records(camera, disparity, scene_flow, instances, stride: int, min_disparity: float, dtype):
    """ros/outputs.py's scene-flow cloud records, compiled (numpy's to the bit): (H, W) float32
    disparity, (H, W, 3) float32 scene flow and (H, W) int32 instances at every ``stride``-th
    row and column -> (N,) records of the 28-byte structured ``dtype`` (x y z dx dy dz float32,
    instance uint32), or None where the kernel cannot serve."""
    import numpy as np

    if np.dtype(dtype).itemsize != 28:
        msg = f'the cloud kernel writes 28-byte records (x y z dx dy dz float32, instance uint32), not {np.dtype(dtype)}'
        raise ValueError(msg)
    lib = _numpy_library()
    if lib is None:
        return None
    d = np.ascontiguousarray(disparity, dtype=np.float32)
    sf = np.ascontiguousarray(scene_flow, dtype=np.float32)
    ids = np.ascontiguousarray(instances, dtype=np.int32)
    h, w = d.shape
    out = np.empty(len(range(0, h, stride)) * len(range(0, w, stride)), dtype)
    n = lib.drisf_cloud_records(h, w, stride, d.ctypes.data, sf.ctypes.data, ids.ctypes.data, camera.fx, camera.fy,
                                camera.cx, camera.cy, camera.fxb, float(min_disparity), out.ctypes.data)
    return out[:n]


def disparity_picture(disparity, valid, max_disp: float, tables):
    """viz/colour.py's disparity picture of (H, W) ``disparity`` at saturation ``max_disp`` (> 0),
    compiled: (H, W, 3) uint8, or None where the kernel cannot serve. ``tables``: the float64 upper
    bin edges (7), float32 bin starts (8) and reciprocal widths (7), and float32 knots (8, 3)."""
    import numpy as np

    lib = _numpy_library()
    if lib is None:
        return None
    d = np.ascontiguousarray(disparity, dtype=np.float32)
    mask = _picture_mask(valid, d.shape)
    edges, starts, scales, knots = (np.ascontiguousarray(t) for t in tables)
    out = np.empty((*d.shape, 3), np.uint8)
    lib.drisf_disparity_picture(d.size, d.ctypes.data, mask.ctypes.data if mask is not None else None, float(max_disp),
                                edges.ctypes.data, starts.ctypes.data, scales.ctypes.data, knots.ctypes.data,
                                out.ctypes.data, torch.get_num_threads())
    return out


def table_picture(ids, lo: int, table):
    """``table[ids - lo]`` for int64 ``ids`` (all in [lo, lo + len(table))) and an (n, 3) uint8
    ``table``, compiled: (..., 3) uint8, or None where the kernel cannot serve."""
    import numpy as np

    lib = _numpy_library()
    if lib is None:
        return None
    ids = np.ascontiguousarray(ids, dtype=np.int64)
    table = np.ascontiguousarray(table, dtype=np.uint8)
    out = np.empty((*ids.shape, 3), np.uint8)
    lib.drisf_table_picture(ids.size, ids.ctypes.data, int(lo), table.ctypes.data, out.ctypes.data, torch.get_num_threads())
    return out


def component_stats(labels, n: int):
    """The (n, 5) int32 statistics cv2.connectedComponentsWithStats gives labels 1 .. n - 1 of the
    (h, w) int32 or int64 label image ``labels`` (its CC_STAT_* columns; other values are not
    counted, and row 0, the background's, is zeros), compiled, or None where the kernel cannot serve."""
    import numpy as np

    lib = _numpy_library()
    if lib is None:
        return None
    wide = np.asarray(labels).dtype == np.int64
    labels = np.ascontiguousarray(labels, dtype=np.int64 if wide else np.int32)
    stats = np.zeros((n, 5), np.int32)
    stats_of = lib.drisf_component_stats64 if wide else lib.drisf_component_stats
    stats_of(labels.shape[0], labels.shape[1], labels.ctypes.data, int(n), stats.ctypes.data)
    return stats


def id_counts(ids: torch.Tensor, where: torch.Tensor, lo: int, span: int) -> list[int] | None:
    """How many pixels of the int64 CPU ``ids`` where the bool ``where`` hold each id lo .. lo +
    span - 1, compiled, or None where the kernel cannot serve."""
    lib = _numpy_library()
    if lib is None or ids.dtype != torch.int64 or ids.device.type != 'cpu' or where.shape != ids.shape:
        return None
    flat, flags = ids.contiguous(), where.to(torch.bool).contiguous()
    counts = torch.empty(span + 1, dtype=torch.int64)
    lib.drisf_id_counts(flat.numel(), flat.data_ptr(), flags.data_ptr(), int(lo), int(span), counts.data_ptr())
    return counts[:span].tolist()


def records_gradient(*tensors: torch.Tensor) -> bool:
    """Whether autograd records through any of ``tensors`` here (the kernels record nothing)."""
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def _numpy_library() -> ctypes.CDLL | None:
    """The float32 library for the numpy callers (viz/colour.py's pictures, the point cloud, the
    motion prior's flow), or None where it cannot serve (``DRISF_KERNEL=eager``, no compiler: they
    then use numpy)."""
    if resolve_kernel('auto') == 'eager':
        return None
    try:
        return library(False)
    except KernelUnavailable:
        return None


def _picture_mask(valid, shape):
    """``valid`` broadcast to ``shape`` as contiguous uint8 (kept alive by the caller), or None."""
    import numpy as np

    if valid is None:
        return None
    return np.ascontiguousarray(np.broadcast_to(np.asarray(valid, dtype=bool), shape)).view(np.uint8)


def wheel_picture(vectors, valid, max_norm: float | None, wheel):
    """viz/colour.py's flow (``vectors`` (..., 2)) or scene-flow ((..., 3)) picture on the colour
    ``wheel`` ((n, 3) float32 in [0, 1]), compiled: (..., 3) uint8, or None where the kernel
    cannot serve (``DRISF_KERNEL=eager``, no compiler; the pictures then use numpy). Arrays are
    numpy; ``max_norm`` None or <= 0: the largest usable norm (1 when there is none)."""
    import numpy as np

    lib = _numpy_library()
    if lib is None:
        return None
    x = np.ascontiguousarray(vectors, dtype=np.float32)
    components = x.shape[-1]
    n = x.size // components
    mask = _picture_mask(valid, x.shape[:-1])
    mask_ptr = mask.ctypes.data if mask is not None else None
    if max_norm is None or max_norm <= 0:
        largest = lib.drisf_max_norm(n, components, x.ctypes.data, mask_ptr)
        max_norm = largest if largest >= 0 else 1.0
    out = np.empty((*x.shape[:-1], 3), np.uint8)
    uv = np.empty((n, 2), np.float32)
    need = np.empty(n, np.uint8)
    grey = np.empty(n, np.uint8)
    threads = torch.get_num_threads()
    lib.drisf_wheel_vectors(n, components, x.ctypes.data, mask_ptr, components - 2, max(float(max_norm), 1e-9),
                            uv.ctypes.data, need.ctypes.data, grey.ctypes.data, threads)
    # The wheel angle by numpy's vectorised arctan2, as colour.py's _wheel_colour computes it.
    u, v = uv[:, 0], uv[:, 1]
    angle = np.ascontiguousarray(np.arctan2(-(v + np.float32(0.0)), -u) / np.float32(np.pi), dtype=np.float32)
    lib.drisf_wheel_colours(n, uv.ctypes.data, angle.ctypes.data, need.ctypes.data, grey.ctypes.data, wheel.ctypes.data,
                            len(wheel), out.ctypes.data, threads)
    return out
