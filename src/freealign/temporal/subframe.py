"""Sub-frame clock offset: when between two buffered frames the collaborator captured its boxes.

A collaborator's message matched to the ego's buffered frame k was captured at ``t_k + delta``,
not exactly at ``t_k``: in the ego's frame k its objects then sit at ``p_i + v_i * delta``,
where ``p_i`` is the matched ego box and ``v_i`` its ground velocity from the ego's own tracks
(:mod:`freealign.temporal.tracks`). Pose and offset are fitted jointly, by Gauss-Newton on

    R(theta) c_j + t = p_i + v_i * delta      for every matched pair (i, j) with a velocity.

A common translation of all objects is indistinguishable from a pose change, so only velocity
*differences* between the matched objects carry timing information: the standard deviation of
``delta`` is ``sigma / sqrt(sum |v_i - mean v|^2)`` (rotation coupling included, from the
Gauss-Newton normal matrix), infinite when the matched objects stand still or move together.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from freealign._validation import as_per_box
from freealign.geometry import se2_matrix
from freealign.kernel import active as active_kernel
from freealign.kernel import compiled as compiled_kernels
from freealign.kernel import compiled_labels
from freealign.temporal.tracks import associate_checked

__all__ = ["GAUSS_NEWTON_STEPS", "SubframeFit", "fit_subframe", "refine_subframe"]

GAUSS_NEWTON_STEPS = 6
"""Gauss-Newton steps of each sub-frame fit at most (they stop earlier on a step below
1e-10)."""


@dataclass(frozen=True)
class SubframeFit:
    """A joint pose and sub-frame offset fit.

    Attributes:
        delta_s: capture time of the message minus the matched frame's time (s).
        std_s: one standard deviation of ``delta_s`` (s); inf when nothing constrains it.
        transform: ``(3, 3)`` ``T_egoK_from_collab`` with the objects' motion over ``delta_s``
            removed.
        n_used: matched pairs with a velocity that entered the fit.
    """

    delta_s: float
    std_s: float
    transform: NDArray[np.float64]
    n_used: int


def fit_subframe(
    ego_centres: NDArray[np.float64],
    velocities: NDArray[np.float64],
    collab_centres: NDArray[np.float64],
    T_init: NDArray[np.float64],
    *,
    sigma_floor_m: float,
    outlier_m: float = 1.0,
    iterations: int = GAUSS_NEWTON_STEPS,
) -> SubframeFit:
    """Fit ``T_egoK_from_collab`` and the sub-frame offset ``delta`` jointly.

    Args:
        ego_centres: ``(r, 2)`` matched ego box centres in frame k (m).
        velocities: ``(r, 2)`` their ground velocities in frame k's axes (m/s); NaN rows (no
            track) are left out.
        collab_centres: ``(r, 2)`` the matched collaborator centres in its own frame (m).
        T_init: ``(3, 3)`` starting ``T_egoK_from_collab`` (the frame-level estimate).
        sigma_floor_m: lower bound on the per-axis position noise used for ``std_s`` (m).
        outlier_m: while the worst pair's residual exceeds this (m), it is dropped and the
            rest refitted.
        iterations: Gauss-Newton steps per fit.

    Returns:
        :class:`SubframeFit`; with fewer than 3 usable pairs, ``delta_s = 0``, ``std_s = inf``
        and ``T_init``.
    """
    T_init = np.asarray(T_init, dtype=np.float64)
    use = np.isfinite(velocities).all(axis=1)
    P, V, C = ego_centres[use], velocities[use], collab_centres[use]
    unconstrained = SubframeFit(delta_s=0.0, std_s=float("inf"), transform=T_init,
                                n_used=int(use.sum()))
    if len(P) < 3:
        return unconstrained
    params = _start(T_init)
    if active_kernel() == "numba":
        params, n_kept, std = compiled_kernels().subframe_fit(
            params, *(np.ascontiguousarray(a, dtype=np.float64) for a in (P, V, C)), iterations,
            float(outlier_m), float(sigma_floor_m))
        if n_kept < 0:
            return unconstrained
        return _fitted(params, float(std), int(n_kept), T_init)
    keep = np.ones(len(P), dtype=bool)
    while True:
        params = _gauss_newton(params, P[keep], V[keep], C[keep], iterations)
        error = np.where(keep, np.linalg.norm(_residual(params, P, V, C), axis=1), -np.inf)
        if error.max() <= outlier_m:
            break
        keep[int(np.argmax(error))] = False
        if keep.sum() < 3:
            return unconstrained
    r = _residual(params, P, V, C)[keep]
    dof = max(1, 2 * int(keep.sum()) - 4)
    sigma = max(sigma_floor_m, float(np.sqrt((r**2).sum() / dof)))
    std = sigma * _delta_scale(_jacobian(params, V[keep], C[keep]))
    return _fitted(params, std, int(keep.sum()), T_init)


def _start(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """The fit's parameters ``(theta, tx, ty, delta)`` at the pose ``T`` ``(3, 3)`` with no
    offset."""
    return np.array([np.arctan2(T[1, 0], T[0, 0]), T[0, 2], T[1, 2], 0.0])


def _fitted(params: NDArray[np.float64], std: float, n_used: int, T_init: NDArray[np.float64]
            ) -> SubframeFit:
    """The fit of ``params`` ``(theta, tx, ty, delta)`` with offset standard deviation ``std``
    (s) on ``n_used`` pairs; ``T_init`` and no offset where ``std`` is not finite."""
    if not np.isfinite(std):
        return SubframeFit(delta_s=0.0, std_s=float("inf"), transform=T_init, n_used=n_used)
    theta, tx, ty, delta = params
    return SubframeFit(delta_s=float(delta), std_s=std, transform=se2_matrix(tx, ty, theta),
                       n_used=n_used)


def refine_subframe(
    ego_positions: NDArray[np.float64],
    ego_velocities: NDArray[np.float64],
    collab_centres: NDArray[np.float64],
    matches: NDArray[np.int64],
    T_init: NDArray[np.float64],
    *,
    gate_m: float,
    sigma_floor_m: float,
    ego_labels: NDArray[np.int64] | None = None,
    collab_labels: NDArray[np.int64] | None = None,
    max_rounds: int = 4,
) -> tuple[SubframeFit, NDArray[np.int64]]:
    """:func:`fit_subframe`, alternated with re-association under the fitted motion (the
    labels are checked, the float arrays are not: the temporal search passes its own, checked
    when built).

    The matches of a frame-level alignment favour the objects that moved least since the
    matched frame (the others fell outside the association gate), which biases ``delta``
    toward zero. Each round therefore moves every ego box along its velocity by the fitted
    ``delta`` (boxes without a track stay put), associates the collaborator's boxes, mapped by
    the fitted transform, with them again (one to one, within ``gate_m``, labels respected),
    and refits, until the matches stop changing.

    Args:
        ego_positions: ``(N, 2)`` the ego's boxes of the matched frame (m), e.g. smoothed.
        ego_velocities: ``(N, 2)`` their ground velocities (m/s; NaN without a track).
        collab_centres: ``(M, 2)`` the collaborator's centres in its own frame (m).
        matches: ``(K, 2)`` the frame-level matches (ego index, collaborator index).
        T_init: ``(3, 3)`` the frame-level ``T_egoK_from_collab``.
        gate_m: association gate (m).
        sigma_floor_m: see :func:`fit_subframe`.
        ego_labels, collab_labels: optional classes.
        max_rounds: re-association rounds at most.

    Returns:
        The last :class:`SubframeFit` and the matches it used.
    """
    if ego_labels is not None:
        ego_labels = as_per_box(ego_labels, len(ego_positions), "ego_labels", int)
    if collab_labels is not None:
        collab_labels = as_per_box(collab_labels, len(collab_centres), "collab_labels", int)
    if active_kernel() == "numba":
        return _refine_compiled(ego_positions, ego_velocities, collab_centres, matches, T_init,
                                gate_m, sigma_floor_m, ego_labels, collab_labels, max_rounds)
    fit = fit_subframe(ego_positions[matches[:, 0]], ego_velocities[matches[:, 0]],
                       collab_centres[matches[:, 1]], T_init, sigma_floor_m=sigma_floor_m,
                       outlier_m=gate_m)
    moving = np.nan_to_num(ego_velocities)
    for _ in range(max_rounds):
        if not np.isfinite(fit.std_s):
            break
        predicted = ego_positions + moving * fit.delta_s
        T = fit.transform
        mapped = collab_centres @ T[:2, :2].T + T[:2, 2]
        new = associate_checked(predicted, mapped, gate_m, ego_labels, collab_labels)
        if len(new) < 3 or np.array_equal(new, matches):
            break
        refit = fit_subframe(ego_positions[new[:, 0]], ego_velocities[new[:, 0]],
                             collab_centres[new[:, 1]], T, sigma_floor_m=sigma_floor_m,
                             outlier_m=gate_m)
        if not np.isfinite(refit.std_s):
            break  # the new matches constrain nothing: keep the last constrained fit
        fit, matches = refit, new
    return fit, matches


def _refine_compiled(positions: NDArray[np.float64], velocities: NDArray[np.float64],
                     collab: NDArray[np.float64], matches: NDArray[np.int64],
                     T_init: NDArray[np.float64], gate_m: float, sigma_floor_m: float,
                     ego_labels: NDArray[np.int64] | None,
                     collab_labels: NDArray[np.int64] | None, max_rounds: int
                     ) -> tuple[SubframeFit, NDArray[np.int64]]:
    """:func:`refine_subframe` in one call of the compiled kernel
    (:func:`freealign._numba.subframe_refine`)."""
    T_init = np.asarray(T_init, dtype=np.float64)
    params, n_used, std, matches = compiled_kernels().subframe_refine(
        *(np.ascontiguousarray(a, dtype=np.float64) for a in (positions, velocities, collab)),
        np.ascontiguousarray(matches, dtype=np.int64), _start(T_init), float(gate_m),
        float(sigma_floor_m), *compiled_labels(ego_labels, collab_labels), int(max_rounds),
        GAUSS_NEWTON_STEPS)
    return _fitted(params, float(std), int(n_used), T_init), matches


def _delta_scale(J: NDArray[np.float64]) -> float:
    """``sqrt([(J^T J)^-1]_delta)`` for the ``(2r, 4)`` Jacobian; inf when singular."""
    normal = J.T @ J
    if np.linalg.cond(normal) > 1e12:
        return float("inf")
    return float(np.sqrt(np.linalg.inv(normal)[3, 3]))


def _residual(params: NDArray, P: NDArray, V: NDArray, C: NDArray) -> NDArray[np.float64]:
    theta, tx, ty, delta = params
    c, s = np.cos(theta), np.sin(theta)
    moved = C @ np.array([[c, -s], [s, c]]).T + (tx, ty)
    return moved - P - V * delta


def _jacobian(params: NDArray, V: NDArray, C: NDArray) -> NDArray[np.float64]:
    """``(2r, 4)`` derivative of the stacked residual (x rows, then y rows per pair)."""
    theta = params[0]
    c, s = np.cos(theta), np.sin(theta)
    r = len(C)
    J = np.zeros((r, 2, 4))
    J[:, 0, 0] = -s * C[:, 0] - c * C[:, 1]
    J[:, 1, 0] = c * C[:, 0] - s * C[:, 1]
    J[:, 0, 1] = 1.0
    J[:, 1, 2] = 1.0
    J[:, :, 3] = -V
    return J.reshape(2 * r, 4)


def _gauss_newton(params: NDArray, P: NDArray, V: NDArray, C: NDArray, iterations: int
                  ) -> NDArray[np.float64]:
    """The reference's Gauss-Newton steps (:func:`freealign._numba.subframe_fit` repeats them
    with the outlier loop)."""
    params = params.copy()
    for _ in range(iterations):
        res = _residual(params, P, V, C).reshape(-1)
        A = _jacobian(params, V, C)
        step, *_ = np.linalg.lstsq(A, -res, rcond=None)
        params += step
        if np.abs(step).max() < 1e-10:
            break
    return params
