"""The evaluation runners behind ``drisf-eval``: pipeline over frames -> metrics, PNGs, pictures, report.

Four datasets share one loop (``evaluate``):

- KITTI Scene Flow 2015 frames (``run_kitti``), scored with the devkit rules of
  ``drisf_ros.eval.metrics`` against whatever ground truth the folder holds; with an obj_map,
  also how well the predicted instances cover its vehicles (``instance_quality``);
- KITTI Stereo/Flow 2012 frames (``run_kitti2012``): static scenes, grey images, D1 and Fl only;
- synthetic sequences (``run_synthetic``) with exact ground truth, which also have exact instance
  maps and motions, so instance-level figures (proposal recall / IoU, per-object rigid-motion
  error) are measured there;
- KITTI odometry sequences (``run_odometry``): the ego motion integrated into a trajectory and
  its drift over 10 m sub-trajectories.

Two methods are scored on every frame: ``drisf`` (the pipeline's rigid outputs D0, D_warp,
F_rigid) and ``raw`` (the cues alone: D1-metric from the stereo D0, flow from the flow provider,
D2-metric by warping the t1 disparity with the flow, ``warp_disparity``). Outputs of a
``processing_scale`` run are resampled to the ground-truth grid before scoring.

This module is the loop and the runners; its parts live beside it: ``estimates`` (raw/drisf
estimates, resampling), ``items`` (the frames of each dataset), ``instances`` (matching and
instance-level figures), ``pictures`` and ``records`` (JSON, CSV, config). The names other
code imported from here are re-exported (``__all__``).
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from drisf_ros.eval import colour, kitti, odometry
from drisf_ros.eval.errors import EvalError
from drisf_ros.eval.estimates import (
    METHOD_LABELS,
    METHODS,
    PICTURE_METHODS,
    drisf_estimate,
    raw_estimate,
    resample_estimate,
    resample_labels,
    warp_disparity,
)
from drisf_ros.eval.instances import (
    MATCH_IOU,
    MIN_GT_AREA_FRACTION,
    instance_errors,
    instance_ious,
    instance_quality,
    match_instances,
    summarise_instance_quality,
    summarise_instances,
)
from drisf_ros.eval.items import EvalItem, kitti2012_items, kitti_items, synthetic_ground_truth, synthetic_items
from drisf_ros.eval.metrics import SceneFlowScores, frame_scores, normalised_error, rigid_motion_errors
from drisf_ros.eval.pictures import frame_pictures
from drisf_ros.eval.records import (
    config_record,
    cue_training,
    timing_median,
    timing_summary,
    trained_on_eval_frames,
    with_density,
    write_frames,
    write_json,
)
from drisf_ros.progress import progress_bar

__all__ = [  # the names other code and tests have imported from here, wherever they live now
    'METHODS', 'METHOD_LABELS', 'PICTURE_METHODS', 'MATCH_IOU', 'MIN_GT_AREA_FRACTION', 'EvalError',
    'warp_disparity', 'raw_estimate', 'drisf_estimate', 'resample_estimate', 'resample_labels',
    'EvalItem', 'kitti_items', 'kitti2012_items', 'synthetic_ground_truth', 'synthetic_items',
    'instance_ious', 'match_instances', 'instance_errors', 'summarise_instances', 'instance_quality',
    'summarise_instance_quality', 'frame_pictures', 'write_json', 'cue_training', 'trained_on_eval_frames',
    'config_record', 'write_frames', 'evaluate', 'run_kitti', 'run_kitti2012', 'run_synthetic',
    'integrate_ego', 'run_odometry',
]


def _frame_record(item: EvalItem, result: Any, est: dict[str, Any], scores: dict[str, SceneFlowScores],
                  on_result: Callable[[EvalItem, Any], dict[str, Any] | None] | None) -> dict[str, Any]:
    """One frame's record for frames.json: scores (added to the pooled ``scores`` too), timings,
    ego and objects, instance quality, and what ``on_result`` adds."""
    shape = item.frame0.left.shape[:2]
    rec: dict[str, Any] = {'frame_id': item.frame_id}
    if item.gt:
        for m in METHODS:
            scores[m].add(est[m], item.gt, item.obj_map)
            rec[m] = with_density(frame_scores(est[m], item.gt, item.obj_map))
    rec['timings_ms'] = {k: float(v) for k, v in result.timings_ms.items()}
    rec['ego_ok'] = bool(result.ego.ok)
    rec['ego_motion'] = np.asarray(result.ego.motion).tolist()
    rec['objects'] = [{'id': int(o.instance_id), 'ok': bool(o.ok), 'pixels': int(o.pixels),
                       'speed_m_s': float(np.linalg.norm(o.linear)) if o.ok else None,
                       'reason': o.status.reason} for o in result.objects]
    rec['instances'] = int(len([i for i in np.unique(result.instances) if i > 0]))
    if item.objects_gt is not None:
        kept = getattr(result, 'raw_kept', None)
        kept = None if kept is None else resample_labels(np.asarray(kept, np.uint8), shape) > 0
        rec['instance_quality'] = instance_quality(item.objects_gt, resample_labels(result.instances, shape), kept)
    if on_result is not None:
        extra = on_result(item, result)
        if extra is not None:
            rec['extra'] = extra
    return rec


def _summary(dataset: str, source: str, frames: list[dict[str, Any]], scores: dict[str, SceneFlowScores], cfg: dict[str, Any],
             missing: dict[str, list[str]], frames_without_gt: list[str], frames_without_obj: list[str],
             quality: list[dict[str, Any]]) -> dict[str, Any]:
    """summary.json's content: pooled scores per method, configuration, gaps, timings, notes."""
    from drisf_ros.eval import report

    summary: dict[str, Any] = {
        'dataset': dataset,
        'source': source,
        'frame_ids': [f['frame_id'] for f in frames],
        **{m: with_density(scores[m].summary()) if scores[m].frames else {} for m in METHODS},
        'config': cfg,
        'missing': missing,
        'frames_without_gt': frames_without_gt,
        'frames_without_obj_map': frames_without_obj,
        **({'instance_quality': summarise_instance_quality(quality)} if quality else {}),
        'timings_ms': timing_summary(frames),
        'timings_ms_median': timing_median(frames),
        'frames': frames,
    }
    summary['notes'] = report.notes_for(summary)
    return summary


