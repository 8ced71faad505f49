"""Shared pieces of the node tests: a private rclpy context, a test node that publishes stereo
sets and records every output, cue-provider doubles, and message builders.

Imported by the test_node_*.py files (pytest puts this folder on sys.path) and, for the shared
checks, by test/bag (its conftest puts this folder on sys.path).
"""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile

from drisf_ros.core.gauss_newton import GaussNewtonConfig
from drisf_ros.core.ransac import RansacConfig
from drisf_ros.core.solver import SolverConfig
from drisf_ros.core.stereo_set import StereoFrame
from msg_adapters.camera_info import camera_info_msgs_from_stereo
from msg_adapters.image import array_to_image
from msg_adapters.stamps import make_header, sec_to_ns

CAMERA_FRAME = 'left_camera_optical'
NODE = '/drisf_node'

# A fast solver for tests: one RANSAC restart, few Gauss-Newton steps.
FAST_SOLVER = SolverConfig(
    ransac=RansacConfig(restarts=1, hypotheses=32),
    gauss_newton=GaussNewtonConfig(max_iterations=8),
)
# The same as node parameters.
FAST_PARAMETERS = {
    'stereo': 'sgbm',
    'flow': 'dis',
    'solver.max_iterations': 8,
    'solver.ransac_restarts': 1,
    'solver.ransac_hypotheses': 32,
}


def domain_id() -> int:
    """One DDS domain per test run, so concurrent runs on this machine do not hear each other."""
    import os

    return int(os.environ.get('DRISF_TEST_DOMAIN_ID', 1 + os.getpid() % 200))


@contextlib.contextmanager
def ros_context() -> Iterator[Any]:
    """A private rclpy context, shut down on exit."""
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


def parameters(**values: Any) -> list[rclpy.parameter.Parameter]:
    """parameter_overrides from keyword values (dots written as __: solver__max_iterations=3)."""
    return [rclpy.parameter.Parameter(k.replace('__', '.'), value=v) for k, v in values.items()]


def image_msgs(frame: StereoFrame, stamp_ns: int, *, encoding: str = 'rgb8', frame_id: str = CAMERA_FRAME) -> tuple[Any, Any, Any, Any]:
    """(left, right, left_info, right_info) messages of one StereoFrame."""
    header = make_header(stamp_ns, frame_id)
    left = array_to_image(frame.left, encoding, header)
    right = array_to_image(frame.right, encoding, header)
    left_info, right_info = camera_info_msgs_from_stereo(frame.camera, header)
    return left, right, left_info, right_info


def instances_msg(ids: np.ndarray, stamp_ns: int, frame_id: str = CAMERA_FRAME) -> Any:
    return array_to_image(ids.astype(np.uint16), '16UC1', make_header(stamp_ns, frame_id))


