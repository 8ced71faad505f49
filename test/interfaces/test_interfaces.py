"""The interface packages `make setup` builds (interfaces/: tf2_msgs, drisf_msgs): they import with
nothing sourced, serialise, go over rclpy, agree with rosbags byte for byte and hash for hash,
and travel through an mcap rosbag2 that rosbags and the mcap reader both decode."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import rclpy
from node_harness import ros_context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from msg_adapters import objects
from msg_adapters.factory import RCLPY_TYPES
from msg_adapters.interfaces import MSG_DIR, drisf_msg_definitions, register_drisf_types
from msg_adapters.objects import ObjectRecord, object_motion_array, read_object_motion_array
from msg_adapters.stamps import make_header
from msg_adapters.tf import read_tf_message, tf_message, transform_stamped

REPO = Path(__file__).resolve().parents[2]
TF = 'tf2_msgs/msg/TFMessage'
OBJECTS = 'drisf_msgs/msg/ObjectMotionArray'


def typestore():
    store = get_typestore(Stores.ROS2_JAZZY)
    register_drisf_types(store)
    return store


def odom_base() -> np.ndarray:
    t = np.eye(4)
    c, s = math.cos(0.4), math.sin(0.4)
    t[:2, :2] = [[c, -s], [s, c]]
    t[:3, 3] = [12.5, -3.0, 0.0]
    return t


def tf_msg(types):
    return tf_message([transform_stamped(odom_base(), 'odom', 'base_link', 1_234_567_890_123, types=types)], types=types)


def objects_msg(types):
    cov = np.diag([0.01, 0.02, 0.03, 0.001, 0.002, 0.003])
    cov[0, 5] = cov[5, 0] = 0.0004
    recs = [
        ObjectRecord(id=3, status=objects.STATUS_OK, reason='ok', moving=True, pose=np.array([2.0, 0.5, 15.0]),
                     world_motion=odom_base(), world_motion_covariance=cov, twist=np.array([5.0, 0.1, 0.0, 0.0, 0.0, 0.4]),
                     twist_covariance=4 * cov, points=1200, class_name='car', score=0.5),
        ObjectRecord(id=4, status=objects.STATUS_FAILED, reason='ransac_failed', moving=False, pose=np.array([-1.0, 0.0, 9.0]), points=12),
    ]
    return object_motion_array(make_header(1_234_567_890_123, 'odom', types=types), recs, types=types)


def test_the_interfaces_are_built_from_the_repository_definitions_into_the_venv():
    import drisf_msgs.msg
    import tf2_msgs.msg

    prefix = Path(sys.prefix).resolve()
    # drisf_msgs is always built here; tf2_msgs too unless a ROS install provides it.
    assert Path(drisf_msgs.__file__).resolve().is_relative_to(prefix), drisf_msgs.__file__
    for pkg, module, names in (('drisf_msgs', drisf_msgs, ('ObjectMotion', 'ObjectMotionArray')), ('tf2_msgs', tf2_msgs, ('TFMessage',))):
        share = Path(module.__file__).resolve().parents[4] / 'share' / pkg / 'msg'
        for name in names:
            installed = (share / f'{name}.msg').read_text()
            assert installed == (REPO / 'interfaces' / pkg / 'msg' / f'{name}.msg').read_text() or pkg == 'tf2_msgs'
            assert hasattr(module.msg, name)
    assert (REPO / 'interfaces' / 'tf2_msgs' / 'msg' / 'TFMessage.msg').read_text().split('\n')[0] == 'geometry_msgs/TransformStamped[] transforms'
    # The package data the replay registers with rosbags is the interface package's own text.
    assert drisf_msg_definitions() == {f'drisf_msgs/msg/{n}': (REPO / 'interfaces/drisf_msgs/msg' / f'{n}.msg').read_text()
                                       for n in ('ObjectMotion', 'ObjectMotionArray')}
    assert (MSG_DIR / 'drisf_msgs' / 'ObjectMotion.msg').is_file()


def test_type_hashes_agree_with_rosbags_so_bags_and_live_topics_match():
    """rosidl's RIHS01 hash of each built type (share/<pkg>/msg/<Name>.json) equals the one rosbags
    computes: for TFMessage that is upstream Jazzy's, for drisf_msgs the registered .msg text."""
    import drisf_msgs
    import tf2_msgs

    store = typestore()
    for module, name in ((tf2_msgs, TF), (drisf_msgs, OBJECTS), (drisf_msgs, 'drisf_msgs/msg/ObjectMotion')):
        pkg, _, leaf = name.split('/')
        described = Path(module.__file__).resolve().parents[4] / 'share' / pkg / 'msg' / f'{leaf}.json'
        hashes = {h['type_name']: h['hash_string'] for h in json.loads(described.read_text())['type_hashes']}
        assert hashes[name] == store.hash_rihs01(name), name
        assert hashes[name].startswith('RIHS01_')


