"""drisf-replay: topics, every output type through the mcap, input formats, damage, --force, determinism."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bags.tools import StereoBagWriter, convert_kitti_odometry, write_synthetic
from node_harness import check_object_motion_array
from drisf_ros.core.gauss_newton import GaussNewtonConfig
from drisf_ros.core.solver import SolverConfig
from drisf_ros.paths import shared_data
from drisf_ros.pipeline import PipelineConfig
from drisf_ros.bag.replay import ERROR_TOPIC, ReplayError, ReplayOptions, find_topics, main, replay
from drisf_ros.ros.config import Topics
from drisf_ros.bag.io import open_bag

FAST = SolverConfig(gauss_newton=GaussNewtonConfig(max_iterations=5))
REPO = Path(__file__).resolve().parents[2]


def _config(**kw) -> PipelineConfig:
    return PipelineConfig(stereo='sgbm', device='cpu', solver=FAST, **kw)


def _quiet(_: str) -> None:
    pass


def _read(path: Path) -> dict[str, list[tuple[int, bytes]]]:
    out: dict[str, list[tuple[int, bytes]]] = {}
    with open_bag(path) as bag:
        for m in bag.messages():
            out.setdefault(m.topic, []).append((m.timestamp, bytes(m.data)))
    return out


def _decoded(path: Path, topic: str) -> list:
    with open_bag(path) as bag:
        return [bag.deserialize(m) for m in bag.messages([topic])]


# ---------------------------------------------------------------- topics


def test_find_topics_by_suffix_prefers_raw_and_reports_ambiguity():
    img, cmp, info = 'sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage', 'sensor_msgs/msg/CameraInfo'
    topics = {'/s/left/image_rect': img, '/s/left/image_rect/compressed': cmp, '/s/right/image_rect/compressed': cmp,
              '/s/left/camera_info': info, '/s/right/camera_info': info,
              '/ground_truth/camera_pose': 'geometry_msgs/msg/PoseStamped'}
    roles = find_topics(topics)
    assert roles.left_image == '/s/left/image_rect'  # raw preferred over its compressed twin
    assert roles.right_image == '/s/right/image_rect/compressed'
    assert (roles.left_info, roles.right_info, roles.gt_pose) == ('/s/left/camera_info', '/s/right/camera_info',
                                                                  '/ground_truth/camera_pose')
    two = {**topics, '/t/left/camera_info': info}
    with pytest.raises(ReplayError, match='left_info: 2 topics'):
        find_topics(two)
    assert find_topics(two, {'left_info': '/t/left/camera_info'}).left_info == '/t/left/camera_info'
    with pytest.raises(ReplayError, match='no such topic'):
        find_topics(topics, {'left_image': '/nope'})
    with pytest.raises(ReplayError, match='has type sensor_msgs/msg/CameraInfo'):
        find_topics(topics, {'left_image': '/s/left/camera_info'})
    with pytest.raises(ReplayError, match='unknown --topic-map role'):
        find_topics(topics, {'middle_image': '/x'})
    with pytest.raises(ReplayError, match="right_info: no topic"):
        find_topics({k: v for k, v in topics.items() if k != '/s/right/camera_info'})


# ---------------------------------------------------------------- a synthetic replay, read back


@pytest.fixture(scope='module')
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp('syn')
    write_synthetic(root / 'in', n_frames=3, width=320, height=96, seed=7, n_cars=4, n_parked=1, dense='instances')
    summary = replay(root / 'in', root / 'out', pipeline_config=_config(), options=ReplayOptions(progress=False),
                     log=_quiet)
    return root, summary


def test_replay_recovers_the_ground_truth_motions(synthetic):
    from drisf_ros.eval.demo import evaluate

    root, summary = synthetic
    assert summary.sets == 3 and summary.pairs == 2 and not summary.errors
    ev = evaluate(root / 'out', root / 'in_gt')
    # Ego: every pair solved, within 4 cm and 0.1 deg of the truth (1 m steps; 5 GN steps only), as the summary says.
    assert len(ev['ego_pairs']) == 2
    assert max(e['t_err_m'] for e in ev['ego_pairs']) < 0.04
    assert max(e['r_err_deg'] for e in ev['ego_pairs']) < 0.1
    assert [round(e['t_err_m'], 9) for e in summary.ego_errors] == [round(e['t_err_m'], 9) for e in ev['ego_pairs']]
    # The nearest moving car (id 2, 14 m/s, ~600 px) is found in every pair and its world motion
    # (1.4 m per pair) is recovered to within 0.5 m at its centroid and 3 deg.
    car = [o for o in ev['objects'] if o['gt_id'] == 2]
    assert len(car) == 2 and all(o['matched'] and o['iou'] > 0.5 for o in car)
    assert all(o['t_err_m'] < 0.5 and o['r_err_deg'] < 3.0 for o in car)
    assert all(not o['matched'] for o in ev['objects'] if o['parked'])  # static: background


def test_every_output_type_round_trips_through_the_mcap(synthetic):
    """Decode each output topic and compare it with the pipeline's own result for the first pair."""
    from drisf_ros.viz.colour import scene_flow_to_colour
    from drisf_ros.pipeline import SceneFlowPipeline
    from drisf_ros.ros.inputs import frame_from_messages
    from msg_adapters.disparity import disparity_from_msg
    from msg_adapters.image import image_to_array
    from msg_adapters.motion import read_multi_dof_trajectory, read_odometry, read_pose_array
    from msg_adapters.pointcloud2 import read_points

    root, summary = synthetic
    topics = Topics(prefix='/drisf')
    with open_bag(root / 'out') as bag:
        types = bag.topics
        counts = bag.counts
    assert types == topics.types()  # every output of the node, nothing on ERROR_TOPIC
    # One per pair; the static transform once (the frame never changes); /diagnostics at ~1 Hz
    # of bag time (the two pairs are 0.1 s apart: one).
    assert counts == {topic: 1 if topic in ('/tf_static', '/diagnostics') else 2 for topic in types}, counts
    # The mcap package reads the same messages, byte for byte.
    from mcap.reader import make_reader

    ours = _read(root / 'out')
    with (root / 'out' / 'out.mcap').open('rb') as f:
        theirs: dict[str, list[tuple[int, bytes]]] = {}
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            theirs.setdefault(channel.topic, []).append((message.log_time, bytes(message.data)))
    assert theirs == ours
    # The same pair, computed directly from the input messages.
    roles = summary.topics
    msgs = {}
    with open_bag(root / 'in') as bag:
        for m in bag.messages(roles.inputs()):
            msgs.setdefault(m.timestamp, {})[m.topic] = bag.deserialize(m)
    stamps = sorted(msgs)
    frames = [frame_from_messages(*(msgs[s][t] for t in roles.inputs())) for s in stamps[:2]]
    result = SceneFlowPipeline(_config()).step(frames[0], frames[1])

    def first(key):
        return _decoded(root / 'out', topics.name(key))[0]

    np.testing.assert_array_equal(image_to_array(first('scene_flow')), result.scene_flow)
    np.testing.assert_array_equal(image_to_array(first('disparity_warped')), result.disparity_warp)
    np.testing.assert_array_equal(image_to_array(first('flow')), result.flow_rigid)
    np.testing.assert_array_equal(image_to_array(first('instances')), result.instances)
    disp = disparity_from_msg(first('disparity'))
    ok = np.isfinite(result.disparity0)
    assert ok.mean() > 0.5
    np.testing.assert_array_equal(disp.valid, ok)
    np.testing.assert_array_equal(disp.image[ok], result.disparity0[ok])
    assert disp.f == pytest.approx(result.camera.fx) and disp.t == pytest.approx(result.camera.baseline)
    np.testing.assert_array_equal(image_to_array(first('scene_flow_colour')), scene_flow_to_colour(result.scene_flow))
    pts = read_points(first('points'))
    assert len(pts) == int((np.isfinite(result.scene_flow).all(-1) & (result.disparity0 > 0)).sum())
    good = [o for o in result.objects if o.ok]
    motions = read_multi_dof_trajectory(first('object_motions'))
    assert motions.ids == [o.instance_id for o in good] and motions.ids
    np.testing.assert_allclose(motions.transforms, np.stack([o.world_motion for o in good]), atol=1e-6)
    np.testing.assert_allclose(read_pose_array(first('objects'))[:, :3, 3], np.stack([o.centroid for o in good]),
                               atol=1e-6)
    assert len(first('object_markers').markers) >= len(good)
    odom = read_odometry(first('odom'))
    assert (odom.frame_id, odom.child_frame_id, odom.stamp_ns) == ('odom', 'base_link', stamps[1])
    # Camera forward (optical z) is base_link x: the ego drove ~1 m forward.
    assert odom.pose[0, 3] == pytest.approx(result.ego.motion[2, 3], abs=1e-9) and odom.pose[0, 3] > 0.8
    status = first('status')  # per set on /drisf/status; /diagnostics at ~1 Hz of bag time
    keys = {kv.key for kv in status.status[0].values}
    assert {'stamp0', 'stamp1', 'ego_ok'} <= keys and not any(k.startswith('time_ms.') for k in keys)
    diagnostics = _decoded(root / 'out', '/diagnostics')
    assert diagnostics and diagnostics[0].status[0].name == 'drisf_ros: scene flow pair'
    # The one object message: every object of the result (failed ones too), in odom at t1.
    check_object_motion_array(first('object_motion_array'), result, odom.pose, stamps[1])


