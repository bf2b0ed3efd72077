"""Alternative aligners to compare :func:`freealign.align` with, behind the same call shape.

Each takes ``(ego_boxes, collab_boxes, *, ego_scores, collab_scores, ego_labels, collab_labels,
config)`` like :func:`freealign.align` and returns an :class:`~freealign.align.AlignResult` whose
``transform`` is ``T_ego_from_collab`` ``(3, 3)``:

* :func:`oracle_align`: a rigid fit on the true correspondences (an upper bound: it is told the
  answer to the matching problem), with :func:`true_correspondences` to compute them;
* :func:`icp_align`: point-to-point ICP on the BEV box centres, a local method;
* :func:`greedy_align`: a reimplementation of the greedy common-subgraph search of the FreeAlign
  authors' released code (raw centre distances, no GNN).

Scores and labels are accepted and validated for call-shape compatibility; none of these
baselines uses them. Every rigid fit is :func:`freealign.pose.kabsch_2d`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from freealign._validation import as_boxes, as_per_box, check_count, check_positive
from freealign.align import AlignResult
from freealign.datasets.cases import COMMON_RADIUS_M, common_correspondences
from freealign.geometry import SE2
from freealign.pose import kabsch_2d

__all__ = [
    "GreedyConfig",
    "IcpConfig",
    "OracleConfig",
    "greedy_align",
    "icp_align",
    "oracle_align",
    "true_correspondences",
]

_NO_MATCHES = np.zeros((0, 2), dtype=np.int64)


def _rejected(reason: str, matches: NDArray[np.int64] | None = None,
              score: float = float("inf"), estimate: NDArray | None = None) -> AlignResult:
    return AlignResult(
        success=False,
        transform=np.eye(3),
        matches=_NO_MATCHES.copy() if matches is None else matches,
        score=score,
        reason=reason,
        evidence=None,
        estimate=np.eye(3) if estimate is None else estimate,
    )


def _accepted(T: NDArray, matches: NDArray[np.int64], score: float) -> AlignResult:
    return AlignResult(success=True, transform=T, matches=matches, score=score, reason="ok",
                       evidence=None, estimate=T.copy())


def _inputs(
    ego_boxes: ArrayLike, collab_boxes: ArrayLike, ego_scores: ArrayLike | None,
    collab_scores: ArrayLike | None, ego_labels: ArrayLike | None,
    collab_labels: ArrayLike | None, max_boxes: int,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Validate both box sets and their optional per-box arrays; return the ``(N, 2)`` and
    ``(M, 2)`` BEV centres (m)."""
    A = as_boxes(ego_boxes, "ego_boxes", max_boxes=max_boxes)
    B = as_boxes(collab_boxes, "collab_boxes", max_boxes=max_boxes)
    as_per_box(ego_scores, len(A), "ego_boxes scores", float)
    as_per_box(collab_scores, len(B), "collab_boxes scores", float)
    as_per_box(ego_labels, len(A), "ego_boxes labels", int)
    as_per_box(collab_labels, len(B), "collab_boxes labels", int)
    return A[:, :2].copy(), B[:, :2].copy()


def _check_config(config: object, cls: type, default: object) -> object:
    if config is None:
        return default
    if not isinstance(config, cls):
        # docs/design.md section 2: every bad input is a ValueError, a wrong config type included
        raise ValueError(  # noqa: TRY004
            f"config: expected {cls.__name__} or None, got {type(config).__name__}")
    return config


# --------------------------------------------------------------------------------------------
# oracle


@dataclass(frozen=True, kw_only=True)
class OracleConfig:
    """Configuration of :func:`oracle_align`.

    Attributes:
        min_matches: fewer true correspondences than this are rejected (a rigid fit on 2 points
            is exact whatever the points, so 3 is the least that can be checked).
        max_boxes: more boxes than this per agent raise ``ValueError``.
    """

    min_matches: int = 3
    max_boxes: int = 512

    def __post_init__(self) -> None:
        check_count("min_matches", self.min_matches, 2)
        check_count("max_boxes", self.max_boxes, 1)