def _summary_pictures(summary: dict[str, Any], dataset: str, pic_dir: Path, pic_files: dict[str, dict[str, str]]) -> dict[str, Any]:
    """The before/after chart (when there are scores to chart) and the per-frame picture files."""
    from drisf_ros.eval import report

    groups = report.before_after_groups(summary)
    if not groups:
        return {'frames': pic_files}
    colour.bar_chart(groups, pic_dir / 'before_after.png', title=f'{report.dataset_label(dataset)}: raw cues vs DRISF (outliers %)')
    return {'before_after': 'pictures/before_after.png', 'frames': pic_files}


def evaluate(
    items: Iterable[EvalItem],
    out_dir: str | Path,
    config: Any,
    *,
    dataset: str,
    total: int | None = None,
    pictures: bool = True,
    progress: bool = True,
    source: str = '',
    on_result: Callable[[EvalItem, Any], dict[str, Any] | None] | None = None,
    pipeline: Any = None,
) -> dict[str, Any]:
    """Run the pipeline on every item, score raw cues and DRISF, write every output file.

    Writes under ``out_dir``: ``disp_0/``, ``disp_1/``, ``flow/`` (DRISF, KITTI submission
    layout, named like the input frames), ``raw/{disp_0,disp_1,flow}/`` (the raw cues the same
    way), ``frames.csv``, ``frames.json``, ``summary.json``, ``report.md``, ``pictures/``.
    ``on_result(item, result)`` may return extra per-frame figures (stored under 'extra').
    Returns the summary (also in summary.json).
    """
    from drisf_ros.eval import report
    from drisf_ros.pipeline import SceneFlowPipeline

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pipe = pipeline if pipeline is not None else SceneFlowPipeline(config)
    cfg = config_record(config, pipe, dataset)
    print(f'drisf-eval {dataset}: providers ' + ', '.join(f'{k}={v}' for k, v in pipe.providers.items()), file=sys.stderr, flush=True)
    items = list(items) if total is None else items
    n = len(items) if total is None else total  # type: ignore[arg-type]
    bar = progress_bar(n, dataset, unit='frame', enabled=progress)
    scores = {m: SceneFlowScores() for m in METHODS}
    frames: list[dict[str, Any]] = []
    missing: dict[str, list[str]] = {}
    frames_without_gt: list[str] = []
    frames_without_obj: list[str] = []
    quality: list[dict[str, Any]] = []
    pic_dir = out / 'pictures'
    pic_files: dict[str, dict[str, str]] = {}
    for item in items:
        result = pipe.step(item.frame0, item.frame1)
        shape = item.frame0.left.shape[:2]
        est = {'raw': resample_estimate(raw_estimate(result.cues), shape),
               'raw_masked': resample_estimate(raw_estimate(result.cues, flow_mask=True), shape),
               'drisf': resample_estimate(drisf_estimate(result), shape)}
        for m, sub in (('drisf', out), ('raw', out / 'raw')):
            e = est[m]
            kitti.write_submission(sub, item.frame_id, e.disp0, e.disp1, e.flow,
                                   disp0_valid=e.disp0_valid, disp1_valid=e.disp1_valid, flow_valid=e.flow_valid)
        rec = _frame_record(item, result, est, scores, on_result)
        for key in item.missing:
            missing.setdefault(key, []).append(item.frame_id)
        if item.obj_map is None:
            frames_without_obj.append(item.frame_id)
        if not item.gt:
            frames_without_gt.append(item.frame_id)
        if 'instance_quality' in rec:
            quality.append(rec['instance_quality'])
        instances = resample_labels(result.instances, shape)
        if pictures:
            pic_files[item.frame_id] = frame_pictures(pic_dir, item, {m: est[m] for m in PICTURE_METHODS}, instances)
        frames.append(rec)
        info = f"frame {item.frame_id} {rec['timings_ms'].get('total', 0.0) / 1e3:.1f} s"
        if 'drisf' in rec and 'SF-all' in rec['drisf']:
            info += f" SF-all raw {rec['raw']['SF-all']:.2f}% -> DRISF {rec['drisf']['SF-all']:.2f}%"
        elif 'drisf' in rec:
            info += ''.join(f" {k} raw {rec['raw'][k]:.2f}% -> DRISF {rec['drisf'][k]:.2f}%"
                            for k in ('D1-all', 'Fl-all') if k in rec['drisf'] and k in rec['raw'])
        bar.set_postfix_str(info, refresh=False)
        bar.update()
    bar.close()

    summary = _summary(dataset, source, frames, scores, cfg, missing, frames_without_gt, frames_without_obj, quality)
    if pictures and frames:
        summary['pictures'] = _summary_pictures(summary, dataset, pic_dir, pic_files)
    write_frames(out, frames)
    write_json(out / 'summary.json', summary)
    (out / 'report.md').write_text(report.scene_flow_report(summary))
    return summary


