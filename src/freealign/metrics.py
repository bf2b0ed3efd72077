"""Evaluation metrics, exactly as DESIGN.md section 5 defines them."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

from freealign._validation import as_finite_array
from freealign.geometry import se2_from_4x4, transform_points, wrap_angle

__all__ = [
    "COMMON_RADIUS_M",
    "CORRECT_TRANSLATION_M",
    "PairOutcome",
    "SpatialSummary",
    "common_correspondences",
    "count_common",
    "pose_error",
    "summarize_spatial",
]

COMMON_RADIUS_M = 1.0
"""Two detections of the same object lie within this distance (m) under the true transform."""

CORRECT_TRANSLATION_M = 3.0
"""An accepted alignment is correct when its translation error is at most this (m)."""


def _centres(value: ArrayLike, name: str) -> NDArray[np.float64]:
    """``(N, 2)`` BEV centres; empty input of any shape is ``(0, 2)``."""
    arr = as_finite_array(value, name)
    if arr.size == 0:
        return np.zeros((0, 2))
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name}: expected shape (N, 2) BEV centres (m), got {arr.shape}")
    return arr


def _planar(T: ArrayLike, name: str) -> NDArray[np.float64]:
    """A ``(3, 3)`` SE(2) matrix, or a ``(4, 4)`` rigid transform projected onto the ground."""
    M = as_finite_array(T, name)
    if M.shape == (4, 4):
        return se2_from_4x4(M)
    if M.shape != (3, 3):
        raise ValueError(
            f"{name}: expected a (3, 3) SE(2) matrix or a (4, 4) transform, got shape {M.shape}"
        )
    return M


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


def pose_error(T_est: ArrayLike, T_true: ArrayLike) -> tuple[float, float]:
    """(translation error in m, absolute wrapped rotation error in degrees) of two ``(3, 3)``
    SE(2) matrices (``(4, 4)`` transforms are projected onto the ground plane first)."""
    E, G = _planar(T_est, "T_est"), _planar(T_true, "T_true")
    dt = float(np.linalg.norm(E[:2, 2] - G[:2, 2]))
    dyaw = wrap_angle(np.arctan2(E[1, 0], E[0, 0]) - np.arctan2(G[1, 0], G[0, 0]))
    return dt, float(abs(np.degrees(dyaw)))


@dataclass(frozen=True)
class PairOutcome:
    """One evaluated pair: what the method said and how it compares with the truth."""

    n_common: int
    accepted: bool
    translation_error_m: float
    rotation_error_deg: float
    time_ms: float
    reason: str = ""

    @property
    def solvable(self) -> bool:
        return self.n_common >= 3

    @property
    def correct(self) -> bool:
        """Accepted, solvable and within ``CORRECT_TRANSLATION_M`` of the truth."""
        return (self.accepted and self.solvable
                and self.translation_error_m <= CORRECT_TRANSLATION_M)

    @property
    def false_accept(self) -> bool:
        """Accepted and wrong by more than ``CORRECT_TRANSLATION_M``, or accepted although the
        pair is not solvable (DESIGN.md section 5: that is a false accept too)."""
        return self.accepted and not self.correct


@dataclass(frozen=True)
class SpatialSummary:
    """DESIGN.md section 5 spatial metrics over a set of pairs.

    ``recall`` (higher is better) = correct / solvable; ``error_rate`` (lower is better) =
    (false accepts on solvable + rejected solvable) / solvable; ``false_accept_rate`` = false
    accepts over all pairs, unsolvable ones included (lower is better). Errors are over correct
    pairs; times over all pairs.
    """

    n_pairs: int
    n_solvable: int
    n_correct: int
    n_false_accepts: int
    n_false_accepts_solvable: int
    n_rejected_solvable: int
    recall: float
    error_rate: float
    false_accept_rate: float
    rotation_error_deg_mean: float
    rotation_error_deg_median: float
    translation_error_m_mean: float
    translation_error_m_median: float
    time_ms_median: float
    time_ms_p95: float


def summarize_spatial(outcomes: Sequence[PairOutcome]) -> SpatialSummary:
    """Aggregate pair outcomes into the section-5 table row."""
    n = len(outcomes)
    solvable = [o for o in outcomes if o.solvable]
    correct = [o for o in outcomes if o.correct]
    fa = sum(o.false_accept for o in outcomes)
    fa_solv = sum(o.false_accept for o in solvable)
    rej_solv = sum(not o.accepted for o in solvable)
    ns = len(solvable)
    rot = np.array([o.rotation_error_deg for o in correct])
    tra = np.array([o.translation_error_m for o in correct])
    times = np.array([o.time_ms for o in outcomes])

    def stat(f, x):
        return float(f(x)) if len(x) else float("nan")

    return SpatialSummary(
        n_pairs=n,
        n_solvable=ns,
        n_correct=len(correct),
        n_false_accepts=int(fa),
        n_false_accepts_solvable=int(fa_solv),
        n_rejected_solvable=int(rej_solv),
        recall=sum(o.correct for o in solvable) / ns if ns else float("nan"),
        error_rate=(fa_solv + rej_solv) / ns if ns else float("nan"),
        false_accept_rate=fa / n if n else float("nan"),
        rotation_error_deg_mean=stat(np.mean, rot),
        rotation_error_deg_median=stat(np.median, rot),
        translation_error_m_mean=stat(np.mean, tra),
        translation_error_m_median=stat(np.median, tra),
        time_ms_median=stat(np.median, times),
        time_ms_p95=stat(lambda x: np.percentile(x, 95), times),
    )
