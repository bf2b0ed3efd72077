"""The compiled kernels of :mod:`freealign.kernel`'s ``"numba"`` path (imports numba).

Each function computes what its numpy reference computes, in the same floating-point types and
order of operations (float32 where the reference is float32, no fast-math). Two things differ
in the last bit only: ``arctan2`` and ``exp`` come from the C library, where numpy on a CPU with
AVX-512 uses its own SIMD versions (they differ by one unit in the last place on a few percent
of inputs; ``sin``, ``cos``, ``log`` and ``sqrt`` agree), and the rigid fit of a match list sums
in a loop where the reference calls BLAS. The sub-frame fit's Gauss-Newton steps solve their
least squares by Householder QR where the reference calls LAPACK (:func:`_least_squares`).
Both paths give the same candidates, matches and verdicts, and transforms within 1e-9
(``tests/core/test_kernel.py``):

* :func:`anchor_scores`: :func:`freealign.mass.anchor_ranking` (the edge histograms and their
  products; integer counts, so exact);
* :func:`grow`: the expansion of :func:`freealign.mass.search` (its first anchors,
  :func:`best_ranked`; edge tests against the first anchor, the next anchors, the mutual
  best pairs), one first anchor at a time in O(n m) memory instead of the reference's
  ``(K, n, m)`` batch;
* :func:`first_of_each_row`: the repeats :meth:`freealign.mass.Candidates.unique` drops;
* :func:`finish_candidates`: the consistency pass and score of the chosen candidates
  (:meth:`freealign.mass.MassResult.finish`), all in one call;
* :func:`rank_grown`: everything :func:`freealign.align.rank_hypotheses` does after the
  expansion (the repeats and the largest, the candidates' scores, the hypotheses chosen,
  finished and scored again), in one call;
* :func:`associate`: :meth:`freealign.scoring.PairTables.associate` (mutual nearest neighbours
  within the gate under each of K transforms; every pair tested on small inputs, the pairs
  of neighbouring cells of a grid on large ones);
* :func:`score_partners` / :func:`score_transforms`: :meth:`freealign.scoring.PairTables.score`
  and ``score_transforms`` in one call each (the Kabsch fits, the association and the
  evidence of every candidate);
* :func:`refine`: the fit / re-associate loop of :func:`freealign.align.align` with the Kabsch
  fit; :func:`pose_judgement`: :func:`freealign.align.evidence_under` (the tables, the
  association, that loop and the evidence) and what :func:`freealign.align.refined_alignment`
  judges of it, in one call;
* :func:`transforms_differ`: :func:`freealign.align.transforms_differ` against one transform;
  :func:`distinct_transforms`: :func:`freealign.align.distinct_transforms` in one call;
* :func:`visible_count`: :meth:`freealign.scoring.PairTables.n_visible`;
* :func:`window_refit`, :func:`window_transforms`, :func:`window_associate`,
  :func:`window_terms`, :func:`link_tracks`, :func:`side_tracks`, :func:`velocity_evidence`,
  :func:`side_object_evidence`: the link tracker's re-association, joint refit, evidence
  terms, object tracks, velocity and object evidence over its window, in one call each;
* :func:`frame_motion`, :func:`frame_tracks`, :func:`track_lines`: the temporal search's
  short tracks (:func:`freealign.temporal.tracks.estimate_motion`: a frame's tracks and their
  least-squares lines in one call, on the reference's centres in the common frame), with
  :func:`associate_centres` (:func:`freealign.temporal.tracks.associate_frames`) and its
  assignment, :func:`assignment` (``scipy.optimize.linear_sum_assignment``'s method and
  tie-breaks);
* :func:`subframe_refine`, :func:`subframe_fit`, :func:`subframe_gauss_newton`: the sub-frame
  fit alternated with re-association, the fit and its Gauss-Newton steps
  (:func:`freealign.temporal.subframe.refine_subframe`, ``fit_subframe``), their least
  squares by :func:`_least_squares` (LAPACK's, as numpy's, where the system is
  ill-conditioned).
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = [
    "anchor_scores",
    "assignment",
    "associate",
    "associate_centres",
    "associate_in_cells",
    "associate_pairwise",
    "best_ranked",
    "distinct_transforms",
    "finish_candidates",
    "first_of_each_row",
    "frame_motion",
    "frame_tracks",
    "grow",
    "link_tracks",
    "pose_judgement",
    "rank_grown",
    "refine",
    "score_partners",
    "score_transforms",
    "side_object_evidence",
    "side_tracks",
    "subframe_fit",
    "subframe_gauss_newton",
    "subframe_refine",
    "track_lines",
    "transforms_differ",
    "transforms_differ_all",
    "velocity_evidence",
    "visible_count",
    "window_associate",
    "window_refit",
    "window_terms",
    "window_transforms",
]

_PI32 = np.float32(np.pi)
_HALF_PI32 = np.float32(np.pi / 2)
_PI32_AS_64 = float(np.float32(np.pi))

GRID_MIN_PAIRS = 4096
"""From this many node pairs (n m) on, :func:`associate` looks up the ego's boxes near each
moved collaborator box in a grid of cells (:func:`associate_in_cells`), in O(K (n + m)) for
spread-out boxes, instead of testing every pair (:func:`associate_pairwise`), and :func:`grow`
finds a first anchor's agreeing edges by bisection among the collaborator's edges sorted by
length, instead of testing every pair (the same results)."""


@numba.njit(cache=True, nogil=True)
def _edge_bins(D, direction, bin_m, max_d, n_dist_bins, bin_rad32, n_dir_bins, use_heading):
    """The distance bin and the direction bin of every edge i -> u (u != i, length <= max_d);
    -1 where the edge is left out of the descriptor."""
    n = D.shape[0]
    dbin = np.full((n, n), -1, np.int64)
    abin = np.zeros((n, n), np.int64)
    for i in range(n):
        for u in range(n):
            d = np.float64(D[i, u])
            if u == i or not d <= max_d:
                continue
            b = np.int64(d / bin_m)
            dbin[i, u] = min(b, n_dist_bins - 1)
            if use_heading:
                a = np.int64((direction[i, u] + _HALF_PI32) / bin_rad32)
                abin[i, u] = a % n_dir_bins
    return dbin, abin


@numba.njit(cache=True, nogil=True)
def anchor_scores(Da, dirA, Db, dirB, both_reliable, bin_m, max_d, n_dist_bins, bin_rad32,
                  n_dir_bins, use_heading, hist_d, hist_da):
    """``(n, m)`` float32 first-anchor scores of :func:`freealign.mass.anchor_ranking`: per
    node pair, the product of the ego node's edge histogram with the collaborator node's
    dilated one, over (distance, direction) where both headings are reliable, over distance
    elsewhere. ``hist_d`` ``(n_dist_bins, m)`` and ``hist_da`` ``(n_dist_bins * n_dir_bins,
    m)`` (``(1, m)`` without headings) are zeros to count the collaborator's edges in, of an
    integer type that holds ``m - 1`` (a count is at most that with ``n_dir_bins >= 3``: an
    edge adds one to each of up to 3 x 3 distinct cells of its column): int16 while it can, so
    that the products, which read a row of them per cell of the ego node's histogram (once
    for all its edges in that cell, times their count), stream half the memory of int32."""
    n, m = Da.shape[0], Db.shape[0]
    da, aa = _edge_bins(Da, dirA, bin_m, max_d, n_dist_bins, bin_rad32, n_dir_bins,
                        use_heading)
    db, ab = _edge_bins(Db, dirB, bin_m, max_d, n_dist_bins, bin_rad32, n_dir_bins,
                        use_heading)
    for j in range(m):
        for v in range(m):
            b0 = db[j, v]
            if b0 < 0:
                continue
            for s in range(-1, 2):
                b = b0 + s
                if b < 0 or b >= n_dist_bins:
                    continue
                hist_d[b, j] += 1
                if use_heading:
                    for t in range(-1, 2):
                        a = (ab[j, v] + t + n_dir_bins) % n_dir_bins
                        hist_da[b * n_dir_bins + a, j] += 1
    out = np.zeros((n, m), np.float32)
    acc_d = np.zeros(m, np.int32)
    acc_da = np.zeros(m, np.int32)
    # the ego node's own histogram, as counts of the cells its edges fall in: edges that share
    # a cell (repeated layouts, parking lots) read the collaborator's row once
    count_d = np.zeros(n_dist_bins, np.int32)
    count_da = np.zeros(n_dist_bins * n_dir_bins, np.int32)
    cells_d = np.empty(n, np.int64)
    cells_da = np.empty(n, np.int64)
    for i in range(n):
        # only the histogram each column reads: (distance, direction) where both headings
        # are reliable, distance elsewhere (counts are integers: the sums are exact)
        need_da = False
        need_d = False
        for j in range(m):
            if both_reliable[i, j]:
                need_da = True
            else:
                need_d = True
        n_d = n_da = 0
        for u in range(n):
            b = da[i, u]
            if b < 0:
                continue
            if need_d:
                if count_d[b] == 0:
                    cells_d[n_d] = b
                    n_d += 1
                count_d[b] += 1
            if need_da:
                cell = b * n_dir_bins + aa[i, u]
                if count_da[cell] == 0:
                    cells_da[n_da] = cell
                    n_da += 1
                count_da[cell] += 1
        # the two histograms' loops are written out: as one helper function called twice, the
        # ranking took 40-60 % longer (n = 40: 0.062 -> 0.098 ms; the 512-box grid 18 -> 25 ms)
        acc_d[:] = 0
        acc_da[:] = 0
        for e in range(n_d):
            b = cells_d[e]
            c = count_d[b]
            count_d[b] = 0
            row = hist_d[b]
            for j in range(m):
                acc_d[j] += c * row[j]
        for e in range(n_da):
            cell = cells_da[e]
            c = count_da[cell]
            count_da[cell] = 0
            row = hist_da[cell]
            for j in range(m):
                acc_da[j] += c * row[j]
        for j in range(m):
            out[i, j] = np.float32(acc_da[j] if both_reliable[i, j] else acc_d[j])
    return out


@numba.njit(cache=True, nogil=True)
def _half_turn32(a, b):
    d = abs(a - b)
    return min(d, _PI32 - d)


@numba.njit(cache=True, nogil=True)
def _directions_agree(anchor_reliable, pair_reliable, out_a, out_b, back_a, back_b, tol):
    """The heading tests of edge (a, u) against (b, v) given their directions (rad, float32):
    out of the anchor where the anchor pair's headings are reliable, back to it where the
    pair (u, v)'s are (:meth:`freealign.mass.EdgeTests.compat_entries`)."""
    if anchor_reliable and not _half_turn32(out_a, out_b) <= tol:
        return False
    return not pair_reliable or _half_turn32(back_a, back_b) <= tol


@numba.njit(cache=True, nogil=True)
def best_ranked(ranking, node_ok, k):
    """The flat indices of the ``k`` best of ``ranking`` ``(n, m)`` where ``node_ok`` (-1
    elsewhere), best first, ties in index order: the head of the stable descending argsort
    of :func:`freealign.mass.search`'s first anchors, by a partition instead of a full sort."""
    n, m = ranking.shape
    flat = np.empty(n * m, np.float32)
    for i in range(n):
        for j in range(m):
            flat[i * m + j] = -ranking[i, j] if node_ok[i, j] else np.float32(1.0)
    if k < flat.size:
        within = np.flatnonzero(flat <= np.partition(flat, k - 1)[k - 1])
    else:
        within = np.arange(flat.size)
    return within[np.argsort(flat[within], kind="mergesort")[:k]]


@numba.njit(cache=True, nogil=True)
def _first_not_below(lengths, x, tol):
    """The first index of ascending float32 ``lengths`` whose ``x - lengths[i]`` is not above
    ``tol`` (float32 arithmetic, as the edge test's)."""
    lo, hi = 0, lengths.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if x - lengths[mid] > tol:
            lo = mid + 1
        else:
            hi = mid
    return lo


@numba.njit(cache=True, nogil=True)
def _first_above(lengths, x, tol):
    """The first index of ascending float32 ``lengths`` whose ``lengths[i] - x`` is above
    ``tol``."""
    lo, hi = 0, lengths.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if lengths[mid] - x > tol:
            hi = mid
        else:
            lo = mid + 1
    return lo


