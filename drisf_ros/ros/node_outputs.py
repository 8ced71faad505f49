"""The node's output side (a mixin of ``DrisfNode``): the publishers of every output topic with
their QoS, /tf_static, each set's messages and status, the node's own DiagnosticStatus and
/diagnostics at 1 Hz.

``NodeOutputs`` holds no state of its own beyond the publishers: it uses the host node's
``processor``, ``pipeline``, ``assembler``, ``queue``, counters and rate windows (``DrisfNode``
builds them in its configure phase).
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from drisf_ros.ros import qos as qos_profiles
from drisf_ros.ros.config import COLOUR_OUTPUTS, OUTPUTS, Topics
from drisf_ros.ros.outputs import diagnostic_array, diagnostic_status
from drisf_ros.ros.worker import Job
from msg_adapters.factory import RCLPY_TYPES
from msg_adapters.stamps import make_header

__all__ = ['NodeOutputs']


class NodeOutputs:
    """Publishers and what the node publishes; mixed into ``DrisfNode`` (an rclpy Node)."""

    # Provided by the host node.
    processor: Any
    pipeline: Any
    assembler: Any
    queue: Any
    counters: dict[str, int]
    _counter_lock: Any
    _input_times: deque[float]
    _latencies_ms: deque[float]
    _processed_times: deque[float]
    _last_pair_status: Any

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

    def _destroy_publishers(self) -> None:
        self._release(self.destroy_publisher, *self.publishers_by_topic.values(), getattr(self, 'diagnostics_publisher', None))
        self.publishers_by_topic = {}
        self.diagnostics_publisher = None

    def _watched(self) -> tuple[bool, bool]:
        """(points, colour): whether anyone subscribes to ~/points, to any of the colour pictures
        (they are built only while watched)."""
        points = self.publishers_by_topic[self.topics.name('points')]
        colour = [self.publishers_by_topic[self.topics.name(k)] for k in COLOUR_OUTPUTS]
        return points.get_subscription_count() > 0, any(pub.get_subscription_count() > 0 for pub in colour)

    def _publish_static_transform(self) -> None:
        """base -> camera on /tf_static now, when it differs from the one last sent."""
        msg = self.processor.static_transform('', self.get_clock().now().nanoseconds)
        if msg is not None:
            self.publishers_by_topic[self.topics.name('tf_static')].publish(msg)

    def _publish_messages(self, messages: dict[str, Any]) -> None:
        """A set's output messages, each on its publisher."""
        for topic, msg in messages.items():
            pub = self.publishers_by_topic.get(topic)
            if pub is not None:
                pub.publish(msg)

    def _publish_status(self, out: Any, job: Job) -> None:
        """The set's own status on ~/status (every set, processed or not); /diagnostics carries the
        node's status at ~1 Hz with the latest of these."""
        status_topic = self.topics.name('status')
        if status_topic not in out.messages:
            header = make_header(out.stamp1_ns, self.processor.config.camera_frame or job.frame.frame_id)
            self.publishers_by_topic[status_topic].publish(diagnostic_array(header, [out.status]))
        self._last_pair_status = out.status

    # --- diagnostics -----------------------------------------------------------------------

    @staticmethod
    def _rate(times: deque) -> float:
        t = list(times)
        return (len(t) - 1) / (t[-1] - t[0]) if len(t) >= 2 and t[-1] > t[0] else 0.0

    @property
    def diagnostic_name(self) -> str:
        """The node's name in its diagnostics: namespace included ('left/drisf_node'), so two
        nodes of one name in two namespaces never collide; 'drisf_node' in the root namespace."""
        return self.get_fully_qualified_name().lstrip('/')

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
            'ego_sparse': pc.get('ego_sparse', 0),
            'solver_failures.objects': pc.get('objects_failed', 0),
            'pipeline_errors': pc.get('failed', 0),
            **{f'provider.{k}': v for k, v in self.pipeline.providers.items()},
            **{k: v for k, v in counters.items() if k.startswith('bad_input/')},
            **{k: v for k, v in pc.items() if k.startswith(('reset/', 'ego_failed/', 'odometry_gap/'))},
        }
        problems = [k for k in ('bad_input', 'sync_unmatched', 'stale_stamps') if values[k]]
        level = 1 if problems or pc.get('ego_failed', 0) else 0
        message = 'running' if not problems else 'running; dropped input: ' + ', '.join(problems)
        return diagnostic_status(f'{self.diagnostic_name}: node', level, message, values, hardware_id=self.get_fully_qualified_name())

    def _publish_diagnostics(self, pair_status: Any = None) -> None:
        header = make_header(self.get_clock().now().nanoseconds, '')
        statuses = [self.node_status()] + ([pair_status] if pair_status is not None else [])
        self.diagnostics_publisher.publish(diagnostic_array(header, statuses))

    def _publish_node_diagnostics(self) -> None:
        self._publish_diagnostics(self._last_pair_status)
