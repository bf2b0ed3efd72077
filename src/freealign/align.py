"""The public aligner: ``align()`` recovers ``T_ego_from_collab`` from two agents' boxes."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import check_positive
from freealign.acceptance import AcceptanceConfig, Evidence, judge, match_log_likelihood_ratio
from freealign.graph import SalientGraph, build_graph, wrap_half_turn
from freealign.mass import Hypothesis, MassConfig, mass_search, node_compatibility
from freealign.pose import FitMethod, fit_rigid

__all__ = ["AlignConfig", "AlignResult", "align"]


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
        max_boxes: more boxes than this per agent raise ``ValueError`` (bounds time and memory).
        mass: search parameters; its ``distance_tolerance_m`` and ``heading_tolerance_deg`` are
            replaced by the values above.
        acceptance: the safety thresholds.
    """

    centre_noise_m: float = 0.1
    distance_tolerance_m: float | None = None
    association_gate_m: float | None = None
    heading_tolerance_deg: float | None = 12.0
    max_size_ratio: float | None = 2.0
    fit_method: FitMethod = "kabsch"
    max_refinements: int = 3
    max_boxes: int = 512
    mass: MassConfig = field(default_factory=MassConfig)
    acceptance: AcceptanceConfig = field(default_factory=AcceptanceConfig)

    def __post_init__(self) -> None:
        check_positive("centre_noise_m", self.centre_noise_m)
        check_positive("distance_tolerance_m", self.distance_tolerance_m, optional=True)
        check_positive("association_gate_m", self.association_gate_m, optional=True)
        check_positive("heading_tolerance_deg", self.heading_tolerance_deg, optional=True,
                       upper=90.0)
        check_positive("max_size_ratio", self.max_size_ratio, optional=True)
        if self.max_size_ratio is not None and self.max_size_ratio < 1.0:
            raise ValueError(f"max_size_ratio: expected None or >= 1, got {self.max_size_ratio}")
        if self.max_boxes < 3:
            raise ValueError(f"max_boxes: expected >= 3, got {self.max_boxes}")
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
    """

    success: bool
    transform: NDArray[np.float64]
    matches: NDArray[np.int64]
    score: float
    reason: str
    evidence: Evidence | None = None
    estimate: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))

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
    """Both graphs and the per-pair tables the pose stage shares."""

    def __init__(self, ga: SalientGraph, gb: SalientGraph, node_ok: NDArray[np.bool_],
                 cfg: AlignConfig):
        self.ga, self.gb, self.node_ok, self.cfg = ga, gb, node_ok, cfg
        self.pair_reliable = ga.heading_reliable[:, None] & gb.heading_reliable[None, :]
        self.yaw_diff = ga.boxes[:, 6][:, None] - gb.boxes[:, 6][None, :]

    def distances(self, T: NDArray) -> NDArray[np.float64]:
        pb = self.gb.centres @ T[:2, :2].T + T[:2, 2]
        return np.linalg.norm(self.ga.centres[:, None, :] - pb[None, :, :], axis=2)

    def heading_residual(self, T: NDArray) -> NDArray[np.float64]:
        """``(n, m)`` absolute heading disagreement modulo pi (rad) under T."""
        theta = np.arctan2(T[1, 0], T[0, 0])
        return np.abs(wrap_half_turn(self.yaw_diff - theta))

    def associate(self, T: NDArray) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """Mutual nearest neighbours within the gate, compatible nodes, agreeing headings."""
        d = self.distances(T)
        ok = (d <= self.cfg.gate_m) & self.node_ok
        if self.cfg.heading_tolerance_deg is not None:
            tol = np.radians(2.0 * self.cfg.heading_tolerance_deg)
            ok &= ~self.pair_reliable | (self.heading_residual(T) <= tol)
        masked = np.where(ok, d, np.inf)
        if masked.size == 0:
            return np.zeros((0, 2), dtype=np.int64), d
        j = np.argmin(masked, axis=1)
        i = np.argmin(masked, axis=0)
        rows = np.flatnonzero(np.isfinite(masked[np.arange(len(j)), j]) & (i[j] == np.arange(len(j))))
        return np.stack([rows, j[rows]], axis=1).astype(np.int64), d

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
            new, _ = self.associate(fit.transform)
            if len(new) < 2:
                break
            same = len(new) == len(fit_matches) and np.array_equal(
                np.sort(new, axis=0), np.sort(fit_matches, axis=0))
            fit = self.fit(new)
            fit_matches = new[fit.inliers]
            if same:
                break
        return fit, fit_matches

    def log_likelihood_ratio(self, T: NDArray, matches: NDArray[np.int64]) -> float:
        """Total evidence (nats) that the matched pairs are the same objects under T."""
        if len(matches) == 0:
            return 0.0
        u, v = matches[:, 0], matches[:, 1]
        pb = self.gb.centres[v] @ T[:2, :2].T + T[:2, 2]
        residual = np.linalg.norm(self.ga.centres[u] - pb, axis=1)
        heading = self.heading_residual(T)[u, v]
        heading = np.where(self.pair_reliable[u, v], heading, np.nan)
        size = np.abs(self.ga.boxes[u, 3:6] - self.gb.boxes[v, 3:6]).sum(axis=1)
        return float(match_log_likelihood_ratio(residual, heading, size, self.cfg.gate_m,
                                                self.cfg.acceptance).sum())

    def evidence(self, T: NDArray, matches: NDArray[np.int64], rmse: float, llr: float,
                 margin: float) -> Evidence:
        d = self.distances(T)
        near = d < self.cfg.acceptance.conflict_radius_m
        matched_a = np.zeros(self.ga.n_nodes, dtype=bool)
        matched_b = np.zeros(self.gb.n_nodes, dtype=bool)
        matched_a[matches[:, 0]] = True
        matched_b[matches[:, 1]] = True
        conflicts = int((near[:, ~matched_b].any(axis=0)).sum()
                        + (near[~matched_a, :].any(axis=1)).sum())
        rel = self.pair_reliable[matches[:, 0], matches[:, 1]]
        if rel.any():
            res = self.heading_residual(T)[matches[rel, 0], matches[rel, 1]]
            heading = float(np.degrees(np.median(res)))
        else:
            heading = 0.0
        return Evidence(n_matches=len(matches), rmse_m=rmse, heading_residual_deg=heading,
                        n_conflicts=conflicts, log_likelihood_ratio=llr, margin=margin,
                        n_candidate_pairs=self.ga.n_nodes * self.gb.n_nodes)


def _differs(T1: NDArray, T2: NDArray, centroid: NDArray, cfg: AcceptanceConfig) -> bool:
    """Whether two transforms move ``centroid`` (m) or rotate differently beyond the limits."""
    shift = (T1[:2, :2] - T2[:2, :2]) @ centroid + T1[:2, 2] - T2[:2, 2]
    cos = np.clip(T1[0, 0] * T2[0, 0] + T1[1, 0] * T2[1, 0], -1.0, 1.0)
    return bool(shift @ shift > cfg.different_translation_m**2
                or np.degrees(np.arccos(cos)) > cfg.different_rotation_deg)


def align(
    ego_boxes: ArrayLike,
    collab_boxes: ArrayLike,
    *,
    ego_scores: ArrayLike | None = None,
    collab_scores: ArrayLike | None = None,
    ego_labels: ArrayLike | None = None,
    collab_labels: ArrayLike | None = None,
    config: AlignConfig | None = None,
) -> AlignResult:
    """Align a collaborator's detections to the ego's: estimate ``T_ego_from_collab``.

    Args:
        ego_boxes: ``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` in the ego's frame (m, rad).
        collab_boxes: ``(M, 7)`` in the collaborator's frame.
        ego_scores, collab_scores: optional ``(N,)`` / ``(M,)`` confidences (kept in the graph).
        ego_labels, collab_labels: optional ``(N,)`` / ``(M,)`` integer classes; when both are
            given, boxes of different classes never match.
        config: :class:`AlignConfig`; the defaults are tuned on V2X-Sim detections.

    Returns:
        :class:`AlignResult`. ``success=False`` with a ``reason`` when no alignment can be
        trusted (fewer than 3 boxes on a side, no common subgraph, or a failed acceptance test).

    Raises:
        ValueError: boxes not ``(N, 7)``, NaN/inf, non-positive sizes, more than
            ``config.max_boxes`` boxes, or scores / labels of the wrong length.
    """
    cfg = config if config is not None else AlignConfig()
    if not isinstance(cfg, AlignConfig):
        raise ValueError(f"config: expected AlignConfig or None, got {type(cfg).__name__}")  # noqa: TRY004 (DESIGN.md: bad input is ValueError)
    ga = build_graph(ego_boxes, scores=ego_scores, labels=ego_labels, max_boxes=cfg.max_boxes,
                     name="ego_boxes")
    gb = build_graph(collab_boxes, scores=collab_scores, labels=collab_labels,
                     max_boxes=cfg.max_boxes, name="collab_boxes")
    if ga.n_nodes < 3 or gb.n_nodes < 3:
        return _rejected(f"too_few_boxes: ego has {ga.n_nodes}, collaborator {gb.n_nodes}; "
                         "need at least 3 each")
    node_ok = node_compatibility(ga, gb, max_size_ratio=cfg.max_size_ratio)
    hypotheses = mass_search(ga, gb, node_ok, cfg.mass_config())
    hypotheses = [h for h in hypotheses if h.size >= 2]
    if not hypotheses:
        return _rejected("no_common_subgraph: no two node pairs agree")
    scene = _Scene(ga, gb, node_ok, cfg)
    return _decide(scene, hypotheses, cfg)


def _decide(scene: _Scene, hypotheses: list[Hypothesis], cfg: AlignConfig) -> AlignResult:
    # Hypotheses that agree on the transform are one: refine only the largest of each.
    first_fits = [scene.fit(h.matches) for h in hypotheses]
    representatives: list[int] = []
    for k in np.argsort([-h.size for h in hypotheses], kind="stable"):
        centroid = scene.gb.centres[hypotheses[k].matches[:, 1]].mean(axis=0)
        if all(_differs(first_fits[k].transform, first_fits[r].transform, centroid,
                        cfg.acceptance) for r in representatives):
            representatives.append(int(k))
    hypotheses = [hypotheses[k] for k in representatives]
    # One re-association under each first fit ranks the hypotheses; only the best is refined.
    quick = []
    for k in representatives:
        T_k = first_fits[k].transform
        matches_k, _ = scene.associate(T_k)
        quick.append((T_k, scene.log_likelihood_ratio(T_k, matches_k)))
    llrs = np.array([llr for _, llr in quick])
    scores = np.array([h.score for h in hypotheses])
    best = int(np.lexsort((scores, -llrs))[0])
    fit, matches = scene.refine(hypotheses[best].matches)
    T = fit.transform
    score = hypotheses[best].score
    best_llr = scene.log_likelihood_ratio(T, matches)
    if len(matches) < 2:
        return _rejected("no_common_subgraph: the best subgraph does not survive the fit",
                         score=score, estimate=T)
    centroid = scene.gb.centres[matches[:, 1]].mean(axis=0)
    alternative = 0.0
    for k, (T_k, llr_k) in enumerate(quick):
        if k != best and _differs(T_k, T, centroid, cfg.acceptance):
            alternative = max(alternative, llr_k)
    evidence = scene.evidence(T, matches, fit.rmse_m, llr=best_llr,
                              margin=best_llr - alternative)
    reason = judge(evidence, cfg.acceptance)
    if reason != "ok":
        return _rejected(reason, matches=matches, score=score, evidence=evidence, estimate=T)
    return AlignResult(success=True, transform=T, matches=matches, score=score, reason="ok",
                       evidence=evidence, estimate=T)
