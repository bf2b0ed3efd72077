"""What align() takes and gives to other programs: OpenCOOD corners, left-handed frames,
AlignResult.to_dict, the reason code, and the covariance against planted noise."""

from __future__ import annotations

import json

import numpy as np
import pytest
from corners import corners_of

from freealign import AcceptanceConfig, AlignConfig, ReasonCode, align
from freealign.baselines.classic import oracle_align
from freealign.evaluation.planted import make_layout, make_pair, pair_from_layout
from freealign.geometry import (
    mirror_boxes,
    mirror_transform,
    se2_matrix,
    se2_to_4x4,
    wrap_angle,
)

D = np.diag([1.0, -1.0, -1.0])
"""The mirror ``y -> -y`` on ``(x, y, yaw)``."""


@pytest.fixture
def pair():
    return make_pair(12, 3, 3, 0.1, np.random.default_rng(4), ego_noise_m=0.1)


def test_corners_in_give_the_same_result_as_boxes(pair):
    by_boxes = align(pair.ego_boxes, pair.collab_boxes)
    by_corners = align(corners_of(pair.ego_boxes), corners_of(pair.collab_boxes))
    mixed = align(pair.ego_boxes, corners_of(pair.collab_boxes))
    assert by_boxes.success
    for other in (by_corners, mixed):
        assert other.success and np.allclose(other.transform, by_boxes.transform, atol=1e-9)
        assert np.array_equal(other.matches, by_boxes.matches)
    with pytest.raises(ValueError, match=r"^collab_boxes: expected boxes of shape \(N, 7\)"):
        align(pair.ego_boxes, np.zeros((13, 8, 2)))
    with pytest.raises(ValueError, match="^ego_boxes: expected OpenCOOD corner order"):
        align(np.zeros((4, 8, 3)), pair.collab_boxes)


def test_left_handed_round_trip_returns_the_left_handed_transform(pair):
    right = align(pair.ego_boxes, pair.collab_boxes)
    # the same scene as a left-handed tool writes it: y and yaw negated
    ego_l, collab_l = mirror_boxes(pair.ego_boxes), mirror_boxes(pair.collab_boxes)
    left = align(ego_l, collab_l, left_handed=True)
    assert right.success and left.success and left.left_handed and not right.left_handed
    assert np.array_equal(left.matches, right.matches)
    assert left.reason_code is right.reason_code is ReasonCode.OK
    # the transform is in the frames asked for: it maps the left-handed collaborator boxes
    # onto the left-handed ego boxes, and equals S T S of the right-handed one
    assert np.allclose(left.transform, mirror_transform(right.transform), atol=1e-9)
    moved = collab_l[left.matches[:, 1], :2] @ left.transform[:2, :2].T + left.transform[:2, 2]
    assert np.abs(moved - ego_l[left.matches[:, 0], :2]).max() < 0.6
    truth_l = mirror_transform(pair.T_ego_from_collab)
    assert np.abs(left.transform[:2, 2] - truth_l[:2, 2]).max() < 0.3
    assert np.allclose(left.covariance, D @ right.covariance @ D, rtol=1e-6, atol=1e-12)
    record = left.to_dict()
    assert record["handedness"] == "left" and right.to_dict()["handedness"] == "right"
    assert record["y_m"] == pytest.approx(-right.to_dict()["y_m"])
    assert record["yaw_deg"] == pytest.approx(-right.to_dict()["yaw_deg"])
    # the search is mirror-equivariant (distances are kept, S T S is rigid): the same
    # left-handed boxes aligned without the flag give the same matrix, labelled right-handed
    unlabelled = align(ego_l, collab_l)
    assert np.allclose(unlabelled.transform, left.transform, atol=1e-9)
    assert unlabelled.to_dict()["handedness"] == "right"
    # mixing conventions is what goes wrong: a right-handed ego with a left-handed
    # collaborator is a mirror image of the scene, which no rigid transform explains
    mixed = align(pair.ego_boxes, collab_l)
    assert not mixed.success or np.abs(mixed.transform[:2, 2]
                                       - pair.T_ego_from_collab[:2, 2]).max() > 1.0


