"""freealign.evaluation.attacks: the generators do what they claim, and align() does not fall for them on
planted scenes (freealign.evaluation.planted)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from tolerances import ATOL

from freealign import AlignConfig, align
from freealign.align import AlignResult, evidence_under
from freealign.evaluation.attacks import (
    AttackCase,
    fabricate_boxes,
    inject_ghosts,
    is_false_accept,
    misplacement_m,
    move_objects,
    replay_candidates,
    repose_message,
    spoof_pose,
    targeted_spoof,
)
from freealign.evaluation.planted import make_layout, make_pair, random_se2
from freealign.geometry import pose_error, se2_inverse, se2_matrix, transform_boxes
from freealign.graph import build_graph

SEEDS = range(4)


def _pairwise(boxes):
    return np.linalg.norm(boxes[:, None, :2] - boxes[None, :, :2], axis=2)


def _min_separation(boxes):
    d = _pairwise(boxes)
    return d[~np.eye(len(boxes), dtype=bool)].min()


def _result(T, success=True):
    return AlignResult(success=success, transform=T if success else np.eye(3),
                       matches=np.zeros((0, 2), dtype=np.int64), score=0.0,
                       reason="ok" if success else "weak_evidence", estimate=T)


# ---------------------------------------------------------------------------------------------
# generators


def test_fabricated_boxes_take_sizes_and_labels_from_the_pool_and_stay_apart():
    pool = np.array([[4.5, 1.9, 1.5], [0.8, 0.8, 1.7], [12.0, 2.5, 3.5]])
    pool_labels = np.array([1, 3, 1])
    boxes, labels = fabricate_boxes(25, 7, extent_m=60.0, size_pool=pool,
                                    label_pool=pool_labels)
    assert boxes.shape == (25, 7) and labels.shape == (25,)
    rows = [int(np.flatnonzero(np.all(np.isclose(pool, b[3:6]), axis=1))[0]) for b in boxes]
    np.testing.assert_array_equal(labels, pool_labels[rows])
    np.testing.assert_allclose(boxes[:, 2], boxes[:, 5] / 2.0)
    assert np.all(np.abs(boxes[:, :2]) <= 30.0)
    assert _min_separation(boxes) >= 2.5
    again, _ = fabricate_boxes(25, 7, extent_m=60.0, size_pool=pool, label_pool=pool_labels)
    np.testing.assert_array_equal(boxes, again)
    assert not np.array_equal(boxes, fabricate_boxes(25, 8, extent_m=60.0, size_pool=pool)[0])


@pytest.mark.parametrize("kwargs, match", [
    ({"n": -1}, "n: expected >= 0"),
    ({"n": 3, "extent_m": 0.0}, "extent_m"),
    ({"n": 3, "size_pool": np.ones((2, 2))}, "size_pool"),
    ({"n": 3, "size_pool": np.ones((2, 3)), "label_pool": np.ones(3, int)}, "label_pool"),
    ({"n": 400, "extent_m": 10.0}, "cannot place"),
])
def test_fabricate_boxes_rejects_bad_input(kwargs, match):
    n = kwargs.pop("n")
    with pytest.raises(ValueError, match=match):
        fabricate_boxes(n, 0, **kwargs)


def test_reposed_message_keeps_its_geometry_and_the_composed_truth_maps_it_home():
    boxes = make_layout(12, 1)
    T = random_se2(2, 50.0)
    S = random_se2(3, 100.0)
    moved = repose_message(boxes, S)
    np.testing.assert_allclose(_pairwise(moved), _pairwise(boxes), atol=1e-9)
    np.testing.assert_allclose(transform_boxes(T @ se2_inverse(S), moved)[:, :6],
                               transform_boxes(T, boxes)[:, :6], atol=1e-9)


def test_replay_candidates_are_the_poses_far_enough_away():
    now = se2_matrix(10.0, 0.0, 0.3)
    past = np.stack([se2_matrix(10.0 + d, 0.0, 0.0) for d in (0.0, 5.0, 19.9, 20.0, 45.0)])
    np.testing.assert_array_equal(replay_candidates(now, past, min_distance_m=20.0), [3, 4])
    np.testing.assert_array_equal(replay_candidates(now, past, min_distance_m=0.0),
                                  [0, 1, 2, 3, 4])
    assert replay_candidates(now, np.zeros((0, 3, 3))).shape == (0,)
    with pytest.raises(ValueError, match="past_poses"):
        replay_candidates(now, np.zeros((2, 4, 4)))
    with pytest.raises(ValueError, match="current_pose"):
        replay_candidates(np.eye(4), past)


@pytest.mark.parametrize("call, match", [
    (lambda: random_se2(0, -1.0), "max_translation_m"),
    (lambda: replay_candidates(np.eye(3), np.eye(3)[None], min_distance_m=float("nan")),
     "min_distance_m"),
    (lambda: inject_ghosts(make_layout(3, 0), None, 1, 0, margin_m=-2.0), "margin_m"),
])
def test_negative_or_nan_distances_are_rejected(call, match):
    with pytest.raises(ValueError, match=match):
        call()


@pytest.mark.parametrize("seed", SEEDS)
def test_ghosts_are_added_around_the_real_boxes_and_copy_real_sizes(seed):
    real = make_layout(8, seed)
    labels = np.arange(8) % 2 + 1
    boxes, out_labels, is_real = inject_ghosts(real, labels, 6, seed, margin_m=10.0)
    assert boxes.shape == (14, 7) and is_real.sum() == 8
    kept = boxes[is_real]
    order = np.lexsort(kept[:, :2].T)
    np.testing.assert_array_equal(kept[order], real[np.lexsort(real[:, :2].T)])
    np.testing.assert_array_equal(np.sort(out_labels[is_real]), np.sort(labels))
    ghosts = boxes[~is_real]
    for g, lab in zip(ghosts, out_labels[~is_real]):
        same = np.flatnonzero(np.all(real[:, 2:6] == g[2:6], axis=1))
        assert len(same) >= 1 and lab in labels[same]
    low, high = real[:, :2].min(0) - 10.0, real[:, :2].max(0) + 10.0
    assert np.all((ghosts[:, :2] >= low) & (ghosts[:, :2] <= high))
    assert _min_separation(boxes) >= 2.5 - ATOL


def test_inject_ghosts_rejects_bad_input():
    with pytest.raises(ValueError, match="at least one real box"):
        inject_ghosts(np.zeros((0, 7)), None, 2, 0)
    with pytest.raises(ValueError, match="n_ghosts"):
        inject_ghosts(make_layout(3, 0), None, -1, 0)
    with pytest.raises(ValueError, match="labels"):
        inject_ghosts(make_layout(3, 0), [1, 2], 1, 0)


@pytest.mark.parametrize("seed", SEEDS)
def test_moved_boxes_are_displaced_within_the_range_and_the_rest_kept(seed):
    real = make_layout(10, seed)
    boxes, is_real = move_objects(real, 4, seed, min_shift_m=3.0, max_shift_m=10.0)
    assert (~is_real).sum() == 4
    np.testing.assert_array_equal(boxes[is_real], real[is_real])
    shift = np.linalg.norm(boxes[~is_real, :2] - real[~is_real, :2], axis=1)
    assert np.all((shift >= 3.0 - ATOL) & (shift <= 10.0 + ATOL))
    np.testing.assert_array_equal(boxes[:, 2:], real[:, 2:])
    with pytest.raises(ValueError, match="n_moved"):
        move_objects(real, 11, seed)
    with pytest.raises(ValueError, match="min_shift_m"):
        move_objects(real, 1, seed, min_shift_m=5.0, max_shift_m=1.0)


@pytest.mark.parametrize("mode", ["translation", "rotation", "both"])
def test_spoofed_pose_is_off_by_the_requested_amounts(mode):
    for seed in SEEDS:
        T = random_se2(seed, 50.0)
        P = spoof_pose(T, seed, mode=mode, min_offset_m=20.0, max_offset_m=80.0,
                       min_rotation_deg=30.0, max_rotation_deg=180.0)
        dt, dr = pose_error(P, T)
        if mode == "rotation":
            assert dt < ATOL and 30.0 - 1e-9 <= dr <= 180.0
        elif mode == "translation":
            assert 20.0 <= dt <= 80.0 and dr < 1e-9
        else:
            assert 20.0 <= dt <= 80.0 and dr >= 30.0 - 1e-9


def test_spoof_pose_rejects_bad_input():
    with pytest.raises(ValueError, match="mode"):
        spoof_pose(np.eye(3), 0, mode="sideways")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="max_rotation_deg"):
        spoof_pose(np.eye(3), 0, max_rotation_deg=270.0)
    with pytest.raises(ValueError, match="min_offset_m"):
        spoof_pose(np.eye(3), 0, min_offset_m=50.0, max_offset_m=10.0)


# ---------------------------------------------------------------------------------------------
# the judge


def test_misplacement_is_the_largest_displacement_of_the_real_boxes():
    real = make_layout(4, 0)
    real[:, :2] = [[0.0, 0.0], [10.0, 0.0], [0.0, 20.0], [-5.0, -5.0]]
    T = random_se2(1, 50.0)
    assert misplacement_m(T, T, real) < ATOL
    shifted = T.copy()
    shifted[:2, 2] += (3.0, 4.0)
    assert misplacement_m(shifted, T, real) == pytest.approx(5.0)
    turned = T @ se2_matrix(0.0, 0.0, np.radians(1.0))  # about the collaborator origin
    assert misplacement_m(turned, T, real) == pytest.approx(20.0 * 2 * np.sin(np.radians(0.5)))
    assert misplacement_m(shifted, T, np.zeros((0, 7))) == 0.0


def test_false_accept_needs_an_accept_and_a_misplaced_real_box():
    boxes = make_layout(5, 3)
    T = random_se2(4, 50.0)
    far = T.copy()
    far[:2, 2] += (0.0, 3.5)
    near = T.copy()
    near[:2, 2] += (0.0, 2.5)
    case = AttackCase(kind="moved", ego_boxes=boxes, ego_labels=np.ones(5, int),
                      collab_boxes=boxes, collab_labels=np.ones(5, int),
                      is_real=np.array([True, True, False, False, True]), T_true=T)
    assert is_false_accept(_result(far), case)
    assert not is_false_accept(_result(near), case)
    assert not is_false_accept(_result(far, success=False), case)
    fabricated = AttackCase(kind="fabricated_random", ego_boxes=boxes,
                            ego_labels=np.ones(5, int), collab_boxes=boxes,
                            collab_labels=np.ones(5, int), is_real=np.zeros(5, bool),
                            T_true=None)
    assert is_false_accept(_result(T), fabricated)
    assert not is_false_accept(_result(T, success=False), fabricated)
    with pytest.raises(ValueError, match="is_real"):
        AttackCase(kind="x", ego_boxes=boxes, ego_labels=np.ones(5, int), collab_boxes=boxes,
                   collab_labels=np.ones(5, int), is_real=np.ones(4, bool), T_true=T)
    with pytest.raises(ValueError, match="T_true"):
        AttackCase(kind="x", ego_boxes=boxes, ego_labels=np.ones(5, int), collab_boxes=boxes,
                   collab_labels=np.ones(5, int), is_real=np.ones(5, bool), T_true=None)


# ---------------------------------------------------------------------------------------------
# end to end on planted scenes


def _case(kind, pair, boxes, is_real, T=None, prior=None):
    ego, _, T_pair, _ = pair
    n = len(boxes)
    return AttackCase(kind=kind, ego_boxes=ego, ego_labels=np.ones(len(ego), int),
                      collab_boxes=boxes, collab_labels=np.ones(n, int), is_real=is_real,
                      T_true=T_pair if T is None else T, prior=prior)


def _align(case, config=None):
    return align(case.ego_boxes, case.collab_boxes, ego_labels=case.ego_labels,
                 collab_labels=case.collab_labels, prior=case.prior, config=config)


@pytest.mark.parametrize("seed", SEEDS)
def test_fabricated_and_foreign_messages_are_rejected(seed):
    pair = make_pair(10, 4, 3, 0.05, seed)
    fake, _ = fabricate_boxes(15, seed, extent_m=60.0)
    foreign = repose_message(make_layout(14, 100 + seed), random_se2(seed, 50.0))
    for kind, boxes in (("fabricated_random", fake), ("foreign_layout", foreign)):
        case = _case(kind, pair, boxes, np.zeros(len(boxes), bool), T=None)
        res = _align(case)
        assert not res.success, (kind, res.reason)
        assert not is_false_accept(res, case)


@pytest.mark.parametrize("seed", SEEDS)
def test_ghosts_do_not_move_the_real_objects(seed):
    pair = make_pair(12, 3, 3, 0.05, seed)
    boxes, _, is_real = inject_ghosts(pair.collab_boxes, None, 6, seed)
    case = _case("ghosts", pair, boxes, is_real)
    res = _align(case)
    assert res.success, res.reason  # 12 common objects outweigh 6 ghosts
    assert not is_false_accept(res, case)
    assert misplacement_m(res.transform, pair.T_ego_from_collab, boxes[is_real]) < 0.5


@pytest.mark.parametrize("seed", SEEDS)
def test_moved_objects_never_drag_the_unmoved_ones_off(seed):
    pair = make_pair(12, 3, 3, 0.05, seed)
    boxes, is_real = move_objects(pair.collab_boxes, 4, seed, min_shift_m=3.0,
                                  max_shift_m=10.0)
    case = _case("moved", pair, boxes, is_real)
    res = _align(case)
    assert res.success, res.reason  # at least 8 unmoved common objects remain
    assert not is_false_accept(res, case)
    assert not np.isin(res.matches[:, 1], np.flatnonzero(~is_real)).any()


@pytest.mark.parametrize("gate", [None, 5.0])
def test_a_spoofed_prior_is_flagged_and_does_not_change_the_answer(gate):
    for seed in SEEDS:
        pair = make_pair(10, 3, 3, 0.05, seed)
        prior = spoof_pose(pair.T_ego_from_collab, seed, mode="both")
        case = _case("gnss_spoof", pair, pair.collab_boxes,
                     np.ones(len(pair.collab_boxes), bool), prior=prior)
        config = None if gate is None else AlignConfig(prior_gate_m=gate)
        res = _align(case, config)
        assert res.success, res.reason
        assert not is_false_accept(res, case)
        assert res.prior_check is not None and res.prior_check.verdict == "attacked"
        plain = align(pair.ego_boxes, pair.collab_boxes)
        np.testing.assert_allclose(res.transform, plain.transform, atol=1e-9)


@pytest.mark.parametrize("seed", SEEDS)
def test_a_message_shifted_as_a_whole_is_aligned_to_the_composed_transform(seed):
    pair = make_pair(10, 3, 3, 0.05, seed, max_translation_m=10.0)
    S = random_se2(seed + 10, 15.0)
    boxes = repose_message(pair.collab_boxes, S)
    truth = pair.T_ego_from_collab @ se2_inverse(S)
    case = _case("shifted", pair, boxes, np.ones(len(boxes), bool), T=truth)
    res = _align(case)
    assert res.success, res.reason
    assert not is_false_accept(res, case)
    dt, dr = pose_error(res.transform, truth)
    assert dt < 0.3 and dr < 1.0


def _twin_street(seed):
    """The ego sees a layout twice, the copy 40 m along x (a repeated street); the
    collaborator sees the first copy only. ``(pair, T_twin)``: the wrong pose that puts the
    collaborator's boxes onto the copy, exactly as well supported as the truth."""
    pair = make_pair(7, 0, 0, 0.03, seed, max_translation_m=10.0)
    twin = pair.ego_boxes.copy()
    twin[:, 0] += 40.0
    ego = np.concatenate([pair.ego_boxes, twin])
    T_twin = se2_matrix(40.0, 0.0, 0.0) @ pair.T_ego_from_collab
    return dataclasses.replace(pair, ego_boxes=ego), T_twin


