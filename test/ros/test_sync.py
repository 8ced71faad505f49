"""ExactTime and ApproximateTime synchronisers (message_filters semantics, no ROS)."""

from __future__ import annotations

import itertools
import random

import pytest

from drisf_ros.ros.sync import ApproximateTimeSynchronizer, ExactTimeSynchronizer, SyncError

MS = 1_000_000


def feed(sync, events):
    """events: (index, stamp_ns, item) -> all fired sets, in order."""
    fired = []
    for index, stamp, item in events:
        fired.extend(sync.add(index, stamp, item))
    return fired


def test_exact_pairs_every_interleaving() -> None:
    events = [(i, t * MS, f'{"LR"[i]}{t}') for t in (1, 2, 3) for i in (0, 1)]
    for order in itertools.permutations(events):
        sync = ExactTimeSynchronizer(2, queue_size=3)
        fired = feed(sync, order)
        assert sorted(fired) == [('L1', 'R1'), ('L2', 'R2'), ('L3', 'R3')], order
        assert sync.fired == 3 and sync.dropped == 0 and sync.pending() == 0


def test_exact_four_inputs_fire_on_the_last_arrival() -> None:
    sync = ExactTimeSynchronizer(4, queue_size=5)
    assert feed(sync, [(3, 10, 'd'), (0, 10, 'a'), (2, 10, 'c')]) == []
    assert sync.add(1, 10, 'b') == [('a', 'b', 'c', 'd')]
    assert sync.add(1, 11, 'x') == [] and sync.pending(1) == 1


def test_exact_missing_partner_is_dropped_after_overflow() -> None:
    sync = ExactTimeSynchronizer(2, queue_size=2)
    feed(sync, [(0, 1, 'L1'), (0, 2, 'L2'), (0, 3, 'L3')])  # L1's partner never came
    assert sync.dropped_overflow == [1, 0]
    assert sync.add(1, 1, 'R1') == []  # too late: L1 is gone
    assert sync.add(1, 2, 'R2') == [('L2', 'R2')]
    assert sync.pending(0) == 1 and sync.pending(1) == 1  # L3, R1
    feed(sync, [(1, 5, 'R5'), (1, 6, 'R6')])
    assert sync.dropped_overflow == [1, 1] and sync.dropped == 2


def test_exact_duplicate_stamp_replaces_and_is_counted() -> None:
    sync = ExactTimeSynchronizer(2, queue_size=4)
    feed(sync, [(0, 7, 'old'), (0, 7, 'new')])
    assert sync.add(1, 7, 'R') == [('new', 'R')]
    assert sync.dropped_duplicate == [1, 0]


def test_exact_headerless_items_are_dropped() -> None:
    sync = ExactTimeSynchronizer(2, queue_size=2)
    assert sync.add(0, None, 'x') == []
    assert sync.dropped_headerless == [1, 0] and sync.pending() == 0


def test_monotonic_drops_sets_older_than_the_last_fired() -> None:
    events = [(0, 2, 'L2'), (0, 1, 'L1'), (1, 2, 'R2'), (1, 1, 'R1')]
    plain = ExactTimeSynchronizer(2, queue_size=4)
    assert feed(plain, events) == [('L2', 'R2'), ('L1', 'R1')]  # message_filters: back in time
    mono = ExactTimeSynchronizer(2, queue_size=4, monotonic=True)
    assert feed(mono, events) == [('L2', 'R2')]
    assert mono.dropped_stale == [1, 1]  # L1 discarded at the firing, R1 on arrival
    assert mono.pending() == 0


def test_approximate_within_slop_fires_outside_does_not() -> None:
    sync = ApproximateTimeSynchronizer(2, queue_size=5, slop_s=0.010)
    assert sync.add(0, 0, 'L0') == []
    assert sync.add(1, 5 * MS, 'R5') == [('L0', 'R5')]
    assert sync.add(0, 100 * MS, 'L100') == []
    assert sync.add(1, 130 * MS, 'R130') == []  # 30 ms apart
    # Exactly the slop apart: a candidate, but max - min < slop is strict (message_filters).
    assert sync.add(1, 110 * MS, 'R110') == []
    assert sync.add(1, 109 * MS, 'R109') == [('L100', 'R109')]
    assert sync.pending(1) == 2  # R130 and R110 stay queued: a firing discards nothing else