@numba.njit(cache=True, nogil=True)
def grow(Da, Db, dirA, dirB, angle_tol, pair_reliable, node_ok, ranking, max_first, tol, sep,
         use_heading, max_anchors, max_entries):
    """The expansion of :func:`freealign.mass.search` from its first anchors, the
    ``max_first`` best ranked allowed node pairs (:func:`best_ranked`; fewer when fewer are
    allowed), best first: returns ``partner (K', n)``, ``discrepancy (K', n)`` float32, the
    anchors ``A, B (K', W)`` (-1 past each one's count) and ``n_anchor (K',)``, with ``K'``
    the first anchors kept under ``max_entries`` and ``W`` the most anchors any one got."""
    n, m = Da.shape[0], Db.shape[0]
    flat = best_ranked(ranking, node_ok, min(max_first, np.count_nonzero(node_ok)))
    ia, ib = flat // m, flat % m
    K = ia.shape[0]
    partner = np.full((K, n), -1, np.int64)
    discrepancy = np.full((K, n), np.inf, np.float32)
    A = np.full((K, max_anchors), -1, np.int64)
    B = np.full((K, max_anchors), -1, np.int64)
    n_anchor = np.ones(K, np.int64)
    eu = np.empty(n * m, np.int64)
    ev = np.empty(n * m, np.int64)
    edd = np.empty(n * m, np.float32)
    emd = np.empty(n * m, np.float32)
    best_u = np.empty(n, np.int64)
    best_v = np.empty(m, np.int64)
    mean = np.empty(n * m, np.float64)
    total = 0
    kept = 0
    width = 1
    by_length = n * m >= GRID_MIN_PAIRS
    lengths = np.empty(m, Db.dtype)
    by = np.arange(m)
    for k in range(K):
        a, b = ia[k], ib[k]
        anchor_reliable = use_heading and pair_reliable[a, b]
        count = 0
        if by_length:
            # the collaborator's edges from b by length: those within tol of an ego edge are
            # one run of them (float32 differences are monotone), found by bisection
            by = np.argsort(Db[b], kind="mergesort")  # equal lengths in ascending v
            for j in range(m):
                lengths[j] = Db[b, by[j]]
        for u in range(n):
            if u == a:
                continue
            lo, hi = 0, m
            if by_length:
                x = Da[a, u]
                lo = _first_not_below(lengths, x, tol)
                hi = _first_above(lengths, x, tol)
            start = count
            for j in range(lo, hi):
                v = by[j]
                if v == b or not node_ok[u, v]:
                    continue
                diff = abs(Da[a, u] - Db[b, v])
                if not diff <= tol or (use_heading and not _directions_agree(
                        anchor_reliable, pair_reliable[u, v], dirA[a, u], dirB[b, v],
                        dirA[u, a], dirB[v, b], angle_tol[a, u])):
                    continue
                eu[count] = u
                ev[count] = v
                edd[count] = diff
                emd[count] = Da[a, u]
                count += 1
            if by_length:  # back in ascending v, the pairwise order (insertion: runs are short)
                for e in range(start + 1, count):
                    v, d = ev[e], edd[e]
                    f = e
                    while f > start and ev[f - 1] > v:
                        ev[f], edd[f] = ev[f - 1], edd[f - 1]
                        f -= 1
                    ev[f], edd[f] = v, d
        total += count
        if k > 0 and total > max_entries:
            break
        kept = k + 1
        A[k, 0], B[k, 0] = a, b
        na = 1
        for _ in range(max_anchors - 1):
            pick = -1
            best = np.float32(0.0)
            for e in range(count):
                if emd[e] >= sep:
                    score = ranking[eu[e], ev[e]]
                    if pick < 0 or score > best:
                        pick, best = e, score
            if pick < 0:
                break
            a2, b2 = eu[pick], ev[pick]
            anchor_reliable = use_heading and pair_reliable[a2, b2]
            w = 0
            for e in range(count):
                u, v = eu[e], ev[e]
                if u == a2 or v == b2:
                    continue
                diff = abs(Da[a2, u] - Db[b2, v])
                if not diff <= tol or (use_heading and not _directions_agree(
                        anchor_reliable, pair_reliable[u, v], dirA[a2, u], dirB[b2, v],
                        dirA[u, a2], dirB[v, b2], angle_tol[a2, u])):
                    continue
                eu[w], ev[w] = u, v
                edd[w] = edd[e] + diff
                emd[w] = min(emd[e], Da[a2, u])
                w += 1
            count = w
            A[k, na], B[k, na] = a2, b2
            na += 1
        n_anchor[k] = na
        width = max(width, na)
        best_u[:] = -1
        best_v[:] = -1
        for e in range(count):
            mean[e] = edd[e] / na
            u, v = eu[e], ev[e]
            if best_u[u] < 0 or mean[e] < mean[best_u[u]]:
                best_u[u] = e
            if best_v[v] < 0 or mean[e] < mean[best_v[v]]:
                best_v[v] = e
        for e in range(count):
            u, v = eu[e], ev[e]
            if best_u[u] == e and best_v[v] == e:
                partner[k, u] = v
                discrepancy[k, u] = np.float32(mean[e])
        for j in range(na):
            partner[k, A[k, j]] = B[k, j]
            discrepancy[k, A[k, j]] = 0.0
    return (partner[:kept], discrepancy[:kept], A[:kept, :width].copy(),
            B[:kept, :width].copy(), n_anchor[:kept])


@numba.njit(cache=True, nogil=True)
def associate(ca, cb, T, theta, node_ok, pair_reliable, yaw_diff, gate2, heading_limit,
              use_heading):
    """``(K, n)`` partners of :meth:`freealign.scoring.PairTables.associate`: under each
    ``T[k]`` ``(3, 3)`` (rotation angle ``theta[k]``, modulo pi), mutual nearest neighbours
    (squared distance, ties to the lower index) among the pairs within the gate whose nodes
    are compatible and whose headings agree (where both are reliable). Every pair tested
    below :data:`GRID_MIN_PAIRS` node pairs, the pairs that share or neighbour a cell from
    there on (the same partners)."""
    if ca.shape[0] * cb.shape[0] >= GRID_MIN_PAIRS:
        return associate_in_cells(ca, cb, T, theta, node_ok, pair_reliable, yaw_diff, gate2,
                                  heading_limit, use_heading)
    return associate_pairwise(ca, cb, T, theta, node_ok, pair_reliable, yaw_diff, gate2,
                              heading_limit, use_heading)


@numba.njit(cache=True, nogil=True)
def _headings_agree(test, yaw_diff, theta, limit):
    """Whether a pair's yaw difference (rad, modulo pi) agrees with a transform's rotation
    ``theta`` within ``limit``, where ``test`` (both headings reliable, headings in use);
    scalars only, so that the call in the association's inner loop costs nothing."""
    if not test:
        return True
    d = abs(yaw_diff - theta)
    return min(d, _PI32_AS_64 - d) <= limit


@numba.njit(cache=True, nogil=True)
def _mutual(best_for_u, best_for_v, partner):
    """Write into ``partner`` ``(n,)`` each ego box's partner where the two are each other's
    best."""
    for u in range(best_for_u.shape[0]):
        v = best_for_u[u]
        if v >= 0 and best_for_v[v] == u:
            partner[u] = v


@numba.njit(cache=True, nogil=True)
def associate_pairwise(ca, cb, T, theta, node_ok, pair_reliable, yaw_diff, gate2,
                       heading_limit, use_heading):
    """:func:`associate` by testing every pair."""
    n, m, K = ca.shape[0], cb.shape[0], T.shape[0]
    partner = np.full((K, n), -1, np.int64)
    mx = np.empty(m, np.float64)
    my = np.empty(m, np.float64)
    best_for_u = np.empty(n, np.int64)
    dist_u = np.empty(n, np.float64)
    best_for_v = np.empty(m, np.int64)
    dist_v = np.empty(m, np.float64)
    for k in range(K):
        c, s = T[k, 0, 0], T[k, 1, 0]
        for v in range(m):
            mx[v] = c * cb[v, 0] - s * cb[v, 1] + T[k, 0, 2]
            my[v] = s * cb[v, 0] + c * cb[v, 1] + T[k, 1, 2]
        best_for_u[:] = -1
        best_for_v[:] = -1
        for u in range(n):
            for v in range(m):
                dx = ca[u, 0] - mx[v]
                dy = ca[u, 1] - my[v]
                d2 = dx * dx + dy * dy
                if not (d2 <= gate2 and node_ok[u, v] and _headings_agree(
                        use_heading and pair_reliable[u, v], yaw_diff[u, v], theta[k],
                        heading_limit)):
                    continue
                if best_for_u[u] < 0 or d2 < dist_u[u]:
                    best_for_u[u], dist_u[u] = v, d2
                if best_for_v[v] < 0 or d2 < dist_v[v]:
                    best_for_v[v], dist_v[v] = u, d2
        _mutual(best_for_u, best_for_v, partner[k])
    return partner


@numba.njit(cache=True, nogil=True)
def associate_in_cells(ca, cb, T, theta, node_ok, pair_reliable, yaw_diff, gate2,
                       heading_limit, use_heading):
    """:func:`associate` through a grid of square cells over the ego's boxes, a little wider
    than the gate (so that two boxes within the gate lie in the same or neighbouring cells
    whatever the rounding), widened while the grid has more than ``4 n + 64`` cells: each
    moved collaborator box is tested against the ego boxes of the 3 x 3 cells around it
    only. Ties go to the lower index, as in :func:`associate_pairwise` (the collaborator's
    boxes come in ascending order, the ego's by cell: their ties are broken by index)."""
    n, m, K = ca.shape[0], cb.shape[0], T.shape[0]
    partner = np.full((K, n), -1, np.int64)
    x0, y0 = ca[:, 0].min(), ca[:, 1].min()
    span_x, span_y = ca[:, 0].max() - x0, ca[:, 1].max() - y0
    cell = 1.01 * np.sqrt(gate2) + 1e-9
    while (span_x / cell + 1.0) * (span_y / cell + 1.0) > 4 * n + 64:  # in float: no overflow
        cell *= 2.0
    nx = np.int64(span_x / cell) + 1
    ny = np.int64(span_y / cell) + 1
    # the ego's boxes by cell (a counting sort): cell q holds order[start[q]:start[q + 1]]
    cell_of = np.empty(n, np.int64)
    start = np.zeros(nx * ny + 1, np.int64)
    for u in range(n):
        q = min(np.int64((ca[u, 0] - x0) / cell), nx - 1) * ny + min(
            np.int64((ca[u, 1] - y0) / cell), ny - 1)
        cell_of[u] = q
        start[q + 1] += 1
    for q in range(nx * ny):
        start[q + 1] += start[q]
    order = np.empty(n, np.int64)
    fill = start[:-1].copy()
    for u in range(n):
        order[fill[cell_of[u]]] = u
        fill[cell_of[u]] += 1
    best_for_u = np.empty(n, np.int64)
    dist_u = np.empty(n, np.float64)
    best_for_v = np.empty(m, np.int64)
    dist_v = np.empty(m, np.float64)
    for k in range(K):
        c, s = T[k, 0, 0], T[k, 1, 0]
        best_for_u[:] = -1
        best_for_v[:] = -1
        for v in range(m):
            mx = c * cb[v, 0] - s * cb[v, 1] + T[k, 0, 2]
            my = s * cb[v, 0] + c * cb[v, 1] + T[k, 1, 2]
            fx, fy = np.floor((mx - x0) / cell), np.floor((my - y0) / cell)
            if not (-1.0 <= fx <= nx and -1.0 <= fy <= ny):
                continue
            cx, cy = np.int64(fx), np.int64(fy)
            for ix in range(max(cx - 1, 0), min(cx + 2, nx)):
                for iy in range(max(cy - 1, 0), min(cy + 2, ny)):
                    q = ix * ny + iy
                    for e in range(start[q], start[q + 1]):
                        u = order[e]
                        dx = ca[u, 0] - mx
                        dy = ca[u, 1] - my
                        d2 = dx * dx + dy * dy
                        if not (d2 <= gate2 and node_ok[u, v] and _headings_agree(
                                use_heading and pair_reliable[u, v], yaw_diff[u, v], theta[k],
                                heading_limit)):
                            continue
                        if best_for_u[u] < 0 or d2 < dist_u[u]:
                            best_for_u[u], dist_u[u] = v, d2
                        b = best_for_v[v]
                        if b < 0 or d2 < dist_v[v] or (d2 == dist_v[v] and u < b):
                            best_for_v[v], dist_v[v] = u, d2
        _mutual(best_for_u, best_for_v, partner[k])
    return partner