def true_correspondences(
    ego_boxes: ArrayLike, collab_boxes: ArrayLike, T_true: ArrayLike,
    radius_m: float = COMMON_RADIUS_M,
) -> NDArray[np.int64]:
    """The true correspondences: a maximum one-to-one matching of box centres within
    ``radius_m`` (m) under the true transform (the ``n_common`` matching of docs/design.md
    section 5; among maximum matchings, the one of least total distance).

    Args:
        ego_boxes: ``(N, 7)`` boxes in the ego's frame.
        collab_boxes: ``(M, 7)`` boxes in the collaborator's frame.
        T_true: ``(3, 3)`` true ``T_ego_from_collab``.
        radius_m: the largest centre distance (m) of two detections of one object.

    Returns:
        ``(K, 2)`` int (ego index, collaborator index), sorted by ego index.

    Raises:
        ValueError: bad boxes, ``T_true`` not a ``(3, 3)`` SE(2) matrix, or ``radius_m <= 0``.
    """
    A = as_boxes(ego_boxes, "ego_boxes")
    B = as_boxes(collab_boxes, "collab_boxes")
    if np.shape(T_true) != (3, 3):
        raise ValueError(f"T_true: expected a (3, 3) SE(2) matrix, got shape {np.shape(T_true)}")
    T = SE2.from_matrix(T_true).as_matrix()
    check_positive("radius_m", radius_m)
    return common_correspondences(A[:, :2], B[:, :2], T, radius_m)


def _check_matches(true_matches: ArrayLike, n_ego: int, n_collab: int) -> NDArray[np.int64]:
    M = np.asarray(true_matches)
    if M.size == 0:
        return _NO_MATCHES.copy()
    if M.ndim != 2 or M.shape[1] != 2:
        raise ValueError(f"true_matches: expected shape (K, 2), got {M.shape}")
    integral = np.issubdtype(M.dtype, np.integer) or (
        np.issubdtype(M.dtype, np.floating) and bool(np.all(np.isfinite(M)))
        and bool(np.all(M == np.round(M))))
    if not integral:
        raise ValueError(f"true_matches: expected integer indices, got dtype {M.dtype}")
    M = M.astype(np.int64)
    bad = (M[:, 0] < 0) | (M[:, 0] >= n_ego) | (M[:, 1] < 0) | (M[:, 1] >= n_collab)
    if bad.any():
        raise ValueError(f"true_matches: expected ego indices in [0, {n_ego}) and collaborator "
                         f"indices in [0, {n_collab}); rows {np.flatnonzero(bad)[:10].tolist()} "
                         "are out of range")
    for col, side in ((0, "ego"), (1, "collaborator")):
        if len(np.unique(M[:, col])) != len(M):
            raise ValueError(f"true_matches: expected a one-to-one matching, a {side} index "
                             "appears twice")
    return M


def oracle_align(
    ego_boxes: ArrayLike,
    collab_boxes: ArrayLike,
    *,
    true_matches: ArrayLike,
    ego_scores: ArrayLike | None = None,
    collab_scores: ArrayLike | None = None,
    ego_labels: ArrayLike | None = None,
    collab_labels: ArrayLike | None = None,
    config: OracleConfig | None = None,
) -> AlignResult:
    """Rigid (Kabsch) fit on given true correspondences: the best a matcher can hand the pose
    stage.

    Args:
        ego_boxes: ``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` in the ego's frame (m, rad).
        collab_boxes: ``(M, 7)`` in the collaborator's frame.
        true_matches: ``(K, 2)`` int (ego index, collaborator index), one-to-one, e.g. from
            :func:`true_correspondences`.
        ego_scores, collab_scores, ego_labels, collab_labels: validated, unused.
        config: :class:`OracleConfig`.

    Returns:
        :class:`~freealign.align.AlignResult`; ``success`` iff ``K >= config.min_matches``.
        ``score`` is the fit's RMSE over the matches (m, lower is better; inf if no fit).
        ``matches`` are ``true_matches``. With 2 matches the exact fit is kept as ``estimate``.

    Raises:
        ValueError: bad boxes, scores or labels, or ``true_matches`` not a one-to-one ``(K, 2)``
            integer array of valid indices.
    """
    cfg = _check_config(config, OracleConfig, OracleConfig())
    a, b = _inputs(ego_boxes, collab_boxes, ego_scores, collab_scores, ego_labels,
                   collab_labels, cfg.max_boxes)
    matches = _check_matches(true_matches, len(a), len(b))
    k = len(matches)
    if k < 2:
        return _rejected(f"too_few_matches: {k} true correspondences, need at least "
                         f"{cfg.min_matches}", matches=matches)
    fit = kabsch_2d(b[matches[:, 1]], a[matches[:, 0]])
    if k < cfg.min_matches:
        return _rejected(f"too_few_matches: {k} true correspondences, need at least "
                         f"{cfg.min_matches}", matches=matches, score=fit.rmse_m,
                         estimate=fit.transform)
    return _accepted(fit.transform, matches, fit.rmse_m)


