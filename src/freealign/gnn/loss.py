"""The paper's contrastive loss on edge features, with balanced negative sampling.

For a pair of graphs with true correspondences, a *positive* is a pair of corresponding
edges, (i, u) of the ego and (j, v) of the collaborator with (i, j) and (u, v) true matches;
its features are pulled together (squared L2). Each positive is paired with one *negative*: the
same edge of one side against a non-corresponding edge of the other (sides alternating); half
of the negatives are *hard*, drawn among the edges whose length agrees within
``hard_tolerance_m`` (those that distances alone cannot reject, i.e. what MASS needs the
features for), the rest uniformly. Negatives are pushed beyond the margin gamma::

    L = mean_pos ||W_a[i,u] - W_b[j,v]||^2 + mean_neg max(0, gamma - ||W_a[i,u] - W_b[j',v']||)^2
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from freealign._rng import as_generator

if TYPE_CHECKING:
    import torch

__all__ = ["EdgeSamples", "contrastive_loss", "sample_edges"]


@dataclass(frozen=True)
class EdgeSamples:
    """Edge pairs of a batch of graph pairs.

    Attributes:
        positive: ``(P, 5)`` int rows ``(pair, i, u, j, v)``: edge (i, u) of the ego
            corresponds to edge (j, v) of the collaborator.
        negative: ``(Q, 5)`` int rows of non-corresponding edges, same layout.
        hard: ``(Q,)`` bool, which negatives were drawn among length-compatible edges.
    """

    positive: NDArray[np.int64]
    negative: NDArray[np.int64]
    hard: NDArray[np.bool_]


def _upper_edges(n: int) -> NDArray[np.int64]:
    i, u = np.triu_indices(n, k=1)
    return np.stack([i, u], axis=1)


def _one_pair(k: int, matches: NDArray[np.int64], Da: NDArray, Db: NDArray,
              gen: np.random.Generator, max_positives: int, hard_fraction: float,
              hard_tolerance_m: float) -> tuple[list, list, list]:
    a, b = np.triu_indices(len(matches), k=1)
    if len(a) == 0:
        return [], [], []
    if len(a) > max_positives:
        keep = gen.choice(len(a), size=max_positives, replace=False)
        a, b = a[keep], b[keep]
    i, j = matches[a, 0], matches[a, 1]
    u, v = matches[b, 0], matches[b, 1]
    pos = np.stack([np.full(len(a), k), i, u, j, v], axis=1)
    # negatives: keep the ego edge and replace the collaborator's (even rows) or the reverse
    flip = np.arange(len(a)) % 2 == 1
    negs, hards = [], []
    for side_flip in (False, True):
        rows = np.flatnonzero(flip == side_flip)
        if len(rows) == 0:
            continue
        length = (Db[j[rows], v[rows]] if side_flip else Da[i[rows], u[rows]])
        D_other = Da if side_flip else Db
        edges = _upper_edges(len(D_other))
        own = (np.stack([i[rows], u[rows]], 1) if side_flip
               else np.stack([j[rows], v[rows]], 1))
        same = (((edges[None, :, 0] == own[:, None, 0]) & (edges[None, :, 1] == own[:, None, 1]))
                | ((edges[None, :, 0] == own[:, None, 1]) & (edges[None, :, 1] == own[:, None, 0])))
        allowed = ~same
        close = allowed & (np.abs(D_other[edges[:, 0], edges[:, 1]][None] - length[:, None])
                           <= hard_tolerance_m)
        want_hard = gen.random(len(rows)) < hard_fraction
        use_hard = want_hard & close.any(axis=1)
        pool = np.where(use_hard[:, None], close, allowed)
        ok = pool.any(axis=1)
        pick = np.argmax(gen.random(pool.shape) * pool, axis=1)
        rows, pick, use_hard = rows[ok], pick[ok], use_hard[ok]
        e0, e1 = edges[pick, 0], edges[pick, 1]
        if side_flip:
            neg = np.stack([np.full(len(rows), k), e0, e1, j[rows], v[rows]], axis=1)
        else:
            neg = np.stack([np.full(len(rows), k), i[rows], u[rows], e0, e1], axis=1)
        negs.append(neg)
        hards.append(use_hard)
    return [pos], negs, hards


def sample_edges(matches: list[NDArray[np.int64]], distances_a: list[NDArray],
                 distances_b: list[NDArray], rng: int | np.random.Generator | None, *,
                 max_positives: int = 256, hard_fraction: float = 0.5,
                 hard_tolerance_m: float = 1.0) -> EdgeSamples:
    """Positives and balanced negatives (one per positive) of a batch of pairs.

    Args:
        matches: per pair, ``(K, 2)`` true correspondences.
        distances_a, distances_b: per pair, the ``(N, N)`` / ``(M, M)`` centre distances (m).
        rng: randomness of the sampling.
        max_positives: at most this many positives per pair (drawn at random).
        hard_fraction: share of negatives drawn among length-compatible edges (where any).
        hard_tolerance_m: two edge lengths are compatible within this (m).
    """
    if not 0.0 <= hard_fraction <= 1.0:
        raise ValueError(f"hard_fraction: expected a number in [0, 1], got {hard_fraction}")
    gen = as_generator(rng)
    pos, neg, hard = [], [], []
    for k, (m, Da, Db) in enumerate(zip(matches, distances_a, distances_b, strict=True)):
        p, q, h = _one_pair(k, np.asarray(m, dtype=np.int64).reshape(-1, 2), Da, Db, gen,
                            max_positives, hard_fraction, hard_tolerance_m)
        pos += p
        neg += q
        hard += h
    empty = np.zeros((0, 5), dtype=np.int64)
    return EdgeSamples(np.concatenate(pos).astype(np.int64) if pos else empty,
                       np.concatenate(neg).astype(np.int64) if neg else empty,
                       np.concatenate(hard) if hard else np.zeros(0, dtype=bool))


def contrastive_loss(W_a: torch.Tensor, W_b: torch.Tensor, samples: EdgeSamples,
                     margin: float) -> tuple[torch.Tensor, dict[str, float]]:
    """The contrastive loss of the module docstring.

    Args:
        W_a, W_b: ``(B, N, N, k)`` / ``(B, M, M, k)`` edge features of the ego / collaborator
            graphs of B pairs.
        samples: from :func:`sample_edges`.
        margin: gamma, the feature distance negatives are pushed beyond.

    Returns:
        ``(loss, stats)``: a scalar tensor, and the mean positive / negative feature distances
        and the share of negatives inside the margin.
    """
    import torch

    if margin <= 0:
        raise ValueError(f"margin: expected > 0, got {margin}")
    if len(samples.positive) == 0:
        raise ValueError("samples: expected at least one positive edge pair, got none")

    def gather(rows: NDArray[np.int64]) -> torch.Tensor:
        r = torch.from_numpy(rows)
        fa = W_a[r[:, 0], r[:, 1], r[:, 2]]
        fb = W_b[r[:, 0], r[:, 3], r[:, 4]]
        return ((fa - fb) ** 2).sum(-1)

    d2_pos = gather(samples.positive)
    loss = d2_pos.mean()
    stats = {"positive_distance": float(d2_pos.detach().sqrt().mean())}
    if len(samples.negative):
        d_neg = (gather(samples.negative) + 1e-9).sqrt()
        loss = loss + (torch.relu(margin - d_neg) ** 2).mean()
        stats["negative_distance"] = float(d_neg.detach().mean())
        stats["negatives_inside_margin"] = float((d_neg.detach() < margin).float().mean())
    return loss, stats