def test_left_handed_prior_is_mirrored_too(pair):
    ego_l, collab_l = mirror_boxes(pair.ego_boxes), mirror_boxes(pair.collab_boxes)
    truth_l = mirror_transform(pair.T_ego_from_collab)
    good = align(ego_l, collab_l, left_handed=True, prior=truth_l)
    assert good.prior_check.verdict == "consistent"
    wrong = align(ego_l, collab_l, left_handed=True, prior=pair.T_ego_from_collab)
    assert wrong.success and wrong.prior_check.verdict != "consistent"
    with pytest.raises(ValueError, match="^left_handed: "):
        align(ego_l, collab_l, left_handed="yes")


def test_to_dict_is_plain_json_with_frames_and_time(pair):
    result = align(pair.ego_boxes, pair.collab_boxes)
    record = result.to_dict(ego_frame_id="ego/lidar", collab_frame_id="cav_2/lidar",
                            timestamp=1700000000.25)
    assert json.loads(json.dumps(record, allow_nan=False)) == record
    assert record["success"] is True and record["reason_code"] == "ok"
    assert np.allclose(record["transform"], result.transform)
    assert np.allclose(record["transform_4x4"], se2_to_4x4(result.transform))
    assert np.allclose(record["covariance"], result.covariance)
    assert record["ego_frame_id"] == "ego/lidar" and record["collab_frame_id"] == "cav_2/lidar"
    assert record["timestamp"] == 1700000000.25
    assert record["prior_check"] is None
    plain = result.to_dict()
    assert not {"ego_frame_id", "collab_frame_id", "timestamp"} & set(plain)
    for kwargs in ({"ego_frame_id": ""}, {"collab_frame_id": 3}, {"timestamp": float("nan")},
                   {"timestamp": "now"}, {"timestamp": True}):
        with pytest.raises(ValueError, match=f"^{next(iter(kwargs))}: "):
            result.to_dict(**kwargs)


def test_rejected_result_dict_has_a_code_and_no_covariance():
    rng = np.random.default_rng(2)
    a = make_layout(12, rng, 60.0)
    b = make_layout(12, rng, 60.0)
    rejected = align(a, b)
    assert not rejected.success
    record = rejected.to_dict()
    assert record["success"] is False and record["covariance"] is None
    assert record["reason_code"] == ReasonCode.of(rejected.reason).value != "ok"
    assert record["transform"] == np.eye(3).tolist()
    too_few = align(a, b[:2]).to_dict()
    assert too_few["reason_code"] == "too_few_boxes" and too_few["score"] is None
    assert np.isnan(align(a, b[:2]).covariance).all()


def test_covariance_agrees_with_the_errors_of_400_planted_alignments():
    # one layout of 15 objects seen by both, fresh Gaussian centre noise (0.1 m per axis on
    # each side, the noise level align() assumes) for every alignment
    rng = np.random.default_rng(7)
    T = se2_matrix(25.0, -10.0, np.radians(40.0))
    world = make_layout(15, rng, 60.0)
    cfg = AlignConfig(acceptance=AcceptanceConfig(decoy_level=None))  # faster, same fits
    errors, covariances = [], []
    for _ in range(400):
        p = pair_from_layout(world, 15, 0, 0.1, rng, T_ego_from_collab=T, ego_noise_m=0.1)
        r = align(p.ego_boxes, p.collab_boxes, config=cfg)
        assert r.success and r.n_matches == 15
        E = r.transform
        errors.append([E[0, 2] - T[0, 2], E[1, 2] - T[1, 2],
                       wrap_angle(np.arctan2(E[1, 0], E[0, 0]) - np.radians(40.0))])
        covariances.append(r.covariance)
    errors, covariances = np.array(errors), np.array(covariances)
    # each result's own covariance: Mahalanobis^2 ~ chi-square(3), mean 3 (sd of the mean of
    # 400: 0.12; the noise is estimated from 27 residual dof, which adds about 8 %)
    m2 = np.einsum("ki,kij,kj->k", errors, np.linalg.inv(covariances), errors)
    assert 2.6 < m2.mean() < 3.6, m2.mean()
    # the errors' empirical covariance, whitened by the mean prediction, is the identity
    L = np.linalg.cholesky(covariances.mean(axis=0))
    W = np.linalg.solve(L, np.linalg.solve(L, np.cov(errors.T)).T)
    assert np.all(np.abs(np.linalg.eigvalsh(W) - 1.0) < 0.25), np.linalg.eigvalsh(W)


def test_a_result_without_a_fit_gives_no_covariance(pair):
    result = oracle_align(pair.ego_boxes, pair.collab_boxes, true_matches=pair.true_matches)
    assert result.success and np.isnan(result.covariance).all()
    assert result.to_dict()["covariance"] is None
