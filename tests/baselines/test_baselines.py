"""Baselines on planted truth: a random layout, a known SE(2), known common boxes and outliers."""

from __future__ import annotations

import inspect
from dataclasses import dataclass

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from freealign.align import AlignResult, align
from freealign.baselines.classic import (
    GreedyConfig,
    IcpConfig,
    OracleConfig,
    greedy_align,
    icp_align,
    oracle_align,
    true_correspondences,
)
from freealign.datasets.cases import count_common
from freealign.geometry import pose_error, se2_inverse, se2_matrix, transform_boxes

# tolerances, in one place
TRANSLATION_TOL_M = 0.05  # noise-free recovery
ROTATION_TOL_DEG = 0.05
NOISY_TRANSLATION_TOL_M = 0.3  # 5 cm centre noise
WRONG_TRANSLATION_M = 3.0  # docs/design.md section 5: above this an accepted estimate is wrong

BASELINES = [
    pytest.param(greedy_align, id="greedy"),
    pytest.param(icp_align, id="icp"),
    pytest.param(lambda e, c, **kw: oracle_align(e, c, true_matches=[[0, 0], [1, 1], [2, 2]],
                                                 **kw), id="oracle"),
]


@dataclass(frozen=True)
class Scene:
    ego: np.ndarray  # (N, 7) in the ego frame
    collab: np.ndarray  # (M, 7) in the collaborator frame
    T: np.ndarray  # (3, 3) T_ego_from_collab
    truth: np.ndarray  # (K, 2) (ego, collab), sorted by ego index


def _boxes_at(centres: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    n = len(centres)
    B = np.zeros((n, 7))
    B[:, :2] = centres
    B[:, 2] = rng.uniform(-1.0, 1.0, n)
    B[:, 3:6] = [4.5, 1.9, 1.6]
    B[:, 6] = rng.uniform(-np.pi, np.pi, n)
    return B


def _spread_points(rng: np.random.Generator, n: int, avoid: np.ndarray, half_m: float,
                   min_separation_m: float) -> np.ndarray:
    """``n`` uniform points in a square of half-side ``half_m``, at least ``min_separation_m``
    from each other and from every point of ``avoid``."""
    pts = [p for p in avoid]
    out = []
    while len(out) < n:
        p = rng.uniform(-half_m, half_m, 2)
        if all(np.linalg.norm(p - q) > min_separation_m for q in pts):
            pts.append(p)
            out.append(p)
    return np.array(out).reshape(-1, 2)


def make_scene(seed: int, *, n_ego: int = 15, n_common: int = 10, n_outliers: int = 4,
               T: np.ndarray | None = None, noise_m: float = 0.0) -> Scene:
    """Ego layout of ``n_ego`` boxes; the collaborator sees ``n_common`` of them (in its own
    frame, shuffled) plus ``n_outliers`` boxes the ego does not see (over 4 m from every ego
    box once in the ego frame)."""
    rng = np.random.default_rng(seed)
    if T is None:
        T = se2_matrix(rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-np.pi, np.pi))
    ego = _boxes_at(_spread_points(rng, n_ego, np.zeros((0, 2)), 40.0, 4.0), rng)
    common = rng.choice(n_ego, size=n_common, replace=False)
    outliers_ego_frame = _boxes_at(_spread_points(rng, n_outliers, ego[:, :2], 50.0, 4.0), rng)
    collab = transform_boxes(se2_inverse(T), np.vstack([ego[common], outliers_ego_frame]))
    collab[:, :2] += rng.normal(0.0, noise_m, (len(collab), 2)) if noise_m else 0.0
    perm = rng.permutation(len(collab))  # collab[k] = unshuffled[perm[k]]
    collab = collab[perm]
    where = np.argsort(perm)  # unshuffled row r sits at collab row where[r]
    truth = np.stack([common, where[:n_common]], axis=1)
    truth = truth[np.argsort(truth[:, 0])].astype(np.int64)
    return Scene(ego=ego, collab=collab, T=T, truth=truth)


def _assert_recovers(res: AlignResult, scene: Scene, tol_m: float = TRANSLATION_TOL_M,
                     tol_deg: float = ROTATION_TOL_DEG) -> None:
    assert res.success, res.reason
    assert res.reason == "ok"
    dt, dr = pose_error(res.transform, scene.T)
    assert dt < tol_m
    assert dr < tol_deg
    np.testing.assert_array_equal(res.transform, res.estimate)


