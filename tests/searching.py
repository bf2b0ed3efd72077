"""The production search, as the MASS tests call it (tests/ is on sys.path)."""

from __future__ import annotations

from freealign.align import AlignConfig, rank_hypotheses
from freealign.mass import MassConfig, search


def hypotheses_of(ga, gb, ok, cfg: MassConfig):
    """The production search (MASS, candidates ranked by evidence, the best finished) under
    ``cfg``'s tolerances; [] when it finds nothing."""
    align_cfg = AlignConfig(distance_tolerance_m=cfg.distance_tolerance_m,
                            heading_tolerance_deg=cfg.heading_tolerance_deg, mass=cfg)
    ranked = rank_hypotheses(ga, gb, ok, align_cfg)
    return [] if ranked is None else ranked.hypotheses


def every_finished(ga, gb, ok, cfg: MassConfig):
    """Every candidate MASS grew, through its consistency pass."""
    grown = search(ga, gb, ok, cfg)
    return [] if grown is None else [grown.finish(k) for k in range(len(grown.candidates.partner))]
