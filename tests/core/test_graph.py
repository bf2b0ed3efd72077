"""Salient-object graph (freealign.graph): SE(2) and yaw-flip invariance, permutation,
mirror images, input guards."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from tolerances import ATOL_FLOAT32_M, ATOL_FLOAT32_RAD

from freealign.evaluation.planted import make_layout, random_se2
from freealign.geometry import transform_boxes
from freealign.graph import build_graph, wrap_half_turn

FAST = settings(max_examples=40, deadline=None)
seeds = st.integers(0, 2**32 - 1)


def off_diagonal(n: int) -> np.ndarray:
    # the diagonal holds no edge (i -> i); its direction entry carries no meaning
    return ~np.eye(n, dtype=bool)


def assert_same_modulo_pi(a, b, mask=None):
    d = np.abs(wrap_half_turn(np.asarray(a, np.float64) - np.asarray(b, np.float64)))
    if mask is not None:
        d = d[mask]
    assert d.max(initial=0.0) <= ATOL_FLOAT32_RAD, d.max(initial=0.0)


def layout(seed: int, n: int) -> np.ndarray:
    return make_layout(n, seed, extent_m=80.0)


@FAST
@given(seeds, st.integers(2, 15))
def test_attributes_invariant_under_se2(seed, n):
    boxes = layout(seed, n)
    T = random_se2(np.random.default_rng(seed + 1), max_translation_m=500.0)
    g = build_graph(boxes)
    h = build_graph(transform_boxes(T, boxes))
    off = off_diagonal(n)
    assert np.allclose(g.distance, h.distance, atol=ATOL_FLOAT32_M)
    assert_same_modulo_pi(g.direction, h.direction, off)
    assert_same_modulo_pi(g.relative_yaw, h.relative_yaw)
    assert np.array_equal(g.heading_reliable, h.heading_reliable)


@FAST
@given(seeds, st.integers(2, 15), st.data())
def test_attributes_invariant_under_yaw_flip(seed, n, data):
    boxes = layout(seed, n)
    flip = np.array(data.draw(st.lists(st.booleans(), min_size=n, max_size=n)))
    flipped = boxes.copy()
    flipped[flip, 6] += np.pi
    g, h = build_graph(boxes), build_graph(flipped)
    assert np.array_equal(g.distance, h.distance)
    assert_same_modulo_pi(g.direction, h.direction, off_diagonal(n))
    assert_same_modulo_pi(g.relative_yaw, h.relative_yaw)


@FAST
@given(seeds, st.integers(2, 15))
def test_permuting_boxes_permutes_matrices(seed, n):
    boxes = layout(seed, n)
    perm = np.random.default_rng(seed).permutation(n)
    labels = np.arange(n) % 3
    scores = np.linspace(0.1, 0.9, n)
    g = build_graph(boxes, labels=labels, scores=scores)
    h = build_graph(boxes[perm], labels=labels[perm], scores=scores[perm])
    ix = np.ix_(perm, perm)
    assert np.array_equal(h.distance, g.distance[ix])
    assert np.array_equal(h.direction[off_diagonal(n)], g.direction[ix][off_diagonal(n)])
    assert np.array_equal(h.relative_yaw, g.relative_yaw[ix])
    assert np.array_equal(h.labels, labels[perm])
    assert np.array_equal(h.scores, scores[perm])
    assert np.array_equal(h.heading_reliable, g.heading_reliable[perm])


@FAST
@given(seeds, st.integers(3, 15))
def test_mirror_flips_direction_sign(seed, n):
    boxes = layout(seed, n)
    mirrored = boxes.copy()
    mirrored[:, 1] *= -1
    mirrored[:, 6] *= -1
    g, h = build_graph(boxes), build_graph(mirrored)
    assert g.heading_reliable.all()  # car-like boxes: l / w >= 3.8 / 2.1 > 1.4
    off = off_diagonal(n)
    # distances cannot tell a layout from its mirror image ...
    assert np.allclose(g.distance, h.distance, atol=ATOL_FLOAT32_M)
    # ... the edge direction in the box's heading frame can: it changes sign
    assert_same_modulo_pi(h.direction, -g.direction, off)
    assert_same_modulo_pi(h.relative_yaw, -g.relative_yaw)
    # and for a generic layout that is a real change, not a no-op
    assert np.abs(wrap_half_turn(h.direction - g.direction.astype(np.float64)))[off].max() > 0.05


def test_the_mirror_graph_is_the_graph_of_the_mirrored_boxes_built_once():
    boxes = layout(7, 9)
    labels, scores = np.arange(9) % 2, np.linspace(0.5, 0.9, 9)
    g = build_graph(boxes, labels=labels, scores=scores)
    mirrored = boxes.copy()
    mirrored[:, 1] *= -1
    mirrored[:, 6] *= -1
    h = build_graph(mirrored, labels=labels, scores=scores)
    m = g.mirror
    assert g.mirror is m  # every level and buffered frame reuses it
    for name in ("boxes", "centres", "labels", "scores", "heading_reliable", "distance",
                 "direction", "relative_yaw"):
        assert np.array_equal(getattr(m, name), getattr(h, name)), name


def test_the_mirror_graph_keeps_its_angles_in_range_on_the_axes():
    """Yaws of exactly 0 and +-pi/2 and edges along the axes put angles on the wrap boundary:
    the mirror's stay in [-pi/2, pi/2) and equal the rebuilt mirror's modulo pi; its reliable
    headings are the graph's own (here built with a larger aspect ratio than the default)."""
    boxes = np.array([[0.0, 0.0, 0.8, 4.5, 1.9, 1.6, 0.0],
                      [10.0, 0.0, 0.8, 4.5, 1.9, 1.6, np.pi / 2],
                      [0.0, 10.0, 0.8, 4.5, 1.9, 1.6, -np.pi / 2],
                      [10.0, 10.0, 0.8, 2.5, 1.9, 1.6, np.pi]])
    g = build_graph(boxes, min_aspect_ratio=2.0)
    mirrored = boxes.copy()
    mirrored[:, 1] *= -1
    mirrored[:, 6] *= -1
    h = build_graph(mirrored, min_aspect_ratio=2.0)
    half = np.float32(np.pi / 2)
    for name in ("direction", "relative_yaw"):
        angle = getattr(g.mirror, name)
        assert angle.dtype == np.float32 and (angle >= -half).all() and (angle < half).all()
        assert np.abs(wrap_half_turn(angle.astype(np.float64) - getattr(h, name))).max() < 1e-6
    assert g.heading_reliable.tolist() == [True, True, True, False]
    np.testing.assert_array_equal(g.mirror.heading_reliable, g.heading_reliable)


