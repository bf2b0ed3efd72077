"""MASS, multi-anchor subgraph search (FreeAlign, docs/design.md section 1 step 3), vectorized.

Given the salient-object graphs of the ego (n nodes) and of a collaborator (m nodes), find the
common subgraph: a one-to-one node correspondence whose edges agree.

1. Every one of the n x m node pairs is a candidate first anchor. Each is ranked by a node
   descriptor correlation: a histogram of the node's edges over (distance, direction in the
   node's heading frame), so ``S[i, j]`` approximates how many edges of i have a partner edge at j.
2. The best-ranked first anchors (all of them for small graphs, a budget for large ones) are
   expanded in one batch: the candidate set of a hypothesis is every pair (u, v) whose edges to
   all its anchors agree (distance within ``distance_tolerance_m``; edge directions within the
   heading tolerance where both headings are reliable). The next anchor is the best-ranked
   candidate at least ``min_anchor_separation_m`` from the anchors, up to ``max_anchors``.
3. The common subgraph grows with every candidate pair consistent with all anchors (one-to-one,
   lowest discrepancy first), then drops pairs inconsistent with what was already added.
4. Each finished subgraph is scored by ``eps = sum of edge discrepancies (m) / r ** p`` (r its
   size, p ``size_exponent``); lower is better.

:func:`search` runs steps 1-3 and returns a :class:`MassResult`; :func:`freealign.align` ranks its
candidates by their evidence (:class:`freealign.scoring.PairTables`) and finishes the best ones
(:meth:`MassResult.hypotheses`: the consistency pass and step 4).

Optionally (``MassConfig.feature_test``, off by default) every edge test of steps 2 and 3 also
requires learned edge features to agree: ``||W_ego[i, u] - W_collab[j, v]|| <= threshold``,
with ``W`` the ``(N, N, k)`` edge-feature tensor of a graph (e.g. :mod:`freealign.gnn`'s
EdgeGAT). With it off, the search is exactly the distance / heading one.

Cost: O(n m B) for the ranking (B descriptor bins, one matrix product), O(K n m) for the
expansion with K first anchors, K chosen so that K n m stays within ``expansion_budget``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from freealign._segments import first_per_group
from freealign._validation import check_positive
from freealign.graph import SalientGraph, half_turn_distance
from freealign.kernel import active as active_kernel
from freealign.kernel import compiled as compiled_kernels

__all__ = [
    "Candidates",
    "EdgeFeatureTest",
    "EdgeTests",
    "Hypothesis",
    "MassConfig",
    "MassResult",
    "anchor_ranking",
    "node_compatibility",
    "row_hash_weights",
    "search",
]


@runtime_checkable
class EdgeFeatureTest(Protocol):
    """Learned edge features and the distance within which two edges' features agree.

    Attributes:
        threshold: two edges agree when their feature vectors are at most this far apart
            (Euclidean, in feature units).
    """

    threshold: float

    def edge_features(self, graph: SalientGraph) -> NDArray[np.float32]:
        """``(N, N, k)`` float32 edge features of ``graph``; ``W[i, u]`` describes edge i-u."""
        ...


@dataclass(frozen=True, kw_only=True)
class MassConfig:
    """Parameters of the search.

    Attributes:
        distance_tolerance_m: two edges agree when their lengths differ by at most this (m).
        heading_tolerance_deg: tolerance on headings (deg, modulo 180) for reliable boxes; an
            edge direction is also allowed the angle the distance tolerance subtends. None
            ignores headings (distance-only MASS).
        max_anchors: the anchor list grows up to this many node pairs (>= 1; 1 is the
            single-anchor search of the paper's ablation, "anchor-based search off").
        min_anchor_separation_m: a new anchor lies at least this far from every anchor (m).
        size_exponent: p in eps = sum(eps_e) / r^p; larger favours larger subgraphs.
        expansion_budget: the batch of K first anchors is sized so that K * n * m stays below
            this many elements (bounds time and memory).
        min_first_anchors: expand at least this many first anchors whatever the budget.
        max_entries: the compatible (anchor, u, v) entries carried past the first anchor are
            bounded by this: the first anchors beyond it (lowest ranked first) are dropped,
            the best one always kept (bounds time on self-similar inputs, e.g. boxes stacked
            on one point, where every edge agrees with every other).
        max_hypotheses: how many distinct subgraphs are finished and returned.
        max_descriptor_distance_m: edges longer than this do not enter the ranking descriptor.
        feature_test: learned edge features that must also agree in the expansion and the
            consistency pass (:class:`EdgeFeatureTest`, e.g. ``freealign.gnn.load_pretrained()``);
            None (default) tests distances and headings only.
    """

    distance_tolerance_m: float = 0.5
    heading_tolerance_deg: float | None = 12.0
    max_anchors: int = 4
    min_anchor_separation_m: float = 2.0
    size_exponent: float = 3.0
    expansion_budget: int = 100_000
    min_first_anchors: int = 32
    max_entries: int = 1_000_000
    max_hypotheses: int = 2
    max_descriptor_distance_m: float = 150.0
    feature_test: EdgeFeatureTest | None = None

    def __post_init__(self) -> None:
        check_positive("distance_tolerance_m", self.distance_tolerance_m)
        check_positive("heading_tolerance_deg", self.heading_tolerance_deg, optional=True,
                       upper=90.0)
        check_positive("min_anchor_separation_m", self.min_anchor_separation_m)
        check_positive("size_exponent", self.size_exponent)
        check_positive("max_descriptor_distance_m", self.max_descriptor_distance_m)
        if self.max_anchors < 1:
            raise ValueError(f"max_anchors: expected >= 1, got {self.max_anchors}")
        if self.feature_test is not None:
            if not isinstance(self.feature_test, EdgeFeatureTest):
                raise ValueError("feature_test: expected None or an object with edge_features() "
                                 f"and threshold, got {type(self.feature_test).__name__}")
            check_positive("feature_test.threshold", self.feature_test.threshold)
        if (self.expansion_budget < 1 or self.min_first_anchors < 1 or self.max_hypotheses < 1
                or self.max_entries < 1):
            raise ValueError("expansion_budget, min_first_anchors, max_entries, max_hypotheses "
                             "must be >= 1")


@dataclass(frozen=True)
class Hypothesis:
    """One common subgraph.

    Attributes:
        matches: ``(r, 2)`` int, (ego index, collaborator index); the anchors come first.
        n_anchors: how many of the first rows are anchors.
        score: eps = sum of edge length discrepancies (m) / r^p; lower is better.
    """

    matches: NDArray[np.int64]
    n_anchors: int
    score: float

    @property
    def size(self) -> int:
        return int(self.matches.shape[0])


def node_compatibility(
    ga: SalientGraph, gb: SalientGraph, *, max_size_ratio: float | None = 2.0
) -> NDArray[np.bool_]:
    """``(n, m)`` mask of node pairs allowed to match: equal labels where both graphs have
    labels, and footprint lengths and widths within a factor ``max_size_ratio``."""
    ok = np.ones((ga.n_nodes, gb.n_nodes), dtype=bool)
    if ga.labels is not None and gb.labels is not None:
        ok &= ga.labels[:, None] == gb.labels[None, :]
    if max_size_ratio is not None:
        for col in (3, 4):
            ratio = ga.boxes[:, None, col] / gb.boxes[None, :, col]
            ok &= (ratio <= max_size_ratio) & (ratio >= 1.0 / max_size_ratio)
    return ok


def _descriptors(
    g: SalientGraph, bin_m: float, bin_rad: float | None, max_d: float, n_dist_bins: int,
    n_dir_bins: int, dilate: bool,
) -> tuple[NDArray[np.float32], NDArray[np.float32] | None]:
    """Per-node edge histograms: over distance ``(N, Bd)``, and over (distance, direction)
    ``(N, Bd * Ba)`` (None without headings). ``dilate`` spreads each count over the
    neighbouring bins, so a product of one plain and one dilated histogram counts near matches."""
    n = g.n_nodes
    D = g.distance.astype(np.float64)
    off = ~np.eye(n, dtype=bool) & (D <= max_d)
    rows, cols = np.nonzero(off)
    dbin = np.minimum((D[rows, cols] / bin_m).astype(np.int64), n_dist_bins - 1)
    shifts = (-1, 0, 1) if dilate else (0,)

    def histogram(keys: list[NDArray[np.int64]], width: int) -> NDArray[np.float32]:
        flat = np.concatenate(keys) if keys else np.zeros(0, dtype=np.int64)
        return np.bincount(flat, minlength=n * width).reshape(n, width).astype(np.float32)

    keys_d = []
    for s in shifts:
        b = dbin + s
        keep = (b >= 0) & (b < n_dist_bins)
        keys_d.append(rows[keep] * n_dist_bins + b[keep])
    hist_d = histogram(keys_d, n_dist_bins)
    if bin_rad is None:
        return hist_d, None
    abin = ((g.direction[rows, cols] + np.pi / 2) / bin_rad).astype(np.int64) % n_dir_bins
    width = n_dist_bins * n_dir_bins
    keys_da = []
    for s in shifts:
        b = dbin + s
        keep = (b >= 0) & (b < n_dist_bins)
        for t in shifts:
            a = (abin[keep] + t) % n_dir_bins
            keys_da.append(rows[keep] * width + b[keep] * n_dir_bins + a)
    return hist_d, histogram(keys_da, width)


def anchor_ranking(ga: SalientGraph, gb: SalientGraph, cfg: MassConfig) -> NDArray[np.float32]:
    """``(n, m)`` first-anchor scores: approximate count of agreeing edges (higher is better)."""
    tol = cfg.distance_tolerance_m
    max_d = cfg.max_descriptor_distance_m
    n_dist_bins = int(np.ceil(max_d / tol)) + 1
    use_heading = cfg.heading_tolerance_deg is not None
    bin_rad = np.radians(cfg.heading_tolerance_deg) if use_heading else None
    n_dir_bins = int(np.ceil(np.pi / bin_rad)) if use_heading else 1
    if use_heading:
        bin_rad = np.pi / n_dir_bins
    if active_kernel() == "numba":
        both = (ga.heading_reliable[:, None] & gb.heading_reliable[None, :] if use_heading
                else np.zeros((ga.n_nodes, gb.n_nodes), dtype=bool))
        m = gb.n_nodes
        # a count is below m when the dilation's direction bins are distinct (3 or more)
        small = m <= np.iinfo(np.int16).max and (not use_heading or n_dir_bins >= 3)
        counts = np.int16 if small else np.int32
        return compiled_kernels().anchor_scores(
            ga.distance, ga.direction, gb.distance, gb.direction, both, float(tol),
            float(max_d), n_dist_bins, np.float32(bin_rad if use_heading else 1.0), n_dir_bins,
            use_heading, np.zeros((n_dist_bins, m), counts),
            np.zeros((n_dist_bins * n_dir_bins if use_heading else 1, m), counts))
    ha_d, ha_da = _descriptors(ga, tol, bin_rad, max_d, n_dist_bins, n_dir_bins, dilate=False)
    hb_d, hb_da = _descriptors(gb, tol, bin_rad, max_d, n_dist_bins, n_dir_bins, dilate=True)
    score = ha_d @ hb_d.T
    if use_heading:
        both = ga.heading_reliable[:, None] & gb.heading_reliable[None, :]
        if both.any():
            score = np.where(both, ha_da @ hb_da.T, score)
    return score


class EdgeTests:
    """The edge tests of one graph pair: which (u, v) agree with anchors (ia, ib), in batches
    ``(K, n, m)`` or entry by entry, under the distance, heading and optional feature tests.

    Small graphs keep a table of every anchor (computed once); large ones compute each batch."""

    def __init__(self, ga: SalientGraph, gb: SalientGraph, node_ok: NDArray[np.bool_],
                 cfg: MassConfig):
        self.ga, self.gb, self.node_ok, self.cfg = ga, gb, node_ok, cfg
        self.tol = np.float32(cfg.distance_tolerance_m)
        self.use_heading = cfg.heading_tolerance_deg is not None
        if self.use_heading:
            base = np.radians(cfg.heading_tolerance_deg)
            with np.errstate(divide="ignore"):
                slack = np.arcsin(np.minimum(1.0, cfg.distance_tolerance_m / ga.distance))
            self.angle_tol_a = (base + slack).astype(np.float32)
            self.pair_reliable = (
                ga.heading_reliable[:, None] & gb.heading_reliable[None, :]
            )

        self.features: tuple[NDArray[np.float32], NDArray[np.float32]] | None = None
        if cfg.feature_test is not None:
            self.features = (_checked_features(cfg.feature_test, ga, "ego"),
                             _checked_features(cfg.feature_test, gb, "collaborator"))
            self.feature_tol2 = np.float32(cfg.feature_test.threshold) ** 2

        self.table: tuple[NDArray[np.bool_], NDArray[np.float32]] | None = None

    def compat(self, ia: NDArray[np.int64], ib: NDArray[np.int64]
               ) -> tuple[NDArray[np.bool_], NDArray[np.float32]]:
        """For anchors ``(ia[k], ib[k])``: which (u, v) are compatible ``(K, n, m)`` and the
        edge length discrepancy ``(K, n, m)`` (m). Small graphs read a table of every anchor
        computed on the first call; large ones compute the batch (the same values)."""
        n, m = self.ga.n_nodes, self.gb.n_nodes
        if self.table is None and (n * m) ** 2 <= self.cfg.expansion_budget:
            every = np.arange(n * m)
            self.table = self._compute(every // m, every % m)
        if self.table is not None:
            flat = ia * m + ib
            return self.table[0][flat], self.table[1][flat]
        return self._compute(ia, ib)

    def compat_entries(self, a: NDArray[np.int64], b: NDArray[np.int64], u: NDArray[np.int64],
                       v: NDArray[np.int64]) -> tuple[NDArray[np.bool_], NDArray[np.float32]]:
        """Element-wise form of :meth:`compat` ``(P,)``: does edge (a, u) agree with (b, v)?
        (The pairs (u, v) are assumed node-compatible already.)"""
        ga, gb = self.ga, self.gb
        diff = np.abs(ga.distance[a, u] - gb.distance[b, v])
        ok = (diff <= self.tol) & (u != a) & (v != b)
        if self.use_heading:
            tol = self.angle_tol_a[a, u]
            anchor_rel = self.pair_reliable[a, b]
            ok &= ~anchor_rel | (half_turn_distance(ga.direction[a, u], gb.direction[b, v]) <= tol)
            ok &= ~self.pair_reliable[u, v] | (
                half_turn_distance(ga.direction[u, a], gb.direction[v, b]) <= tol)
        if self.features is not None:
            Wa, Wb = self.features
            ok &= ((Wa[a, u] - Wb[b, v]) ** 2).sum(axis=-1) <= self.feature_tol2
        return ok, diff

    def _compute(self, ia: NDArray[np.int64], ib: NDArray[np.int64]
                 ) -> tuple[NDArray[np.bool_], NDArray[np.float32]]:
        ga, gb = self.ga, self.gb
        Da = ga.distance[ia]
        diff = np.abs(Da[:, :, None] - gb.distance[ib][:, None, :])
        ok = diff <= self.tol
        ok &= self.node_ok[None]
        if self.use_heading:
            tol_a = self.angle_tol_a[ia][:, :, None]
            anchor_rel = self.pair_reliable[ia, ib]
            if anchor_rel.any():
                ang = half_turn_distance(ga.direction[ia][:, :, None],
                                         gb.direction[ib][:, None, :])
                ok &= ~anchor_rel[:, None, None] | (ang <= tol_a)
            ang = half_turn_distance(ga.direction[:, ia].T[:, :, None],
                                     gb.direction[:, ib].T[:, None, :])
            ok &= ~self.pair_reliable[None] | (ang <= tol_a)
        if self.features is not None:
            ok &= self._feature_distance2(ia, ib) <= self.feature_tol2
        k = np.arange(len(ia))
        ok[k, ia, :] = False
        ok[k, :, ib] = False
        return ok, diff

    def _feature_distance2(self, ia: NDArray[np.int64], ib: NDArray[np.int64]
                           ) -> NDArray[np.float32]:
        """``(K, n, m)`` squared feature distance of edge (ia[k], u) to edge (ib[k], v)."""
        Wa, Wb = self.features
        Fa, Fb = Wa[ia], Wb[ib]
        cross = np.matmul(Fa, Fb.transpose(0, 2, 1))
        return (Fa**2).sum(-1)[:, :, None] + (Fb**2).sum(-1)[:, None, :] - 2.0 * cross


def _checked_features(test: EdgeFeatureTest, g: SalientGraph, side: str) -> NDArray[np.float32]:
    W = np.asarray(test.edge_features(g), dtype=np.float32)
    n = g.n_nodes
    if W.ndim != 3 or W.shape[:2] != (n, n):
        raise ValueError(f"feature_test: expected {side} edge features of shape ({n}, {n}, k), "
                         f"got {W.shape}")
    return W


def _edge_tolerances(edges: EdgeTests) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """The heading tolerances ``(n, n)`` and reliable pairs ``(n, m)`` the compiled kernels
    take (zeros without the heading test)."""
    if edges.use_heading:
        return edges.angle_tol_a, edges.pair_reliable
    n, m = edges.ga.n_nodes, edges.gb.n_nodes
    return np.zeros((n, n), np.float32), np.zeros((n, m), bool)


def _finish(
    anchors: list[tuple[int, int]], grown: NDArray[np.int64], edges: EdgeTests
) -> Hypothesis:
    """Drop grown pairs inconsistent with the rest (worst first) and score the subgraph."""
    ga, gb, cfg = edges.ga, edges.gb, edges.cfg
    pairs = np.concatenate([np.asarray(anchors, dtype=np.int64).reshape(-1, 2), grown])
    n_anchor = len(anchors)
    u, v = pairs[:, 0], pairs[:, 1]
    if edges.features is None and active_kernel() == "numba":
        angle_tol, reliable = _edge_tolerances(edges)
        keep, total32 = compiled_kernels().finish_pass(
            ga.distance, gb.distance, ga.direction, gb.direction, angle_tol, reliable,
            np.ascontiguousarray(u), np.ascontiguousarray(v), n_anchor, edges.tol,
            edges.use_heading)
        pairs = pairs[keep]
        r = len(pairs)
        score = float(total32) / 2.0 / r**cfg.size_exponent if r else float("inf")
        return Hypothesis(matches=pairs, n_anchors=n_anchor, score=score)
    diff = np.abs(ga.distance[u][:, u] - gb.distance[v][:, v])
    bad = diff > edges.tol
    if edges.use_heading:
        tol = edges.angle_tol_a[u][:, u]
        ang = half_turn_distance(ga.direction[u][:, u], gb.direction[v][:, v])
        rel = edges.pair_reliable[u, v]
        bad |= rel[:, None] & (ang > tol)
        bad |= bad.T
    if edges.features is not None:
        Wa, Wb = edges.features
        bad |= ((Wa[u][:, u] - Wb[v][:, v]) ** 2).sum(axis=-1) > edges.feature_tol2
        bad |= bad.T
    np.fill_diagonal(bad, False)
    keep = np.ones(len(pairs), dtype=bool)
    counts = bad.sum(axis=1)
    while counts[n_anchor:].max(initial=0) > 0:
        worst = n_anchor + int(np.argmax(counts[n_anchor:]))
        keep[worst] = False
        counts -= bad[:, worst]
        counts[worst] = 0
        bad[worst, :] = False
        bad[:, worst] = False
    pairs = pairs[keep]
    r = len(pairs)
    kept = np.flatnonzero(keep)
    total = float(diff[kept][:, kept].sum()) / 2.0
    score = total / r**cfg.size_exponent if r else float("inf")
    return Hypothesis(matches=pairs, n_anchors=n_anchor, score=score)


def _hash_weights(n: int) -> NDArray[np.uint64]:
    return np.random.default_rng(0).integers(1, 2**63, size=n, dtype=np.uint64)


_HASH_WEIGHTS = _hash_weights(1024)


def row_hash_weights(n: int) -> NDArray[np.uint64]:
    """``(n,)`` the weights :meth:`Candidates.unique` hashes rows of ``n`` partners with."""
    return _HASH_WEIGHTS[:n] if n <= len(_HASH_WEIGHTS) else _hash_weights(n)


@dataclass(frozen=True)
class Candidates:
    """The K subgraphs MASS grew from its first anchors, before the consistency pass.

    Attributes:
        partner: ``(K, n)`` int, the collaborator node matched to each ego node, -1 if none.
        anchors_a, anchors_b: ``(K, A)`` int, the anchors in the order they were chosen (-1
            past ``n_anchor``).
        n_anchor: ``(K,)`` how many anchors each subgraph has.
        discrepancy: ``(K, n)`` mean edge discrepancy (m) of each grown pair to the anchors
            (0 for anchors, inf where there is no partner).
    """

    partner: NDArray[np.int64]
    anchors_a: NDArray[np.int64]
    anchors_b: NDArray[np.int64]
    n_anchor: NDArray[np.int64]
    discrepancy: NDArray[np.float32]

    @cached_property
    def size(self) -> NDArray[np.int64]:
        """``(K,)`` number of matched pairs of each subgraph (computed once)."""
        return (self.partner >= 0).sum(axis=1)

    def largest(self, limit: int) -> Candidates:
        """The ``limit`` largest candidates (stable: ties keep their order)."""
        if len(self.partner) <= limit:
            return self
        keep = np.sort(np.argsort(-self.size, kind="stable")[:limit])
        return self._subset(keep)

    def _subset(self, keep: NDArray[np.int64]) -> Candidates:
        return Candidates(self.partner[keep], self.anchors_a[keep], self.anchors_b[keep],
                          self.n_anchor[keep], self.discrepancy[keep])

    def unique(self) -> Candidates:
        """The same candidates without repeats of one match set (the first one kept)."""
        # rows hashed to one uint64 each (random weights, wrapping sums); two different rows
        # collide with probability about 2^-64, which would only drop a candidate
        weights = row_hash_weights(self.partner.shape[1])
        if active_kernel() == "numba":
            return self._subset(compiled_kernels().first_of_each_row(self.partner, weights))
        keys = ((self.partner + 1).astype(np.uint64) * weights[None]).sum(axis=1)
        _, first = np.unique(keys, return_index=True)
        return self._subset(np.sort(first))


@dataclass(frozen=True)
class MassResult:
    """What :func:`search` grew: the candidate subgraphs and the edge tests that grew them.

    Attributes:
        candidates: the K subgraphs, one per first anchor kept.
        edges: the edge tests of this graph pair (reused by the consistency pass).
    """

    candidates: Candidates
    edges: EdgeTests

    def finish(self, k: int) -> Hypothesis:
        """Step 3's consistency pass and step 4's score for candidate subgraph ``k``."""
        c = self.candidates
        na = int(c.n_anchor[k])
        anchors = list(zip(c.anchors_a[k, :na].tolist(), c.anchors_b[k, :na].tolist()))
        grown_mask = c.partner[k] >= 0
        grown_mask[c.anchors_a[k, :na]] = False
        us = np.flatnonzero(grown_mask)
        order = np.argsort(c.discrepancy[k, us], kind="stable")
        grown = np.stack([us[order], c.partner[k, us[order]]], axis=1).reshape(-1, 2)
        return _finish(anchors, grown.astype(np.int64), self.edges)

    def hypotheses(self, priority: NDArray, limit: int) -> list[Hypothesis]:
        """Up to ``limit`` distinct candidates (as match sets) of two or more pairs, highest
        ``priority`` ``(K,)`` first, finished; those that keep two or more pairs, in that order."""
        chosen: list[int] = []
        seen: set[bytes] = set()
        size = self.candidates.size
        for k in np.argsort(-priority, kind="stable"):
            if len(chosen) >= limit:
                break
            if size[k] < 2:
                continue
            key = self.candidates.partner[k].tobytes()
            if key not in seen:
                seen.add(key)
                chosen.append(int(k))
        if self.edges.features is None and active_kernel() == "numba":
            finished = self._finish_compiled(np.array(chosen, dtype=np.int64))
        else:
            finished = [self.finish(k) for k in chosen]
        return [h for h in finished if h.size >= 2]

    @property
    def finish_arguments(self) -> tuple:
        """The table and scalar arguments of the compiled consistency pass
        (:func:`freealign._numba.finish_candidates` before and after the candidates): both
        graphs' distances and directions, the heading tolerances and reliable pairs, the
        distance tolerance and whether headings are tested."""
        edges = self.edges
        angle_tol, reliable = _edge_tolerances(edges)
        return (edges.ga.distance, edges.gb.distance, edges.ga.direction, edges.gb.direction,
                angle_tol, reliable, edges.tol, edges.use_heading)

    def _finish_compiled(self, chosen: NDArray[np.int64]) -> list[Hypothesis]:
        """:meth:`finish` of each candidate ``chosen`` in one call of the compiled kernel
        (:func:`freealign._numba.finish_candidates`)."""
        edges, c = self.edges, self.candidates
        *tables, tol, use_heading = self.finish_arguments
        pairs, offsets, totals = compiled_kernels().finish_candidates(
            *tables, c.partner, c.anchors_a, c.anchors_b, c.n_anchor, c.discrepancy, chosen, tol,
            use_heading)
        out = []
        for i, k in enumerate(chosen.tolist()):
            rows = pairs[offsets[i]:offsets[i + 1]]
            r = len(rows)
            score = float(totals[i]) / 2.0 / r**edges.cfg.size_exponent if r else float("inf")
            out.append(Hypothesis(matches=rows, n_anchors=int(c.n_anchor[k]), score=score))
        return out


def search(
    ga: SalientGraph, gb: SalientGraph, node_ok: NDArray[np.bool_], cfg: MassConfig,
    ranking: NDArray[np.float32] | None = None,
) -> MassResult | None:
    """Steps 1-3 of MASS for a batch of first anchors: the subgraphs grown, before the
    consistency pass (:meth:`MassResult.finish`); None when nothing can anchor.

    Args:
        ga, gb: the ego's (n nodes) and the collaborator's (m nodes) graphs.
        node_ok: ``(n, m)`` node pairs allowed to match (:func:`node_compatibility`).
        cfg: the search parameters.
        ranking: ``(n, m)`` :func:`anchor_ranking` of these graphs under ``cfg``, when already
            computed (it does not depend on ``node_ok``).
    """
    n, m = ga.n_nodes, gb.n_nodes
    if n < 2 or m < 2 or not node_ok.any():
        return None
    if ranking is None:
        ranking = anchor_ranking(ga, gb, cfg)
    max_first = max(cfg.min_first_anchors, cfg.expansion_budget // (n * m))
    edges = EdgeTests(ga, gb, node_ok, cfg)
    if cfg.feature_test is None and active_kernel() == "numba":
        return MassResult(_grow_compiled(edges, ranking, max_first), edges)
    ranking = np.where(node_ok, ranking, -1.0).astype(np.float32)
    n_first = int(min(node_ok.sum(), max_first))
    flat = np.argsort(-ranking, axis=None, kind="stable")[:n_first]
    ia, ib = np.unravel_index(flat, (n, m))
    ia, ib = ia.astype(np.int64), ib.astype(np.int64)

    cand, disc = edges.compat(ia, ib)
    per_anchor = cand.reshape(len(ia), -1).sum(axis=1)
    if per_anchor.sum() > cfg.max_entries:
        # first anchors come best ranked first: keep the prefix that fits (at least one)
        keep = max(1, int(np.searchsorted(np.cumsum(per_anchor), cfg.max_entries, side="right")))
        ia, ib, cand, disc = ia[:keep], ib[:keep], cand[:keep], disc[:keep]
    n_first = len(ia)
    # from here on only the compatible (anchor, u, v) entries are carried: a sparse list
    kk, uu, vv = np.nonzero(cand)
    dd = disc[kk, uu, vv]
    md = ga.distance[ia[kk], uu]
    anchors_a = [ia]
    anchors_b = [ib]
    active = np.ones(n_first, dtype=bool)
    n_anchor = np.ones(n_first, dtype=np.int64)
    sep = np.float32(cfg.min_anchor_separation_m)
    for _ in range(cfg.max_anchors - 1):
        allowed = np.flatnonzero((md >= sep) & active[kk])
        if len(allowed) == 0:
            break
        score = ranking[uu[allowed], vv[allowed]]
        pick = allowed[first_per_group(kk[allowed], -score, uu[allowed] * m + vv[allowed])]
        found = np.zeros(n_first, dtype=bool)
        found[kk[pick]] = True
        nu = np.full(n_first, -1, dtype=np.int64)
        nv = np.full(n_first, -1, dtype=np.int64)
        nu[kk[pick]], nv[kk[pick]] = uu[pick], vv[pick]
        moving = found[kk]
        ok, diff = edges.compat_entries(nu[kk[moving]], nv[kk[moving]], uu[moving], vv[moving])
        keep = ~moving
        keep[moving] = ok
        dd[moving] += diff
        md[moving] = np.minimum(md[moving], ga.distance[nu[kk[moving]], uu[moving]])
        kk, uu, vv, dd, md = kk[keep], uu[keep], vv[keep], dd[keep], md[keep]
        n_anchor[found] += 1
        anchors_a.append(nu)
        anchors_b.append(nv)
        active &= found

    mean = dd / n_anchor[kk]
    best_for_u = first_per_group(kk * n + uu, mean, vv)
    best_for_v = first_per_group(kk * m + vv, mean, uu)
    mutual = np.intersect1d(best_for_u, best_for_v, assume_unique=True)
    partner = np.full((n_first, n), -1, dtype=np.int64)
    discrepancy = np.full((n_first, n), np.inf, dtype=np.float32)
    partner[kk[mutual], uu[mutual]] = vv[mutual]
    discrepancy[kk[mutual], uu[mutual]] = mean[mutual]
    k_all = np.arange(n_first)
    A = np.stack(anchors_a, axis=1)
    B = np.stack(anchors_b, axis=1)
    rows = np.repeat(k_all[:, None], A.shape[1], axis=1)
    valid = A >= 0
    partner[rows[valid], A[valid]] = B[valid]
    discrepancy[rows[valid], A[valid]] = 0.0
    return MassResult(Candidates(partner, A, B, n_anchor, discrepancy), edges)


def _grow_compiled(edges: EdgeTests, ranking: NDArray[np.float32], max_first: int
                   ) -> Candidates:
    """Steps 1-3 of :func:`search` (the ``max_first`` best ranked allowed first anchors on) on
    the compiled kernel (:func:`freealign._numba.grow`): the same candidates as the numpy code
    of :func:`search`."""
    ga, gb, cfg = edges.ga, edges.gb, edges.cfg
    angle_tol, reliable = _edge_tolerances(edges)
    partner, discrepancy, A, B, n_anchor = compiled_kernels().grow(
        ga.distance, gb.distance, ga.direction, gb.direction, angle_tol, reliable,
        edges.node_ok, ranking, max_first, edges.tol,
        np.float32(cfg.min_anchor_separation_m), edges.use_heading, cfg.max_anchors,
        cfg.max_entries)
    return Candidates(partner, A, B, n_anchor, discrepancy)
