"""Late fusion: collaborators' boxes moved into the ego frame, latency compensated, merged.

The pipeline of docs/design.md section 1 step 7 at the box level:

1. each collaborator's message (its boxes, scores, labels, optionally its boxes' velocities) is
   mapped into the ego frame with ``T_ego_from_collab`` (:func:`freealign.geometry.transform_boxes`);
   a message without a transform (FreeAlign rejected it) is dropped, never fused blind;
2. latency compensation: each box moves by its velocity (m/s, ego frame) times the message's
   latency (s) (:func:`compensate_latency`); velocities come with the message or from short
   tracks over the collaborator's own recent frames (:func:`collaborator_velocities`);
3. the ego's and every collaborator's boxes are merged per class, by BEV non-maximum suppression
   on the exact rotated IoU (:func:`bev_nms`) or by score-weighted box fusion
   (:func:`weighted_box_fusion`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import as_boxes, as_finite_array, as_per_box, finite_float
from freealign.geometry import SE2, bev_overlaps, transform_boxes, wrap_angle

__all__ = [
    "CollabMessage",
    "Detections",
    "FusionConfig",
    "FusionResult",
    "bev_nms",
    "collaborator_velocities",
    "compensate_latency",
    "late_fuse",
    "rotate_velocities",
    "weighted_box_fusion",
]

MergeMethod = Literal["nms", "wbf"]


@dataclass(frozen=True)
class Detections:
    """One agent's boxes: ``boxes`` ``(N, 7)`` (m, rad), ``scores`` ``(N,)``, ``labels``
    ``(N,)`` int."""

    boxes: NDArray[np.float64]
    scores: NDArray[np.float64]
    labels: NDArray[np.int64]

    @classmethod
    def create(cls, boxes: ArrayLike, scores: ArrayLike | None = None,
               labels: ArrayLike | None = None, name: str = "detections") -> Detections:
        """Validated detections; scores default to 1, labels to 0."""
        B = as_boxes(boxes, f"{name}.boxes")
        s = as_per_box(scores, len(B), f"{name}.scores", float)
        lab = as_per_box(labels, len(B), f"{name}.labels", int)
        return cls(B, np.ones(len(B)) if s is None else s,
                   np.zeros(len(B), dtype=np.int64) if lab is None else lab)

    @classmethod
    def empty(cls) -> Detections:
        return cls(np.zeros((0, 7)), np.zeros(0), np.zeros(0, dtype=np.int64))

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    def subset(self, index: ArrayLike) -> Detections:
        idx = np.asarray(index)
        return Detections(self.boxes[idx], self.scores[idx], self.labels[idx])


@dataclass(frozen=True)
class CollabMessage:
    """What a collaborator sent, with what the ego decided about it.

    Attributes:
        detections: the collaborator's boxes in its own frame.
        T_ego_from_collab: ``(3, 3)`` SE(2) to map them with, or None when the message is to
            be dropped (the aligner rejected it).
        velocities_mps: ``(N, 2)`` BEV velocities (m/s) of the boxes in the collaborator's
            frame, NaN where unknown; None when the message carries none.
        latency_s: how long before the ego's current frame the boxes were sensed (s, >= 0).
    """

    detections: Detections
    T_ego_from_collab: NDArray[np.float64] | None
    velocities_mps: NDArray[np.float64] | None = None
    latency_s: float = 0.0


@dataclass(frozen=True, kw_only=True)
class FusionConfig:
    """How boxes are merged.

    Attributes:
        method: ``"nms"`` (keep the best box of each overlapping group) or ``"wbf"``
            (score-weighted average of each group).
        iou_threshold: boxes of the same class overlapping more than this BEV IoU are one
            object (OpenCOOD's late fusion uses 0.15).
        class_aware: merge only boxes of the same label.
    """

    method: MergeMethod = "nms"
    iou_threshold: float = 0.15
    class_aware: bool = True

    def __post_init__(self) -> None:
        if self.method not in ("nms", "wbf"):
            raise ValueError(f"method: expected 'nms' or 'wbf', got {self.method!r}")
        if not (0.0 <= self.iou_threshold < 1.0):
            raise ValueError(f"iou_threshold: expected a value in [0, 1), got "
                             f"{self.iou_threshold!r}")


@dataclass(frozen=True)
class FusionResult:
    """Fused detections in the ego frame.

    Attributes:
        detections: the merged boxes.
        source: ``(N,)`` int, which input each fused box's leading box came from (0 = ego,
            k = the k-th message).
        n_dropped: messages dropped because they had no transform.
        n_fused: messages fused.
    """

    detections: Detections
    source: NDArray[np.int64]
    n_dropped: int = 0
    n_fused: int = 0


def rotate_velocities(T: ArrayLike, velocities_mps: ArrayLike) -> NDArray[np.float64]:
    """Express ``(N, 2)`` velocities (m/s) given in frame b in frame a, ``T = T_a_from_b``
    ``(3, 3)`` (rotation only; NaN rows stay NaN)."""
    yaw = SE2.from_matrix(T).yaw
    V = np.asarray(velocities_mps, dtype=np.float64)
    if V.size == 0:
        return np.zeros((0, 2))
    if V.ndim != 2 or V.shape[1] != 2:
        raise ValueError(f"velocities_mps: expected shape (N, 2) (m/s), got {V.shape}")
    if np.any(np.isinf(V)):
        raise ValueError("velocities_mps: expected finite values or NaN (unknown), got inf")
    c, s = np.cos(yaw), np.sin(yaw)
    return V @ np.array([[c, -s], [s, c]]).T


def compensate_latency(boxes: ArrayLike, velocities_mps: ArrayLike | None,
                       latency_s: float) -> NDArray[np.float64]:
    """Move ``(N, 7)`` boxes forward by ``(N, 2)`` velocities (m/s, same frame) times
    ``latency_s`` (s): where the objects are now. Rows with NaN velocity, or no velocities at
    all, stay where they were sensed; yaw, z and sizes are unchanged."""
    B = as_boxes(boxes, "boxes").copy()
    latency_s = finite_float(latency_s, "latency_s (s)")
    if velocities_mps is None or len(B) == 0:
        return B
    V = np.asarray(velocities_mps, dtype=np.float64)
    if V.shape != (len(B), 2) or np.isinf(V).any():
        raise ValueError(f"velocities_mps: expected shape ({len(B)}, 2) (m/s, finite or NaN), "
                         f"got shape {V.shape}")
    known = np.all(np.isfinite(V), axis=1)
    B[known, :2] += V[known] * float(latency_s)
    return B


def collaborator_velocities(history: Sequence[ArrayLike], odometry: Sequence[ArrayLike], *,
                            period_s: float, gate_m: float = 2.0,
                            labels_history: Sequence[ArrayLike | None] | None = None
                            ) -> NDArray[np.float64]:
    """BEV velocities ``(N0, 2)`` (m/s) of the collaborator's newest boxes, in its own frame,
    from short tracks over its own recent frames (:func:`freealign.temporal.tracks.estimate_velocities`).

    Args:
        history: the collaborator's box arrays ``(N_k, 7)``, newest first.
        odometry: ``(3, 3)`` ``T_now_from_k`` per frame (index 0 the identity).
        period_s: frame period (s).
        gate_m: association gate between consecutive frames (m).
        labels_history: optional per-frame ``(N_k,)`` classes (tracks keep their class).

    Returns:
        NaN rows for boxes without a track.
    """
    from freealign.temporal.tracks import estimate_velocities

    return estimate_velocities(history, odometry, period_s=period_s, gate_m=gate_m,
                               labels_history=labels_history)


def _overlaps(boxes: NDArray[np.float64], iou_threshold: float
              ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Pairs ``(i, j)``, ``i != j``, whose BEV IoU exceeds ``iou_threshold``."""
    ia, ib, iou = bev_overlaps(boxes, boxes)
    keep = (ia != ib) & (iou > iou_threshold)
    return ia[keep], ib[keep]


