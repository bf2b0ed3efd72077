"""The public aligner: ``align()`` recovers ``T_ego_from_collab`` from two agents' boxes."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import check_positive
from freealign.acceptance import AcceptanceConfig, Evidence, judge
from freealign.graph import SalientGraph, build_graph, half_turn_distance, wrap_half_turn
from freealign.mass import (
    Candidates,
    MassConfig,
    anchor_ranking,
    expand,
    finish,
    node_compatibility,
    select,
)
from freealign.pose import FitMethod, fit_rigid
from freealign.prior import PriorCheck, PriorCheckConfig, as_prior, check_prior
from freealign.scoring import PairTables, matches_from_partner, partner_from_matches

__all__ = [
    "AlignConfig",
    "AlignResult",
    "align",
    "align_graphs",
    "check_config",
    "evidence_under",
    "prior_gate",
]


@dataclass(frozen=True, kw_only=True)
class AlignConfig:
    """Configuration of :func:`align`. Thresholds in metres derive from ``centre_noise_m``.

    Attributes:
        centre_noise_m: expected per-axis standard deviation of a detected box centre (m). The
            edge tolerance of MASS is ``6 * centre_noise_m`` (a difference of two noisy distances
            has about twice one centre's noise; three standard deviations of it).
        distance_tolerance_m: overrides the derived edge tolerance (m).
        association_gate_m: re-association gate under the estimated transform (m); default
            ``max(1.0, 10 * centre_noise_m)``.
        heading_tolerance_deg: heading tolerance (deg, modulo 180) for elongated boxes; None
            ignores headings everywhere (distance-only search).
        max_size_ratio: boxes whose length or width differ by more than this factor never match;
            None disables the test.
        fit_method: ``"kabsch"`` (weighted least squares), ``"ransac"`` or ``"lmeds"``.
        max_refinements: re-association / refit rounds after the first fit.
        max_candidates: at most this many of the subgraphs MASS grew, the largest first, are
            scored by their evidence (bounds the batched scoring's time and memory).
        max_boxes: more boxes than this per agent raise ``ValueError`` (bounds time and memory).
        mass: search parameters; its ``distance_tolerance_m`` and ``heading_tolerance_deg`` are
            replaced by the values above.
        acceptance: the safety thresholds.
        prior_check: thresholds of the verdict on a reported pose (``align(..., prior=)``).
        prior_gate_m: with a reported pose (``align(..., prior=)``), search first among the
            node pairs that the prior maps within this distance of each other (m): far fewer
            first anchors and candidates, so much faster. What that gated search accepts has
            passed every acceptance test among the candidates it saw; when it accepts nothing
            (a wrong or spoofed prior), the full search runs as without a prior (unless
            ``prior_fallback`` is False). None (the default): the prior is only checked,
            never used to search. Set it to a few sigma of the prior's error at the range of
            the boxes (translation plus range times the rotation error in rad). Only for an
            authenticated prior: the gated search measures its margin among the candidates
            inside the gate, so a pose an attacker picks to land on a coincidence of the two
            views can be accepted (``benchmarks/results/adversarial.md``: 100 of 1000 such
            spoofs on V2X-Sim with a 5 m gate, none without the gate).
        prior_fallback: with ``prior_gate_m``, whether a gated search that accepts nothing is
            followed by the full search (True) or the message is rejected (False: faster, but
            a spoofed prior then makes the collaborator unusable instead of being caught).
    """

    centre_noise_m: float = 0.1
    distance_tolerance_m: float | None = None
    association_gate_m: float | None = None
    heading_tolerance_deg: float | None = 12.0
    max_size_ratio: float | None = 2.0
    fit_method: FitMethod = "kabsch"
    max_refinements: int = 3
    max_candidates: int = 128
    max_boxes: int = 512
    mass: MassConfig = field(default_factory=MassConfig)
    acceptance: AcceptanceConfig = field(default_factory=AcceptanceConfig)
    prior_check: PriorCheckConfig = field(default_factory=PriorCheckConfig)
    prior_gate_m: float | None = None
    prior_fallback: bool = True

    def __post_init__(self) -> None:
        check_positive("centre_noise_m", self.centre_noise_m)
        check_positive("prior_gate_m", self.prior_gate_m, optional=True)
        check_positive("distance_tolerance_m", self.distance_tolerance_m, optional=True)
        check_positive("association_gate_m", self.association_gate_m, optional=True)
        check_positive("heading_tolerance_deg", self.heading_tolerance_deg, optional=True,
                       upper=90.0)
        check_positive("max_size_ratio", self.max_size_ratio, optional=True)
        if self.max_size_ratio is not None and self.max_size_ratio < 1.0:
            raise ValueError(f"max_size_ratio: expected None or >= 1, got {self.max_size_ratio}")
        if self.max_boxes < 3:
            raise ValueError(f"max_boxes: expected >= 3, got {self.max_boxes}")
        if self.max_candidates < 1:
            raise ValueError(f"max_candidates: expected >= 1, got {self.max_candidates}")
        if self.max_refinements < 0:
            raise ValueError(f"max_refinements: expected >= 0, got {self.max_refinements}")
        if self.fit_method not in ("kabsch", "ransac", "lmeds"):
            raise ValueError(
                f"fit_method: expected 'kabsch', 'ransac' or 'lmeds', got {self.fit_method!r}"
            )

    @property
    def edge_tolerance_m(self) -> float:
        """The MASS edge tolerance in use (m)."""
        if self.distance_tolerance_m is not None:
            return self.distance_tolerance_m
        return 6.0 * self.centre_noise_m

    @property
    def gate_m(self) -> float:
        """The re-association gate in use (m)."""
        if self.association_gate_m is not None:
            return self.association_gate_m
        return max(1.0, 10.0 * self.centre_noise_m)

    def mass_config(self) -> MassConfig:
        """The search configuration with this config's tolerances."""
        return replace(self.mass, distance_tolerance_m=self.edge_tolerance_m,
                       heading_tolerance_deg=self.heading_tolerance_deg)


@dataclass(frozen=True)
class AlignResult:
    """The outcome of :func:`align`.

    Attributes:
        success: True when the alignment passed every acceptance test and may be trusted.
        transform: ``(3, 3)`` SE(2) ``T_ego_from_collab``; the identity when ``success`` is False.
        matches: ``(K, 2)`` int (ego index, collaborator index) of the common subgraph, after
            re-association under the estimate (kept, for diagnosis, when rejected).
        score: MASS discrepancy eps of the chosen subgraph; lower is better (inf if none).
        reason: ``"ok"``, or which test failed and why.
        evidence: the numbers the acceptance test looked at (None when it never ran).
        estimate: the ``(3, 3)`` transform that was estimated, also when rejected (identity if
            none); use ``transform`` for anything that fuses.
        prior_check: the verdict on the reported pose passed as ``prior`` (None without one).
        prior_gated: True when the result came from the prior-gated search
            (``AlignConfig.prior_gate_m``), False when from the full search.
    """

    success: bool
    transform: NDArray[np.float64]
    matches: NDArray[np.int64]
    score: float
    reason: str
    evidence: Evidence | None = None
    estimate: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))
    prior_check: PriorCheck | None = None
    prior_gated: bool = False

    @property
    def n_matches(self) -> int:
        return int(self.matches.shape[0])