def test_replay_writes_tf_that_rosbags_and_the_mcap_reader_decode(synthetic):
    """/tf: odom -> base_link equal to /drisf/odom, per pair; /tf_static: base_link -> the camera
    frame (the extrinsic), once, offered transient-local; both decode with rosbags' AnyReader
    (its Jazzy typestore has TFMessage) and from the mcap reader's records with rclpy's tf2_msgs."""
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message
    from rosbags.highlevel import AnyReader
    from rosbags.interfaces import QosDurability
    from rosbags.typesys import Stores, get_typestore
    from tf2_msgs.msg import TFMessage

    from drisf_ros.core.odometry import OPTICAL_TO_BODY
    from msg_adapters.motion import read_odometry
    from msg_adapters.tf import read_tf_message

    root, _ = synthetic
    with AnyReader([root / 'out'], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        conns = [c for c in reader.connections if c.topic in ('/tf', '/tf_static', '/drisf/odom')]
        qos = {c.topic: c.ext.offered_qos_profiles for c in conns}
        decoded: dict[str, list] = {}
        for c, t, raw in reader.messages(connections=conns):
            decoded.setdefault(c.topic, []).append((t, reader.deserialize(raw, c.msgtype)))
    assert [q.durability for q in qos['/tf_static']] == [QosDurability.TRANSIENT_LOCAL] and qos['/tf_static'][0].depth == 1
    assert [q.durability for q in qos['/tf']] == [QosDurability.VOLATILE]
    odoms = [read_odometry(m) for _, m in decoded['/drisf/odom']]
    tfs = [read_tf_message(m) for _, m in decoded['/tf']]
    assert len(tfs) == len(odoms) == 2
    for (log_time, _), (tf,), odom in zip(decoded['/tf'], tfs, odoms):
        assert (tf.parent, tf.child, tf.stamp_ns, log_time) == ('odom', 'base_link', odom.stamp_ns, odom.stamp_ns)
        np.testing.assert_allclose(tf.matrix, odom.pose, atol=1e-9)
    ((static_time, static_msg),) = decoded['/tf_static']
    (static,) = read_tf_message(static_msg)
    assert (static.parent, static.child) == ('base_link', 'camera') and static_time < odoms[0].stamp_ns  # at the first set
    np.testing.assert_allclose(static.matrix, OPTICAL_TO_BODY, atol=1e-12)
    # The mcap reader: a ros2msg schema, CDR records that rclpy's TFMessage decodes to the same transforms.
    with (root / 'out' / 'out.mcap').open('rb') as f:
        records = [(s, c, m) for s, c, m in make_reader(f).iter_messages(topics=['/tf', '/tf_static'], log_time_order=True)]
    assert {(s.name, s.encoding, c.message_encoding) for s, c, _ in records} == {('tf2_msgs/msg/TFMessage', 'ros2msg', 'cdr')}
    by_topic: dict[str, list] = {}
    for _, c, m in records:
        by_topic.setdefault(c.topic, []).append(read_tf_message(deserialize_message(m.data, TFMessage)))
    assert repr(by_topic['/tf']) == repr(tfs) and repr(by_topic['/tf_static']) == repr([[static]])


# ---------------------------------------------------------------- inputs


@pytest.fixture(scope='module')
def tiny_sequence():
    from drisf_ros.synthetic import make_sequence

    return make_sequence(3, width=128, height=48, seed=3, n_cars=1, n_parked=0)


def _write_bag(path: Path, seq, *, storage='mcap', compressed=None, skip=None, corrupt=None) -> Path:
    with StereoBagWriter(path, storage=storage, compressed=compressed) as w:
        for k, f in enumerate(seq.frames):
            stamp = int(round(f.stamp * 1e9))
            if k == skip:  # everything but the right image
                from msg_adapters.image import array_to_image
                from msg_adapters.stamps import make_header

                hl = make_header(stamp, 'camera', types=w.types)
                info_l, info_r = w._infos(seq.camera, hl, make_header(stamp, 'camera_right', types=w.types))
                w.bag.write(w.topics.left_info, info_l, stamp)
                w.bag.write(w.topics.right_info, info_r, stamp)
                w.bag.write(w.topics.left_image, array_to_image(f.left, 'rgb8', hl, types=w.types), stamp)
                continue
            if k == corrupt:  # a left image whose step is shorter than a row
                real = w._image
                w._image = lambda img, h, real=real: dataclasses.replace(real(img, h), step=3)
                w.write_set(stamp, f.left, f.right, seq.camera)
                w._image = real
                continue
            w.write_set(stamp, f.left, f.right, seq.camera, gt_pose=seq.poses[k])
    return path


@pytest.fixture(scope='module')
def reference(tmp_path_factory, tiny_sequence):
    root = tmp_path_factory.mktemp('ref')
    _write_bag(root / 'in', tiny_sequence)
    replay(root / 'in', root / 'out', pipeline_config=_config(instances='none'), options=ReplayOptions(progress=False),
           log=_quiet)
    return _read(root / 'out')


@pytest.mark.parametrize('storage,compressed', [('sqlite3', None), ('ros1', None), ('mcap', 'png'), ('mcap', 'jpeg')])
def test_input_formats_replay_alike(tmp_path, tiny_sequence, reference, storage, compressed):
    src = _write_bag(tmp_path / ('in.bag' if storage == 'ros1' else 'in'), tiny_sequence, storage=storage,
                     compressed=compressed)
    summary = replay(src, tmp_path / 'out', pipeline_config=_config(instances='none'),
                     options=ReplayOptions(progress=False), log=_quiet)
    assert summary.pairs == 2 and not summary.errors
    # pairs/s over the stream (first message read to last output written), not the processing alone.
    assert 0 < summary.process_s < summary.stream_s < summary.wall_s
    assert summary.pairs_per_s == pytest.approx(summary.pairs / summary.stream_s)
    assert summary.to_json()['pairs_per_s'] == summary.pairs_per_s
    got = _read(tmp_path / 'out')
    assert sorted(got) == sorted(reference)
    if compressed == 'jpeg':  # lossy: same topics and stamps, other pixels
        assert {t: [s for s, _ in v] for t, v in got.items()} == {t: [s for s, _ in v] for t, v in reference.items()}
    else:  # same pixels in: the same bytes out, whatever the container
        assert got == reference


def test_incomplete_and_bad_sets_become_error_records(tmp_path):
    from drisf_ros.synthetic import make_sequence

    # 4 m/s: the pair 0 -> 3 s that spans the lost sets is short enough to solve (at 10 m/s
    # its 3 m on this 128 px image are not, and the ego check rightly withholds it).
    seq = make_sequence(4, width=128, height=48, seed=3, n_cars=1, n_parked=0, ego_speed=4.0)
    _write_bag(tmp_path / 'in', seq, skip=1, corrupt=2)
    rc = main([str(tmp_path / 'in'), '--out', str(tmp_path / 'out'), '--stereo', 'sgbm', '--device', 'cpu',
               '--instances', 'none', '--gn-iterations', '5', '--no-progress', '--quiet'])
    assert rc == 1
    records = _decoded(tmp_path / 'out', ERROR_TOPIC)
    kinds = [r.name.split(': ', 1)[1] for r in records]
    assert kinds == ['incomplete', 'input/layout']
    values = [{kv.key: kv.value for kv in r.values} for r in records]
    assert [v['stamp_ns'] for v in values] == ['100000000', '200000000']
    assert 'lacks right image' in records[0].message
    # Set 3 pairs with set 0 (the last processed one): nothing else is lost.
    odom = _decoded(tmp_path / 'out', '/drisf/odom')
    assert [o.header.stamp.nanosec for o in odom] == [300_000_000]


def test_truncated_input_keeps_what_came_before_and_says_where(tmp_path, tiny_sequence):
    from drisf_ros.synthetic import make_sequence

    # 480x144 raw rgb8: ~0.4 MB per set, so the 1 MiB chunks close every 2-3 sets.
    seq = make_sequence(7, width=480, height=144, seed=3, n_cars=1, n_parked=0)
    _write_bag(tmp_path / 'in', seq)
    mcap = tmp_path / 'in' / 'in.mcap'
    with mcap.open('r+b') as f:
        f.truncate(mcap.stat().st_size * 7 // 10)
    rc = main([str(tmp_path / 'in'), '--out', str(tmp_path / 'out'), '--stereo', 'sgbm', '--device', 'cpu',
               '--instances', 'none', '--gn-iterations', '5', '--processing-scale', '0.3', '--no-progress', '--quiet'])
    assert rc == 1
    with open_bag(tmp_path / 'out') as bag:  # closed properly: indexed, no recovery needed
        assert bag.recovered is None
        n_odom = bag.counts['/drisf/odom']
    records = _decoded(tmp_path / 'out', ERROR_TOPIC)
    truncated = [r for r in records if r.name.endswith(': truncated')]
    assert len(truncated) == 1 and 'ends at byte' in truncated[0].message and 'in.mcap' in truncated[0].message
    # What survived the cut, read directly: complete sets and sets cut in half.
    from drisf_ros.bag.io import BagTruncatedError

    per_stamp: dict[int, int] = {}
    with open_bag(tmp_path / 'in') as bag:
        with pytest.raises(BagTruncatedError):
            for m in bag.messages():
                if m.topic != '/ground_truth/camera_pose':
                    per_stamp[m.timestamp] = per_stamp.get(m.timestamp, 0) + 1
    complete = sum(n == 4 for n in per_stamp.values())
    assert 3 <= complete < 7
    assert n_odom == complete - 1  # every pair before the cut was processed
    # A set cut in half is reported as incomplete, not silently dropped.
    assert sum(r.name.endswith(': incomplete') for r in records) == sum(n < 4 for n in per_stamp.values())


def test_existing_output_needs_force(tmp_path, tiny_sequence):
    _write_bag(tmp_path / 'in', tiny_sequence)
    args = [str(tmp_path / 'in'), '--out', str(tmp_path / 'out'), '--stereo', 'sgbm', '--device', 'cpu',
            '--instances', 'none', '--gn-iterations', '5', '--no-progress', '--quiet', '--max-sets', '2']
    assert main(args) == 0
    before = _read(tmp_path / 'out')
    assert len(before['/drisf/odom']) == 1
    stamp = (tmp_path / 'out' / 'metadata.yaml').stat().st_mtime_ns
    assert main(args[:-2]) == 2  # exists: refused, untouched
    assert (tmp_path / 'out' / 'metadata.yaml').stat().st_mtime_ns == stamp
    assert main(args[:-2] + ['--force']) == 0  # all 3 sets this time
    assert len(_read(tmp_path / 'out')['/drisf/odom']) == 2
    keep = tmp_path / 'notes'
    keep.mkdir()
    (keep / 'a.txt').write_text('mine')
    assert main([str(tmp_path / 'in'), '--out', str(keep), '--force', '--no-progress', '--quiet']) == 2
    assert (keep / 'a.txt').read_text() == 'mine'
    assert main([str(tmp_path / 'missing'), '--out', str(tmp_path / 'o2')]) == 2


def test_same_input_gives_byte_identical_messages_in_two_processes(tmp_path, tiny_sequence):
    _write_bag(tmp_path / 'in', tiny_sequence)
    env = {**os.environ, 'PYTHONHASHSEED': 'random'}
    for name in ('a', 'b'):
        cmd = [sys.executable, '-m', 'drisf_ros.bag.replay', str(tmp_path / 'in'), '--out', str(tmp_path / name),
               '--stereo', 'sgbm', '--device', 'cpu', '--gn-iterations', '5', '--no-progress', '--quiet']
        done = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr
    a, b = _read(tmp_path / 'a'), _read(tmp_path / 'b')
    assert set(a) == set(b) and len(a['/drisf/scene_flow']) == 2
    for topic in a:
        assert a[topic] == b[topic], topic


def test_shared_kitti_sequence_replay_reports_plausible_drift(tmp_path):
    seq = shared_data() / 'kitti_odometry' / 'sequences' / 's1'
    if not seq.is_dir():
        pytest.skip(f'shared KITTI odometry data not found at {seq} (set DRISF_SHARED_DATA)')
    # Frames 0-9 (10.7 m, one 10 m segment) at half resolution, 5 GN steps: a bounded test, not the
    # benchmark (bags/README.md: full resolution, 51 frames, 1.0 % and 0.2 deg per 10 m).
    convert_kitti_odometry(seq, tmp_path / 'in', frames='0:10')
    summary = replay(tmp_path / 'in', tmp_path / 'out', pipeline_config=_config(processing_scale=0.5),
                     options=ReplayOptions(progress=False, with_points=False, with_colour=False), log=_quiet)
    assert summary.pairs == 9 and not summary.errors
    d = summary.drift
    assert d is not None and d['segments'] >= 1 and d['path_m'] > 10.0
    assert d['t_err_m'] < 0.05 * d['length_m']  # under 5 % of the distance (measured 2.1 %)
    assert d['r_err_deg'] < 2.0  # measured 0.85 deg
    assert 'drift per 10 m' in summary.report()


def test_topic_map_picks_between_two_cameras(tmp_path, tiny_sequence, capsys):
    from drisf_ros.bag.io import BagWriter

    _write_bag(tmp_path / 'one', tiny_sequence)
    with open_bag(tmp_path / 'one') as src, BagWriter(tmp_path / 'two') as dst:
        for m in src.messages():
            for ns in ('/front', '/rear'):
                dst.write_raw(ns + m.topic, m.msgtype, m.timestamp, m.data)
    base = [str(tmp_path / 'two'), '--stereo', 'sgbm', '--device', 'cpu', '--instances', 'none',
            '--gn-iterations', '2', '--no-progress', '--quiet', '--max-sets', '2']
    assert main(base + ['--out', str(tmp_path / 'o1')]) == 2
    assert 'left_image: 2 topics' in capsys.readouterr().err
    mapping = ['--topic-map', 'left_image=/rear/stereo/left/image_rect,right_image=/rear/stereo/right/image_rect',
               '--topic-map', 'left_info=/rear/stereo/left/camera_info',
               '--topic-map', 'right_info=/rear/stereo/right/camera_info,gt_pose=/rear/ground_truth/camera_pose']
    assert main(base + ['--out', str(tmp_path / 'o2')] + mapping) == 0
    assert len(_read(tmp_path / 'o2')['/drisf/odom']) == 1
    assert main(base + ['--out', str(tmp_path / 'o3'), '--topic-map', 'left_image']) == 2
    assert 'role=/topic' in capsys.readouterr().err



def test_overlapped_cues_give_the_outputs_of_one_set_at_a_time(tmp_path, monkeypatch):
    """The next set's cues computed while a pair solves, and each pair's messages built while the
    next one solves (the default), change no output byte and no message's place in the bag, also
    where a lost set makes the pair span two frames and an error record goes between pairs."""
    from drisf_ros.pipeline import SceneFlowPipeline
    from drisf_ros.synthetic import make_sequence

    seq = make_sequence(6, width=160, height=64, seed=4, n_cars=1, n_parked=0, ego_speed=4.0)
    src = _write_bag(tmp_path / 'in', seq, skip=3)
    outs, prefetched, order, builders, depths = {}, {}, {}, {}, {}
    import threading

    from drisf_ros.ros import stream

    real_messages = stream.result_messages

    def spied(*args, **kwargs):
        builders.setdefault(overlap, set()).add(threading.current_thread().name.split('_')[0])
        return real_messages(*args, **kwargs)

    monkeypatch.setattr(stream, 'result_messages', spied)
    for overlap in (True, False):
        pipe = SceneFlowPipeline(_config(instances='proposals'))
        assert pipe.cue_worker_kind == 'process'  # the default on the CPU
        calls = []  # pairs whose cues were ready, computed in the cue process while the last pair solved
        queued = depths.setdefault(overlap, [])  # pairs queued in the cue process as each pair starts
        original = pipe._take_prefetched
        pipe._take_prefetched = lambda f0, f1, original=original, calls=calls, pipe=pipe, queued=queued: (
            queued.append(len(pipe._prefetched)),
            (lambda cues: (cues is not None and calls.append(f1.stamp), cues)[1])(original(f0, f1)))[1]
        out = tmp_path / f'out_{overlap}'
        try:
            summary = replay(src, out, pipeline=pipe, options=ReplayOptions(progress=False, overlap=overlap), log=_quiet)
        finally:
            pipe.close()
        assert summary.pairs == 4, summary.report()
        outs[overlap], prefetched[overlap] = _read(out), len(calls)
        with open_bag(out) as bag:
            order[overlap] = [(m.topic, m.timestamp, bytes(m.data)) for m in bag.messages()]
    assert outs[True] == outs[False]
    assert order[True] == order[False]
    assert any(topic == '/drisf/errors' for topic, _, _ in order[True])
    assert {len(v) for k, v in outs[True].items() if k.endswith('/odom')} == {4}
    assert prefetched == {True: 3, False: 0}  # every pair after the first had its cues ready
    assert max(depths[True]) == 2 and max(depths[False]) == 0  # the pair after next queued too (READ_AHEAD)
    assert builders == {True: {'drisf-messages'}, False: {'MainThread'}}  # the output stage ran beside


def test_the_cue_process_is_ready_before_the_first_message_is_read(tmp_path):
    """The replay starts the cue process before it reads: no pair's cues are computed in the
    replaying process (the first pair's were, while the child started), and the time to start
    the child falls outside the timed stream (first message read to last output written)."""
    from drisf_ros.pipeline import SceneFlowPipeline
    from drisf_ros.synthetic import make_sequence

    seq = make_sequence(3, width=160, height=64, seed=4, n_cars=1, n_parked=0, ego_speed=4.0)
    src = _write_bag(tmp_path / 'in', seq)
    pipe = SceneFlowPipeline(_config(instances='proposals'))
    assert pipe.cue_worker_kind == 'process'
    ready_at, here = [], []
    start, resized = pipe.start_workers, pipe._resized_cues
    pipe.start_workers = lambda *a, **k: (start(*a, **k), ready_at.append(time.perf_counter()))[0]
    pipe._resized_cues = lambda *a, **k: (here.append(a[1].stamp), resized(*a, **k))[1]
    try:
        summary = replay(src, tmp_path / 'out', pipeline=pipe, options=ReplayOptions(progress=False), log=_quiet)
    finally:
        pipe.close()
    assert summary.pairs == 2, summary.report()
    assert len(ready_at) == 1 and ready_at[0] < summary.first_read_at
    assert here == []  # every pair's cues came from the child