def test_attributes_by_hand():
    boxes = np.array([
        [0.0, 0.0, 0.8, 4.5, 1.8, 1.5, 0.0],          # heading +x
        [3.0, 4.0, 0.8, 4.5, 1.8, 1.5, np.pi / 2],    # heading +y, 5 m away
        [0.0, -6.0, 0.8, 2.0, 1.9, 1.5, np.pi],       # almost square: heading unreliable
    ])
    g = build_graph(boxes)
    assert g.n_nodes == 3
    assert g.distance.dtype == np.float32 and g.direction.dtype == np.float32
    assert np.allclose(g.distance, [[0, 5, 6], [5, 0, np.hypot(3, 10)], [6, np.hypot(3, 10), 0]])
    assert g.direction[0, 1] == pytest.approx(np.arctan2(4, 3))
    # from box 1 (heading +y) box 0 is at angle atan2(-4, -3) - pi/2, modulo pi
    assert g.direction[1, 0] == pytest.approx(float(wrap_half_turn(np.arctan2(-4, -3) - np.pi / 2)))
    assert g.direction[0, 2] == pytest.approx(-np.pi / 2)  # straight sideways: wraps to -pi/2
    assert g.relative_yaw[0, 1] == pytest.approx(-np.pi / 2)  # +-90 deg wraps to -pi/2
    assert g.relative_yaw[0, 2] == pytest.approx(0.0, abs=1e-6)  # yaw pi is yaw 0 modulo pi
    assert g.heading_reliable.tolist() == [True, True, False]
    assert build_graph(boxes, min_aspect_ratio=1.0).heading_reliable.all()


