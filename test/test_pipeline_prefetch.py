"""SceneFlowPipeline.step's next_frame: the next pair's cues computed while this one solves."""

from __future__ import annotations

import logging
import os
import signal
import threading

import numpy as np
import pytest

from drisf_ros.cue_process import CueProcess
from drisf_ros.pipeline import PipelineConfig, SceneFlowPipeline
from drisf_ros.synthetic import make_sequence


def _pipe(cue_worker: str = 'thread') -> SceneFlowPipeline:
    return SceneFlowPipeline(PipelineConfig(stereo='sgbm', flow='dis', instances='none', device='cpu', cue_worker=cue_worker))


@pytest.fixture(scope='module')
def frames():
    return make_sequence(4, width=160, height=64, seed=1, n_cars=1, n_parked=0, ego_speed=4.0).frames

def test_prefetched_cues_are_used_only_for_their_own_pair(frames):
    f0, f1, f2, f3 = frames
    pipe, fresh = _pipe(), _pipe()
    pipe.step(f0, f1, next_frame=f2)  # starts the cues of (f1, f2)
    hit = pipe.step(f1, f2, next_frame=f3)  # takes them; starts (f2, f3)
    np.testing.assert_array_equal(hit.flow_rigid, fresh.step(f1, f2).flow_rigid)
    # t0 kept (as after a failed ego solve): the pair (f1, f3) is not the prefetched (f2, f3).
    miss = pipe.step(f1, f3)
    fresh.reset()
    np.testing.assert_array_equal(miss.flow_rigid, fresh.step(f1, f3).flow_rigid)
    np.testing.assert_array_equal(miss.cues.flow, fresh.step(f1, f3).cues.flow)
    assert not pipe._prefetched


def test_two_sets_ahead_queue_two_pairs_with_the_sequential_results(frames):
    """next_frame as a tuple (the replay reads two ahead): the pair after next is queued behind the
    next one, and every pair's results are those of a pipeline that computes its cues in turn."""
    from dataclasses import replace

    f0, f1, f2, f3 = frames
    pipe, fresh = _pipe(), _pipe()
    first = pipe.step(f0, f1, next_frame=(f2, f3))
    assert [(p0, p1) for p0, p1, _ in pipe._prefetched] == [(f1, f2), (f2, f3)]
    second = pipe.step(f1, f2, next_frame=(f3,))  # (f2, f3) is queued already: nothing added
    assert [(p0, p1) for p0, p1, _ in pipe._prefetched] == [(f2, f3)]
    third = pipe.step(f2, f3, next_frame=())
    assert not pipe._prefetched
    for got, pair in ((first, (f0, f1)), (second, (f1, f2)), (third, (f2, f3))):
        want = fresh.step(*pair)
        np.testing.assert_array_equal(got.cues.flow, want.cues.flow)
        np.testing.assert_array_equal(got.flow_rigid, want.flow_rigid)
    # A pair after next that skips sets waits for the next step (its motion prior needs this
    # pair solved); t0 kept after a failure drops both queued pairs.
    s0, s1, s2, s3 = (replace(f, sequence=n) for f, n in zip(frames, (0, 1, 2, 5)))
    pipe.reset()
    pipe.step(s0, s1, next_frame=(s2, s3))
    assert [(p0, p1) for p0, p1, _ in pipe._prefetched] == [(s1, s2)]
    pipe.step(s0, s1, next_frame=(s2, replace(s3, sequence=3)))
    assert len(pipe._prefetched) == 2
    kept = pipe.step(s0, s2)  # neither queued pair
    assert not pipe._prefetched
    fresh.reset()
    np.testing.assert_array_equal(kept.cues.flow, fresh.step(s0, s2).cues.flow)