@numba.njit(cache=True, nogil=True)
def _block_sum(a, lo, n):
    """numpy's pairwise-sum leaf: ``a[lo:lo + n]``, n <= 128, in eight interleaved partial
    sums (sequentially below 8 elements)."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - (n % 8):
        j = lo + i
        r0 += a[j]
        r1 += a[j + 1]
        r2 += a[j + 2]
        r3 += a[j + 3]
        r4 += a[j + 4]
        r5 += a[j + 5]
        r6 += a[j + 6]
        r7 += a[j + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@numba.njit(cache=True, nogil=True)
def _pairwise_sum(a, n):
    """numpy's float64 ``add.reduce`` of ``a[:n]``: 0 plus the pairwise sum (halves split at a
    multiple of 8, leaves of at most 128 elements), so that sums agree with the reference to
    the last bit. The halving runs on an explicit stack (numba cannot cache recursion)."""
    if n <= 128:
        return 0.0 + _block_sum(a, 0, n)
    depth = 2
    size = n
    while size > 128:
        size //= 2
        depth += 1
    los = np.empty(depth, np.int64)
    ns = np.empty(depth, np.int64)
    stage = np.zeros(depth, np.int64)
    left = np.empty(depth, np.float64)
    value = 0.0
    top = 0
    los[0], ns[0] = 0, n
    while top >= 0:
        count = ns[top]
        half = count // 2
        half -= half % 8
        if count <= 128:
            value = _block_sum(a, los[top], count)
            top -= 1
        elif stage[top] == 0:
            stage[top] = 1
            los[top + 1], ns[top + 1], stage[top + 1] = los[top], half, 0
            top += 1
            continue
        elif stage[top] == 1:
            stage[top] = 2
            left[top] = value
            los[top + 1], ns[top + 1], stage[top + 1] = los[top] + half, count - half, 0
            top += 1
            continue
        else:
            value = left[top] + value
            top -= 1
    return 0.0 + value


@numba.njit(cache=True, nogil=True)
def kabsch_sums(ca, cb, partner):
    """The sums of :meth:`freealign.scoring.PairTables.transforms` for each correspondence set
    ``partner[k]`` ``(K, n)``: ``(K, 7)`` columns pair count, the collaborator's and the ego's
    centroids (x, y; m), and the cross and dot sums of the centred pairs (m^2)."""
    K, n = partner.shape
    out = np.empty((K, 7), np.float64)
    w = np.empty(n, np.float64)
    ax = np.empty(n, np.float64)
    ay = np.empty(n, np.float64)
    t1 = np.empty(n, np.float64)
    t2 = np.empty(n, np.float64)
    for k in range(K):
        for u in range(n):
            p = partner[k, u]
            w[u] = 1.0 if p >= 0 else 0.0
            ax[u] = cb[max(p, 0), 0]
            ay[u] = cb[max(p, 0), 1]
        total = _pairwise_sum(w, n)
        safe = max(total, 1.0)
        for u in range(n):
            t1[u] = w[u] * ax[u]
            t2[u] = w[u] * ay[u]
        ca_x = _pairwise_sum(t1, n) / safe
        ca_y = _pairwise_sum(t2, n) / safe
        for u in range(n):
            t1[u] = w[u] * ca[u, 0]
            t2[u] = w[u] * ca[u, 1]
        cb_x = _pairwise_sum(t1, n) / safe
        cb_y = _pairwise_sum(t2, n) / safe
        for u in range(n):
            px, py = (ax[u] - ca_x) * w[u], (ay[u] - ca_y) * w[u]
            qx, qy = ca[u, 0] - cb_x, ca[u, 1] - cb_y
            t1[u] = px * qy - py * qx
            t2[u] = px * qx + py * qy
        out[k, 0], out[k, 1], out[k, 2], out[k, 3], out[k, 4] = total, ca_x, ca_y, cb_x, cb_y
        out[k, 5] = _pairwise_sum(t1, n)
        out[k, 6] = _pairwise_sum(t2, n)
    return out


@numba.njit(cache=True, nogil=True)
def rigid_transforms(ca, cb, partner):
    """``(K, 3, 3)`` :meth:`freealign.scoring.PairTables.transforms`: the closed-form 2D Kabsch
    fit of each correspondence set from :func:`kabsch_sums` (the identity below two pairs)."""
    sums = kabsch_sums(ca, cb, partner)
    K = sums.shape[0]
    T = np.zeros((K, 3, 3), np.float64)
    for k in range(K):
        ok = sums[k, 0] >= 2
        theta = np.arctan2(sums[k, 5], sums[k, 6]) if ok else 0.0
        c, s = np.cos(theta), np.sin(theta)
        T[k, 0, 0], T[k, 0, 1], T[k, 1, 0], T[k, 1, 1], T[k, 2, 2] = c, -s, s, c, 1.0
        if ok:
            T[k, 0, 2] = sums[k, 3] - (c * sums[k, 1] - s * sums[k, 2])
            T[k, 1, 2] = sums[k, 4] - (s * sums[k, 1] + c * sums[k, 2])
    return T


@numba.njit(cache=True, nogil=True)
def evidence_totals(ca, cb, T, theta, partner, yaw_diff, size_diff, pair_reliable, consts,
                    heading_outlier_rate, min_match_llr, radius2, unexplained_nats):
    """``(K,)`` :meth:`freealign.scoring.PairTables.log_likelihood_ratio`: each matched pair's
    :func:`freealign.acceptance.match_log_likelihood_ratio` (constants ``consts`` of
    :func:`freealign.acceptance.match_llr_constants`) summed per set in the reference's order
    (k, then u ascending), plus ``unexplained_nats`` per :func:`unexplained_counts` box."""
    ks, residual, heading, size = match_terms(ca, cb, T, theta, partner, yaw_diff, size_diff,
                                              pair_reliable)
    return _terms_evidence(ks, residual, heading, size,
                           unexplained_counts(ca, cb, T, partner, radius2), consts,
                           heading_outlier_rate, min_match_llr, unexplained_nats)


@numba.njit(cache=True, nogil=True)
def _terms_evidence(ks, residual, heading, size, counts, consts, heading_outlier_rate,
                    min_match_llr, unexplained_nats):
    """:func:`evidence_totals` of the sets' :func:`match_terms` and their ``(K,)``
    :func:`unexplained_counts`."""
    eps = heading_outlier_rate
    total = np.zeros(counts.shape[0], np.float64)
    for e in range(ks.shape[0]):
        llr = consts[0] - residual[e] ** 2 / consts[1]
        h = heading[e]
        if not np.isnan(h):
            llr = llr + np.log((1.0 - eps) * (consts[2] * np.exp(-h ** 2 / consts[3])) + eps)
        llr = llr + consts[4] - size[e] * consts[5]
        total[ks[e]] += max(llr, min_match_llr)
    for k in range(counts.shape[0]):
        total[k] = total[k] + counts[k] * unexplained_nats
    return total


@numba.njit(cache=True, nogil=True)
def _thetas(T):
    """``(K,)`` rotation angles of ``T`` ``(K, 3, 3)`` modulo pi (rad)."""
    out = np.empty(T.shape[0], np.float64)
    for k in range(T.shape[0]):
        out[k] = _wrap_half_turn(np.arctan2(T[k, 1, 0], T[k, 0, 0]))
    return out


@numba.njit(cache=True, nogil=True)
def score_transforms(ca, cb, T, node_ok, pair_reliable, yaw_diff, gate2, heading_limit,
                     use_heading, size_diff, consts, heading_outlier_rate, min_match_llr,
                     radius2, unexplained_nats):
    """:meth:`freealign.scoring.PairTables.score_transforms` in one call: the partners
    :func:`associate` finds under each ``T[k]`` and their :func:`evidence_totals`."""
    theta = _thetas(T)
    partner = associate(ca, cb, T, theta, node_ok, pair_reliable, yaw_diff, gate2,
                        heading_limit, use_heading)
    llr = evidence_totals(ca, cb, T, theta, partner, yaw_diff, size_diff, pair_reliable,
                          consts, heading_outlier_rate, min_match_llr, radius2,
                          unexplained_nats)
    return partner, llr


@numba.njit(cache=True, nogil=True)
def score_partners(ca, cb, partner, node_ok, pair_reliable, yaw_diff, gate2, heading_limit,
                   use_heading, size_diff, consts, heading_outlier_rate, min_match_llr,
                   radius2, unexplained_nats):
    """:meth:`freealign.scoring.PairTables.score` in one call: :func:`rigid_transforms` of
    each correspondence set, then :func:`score_transforms`."""
    T = rigid_transforms(ca, cb, partner)
    new, llr = score_transforms(ca, cb, T, node_ok, pair_reliable, yaw_diff, gate2,
                                heading_limit, use_heading, size_diff, consts,
                                heading_outlier_rate, min_match_llr, radius2, unexplained_nats)
    return T, new, llr


@numba.njit(cache=True, nogil=True)
def kabsch_matches(ca, cb, matches):
    """:func:`freealign.pose.kabsch_2d` (unit weights) of the collaborator centres
    ``cb[matches[:, 1]]`` onto the ego's ``ca[matches[:, 0]]``: ``(3, 3)`` and the RMSE (m)."""
    r = matches.shape[0]
    w = 1.0 / r
    ax = ay = bx = by = 0.0
    for i in range(r):
        ax += w * cb[matches[i, 1], 0]
        ay += w * cb[matches[i, 1], 1]
        bx += w * ca[matches[i, 0], 0]
        by += w * ca[matches[i, 0], 1]
    h00 = h01 = h10 = h11 = 0.0
    for i in range(r):
        px, py = cb[matches[i, 1], 0] - ax, cb[matches[i, 1], 1] - ay
        qx, qy = (ca[matches[i, 0], 0] - bx) * w, (ca[matches[i, 0], 1] - by) * w
        h00 += px * qx
        h01 += px * qy
        h10 += py * qx
        h11 += py * qy
    theta = np.arctan2(h01 - h10, h00 + h11)
    c, s = np.cos(theta), np.sin(theta)
    T = np.eye(3)
    T[0, 0], T[0, 1], T[1, 0], T[1, 1] = c, -s, s, c
    T[0, 2] = bx - (c * ax - s * ay)
    T[1, 2] = by - (s * ax + c * ay)
    total = 0.0
    for i in range(r):
        px, py = cb[matches[i, 1], 0], cb[matches[i, 1], 1]
        dx = px * c - py * s + T[0, 2] - ca[matches[i, 0], 0]
        dy = px * s + py * c + T[1, 2] - ca[matches[i, 0], 1]
        total += dx * dx + dy * dy
    return T, np.sqrt(total / r)


@numba.njit(cache=True, nogil=True)
def refine(ca, cb, matches, node_ok, pair_reliable, yaw_diff, gate2, heading_limit,
           use_heading, max_refinements):
    """``_refine`` of :mod:`freealign.align` with the Kabsch fit: fit ``matches`` ``(r, 2)``,
    then re-associate under the fit and refit until the matches repeat (at most
    ``max_refinements`` times, stopping when fewer than two are found): the last fit
    ``(3, 3)``, its RMSE (m) and its matches, ego index ascending."""
    T, rmse = kabsch_matches(ca, cb, matches)
    current = matches.copy()
    sorted_current = current[np.argsort(current[:, 0], kind="mergesort")]
    n = ca.shape[0]
    for _ in range(max_refinements):
        Tk = np.empty((1, 3, 3))
        Tk[0] = T
        partner = associate(ca, cb, Tk, _thetas(Tk), node_ok, pair_reliable, yaw_diff, gate2,
                            heading_limit, use_heading)[0]
        count = 0
        for u in range(n):
            if partner[u] >= 0:
                count += 1
        if count < 2:
            break
        new = np.empty((count, 2), np.int64)
        e = 0
        for u in range(n):
            if partner[u] >= 0:
                new[e, 0], new[e, 1] = u, partner[u]
                e += 1
        same = new.shape[0] == sorted_current.shape[0]
        if same:
            for i in range(count):
                if new[i, 0] != sorted_current[i, 0] or new[i, 1] != sorted_current[i, 1]:
                    same = False
                    break
        T, rmse = kabsch_matches(ca, cb, new)
        current = new
        sorted_current = new
        if same:
            break
    return T, rmse, current


@numba.njit(cache=True, nogil=True)
def _pose_refined(ca, cb, boxes_a, boxes_b, labels_a, labels_b, use_labels, reliable_a,
                  reliable_b, T_init, max_size_ratio, use_size_ratio, gate2, heading_limit,
                  use_heading, max_refinements):
    """The refinement of :func:`pose_judgement`: the node pairs
    allowed to match (:func:`freealign.mass.node_compatibility`: equal labels where
    ``use_labels``, lengths and widths within ``max_size_ratio`` where ``use_size_ratio``),
    the pair tables (:class:`freealign.scoring.PairTables`: both headings reliable, yaw and
    size differences), the association under ``T_init`` ``(3, 3)`` and :func:`refine` when it
    finds two pairs or more. Returns the refined transform ``(1, 3, 3)`` (``T_init`` when
    nothing was refined), its matches ``(r, 2)``, ego index ascending, their RMSE (m; NaN when
    nothing was refined), their partners ``(1, n)`` and the pair tables (reliable pairs, yaw
    and size differences)."""
    n, m = ca.shape[0], cb.shape[0]
    node_ok = np.ones((n, m), np.bool_)
    pair_reliable = np.empty((n, m), np.bool_)
    size_diff = np.empty((n, m), np.float64)
    inverse_ratio = 1.0 / max_size_ratio
    for i in range(n):
        for j in range(m):
            ok = not use_labels or labels_a[i] == labels_b[j]
            if use_size_ratio:
                for col in (3, 4):
                    ratio = boxes_a[i, col] / boxes_b[j, col]
                    ok = ok and ratio <= max_size_ratio and ratio >= inverse_ratio
            node_ok[i, j] = ok
            pair_reliable[i, j] = reliable_a[i] and reliable_b[j]
            # numpy's order of .sum(axis=2) over the length, width and height differences
            size_diff[i, j] = (abs(boxes_a[i, 3] - boxes_b[j, 3])
                               + abs(boxes_a[i, 4] - boxes_b[j, 4])
                               + abs(boxes_a[i, 5] - boxes_b[j, 5]))
    yaw_diff = yaw_differences(boxes_a[:, 6].copy(), boxes_b[:, 6].copy())
    T = np.empty((1, 3, 3))
    T[0] = T_init
    partner = np.full(n, -1, np.int64)
    if n > 0 and m > 0:
        partner = associate(ca, cb, T, _thetas(T), node_ok, pair_reliable, yaw_diff, gate2,
                            heading_limit, use_heading)[0]
    count = 0
    for u in range(n):
        if partner[u] >= 0:
            count += 1
    matches = np.empty((count, 2), np.int64)
    e = 0
    for u in range(n):
        if partner[u] >= 0:
            matches[e, 0], matches[e, 1] = u, partner[u]
            e += 1
    rmse = np.nan
    if count >= 2:
        T[0], rmse, matches = refine(ca, cb, matches, node_ok, pair_reliable, yaw_diff, gate2,
                                     heading_limit, use_heading, max_refinements)
    final = np.full((1, n), -1, np.int64)
    for e in range(matches.shape[0]):
        final[0, matches[e, 0]] = matches[e, 1]
    return T, matches, rmse, final, pair_reliable, yaw_diff, size_diff


