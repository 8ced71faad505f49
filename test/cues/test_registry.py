"""Provider registry: names, errors, lazy imports, explicit fallback only, the defaults policy."""

from __future__ import annotations

import logging
import sys
import types

import pytest

from drisf_ros.cues.base import CueError, CueUnavailableError
from drisf_ros.cues.registry import (
    available_stereo,
    best_flow,
    best_stereo,
    make_flow,
    make_instances,
    make_matches,
    make_stereo,
)

LOGGER = 'drisf_ros.cues'
PSMNET = 'drisf_ros.cues.psmnet'
RAFT = 'drisf_ros.cues.raft'


def block_import(monkeypatch: pytest.MonkeyPatch, module: str) -> None:
    """Make ``import module`` fail with ImportError, whether or not the file exists."""
    monkeypatch.setitem(sys.modules, module, None)


def fake_psmnet(monkeypatch: pytest.MonkeyPatch, *, cuda_ok: bool = True, name: str = 'psmnet') -> list[dict]:
    """Install a stand-in PSM-Net module; returns the list of constructor kwargs it was built with."""
    built: list[dict] = []

    class PSMNetStereo:
        def __init__(self, *, device: str = 'cpu', checkpoint: str | None = None, max_disparity: int = 192) -> None:
            built.append({'device': device, 'checkpoint': checkpoint, 'max_disparity': max_disparity})
            if device.startswith('cuda') and not cuda_ok:
                msg = 'CUDA is not available to torch'
                raise CueUnavailableError(msg)
            self.name = name
            self.device = device

    module = types.ModuleType(PSMNET)
    module.PSMNetStereo = PSMNetStereo  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, PSMNET, module)
    return built


@pytest.mark.parametrize(
    ('make', 'kind', 'names'),
    [
        (make_stereo, 'stereo', 'psmnet, sgbm'),
        (make_flow, 'flow', 'dis, raft, raft_small'),
        (make_matches, 'matches', 'none, orb, sift'),
        (make_instances, 'instances', 'external, none, proposals'),
    ],
)
def test_unknown_name_lists_the_known_ones(make, kind: str, names: str) -> None:
    with pytest.raises(CueError) as info:
        make('foo')
    assert str(info.value) == f"unknown {kind} provider 'foo'; choose one of: {names}"
    assert not isinstance(info.value, CueUnavailableError)


def test_classic_providers_built_by_name_with_options() -> None:
    stereo = make_stereo('sgbm', max_disparity=64, block_size=7)
    assert stereo.name == 'sgbm' and stereo.max_disparity == 64 and stereo.block_size == 7
    # Classic providers take no device; the registry does not hand them one.
    assert make_stereo('sgbm', device='cuda').name == 'sgbm'
    flow = make_flow('dis', preset='fast', device='cpu')
    assert flow.name == 'dis' and flow.preset == 'fast'
    assert make_matches('sift', max_features=500).name == 'sift'
    assert make_matches('orb').name == 'orb'
    assert make_matches('none') is None
    assert make_instances('external').name == 'external'
    assert make_instances('none').name == 'none'


def test_bad_options_are_not_swallowed() -> None:
    with pytest.raises(TypeError):
        make_stereo('sgbm', no_such_option=1)
    with pytest.raises(ValueError, match='multiple of 16'):
        make_stereo('sgbm', max_disparity=100, fallback='psmnet')


def test_device_goes_to_providers_that_take_one(monkeypatch: pytest.MonkeyPatch) -> None:
    built = fake_psmnet(monkeypatch)
    stereo = make_stereo('psmnet', device='cuda:1', max_disparity=96)
    assert stereo.name == 'psmnet' and stereo.device == 'cuda:1'
    assert built == [{'device': 'cuda:1', 'checkpoint': None, 'max_disparity': 96}]


def test_provider_reporting_another_name_is_an_error(monkeypatch: pytest.MonkeyPatch) -> None:
    fake_psmnet(monkeypatch, name='psm')
    with pytest.raises(CueError, match="reports name 'psm', registered as 'psmnet'"):
        make_stereo('psmnet')