def _run_kitti_folder(root: str | Path, out_dir: str | Path, config: Any, frames: Sequence[str] | None, *, year: int,
                      pictures: bool, progress: bool) -> dict[str, Any]:
    list_ids, items, images, prefix = ((kitti.list_frames, kitti_items, 'image_2', 'kitti') if year == 2015 else
                                       (kitti.list_frames_2012, kitti2012_items, 'image_0', 'kitti2012'))
    ids = list(frames) if frames else list_ids(root)
    if not ids:
        msg = f'{root} holds no frames ({images}/*_10.png)'
        raise EvalError(msg)
    split = 'training' if (Path(root) / 'training').is_dir() or Path(root).name == 'training' else 'unknown'
    return evaluate(items(root, ids), out_dir, config, dataset=f'{prefix}-{split}', total=len(ids),
                    pictures=pictures, progress=progress, source=str(root))


def run_kitti(root: str | Path, out_dir: str | Path, config: Any, *, frames: Sequence[str] | None = None,
              pictures: bool = True, progress: bool = True) -> dict[str, Any]:
    """``drisf-eval kitti``: every (or the listed) frame of a KITTI Scene Flow folder."""
    return _run_kitti_folder(root, out_dir, config, frames, year=2015, pictures=pictures, progress=progress)