@numba.njit(cache=True, nogil=True)
def pose_judgement(ca, cb, boxes_a, boxes_b, labels_a, labels_b, use_labels, reliable_a,
                   reliable_b, T_init, max_size_ratio, use_size_ratio, gate2, heading_limit,
                   use_heading, max_refinements, consts, heading_outlier_rate, min_match_llr,
                   radius2, unexplained_nats):
    """:func:`freealign.align.evidence_under` with the Kabsch fit, and what
    :func:`freealign.align.refined_alignment` judges, in one call: the refinement from
    ``T_init`` ``(3, 3)`` (:func:`_pose_refined`), then the refined transform ``(3, 3)``, its
    matches ``(r, 2)``, their evidence (nats, :func:`evidence_totals`) and RMSE (m; NaN when
    nothing was refined), the heading residuals of the matched pairs whose headings are both
    reliable (rad, ego index ascending), the boxes the matches leave unexplained
    (:func:`unexplained_counts`) and the boxes either agent should have seen
    (:func:`visible_count`). The scalar arguments after ``T_init`` are
    ``AlignConfig._pose_evidence_arguments``."""
    T, matches, rmse, final, pair_reliable, yaw_diff, size_diff = _pose_refined(
        ca, cb, boxes_a, boxes_b, labels_a, labels_b, use_labels, reliable_a, reliable_b,
        T_init, max_size_ratio, use_size_ratio, gate2, heading_limit, use_heading,
        max_refinements)
    ks, residual, heading, size = match_terms(ca, cb, T, _thetas(T), final, yaw_diff,
                                              size_diff, pair_reliable)
    counts = unexplained_counts(ca, cb, T, final, radius2)
    llr = _terms_evidence(ks, residual, heading, size, counts, consts, heading_outlier_rate,
                          min_match_llr, unexplained_nats)[0]
    reliable = heading[~np.isnan(heading)]
    return T[0], matches, llr, rmse, reliable, counts[0], visible_count(ca, cb, T[0], radius2)


@numba.njit(cache=True, nogil=True)
def window_transforms(ego_to, T, collab_from):
    """``(F, K, 3, 3)`` each hypothesis ``T[k]`` (now) in each view's frames:
    ``ego_to[f] @ T[k] @ collab_from[f]`` (the link tracker's window)."""
    F, K = ego_to.shape[0], T.shape[0]
    out = np.empty((F, K, 3, 3), np.float64)
    left = np.empty((3, 3), np.float64)
    for f in range(F):
        for k in range(K):
            for i in range(3):
                for j in range(3):
                    left[i, j] = (ego_to[f, i, 0] * T[k, 0, j] + ego_to[f, i, 1] * T[k, 1, j]
                                  + ego_to[f, i, 2] * T[k, 2, j])
            for i in range(3):
                for j in range(3):
                    out[f, k, i, j] = (left[i, 0] * collab_from[f, 0, j]
                                       + left[i, 1] * collab_from[f, 1, j]
                                       + left[i, 2] * collab_from[f, 2, j])
    return out


@numba.njit(cache=True, nogil=True)
def window_associate(ca, cb, n_off, m_off, T_then, node_ok, pair_reliable, yaw_diff, t_off,
                     gate2, heading_limit, use_heading):
    """``(K, N)`` :func:`associate` on every view ``f`` of the window under ``T_then[f]``
    ``(K, 3, 3)``: the boxes of all views concatenated (ego ``ca`` ``(N, 2)``, collaborator
    ``cb`` ``(M, 2)``, view ``f`` at rows ``n_off[f]:n_off[f + 1]`` / ``m_off[f]:...``), the
    pair tables flattened and concatenated (view ``f`` at ``t_off[f]``), per-view gate,
    heading limit and heading test; each view's partners are its own collaborator indices."""
    F, K = T_then.shape[0], T_then.shape[1]
    out = np.full((K, ca.shape[0]), -1, np.int64)
    for f in range(F):
        n, m = n_off[f + 1] - n_off[f], m_off[f + 1] - m_off[f]
        if n == 0 or m == 0:
            continue
        lo = t_off[f]
        part = associate(ca[n_off[f]:n_off[f + 1]], cb[m_off[f]:m_off[f + 1]], T_then[f],
                         _thetas(T_then[f]), node_ok[lo:lo + n * m].reshape((n, m)),
                         pair_reliable[lo:lo + n * m].reshape((n, m)),
                         yaw_diff[lo:lo + n * m].reshape((n, m)), gate2[f], heading_limit[f],
                         use_heading[f])
        out[:, n_off[f]:n_off[f + 1]] = part
    return out


@numba.njit(cache=True, nogil=True)
def window_refit(T, ego_to, collab_from, ego_from, ca, cb, n_off, m_off, node_ok,
                 pair_reliable, yaw_diff, t_off, gate2, heading_limit, use_heading):
    """One re-association / joint refit round of the link tracker's window
    (``LinkTracker._score``): associate under each hypothesis in every view
    (:func:`window_associate`), move the pairs into the present with each agent's odometry
    (``ego_from``, ``collab_from`` ``(F, 3, 3)``), and fit each hypothesis to its pooled pairs
    (``_joint_fit``: sums in the reference's order, view, then hypothesis, then ego box; kept
    where it has fewer than 3)."""
    T_then = window_transforms(ego_to, T, collab_from)
    partner = window_associate(ca, cb, n_off, m_off, T_then, node_ok, pair_reliable, yaw_diff,
                               t_off, gate2, heading_limit, use_heading)
    K = T.shape[0]
    count = np.zeros(K, np.float64)
    sums = np.zeros((K, 4), np.float64)
    P = 0
    for k in range(K):
        for u in range(ca.shape[0]):
            P += partner[k, u] >= 0
    hyp = np.empty(P, np.int64)
    src = np.empty((P, 2), np.float64)
    dst = np.empty((P, 2), np.float64)
    e = 0
    for f in range(ego_to.shape[0]):
        E, C = ego_from[f], collab_from[f]
        for k in range(K):
            for u in range(n_off[f], n_off[f + 1]):
                j = partner[k, u]
                if j < 0:
                    continue
                x, y = ca[u, 0], ca[u, 1]
                dst[e, 0] = x * E[0, 0] + y * E[0, 1] + E[0, 2]
                dst[e, 1] = x * E[1, 0] + y * E[1, 1] + E[1, 2]
                x, y = cb[m_off[f] + j, 0], cb[m_off[f] + j, 1]
                src[e, 0] = x * C[0, 0] + y * C[0, 1] + C[0, 2]
                src[e, 1] = x * C[1, 0] + y * C[1, 1] + C[1, 2]
                hyp[e] = k
                count[k] += 1.0
                sums[k, 0] += src[e, 0]
                sums[k, 1] += src[e, 1]
                sums[k, 2] += dst[e, 0]
                sums[k, 3] += dst[e, 1]
                e += 1
    centre = np.empty((K, 4), np.float64)
    for k in range(K):
        safe = max(count[k], 1.0)
        for i in range(4):
            centre[k, i] = sums[k, i] / safe
    cross = np.zeros(K, np.float64)
    dot = np.zeros(K, np.float64)
    for e in range(P):
        k = hyp[e]
        ax, ay = src[e, 0] - centre[k, 0], src[e, 1] - centre[k, 1]
        bx, by = dst[e, 0] - centre[k, 2], dst[e, 1] - centre[k, 3]
        cross[k] += ax * by - ay * bx
        dot[k] += ax * bx + ay * by
    out = T.copy()
    for k in range(K):
        if count[k] < 3:
            continue
        theta = np.arctan2(cross[k], dot[k])
        c, s = np.cos(theta), np.sin(theta)
        out[k, 0, 0], out[k, 0, 1], out[k, 1, 0], out[k, 1, 1] = c, -s, s, c
        out[k, 0, 2] = centre[k, 2] - (c * centre[k, 0] - s * centre[k, 1])
        out[k, 1, 2] = centre[k, 3] - (s * centre[k, 0] + c * centre[k, 1])
        out[k, 2, 0], out[k, 2, 1], out[k, 2, 2] = 0.0, 0.0, 1.0
    return out


@numba.njit(cache=True, nogil=True)
def window_terms(ca, cb, n_off, m_off, T_then, partner, pair_reliable, yaw_diff, size_diff,
                 t_off, consts, heading_outlier_rate, min_match_llr, radius2):
    """The terms of the link tracker's window evidence (``_window_terms``) from the
    concatenated views of :func:`window_associate` and their partners ``(K, N)``: each matched
    pair's hypothesis, ego box, collaborator box (both concatenated indices), view and
    :func:`freealign.acceptance.match_log_likelihood_ratio` (view ``f``'s constants
    ``consts[f]``), in the reference's order (hypothesis, then ego box); and the unexplained
    ego ``(K, N)`` and collaborator ``(K, M)`` boxes (within ``sqrt(radius2)`` m of the other
    agent, unmatched)."""
    F, K = T_then.shape[0], T_then.shape[1]
    N, M = ca.shape[0], cb.shape[0]
    ego_frame = np.empty(N, np.int64)
    for f in range(F):
        for u in range(n_off[f], n_off[f + 1]):
            ego_frame[u] = f
    P = 0
    for k in range(K):
        for u in range(N):
            P += partner[k, u] >= 0
    ks = np.empty(P, np.int64)
    us = np.empty(P, np.int64)
    vs = np.empty(P, np.int64)
    frames = np.empty(P, np.int64)
    llr = np.empty(P, np.float64)
    eps = heading_outlier_rate
    ego_unexplained = np.zeros((K, N), np.bool_)
    collab_unexplained = np.zeros((K, M), np.bool_)
    matched_b = np.zeros(M, np.bool_)
    e = 0
    for k in range(K):
        matched_b[:] = False
        for u in range(N):
            f = ego_frame[u]
            Tk = T_then[f, k]
            j = partner[k, u]
            if j < 0:
                dx, dy = ca[u, 0] - Tk[0, 2], ca[u, 1] - Tk[1, 2]
                ego_unexplained[k, u] = dx**2 + dy**2 < radius2
                continue
            v = m_off[f] + j
            matched_b[v] = True
            rx = ca[u, 0] - (Tk[0, 0] * cb[v, 0] + Tk[0, 1] * cb[v, 1] + Tk[0, 2])
            ry = ca[u, 1] - (Tk[1, 0] * cb[v, 0] + Tk[1, 1] * cb[v, 1] + Tk[1, 2])
            pair = t_off[f] + (u - n_off[f]) * (m_off[f + 1] - m_off[f]) + j
            x = consts[f, 0] - np.sqrt(rx**2 + ry**2) ** 2 / consts[f, 1]
            if pair_reliable[pair]:
                theta = _wrap_half_turn(np.arctan2(Tk[1, 0], Tk[0, 0]))
                d = abs(yaw_diff[pair] - theta)
                h = min(d, _PI32_AS_64 - d)
                x = x + np.log((1.0 - eps) * (consts[f, 2] * np.exp(-h**2 / consts[f, 3]))
                               + eps)
            x = x + consts[f, 4] - size_diff[pair] * consts[f, 5]
            ks[e], us[e], vs[e], frames[e], llr[e] = k, u, v, f, max(x, min_match_llr)
            e += 1
        for f in range(F):
            Tk = T_then[f, k]
            for v in range(m_off[f], m_off[f + 1]):
                if matched_b[v]:
                    continue
                mx = Tk[0, 0] * cb[v, 0] + Tk[0, 1] * cb[v, 1] + Tk[0, 2]
                my = Tk[1, 0] * cb[v, 0] + Tk[1, 1] * cb[v, 1] + Tk[1, 2]
                collab_unexplained[k, v] = mx**2 + my**2 < radius2
    return ks, us, vs, frames, llr, ego_frame, ego_unexplained, collab_unexplained


