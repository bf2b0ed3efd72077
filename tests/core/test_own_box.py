"""with_own_box: an agent's own vehicle among the boxes it sends."""

from __future__ import annotations

import numpy as np
import pytest
from own_box_pairs import OWN, vehicles_that_see_each_other

from freealign import align, with_own_box
from freealign.datasets.labels import CAR
from freealign.geometry import pose_error


def _boxes(centres):
    out = np.zeros((len(centres), 7))
    out[:, :2] = centres
    out[:, 3:6] = (4.4, 1.9, 1.5)
    out[:, 6] = 0.3
    return out


def test_appends_the_own_box_with_its_label_and_score():
    boxes = _boxes([[10.0, 3.0], [20.0, -4.0]])
    out, labels, scores = with_own_box(boxes, OWN, labels=[CAR, 2], scores=[0.7, 0.6],
                                       own_label=CAR)
    assert out.shape == (3, 7)
    np.testing.assert_array_equal(out[-1], OWN)
    np.testing.assert_array_equal(out[:2], boxes)
    assert labels.tolist() == [CAR, 2, CAR] and scores.tolist() == [0.7, 0.6, 1.0]
    bare, no_labels, no_scores = with_own_box(boxes, OWN)
    assert bare.shape == (3, 7) and no_labels is None and no_scores is None


def test_a_detector_that_reports_its_own_vehicle_gets_nothing_added():
    # V2X-Sim's detector reports each vehicle's own box: adding it again would count it twice
    boxes = _boxes([[10.0, 3.0], [-0.95, 0.05]])
    out, labels, _ = with_own_box(boxes, OWN, labels=[CAR, CAR], own_label=CAR)
    assert out.shape == (2, 7) and labels.tolist() == [CAR, CAR]
    assert out is not boxes  # new arrays either way: the caller's are never handed back
    out, _, _ = with_own_box(boxes, OWN, overlap_m=0.01)
    assert out.shape == (3, 7)
    # a box of another class there (a false positive, a cyclist) is not the own vehicle
    out, labels, _ = with_own_box(boxes, OWN, labels=[CAR, 2], own_label=CAR)
    assert out.shape == (3, 7) and labels.tolist() == [CAR, 2, CAR]
    out, _, _ = with_own_box(np.zeros((0, 7)), OWN)
    np.testing.assert_array_equal(out, OWN[None])


def test_bad_input_names_the_argument():
    boxes = _boxes([[10.0, 3.0]])
    with pytest.raises(ValueError, match="own_box"):
        with_own_box(boxes, OWN[:6])
    with pytest.raises(ValueError, match="own_box"):
        with_own_box(boxes, np.r_[OWN[:6], np.nan])
    with pytest.raises(ValueError, match="own_box"):
        with_own_box(boxes, np.r_[OWN[:3], -1.0, OWN[4:]])
    with pytest.raises(ValueError, match="own_label"):
        with_own_box(boxes, OWN, labels=[CAR])
    with pytest.raises(ValueError, match="labels"):
        with_own_box(boxes, OWN, labels=[CAR, CAR], own_label=CAR)
    with pytest.raises(ValueError, match="own_label"):
        with_own_box(boxes, OWN, labels=[CAR], own_label=2.7)
    with pytest.raises(ValueError, match="own_score"):
        with_own_box(boxes, OWN, own_score=2.0)
    with pytest.raises(ValueError, match="own_score"):
        with_own_box(boxes, OWN, own_score=None)
    with pytest.raises(ValueError, match="overlap_m"):
        with_own_box(boxes, OWN, overlap_m=0.0)
    with pytest.raises(ValueError, match="boxes"):
        with_own_box(np.zeros((2, 6)), OWN)


@pytest.mark.parametrize("seed", range(4))
def test_two_vehicles_that_see_each_other_align_on_their_own_boxes(seed):
    # two shared parked cars are too few; each vehicle's detection of the other, matched with
    # the box the other sends of itself, makes four correspondences
    ego, collab, T_true = vehicles_that_see_each_other(seed, n_shared=2)
    plain = align(ego, collab)
    assert not plain.success
    e, _, _ = with_own_box(ego, OWN)
    c, _, _ = with_own_box(collab, OWN)
    res = align(e, c)
    assert res.success, res.reason
    dt, dr = pose_error(res.transform, T_true)
    assert dt < 0.2 and dr < 0.5  # m, deg
    matched = {tuple(m) for m in res.matches.tolist()}
    assert (len(e) - 1, len(collab) - 1) in matched  # the collaborator's detection of the ego
    assert (len(ego) - 1, len(c) - 1) in matched  # the ego's detection of the collaborator


def test_own_boxes_of_unrelated_views_are_not_accepted():
    # views of two different places, each with its own box: nothing to align
    ego, _, _ = vehicles_that_see_each_other(10, n_shared=2)
    _, collab, _ = vehicles_that_see_each_other(11, n_shared=2)
    e, _, _ = with_own_box(ego, OWN)
    c, _, _ = with_own_box(collab, OWN)
    assert not align(e, c).success
