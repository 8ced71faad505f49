"""The managed (lifecycle) variant of the node: ``drisf_lifecycle_node``.

    .venv/bin/drisf_lifecycle_node --ros-args --params-file config/drisf_node.yaml
    ros2 lifecycle set /drisf_node configure      (then activate, deactivate, cleanup, shutdown)

The same node as ``drisf_node`` (drisf_ros.ros.node: parameters, topics, QoS, outputs), its
phases run on the lifecycle transitions instead of in the constructor:

    (constructor)  declare the parameters (a parameter file applies as for drisf_node)
    configure      build the pipeline (load the models, build the kernels), the stream
                   processor, the publishers and ~/reset
    activate       subscribe to the inputs, start the worker and the 1 Hz diagnostics;
                   /tf_static now when frames.camera is set
    deactivate     unsubscribe, stop the worker (after the set in hand), drop queued sets: no
                   output until the next activate
    cleanup        destroy the publishers and ~/reset, release the processor and the pipeline
    shutdown       deactivate and clean up, from any state

A configure that fails (a model that cannot load, a bad device) logs why and leaves the node
unconfigured.
"""

from __future__ import annotations

from typing import Any

from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from drisf_ros.ros.node import NODE_NAME, DrisfNode
from drisf_ros.ros.node import main as node_main

__all__ = ['DrisfLifecycleNode', 'main']


class DrisfLifecycleNode(DrisfNode, LifecycleNode):
    """DrisfNode as a managed node (module docstring). ``pipeline``: an already built pipeline
    that configure uses instead of building one (tests and benchmarks)."""

    _ACTIVE_AT_START = False

    def __init__(self, node_name: str = NODE_NAME, *, pipeline: Any = None, **kwargs: Any) -> None:
        super().__init__(node_name, pipeline=pipeline, **kwargs)

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self._configure()
        except Exception as err:  # noqa: BLE001 - a failed configure is a transition result, not a crash
            self.get_logger().error(f'configure failed: {type(err).__name__}: {err}')
            self._cleanup()
            return TransitionCallbackReturn.FAILURE
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._activate()
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._cleanup()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        self._cleanup()
        return TransitionCallbackReturn.SUCCESS


def main(argv: list[str] | None = None) -> None:
    """Console script ``drisf_lifecycle_node``: starts unconfigured; drive it with ``ros2 lifecycle``."""
    node_main(argv, node_class=DrisfLifecycleNode)


if __name__ == '__main__':
    main()
