"""Making input bags: the synthetic KITTI-like sequence with ground truth, and converters from KITTI.

Every bag written here is a rosbag2 mcap (``--storage`` also offers sqlite3 and ros1) holding
stereo sets on the topics the replay and the node find by default::

    <prefix>/left/image_rect    <prefix>/right/image_rect     sensor_msgs/Image (mono8 or rgb8)
      (or .../image_rect/compressed, sensor_msgs/CompressedImage, with --compressed png|jpeg)
    <prefix>/left/camera_info   <prefix>/right/camera_info    sensor_msgs/CameraInfo
    /ground_truth/camera_pose                                 geometry_msgs/PoseStamped (when known)

The four messages of a set share one header stamp (hardware-triggered stereo); the log time is
the stamp. CameraInfo is referenced to the left camera: left P[0,3] = 0, right P[0,3] = -fx*B
(KITTI's P_rect_02/P_rect_03 or P2/P3 both have Tx != 0; B = (Tx_left - Tx_right) / fx).
The ground-truth pose is the left camera of frame k in the left camera of frame 0 (KITTI
``poses.txt``: REP-103 optical axes), frame_id ``gt_world``.

Commands (``drisf-bags --help``)::

    drisf-bags synthetic OUT [--frames 21 --width 416 --height 128 --seed 0 --compressed png]
    drisf-bags kitti-odometry SEQ_DIR OUT [--cameras auto|grey|colour --scale 0.5 --frames 0:11]
    drisf-bags kitti-sf ROOT OUT_DIR [--frames 000002,000003]
    drisf-bags sample [--force]       # regenerates the committed bags/sample and bags/sample_gt

This module is the CLI and the public face; the writer is ``stereo_bag``, the synthetic bags
``synthetic`` and the KITTI converters ``kitti``, re-exported here (``__all__``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from drisf_ros.bag.base import STORAGES, BagError
from bags.kitti import convert_kitti_odometry, convert_kitti_scene_flow
from bags.stereo_bag import DEFAULT_PREFIX, GT_FRAME, GT_POSE_TOPIC, ConvertError, StereoBagWriter, StereoTopics, stereo_topics
from bags.synthetic import SAMPLE_BAG, SAMPLE_GT, SAMPLE_OPTIONS, load_ground_truth, write_synthetic

__all__ = [
    'DEFAULT_PREFIX',
    'GT_POSE_TOPIC',
    'GT_FRAME',
    'SAMPLE_BAG',
    'SAMPLE_GT',
    'SAMPLE_OPTIONS',
    'StereoTopics',
    'stereo_topics',
    'StereoBagWriter',
    'ConvertError',
    'write_synthetic',
    'convert_kitti_odometry',
    'convert_kitti_scene_flow',
    'load_ground_truth',
    'main',
]


# ---------------------------------------------------------------- CLI


def _compression(text: str) -> str | None:
    return None if text == 'none' else text


def _add_common(p: argparse.ArgumentParser, compressed: str = 'none') -> None:
    p.add_argument('--compressed', choices=('none', 'png', 'jpeg'), default=compressed,
                   help=('store sensor_msgs/CompressedImage of this format (topics .../image_rect/compressed); '
                         f'none = raw sensor_msgs/Image (default {compressed})'))
    p.add_argument('--prefix', default=DEFAULT_PREFIX, help=f'topic namespace (default {DEFAULT_PREFIX})')
    p.add_argument('--storage', choices=STORAGES, default='mcap', help='bag storage (default mcap)')
    p.add_argument('--force', action='store_true', help='replace an existing output bag')


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='drisf-bags', description='Make input bags for drisf-replay and the node.')
    sub = ap.add_subparsers(dest='command', required=True)

    p = sub.add_parser('synthetic', help='render a synthetic KITTI-like sequence with ground truth')
    p.add_argument('out', type=Path, help='output bag (a rosbag2 folder)')
    p.add_argument('--gt', type=Path, default=None, help='ground truth folder (default OUT_gt)')
    p.add_argument('--frames', type=int, default=21)
    p.add_argument('--width', type=int, default=416)
    p.add_argument('--height', type=int, default=128)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--cars', type=int, default=4)
    p.add_argument('--parked', type=int, default=None, help='how many of the cars are parked (default half)')
    p.add_argument('--dense', choices=('none', 'instances', 'all'), default='all',
                   help='dense ground truth files: instance maps, + disparity and flow (default all)')
    _add_common(p, compressed='png')

    p = sub.add_parser('kitti-odometry', help='KITTI odometry/raw-style sequence -> one bag')
    p.add_argument('seq_dir', type=Path, help='folder with image_0/image_1 (or image_2/image_3) and calib.txt')
    p.add_argument('out', type=Path)
    p.add_argument('--cameras', choices=('auto', 'grey', 'colour'), default='auto')
    p.add_argument('--scale', type=float, default=1.0, help='resize images and camera (e.g. 0.5)')
    p.add_argument('--frames', default=None, help="'START:END' range of frames (END exclusive)")
    p.add_argument('--start-stamp', type=float, default=0.0, help='seconds added to every stamp')
    _add_common(p)

    p = sub.add_parser('kitti-sf', help='KITTI Scene Flow folder -> one bag per frame pair')
    p.add_argument('root', type=Path, help='KITTI scene flow root (holding training/ or image_2/)')
    p.add_argument('out_dir', type=Path)
    p.add_argument('--frames', default=None, help='comma-separated frame ids (default all)')
    _add_common(p)

    p = sub.add_parser('sample', help='regenerate the committed sample bag and its ground truth')
    p.add_argument('--out', type=Path, default=SAMPLE_BAG)
    p.add_argument('--gt', type=Path, default=None)
    p.add_argument('--force', action='store_true')
    return ap


def _size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(f.stat().st_size for f in path.rglob('*') if f.is_file())


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == 'synthetic':
            gt = write_synthetic(args.out, args.gt, n_frames=args.frames, width=args.width, height=args.height,
                                 seed=args.seed, n_cars=args.cars, n_parked=args.parked, compressed=_compression(args.compressed),
                                 dense=args.dense, storage=args.storage, overwrite=args.force, prefix=args.prefix)
            gt_dir = args.gt or args.out.with_name(args.out.name + '_gt')
            print(f'wrote {args.out} ({len(gt["stamps_ns"])} stereo sets, {_size(args.out) / 1e6:.1f} MB) '
                  f'and ground truth {gt_dir}')
        elif args.command == 'sample':
            gt_dir = args.gt or (SAMPLE_GT if args.out == SAMPLE_BAG else args.out.with_name(args.out.name + '_gt'))
            gt = write_synthetic(args.out, gt_dir, overwrite=args.force, **SAMPLE_OPTIONS)
            print(f'wrote {args.out} ({len(gt["stamps_ns"])} stereo sets, {_size(args.out) / 1e6:.2f} MB) '
                  f'and ground truth {gt_dir} ({_size(gt_dir) / 1e6:.2f} MB)')
        elif args.command == 'kitti-odometry':
            info = convert_kitti_odometry(args.seq_dir, args.out, cameras=args.cameras, scale=args.scale,
                                          frames=args.frames, compressed=_compression(args.compressed), prefix=args.prefix,
                                          storage=args.storage, overwrite=args.force, start_stamp=args.start_stamp)
            cam = info['camera']
            print(f'wrote {args.out}: {info["frames"]} stereo sets ({info["cameras"]}, {cam.width}x{cam.height}, '
                  f'baseline {cam.baseline:.4f} m, ground truth {"yes" if info["ground_truth"] else "no"}, '
                  f'{_size(args.out) / 1e6:.1f} MB)')
        else:
            frames = [f.strip() for f in args.frames.split(',')] if args.frames else None
            paths = convert_kitti_scene_flow(args.root, args.out_dir, frames=frames, compressed=_compression(args.compressed),
                                             prefix=args.prefix, storage=args.storage, overwrite=args.force)
            print(f'wrote {len(paths)} bags under {args.out_dir}: {", ".join(p.name for p in paths)}')
    except (ConvertError, BagError) as err:
        print(f'drisf-bags: error: {err}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