# --------------------------------------------------------------------------------------------
# ICP


def _identity() -> NDArray[np.float64]:
    return np.eye(3)


@dataclass(frozen=True, kw_only=True, eq=False)
class IcpConfig:
    """Configuration of :func:`icp_align` (compared by identity: it holds an array).

    Attributes:
        max_iterations: correspondence / fit rounds at most.
        max_correspondence_m: nearest neighbours farther than this (m) are no correspondence.
        tolerance_m: converged when one round moves no collaborator centre by more than this (m).
        min_matches: success needs at least this many correspondences at the end.
        init: ``(3, 3)`` (or ``(4, 4)``) initial guess of ``T_ego_from_collab``; identity by
            default, i.e. "the frames nearly agree already".
        max_boxes: more boxes than this per agent raise ``ValueError``.
    """

    max_iterations: int = 50
    max_correspondence_m: float = 2.0
    tolerance_m: float = 1e-4
    min_matches: int = 3
    init: NDArray[np.float64] = field(default_factory=_identity)
    max_boxes: int = 512

    def __post_init__(self) -> None:
        check_count("max_iterations", self.max_iterations, 1)
        check_positive("max_correspondence_m", self.max_correspondence_m)
        check_positive("tolerance_m", self.tolerance_m)
        check_count("min_matches", self.min_matches, 2)
        check_count("max_boxes", self.max_boxes, 1)
        init = SE2.from_matrix(self.init).as_matrix()
        init.flags.writeable = False
        object.__setattr__(self, "init", init)


def _nearest_one_to_one(tree: cKDTree, moved: NDArray, max_distance_m: float
                        ) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """``(K, 2)`` (ego, collab) nearest-neighbour correspondences within ``max_distance_m``,
    one collaborator point per ego point (the nearest), and their distances ``(K,)`` (m)."""
    dist, idx = tree.query(moved, k=1, distance_upper_bound=max_distance_m)
    collab = np.flatnonzero(np.isfinite(dist))
    ego, dist = idx[collab], dist[collab]
    order = np.lexsort((dist, ego))
    first = np.ones(len(order), dtype=bool)
    first[1:] = ego[order][1:] != ego[order][:-1]
    keep = order[first]
    return np.stack([ego[keep], collab[keep]], axis=1).astype(np.int64), dist[keep]


