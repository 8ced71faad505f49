"""Markdown reports of ``drisf-eval``: the paper's Table 1 layout, the Table 2 before/after table.

Numbers measured here on KITTI *training* frames (or synthetic frames) are never put in one table
with the paper's KITTI *test-set* numbers; those appear in a separate table marked "reference
only" (``paper_reference``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from drisf_ros.eval.metrics import METRICS, REGIONS

BEFORE_AFTER_KEYS = ('D1-all', 'D2-all', 'Fl-all', 'SF-all')
# The same with the background / foreground splits (obj_map), Table 1 order.
SPLIT_KEYS = tuple(f'{m}-{r}' for m in METRICS for r in REGIONS)

# Paper Table 1: KITTI Scene Flow 2015 *test set*, official server (D1, D2, Fl, SF x bg, fg, all).
PAPER_TABLE1_TEST = {
    'ISF (Behl et al. 2017)': (4.12, 6.17, 4.46, 4.88, 11.34, 5.95, 5.40, 10.29, 6.22, 6.58, 15.63, 8.08),
    'DRISF (paper)': (2.16, 4.49, 2.55, 2.90, 9.73, 4.04, 3.59, 10.40, 4.73, 4.39, 15.94, 6.31),
}
# Paper Table 2: the authors' *validation split* of KITTI training (D1-all, D2-all, Fl-all, SF-all).
PAPER_TABLE2_VAL = {
    'PSM + PWC (raw cues, D2 by warping)': (1.89, 47.0, 11.0, 50.8),
    'Deep + RANSAC': (1.89, 2.75, 7.65, 8.26),
    'DRISF full': (1.89, 2.89, 4.10, 4.84),
}


def fmt(value: Any, digits: int = 2) -> str:
    """A table cell: numbers with ``digits`` decimals, missing / NaN as 'n/a'."""
    if value is None:
        return 'n/a'
    try:
        v = float(value)
    except (TypeError, ValueError):
        return str(value)
    return 'n/a' if not math.isfinite(v) else f'{v:.{digits}f}'


def dataset_label(dataset: str) -> str:
    if dataset.startswith('kitti2012-training'):
        return 'KITTI Stereo/Flow 2012 training frames'
    if dataset.startswith('kitti2012'):
        return 'KITTI Stereo/Flow 2012 frames'
    if dataset.startswith('kitti-training'):
        return 'KITTI Scene Flow 2015 training frames'
    if dataset.startswith('kitti'):
        return 'KITTI Scene Flow 2015 frames'
    if dataset == 'synthetic':
        return 'synthetic frames (exact GT)'
    return dataset


def method_label(method: str, config: Mapping[str, Any]) -> str:
    """'raw cues (sgbm + dis, D2 = D1 warped by the flow)' / 'DRISF (sgbm + dis + proposals)'; with
    ' [psmnet trained on these frames]' appended when the config's ``trained_on_eval_frames`` says so."""
    stereo, flow, inst = config.get('stereo', '?'), config.get('flow', '?'), config.get('instances', '?')
    trained = [c.split('=', 1)[-1] for c in config.get('trained_on_eval_frames') or []]
    mark = f" [{', '.join(trained)} trained on these frames]" if trained else ''
    if method == 'raw':
        return f'raw cues ({stereo} + {flow}; D2 = t1 disparity warped by the flow){mark}'
    if method == 'raw_masked':
        return f'raw cues, {flow} validity mask applied (holes filled by the devkit){mark}'
    return f'DRISF ({stereo} + {flow} + {inst}){mark}'


def available_columns(rows: Sequence[Mapping[str, float]], prefix: str = '') -> list[tuple[str, str]]:
    """(metric, region) columns that at least one row holds, in Table 1 order."""
    return [(m, r) for m in METRICS for r in REGIONS if any(f'{prefix}{m}-{r}' in row for row in rows)]