def test_a_fresh_shell_imports_and_serialises_with_nothing_sourced():
    """No LD_LIBRARY_PATH, AMENT_PREFIX_PATH or PYTHONPATH: the venv's python alone finds the built libraries."""
    code = (
        'import rclpy, tf2_msgs.msg, drisf_msgs.msg\n'
        'from geometry_msgs.msg import TransformStamped\n'
        'from rclpy.serialization import serialize_message, deserialize_message\n'
        'm = drisf_msgs.msg.ObjectMotionArray(objects=[drisf_msgs.msg.ObjectMotion(id=42, reason="ok")])\n'
        'back = deserialize_message(serialize_message(m), drisf_msgs.msg.ObjectMotionArray)\n'
        't = tf2_msgs.msg.TFMessage(transforms=[TransformStamped(child_frame_id="base_link")])\n'
        't2 = deserialize_message(serialize_message(t), tf2_msgs.msg.TFMessage)\n'
        'print(back.objects[0].id, back.objects[0].reason, t2.transforms[0].child_frame_id)\n'
    )
    env = {'PATH': '/usr/bin:/bin', 'HOME': os.environ.get('HOME', '/tmp')}
    run = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True, text=True, timeout=120, cwd='/')
    assert run.returncode == 0, run.stdout + run.stderr
    assert run.stdout.split() == ['42', 'ok', 'base_link']


def test_rclpy_and_rosbags_each_decode_the_others_bytes():
    """The same content serialised by rclpy and by rosbags: same length, and each side decodes the
    other's bytes to the same values (alignment padding bytes are not zeroed by rclpy, so not compared)."""
    import drisf_msgs.msg
    import tf2_msgs.msg

    store = typestore()
    cases = ((TF, tf_msg, tf2_msgs.msg.TFMessage, read_tf_message), (OBJECTS, objects_msg, drisf_msgs.msg.ObjectMotionArray, read_object_motion_array))
    for name, build, cls, read in cases:
        from_rclpy = serialize_message(build(RCLPY_TYPES))
        from_rosbags = bytes(store.serialize_cdr(build(store), name))
        assert len(from_rclpy) == len(from_rosbags), name
        by_rosbags, by_rclpy = read(store.deserialize_cdr(from_rclpy, name)), read(deserialize_message(from_rosbags, cls))
        assert repr(by_rosbags) == repr(by_rclpy) == repr(read(build(RCLPY_TYPES))), name
    back = read_object_motion_array(deserialize_message(bytes(store.serialize_cdr(objects_msg(store), OBJECTS)), drisf_msgs.msg.ObjectMotionArray))
    assert [(o.id, o.reason, o.class_name) for o in back.objects] == [(3, 'ok', 'car'), (4, 'ransac_failed', '')]


def test_publish_and_receive_both_types_over_rclpy():
    import drisf_msgs.msg
    import tf2_msgs.msg

    store = typestore()
    static = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    with ros_context() as ctx:
        node = rclpy.create_node('interfaces_test', context=ctx)
        executor = SingleThreadedExecutor(context=ctx)
        executor.add_node(node)
        received: dict[str, list] = {'/tf_static': [], '/objects': []}
        # /tf_static as tf2 uses it: the publisher's one message reaches a subscriber that joins later.
        tf_pub = node.create_publisher(tf2_msgs.msg.TFMessage, '/tf_static', static)
        obj_pub = node.create_publisher(drisf_msgs.msg.ObjectMotionArray, '/objects', 10)
        tf_pub.publish(tf_msg(RCLPY_TYPES))
        node.create_subscription(tf2_msgs.msg.TFMessage, '/tf_static', received['/tf_static'].append, static)
        node.create_subscription(drisf_msgs.msg.ObjectMotionArray, '/objects', received['/objects'].append, 10)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not (received['/tf_static'] and received['/objects']):
            obj_pub.publish(objects_msg(RCLPY_TYPES))
            executor.spin_once(timeout_sec=0.05)
        hashes = {topic: [str(i.topic_type_hash) for i in node.get_publishers_info_by_topic(topic)] for topic in received}
        executor.shutdown()
        node.destroy_node()
    assert len(received['/tf_static']) == 1, received
    (got,) = read_tf_message(received['/tf_static'][0])
    assert (got.parent, got.child, got.stamp_ns) == ('odom', 'base_link', 1_234_567_890_123)
    np.testing.assert_allclose(got.matrix, odom_base(), atol=1e-12)
    arrived = read_object_motion_array(received['/objects'][0])
    want = read_object_motion_array(objects_msg(RCLPY_TYPES))
    assert (arrived.frame_id, arrived.stamp_ns, len(arrived.objects)) == ('odom', 1_234_567_890_123, 2)
    for a, w in zip(arrived.objects, want.objects):
        assert (a.id, a.status, a.reason, a.moving, a.points, a.class_name) == (w.id, w.status, w.reason, w.moving, w.points, w.class_name)
        np.testing.assert_array_equal(a.world_motion, w.world_motion)
    np.testing.assert_array_equal(arrived.objects[0].twist_covariance, want.objects[0].twist_covariance)
    assert arrived.objects[1].world_motion_covariance is None and math.isnan(arrived.objects[1].score)
    # What the graph advertises is the hash rosbags writes into a bag for the same type.
    assert hashes == {'/tf_static': [store.hash_rihs01(TF)], '/objects': [store.hash_rihs01(OBJECTS)]}