def run_kitti2012(root: str | Path, out_dir: str | Path, config: Any, *, frames: Sequence[str] | None = None,
                  pictures: bool = True, progress: bool = True) -> dict[str, Any]:
    """``drisf-eval kitti2012``: every (or the listed) frame of a KITTI Stereo/Flow 2012 folder (D1 and Fl;
    dataset 'kitti2012-training')."""
    return _run_kitti_folder(root, out_dir, config, frames, year=2012, pictures=pictures, progress=progress)


def run_synthetic(out_dir: str | Path, config: Any, *, n_frames: int = 2, width: int = 320, height: int = 96,
                  seed: int = 0, pictures: bool = True, progress: bool = True, **options: Any) -> dict[str, Any]:
    """``drisf-eval synthetic``: consecutive pairs of one synthetic sequence, plus instance figures."""
    per_frame: list[dict[str, Any]] = []

    def on_result(item: EvalItem, result: Any) -> dict[str, Any]:
        rec = instance_errors(result, item.pair)
        per_frame.append(rec)
        return rec

    items = synthetic_items(n_frames, width=width, height=height, seed=seed, **options)
    summary = evaluate(items, out_dir, config, dataset='synthetic', total=n_frames, pictures=pictures,
                       progress=progress, source=f'synthetic.make_sequence({n_frames + 1}, width={width}, height={height}, seed={seed})',
                       on_result=on_result)
    summary['instances'] = summarise_instances(per_frame)
    from drisf_ros.eval import report

    out = Path(out_dir)
    write_json(out / 'summary.json', summary)
    (out / 'report.md').write_text(report.scene_flow_report(summary))
    return summary


# ---------------------------------------------------------------- odometry


def integrate_ego(motions: Sequence[np.ndarray | None]) -> tuple[np.ndarray, list[int]]:
    """Chain ego motions E_k (pose of cam_k in cam_{k-1}; None = failed) into (N+1, 4, 4) poses.

    pose_0 = I, pose_k = pose_{k-1} E_k; a failed pair holds the pose (pose_k = pose_{k-1}).
    Returns (poses, indices of the failed pairs).
    """
    poses = [np.eye(4)]
    failed = []
    for k, e in enumerate(motions):
        if e is None:
            failed.append(k)
            poses.append(poses[-1].copy())
        else:
            poses.append(poses[-1] @ np.asarray(e, np.float64))
    return np.stack(poses), failed


