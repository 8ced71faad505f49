"""The moving-objects bar on the shared real frames (KITTI Scene Flow 2015 *training* 000002 and
000003, one vehicle each in obj_map): DRISF's foreground never worse than its own cues, and the
per-frame bg/fg figures pinned (no more than 0.3 points worse) so a regression fails. Full resolution, default
solver. PSM-Net at full resolution makes its test the slowest of the suite (~3 min)."""

from __future__ import annotations

from pathlib import Path

import pytest

from drisf_ros import options
from drisf_ros.eval import run
from drisf_ros.paths import shared_data

SF15 = shared_data() / 'kitti_sf15'
needs_frames = pytest.mark.skipif(not (SF15 / 'training' / 'obj_map').is_dir(),
                                  reason=f'shared KITTI frames with obj_map not found at {SF15}')
# One rigid motion for the whole image (DESIGN.md, devkit on the same frames).
ONE_MOTION = {'Fl-all': 13.32, 'SF-all': 13.58}
PIN_TOLERANCE = 0.3
METRICS = ('Fl-bg', 'Fl-fg', 'SF-bg', 'SF-fg', 'SF-all')
# Measured with the default profile (drisf-eval kitti; last moved when the balanced profile took
# continuation: docs/results.md, "Re-solves test the unturned hypothesis"). The last bits of the
# cues move them more than the tolerance: under 0.001 px of disparity noise (5 draws) PSM-Net's
# 000003 Fl-bg is 1.61, 1.87 or 2.07 and 000002's Fl-fg 3.48 or 1.70 (docs/results.md, "How far
# the last bits move"). So each pin is the worse figure seen and bounds from above.
PINS = {
    'psmnet': {'000002': (0.56, 3.48, 0.91, 3.49, 1.04), '000003': (2.07, 0.22, 2.90, 0.26, 2.66)},
    'sgbm': {'000002': (2.71, 2.36, 10.14, 36.70, 13.08), '000003': (7.86, 2.39, 14.19, 20.52, 14.76)},
}
RAW_PINS = {  # the raw cues' table of the moving-objects issue (DIS flow, D2 = D1 warped by it)
    'psmnet': {'Fl-bg': 11.30, 'Fl-fg': 5.26, 'SF-bg': 13.29, 'SF-fg': 5.66, 'SF-all': 12.52},
    'sgbm': {'Fl-bg': 11.30, 'Fl-fg': 5.26, 'SF-bg': 21.86, 'SF-fg': 34.95, 'SF-all': 23.18},
}


def _run(stereo: str, out: Path) -> dict:
    # The product's default (the balanced profile, as drisf-eval and the README use it).
    config = options.pipeline_config(options.resolve({'stereo': stereo, 'instances': 'proposals', 'prefer_accuracy': True}))
    return run.run_kitti(SF15, out, config, pictures=False, progress=False)


def _check_pins(summary: dict, stereo: str) -> None:
    for frame in summary['frames']:
        got = tuple(round(frame['drisf'][m], 2) for m in METRICS)
        want = PINS[stereo][frame['frame_id']]
        for metric, g, w in zip(METRICS, got, want):
            assert g <= w + PIN_TOLERANCE, f"{stereo} frame {frame['frame_id']} {metric}: {g} (pinned at most {w})"
    for metric, want in RAW_PINS[stereo].items():
        assert summary['raw'][metric] == pytest.approx(want, abs=0.05), metric


@needs_frames
def test_psmnet_drisf_fixes_the_background_and_the_moving_cars(tmp_path: Path) -> None:
    summary = _run('psmnet', tmp_path)
    drisf, raw = summary['drisf'], summary['raw']
    assert summary['config']['providers']['stereo'] == 'psmnet'
    assert drisf['Fl-all'] < ONE_MOTION['Fl-all'], drisf
    assert drisf['SF-all'] <= 3.0, drisf
    assert drisf['SF-bg'] <= 2.13, drisf  # the figure before the moving-objects rework
    assert drisf['Fl-fg'] <= 0.8 * raw['Fl-fg'], (raw['Fl-fg'], drisf['Fl-fg'])
    assert drisf['SF-fg'] <= 5.0, drisf
    for frame in summary['frames']:
        for metric in ('Fl-fg', 'SF-fg'):
            assert frame['drisf'][metric] <= frame['raw'][metric] + 0.2, (frame['frame_id'], metric)
    _check_pins(summary, 'psmnet')


@needs_frames
def test_sgbm_drisf_per_frame_figures_are_pinned(tmp_path: Path) -> None:
    summary = _run('sgbm', tmp_path)
    assert summary['drisf']['SF-all'] < summary['raw']['SF-all']
    assert summary['drisf']['SF-bg'] <= 12.44, summary['drisf']  # the figure before the moving-objects rework; 12.13 measured
    # The moving-objects bar on every frame. On 000003 SGBM gives the van's roof edge the
    # facade's depth: the notches of its silhouette are the van's whatever their stereo says,
    # as are the pixels its mask encloses (core.assign).
    for frame in summary['frames']:
        for metric in ('Fl-fg', 'SF-fg'):
            assert frame['drisf'][metric] <= frame['raw'][metric] + 0.2, (frame['frame_id'], metric)
    _check_pins(summary, 'sgbm')