def table1(rows: Mapping[str, Mapping[str, float]], *, prefix: str = '', extra: Sequence[tuple[str, str]] = ()) -> str:
    """Markdown in the layout of the paper's Table 1: one row per method, columns D1/D2/Fl/SF x bg/fg/all
    (those any row has), outliers in %. ``prefix`` '' (occ GT) or 'noc/'. ``extra``: more
    (header, key) columns, e.g. ('density %', 'density')."""
    cols = available_columns(list(rows.values()), prefix)
    if not cols:
        return '_No metric could be computed (no ground truth)._\n'
    head = '| Method | ' + ' | '.join(f'{m}-{r}' for m, r in cols) + ''.join(f' | {h}' for h, _ in extra) + ' |'
    sep = '|---|' + '---:|' * (len(cols) + len(extra))
    lines = [head, sep]
    for name, row in rows.items():
        cells = [fmt(row.get(f'{prefix}{m}-{r}')) for m, r in cols] + [fmt(row.get(k)) for _, k in extra]
        lines.append(f'| {name} | ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'


def before_after_table(raw: Mapping[str, float], drisf: Mapping[str, float], *, keys: Sequence[str] = BEFORE_AFTER_KEYS,
                       labels: tuple[str, str] = ('raw cues', 'DRISF')) -> str:
    """Paper Table 2 layout, transposed for the change column: metric | raw | DRISF | change (points)."""
    lines = [f'| Metric | {labels[0]} | {labels[1]} | change |', '|---|---:|---:|---:|']
    shown = 0
    for key in keys:
        a, b = raw.get(key), drisf.get(key)
        if a is None and b is None:
            continue
        change = fmt(b - a, 2) if a is not None and b is not None else 'n/a'
        if change not in ('n/a',) and not change.startswith('-'):
            change = '+' + change
        lines.append(f'| {key} | {fmt(a)} | {fmt(b)} | {change} |')
        shown += 1
    if not shown:
        return '_No before/after metric could be computed (no ground truth)._\n'
    return '\n'.join(lines) + '\n'


def before_after_groups(summary: Mapping[str, Any]) -> dict[str, dict[str, float]]:
    """{metric: {'raw cues': v, 'DRISF': v}} for the bar chart: the -all metrics, and bg/fg when present."""
    raw, drisf = summary.get('raw', {}), summary.get('drisf', {})
    groups: dict[str, dict[str, float]] = {}
    for m in METRICS:
        for r in ('all', 'bg', 'fg'):
            key = f'{m}-{r}'
            if key in raw or key in drisf:
                groups[key] = {'raw cues': float(raw.get(key, math.nan)), 'DRISF': float(drisf.get(key, math.nan))}
    # Keep the chart readable: the four -all groups first, then the splits.
    return dict(sorted(groups.items(), key=lambda kv: (not kv[0].endswith('-all'), METRICS.index(kv[0][:2]))))


def notes_for(summary: Mapping[str, Any]) -> list[str]:
    """What could not be measured and why, and the caveats a reader needs."""
    notes = []
    missing = summary.get('missing', {})
    dataset = str(summary.get('dataset', ''))
    if dataset.startswith('kitti2012'):
        notes.append('KITTI Stereo/Flow 2012 scenes are static (everything moves with the camera): there is no D2 / SF '
                     'ground truth and no obj_map, so only D1 and Fl (-all) are scored.')
    elif summary.get('frames_without_obj_map'):
        n = len(summary['frames_without_obj_map'])
        notes.append(f'No obj_map for {n} frame(s) ({", ".join(summary["frames_without_obj_map"])}): foreground / '
                     'background splits cannot be computed, so only the -all metrics are given.')
    gt_missing = {k: v for k, v in missing.items() if k != 'obj_map'}
    for key, ids in sorted(gt_missing.items()):
        what = {'disp_occ_0': 'D1', 'disp_occ_1': 'D2 (and SF)', 'flow_occ': 'Fl (and SF)',
                'disp_noc_0': 'noc D1', 'disp_noc_1': 'noc D2', 'flow_noc': 'noc Fl'}.get(key, key)
        notes.append(f'Ground truth {key} is absent for {len(ids)} frame(s): {what} skipped there.')
    if summary.get('frames_without_gt'):
        notes.append(f'No ground truth at all for {len(summary["frames_without_gt"])} frame(s): only result PNGs and timings.')
    cfg = summary.get('config', {})
    line = trained_line(summary)
    if line:
        notes.append(line)
    if cfg.get('processing_scale', 1.0) != 1.0:
        notes.append(f'Processed at scale {cfg["processing_scale"]}; outputs were resampled to the full grid '
                     '(disparity and flow rescaled) before scoring.')
    return notes


def trained_cues(summary: Mapping[str, Any]) -> list[str]:
    """'role=provider' of the cues trained on the evaluated frames: the config's ``trained_on_eval_frames``;
    for an older summary without it, PSM-Net stereo on KITTI 2015 frames."""
    cfg = summary.get('config', {})
    if 'trained_on_eval_frames' in cfg:
        return list(cfg['trained_on_eval_frames'] or [])
    if str(summary.get('dataset', '')).startswith('kitti-') and cfg.get('stereo') == 'psmnet':
        return ['stereo=psmnet']
    return []


def trained_line(summary: Mapping[str, Any]) -> str:
    """The sentence saying which cues were trained on the evaluated frames ('' when none, off KITTI 2015)."""
    cues = trained_cues(summary)
    dataset = str(summary.get('dataset', ''))
    if cues:
        what = ', '.join(f"{c.split('=', 1)[0]} `{c.split('=', 1)[-1]}`" for c in cues)
        return (f'Trained on the evaluated frames: {what} (checkpoint fine-tuned on the KITTI 2015 training images); '
                'figures involving it (its D1 / Fl, and what DRISF builds on them) are optimistic.')
    if dataset.startswith('kitti-training'):
        return 'No cue was trained on the evaluated frames (trained_on_eval_frames is empty).'
    return ''


def _frame_table(frames: Sequence[Mapping[str, Any]]) -> str:
    keys = [k for k in BEFORE_AFTER_KEYS if any(k in f.get('drisf', {}) for f in frames)]
    if not keys:
        return ''
    head = '| Frame | ' + ' | '.join(f'{k} raw | {k} DRISF' for k in keys) + ' | time [s] | instances | ego |'
    lines = [head, '|---|' + '---:|' * (2 * len(keys) + 2) + ':---:|']
    for f in frames:
        cells = []
        for k in keys:
            cells += [fmt(f.get('raw', {}).get(k)), fmt(f.get('drisf', {}).get(k))]
        t = f.get('timings_ms', {}).get('total')
        cells += [fmt(None if t is None else t / 1e3, 1), str(f.get('instances', 'n/a')), 'ok' if f.get('ego_ok') else 'FAILED']
        lines.append(f"| {f['frame_id']} | " + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'


def frame_split_table(frames: Sequence[Mapping[str, Any]], *, labels: Mapping[str, str] | None = None) -> str:
    """Per frame and method (raw cues, DRISF), D1/D2/Fl/SF x bg/fg/all (those the frames have), outliers %.
    '' when no frame has a -bg / -fg figure."""
    if not any(k.endswith(('-bg', '-fg')) for f in frames for k in f.get('drisf', {})):
        return ''
    labels = labels or {'raw': 'raw cues', 'drisf': 'DRISF'}
    rows = {f"{f['frame_id']} {labels[m]}": f.get(m, {}) for f in frames for m in ('raw', 'drisf')}
    return table1(rows)


def instance_quality_section(summary: Mapping[str, Any]) -> str:
    """Instances vs the obj_map's objects (``run.instance_quality``): per object, per frame, pooled. '' when absent."""
    q = summary.get('instance_quality')
    if not q:
        return ''
    frames = [f for f in summary.get('frames', []) if 'instance_quality' in f]
    lines = ['## Instance quality (predicted instances vs the obj_map objects)', '',
             'Per ground-truth object k (obj_map == k): its pixels, the best IoU of any predicted instance with it '
             '(instances resampled to the input grid by nearest neighbour) and that instance\'s id, and the one-to-one '
             'match at IoU >= 0.5. Foreground = obj_map > 0: the share of its pixels in the background instance '
             '(id 0), and the share that kept the raw cues (`raw_kept`).', '',
             '| Frame | object | pixels | best IoU | best instance | matched |', '|---|---:|---:|---:|---:|---:|']
    for f in frames:
        for o in f['instance_quality']['objects']:
            lines.append(f"| {f['frame_id']} | {o['gt_id']} | {o['pixels']} | {fmt(o['best_iou'], 3)} | "
                         f"{'none' if o['best_id'] is None else o['best_id']} | {'none' if o['matched_id'] is None else o['matched_id']} |")
    lines += ['', '| Frame | foreground pixels | in background instance [%] | kept raw cues [%] |', '|---|---:|---:|---:|']
    for f in frames:
        fq = f['instance_quality']
        lines.append(f"| {f['frame_id']} | {fq['fg_pixels']} | {fmt(fq['fg_background_share'], 1)} | {fmt(fq['fg_raw_kept_share'], 1)} |")
    lines.append(f"| pooled ({q['frames']} frames, pixel-weighted) | {q['fg_pixels']} | {fmt(q['fg_background_share'], 1)} | "
                 f"{fmt(q['fg_raw_kept_share'], 1)} |")
    lines += ['', f"Pooled: {q['objects']} object(s), mean best IoU {fmt(q['mean_best_iou'], 3)}, "
              f"matched at IoU >= 0.5: {fmt(q['matched'], 1)} %.", '']
    return '\n'.join(lines)


def instance_quality_line(q: Mapping[str, Any]) -> str:
    """One line of the pooled instance quality for the terminal."""
    return (f"instances vs obj_map: {q['objects']} object(s), mean best IoU {fmt(q['mean_best_iou'], 3)}, "
            f"matched {fmt(q['matched'], 1)} %; foreground in the background instance {fmt(q['fg_background_share'], 1)} %, "
            f"keeping raw cues {fmt(q['fg_raw_kept_share'], 1)} %")


def paper_reference() -> str:
    """The paper's numbers, in their own tables, each labelled with its split."""
    lines = ['## For reference only: numbers from the paper (other data, not comparable)', '',
             'Paper Table 1 — KITTI Scene Flow 2015 **test set** (200 frames, official server), outliers %. '
             'These are not the frames measured above and must not be compared with them as if they were.', '']
    cols = [f'{m}-{r}' for m in METRICS for r in REGIONS]
    lines.append('| Method (test set) | ' + ' | '.join(cols) + ' |')
    lines.append('|---|' + '---:|' * len(cols))
    for name, vals in PAPER_TABLE1_TEST.items():
        lines.append(f'| {name} | ' + ' | '.join(fmt(v) for v in vals) + ' |')
    lines += ['', 'Paper Table 2 — the authors\' **validation split** of KITTI training (40 frames; PSM-Net, PWC-Net '
              'and Mask R-CNN trained on the rest), outliers %:', '',
              '| Method (validation split) | D1-all | D2-all | Fl-all | SF-all |', '|---|---:|---:|---:|---:|']
    for name, vals in PAPER_TABLE2_VAL.items():
        lines.append(f'| {name} | ' + ' | '.join(fmt(v) for v in vals) + ' |')
    return '\n'.join(lines) + '\n'


def _timing_lines(summary: Mapping[str, Any]) -> str:
    t = summary.get('timings_ms', {})
    if not t:
        return ''
    order = ['stereo', 'flow', 'matches', 'instances', 'solver', 'total']
    keys = [k for k in order if k in t] + [k for k in t if k not in order]
    med = summary.get('timings_ms_median', {})
    lines = ['| Stage | mean [ms] | median [ms] |', '|---|---:|---:|']
    lines += [f'| {k} | {fmt(t[k], 0)} | {fmt(med.get(k), 0)} |' for k in keys]
    return '\n'.join(lines) + '\n'


def instance_section(inst: Mapping[str, Any]) -> str:
    """Instance-level figures of a synthetic run (``run.summarise_instances``)."""
    lines = ['## Instance level (synthetic ground truth)', '',
             'Proposals are matched to ground-truth cars one-to-one by IoU (>= 0.5). A car\'s motion error is that '
             'of the motion its pixels received: the matched object\'s own solved motion, else the background motion '
             '(what a missed car gets). Translation error at the car\'s GT centroid c0 (cam0): |T_est c0 - T_gt c0|; '
             'rotation: angle of T_gt^-1 T_est.', '',
             '| Figure | value |', '|---|---:|',
             f"| moving cars (GT, frames pooled) | {fmt(inst.get('moving_cars'), 0)} |",
             f"| recall of moving cars [%] | {fmt(inst.get('moving_recall'), 1)} |",
             f"| mean best IoU over moving cars | {fmt(inst.get('moving_mean_best_iou'), 3)} |",
             f"| mean IoU of the matched moving cars | {fmt(inst.get('moving_matched_mean_iou'), 3)} |",
             f"| parked cars (GT) / found as instances [%] | {fmt(inst.get('parked_cars'), 0)} / {fmt(inst.get('parked_detected'), 1)} |",
             f"| predicted instances / false proposals | {fmt(inst.get('predicted_instances'), 0)} / {fmt(inst.get('false_proposals'), 0)} |",
             f"| moving cars: translation error at centroid, mean / median [m] | {fmt(inst.get('moving_t_err_m'), 3)} / {fmt(inst.get('moving_t_err_median_m'), 3)} |",
             f"| moving cars: rotation error, mean [deg] | {fmt(inst.get('moving_r_err_deg'), 3)} |",
             f"| moving cars: GT displacement per frame, mean [m] | {fmt(inst.get('moving_gt_displacement_m'), 3)} |",
             f"| solved objects ({fmt(inst.get('solved_objects'), 0)}): translation / rotation error [m / deg] | {fmt(inst.get('solved_t_err_m'), 3)} / {fmt(inst.get('solved_r_err_deg'), 3)} |",
             f"| parked cars: translation error [m] | {fmt(inst.get('parked_t_err_m'), 3)} |",
             f"| ego motion: translation / rotation error [m / deg] | {fmt(inst.get('ego_t_err_m'), 4)} / {fmt(inst.get('ego_r_err_deg'), 4)} |",
             f"| ego motion failures | {fmt(inst.get('ego_failed'), 0)} |"]
    return '\n'.join(lines) + '\n'


def scene_flow_report(summary: Mapping[str, Any]) -> str:
    """The report.md of a KITTI or synthetic run."""
    dataset = str(summary.get('dataset', ''))
    label = dataset_label(dataset)
    cfg = summary.get('config', {})
    frames = summary.get('frames', [])
    raw, drisf = summary.get('raw', {}), summary.get('drisf', {})
    title = f'# DRISF evaluation on {label}'
    out = [title, '']
    kitti2015 = dataset.startswith('kitti-')
    if dataset.startswith('kitti'):
        split = dataset.split('-', 1)[-1]
        what = f'_{split}_ frames' if split in ('training', 'testing') else 'frames (split not known from the folder layout)'
        name = 'Scene Flow 2015' if kitti2015 else 'Stereo/Flow 2012'
        leaderboard = ('the KITTI test-set leaderboard (the paper\'s Table 1); the paper\'s numbers are listed separately '
                       'at the end for reference only.' if kitti2015 else
                       'the KITTI 2012 leaderboard, nor with the paper\'s KITTI 2015 numbers.')
        out += [f'**These are KITTI {name} {what}** '
                f'({len(frames)}: {", ".join(summary.get("frame_ids", []))}) from `{summary.get("source", "")}`. '
                f'Numbers on a handful of training frames are not comparable with {leaderboard}', '']
        line = trained_line(summary)
        if line:
            out += [f'**{line}**', '']
    else:
        out += [f'{len(frames)} synthetic pair(s) from `{summary.get("source", "")}`; exact ground truth '
                '(occ = every pixel, noc = visible in left t1).', '']
    prov = cfg.get('providers', {})
    out += ['Providers: ' + ', '.join(f'{k} = `{v}`' for k, v in prov.items())
            + f"; processing scale {cfg.get('processing_scale', 1.0)}.", '']
    notes = [n for n in summary.get('notes', []) if not (dataset.startswith('kitti') and n == trained_line(summary))]
    if notes:
        out += ['Notes:', ''] + [f'- {n}' for n in notes] + ['']
    rows = {method_label('raw', cfg): raw}
    if summary.get('raw_masked'):
        rows[method_label('raw_masked', cfg)] = summary['raw_masked']
    rows[method_label('drisf', cfg)] = drisf
    out += [f'## Outliers [%] in the layout of the paper\'s Table 1 ({label}, occ GT)', '',
            'A pixel is an outlier when its error exceeds 3 px and 5 % of the true value (devkit rule; missing '
            'estimates filled by the devkit\'s background interpolation). density = estimated / valid-GT pixels.', '',
            table1(rows, extra=(('density %', 'density'),)), '']
    if any(k.startswith('noc/') for k in drisf):
        out += [f'Same, non-occluded GT (noc) ({label}):', '', table1(rows, prefix='noc/'), '']
    est_rows = {k: {key[4:]: v for key, v in r.items() if key.startswith('est/') and not key.startswith('est/EPE')} for k, r in rows.items()}
    out += [f'Same, counted only where the estimate itself is valid (no interpolation) ({label}):', '', table1(est_rows), '']
    out += [f'## Before / after (paper Table 2 layout, {label})', '',
            before_after_table(raw, drisf), '',
            'Change in percentage points; negative = DRISF has fewer outliers than its own raw cues. ',
            '']
    epe = [k for k in ('EPE/D1', 'EPE/D2', 'EPE/Fl') if k in drisf]
    if epe:
        out += ['Mean end-point / absolute error [px]:', '', before_after_table(raw, drisf, keys=epe), '']
    ft = _frame_table(frames)
    if ft:
        out += [f'## Per frame ({label})', '', ft, '']
    st = frame_split_table(frames)
    if st:
        out += [f'Per frame, background / foreground (obj_map) splits, outliers [%], occ GT ({label}):', '', st, '']
    iq = instance_quality_section(summary)
    if iq:
        out += [iq, '']
    if 'instances' in summary:
        out += [instance_section(summary['instances']), '']
    tl = _timing_lines(summary)
    if tl:
        out += ['## Time per pair', '', tl, '']
    pics = summary.get('pictures', {})
    if pics:
        out += ['## Pictures', '']
        if 'before_after' in pics:
            out += [f"![raw cues vs DRISF]({pics['before_after']})", '']
        for fid, files in pics.get('frames', {}).items():
            if 'overview' in files:
                out += [f'Frame {fid} (rows: D0, D1/D2/Fl/SF error in the KITTI log scale — blue below the outlier '
                        'threshold, orange/red above — and flow; left raw cues, right DRISF):', '',
                        f"![frame {fid}](pictures/{files['overview']})", '']
            out += ['Files: ' + ', '.join(f'[{name}](pictures/{f})' for name, f in files.items() if name != 'overview'), '']
    if kitti2015:
        out += [paper_reference()]
    return '\n'.join(out).rstrip() + '\n'


def odometry_report(drift: Mapping[str, Any]) -> str:
    """The report.md of ``drisf-eval odometry``."""
    out = ['# DRISF ego odometry', '',
           f"Sequence `{drift.get('sequence')}`: {drift.get('frames')} frames, {drift.get('pairs')} pairs; providers "
           + ', '.join(f'{k} = `{v}`' for k, v in drift.get('providers', {}).items())
           + f"; processing scale {drift.get('processing_scale', 1.0)}.", '']
    failed = int(drift.get('failed_pairs', 0))
    if failed:
        out += [f"**{failed} pair(s) failed** (ego motion not ok: {drift.get('failed_indices')}); the pose was held "
                'across them (pose_k = pose_(k-1)), so the drift below includes their missing motion.', '']
    else:
        out += ['Every pair gave an ego motion (no failed pairs).', '']
    if 't_err_m' in drift:
        seg = fmt(drift.get('length_m'), 0)
        out += [f'## Drift over {seg} m sub-trajectories', '',
                '| Figure | value |', '|---|---:|',
                f"| sub-trajectories | {fmt(drift.get('segments'), 0)} |",
                f"| GT path length [m] | {fmt(drift.get('path_m'), 1)} |",
                f"| translation error, mean [m] ({fmt(drift.get('t_err_pct'), 2)} % of {seg} m) | {fmt(drift.get('t_err_m'), 3)} |",
                f"| rotation error, mean [deg] ({fmt(drift.get('r_err_deg_per_m'), 4)} deg/m) | {fmt(drift.get('r_err_deg'), 3)} |",
                f"| translation / rotation error, max [m / deg] | {fmt(drift.get('t_err_max_m'), 3)} / {fmt(drift.get('r_err_max_deg'), 3)} |",
                f"| per-pair error, mean [m / deg] | {fmt(drift.get('pair_t_err_m'), 4)} / {fmt(drift.get('pair_r_err_deg'), 4)} |",
                f"| ATE RMSE (no alignment) [m] | {fmt(drift.get('ate_rmse_m'), 3)} |",
                f"| final position error [m] | {fmt(drift.get('final_t_err_m'), 3)} |"]
        if 'ego_nees_median' in drift:
            z = ' / '.join(fmt(v, 1) for v in drift['ego_z_median'])
            out += [f"| ego covariance: median NEES (6 if right) | {fmt(drift['ego_nees_median'], 1)} |",
                    f"| ego covariance: median error / sigma, x y z / roll pitch yaw (0.67 if right) | {z} |"]
        out += ['']
        if not drift.get('segments'):
            out += [f'The GT path is shorter than {seg} m: no sub-trajectory, the drift is undefined.', '']
    else:
        out += ['No poses.txt with the sequence: drift cannot be measured; the trajectory shows the estimate only.', '']
    t = drift.get('timings_ms', {})
    if t:
        out += ['Mean time per pair: ' + ', '.join(f'{k} {fmt(v, 0)} ms' for k, v in t.items()), '']
    out += ['![trajectory](trajectory.png)', '']
    return '\n'.join(out).rstrip() + '\n'
