"""The single entry point: configuration + two stereo sets -> scene flow, motions, ego motion.

The node, the replay, the evaluation and the benchmarks all call ``SceneFlowPipeline.step``.
"""

from __future__ import annotations

import logging
import time
import zlib
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from collections import deque
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
import torch

from drisf_ros.allocator import keep_freed_memory
from drisf_ros.core import fused
from drisf_ros.cue_process import CueProcess, CueProcessLost
from drisf_ros.options import CUE_WORKER_CHOICES as CUE_WORKERS
from drisf_ros.core.assign import AssignConfig, DenseCues, road_pixels
from drisf_ros.core.compose import DenseSceneFlow, EgoMotion, ObjectMotion, motion_outputs
from drisf_ros.core.motion_prior import SolvedEgo, extrapolate, predicted_flows
from drisf_ros.core.scene import EgoAgreement, EgoCheck, MeasuredBackground, SceneSolution, solve_scene
from drisf_ros.core.solver import FrameSolution, InstanceStatus, SolverConfig, pair_masks, smoothed_disparity0
from drisf_ros.core.sparse_ego import SparseEgo, SparseEgoConfig, predicted_pixels, solve_sparse_ego
from drisf_ros.cues.base import CueError, InstanceContext, InstanceMap, RecentCache, SeededFlowProvider
from drisf_ros.core.stereo_set import Cues, StereoFrame, to_grey
from drisf_ros.core.threads import set_torch_threads

LOG = logging.getLogger('drisf_ros.pipeline')

# The ego prior's source (SceneFlowPipeline.ego_prior): a solved ego motion ending at most this
# long before the pair's t0 (s, or spans of the pair when that is longer), out of the last pairs.
PRIOR_MAX_AGE_S = 2.0
PRIOR_MAX_AGE_SPANS = 3.0
SOLVED_KEPT = 8
# Stereo maps (and, in the sparse matcher, features) kept for the last sets: t1, the newest set a
# prefetch paired it with, and the t0 a failed pair keeps, whose next pair then reuses all three.
RECENT_SETS = 3
# Pairs whose cues may be queued at once (step's ``next_frame`` as a tuple): two, so that the cue
# worker starts the pair after next as soon as it ends the next, while this step still solves.
PREFETCH_DEPTH = 2


@dataclass(frozen=True)
class PipelineConfig:
    """Which cue providers run and how the solver is set up.

    Provider names are those of ``drisf_ros.cues.registry``; ``'auto'`` picks PSM-Net on CUDA
    and SGBM on CPU for stereo (``prefer_accuracy`` picks PSM-Net everywhere, as drisf-eval does).
    ``processing_scale`` resizes the images (and the camera) before anything runs; outputs are
    on the resized grid.
    """

    stereo: str = 'auto'
    flow: str = 'dis'
    matches: str = 'none'
    instances: str = 'proposals'
    stereo_options: dict[str, Any] = field(default_factory=dict)
    flow_options: dict[str, Any] = field(default_factory=dict)
    matches_options: dict[str, Any] = field(default_factory=dict)
    instances_options: dict[str, Any] = field(default_factory=dict)
    fallback_stereo: str | None = None
    prefer_accuracy: bool = False
    device: str = 'auto'
    dtype: str = 'float32'
    processing_scale: float = 1.0
    # Torch intra-op threads; None: one fewer than the CPU cores, at least 1 (core.threads).
    torch_threads: int | None = None
    solver: SolverConfig = field(default_factory=SolverConfig)
    # Masks that follow the solved motions, and the raw-cue fallback (core.assign).
    assign: AssignConfig = field(default_factory=AssignConfig)
    # The background motion must explain the images better than no motion (core.scene).
    ego_check: EgoCheck = field(default_factory=EgoCheck)
    # Where the next pair's cues compute while a pair solves (step's next_frame): 'process' (a
    # child process with its own providers: the cue and solve stages share no interpreter lock,
    # so they really run on two cores), 'thread', or 'auto' (process on the CPU; thread on CUDA,
    # where a second process would hold a second copy of the networks on the GPU).
    cue_worker: str = 'auto'
    # A pair that skipped sets (the stereo sets' ``sequence`` numbers say so) starts its flow
    # search from the static world's flow under a constant-velocity ego prediction
    # (core.motion_prior), where the flow provider can take one (DIS).
    motion_prior: bool = True
    # A pair that skipped sets measures its ego motion from sparse SIFT matches and the t0
    # depth too (core.sparse_ego): the flow search starts from it, the background's solve starts
    # from it, and where the dense solve still fails it is the pair's ego motion.
    sparse_ego: SparseEgoConfig = field(default_factory=SparseEgoConfig)
    # The ego motion's covariance also holds the errors no residual shows, which grow with the
    # step (core.compose.systematic_covariance): a standard deviation per axis of this fraction
    # of the step's length, and these degrees per metre of it. Stereo odometry on KITTI-like
    # cameras errs by ~1-2 % and ~0.01-0.03 deg/m a step; without this term the covariance
    # claimed 3-6x too little on consecutive pairs of the shared sequence, 5-15x on pairs ten
    # sets apart (docs/results.md, "The ego covariance's systematic term"). (0, 0): the
    # residuals' covariance alone.
    ego_systematic: tuple[float, float] = (0.01, 0.01)

    def with_external_instances(self) -> PipelineConfig:
        """The input's masks instead of the proposals (a bag or stream that carries them); the
        proposals' own options (``instances_options``) go with them."""
        if self.instances != 'proposals':
            return self
        return replace(self, instances='external', instances_options={})