def test_unavailable_provider_propagates_without_fallback(monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    block_import(monkeypatch, PSMNET)
    caplog.set_level(logging.DEBUG, logger=LOGGER)
    with pytest.raises(CueUnavailableError, match=r"stereo provider 'psmnet' is unavailable: cannot import drisf_ros\.cues\.psmnet\.PSMNetStereo"):
        make_stereo('psmnet', device='cpu')
    assert [r for r in caplog.records if r.name == LOGGER] == []


def test_configured_fallback_is_logged_with_the_reason(monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    fake_psmnet(monkeypatch, cuda_ok=False)
    caplog.set_level(logging.DEBUG, logger=LOGGER)
    stereo = make_stereo('psmnet', device='cuda', fallback='sgbm', fallback_options={'max_disparity': 96})
    assert stereo.name == 'sgbm' and stereo.max_disparity == 96
    records = [r for r in caplog.records if r.name == LOGGER]
    assert len(records) == 1 and records[0].levelno == logging.WARNING
    text = records[0].getMessage()
    assert "'psmnet'" in text and "'sgbm'" in text and 'CUDA is not available to torch' in text


def test_fallback_not_used_when_the_provider_builds(monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    fake_psmnet(monkeypatch)
    caplog.set_level(logging.DEBUG, logger=LOGGER)
    assert make_stereo('psmnet', device='cuda', fallback='sgbm').name == 'psmnet'
    assert [r for r in caplog.records if r.name == LOGGER] == []


def test_fallback_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(CueError, match="unknown stereo provider 'bm'"):
        make_stereo('sgbm', fallback='bm')
    with pytest.raises(CueError, match='names itself as its fallback'):
        make_stereo('sgbm', fallback='sgbm')
    block_import(monkeypatch, PSMNET)
    block_import(monkeypatch, 'drisf_ros.cues.stereo')
    with pytest.raises(CueUnavailableError, match="and so is its fallback 'sgbm'"):
        make_stereo('psmnet', fallback='sgbm')


def test_proposals_unavailable_names_the_module(monkeypatch: pytest.MonkeyPatch) -> None:
    block_import(monkeypatch, 'drisf_ros.cues.proposals')
    with pytest.raises(CueUnavailableError, match=r'drisf_ros\.cues\.proposals\.MotionProposals'):
        make_instances('proposals')
    # An explicit fallback still works for it.
    assert make_instances('proposals', fallback='none').name == 'none'


def test_available_stereo_probes_the_device(monkeypatch: pytest.MonkeyPatch) -> None:
    fake_psmnet(monkeypatch, cuda_ok=False)
    assert available_stereo('cpu') == ['psmnet', 'sgbm']
    assert available_stereo('cuda') == ['sgbm']
    block_import(monkeypatch, PSMNET)
    assert available_stereo('cpu') == ['sgbm']


def test_best_stereo_policy_with_psmnet_installed(monkeypatch: pytest.MonkeyPatch) -> None:
    built = fake_psmnet(monkeypatch)
    assert best_stereo('cpu', prefer_accuracy=True) == 'psmnet'  # drisf-eval
    assert best_stereo('cuda', prefer_accuracy=False) == 'psmnet'  # node / replay on a GPU
    assert best_stereo('cuda:0', prefer_accuracy=True) == 'psmnet'
    n_built = len(built)
    assert best_stereo('cpu', prefer_accuracy=False) == 'sgbm'  # node / replay without a GPU
    assert len(built) == n_built  # the fast path does not load PSM-Net weights


def fake_raft(monkeypatch: pytest.MonkeyPatch, *, cuda_ok: bool) -> list[str]:
    """Install a stand-in RAFT module; returns the devices RAFTFlow was built on."""
    built: list[str] = []

    class RAFTFlow:
        name = 'raft'

        def __init__(self, *, device: str = 'cpu') -> None:
            built.append(device)
            if device.startswith('cuda') and not cuda_ok:
                msg = 'CUDA is not available to torch'
                raise CueUnavailableError(msg)

    module = types.ModuleType(RAFT)
    module.RAFTFlow = RAFTFlow  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, RAFT, module)
    return built


def test_best_flow_policy(monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    built = fake_raft(monkeypatch, cuda_ok=True)
    assert best_flow('cpu', prefer_accuracy=False) == 'dis'
    assert best_flow('cpu', prefer_accuracy=True) == 'dis'  # RAFT's KITTI weights saw the KITTI training frames
    assert built == []  # the CPU path does not load RAFT weights
    assert best_flow('cuda', prefer_accuracy=False) == 'raft'
    assert best_flow('cuda:1', prefer_accuracy=True) == 'raft'
    assert built == ['cuda', 'cuda:1']
    fake_raft(monkeypatch, cuda_ok=False)
    caplog.set_level(logging.DEBUG, logger=LOGGER)
    assert best_flow('cuda', prefer_accuracy=False) == 'dis'
    warnings = [r for r in caplog.records if r.name == LOGGER and r.levelno == logging.WARNING]
    assert len(warnings) == 1 and 'CUDA is not available to torch' in warnings[0].getMessage()


def test_best_stereo_warns_when_psmnet_is_missing(monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    fake_psmnet(monkeypatch, cuda_ok=False)
    caplog.set_level(logging.DEBUG, logger=LOGGER)
    assert best_stereo('cuda', prefer_accuracy=False) == 'sgbm'
    warnings = [r for r in caplog.records if r.name == LOGGER and r.levelno == logging.WARNING]
    assert len(warnings) == 1 and 'CUDA is not available to torch' in warnings[0].getMessage()
    caplog.clear()
    block_import(monkeypatch, PSMNET)
    assert best_stereo('cpu', prefer_accuracy=True) == 'sgbm'
    warnings = [r for r in caplog.records if r.name == LOGGER and r.levelno == logging.WARNING]
    assert len(warnings) == 1 and 'cannot import drisf_ros.cues.psmnet' in warnings[0].getMessage()


def test_bad_device_names_raise() -> None:
    with pytest.raises(CueError, match="device must be 'cpu', 'cuda' or 'cuda:N', got 'tpu'"):
        best_stereo('tpu', prefer_accuracy=False)
    with pytest.raises(CueError, match='tpu'):
        available_stereo('tpu')
    with pytest.raises(CueError, match='tpu'):
        best_flow('tpu', prefer_accuracy=False)
