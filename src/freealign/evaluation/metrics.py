"""Evaluation metrics, exactly as docs/design.md section 5 defines them."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "CORRECT_TRANSLATION_M",
    "PairOutcome",
    "SpatialSummary",
    "summarize_spatial",
]

CORRECT_TRANSLATION_M = 3.0
"""An accepted alignment is correct when its translation error is at most this (m)."""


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
        pair is not solvable (docs/design.md section 5: that is a false accept too)."""
        return self.accepted and not self.correct


@dataclass(frozen=True)
class SpatialSummary:
    """docs/design.md section 5 spatial metrics over a set of pairs.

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