def test_both_types_travel_through_an_mcap_bag(tmp_path: Path):
    store = typestore()
    bag = tmp_path / 'bag'
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        tf_conn = writer.add_connection('/tf_static', TF, typestore=store)
        obj_conn = writer.add_connection('/drisf/objects', OBJECTS, typestore=store)
        writer.write(tf_conn, 1_234_567_890_123, store.serialize_cdr(tf_msg(store), TF))
        writer.write(obj_conn, 1_234_567_890_123, store.serialize_cdr(objects_msg(store), OBJECTS))
    # rosbags reads it with the definitions stored in the bag (a typestore that never heard of drisf_msgs).
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        decoded = {c.topic: reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()}
    (tf_back,) = read_tf_message(decoded['/tf_static'])
    assert (tf_back.parent, tf_back.child) == ('odom', 'base_link')
    np.testing.assert_allclose(tf_back.matrix, odom_base(), atol=1e-12)
    objs = read_object_motion_array(decoded['/drisf/objects'])
    assert [(o.id, o.status, o.reason, o.points) for o in objs.objects] == [(3, 0, 'ok', 1200), (4, 4, 'ransac_failed', 12)]
    np.testing.assert_array_equal(objs.objects[0].world_motion_covariance[0], [0.01, 0, 0, 0, 0, 0.0004])

    # The mcap reader: a ros2msg schema per type holding the .msg text; rclpy decodes the raw records.
    import drisf_msgs.msg
    import tf2_msgs.msg
    from mcap.reader import make_reader

    classes = {TF: tf2_msgs.msg.TFMessage, OBJECTS: drisf_msgs.msg.ObjectMotionArray}
    (path,) = bag.glob('*.mcap')
    with path.open('rb') as f:
        records = [(schema, channel, message) for schema, channel, message in make_reader(f).iter_messages()]
    assert sorted((s.name, s.encoding, c.message_encoding) for s, c, _ in records) == [
        ('drisf_msgs/msg/ObjectMotionArray', 'ros2msg', 'cdr'), ('tf2_msgs/msg/TFMessage', 'ros2msg', 'cdr')]
    for schema, _, message in records:
        assert schema.data.decode().startswith({TF: 'geometry_msgs/TransformStamped[] transforms', OBJECTS: 'std_msgs/Header header'}[schema.name])
        msg = deserialize_message(message.data, classes[schema.name])
        assert msg.transforms[0].child_frame_id == 'base_link' if schema.name == TF else [o.id for o in msg.objects] == [3, 4]


def test_make_setup_rebuilds_the_interfaces_exactly_when_a_definition_changes():
    """The Makefile's interface step is stamped: up to date after `make setup`, due again once a .msg is newer
    (-o: the venv step counts as done, so only the interface step's own inputs are judged)."""
    msg = 'interfaces/drisf_msgs/msg/ObjectMotion.msg'  # as the Makefile names it
    step = ['make', '-n', '-o', '.venv/.installed', '.venv/.interfaces']
    runs = [subprocess.run([*step, *extra], cwd=REPO, capture_output=True, text=True, timeout=60) for extra in ([], ['-W', msg])]
    assert [r.returncode for r in runs] == [0, 0], [r.stderr for r in runs]
    build = 'interfaces/build.sh .venv build/interfaces'
    assert build not in runs[0].stdout, 'the built interfaces are older than their definitions: run `make setup`'
    assert build in runs[1].stdout, runs[1].stdout
