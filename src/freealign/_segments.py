"""Grouped reductions on flat arrays: the sparse counterpart of ``argmin`` along an axis."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def first_per_group(group: NDArray[np.int64], key: NDArray, tie: NDArray[np.int64]
                    ) -> NDArray[np.int64]:
    """Index of the element with the smallest ``key`` (then the smallest ``tie``, then the
    first) of each distinct ``group`` value, in increasing group order: the first element of
    each group after ``np.lexsort((tie, key, group))``.

    One stable sort by ``group`` (none when it is sorted already) and two grouped minimums
    instead of the three-key sort, which the numpy path's association and MASS run on every
    (transform, node, node) triple within the gate: at 250,000 elements about 8x faster for
    sorted groups, 2x for unsorted ones. A ``key`` or ``tie`` with NaN takes the sort."""
    group, key, tie = np.asarray(group), np.asarray(key), np.asarray(tie)
    if len(group) == 0:
        return np.zeros(0, dtype=np.int64)
    if any(a.dtype.kind == "f" and not np.isfinite(a).all() for a in (key, tie)):
        order = np.lexsort((tie, key, group))
        return order[_run_starts(group[order])].astype(np.int64)
    if (group[1:] >= group[:-1]).all():
        order = np.arange(len(group))
        g = group
    else:
        order = np.argsort(group, kind="stable")
        g = group[order]
    k, t = key[order], tie[order]
    new = _run_starts(g)
    starts = np.flatnonzero(new)
    member = np.cumsum(new) - 1  # each element's group, 0-based, in increasing group order
    at_min = k == np.minimum.reduceat(k, starts)[member]
    at_min &= t == np.minimum.reduceat(np.where(at_min, t, t.max()), starts)[member]
    picked = np.flatnonzero(at_min)
    return order[picked[_run_starts(member[picked])]].astype(np.int64)


def _run_starts(values: NDArray) -> NDArray[np.bool_]:
    """``(N,)`` True where ``values`` differs from the element before it (always at 0)."""
    starts = np.ones(len(values), dtype=bool)
    starts[1:] = values[1:] != values[:-1]
    return starts