@dataclass
class SceneFlowResult:
    """Everything one pair produces, as numpy arrays (see drisf_ros.core.compose for meanings).

    Dense maps are on the (processed) t0 left grid; ``camera`` is the processed camera.
    """

    stamp0: float
    stamp1: float
    camera: Any
    disparity0: np.ndarray
    disparity_warp: np.ndarray
    flow_rigid: np.ndarray
    scene_flow: np.ndarray
    valid: np.ndarray
    instances: np.ndarray
    motion_source: np.ndarray
    raw_kept: np.ndarray
    ego: EgoMotion
    objects: list[ObjectMotion]
    statuses: list[InstanceStatus]
    cues: Cues
    timings_ms: dict[str, float]
    providers: dict[str, str]
    # The ego check's photometric medians (core.scene.EgoCheck); None when it did not run.
    ego_agreement: EgoAgreement | None = None

    @property
    def dt(self) -> float:
        return self.stamp1 - self.stamp0


def resolve_device(device: str) -> str:
    if device == 'auto':
        return 'cuda' if torch.cuda.is_available() else 'cpu'
    if device.startswith('cuda') and not torch.cuda.is_available():
        msg = f"device '{device}' was asked for but torch sees no CUDA device; use device 'cpu' or 'auto'"
        raise RuntimeError(msg)
    return device


def resize_frame(frame: StereoFrame, scale: float) -> StereoFrame:
    if scale == 1.0:
        return frame
    cam = frame.camera.scaled(scale)
    size = (cam.width, cam.height)
    left = cv2.resize(frame.left, size, interpolation=cv2.INTER_AREA)
    right = cv2.resize(frame.right, size, interpolation=cv2.INTER_AREA)
    inst = None
    if frame.instances is not None:
        inst = cv2.resize(frame.instances.astype(np.int32), size, interpolation=cv2.INTER_NEAREST)
    return replace(frame, left=left, right=right, camera=cam, instances=inst)