def _rejected(reason: str, matches: NDArray | None = None, score: float = float("inf"),
              evidence: Evidence | None = None, estimate: NDArray | None = None) -> AlignResult:
    return AlignResult(
        success=False,
        transform=np.eye(3),
        matches=np.zeros((0, 2), dtype=np.int64) if matches is None else matches,
        score=score,
        reason=reason,
        evidence=evidence,
        estimate=np.eye(3) if estimate is None else estimate,
    )


class _Scene:
    """Both graphs, their pair tables, and the pose stage on top of them."""

    def __init__(self, ga: SalientGraph, gb: SalientGraph, node_ok: NDArray[np.bool_],
                 cfg: AlignConfig):
        self.ga, self.gb, self.cfg = ga, gb, cfg
        self.tables = PairTables(ga, gb, node_ok, gate_m=cfg.gate_m,
                                 heading_tolerance_deg=cfg.heading_tolerance_deg,
                                 acceptance=cfg.acceptance)

    def associate(self, T: NDArray) -> NDArray[np.int64]:
        """``(r, 2)`` matches under one transform (see :meth:`PairTables.associate`)."""
        return matches_from_partner(self.tables.associate(T[None])[0])

    def log_likelihood_ratio(self, T: NDArray, matches: NDArray[np.int64]) -> float:
        partner = partner_from_matches(matches, self.ga.n_nodes)
        return float(self.tables.log_likelihood_ratio(T[None], partner)[0])

    def fit(self, matches: NDArray[np.int64]):
        src = self.gb.centres[matches[:, 1]]
        dst = self.ga.centres[matches[:, 0]]
        method = self.cfg.fit_method if len(matches) >= 3 else "kabsch"
        return fit_rigid(src, dst, method=method, inlier_threshold_m=self.cfg.gate_m,
                         check_inputs=False)

    def refine(self, matches: NDArray[np.int64]):
        """Fit, then re-associate all boxes under the estimate and refit, until stable."""
        fit = self.fit(matches)
        fit_matches = matches[fit.inliers]
        for _ in range(self.cfg.max_refinements):
            new = self.associate(fit.transform)
            if len(new) < 2:
                break
            same = np.array_equal(new, fit_matches[np.argsort(fit_matches[:, 0])])
            fit = self.fit(new)
            fit_matches = new[fit.inliers]
            if same:
                break
        return fit, fit_matches

    def evidence(self, T: NDArray, matches: NDArray[np.int64], rmse: float, llr: float,
                 margin: float) -> Evidence:
        u, v = matches[:, 0], matches[:, 1]
        rel = self.tables.pair_reliable[u, v]
        if rel.any():
            theta = np.arctan2(T[1, 0], T[0, 0])
            res = half_turn_distance(self.tables.yaw_diff[u[rel], v[rel]], wrap_half_turn(theta))
            heading = float(np.degrees(np.median(res)))
        else:
            heading = 0.0
        partner = partner_from_matches(matches, self.ga.n_nodes)
        unexplained = int(self.tables.n_unexplained(T[None], partner)[0])
        return Evidence(n_matches=len(matches), rmse_m=rmse, heading_residual_deg=heading,
                        n_unexplained=unexplained, log_likelihood_ratio=llr, margin=margin)


