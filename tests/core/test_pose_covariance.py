"""The covariance of a rigid fit (freealign.pose.fit_covariance): by hand, and against the
spread of fits on planted noise."""

from __future__ import annotations

import numpy as np
import pytest

from freealign.geometry import se2_matrix, transform_points, wrap_angle
from freealign.pose import fit_covariance, kabsch_2d


def test_two_points_about_the_origin_by_hand():
    # src (-d, 0), (d, 0), identity: A_1 = [[1, 0, 0], [0, 1, -d]], A_2 = [[1, 0, 0], [0, 1, d]],
    # sum A^T A = diag(2, 2, 2 d^2), over 2 sigma^2: covariance diag(s^2, s^2, s^2 / d^2)
    d, s = 5.0, 0.2
    cov = fit_covariance([[-d, 0.0], [d, 0.0]], np.eye(3), s)
    assert np.allclose(cov, np.diag([s**2, s**2, s**2 / d**2]))


def test_two_points_far_from_the_origin_couple_y_and_yaw():
    # src (L - d, 0), (L + d, 0): information [[2, 0, 0], [0, 2, 2L], [0, 2L, 2(L^2 + d^2)]]
    # / (2 s^2); its inverse has var(y) = s^2 (L^2 + d^2) / d^2, cov(y, yaw) = -s^2 L / d^2
    L, d, s = 30.0, 2.0, 0.1
    cov = fit_covariance([[L - d, 0.0], [L + d, 0.0]], np.eye(3), s)
    want = np.array([[s**2, 0.0, 0.0],
                     [0.0, s**2 * (L**2 + d**2) / d**2, -s**2 * L / d**2],
                     [0.0, -s**2 * L / d**2, s**2 / d**2]])
    assert np.allclose(cov, want)
    # the rotation of the transform turns the lever arm: the same points under a 90 deg turn
    # lie along +y, so x (not y) couples with the yaw
    turned = fit_covariance([[L - d, 0.0], [L + d, 0.0]], se2_matrix(0.0, 0.0, np.pi / 2), s)
    assert turned[0, 2] == pytest.approx(s**2 * L / d**2)
    assert turned[1, 2] == pytest.approx(0.0, abs=1e-12)


def test_the_predicted_covariance_matches_the_spread_of_2000_planted_fits():
    rng = np.random.default_rng(11)
    sigma = 0.2
    src = rng.uniform(-30.0, 30.0, size=(12, 2)) + [20.0, -5.0]
    T = se2_matrix(12.0, -4.0, np.radians(35.0))
    dst = transform_points(T, src)
    predicted = fit_covariance(src, T, sigma)
    errors = []
    for _ in range(2000):
        fit = kabsch_2d(src + rng.normal(0.0, sigma, src.shape),
                        dst + rng.normal(0.0, sigma, dst.shape))
        E = fit.transform
        errors.append([E[0, 2] - T[0, 2], E[1, 2] - T[1, 2],
                       wrap_angle(np.arctan2(E[1, 0], E[0, 0]) - np.radians(35.0))])
    errors = np.array(errors)
    # Mahalanobis^2 under the prediction is chi-square with 3 dof: mean 3, sd of the mean of
    # 2000 draws sqrt(6 / 2000) = 0.055
    m2 = np.einsum("ki,ij,kj->k", errors, np.linalg.inv(predicted), errors)
    assert m2.mean() == pytest.approx(3.0, abs=0.2)
    # the empirical covariance, whitened by the predicted one, is the identity (each variance
    # within 15 %: its sampling sd is sqrt(2 / 2000) = 3 %)
    Lc = np.linalg.cholesky(predicted)
    W = np.linalg.solve(Lc, np.linalg.solve(Lc, np.cov(errors.T)).T)
    assert np.all(np.abs(np.linalg.eigvalsh(W) - 1.0) < 0.15), np.linalg.eigvalsh(W)
    # a covariance off by a factor of two would fail the same test
    assert abs(np.einsum("ki,ij,kj->k", errors, np.linalg.inv(2 * predicted), errors).mean()
               - 3.0) > 1.0


def test_bad_input_raises_naming_the_argument():
    with pytest.raises(ValueError, match="^src: "):
        fit_covariance([[1.0, 2.0]], np.eye(3), 0.1)
    with pytest.raises(ValueError, match="^src: the points all lie at one place"):
        fit_covariance([[1.0, 2.0], [1.0, 2.0]], np.eye(3), 0.1)
    with pytest.raises(ValueError, match="^transform: "):
        fit_covariance([[0.0, 0.0], [1.0, 0.0]], np.eye(4), 0.1)
    for noise in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="^noise_m: "):
            fit_covariance([[0.0, 0.0], [1.0, 0.0]], np.eye(3), noise)
