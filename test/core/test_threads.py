"""core.threads: the one torch thread policy (CPU count - 1 by default, applied per thread)."""

import os
import threading

import pytest
import torch

from drisf_ros.core.threads import resolve_torch_threads, set_torch_threads


def test_default_is_one_fewer_than_the_cores_and_explicit_counts_pass():
    default = max(1, (os.cpu_count() or 2) - 1)
    assert resolve_torch_threads(None) == resolve_torch_threads(0) == default
    assert resolve_torch_threads(3) == 3
    with pytest.raises(ValueError, match='>= 0'):
        resolve_torch_threads(-1)


def test_set_applies_the_count_and_returns_it():
    before = torch.get_num_threads()
    try:
        assert set_torch_threads(1) == 1 and torch.get_num_threads() == 1
        seen = []
        worker = threading.Thread(target=lambda: seen.append((set_torch_threads(1), torch.get_num_threads())))
        worker.start()
        worker.join()
        assert seen == [(1, 1)]
    finally:
        torch.set_num_threads(before)
