"""Grouped reductions on flat arrays: the sparse counterpart of ``argmin`` along an axis."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def first_per_group(group: NDArray[np.int64], key: NDArray, tie: NDArray[np.int64]
                    ) -> NDArray[np.int64]:
    """Index of the element with the smallest ``key`` (then the smallest ``tie``) of each
    distinct ``group`` value, in increasing group order."""
    order = np.lexsort((tie, key, group))
    g = group[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = g[1:] != g[:-1]
    return order[first]
