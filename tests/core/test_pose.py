"""Rigid SE(2) fits (freealign.pose): planted transforms, weights, outliers, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from tolerances import ATOL

from freealign.evaluation.planted import random_se2
from freealign.geometry import SE2, se2_matrix, transform_points, wrap_angle
from freealign.pose import fit_rigid, kabsch_2d, lmeds_2d, ransac_2d

FAST = settings(max_examples=50, deadline=None)

seeds = st.integers(0, 2**32 - 1)


def assert_proper_rigid(T):
    assert T.shape == (3, 3)
    R = T[:2, :2]
    assert np.allclose(R @ R.T, np.eye(2), atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-9)
    assert np.allclose(T[2], [0, 0, 1])


def yaw_of(T) -> float:
    return float(np.arctan2(T[1, 0], T[0, 0]))


def planted(n: int, seed: int, spread_m: float = 40.0):
    rng = np.random.default_rng(seed)
    src = rng.uniform(-spread_m, spread_m, size=(n, 2))
    T = random_se2(rng)
    return src, transform_points(T, src), T, rng


def with_outliers(n: int, fraction: float, seed: int):
    """Points with the first ``round(fraction * n)`` destinations replaced by gross outliers
    (at least 5 m from where the planted transform puts them)."""
    src, dst, T, rng = planted(n, seed)
    n_out = round(fraction * n)
    out = rng.permutation(n)[:n_out]
    for i in out:
        while True:
            d = rng.uniform(-60, 60, size=2)
            if np.linalg.norm(d - dst[i]) > 5.0:
                dst[i] = d
                break
    is_inlier = np.ones(n, dtype=bool)
    is_inlier[out] = False
    return src, dst, T, is_inlier


# --------------------------------------------------------------------------- Kabsch


@FAST
@given(st.integers(2, 30), seeds)
def test_kabsch_recovers_planted_transform_exactly(n, seed):
    src, dst, T, _ = planted(n, seed)
    fit = kabsch_2d(src, dst)
    assert_proper_rigid(fit.transform)
    assert np.allclose(fit.transform, T, atol=1e-9)
    assert fit.rmse_m == pytest.approx(0.0, abs=1e-8)
    assert fit.inliers.all() and fit.inliers.shape == (n,)


@FAST
@given(st.integers(3, 30), seeds)
def test_kabsch_never_returns_a_reflection(n, seed):
    rng = np.random.default_rng(seed)
    src = rng.uniform(-20, 20, size=(n, 2))
    mirror = np.diag([1.0, -1.0, 1.0])
    dst = transform_points(random_se2(rng), src @ mirror[:2, :2].T)  # reflected point set
    fit = kabsch_2d(src, dst)
    assert_proper_rigid(fit.transform)
    # the best rotation cannot explain a mirror image (the points are not collinear)
    assert fit.rmse_m > 1e-3
    # and it is still the least-squares rotation: no proper rigid motion does better
    for yaw in np.linspace(-np.pi, np.pi, 73):
        R = se2_matrix(0, 0, yaw)[:2, :2]
        c = dst.mean(0) - R @ src.mean(0)
        rmse = np.sqrt(np.mean(np.sum((src @ R.T + c - dst) ** 2, axis=1)))
        assert fit.rmse_m <= rmse + 1e-9


def test_kabsch_reflected_square_by_hand():
    src = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0], [3.0, 0.0]])
    dst = src * [1.0, -1.0]  # mirror in the x axis
    fit = kabsch_2d(src, dst)
    assert_proper_rigid(fit.transform)
    assert fit.rmse_m > 0.5


def test_kabsch_weights():
    src, dst, T, rng = planted(12, 7)
    bad = dst.copy()
    bad[:4] += rng.uniform(5, 10, size=(4, 2))
    w = np.ones(12)
    w[:4] = 0.0
    fit = kabsch_2d(src, bad, weights=w)  # zero weight: the corrupted points are ignored
    assert np.allclose(fit.transform, T, atol=1e-9)
    assert fit.rmse_m == pytest.approx(0.0, abs=1e-8)
    unweighted = kabsch_2d(src, bad)
    assert not np.allclose(unweighted.transform, T, atol=1e-3)
    # scaling the weights changes nothing
    w2 = rng.uniform(0.5, 2.0, size=12)
    a = kabsch_2d(src, bad, weights=w2)
    b = kabsch_2d(src, bad, weights=10 * w2)
    assert np.allclose(a.transform, b.transform, atol=1e-9)
    assert a.rmse_m == pytest.approx(b.rmse_m)
    # integer weights are the same as repeating points
    reps = rng.integers(1, 4, size=12)
    rep = kabsch_2d(np.repeat(src, reps, axis=0), np.repeat(bad, reps, axis=0))
    wt = kabsch_2d(src, bad, weights=reps)
    assert np.allclose(rep.transform, wt.transform, atol=1e-9)
    assert rep.rmse_m == pytest.approx(wt.rmse_m)


def test_kabsch_two_points_by_hand():
    fit = kabsch_2d([[0, 0], [1, 0]], [[2, 3], [2, 4]])  # 90 deg turn, then (2, 3)
    assert np.allclose(fit.transform, se2_matrix(2.0, 3.0, np.pi / 2), atol=ATOL)


# --------------------------------------------------------------------------- robust fits


@pytest.mark.parametrize("fraction", [0.3, 0.4])
@pytest.mark.parametrize("n", [10, 20, 40])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ransac_recovers_transform_with_outliers(n, fraction, seed):
    src, dst, T, is_inlier = with_outliers(n, fraction, seed)
    fit = ransac_2d(src, dst, inlier_threshold_m=0.5, rng=seed)
    assert_proper_rigid(fit.transform)
    assert np.allclose(fit.transform, T, atol=1e-8)
    assert np.array_equal(fit.inliers, is_inlier)
    assert fit.rmse_m == pytest.approx(0.0, abs=1e-8)


@pytest.mark.parametrize("fraction", [0.3, 0.4])
@pytest.mark.parametrize("n", [10, 20, 40])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lmeds_recovers_transform_with_outliers(n, fraction, seed):
    src, dst, T, is_inlier = with_outliers(n, fraction, seed)
    fit = lmeds_2d(src, dst, rng=seed)
    assert_proper_rigid(fit.transform)
    assert np.allclose(fit.transform, T, atol=1e-8)
    assert np.array_equal(fit.inliers, is_inlier)


@pytest.mark.parametrize("method", ["ransac", "lmeds"])
def test_robust_fits_with_noise_and_outliers(method):
    rng = np.random.default_rng(3)
    src, dst, T, is_inlier = with_outliers(30, 0.35, 3)
    dst = dst + np.where(is_inlier[:, None], rng.normal(0, 0.05, size=dst.shape), 0.0)
    fit = fit_rigid(src, dst, method=method, inlier_threshold_m=0.5, rng=0)
    assert_proper_rigid(fit.transform)
    assert np.linalg.norm(fit.transform[:2, 2] - T[:2, 2]) < 0.1
    assert abs(np.degrees(wrap_angle(yaw_of(fit.transform) - yaw_of(T)))) < 0.5
    assert not fit.inliers[~is_inlier].any()  # no outlier used
    assert fit.inliers[is_inlier].mean() > 0.9
    # the plain least-squares fit is dragged away by the outliers
    plain = fit_rigid(src, dst, method="kabsch")
    assert np.linalg.norm(plain.transform[:2, 2] - T[:2, 2]) > 0.5


def test_ransac_random_sampling_is_reproducible():
    src, dst, T, _ = with_outliers(60, 0.3, 11)  # 1770 pairs > max_iterations: sampled
    a = ransac_2d(src, dst, max_iterations=100, rng=5)
    b = ransac_2d(src, dst, max_iterations=100, rng=np.random.default_rng(5))
    assert np.array_equal(a.transform, b.transform)
    assert np.allclose(a.transform, T, atol=1e-8)


def test_fits_do_not_mix_up_src_and_dst():
    src, dst, T, _ = planted(8, 4)
    for method in ("kabsch", "ransac", "lmeds"):
        fit = fit_rigid(src, dst, method=method)
        assert np.allclose(transform_points(fit.transform, src), dst, atol=1e-8)
        assert SE2.from_matrix(fit.transform).x == pytest.approx(T[0, 2], abs=1e-8)


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("fit", [kabsch_2d, ransac_2d, lmeds_2d])
def test_bad_shapes_raise(fit):
    with pytest.raises(ValueError, match=r"expected two \(N, 2\) arrays, got \(3, 2\) and \(4, 2\)"):
        fit(np.zeros((3, 2)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"expected two \(N, 2\) arrays, got \(3, 3\)"):
        fit(np.zeros((3, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"\(N, 2\).*got \(6,\)"):
        fit(np.zeros(6), np.zeros(6))
    with pytest.raises(ValueError, match="at least 2 points, got 1"):
        fit([[0.0, 0.0]], [[1.0, 1.0]])
    with pytest.raises(ValueError, match="src: expected finite values"):
        fit([[0.0, np.nan], [1.0, 1.0]], [[0.0, 0.0], [1.0, 1.0]])
    with pytest.raises(ValueError, match="dst: expected finite values"):
        fit([[0.0, 0.0], [1.0, 1.0]], [[0.0, np.inf], [1.0, 1.0]])
    with pytest.raises(ValueError, match="dst: expected a numeric array"):
        fit([[0.0, 0.0], [1.0, 1.0]], [["a", "b"], ["c", "d"]])


def test_bad_weights_and_method_raise():
    src, dst, _, _ = planted(4, 0)
    with pytest.raises(ValueError, match="weights: expected 4 non-negative"):
        kabsch_2d(src, dst, weights=[1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="weights: expected 4 non-negative"):
        kabsch_2d(src, dst, weights=[1.0, -1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="positive sum"):
        kabsch_2d(src, dst, weights=np.zeros(4))
    with pytest.raises(ValueError, match="weights: expected finite"):
        kabsch_2d(src, dst, weights=[1.0, np.nan, 1.0, 1.0])
    with pytest.raises(ValueError, match="method: expected 'kabsch', 'ransac' or 'lmeds', got 'icp'"):
        fit_rigid(src, dst, method="icp")
    with pytest.raises(ValueError, match="rng: expected int"):
        ransac_2d(np.zeros((60, 2)), np.zeros((60, 2)), max_iterations=10, rng="seed")


@pytest.mark.parametrize("fit", [ransac_2d, lmeds_2d])
def test_bad_search_parameters_raise(fit):
    src, dst, _, _ = planted(60, 1)
    with pytest.raises(ValueError, match="max_iterations: expected >= 1, got 0"):
        fit(src, dst, max_iterations=0)


@pytest.mark.parametrize("threshold", [0.0, -1.0, float("nan"), float("inf")])
def test_ransac_bad_threshold_raises(threshold):
    src, dst, _, _ = planted(10, 1)
    with pytest.raises(ValueError, match="inlier_threshold_m: expected a finite value > 0"):
        ransac_2d(src, dst, inlier_threshold_m=threshold)
