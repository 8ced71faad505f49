"""`drisf-eval`: run the pipeline over KITTI Scene Flow 2015 or Stereo/Flow 2012 frames, synthetic frames
or an odometry sequence.

    drisf-eval kitti ROOT --out DIR [--stereo P] [--flow P] [--instances P] [--frames ID ...]
                                    [--scale S] [--device D]
    drisf-eval kitti2012 ROOT --out DIR [same options as kitti]     (D1 and Fl only: static scenes)
    drisf-eval synthetic --out DIR [--frames N] [--size WxH] [--seed K] [--stereo P] ...
    drisf-eval odometry SEQ --out DIR [--frames N] [--scale S] [--stereo P]

Stereo defaults to 'auto' with prefer_accuracy: the most accurate installed provider (PSM-Net);
``--stereo sgbm`` picks the fast classical one. Outputs are described in drisf_ros.eval.run.
"""

from __future__ import annotations

import argparse
import logging
import sys

from drisf_ros import options
from drisf_ros.cues.base import CueError
from drisf_ros.eval.kitti import KittiError
from drisf_ros.eval.metrics import MetricsError
from drisf_ros.eval.odometry import OdometryError
from drisf_ros.eval.errors import EvalError


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split('x'))
    except ValueError as err:
        msg = f"size must be WIDTHxHEIGHT, e.g. 320x96, got '{text}'"
        raise argparse.ArgumentTypeError(msg) from err
    if w < 16 or h < 16:
        msg = f'size {w}x{h} is too small (at least 16x16)'
        raise argparse.ArgumentTypeError(msg)
    return w, h


def _positive(text: str) -> float:
    v = float(text)
    if not v > 0:
        msg = f'must be positive, got {text}'
        raise argparse.ArgumentTypeError(msg)
    return v


def _common(p: argparse.ArgumentParser, *, pictures: bool) -> None:
    p.add_argument('--out', required=True, help='output folder (created)')
    options.add_arguments(p)
    p.add_argument('--quiet', action='store_true', help='no progress bar')
    if pictures:
        p.add_argument('--no-pictures', action='store_true', help='skip the PNG pictures (result PNGs are still written)')


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='drisf-eval', description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest='command', required=True)
    pk = sub.add_parser('kitti', help='KITTI Scene Flow 2015 frames: metrics, result PNGs, pictures, report')
    pk.add_argument('root', help='KITTI Scene Flow folder (holding training/ or image_2/ directly)')
    pk.add_argument('--frames', nargs='+', default=None, metavar='ID', help='frame ids (default: all)')
    _common(pk, pictures=True)
    p12 = sub.add_parser('kitti2012', help='KITTI Stereo/Flow 2012 frames (grey, static scenes): D1 and Fl, result PNGs, pictures, report')
    p12.add_argument('root', help='KITTI 2012 folder (holding training/ or image_0/ directly)')
    p12.add_argument('--frames', nargs='+', default=None, metavar='ID', help='frame ids (default: all)')
    _common(p12, pictures=True)
    ps = sub.add_parser('synthetic', help='synthetic sequence with exact GT: KITTI metrics plus instance-level figures')
    ps.add_argument('--frames', type=int, default=4, help='number of consecutive pairs')
    ps.add_argument('--size', type=_size, default=(320, 96), help='image size WxH (default 320x96)')
    ps.add_argument('--seed', type=int, default=0)
    ps.add_argument('--cars', type=int, default=4, help='cars in the scene (half of them parked)')
    _common(ps, pictures=True)
    po = sub.add_parser('odometry', help='KITTI odometry sequence: integrated ego motion, drift over 10 m, trajectory plot')
    po.add_argument('sequence', help='sequence folder (image_0/, image_1/, calib.txt, poses.txt)')
    po.add_argument('--frames', type=int, default=None, help='use the first N frames (default: all)')
    po.add_argument('--segment', type=_positive, default=10.0, help='sub-trajectory length for the drift (m)')
    po.add_argument('--stride', type=int, default=1,
                    help='pair every N-th frame (a node N times slower than its camera: each pair skips N-1 sets)')
    _common(po, pictures=False)
    return parser


