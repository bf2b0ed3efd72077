"""Fuzz: random and malformed inputs never crash align(): a result, or a ValueError."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from freealign import AlignResult, align, align_temporal

FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)
SANE = st.floats(min_value=-200.0, max_value=200.0, allow_nan=False, width=64)


def _call(ego, collab, **kwargs):
    try:
        res = align(ego, collab, **kwargs)
    except ValueError:
        return None
    assert isinstance(res, AlignResult)
    assert res.transform.shape == (3, 3) and np.all(np.isfinite(res.transform))
    if not res.success:
        np.testing.assert_array_equal(res.transform, np.eye(3))
    return res


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(arrays(np.float64, st.tuples(st.integers(0, 12), st.integers(0, 9)), elements=FLOATS),
       arrays(np.float64, st.tuples(st.integers(0, 12), st.integers(0, 9)), elements=FLOATS))
def test_malformed_arrays_give_a_result_or_value_error(ego, collab):
    _call(ego, collab)


def _boxes(n_max: int):
    row = st.tuples(SANE, SANE, SANE, st.floats(0.1, 20.0), st.floats(0.1, 5.0),
                    st.floats(0.1, 5.0), st.floats(-10.0, 10.0))
    return st.lists(row, min_size=0, max_size=n_max).map(
        lambda rows: np.array(rows, dtype=np.float64).reshape(-1, 7))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_boxes(25), _boxes(25),
       st.one_of(st.none(), st.lists(st.integers(-3, 3), min_size=0, max_size=25)))
def test_random_valid_boxes_never_crash(ego, collab, labels):
    ego_labels = None if labels is None else np.resize(np.array(labels or [0]), len(ego))
    _call(ego, collab, ego_labels=ego_labels, collab_labels=None)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_boxes(12), st.integers(0, 3))
def test_duplicated_and_degenerate_layouts_never_crash(boxes, copies):
    """Identical boxes, all on one point or one line: ties and degenerate fits."""
    stacked = np.concatenate([boxes] * (copies + 1)) if len(boxes) else boxes
    _call(stacked, stacked)
    line = stacked.copy()
    line[:, 1] = 0.0
    _call(line, line)


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_boxes(10), min_size=1, max_size=4), _boxes(10))
def test_temporal_search_never_crashes(history, collab):
    odometry = [np.eye(3)] * len(history)
    try:
        res = align_temporal(history, collab, odometry)
    except ValueError:
        return
    assert res.success in (True, False)
    assert (res.lag >= 0) == res.success


def test_far_or_huge_boxes_are_rejected_with_a_message():
    import pytest

    box = np.array([[0.0, 0.0, 0.0, 4.5, 1.9, 1.5, 0.0]] * 3)
    far = box.copy()
    far[0, 0] = 1e300
    with pytest.raises(ValueError, match="centres within"):
        align(far, box)
    huge = box.copy()
    huge[1, 3] = 1e5
    with pytest.raises(ValueError, match="positive sizes"):
        align(box, huge)
