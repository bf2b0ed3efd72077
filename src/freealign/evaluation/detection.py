"""Average precision of 3D detections in bird's-eye view (BEV), OpenCOOD / CoAlign style.

A detection is a true positive at IoU threshold ``t`` when its rotated BEV IoU with the
ground-truth box it is matched to is ``>= t`` (as OpenCOOD; and above 0). Within a frame detections
are matched in descending score order, each to the *unmatched* ground truth it overlaps most
(a matched ground truth leaves the pool). The detections of every frame are then sorted by score
*globally*, over the whole evaluation, and precision / recall are accumulated over that one
ranking; AP is the VOC all-point interpolated area under the precision envelope.

Evaluation range: only boxes whose centre lies inside ``limits_m = (x_min, x_max, y_min, y_max)``
(m, in the evaluating agent's frame) count, detections and ground truth alike.

Degenerate boxes: a detection whose BEV footprint has zero area (length or width 0) can overlap
nothing and counts as a false positive; a zero-area ground-truth box cannot be detected by any
IoU and is left out of the evaluation (logged). Negative sizes, NaN or inf raise ``ValueError``.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import as_finite_array, as_footprint_boxes
from freealign.geometry import MIN_FOOTPRINT_M2, bev_iou

__all__ = [
    "IOU_THRESHOLDS",
    "APAccumulator",
    "APResult",
    "average_precision",
    "in_limits",
    "match_frame",
]

log = logging.getLogger(__name__)

IOU_THRESHOLDS: tuple[float, ...] = (0.3, 0.5, 0.7)
"""The BEV IoU thresholds of the collaborative-perception literature (AP@0.3 / 0.5 / 0.7)."""


def _degenerate(boxes: NDArray[np.float64]) -> NDArray[np.bool_]:
    """``(N,)``: whether each box's BEV footprint has (numerically) zero area."""
    return (boxes[:, 3] * boxes[:, 4]) <= MIN_FOOTPRINT_M2


def in_limits(boxes: ArrayLike, limits_m: Sequence[float] | None) -> NDArray[np.bool_]:
    """``(N,)``: whether each box centre lies in ``(x_min, x_max, y_min, y_max)`` (m,
    inclusive); all True when ``limits_m`` is None."""
    B = as_footprint_boxes(boxes, "boxes")
    if limits_m is None:
        return np.ones(len(B), dtype=bool)
    x0, x1, y0, y1 = _check_limits(limits_m)
    return (B[:, 0] >= x0) & (B[:, 0] <= x1) & (B[:, 1] >= y0) & (B[:, 1] <= y1)


def _check_limits(limits_m: Sequence[float]) -> tuple[float, float, float, float]:
    arr = as_finite_array(limits_m, "limits_m").reshape(-1)
    if arr.shape != (4,) or not (arr[0] < arr[1] and arr[2] < arr[3]):
        raise ValueError(f"limits_m: expected (x_min, x_max, y_min, y_max) with min < max (m), "
                         f"got {np.asarray(limits_m).tolist()}")
    return float(arr[0]), float(arr[1]), float(arr[2]), float(arr[3])


def _check_thresholds(thresholds: Sequence[float]) -> tuple[float, ...]:
    out = tuple(float(t) for t in thresholds)
    if not out or any(not (0.0 <= t < 1.0) for t in out):
        raise ValueError(f"iou_thresholds: expected values in [0, 1), got {list(thresholds)}")
    return out


def match_frame(det_boxes: ArrayLike, det_scores: ArrayLike, gt_boxes: ArrayLike,
                iou_thresholds: Sequence[float] = IOU_THRESHOLDS) -> NDArray[np.bool_]:
    """True positives of one frame's detections: ``(N, T)`` bool, one column per threshold.

    Detections are visited in descending score order (ties: input order); each takes the
    unmatched ground-truth box of highest IoU, and is a true positive when that IoU is
    ``>= threshold`` and above 0 (the ground truth is then matched and leaves the pool).
    """
    D = as_footprint_boxes(det_boxes, "det_boxes")
    G = as_footprint_boxes(gt_boxes, "gt_boxes")
    scores = _scores(det_scores, len(D))
    thr = _check_thresholds(iou_thresholds)
    tp = np.zeros((len(D), len(thr)), dtype=bool)
    if len(D) == 0 or len(G) == 0:
        return tp
    iou = bev_iou(D, G)
    order = np.argsort(-scores, kind="stable")
    for j, t in enumerate(thr):
        free = np.ones(len(G), dtype=bool)
        for i in order:
            if not free.any():
                break
            cand = np.where(free, iou[i], -1.0)
            g = int(np.argmax(cand))
            if cand[g] >= t and cand[g] > 0.0:
                tp[i, j] = True
                free[g] = False
    return tp


