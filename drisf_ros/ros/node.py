"""The ROS 2 node: stereo images in, scene flow, object motions, ego odometry and TF out.

    ros2 run drisf_ros drisf_node --ros-args -p stereo:=sgbm -r left/image_rect:=/cam/left/image_rect
    .venv/bin/drisf_node --ros-args ...          (same entry point, without ROS tooling)

The node wires; the work is in ``drisf_ros.ros.stream`` (shared with the replay). Input callbacks
only synchronise and convert (zero-copy where the encoding allows) and hand the newest
synchronised set to ONE worker thread through a queue that keeps the newest set and counts
what it drops; the worker pairs the last processed set (t0) with that newest set (t1), runs
the pipeline and publishes. Topics, types, frames, parameters and QoS: docs/node.md.

``DrisfNode`` is put together from two mixins along their jobs: ``node_inputs.NodeInputs``
(subscriptions, input callbacks, the worker) and ``node_outputs.NodeOutputs`` (publishers,
/tf_static, each set's messages and status, diagnostics); this module holds the phases
(declare, configure, activate, deactivate, cleanup), the parameters, counters and logging,
the ~/reset service and ``main``.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
import rclpy
from rcl_interfaces.msg import SetParametersResult
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter

from drisf_ros import options
from drisf_ros.core.threads import set_torch_threads
from drisf_ros.ros.assembler import AssemblerConfig, InputAssembler
from drisf_ros.ros.config import StreamConfig, Topics
from drisf_ros.ros.node_inputs import NodeInputs
from drisf_ros.ros.node_outputs import NodeOutputs
from drisf_ros.ros.params import PARAMETERS, _check_value, _descriptor, _extrinsic, declared_parameters
from drisf_ros.ros.stream import StreamProcessor
from drisf_ros.ros.worker import Job, LatestQueue, Throttle
from msg_adapters.factory import RCLPY_TYPES

__all__ = ['DrisfNode', 'LatestQueue', 'main']

NODE_NAME = 'drisf_node'


class _LogAdapter:
    """The stream core's logger calls, routed to the node's rclpy logger (throttled)."""

    def __init__(self, node: DrisfNode) -> None:
        self._node = node

    def warning(self, text: str, *args: Any, extra: dict[str, Any] | None = None) -> None:
        # Throttled per reason (extra={'key': ...}), so one kind of warning never hides another.
        self._node._warn((extra or {}).get('key', 'stream'), text % args if args else text)

    def info(self, text: str, *args: Any) -> None:
        self._node.get_logger().info(text % args if args else text)


class DrisfNode(NodeInputs, NodeOutputs, Node):
    """Scene flow node (see the module docstring and docs/node.md).

    ``pipeline``: an already built SceneFlowPipeline (or a compatible object) to use instead of
    building one from the parameters (dependency injection for tests and benchmarks).
    ``**kwargs`` go to ``rclpy.node.Node`` (``context=``, ``parameter_overrides=``, ...).
    """

    # The plain node configures and activates in its constructor; DrisfLifecycleNode (ros.lifecycle)
    # runs the same phases on its transitions.
    _ACTIVE_AT_START = True

    def __init__(self, node_name: str = NODE_NAME, *, pipeline: Any = None, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self._declare_parameters()
        self._given_pipeline = pipeline
        if self._ACTIVE_AT_START:
            self._configure()
            self._activate()

    # --- phases: declare (always), configure, activate, deactivate, cleanup ----------------

    def _declare_parameters(self) -> None:
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)
        # The profile first: it gives the other pipeline parameters their defaults, and a value
        # set on the command line or in a parameter file overrides those as usual.
        profile_default, profile_opts = PARAMETERS['profile']
        profile = self.declare_parameter('profile', profile_default, _descriptor(**profile_opts)).value
        reason = options.check('profile', profile)
        if reason is not None:
            raise ValueError(reason)
        self.parameter_table = declared_parameters(profile)
        for name, (default, opts) in self.parameter_table.items():
            if name != 'profile':
                self.declare_parameter(name, default, _descriptor(**opts))
        self._throttle = Throttle(self._param('log_throttle'))
        self.counters: dict[str, int] = {}
        self._counter_lock = threading.Lock()
        self.last_warning: dict[str, str] = {}
        self.warnings_logged: dict[str, int] = {}
        self._stop = threading.Event()
        self._busy = threading.Event()
        self._reset_requested = threading.Event()
        self._worker: threading.Thread | None = None
        self._last_pair_status: Any = None  # the latest set's status, in the 1 Hz /diagnostics
        # The set taken from the queue as the next t1 once the current pair's cues were done, so
        # that its cues compute while the current pair solves (two stages); worker thread only.
        self._claimed: Job | None = None
        self.subscriptions_by_input: dict[int, Any] = {}
        self.publishers_by_topic: dict[str, Any] = {}
        self.processor: StreamProcessor | None = None

    def _configure(self) -> None:
        """Build the pipeline (models, kernels), the stream processor, the input path, the
        publishers and the ~/reset service."""
        p = self._param
        self.torch_threads = set_torch_threads(p('torch_threads'))
        pipeline = self._given_pipeline if self._given_pipeline is not None else self._build_pipeline()
        self.pipeline = pipeline
        if hasattr(pipeline, 'start_workers'):
            pipeline.start_workers()  # the cue process ready before the first set arrives
        self.processor = StreamProcessor(pipeline, self._stream_config(), topics=Topics('~'), types=RCLPY_TYPES,
                                         status_name=f'{self.diagnostic_name}: scene flow pair',
                                         logger=_LogAdapter(self))
        self.get_logger().info('cue providers: ' + ', '.join(f'{k}={v}' for k, v in pipeline.providers.items()))

        # The input path shared with the replay: stamp order, sync, masks, rate cap, decoding.
        self.use_instances = getattr(getattr(pipeline, 'instance_provider', None), 'name', '') == 'external'
        self._sync_lock = threading.Lock()
        self.assembler = InputAssembler(self._assembler_config())
        self.queue = LatestQueue(p('queue_size'))
        self._input_times: deque[float] = deque(maxlen=30)
        self._latencies_ms: deque[float] = deque(maxlen=30)
        self._processed_times: deque[float] = deque(maxlen=30)
        # One record per processed pair (stamp_ns, latency_ms, wait_ms, publish_ms, pipeline
        # timings), for benchmarks.
        self.latency_log: deque[dict[str, Any]] = deque(maxlen=10000)
        self._make_publishers()
        from std_srvs.srv import Trigger

        self.reset_service = self.create_service(Trigger, '~/reset', self._on_reset)

    def _activate(self) -> None:
        """Subscribe, start the worker and the timers; /tf_static now when frames.camera is set."""
        self._make_subscriptions()
        if self._param('frames.camera'):
            self._publish_static_transform()  # else on the first set, with the left image's frame_id
        self.diagnostics_timer = self.create_timer(1.0, self._publish_node_diagnostics)
        self.instances_timer = self.create_timer(0.05, self._expire_pending) if self.use_instances else None
        self._stop.clear()
        self._worker = threading.Thread(target=self._work, name='drisf_worker', daemon=True)
        self._worker.start()

    def _deactivate(self) -> None:
        """Unsubscribe, stop the worker (after the set in hand) and the timers; drop queued sets."""
        self._stop.set()
        if self._worker is not None and self._worker.is_alive():
            self._worker.join(timeout=30.0)
        self._worker = None
        self._destroy_subscriptions()
        self._release(self.destroy_timer, getattr(self, 'diagnostics_timer', None), getattr(self, 'instances_timer', None))
        self.diagnostics_timer = self.instances_timer = None
        if hasattr(self, 'queue'):
            self.queue.clear()

    def _cleanup(self) -> None:
        """Release what configure built: publishers, the service, the processor and the pipeline."""
        self._destroy_publishers()
        self._release(self.destroy_service, getattr(self, 'reset_service', None))
        self.reset_service = None
        self.processor = None
        built = getattr(self, 'pipeline', None)
        if built is not None and self._given_pipeline is None and hasattr(built, 'close'):
            built.close()  # its cue process
        self.pipeline = None

    @staticmethod
    def _release(destroy: Callable[[Any], Any], *entities: Any) -> None:
        """``destroy`` each of ``entities`` that exists (None: never created or already released)."""
        for entity in entities:
            if entity is not None:
                destroy(entity)

    # --- parameters ------------------------------------------------------------------------

    def _param(self, name: str) -> Any:
        value = self.get_parameter(name).value
        return list(value) if isinstance(value, (tuple, np.ndarray)) or type(value).__name__ == 'array' else value

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        for param in params:
            if param.name not in PARAMETERS:
                continue
            default = PARAMETERS[param.name][0]
            value = param.value
            if isinstance(default, list) and value is not None:
                value = list(value)
            reason = _check_value(param.name, value)
            if reason is not None:
                return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _after_set_parameters(self, params: list[Parameter]) -> None:
        # The values are stored now; the worker applies them before its next set.
        if getattr(self, 'processor', None) is not None and any(p.name in PARAMETERS for p in params):
            self._params_changed = True
            if hasattr(self, 'assembler'):
                with self._sync_lock:
                    self.assembler.config = self._assembler_config()

    def _assembler_config(self) -> AssemblerConfig:
        p = self._param
        return AssemblerConfig(sync=p('sync.mode'), queue_size=p('sync.queue_size'), slop=p('sync.slop'), max_gap=p('max_gap'),
                               use_instances=self.use_instances, instances_timeout=p('instances_timeout'),
                               rate_cap=p('rate_cap'), max_pixels=p('max_pixels'))

    def _stream_config(self) -> StreamConfig:
        p = self._param
        return StreamConfig(
            camera_frame=p('frames.camera'),
            odom_frame=p('frames.odom'),
            base_frame=p('frames.base'),
            camera_to_base=_extrinsic(p('extrinsic.translation'), p('extrinsic.rotation')),
            max_gap=p('max_gap'),
            keep_t0_on_ego_failure=p('keep_t0_on_ego_failure'),
            max_pixels=p('max_pixels'),
            points_stride=p('points_stride'),
            require_equal_stamps=p('sync.mode') == 'exact',
        )

    def _apply_parameters(self) -> None:
        """Changed parameters, on the worker thread before its next set."""
        config = self._stream_config()
        self._throttle.period = self._param('log_throttle')
        if not np.array_equal(config.camera_to_base, self.processor.config.camera_to_base):
            self.get_logger().info('camera-to-base extrinsic changed: odometry restarts')
        self.processor.configure(config)
        if config.camera_frame:
            self._publish_static_transform()  # a new extrinsic or frame at once (else with the next set)

    def _build_pipeline(self) -> Any:
        from drisf_ros.pipeline import SceneFlowPipeline

        values = {o.name: self._param(o.name) for o in options.OPTIONS}
        return SceneFlowPipeline(options.pipeline_config(values, torch_threads=self.torch_threads))

    # --- counters and logging --------------------------------------------------------------

    def _count(self, key: str, n: int = 1) -> None:
        with self._counter_lock:
            self.counters[key] = self.counters.get(key, 0) + n

    def counter(self, key: str) -> int:
        """A node counter (bad_input/<kind>, stale_stamps, unmatched, ...) or a processor counter."""
        with self._counter_lock:
            if key in self.counters:
                return self.counters[key]
        return int(self.processor.counters.get(key, 0)) if self.processor is not None else 0

    def _warn(self, key: str, text: str) -> None:
        self.last_warning[key] = text
        held = self._throttle(key)
        if held is None:
            return
        more = f' ({held} similar message(s) held back)' if held else ''
        self.warnings_logged[key] = self.warnings_logged.get(key, 0) + 1
        self.get_logger().warning(text + more)

    # --- services ----------------------------------------------------------------------------

    def _on_reset(self, request: Any, response: Any) -> Any:
        dropped = self.queue.clear()
        with self._sync_lock:
            self.assembler.restart()
        self._reset_requested.set()
        response.success = True
        response.message = (
            f't0 and odometry are forgotten before the next set (queued sets dropped: {dropped}); '
            'odometry restarts at the identity'
        )
        return response

    def idle(self) -> bool:
        """True when no set is queued or being processed (tests and benchmarks wait on it)."""
        return (len(self.queue) == 0 and self._claimed is None and not self._busy.is_set()
                and not self._reset_requested.is_set())

    def destroy_node(self) -> None:
        self._deactivate()
        super().destroy_node()


def main(argv: list[str] | None = None, *, node_class: type[DrisfNode] | None = None) -> None:
    """Console script ``drisf_node``: takes the usual ``--ros-args`` (remaps, ``-p name:=value``,
    ``--params-file``); spins ``node_class`` (default DrisfNode) until Ctrl-C."""
    rclpy.init(args=argv)
    node = None
    try:
        node = (node_class or DrisfNode)()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