def _grid_layout(n_side: int, spacing_m: float) -> np.ndarray:
    g = np.arange(n_side) * spacing_m
    xx, yy = np.meshgrid(g, g)
    return _boxes_at(np.stack([xx.ravel(), yy.ravel()], axis=1), np.random.default_rng(0))


# --------------------------------------------------------------------------------------------
# shared call shape and input guards


ALIGN_ONLY = {"prior", "left_handed"}
"""Keywords of align() that the baselines do not take: the prior check is FreeAlign's, and the
baselines take right-handed boxes only (docs/formats.md, "Frames and handedness")."""


@pytest.mark.parametrize("fn", [oracle_align, icp_align, greedy_align])
def test_same_call_shape_as_align(fn):
    ref = inspect.signature(align).parameters
    got = inspect.signature(fn).parameters
    assert list(got)[:2] == ["ego_boxes", "collab_boxes"]
    for name, p in ref.items():
        if name in ALIGN_ONLY:
            continue
        assert name in got
        assert got[name].kind == p.kind
        assert got[name].default is p.default


@pytest.mark.parametrize("fn", BASELINES)
@pytest.mark.parametrize(
    "ego, collab",
    [
        (np.zeros((5, 6)), np.ones((5, 7))),  # wrong width
        (np.full((5, 7), np.nan), np.ones((5, 7))),  # not finite
        (np.ones((5, 7)), np.hstack([np.ones((5, 3)), np.zeros((5, 4))])),  # zero sizes
        (np.ones((2, 3, 7)), np.ones((5, 7))),  # wrong rank
        ("boxes", np.ones((5, 7))),  # not numeric
    ],
)
def test_bad_boxes_raise(fn, ego, collab):
    with pytest.raises(ValueError):
        fn(ego, collab)


@pytest.mark.parametrize("fn", BASELINES)
def test_bad_per_box_arrays_and_config_raise(fn):
    scene = make_scene(0)
    with pytest.raises(ValueError, match="labels"):
        fn(scene.ego, scene.collab, ego_labels=np.zeros(len(scene.ego) - 1, dtype=int))
    with pytest.raises(ValueError, match="scores"):
        fn(scene.ego, scene.collab, collab_scores=np.zeros(len(scene.collab) + 1))
    with pytest.raises(ValueError, match="config"):
        fn(scene.ego, scene.collab, config=object())


@pytest.mark.parametrize(
    "fn, cfg",
    [
        (greedy_align, GreedyConfig(max_boxes=10)),
        (icp_align, IcpConfig(max_boxes=10)),
    ],
)
def test_too_many_boxes_raise(fn, cfg):
    scene = make_scene(0)
    with pytest.raises(ValueError, match="max_boxes"):
        fn(scene.ego, scene.collab, config=cfg)


def test_oracle_too_many_boxes_raise():
    scene = make_scene(0)
    with pytest.raises(ValueError, match="max_boxes"):
        oracle_align(scene.ego, scene.collab, true_matches=scene.truth,
                     config=OracleConfig(max_boxes=10))


@pytest.mark.parametrize(
    "make",
    [
        lambda: IcpConfig(max_iterations=0),
        lambda: IcpConfig(max_correspondence_m=0.0),
        lambda: IcpConfig(tolerance_m=-1.0),
        lambda: IcpConfig(min_matches=1),
        lambda: IcpConfig(init=np.diag([1.0, -1.0, 1.0])),  # a reflection
        lambda: IcpConfig(init=np.eye(2)),
        lambda: GreedyConfig(first_anchor_tolerance_m=0.0),
        lambda: GreedyConfig(edge_tolerance_m=float("nan")),
        lambda: GreedyConfig(min_matches=2),
        lambda: OracleConfig(min_matches=1),
        lambda: OracleConfig(max_boxes=0),
    ],
)
def test_bad_configs_raise(make):
    with pytest.raises(ValueError):
        make()