def pipeline_config(args: argparse.Namespace):
    """The PipelineConfig the arguments ask for (prefer_accuracy unless told otherwise: 'auto'
    stereo = PSM-Net when installed)."""
    try:
        return options.pipeline_config(options.resolve({'prefer_accuracy': True} | options.given_values(args)))
    except ValueError as err:
        raise SystemExit(f'drisf-eval: {err}') from err


def _print_summary(summary: dict, out: str) -> None:
    from drisf_ros.eval import report

    raw, drisf = summary.get('raw', {}), summary.get('drisf', {})
    split = any(k.endswith(('-bg', '-fg')) for k in drisf)
    print(report.before_after_table(raw, drisf, keys=report.SPLIT_KEYS if split else report.BEFORE_AFTER_KEYS))
    per_frame = report.frame_split_table(summary.get('frames', []))
    if per_frame:
        print('per frame (outliers %, occ GT):')
        print(per_frame)
    if summary.get('instance_quality'):
        print(report.instance_quality_line(summary['instance_quality']))
    for note in summary.get('notes', []):
        print(f'note: {note}')
    print(f'wrote {out}/summary.json, {out}/report.md, {out}/frames.csv, {out}/pictures/')


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format='%(levelname)s %(name)s: %(message)s', stream=sys.stderr)
    from drisf_ros.eval import run

    try:
        config = pipeline_config(args)
        if args.command in ('kitti', 'kitti2012'):
            runner = run.run_kitti if args.command == 'kitti' else run.run_kitti2012
            summary = runner(args.root, args.out, config, frames=args.frames,
                             pictures=not args.no_pictures, progress=not args.quiet)
            _print_summary(summary, args.out)
        elif args.command == 'synthetic':
            w, h = args.size
            summary = run.run_synthetic(args.out, config, n_frames=args.frames, width=w, height=h, seed=args.seed,
                                        n_cars=args.cars, pictures=not args.no_pictures, progress=not args.quiet)
            _print_summary(summary, args.out)
            inst = summary['instances']
            print(f"moving cars: {inst['moving_cars']:.0f}, recall {inst['moving_recall']:.1f} %, "
                  f"mean best IoU {inst['moving_mean_best_iou']:.3f}, "
                  f"translation error {inst['moving_t_err_m']:.3f} m, rotation error {inst['moving_r_err_deg']:.3f} deg")
        else:
            drift = run.run_odometry(args.sequence, args.out, config, n_frames=args.frames,
                                     progress=not args.quiet, segment_m=args.segment, stride=args.stride)
            if 't_err_m' in drift:
                print(f"drift over {drift['length_m']:g} m ({drift['segments']:.0f} sub-trajectories): "
                      f"{drift['t_err_m']:.3f} m ({drift['t_err_pct']:.2f} %), {drift['r_err_deg']:.3f} deg")
            print(f"failed pairs: {drift['failed_pairs']} of {drift['pairs']}")
            if 'pair_t_err_m' in drift:
                print(f"per-pair ego error: mean {drift['pair_t_err_m'] * 100:.2f} cm, {drift['pair_r_err_deg']:.4f} deg"
                      f" (pairs {drift['stride']} frame(s) apart, {drift['seeded_pairs']} with a seeded flow search)")
            if 'ego_nees_median' in drift:
                print(f"ego covariance: median NEES {drift['ego_nees_median']:.1f} (6 if right), median error / sigma "
                      + ' '.join(f'{v:.1f}' for v in drift['ego_z_median']) + ' (0.67 if right)')
            print(f'wrote {args.out}/poses.txt, {args.out}/drift.json, {args.out}/trajectory.png, {args.out}/report.md')
    except (EvalError, KittiError, OdometryError, MetricsError, CueError, ValueError) as err:
        print(f'drisf-eval: error: {err}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
