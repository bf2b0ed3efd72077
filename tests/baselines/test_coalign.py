"""CoAlign-style pose-graph refinement: planted poses, small and large starting errors."""

from __future__ import annotations

import numpy as np
import pytest

from freealign.baselines.coalign import CoAlignConfig, coalign_refine
from freealign.geometry import pose_error, se2_inverse, se2_matrix, transform_boxes


def _scene(rng: np.random.Generator, n: int = 12) -> np.ndarray:
    xy = rng.uniform(-30, 30, (n, 2))
    return np.column_stack([xy, np.zeros(n), rng.uniform(3.8, 4.8, n), rng.uniform(1.7, 2.0, n),
                            np.full(n, 1.5), rng.uniform(-np.pi, np.pi, n)])


def _views(world: np.ndarray, T: np.ndarray, rng: np.random.Generator, noise: float
           ) -> tuple[np.ndarray, np.ndarray]:
    ego = world.copy()
    ego[:, :2] += rng.normal(0, noise, ego[:, :2].shape)
    collab = transform_boxes(se2_inverse(T), world)
    collab[:, :2] += rng.normal(0, noise, collab[:, :2].shape)
    return ego, collab


def test_small_pose_error_is_corrected() -> None:
    rng = np.random.default_rng(0)
    world = _scene(rng)
    T = se2_matrix(15.0, -6.0, np.radians(40.0))
    ego, collab = _views(world, T, rng, 0.05)
    T_noisy = se2_matrix(15.6, -5.5, np.radians(41.5))
    res = coalign_refine([ego, collab], [np.eye(3), T_noisy])
    assert res.refined.tolist() == [False, True]
    assert res.n_associations[1] == len(world)
    dt, dr = pose_error(res.transforms[1], T)
    assert dt < 0.1 and dr < 0.3
    np.testing.assert_allclose(res.transforms[0], np.eye(3))


def test_three_agents_jointly() -> None:
    rng = np.random.default_rng(1)
    world = _scene(rng, 15)
    T1, T2 = se2_matrix(10.0, 4.0, 0.3), se2_matrix(-8.0, 12.0, -1.2)
    ego, c1 = _views(world, T1, rng, 0.05)
    c2 = transform_boxes(se2_inverse(T2), world) + np.r_[rng.normal(0, 0.05, 2), np.zeros(5)]
    starts = [np.eye(3), T1 @ se2_matrix(0.5, -0.4, 0.01), T2 @ se2_matrix(-0.3, 0.5, -0.015)]
    res = coalign_refine([ego, c1, c2], starts)
    for T_est, T_true in zip(res.transforms[1:], (T1, T2), strict=True):
        assert pose_error(T_est, T_true)[0] < 0.15


def test_large_pose_error_is_not_corrected() -> None:
    """Beyond the association radius local refinement has nothing to hold on to."""
    rng = np.random.default_rng(2)
    world = _scene(rng)
    world[:, :2] *= 2.0  # sparse: no accidental neighbours within 1.5 m
    T = se2_matrix(15.0, -6.0, np.radians(40.0))
    ego, collab = _views(world, T, rng, 0.05)
    T_bad = T @ se2_matrix(6.0, -5.0, np.radians(8.0))
    res = coalign_refine([ego, collab], [np.eye(3), T_bad])
    assert not res.refined[1]
    np.testing.assert_allclose(res.transforms[1], T_bad)
    assert pose_error(res.transforms[1], T)[0] > 5.0


def test_agents_linked_only_to_each_other_keep_their_reported_poses() -> None:
    rng = np.random.default_rng(3)
    world = _scene(rng, 8)
    T1, T2 = se2_matrix(10.0, 4.0, 0.3), se2_matrix(-8.0, 12.0, -1.2)
    c1 = transform_boxes(se2_inverse(T1), world)
    c2 = transform_boxes(se2_inverse(T2), world)
    lone = np.array([[200.0, 200.0, 0.0, 4.5, 1.9, 1.5, 0.0]])  # the ego sees none of them
    starts = [np.eye(3), T1 @ se2_matrix(0.3, -0.2, 0.01), T2 @ se2_matrix(-0.3, 0.25, 0.0)]
    res = coalign_refine([lone, c1, c2], starts)
    assert res.refined.tolist() == [False, False, False]
    for T_est, T_start in zip(res.transforms[1:], starts[1:], strict=True):
        np.testing.assert_allclose(T_est, T_start)


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="identity"):
        coalign_refine([np.zeros((0, 7)), np.zeros((0, 7))], [se2_matrix(1, 0, 0), np.eye(3)])
    with pytest.raises(ValueError, match="one entry per agent"):
        coalign_refine([np.zeros((0, 7))], [np.eye(3), np.eye(3)])
    with pytest.raises(ValueError, match="association_radius_m"):
        CoAlignConfig(association_radius_m=0.0)
    res = coalign_refine([np.zeros((0, 7)), np.zeros((0, 7))], [np.eye(3), np.eye(3)])
    assert not res.refined.any()
