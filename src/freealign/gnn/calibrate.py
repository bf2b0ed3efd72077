"""Threshold calibration and the downstream validation metric of the edge-feature test.

* :func:`edge_distances`: feature distances of corresponding edges (positives) and of the
  non-corresponding edges whose lengths agree within the MASS tolerance (the negatives that
  distances alone let through);
* :func:`calibrate_threshold`: the threshold that keeps a given share of positives;
* :func:`downstream`: recall and false accepts of :func:`freealign.align.align_graphs` over
  pairs (docs/design.md section 5), the metric training selects on.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from freealign.align import AlignConfig, align_graphs
from freealign.evaluation.metrics import CORRECT_TRANSLATION_M
from freealign.geometry import pose_error
from freealign.gnn.data import TrainingPair
from freealign.mass import EdgeFeatureTest

__all__ = ["Downstream", "calibrate_threshold", "downstream", "edge_distances"]


def edge_distances(test: EdgeFeatureTest, pairs: Sequence[TrainingPair], *,
                   distance_tolerance_m: float = 0.6, max_negatives_per_pair: int = 2000,
                   rng: int = 0) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(positive, negative)`` feature distances over ``pairs``: every corresponding edge
    pair, and up to ``max_negatives_per_pair`` (drawn at random) non-corresponding edge pairs
    whose lengths differ by at most ``distance_tolerance_m`` (m)."""
    gen = np.random.default_rng(rng)
    pos, neg = [], []
    for p in pairs:
        Wa, Wb = test.edge_features(p.ego), test.edge_features(p.collab)
        m = p.matches
        if len(m) >= 2:
            a, b = np.triu_indices(len(m), k=1)
            pos.append(np.linalg.norm(Wa[m[a, 0], m[b, 0]] - Wb[m[a, 1], m[b, 1]], axis=-1))
        ia, ua = np.triu_indices(p.ego.n_nodes, k=1)
        jb, vb = np.triu_indices(p.collab.n_nodes, k=1)
        close = np.abs(p.ego.distance[ia, ua][:, None] - p.collab.distance[jb, vb][None]
                       ) <= distance_tolerance_m
        partner = np.full(p.ego.n_nodes, -1)
        partner[m[:, 0]] = m[:, 1]
        same = ((partner[ia][:, None] == jb[None]) & (partner[ua][:, None] == vb[None])) | (
            (partner[ia][:, None] == vb[None]) & (partner[ua][:, None] == jb[None]))
        r, c = np.nonzero(close & ~same)
        if len(r) > max_negatives_per_pair:
            keep = gen.choice(len(r), size=max_negatives_per_pair, replace=False)
            r, c = r[keep], c[keep]
        neg.append(np.linalg.norm(Wa[ia[r], ua[r]] - Wb[jb[c], vb[c]], axis=-1))
    cat = lambda xs: np.concatenate(xs).astype(np.float64) if xs else np.zeros(0)
    return cat(pos), cat(neg)


def calibrate_threshold(positive: NDArray[np.float64], keep: float) -> float:
    """The ``keep`` quantile of the positive feature distances: the threshold under which
    that share of corresponding edges agrees.

    Raises:
        ValueError: ``keep`` outside (0, 1] or no positives.
    """
    if not 0.0 < keep <= 1.0:
        raise ValueError(f"keep: expected a share in (0, 1], got {keep}")
    if len(positive) == 0:
        raise ValueError("positive: expected at least one positive distance, got none")
    return float(np.quantile(positive, keep))


@dataclass(frozen=True)
class Downstream:
    """Outcome of :func:`downstream` (docs/design.md section 5 definitions).

    Attributes:
        n_pairs, n_solvable: pairs, and those with at least 3 true correspondences.
        n_correct: accepted solvable pairs with translation error <= 3 m.
        n_false_accepts: accepted pairs with a larger error or fewer than 3 correspondences.
    """

    n_pairs: int
    n_solvable: int
    n_correct: int
    n_false_accepts: int

    @property
    def recall(self) -> float:
        return self.n_correct / self.n_solvable if self.n_solvable else float("nan")

    def score(self, false_accept_cost: float = 10.0) -> float:
        """Correct pairs minus ``false_accept_cost`` per false accept (higher is better)."""
        return self.n_correct - false_accept_cost * self.n_false_accepts


def downstream(pairs: Sequence[TrainingPair], config: AlignConfig,
               test: EdgeFeatureTest | None) -> Downstream:
    """Align every pair with ``config`` and the feature test ``test`` (None: off)."""
    cfg = replace(config, mass=replace(config.mass, feature_test=test))
    n_correct = n_fa = n_solvable = 0
    for p in pairs:
        solvable = p.n_common >= 3
        n_solvable += solvable
        res = align_graphs(p.ego.distinct(cfg.duplicate_fraction),
                           p.collab.distinct(cfg.duplicate_fraction), cfg)
        if not res.success:
            continue
        dt, _ = pose_error(res.transform, p.T_true)
        if solvable and dt <= CORRECT_TRANSLATION_M:
            n_correct += 1
        else:
            n_fa += 1
    return Downstream(len(pairs), n_solvable, n_correct, n_fa)
