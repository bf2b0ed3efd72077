"""AP evaluation against hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest

from freealign.evaluation.detection import (
    APAccumulator,
    average_precision,
    in_limits,
    match_frame,
)
from freealign.geometry import bev_iou


def box(x: float, y: float, l: float = 4.0, w: float = 2.0, yaw: float = 0.0) -> list[float]:
    return [x, y, 0.0, l, w, 1.5, yaw]


def test_rotated_iou_hand_computed() -> None:
    # shifted by 1 m along the length: intersection 3 x 2 = 6, union 8 + 8 - 6 = 10
    iou = bev_iou([box(0, 0)], [box(1, 0), box(0, 0, 2, 2, np.pi / 4)])
    assert iou[0, 0] == pytest.approx(0.6)
    square = bev_iou([box(0, 0, 2, 2)], [box(0, 0, 2, 2, np.pi / 4)])
    assert square[0, 0] == pytest.approx(1.0 / np.sqrt(2.0))  # octagon 8(sqrt2 - 1) / (8 - it)
    assert bev_iou([box(0, 0)], [box(10, 0)])[0, 0] == 0.0


def test_thresholds_include_equality_and_are_per_threshold() -> None:
    iou = float(bev_iou([box(1, 0)], [box(0, 0)])[0, 0])
    assert iou == pytest.approx(0.6)
    tp = match_frame([box(1, 0)], [0.9], [box(0, 0)], (0.3, 0.5, iou, 0.7))
    assert tp.tolist() == [[True, True, True, False]]  # IoU >= t, as OpenCOOD


def test_ap_hand_computed_single_frame() -> None:
    # ranking TP, FP, TP over 2 ground truths: P/R = (1, .5), (.5, .5), (2/3, 1)
    # envelope: 1 up to recall .5, 2/3 up to 1 -> AP = .5 + .5 * 2/3
    assert average_precision([0.9, 0.8, 0.7], [True, False, True], 2) == pytest.approx(5 / 6)
    assert average_precision([0.9], [True], 4) == pytest.approx(0.25)
    assert average_precision([], [], 3) == 0.0
    assert np.isnan(average_precision([0.5], [False], 0))


def test_detections_are_ranked_globally_not_per_frame() -> None:
    acc = APAccumulator((0.5,))
    acc.add([box(0, 0)], [0.6], [box(0, 0)])                                  # TP 0.6
    acc.add([box(30, 0), box(0, 0)], [0.9, 0.3], [box(0, 0)])                 # FP 0.9, TP 0.3
    # global order FP, TP, TP: precision 0, 1/2, 2/3 at recall 0, 1/2, 1 -> AP = 2/3
    res = acc.result()
    assert res.ap[0.5] == pytest.approx(2 / 3)
    assert (res.n_gt, res.n_detections, res.n_frames) == (2, 3, 2)
    # frame by frame order (TP, FP, TP) would give 5/6
    assert average_precision([3, 2, 1], [True, False, True], 2) == pytest.approx(5 / 6)


def test_duplicate_detection_is_false_positive_and_best_score_matches_first() -> None:
    tp = match_frame([box(0.2, 0), box(0, 0)], [0.5, 0.9], [box(0, 0)], (0.5,))
    assert tp[:, 0].tolist() == [False, True]
    # the detection takes the unmatched ground truth of highest IoU
    tp = match_frame([box(0, 0), box(0.9, 0)], [0.9, 0.8], [box(0.8, 0), box(0, 0)], (0.3,))
    assert tp[:, 0].tolist() == [True, True]


def test_range_limits_apply_to_detections_and_ground_truth() -> None:
    limits = (-10.0, 10.0, -5.0, 5.0)
    assert in_limits([box(0, 0), box(11, 0), box(0, -5)], limits).tolist() == [True, False, True]
    acc = APAccumulator((0.5,), limits_m=limits)
    acc.add([box(0, 0), box(20, 0)], [0.5, 0.9], [box(0, 0), box(0, 30)])
    res = acc.result()
    assert (res.n_gt, res.n_detections) == (1, 1)
    assert res.ap[0.5] == pytest.approx(1.0)
    assert res.as_dict() == {"ap50": pytest.approx(1.0)}


def test_degenerate_boxes() -> None:
    acc = APAccumulator((0.5,))
    # a zero-width detection is a false positive; a zero-area ground truth is left out
    acc.add([box(0, 0, 4, 0), box(0, 0)], [0.9, 0.8], [box(0, 0), box(5, 5, 0, 0)])
    res = acc.result()
    assert res.n_gt == 1
    assert res.ap[0.5] == pytest.approx(0.5)  # FP then TP: precision 1/2 at recall 1
    with pytest.raises(ValueError, match="negative"):
        acc.add([box(0, 0, -1, 2)], [0.5], [])
    with pytest.raises(ValueError, match="finite"):
        acc.add([box(np.nan, 0)], [0.5], [])
    with pytest.raises(ValueError, match="one per box"):
        acc.add([box(0, 0)], [0.5, 0.4], [])
    with pytest.raises(ValueError, match="limits_m"):
        APAccumulator(limits_m=(1.0, 0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="iou_thresholds"):
        APAccumulator((1.5,))


def test_perfect_and_empty_frames() -> None:
    gt = np.array([box(0, 0), box(10, 0, yaw=1.0), box(-8, 3, 8, 2.5, 0.3)])
    acc = APAccumulator()
    acc.add(gt, [0.9, 0.8, 0.7], gt)
    acc.add(np.zeros((0, 7)), np.zeros(0), np.zeros((0, 7)))
    assert all(v == pytest.approx(1.0) for v in acc.result().ap.values())
    missed = APAccumulator()
    missed.add(np.zeros((0, 7)), np.zeros(0), gt)
    assert all(v == 0.0 for v in missed.result().ap.values())