def test_labels_and_scores_are_accepted():
    scene = make_scene(1)
    kw = {"ego_labels": np.zeros(len(scene.ego), dtype=int),
          "collab_labels": np.zeros(len(scene.collab), dtype=int),
          "ego_scores": np.ones(len(scene.ego)),
          "collab_scores": np.ones(len(scene.collab))}
    _assert_recovers(greedy_align(scene.ego, scene.collab, **kw), scene)
    _assert_recovers(oracle_align(scene.ego, scene.collab, true_matches=scene.truth, **kw),
                     scene)


# --------------------------------------------------------------------------------------------
# true correspondences


@pytest.mark.parametrize("seed", range(5))
def test_true_correspondences_are_the_planted_ones(seed):
    scene = make_scene(seed)
    got = true_correspondences(scene.ego, scene.collab, scene.T)
    np.testing.assert_array_equal(got, scene.truth)
    assert got.dtype == np.int64
    assert count_common(scene.ego[:, :2], scene.collab[:, :2], scene.T) == len(scene.truth)


def test_true_correspondences_prefer_the_nearest():
    ego = _boxes_at(np.array([[0.0, 0.0], [20.0, 0.0]]), np.random.default_rng(0))
    collab = _boxes_at(np.array([[0.8, 0.0], [0.1, 0.0]]), np.random.default_rng(1))
    got = true_correspondences(ego, collab, np.eye(3))
    np.testing.assert_array_equal(got, [[0, 1]])


def test_count_common_is_a_maximum_matching():
    # collab 0 is close to both ego boxes, collab 1 only to ego 0: the maximum matching is 2
    ego = _boxes_at(np.array([[0.0, 0.0], [1.5, 0.0]]), np.random.default_rng(0))
    collab = _boxes_at(np.array([[0.75, 0.0], [-0.9, 0.0]]), np.random.default_rng(1))
    assert count_common(ego[:, :2], collab[:, :2], np.eye(3)) == 2
    np.testing.assert_array_equal(true_correspondences(ego, collab, np.eye(3)),
                                  [[0, 1], [1, 0]])
    assert count_common(ego[:, :2], np.zeros((0, 2)), np.eye(3)) == 0
    assert count_common(ego[:, :2], collab[:, :2] + 10.0, np.eye(3)) == 0


def test_true_correspondences_bad_inputs():
    scene = make_scene(0)
    with pytest.raises(ValueError, match="T_true"):
        true_correspondences(scene.ego, scene.collab, np.eye(4))
    with pytest.raises(ValueError):
        true_correspondences(scene.ego, scene.collab, np.diag([1.0, -1.0, 1.0]))
    with pytest.raises(ValueError, match="radius_m"):
        true_correspondences(scene.ego, scene.collab, scene.T, radius_m=0.0)
    with pytest.raises(ValueError):
        true_correspondences(scene.ego[:, :6], scene.collab, scene.T)


# --------------------------------------------------------------------------------------------
# oracle


@settings(max_examples=30, deadline=None)
@given(x=st.floats(-60, 60), y=st.floats(-60, 60), yaw=st.floats(-np.pi, np.pi),
       seed=st.integers(0, 2**16))
def test_oracle_recovers_any_transform(x, y, yaw, seed):
    scene = make_scene(seed, T=se2_matrix(x, y, yaw))
    res = oracle_align(scene.ego, scene.collab, true_matches=scene.truth)
    _assert_recovers(res, scene)
    np.testing.assert_array_equal(res.matches, scene.truth)
    assert res.score < 1e-6


def test_oracle_rejects_fewer_than_three():
    scene = make_scene(2)
    res = oracle_align(scene.ego, scene.collab, true_matches=scene.truth[:2])
    assert not res.success
    assert res.reason.startswith("too_few_matches")
    np.testing.assert_array_equal(res.transform, np.eye(3))
    np.testing.assert_array_equal(res.matches, scene.truth[:2])
    # two exact pairs still determine the pose: kept as the estimate, for diagnosis
    assert pose_error(res.estimate, scene.T)[0] < TRANSLATION_TOL_M
    for k in (0, 1):
        res = oracle_align(scene.ego, scene.collab, true_matches=scene.truth[:k])
        assert not res.success and res.reason.startswith("too_few_matches")
        np.testing.assert_array_equal(res.estimate, np.eye(3))
    res = oracle_align(scene.ego, scene.collab, true_matches=scene.truth[:3])
    _assert_recovers(res, scene)


