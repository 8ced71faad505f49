"""drisf_ros.shared_channel: objects with arrays cross a spawned process's pipe intact, through
shared memory (or the pipe itself where there is no memfd)."""

from __future__ import annotations

import multiprocessing
import pickle

import numpy as np
import pytest

from drisf_ros import shared_channel
from drisf_ros.shared_channel import SharedChannel


def _echo(conn, to_child, to_parent) -> None:
    """Child: send back every object with its arrays doubled, until None."""
    channel = SharedChannel.attach(conn, to_child, to_parent)
    while True:
        obj = channel.recv()
        if obj is None:
            return
        channel.send({k: v * 2 if isinstance(v, np.ndarray) else v for k, v in obj.items()})


@pytest.fixture(params=['shared', 'pipe'])
def channel(request, monkeypatch):
    if request.param == 'pipe':
        monkeypatch.setattr(shared_channel, 'shared_memory_available', lambda: False)
    elif not shared_channel.shared_memory_available():
        pytest.skip('os.memfd_create is missing here: the channel uses the pipe (the other case)')
    context = multiprocessing.get_context('spawn')
    parent_end, child_end = context.Pipe()
    chan = SharedChannel.create(parent_end)
    assert (chan._out is not None) == (request.param == 'shared')
    child = context.Process(target=_echo, args=(child_end, *chan.child_arguments()), daemon=True)
    child.start()
    child_end.close()
    yield chan
    chan.send(None)
    child.join(timeout=20)
    chan.close()
    chan.release()
    assert child.exitcode == 0


def _round_trip(channel: SharedChannel, obj: dict) -> dict:
    channel.send(obj)
    return channel.recv()


def test_arrays_come_back_whole_and_writable_as_they_grow_and_shrink(channel) -> None:
    rng = np.random.default_rng(0)
    for shape in ((3, 4), (370, 1226), (2, 2), (740, 2452, 2)):  # the mapping grows, then is reused
        sent = {'disparity': rng.normal(size=shape).astype(np.float32), 'valid': rng.random(shape) > 0.5,
                'ids': rng.integers(-1, 9, shape), 'empty': np.zeros((0, 3)), 'text': 'kept', 'n': 3}
        back = _round_trip(channel, sent)
        for key in ('disparity', 'ids', 'empty'):
            assert back[key].dtype == sent[key].dtype and back[key].shape == sent[key].shape
            np.testing.assert_array_equal(back[key], sent[key] * 2)
        np.testing.assert_array_equal(back['valid'], sent['valid'] * 2)
        assert back['text'] == 'kept' and back['n'] == 3
        back['disparity'][0, 0] = 1.0  # the receiver owns a copy


def test_an_object_that_does_not_pickle_raises_before_anything_is_sent(channel) -> None:
    with pytest.raises((TypeError, AttributeError, pickle.PicklingError)):
        channel.send({'bad': lambda: None, 'array': np.ones(4)})
    back = _round_trip(channel, {'array': np.arange(5.0)})  # the channel is still in step
    np.testing.assert_array_equal(back['array'], np.arange(5.0) * 2)


def test_a_strided_array_travels_in_the_pickle(channel) -> None:
    base = np.arange(24.0).reshape(4, 6)
    back = _round_trip(channel, {'view': base[:, ::2]})
    np.testing.assert_array_equal(back['view'], base[:, ::2] * 2)
