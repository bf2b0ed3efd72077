"""Acceptance: the safety gate between a found alignment and a caller who will fuse with it.

The search always finds *something*; this module decides whether it may be trusted. Evidence,
computed under the estimated transform after re-association:

* ``n_matches``: size of the associated common subgraph;
* ``rmse_m``: inlier root mean square residual of the matched centres;
* ``heading_residual_deg``: median wrapped (mod 180 deg) heading disagreement of matched boxes
  whose headings are reliable;
* ``n_conflicts``: unmatched box pairs closer than ``conflict_radius_m``: two different objects
  that would overlap in the fused view (a wrong alignment creates them, a right one does not);
* ``log_likelihood_ratio``: the sum over matched pairs of log p(pair | same object) /
  p(pair | chance coincidence) from the position residual, the heading residual and the size
  difference (nats, higher is better), each term clipped below at ``min_match_llr``;
* ``margin``: ``log_likelihood_ratio`` minus that of the best hypothesis whose transform is
  *different* (an ambiguous layout, e.g. a repeated pattern or a mirror image, has a small margin).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from freealign._validation import check_positive

__all__ = ["AcceptanceConfig", "Evidence", "judge", "match_log_likelihood_ratio"]


@dataclass(frozen=True, kw_only=True)
class AcceptanceConfig:
    """Thresholds and noise models of the acceptance test (tuned on ``shared/data/v2xsim``).

    Attributes:
        min_matches: fewest associated common objects.
        max_rmse_m: largest inlier RMSE (m).
        max_heading_residual_deg: largest median heading disagreement (deg, modulo 180).
        max_conflicts: most unmatched overlapping boxes tolerated, plus
            ``max_conflicts_per_match`` for every matched pair.
        conflict_radius_m: two unmatched boxes closer than this (m) conflict.
        min_log_likelihood_ratio: smallest total evidence (nats), plus
            ``look_elsewhere_nats`` times log(n m): the more node pairs there are, the more
            chance coincidences the search could have found.
        min_margin: smallest lead in evidence (nats) over the best different transform.
        position_sigma_m: per-axis spread of a true match's centre residual (m).
        heading_sigma_deg: spread of a true match's heading residual (deg).
        size_difference_true_m, size_difference_chance_m: mean of |dl| + |dw| + |dh| (m) for
            the same object seen twice, and for two unrelated objects.
        min_match_llr: each pair's evidence is clipped below at this (nats), so that one
            outlier does not veto an otherwise strong match.
        different_translation_m: two transforms differ when they move the matched objects'
            centroid apart by more than this (m) ...
        different_rotation_deg: ... or differ in rotation by more than this (deg).
    """

    min_matches: int = 3
    max_rmse_m: float = 0.5
    max_heading_residual_deg: float = 6.0
    max_conflicts: int = 2
    max_conflicts_per_match: float = 0.5
    conflict_radius_m: float = 1.5
    min_log_likelihood_ratio: float = 8.0
    look_elsewhere_nats: float = 3.0
    min_margin: float = 8.0
    position_sigma_m: float = 0.2
    heading_sigma_deg: float = 3.0
    size_difference_true_m: float = 0.3
    size_difference_chance_m: float = 1.3
    min_match_llr: float = -3.0
    different_translation_m: float = 2.0
    different_rotation_deg: float = 5.0

    def __post_init__(self) -> None:
        if self.min_matches < 3:
            raise ValueError(
                f"min_matches: expected >= 3 (two points fix any rigid fit), got {self.min_matches}"
            )
        for name in ("max_rmse_m", "max_heading_residual_deg", "conflict_radius_m",
                     "position_sigma_m", "heading_sigma_deg", "size_difference_true_m",
                     "size_difference_chance_m", "different_translation_m",
                     "different_rotation_deg"):
            check_positive(name, getattr(self, name))
        for name in ("min_log_likelihood_ratio", "look_elsewhere_nats", "min_margin",
                     "min_match_llr", "max_conflicts_per_match"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"{name}: expected a finite number, got {getattr(self, name)}")
        if self.max_conflicts < 0:
            raise ValueError(f"max_conflicts: expected >= 0, got {self.max_conflicts}")


def match_log_likelihood_ratio(
    residual_m: NDArray[np.float64], heading_residual_rad: NDArray[np.float64],
    size_difference_m: NDArray[np.float64], gate_m: float, cfg: AcceptanceConfig,
) -> NDArray[np.float64]:
    """Per matched pair ``(K,)``: log p(observations | same object) / p(... | coincidence), nats.

    Args:
        residual_m: ``(K,)`` centre distance under the estimate (m); a true match is a 2D
            Gaussian of per-axis ``position_sigma_m``, a coincidence uniform over the gate disk.
        heading_residual_rad: ``(K,)`` heading disagreement modulo pi (rad), NaN where a heading
            is not reliable (no heading term); true: half-normal, coincidence: uniform on
            [0, pi/2).
        size_difference_m: ``(K,)`` |dl| + |dw| + |dh| (m); exponential under both hypotheses.
        gate_m: the association gate (m).
    """
    s2 = cfg.position_sigma_m**2
    llr = np.log(gate_m**2 / (2.0 * s2)) - residual_m**2 / (2.0 * s2)
    sh = np.radians(cfg.heading_sigma_deg)
    head = np.log(np.pi / (np.sqrt(2.0 * np.pi) * sh)) - heading_residual_rad**2 / (2.0 * sh**2)
    llr = llr + np.where(np.isnan(heading_residual_rad), 0.0, head)
    t, c = cfg.size_difference_true_m, cfg.size_difference_chance_m
    llr = llr + np.log(c / t) - size_difference_m * (1.0 / t - 1.0 / c)
    return np.maximum(llr, cfg.min_match_llr)


@dataclass(frozen=True)
class Evidence:
    """What the acceptance test looked at (see the module docstring for each field)."""

    n_matches: int
    rmse_m: float
    heading_residual_deg: float
    n_conflicts: int
    log_likelihood_ratio: float
    margin: float
    n_candidate_pairs: int


def judge(evidence: Evidence, cfg: AcceptanceConfig) -> str:
    """``"ok"``, or the name of the first test that failed, with its numbers."""
    e = evidence
    if e.n_matches < cfg.min_matches:
        return f"too_few_matches: {e.n_matches} < {cfg.min_matches}"
    if e.rmse_m > cfg.max_rmse_m:
        return f"high_residual: rmse {e.rmse_m:.3f} m > {cfg.max_rmse_m} m"
    if e.heading_residual_deg > cfg.max_heading_residual_deg:
        return (f"inconsistent_headings: {e.heading_residual_deg:.1f} deg > "
                f"{cfg.max_heading_residual_deg} deg")
    max_conflicts = cfg.max_conflicts + cfg.max_conflicts_per_match * e.n_matches
    if e.n_conflicts > max_conflicts:
        return f"conflicting_boxes: {e.n_conflicts} > {max_conflicts:g}"
    need = cfg.min_log_likelihood_ratio + cfg.look_elsewhere_nats * np.log(
        max(e.n_candidate_pairs, 1))
    if e.log_likelihood_ratio < need:
        return f"weak_evidence: {e.log_likelihood_ratio:.1f} nats < {need:.1f}"
    if e.margin < cfg.min_margin:
        return f"ambiguous: margin {e.margin:.1f} nats < {cfg.min_margin} over a different transform"
    return "ok"
