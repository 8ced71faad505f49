"""config/drisf_node.yaml: every declared parameter with its default (frames.camera aside, which
the file sets); a node started with ``--params-file`` (a modified copy) has every value applied
and publishes /tf_static before any image arrives; with the shipped file it has the defaults and
that override, and sends base_link -> camera_left_optical at start."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
import yaml
from node_harness import TrajectoryPipeline
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from drisf_ros.ros.node import NODE_NAME, DrisfNode
from drisf_ros.ros.params import PARAMETERS
from msg_adapters.rotation import quaternion_to_matrix
from msg_adapters.tf import read_tf_message

REPO = Path(__file__).resolve().parents[2]
PARAMS_FILE = REPO / 'config' / 'drisf_node.yaml'
# The one value the shipped file sets away from the declared default (issue 17: a stack names its
# camera frame, so /tf_static goes out at start); the file's comments say so.
FILE_OVERRIDES = {'frames.camera': 'camera_left_optical'}
STATIC_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def flatten(tree: dict[str, Any], prefix: str = '') -> dict[str, Any]:
    """{'solver': {'min_points': 50}} -> {'solver.min_points': 50}, as rcl reads a parameter file."""
    out: dict[str, Any] = {}
    for key, value in tree.items():
        name = f'{prefix}{key}'
        if isinstance(value, dict):
            out.update(flatten(value, name + '.'))
        else:
            out[name] = value
    return out


def file_parameters(path: Path = PARAMS_FILE) -> dict[str, Any]:
    doc = yaml.safe_load(path.read_text())
    assert list(doc) == [NODE_NAME] and list(doc[NODE_NAME]) == ['ros__parameters'], list(doc)
    return flatten(doc[NODE_NAME]['ros__parameters'])


def shipped_values() -> dict[str, Any]:
    """What a node started with the shipped file has: the defaults, and FILE_OVERRIDES."""
    return {name: FILE_OVERRIDES.get(name, default) for name, (default, _) in PARAMETERS.items()}


def wait_for_static(executor: SingleThreadedExecutor, tester: Any, msg_type: Any) -> list[Any]:
    """/tf_static as tf2's static listener subscribes (reliable, transient-local), up to 10 s."""
    static: list[Any] = []
    tester.create_subscription(msg_type, '/tf_static', static.append, STATIC_QOS)
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and not static:
        executor.spin_once(timeout_sec=0.05)
    return static


def check_static_extrinsic(node: Any, executor: SingleThreadedExecutor, tester: Any, base: str,
                           rotation: Any, translation: Any) -> None:
    """Before any image, one /tf_static: ``base`` -> camera_left_optical, the given extrinsic."""
    static = wait_for_static(executor, tester, node.publishers_by_topic['/tf_static'].msg_type)
    assert node.counter('dispatched') == 0 and len(static) == 1
    (tf,) = read_tf_message(static[0])
    assert (tf.parent, tf.child) == (base, 'camera_left_optical')
    x = np.eye(4)
    x[:3, :3] = quaternion_to_matrix(rotation)
    x[:3, 3] = translation
    np.testing.assert_allclose(tf.matrix, x, atol=1e-12)


def test_the_parameter_file_holds_every_declared_parameter_with_its_default():
    values = file_parameters()
    assert 'use_sim_time' not in values  # rclpy's own
    assert list(values) == list(PARAMETERS)  # the same names, in the declaration order
    assert set(FILE_OVERRIDES) <= set(PARAMETERS)
    for name, value in shipped_values().items():
        # The same type too: rclpy refuses a 1 for a double parameter.
        assert (type(values[name]), values[name]) == (type(value), value), name
    assert PARAMS_FILE.read_text().count('camera_left_optical') >= 2  # the override is stated in a comment too


def test_a_node_started_with_a_modified_parameter_file(tmp_path):
    changed = {
        'stereo': 'sgbm', 'flow': 'dis', 'instances': 'none', 'device': 'cpu',
        'solver.max_iterations': 7, 'solver.ransac_restarts': 1, 'solver.foreground_weights': [1.0, 0.5, 0.5],
        'sync.mode': 'approximate', 'sync.slop': 0.02, 'max_gap': 2.5, 'points_stride': 2, 'log_throttle': 1.0,
        'frames.camera': 'camera_left_optical', 'frames.base': 'vehicle', 'extrinsic.translation': [1.2, -0.1, 1.6],
        'extrinsic.rotation': [-0.5, 0.5, -0.5, 0.5],
    }
    doc = yaml.safe_load(PARAMS_FILE.read_text())
    params = doc[NODE_NAME]['ros__parameters']
    for name, value in changed.items():
        *groups, leaf = name.split('.')
        node = params
        for g in groups:
            node = node[g]
        assert leaf in node, name
        node[leaf] = value
    path = tmp_path / 'drisf_node.yaml'
    path.write_text(yaml.safe_dump(doc))
    want = file_parameters(path)
    assert {k: v for k, v in want.items() if v != PARAMETERS[k][0]} == {k: v for k, v in changed.items() if v != PARAMETERS[k][0]}

    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, args=['--ros-args', '--params-file', str(path)])
    try:
        node = DrisfNode(context=ctx)  # the pipeline built from the file's values
        tester = rclpy.create_node('drisf_params_tester', context=ctx)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        executor.add_node(tester)
        try:
            got = {name: node._param(name) for name in PARAMETERS}
            assert got == want  # every value of the file applied
            assert node.pipeline.providers['stereo'] == 'sgbm' and node.pipeline.providers['instances'] == 'none'
            assert node.pipeline.config.solver.gauss_newton.max_iterations == 7
            assert node.pipeline.config.solver.foreground_weights == (1.0, 0.5, 0.5)
            assert (node.assembler.config.sync, node.assembler.config.slop) == ('approximate', 0.02)
            assert (node.processor.config.max_gap, node.processor.config.points_stride) == (2.5, 2)
            # No image was ever published: the static transform is there from the start.
            check_static_extrinsic(node, executor, tester, 'vehicle', changed['extrinsic.rotation'],
                                   changed['extrinsic.translation'])
        finally:
            executor.shutdown()
            tester.destroy_node()
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_a_node_started_with_the_shipped_parameter_file_has_the_defaults():
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, args=['--ros-args', '--params-file', str(PARAMS_FILE)])
    try:
        node = DrisfNode(context=ctx, pipeline=TrajectoryPipeline())
        tester = rclpy.create_node('drisf_params_tester', context=ctx)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        executor.add_node(tester)
        try:
            assert {name: node._param(name) for name in PARAMETERS} == shipped_values()
            # frames.camera is set: the extrinsic goes out before any image, base_link -> camera_left_optical.
            check_static_extrinsic(node, executor, tester, 'base_link', PARAMETERS['extrinsic.rotation'][0],
                                   PARAMETERS['extrinsic.translation'][0])
        finally:
            executor.shutdown()
            tester.destroy_node()
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