class Harness:
    """A test node beside the node under test, spun by one executor in this thread."""

    OUTPUTS = {
        'odom': 'nav_msgs/msg/Odometry',
        'scene_flow': 'sensor_msgs/msg/Image',
        'disparity': 'stereo_msgs/msg/DisparityImage',
        'disparity_warped': 'sensor_msgs/msg/Image',
        'flow': 'sensor_msgs/msg/Image',
        'instances': 'sensor_msgs/msg/Image',
        'objects': 'geometry_msgs/msg/PoseArray',
        'objects/motions': 'trajectory_msgs/msg/MultiDOFJointTrajectory',
        'objects/markers': 'visualization_msgs/msg/MarkerArray',
        'objects/motion_array': 'drisf_msgs/msg/ObjectMotionArray',
    }

    def __init__(self, ctx: Any, node: Node, *, outputs: dict[str, str] | None = None, input_qos: QoSProfile | None = None,
                 compressed: bool = False, subscribe: bool = True) -> None:
        from msg_adapters.factory import RCLPY_TYPES

        self.ctx = ctx
        self.node = node
        self.tester = Node('drisf_tester', context=ctx)
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(node)
        self.executor.add_node(self.tester)
        qos = input_qos or QoSProfile(depth=10)
        image_type = RCLPY_TYPES['sensor_msgs/msg/CompressedImage' if compressed else 'sensor_msgs/msg/Image']
        info_type = RCLPY_TYPES['sensor_msgs/msg/CameraInfo']
        suffix = '/compressed' if compressed else ''
        self.pubs = [
            self.tester.create_publisher(image_type, f'left/image_rect{suffix}', qos),
            self.tester.create_publisher(image_type, f'right/image_rect{suffix}', qos),
            self.tester.create_publisher(info_type, 'left/camera_info', qos),
            self.tester.create_publisher(info_type, 'right/camera_info', qos),
        ]
        self.instances_pub = self.tester.create_publisher(RCLPY_TYPES['sensor_msgs/msg/Image'], 'instances', qos)
        self.received: dict[str, list[Any]] = defaultdict(list)
        self.diagnostics: list[Any] = []
        self.subs = []
        if subscribe:
            for name, type_name in (outputs or self.OUTPUTS).items():
                self.subscribe(name, type_name)
        self.subs.append(self.tester.create_subscription(
            RCLPY_TYPES['diagnostic_msgs/msg/DiagnosticArray'], '/diagnostics', self.diagnostics.append, 50))
        self.statuses: list[Any] = []  # ~/status: one array per set the node answered
        self.subs.append(self.tester.create_subscription(
            RCLPY_TYPES['diagnostic_msgs/msg/DiagnosticArray'], f'{NODE}/status', self.statuses.append, 50))

    def subscribe(self, name: str, type_name: str) -> Any:
        from msg_adapters.factory import RCLPY_TYPES

        sub = self.tester.create_subscription(RCLPY_TYPES[type_name], f'{NODE}/{name}', self.received[name].append, 50)
        self.subs.append(sub)
        return sub

    def spin_until(self, predicate: Callable[[], bool], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            self.executor.spin_once(timeout_sec=0.02)
        return predicate()

    def wait_connected(self, timeout: float = 10.0) -> None:
        """Until every input publisher sees the node's subscription and every output subscription a publisher,
        and the node's own endpoints on those topics have matched back: a reader that has not yet matched a
        writer the writer already matched discards what it is sent, so the first sets would be lost."""
        input_topics = {p.topic_name for p in self.pubs}
        output_topics = {s.topic_name for s in self.subs}

        def ready() -> bool:
            node_subs = [s for s in self.node.subscriptions if s.topic_name in input_topics]
            node_pubs = [p for p in self.node.publishers if p.topic_name in output_topics]
            return (all(p.get_subscription_count() > 0 for p in self.pubs) and all(s.get_publisher_count() > 0 for s in self.subs)
                    and all(s.get_publisher_count() > 0 for s in node_subs) and all(p.get_subscription_count() > 0 for p in node_pubs))

        assert self.spin_until(ready, timeout), 'node and test node did not discover each other'

    def publish(self, msgs: tuple[Any, ...], instances: Any = None, order: tuple[int, ...] = (0, 1, 2, 3)) -> None:
        if instances is not None:
            self.instances_pub.publish(instances)
        for i in order:
            self.pubs[i].publish(msgs[i])

    def publish_frame(self, frame: StereoFrame, stamp_ns: int | None = None, instances: np.ndarray | None = None) -> int:
        stamp = sec_to_ns(frame.stamp) if stamp_ns is None else stamp_ns
        mask = instances_msg(instances, stamp) if instances is not None else None
        self.publish(image_msgs(frame, stamp), mask)
        return stamp

    def publish_at_rate(self, sets: list[tuple[StereoFrame, float]], rate: float, *, encoding: str = 'mono8',
                        on_set: Callable[[int], None] | None = None) -> None:
        """Publish (frame, stamp) sets at ``rate`` Hz of wall time, spinning in between."""
        t_next = time.monotonic()
        for k, (frame, stamp) in enumerate(sets):
            self.publish(image_msgs(frame, sec_to_ns(stamp), encoding=encoding))
            if on_set is not None:
                on_set(k)
            t_next += 1.0 / rate
            while time.monotonic() < t_next:
                self.executor.spin_once(timeout_sec=max(0.0, t_next - time.monotonic()))

    def pair_statuses(self) -> list[Any]:
        """Every per-set DiagnosticStatus the node published on ~/status (one per set it processed)."""
        return [s for arr in self.statuses for s in arr.status if s.name == f'{NODE[1:]}: scene flow pair']

    def wait_sets(self, n: int, timeout: float) -> bool:
        """Until the node has answered n sets (a pair status each) and is idle."""
        return self.spin_until(lambda: len(self.pair_statuses()) >= n and self.node.idle(), timeout)

    def close(self) -> None:
        self.executor.remove_node(self.tester)
        self.executor.remove_node(self.node)
        self.tester.destroy_node()
        self.node.destroy_node()
        self.executor.shutdown()


def status_values(status: Any) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


# --- cue-provider doubles (test-only, never in production code) ----------------------------


class SequenceLookup:
    """Finds which frame of a synthetic sequence an image is, by its bytes."""

    def __init__(self, seq: Any) -> None:
        self.seq = seq
        self.index = {frame.left.tobytes(): k for k, frame in enumerate(seq.frames)}

    def __call__(self, image: np.ndarray) -> int:
        k = self.index.get(np.ascontiguousarray(image).tobytes())
        assert k is not None, 'image is not a frame of the test sequence'
        return k


class GroundTruthStereo:
    """Stereo double: the sequence's exact disparity of the frame."""

    name = 'ground_truth'
    max_disparity = 128
    delta_d = 1.0 / 16.0

    def __init__(self, lookup: SequenceLookup) -> None:
        self.lookup = lookup

    def disparity(self, left: np.ndarray, right: np.ndarray, camera: Any) -> tuple[np.ndarray, np.ndarray]:
        d = self.lookup.seq.disparities[self.lookup(left)].astype(np.float32)
        valid = np.isfinite(d) & (d > 0)
        return np.where(valid, d, 0).astype(np.float32), valid


class GroundTruthFlow:
    """Flow double: the sequence's exact flow between consecutive frames."""

    name = 'ground_truth'

    def __init__(self, lookup: SequenceLookup) -> None:
        self.lookup = lookup

    def flow(self, left0: np.ndarray, left1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k0, k1 = self.lookup(left0), self.lookup(left1)
        assert k1 == k0 + 1, f'ground-truth flow needs consecutive frames, got {k0} -> {k1}'
        pair = self.lookup.seq.pair(k0)
        flow = pair.flow.astype(np.float32)
        valid = np.isfinite(flow).all(-1) & ~pair.occluded
        return np.where(valid[..., None], flow, 0).astype(np.float32), valid


def ground_truth_pipeline(seq: Any, *, instances: str = 'external', solver: SolverConfig = FAST_SOLVER) -> Any:
    """A real SceneFlowPipeline (real solver and composition) whose stereo and flow are doubles."""
    from drisf_ros.pipeline import PipelineConfig, SceneFlowPipeline

    pipe = SceneFlowPipeline(PipelineConfig(stereo='sgbm', flow='dis', instances=instances, device='cpu', solver=solver))
    lookup = SequenceLookup(seq)
    pipe.stereo = GroundTruthStereo(lookup)
    pipe.flow = GroundTruthFlow(lookup)
    pipe.providers = {**pipe.providers, 'stereo': 'ground_truth', 'flow': 'ground_truth'}
    return pipe


def fast_pipeline(*, instances: str = 'none', solver: SolverConfig = FAST_SOLVER, **kw: Any) -> Any:
    from drisf_ros.pipeline import PipelineConfig, SceneFlowPipeline

    return SceneFlowPipeline(PipelineConfig(stereo='sgbm', flow='dis', instances=instances, device='cpu', solver=solver, **kw))


def with_stamp(frame: StereoFrame, stamp: float) -> StereoFrame:
    return replace(frame, stamp=stamp)


# --- a pipeline double with a known ego trajectory -----------------------------------------


def camera_pose(t: float, speed: float = 10.0, yaw_rate: float = 0.2) -> np.ndarray:
    """Pose of the left optical frame in the world at time t: forward (z) at ``speed`` while
    turning about the optical y axis (down) at ``yaw_rate``; world = the camera at t = 0."""
    yaw = yaw_rate * t
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    if abs(yaw_rate) < 1e-12:
        pose[2, 3] = speed * t
    else:
        r = speed / yaw_rate  # arc of radius r in the x-z plane
        pose[0, 3] = r * (1 - c)
        pose[2, 3] = r * s
    return pose


class TrajectoryPipeline:
    """Pipeline double: the ego motion of ``camera_pose`` between the two stamps, after
    ``delay`` seconds; ``fail_stamps`` (s) make the ego solve of a pair ending there fail, and
    ``sparse_stamps`` give that pair its (true) motion as the sparse fallback's (reason sparse_ego)."""

    def __init__(self, *, delay: float = 0.0, fail_stamps: set[float] = frozenset(), raise_stamps: set[float] = frozenset(),
                 sparse_stamps: set[float] = frozenset(), instances: str = 'none', **trajectory: float) -> None:
        from types import SimpleNamespace

        self.delay = delay
        self.fail_stamps = {round(s, 6) for s in fail_stamps}
        self.raise_stamps = {round(s, 6) for s in raise_stamps}
        self.sparse_stamps = {round(s, 6) for s in sparse_stamps}
        self.trajectory = trajectory
        self.providers = {'stereo': 'double', 'flow': 'double', 'instances': instances, 'device': 'cpu'}
        self.stereo = SimpleNamespace(name='double', max_disparity=64, delta_d=0.25)
        self.instance_provider = SimpleNamespace(name=instances)
        self.calls: list[tuple[float, float]] = []
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1

    def step(self, frame0: StereoFrame, frame1: StereoFrame) -> Any:
        import torch

        from drisf_ros.core.compose import EgoMotion
        from drisf_ros.core.solver import InstanceStatus
        from drisf_ros.pipeline import SceneFlowResult

        if self.delay:
            time.sleep(self.delay)
        self.calls.append((frame0.stamp, frame1.stamp))
        if round(frame1.stamp, 6) in self.raise_stamps:
            msg = f'double: told to fail at {frame1.stamp}'
            raise ValueError(msg)
        dt = frame1.stamp - frame0.stamp
        e = np.linalg.inv(camera_pose(frame0.stamp, **self.trajectory)) @ camera_pose(frame1.stamp, **self.trajectory)
        ok = round(frame1.stamp, 6) not in self.fail_stamps
        reason = ('sparse_ego' if round(frame1.stamp, 6) in self.sparse_stamps else 'ok') if ok else 'not_converged'
        status = InstanceStatus(0, ok, ok, 3, 0.1, reason, 1000, 900)
        rot = torch.from_numpy(e[:3, :3])
        from drisf_ros.core.geometry import so3_log

        linear = e[:3, :3].T @ e[:3, 3] / dt
        angular = so3_log(rot).numpy() / dt
        cov = np.eye(6) * 1e-6
        ego = EgoMotion(ok, e if ok else np.eye(4), cov if ok else np.eye(6) * 1e6, linear if ok else np.zeros(3),
                        angular if ok else np.zeros(3), cov / dt**2 if ok else np.eye(6) * 1e6, status)
        h, w = frame0.left.shape[:2]
        nan3 = np.full((h, w, 3), np.nan, np.float32)
        return SceneFlowResult(
            stamp0=frame0.stamp, stamp1=frame1.stamp, camera=frame0.camera,
            disparity0=np.full((h, w), 8.0, np.float32), disparity_warp=np.full((h, w), 8.5, np.float32),
            flow_rigid=np.zeros((h, w, 2), np.float32), scene_flow=nan3, valid=np.zeros((h, w), bool),
            instances=np.zeros((h, w), np.int32), motion_source=np.zeros((h, w), np.int32),
            raw_kept=np.zeros((h, w), bool), ego=ego, objects=[],
            statuses=[status], cues=None, timings_ms={'total': self.delay * 1e3}, providers=dict(self.providers),
        )


def tiny_frame(stamp: float, *, width: int = 64, height: int = 32, seed: int = 0) -> StereoFrame:
    """A small mono8 stereo set with a plausible camera (content is irrelevant to the doubles)."""
    from drisf_ros.synthetic import kitti_camera

    rng = np.random.default_rng(seed)
    left = rng.integers(0, 255, (height, width), dtype=np.uint8)
    return StereoFrame(left=left, right=np.roll(left, -2, axis=1), camera=kitti_camera(width, height), stamp=stamp)


# --- checks shared with the replay tests ----------------------------------------------------


def check_object_motion_array(msg: Any, result: Any, odom_pose: np.ndarray, stamp1_ns: int,
                              camera_to_base: np.ndarray | None = None) -> None:
    """drisf_msgs/ObjectMotionArray vs the pipeline result's objects and the pair's odometry pose O1
    (odom -> base_link at t1): every object in order, status and reason of the solver, in odom
    (camera at t1 C1 = O1 X), covariance Ad_C1 (Σ_i + Σ_E) Ad_C1^T (used by the node and replay tests)."""
    import torch

    from drisf_ros.core.geometry import adjoint
    from drisf_ros.core.odometry import OPTICAL_TO_BODY
    from msg_adapters.objects import STATUS_OK, STATUS_STATIC, read_object_motion_array, status_for_reason

    arr = read_object_motion_array(msg)
    assert (arr.frame_id, arr.stamp_ns) == ('odom', stamp1_ns)
    assert [o.id for o in arr.objects] == [o.instance_id for o in result.objects] and arr.objects
    cam1 = odom_pose @ (OPTICAL_TO_BODY if camera_to_base is None else camera_to_base)
    ad = adjoint(torch.from_numpy(cam1)).numpy()
    for got, want in zip(arr.objects, result.objects):
        reason = want.status.reason
        if not want.ok and status_for_reason(reason) in (STATUS_OK, STATUS_STATIC):
            reason = 'ego_failed'  # its own solve was fine; without the ego motion it has no world motion
        assert (got.status, got.reason, got.points) == (status_for_reason(reason), reason, want.pixels)
        assert got.moving == (want.ok and want.status.reason != 'static')
        if not want.ok:
            assert got.world_motion_covariance is None and got.twist_covariance is None
            continue
        assert got.status in (STATUS_OK, STATUS_STATIC)
        np.testing.assert_allclose(got.pose[:3, 3], (cam1 @ np.append(want.centroid, 1.0))[:3], atol=1e-6)
        cov = ad @ (want.motion_covariance + result.ego.covariance) @ ad.T
        np.testing.assert_allclose(got.world_motion_covariance, (cov + cov.T) / 2, rtol=1e-9, atol=1e-15)
        # The world motion in odom: odom points at t0 -> t1 (C0 = C1 E^-1 the camera at t0).
        cam0 = cam1 @ np.linalg.inv(result.ego.motion)
        np.testing.assert_allclose(got.world_motion, cam0 @ want.world_motion @ np.linalg.inv(cam0), atol=1e-6)
        np.testing.assert_allclose(got.twist[:3], cam1[:3, :3] @ want.linear, atol=1e-6)
        assert np.trace(got.twist_covariance) == pytest.approx(np.trace(want.twist_covariance), rel=1e-9)