@numba.njit(cache=True, nogil=True)
def link_tracks(prev, prev_track, now, link2, next_id):
    """The link tracker's ``_link_tracks``: each box of ``now`` ``(n, 2)`` continues the
    track of its mutual nearest box of ``prev`` ``(p, 2)`` (squared distance within
    ``link2``, ties to the lower index); the others get new ids from ``next_id`` on. Returns
    the ids ``(n,)`` and the next free id."""
    n, p = now.shape[0], prev.shape[0]
    track = np.full(n, -1, np.int64)
    if n and p:
        d2 = np.empty((n, p), np.float64)
        for i in range(n):
            for j in range(p):
                d2[i, j] = (now[i, 0] - prev[j, 0]) ** 2 + (now[i, 1] - prev[j, 1]) ** 2
        to_now = np.empty(p, np.int64)
        for j in range(p):
            best = 0
            for i in range(1, n):
                if d2[i, j] < d2[best, j]:
                    best = i
            to_now[j] = best
        for i in range(n):
            best = 0
            for j in range(1, p):
                if d2[i, j] < d2[i, best]:
                    best = j
            if to_now[best] == i and d2[i, best] <= link2:
                track[i] = prev_track[best]
    for i in range(n):
        if track[i] < 0:
            track[i] = next_id
            next_id += 1
    return track, next_id


@numba.njit(cache=True, nogil=True)
def side_tracks(centres, offsets, moves, ids, track):
    """The link tracker's ``_side_tracks`` of one agent: its boxes of every view concatenated
    (``centres`` ``(N, 2)``, view ``f`` at rows ``offsets[f]:offsets[f + 1]``) moved into its
    present frame by ``moves[f]`` ``(3, 3)``, and, with ``track``, the tracks ``ids`` ``(N,)``:
    where each box's newest track box stands ``(N, 2)``, its track ``(N,)`` (0 to U - 1, in
    ascending id order), each track's velocity ``(U, 2)`` (m per frame, oldest to newest box)
    and span ``(U,)`` (frames)."""
    N = centres.shape[0]
    now = np.empty((N, 2), np.float64)
    frame = np.empty(N, np.int64)
    for f in range(moves.shape[0]):
        R = moves[f]
        for i in range(offsets[f], offsets[f + 1]):
            x, y = centres[i, 0], centres[i, 1]
            now[i, 0] = x * R[0, 0] + y * R[0, 1] + R[0, 2]
            now[i, 1] = x * R[1, 0] + y * R[1, 1] + R[1, 2]
            frame[i] = f
    if not track or N == 0:
        return now, np.arange(N), np.zeros((N, 2), np.float64), np.zeros(N, np.int64)
    order = np.argsort(ids, kind="mergesort")
    U = 1
    for i in range(1, N):
        U += ids[order[i]] != ids[order[i - 1]]
    oldest = np.empty(U, np.int64)
    newest = np.empty(U, np.int64)
    inverse = np.empty(N, np.int64)
    t = 0
    oldest[0] = order[0]
    for i in range(N):
        if i > 0 and ids[order[i]] != ids[order[i - 1]]:
            newest[t] = order[i - 1]
            t += 1
            oldest[t] = order[i]
        inverse[order[i]] = t
    newest[t] = order[N - 1]
    velocity = np.empty((U, 2), np.float64)
    span = np.empty(U, np.int64)
    for t in range(U):
        span[t] = frame[newest[t]] - frame[oldest[t]]
        d = max(span[t], 1)
        velocity[t, 0] = (now[newest[t], 0] - now[oldest[t], 0]) / d
        velocity[t, 1] = (now[newest[t], 1] - now[oldest[t], 1]) / d
    places = np.empty((N, 2), np.float64)
    for i in range(N):
        places[i, 0], places[i, 1] = now[newest[inverse[i]], 0], now[newest[inverse[i]], 1]
    return places, inverse, velocity, span


@numba.njit(cache=True, nogil=True)
def _differ(A, T, cx, cy, max_shift2, max_rotation_deg):
    sx = ((A[0, 0] - T[0, 0]) * cx + (A[0, 1] - T[0, 1]) * cy) + A[0, 2] - T[0, 2]
    sy = ((A[1, 0] - T[1, 0]) * cx + (A[1, 1] - T[1, 1]) * cy) + A[1, 2] - T[1, 2]
    cos = min(max(A[0, 0] * T[0, 0] + A[1, 0] * T[1, 0], -1.0), 1.0)
    return (sx**2 + sy**2 > max_shift2) or np.degrees(np.arccos(cos)) > max_rotation_deg


@numba.njit(cache=True, nogil=True)
def transforms_differ(A, T, cx, cy, max_shift2, max_rotation_deg):
    """``(K,)`` :func:`freealign.align.transforms_differ` of each ``A[k]`` ``(3, 3)`` against
    ``T`` ``(3, 3)`` (centroid ``(cx, cy)``, m; limits m^2 and deg)."""
    K = A.shape[0]
    out = np.empty(K, np.bool_)
    for k in range(K):
        out[k] = _differ(A[k], T, cx, cy, max_shift2, max_rotation_deg)
    return out


@numba.njit(cache=True, nogil=True)
def transforms_differ_all(A, T, cx, cy, max_shift2, max_rotation_deg):
    """``(K, L)`` :func:`transforms_differ` of each ``A[k]`` against each ``T[l]``."""
    out = np.empty((A.shape[0], T.shape[0]), np.bool_)
    for k in range(A.shape[0]):
        for j in range(T.shape[0]):
            out[k, j] = _differ(A[k], T[j], cx, cy, max_shift2, max_rotation_deg)
    return out


@numba.njit(cache=True, nogil=True)
def distinct_transforms(T, order, cx, cy, max_shift2, max_rotation_deg, limit):
    """:func:`freealign.align.distinct_transforms`: up to ``limit`` indices into ``T``
    ``(K, 3, 3)``, taken in ``order``, each one whose transform differs (:func:`_differ`) from
    every one taken before it; each taken one removes the later ones it does not differ
    from."""
    alive = order.copy()
    n_alive = alive.shape[0]
    kept = np.empty(min(limit, n_alive), np.int64)
    n_kept = 0
    while n_alive and n_kept < limit:
        first = alive[0]
        kept[n_kept] = first
        n_kept += 1
        w = 0
        for e in range(1, n_alive):
            if _differ(T[alive[e]], T[first], cx, cy, max_shift2, max_rotation_deg):
                alive[w] = alive[e]
                w += 1
        n_alive = w
    return kept[:n_kept]


@numba.njit(cache=True, nogil=True)
def unexplained_counts(ca, cb, T, partner, radius2):
    """``(K,)`` :meth:`freealign.scoring.PairTables.n_unexplained`: the boxes of either agent
    within ``sqrt(radius2)`` (m) of the other agent's origin that ``partner[k]`` leaves
    unmatched, under ``T[k]``."""
    K, n = partner.shape
    m = cb.shape[0]
    out = np.zeros(K, np.int64)
    matched = np.empty(m, np.bool_)
    for k in range(K):
        c, s, tx, ty = T[k, 0, 0], T[k, 1, 0], T[k, 0, 2], T[k, 1, 2]
        matched[:] = False
        count = 0
        for u in range(n):
            p = partner[k, u]
            if p >= 0:
                matched[p] = True
            else:
                dx, dy = ca[u, 0] - tx, ca[u, 1] - ty
                if dx * dx + dy * dy < radius2:
                    count += 1
        for v in range(m):
            if not matched[v]:
                mx = c * cb[v, 0] - s * cb[v, 1] + tx
                my = s * cb[v, 0] + c * cb[v, 1] + ty
                if mx * mx + my * my < radius2:
                    count += 1
        out[k] = count
    return out


@numba.njit(cache=True, nogil=True)
def visible_count(ca, cb, T, radius2):
    """:meth:`freealign.scoring.PairTables.n_visible`: the boxes of either agent within
    ``sqrt(radius2)`` (m) of the other agent's origin under ``T`` ``(3, 3)``, matched or
    not."""
    c, s, tx, ty = T[0, 0], T[1, 0], T[0, 2], T[1, 2]
    count = 0
    for u in range(ca.shape[0]):
        dx, dy = ca[u, 0] - tx, ca[u, 1] - ty
        if dx * dx + dy * dy < radius2:
            count += 1
    for v in range(cb.shape[0]):
        mx = c * cb[v, 0] - s * cb[v, 1] + tx
        my = s * cb[v, 0] + c * cb[v, 1] + ty
        if mx * mx + my * my < radius2:
            count += 1
    return count


@numba.njit(cache=True, nogil=True)
def match_terms(ca, cb, T, theta, partner, yaw_diff, size_diff, pair_reliable):
    """The per-pair inputs of :meth:`freealign.scoring.PairTables.log_likelihood_ratio` for
    every matched ``(k, u, partner[k, u])`` (k, then u ascending): the set index, the centre
    residual under ``T[k]`` (m), the heading residual against ``theta[k]`` (rad, nan where
    the headings are not both reliable) and the size difference (m)."""
    K, n = partner.shape
    count = 0
    for k in range(K):
        for u in range(n):
            if partner[k, u] >= 0:
                count += 1
    ks = np.empty(count, np.int64)
    residual = np.empty(count, np.float64)
    heading = np.empty(count, np.float64)
    size = np.empty(count, np.float64)
    e = 0
    for k in range(K):
        c, s, tx, ty = T[k, 0, 0], T[k, 1, 0], T[k, 0, 2], T[k, 1, 2]
        for u in range(n):
            v = partner[k, u]
            if v < 0:
                continue
            rx = ca[u, 0] - (c * cb[v, 0] - s * cb[v, 1] + tx)
            ry = ca[u, 1] - (s * cb[v, 0] + c * cb[v, 1] + ty)
            ks[e] = k
            residual[e] = np.sqrt(rx * rx + ry * ry)
            if pair_reliable[u, v]:
                d = abs(yaw_diff[u, v] - theta[k])
                heading[e] = min(d, _PI32_AS_64 - d)
            else:
                heading[e] = np.nan
            size[e] = size_diff[u, v]
            e += 1
    return ks, residual, heading, size


@numba.njit(cache=True, nogil=True)
def track_lines(index, centres, offsets, times, at):
    """The least-squares lines of :func:`freealign.temporal.tracks._lines` for tracks ``index``
    ``(T, L)`` (-1 where a track has no box), the frames' centres stacked in ``centres``
    (frame k's rows from ``offsets[k]``): velocities ``(T, 2)`` (m/s, NaN for one box),
    positions ``(T, 2)`` at time ``at`` (s) and the RMS distance from the line ``(T,)`` (m,
    NaN below 3 boxes)."""
    T, L = index.shape
    velocity = np.full((T, 2), np.nan)
    position = np.zeros((T, 2))
    rmse = np.full(T, np.nan)
    t = np.empty(L, np.float64)
    px = np.empty(L, np.float64)
    py = np.empty(L, np.float64)
    tmp = np.empty(L, np.float64)
    for row in range(T):
        K = 0
        for k in range(L):
            j = index[row, k]
            if j >= 0:
                t[K] = times[k]
                px[K] = centres[offsets[k] + j, 0]
                py[K] = centres[offsets[k] + j, 1]
                K += 1
        if K < 2:
            for k in range(L):
                j = index[row, k]
                if j >= 0:
                    position[row, 0] = centres[offsets[k] + j, 0]
                    position[row, 1] = centres[offsets[k] + j, 1]
                    break
            continue
        t_mean = _pairwise_sum(t, K) / K
        mx, my = 0.0, 0.0
        for i in range(K):
            mx += px[i]
            my += py[i]
        mx /= K
        my /= K
        sx, sy = 0.0, 0.0
        for i in range(K):
            tc = t[i] - t_mean
            sx += tc * (px[i] - mx)
            sy += tc * (py[i] - my)
            tmp[i] = tc * tc
        denominator = _pairwise_sum(tmp, K)
        vx, vy = sx / denominator, sy / denominator
        velocity[row, 0], velocity[row, 1] = vx, vy
        position[row, 0] = mx + vx * (at - t_mean)
        position[row, 1] = my + vy * (at - t_mean)
        if K >= 3:
            for i in range(K):
                tc = t[i] - t_mean
                dx = px[i] - (mx + tc * vx)
                dy = py[i] - (my + tc * vy)
                tmp[i] = dx * dx + dy * dy
            rmse[row] = np.sqrt(_pairwise_sum(tmp, K) / K)
    return velocity, position, rmse


