"""drisf-fleet: chunks, the odometry re-composed across joins, a local Ray cluster of 2 workers over
three small bags (one in 3 chunks, one corrupt) against the serial replay; a killed worker;
resuming; a changed option."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from bags.tools import StereoBagWriter
from drisf_ros.bag import fleet
from drisf_ros.bag.fleet_merge import Recomposer
from drisf_ros.bag.fleet_plan import chunk_ranges, chunks_of, find_bags, jobs_for
from drisf_ros.bag.io import open_bag
from drisf_ros.bag.replay import ReplayOptions, replay
from drisf_ros.core.odometry import OPTICAL_TO_BODY, OdometryIntegrator
from drisf_ros import options as pipeline_options
from msg_adapters.motion import read_odometry
from test_replay import _read  # every message of a bag: {topic: [(log time, bytes)]}

# The fastest settings (as test_replay's): SGBM, no instances, 5 Gauss-Newton steps.
FAST = ['--stereo', 'sgbm', '--device', 'cpu', '--instances', 'none', '--gn-iterations', '5']
# The serial reference runs what FAST asks drisf-fleet for (the default profile under those options).
SERIAL = pipeline_options.pipeline_config(pipeline_options.resolve({'stereo': 'sgbm', 'device': 'cpu', 'instances': 'none', 'solver.max_iterations': 5}))
REPO = Path(__file__).resolve().parents[2]
os.environ['RAY_USAGE_STATS_ENABLED'] = '0'  # no usage statistics from these tests' clusters (drisf-fleet sets it too)
# Topics a merge rewrites (the odometry re-composed across the joins): compared to 1 mm / 0.01 deg.
RECOMPOSED = ('/drisf/odom', '/tf')


# ---------------------------------------------------------------- plan and odometry, no Ray


def test_chunks_start_one_set_earlier_and_split_half_way():
    assert chunk_ranges(10, 3) == [(1, 4), (4, 7), (7, 10)]
    assert chunk_ranges(10, 9) == [(1, 10)]
    times = [100 * k for k in range(10)]
    stamps = [100 * k + 7 for k in range(10)]
    chunks = chunks_of(times, stamps, 3)
    assert [(c.first_pair, c.stop_pair) for c in chunks] == [(1, 4), (4, 7), (7, 10)]
    first, second, last = (c.window for c in chunks)
    assert (first.read_from_ns, first.write_from_ns) == (None, None) and first.read_until_ns == 351
    # The second chunk reads set 3 (its overlap set, t0 of pair 4), writes from set 4 on, ends after set 6.
    assert (second.read_from_ns, second.write_from_ns, second.read_until_ns) == (251, 358, 651)
    assert second.before(250) and not second.before(300) and not second.writes(307) and second.writes(407)
    assert second.after(651) and not second.after(600)
    # The write windows partition the output's log times: the first writes up to set 3, the second from set 4.
    assert (first.write_until_ns, second.write_until_ns, last.write_until_ns) == (358, 658, None)
    assert second.writes(657) and not second.writes(658) and last.writes(658)
    assert last.read_until_ns is None
    # Stamps that do not increase: no bounds, one chunk for the whole bag.
    assert len(chunks_of(times, [0] * 10, 3)) == 1


def test_bags_are_found_in_folders_and_keep_their_path_under_the_common_root(tmp_path):
    (tmp_path / 'a' / 'one').mkdir(parents=True)
    (tmp_path / 'a' / 'one' / 'metadata.yaml').write_text('x')
    (tmp_path / 'a' / 'one' / 'one.mcap').write_text('x')
    (tmp_path / 'b').mkdir()
    (tmp_path / 'b' / 'two.bag').write_text('x')
    (tmp_path / 'b' / 'notes.txt').write_text('x')
    bags = find_bags([tmp_path])
    assert bags == [(tmp_path / 'a' / 'one').resolve(), (tmp_path / 'b' / 'two.bag').resolve()]
    assert [j.rel for j in jobs_for(bags, tmp_path / 'out')] == ['a/one', 'b/two.bag']
    with pytest.raises(fleet.FleetError, match='does not exist'):
        find_bags([tmp_path / 'nope'])


def _random_motion(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4) * np.array([0.02, 0.02, 0.02, 0]) + np.array([0, 0, 0, 1.0])
    from msg_adapters.rotation import quaternion_to_matrix

    m = np.eye(4)
    m[:3, :3] = quaternion_to_matrix(q / np.linalg.norm(q))
    m[:3, 3] = rng.normal(size=3) * 0.1 + np.array([0, 0, 1.0])
    return m


def test_recomposed_odometry_equals_one_integration_gaps_included():
    """Two integrators from the identity (one per chunk), re-composed, give the one integration's
    poses and covariances, also where gaps (inflated covariance) fall before and after a join."""
    rng = np.random.default_rng(5)
    steps = [(_random_motion(rng), np.diag(rng.uniform(1e-6, 1e-4, 6))) for _ in range(8)]
    gaps_after = {2, 4, 5}  # a gap after steps 2 (chunk 0), 4 (the last of chunk 0) and 5 (chunk 1)

    def integrate(part: list[int]) -> tuple[list, int]:
        odo, out = OdometryIntegrator(OPTICAL_TO_BODY), []
        for k in part:
            e, c = steps[k]
            state = odo.update(SimpleNamespace(ok=True, motion=e, covariance=c), 0.1, k)
            out.append((state.pose, state.pose_covariance, odo.gaps))
            if k in gaps_after:
                odo.mark_gap()
        return out, odo.gaps

    serial, _ = integrate(list(range(8)))
    rec = Recomposer()
    merged = []
    for part in (list(range(5)), list(range(5, 8))):
        states, gaps = integrate(part)
        for k, (pose, cov, g) in zip(part, states):
            rec.status_gaps[k] = g
            merged.append(rec.pose(pose, cov, k))
        rec.end_chunk(gaps)
    for (p, c, _), (mp, mc) in zip(serial, merged):
        np.testing.assert_allclose(mp, p, atol=1e-9)
        # Entries span 1e-7 to 1e7 (gaps inflate some): equal to 1e-12 of the largest, in
        # whatever order the BLAS kernels of this machine sum them.
        np.testing.assert_allclose(mc, c, rtol=1e-9, atol=1e-12 * np.abs(c).max())


# ---------------------------------------------------------------- on a local Ray cluster


def _write_bag(path: Path, n: int, seed: int, *, undecodable_gt: int | None = None) -> Path:
    """A small synthetic bag; ``undecodable_gt``: the set whose ground-truth pose is garbage bytes."""
    from drisf_ros.bag.replay import GT_POSE_TOPIC
    from drisf_ros.synthetic import make_sequence

    seq = make_sequence(n, width=128, height=48, seed=seed, n_cars=1, n_parked=0, ego_speed=4.0)
    with StereoBagWriter(path) as w:
        for k, f in enumerate(seq.frames):
            stamp = int(round(f.stamp * 1e9))
            w.write_set(stamp, f.left, f.right, seq.camera, gt_pose=seq.poses[k] if k != undecodable_gt else None)
            if k == undecodable_gt:
                w.bag.write_raw(GT_POSE_TOPIC, 'geometry_msgs/msg/PoseStamped', stamp, b'\x00\x01\x00\x00garbage')
    return path


def _odometry(path: Path) -> list:
    with open_bag(path) as bag:
        return [read_odometry(bag.deserialize(m)) for m in bag.messages(['/drisf/odom'])]


@pytest.fixture(scope='module')
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp('fleet')
    bags = root / 'bags'
    # 9 pairs: 3 chunks of 3; an undecodable message at set 3, the overlap set of chunks 0 and 1
    # (both read it): one error record, as in the serial replay.
    _write_bag(bags / 'drive' / 'long', 10, 3, undecodable_gt=3)
    _write_bag(bags / 'short', 3, 4)
    (bags / 'drive' / 'bad.mcap').write_bytes(b'\x89MCAP0\r\n' + bytes(range(256)) * 8)  # the magic, then garbage
    serial = {}
    for name in ('drive/long', 'short'):
        replay(bags / name, root / 'serial' / name, pipeline_config=SERIAL, options=ReplayOptions(progress=False), log=lambda _: None)
        serial[name] = root / 'serial' / name
    return SimpleNamespace(root=root, bags=bags, serial=serial)


def _fleet(out: Path, *inputs: Path, extra: tuple[str, ...] = ()) -> int:
    return fleet.main([*map(str, inputs), '--out', str(out), '--num-cpus', '2', '--chunk-pairs', '3', '--no-progress', '-q',
                       *FAST, *extra])


def _assert_same_as_serial(got: Path, serial: Path) -> None:
    a, b = _read(got), _read(serial)
    assert sorted(a) == sorted(b)
    for topic in b:
        assert [t for t, _ in a[topic]] == [t for t, _ in b[topic]], topic  # same stamps, same order
        if topic not in RECOMPOSED:
            assert a[topic] == b[topic], topic  # byte for byte
    odo_a, odo_b = _odometry(got), _odometry(serial)
    assert len(odo_a) == len(odo_b) == 9
    for x, y in zip(odo_a, odo_b):
        assert x.stamp_ns == y.stamp_ns
        assert np.abs(x.pose[:3, 3] - y.pose[:3, 3]).max() < 1e-3  # 1 mm
        cos = (np.trace(x.pose[:3, :3].T @ y.pose[:3, :3]) - 1) / 2
        assert np.degrees(np.arccos(min(1.0, cos))) < 0.01
        # To float32 rounding of the covariance's own scale (a near-zero off-diagonal term
        # differs by that much between a one-thread worker and the serial run).
        scale = float(np.abs(np.diag(y.pose_covariance)).max())
        np.testing.assert_allclose(x.pose_covariance, y.pose_covariance, rtol=1e-6, atol=1e-7 * scale)
        np.testing.assert_array_equal(x.twist, y.twist)
        np.testing.assert_array_equal(x.twist_covariance, y.twist_covariance)


@pytest.fixture(scope='module')
def first_run(inputs):
    out = inputs.root / 'out'
    rc = _fleet(out, inputs.bags)
    return SimpleNamespace(rc=rc, out=out, summary=json.loads((out / 'summary.json').read_text()))


def test_three_bags_one_chunked_one_corrupt_give_the_serial_outputs_and_error_json(inputs, first_run):
    out, s = first_run.out, first_run.summary
    assert first_run.rc == 2  # the corrupt bag
    by_input = {Path(e['input']).name: e for e in s['entries']}
    long, short, bad = by_input['long'], by_input['short'], by_input['bad.mcap']
    assert [c['pairs'] for c in long['chunks']] == [[1, 4], [4, 7], [7, 10]]  # the summary lists the chunk ranges
    assert len({c['worker'] for c in long['chunks'] + short['chunks']}) == 2  # both workers took chunks
    _assert_same_as_serial(out / 'drive' / 'long', inputs.serial['drive/long'])
    assert _read(out / 'short') == _read(inputs.serial['short'])  # one chunk: the serial replay itself
    error = json.loads((out / 'drive' / 'bad.mcap' / 'error.json').read_text())
    assert error['input'] == str((inputs.bags / 'drive' / 'bad.mcap').resolve()) and 'bad.mcap' in error['reason']
    assert bad['status'] == 'failed' and not (out / 'drive' / 'bad.mcap' / 'metadata.yaml').exists()
    # The counts add up: per bag and in total.
    assert (long['status'], long['sets_in'], long['pairs_in'], long['pairs'], long['error_records']) == ('errors', 10, 9, 9, 1)
    assert long['error_kinds'] == {'decode': 1} and len(_read(out / 'drive' / 'long')['/drisf/errors']) == 1
    assert (short['sets_in'], short['pairs'], bad['pairs'], bad['error_records']) == (3, 2, 0, 1)
    assert all(e['unaccounted'] == 0 for e in s['entries'])
    for key in ('sets_in', 'pairs_in', 'pairs', 'error_records'):
        assert s['totals'][key] == sum(e[key] for e in s['entries']), key
    assert (s['bags'], s['ok'], s['with_error_records'], s['failed'], s['pairs_this_run']) == (3, 1, 1, 1, 11)
    assert s['failures_by_reason'] == {'cannot be replayed': 1, 'error record: decode': 1}
    assert sum(w['pairs'] for w in s['workers'].values()) == 11 and all(w['pairs_per_s'] > 0 for w in s['workers'].values())
    assert long['drift'] is not None and long['drift']['frames'] == 9.0  # the ground-truth poses of every set but set 3
    report = (out / 'report.md').read_text()
    assert 'bad.mcap' in report and '11 pairs' in report
    assert not list((out / '.fleet').rglob('chunk-*'))  # merged chunks removed


def _kill_first_attempt(state: Path, killed: list[int], stop: threading.Event) -> None:
    """Kill (SIGKILL) the worker of the first chunk that starts writing its output bag."""
    while not stop.is_set():
        for attempts in sorted(state.glob('chunk-*.attempts')):
            chunk = attempts.with_suffix('')
            lines = attempts.read_text().splitlines()
            if len(lines) == 1 and not (chunk / "metadata.yaml").exists() and any(chunk.glob('*.mcap')):
                pid = int(lines[0].rsplit(':', 1)[1])
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
                return
        time.sleep(0.005)


def test_a_killed_worker_is_retried_a_rerun_does_no_work_a_changed_option_redoes(inputs, first_run, monkeypatch):
    out = inputs.root / 'killed'
    bags = [inputs.bags / 'drive' / 'long', inputs.bags / 'short']
    killed: list[int] = []
    stop = threading.Event()
    watcher = threading.Thread(target=_kill_first_attempt, args=(out / '.fleet' / 'drive' / 'long', killed, stop), daemon=True)
    watcher.start()
    try:
        assert _fleet(out, *bags) == 2  # the long bag has its error record
    finally:
        stop.set()
        watcher.join()
    assert len(killed) == 1, 'no chunk was caught mid-way'
    s = json.loads((out / 'summary.json').read_text())
    long = next(e for e in s['entries'] if e['input'].endswith('long'))
    assert sorted(c['attempt'] for c in long['chunks']) == [1, 1, 2]  # the killed chunk ran again
    assert all(str(killed[0]) != c['worker'].rsplit(':', 1)[1] for c in long['chunks'])
    assert _read(out / 'drive' / 'long') == _read(first_run.out / 'drive' / 'long')  # identical outputs
    # A second run over the same outputs: nothing to do, not even a cluster.
    stamp = (out / 'drive' / 'long' / 'metadata.yaml').stat().st_mtime_ns

    def no_cluster(_):
        raise AssertionError('a run with nothing to do started Ray')

    monkeypatch.setattr(fleet, '_start_ray', no_cluster)
    assert _fleet(out, *bags) == 2
    s = json.loads((out / 'summary.json').read_text())
    assert s['skipped'] == 2 and s['pairs_this_run'] == 0 and s['totals']['pairs'] == 11
    assert all('same input, configuration, package version and weights' in e['skipped'] for e in s['entries'])
    assert (out / 'drive' / 'long' / 'metadata.yaml').stat().st_mtime_ns == stamp
    monkeypatch.undo()
    # A changed option redoes both, and says why.
    assert _fleet(out, *bags, extra=('--gn-iterations', '6')) == 2
    s = json.loads((out / 'summary.json').read_text())
    assert s['skipped'] == 0 and s['pairs_this_run'] == 11
    assert all('solver.max_iterations 5 -> 6' in e['redone'] for e in s['entries'])
    assert (out / 'drive' / 'long' / 'metadata.yaml').stat().st_mtime_ns != stamp


def test_an_interrupted_run_resumes_from_the_chunks_it_finished(inputs, first_run):
    """Ctrl-C after the first chunk of the long bag (one worker: the chunks run one by one): the
    rerun reuses that chunk (verified, same fingerprint), replays the rest, and merges the same bag."""
    out = inputs.root / 'interrupted'
    long = inputs.bags / 'drive' / 'long'
    env = {**os.environ, 'PYTHONPATH': os.pathsep.join([str(REPO), os.environ.get('PYTHONPATH', '')])}
    cmd = [sys.executable, '-m', 'drisf_ros.bag.fleet', str(long), '--out', str(out), '--num-cpus', '1', '--chunk-pairs', '3',
           '--no-progress', '-q', *FAST]
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    record = out / '.fleet' / 'long' / 'chunk-0000.json'
    deadline = time.monotonic() + 240
    while not record.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert 'resume' in err and not (out / 'long' / 'metadata.yaml').exists()
    assert _fleet(out, long) == 2
    entry = json.loads((out / 'summary.json').read_text())['entries'][0]
    reused = [c['index'] for c in entry['chunks'] if c['reused']]
    assert reused and reused[0] == 0 and len(reused) < 3, entry['chunks']
    assert _read(out / 'long') == _read(first_run.out / 'drive' / 'long')


def test_usage_errors_exit_1(tmp_path, capsys):
    assert fleet.main([str(tmp_path / 'missing'), '--out', str(tmp_path / 'o')]) == 1
    assert 'does not exist' in capsys.readouterr().err
    assert fleet.main(['--out', str(tmp_path / 'o')]) == 1
    assert fleet.main([str(tmp_path), '--out', str(tmp_path / 'o'), '--chunk-pairs', '0']) == 1
    assert fleet.main([str(tmp_path), '--out', str(tmp_path / 'o'), '--solver-max-iterations', '0']) == 1
    assert 'solver.max_iterations' in capsys.readouterr().err
    # The replay's stream checks are usage errors here too, not a failure in every chunk.
    assert fleet.main([str(tmp_path), '--out', str(tmp_path / 'o'), '--points-stride', '0']) == 1
    assert 'points_stride must be >= 1' in capsys.readouterr().err


def test_a_worker_builds_its_pipeline_once_per_configuration():
    """The weights are loaded once per worker process: later chunks with the same options reuse it."""
    from drisf_ros import options
    from drisf_ros.bag import fleet_task

    values = options.resolve({'stereo': 'sgbm', 'device': 'cpu', 'instances': 'none'})
    first = fleet_task.pipeline_for(values, external_instances=False, torch_threads=1)
    assert fleet_task.pipeline_for(values, external_instances=False, torch_threads=1) is first
    masks = fleet_task.pipeline_for({**values, 'instances': 'proposals'}, external_instances=True, torch_threads=1)
    assert masks is not first and masks.providers['instances'] == 'external'  # a bag with masks, as the replay does


def test_an_output_in_the_way_is_not_replaced_and_outputs_are_not_inputs(inputs, tmp_path):
    """A folder at a bag's output path that is not a drisf-fleet output stays; the bag fails beside it.
    An --out inside the inputs is not searched for bags."""
    bags = tmp_path / 'bags'
    _write_bag(bags / 'one', 2, 5)
    mine = bags / 'out' / 'one'
    mine.mkdir(parents=True)
    (mine / 'notes.txt').write_text('mine')
    assert _fleet(bags / 'out', bags) == 2
    assert (mine / 'notes.txt').read_text() == 'mine'
    error = json.loads((bags / 'out' / 'one.error' / 'error.json').read_text())
    assert error['kind'] == 'output in the way' and 'not a drisf-fleet output' in error['reason']
    s = json.loads((bags / 'out' / 'summary.json').read_text())
    assert s['bags'] == 1 and s['failures_by_reason'] == {'output in the way': 1}


def _listening(pids: set[int]) -> list[str]:
    """The local addresses (hex, as /proc/net/tcp* write them) that these processes listen on."""
    inodes = set()
    for pid in pids:
        try:
            links = [os.readlink(f'/proc/{pid}/fd/{fd}') for fd in os.listdir(f'/proc/{pid}/fd')]
        except OSError:
            continue
        inodes |= {link[8:-1] for link in links if link.startswith('socket:[')}
    out = []
    for table in ('/proc/net/tcp', '/proc/net/tcp6'):
        for line in Path(table).read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == '0A' and f[9] in inodes:  # LISTEN
                out.append(f[1].split(':')[0])
    return out


def _descendants(pid: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for p in filter(str.isdigit, os.listdir('/proc')):
        try:
            ppid = int(Path(f'/proc/{p}/stat').read_text().rsplit(')', 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(p))
    out, todo = set(), [pid]
    while todo:
        p = todo.pop()
        out.add(p)
        todo += children.get(p, [])
    return out


def test_the_local_cluster_listens_on_the_loopback_address_only():
    ray = fleet._start_ray(SimpleNamespace(address=None, num_cpus=1, quiet=True))
    try:
        assert os.environ['RAY_USAGE_STATS_ENABLED'] == '0'
        assert ray.get_runtime_context().gcs_address.startswith('127.0.0.1:')
        addresses = _listening(_descendants(os.getpid()))
        assert len(addresses) >= 3  # the GCS, the raylet's two servers, ...
        loopback = ('0100007F', '0000000000000000FFFF00000100007F', '00000000000000000000000001000000')
        assert all(a in loopback for a in addresses), addresses
    finally:
        ray.shutdown()


def test_a_task_error_that_ctrl_c_caused_is_an_interrupt_not_a_failed_bag(tmp_path):
    """SIGINT lands while ray.get collects a result: Ray may then report the task as failed. The
    wait loop sees the pending Ctrl-C and stops as interrupted, writing no error.json."""
    from drisf_ros.bag import fleet
    from drisf_ros.bag.fleet_plan import BagJob

    args = fleet._parser().parse_args([str(tmp_path / 'bag'), '--out', str(tmp_path / 'out'), '-q'])
    job = BagJob(tmp_path / 'bag', 'bag', tmp_path / 'out')
    run = fleet._Run(args, fleet._settings(args), [job])
    run.pending = {'ref': ('chunk', 'bag', 0)}
    ctrl_c = fleet._CtrlC()

    class InterruptedRay:
        @staticmethod
        def wait(refs, num_returns, timeout):
            return list(refs)[:num_returns], []

        @staticmethod
        def get(ref):
            ctrl_c.requested = True  # what the handler does when the signal arrives now
            raise RuntimeError('task cancelled')

    with pytest.raises(KeyboardInterrupt):
        run.wait(InterruptedRay(), {}, ctrl_c)
    assert not run.failed and not (tmp_path / 'out' / 'bag' / 'error.json').exists()

    # Without a Ctrl-C the same error fails the bag (and the loop goes on to the end).
    run.pending = {'ref': ('chunk', 'bag', 0)}
    calm = fleet._CtrlC()

    class FailingRay(InterruptedRay):
        @staticmethod
        def get(ref):
            raise RuntimeError('worker died')

    run.wait(FailingRay(), {}, calm)
    assert run.failed == {'bag'} and 'worker died' in (tmp_path / 'out' / 'bag' / 'error.json').read_text()


def test_ctrl_c_only_sets_the_flag_and_the_handler_is_restored():
    from drisf_ros.bag import fleet

    before = signal.getsignal(signal.SIGINT)
    with fleet._CtrlC() as ctrl_c:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)  # the handler runs at the next bytecode boundary
        assert ctrl_c.requested
    assert signal.getsignal(signal.SIGINT) is before
