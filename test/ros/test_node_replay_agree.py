"""Node and replay share one input path: a bag whose stamps jump back and a mask logged after its
set give the replay the same outputs as the node on the same messages (and the same as an
on-time mask)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from node_harness import FAST_SOLVER, Harness, TrajectoryPipeline, image_msgs, parameters, ros_context, tiny_frame

from bags.tools import StereoBagWriter
from drisf_ros.bag.io import open_bag
from drisf_ros.bag.replay import ReplayOptions, replay
from drisf_ros.ros.node import DrisfNode
from msg_adapters.image import array_to_image
from msg_adapters.motion import read_odometry
from msg_adapters.stamps import make_header, sec_to_ns

# A log that loops: three sets, then time jumps back 9 s (bag loop / simulator restart).
JUMP_STAMPS = (10.0, 10.1, 10.2, 1.0, 1.1, 1.2)


def _write(path: Path, frames: list, *, masks: list[np.ndarray] | None = None, mask_delay: float = 0.0) -> Path:
    """A bag of the frames in the given order, log time increasing 0.1 s per set whatever the stamps;
    masks (if any) logged ``mask_delay`` s after their set (negative: before)."""
    with StereoBagWriter(path) as w:
        for k, f in enumerate(frames):
            log = sec_to_ns(100.0 + 0.1 * k)
            stamp = sec_to_ns(f.stamp)
            hl = make_header(stamp, 'camera', types=w.types)
            hr = make_header(stamp, 'camera_right', types=w.types)
            info_l, info_r = w._infos(f.camera, hl, hr)
            if masks is not None and mask_delay < 0:
                w.bag.write('/stereo/instances', array_to_image(masks[k], '16UC1', hl, types=w.types), log + sec_to_ns(mask_delay))
            w.bag.write(w.topics.left_info, info_l, log)
            w.bag.write(w.topics.right_info, info_r, log)
            w.bag.write(w.topics.left_image, w._image(f.left, hl), log)
            w.bag.write(w.topics.right_image, w._image(f.right, hr), log)
            if masks is not None and mask_delay >= 0:
                w.bag.write('/stereo/instances', array_to_image(masks[k], '16UC1', hl, types=w.types), log + sec_to_ns(mask_delay))
    return path


def _replay_odom(src: Path, out: Path, pipeline, **options) -> tuple[list[tuple[int, np.ndarray]], object]:
    summary = replay(src, out, pipeline=pipeline, options=ReplayOptions(progress=False, **options), log=lambda _: None)
    with open_bag(out) as bag:
        odom = [read_odometry(bag.deserialize(m)) for m in bag.messages(['/drisf/odom'])]
    return [(o.stamp_ns, o.pose) for o in odom], summary


def test_replay_after_a_jump_back_restarts_and_matches_the_node(tmp_path):
    frames = [tiny_frame(s, seed=k) for k, s in enumerate(JUMP_STAMPS)]
    got, summary = _replay_odom(_write(tmp_path / 'in', frames), tmp_path / 'out', TrajectoryPipeline())
    # Every set is used: 2 pairs before the jump, the jump resets the pair, 2 pairs after it.
    assert summary.sets == 6 and summary.pairs == 4
    assert [r.kind for r in summary.errors] == ['reset/stamp_backwards']
    assert summary.counters['assembler/time_jump'] == 1
    # (outputs are logged at their t1 stamp, so the bag reads them back in stamp order)
    assert sorted(s for s, _ in got) == sorted(sec_to_ns(s) for s in (10.1, 10.2, 1.1, 1.2))

    with ros_context() as ctx:
        node = DrisfNode(context=ctx, pipeline=TrajectoryPipeline(), parameter_overrides=parameters())
        h = Harness(ctx, node)
        try:
            h.wait_connected()
            for k, f in enumerate(frames):
                h.publish(image_msgs(f, sec_to_ns(f.stamp), encoding='mono8'))
                assert h.wait_sets(k + 1, timeout=10.0)
            # The last pair's odometry is another topic than its status: it may arrive a moment later.
            h.spin_until(lambda: len(h.received['odom']) >= 4, 5.0)
            node_odom = [(o.header.stamp.sec * 10**9 + o.header.stamp.nanosec, o) for o in h.received['odom']]
            assert node.counter('time_jumps') == 1
        finally:
            h.close()
    assert [s for s, _ in node_odom] == [sec_to_ns(s) for s in (10.1, 10.2, 1.1, 1.2)]
    replayed = dict(got)
    for stamp, msg in node_odom:
        p = msg.pose.pose.position
        np.testing.assert_allclose([p.x, p.y, p.z], replayed[stamp][:3, 3], atol=1e-9)


@pytest.fixture(scope='module')
def masked_sequence():
    from drisf_ros.synthetic import make_sequence

    seq = make_sequence(3, width=160, height=64, seed=3, n_cars=2, n_parked=0)
    return seq.frames, [np.asarray(ids, dtype=np.uint16) for ids in seq.instances]


def _replay_bytes(src: Path, out: Path, **options) -> tuple[dict[str, list[bytes]], object]:
    from drisf_ros.pipeline import PipelineConfig, SceneFlowPipeline

    pipeline = SceneFlowPipeline(PipelineConfig(stereo='sgbm', device='cpu', instances='external', solver=FAST_SOLVER))
    summary = replay(src, out, pipeline=pipeline, options=ReplayOptions(progress=False, topic_map={'instances': '/stereo/instances'},
                                                                        **options), log=lambda _: None)
    data: dict[str, list[bytes]] = {}
    with open_bag(out) as bag:
        for m in bag.messages():
            if m.topic != '/diagnostics':
                data.setdefault(m.topic, []).append(bytes(m.data))
    return data, summary


def test_a_mask_logged_after_its_set_is_waited_for(tmp_path, masked_sequence):
    frames, masks = masked_sequence
    early, s_early = _replay_bytes(_write(tmp_path / 'early', frames, masks=masks, mask_delay=-0.01), tmp_path / 'o1')
    late, s_late = _replay_bytes(_write(tmp_path / 'late', frames, masks=masks, mask_delay=0.05), tmp_path / 'o2')
    assert s_early.pairs == s_late.pairs == 2 and not s_early.errors and not s_late.errors
    assert 'assembler/instances_missing' not in s_late.counters
    assert late == early
    # Masks too late for the timeout are not waited for: the sets go on without them.
    never, s_never = _replay_bytes(_write(tmp_path / 'never', frames, masks=masks, mask_delay=0.05), tmp_path / 'o3',
                                   instances_timeout=0.0)
    assert s_never.counters['assembler/instances_missing'] == 3 and s_never.pairs == 2
    assert never['/drisf/instances'] != early['/drisf/instances']
