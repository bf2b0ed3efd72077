"""Classic graph-matching baselines through pygmtools: RRWM, IPFP and spectral matching (SM).

Each aligner has the call shape of :func:`freealign.align` (``(ego_boxes, collab_boxes, *,
ego_scores, collab_scores, ego_labels, collab_labels, config)``) and returns an
:class:`~freealign.align.AlignResult` whose ``transform`` is ``T_ego_from_collab`` ``(3, 3)``.
The pipeline, the same for the three solvers:

1. **Nodes.** Each agent's boxes are the nodes of its salient-object graph. At most
   ``config.max_nodes`` boxes per agent take part (the affinity matrix is dense,
   ``(N M) x (N M)``): when an agent has more, the most confident ones are kept (highest score,
   then nearest to the agent; nearest first when no scores are given). This bounds the
   affinity at ``max_nodes^4`` entries (2.6 M, 20 MB at the default 40) whatever the input.
2. **Candidates.** A node pair ``(i, a)`` (ego box i, collaborator box a) is a candidate when the
   labels agree (if both label arrays are given and ``use_labels``) and the box lengths and
   widths differ by at most the factor ``max_size_ratio``.
3. **Affinity** on distance consistency (:func:`distance_affinity`): for candidate pairs
   ``(i, a)`` and ``(j, b)`` with ``i != j`` and ``a != b``,
   ``K[(i, a), (j, b)] = exp(-(d_ij - d_ab)^2 / sigma_m^2)`` with ``d`` the BEV centre distances
   (m); zero for everything else (diagonal included: there is no unary term).
4. **Solver**: ``pygmtools.rrwm`` / ``ipfp`` / ``sm`` on the numpy backend (passed per call, the
   global ``pygmtools.BACKEND`` is never changed), then ``pygmtools.hungarian`` to a one-to-one
   assignment; pairs that are not candidates are dropped from it.
5. **Pose**: :func:`freealign.pose.ransac_2d` (2-point samples, inlier threshold
   ``inlier_threshold_m`` = 1 m) on the assigned centres, ``T_ego_from_collab`` strictly rigid.
6. **Acceptance**: ``success`` iff at least ``min_inliers`` (3) assigned pairs lie within
   ``inlier_threshold_m`` of each other under the fitted transform. These baselines have **no
   safety test beyond that**: no margin over rival transforms, no visibility test, no mirror
   check (distances cannot tell a layout from its mirror image; only the rigid fit can), so
   ``success`` says little about correctness in repeated layouts.

pygmtools is imported on first use (it takes about a second); nothing is ever downloaded
(classic solvers have no weights; :mod:`freealign.baselines.pcagm` passes ``pretrain=False``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import as_boxes, as_per_box, check_count, check_positive
from freealign.align import AlignResult
from freealign.pose import ransac_2d

__all__ = [
    "GraphMatchingConfig",
    "PairInputs",
    "Solver",
    "candidate_pairs",
    "check_config",
    "distance_affinity",
    "fit_assignment",
    "graph_matching_align",
    "ipfp_align",
    "rejected",
    "rrwm_align",
    "select_nodes",
    "sm_align",
    "validate_inputs",
]

log = logging.getLogger(__name__)

Solver = Literal["rrwm", "ipfp", "sm"]
_NO_MATCHES = np.zeros((0, 2), dtype=np.int64)


@dataclass(frozen=True, kw_only=True)
class GraphMatchingConfig:
    """Configuration of the graph-matching baselines (:func:`rrwm_align`, :func:`ipfp_align`,
    :func:`sm_align`, and :func:`freealign.baselines.pcagm.pcagm_align` for the fields past the solver).

    Attributes:
        sigma_m: width of the distance-consistency affinity (m): two edges whose lengths differ
            by ``sigma_m`` get affinity ``exp(-1)``. 0.5 m suits 0.1 m centre noise (a
            difference of two noisy distances has about 0.2 m standard deviation).
        max_nodes: at most this many boxes per agent enter the dense affinity (see the module
            docstring for which ones); bounds time and memory.
        max_size_ratio: boxes whose length or width differ by more than this factor are no
            candidate pair; None disables the test.
        use_labels: when both label arrays are given, boxes of different classes are no
            candidate pair.
        max_iterations: solver iterations (RRWM, IPFP, SM power iterations).
        inlier_threshold_m: RANSAC inlier threshold and acceptance distance (m).
        min_inliers: success needs at least this many inliers under the fitted transform.
        ransac_iterations: at most this many 2-point samples.
        max_boxes: more boxes than this per agent raise ``ValueError``.
    """

    sigma_m: float = 0.5
    max_nodes: int = 40
    max_size_ratio: float | None = 2.0
    use_labels: bool = True
    max_iterations: int = 50
    inlier_threshold_m: float = 1.0
    min_inliers: int = 3
    ransac_iterations: int = 200
    max_boxes: int = 512

    def __post_init__(self) -> None:
        check_positive("sigma_m", self.sigma_m)
        check_positive("inlier_threshold_m", self.inlier_threshold_m)
        if self.max_size_ratio is not None:
            check_positive("max_size_ratio", self.max_size_ratio)
            if self.max_size_ratio < 1.0:
                raise ValueError(f"max_size_ratio: expected None or >= 1, got "
                                 f"{self.max_size_ratio!r}")
        check_count("max_nodes", self.max_nodes, 3)
        check_count("max_iterations", self.max_iterations, 1)
        check_count("min_inliers", self.min_inliers, 2)
        check_count("ransac_iterations", self.ransac_iterations, 1)
        check_count("max_boxes", self.max_boxes, 1)


def check_config(config: object) -> GraphMatchingConfig:
    """``config`` itself, or the default :class:`GraphMatchingConfig` for None.

    Raises:
        ValueError: ``config`` is of another type.
    """
    if config is None:
        return GraphMatchingConfig()
    if not isinstance(config, GraphMatchingConfig):
        # docs/design.md section 2: every bad input is a ValueError, a wrong config type included
        raise ValueError(  # noqa: TRY004
            f"config: expected GraphMatchingConfig or None, got {type(config).__name__}")
    return config


@dataclass(frozen=True)
class PairInputs:
    """Validated inputs of one pair.

    Attributes:
        ego_boxes, collab_boxes: ``(N, 7)`` / ``(M, 7)`` boxes.
        ego_scores, collab_scores: ``(N,)`` / ``(M,)`` confidences or None.
        ego_labels, collab_labels: ``(N,)`` / ``(M,)`` classes or None.
    """

    ego_boxes: NDArray[np.float64]
    collab_boxes: NDArray[np.float64]
    ego_scores: NDArray[np.float64] | None
    collab_scores: NDArray[np.float64] | None
    ego_labels: NDArray[np.int64] | None
    collab_labels: NDArray[np.int64] | None


def validate_inputs(
    ego_boxes: ArrayLike, collab_boxes: ArrayLike, ego_scores: ArrayLike | None,
    collab_scores: ArrayLike | None, ego_labels: ArrayLike | None,
    collab_labels: ArrayLike | None, max_boxes: int,
) -> PairInputs:
    """Validate both box sets and their optional per-box arrays.

    Raises:
        ValueError: boxes not ``(N, 7)``, NaN/inf, non-positive sizes, more than ``max_boxes``,
            or scores / labels of the wrong length.
    """
    A = as_boxes(ego_boxes, "ego_boxes", max_boxes=max_boxes)
    B = as_boxes(collab_boxes, "collab_boxes", max_boxes=max_boxes)
    return PairInputs(
        ego_boxes=A, collab_boxes=B,
        ego_scores=as_per_box(ego_scores, len(A), "ego_boxes scores", float),
        collab_scores=as_per_box(collab_scores, len(B), "collab_boxes scores", float),
        ego_labels=as_per_box(ego_labels, len(A), "ego_boxes labels", int),
        collab_labels=as_per_box(collab_labels, len(B), "collab_boxes labels", int),
    )


def rejected(reason: str, matches: NDArray[np.int64] | None = None,
             score: float = float("inf"), estimate: NDArray | None = None) -> AlignResult:
    """A rejection with the identity as ``transform``."""
    return AlignResult(success=False, transform=np.eye(3),
                       matches=_NO_MATCHES.copy() if matches is None else matches,
                       score=score, reason=reason, evidence=None,
                       estimate=np.eye(3) if estimate is None else estimate)


def select_nodes(boxes: NDArray[np.float64], scores: NDArray[np.float64] | None,
                 max_nodes: int) -> NDArray[np.int64]:
    """Indices ``(n,)`` (sorted) of the boxes that take part, ``n = min(N, max_nodes)``.

    Over the cap, the highest scores are kept, ties (and no scores) broken by the BEV distance
    of the box centre to the agent (nearest first).

    Args:
        boxes: ``(N, 7)`` boxes in the agent's frame.
        scores: ``(N,)`` confidences or None.
        max_nodes: the cap.
    """
    n = len(boxes)
    if n <= max_nodes:
        return np.arange(n, dtype=np.int64)
    rng_m = np.hypot(boxes[:, 0], boxes[:, 1])
    keys = (rng_m,) if scores is None else (rng_m, -scores)
    order = np.lexsort(keys)
    return np.sort(order[:max_nodes]).astype(np.int64)


def candidate_pairs(ego_boxes: NDArray[np.float64], collab_boxes: NDArray[np.float64],
                    ego_labels: NDArray[np.int64] | None, collab_labels: NDArray[np.int64] | None,
                    *, max_size_ratio: float | None, use_labels: bool) -> NDArray[np.bool_]:
    """``(N, M)`` bool: which (ego box, collaborator box) pairs may be the same object
    (labels equal when both are given and ``use_labels``; length and width within the factor
    ``max_size_ratio`` unless it is None)."""
    ok = np.ones((len(ego_boxes), len(collab_boxes)), dtype=bool)
    if use_labels and ego_labels is not None and collab_labels is not None:
        ok &= ego_labels[:, None] == collab_labels[None, :]
    if max_size_ratio is not None:
        for col in (3, 4):
            ratio = ego_boxes[:, None, col] / collab_boxes[None, :, col]
            ok &= (ratio <= max_size_ratio) & (ratio >= 1.0 / max_size_ratio)
    return ok


def distance_affinity(ego_centres: NDArray[np.float64], collab_centres: NDArray[np.float64],
                      candidates: NDArray[np.bool_], sigma_m: float) -> NDArray[np.float64]:
    """Dense affinity ``K`` ``(N M, N M)`` on distance consistency, in pygmtools' layout.

    pygmtools flattens an assignment ``X`` ``(N, M)`` column by column: pair ``(i, a)`` (ego
    node i, collaborator node a) is row ``a * N + i``. Then
    ``K[a N + i, b N + j] = exp(-(d_ij - d_ab)^2 / sigma_m^2)`` when both pairs are candidates,
    ``i != j`` and ``a != b``, else 0; ``d`` are BEV centre distances (m).

    Args:
        ego_centres: ``(N, 2)`` BEV centres (m).
        collab_centres: ``(M, 2)`` BEV centres (m).
        candidates: ``(N, M)`` bool, see :func:`candidate_pairs`.
        sigma_m: affinity width (m).
    """
    n, m = len(ego_centres), len(collab_centres)
    da = np.linalg.norm(ego_centres[:, None] - ego_centres[None], axis=2)  # (N, N)
    db = np.linalg.norm(collab_centres[:, None] - collab_centres[None], axis=2)  # (M, M)
    # K4[a, i, b, j]
    diff = da[None, :, None, :] - db[:, None, :, None]
    K4 = np.exp(-(diff / sigma_m) ** 2)
    cand = candidates.T  # (M, N): [a, i]
    K4 *= cand[:, :, None, None] & cand[None, None, :, :]
    K4 *= (1.0 - np.eye(n))[None, :, None, :]
    K4 *= (1.0 - np.eye(m))[:, None, :, None]
    return K4.reshape(n * m, n * m)


@dataclass(frozen=True)
class Subproblem:
    """The capped node sets of a pair and their candidate matrix.

    Attributes:
        ego_index, collab_index: ``(n,)`` / ``(m,)`` indices of the kept boxes in the inputs.
        ego, collab: ``(n, 7)`` / ``(m, 7)`` the kept boxes.
        candidates: ``(n, m)`` bool, pairs allowed to match.
    """

    ego_index: NDArray[np.int64]
    collab_index: NDArray[np.int64]
    ego: NDArray[np.float64]
    collab: NDArray[np.float64]
    candidates: NDArray[np.bool_]


def prepare(ego_boxes: ArrayLike, collab_boxes: ArrayLike, ego_scores: ArrayLike | None,
            collab_scores: ArrayLike | None, ego_labels: ArrayLike | None,
            collab_labels: ArrayLike | None, cfg: GraphMatchingConfig
            ) -> Subproblem | AlignResult:
    """Validate the inputs, cap the nodes and build the candidates; a rejected
    :class:`AlignResult` when a side has fewer than 3 boxes or fewer than 3 pairs are
    compatible."""
    p = validate_inputs(ego_boxes, collab_boxes, ego_scores, collab_scores, ego_labels,
                        collab_labels, cfg.max_boxes)
    if len(p.ego_boxes) < 3 or len(p.collab_boxes) < 3:
        return rejected(f"too_few_boxes: ego has {len(p.ego_boxes)}, collaborator "
                        f"{len(p.collab_boxes)}; need at least 3 each")
    ia = select_nodes(p.ego_boxes, p.ego_scores, cfg.max_nodes)
    ib = select_nodes(p.collab_boxes, p.collab_scores, cfg.max_nodes)
    A, B = p.ego_boxes[ia], p.collab_boxes[ib]
    la = None if p.ego_labels is None else p.ego_labels[ia]
    lb = None if p.collab_labels is None else p.collab_labels[ib]
    cand = candidate_pairs(A, B, la, lb, max_size_ratio=cfg.max_size_ratio,
                           use_labels=cfg.use_labels)
    if cand.sum() < 3:
        return rejected(f"no_candidates: {int(cand.sum())} compatible box pairs, need 3")
    return Subproblem(ia, ib, A, B, cand)


def fit_assignment(
    scores: NDArray[np.float64], candidates: NDArray[np.bool_],
    ego_centres: NDArray[np.float64], collab_centres: NDArray[np.float64],
    ego_index: NDArray[np.int64], collab_index: NDArray[np.int64], cfg: GraphMatchingConfig,
) -> AlignResult:
    """Hungarian discretisation of a soft assignment, a RANSAC rigid fit, the acceptance.

    Args:
        scores: ``(n, m)`` soft assignment (higher is better) over the selected nodes.
        candidates: ``(n, m)`` bool; pairs that are not candidates are never matches.
        ego_centres, collab_centres: ``(n, 2)`` / ``(m, 2)`` BEV centres of the selected nodes.
        ego_index, collab_index: ``(n,)`` / ``(m,)`` the selected nodes' indices in the input.
        cfg: thresholds.

    Returns:
        :class:`~freealign.align.AlignResult`: ``matches`` the RANSAC inliers ``(K, 2)`` in
        input indices sorted by ego index, ``score`` their RMSE (m, lower is better; inf when
        no fit), ``success`` iff ``K >= cfg.min_inliers``.
    """
    import pygmtools

    s = np.where(candidates, np.nan_to_num(scores, nan=0.0), -1.0)
    X = pygmtools.hungarian(s.astype(np.float64), backend="numpy")
    rows, cols = np.nonzero((X > 0.5) & candidates)
    if len(rows) < 2:
        return rejected(f"too_few_matches: the assignment has {len(rows)} candidate pairs, "
                        f"need at least {cfg.min_inliers}")
    src, dst = collab_centres[cols], ego_centres[rows]
    fit = ransac_2d(src, dst, inlier_threshold_m=cfg.inlier_threshold_m,
                    max_iterations=cfg.ransac_iterations, rng=0)
    T = fit.transform
    residual = np.linalg.norm(src @ T[:2, :2].T + T[:2, 2] - dst, axis=1)
    inl = residual <= cfg.inlier_threshold_m
    matches = np.stack([ego_index[rows[inl]], collab_index[cols[inl]]], axis=1).astype(np.int64)
    matches = matches[np.argsort(matches[:, 0], kind="stable")]
    k = len(matches)
    rmse = float(np.sqrt(np.mean(residual[inl] ** 2))) if k else float("inf")
    if k < cfg.min_inliers:
        return rejected(f"too_few_inliers: {k} assigned pairs within "
                        f"{cfg.inlier_threshold_m} m under the fit, need {cfg.min_inliers}",
                        matches=matches, score=rmse, estimate=T)
    return AlignResult(success=True, transform=T, matches=matches, score=rmse, reason="ok",
                       evidence=None, estimate=T.copy())


def _solve(solver: Solver, K: NDArray[np.float64], n: int, m: int, max_iterations: int
           ) -> NDArray[np.float64]:
    import pygmtools

    functions: dict[str, Callable[..., NDArray]] = {
        "rrwm": pygmtools.rrwm, "ipfp": pygmtools.ipfp, "sm": pygmtools.sm}
    with np.errstate(divide="ignore", invalid="ignore"):  # IPFP's line search divides by 0
        X = functions[solver](K[None], n1=np.array([n]), n2=np.array([m]),
                              max_iter=max_iterations, backend="numpy")
    return np.asarray(X, dtype=np.float64).reshape(n, m)


def graph_matching_align(
    ego_boxes: ArrayLike,
    collab_boxes: ArrayLike,
    *,
    solver: Solver,
    ego_scores: ArrayLike | None = None,
    collab_scores: ArrayLike | None = None,
    ego_labels: ArrayLike | None = None,
    collab_labels: ArrayLike | None = None,
    config: GraphMatchingConfig | None = None,
) -> AlignResult:
    """Align by a classic graph-matching solver (see the module docstring for the pipeline).

    Args:
        ego_boxes: ``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` in the ego's frame (m, rad).
        collab_boxes: ``(M, 7)`` in the collaborator's frame.
        solver: ``"rrwm"``, ``"ipfp"`` or ``"sm"``.
        ego_scores, collab_scores: optional ``(N,)`` / ``(M,)`` confidences (pick the nodes
            over ``max_nodes``).
        ego_labels, collab_labels: optional ``(N,)`` / ``(M,)`` integer classes.
        config: :class:`GraphMatchingConfig`.

    Returns:
        :class:`~freealign.align.AlignResult`, see :func:`fit_assignment`; rejected with
        ``too_few_boxes`` when a side has fewer than 3 boxes, ``no_candidates`` when fewer than
        3 pairs are compatible.

    Raises:
        ValueError: bad boxes, scores, labels, solver or config.
    """
    if solver not in ("rrwm", "ipfp", "sm"):
        raise ValueError(f"solver: expected 'rrwm', 'ipfp' or 'sm', got {solver!r}")
    cfg = check_config(config)
    sub = prepare(ego_boxes, collab_boxes, ego_scores, collab_scores, ego_labels,
                  collab_labels, cfg)
    if isinstance(sub, AlignResult):
        return sub
    ia, ib, A, B, cand = sub.ego_index, sub.collab_index, sub.ego, sub.collab, sub.candidates
    K = distance_affinity(A[:, :2], B[:, :2], cand, cfg.sigma_m)
    if not K.any():
        return rejected("no_candidates: no two candidate pairs are distance-consistent")
    X = _solve(solver, K, len(A), len(B), cfg.max_iterations)
    return fit_assignment(X, cand, A[:, :2], B[:, :2], ia, ib, cfg)


def rrwm_align(ego_boxes: ArrayLike, collab_boxes: ArrayLike, *,
               ego_scores: ArrayLike | None = None, collab_scores: ArrayLike | None = None,
               ego_labels: ArrayLike | None = None, collab_labels: ArrayLike | None = None,
               config: GraphMatchingConfig | None = None) -> AlignResult:
    """Reweighted random walk matching (``pygmtools.rrwm``) on the distance-consistency
    affinity, Hungarian, RANSAC; see :func:`graph_matching_align` for arguments and results."""
    return graph_matching_align(ego_boxes, collab_boxes, solver="rrwm", ego_scores=ego_scores,
                                collab_scores=collab_scores, ego_labels=ego_labels,
                                collab_labels=collab_labels, config=config)


def ipfp_align(ego_boxes: ArrayLike, collab_boxes: ArrayLike, *,
               ego_scores: ArrayLike | None = None, collab_scores: ArrayLike | None = None,
               ego_labels: ArrayLike | None = None, collab_labels: ArrayLike | None = None,
               config: GraphMatchingConfig | None = None) -> AlignResult:
    """Integer projected fixed point (``pygmtools.ipfp``) on the distance-consistency affinity,
    Hungarian, RANSAC; see :func:`graph_matching_align` for arguments and results."""
    return graph_matching_align(ego_boxes, collab_boxes, solver="ipfp", ego_scores=ego_scores,
                                collab_scores=collab_scores, ego_labels=ego_labels,
                                collab_labels=collab_labels, config=config)


def sm_align(ego_boxes: ArrayLike, collab_boxes: ArrayLike, *,
             ego_scores: ArrayLike | None = None, collab_scores: ArrayLike | None = None,
             ego_labels: ArrayLike | None = None, collab_labels: ArrayLike | None = None,
             config: GraphMatchingConfig | None = None) -> AlignResult:
    """Spectral matching (``pygmtools.sm``, the leading eigenvector of the affinity by power
    iteration), Hungarian, RANSAC; see :func:`graph_matching_align` for arguments and
    results."""
    return graph_matching_align(ego_boxes, collab_boxes, solver="sm", ego_scores=ego_scores,
                                collab_scores=collab_scores, ego_labels=ego_labels,
                                collab_labels=collab_labels, config=config)