def test_oracle_min_matches_config():
    scene = make_scene(3)
    res = oracle_align(scene.ego, scene.collab, true_matches=scene.truth[:5],
                       config=OracleConfig(min_matches=6))
    assert not res.success and res.reason.startswith("too_few_matches")
    res = oracle_align(scene.ego, scene.collab, true_matches=scene.truth[:6],
                       config=OracleConfig(min_matches=6))
    assert res.success


@pytest.mark.parametrize(
    "matches",
    [
        np.zeros((3, 3), dtype=int),  # wrong shape
        [[0, 0], [1, 1], [99, 2]],  # ego index out of range
        [[0, 0], [1, 1], [2, -1]],  # negative collaborator index
        [[0, 0], [0, 1], [2, 2]],  # ego index twice
        [[0, 1], [1, 1], [2, 2]],  # collaborator index twice
        [[0.5, 0], [1, 1], [2, 2]],  # not integral
    ],
)
def test_oracle_bad_matches_raise(matches):
    scene = make_scene(0)
    with pytest.raises(ValueError, match="true_matches"):
        oracle_align(scene.ego, scene.collab, true_matches=matches)


# --------------------------------------------------------------------------------------------
# ICP


@pytest.mark.parametrize("seed", range(5))
def test_icp_recovers_from_a_close_initial_guess(seed):
    scene = make_scene(seed)
    init = scene.T @ se2_matrix(0.5, -0.4, np.radians(1.0))  # ~1 m off at the layout's edge
    res = icp_align(scene.ego, scene.collab, config=IcpConfig(init=init))
    _assert_recovers(res, scene)
    np.testing.assert_array_equal(res.matches, scene.truth)
    assert res.score < 1e-6


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_icp_iterates_to_convergence(seed):
    """From 5 degrees off some first nearest neighbours are wrong: one round is not enough,
    iterating to convergence is."""
    scene = make_scene(seed)
    init = scene.T @ se2_matrix(1.0, 1.0, np.radians(5.0))
    res = icp_align(scene.ego, scene.collab,
                    config=IcpConfig(init=init, max_correspondence_m=5.0))
    _assert_recovers(res, scene)
    np.testing.assert_array_equal(res.matches, scene.truth)
    one = icp_align(scene.ego, scene.collab,
                    config=IcpConfig(init=init, max_correspondence_m=5.0, max_iterations=1))
    assert pose_error(one.estimate, scene.T)[0] > 0.1


def test_icp_correspondences_are_one_to_one():
    """A duplicate detection 0.5 m from a true one: each ego box keeps its nearest only."""
    scene = make_scene(7)
    k = int(scene.truth[0, 1])
    duplicate = scene.collab[k].copy()
    duplicate[0] += 0.5
    collab = np.vstack([scene.collab, duplicate])
    res = icp_align(scene.ego, collab, config=IcpConfig(init=scene.T))
    _assert_recovers(res, scene)
    np.testing.assert_array_equal(res.matches, scene.truth)
    assert len(np.unique(res.matches[:, 0])) == res.n_matches


def test_icp_recovers_a_small_motion_from_identity():
    scene = make_scene(4, T=se2_matrix(0.3, -0.2, np.radians(1.0)))
    res = icp_align(scene.ego, scene.collab)
    _assert_recovers(res, scene)
    np.testing.assert_array_equal(res.matches, scene.truth)


@pytest.mark.parametrize("seed", range(3))
def test_icp_from_identity_misses_a_large_rotation(seed):
    """The known weakness: ICP is local. From the identity, a 150 degree rotation and 20 m of
    translation put it in the wrong basin; whether it then reports success or not, its estimate
    is far from the truth."""
    scene = make_scene(seed, T=se2_matrix(20.0, -12.0, np.radians(150.0)))
    res = icp_align(scene.ego, scene.collab)
    dt, dr = pose_error(res.estimate, scene.T)
    assert dt > WRONG_TRANSLATION_M
    assert dr > 10.0
    assert not (res.success and pose_error(res.transform, scene.T)[0] <= WRONG_TRANSLATION_M)
    # while the same pair, started near the truth, is solved: the failure is the initial guess
    res = icp_align(scene.ego, scene.collab, config=IcpConfig(init=scene.T))
    _assert_recovers(res, scene)