class SceneFlowPipeline:
    """Cue providers + solver + composition, with a one-frame stereo cache.

    Consecutive calls ``step(a, b)``, ``step(b, c)`` reuse the disparity of ``b``.
    """

    def __init__(self, config: PipelineConfig | None = None) -> None:
        from drisf_ros.cues import registry

        self.config = config or PipelineConfig()
        set_torch_threads(self.config.torch_threads)
        keep_freed_memory()  # per process: a pair's arrays reuse the last pair's memory (allocator.py)
        self.device = resolve_device(self.config.device)
        self.dtype = {'float32': torch.float32, 'float64': torch.float64}[self.config.dtype]
        stereo_name = self.config.stereo
        if stereo_name == 'auto':
            stereo_name = registry.best_stereo(self.device, self.config.prefer_accuracy)
        stereo_opts = dict(self.config.stereo_options)
        if stereo_name == 'psmnet':
            stereo_opts.setdefault('device', self.device)
        self.stereo = registry.make_stereo(stereo_name, fallback=self.config.fallback_stereo, **stereo_opts)
        flow_name = registry.best_flow(self.device, self.config.prefer_accuracy) if self.config.flow == 'auto' else self.config.flow
        # 'device' binds to make_flow's own argument: passed only to providers that take one (RAFT).
        self.flow = registry.make_flow(flow_name, **{'device': self.device, **self.config.flow_options})
        self.matches = registry.make_matches(self.config.matches, **self.config.matches_options)
        self.instance_provider = registry.make_instances(self.config.instances, **self.config.instances_options)
        self.providers = {
            'stereo': self.stereo.name,
            'flow': self.flow.name,
            'matches': self.matches.name if self.matches is not None else 'none',
            'instances': self.instance_provider.name,
            'device': self.device,
            # Built here (a first use compiles it, ~3 s), not on the first frame.
            'solver_kernel': 'fused' if fused.available(self.config.solver.gauss_newton.kernel, self.dtype,
                                                        torch.device(self.device)) else 'eager',
        }
        LOG.info('cue providers: %s', ', '.join(f'{k}={v}' for k, v in self.providers.items()))
        # The providers the configuration built: a child process builds the same ones, so it can
        # stand in for this pipeline only while these are still the ones in use (_started_worker).
        self._configured_providers = self._provider_objects()  # (the objects: kept alive, compared by identity)
        self._stereo_cache: RecentCache[tuple[np.ndarray, np.ndarray]] = RecentCache(RECENT_SETS)
        # The next pairs' cues, computing on a second thread or process while this pair solves
        # (step's ``next_frame``), in order: (frame0, frame1, future), at most PREFETCH_DEPTH. One
        # worker: the providers are not shared.
        self._prefetched: deque[tuple[StereoFrame, StereoFrame, Future]] = deque()
        self._cue_worker: CueProcess | ThreadPoolExecutor | None = None
        if self.config.cue_worker not in CUE_WORKERS:
            msg = f"cue_worker must be one of {', '.join(CUE_WORKERS)}; got {self.config.cue_worker!r}"
            raise ValueError(msg)
        self.cue_worker_kind = (self.config.cue_worker if self.config.cue_worker != 'auto'
                                else 'process' if torch.device(self.device).type == 'cpu' else 'thread')
        # The last pairs solved, newest last (the ego prior's source; see ego_prior).
        self._solved: list[SolvedEgo] = []
        # The sparse ego motion's own SIFT matchers when no matches provider is configured, by
        # detection scale (SparseEgoConfig.feature_scale), and the thread they detect on (all
        # built on first use).
        self._sparse_matchers: dict[float, Any] = {}
        self._sparse_executor: ThreadPoolExecutor | None = None

    def _disparity(self, frame: StereoFrame) -> tuple[np.ndarray, np.ndarray]:
        # Stamp, size and a checksum of a pixel subsample identify the set cheaply.
        key = (
            frame.stamp,
            frame.left.shape,
            zlib.crc32(np.ascontiguousarray(frame.left[::7, ::5]).tobytes()),
            zlib.crc32(np.ascontiguousarray(frame.right[::7, ::5]).tobytes()),
        )
        return self._stereo_cache.recall(key, lambda: self.stereo.disparity(frame.left, frame.right, frame.camera))

    def ego_prior(self, frame0: StereoFrame, frame1: StereoFrame, previous_t0: float | None = None) -> np.ndarray | None:
        """The predicted ego motion E (4, 4) for the pair (frame0, frame1), or None.

        Only for a pair that skipped sets (both ``sequence`` numbers known and more than one
        apart): the constant-velocity extrapolation of the newest solved ego motion that ended
        no later than the start of the pair ending at ``frame0``, and at most
        ``PRIOR_MAX_AGE_SPANS`` of this pair's spans (or ``PRIOR_MAX_AGE_S``) before ``frame0``.
        Those pairs are solved by the time this pair's cues start whether or not they compute
        while the previous pair solves (step's ``next_frame``), so overlap and one set at a time
        give the same results. ``previous_t0``: the start of the pair ending at ``frame0`` when
        it is not solved yet (the prefetch); otherwise it is looked up.
        """
        if not self.config.motion_prior or not skips_sets(frame0, frame1):
            return None
        if previous_t0 is None:
            previous = next((p for p in reversed(self._solved) if p.stamp1 == frame0.stamp), None)
            if previous is None:
                return None
            previous_t0 = previous.stamp0
        dt = frame1.stamp - frame0.stamp
        oldest = frame0.stamp - max(PRIOR_MAX_AGE_S, PRIOR_MAX_AGE_SPANS * dt)
        source = next((p for p in reversed(self._solved)
                       if p.motion is not None and oldest <= p.stamp1 <= previous_t0), None)
        return None if source is None else extrapolate(source, dt)

    def compute_cues(self, frame0: StereoFrame, frame1: StereoFrame, ego_prior: np.ndarray | None = None, *,
                     sparse_ego: bool = True) -> Cues:
        """The cues of one pair; ``ego_prior`` (E, (4, 4)): start the flow search from the static
        world's flow under that ego motion, where the flow provider can (``seeded_flow``). A pair
        that skipped sets measures its sparse ego motion first (PipelineConfig.sparse_ego); where
        that succeeds it is the start instead (measured on this pair, not predicted);
        ``sparse_ego=False`` skips that measurement."""
        timings: dict[str, float] = {}
        measure_sparse = sparse_ego and self.config.sparse_ego.enabled and skips_sets(frame0, frame1)
        pending: Future | None = None
        scale = self.config.sparse_ego.feature_scale if self.matches is None else 1.0
        if measure_sparse and self.matches is None:
            # t1's features (t0's are the last pair's t1's) are detected beside the stereo
            # matching: both release the interpreter lock, and a core is often idle meanwhile (the
            # solve stage of the pair before takes less than this stage).
            pending = self._sparse_pool().submit(self._sparse_matches, frame0, frame1, scale)
        t = time.perf_counter()
        d0, v0 = self._disparity(frame0)
        d1, v1 = self._disparity(frame1)
        timings['stereo'] = (time.perf_counter() - t) * 1e3
        matches = None
        if self.matches is not None:
            t = time.perf_counter()
            matches = self.matches.matches(frame0.left, frame1.left)
            timings['matches'] = (time.perf_counter() - t) * 1e3
        sparse = None
        if measure_sparse:
            # (Its time: the wait for the matches after the stereo, and the PnP.)
            t = time.perf_counter()
            found = _matches_or_none(lambda: matches if pending is None else pending.result())
            sparse = self._sparse_ego(frame0, frame1, found, (d0, v0), (d1, v1), ego_prior, scale)
            if not sparse.ok and scale < 1.0:
                # Keypoints found at a reduced scale serve short spans; a pair they cannot place
                # (most often a long span) is measured again at full scale.
                full = _matches_or_none(lambda: self._sparse_matches(frame0, frame1, 1.0))
                sparse = self._sparse_ego(frame0, frame1, full, (d0, v0), (d1, v1), ego_prior, 1.0)
            timings['sparse_ego'] = (time.perf_counter() - t) * 1e3
            if sparse.ok:
                ego_prior = np.linalg.inv(sparse.motion)
        t = time.perf_counter()
        seeded = ego_prior is not None and isinstance(self.flow, SeededFlowProvider)
        if seeded:
            forward, backward = predicted_flows(frame0.camera, ego_prior, d0, v0, d1, v1)
            timings['flow_prior'] = (time.perf_counter() - t) * 1e3
            flow, flow_valid = self.flow.seeded_flow(frame0.left, frame1.left, forward, backward)
        else:
            flow, flow_valid = self.flow.flow(frame0.left, frame1.left)
        timings['flow'] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        context = InstanceContext(
            left0=frame0.left,
            left1=frame1.left,
            camera=frame0.camera,
            disparity0=d0,
            valid0=v0,
            disparity1=d1,
            valid1=v1,
            flow=flow,
            flow_valid=flow_valid,
            external=frame0.instances,
            static_motion=sparse.motion if sparse is not None and sparse.ok else None,
        )
        inst: InstanceMap = self.instance_provider.instances(context)
        timings['instances'] = (time.perf_counter() - t) * 1e3
        instances = inst.ids.astype(np.int64)
        occluded = smoothed1 = smoothed0 = road = None
        if self.device == 'cpu':
            # The solve's inputs from the pair and its first instance map, here beside the
            # previous pair's solve (on a GPU the solve computes them there, faster than here
            # plus the copy).
            t = time.perf_counter()
            occluded, smoothed1 = self._pair_masks(d0, d1, v1, flow)
            smoothed0 = self._smoothed0(d0, v0, instances)
            if self.config.assign.enabled:
                road = road_pixels(frame0.camera, d0, v0, self.config.assign)
            timings['solve_inputs'] = (time.perf_counter() - t) * 1e3
        return Cues(
            disparity0=d0,
            valid0=v0,
            disparity1=d1,
            valid1=v1,
            flow=flow,
            flow_valid=flow_valid,
            instances=instances,
            grey0=to_grey(frame0.left),
            grey1=to_grey(frame1.left),
            matches=matches,
            instance_classes=inst.classes,
            instance_scores=inst.scores,
            providers=dict(self.providers),
            timings_ms=timings,
            flow_seeded=seeded,
            sparse_ego=sparse,
            occluded=occluded,
            smoothed_disparity1=smoothed1,
            smoothed_disparity0=smoothed0,
            road=road,
        )

    def _tensor(self, a: np.ndarray, dtype: torch.dtype | None = None) -> torch.Tensor:
        """A cue array as the solve takes it: contiguous, on this pipeline's device."""
        return torch.as_tensor(np.ascontiguousarray(a), device=self.device, dtype=dtype)

    @torch.no_grad()
    def _smoothed0(self, d0: np.ndarray, v0: np.ndarray, instances: np.ndarray) -> np.ndarray:
        """core.solver.smoothed_disparity0 on the cues as the first solve will see them (as
        _pair_masks)."""
        return smoothed_disparity0(self._tensor(d0, self.dtype), self._tensor(v0), self._tensor(instances, torch.long),
                                   self.config.solver).numpy()

    @torch.no_grad()
    def _pair_masks(self, d0: np.ndarray, d1: np.ndarray, v1: np.ndarray, flow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """core.solver.pair_masks on the cues as the solve will see them (this pipeline's dtype;
        a CPU pipeline only: the results come back as numpy)."""
        occluded, smoothed = pair_masks(self._tensor(d0, self.dtype), self._tensor(d1, self.dtype), self._tensor(v1),
                                        self._tensor(flow, self.dtype), self.config.solver)
        return occluded.numpy(), smoothed.numpy()

    def _sparse_ego(self, frame0: StereoFrame, frame1: StereoFrame, found: np.ndarray,
                    depth0: tuple[np.ndarray, np.ndarray], depth1: tuple[np.ndarray, np.ndarray],
                    ego_prior: np.ndarray | None, scale: float) -> SparseEgo:
        """The sparse ego motion from the matches ``found`` (keypoints detected at ``scale``), or
        else from guided matches of the same matcher."""
        cfg = replace(self.config.sparse_ego, feature_scale=scale)
        sparse = solve_sparse_ego(frame0.camera, found, *depth0, cfg, *depth1)
        if not sparse.ok:
            matcher = self.matches if self.matches is not None else self._sparse_matchers.get(scale)
            sparse = self._guided_sparse_ego(frame0, frame1, found, depth0, depth1, sparse, ego_prior, cfg, matcher)
        return sparse

    def _guided_sparse_ego(self, frame0: StereoFrame, frame1: StereoFrame, found: np.ndarray,
                           depth0: tuple[np.ndarray, np.ndarray], depth1: tuple[np.ndarray, np.ndarray],
                           failed: SparseEgo, ego_prior: np.ndarray | None, cfg: SparseEgoConfig, matcher: Any) -> SparseEgo:
        """The sparse ego motion from guided matches of ``matcher`` where the plain ones gave none
        (SparseEgoConfig): a rough motion predicts where every keypoint lands. The rough motions
        tried: one from fewer of the plain matches, then the ego prior (the constant-velocity
        prediction), where there is one."""
        if cfg.guided_radius_px <= 0 or not hasattr(matcher, 'guided'):
            return failed
        camera = frame0.camera
        rough = solve_sparse_ego(camera, found, *depth0, cfg.for_hypothesis(), *depth1)
        hypotheses = ([rough.motion] if rough.ok else []) + ([np.linalg.inv(ego_prior)] if ego_prior is not None else [])
        for motion in hypotheses:
            # Predicted from the view that sees the scene farther (driving forward: t0) into the
            # nearer one, where the radius spans less of the scene and so holds fewer wrong candidates.
            from_t1 = bool(motion[2, 3] > 0)  # X1 = T X0 further away: the camera moved back
            towards, (disparity, valid) = (np.linalg.inv(motion), depth1) if from_t1 else (motion, depth0)
            guided = matcher.guided(frame0.left, frame1.left,
                                    lambda pixels, m=towards, d=disparity, v=valid: predicted_pixels(camera, m, pixels, d, v),
                                    cfg.guided_radius_px, cfg.guided_ratio, from_t1=from_t1)
            result = solve_sparse_ego(camera, guided, *depth0, cfg, *depth1)
            if result.ok:
                return replace(result, guided=True)
        return failed

    def _sparse_pool(self) -> ThreadPoolExecutor:
        if self._sparse_executor is None:
            self._sparse_executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix='drisf_sparse')
        return self._sparse_executor

    def _sparse_matches(self, frame0: StereoFrame, frame1: StereoFrame, scale: float = 1.0) -> np.ndarray:
        matcher = self._sparse_matchers.get(scale)
        if matcher is None:
            from drisf_ros.cues.matches import SiftMatches

            matcher = self._sparse_matchers[scale] = SiftMatches(detect_scale=scale)
        return matcher.matches(frame0.left, frame1.left)

    def solve(self, camera, cues: Cues) -> tuple[FrameSolution, DenseSceneFlow]:
        """The solve stage (core.scene.solve_scene): motions, refined masks, dense outputs."""
        scene = self.solve_scene(camera, cues)
        return scene.solution, scene.dense

    def solve_scene(self, camera, cues: Cues) -> SceneSolution:
        """The solve stage on ``cues``, with their sparse ego motion (where measured and ok) as
        the background's measured motion (core.scene.MeasuredBackground)."""
        tens = self._tensor
        dense_cues = DenseCues(
            camera=camera,
            disparity0=tens(cues.disparity0, self.dtype),
            valid0=tens(cues.valid0),
            disparity1=tens(cues.disparity1, self.dtype),
            valid1=tens(cues.valid1),
            flow=tens(cues.flow, self.dtype),
            flow_valid=tens(cues.flow_valid),
            grey0=tens(cues.grey0, self.dtype),
            grey1=tens(cues.grey1, self.dtype),
            occluded=tens(cues.occluded) if cues.occluded is not None else None,
            smoothed_disparity1=tens(cues.smoothed_disparity1, self.dtype) if cues.smoothed_disparity1 is not None else None,
            smoothed_disparity0=tens(cues.smoothed_disparity0, self.dtype) if cues.smoothed_disparity0 is not None else None,
            road=tens(cues.road) if cues.road is not None else None,
        )
        matches = tens(cues.matches, self.dtype) if cues.matches is not None else None
        sparse = cues.measured_ego
        measured = (MeasuredBackground(tens(sparse.motion, self.dtype), tens(sparse.covariance, self.dtype), sparse.matches,
                                       sparse.inliers) if sparse is not None else None)
        # Where the sparse matches found no motion the two views share little: the dense motion
        # must pass the stricter photometric check (EgoCheck.for_unmatched).
        unmatched = cues.sparse_ego is not None and sparse is None
        check = self.config.ego_check.for_unmatched() if unmatched else self.config.ego_check
        return solve_scene(camera, tens(cues.instances, torch.long), dense_cues, self.config.solver,
                           self.config.assign, matches=matches, ego_check=check, measured_background=measured)

    def _resized_cues(self, frame0: StereoFrame, frame1: StereoFrame, ego_prior: np.ndarray | None = None,
                      sparse_ego: bool = True) -> Cues:
        with torch.inference_mode():
            return self.compute_cues(resize_frame(frame0, self.config.processing_scale),
                                     resize_frame(frame1, self.config.processing_scale), ego_prior, sparse_ego=sparse_ego)

    def _cues_now(self, frame0: StereoFrame, frame1: StereoFrame, ego_prior: np.ndarray | None = None, *,
                  sparse_ego: bool = True) -> Cues:
        """This pair's cues, now: by the cue worker once there is one (the recent sets' stereo maps
        and features are cached there, and its providers serve one thread at a time), else here."""
        worker = self._cue_worker
        if worker is not None:
            try:
                if isinstance(worker, CueProcess):
                    return worker.submit(frame0, frame1, ego_prior, sparse_ego).result()
                return worker.submit(self._resized_cues, frame0, frame1, ego_prior, sparse_ego).result()
            except CueProcessLost as err:
                self._cue_process_lost(err)  # then computed here
        return self._resized_cues(frame0, frame1, ego_prior, sparse_ego)

    def _take_prefetched(self, frame0: StereoFrame, frame1: StereoFrame) -> Cues | None:
        """The prefetched cues when the first queued are this pair's; otherwise wait for every
        prefetch to end (the providers are not thread-safe) and drop them all (a stream that
        pairs otherwise has left the order they were queued in)."""
        if not self._prefetched:
            return None
        p0, p1, future = self._prefetched[0]
        if p0 is frame0 and p1 is frame1:
            self._prefetched.popleft()
            try:
                return future.result()  # a provider error surfaces here, as it would have sequentially
            except CueProcessLost as err:
                self._cue_process_lost(err)  # this pair's cues are then computed here
                self._drop_prefetched()
                return None
        self._drop_prefetched()
        return None

    def _drop_prefetched(self) -> None:
        while self._prefetched:
            _, _, future = self._prefetched.popleft()
            try:
                future.result()
            except CueProcessLost as err:
                self._cue_process_lost(err)
            except Exception:  # noqa: BLE001 - another pair's cues: its error is not this pair's
                LOG.debug('dropped prefetched cues whose computation raised', exc_info=True)

    def _queued(self, frame0: StereoFrame, frame1: StereoFrame) -> bool:
        return any(p0 is frame0 and p1 is frame1 for p0, p1, _ in self._prefetched)

    def start_workers(self, timeout: float | None = 120.0) -> None:
        """Start the cue worker now and wait until it is ready, rather than with the first
        prefetch: a child process takes ~1-2 s to import and build its providers, which a live
        node's first pair would otherwise span (40 sets of a 30 Hz camera). A child that cannot
        start is logged and the cues compute in this process."""
        worker = self._started_worker()
        if isinstance(worker, CueProcess):
            try:
                worker.wait_ready(timeout)
            except CueProcessLost as err:
                self._cue_process_lost(err)
            except TimeoutError:
                LOG.warning('the cue process is not ready after %.0f s; the first pairs wait for it', timeout)

    def _provider_objects(self) -> tuple[Any, ...]:
        return (self.stereo, self.flow, self.matches, self.instance_provider)

    def _providers_replaced(self) -> bool:
        return any(a is not b for a, b in zip(self._provider_objects(), self._configured_providers))

    def _started_worker(self) -> CueProcess | ThreadPoolExecutor:
        if self._cue_worker is None:
            if self.cue_worker_kind == 'process' and self._providers_replaced():
                # Providers set on this object after it was built (a test double, a model loaded
                # by hand): a child built from the configuration would compute other cues.
                LOG.info('cue providers replaced after construction: the cues compute on a thread, not in a child process')
                self.cue_worker_kind = 'thread'
            if self.cue_worker_kind == 'process':
                self._cue_worker = CueProcess(self.config)
            else:
                threads = self.config.torch_threads

                def init() -> None:
                    set_torch_threads(threads)

                self._cue_worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix='drisf_cues', initializer=init)
        return self._cue_worker

    def _prefetch(self, frame0: StereoFrame, frame1: StereoFrame, ego_prior: np.ndarray | None = None) -> None:
        self._started_worker()
        if isinstance(self._cue_worker, CueProcess):
            future = self._cue_worker.submit(frame0, frame1, ego_prior)
        else:
            future = self._cue_worker.submit(self._resized_cues, frame0, frame1, ego_prior)
        self._prefetched.append((frame0, frame1, future))

    def _cue_process_lost(self, err: BaseException) -> None:
        """The child died (killed, out of memory): the cues compute in this process from now on.
        Reported once: the other requests queued in the dead child fail too, after it is gone."""
        if not isinstance(self._cue_worker, CueProcess):
            return
        LOG.error('the cue process ended unexpectedly (%s); computing cues in this process from now on', err)
        self._cue_worker.shutdown(wait=False)
        self._cue_worker = None
        self.cue_worker_kind = 'thread'

    def _close_worker(self) -> None:
        if self._cue_worker is not None:
            self._cue_worker.shutdown(wait=True)
            self._cue_worker = None

    def close(self) -> None:
        """End the cue worker (a child process on the CPU) and the sparse matcher's thread; a
        later step starts new ones."""
        self.reset()
        self._close_worker()
        if self._sparse_executor is not None:
            self._sparse_executor.shutdown(wait=True)
            self._sparse_executor = None

    @torch.inference_mode()
    def step(self, frame0: StereoFrame, frame1: StereoFrame,
             next_frame: StereoFrame | Callable[[], StereoFrame | None] | tuple[StereoFrame, ...] | None = None,
             ) -> SceneFlowResult:
        """Two stereo sets (t0, t1) -> the result; the stamps give dt.

        ``next_frame``: the set expected after t1, or a function asked for it once this pair's
        cues are done (the node takes the newest waiting set then). Its cues with t1 (the pair a
        stream forms next when this one succeeds) are computed on a second thread while this pair
        solves; the next step((frame1, next_frame)) takes them, any other pair computes its own
        (same results). A tuple of the sets expected after t1, in order (the replay reads two
        ahead): the pair of the first two is queued behind the next one's too, where it skips no
        sets (its cues then depend on no solve: no motion prior, no sparse ego motion), so the
        cue worker need not wait for this step between two pairs (PREFETCH_DEPTH at most).
        """
        if frame0.left.shape != frame1.left.shape:
            msg = f'the two stereo sets differ in size: {frame0.left.shape} vs {frame1.left.shape}'
            raise ValueError(msg)
        if not frame1.stamp > frame0.stamp:
            msg = f't1 stamp {frame1.stamp:.9f} s is not after t0 stamp {frame0.stamp:.9f} s'
            raise ValueError(msg)
        start = time.perf_counter()
        f0 = resize_frame(frame0, self.config.processing_scale)
        cues = self._take_prefetched(frame0, frame1) or self._cues_now(frame0, frame1, self.ego_prior(frame0, frame1))
        later: tuple[StereoFrame, ...] = ()
        if isinstance(next_frame, tuple):
            upcoming, later = (next_frame[0], next_frame[1:]) if next_frame else (None, ())
        else:
            upcoming = next_frame() if callable(next_frame) else next_frame
        previous = frame1
        for k, frame in enumerate((upcoming, *later) if upcoming is not None else ()):
            if not (frame.left.shape == previous.left.shape and frame.stamp > previous.stamp):
                break
            if not self._queued(previous, frame):
                # The pair after next only where its cues depend on no solve (none is done yet).
                if k > 0 and (len(self._prefetched) >= PREFETCH_DEPTH or skips_sets(previous, frame)):
                    break
                self._prefetch(previous, frame, self.ego_prior(previous, frame, previous_t0=frame0.stamp) if k == 0 else None)
            previous = frame
        t = time.perf_counter()
        scene = self.solve_scene(f0.camera, cues)
        ego, objects = motion_outputs(scene.solution, frame1.stamp - frame0.stamp, self.config.ego_systematic)
        unseeded_ms = 0.0
        if cues.flow_seeded and not ego.ok and cues.measured_ego is None:
            # A seed from a poor earlier motion can lead the search astray: the pair gets the
            # plain search's cues and solve too (only when the seeded one failed).
            again = time.perf_counter()
            # The sparse motion was measured (and failed) already: the plain cues keep that
            # result, so their solve faces the same stricter ego check (EgoCheck.for_unmatched).
            cues = replace(self._cues_now(frame0, frame1, sparse_ego=False), sparse_ego=cues.sparse_ego)
            scene = self.solve_scene(f0.camera, cues)
            ego, objects = motion_outputs(scene.solution, frame1.stamp - frame0.stamp, self.config.ego_systematic)
            unseeded_ms = (time.perf_counter() - again) * 1e3
        solution, dense = scene.solution, scene.dense
        timings = dict(cues.timings_ms)
        timings['solver'] = (time.perf_counter() - t) * 1e3
        if unseeded_ms:
            timings['unseeded_retry'] = unseeded_ms  # inside 'solver' (and the plain cues' own times above)
        # Parts of 'solver': the instance work that needs the solved background.
        timings.update({f'solver_{k}': v for k, v in scene.timings_ms.items()})
        timings['total'] = (time.perf_counter() - start) * 1e3
        motion = ego.motion.detach().cpu().to(torch.float64).numpy() if ego.ok else None
        self._solved = [*self._solved[1 - SOLVED_KEPT:], SolvedEgo(frame0.stamp, frame1.stamp, motion)]

        def arr(x: torch.Tensor, dtype: type | None = None) -> np.ndarray:
            # No copy where the tensor has the type already: the composed maps are this pair's own.
            a = x.detach().cpu().numpy()
            return a if dtype is None else a.astype(dtype, copy=False)

        return SceneFlowResult(
            stamp0=frame0.stamp,
            stamp1=frame1.stamp,
            camera=f0.camera,
            disparity0=arr(dense.disparity0, np.float32),
            disparity_warp=arr(dense.disparity_warp, np.float32),
            flow_rigid=arr(dense.flow_rigid, np.float32),
            scene_flow=arr(dense.scene_flow, np.float32),
            valid=arr(dense.valid),
            instances=arr(dense.instances, np.int32),
            motion_source=arr(dense.motion_source, np.int32),
            raw_kept=arr(dense.raw_kept),
            ego=_to_cpu64(ego),
            objects=[_to_cpu64(o) for o in objects],
            statuses=solution.statuses,
            cues=cues,
            timings_ms=timings,
            providers=dict(self.providers),
            ego_agreement=scene.ego,
        )

    def reset(self) -> None:
        self._drop_prefetched()
        self._stereo_cache.clear()
        self._solved = []


def _matches_or_none(find: Callable[[], np.ndarray]) -> np.ndarray:
    """The sparse ego motion's matches, or none where the matcher fails: only the pair's extra
    measurement is lost, its dense cues and solve go on."""
    try:
        return find()
    except CueError as err:
        LOG.warning('sparse ego motion: %s', err)
        return np.zeros((0, 4), np.float32)


def skips_sets(frame0: StereoFrame, frame1: StereoFrame) -> bool:
    """The pair's sets are not consecutive in their input (both ``sequence`` numbers known)."""
    return frame0.sequence is not None and frame1.sequence is not None and frame1.sequence - frame0.sequence > 1


def _to_cpu64(obj):
    """Motion dataclasses with their tensors as float64 numpy arrays."""
    fields = {}
    for name, value in vars(obj).items():
        fields[name] = value.detach().cpu().to(torch.float64).numpy() if isinstance(value, torch.Tensor) else value
    return type(obj)(**fields)
