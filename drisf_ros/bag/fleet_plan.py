"""drisf-fleet's plan: which bags (inputs, manifest, the common root), how each splits into chunks,
and the fingerprint that says whether an output is still the one this run would write.

Chunks: a bag of N stereo sets has the N - 1 pairs (set k-1, set k), k = 1 .. N-1. A chunk takes
the pairs ``[first, stop)`` and reads the sets ``first - 1 .. stop - 1``: it starts one set
earlier, that overlap set (the previous chunk's last) becomes t0 and writes nothing, so no pair
at a join is lost. The sets are the left-image messages in log-time order; a chunk's read
window is bounded half-way between neighbouring left-image log times, its write window half-way
between neighbouring stamps (drisf_ros.bag.window): the chunks' write windows partition the
output's log times, so every output and error record has one chunk.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from drisf_ros.bag.window import ReplayWindow

__all__ = ['BagJob', 'Chunk', 'FleetError', 'chunk_ranges', 'chunks_of', 'find_bags', 'fingerprint', 'jobs_for',
           'package_version', 'read_manifest', 'weights_fingerprint']

BAG_SUFFIXES = ('.mcap', '.db3', '.bag')
STATE_DIR = '.fleet'  # DIR/.fleet/<rel>/: chunk outputs and the records that resume reads


class FleetError(Exception):
    """drisf-fleet cannot run: bad arguments, no bags, a cluster it cannot reach."""


@dataclass(frozen=True)
class Chunk:
    index: int
    first_pair: int  # pairs [first_pair, stop_pair): set k is t1 of pair k
    stop_pair: int
    window: ReplayWindow

    def to_json(self) -> dict[str, Any]:
        return {'index': self.index, 'pairs': [self.first_pair, self.stop_pair], 'window': asdict(self.window)}


@dataclass(frozen=True)
class BagJob:
    """One input bag and where its output goes: ``out/rel`` (the bag), ``out/.fleet/rel`` (state)."""

    input: Path
    rel: str
    out: Path

    @property
    def output(self) -> Path:
        return self.out / self.rel

    @property
    def state(self) -> Path:
        return self.out / STATE_DIR / self.rel


def _is_bag(path: Path) -> bool:
    return (path.is_file() and path.suffix in BAG_SUFFIXES) or (path.is_dir() and (path / 'metadata.yaml').is_file())


def find_bags(inputs: list[Path]) -> list[Path]:
    """Every bag of ``inputs``: a bag file or a folder with metadata.yaml is one; other folders are searched."""
    found: list[Path] = []
    for p in inputs:
        if not p.exists():
            msg = f'input {p} does not exist'
            raise FleetError(msg)
        if _is_bag(p):
            found.append(p)
            continue
        if not p.is_dir():
            msg = f'input {p} is neither a bag ({", ".join(BAG_SUFFIXES)} or a folder with metadata.yaml) nor a folder'
            raise FleetError(msg)
        for root, dirs, files in os.walk(p):
            here = Path(root)
            if (here / 'metadata.yaml').is_file():
                found.append(here)
                dirs[:] = []
                continue
            dirs.sort()
            found.extend(here / f for f in sorted(files) if Path(f).suffix in BAG_SUFFIXES)
    unique = sorted({b.resolve() for b in found})
    return unique


def read_manifest(path: Path) -> list[Path]:
    """One bag path per line (relative to the manifest's folder); blank lines and '#' comments skipped."""
    try:
        lines = path.read_text().splitlines()
    except OSError as err:
        msg = f'cannot read the manifest {path}: {err}'
        raise FleetError(msg) from err
    out = []
    for line in lines:
        line = line.strip()
        if line and not line.startswith('#'):
            p = Path(line)
            out.append(p if p.is_absolute() else path.parent / p)
    return out


def jobs_for(bags: list[Path], out: Path) -> list[BagJob]:
    """Output paths: relative to the common root of the bags' folders (so a bag keeps its name)."""
    if not bags:
        msg = 'no bags found in the inputs'
        raise FleetError(msg)
    root = Path(os.path.commonpath([str(b.parent) for b in bags]))
    return [BagJob(b, str(b.relative_to(root)), out) for b in bags]


def chunk_ranges(n_sets: int, chunk_pairs: int) -> list[tuple[int, int]]:
    """Pair ranges [first, stop) of ``chunk_pairs`` pairs each over the pairs 1 .. n_sets - 1."""
    if n_sets < 2:
        return [(1, max(1, n_sets))]
    return [(a, min(a + chunk_pairs, n_sets)) for a in range(1, n_sets, chunk_pairs)]


def _between(a: int, b: int) -> int:
    """The first integer past the midpoint of a < b (a bound that splits a from b)."""
    return (a + b) // 2 + 1


def chunks_of(log_times: list[int], stamps: list[int], chunk_pairs: int) -> list[Chunk]:
    """Chunks of a bag whose left images have these log times and stamps (module docstring).

    One chunk (the whole bag) unless both strictly increase: otherwise the bounds are not defined.
    """
    n = len(log_times)
    increasing = all(x < y for x, y in zip(log_times, log_times[1:])) and all(x < y for x, y in zip(stamps, stamps[1:]))
    if not increasing or n <= chunk_pairs + 1:
        return [Chunk(0, 1, max(1, n), ReplayWindow())]
    chunks = []
    for j, (a, b) in enumerate(chunk_ranges(n, chunk_pairs)):
        read_from = _between(log_times[a - 2], log_times[a - 1]) if a >= 2 else None
        read_until = _between(log_times[b - 1], log_times[b]) if b < n else None
        write_from = _between(stamps[a - 1], stamps[a]) if a >= 2 else None
        write_until = _between(stamps[b - 1], stamps[b]) if b < n else None
        chunks.append(Chunk(j, a, b, ReplayWindow(read_from, read_until, write_from, write_until)))
    return chunks


def package_version() -> str:
    """drisf_ros's version, and the git commit of its source tree where it runs from a checkout."""
    import subprocess
    from importlib import metadata

    try:
        version = metadata.version('drisf_ros')
    except metadata.PackageNotFoundError:
        version = 'unknown'
    root = Path(__file__).resolve().parents[2]
    commit = ''
    if (root / '.git').exists():  # a folder, or a file in a git worktree
        try:
            done = subprocess.run(['git', '-C', str(root), 'rev-parse', 'HEAD'], capture_output=True, text=True, timeout=10)
            commit = done.stdout.strip() if done.returncode == 0 else ''
        except (OSError, subprocess.SubprocessError):
            commit = ''
    return f'{version}+{commit[:12]}' if commit else version


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with path.open('rb') as f:
        for block in iter(lambda: f.read(1 << 20), b''):
            h.update(block)
    return h.hexdigest()


def weights_fingerprint(values: dict[str, Any]) -> dict[str, str]:
    """sha256 of every checkpoint the resolved pipeline options may load (PSM-Net, RAFT); {} for none."""
    from drisf_ros.cues.base import CueError

    files: dict[str, Path] = {}
    try:
        if values['stereo'] in ('psmnet', 'auto'):
            from drisf_ros.cues.psmnet import default_checkpoint as psmnet_checkpoint

            files['psmnet'] = psmnet_checkpoint()
        if values['flow'] in ('raft', 'raft_small', 'auto'):
            from drisf_ros.cues.raft import default_checkpoint as raft_checkpoint

            for weights in (('small',) if values['flow'] == 'raft_small' else ('kitti', 'small')):
                files[f'raft-{weights}'] = raft_checkpoint(weights)
    except CueError:
        pass  # not installed: the pipeline says so when it is built
    return {k: _file_digest(p) for k, p in sorted(files.items()) if p.is_file()}


def input_identity(path: Path) -> dict[str, Any]:
    """What identifies an input cheaply: its path, and the size and mtime of every file in it."""
    files = [path] if path.is_file() else sorted(p for p in path.rglob('*') if p.is_file())
    return {'path': str(path.resolve()),
            'files': [[str(f.relative_to(path)) if f != path else f.name, f.stat().st_size, f.stat().st_mtime_ns] for f in files]}


def fingerprint(parts: dict[str, Any]) -> str:
    """sha256 of the parts (input, configuration, package version, weights), as canonical JSON."""
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()
