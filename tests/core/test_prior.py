"""align(..., prior=): a reported pose is checked, never trusted."""

from __future__ import annotations

import numpy as np
import pytest

from freealign import AlignConfig, align
from freealign.evaluation.planted import make_pair
from freealign.geometry import se2_matrix, se2_to_4x4
from freealign.prior import PriorCheckConfig, check_prior


@pytest.fixture
def pair():
    return make_pair(14, 3, 3, 0.05, 21)


def _shifted(T, dx, dyaw_deg=0.0):
    return T @ se2_matrix(dx, 0.0, np.radians(dyaw_deg))


@pytest.mark.parametrize(("dx", "dyaw", "verdict"), [
    (0.5, 1.0, "consistent"), (6.0, 0.0, "unreliable"), (0.0, 12.0, "unreliable"),
    (30.0, 0.0, "attacked"), (0.0, 90.0, "attacked")])
def test_verdict_on_the_reported_pose(pair, dx, dyaw, verdict):
    prior = _shifted(pair.T_ego_from_collab, dx, dyaw)
    res = align(pair.ego_boxes, pair.collab_boxes, prior=prior)
    assert res.success
    assert res.prior_check is not None
    assert res.prior_check.verdict == verdict
    assert res.prior_check.translation_error_m == pytest.approx(
        np.linalg.norm(prior[:2, 2] - res.transform[:2, 2]))


def test_a_spoofed_prior_never_changes_the_estimate(pair):
    plain = align(pair.ego_boxes, pair.collab_boxes)
    spoofed = align(pair.ego_boxes, pair.collab_boxes,
                    prior=_shifted(pair.T_ego_from_collab, 40.0, 30.0))
    np.testing.assert_array_equal(plain.transform, spoofed.transform)
    np.testing.assert_array_equal(plain.matches, spoofed.matches)
    assert plain.prior_check is None and spoofed.prior_check.verdict == "attacked"


def test_4x4_prior_is_accepted(pair):
    res = align(pair.ego_boxes, pair.collab_boxes, prior=se2_to_4x4(pair.T_ego_from_collab))
    assert res.prior_check.verdict == "consistent"


def test_rejected_alignment_leaves_the_prior_unverified():
    rng = np.random.default_rng(3)
    boxes = np.zeros((2, 7))
    boxes[:, :2] = rng.uniform(-10, 10, (2, 2))
    boxes[:, 3:6] = [4.5, 1.9, 1.5]
    res = align(boxes, boxes, prior=np.eye(3))
    assert not res.success
    assert res.prior_check.verdict == "unverified"
    assert np.isnan(res.prior_check.translation_error_m)


def test_bad_priors_raise_value_error(pair):
    with pytest.raises(ValueError, match="prior"):
        align(pair.ego_boxes, pair.collab_boxes, prior=np.eye(2))
    with pytest.raises(ValueError, match="prior"):
        align(pair.ego_boxes, pair.collab_boxes, prior=np.full((3, 3), np.nan))
    with pytest.raises(ValueError):
        align(pair.ego_boxes, pair.collab_boxes, prior=np.diag([1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="attacked_m"):
        PriorCheckConfig(consistent_m=5.0, attacked_m=2.0)
    with pytest.raises(ValueError, match="consistent_m"):
        AlignConfig(prior_check=PriorCheckConfig(consistent_m=0.0))


def test_check_prior_thresholds_are_configurable():
    T = np.eye(3)
    strict = PriorCheckConfig(consistent_m=0.1, attacked_m=0.5)
    assert check_prior(True, T, se2_matrix(0.3, 0, 0), strict).verdict == "unreliable"
    assert check_prior(True, T, se2_matrix(0.3, 0, 0)).verdict == "consistent"


GATED = AlignConfig(prior_gate_m=3.0)


def test_a_good_prior_narrows_the_search_to_the_same_answer(pair):
    plain = align(pair.ego_boxes, pair.collab_boxes)
    gated = align(pair.ego_boxes, pair.collab_boxes, config=GATED,
                  prior=_shifted(pair.T_ego_from_collab, 0.8, 0.5))
    assert plain.success and gated.success
    assert gated.prior_gated and not plain.prior_gated
    np.testing.assert_allclose(gated.transform, plain.transform, atol=1e-6)
    assert gated.prior_check.verdict == "consistent"


def test_the_gate_only_allows_pairs_the_prior_maps_close(pair):
    from freealign.align import prior_gate
    from freealign.graph import build_graph

    ga, gb = build_graph(pair.ego_boxes), build_graph(pair.collab_boxes)
    gate = prior_gate(ga, gb, pair.T_ego_from_collab, 0.5)
    # the planted matches are within the gate (noise 0.05 m); few other pairs are
    assert gate[pair.true_matches[:, 0], pair.true_matches[:, 1]].all()
    moved = pair.collab_boxes[:, :2] @ pair.T_ego_from_collab[:2, :2].T \
        + pair.T_ego_from_collab[:2, 2]
    d = np.linalg.norm(pair.ego_boxes[:, None, :2] - moved[None], axis=-1)
    np.testing.assert_array_equal(gate, d <= 0.5)


@pytest.mark.parametrize(("dx", "dyaw"), [(40.0, 0.0), (0.0, 90.0), (25.0, 30.0)])
def test_a_spoofed_prior_falls_back_to_the_full_search(pair, dx, dyaw):
    plain = align(pair.ego_boxes, pair.collab_boxes)
    spoofed = align(pair.ego_boxes, pair.collab_boxes, config=GATED,
                    prior=_shifted(pair.T_ego_from_collab, dx, dyaw))
    assert spoofed.success and not spoofed.prior_gated
    np.testing.assert_array_equal(plain.transform, spoofed.transform)
    assert spoofed.prior_check.verdict == "attacked"


def test_prior_gate_must_be_positive():
    with pytest.raises(ValueError, match="prior_gate_m"):
        AlignConfig(prior_gate_m=0.0)


def test_without_fallback_a_spoofed_prior_is_rejected(pair):
    cfg = AlignConfig(prior_gate_m=3.0, prior_fallback=False)
    res = align(pair.ego_boxes, pair.collab_boxes, config=cfg,
                prior=_shifted(pair.T_ego_from_collab, 40.0, 0.0))
    assert not res.success and res.prior_gated
    assert res.prior_check.verdict == "unverified"