@numba.njit(cache=True, nogil=True)
def assignment(cost):
    """The minimum-cost one-to-one assignment of the rows and columns of the finite ``cost``
    ``(n, m)``: rows ``(k,)`` and columns ``(k,)``, ``k = min(n, m)``, sorted by row. Shortest
    augmenting paths (Crouse 2016), in the order of search and with the tie-breaks of
    ``scipy.optimize.linear_sum_assignment`` (scipy 1.9 and later), the reference's: the costs
    as given, columns scanned from the last, among equal path costs the last free column
    scanned, else the first scanned; a tall matrix solved transposed. Both give the same
    pairs, also where several assignments cost the same.

    Raises:
        ValueError: a row or column that can take no finite cost (the reference raises too).
    """
    n0, m0 = cost.shape
    if n0 == 0 or m0 == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    transpose = m0 < n0
    c = np.ascontiguousarray(cost.T) if transpose else cost.copy()
    nr, nc = c.shape
    u = np.zeros(nr)
    v = np.zeros(nc)
    shortest = np.empty(nc)
    path = np.full(nc, -1, np.int64)
    col4row = np.full(nr, -1, np.int64)
    row4col = np.full(nc, -1, np.int64)
    in_rows = np.zeros(nr, np.bool_)
    in_cols = np.zeros(nc, np.bool_)
    remaining = np.empty(nc, np.int64)
    for current in range(nr):
        for it in range(nc):
            remaining[it] = nc - it - 1
        in_rows[:] = False
        in_cols[:] = False
        shortest[:] = np.inf
        min_val = 0.0
        n_remaining = nc
        i = current
        sink = -1
        while sink == -1:
            index = -1
            lowest = np.inf
            in_rows[i] = True
            for it in range(n_remaining):
                j = remaining[it]
                r = min_val + c[i, j] - u[i] - v[j]
                if r < shortest[j]:
                    path[j] = i
                    shortest[j] = r
                if shortest[j] < lowest or (shortest[j] == lowest and row4col[j] == -1):
                    lowest = shortest[j]
                    index = it
            if lowest == np.inf:
                raise ValueError("cost: the assignment is infeasible")
            min_val = lowest
            j = remaining[index]
            if row4col[j] == -1:
                sink = j
            else:
                i = row4col[j]
            in_cols[j] = True
            n_remaining -= 1
            remaining[index] = remaining[n_remaining]
        u[current] += min_val
        for i in range(nr):
            if in_rows[i] and i != current:
                u[i] += min_val - shortest[col4row[i]]
        for j in range(nc):
            if in_cols[j]:
                v[j] -= min_val - shortest[j]
        j = sink
        while True:
            i = path[j]
            row4col[j] = i
            j, col4row[i] = col4row[i], j
            if i == current:
                break
    if not transpose:
        return np.arange(nr), col4row
    order = np.argsort(col4row)
    return col4row[order], order


@numba.njit(cache=True, nogil=True)
def associate_centres(a, b, gate, labels_a, labels_b, use_labels):
    """:func:`freealign.temporal.tracks.associate_checked`: the pairs ``(K, 2)`` (index into
    ``a`` ``(N, 2)``, index into ``b`` ``(M, 2)``) of the minimum-distance one-to-one
    assignment among pairs within ``gate`` (m) and, when ``use_labels``, of equal labels."""
    na, nb = a.shape[0], b.shape[0]
    if na == 0 or nb == 0:
        return np.zeros((0, 2), np.int64)
    cost = np.empty((na, nb))
    allowed = np.zeros((na, nb), np.bool_)
    n_allowed = 0
    for i in range(na):
        for j in range(nb):
            dx = a[i, 0] - b[j, 0]
            dy = a[i, 1] - b[j, 1]
            cost[i, j] = np.sqrt(dx * dx + dy * dy)
            if cost[i, j] <= gate and (not use_labels or labels_a[i] == labels_b[j]):
                allowed[i, j] = True
                n_allowed += 1
    if n_allowed == 0:
        return np.zeros((0, 2), np.int64)
    big = gate * (na + nb + 1) + 1.0
    for i in range(na):
        for j in range(nb):
            if not allowed[i, j]:
                cost[i, j] = big
    rows, cols = assignment(cost)
    k = 0
    for t in range(len(rows)):
        k += allowed[rows[t], cols[t]]
    out = np.empty((k, 2), np.int64)
    k = 0
    for t in range(len(rows)):
        if allowed[rows[t], cols[t]]:
            out[k, 0], out[k, 1] = rows[t], cols[t]
            k += 1
    return out


@numba.njit(cache=True, nogil=True)
def frame_tracks(centres, offsets, counts, labels, labelled, times, gate, ref):
    """The short tracks of :func:`freealign.temporal.tracks._tracks`: each box of frame
    ``ref``'s track ``(N, L)`` (index into each frame, -1 where none), grown one frame at a time
    into the past, then into the future, each step associating (:func:`associate_centres`)
    the live tracks' positions predicted with their velocities so far (:func:`track_lines`)
    with the next frame's boxes. The frames' centres are stacked in ``centres`` (frame k's
    ``counts[k]`` rows from ``offsets[k]``), with their labels in ``labels``, used where both
    frames are ``labelled``; ``times`` ``(L,)`` (s), ``gate`` (m)."""
    n_frames = offsets.shape[0]
    n_ref = counts[ref]
    index = np.full((n_ref, n_frames), -1, np.int64)
    for i in range(n_ref):
        index[i, ref] = i
    velocity = np.zeros((n_ref, 2))
    for step in (1, -1):
        alive = np.arange(n_ref)
        previous = ref
        k = ref + step
        while 0 <= k < n_frames:
            n_alive = 0
            for a in alive:
                n_alive += index[a, previous] >= 0
            still = np.empty(n_alive, np.int64)
            n_alive = 0
            for a in alive:
                if index[a, previous] >= 0:
                    still[n_alive] = a
                    n_alive += 1
            alive = still
            if n_alive == 0 or counts[k] == 0:
                break
            dt = times[k] - times[previous]
            predicted = np.empty((n_alive, 2))
            ref_labels = np.empty(n_alive, np.int64)
            for t in range(n_alive):
                row = offsets[previous] + index[alive[t], previous]
                for d in range(2):
                    moving = velocity[alive[t], d]
                    predicted[t, d] = centres[row, d] + (0.0 if np.isnan(moving) else moving) * dt
                ref_labels[t] = labels[offsets[ref] + alive[t]]
            lo = offsets[k]
            pairs = associate_centres(predicted, centres[lo:lo + counts[k]], gate, ref_labels,
                                      labels[lo:lo + counts[k]], labelled[ref] and labelled[k])
            linked = np.empty(len(pairs), np.int64)
            for t in range(len(pairs)):
                linked[t] = alive[pairs[t, 0]]
                index[linked[t], k] = pairs[t, 1]
            slopes = track_lines(index[linked], centres, offsets, times, 0.0)[0]
            for t in range(len(linked)):
                velocity[linked[t], 0] = slopes[t, 0]
                velocity[linked[t], 1] = slopes[t, 1]
            previous = k
            k += step
    return index


@numba.njit(cache=True, nogil=True)
def frame_motion(centres, offsets, counts, labels, labelled, times, gate, ref):
    """The short tracks of frame ``ref``'s boxes and their lines in one call
    (:func:`frame_tracks`, then :func:`track_lines` at ``times[ref]``; the arguments are
    :func:`frame_tracks`'): velocities ``(N, 2)`` (m/s, NaN without a track), positions
    ``(N, 2)`` (m) and the RMS distance from the line ``(N,)`` (m, NaN below 3 boxes), in the
    common frame, and the tracks ``(N, L)``."""
    index = frame_tracks(centres, offsets, counts, labels, labelled, times, gate, ref)
    velocity, position, rmse = track_lines(index, centres, offsets, times, times[ref])
    return velocity, position, rmse, index


@numba.njit(cache=True, nogil=True)
def _subframe_linearised(p, P, V, C, residual, J):
    """The sub-frame fit's stacked residual ``R(theta) c + t - p - v delta`` at ``p = (theta,
    tx, ty, delta)`` (``(2r,)``, x then y per pair, m) and its Jacobian ``(2r, 4)``, written
    into ``residual`` and ``J`` (whose other entries stay as they are: zero)."""
    c, s = np.cos(p[0]), np.sin(p[0])
    for i in range(C.shape[0]):
        residual[2 * i] = (C[i, 0] * c + C[i, 1] * -s + p[1] - P[i, 0]) - V[i, 0] * p[3]
        residual[2 * i + 1] = (C[i, 0] * s + C[i, 1] * c + p[2] - P[i, 1]) - V[i, 1] * p[3]
        J[2 * i, 0] = -s * C[i, 0] - c * C[i, 1]
        J[2 * i + 1, 0] = c * C[i, 0] - s * C[i, 1]
        J[2 * i, 1] = 1.0
        J[2 * i + 1, 2] = 1.0
        J[2 * i, 3] = -V[i, 0]
        J[2 * i + 1, 3] = -V[i, 1]


QR_MIN_DIAGONAL_RATIO = 1e-3
""":func:`_least_squares` answers by QR where the smallest entry of the triangle's diagonal is
at least this share of its largest: a well-conditioned system, on which QR and LAPACK's
``gelsd`` (numpy's ``lstsq``) agree to rounding. Below it (an ill-conditioned sub-frame fit,
e.g. cars that all move nearly alike, or whose velocities are nearly a rotation) the two
differ by more than 1e-9 and ``gelsd`` answers."""


@numba.njit(cache=True, nogil=True)
def _least_squares(A, b, rcond):
    """``argmin ||A x - b||`` ``(N,)`` for ``A`` ``(M, N)``, ``M >= N``, and ``b`` ``(M,)``, by
    Householder QR (a few hundred flops, where numba's call of LAPACK's ``gelsd`` costs about
    4 us of set-up): the solution numpy's ``lstsq`` gives, to rounding, when ``A`` is
    well-conditioned. Where it is not (the triangle's diagonal below
    ``QR_MIN_DIAGONAL_RATIO`` of its largest entry, a zero column), ``np.linalg.lstsq`` with
    ``rcond`` answers instead (numpy's cutoff, the minimum-norm solution)."""
    M, N = A.shape
    R = A.copy()
    y = b.copy()
    for j in range(N):
        norm2 = 0.0
        for i in range(j, M):
            norm2 += R[i, j] * R[i, j]
        if norm2 == 0.0:
            return np.linalg.lstsq(A, b, rcond)[0]
        alpha = -np.sqrt(norm2) if R[j, j] >= 0.0 else np.sqrt(norm2)
        # the reflector v = column - alpha e_j, with ||v||^2 = 2 (norm2 - alpha column_j)
        v0 = R[j, j] - alpha
        vnorm2 = 2.0 * (norm2 - alpha * R[j, j])
        for k in range(j + 1, N):
            dot = v0 * R[j, k]
            for i in range(j + 1, M):
                dot += R[i, j] * R[i, k]
            f = 2.0 * dot / vnorm2
            R[j, k] -= f * v0
            for i in range(j + 1, M):
                R[i, k] -= f * R[i, j]
        dot = v0 * y[j]
        for i in range(j + 1, M):
            dot += R[i, j] * y[i]
        f = 2.0 * dot / vnorm2
        y[j] -= f * v0
        for i in range(j + 1, M):
            y[i] -= f * R[i, j]
        R[j, j] = alpha
    largest = 0.0
    for j in range(N):
        largest = max(largest, abs(R[j, j]))
    for j in range(N):
        if abs(R[j, j]) < QR_MIN_DIAGONAL_RATIO * largest:
            return np.linalg.lstsq(A, b, rcond)[0]
    x = np.empty(N)
    for j in range(N - 1, -1, -1):
        acc = y[j]
        for k in range(j + 1, N):
            acc -= R[j, k] * x[k]
        x[j] = acc / R[j, j]
    return x


@numba.njit(cache=True, nogil=True)
def subframe_gauss_newton(params, P, V, C, iterations):
    """The Gauss-Newton steps of :func:`freealign.temporal.subframe._gauss_newton` on
    ``params = (theta, tx, ty, delta)``: matched ego centres ``P`` ``(r, 2)`` (m), their
    velocities ``V`` ``(r, 2)`` (m/s) and the collaborator's centres ``C`` ``(r, 2)`` (m); each
    step the least-squares solution (:func:`_least_squares`, numpy's cutoff where the
    linearisation is near rank-deficient) of the stacked residual's linearisation, until a
    step is below 1e-10 or ``iterations`` steps."""
    p = params.copy()
    r = C.shape[0]
    A = np.zeros((2 * r, 4))
    residual = np.empty(2 * r)
    rcond = np.finfo(np.float64).eps * max(2 * r, 4)
    for _ in range(iterations):
        _subframe_linearised(p, P, V, C, residual, A)
        step = _least_squares(A, -residual, rcond)
        p += step
        if np.abs(step).max() < 1e-10:
            break
    return p


