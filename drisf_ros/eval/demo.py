"""``drisf-demo``: the main job. Replay the bundled sample bag, then score it against its ground truth.

    drisf-demo --out out/demo            (what `make demo` runs)

1. Replays ``bags/sample`` (a 21-frame synthetic KITTI-like street sequence, see bags/README.md)
   through the default CPU pipeline (SGBM stereo, DIS flow, motion proposals, the rigid-instance
   solver) with ``drisf_ros.bag.replay`` into ``<out>/replay`` (a rosbag2 mcap with every node output).
2. Reads the outputs back from that bag and compares them with ``bags/sample_gt``:

   - objects: each estimated instance (``/drisf/instances``, t0 grid) is matched to a ground-truth
     instance by intersection over union of their pixel masks (greedy, best IoU first, one-to-one,
     IoU >= 0.3). For a matched object with a motion (``/drisf/objects/motions``,
     T_i^world = E T_i), the errors against the ground-truth world motion W are the translation
     error at the object's centroid, |W_est c - W_gt c| with c the centroid of its GT 3D points at
     t0 (cam0), and the rotation error angle(R_est^T R_gt). Parked cars are static, so they belong
     to the background and are counted as matched only if the proposals split them off;
   - ego motion: the odometry (``/drisf/odom``) turned back into left-camera poses, against the
     ground-truth poses: drift per 10 m (``drisf_ros.eval.odometry.trajectory_drift``) and the
     per-pair error of E.
3. Writes pictures into ``<out>``: ``pair_KK.png`` (left image, scene-flow colouring, estimated
   instances over the ground-truth outlines) for a few pairs, ``trajectory.png`` (ego odometry
   against ground truth, top view) and ``summary.json``, and prints where they are.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from drisf_ros.bag.replay import (
    OUTPUT_PREFIX,
    ReplayError,
    ReplayOptions,
    add_pipeline_arguments,
    pipeline_config_from_args,
    replay,
)
from drisf_ros.bag.summary import camera_trajectory
from drisf_ros.eval.instances import match_instances
from drisf_ros.ros.config import StreamConfig

__all__ = ['SAMPLE_BAG', 'SAMPLE_GT', 'IOU_MIN', 'match_instances', 'evaluate', 'main']

_ROOT = Path(__file__).resolve().parents[2]
SAMPLE_BAG = _ROOT / 'bags' / 'sample'
SAMPLE_GT = _ROOT / 'bags' / 'sample_gt'
IOU_MIN = 0.3  # smallest IoU that counts as a match
# GT objects covering at least this fraction of the image are counted separately (tiny far cars
# are hard for any segmentation).
LARGE_FRACTION = 0.01


class DemoError(Exception):
    """The sample bag or its ground truth is missing or malformed."""


def _read_outputs(bag_path: Path) -> dict[str, dict[int, Any]]:
    """topic -> {header stamp ns: message} for the outputs the evaluation uses."""
    from drisf_ros.bag.io import open_bag
    from msg_adapters.stamps import header_stamp_ns

    wanted = {f'{OUTPUT_PREFIX}/{t}' for t in ('instances', 'objects/motions', 'odom', 'scene_flow_colour')}
    out: dict[str, dict[int, Any]] = {t: {} for t in wanted}
    with open_bag(bag_path) as bag:
        for m in bag.messages(wanted):
            msg = bag.deserialize(m)
            out[m.topic][header_stamp_ns(msg)] = msg
    return out


def _object_records(gt: dict[str, Any], gt_root: Path, inst_msgs: dict[int, Any], motion_msgs: dict[int, Any],
                    frame_of: dict[int, int], iou_min: float) -> list[dict[str, Any]]:
    """One record per ground-truth car and processed pair: matched (one rule, eval.instances),
    its estimated world motion's error at the car's centroid."""
    from drisf_ros.eval.metrics import rotation_angle_deg
    from msg_adapters.image import image_to_array
    from msg_adapters.motion import read_multi_dof_trajectory

    objects: list[dict[str, Any]] = []
    for pair in gt['pairs']:
        s0, s1 = pair['stamp0_ns'], pair['stamp1_ns']
        if s0 not in inst_msgs:
            continue  # pair not processed (the summary of the replay says why)
        est_map = image_to_array(inst_msgs[s0]).astype(np.int64)
        gt_map = cv2.imread(str(gt_root / 'instances' / f'{frame_of[s0]:06d}.png'), cv2.IMREAD_UNCHANGED)
        if gt_map is None:
            msg = f'ground-truth instance map {gt_root / "instances" / f"{frame_of[s0]:06d}.png"} is missing'
            raise DemoError(msg)
        if gt_map.shape != est_map.shape:  # processing scale != 1: compare on the output grid
            gt_map = cv2.resize(gt_map, est_map.shape[::-1], interpolation=cv2.INTER_NEAREST)
        matches = {g: (e, iou) for e, g, iou in match_instances(est_map, gt_map.astype(np.int64), min_iou=iou_min)}
        est_motion = {}
        if s1 in motion_msgs:
            om = read_multi_dof_trajectory(motion_msgs[s1])
            est_motion = {i: t for i, t in zip(om.ids, om.transforms)}
        for obj in pair['objects']:
            rec: dict[str, Any] = {'pair': pair['index'], 'gt_id': obj['id'], 'parked': obj['parked'],
                                   'gt_pixels': obj['pixels'], 'matched': obj['id'] in matches}
            w_gt = obj['world_motion']
            c = obj['centroid0']
            rec['gt_speed_mps'] = float(np.linalg.norm(w_gt[:3, :3] @ c + w_gt[:3, 3] - c) /
                                        max((s1 - s0) * 1e-9, 1e-9))
            if rec['matched']:
                e_id, iou = matches[obj['id']]
                rec.update(est_id=e_id, iou=iou, has_motion=e_id in est_motion)
                if e_id in est_motion:
                    w = est_motion[e_id]
                    rec['t_err_m'] = float(np.linalg.norm((w[:3, :3] - w_gt[:3, :3]) @ c + w[:3, 3] - w_gt[:3, 3]))
                    rec['r_err_deg'] = float(rotation_angle_deg(w[:3, :3].T @ w_gt[:3, :3]))
            objects.append(rec)
    return objects


def _ego_records(gt: dict[str, Any], odom_msgs: dict[int, Any], stamps: list[int], frame_of: dict[int, int],
                 x: np.ndarray) -> tuple[list[tuple[int, np.ndarray]], np.ndarray, np.ndarray, dict[str, float], list[dict[str, Any]]]:
    """Odometry -> camera poses in the first camera (frames without odometry left out), their
    drift against the ground truth and each step's error."""
    from drisf_ros.eval.metrics import rigid_motion_errors
    from drisf_ros.eval.odometry import trajectory_drift
    from msg_adapters.motion import read_odometry

    odom = [(stamps[0], np.eye(4))] + [(s, read_odometry(odom_msgs[s]).pose) for s in stamps[1:] if s in odom_msgs]
    traj = camera_trajectory(odom, x)
    est_poses = np.stack([p for _, p in traj])
    gt_poses = np.stack([gt['poses'][frame_of[s]] for s, _ in traj])
    drift = trajectory_drift(est_poses, gt_poses, length=10.0)
    ego = []
    for (sa, pa), (sb, pb) in zip(traj[:-1], traj[1:]):
        ka, kb = frame_of[sa], frame_of[sb]
        e_gt = np.linalg.inv(gt['poses'][ka]) @ gt['poses'][kb]
        t_err, r_err = rigid_motion_errors(np.linalg.inv(pa) @ pb, e_gt)
        ego.append({'frames': [ka, kb], 't_err_m': float(t_err), 'r_err_deg': float(r_err),
                    'gt_step_m': float(np.linalg.norm(e_gt[:3, 3]))})
    return traj, est_poses, gt_poses, drift, ego