def _differs(Ts: NDArray, T: NDArray, centroid: NDArray, cfg: AcceptanceConfig
             ) -> NDArray[np.bool_]:
    """``(K,)``: whether each of ``Ts`` ``(K, 3, 3)`` moves ``centroid`` (m) away from where
    ``T`` puts it, or rotates differently, beyond the limits."""
    shift = np.einsum("kij,j->ki", Ts[:, :2, :2] - T[:2, :2], centroid) + Ts[:, :2, 2] - T[:2, 2]
    cos = np.clip(Ts[:, 0, 0] * T[0, 0] + Ts[:, 1, 0] * T[1, 0], -1.0, 1.0)
    return ((shift**2).sum(axis=1) > cfg.different_translation_m**2) | (
        np.degrees(np.arccos(cos)) > cfg.different_rotation_deg)


def align(
    ego_boxes: ArrayLike,
    collab_boxes: ArrayLike,
    *,
    ego_scores: ArrayLike | None = None,
    collab_scores: ArrayLike | None = None,
    ego_labels: ArrayLike | None = None,
    collab_labels: ArrayLike | None = None,
    config: AlignConfig | None = None,
    prior: ArrayLike | None = None,
) -> AlignResult:
    """Align a collaborator's detections to the ego's: estimate ``T_ego_from_collab``.

    Args:
        ego_boxes: ``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` in the ego's frame (m, rad).
        collab_boxes: ``(M, 7)`` in the collaborator's frame.
        ego_scores, collab_scores: optional ``(N,)`` / ``(M,)`` confidences (kept in the graph).
        ego_labels, collab_labels: optional ``(N,)`` / ``(M,)`` integer classes; when both are
            given, boxes of different classes never match.
        config: :class:`AlignConfig`; the defaults are tuned on V2X-Sim detections.
        prior: an optional reported ``T_ego_from_collab`` (``(3, 3)`` or ``(4, 4)``, e.g. from
            GNSS). The result's ``prior_check`` says whether it is consistent with the
            estimate, unreliable, or looks attacked. It is never trusted: by default it is
            only checked; with ``config.prior_gate_m`` it narrows a first, fast search, and
            the full search runs whenever that one accepts nothing.

    Returns:
        :class:`AlignResult`. ``success=False`` with a ``reason`` when no alignment can be
        trusted (fewer than 3 boxes on a side, no common subgraph, or a failed acceptance test).

    Raises:
        ValueError: boxes not ``(N, 7)``, NaN/inf, non-positive sizes, more than
            ``config.max_boxes`` boxes, or scores / labels of the wrong length.
    """
    cfg = check_config(config)
    reported = None if prior is None else as_prior(prior)
    ga = build_graph(ego_boxes, scores=ego_scores, labels=ego_labels, max_boxes=cfg.max_boxes,
                     name="ego_boxes")
    gb = build_graph(collab_boxes, scores=collab_scores, labels=collab_labels,
                     max_boxes=cfg.max_boxes, name="collab_boxes")
    result = align_graphs(ga, gb, cfg, prior=reported)
    if reported is None:
        return result
    return replace(result, prior_check=check_prior(result.success, result.transform, reported,
                                                   cfg.prior_check))


