"""The node's input side and its worker (a mixin of ``DrisfNode``): the subscriptions with their
QoS, the input callbacks that feed the shared input path (``InputAssembler``, under a lock, with
the monotonic clock) and queue what it assembles, and the one worker thread that takes the
newest set from the queue, runs the ``StreamProcessor`` and hands the outputs to ``NodeOutputs``.

The callbacks run on the executor thread and never block on processing. ``NodeInputs`` uses the
host node's ``assembler``, ``queue``, ``processor``, counters and events (``DrisfNode`` builds
them).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from rclpy.event_handler import SubscriptionEventCallbacks

from drisf_ros.core.stereo_set import StereoFrame
from drisf_ros.core.threads import set_torch_threads
from drisf_ros.ros import qos as qos_profiles
from drisf_ros.ros.assembler import LEFT, LEFT_INFO, RIGHT, RIGHT_INFO, Assembled, Dropped
from drisf_ros.ros.worker import Job
from msg_adapters.stamps import ns_to_sec

__all__ = ['NodeInputs']

# Drops counted under a summary counter as well as their own kind.
_SUMMARY_COUNTERS = {'time_jump': 'time_jumps', 'input_gap': 'input_gaps'}


class NodeInputs:
    """Subscriptions, input callbacks and the worker; mixed into ``DrisfNode`` (an rclpy Node)."""

    # Provided by the host node.
    assembler: Any
    queue: Any
    processor: Any
    torch_threads: int
    use_instances: bool
    latency_log: deque[dict[str, Any]]
    _sync_lock: threading.Lock
    _stop: threading.Event
    _busy: threading.Event
    _reset_requested: threading.Event
    _claimed: Job | None
    _input_times: deque[float]
    _latencies_ms: deque[float]
    _processed_times: deque[float]

    # --- subscriptions ---------------------------------------------------------------------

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

    def _destroy_subscriptions(self) -> None:
        self._release(self.destroy_subscription, *self.subscriptions_by_input.values(),
                      getattr(self, 'instances_subscription', None))
        self.subscriptions_by_input = {}
        self.instances_subscription = None

    # --- input callbacks (executor thread; never block on processing) ----------------------

    def _on_input(self, index: int, msg: Any) -> None:
        self._feed(lambda now: self.assembler.add(index, msg, now))

    def _on_instances(self, msg: Any) -> None:
        self._feed(lambda now: self.assembler.add_instances(msg, now))

    def _expire_pending(self) -> None:
        self._feed(lambda now: self.assembler.expire(now))

    def _feed(self, step: Callable[[float], list[Assembled | Dropped]]) -> None:
        """One step of the assembler at the monotonic clock's now (under the lock), then its events."""
        now = time.monotonic()
        with self._sync_lock:
            events = step(now)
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
            elif kind in _SUMMARY_COUNTERS:
                self._count(_SUMMARY_COUNTERS[kind])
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
                self._apply_reset()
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

    def _apply_reset(self) -> None:
        """~/reset, on the worker thread: forget t0 and the odometry (and a set claimed for the next pair)."""
        if self._claimed is not None:
            self._claimed = None
            self.queue.dropped += 1  # a set taken for the next pair, dropped with the queue
        self._reset_requested.clear()
        self.processor.reset()
        self.get_logger().info('reset: t0 forgotten, odometry restarted')

    def _claim_next(self) -> StereoFrame | None:
        """The newest waiting set becomes the next t1 now (the pipeline computes its cues while
        this pair solves); None when nothing waits."""
        job = self.queue.get(timeout=0.0)
        self._claimed = job
        return None if job is None else job.frame

    def _process(self, job: Job) -> None:
        started = time.monotonic()
        with_points, with_colour = self._watched()
        out = self.processor.process(
            job.frame,
            stamp_ns=job.stamp_ns,
            segment=job.segment,
            sequence=job.sequence,
            with_points=with_points,
            with_colour=with_colour,
            next_frame=self._claim_next if self._param('overlap') else None,
        )
        publishing = time.monotonic()
        self._publish_messages(out.messages)
        done = time.monotonic()
        if out.kind == 'processed':
            self._log_latency(job, out, started, publishing, done)
        self._count(f'sets/{out.kind}')
        self._publish_status(out, job)

    def _log_latency(self, job: Job, out: Any, started: float, publishing: float, done: float) -> None:
        """A processed pair's latency in the rate windows and one record in ``latency_log``."""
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