def test_cues_outside_the_prefetch_are_computed_by_the_worker_from_its_cached_maps(frames, monkeypatch):
    """A kept t0 (the pair after a failed one) and a failed seeded pair's plain retry compute their
    cues on the worker, never beside a prefetch still running there (the providers serve one
    thread); the three recent sets' stereo maps are cached, so the kept-t0 pair matches no stereo."""
    f0, f1, f2, f3 = frames
    pipe = _pipe()
    pipe.step(f0, f1, next_frame=f2)
    pipe.step(f1, f2, next_frame=f3)  # the worker now holds the maps of f1, f2 and f3
    threads, stereo = [], []
    real_cues, real_stereo = pipe.compute_cues, pipe.stereo.disparity
    monkeypatch.setattr(pipe, 'compute_cues', lambda *a, **k: threads.append(threading.current_thread().name) or real_cues(*a, **k))
    monkeypatch.setattr(pipe.stereo, 'disparity', lambda *a: stereo.append(1) or real_stereo(*a))
    pipe.step(f1, f3)  # t0 kept: not the prefetched (f2, f3)
    assert len(threads) == 1 and threads[0].startswith('drisf_cues') and stereo == []
    plain = pipe._cues_now(f1, f3, sparse_ego=False)
    assert len(threads) == 2 and threads[1].startswith('drisf_cues') and not plain.flow_seeded

def test_reset_waits_for_a_prefetch_and_drops_it(frames):
    f0, f1, f2, _ = frames
    pipe = _pipe()
    pipe.step(f0, f1, next_frame=f2)
    pipe.reset()
    assert not pipe._prefetched and pipe._stereo_cache == {}


def test_next_frame_may_be_asked_for_once_the_cues_are_done(frames):
    f0, f1, f2, _ = frames
    pipe = _pipe()
    asked = []

    def newest():
        asked.append(len(pipe._prefetched))  # nothing prefetching yet: this pair's cues are done
        return f2

    pipe.step(f0, f1, next_frame=newest)
    assert asked == [0] and len(pipe._prefetched) == 1 and pipe._prefetched[0][1] is f2
    pipe.step(f1, f2, next_frame=lambda: None)
    assert not pipe._prefetched


def test_the_cue_process_gives_the_sequential_results_and_the_parent_computes_none(frames, monkeypatch):
    f0, f1, f2, f3 = frames
    pipe, fresh = _pipe('auto'), _pipe()
    assert pipe.cue_worker_kind == 'process'  # auto on the CPU
    try:
        pipe.step(f0, f1, next_frame=f2)
        assert isinstance(pipe._cue_worker, CueProcess) and pipe._cue_worker.pid != os.getpid()
        in_parent = []
        real = pipe.compute_cues
        monkeypatch.setattr(pipe, 'compute_cues', lambda *a: in_parent.append(a) or real(*a))
        second = pipe.step(f1, f2, next_frame=f3)
        third = pipe.step(f2, f3)
        kept_t0 = pipe.step(f1, f3)  # not prefetched: computed in the child too
        assert in_parent == []  # every pair's cues came from the child
        fresh.step(f0, f1)
        for got, pair in ((second, (f1, f2)), (third, (f2, f3)), (kept_t0, (f1, f3))):
            want = fresh.step(*pair)
            np.testing.assert_array_equal(got.cues.disparity0, want.cues.disparity0)
            np.testing.assert_array_equal(got.cues.flow, want.cues.flow)
            np.testing.assert_array_equal(got.flow_rigid, want.flow_rigid)
            np.testing.assert_array_equal(got.scene_flow, want.scene_flow)
    finally:
        pipe.close()
    assert pipe._cue_worker is None


@pytest.mark.parametrize('when', ['idle', 'computing'])
def test_a_cue_process_that_dies_costs_no_pair(frames, caplog, when):
    f0, f1, f2, f3 = frames
    pipe, fresh = _pipe('process'), _pipe()
    try:
        pipe.step(f0, f1, next_frame=f2)
        pipe._prefetched.popleft()[2].result()  # the child is up
        with caplog.at_level(logging.ERROR, logger='drisf_ros.pipeline'):
            if when == 'idle':
                os.kill(pipe._cue_worker.pid, signal.SIGKILL)
                pipe._prefetch(f1, f2)  # work for a dead child
            else:
                pipe._prefetch(f1, f2)
                os.kill(pipe._cue_worker.pid, signal.SIGKILL)  # while it computes (or just after)
            got = pipe.step(f1, f2, next_frame=f3)
        assert 'the cue process ended unexpectedly' in caplog.text
        assert pipe.cue_worker_kind == 'thread' and len(pipe._prefetched) == 1  # (f2, f3) on a thread now
        fresh.step(f0, f1)
        np.testing.assert_array_equal(got.flow_rigid, fresh.step(f1, f2).flow_rigid)
        np.testing.assert_array_equal(pipe.step(f2, f3).flow_rigid, fresh.step(f2, f3).flow_rigid)
    finally:
        pipe.close()


