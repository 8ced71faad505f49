"""drisf_ros.eval.instances: IoUs and the one matching rule (best IoU first, smaller ids win ties)."""

import numpy as np
import pytest

from drisf_ros.eval import demo, run
from drisf_ros.eval.instances import instance_ious, match_instances


def test_ious_and_greedy_one_to_one_match():
    gt = np.zeros((10, 10), int)
    gt[0:4, 0:4] = 7          # 16 px
    gt[6:10, 6:10] = 9        # 16 px
    pred = np.zeros((10, 10), int)
    pred[0:4, 0:2] = 1        # half of car 7: IoU 0.5
    pred[6:10, 5:10] = 2      # car 9 plus a column: IoU 16 / 20
    pred[0, 9] = 3            # touches nothing
    assert instance_ious(pred, gt) == {(1, 7): 0.5, (2, 9): 0.8}
    assert match_instances(pred, gt, min_iou=run.MATCH_IOU) == [(2, 9, 0.8), (1, 7, 0.5)]
    assert match_instances(pred, gt, min_iou=0.6) == [(2, 9, 0.8)]
    with pytest.raises(ValueError, match='differ in size'):
        match_instances(pred[:5], gt, min_iou=0.5)


def test_the_demo_threshold_and_a_prediction_that_matches_nothing():
    gt = np.zeros((10, 20), np.int64)
    gt[2:6, 2:6] = 7  # 16 px
    gt[2:6, 10:18] = 9  # 32 px
    est = np.zeros_like(gt)
    est[2:6, 3:6] = 1  # inside 7: IoU 12/16
    est[2:6, 10:14] = 2  # half of 9: IoU 16/32
    est[8:10, 0:2] = 4  # matches nothing
    assert match_instances(est, gt, min_iou=demo.IOU_MIN) == [(1, 7, 0.75), (2, 9, 0.5)]


def test_equal_ious_go_to_the_smaller_predicted_id_then_the_smaller_gt_id():
    # Two halves of car 9 (IoU 0.5 each): ids 5 and 2, the larger written first.
    gt = np.zeros((10, 20), np.int64)
    gt[2:6, 10:18] = 9
    pred = np.zeros_like(gt)
    pred[2:6, 10:14] = 5
    pred[2:6, 14:18] = 2
    assert match_instances(pred, gt, min_iou=0.3) == [(2, 9, 0.5)]
    # One proposal covering two equal cars 8 and 3 (IoU 0.5 each): car 3 is named.
    gt = np.zeros((10, 20), np.int64)
    gt[0:4, 0:4] = 8
    gt[0:4, 4:8] = 3
    pred = np.zeros_like(gt)
    pred[0:4, 0:8] = 1
    assert match_instances(pred, gt, min_iou=0.3) == [(1, 3, 0.5)]
    # Roles swapped: predictions 8 and 3 tie for car 1, and 3 wins.
    assert match_instances(gt, pred, min_iou=0.3) == [(3, 1, 0.5)]
