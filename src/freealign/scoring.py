"""Batched evidence for K candidate alignments at once: fit, re-associate, log-likelihood ratio.

One form serves both the search (hundreds of MASS candidates ranked in one numpy pass) and the
final decision (a batch of one), so the two can never disagree.

A set of correspondences is a ``partner`` array ``(K, n)``: the collaborator index matched to
each ego node, -1 where none.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from freealign._segments import first_per_group
from freealign.acceptance import (
    AcceptanceConfig,
    match_llr_constants,
    match_log_likelihood_ratio,
    unexplained_log_likelihood_ratio,
)
from freealign.graph import SalientGraph, half_turn_distance, wrap_half_turn
from freealign.kernel import active as active_kernel
from freealign.kernel import compiled as compiled_kernels

__all__ = ["PairTables", "Scored", "association_limits", "evidence_constants",
           "matches_from_partner", "partner_from_matches"]


def partner_from_matches(matches: NDArray[np.int64], n: int) -> NDArray[np.int64]:
    """``(r, 2)`` matches -> ``(1, n)`` partner array."""
    partner = np.full((1, n), -1, dtype=np.int64)
    partner[0, matches[:, 0]] = matches[:, 1]
    return partner


def matches_from_partner(partner: NDArray[np.int64]) -> NDArray[np.int64]:
    """``(n,)`` partner array -> ``(r, 2)`` matches, ego index ascending."""
    rows = np.flatnonzero(partner >= 0)
    return np.stack([rows, partner[rows]], axis=1).astype(np.int64)


def association_limits(gate_m: float, heading_tolerance_rad: float | None
                       ) -> tuple[float, float, bool]:
    """The scalar arguments of the compiled association (:meth:`PairTables.associate`): the
    squared gate (m^2), the heading limit (twice the tolerance, rad; 0 without headings) and
    whether headings are tested."""
    use_heading = heading_tolerance_rad is not None
    return (float(gate_m**2), float(2 * heading_tolerance_rad) if use_heading else 0.0,
            use_heading)


def evidence_constants(gate_m: float, noise_m: float, acceptance: AcceptanceConfig) -> tuple:
    """The scalar arguments of the compiled evidence (:meth:`PairTables.log_likelihood_ratio`):
    :func:`~freealign.acceptance.match_llr_constants` as an array, the heading outlier rate,
    the per-pair floor (nats), the squared visibility radius (m^2) and one unexplained box's
    evidence (nats)."""
    return (np.array(match_llr_constants(gate_m, noise_m, acceptance)),
            float(acceptance.heading_outlier_rate), float(acceptance.min_match_llr),
            float(acceptance.visibility_radius_m**2),
            float(unexplained_log_likelihood_ratio(1, acceptance)))


@dataclass(frozen=True)
class Scored:
    """K candidate alignments and their evidence.

    Attributes:
        transforms: ``(K, 3, 3)`` ``T_ego_from_collab``.
        partner: ``(K, n)`` the correspondences re-associated under each transform.
        log_likelihood_ratio: ``(K,)`` evidence (nats) of each transform with those
            correspondences (:meth:`PairTables.log_likelihood_ratio`).
    """

    transforms: NDArray[np.float64]
    partner: NDArray[np.int64]
    log_likelihood_ratio: NDArray[np.float64]


class PairTables:
    """Per node-pair tables of one (ego, collaborator) pair, and the batched operations on them.

    Args:
        ga, gb: the two graphs (n and m nodes).
        node_ok: ``(n, m)`` pairs allowed to match.
        gate_m: association gate (m).
        noise_m: the centre noise ``sigma`` in use (m).
        heading_tolerance_deg: association heading tolerance (deg, modulo 180) for reliable
            headings, or None.
        acceptance: noise models of the evidence.
        like: tables of the same two graphs (at other settings) whose per node-pair arrays
            (reliable pairs, yaw and size differences) are taken instead of computed again.

    Raises:
        ValueError: ``like`` is the tables of other graphs.
    """

    def __init__(self, ga: SalientGraph, gb: SalientGraph, node_ok: NDArray[np.bool_], *,
                 gate_m: float, noise_m: float, heading_tolerance_deg: float | None,
                 acceptance: AcceptanceConfig, like: PairTables | None = None):
        self.ga, self.gb, self.node_ok = ga, gb, node_ok
        self.gate_m = gate_m
        self.noise_m = noise_m
        self.heading_tol = (None if heading_tolerance_deg is None
                            else np.radians(heading_tolerance_deg))
        self.acceptance = acceptance
        if like is not None:
            if like.ga is not ga or like.gb is not gb:
                raise ValueError("like: expected the tables of the same two graphs")
            self.pair_reliable, self.yaw_diff = like.pair_reliable, like.yaw_diff
            self.size_diff = like.size_diff
            return
        self.pair_reliable = ga.heading_reliable[:, None] & gb.heading_reliable[None, :]
        if active_kernel() == "numba":
            self.yaw_diff = compiled_kernels().yaw_differences(
                np.ascontiguousarray(ga.boxes[:, 6]), np.ascontiguousarray(gb.boxes[:, 6]))
        else:
            self.yaw_diff = wrap_half_turn(ga.boxes[:, 6][:, None] - gb.boxes[:, 6][None, :])
        d = np.abs(ga.boxes[:, None, 3:6] - gb.boxes[None, :, 3:6])
        self.size_diff = d[..., 0] + d[..., 1] + d[..., 2]  # numpy's order of .sum(axis=2)

    def score(self, partner: NDArray[np.int64]) -> Scored:
        """Fit each correspondence set ``(K, n)`` (:meth:`transforms`), re-associate under the
        fit (:meth:`associate`) and weigh the evidence (:meth:`log_likelihood_ratio`)."""
        if active_kernel() == "numba" and self.ga.n_nodes and self.gb.n_nodes:
            return Scored(*compiled_kernels().score_partners(
                self.ga.centres, self.gb.centres, np.ascontiguousarray(partner, dtype=np.int64),
                *self.score_arguments))
        return self.score_transforms(self.transforms(partner))

    def score_transforms(self, T: NDArray[np.float64]) -> Scored:
        """Re-associate under each of ``T`` ``(K, 3, 3)`` and weigh the evidence."""
        if active_kernel() == "numba" and self.ga.n_nodes and self.gb.n_nodes:
            T = np.ascontiguousarray(T, dtype=np.float64)
            return Scored(T, *compiled_kernels().score_transforms(
                self.ga.centres, self.gb.centres, T, *self.score_arguments))
        partner = self.associate(T)
        return Scored(T, partner, self.log_likelihood_ratio(T, partner))

    @cached_property
    def score_arguments(self) -> tuple:
        """The arguments of the compiled :meth:`score` and :meth:`score_transforms` after the
        centres and the partners or transforms: :attr:`association_arguments`, the size
        differences and the evidence constants."""
        return (*self.association_arguments, self.size_diff, *self._evidence_constants)

    @cached_property
    def association_arguments(self) -> tuple:
        """The table and scalar arguments of the compiled :meth:`associate` after ``theta``."""
        return (self.node_ok, self.pair_reliable, self.yaw_diff,
                *association_limits(self.gate_m, self.heading_tol))

    def transforms(self, partner: NDArray[np.int64]) -> NDArray[np.float64]:
        """``(K, 3, 3)`` least-squares rigid ``T_ego_from_collab`` of each correspondence set
        (identity where a set has fewer than 2 pairs)."""
        if active_kernel() == "numba":
            return compiled_kernels().rigid_transforms(
                self.ga.centres, self.gb.centres, np.ascontiguousarray(partner, dtype=np.int64))
        w = (partner >= 0).astype(np.float64)
        total = w.sum(axis=1)
        safe = np.maximum(total, 1.0)
        src = self.gb.centres[np.maximum(partner, 0)]
        ax, ay = src[:, :, 0], src[:, :, 1]
        bx, by = self.ga.centres[None, :, 0], self.ga.centres[None, :, 1]
        ca_x, ca_y = (w * ax).sum(axis=1) / safe, (w * ay).sum(axis=1) / safe
        cb_x, cb_y = (w * bx).sum(axis=1) / safe, (w * by).sum(axis=1) / safe
        ax, ay = (ax - ca_x[:, None]) * w, (ay - ca_y[:, None]) * w
        bx, by = bx - cb_x[:, None], by - cb_y[:, None]
        cross = (ax * by - ay * bx).sum(axis=1)
        dot = (ax * bx + ay * by).sum(axis=1)
        # closed-form 2D Kabsch: the angle maximising sum of b . R a
        theta = np.arctan2(cross, dot)
        theta = np.where(total >= 2, theta, 0.0)
        c, s = np.cos(theta), np.sin(theta)
        T = np.zeros((len(partner), 3, 3))
        T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
        T[:, 2, 2] = 1.0
        ok = total >= 2
        T[:, 0, 2] = np.where(ok, cb_x - (c * ca_x - s * ca_y), 0.0)
        T[:, 1, 2] = np.where(ok, cb_y - (s * ca_x + c * ca_y), 0.0)
        return T

    def _moved(self, T: NDArray) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """x and y ``(K, m)`` of the collaborator centres in the ego frame under each T."""
        c, s = T[:, 0, 0][:, None], T[:, 1, 0][:, None]
        bx, by = self.gb.centres[:, 0][None], self.gb.centres[:, 1][None]
        return c * bx - s * by + T[:, 0, 2][:, None], s * bx + c * by + T[:, 1, 2][:, None]

    def associate(self, T: NDArray) -> NDArray[np.int64]:
        """``(K, n)`` partners under each transform: mutual nearest neighbours within the gate,
        compatible nodes, headings agreeing within twice the tolerance."""
        n, m = self.ga.n_nodes, self.gb.n_nodes
        partner = np.full((len(T), n), -1, dtype=np.int64)
        if n == 0 or m == 0:
            return partner
        if active_kernel() == "numba":
            theta = wrap_half_turn(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
            return compiled_kernels().associate(
                self.ga.centres, self.gb.centres, np.ascontiguousarray(T, dtype=np.float64),
                theta, *self.association_arguments)
        mx, my = self._moved(T)
        dx = self.ga.centres[None, :, None, 0] - mx[:, None, :]
        dy = self.ga.centres[None, :, None, 1] - my[:, None, :]
        d2 = dx * dx + dy * dy
        k, u, v = np.nonzero(d2 <= self.gate_m**2)
        keep = self.node_ok[u, v]
        if self.heading_tol is not None:
            theta = wrap_half_turn(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
            residual = half_turn_distance(self.yaw_diff[u, v], theta[k])
            keep &= ~self.pair_reliable[u, v] | (residual <= 2 * self.heading_tol)
        k, u, v = k[keep], u[keep], v[keep]
        dist = d2[k, u, v]
        best_for_u = first_per_group(k * n + u, dist, v)
        best_for_v = first_per_group(k * m + v, dist, u)
        mutual = np.intersect1d(best_for_u, best_for_v, assume_unique=True)
        partner[k[mutual], u[mutual]] = v[mutual]
        return partner

    def visible(self, T: NDArray) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
        """The boxes each agent should have seen under each ``(K, 3, 3)`` ``T``: ``(K, n)`` the
        ego's within the visibility radius of the collaborator's origin, ``(K, m)`` the
        collaborator's within that of the ego's (the boxes :meth:`n_unexplained` counts when
        they are unmatched)."""
        radius2 = self.acceptance.visibility_radius_m**2
        mx, my = self._moved(T)
        return (((self.ga.centres[None] - T[:, None, :2, 2]) ** 2).sum(axis=2) < radius2,
                mx * mx + my * my < radius2)

    def n_visible(self, T: NDArray) -> int:
        """The boxes of either agent that should have been seen under one ``(3, 3)`` ``T``
        (:meth:`visible`, both agents' counts summed)."""
        if active_kernel() == "numba":
            return int(compiled_kernels().visible_count(
                self.ga.centres, self.gb.centres, np.ascontiguousarray(T, dtype=np.float64),
                float(self.acceptance.visibility_radius_m**2)))
        ego, collab = self.visible(T[None])
        return int(ego.sum() + collab.sum())

    def n_unexplained(self, T: NDArray, partner: NDArray[np.int64]) -> NDArray[np.int64]:
        """``(K,)`` unmatched boxes within the visibility radius of the other agent's origin."""
        if active_kernel() == "numba":
            return compiled_kernels().unexplained_counts(
                self.ga.centres, self.gb.centres, np.ascontiguousarray(T, dtype=np.float64),
                np.ascontiguousarray(partner, dtype=np.int64),
                float(self.acceptance.visibility_radius_m**2))
        near_a, near_b = self.visible(T)
        matched_b = np.zeros_like(near_b)
        k, u = np.nonzero(partner >= 0)
        matched_b[k, partner[k, u]] = True
        return ((near_a & (partner < 0)).sum(axis=1)
                + (near_b & ~matched_b).sum(axis=1)).astype(np.int64)

    @cached_property
    def _evidence_constants(self) -> tuple:
        """The scalar arguments of the compiled :meth:`log_likelihood_ratio`."""
        return evidence_constants(self.gate_m, self.noise_m, self.acceptance)

    def log_likelihood_ratio(self, T: NDArray, partner: NDArray[np.int64]
                             ) -> NDArray[np.float64]:
        """``(K,)`` evidence (nats) that each alignment is right rather than a coincidence:
        the matched pairs (position, heading, size) and the unexplained boxes."""
        if active_kernel() == "numba":
            theta = wrap_half_turn(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
            return compiled_kernels().evidence_totals(
                self.ga.centres, self.gb.centres, np.ascontiguousarray(T, dtype=np.float64),
                theta, np.ascontiguousarray(partner, dtype=np.int64), self.yaw_diff,
                self.size_diff, self.pair_reliable,
                *self._evidence_constants)
        k, u = np.nonzero(partner >= 0)
        v = partner[k, u]
        c, s = T[k, 0, 0], T[k, 1, 0]
        bx, by = self.gb.centres[v, 0], self.gb.centres[v, 1]
        rx = self.ga.centres[u, 0] - (c * bx - s * by + T[k, 0, 2])
        ry = self.ga.centres[u, 1] - (s * bx + c * by + T[k, 1, 2])
        residual = np.sqrt(rx * rx + ry * ry)
        theta = wrap_half_turn(np.arctan2(T[k, 1, 0], T[k, 0, 0]))
        heading = half_turn_distance(self.yaw_diff[u, v], theta)
        heading = np.where(self.pair_reliable[u, v], heading, np.nan)
        size = self.size_diff[u, v]
        per_pair = match_log_likelihood_ratio(residual, heading, size, self.gate_m,
                                              self.noise_m, self.acceptance)
        total = np.bincount(k, weights=per_pair, minlength=len(T))
        unexplained = self.n_unexplained(T, partner)
        return total + unexplained_log_likelihood_ratio(unexplained, self.acceptance)