def icp_align(
    ego_boxes: ArrayLike,
    collab_boxes: ArrayLike,
    *,
    ego_scores: ArrayLike | None = None,
    collab_scores: ArrayLike | None = None,
    ego_labels: ArrayLike | None = None,
    collab_labels: ArrayLike | None = None,
    config: IcpConfig | None = None,
) -> AlignResult:
    """Point-to-point ICP of the collaborator's BEV box centres onto the ego's.

    From ``config.init``, repeat: move the collaborator centres by the current estimate, take
    each one's nearest ego centre (k-d tree) within ``max_correspondence_m``, keep for every ego
    centre only its nearest collaborator centre (one-to-one), and refit ``T_ego_from_collab``
    with :func:`~freealign.pose.kabsch_2d` on those pairs; stop when a round moves no centre by
    more than ``tolerance_m`` or after ``max_iterations``.

    ICP is a local method with no real safety test: it converges to the local minimum nearest
    its initial guess, and "enough correspondences within ``max_correspondence_m`` at the end"
    is satisfied by many wrong poses (in dense traffic any pose puts some boxes near others).
    From the identity it fails once the true rotation or translation is large compared with the
    spacing of the objects; ``success`` says little about correctness.

    Args:
        ego_boxes: ``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` in the ego's frame (m, rad).
        collab_boxes: ``(M, 7)`` in the collaborator's frame.
        ego_scores, collab_scores, ego_labels, collab_labels: validated, unused.
        config: :class:`IcpConfig`.

    Returns:
        :class:`~freealign.align.AlignResult`; ``success`` iff at least ``min_matches``
        correspondences within ``max_correspondence_m`` under the final estimate. ``score`` is
        their RMSE (m, lower is better; inf if none); ``matches`` are those correspondences,
        sorted by ego index.

    Raises:
        ValueError: bad boxes, scores or labels, or a config of the wrong type.
    """
    cfg = _check_config(config, IcpConfig, IcpConfig())
    a, b = _inputs(ego_boxes, collab_boxes, ego_scores, collab_scores, ego_labels,
                   collab_labels, cfg.max_boxes)
    T = np.array(cfg.init, dtype=np.float64)
    if len(a) == 0 or len(b) == 0:
        return _rejected(f"too_few_boxes: ego has {len(a)}, collaborator {len(b)}", estimate=T)
    tree = cKDTree(a)

    def moved(M: NDArray) -> NDArray:
        return b @ M[:2, :2].T + M[:2, 2]

    for _ in range(cfg.max_iterations):
        pairs, _ = _nearest_one_to_one(tree, moved(T), cfg.max_correspondence_m)
        if len(pairs) < 2:
            break
        T_new = kabsch_2d(b[pairs[:, 1]], a[pairs[:, 0]]).transform
        step = float(np.max(np.linalg.norm(moved(T_new) - moved(T), axis=1)))
        T = T_new
        if step <= cfg.tolerance_m:
            break
    pairs, dist = _nearest_one_to_one(tree, moved(T), cfg.max_correspondence_m)
    order = np.argsort(pairs[:, 0], kind="stable")
    pairs, dist = pairs[order], dist[order]
    rmse = float(np.sqrt(np.mean(dist**2))) if len(dist) else float("inf")
    if len(pairs) < cfg.min_matches:
        return _rejected(f"too_few_matches: {len(pairs)} correspondences within "
                         f"{cfg.max_correspondence_m} m at the end, need {cfg.min_matches}",
                         matches=pairs, score=rmse, estimate=T)
    return _accepted(T, pairs, rmse)


# --------------------------------------------------------------------------------------------
# greedy search of the authors' released code


@dataclass(frozen=True, kw_only=True)
class GreedyConfig:
    """Configuration of :func:`greedy_align`; the defaults are the released code's constants.

    Attributes:
        first_anchor_tolerance_m: a candidate pair's edge to the first anchor must agree within
            this (m), strictly.
        edge_tolerance_m: its edges to every other matched pair must agree within this (m),
            strictly.
        min_matches: a common subgraph smaller than this is rejected (the released code's hard
            "more than 3 nodes").
        max_boxes: more boxes than this per agent raise ``ValueError`` (the search grows about
            as n^5: some seconds at 40 boxes per agent, minutes at 100).
    """

    first_anchor_tolerance_m: float = 0.3
    edge_tolerance_m: float = 0.5
    min_matches: int = 4
    max_boxes: int = 128

    def __post_init__(self) -> None:
        check_positive("first_anchor_tolerance_m", self.first_anchor_tolerance_m)
        check_positive("edge_tolerance_m", self.edge_tolerance_m)
        check_count("min_matches", self.min_matches, 3)
        check_count("max_boxes", self.max_boxes, 1)


def _distance_lists(centres: NDArray) -> list[list[float]]:
    delta = centres[:, None, :] - centres[None, :, :]
    return np.sqrt((delta**2).sum(-1)).tolist()


def _grow(i: int, j: int, da: list[list[float]], db: list[list[float]], first_tol: float,
          tol: float) -> tuple[list[tuple[int, int]], float]:
    """Greedy growth from the first anchor (i, j): one pass over the candidate pairs (u, v) in
    index order, each added when all its edges to the matched pairs agree; returns the pairs and
    the sum of the edge discrepancies of the grown subgraph (m)."""
    n, m = len(da), len(db)
    matched = [(i, j)]
    used_a = [False] * n
    used_b = [False] * m
    used_a[i] = used_b[j] = True
    total = 0.0
    for u in range(n):
        if used_a[u]:
            continue
        du = da[u]
        for v in range(m):
            if used_b[v]:
                continue
            dv = db[v]
            # edge to the first anchor under the tight threshold
            gap = abs(du[i] - dv[j])
            if gap >= first_tol:
                continue
            cost = gap
            for a, b in matched[1:]:
                gap = abs(du[a] - dv[b])
                if gap >= tol:
                    break
                cost += gap
            else:
                matched.append((u, v))
                used_a[u] = used_b[v] = True
                total += cost
                break
    return matched, total


