"""drisf-bench gpu / gpu-kit: the kit round trip, the speed-up guard, and the whole check on the CPU
with ROS and bag packages blocked (the GPU machine has none of them)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from drisf_ros.bench import cli as bench
from drisf_ros.bench import gpu, gpu_kit, gpu_optimise
from drisf_ros.cues.psmnet_net import PSMNet
from drisf_ros.cues.raft_net import RAFT
from drisf_ros.eval import kitti
from drisf_ros.eval.items import synthetic_items
from drisf_ros.paths import shared_data

REPO = Path(__file__).resolve().parents[2]
SF15 = shared_data() / 'kitti_sf15'
BLOCKED = ('rclpy', 'rosbags', 'mcap', 'msg_adapters', 'drisf_ros.ros', 'drisf_ros.bag', 'bags')
# Runs a module as __main__ with every BLOCKED package refused at import (argv[1]: the module, the rest its arguments).
BLOCKER = """
import importlib.abc, runpy, sys
BLOCKED = {blocked!r}
class Refuse(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if any(name == b or name.startswith(b + '.') for b in BLOCKED):
            raise ImportError(f'{{name}} is blocked: the GPU machine has no ROS or bag packages')
        return None
sys.meta_path.insert(0, Refuse())
module, sys.argv = sys.argv[1], [sys.argv[1], *sys.argv[2:]]
if module == '--import-only':
    import drisf_ros.bench.gpu, drisf_ros.pipeline, drisf_ros.cues.psmnet, drisf_ros.cues.raft, drisf_ros.cues.proposals
    import drisf_ros.eval.estimates, drisf_ros.eval.metrics, drisf_ros.options
    print(sorted(m for m in sys.modules if m.startswith('drisf_ros')))
else:
    runpy.run_module(module, run_name='__main__', alter_sys=True)
""".format(blocked=BLOCKED)


def run_blocked(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, 'PYTHONPATH': os.pathsep.join([str(REPO), os.environ.get('PYTHONPATH', '')])}
    env.pop('OUT', None)
    return subprocess.run([sys.executable, '-c', BLOCKER, *args], cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)


def synthetic_frames(n: int = 2, width: int = 192, height: int = 64) -> list[kitti.KittiFrame]:
    frames = []
    for item in synthetic_items(n, width=width, height=height, seed=3):
        f0, f1 = item.frame0, item.frame1
        frames.append(kitti.KittiFrame(item.frame_id, f0.left, f0.right, f1.left, f1.right, f0.camera, item.gt, item.obj_map, []))
    return frames


def untrained_checkpoints() -> dict[str, dict[str, torch.Tensor]]:
    torch.manual_seed(0)
    return {'psmnet': PSMNet().state_dict(), 'raft': RAFT().state_dict(), 'raft_small': RAFT(small=True).state_dict()}


@pytest.fixture(scope='module')
def synthetic_kit(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp('kit')
    gpu_kit.write_kit(out, synthetic_frames(), untrained_checkpoints(), verify=False, source='synthetic')
    return out


# --------------------------------------------------------------------------- the kit


def test_kit_round_trip_and_fp16_weights(synthetic_kit: Path) -> None:
    kit = gpu_kit.read_kit(synthetic_kit)
    originals = synthetic_frames()
    assert [f.frame_id for f in kit['frames']] == [f.frame_id for f in originals]
    for got, want in zip(kit['frames'], originals):
        for key in gpu_kit.IMAGE_KEYS:
            np.testing.assert_array_equal(getattr(got, key), getattr(want, key))
        assert got.camera == want.camera
        np.testing.assert_array_equal(got.obj_map, want.obj_map)
        assert set(got.gt) == set(want.gt)
        for key, (values, valid) in want.gt.items():
            np.testing.assert_array_equal(got.gt[key][1], valid)
            # The devkit codes hold 1/256 px (disparity) and 1/64 px (flow).
            np.testing.assert_allclose(got.gt[key][0][valid], values[valid], atol=1 / 128)
    state = torch.load(kit['checkpoints']['raft'], weights_only=True)['state_dict']
    assert all(v.dtype == (torch.float16 if v.dim() >= 2 else torch.float32) for v in state.values() if v.is_floating_point())
    assert kit['weights']['psmnet']['max_relative_rounding'] < 1e-3
    assert 0 < kit['size_mb'] < gpu_kit.SIZE_LIMIT_MB


def test_half_state_keeps_small_and_out_of_range_tensors() -> None:
    state = {'w': torch.full((2, 2), 0.1), 'b': torch.full((3,), 0.1), 'big': torch.full((2, 2), 1e6), 'n': torch.tensor(3)}
    half, worst = gpu_kit.half_state(state)
    assert [half[k].dtype for k in state] == [torch.float16, torch.float32, torch.float32, torch.int64]
    assert 0 < worst < 1e-3


def test_read_kit_names_the_command_when_absent(tmp_path: Path) -> None:
    with pytest.raises(gpu_kit.KitError, match='drisf-bench gpu-kit'):
        gpu_kit.read_kit(tmp_path / 'nothing')


# --------------------------------------------------------------------------- the speed-up guard


class _Scale(torch.nn.Module):
    def __init__(self, factor: float) -> None:
        super().__init__()
        self.factor = factor

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.factor


class _Provider:
    def __init__(self) -> None:
        self.model: torch.nn.Module = _Scale(1.0)


def _raise(_: torch.nn.Module) -> torch.nn.Module:
    raise RuntimeError('no compiler here')


def test_optimise_keeps_eager_when_candidates_fail_or_move_the_output() -> None:
    provider, x = _Provider(), torch.ones(4, 4)
    eager = provider.model
    cands = [gpu_optimise.Candidate('compile(broken)', _raise, compiles=True),
             gpu_optimise.Candidate('wrong', lambda m: _Scale(2.0))]
    rec = gpu_optimise.optimise(provider, 'x', lambda: provider.model(x).numpy(), torch.device('cpu'), gpu_optimise.Budget(600),
                                compile_models=True, reserve_s=0, compile_timeout_s=60, repeats=1, candidates=cands)
    assert provider.model is eager and rec['chosen'] == 'eager'
    broken, wrong = rec['tried']
    assert not broken['ok'] and broken['note'].startswith('fell back: RuntimeError: no compiler here')
    assert not wrong['ok'] and 'refused' in wrong['note'] and wrong['median_diff_px'] == 1.0


def test_psmnet_candidates_compute_the_eager_function() -> None:
    """The CUDA candidates (literal cost volume, channels-last volumes) run here too and keep the output."""
    from drisf_ros.cues.psmnet import fuse_batchnorm_

    torch.manual_seed(1)
    provider, x = _Provider(), torch.randn(1, 3, 32, 64)
    provider.model = fuse_batchnorm_(PSMNet(32).eval())
    cands = [gpu_optimise.Candidate('literal_volume', gpu_optimise.literal_volume),
             gpu_optimise.Candidate('channels_last', gpu_optimise.channels_last)]
    with torch.inference_mode():
        rec = gpu_optimise.optimise(provider, 'psmnet', lambda: provider.model(x, x).numpy(), torch.device('cpu'),
                                    gpu_optimise.Budget(600), compile_models=False, reserve_s=0, compile_timeout_s=60, repeats=1,
                                    candidates=cands)
    assert [t['name'] for t in rec['tried']] == ['literal_volume', 'channels_last']
    assert all('median_diff_px' in t and t['median_diff_px'] < 1e-3 for t in rec['tried']), rec['tried']
    assert [c.name for c in gpu_optimise.candidates_for('psmnet', torch.device('cuda'), True)] == \
        ['literal_volume', 'channels_last', 'compile(default)']
    assert [c.name for c in gpu_optimise.candidates_for('raft', torch.device('cuda'), True)] == ['compile(reduce-overhead)']
    assert gpu_optimise.candidates_for('raft', torch.device('cpu'), False) == []


def test_optimise_skips_a_compile_the_budget_cannot_hold() -> None:
    provider = _Provider()
    cand = gpu_optimise.Candidate('compile(slow)', _raise, compiles=True)
    rec = gpu_optimise.optimise(provider, 'x', lambda: provider.model(torch.ones(2)).numpy(), torch.device('cpu'),
                                gpu_optimise.Budget(30), compile_models=True, reserve_s=25, compile_timeout_s=60, repeats=1,
                                candidates=[cand])
    assert rec['tried'] == [{'name': 'compile(slow)', 'ok': False, 'note': rec['tried'][0]['note']}]
    assert rec['tried'][0]['note'].startswith('skipped:')


def test_time_limit_interrupts_a_long_step() -> None:
    start = time.perf_counter()
    with pytest.raises(gpu_optimise.StepTimeout), gpu_optimise.time_limit(0.2):
        time.sleep(5)
    assert time.perf_counter() - start < 2


# --------------------------------------------------------------------------- the whole check on the CPU


def test_the_gpu_script_imports_no_ros_or_bag_package() -> None:
    proc = run_blocked('--import-only', timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    loaded = proc.stdout
    assert 'drisf_ros.pipeline' in loaded and not any(f"'{b}" in loaded for b in BLOCKED)


def _check_record(record: dict, *, device: str) -> None:
    assert record['schema'] == gpu.SCHEMA and 'error' not in record, record.get('traceback')
    assert record['device']['type'] == device and record['device']['torch'] == torch.__version__
    networks = record['optimisations']['networks']
    assert 'psmnet' in networks and set(networks) <= {'psmnet', 'raft', 'raft_small'}
    assert all(n['eager_ms'] > 0 and n['chosen'] == 'eager' or n['speedup'] > 1 for n in networks.values())
    assert record['total_s'] > 0 and record['within_5_min'] is True
    assert record['runs'] and record['best']['pairs_per_s'] > 0
    for run in record['runs']:
        assert 'error' not in run, run.get('traceback')
        assert set(run['stage_ms']) == set(gpu.STAGES)
        assert all(isinstance(v, float) and math.isfinite(v) and v >= 0 for v in run['stage_ms'].values())
        assert run['pair_ms'] >= run['stage_ms']['stereo'] and run['pairs_per_s'] == pytest.approx(1e3 / run['pair_ms'], rel=1e-2)
        assert run['pairs_per_s_streaming'] >= run['pairs_per_s']
        for method in ('drisf', 'raw'):
            acc = run['accuracy'][method]
            assert set(acc) == set(gpu.ACCURACY_KEYS)
            assert all(0 <= acc[k] <= 100 for k in acc if not k.startswith('EPE'))
            assert all(0 <= acc[k] < 1e4 for k in ('EPE/D1', 'EPE/Fl'))


def test_cpu_check_end_to_end_on_a_synthetic_kit(synthetic_kit: Path, tmp_path: Path) -> None:
    """The path CI can run: untrained networks (accuracy only in range), ROS and bags blocked, exit 0."""
    out = tmp_path / 'gpu_bench.json'
    proc = run_blocked('drisf_ros.bench.gpu', '--kit', str(synthetic_kit), '--device', 'cpu', '--small', '--scale', '1.0',
                       '--raft-iterations', '2', '--solver-iterations', '3', '--out', str(out))
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    record = json.loads(out.read_text())
    _check_record(record, device='cpu')
    assert [r['name'] for r in record['runs']] == ['eager/raft', 'eager/raft_small']
    assert record['optimisations']['chosen'] == {'psmnet': 'eager', 'raft': 'eager', 'raft_small': 'eager'}
    assert record['kit']['frames'] == ['000000', '000001'] and record['settings']['scale'] == 1.0
    assert 'eager/raft_small' in proc.stdout  # the table, printed last


def test_cli_registers_gpu_and_gpu_kit(synthetic_kit: Path, tmp_path: Path) -> None:
    out = tmp_path / 'gpu_bench.json'
    rc = bench.main(['gpu', '--kit', str(synthetic_kit), '--device', 'cpu', '--small', '--scale', '1.0', '--frames', '000001',
                     '--flows', 'raft_small', '--raft-iterations', '1', '--solver-iterations', '2', '--out', str(out)])
    assert rc == 0
    record = json.loads(out.read_text())
    assert [r['name'] for r in record['runs']] == ['eager/raft_small'] and record['kit']['frames'] == ['000001']


@pytest.mark.skipif(not (SF15 / 'training' / 'obj_map').is_dir(), reason=f'shared KITTI 2015 frames absent ({SF15}; set DRISF_SHARED_DATA)')
def test_cpu_check_with_the_real_weights_on_a_shared_frame(tmp_path: Path) -> None:
    """The kit as gpu-kit writes it (fp16 copies of the installed weights), frame 000002 at half scale."""
    try:
        checkpoints = gpu_kit.default_checkpoints()
    except Exception as err:  # noqa: BLE001 - CueUnavailableError names the package to install
        pytest.skip(f'learned-cue weights not installed: {err}')
    kit = tmp_path / 'kit'
    gpu_kit.write_kit(kit, [kitti.load_frame(SF15, '000002')], checkpoints, verify=False)
    out = tmp_path / 'gpu_bench.json'
    assert gpu.main(['--kit', str(kit), '--device', 'cpu', '--small', '--scale', '0.5', '--flows', 'raft', '--out', str(out)]) == 0
    record = json.loads(out.read_text())
    _check_record(record, device='cpu')
    acc = record['runs'][0]['accuracy']
    # Sanity bounds far above what these weights give here (both frames: D1 5.4 %, Fl 2.1 %, SF 6.2 %).
    assert acc['drisf']['D1-all'] < 15 and acc['drisf']['Fl-all'] < 15 and acc['drisf']['SF-all'] < 25
    assert acc['raw']['Fl-all'] < 20