def _groups(boxes: NDArray[np.float64], scores: NDArray[np.float64], labels: NDArray[np.int64],
            iou_threshold: float, class_aware: bool) -> list[NDArray[np.int64]]:
    """Greedy NMS groups: each is ``[leader, suppressed...]``, leaders in descending score."""
    n = len(boxes)
    if n == 0:
        return []
    ia, ib = _overlaps(boxes, iou_threshold)
    if class_aware and len(ia):
        same = labels[ia] == labels[ib]
        ia, ib = ia[same], ib[same]
    neighbours: list[list[int]] = [[] for _ in range(n)]
    for i, j in zip(ia.tolist(), ib.tolist(), strict=True):
        neighbours[i].append(j)
    order = np.argsort(-scores, kind="stable")
    taken = np.zeros(n, dtype=bool)
    groups = []
    for i in order.tolist():
        if taken[i]:
            continue
        taken[i] = True
        members = [j for j in neighbours[i] if not taken[j]]
        taken[members] = True
        groups.append(np.array([i, *members], dtype=np.int64))
    return groups


def bev_nms(boxes: ArrayLike, scores: ArrayLike, *, iou_threshold: float = 0.15,
            labels: ArrayLike | None = None) -> NDArray[np.int64]:
    """Greedy non-maximum suppression on the exact rotated BEV IoU.

    Args:
        boxes: ``(N, 7)`` (m, rad).
        scores: ``(N,)`` confidences.
        iou_threshold: a box overlapping a kept, better-scored box by more than this is removed.
        labels: ``(N,)`` classes; when given, only boxes of the same class suppress each other.

    Returns:
        Indices of the kept boxes, in descending score order.
    """
    det = Detections.create(boxes, scores, labels, name="nms")
    groups = _groups(det.boxes, det.scores, det.labels, float(iou_threshold), labels is not None)
    return np.array([g[0] for g in groups], dtype=np.int64)