def check_config(config: AlignConfig | None) -> AlignConfig:
    """``config``, or the default configuration when None; ``ValueError`` for anything else."""
    cfg = config if config is not None else AlignConfig()
    if not isinstance(cfg, AlignConfig):
        raise ValueError(f"config: expected AlignConfig or None, got {type(cfg).__name__}")  # noqa: TRY004 (docs/design.md: bad input is ValueError)
    return cfg


def align_graphs(ga: SalientGraph, gb: SalientGraph, cfg: AlignConfig,
                 prior: NDArray[np.float64] | None = None) -> AlignResult:
    """:func:`align` on graphs already built (each agent's graph can be built once and reused
    for many alignments: a streaming ego keeps its frames' graphs). ``prior``: a ``(3, 3)``
    reported ``T_ego_from_collab``, used only with ``cfg.prior_gate_m`` (the gated search);
    the caller checks it (:func:`freealign.prior.check_prior`)."""
    if ga.n_nodes < 3 or gb.n_nodes < 3:
        return _rejected(f"too_few_boxes: ego has {ga.n_nodes}, collaborator {gb.n_nodes}; "
                         "need at least 3 each")
    node_ok = node_compatibility(ga, gb, max_size_ratio=cfg.max_size_ratio)
    mass_cfg = cfg.mass_config()
    # one anchor ranking serves every search below (it does not depend on the allowed pairs)
    ranking = anchor_ranking(ga, gb, mass_cfg)
    if prior is not None and cfg.prior_gate_m is not None:
        gated = node_ok & prior_gate(ga, gb, prior, cfg.prior_gate_m)
        result = _search(ga, gb, gated, cfg, ranking)
        if result.success or not cfg.prior_fallback:
            return replace(result, prior_gated=True)
    return _search(ga, gb, node_ok, cfg, ranking)


def prior_gate(ga: SalientGraph, gb: SalientGraph, T_prior: NDArray, gate_m: float
               ) -> NDArray[np.bool_]:
    """``(n, m)``: node pairs (ego i, collaborator j) that ``T_prior`` (``T_ego_from_collab``,
    ``(3, 3)``) maps within ``gate_m`` (m) of each other."""
    moved = gb.centres @ T_prior[:2, :2].T + T_prior[:2, 2]
    d2 = ((ga.centres[:, None, :] - moved[None, :, :]) ** 2).sum(axis=-1)
    return d2 <= gate_m**2