def test_icp_accepts_a_wrong_pose_on_a_regular_grid():
    """No safety test: a parking lot seen one bay further on matches perfectly at the identity,
    so ICP reports success with an estimate one grid step (6 m) off."""
    ego = _grid_layout(5, 6.0)
    T = se2_matrix(6.0, 0.0, 0.0)
    collab = transform_boxes(se2_inverse(T), ego)
    res = icp_align(ego, collab)
    assert res.success
    assert res.n_matches == 20  # four of five columns overlap
    dt, _ = pose_error(res.transform, T)
    assert dt == pytest.approx(6.0, abs=1e-6)


def test_icp_rejects_when_nothing_is_within_reach():
    scene = make_scene(5)
    far = scene.collab.copy()
    far[:, 0] += 1000.0
    res = icp_align(scene.ego, far)
    assert not res.success
    assert res.reason.startswith("too_few_matches")
    assert res.n_matches == 0 and res.score == float("inf")
    np.testing.assert_array_equal(res.transform, np.eye(3))
    res = icp_align(scene.ego, np.zeros((0, 7)))
    assert not res.success and res.reason.startswith("too_few_boxes")


def test_icp_min_matches():
    scene = make_scene(6)
    cfg = IcpConfig(init=scene.T, min_matches=len(scene.truth) + 1)
    res = icp_align(scene.ego, scene.collab, config=cfg)
    assert not res.success and res.reason.startswith("too_few_matches")
    assert res.n_matches == len(scene.truth)
    assert pose_error(res.estimate, scene.T)[0] < TRANSLATION_TOL_M


# --------------------------------------------------------------------------------------------
# greedy search (the authors' released code)


@pytest.mark.parametrize("seed", range(8))
def test_greedy_recovers_planted_truth(seed):
    scene = make_scene(seed)
    res = greedy_align(scene.ego, scene.collab)
    _assert_recovers(res, scene)
    np.testing.assert_array_equal(res.matches, scene.truth)
    assert res.score < 1e-9


@pytest.mark.parametrize("seed", range(3))
def test_greedy_recovers_with_centre_noise(seed):
    scene = make_scene(seed, noise_m=0.05)
    res = greedy_align(scene.ego, scene.collab)
    _assert_recovers(res, scene, tol_m=NOISY_TRANSLATION_TOL_M, tol_deg=1.0)
    assert {tuple(r) for r in res.matches.tolist()} <= {tuple(r) for r in scene.truth.tolist()}
    assert res.n_matches >= len(scene.truth) - 1


@pytest.mark.parametrize("seed", range(4))
def test_greedy_needs_four_common_boxes(seed):
    scene = make_scene(seed, n_common=3)
    res = greedy_align(scene.ego, scene.collab)
    assert not res.success
    assert res.reason.startswith("too_few_matches")
    np.testing.assert_array_equal(res.transform, np.eye(3))
    # the three it found are the true ones, and their fit is kept as the estimate
    np.testing.assert_array_equal(res.matches, scene.truth)
    assert pose_error(res.estimate, scene.T)[0] < TRANSLATION_TOL_M

    scene = make_scene(seed, n_common=4)
    res = greedy_align(scene.ego, scene.collab)
    _assert_recovers(res, scene)
    np.testing.assert_array_equal(res.matches, scene.truth)


def test_greedy_too_few_boxes():
    scene = make_scene(0)
    res = greedy_align(scene.ego[:3], scene.collab)
    assert not res.success and res.reason.startswith("too_few_boxes")
    res = greedy_align(scene.ego, [])
    assert not res.success and res.reason.startswith("too_few_boxes")


