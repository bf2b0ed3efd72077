"""docs/design.md section 5 metrics (freealign.evaluation.metrics) on hand-made cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from freealign.datasets.cases import COMMON_RADIUS_M, common_correspondences, count_common
from freealign.evaluation.metrics import CORRECT_TRANSLATION_M, PairOutcome, summarize_spatial
from freealign.evaluation.planted import make_pair
from freealign.geometry import pose_error, se2_inverse, se2_matrix, transform_points

I3 = np.eye(3)


def test_definitions():
    assert COMMON_RADIUS_M == 1.0
    assert CORRECT_TRANSLATION_M == 3.0


# --------------------------------------------------------------------------- n_common


def test_count_common_is_one_to_one():
    ego = [[0.0, 0.0], [0.5, 0.0]]  # two ego boxes near one collaborator box
    collab = [[0.2, 0.0]]
    assert count_common(ego, collab, I3) == 1
    assert count_common(collab, ego, I3) == 1
    assert common_correspondences(ego, collab, I3).tolist() == [[0, 0]]  # the nearer one


def test_count_common_maximum_matching_not_greedy():
    # nearest-first would take (0, 0) at 0.1 m and leave one pair unmatched; the maximum
    # one-to-one matching pairs (0, 1) and (1, 0)
    ego = [[0.0, 0.0], [1.0, 0.0]]
    collab = [[0.1, 0.0], [-0.9, 0.0]]
    assert count_common(ego, collab, I3) == 2
    assert common_correspondences(ego, collab, I3).tolist() == [[0, 1], [1, 0]]


def test_common_correspondences_least_distance_among_maximum():
    ego = [[0.0, 0.0], [1.2, 0.0]]
    collab = [[1.0, 0.0], [0.3, 0.0]]  # both assignments have size 2; 0.5 m beats 1.9 m total
    assert common_correspondences(ego, collab, I3).tolist() == [[0, 1], [1, 0]]


def test_count_common_radius_boundary_and_empty():
    assert count_common([[0.0, 0.0]], [[1.0, 0.0]], I3) == 1  # <= 1 m counts
    assert count_common([[0.0, 0.0]], [[1.001, 0.0]], I3) == 0
    assert count_common([[0.0, 0.0]], [[1.5, 0.0]], I3, radius_m=2.0) == 1
    assert count_common(np.zeros((0, 2)), [[0.0, 0.0]], I3) == 0
    assert count_common([[0.0, 0.0]], np.zeros((0, 2)), I3) == 0
    assert common_correspondences([], [], I3).shape == (0, 2)


def test_count_common_uses_the_true_transform():
    T = se2_matrix(10.0, -3.0, np.pi / 2)
    ego = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 7.0]])
    collab = transform_points(se2_inverse(T), ego)
    assert count_common(ego, collab, T) == 3
    assert count_common(ego, collab, I3) == 0
    assert count_common(ego, collab, se2_inverse(T)) == 0  # direction of T matters


def test_count_common_on_a_planted_pair():
    pair = make_pair(7, 3, 4, 0.05, np.random.default_rng(2))
    got = common_correspondences(pair.ego_boxes[:, :2], pair.collab_boxes[:, :2],
                                 pair.T_ego_from_collab)
    assert got.tolist() == pair.true_matches.tolist()


# --------------------------------------------------------------------------- pose error


def test_pose_error_wraps_angles():
    est = se2_matrix(1.0, 2.0, np.radians(359.0))
    true = se2_matrix(1.0, 2.0, np.radians(1.0))
    dt, dr = pose_error(est, true)
    assert dt == pytest.approx(0.0, abs=1e-12)
    assert dr == pytest.approx(2.0)
    assert pose_error(true, est)[1] == pytest.approx(2.0)
    assert pose_error(se2_matrix(0, 0, np.radians(-179.0)),
                      se2_matrix(0, 0, np.radians(179.0)))[1] == pytest.approx(2.0)
    assert pose_error(se2_matrix(0, 0, 0.0), se2_matrix(0, 0, np.pi))[1] == pytest.approx(180.0)


def test_pose_error_translation():
    dt, dr = pose_error(se2_matrix(3.0, 4.0, 0.5), se2_matrix(0.0, 0.0, 0.5))
    assert dt == pytest.approx(5.0)
    assert dr == pytest.approx(0.0, abs=1e-9)


# --------------------------------------------------------------------------- summaries


NAN = float("nan")


def outcomes() -> list[PairOutcome]:
    return [
        PairOutcome(5, True, 0.2, 0.1, 10.0),          # correct
        PairOutcome(4, True, 5.0, 20.0, 20.0),         # false accept, solvable
        PairOutcome(3, False, NAN, NAN, 30.0, "x"),    # rejected, solvable
        PairOutcome(2, True, 10.0, 30.0, 40.0),        # false accept, unsolvable
        PairOutcome(0, False, NAN, NAN, 50.0, "y"),    # rejected, unsolvable: fine
        PairOutcome(8, True, 0.4, 0.3, 60.0),          # correct
        PairOutcome(3, True, 3.0, 1.0, 70.0),          # correct: 3 m is still correct
    ]


def test_pair_outcome_properties():
    o = outcomes()
    assert [x.solvable for x in o] == [True, True, True, False, False, True, True]
    assert [x.correct for x in o] == [True, False, False, False, False, True, True]
    assert [x.false_accept for x in o] == [False, True, False, True, False, False, False]


def test_summarize_spatial_by_hand():
    s = summarize_spatial(outcomes())
    assert s.n_pairs == 7
    assert s.n_solvable == 5
    assert s.n_correct == 3
    assert s.n_false_accepts == 2  # the unsolvable accepted pair counts
    assert s.n_false_accepts_solvable == 1
    assert s.n_rejected_solvable == 1
    assert s.recall == pytest.approx(3 / 5)
    assert s.error_rate == pytest.approx((1 + 1) / 5)
    assert s.false_accept_rate == pytest.approx(2 / 7)
    assert s.rotation_error_deg_mean == pytest.approx((0.1 + 0.3 + 1.0) / 3)
    assert s.rotation_error_deg_median == pytest.approx(0.3)
    assert s.translation_error_m_mean == pytest.approx((0.2 + 0.4 + 3.0) / 3)
    assert s.translation_error_m_median == pytest.approx(0.4)
    assert s.time_ms_median == pytest.approx(40.0)
    assert s.time_ms_p95 == pytest.approx(67.0)  # linear interpolation between 60 and 70


def test_summarize_spatial_all_correct_and_empty():
    s = summarize_spatial([PairOutcome(3, True, 0.1, 0.2, 1.0), PairOutcome(9, True, 0.3, 0.4, 3.0)])
    assert (s.recall, s.error_rate, s.false_accept_rate) == (1.0, 0.0, 0.0)
    assert s.translation_error_m_mean == pytest.approx(0.2)
    e = summarize_spatial([])
    assert e.n_pairs == 0
    assert all(math.isnan(x) for x in (e.recall, e.error_rate, e.false_accept_rate,
                                       e.rotation_error_deg_mean, e.time_ms_median))


def test_summarize_spatial_without_solvable_pairs():
    s = summarize_spatial([PairOutcome(1, True, 8.0, 3.0, 1.0), PairOutcome(0, False, NAN, NAN, 1.0)])
    assert s.n_solvable == 0
    assert math.isnan(s.recall) and math.isnan(s.error_rate)
    assert s.n_false_accepts == 1
    assert s.false_accept_rate == pytest.approx(0.5)
    assert math.isnan(s.translation_error_m_mean)  # no correct pair


def test_bad_centres_and_transforms_raise():
    boxes = np.array([[0, 0, 0, 4, 2, 1.5, 0], [10, 0, 0, 4, 2, 1.5, 0]], dtype=float)
    # boxes instead of centres: an error, not a reshaped count of 7
    with pytest.raises(ValueError, match=r"ego_centres: expected shape \(N, 2\).*got \(2, 7\)"):
        count_common(boxes, boxes[:, :2], I3)
    with pytest.raises(ValueError, match=r"collab_centres: expected shape \(N, 2\)"):
        count_common(boxes[:, :2], boxes, I3)
    with pytest.raises(ValueError, match="ego_centres: expected finite"):
        count_common([[np.nan, 0.0]], [[0.0, 0.0]], I3)
    with pytest.raises(ValueError, match=r"T_est: expected a \(3, 3\) SE\(2\) matrix.*\(2, 2\)"):
        pose_error(np.eye(2), I3)


def test_pose_error_projects_4x4():
    T4 = np.eye(4)
    T4[:3, 3] = [3.0, 4.0, 1.0]  # a 4x4's translation column is not [:2, 2]
    dt, dr = pose_error(T4, np.eye(4))
    assert dt == pytest.approx(5.0)
    assert dr == pytest.approx(0.0)
    assert pose_error(T4, I3) == pytest.approx((5.0, 0.0))


def test_count_common_on_the_shared_fixtures(planted_pair, noisy_planted_pair):
    for pair in (planted_pair, noisy_planted_pair):
        ego, collab, T, matches = pair
        assert count_common(ego[:, :2], collab[:, :2], T) == len(matches)
        assert count_common(ego[:, :2], collab[:, :2], se2_inverse(T)) < len(matches)
    assert len(planted_pair.true_matches) == 8 and len(noisy_planted_pair.true_matches) == 10