@numba.njit(cache=True, nogil=True)
def subframe_fit(params, P, V, C, iterations, outlier_m, sigma_floor_m):
    """:func:`freealign.temporal.subframe.fit_subframe` on the pairs with a velocity (``P``,
    ``V``, ``C`` as :func:`subframe_gauss_newton`'s, from ``params``): the Gauss-Newton fit,
    refitted without the worst pair while its residual exceeds ``outlier_m`` (m); returns the
    parameters, the pairs kept (-1 when fewer than 3 remain) and the standard deviation of
    the offset (s; inf when the normal matrix is singular), its noise at least
    ``sigma_floor_m`` (m)."""
    r = P.shape[0]
    keep = np.ones(r, np.bool_)
    n_kept = r
    p = params.copy()
    residual = np.empty(2 * r)
    J = np.zeros((2 * r, 4))
    while True:
        rows = np.flatnonzero(keep)
        p = subframe_gauss_newton(p, P[rows], V[rows], C[rows], iterations)
        _subframe_linearised(p, P, V, C, residual, J)
        worst, at = -np.inf, -1
        for i in range(r):
            if keep[i]:
                x, y = residual[2 * i], residual[2 * i + 1]
                error = np.sqrt(x * x + y * y)
                if error > worst:
                    worst, at = error, i
        if worst <= outlier_m:
            break
        keep[at] = False
        n_kept -= 1
        if n_kept < 3:
            return p, -1, np.inf
    rows = np.flatnonzero(keep)
    residual = np.empty(2 * n_kept)
    J = np.zeros((2 * n_kept, 4))
    _subframe_linearised(p, P[rows], V[rows], C[rows], residual, J)
    squares = residual * residual
    dof = max(1, 2 * n_kept - 4)
    sigma = max(sigma_floor_m, np.sqrt(_pairwise_sum(squares, 2 * n_kept) / dof))
    normal = J.T @ J
    if np.linalg.cond(normal) > 1e12:
        return p, n_kept, np.inf
    return p, n_kept, sigma * np.sqrt(np.linalg.inv(normal)[3, 3])


@numba.njit(cache=True, nogil=True)
def _subframe_pairs_fit(positions, velocities, collab, matches, params, iterations, gate,
                        sigma_floor_m):
    """:func:`subframe_fit` on the matched pairs ``(K, 2)`` that have a velocity: the
    parameters, the pairs used and the offset's standard deviation (s), inf where the fit
    constrains nothing (then the pairs used are all those with a velocity when fewer than 3
    are left, the pairs kept when the normal matrix is singular)."""
    rows = np.empty(len(matches), np.int64)
    n_use = 0
    for t in range(len(matches)):
        i = matches[t, 0]
        if np.isfinite(velocities[i, 0]) and np.isfinite(velocities[i, 1]):
            rows[n_use] = t
            n_use += 1
    if n_use < 3:
        return params, n_use, np.inf
    use = matches[rows[:n_use]]
    p, n_kept, std = subframe_fit(params, positions[use[:, 0]], velocities[use[:, 0]],
                                  collab[use[:, 1]], iterations, gate, sigma_floor_m)
    if n_kept < 0:
        return params, n_use, np.inf
    return p, n_kept, std


@numba.njit(cache=True, nogil=True)
def subframe_refine(positions, velocities, collab, matches, params, gate, sigma_floor_m,
                    labels_a, labels_b, use_labels, max_rounds, iterations):
    """:func:`freealign.temporal.subframe.refine_subframe`: the sub-frame fit of ``matches``
    ``(K, 2)`` from ``params`` ``(theta, tx, ty, 0)``, alternated with the re-association
    (:func:`associate_centres`, within ``gate`` m) of the ego's ``positions`` ``(N, 2)``
    moved along their ``velocities`` ``(N, 2)`` (NaN: no track, the box stays put) by the
    fitted offset with the collaborator's ``collab`` ``(M, 2)`` under the fitted pose, until
    the matches stop changing, fewer than 3 associate, the refit constrains nothing or
    ``max_rounds`` rounds. Returns the last fit's parameters, its pairs used and standard
    deviation (s; inf: the first fit constrains nothing, and the parameters are
    ``params``), and its matches."""
    p, n_used, std = _subframe_pairs_fit(positions, velocities, collab, matches, params,
                                         iterations, gate, sigma_floor_m)
    if not np.isfinite(std):
        return params, n_used, std, matches
    n, m = positions.shape[0], collab.shape[0]
    predicted = np.empty((n, 2))
    mapped = np.empty((m, 2))
    for _ in range(max_rounds):
        c, s = np.cos(p[0]), np.sin(p[0])
        for i in range(n):
            for d in range(2):
                moving = velocities[i, d]
                predicted[i, d] = positions[i, d] + (0.0 if np.isnan(moving) else moving) * p[3]
        for j in range(m):
            mapped[j, 0] = collab[j, 0] * c + collab[j, 1] * -s + p[1]
            mapped[j, 1] = collab[j, 0] * s + collab[j, 1] * c + p[2]
        new = associate_centres(predicted, mapped, gate, labels_a, labels_b, use_labels)
        if len(new) < 3:
            break
        if new.shape == matches.shape and (new == matches).all():
            break
        start = np.array([np.arctan2(s, c), p[1], p[2], 0.0])
        p_new, n_new, std_new = _subframe_pairs_fit(positions, velocities, collab, new, start,
                                                    iterations, gate, sigma_floor_m)
        if not np.isfinite(std_new):
            break
        p, n_used, std, matches = p_new, n_new, std_new, new
    return p, n_used, std, matches