def greedy_align(
    ego_boxes: ArrayLike,
    collab_boxes: ArrayLike,
    *,
    ego_scores: ArrayLike | None = None,
    collab_scores: ArrayLike | None = None,
    ego_labels: ArrayLike | None = None,
    collab_labels: ArrayLike | None = None,
    config: GreedyConfig | None = None,
) -> AlignResult:
    """The greedy common-subgraph search of the FreeAlign authors' released code, on raw BEV
    centre distances (no GNN, no headings, no labels), then a rigid fit.

    The search, in pure Python loops on purpose (it is the baseline whose speed is compared;
    its time grows about as n^5):

    1. ``D_ego`` ``(N, N)`` and ``D_collab`` ``(M, M)`` are the centre distances (x, y only, m).
    2. Every ego / collaborator node pair ``(i, j)`` is tried as the first anchor.
    3. From it, the candidate pairs ``(u, v)`` (u and v both unmatched) are visited once, in
       index order (u outer, v inner); ``(u, v)`` is added when, strictly,
       ``|D_ego[u, i] - D_collab[v, j]| < first_anchor_tolerance_m`` (0.3 m) and
       ``|D_ego[u, a] - D_collab[v, b]| < edge_tolerance_m`` (0.5 m) for every other matched
       pair ``(a, b)``. So 0.3 m bounds the edges to the first anchor and 0.5 m all the others:
       our reading of the released code's two thresholds. Constraints only grow, so one pass
       reaches the greedy fixed point.
    4. The largest set over all first anchors wins; ties go to the lowest sum of edge
       discrepancies over the set's edges, then to the first anchor found.
    5. ``success`` iff the set has at least ``min_matches`` (4) pairs; the pose is a rigid
       :func:`~freealign.pose.kabsch_2d` fit on the matched centres. The released code fits a
       similarity (it also estimates a scale); a scale cannot differ between two metric sensors,
       so the rigid fit is used here and is never worse on correct matches.

    Distances cannot tell a layout from its mirror image, and there is no acceptance test beyond
    the minimum size.

    Args:
        ego_boxes: ``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` in the ego's frame (m, rad).
        collab_boxes: ``(M, 7)`` in the collaborator's frame.
        ego_scores, collab_scores, ego_labels, collab_labels: validated, unused.
        config: :class:`GreedyConfig`.

    Returns:
        :class:`~freealign.align.AlignResult`; ``matches`` ``(K, 2)`` sorted by ego index,
        ``score`` the mean edge discrepancy of the matched subgraph (m, lower is better; inf
        when nothing matched beyond the anchor).

    Raises:
        ValueError: bad boxes, scores or labels, more than ``config.max_boxes`` boxes, or a
            config of the wrong type.
    """
    cfg = _check_config(config, GreedyConfig, GreedyConfig())
    a, b = _inputs(ego_boxes, collab_boxes, ego_scores, collab_scores, ego_labels,
                   collab_labels, cfg.max_boxes)
    if len(a) < cfg.min_matches or len(b) < cfg.min_matches:
        return _rejected(f"too_few_boxes: ego has {len(a)}, collaborator {len(b)}; need at "
                         f"least {cfg.min_matches} each")
    da, db = _distance_lists(a), _distance_lists(b)
    best: list[tuple[int, int]] = []
    best_total = float("inf")
    for i in range(len(a)):
        for j in range(len(b)):
            matched, total = _grow(i, j, da, db, cfg.first_anchor_tolerance_m,
                                   cfg.edge_tolerance_m)
            if len(matched) > len(best) or (len(matched) == len(best) and total < best_total):
                best, best_total = matched, total
    matches = np.array(sorted(best), dtype=np.int64).reshape(-1, 2)
    k = len(matches)
    n_edges = k * (k - 1) // 2
    score = best_total / n_edges if n_edges else float("inf")
    if k < 2:
        return _rejected("no_common_subgraph: no two node pairs agree", matches=matches)
    fit = kabsch_2d(b[matches[:, 1]], a[matches[:, 0]])
    if k < cfg.min_matches:
        return _rejected(f"too_few_matches: the largest common subgraph has {k} nodes, need "
                         f"at least {cfg.min_matches}", matches=matches, score=score,
                         estimate=fit.transform)
    return _accepted(fit.transform, matches, score)
