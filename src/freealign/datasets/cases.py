"""Pair cases with their truth: every ordered agent pair of a frame, its true transform, the
true correspondences and ``n_common`` (the design document's section 5 definitions).

* :func:`frame_cases` / :func:`v2xsim_cases` turn frames (any loader's, the simulator's) into
  :class:`PairCase` s;
* :func:`common_correspondences` / :func:`count_common`: the one-to-one matching of detections
  within :data:`COMMON_RADIUS_M` under the true transform.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

from freealign._validation import as_finite_array
from freealign.datasets.records import Frame, agent_pairs
from freealign.datasets.v2xsim import load_v2xsim
from freealign.geometry import transform_points

__all__ = [
    "COMMON_RADIUS_M",
    "PairCase",
    "common_correspondences",
    "count_common",
    "frame_cases",
    "v2xsim_cases",
]

COMMON_RADIUS_M = 1.0
"""Two detections of the same object lie within this distance (m) under the true transform."""


def _centres(value: ArrayLike, name: str) -> NDArray[np.float64]:
    """``(N, 2)`` BEV centres; empty input of any shape is ``(0, 2)``."""
    arr = as_finite_array(value, name)
    if arr.size == 0:
        return np.zeros((0, 2))
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name}: expected shape (N, 2) BEV centres (m), got {arr.shape}")
    return arr


def common_correspondences(
    ego_centres: ArrayLike, collab_centres: ArrayLike, T_ego_from_collab: ArrayLike,
    radius_m: float = COMMON_RADIUS_M,
) -> NDArray[np.int64]:
    """A maximum one-to-one matching of ``(N, 2)`` ego centres and ``(M, 2)`` collaborator
    centres (m) whose distance under ``T_ego_from_collab`` ``(3, 3)`` is ``<= radius_m``.

    Among the matchings of maximum size, the one of least total distance is returned.

    Returns:
        ``(K, 2)`` int (ego index, collaborator index), sorted by ego index.
    """
    a = _centres(ego_centres, "ego_centres")
    b = _centres(collab_centres, "collab_centres")
    if len(a) == 0 or len(b) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    d = np.linalg.norm(a[:, None] - transform_points(T_ego_from_collab, b)[None], axis=2)
    close = d <= radius_m
    if not close.any():
        return np.zeros((0, 2), dtype=np.int64)
    # a pair outside the radius costs more than any close matching can: size first, then distance
    far_cost = min(len(a), len(b)) * float(radius_m) + 1.0
    rows, cols = linear_sum_assignment(np.where(close, d, far_cost))
    keep = close[rows, cols]
    return np.stack([rows[keep], cols[keep]], axis=1).astype(np.int64)


def count_common(
    ego_centres: ArrayLike, collab_centres: ArrayLike, T_ego_from_collab: ArrayLike,
    radius_m: float = COMMON_RADIUS_M,
) -> int:
    """``n_common``: the size of a maximum one-to-one matching of ``(N, 2)`` ego centres and
    ``(M, 2)`` collaborator centres whose distance under the true transform is ``<= radius_m``
    (see :func:`common_correspondences`)."""
    return len(common_correspondences(ego_centres, collab_centres, T_ego_from_collab, radius_m))


@dataclass(frozen=True)
class PairCase:
    """One (ego, collaborator) pair with its truth.

    Attributes:
        ego_boxes, collab_boxes: ``(N, 7)`` / ``(M, 7)`` detections, each in its own frame.
        ego_labels, collab_labels, ego_scores, collab_scores: per-box arrays.
        T_true: ``(3, 3)`` true ``T_ego_from_collab``.
        n_common: one-to-one detection correspondences within 1 m under ``T_true``.
        name: where the pair comes from (scene, frame, agents).
    """

    ego_boxes: NDArray[np.float64]
    collab_boxes: NDArray[np.float64]
    ego_labels: NDArray[np.int64]
    collab_labels: NDArray[np.int64]
    ego_scores: NDArray[np.float64]
    collab_scores: NDArray[np.float64]
    T_true: NDArray[np.float64]
    n_common: int
    name: str


def frame_cases(frames: Iterable[Frame]) -> Iterator[PairCase]:
    """Every ordered agent pair of every frame (:func:`freealign.datasets.agent_pairs`), with
    ``n_common`` counted under the true transform."""
    for frame in frames:
        for ego, collab, T in agent_pairs(frame):
            yield PairCase(
                ego_boxes=ego.boxes, collab_boxes=collab.boxes,
                ego_labels=ego.labels, collab_labels=collab.labels,
                ego_scores=ego.scores, collab_scores=collab.scores,
                T_true=T,
                n_common=count_common(ego.boxes[:, :2], collab.boxes[:, :2], T),
                name=f"scene {frame.scene} frame {frame.frame} ego {ego.agent_id} "
                     f"collab {collab.agent_id}",
            )


def v2xsim_cases(path: str | Path) -> Iterator[PairCase]:
    """Every ordered agent pair of every frame of the V2X-Sim JSON Lines at ``path``."""
    return frame_cases(load_v2xsim(path))