@numba.njit(cache=True, nogil=True)
def _block_sum32(a, lo, n):
    """:func:`_block_sum` in float32 (numpy's float32 pairwise-sum leaf)."""
    if n < 8:
        res = np.float32(0.0)
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - (n % 8):
        j = lo + i
        r0 += a[j]
        r1 += a[j + 1]
        r2 += a[j + 2]
        r3 += a[j + 3]
        r4 += a[j + 4]
        r5 += a[j + 5]
        r6 += a[j + 6]
        r7 += a[j + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@numba.njit(cache=True, nogil=True)
def _pairwise_sum32(a, n):
    """numpy's float32 ``add.reduce`` of ``a[:n]`` (:func:`_pairwise_sum` in float32)."""
    zero = np.float32(0.0)
    if n <= 128:
        return zero + _block_sum32(a, 0, n)
    depth = 2
    size = n
    while size > 128:
        size //= 2
        depth += 1
    los = np.empty(depth, np.int64)
    ns = np.empty(depth, np.int64)
    stage = np.zeros(depth, np.int64)
    left = np.empty(depth, np.float32)
    value = zero
    top = 0
    los[0], ns[0] = 0, n
    while top >= 0:
        count = ns[top]
        half = count // 2
        half -= half % 8
        if count <= 128:
            value = _block_sum32(a, los[top], count)
            top -= 1
        elif stage[top] == 0:
            stage[top] = 1
            los[top + 1], ns[top + 1], stage[top + 1] = los[top], half, 0
            top += 1
            continue
        elif stage[top] == 1:
            stage[top] = 2
            left[top] = value
            los[top + 1], ns[top + 1], stage[top + 1] = los[top] + half, count - half, 0
            top += 1
            continue
        else:
            value = left[top] + value
            top -= 1
    return zero + value


@numba.njit(cache=True, nogil=True)
def finish_pass(Da, Db, dirA, dirB, angle_tol, pair_reliable, u, v, n_anchor, tol,
                use_heading):
    """The consistency pass of :func:`freealign.mass._finish` over the pairs ``(u[i], v[i])``
    (anchors first): which pairs are kept ``(r,)`` (the grown pair with the most
    inconsistent edges dropped first, until none is left) and the float32 sum of the kept
    pairs' edge discrepancies over both directions (m)."""
    r = u.shape[0]
    diff = np.empty((r, r), np.float32)
    bad = np.zeros((r, r), np.bool_)
    for i in range(r):
        for j in range(r):
            d = abs(Da[u[i], u[j]] - Db[v[i], v[j]])
            diff[i, j] = d
            bad[i, j] = d > tol
    if use_heading:
        for i in range(r):
            if pair_reliable[u[i], v[i]]:
                for j in range(r):
                    if _half_turn32(dirA[u[i], u[j]], dirB[v[i], v[j]]) > angle_tol[u[i], u[j]]:
                        bad[i, j] = True
        for i in range(r):
            for j in range(i + 1, r):
                either = bad[i, j] or bad[j, i]
                bad[i, j] = either
                bad[j, i] = either
    counts = np.zeros(r, np.int64)
    for i in range(r):
        bad[i, i] = False
    for i in range(r):
        for j in range(r):
            counts[i] += bad[i, j]
    keep = np.ones(r, np.bool_)
    while True:
        worst = -1
        for i in range(n_anchor, r):
            if counts[i] > 0 and (worst < 0 or counts[i] > counts[worst]):
                worst = i
        if worst < 0:
            break
        keep[worst] = False
        for i in range(r):
            counts[i] -= bad[i, worst]
        counts[worst] = 0
        for i in range(r):
            bad[worst, i] = False
            bad[i, worst] = False
    kept = np.flatnonzero(keep)
    flat = np.empty(kept.shape[0] * kept.shape[0], np.float32)
    e = 0
    for i in kept:
        for j in kept:
            flat[e] = diff[i, j]
            e += 1
    return keep, _pairwise_sum32(flat, e)


@numba.njit(cache=True, nogil=True)
def first_of_each_row(partner, weights):
    """The ascending indices of the first of each distinct row of ``partner`` ``(K, n)``, rows
    told apart by the hash of :meth:`freealign.mass.Candidates.unique` (``partner + 1`` times
    ``weights`` ``(n,)`` uint64, wrapping sums)."""
    K, n = partner.shape
    keys = np.zeros(K, np.uint64)
    for k in range(K):
        h = np.uint64(0)
        for u in range(n):
            h += np.uint64(partner[k, u] + 1) * weights[u]
        keys[k] = h
    order = np.argsort(keys, kind="mergesort")
    first = np.empty(K, np.int64)
    count = 0
    for i in range(K):
        if i == 0 or keys[order[i]] != keys[order[i - 1]]:
            first[count] = order[i]
            count += 1
    return np.sort(first[:count])


@numba.njit(cache=True, nogil=True)
def finish_candidates(Da, Db, dirA, dirB, angle_tol, pair_reliable, partner, anchors_a,
                      anchors_b, n_anchor, discrepancy, chosen, tol, use_heading):
    """:meth:`freealign.mass.MassResult.finish` of each candidate ``chosen[i]``: its anchors,
    then its grown pairs by ascending discrepancy (stable), through :func:`finish_pass`. The
    kept pairs of all of them stacked ``(R, 2)``, the offsets ``(len(chosen) + 1,)`` of each
    one's rows, and the float32 discrepancy sums."""
    n = partner.shape[1]
    count = 0
    for i in range(chosen.shape[0]):
        for u in range(n):
            count += partner[chosen[i], u] >= 0
    pairs = np.empty((count, 2), np.int64)
    offsets = np.zeros(chosen.shape[0] + 1, np.int64)
    totals = np.empty(chosen.shape[0], np.float32)
    e = 0
    for i in range(chosen.shape[0]):
        k = chosen[i]
        na = n_anchor[k]
        is_anchor = np.zeros(n, np.bool_)
        for a in range(na):
            is_anchor[anchors_a[k, a]] = True
        us = np.array([u for u in range(n) if partner[k, u] >= 0 and not is_anchor[u]],
                      dtype=np.int64)
        order = np.argsort(discrepancy[k][us], kind="mergesort")
        r = na + us.shape[0]
        u = np.empty(r, np.int64)
        v = np.empty(r, np.int64)
        for a in range(na):
            u[a], v[a] = anchors_a[k, a], anchors_b[k, a]
        for j in range(us.shape[0]):
            u[na + j] = us[order[j]]
            v[na + j] = partner[k, us[order[j]]]
        keep, totals[i] = finish_pass(Da, Db, dirA, dirB, angle_tol, pair_reliable, u, v, na,
                                      tol, use_heading)
        for j in range(r):
            if keep[j]:
                pairs[e, 0], pairs[e, 1] = u[j], v[j]
                e += 1
        offsets[i + 1] = e
    return pairs[:e], offsets, totals


@numba.njit(cache=True, nogil=True)
def rank_grown(partner, anchors_a, anchors_b, n_anchor, discrepancy, weights, max_candidates,
               max_hypotheses, Da, Db, dirA, dirB, angle_tol, edge_reliable, tol,
               edge_heading, ca, cb, node_ok, pair_reliable, yaw_diff, gate2, heading_limit,
               use_heading, size_diff, consts, heading_outlier_rate, min_match_llr, radius2,
               unexplained_nats):
    """:func:`freealign.align.rank_hypotheses` after the expansion, in one call, for the grown
    candidates ``partner`` ``(K, n)`` (with their anchors, counts and discrepancies): the
    repeats dropped (:func:`first_of_each_row`), the ``max_candidates`` largest kept (stable),
    their :func:`score_partners` (evidence ``-inf`` below two pairs), the ``max_hypotheses``
    distinct ones of two or more pairs by descending evidence (stable) finished
    (:func:`finish_candidates`), and those that keep two or more pairs scored again.

    Returns the candidates' transforms ``(C, 3, 3)``, partners ``(C, n)`` and evidence
    ``(C,)``; the finished hypotheses' kept pairs stacked ``(R, 2)``, their row offsets
    ``(H + 1,)``, float32 discrepancy sums ``(H,)`` and anchor counts ``(H,)``; and their
    transforms ``(H, 3, 3)``, partners ``(H, n)`` and evidence ``(H,)``, in finishing order."""
    n = partner.shape[1]
    keep = first_of_each_row(partner, weights)
    size = np.zeros(keep.shape[0], np.int64)
    for i in range(keep.shape[0]):
        for u in range(n):
            size[i] += partner[keep[i], u] >= 0
    if keep.shape[0] > max_candidates:
        largest = np.sort(np.argsort(-size, kind="mergesort")[:max_candidates])
        keep, size = keep[largest], size[largest]
    T, assoc, llr = score_partners(ca, cb, partner[keep], node_ok, pair_reliable, yaw_diff,
                                   gate2, heading_limit, use_heading, size_diff, consts,
                                   heading_outlier_rate, min_match_llr, radius2,
                                   unexplained_nats)
    for i in range(keep.shape[0]):
        if size[i] < 2:
            llr[i] = -np.inf
    chosen = np.empty(min(max_hypotheses, keep.shape[0]), np.int64)
    n_chosen = 0
    for i in np.argsort(-llr, kind="mergesort"):
        if n_chosen >= max_hypotheses:
            break
        if size[i] < 2:
            continue
        repeat = False
        for j in range(n_chosen):
            same = True
            for u in range(n):
                if partner[keep[i], u] != partner[chosen[j], u]:
                    same = False
                    break
            if same:
                repeat = True
                break
        if not repeat:
            chosen[n_chosen] = keep[i]
            n_chosen += 1
    chosen = chosen[:n_chosen]
    pairs, offsets, totals = finish_candidates(Da, Db, dirA, dirB, angle_tol, edge_reliable,
                                               partner, anchors_a, anchors_b, n_anchor,
                                               discrepancy, chosen, tol, edge_heading)
    n_kept = 0
    for i in range(n_chosen):
        n_kept += offsets[i + 1] - offsets[i] >= 2
    h_partner = np.full((n_kept, n), -1, np.int64)
    h_offsets = np.zeros(n_kept + 1, np.int64)
    h_totals = np.empty(n_kept, np.float32)
    h_anchors = np.empty(n_kept, np.int64)
    h_pairs = np.empty((pairs.shape[0], 2), np.int64)
    h = 0
    e = 0
    for i in range(n_chosen):
        lo, hi = offsets[i], offsets[i + 1]
        if hi - lo < 2:
            continue
        for r in range(lo, hi):
            h_partner[h, pairs[r, 0]] = pairs[r, 1]
            h_pairs[e, 0], h_pairs[e, 1] = pairs[r, 0], pairs[r, 1]
            e += 1
        h_offsets[h + 1] = e
        h_totals[h] = totals[i]
        h_anchors[h] = n_anchor[chosen[i]]
        h += 1
    h_T, h_assoc, h_llr = score_partners(ca, cb, h_partner, node_ok, pair_reliable, yaw_diff,
                                         gate2, heading_limit, use_heading, size_diff, consts,
                                         heading_outlier_rate, min_match_llr, radius2,
                                         unexplained_nats)
    return (T, assoc, llr, h_pairs[:e], h_offsets, h_totals, h_anchors, h_T, h_assoc, h_llr)


@numba.njit(cache=True, nogil=True)
def _wrap_half_turn(angle):
    """numpy's ``(angle + pi / 2) % pi - pi / 2`` (:func:`freealign.graph.wrap_half_turn`),
    bit for bit: within two turns of zero the remainder is an exact subtraction (Sterbenz),
    so ``fmod`` is only called beyond."""
    x = angle + np.pi / 2
    if x == 0.0:
        mod = 0.0
    elif 0.0 < x < np.pi:
        mod = x
    elif np.pi <= x < 2.0 * np.pi:
        mod = x - np.pi
    elif -np.pi <= x < 0.0:
        mod = x + np.pi
    elif -2.0 * np.pi <= x < -np.pi:
        mod = x + np.pi
        mod = 0.0 if mod == 0.0 else mod + np.pi
    else:
        mod = x % np.pi
    return mod - np.pi / 2


@numba.njit(cache=True, nogil=True)
def graph_angles(edge_angle, yaw):
    """The angle tables of :func:`freealign.graph.build_graph` from the ``(N, N)`` edge angles
    (rad) and the ``(N,)`` yaws: ``direction`` (the edge in the source box's heading frame,
    modulo pi, 0 on the diagonal) and ``relative_yaw``, both float32."""
    n = yaw.shape[0]
    direction = np.empty((n, n), np.float32)
    relative = np.empty((n, n), np.float32)
    for i in range(n):
        for j in range(n):
            direction[i, j] = np.float32(_wrap_half_turn(edge_angle[i, j] - yaw[i]))
            relative[i, j] = np.float32(_wrap_half_turn(yaw[j] - yaw[i]))
        direction[i, i] = 0.0
    return direction, relative


@numba.njit(cache=True, nogil=True)
def yaw_differences(yaw_a, yaw_b):
    """``(n, m)`` ego yaw minus collaborator yaw, modulo pi (rad, float64)."""
    out = np.empty((yaw_a.shape[0], yaw_b.shape[0]), np.float64)
    for i in range(yaw_a.shape[0]):
        for j in range(yaw_b.shape[0]):
            out[i, j] = _wrap_half_turn(yaw_a[i] - yaw_b[j])
    return out


@numba.njit(cache=True, nogil=True)
def leaders(points, radius2):
    """Cluster ids ``(P,)`` of ``(P, 2)`` points (m) and their number, as
    :func:`freealign.temporal.link._leaders`: each point joins the first point (in order)
    within ``sqrt(radius2)`` of it; ids number those first points in index order."""
    P = points.shape[0]
    first = np.empty(P, np.int64)
    for i in range(P):
        for j in range(P):
            dx = points[i, 0] - points[j, 0]
            dy = points[i, 1] - points[j, 1]
            if dx * dx + dy * dy <= radius2:
                first[i] = j
                break
    used = np.zeros(P, np.bool_)
    for i in range(P):
        used[first[i]] = True
    rank = np.full(P, -1, np.int64)
    n = 0
    for j in range(P):
        if used[j]:
            rank[j] = n
            n += 1
    ids = np.empty(P, np.int64)
    for i in range(P):
        ids[i] = rank[first[i]]
    return ids, n


@numba.njit(cache=True, nogil=True)
def velocity_evidence(k, u, v, T, ego_track, ego_velocity, ego_span, collab_track,
                      collab_velocity, collab_span, step_m, noise_m, floor_m, share):
    """``(P,)`` the link tracker's ``_velocity_evidence`` of the matched pairs (hypothesis
    ``k``, ego box ``u``, collaborator box ``v``) under ``T`` ``(K, 3, 3)``, from both agents'
    tracks (box -> track, track velocities m per frame, spans in frames); ``step_m`` the
    moving threshold (m per frame), ``noise_m`` the tracks' end noise (m), ``floor_m`` the
    velocity floor, ``share`` the outlier share. The chance density averages over the ego's
    tracks with a velocity with numpy's pairwise sum."""
    P = k.shape[0]
    out = np.zeros(P, np.float64)
    pool_n = 0
    for t in range(ego_span.shape[0]):
        pool_n += ego_span[t] > 0
    pool = np.empty((pool_n, 2), np.float64)
    q = 0
    for t in range(ego_span.shape[0]):
        if ego_span[t] > 0:
            pool[q, 0], pool[q, 1] = ego_velocity[t, 0], ego_velocity[t, 1]
            q += 1
    terms = np.empty(pool_n, np.float64)
    two_pi = 2.0 * np.pi
    for p in range(P):
        te, tc = ego_track[u[p]], collab_track[v[p]]
        se, sc = ego_span[te], collab_span[tc]
        if se <= 0 or sc <= 0:
            continue
        mx, my = ego_velocity[te, 0], ego_velocity[te, 1]
        cx, cy = collab_velocity[tc, 0], collab_velocity[tc, 1]
        if not (np.sqrt(mx**2 + my**2) >= step_m or np.sqrt(cx**2 + cy**2) >= step_m):
            continue
        R = T[k[p]]
        tx = R[0, 0] * cx + R[0, 1] * cy
        ty = R[1, 0] * cx + R[1, 1] * cy
        var = (2.0 * noise_m**2 / max(se, 1) ** 2 + 2.0 * noise_m**2 / max(sc, 1) ** 2
               + floor_m**2)
        under = np.exp(-0.5 * ((mx - tx) ** 2 + (my - ty) ** 2) / var) / (two_pi * var)
        for i in range(pool_n):
            d2 = (mx - pool[i, 0]) ** 2 + (my - pool[i, 1]) ** 2
            terms[i] = np.exp(-0.5 * d2 / var) / (two_pi * var)
        chance = _pairwise_sum(terms, pool_n) / pool_n
        out[p] = np.log((1.0 - share) * under / chance + share)
    return out


@numba.njit(cache=True, nogil=True)
def side_object_evidence(k, frame, box, box_frame, unexplained, places, pair_llr, K, F,
                         radius2, miss, with_llr, totals, objects):
    """One side's part of the link tracker's ``_object_evidence``: its observations, the
    matched pairs (hypothesis ``k``, view ``frame``, this side's box ``box``, evidence
    ``pair_llr``, all ``(P,)``) and its unexplained boxes (``unexplained`` ``(K, B)``, box
    views ``box_frame`` ``(B,)``), put at ``places`` ``(B, 2)``, newest view first and in each
    view the matched pairs before the unexplained boxes (the reference's stable sort), then
    :func:`object_evidence`."""
    P, B = k.shape[0], box_frame.shape[0]
    n = P
    for j in range(K):
        for b in range(B):
            n += unexplained[j, b]
    hyp = np.empty(n, np.int64)
    fr = np.empty(n, np.int64)
    pts = np.empty((n, 2), np.float64)
    llr = np.empty(n, np.float64)
    matched = np.empty(n, np.bool_)
    e = 0
    for f in range(F - 1, -1, -1):
        for p in range(P):
            if frame[p] == f:
                hyp[e], fr[e], llr[e], matched[e] = k[p], f, pair_llr[p], True
                pts[e, 0], pts[e, 1] = places[box[p], 0], places[box[p], 1]
                e += 1
        for j in range(K):
            for b in range(B):
                if unexplained[j, b] and box_frame[b] == f:
                    hyp[e], fr[e], llr[e], matched[e] = j, f, 0.0, False
                    pts[e, 0], pts[e, 1] = places[b, 0], places[b, 1]
                    e += 1
    object_evidence(hyp, fr, pts, llr, matched, K, F, radius2, miss, with_llr, totals,
                    objects)


@numba.njit(cache=True, nogil=True)
def object_evidence(hyp, frame, pts, llr, matched, K, F, radius2, miss, with_llr, totals,
                    objects):
    """:func:`freealign.temporal.link._side_terms` (one side's terms of the windowed object
    evidence, added into ``totals`` ``(K, F)`` and, ``with_llr``, ``objects``), in the same
    order of operations: per hypothesis, its observations clustered as :func:`leaders`,
    counted per suffix of the window."""
    P = hyp.shape[0]
    for j in range(K):
        n = 0
        for p in range(P):
            if hyp[p] == j:
                n += 1
        if n == 0:
            continue
        sel = np.empty(n, np.int64)
        q = 0
        for p in range(P):
            if hyp[p] == j:
                sel[q] = p
                q += 1
        sub = np.empty((n, 2))
        for a in range(n):
            sub[a, 0] = pts[sel[a], 0]
            sub[a, 1] = pts[sel[a], 1]
        c, n_c = leaders(sub, radius2)
        n_match = np.zeros((n_c, F))
        n_any = np.zeros((n_c, F))
        s_llr = np.zeros((n_c, F))
        for a in range(n):
            p = sel[a]
            m = 1.0 if matched[p] else 0.0
            n_match[c[a], frame[p]] += m
            n_any[c[a], frame[p]] += 1.0
            if with_llr:
                s_llr[c[a], frame[p]] += llr[p] * m
        for i in range(n_c):  # counts over the suffix of the window from each frame on
            for f in range(F - 2, -1, -1):
                n_match[i, f] += n_match[i, f + 1]
                n_any[i, f] += n_any[i, f + 1]
                if with_llr:
                    s_llr[i, f] += s_llr[i, f + 1]
        for f in range(F):
            unexplained = 0
            for i in range(n_c):
                if n_match[i, f] == 0 and n_any[i, f] > 0:
                    unexplained += 1
            totals[j, f] += miss * unexplained
        if with_llr:
            for f in range(F):
                acc = 0.0
                count = 0
                for i in range(n_c):
                    if n_match[i, f] > 0:
                        acc += s_llr[i, f] / max(n_match[i, f], 1.0)
                        count += 1
                totals[j, f] += acc
                objects[j, f] = count
