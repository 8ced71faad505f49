"""The package builds with colcon as an ament_python package and exposes the console scripts."""

import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE_FILES = ['package.xml', 'setup.py', 'setup.cfg', 'resource', 'config', 'drisf_ros', 'msg_adapters', 'bags']


def test_package_xml_declares_every_ros_message_package_the_code_imports():
    tree = ET.parse(REPO / 'package.xml')
    assert tree.getroot().get('format') == '3'
    assert tree.find('export/build_type').text == 'ament_python'
    declared = {e.text for e in tree.getroot() if e.tag.endswith('depend')}
    imported = set()
    for path in list((REPO / 'drisf_ros').rglob('*.py')) + list((REPO / 'msg_adapters').rglob('*.py')) + list((REPO / 'bags').rglob('*.py')):
        for line in path.read_text().splitlines():
            words = line.split()
            if len(words) >= 2 and words[0] in ('from', 'import') and words[1].split('.')[0].endswith(('_msgs', '_srvs')):
                imported.add(words[1].split('.')[0])
            if len(words) >= 2 and words[0] in ('from', 'import') and words[1].split('.')[0] == 'rclpy':
                imported.add('rclpy')
    assert imported, 'expected ROS imports in the node'
    assert imported <= declared, f'imported but not declared in package.xml: {sorted(imported - declared)}'


def test_colcon_build_installs_the_ros2_run_entry_points(tmp_path):
    colcon = Path(sys.executable).parent / 'colcon'
    if not colcon.exists():
        pytest.fail(f'colcon is not installed beside {sys.executable}; run `make setup`')
    src = tmp_path / 'ws' / 'src' / 'drisf_ros'
    src.mkdir(parents=True)
    for name in PACKAGE_FILES:
        item = REPO / name
        if item.is_dir():
            shutil.copytree(item, src / name, ignore=shutil.ignore_patterns('__pycache__', '*.mcap', 'sample', 'sample_gt'))
        else:
            shutil.copy2(item, src / name)
    run = subprocess.run(
        [str(colcon), 'build', '--base-paths', 'src'], cwd=tmp_path / 'ws', capture_output=True, text=True, timeout=300
    )
    assert run.returncode == 0, run.stdout + run.stderr
    lib = tmp_path / 'ws' / 'install' / 'drisf_ros' / 'lib' / 'drisf_ros'
    for script in ('drisf_node', 'drisf_lifecycle_node', 'drisf-replay', 'drisf-fleet', 'drisf-eval', 'drisf-bench'):
        assert (lib / script).is_file(), f'{script} missing from {lib}: {sorted(p.name for p in lib.iterdir())}'
    share = tmp_path / 'ws' / 'install' / 'drisf_ros' / 'share'
    assert (share / 'drisf_ros' / 'package.xml').is_file()
    # The parameter file, as `ros2 run drisf_ros drisf_node --ros-args --params-file` takes it from share/.
    for name in ('drisf_node.yaml', 'foxglove_replay_layout.json'):  # and the Foxglove layout (docs/stack.md)
        assert (share / 'drisf_ros' / 'config' / name).read_text() == (REPO / 'config' / name).read_text(), name
    assert (share / 'ament_index' / 'resource_index' / 'packages' / 'drisf_ros').is_file()
    # The energy kernel's C source travels with the package: it is compiled on first use.
    kernels = list((tmp_path / 'ws' / 'install' / 'drisf_ros').glob('lib/python*/site-packages/drisf_ros/core/fused_energies.c'))
    assert len(kernels) == 1, sorted(str(p) for p in (tmp_path / 'ws' / 'install').rglob('*.c'))


def test_make_setup_puts_every_console_script_in_the_venv_bin():
    # README's commands call .venv/bin/<script>. A legacy `setup.py develop` install would honour
    # setup.cfg's [develop] script_dir (meant for colcon) and put them in .venv/lib/drisf_ros.
    from importlib.metadata import distribution

    scripts = [ep.name for ep in distribution('drisf_ros').entry_points if ep.group == 'console_scripts']
    assert {'drisf-demo', 'drisf-replay', 'drisf-bench', 'drisf_node', 'drisf_lifecycle_node'} <= set(scripts), scripts
    bin_dir = Path(sys.executable).parent
    missing = [name for name in scripts if not (bin_dir / name).is_file()]
    assert not missing, f'{missing} not in {bin_dir}: run `make setup` (pip install --use-pep517 -e .)'