def test_a_cue_process_that_dies_with_two_pairs_queued_is_reported_once(frames, caplog):
    """Both queued pairs fail with the child: it is reported once, and both pairs still get the
    sequential results (computed in this process)."""
    f0, f1, f2, f3 = frames
    pipe, fresh = _pipe('process'), _pipe()
    try:
        pipe.step(f0, f1, next_frame=f2)
        pipe._prefetched.popleft()[2].result()  # the child is up
        os.kill(pipe._cue_worker.pid, signal.SIGKILL)
        pipe._prefetch(f1, f2)
        pipe._prefetch(f2, f3)  # two pairs' work for a dead child
        with caplog.at_level(logging.ERROR, logger='drisf_ros.pipeline'):
            got = pipe.step(f1, f2, next_frame=(f3,))
        assert caplog.text.count('the cue process ended unexpectedly') == 1
        assert pipe.cue_worker_kind == 'thread' and len(pipe._prefetched) == 1  # (f2, f3) again, on a thread
        fresh.step(f0, f1)
        np.testing.assert_array_equal(got.flow_rigid, fresh.step(f1, f2).flow_rigid)
        np.testing.assert_array_equal(pipe.step(f2, f3).flow_rigid, fresh.step(f2, f3).flow_rigid)
    finally:
        pipe.close()


def test_start_workers_has_the_cue_process_ready_before_the_first_pair(frames):
    """The node starts the child at configure time: it has imported and built its providers
    before the first set arrives, and the first prefetch goes to that same child."""
    f0, f1, f2, _ = frames
    pipe = _pipe('process')
    try:
        pipe.start_workers()
        worker = pipe._cue_worker
        assert isinstance(worker, CueProcess) and worker._ready.done() and worker._ready.exception() is None
        pipe.step(f0, f1, next_frame=f2)
        assert pipe._cue_worker is worker
        np.testing.assert_array_equal(pipe.step(f1, f2).flow_rigid, _pipe().step(f1, f2).flow_rigid)
    finally:
        pipe.close()


def test_a_cue_process_that_dies_while_starting_leaves_the_cues_to_this_process(frames, caplog, monkeypatch):
    f0, f1, _, _ = frames
    pipe = _pipe('process')
    real = CueProcess.__init__

    def killed_at_birth(self, config):
        real(self, config)
        os.kill(self.pid, signal.SIGKILL)

    monkeypatch.setattr(CueProcess, '__init__', killed_at_birth)
    try:
        with caplog.at_level(logging.ERROR, logger='drisf_ros.pipeline'):
            pipe.start_workers()
        assert 'the cue process ended unexpectedly' in caplog.text and 'while starting' in caplog.text
        assert pipe.cue_worker_kind == 'thread' and pipe._cue_worker is None
        assert pipe.step(f0, f1).ego.ok
    finally:
        pipe.close()


def test_a_pipeline_whose_providers_were_replaced_computes_its_cues_on_a_thread(frames, caplog):
    """A child builds its providers from the configuration; with a provider set by hand (a test
    double, a model loaded another way) it would compute other cues than this pipeline's."""
    f0, f1, f2, _ = frames
    pipe = _pipe('process')
    seen = []
    real = pipe.flow.flow
    pipe.flow = type('Counting', (), {'name': 'counting', 'flow': lambda self, a, b: seen.append(1) or real(a, b)})()
    try:
        with caplog.at_level(logging.INFO, logger='drisf_ros.pipeline'):
            pipe.start_workers()
            pipe.step(f0, f1, next_frame=f2)
            pipe.step(f1, f2)
        assert pipe.cue_worker_kind == 'thread' and not isinstance(pipe._cue_worker, CueProcess)
        assert 'cue providers replaced after construction' in caplog.text
        assert len(seen) == 2  # both pairs' flow came from the replacement
    finally:
        pipe.close()


def test_an_unknown_cue_worker_is_refused_by_name():
    with pytest.raises(ValueError, match="cue_worker must be one of auto, process, thread; got 'fork'"):
        _pipe('fork')