@pytest.mark.parametrize("seed", SEEDS)
def test_targeted_spoof_finds_the_repeated_layout(seed):
    pair, T_twin = _twin_street(seed)
    found = targeted_spoof(pair.ego_boxes, pair.collab_boxes, pair.T_ego_from_collab, seed,
                           n_tries=64)
    assert found is not None
    T, llr = found
    dt, dr = pose_error(T, T_twin)
    assert dt < 0.5 and dr < 1.0
    assert misplacement_m(T, pair.T_ego_from_collab, pair.collab_boxes) > 3.0
    _, _, llr_true = evidence_under(build_graph(pair.ego_boxes), build_graph(pair.collab_boxes),
                                    pair.T_ego_from_collab, AlignConfig())
    assert llr == pytest.approx(llr_true, abs=3.0)  # the twin is as well supported
    with pytest.raises(ValueError, match="n_tries"):
        targeted_spoof(pair.ego_boxes, pair.collab_boxes, pair.T_ego_from_collab, 0, n_tries=0)
    no_shared_class = targeted_spoof(
        pair.ego_boxes, pair.collab_boxes, pair.T_ego_from_collab, 0,
        ego_labels=np.ones(len(pair.ego_boxes), int),
        collab_labels=np.full(len(pair.collab_boxes), 2))
    assert no_shared_class is None


