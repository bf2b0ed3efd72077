"""freealign.align.refined_alignment / accepting_level: an accepted alignment moved into
another view of the same scene (an ego frame of the same buffer) and judged there without a
search."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from freealign import AlignConfig, align
from freealign.align import accepting_level, align_graphs, refined_alignment
from freealign.evaluation.planted import make_pair, random_se2
from freealign.geometry import pose_error, se2_inverse, se2_matrix, transform_boxes
from freealign.graph import build_graph

ODOMETRY = se2_matrix(4.0, 0.5, 0.05)
"""``T_egoA_from_egoB``: the ego moved 4 m between its frames A and B."""


def _two_frames(seed: int):
    """A planted pair (ego frame A, collaborator) and the ego's frame B of the same scene."""
    rng = np.random.default_rng(seed)
    pair = make_pair(14, 3, 3, 0.05, rng, T_ego_from_collab=random_se2(rng, 60.0))
    frame_b = transform_boxes(se2_inverse(ODOMETRY), pair.ego_boxes)
    return pair, frame_b, se2_inverse(ODOMETRY) @ pair.T_ego_from_collab


@pytest.mark.parametrize("seed", range(3))
def test_an_accepted_pose_moved_into_another_frame_is_refined_and_accepted(seed):
    pair, frame_b, T_b = _two_frames(seed)
    accepted = align(pair.ego_boxes, pair.collab_boxes)
    assert accepted.success, accepted.reason
    cfg = AlignConfig()
    # start 0.3 m and 1 deg off: the refinement re-associates and refits
    start = se2_inverse(ODOMETRY) @ accepted.transform @ se2_matrix(0.3, -0.2, 0.017)
    res = refined_alignment(build_graph(frame_b), build_graph(pair.collab_boxes), start, cfg,
                            accepted)
    assert res.success, res.reason
    dt, dr = pose_error(res.transform, T_b)
    assert dt < 0.1 and dr < 0.2
    assert res.n_matches == accepted.n_matches
    assert res.evidence.margin == accepted.evidence.margin
    assert res.evidence.decoy_log_likelihood_ratio == accepted.evidence.decoy_log_likelihood_ratio


def test_a_pose_that_does_not_fit_the_other_frame_is_rejected():
    pair, frame_b, _ = _two_frames(4)
    accepted = align(pair.ego_boxes, pair.collab_boxes)
    assert accepted.success, accepted.reason
    far = se2_matrix(40.0, -25.0, 0.0) @ se2_inverse(ODOMETRY) @ accepted.transform
    res = refined_alignment(build_graph(frame_b), build_graph(pair.collab_boxes), far,
                            AlignConfig(), accepted)
    assert not res.success
    assert res.reason != "ok"
    assert np.array_equal(res.transform, np.eye(3))


def test_only_an_accepted_alignment_can_be_moved():
    pair, frame_b, T_b = _two_frames(5)
    accepted = align(pair.ego_boxes, pair.collab_boxes)
    assert accepted.success, accepted.reason
    for bad in (dataclasses.replace(accepted, success=False),
                dataclasses.replace(accepted, evidence=None)):
        with pytest.raises(ValueError, match="accepted"):
            refined_alignment(build_graph(frame_b), build_graph(pair.collab_boxes), T_b,
                              AlignConfig(), bad)


def test_a_refinement_that_ends_on_another_transform_is_rejected():
    # started 2.5 m off with a 3 m association gate, the refinement ends 2.5 m from where it
    # started (here on the truth): another transform than the one the accepted search chose,
    # which its margin does not cover
    pair, frame_b, T_b = _two_frames(7)
    accepted = align(pair.ego_boxes, pair.collab_boxes)
    assert accepted.success, accepted.reason
    wide_gate = AlignConfig(association_gate_m=3.0)
    start = se2_matrix(2.5, 0.0, 0.0) @ T_b
    res = refined_alignment(build_graph(frame_b), build_graph(pair.collab_boxes), start,
                            wide_gate, accepted)
    assert not res.success
    assert res.reason_code == "ambiguous" and "moved 2.5 m" in res.reason
    assert pose_error(res.estimate, T_b)[0] < 0.1
    near = se2_matrix(0.5, 0.0, 0.0) @ T_b
    assert refined_alignment(build_graph(frame_b), build_graph(pair.collab_boxes), near,
                             wide_gate, accepted).success


def test_accepting_level_names_the_level_whose_search_answered():
    pair, _, _ = _two_frames(6)
    cfg = AlignConfig()
    ga, gb = build_graph(pair.ego_boxes), build_graph(pair.collab_boxes)
    first = align_graphs(ga, gb, cfg)
    assert first.success and first.noise_m == cfg.centre_noise_m
    assert accepting_level(cfg, first) is cfg
    wide = cfg.levels()[-1]
    at_wide = align_graphs(ga, gb, wide)
    assert at_wide.success and at_wide.noise_m == cfg.max_centre_noise_m
    assert accepting_level(cfg, at_wide) is wide
    missing = cfg.at_miss_rate(0.3)  # a miss-rate level cfg made
    at_missing = align_graphs(ga, gb, missing)
    assert at_missing.success and at_missing.miss_rate == missing.acceptance.miss_rate_true
    assert accepting_level(cfg, at_missing) is missing
    # a result of a configuration that is not among the levels
    other = align_graphs(ga, gb, AlignConfig(centre_noise_m=0.2, max_centre_noise_m=None))
    with pytest.raises(ValueError, match="configuration object the search ran with"):
        accepting_level(cfg, other)