def _scores(value: ArrayLike, n: int) -> NDArray[np.float64]:
    arr = as_finite_array(value, "det_scores").reshape(-1) if np.size(value) else np.zeros(0)
    if arr.shape[0] != n:
        raise ValueError(f"det_scores: expected {n} values (one per box), got {arr.shape[0]}")
    return arr


def average_precision(scores: ArrayLike, true_positive: ArrayLike, n_gt: int) -> float:
    """VOC all-point interpolated AP of one ranking.

    Args:
        scores: ``(N,)`` detection confidences over the whole evaluation.
        true_positive: ``(N,)`` bool, whether each detection matched a ground truth.
        n_gt: number of ground-truth boxes (>= 0).

    Returns:
        AP in [0, 1]; NaN when ``n_gt`` is 0 (recall is undefined).
    """
    s = as_finite_array(scores, "scores").reshape(-1)
    tp = np.asarray(true_positive, dtype=bool).reshape(-1)
    if s.shape != tp.shape:
        raise ValueError(f"true_positive: expected {s.shape[0]} flags, got {tp.shape[0]}")
    if int(n_gt) < 0:
        raise ValueError(f"n_gt: expected >= 0, got {n_gt}")
    if n_gt == 0:
        return float("nan")
    if int(tp.sum()) > n_gt:
        raise ValueError(f"true_positive: {int(tp.sum())} true positives for {n_gt} ground truths")
    order = np.argsort(-s, kind="stable")
    tp_cum = np.cumsum(tp[order])
    fp_cum = np.cumsum(~tp[order])
    recall = tp_cum / n_gt
    precision = tp_cum / np.maximum(tp_cum + fp_cum, 1)
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    steps = np.flatnonzero(mrec[1:] != mrec[:-1]) + 1
    return float(np.sum((mrec[steps] - mrec[steps - 1]) * mpre[steps]))


@dataclass(frozen=True)
class APResult:
    """AP per IoU threshold over an evaluation.

    Attributes:
        ap: threshold -> AP in [0, 1] (higher is better; NaN without ground truth).
        n_gt: ground-truth boxes evaluated (inside the range, non-degenerate).
        n_detections: detections evaluated (inside the range).
        n_frames: frames added.
    """

    ap: dict[float, float]
    n_gt: int
    n_detections: int
    n_frames: int

    def as_dict(self) -> dict[str, float]:
        """``{"ap30": .., "ap50": .., "ap70": ..}`` (keys from the thresholds, in percent)."""
        return {f"ap{round(100 * t):02d}": v for t, v in self.ap.items()}


class APAccumulator:
    """Collects frames of detections and ground truth; :meth:`result` ranks them globally.

    Args:
        iou_thresholds: BEV IoU thresholds (default 0.3, 0.5, 0.7).
        limits_m: evaluation range ``(x_min, x_max, y_min, y_max)`` (m) in each frame's own
            coordinates, or None for no range limit.
    """

    def __init__(self, iou_thresholds: Sequence[float] = IOU_THRESHOLDS,
                 limits_m: Sequence[float] | None = None):
        self.iou_thresholds = _check_thresholds(iou_thresholds)
        self.limits_m = None if limits_m is None else _check_limits(limits_m)
        self._scores: list[NDArray[np.float64]] = []
        self._tp: list[NDArray[np.bool_]] = []
        self._n_gt = 0
        self._n_frames = 0

    def add(self, det_boxes: ArrayLike, det_scores: ArrayLike, gt_boxes: ArrayLike) -> None:
        """Add one frame: ``(N, 7)`` detections with ``(N,)`` scores and ``(G, 7)`` ground
        truth, all in the same frame (m, rad)."""
        D = as_footprint_boxes(det_boxes, "det_boxes")
        s = _scores(det_scores, len(D))
        G = as_footprint_boxes(gt_boxes, "gt_boxes")
        keep_d = in_limits(D, self.limits_m)
        keep_g = in_limits(G, self.limits_m)
        degenerate = _degenerate(G) & keep_g
        if degenerate.any():
            log.info("%d zero-area ground-truth boxes left out of the evaluation",
                     int(degenerate.sum()))
        G = G[keep_g & ~degenerate]
        D, s = D[keep_d], s[keep_d]
        self._scores.append(s)
        self._tp.append(match_frame(D, s, G, self.iou_thresholds))
        self._n_gt += len(G)
        self._n_frames += 1

    def result(self) -> APResult:
        """AP per threshold over every frame added so far."""
        scores = np.concatenate(self._scores) if self._scores else np.zeros(0)
        tp = (np.concatenate(self._tp) if self._tp
              else np.zeros((0, len(self.iou_thresholds)), dtype=bool))
        ap = {t: average_precision(scores, tp[:, j], self._n_gt)
              for j, t in enumerate(self.iou_thresholds)}
        return APResult(ap=ap, n_gt=self._n_gt, n_detections=len(scores),
                        n_frames=self._n_frames)