def evaluate(bag_path: str | Path, gt_dir: str | Path, *, camera_to_base: np.ndarray | None = None,
             iou_min: float = IOU_MIN) -> dict[str, Any]:
    """Score a replay output bag against a synthetic ground-truth folder (see the module doc)."""
    from bags.synthetic import load_ground_truth
    from msg_adapters.image import image_to_array

    gt = load_ground_truth(gt_dir)
    gt_root = Path(gt['root'])
    outputs = _read_outputs(Path(bag_path))
    inst_msgs = outputs[f'{OUTPUT_PREFIX}/instances']
    motion_msgs = outputs[f'{OUTPUT_PREFIX}/objects/motions']
    odom_msgs = outputs[f'{OUTPUT_PREFIX}/odom']
    stamps = gt['stamps_ns']
    frame_of = {s: k for k, s in enumerate(stamps)}

    objects = _object_records(gt, gt_root, inst_msgs, motion_msgs, frame_of, iou_min)
    x = StreamConfig().camera_to_base if camera_to_base is None else camera_to_base
    traj, est_poses, gt_poses, drift, ego = _ego_records(gt, odom_msgs, stamps, frame_of, x)

    moving = [o for o in objects if not o['parked']]
    scored = [o for o in moving if 't_err_m' in o]
    h_w = int(np.prod(image_to_array(next(iter(inst_msgs.values()))).shape)) if inst_msgs else 1
    large = [o for o in moving if o['gt_pixels'] >= LARGE_FRACTION * h_w]
    return {
        'iou_min': iou_min,
        'objects': objects,
        'moving_objects': len(moving),
        'moving_matched': sum(o['matched'] for o in moving),
        'moving_with_motion': len(scored),
        'moving_large': len(large),
        'moving_large_matched': sum(o['matched'] for o in large),
        'parked_objects': len(objects) - len(moving),
        'parked_split_off': sum(o['matched'] for o in objects if o['parked']),
        'object_t_err_m_mean': float(np.mean([o['t_err_m'] for o in scored])) if scored else None,
        'object_t_err_m_median': float(np.median([o['t_err_m'] for o in scored])) if scored else None,
        'object_r_err_deg_mean': float(np.mean([o['r_err_deg'] for o in scored])) if scored else None,
        'object_r_err_deg_median': float(np.median([o['r_err_deg'] for o in scored])) if scored else None,
        'ego_pairs': ego,
        'ego_t_err_m_mean': float(np.mean([e['t_err_m'] for e in ego])) if ego else None,
        'ego_r_err_deg_mean': float(np.mean([e['r_err_deg'] for e in ego])) if ego else None,
        'drift': drift,
        'trajectory': est_poses,
        'gt_trajectory': gt_poses,
        'frames_with_odometry': len(traj),
        'frames': len(stamps),
    }


