"""An agent's own vehicle among the boxes it sends.

A detector does not see the vehicle it is mounted on, but the other agent of a pair often does:
a vehicle within sensor range of its collaborator is one of the collaborator's detections. The
agent knows its own box exactly (its dimensions and where its sensor sits on it), so adding it
to the boxes it sends gives a true correspondence wherever the other agent detects it, and the
other agent's detection of it stops counting as a box the sender should have seen and missed.
V2X messages carry the sender's dimensions and reference point for this reason (ETSI CAM / CPM).

Some detectors report their own vehicle already (V2X-Sim's export: every vehicle agent's
detections hold a box at its own position); :func:`with_own_box` then adds nothing, so that no
object is counted twice.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import (
    as_boxes,
    as_finite_array,
    as_per_box,
    check_positive,
    finite_float,
)

__all__ = ["OWN_BOX_OVERLAP_M", "with_own_box"]

OWN_BOX_OVERLAP_M = 1.0
"""A box whose centre lies within this distance (m) of the own box's is taken to be the
detector's own report of it."""


def with_own_box(
    boxes: ArrayLike,
    own_box: ArrayLike,
    *,
    labels: ArrayLike | None = None,
    scores: ArrayLike | None = None,
    own_label: int | None = None,
    own_score: float = 1.0,
    overlap_m: float = OWN_BOX_OVERLAP_M,
) -> tuple[NDArray[np.float64], NDArray[np.int64] | None, NDArray[np.float64] | None]:
    """The boxes an agent sends with its own vehicle among them.

    Args:
        boxes: ``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` detections in the agent's frame (m, rad).
        own_box: ``(7,)`` the agent's own vehicle in the same frame, centred where the vehicle's
            centre is (for a lidar mounted ``d`` m ahead of it, ``[-d, 0, z, l, w, h, 0]``; the
            sensor's own position is not the box's centre).
        labels: optional ``(N,)`` class ids of ``boxes``; ``own_label`` is then required.
        scores: optional ``(N,)`` confidences of ``boxes``.
        own_label: the own vehicle's class id (``freealign.datasets.labels.CAR``); with labels,
            only a box of this class counts as the detector's own report of it.
        own_score: its confidence in [0, 1] (1.0: the agent knows its own vehicle).
        overlap_m: when a box's centre lies within this distance (m) of the own box's, the
            detector already reports the own vehicle and nothing is added.

    Returns:
        ``(boxes, labels, scores)``, new arrays: ``(N + 1, 7)`` with the own box last (or
        copies of the inputs, validated, when a detection already covers it); labels and
        scores extended likewise, None where they were None.

    Raises:
        ValueError: malformed boxes, own box, labels or scores; labels without ``own_label``;
            a non-integer ``own_label``; ``own_score`` outside [0, 1]; a non-positive
            ``overlap_m``.
    """
    B = as_boxes(boxes, "boxes")
    own_row = as_finite_array(own_box, "own_box")
    if own_row.shape != (7,):
        raise ValueError(f"own_box: expected one box of shape (7,), got {own_row.shape}")
    own = as_boxes(own_row[None], "own_box")
    check_positive("overlap_m", overlap_m)
    L = as_per_box(labels, len(B), "labels", int)
    S = as_per_box(scores, len(B), "scores", float)
    if L is not None and own_label is None:
        raise ValueError("own_label: expected the own box's class id when labels are given, "
                         "got None")
    if own_label is not None and (isinstance(own_label, bool)
                                  or not isinstance(own_label, (int, np.integer))):
        raise ValueError(f"own_label: expected an integer class id, got {own_label!r}")
    score = finite_float(own_score, "own_score")
    if not 0.0 <= score <= 1.0:
        raise ValueError(f"own_score: expected a number in [0, 1], got {own_score!r}")
    near = np.hypot(*(B[:, :2] - own[0, :2]).T) <= overlap_m
    if L is not None:
        near &= L == own_label
    if near.any():
        return B.copy(), None if L is None else L.copy(), None if S is None else S.copy()
    out_labels = None if L is None else np.append(L, np.int64(own_label))
    out_scores = None if S is None else np.append(S, score)
    return np.vstack([B, own]), out_labels, out_scores
