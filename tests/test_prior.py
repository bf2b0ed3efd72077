"""align(..., prior=): a reported pose is checked, never trusted."""

from __future__ import annotations

import numpy as np
import pytest
from scenes import make_pair

from freealign import AlignConfig, align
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
