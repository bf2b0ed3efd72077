"""Strictly rigid SE(2) fits on matched 2D points: weighted Kabsch, RANSAC and LMedS.

Every fit returns ``T_dst_from_src`` as a ``(3, 3)`` matrix with a proper rotation (det = +1):
no scale, no reflection.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._rng import as_generator
from freealign._validation import as_finite_array

__all__ = ["FitMethod", "RigidFit", "fit_covariance", "fit_rigid", "kabsch_2d", "lmeds_2d",
           "ransac_2d"]

FitMethod = Literal["kabsch", "ransac", "lmeds"]


@dataclass(frozen=True)
class RigidFit:
    """A rigid fit.

    Attributes:
        transform: ``(3, 3)`` ``T_dst_from_src``.
        inliers: ``(N,)`` bool, the points the final fit used.
        rmse_m: root mean square residual over the inliers (m); lower is better.
    """

    transform: NDArray[np.float64]
    inliers: NDArray[np.bool_]
    rmse_m: float


def _check_points(src: ArrayLike, dst: ArrayLike) -> tuple[NDArray, NDArray]:
    a = as_finite_array(src, "src")
    b = as_finite_array(dst, "dst")
    if a.ndim != 2 or a.shape[1] != 2 or a.shape != b.shape:
        raise ValueError(f"src, dst: expected two (N, 2) arrays, got {a.shape} and {b.shape}")
    if len(a) < 2:
        raise ValueError(f"src, dst: a rigid fit needs at least 2 points, got {len(a)}")
    return a, b


def _kabsch(a: NDArray, b: NDArray, w: NDArray) -> NDArray[np.float64]:
    w = w / w.sum()
    ca, cb = w @ a, w @ b
    H = (a - ca).T @ ((b - cb) * w[:, None])
    # closed form in 2D: the rotation angle maximising trace(R^T H^T)
    theta = np.arctan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])
    c, s = np.cos(theta), np.sin(theta)
    R = np.array([[c, -s], [s, c]])
    T = np.eye(3)
    T[:2, :2] = R
    T[:2, 2] = cb - R @ ca
    return T


def _residuals(T: NDArray, a: NDArray, b: NDArray) -> NDArray[np.float64]:
    return np.linalg.norm(a @ T[:2, :2].T + T[:2, 2] - b, axis=1)


def kabsch_2d(src: ArrayLike, dst: ArrayLike, weights: ArrayLike | None = None) -> RigidFit:
    """Weighted least-squares rigid fit of ``(N, 2)`` ``src`` onto ``dst`` (N >= 2).

    Raises:
        ValueError: shapes differ, fewer than 2 points, or weights not positive.
    """
    a, b = _check_points(src, dst)
    w = np.ones(len(a)) if weights is None else as_finite_array(weights, "weights").reshape(-1)
    if w.shape != (len(a),) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError(f"weights: expected {len(a)} non-negative values with a positive sum")
    return _kabsch_fit(a, b, w)


def _kabsch_fit(a: NDArray, b: NDArray, w: NDArray) -> RigidFit:
    T = _kabsch(a, b, w)
    r2 = np.sum((a @ T[:2, :2].T + T[:2, 2] - b) ** 2, axis=1)
    return RigidFit(T, np.ones(len(a), dtype=bool), float(np.sqrt(np.dot(w, r2) / w.sum())))


def ransac_2d(
    src: ArrayLike, dst: ArrayLike, *, inlier_threshold_m: float = 0.5,
    max_iterations: int = 200, rng: int | np.random.Generator | None = 0,
) -> RigidFit:
    """RANSAC over minimal 2-point samples (all pairs when fewer than ``max_iterations``),
    best consensus then Kabsch refit on its inliers; ties go to the lower inlier RMSE."""
    a, b = _check_points(src, dst)
    if not np.isfinite(inlier_threshold_m) or inlier_threshold_m <= 0:
        raise ValueError(f"inlier_threshold_m: expected a finite value > 0 (m), got "
                         f"{inlier_threshold_m}")
    n = len(a)
    pairs = _sample_pairs(n, max_iterations, rng)
    Ts = _pair_transforms(a, b, pairs)
    res = np.linalg.norm(np.einsum("kij,nj->kni", Ts[:, :2, :2], a) + Ts[:, None, :2, 2] - b,
                         axis=2)
    inl = res <= inlier_threshold_m
    count = inl.sum(axis=1)
    sq = np.where(inl, res**2, 0).sum(axis=1) / np.maximum(count, 1)
    best = np.lexsort((sq, -count))[0]
    mask = inl[best]
    if mask.sum() < 2:
        mask = np.zeros(n, dtype=bool)
        mask[pairs[best]] = True
    T = _kabsch(a[mask], b[mask], np.ones(int(mask.sum())))
    mask = _residuals(T, a, b) <= inlier_threshold_m
    if mask.sum() >= 2:
        T = _kabsch(a[mask], b[mask], np.ones(int(mask.sum())))
    r = _residuals(T, a, b)
    used = mask if mask.sum() >= 2 else np.ones(n, dtype=bool)
    return RigidFit(T, used, float(np.sqrt(np.mean(r[used] ** 2))))


def lmeds_2d(
    src: ArrayLike, dst: ArrayLike, *, max_iterations: int = 200,
    rng: int | np.random.Generator | None = 0,
) -> RigidFit:
    """Least median of squares over minimal 2-point samples, then Kabsch on the points within
    2.5 robust standard deviations (Rousseeuw's rule)."""
    a, b = _check_points(src, dst)
    n = len(a)
    pairs = _sample_pairs(n, max_iterations, rng)
    Ts = _pair_transforms(a, b, pairs)
    res = np.linalg.norm(np.einsum("kij,nj->kni", Ts[:, :2, :2], a) + Ts[:, None, :2, 2] - b,
                         axis=2)
    med = np.median(res**2, axis=1)
    best = int(np.argmin(med))
    sigma = 1.4826 * (1 + 5.0 / max(n - 2, 1)) * np.sqrt(med[best])
    mask = res[best] <= max(2.5 * sigma, 1e-9)
    if mask.sum() < 2:
        mask = np.zeros(n, dtype=bool)
        mask[pairs[best]] = True
    T = _kabsch(a[mask], b[mask], np.ones(int(mask.sum())))
    r = _residuals(T, a, b)
    return RigidFit(T, mask, float(np.sqrt(np.mean(r[mask] ** 2))))


def fit_rigid(
    src: ArrayLike, dst: ArrayLike, *, method: FitMethod = "kabsch",
    inlier_threshold_m: float = 0.5, rng: int | np.random.Generator | None = 0,
    check_inputs: bool = True,
) -> RigidFit:
    """Dispatch to :func:`kabsch_2d`, :func:`ransac_2d` or :func:`lmeds_2d`.

    ``check_inputs=False`` skips validation for callers that pass float64 ``(N, 2)`` arrays
    they built themselves (a hot path inside :func:`freealign.align`); the result is the same.
    """
    if method == "kabsch":
        if check_inputs:
            return kabsch_2d(src, dst)
        return _kabsch_fit(src, dst, np.ones(len(src)))
    if method == "ransac":
        return ransac_2d(src, dst, inlier_threshold_m=inlier_threshold_m, rng=rng)
    if method == "lmeds":
        return lmeds_2d(src, dst, rng=rng)
    raise ValueError(f"method: expected 'kabsch', 'ransac' or 'lmeds', got {method!r}")


def fit_covariance(src: ArrayLike, transform: ArrayLike, noise_m: float) -> NDArray[np.float64]:
    """Covariance ``(3, 3)`` of the parameters ``(x [m], y [m], yaw [rad])`` of a rigid
    least-squares fit ``T_dst_from_src`` (:func:`kabsch_2d`, unit weights) over ``(K, 2)``
    ``src`` points (m, K >= 2), when each src and dst point carries independent Gaussian noise
    of per-axis standard deviation ``noise_m`` (m).

    The inverse of the Gauss-Newton information matrix at ``transform`` ``(3, 3)``: the
    residual ``r_i = R src_i + t - dst_i`` has per-axis variance ``2 noise_m^2`` (the dst
    noise plus the rotated src noise) and Jacobian ``A_i = [I_2 | perp(R src_i)]`` with
    respect to ``(x, y, yaw)`` (``perp(v) = (-v_y, v_x)``), so the information is
    ``sum_i A_i^T A_i / (2 noise_m^2)``. ``x, y`` are the translation of ``transform`` and
    ``yaw`` its rotation about the dst frame's origin: the yaw error moves the translation of
    distant points, which the off-diagonal terms carry. First order in the noise; exact for
    the translation when the rotation is known.

    Raises:
        ValueError: fewer than 2 points, points all at one place (the yaw is unobservable),
            a bad transform or a noise that is not a finite positive number.
    """
    P = as_finite_array(src, "src")
    if P.ndim != 2 or P.shape[1] != 2 or len(P) < 2:
        raise ValueError(f"src: expected (K, 2) points with K >= 2, got shape {P.shape}")
    T = as_finite_array(transform, "transform")
    if T.shape != (3, 3):
        raise ValueError(f"transform: expected a (3, 3) SE(2) matrix, got shape {T.shape}")
    if not (np.isfinite(noise_m) and noise_m > 0):
        raise ValueError(f"noise_m: expected a finite number > 0 (m), got {noise_m!r}")
    moved = P @ T[:2, :2].T
    A = np.zeros((len(P), 2, 3))
    A[:, 0, 0] = A[:, 1, 1] = 1.0
    A[:, 0, 2], A[:, 1, 2] = -moved[:, 1], moved[:, 0]
    information = np.einsum("kij,kil->jl", A, A) / (2.0 * noise_m**2)
    spread = float(((moved - moved.mean(axis=0)) ** 2).sum())
    if spread <= 1e-12 * max(1.0, float((moved**2).sum())):
        raise ValueError("src: the points all lie at one place; the yaw of the fit is "
                         "unobservable")
    return np.linalg.inv(information)


def _sample_pairs(n: int, max_iterations: int, rng) -> NDArray[np.int64]:
    if max_iterations < 1:
        raise ValueError(f"max_iterations: expected >= 1, got {max_iterations}")
    if n * (n - 1) // 2 <= max_iterations:
        i, j = np.triu_indices(n, 1)
        return np.stack([i, j], axis=1)
    gen = as_generator(rng)
    i = gen.integers(0, n, size=max_iterations)
    j = (i + gen.integers(1, n, size=max_iterations)) % n
    return np.stack([i, j], axis=1)


def _pair_transforms(a: NDArray, b: NDArray, pairs: NDArray) -> NDArray[np.float64]:
    """``(K, 3, 3)`` exact rigid transforms mapping each point pair of a onto b's."""
    da = a[pairs[:, 1]] - a[pairs[:, 0]]
    db = b[pairs[:, 1]] - b[pairs[:, 0]]
    theta = np.arctan2(db[:, 1], db[:, 0]) - np.arctan2(da[:, 1], da[:, 0])
    c, s = np.cos(theta), np.sin(theta)
    T = np.zeros((len(pairs), 3, 3))
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, 2, 2] = 1.0
    mid_a = (a[pairs[:, 0]] + a[pairs[:, 1]]) / 2
    mid_b = (b[pairs[:, 0]] + b[pairs[:, 1]]) / 2
    T[:, :2, 2] = mid_b - np.einsum("kij,kj->ki", T[:, :2, :2], mid_a)
    return T