def _label(img: np.ndarray, text: str) -> np.ndarray:
    """The panel with a dark caption strip above it."""
    strip = np.full((22, img.shape[1], 3), 30, np.uint8)
    cv2.putText(strip, text, (6, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([strip, img], axis=0)


def write_pair_pictures(input_bag: Path, output_bag: Path, gt_dir: Path, out_dir: Path, pairs: list[int],
                        *, upscale: int = 2) -> list[Path]:
    """For each pair index: left image | scene-flow colour | instances over GT outlines, stacked."""
    from bags.synthetic import load_ground_truth
    from drisf_ros.viz.colour import instance_colours, write_png
    from drisf_ros.bag.io import open_bag
    from msg_adapters.image import compressed_to_array, image_to_array
    from msg_adapters.stamps import header_stamp_ns

    gt = load_ground_truth(gt_dir)
    stamps = gt['stamps_ns']
    want = {stamps[k] for k in pairs if k < len(stamps) - 1}
    lefts: dict[int, np.ndarray] = {}
    with open_bag(input_bag) as bag:
        topic = next((t for t in bag.topics if t.endswith(('left/image_rect', 'left/image_rect/compressed'))), None)
        for m in bag.messages([topic] if topic else []):
            if m.timestamp in want:
                msg = bag.deserialize(m)
                lefts[header_stamp_ns(msg)] = compressed_to_array(msg) if hasattr(msg, 'format') else image_to_array(msg)
    outputs = _read_outputs(output_bag)
    paths = []
    for k in pairs:
        if k >= len(stamps) - 1:
            continue
        s0 = stamps[k]
        colour = outputs[f'{OUTPUT_PREFIX}/scene_flow_colour'].get(s0)
        inst = outputs[f'{OUTPUT_PREFIX}/instances'].get(s0)
        if colour is None or inst is None or s0 not in lefts:
            continue
        sf = image_to_array(colour)
        ids = image_to_array(inst).astype(np.int64)
        h, w = ids.shape
        left = lefts[s0]
        left = cv2.resize(left, (w, h), interpolation=cv2.INTER_AREA) if left.shape[:2] != (h, w) else left
        if left.ndim == 2:
            left = np.repeat(left[..., None], 3, axis=2)
        gt_map = cv2.imread(str(Path(gt['root']) / 'instances' / f'{k:06d}.png'), cv2.IMREAD_UNCHANGED)
        panel = instance_colours(ids)
        if gt_map is not None:
            gt_map = cv2.resize(gt_map, (w, h), interpolation=cv2.INTER_NEAREST)
            edges = cv2.morphologyEx((gt_map > 0).astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
            panel[edges] = (255, 255, 255)

        def big(a: np.ndarray, size: tuple[int, int] = (w * upscale, h * upscale)) -> np.ndarray:
            return cv2.resize(a, size, interpolation=cv2.INTER_NEAREST)

        stack = np.concatenate([_label(big(left), f'pair {k}: left t0'),
                                _label(big(sf), 'scene flow (hue: ground-plane direction, saturation: speed)'),
                                _label(big(panel), 'estimated instances, GT outlines in white')], axis=0)
        paths.append(write_png(out_dir / f'pair_{k:02d}.png', stack))
    return paths


def _print_report(ev: dict[str, Any], replay_summary: Any) -> None:
    print()
    print(f'Accuracy against the ground truth ({ev["frames"]} frames, {len(ev["ego_pairs"])} pairs with odometry):')
    print(f'  objects (matched to GT instances by mask IoU >= {ev["iou_min"]}, greedy one-to-one):')
    print(f'    moving cars: {ev["moving_matched"]} of {ev["moving_objects"]} object-pairs matched '
          f'({ev["moving_large_matched"]} of the {ev["moving_large"]} covering >= {LARGE_FRACTION:.0%} of the image), '
          f'{ev["moving_with_motion"]} with a motion estimate')
    if ev['object_t_err_m_mean'] is not None:
        print(f'    world-motion error at the object centroid: mean {ev["object_t_err_m_mean"]:.3f} m, '
              f'median {ev["object_t_err_m_median"]:.3f} m; rotation mean {ev["object_r_err_deg_mean"]:.2f} deg, '
              f'median {ev["object_r_err_deg_median"]:.2f} deg')
    print(f'    parked cars (static, part of the background unless split off): {ev["parked_split_off"]} of '
          f'{ev["parked_objects"]} object-pairs split off')
    rows = [o for o in ev['objects'] if o['matched']]
    if rows:
        print('    pair  gt id  est id   IoU  GT speed   t err    r err')
        for o in rows:
            # A matched object without a motion was reported failed (its reason is in the set's status).
            errors = f'  {o["t_err_m"]:.3f} m  {o["r_err_deg"]:.2f} deg' if 't_err_m' in o else '  no motion (failed)'
            print(f'    {o["pair"]:4d}  {o["gt_id"]:5d}  {o["est_id"]:6d}  {o["iou"]:.2f}  {o["gt_speed_mps"]:5.1f} m/s'
                  + errors + ('  (parked)' if o['parked'] else ''))
    d = ev['drift']
    if d['segments'] > 0:
        print(f'  ego odometry drift per 10 m: {d["t_err_m"]:.3f} m ({d["t_err_pct"]:.2f} %), {d["r_err_deg"]:.3f} deg '
              f'(mean over {int(d["segments"])} segments; path {d["path_m"]:.1f} m, final position error '
              f'{d["final_t_err_m"]:.3f} m)')
    else:
        print(f'  ego odometry: path {d["path_m"]:.1f} m shorter than 10 m; final position error {d["final_t_err_m"]:.3f} m')
    if ev['ego_pairs']:
        t = np.array([e['t_err_m'] for e in ev['ego_pairs']])
        r = np.array([e['r_err_deg'] for e in ev['ego_pairs']])
        print(f'  per-pair ego motion error: mean {t.mean() * 100:.2f} cm, {r.mean():.3f} deg; '
              f'max {t.max() * 100:.2f} cm, {r.max():.3f} deg')
    if replay_summary is not None and replay_summary.pairs:
        print(f'  speed: {replay_summary.pairs_per_s:.2f} pairs/s on this machine ({replay_summary.process_s:.0f} s for '
              f'{replay_summary.pairs} pairs)')


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog='drisf-demo', description='Replay the bundled sample bag and score it against its ground truth.')
    ap.add_argument('--out', type=Path, default=Path('out/demo'), help='output folder (default out/demo); its replay is replaced')
    ap.add_argument('--bag', type=Path, default=SAMPLE_BAG, help='input bag (default: the bundled sample)')
    ap.add_argument('--gt', type=Path, default=None, help='ground truth folder (default: <bag>_gt)')
    ap.add_argument('--max-sets', type=int, default=None, help='replay only the first N stereo sets')
    ap.add_argument('--pictures', default='0,10,19', help='pair indices to draw (comma-separated)')
    ap.add_argument('--no-progress', dest='progress', action='store_false', default=None)
    add_pipeline_arguments(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    from drisf_ros.eval.odometry import plot_trajectory
    from drisf_ros.bag.base import looks_like_bag

    args = _parser().parse_args(argv)
    gt_dir = args.gt or args.bag.with_name(args.bag.name + '_gt')
    if not args.bag.exists() or not (gt_dir / 'gt.json').is_file():
        print(f'drisf-demo: error: the sample bag {args.bag} or its ground truth {gt_dir / "gt.json"} is missing; '
              'regenerate them with `drisf-bags sample --force`', file=sys.stderr)
        return 2
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    replay_bag = out / 'replay'
    if replay_bag.exists() and not looks_like_bag(replay_bag):
        print(f'drisf-demo: error: {replay_bag} exists and is not a bag; not replacing it', file=sys.stderr)
        return 2
    print(f'drisf-demo: replaying {args.bag} -> {replay_bag}')
    t0 = time.perf_counter()
    try:
        summary = replay(args.bag, replay_bag, pipeline_config=pipeline_config_from_args(args),
                         options=ReplayOptions(force=True, progress=args.progress, max_sets=args.max_sets))
    except ReplayError as err:
        print(f'drisf-demo: error: {err}', file=sys.stderr)
        return 2
    print(summary.report())
    try:
        ev = evaluate(replay_bag, gt_dir)
    except (DemoError, ValueError, KeyError, OSError) as err:
        print(f'drisf-demo: error: cannot evaluate {replay_bag} against {gt_dir}: {err}', file=sys.stderr)
        return 2
    _print_report(ev, summary)

    pairs = [int(p) for p in args.pictures.split(',') if p.strip()]
    pictures = write_pair_pictures(args.bag, replay_bag, gt_dir, out, pairs)
    d = ev['drift']
    title = (f'ego odometry vs ground truth: drift {d["t_err_m"]:.3f} m, {d["r_err_deg"]:.2f} deg per 10 m'
             if d['segments'] > 0 else 'ego odometry vs ground truth')
    plot_trajectory(ev['trajectory'], ev['gt_trajectory'], out / 'trajectory.png', title=title)
    doc = {k: v for k, v in ev.items() if k not in ('trajectory', 'gt_trajectory')}
    doc['replay'] = summary.to_json()
    doc['wall_s'] = time.perf_counter() - t0
    (out / 'summary.json').write_text(json.dumps(doc, indent=1, default=float) + '\n')
    print()
    print(f'wrote: {replay_bag} (output bag), {out / "summary.json"}, {out / "trajectory.png"}'
          + ''.join(f', {p}' for p in pictures))
    return 1 if summary.errors or summary.truncated else 0


if __name__ == '__main__':
    sys.exit(main())