def test_empty_graph():
    g = build_graph(np.zeros((0, 7)))
    assert g.n_nodes == 0 and g.distance.shape == (0, 0)


@pytest.mark.parametrize(
    ("boxes", "kwargs", "match"),
    [
        (np.full((2, 7), np.nan), {}, "boxes: expected finite values, got NaN or inf"),
        (np.array([[0, 0, 0, 4, 2, 1.5, np.inf]]), {}, "expected finite values"),
        (np.zeros((3, 6)), {}, r"expected shape \(N, 7\) \[x, y, z, l, w, h, yaw\], got \(3, 6\)"),
        (np.zeros(7), {}, r"expected shape \(N, 7\).*got \(7,\)"),
        (np.zeros((2, 7, 1)), {}, r"expected shape \(N, 7\)"),
        (np.array([[0, 0, 0, 4, 0, 1.5, 0]]), {}, r"expected positive sizes l, w, h; boxes \[0\]"),
        (np.array([[0, 0, 0, 4, 2, 1.5, 0], [5, 0, 0, -4, 2, 1.5, 0]]), {},
         r"positive sizes.*boxes \[1\]"),
        (make_layout(6, 0), {"max_boxes": 5}, "expected at most max_boxes=5 boxes, got 6"),
        (make_layout(3, 0), {"labels": [1, 1]}, "boxes labels: expected 3 values.*got 2"),
        (make_layout(3, 0), {"labels": [1.5, 1, 1]}, "expected integer class labels"),
        (make_layout(3, 0), {"scores": [0.5] * 4}, "boxes scores: expected 3 values.*got 4"),
        (make_layout(3, 0), {"scores": [0.5, np.nan, 0.5]}, "scores: expected finite"),
        ([["a"] * 7], {}, "expected a numeric array"),
    ],
)
def test_bad_input_raises(boxes, kwargs, match):
    with pytest.raises(ValueError, match=match):
        build_graph(boxes, **kwargs)


def test_name_appears_in_messages_and_limits_pass():
    with pytest.raises(ValueError, match="collab: expected shape"):
        build_graph(np.zeros((2, 5)), name="collab")
    g = build_graph(make_layout(5, 0), max_boxes=5, labels=[1.0, 2, 1, 1, 2])
    assert g.labels.dtype == np.int64 and g.labels.tolist() == [1, 2, 1, 1, 2]


# ---------------------------------------------------------------------------------------------
# each object once (SalientGraph.distinct)


def _cars(centres, widths=None) -> np.ndarray:
    boxes = np.tile([0.0, 0.0, 0.0, 4.5, 1.9, 1.5, 0.3], (len(centres), 1))
    boxes[:, :2] = centres
    if widths is not None:
        boxes[:, 4] = widths
        boxes[:, 3] = np.maximum(boxes[:, 3] * np.asarray(widths) / 1.9, np.asarray(widths))
    return boxes


def test_distinct_keeps_the_most_confident_copy_and_its_tables():
    boxes = _cars([(0.0, 0.0), (10.0, 0.0), (0.3, 0.1), (20.0, 5.0)])
    graph = build_graph(boxes, scores=[0.4, 0.8, 0.9, 0.7], labels=[2, 1, 2, 1])
    kept = graph.distinct(0.5)
    assert kept.index.tolist() == [1, 2, 3]
    rows = [1, 2, 3]
    alone = build_graph(boxes[rows], scores=np.array([0.8, 0.9, 0.7]), labels=[1, 2, 1])
    for name in ("boxes", "centres", "labels", "scores", "heading_reliable", "distance",
                 "direction", "relative_yaw"):
        assert np.array_equal(getattr(kept, name), getattr(alone, name)), name
    assert kept.rows(np.array([0, 2])).tolist() == [1, 3]
    assert np.array_equal(kept.mirror.index, kept.index)


