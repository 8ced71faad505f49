"""Issue 3's bar on the shared real frames: PSM-Net + DIS + proposals with the DRISF solve beats
one rigid motion for the whole image (DESIGN.md, devkit on the same frames: Fl-all 13.32 %,
SF-all 13.58 %). Full resolution, default solver; PSM-Net makes this the slowest test."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from drisf_ros.eval import run
from drisf_ros.pipeline import PipelineConfig

SHARED = Path(os.environ.get('DRISF_SHARED_DATA', Path(__file__).resolve().parents[2] / '..' / 'shared' / 'data'))
SF15 = SHARED / 'kitti_sf15'
ONE_MOTION = {'Fl-all': 13.32, 'SF-all': 13.58}


@pytest.mark.skipif(not (SF15 / 'training' / 'image_2').is_dir(), reason=f'shared KITTI frames not found at {SF15}')
def test_psmnet_drisf_with_proposals_beats_one_rigid_motion(tmp_path: Path) -> None:
    summary = run.run_kitti(SF15, tmp_path, PipelineConfig(stereo='psmnet', instances='proposals', prefer_accuracy=True),
                            pictures=False, progress=False)
    drisf = summary['drisf']
    assert summary['config']['providers']['stereo'] == 'psmnet'
    assert drisf['Fl-all'] < ONE_MOTION['Fl-all'], drisf
    assert drisf['SF-all'] < ONE_MOTION['SF-all'], drisf
    assert drisf['SF-all'] < summary['raw']['SF-all'], (summary['raw']['SF-all'], drisf['SF-all'])