def run_odometry(sequence: str | Path, out_dir: str | Path, config: Any, *, n_frames: int | None = None,
                 progress: bool = True, segment_m: float = odometry.DEFAULT_SEGMENT_M, stride: int = 1) -> dict[str, Any]:
    """``drisf-eval odometry``: ego motion over consecutive pairs -> poses.txt, drift.json, trajectory.png, report.md.

    ``stride``: pair every stride-th frame (frames 0, s, 2s, ... of the first ``n_frames``), as a
    node that slow would; the frames carry their sequence numbers, so each pair skips s - 1 sets
    (and the pipeline's motion prior applies). Poses, drift and errors are on those frames."""
    from drisf_ros.eval import report
    from drisf_ros.pipeline import SceneFlowPipeline

    if stride < 1:
        msg = f'stride must be at least 1, got {stride}'
        raise EvalError(msg)
    seq = odometry.load_sequence(sequence)
    n = len(seq) if n_frames is None else min(int(n_frames), len(seq))
    used = list(range(0, n, stride))
    if len(used) < 2:
        msg = f'{sequence}: need at least 2 frames for one pair, have {len(used)} (of {n} at stride {stride})'
        raise EvalError(msg)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pipe = SceneFlowPipeline(config)
    print('drisf-eval odometry: providers ' + ', '.join(f'{k}={v}' for k, v in pipe.providers.items()), file=sys.stderr, flush=True)
    bar = progress_bar(len(used) - 1, f'odometry {seq.name}', enabled=progress)
    motions: list[np.ndarray | None] = []
    pairs: list[dict[str, Any]] = []
    prev = seq.frame(0)
    for i, (j, k) in enumerate(zip(used, used[1:])):
        cur = seq.frame(k)
        result = pipe.step(prev, cur)
        e = np.asarray(result.ego.motion, np.float64)
        motions.append(e if result.ego.ok else None)
        rec = {'pair': i, 'frames': [seq.left[j].name, seq.left[k].name], 'ok': bool(result.ego.ok),
               'reason': result.ego.status.reason, 'motion': e.tolist(), 'timings_ms': dict(result.timings_ms),
               'objects': len(result.objects), 'flow_seeded': bool(result.cues.flow_seeded)}
        if seq.poses is not None:
            gt_rel = np.linalg.inv(seq.poses[j]) @ seq.poses[k]
            t_err, r_err = rigid_motion_errors(e, gt_rel)
            rec['t_err_m'], rec['r_err_deg'] = float(t_err), float(r_err)
            if result.ego.ok:
                nees, z = normalised_error(e, gt_rel, result.ego.covariance)
                rec['nees'], rec['z'] = nees, z.tolist()
        pairs.append(rec)
        bar.set_postfix_str(f"pair {j}->{k} {result.timings_ms.get('total', 0.0) / 1e3:.1f} s" + ('' if result.ego.ok else ' EGO FAILED'),
                            refresh=False)
        bar.update()
        prev = cur
    bar.close()
    poses, failed = integrate_ego(motions)
    odometry.write_poses(out / 'poses.txt', poses)
    gt = seq.poses[used] if seq.poses is not None else None
    drift: dict[str, Any] = {'sequence': str(seq.path), 'frames': len(used), 'pairs': len(used) - 1, 'failed_pairs': len(failed),
                             'failed_indices': failed, 'providers': dict(pipe.providers),
                             'processing_scale': config.processing_scale, 'stride': stride,
                             'seeded_pairs': sum(p['flow_seeded'] for p in pairs)}
    if gt is not None:
        drift.update(odometry.trajectory_drift(poses, gt, segment_m))
        steps = [p for p in pairs if 't_err_m' in p]
        drift['pair_t_err_m'] = float(np.mean([p['t_err_m'] for p in steps]))
        drift['pair_r_err_deg'] = float(np.mean([p['r_err_deg'] for p in steps]))
        # How honest the reported ego covariance is (6 and 0.67 where it describes the errors;
        # the poses' own errors count in it: docs/results.md).
        judged = [p for p in steps if 'nees' in p]
        if judged:
            drift['ego_nees_median'] = float(np.median([p['nees'] for p in judged]))
            drift['ego_z_median'] = np.median([p['z'] for p in judged], axis=0).tolist()
    drift['timings_ms'] = timing_summary(pairs)
    odometry.plot_trajectory(poses, gt, out / 'trajectory.png', title=f'{seq.name}: DRISF ego odometry ({len(used)} frames'
                             + (f', every {stride}th)' if stride > 1 else ')'))
    write_json(out / 'drift.json', drift)
    write_json(out / 'pairs.json', pairs)
    (out / 'report.md').write_text(report.odometry_report(drift))
    return drift
