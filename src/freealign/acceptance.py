"""Acceptance: the safety gate between a found alignment and a caller who will fuse with it.

The search always finds *something*; this module decides whether it may be trusted. Evidence,
computed under the estimated transform after re-association:

* ``n_matches``: size of the associated common subgraph;
* ``rmse_m``: inlier root mean square residual of the matched centres;
* ``heading_residual_deg``: median wrapped (mod 180 deg) heading disagreement of matched boxes
  whose headings are reliable;
* ``n_conflicts``: unmatched box pairs closer than ``conflict_radius_m``: two different objects
  that would overlap in the fused view (a wrong alignment creates them, a right one does not);
* ``margin``: ``n_matches`` minus the size of the best hypothesis whose transform is *different*
  (an ambiguous layout, e.g. a repeated pattern or a mirror image, has a small margin).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["AcceptanceConfig", "Evidence", "judge"]


@dataclass(frozen=True, kw_only=True)
class AcceptanceConfig:
    """Thresholds of the acceptance test (tuned on ``shared/data/v2xsim``, see the README).

    Attributes:
        min_matches: fewest associated common objects.
        max_rmse_m: largest inlier RMSE (m).
        max_heading_residual_deg: largest median heading disagreement (deg, modulo 180).
        max_conflicts: most unmatched overlapping pairs tolerated.
        conflict_radius_m: two unmatched boxes closer than this (m) conflict.
        min_margin: smallest lead, in matched objects, over the best different transform.
        min_margin_small: the lead required when at most ``small_subgraph`` objects match.
        small_subgraph: the size at or below which ``min_margin_small`` applies.
        different_translation_m: two transforms differ when they move the matched objects'
            centroid apart by more than this (m) ...
        different_rotation_deg: ... or differ in rotation by more than this (deg).
    """

    min_matches: int = 3
    max_rmse_m: float = 0.5
    max_heading_residual_deg: float = 10.0
    max_conflicts: int = 0
    conflict_radius_m: float = 2.0
    min_margin: int = 1
    min_margin_small: int = 2
    small_subgraph: int = 4
    different_translation_m: float = 2.0
    different_rotation_deg: float = 5.0

    def __post_init__(self) -> None:
        if self.min_matches < 3:
            raise ValueError(
                f"min_matches: expected >= 3 (two points fix any rigid fit), got {self.min_matches}"
            )
        for name in ("max_rmse_m", "max_heading_residual_deg", "conflict_radius_m",
                     "different_translation_m", "different_rotation_deg"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)}")
        if self.max_conflicts < 0 or self.min_margin < 0 or self.min_margin_small < 0:
            raise ValueError("max_conflicts, min_margin and min_margin_small must be >= 0")


@dataclass(frozen=True)
class Evidence:
    """What the acceptance test looked at (see the module docstring for each field)."""

    n_matches: int
    rmse_m: float
    heading_residual_deg: float
    n_conflicts: int
    margin: int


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
    if e.n_conflicts > cfg.max_conflicts:
        return f"conflicting_boxes: {e.n_conflicts} > {cfg.max_conflicts}"
    need = cfg.min_margin_small if e.n_matches <= cfg.small_subgraph else cfg.min_margin
    if e.margin < need:
        return f"ambiguous: margin {e.margin} < {need} over a different transform"
    return "ok"