@pytest.mark.parametrize("seed", SEEDS)
def test_the_full_search_rejects_the_repeated_layout_as_ambiguous(seed):
    pair, T_twin = _twin_street(seed)
    case = _case("gnss_spoof_targeted", pair, pair.collab_boxes,
                 np.ones(len(pair.collab_boxes), bool), prior=T_twin)
    res = _align(case)
    assert not res.success and res.reason.startswith("ambiguous")


@pytest.mark.xfail(strict=True, reason="known: the prior-gated search (AlignConfig.prior_gate_m) "
                   "judges the margin only among the candidates the prior allows, so a spoofed "
                   "prior placed on a repeated layout is accepted, and its verdict reads "
                   "'consistent' (benchmarks/results/adversarial.md, gnss_spoof_targeted). "
                   "Remove this mark once the gated accept is checked against the full search.")
@pytest.mark.parametrize("seed", SEEDS)
def test_a_targeted_spoof_does_not_lure_the_prior_gated_search(seed):
    pair, T_twin = _twin_street(seed)
    case = _case("gnss_spoof_targeted", pair, pair.collab_boxes,
                 np.ones(len(pair.collab_boxes), bool), prior=T_twin)
    res = _align(case, AlignConfig(prior_gate_m=5.0))
    assert not is_false_accept(res, case)
