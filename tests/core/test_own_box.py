"""with_own_box: an agent's own vehicle among the boxes it sends."""

from __future__ import annotations

import numpy as np
import pytest

from freealign import align, with_own_box
from freealign.datasets.labels import CAR
from freealign.geometry import pose_error, se2_inverse, se2_matrix, transform_boxes

OWN = np.array([-0.9, 0.0, -1.0, 4.5, 1.9, 1.5, 0.0])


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
    out, _, _ = with_own_box(boxes, OWN, overlap_m=0.01)
    assert out.shape == (3, 7)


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
    with pytest.raises(ValueError, match="own_score"):
        with_own_box(boxes, OWN, own_score=2.0)
    with pytest.raises(ValueError, match="overlap_m"):
        with_own_box(boxes, OWN, overlap_m=0.0)
    with pytest.raises(ValueError, match="boxes"):
        with_own_box(np.zeros((2, 6)), OWN)


def _pair(seed: int, n_shared: int):
    """Two vehicles 14 m apart that see each other and ``n_shared`` parked cars, each with
    a few objects of its own; boxes in each vehicle's frame, with its own box apart."""
    rng = np.random.default_rng(seed)
    world = []
    while len(world) < n_shared + 8:
        p = rng.uniform(-40.0, 40.0, 2)
        if np.hypot(*p) > 8.0 and np.hypot(*(p - (14.0, 0.0))) > 8.0 and all(
                np.hypot(*(p - q)) > 6.0 for q in world):
            world.append(p)
    world = _boxes(np.array(world))
    world[:, 6] = rng.uniform(-np.pi, np.pi, len(world))
    P_ego, P_collab = se2_matrix(0.0, 0.0, 0.0), se2_matrix(14.0, 0.0, 0.4)
    # each vehicle's own box, its centre 0.9 m behind its sensor
    own_world = {"ego": transform_boxes(P_ego, OWN[None])[0],
                 "collab": transform_boxes(P_collab, OWN[None])[0]}
    shared, ego_only, collab_only = (world[:n_shared], world[n_shared:n_shared + 4],
                                     world[n_shared + 4:])
    ego_view = np.vstack([shared, ego_only, own_world["collab"][None]])
    collab_view = np.vstack([shared, collab_only, own_world["ego"][None]])
    ego = transform_boxes(se2_inverse(P_ego), ego_view)
    collab = transform_boxes(se2_inverse(P_collab), collab_view)
    for view in (ego, collab):
        view[:, :2] += rng.normal(0.0, 0.05, (len(view), 2))
    return ego, collab, se2_inverse(P_ego) @ P_collab


@pytest.mark.parametrize("seed", range(4))
def test_two_vehicles_that_see_each_other_align_on_their_own_boxes(seed):
    # two shared parked cars are too few; each vehicle's detection of the other, matched with
    # the box the other sends of itself, makes four correspondences
    ego, collab, T_true = _pair(seed, n_shared=2)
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
    ego, _, _ = _pair(10, n_shared=2)
    _, collab, _ = _pair(11, n_shared=2)
    e, _, _ = with_own_box(ego, OWN)
    c, _, _ = with_own_box(collab, OWN)
    assert not align(e, c).success