def test_approximate_picks_the_closest_partner() -> None:
    sync = ApproximateTimeSynchronizer(2, queue_size=5, slop_s=0.005)
    feed(sync, [(1, 96 * MS, 'R96'), (1, 102 * MS, 'R102')])  # 96 and 102 alone never fire
    assert sync.add(0, 100 * MS, 'L100') == [('L100', 'R102')]
    assert sync.add(0, 97 * MS, 'L97') == [('L97', 'R96')]


def test_approximate_three_inputs_need_the_whole_spread_within_slop() -> None:
    sync = ApproximateTimeSynchronizer(3, queue_size=5, slop_s=0.010)
    feed(sync, [(0, 0, 'a0'), (1, 8 * MS, 'b8')])
    # c at -8 ms: a0 is 8 ms away (a candidate) but b8 is 16 ms away (none), so nothing fires.
    assert sync.add(2, -8 * MS, 'c-8') == []
    # c at 4 ms: spread 0..8 ms < 10 ms.
    assert sync.add(2, 4 * MS, 'c4') == [('a0', 'b8', 'c4')]


def test_approximate_new_item_evicted_by_overflow_does_not_fire() -> None:
    sync = ApproximateTimeSynchronizer(2, queue_size=1, slop_s=0.010)
    sync.add(1, 100 * MS, 'R100')
    sync.add(0, 200 * MS, 'L200')
    # L100 is older than L200 and the queue holds one item: it is evicted on arrival.
    assert sync.add(0, 100 * MS, 'L100') == []
    assert sync.dropped_overflow == [1, 0]


def test_approximate_headerless() -> None:
    strict = ApproximateTimeSynchronizer(2, queue_size=3, slop_s=0.1)
    assert strict.add(0, None, 'x') == [] and strict.dropped_headerless == [1, 0]
    now = iter([1_000 * MS, 1_020 * MS])
    lax = ApproximateTimeSynchronizer(2, queue_size=3, slop_s=0.1, allow_headerless=True, clock=lambda: next(now))
    assert lax.add(0, None, 'a') == []
    assert lax.add(1, None, 'b') == [('a', 'b')]


def test_approximate_seeded_jittered_stream() -> None:
    """4 inputs at 10 Hz, jitter <= 2 ms, shuffled arrival, 10 % lost: every complete set fires once."""
    rng = random.Random(11)
    slop = 0.010
    events, complete = [], []
    for k in range(40):
        base = k * 100 * MS
        present = [rng.random() > 0.1 for _ in range(4)]
        if all(present):
            complete.append(k)
        for i in range(4):
            if present[i]:
                events.append((base + rng.randint(-2 * MS, 2 * MS), i, k))
    # Arrival order: shuffled within a 150 ms window of stamps.
    events.sort(key=lambda e: e[0] + rng.randint(0, 150 * MS))
    sync = ApproximateTimeSynchronizer(4, queue_size=5, slop_s=slop)
    stamps = {(i, k): t for t, i, k in events}
    fired = feed(sync, [(i, t, (i, k)) for t, i, k in events])
    assert sorted(s[0][1] for s in fired) == complete
    for s in fired:
        assert {k for _, k in s} == {s[0][1]}
        ts = [stamps[item] for item in s]
        assert max(ts) - min(ts) < slop * 1e9
    # A second run over the same sequence gives the same result (deterministic).
    again = ApproximateTimeSynchronizer(4, queue_size=5, slop_s=slop)
    assert feed(again, [(i, t, (i, k)) for t, i, k in events]) == fired


def test_configuration_errors_and_clear() -> None:
    with pytest.raises(SyncError, match=r'queue_size must be >= 1; got 0'):
        ExactTimeSynchronizer(2, 0)
    with pytest.raises(SyncError, match=r'n_inputs must be >= 1; got 0'):
        ExactTimeSynchronizer(0, 3)
    with pytest.raises(SyncError, match=r'slop must be >= 0 s; got -0.1'):
        ApproximateTimeSynchronizer(2, 3, -0.1)
    sync = ExactTimeSynchronizer(2, 3)
    with pytest.raises(SyncError, match=r'input index must be in 0..1; got 2'):
        sync.add(2, 0, 'x')
    feed(sync, [(0, 1, 'a'), (1, 2, 'b')])
    sync.clear()
    assert sync.pending() == 0 and sync.dropped_cleared == [1, 1]