def test_distinct_keeps_boxes_of_two_classes():
    """A box given as two classes keeps both: the other agent may give either, and boxes of
    different classes never match."""
    boxes = _cars([(0.0, 0.0), (0.2, 0.0), (10.0, 0.0)])
    assert build_graph(boxes, labels=[1, 2, 1]).distinct(0.5).n_nodes == 3
    assert build_graph(boxes, labels=[1, 1, 1]).distinct(0.5).n_nodes == 2


def test_distinct_bound_is_the_shorter_side_however_the_boxes_are_given():
    """Cars given width first (l and w swapped, a quarter turn on) side by side 2 m apart
    stay two: the bound is half the shorter side, not half the w column."""
    boxes = _cars([(0, 0), (0, 2.0)])
    boxes[:, 3], boxes[:, 4], boxes[:, 6] = 1.9, 4.5, 0.3 + np.pi / 2
    assert build_graph(boxes).distinct(0.5).n_nodes == 2


def test_distinct_bound_is_a_share_of_the_narrower_width():
    """Cars side by side (2 m apart, 1.9 m wide) stay two; 0.9 m apart they are one. A
    pedestrian (0.6 m wide) 0.35 m from a car's centre stays, 0.25 m from it does not."""
    assert build_graph(_cars([(0, 0), (0, 2.0)])).distinct(0.5).n_nodes == 2
    assert build_graph(_cars([(0, 0), (0, 0.9)])).distinct(0.5).n_nodes == 1
    far = build_graph(_cars([(0, 0), (0.35, 0)], widths=[1.9, 0.6]))
    near = build_graph(_cars([(0, 0), (0.25, 0)], widths=[1.9, 0.6]))
    assert far.distinct(0.5).n_nodes == 2 and near.distinct(0.5).n_nodes == 1


def test_distinct_suppresses_greedily_by_confidence():
    """A chain a - b - c, each 0.6 m from the next (1.2 m from a to c): b the most confident
    drops both; a the most confident drops b, and c, close only to b, stays."""
    boxes = _cars([(0, 0), (0.6, 0), (1.2, 0)])
    assert build_graph(boxes, scores=[0.5, 0.9, 0.4]).distinct(0.5).index.tolist() == [1]
    assert build_graph(boxes, scores=[0.9, 0.5, 0.4]).distinct(0.5).index.tolist() == [0, 2]
    assert build_graph(boxes).distinct(0.5).index.tolist() == [0, 2]  # no scores: in order


def test_distinct_changes_nothing_without_close_boxes_or_a_fraction():
    graph = build_graph(layout(3, 12))
    assert graph.distinct(0.5) is graph and graph.index is None
    twice = build_graph(np.vstack([layout(3, 12)] * 2))
    assert twice.distinct(None) is twice
    assert twice.distinct(0.5).index.tolist() == list(range(12))
    assert graph.rows(np.array([3, 1])).tolist() == [3, 1]


@FAST
@given(seeds, st.integers(1, 30), st.booleans(), st.booleans())
def test_distinct_keeps_no_two_close_boxes_and_drops_only_for_a_more_confident_one(
        seed, n, with_scores, with_labels):
    """Random clusters of boxes: among the kept, no two of one class are closer than the
    bound; every box dropped has a kept box of its class within the bound that is at least as
    confident."""
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-3.0, 3.0, (n, 2))
    boxes = _cars(centres, widths=rng.uniform(0.5, 2.0, n))
    scores = rng.choice([0.3, 0.6, 0.9], n) if with_scores else None
    labels = rng.integers(0, 2, n) if with_labels else None
    graph = build_graph(boxes, scores=scores, labels=labels)
    kept = graph.distinct(0.5)
    rows = np.arange(n) if kept.index is None else kept.index
    width = graph.boxes[:, 4]
    close = graph.distance < 0.5 * np.minimum(width[:, None], width[None])
    if labels is not None:
        close &= labels[:, None] == labels[None]
    np.fill_diagonal(close, False)
    assert not close[np.ix_(rows, rows)].any()
    confidence = np.zeros(n) if scores is None else scores
    for i in np.setdiff1d(np.arange(n), rows):
        by = rows[close[i, rows]]
        assert len(by) and (confidence[by] >= confidence[i]).any(), (i, by)
