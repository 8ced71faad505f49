"""The import rules of docs/conventions.md ("Layers"), read from each module's syntax tree.

Every ``import``/``from ... import`` anywhere in a file counts (inside functions too, where a
lazy import would slip past a line scan); relative imports are resolved against the package.
"""

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def imported_modules(source: str, package: str) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in ``source``, a module of ``package``."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ''
            if node.level:
                parts = package.split('.')
                parent = '.'.join(parts[: len(parts) - node.level + 1])
                base = f'{parent}.{base}' if base else parent
            out.append((node.lineno, base))
    return out


def violations(files: list[Path], banned: tuple[str, ...], banned_suffixes: tuple[str, ...] = ()) -> list[str]:
    """'file:line: module' for each import of a banned module (or of a top level ending in a suffix)."""
    bad = []
    for path in files:
        package = '.'.join(path.relative_to(REPO).parts[:-1])
        for line, name in imported_modules(path.read_text(), package):
            top = name.split('.')[0]
            if (banned_suffixes and top.endswith(banned_suffixes)) or any(name == b or name.startswith(b + '.') for b in banned):
                bad.append(f'{path.relative_to(REPO)}:{line}: {name}')
    return bad


def test_the_walker_sees_lazy_and_relative_imports():
    source = 'import numpy as np\n\ndef f():\n    import drisf_ros.core.geometry\n    from . import image\n    from .errors import X\n'
    names = [name for _, name in imported_modules(source, 'msg_adapters')]
    assert names == ['numpy', 'drisf_ros.core.geometry', 'msg_adapters', 'msg_adapters.errors']


def test_msg_adapters_import_nothing_of_drisf_ros():
    """The adapters convert messages to numpy and back: no drisf_ros (no camera model, no torch)."""
    files = sorted((REPO / 'msg_adapters').rglob('*.py'))
    assert len(files) > 5
    bad = violations(files, ('drisf_ros', 'torch'))
    assert not bad, bad


def test_the_core_imports_nothing_of_ros_bags_or_the_layers_above():
    """drisf_ros/core and cues (and pipeline.py): no rclpy, *_msgs, rosbags, mcap, msg_adapters, ros/ or bag/."""
    banned = ('rclpy', 'rosbags', 'mcap', 'msg_adapters', 'drisf_ros.ros', 'drisf_ros.bag', 'drisf_ros.eval', 'bags')
    files = [*(REPO / 'drisf_ros' / 'core').rglob('*.py'), *(REPO / 'drisf_ros' / 'cues').rglob('*.py'), REPO / 'drisf_ros' / 'pipeline.py']
    assert len(files) > 10
    bad = violations(files, banned, ('_msgs', '_srvs'))
    assert not bad, bad
