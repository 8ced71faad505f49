"""The ROS 2 node: stereo images in, scene flow, object motions, ego odometry and TF out.

    ros2 run drisf_ros drisf_node --ros-args -p stereo:=sgbm -r left/image_rect:=/cam/left/image_rect
    .venv/bin/drisf_node --ros-args ...          (same entry point, without ROS tooling)

The node wires; the work is in ``drisf_ros.ros.stream`` (shared with the replay). Input callbacks
only synchronise and convert (zero-copy where the encoding allows) and hand the newest
synchronised set to ONE worker thread through a queue that keeps the newest set and counts
what it drops; the worker pairs the last processed set (t0) with that newest set (t1), runs
the pipeline and publishes. Topics, types, frames, parameters and QoS: docs/node.md.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any

import numpy as np
import rclpy
from rcl_interfaces.msg import SetParametersResult
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter

from drisf_ros import options
from drisf_ros.ros import qos as qos_profiles
from drisf_ros.core.stereo_set import StereoFrame
from drisf_ros.ros.assembler import LEFT, LEFT_INFO, RIGHT, RIGHT_INFO, AssemblerConfig, Assembled, Dropped, InputAssembler
from drisf_ros.ros.config import OUTPUTS, StreamConfig, Topics
from drisf_ros.ros.outputs import diagnostic_array, diagnostic_status
from drisf_ros.ros.worker import Job, LatestQueue, Throttle
from drisf_ros.ros.params import PARAMETERS, _check_value, _descriptor, _extrinsic, declared_parameters
from drisf_ros.ros.stream import StreamProcessor
from drisf_ros.core.threads import set_torch_threads
from msg_adapters.factory import RCLPY_TYPES
from msg_adapters.stamps import make_header, ns_to_sec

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


class DrisfNode(Node):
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
        self.processor = StreamProcessor(pipeline, self._stream_config(), topics=Topics('~'), types=RCLPY_TYPES,
                                         status_name=f'{self.get_name()}: scene flow pair',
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
        for sub in list(self.subscriptions_by_input.values()) + [getattr(self, 'instances_subscription', None)]:
            if sub is not None:
                self.destroy_subscription(sub)
        self.subscriptions_by_input = {}
        self.instances_subscription = None
        for name in ('diagnostics_timer', 'instances_timer'):
            timer = getattr(self, name, None)
            if timer is not None:
                self.destroy_timer(timer)
            setattr(self, name, None)
        if hasattr(self, 'queue'):
            self.queue.clear()

    def _cleanup(self) -> None:
        """Release what configure built: publishers, the service, the processor and the pipeline."""
        for pub in list(self.publishers_by_topic.values()) + [getattr(self, 'diagnostics_publisher', None)]:
            if pub is not None:
                self.destroy_publisher(pub)
        self.publishers_by_topic = {}
        self.diagnostics_publisher = None
        service = getattr(self, 'reset_service', None)
        if service is not None:
            self.destroy_service(service)
        self.reset_service = None
        self.processor = None
        self.pipeline = None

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

    def _build_pipeline(self) -> Any:
        from drisf_ros.pipeline import SceneFlowPipeline

        values = {o.name: self._param(o.name) for o in options.OPTIONS}
        return SceneFlowPipeline(options.pipeline_config(values, torch_threads=self.torch_threads))

    # --- wiring ----------------------------------------------------------------------------

    def _make_subscriptions(self) -> None:
        from sensor_msgs.msg import CameraInfo, CompressedImage, Image

        compressed = self._param('compressed')
        image_type = CompressedImage if compressed else Image
        suffix = '/compressed' if compressed else ''
        specs = [
            (LEFT, image_type, 'left/image_rect' + suffix, qos_profiles.IMAGE_QOS),
            (RIGHT, image_type, 'right/image_rect' + suffix, qos_profiles.IMAGE_QOS),
            (LEFT_INFO, CameraInfo, 'left/camera_info', qos_profiles.INFO_QOS),
            (RIGHT_INFO, CameraInfo, 'right/camera_info', qos_profiles.INFO_QOS),
        ]
        self.subscriptions_by_input = {}
        for index, msg_type, topic, profile in specs:
            self.subscriptions_by_input[index] = self._subscribe(msg_type, topic, profile, lambda m, i=index: self._on_input(i, m))
        if self.use_instances:
            self.instances_subscription = self._subscribe(Image, 'instances', qos_profiles.IMAGE_QOS, self._on_instances)

    def _subscribe(self, msg_type: type, topic: str, profile: Any, callback: Any) -> Any:
        holder: dict[str, Any] = {}

        def incompatible(event: Any) -> None:
            sub = holder.get('sub')
            name = sub.topic_name if sub is not None else topic
            text = qos_profiles.incompatible_qos_message(name, event.last_policy_kind, event.total_count)
            self._count('incompatible_qos')
            self.last_warning['incompatible_qos'] = text
            self.get_logger().error(text)

        sub = self.create_subscription(
            msg_type,
            topic,
            callback,
            profile,
            event_callbacks=SubscriptionEventCallbacks(incompatible_qos=incompatible),
            qos_overriding_options=qos_profiles.overriding_options(),
        )
        holder['sub'] = sub
        return sub

    def _make_publishers(self) -> None:
        self.topics = Topics('~')
        self.publishers_by_topic = {}
        for key, (_, type_name) in OUTPUTS.items():
            if key == 'diagnostics':
                continue
            topic = self.topics.name(key)
            if key in ('tf', 'tf_static'):
                profile = qos_profiles.TF_STATIC_QOS if key == 'tf_static' else qos_profiles.TF_QOS
                self.publishers_by_topic[topic] = self.create_publisher(RCLPY_TYPES[type_name], topic, profile)
                continue
            self.publishers_by_topic[topic] = self.create_publisher(
                RCLPY_TYPES[type_name], topic, qos_profiles.OUTPUT_QOS, qos_overriding_options=qos_profiles.overriding_options()
            )
        self.diagnostics_publisher = self.create_publisher(RCLPY_TYPES['diagnostic_msgs/msg/DiagnosticArray'], '/diagnostics', 10)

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

    # --- input side (executor thread; never blocks on processing) --------------------------

    def _on_input(self, index: int, msg: Any) -> None:
        now = time.monotonic()
        with self._sync_lock:
            events = self.assembler.add(index, msg, now)
        self._handle(events)

    def _on_instances(self, msg: Any) -> None:
        now = time.monotonic()
        with self._sync_lock:
            events = self.assembler.add_instances(msg, now)
        self._handle(events)

    def _expire_pending(self) -> None:
        now = time.monotonic()
        with self._sync_lock:
            events = self.assembler.expire(now)
        self._handle(events)

    def _handle(self, events: list[Assembled | Dropped]) -> None:
        """Queue the assembled sets for the worker; count and log what was dropped."""
        for event in events:
            if isinstance(event, Assembled):
                self._input_times.append(event.received)
                self._count('dispatched')
                self.queue.put(Job(event.frame, event.stamp_ns, event.received, event.segment, event.sequence))
                continue
            kind = event.kind
            if kind in ('stamp_repeated', 'stamp_backwards'):
                self._count('stale_stamps')
                kind = f'bad_input/{kind}'
            elif kind == 'time_jump':
                self._count('time_jumps')
            elif kind == 'input_gap':
                self._count('input_gaps')
            elif kind.startswith('bad_input/'):
                self._count('bad_input')
            self._count(kind, event.count)
            if kind not in ('out_of_order', 'rate_capped'):
                self._warn(kind, event.detail)

    # --- worker ----------------------------------------------------------------------------

    def _work(self) -> None:
        set_torch_threads(self.torch_threads)
        while not self._stop.is_set():
            if self._reset_requested.is_set():
                if self._claimed is not None:
                    self._claimed = None
                    self.queue.dropped += 1  # a set taken for the next pair, dropped with the queue
                self._reset_requested.clear()
                self.processor.reset()
                self.get_logger().info('reset: t0 forgotten, odometry restarted')
            if getattr(self, '_params_changed', False):
                self._params_changed = False
                self._apply_parameters()
            job, self._claimed = self._claimed or self.queue.get(timeout=0.1), None
            if job is None:
                continue
            self._busy.set()
            try:
                self._process(job)
            except Exception as err:  # noqa: BLE001 - the worker must outlive any one set
                self._count('worker_errors')
                self.get_logger().error(f'processing the set at {ns_to_sec(job.stamp_ns):.6f} s raised {type(err).__name__}: {err}')
            finally:
                self._busy.clear()

    def _apply_parameters(self) -> None:
        config = self._stream_config()
        self._throttle.period = self._param('log_throttle')
        if not np.array_equal(config.camera_to_base, self.processor.config.camera_to_base):
            self.get_logger().info('camera-to-base extrinsic changed: odometry restarts')
        self.processor.configure(config)
        if config.camera_frame:
            self._publish_static_transform()  # a new extrinsic or frame at once (else with the next set)

    def _publish_static_transform(self) -> None:
        """base -> camera on /tf_static now, when it differs from the one last sent."""
        msg = self.processor.static_transform('', self.get_clock().now().nanoseconds)
        if msg is not None:
            self.publishers_by_topic[self.topics.name('tf_static')].publish(msg)

    def _claim_next(self) -> StereoFrame | None:
        """The newest waiting set becomes the next t1 now (the pipeline computes its cues while
        this pair solves); None when nothing waits."""
        job = self.queue.get(timeout=0.0)
        self._claimed = job
        return None if job is None else job.frame

    def _process(self, job: Job) -> None:
        started = time.monotonic()
        points = self.publishers_by_topic[self.topics.name('points')]
        colour = [self.publishers_by_topic[self.topics.name(k)] for k in ('scene_flow_colour', 'flow_colour', 'instances_colour')]
        out = self.processor.process(
            job.frame,
            stamp_ns=job.stamp_ns,
            segment=job.segment,
            sequence=job.sequence,
            with_points=points.get_subscription_count() > 0,
            with_colour=any(pub.get_subscription_count() > 0 for pub in colour),  # built only while watched
            next_frame=self._claim_next if self._param('overlap') else None,
        )
        publishing = time.monotonic()
        for topic, msg in out.messages.items():
            pub = self.publishers_by_topic.get(topic)
            if pub is not None:
                pub.publish(msg)
        done = time.monotonic()
        if out.kind == 'processed':
            latency = (done - job.received) * 1e3
            self._latencies_ms.append(latency)
            self._processed_times.append(done)
            self.latency_log.append({
                'stamp_ns': job.stamp_ns,
                'latency_ms': latency,
                'wait_ms': (started - job.received) * 1e3,
                'publish_ms': (done - publishing) * 1e3,
                'ego_ok': bool(out.result.ego.ok),
                **{f'{k}_ms': v for k, v in out.timings_ms.items()},
                **{f'pipeline.{k}_ms': float(v) for k, v in out.result.timings_ms.items()},
            })
        self._count(f'sets/{out.kind}')
        # The set's own status on ~/status (every set, processed or not); /diagnostics carries the
        # node's status at ~1 Hz with the latest of these.
        status_topic = self.topics.name('status')
        if status_topic not in out.messages:
            header = make_header(out.stamp1_ns, self.processor.config.camera_frame or job.frame.frame_id)
            self.publishers_by_topic[status_topic].publish(diagnostic_array(header, [out.status]))
        self._last_pair_status = out.status

    # --- diagnostics and services ----------------------------------------------------------

    @staticmethod
    def _rate(times: deque) -> float:
        t = list(times)
        return (len(t) - 1) / (t[-1] - t[0]) if len(t) >= 2 and t[-1] > t[0] else 0.0

    def node_status(self) -> Any:
        """DiagnosticStatus of the node: rates, latency, drops, resets, failures, providers."""
        pc = self.processor.counters
        lat = list(self._latencies_ms)
        with self._counter_lock:
            counters = dict(self.counters)
        values: dict[str, Any] = {
            'input_rate_hz': self._rate(self._input_times),
            'processed_rate_hz': self._rate(self._processed_times),
            'latency_ms_last': lat[-1] if lat else float('nan'),
            'latency_ms_mean': float(np.mean(lat)) if lat else float('nan'),
            'latency_ms_max': max(lat) if lat else float('nan'),
            'sets_received': self.assembler.sequence,
            'sets_processed': pc.get('sets', 0),
            'queue_dropped': self.queue.dropped,
            'queue_length': len(self.queue),
            'skipped_sets': pc.get('skipped_sets', 0),
            'input_gaps': counters.get('input_gaps', 0),
            'time_jumps': counters.get('time_jumps', 0),
            'odometry_gaps': pc.get('odometry_gaps', 0),
            'sync_unmatched': counters.get('unmatched', 0),
            'stale_stamps': counters.get('stale_stamps', 0),
            'bad_input': counters.get('bad_input', 0),
            'rate_capped': counters.get('rate_capped', 0),
            'pairs': pc.get('pairs', 0),
            'resets': pc.get('resets', 0),
            'solver_failures.ego': pc.get('ego_failed', 0),
            'solver_failures.objects': pc.get('objects_failed', 0),
            'pipeline_errors': pc.get('failed', 0),
            **{f'provider.{k}': v for k, v in self.pipeline.providers.items()},
            **{k: v for k, v in counters.items() if k.startswith('bad_input/')},
            **{k: v for k, v in pc.items() if k.startswith(('reset/', 'ego_failed/', 'odometry_gap/'))},
        }
        problems = [k for k in ('bad_input', 'sync_unmatched', 'stale_stamps') if values[k]]
        level = 1 if problems or pc.get('ego_failed', 0) else 0
        message = 'running' if not problems else 'running; dropped input: ' + ', '.join(problems)
        return diagnostic_status(f'{self.get_name()}: node', level, message, values, hardware_id=self.get_fully_qualified_name())

    def _publish_diagnostics(self, pair_status: Any = None) -> None:
        header = make_header(self.get_clock().now().nanoseconds, '')
        statuses = [self.node_status()] + ([pair_status] if pair_status is not None else [])
        self.diagnostics_publisher.publish(diagnostic_array(header, statuses))

    def _publish_node_diagnostics(self) -> None:
        self._publish_diagnostics(self._last_pair_status)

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
