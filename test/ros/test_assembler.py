"""InputAssembler's input segments: what the node and the replay judge pair gaps on."""

from __future__ import annotations

from drisf_ros.ros.assembler import AssemblerConfig, Assembled, Dropped, InputAssembler
from msg_adapters.stamps import sec_to_ns

from node_harness import image_msgs, tiny_frame


def _feed(assembler: InputAssembler, stamp: float) -> list[Assembled | Dropped]:
    events: list[Assembled | Dropped] = []
    for index, msg in enumerate(image_msgs(tiny_frame(stamp), sec_to_ns(stamp), encoding='mono8')):
        events += assembler.add(index, msg, now=stamp)
    return events


def test_segments_change_at_input_gaps_and_time_jumps_only():
    assembler = InputAssembler(AssemblerConfig(max_gap=0.5, rate_cap=5.0))
    seen = {}
    kinds = []
    for stamp in (1.0, 1.1, 1.2, 1.3, 1.5, 2.5, 2.6, 0.2, 0.4):
        for event in _feed(assembler, stamp):
            if isinstance(event, Assembled):
                seen[stamp] = (event.segment, event.sequence)
            else:
                kinds.append((stamp, event.kind))
    # 1.1 and 1.3 are rate capped, yet counted in the sequence (they were received).
    assert (1.1, 'rate_capped') in kinds and (1.3, 'rate_capped') in kinds
    assert seen[1.0] == (0, 0) and seen[1.2] == (0, 2) and seen[1.5] == (0, 4)
    # 1.5 -> 2.5 s is a gap in the input: a new segment, reported once.
    assert (2.5, 'input_gap') in kinds and seen[2.5] == (1, 5)
    # A jump back restarts the synchroniser and starts another segment.
    assert (0.2, 'time_jump') in kinds and seen[0.2][0] == 2 and seen[0.4] == (2, 8)
    assert sum(k == 'input_gap' for _, k in kinds) == 1


def test_waiting_for_a_mask_keeps_the_sets_segment():
    assembler = InputAssembler(AssemblerConfig(max_gap=0.5, use_instances=True, instances_timeout=0.2))
    assert not [e for e in _feed(assembler, 1.0) if isinstance(e, Assembled)]
    events = _feed(assembler, 2.0)  # 1.0 waited past its timeout; 2.0 starts a new segment
    done = [e for e in events if isinstance(e, Assembled)]
    assert [(e.stamp_ns, e.segment, e.sequence) for e in done] == [(sec_to_ns(1.0), 0, 0)]
    flushed = [e for e in assembler.flush() if isinstance(e, Assembled)]
    assert [(e.segment, e.sequence) for e in flushed] == [(1, 1)]