def _search(ga: SalientGraph, gb: SalientGraph, node_ok: NDArray[np.bool_], cfg: AlignConfig,
            ranking: NDArray[np.float32]) -> AlignResult:
    """MASS over the node pairs ``node_ok`` allows, then :func:`_decide`."""
    mass_cfg = cfg.mass_config()
    grown = expand(ga, gb, node_ok, mass_cfg, ranking)
    if grown is None or not (grown[0].size >= 2).any():
        return _rejected("no_common_subgraph: no two node pairs agree")
    rivals = None
    if mass_cfg.feature_test is not None:
        # the learned-feature test prunes candidates: the margin is measured against the
        # candidates grown without it too, so that pruning cannot hide a rival
        plain = expand(ga, gb, node_ok, replace(mass_cfg, feature_test=None), ranking)
        rivals = None if plain is None else plain[0]
    return _decide(_Scene(ga, gb, node_ok, cfg), *grown, cfg, rivals)


def evidence_under(ga: SalientGraph, gb: SalientGraph, T_init: ArrayLike, cfg: AlignConfig
                   ) -> tuple[NDArray[np.float64], NDArray[np.int64], float]:
    """Re-associate and refine from a known ``(3, 3)`` ``T_ego_from_collab`` (no search): the
    refined transform, the matches and their evidence (nats, higher is better)."""
    node_ok = node_compatibility(ga, gb, max_size_ratio=cfg.max_size_ratio)
    scene = _Scene(ga, gb, node_ok, cfg)
    T = np.asarray(T_init, dtype=np.float64)
    matches = scene.associate(T)
    if len(matches) >= 2:
        fit, matches = scene.refine(matches)
        T = fit.transform
    return T, matches, scene.log_likelihood_ratio(T, matches)


def _decide(scene: _Scene, candidates: Candidates, batch, cfg: AlignConfig,
            rival_candidates: Candidates | None = None) -> AlignResult:
    """Rank every MASS candidate by its evidence, finish the best, refine, judge; the margin is
    also measured against ``rival_candidates`` when given."""
    tables = scene.tables
    candidates = candidates.unique().largest(cfg.max_candidates)
    T_all = tables.transforms(candidates.partner)
    llr_all = tables.log_likelihood_ratio(T_all, tables.associate(T_all))
    llr_all = np.where(candidates.size >= 2, llr_all, -np.inf)
    chosen = select(llr_all, candidates, cfg.mass.max_hypotheses)
    hypotheses = [finish(candidates, k, batch) for k in chosen]
    hypotheses = [h for h in hypotheses if h.size >= 2]
    if not hypotheses:
        return _rejected("no_common_subgraph: no subgraph survives the consistency pass")
    partner = np.concatenate([partner_from_matches(h.matches, scene.ga.n_nodes)
                              for h in hypotheses])
    T_h = tables.transforms(partner)
    llr_h = tables.log_likelihood_ratio(T_h, tables.associate(T_h))
    scores = np.array([h.score for h in hypotheses])
    best = int(np.lexsort((scores, -llr_h))[0])
    fit, matches = scene.refine(hypotheses[best].matches)
    T = fit.transform
    score = hypotheses[best].score
    if len(matches) < 2:
        return _rejected("no_common_subgraph: the best subgraph does not survive the fit",
                         score=score, estimate=T)
    best_llr = scene.log_likelihood_ratio(T, matches)
    centroid = scene.gb.centres[matches[:, 1]].mean(axis=0)
    rivals = [llr_all[_differs(T_all, T, centroid, cfg.acceptance)],
              llr_h[_differs(T_h, T, centroid, cfg.acceptance)], [0.0]]
    if rival_candidates is not None:
        extra = rival_candidates.unique().largest(cfg.max_candidates)
        T_r = tables.transforms(extra.partner)
        llr_r = np.where(extra.size >= 2, tables.log_likelihood_ratio(T_r, tables.associate(T_r)),
                         -np.inf)
        rivals.append(llr_r[_differs(T_r, T, centroid, cfg.acceptance)])
    rivals = np.concatenate(rivals)
    evidence = scene.evidence(T, matches, fit.rmse_m, llr=best_llr,
                              margin=best_llr - float(rivals.max()))
    reason = judge(evidence, cfg.acceptance)
    if reason != "ok":
        return _rejected(reason, matches=matches, score=score, evidence=evidence, estimate=T)
    return AlignResult(success=True, transform=T, matches=matches, score=score, reason="ok",
                       evidence=evidence, estimate=T)