def test_greedy_thresholds_are_strict_and_separate():
    """Four boxes; in the collaborator's copy box 3 moves 0.2 m away from box 0, so the edge
    (0, 3) is off by 0.2 m and the edges (1, 3), (2, 3) by less. All four match by default; none
    does once both thresholds are below 0.2 m; and with the other-edge threshold just below the
    (1, 3) discrepancy, the four still match from the first anchor (3, 3), whose edges are held
    to the looser first-anchor threshold (0.3 m) only."""
    centres = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 12.0], [15.0, 14.0]])
    moved = centres.copy()
    d03 = centres[3] - centres[0]
    moved[3] += 0.2 * d03 / np.linalg.norm(d03)
    ego = _boxes_at(centres, np.random.default_rng(0))
    collab = _boxes_at(moved, np.random.default_rng(1))
    gaps = [abs(np.linalg.norm(centres[3] - centres[a]) - np.linalg.norm(moved[3] - moved[a]))
            for a in (0, 1, 2)]
    assert gaps[0] == pytest.approx(0.2)
    assert 0.15 < gaps[2] < gaps[1] < 0.19

    res = greedy_align(ego, collab)
    assert res.success and res.n_matches == 4
    np.testing.assert_array_equal(res.matches, [[0, 0], [1, 1], [2, 2], [3, 3]])

    res = greedy_align(ego, collab, config=GreedyConfig(first_anchor_tolerance_m=0.19,
                                                        edge_tolerance_m=0.19))
    assert not res.success and res.n_matches == 3

    # a loose other-edge threshold does not loosen the first-anchor one, and the reverse:
    # from anchor (1, 1), box 3's edge to it (off ~0.18 m) passes 0.19 m, its edge to box 0
    # (off 0.2 m) passes only the 0.5 m other-edge threshold
    split = GreedyConfig(first_anchor_tolerance_m=0.19, edge_tolerance_m=0.5)
    assert greedy_align(ego, collab, config=split).n_matches == 4

    # from anchor (0, 0), box 3 fails the other-edge test against box 1; from anchor (3, 3)
    # its edges are first-anchor edges and pass
    tight = GreedyConfig(first_anchor_tolerance_m=0.3, edge_tolerance_m=gaps[1] * 0.99)
    res = greedy_align(ego, collab, config=tight)
    assert res.success and res.n_matches == 4


def test_greedy_thresholds_are_strict():
    # on a line, with distances exact in binary: every edge to box 3 is off by exactly 0.25 m
    ego = _boxes_at(np.array([[0.0, 0.0], [16.0, 0.0], [40.0, 0.0], [72.0, 0.0]]),
                    np.random.default_rng(0))
    collab = ego.copy()
    collab[3, 0] = 72.25
    equal = GreedyConfig(first_anchor_tolerance_m=0.25, edge_tolerance_m=0.25)
    assert greedy_align(ego, collab, config=equal).n_matches == 3
    above = GreedyConfig(first_anchor_tolerance_m=0.2500001, edge_tolerance_m=0.2500001)
    assert greedy_align(ego, collab, config=above).n_matches == 4


@pytest.mark.parametrize("exact_first", [True, False])
def test_greedy_ties_go_to_the_lowest_discrepancy(exact_first):
    """The collaborator sees two copies of the ego's four boxes, 200 m apart: an exact one and
    one with centres off by up to 0.1 m. Both give four matches; the exact one must win, whichever
    comes first in index order."""
    centres = np.array([[0.0, 0.0], [9.0, 1.0], [2.0, 11.0], [13.0, 15.0]])
    ego = _boxes_at(centres, np.random.default_rng(0))
    noisy = centres + np.array([[0.1, 0.0], [0.0, -0.1], [-0.07, 0.07], [0.05, 0.1]])
    copies = [centres, noisy + [200.0, 0.0]]
    if not exact_first:
        copies = copies[::-1]
    collab = _boxes_at(np.vstack(copies), np.random.default_rng(1))
    res = greedy_align(ego, collab)
    assert res.success and res.n_matches == 4
    offset = 0 if exact_first else 4
    np.testing.assert_array_equal(res.matches, np.stack([np.arange(4), np.arange(4) + offset],
                                                        axis=1))
    assert res.score < 1e-9


@settings(max_examples=20, deadline=None)
@given(x=st.floats(-60, 60), y=st.floats(-60, 60), yaw=st.floats(-np.pi, np.pi))
def test_greedy_matches_invariant_to_a_common_motion(x, y, yaw):
    scene = make_scene(11, noise_m=0.05)
    M = se2_matrix(x, y, yaw)
    before = greedy_align(scene.ego, scene.collab)
    after = greedy_align(transform_boxes(M, scene.ego), transform_boxes(M, scene.collab))
    np.testing.assert_array_equal(before.matches, after.matches)
    assert before.success == after.success
    # the estimate moves with the frames: T' = M T M^-1
    dt, dr = pose_error(after.transform, M @ before.transform @ se2_inverse(M))
    assert dt < 1e-6 and dr < 1e-6
