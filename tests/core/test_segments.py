"""freealign._segments.first_per_group against its definition, the three-key sort."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from freealign._segments import first_per_group

FAST = settings(max_examples=200, deadline=None)


def by_lexsort(group: np.ndarray, key: np.ndarray, tie: np.ndarray) -> np.ndarray:
    """The first element of each group after sorting by (group, key, tie), stably."""
    order = np.lexsort((tie, key, group))
    g = group[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = g[1:] != g[:-1]
    return order[first]


@FAST
@given(st.integers(0, 10_000), st.integers(0, 60), st.integers(1, 8), st.integers(1, 4),
       st.booleans(), st.sampled_from(["float", "int", "nan"]))
def test_first_per_group_is_the_first_after_the_three_key_sort(seed, size, n_groups, n_keys,
                                                               sort_groups, kind):
    """Few distinct keys and ties, so that equal keys and equal (key, tie) pairs occur; sorted
    and unsorted groups; integer keys; NaN keys (which take the sort)."""
    rng = np.random.default_rng(seed)
    group = rng.integers(0, n_groups, size)
    if sort_groups:
        group = np.sort(group)
    key = rng.integers(-n_keys, n_keys, size).astype(np.float64 if kind != "int" else np.int64)
    if kind == "nan" and size:
        key[rng.random(size) < 0.3] = np.nan
    tie = rng.integers(0, 3, size)
    if kind == "nan" and size and seed % 2:  # a float tie with NaN
        tie = tie.astype(np.float64)
        tie[rng.random(size) < 0.3] = np.nan
    got = first_per_group(group, key, tie)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, by_lexsort(group, key, tie))


def test_first_per_group_picks_the_smallest_key_then_tie_then_the_first():
    group = np.array([2, 0, 2, 0, 2, 1])
    key = np.array([0.5, 3.0, 0.5, 1.0, 0.5, -0.0])
    tie = np.array([4, 0, 1, 9, 1, 0])
    # group 0: key 1.0 at index 3; group 1: index 5; group 2: key 0.5, tie 1 at 2 and 4 -> 2
    np.testing.assert_array_equal(first_per_group(group, key, tie), [3, 5, 2])
    assert first_per_group(np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64)).size == 0