def _fuse_group(boxes: NDArray[np.float64], scores: NDArray[np.float64]) -> NDArray[np.float64]:
    """Score-weighted average of one group's boxes; yaws aligned modulo pi to the leader's
    (a detector cannot tell a box's front from its back), the leader's yaw convention kept."""
    w = scores / max(float(scores.sum()), 1e-12) if scores.sum() > 0 else np.full(
        len(scores), 1.0 / len(scores))
    out = boxes[0].copy()
    out[:6] = w @ boxes[:, :6]
    dyaw = wrap_angle(boxes[:, 6] - boxes[0, 6])
    dyaw = np.where(np.abs(dyaw) > np.pi / 2, wrap_angle(dyaw + np.pi), dyaw)
    out[6] = float(wrap_angle(boxes[0, 6] + w @ dyaw))
    return out


def weighted_box_fusion(boxes: ArrayLike, scores: ArrayLike, *, iou_threshold: float = 0.15,
                        labels: ArrayLike | None = None
                        ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """Score-weighted box fusion: each NMS group (see :func:`bev_nms`) becomes the
    score-weighted mean of its boxes (centre, size; yaw averaged modulo pi around the best
    box's), scored by its best member.

    Returns:
        ``(K, 7)`` fused boxes, ``(K,)`` scores, ``(K,)`` index of each group's best box.
    """
    det = Detections.create(boxes, scores, labels, name="wbf")
    groups = _groups(det.boxes, det.scores, det.labels, float(iou_threshold), labels is not None)
    if not groups:
        return np.zeros((0, 7)), np.zeros(0), np.zeros(0, dtype=np.int64)
    fused = np.stack([_fuse_group(det.boxes[g], det.scores[g]) for g in groups])
    leaders = np.array([g[0] for g in groups], dtype=np.int64)
    return fused, det.scores[leaders], leaders


def late_fuse(ego: Detections, messages: Sequence[CollabMessage],
              config: FusionConfig | None = None) -> FusionResult:
    """Fuse the ego's detections with collaborators' messages, in the ego frame.

    Each message with a transform is mapped into the ego frame, its boxes moved by their
    velocity (rotated into the ego frame) times the message's latency, and merged with the ego's
    and the other messages' boxes (:class:`FusionConfig`). Messages whose ``T_ego_from_collab``
    is None are dropped.
    """
    cfg = config if config is not None else FusionConfig()
    parts = [ego]
    sources = [np.zeros(len(ego), dtype=np.int64)]
    dropped = 0
    for k, msg in enumerate(messages, start=1):
        if msg.T_ego_from_collab is None:
            dropped += 1
            continue
        T = as_finite_array(msg.T_ego_from_collab, f"messages[{k - 1}].T_ego_from_collab")
        boxes = transform_boxes(T, msg.detections.boxes)
        if msg.velocities_mps is not None and len(boxes):
            boxes = compensate_latency(boxes, rotate_velocities(T, msg.velocities_mps),
                                       msg.latency_s)
        parts.append(Detections(boxes, msg.detections.scores, msg.detections.labels))
        sources.append(np.full(len(boxes), k, dtype=np.int64))
    boxes = np.concatenate([p.boxes for p in parts])
    scores = np.concatenate([p.scores for p in parts])
    labels = np.concatenate([p.labels for p in parts])
    source = np.concatenate(sources)
    n_fused = len(parts) - 1
    if len(boxes) == 0:
        return FusionResult(Detections.empty(), np.zeros(0, dtype=np.int64), dropped, n_fused)
    lab = labels if cfg.class_aware else None
    if cfg.method == "nms":
        keep = bev_nms(boxes, scores, iou_threshold=cfg.iou_threshold, labels=lab)
        fused = Detections(boxes[keep], scores[keep], labels[keep])
        return FusionResult(fused, source[keep], dropped, n_fused)
    fb, fs, leaders = weighted_box_fusion(boxes, scores, iou_threshold=cfg.iou_threshold,
                                          labels=lab)
    return FusionResult(Detections(fb, fs, labels[leaders]), source[leaders], dropped, n_fused)
