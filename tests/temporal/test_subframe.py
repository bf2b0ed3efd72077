"""fit_subframe: joint pose and sub-frame offset from matched boxes and their velocities."""

from __future__ import annotations

import numpy as np
import pytest

from freealign.geometry import pose_error, se2_inverse, se2_matrix
from freealign.temporal.subframe import fit_subframe


def _planted(seed: int, delta: float, n: int = 8, noise: float = 0.0):
    rng = np.random.default_rng(seed)
    P = rng.uniform(-30, 30, size=(n, 2))
    V = rng.uniform(-10, 10, size=(n, 2))
    T = se2_matrix(5.0, -3.0, 0.6)
    seen = P + V * delta + rng.normal(0, noise, size=(n, 2))
    Ti = se2_inverse(T)
    C = seen @ Ti[:2, :2].T + Ti[:2, 2]
    return P, V, C, T


@pytest.mark.parametrize("delta", [-0.05, 0.0, 0.037])
def test_exact_offset_and_pose_without_noise(delta):
    P, V, C, T = _planted(0, delta)
    fit = fit_subframe(P, V, C, se2_matrix(4.0, -2.0, 0.55), sigma_floor_m=0.1)
    assert fit.delta_s == pytest.approx(delta, abs=1e-9)
    dt, dr = pose_error(fit.transform, T)
    assert dt < 1e-9 and dr < 1e-7
    assert fit.n_used == len(P)


def test_uncertainty_matches_the_spread_of_estimates():
    deltas = [fit_subframe(*_planted(s, 0.03, noise=0.1)[:3], _planted(s, 0.03)[3],
                           sigma_floor_m=0.01) for s in range(200)]
    est = np.array([f.delta_s for f in deltas])
    std = np.median([f.std_s for f in deltas])
    assert abs(est.mean() - 0.03) < 3 * std / np.sqrt(len(est))
    assert 0.7 < est.std() / std < 1.3


def test_rows_without_velocity_and_outliers_are_left_out():
    P, V, C, T = _planted(1, 0.02, n=10)
    V[0] = np.nan
    C[1] += 5.0  # a wrong match
    fit = fit_subframe(P, V, C, T, sigma_floor_m=0.1, outlier_m=1.0)
    assert fit.n_used == 8
    assert fit.delta_s == pytest.approx(0.02, abs=1e-9)


def test_static_or_too_few_pairs_are_unconstrained():
    P, V, C, T = _planted(2, 0.0)
    still = fit_subframe(P, np.zeros_like(V), C, T, sigma_floor_m=0.1)
    assert still.std_s == np.inf and still.delta_s == 0.0
    few = fit_subframe(P[:2], V[:2], C[:2], T, sigma_floor_m=0.1)
    assert few.std_s == np.inf
    np.testing.assert_array_equal(few.transform, T)

