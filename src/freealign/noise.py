"""The centre noise of a detector, estimated from the residuals of alignments.

A true match's centre residual under the fitted transform has, per axis, variance
``2 sigma^2`` (both boxes carry the detector's per-axis noise ``sigma``). ``K`` matched pairs in
2D with a 3-parameter rigid fit leave ``2K - 3`` degrees of freedom, so
``sum(r_i^2) / 2`` estimates ``(2K - 3) sigma^2``. A scaled inverse-chi-square prior of
``prior_weight`` pseudo-degrees of freedom at ``prior_m`` keeps one pair's few residuals from
swinging the estimate: the posterior mean of ``sigma^2`` is
``(w * prior^2 + sum(r^2) / 2) / (w + 2K - 3)``.

:class:`NoiseEstimate` accumulates the same over the accepted alignments of a link (robust: each
residual is capped at the association gate, and an alignment contributes only its inliers).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import as_finite_array, check_positive

__all__ = ["MISS_RATE_STEP", "NOISE_PRIOR_WEIGHT", "MissRateEstimate", "NoiseEstimate",
           "miss_rate_level", "noise_from_residuals"]

NOISE_PRIOR_WEIGHT = 4.0
"""The noise prior's default weight (pseudo-degrees of freedom)."""

MISS_RATE_STEP = 0.05
"""The miss rates a search weighs with are multiples of this (few distinct configurations)."""


def noise_from_residuals(residuals_m: ArrayLike, *, prior_m: float,
                         prior_weight: float = NOISE_PRIOR_WEIGHT,
                         cap_m: float | None = None) -> float:
    """Posterior mean per-axis centre noise ``sigma`` (m) from ``(K,)`` centre residuals (m)
    of one rigid fit's matched pairs, with a prior at ``prior_m`` worth ``prior_weight``
    degrees of freedom; residuals above ``cap_m`` (m) count as ``cap_m``."""
    check_positive("prior_m", prior_m)
    if not (np.isfinite(prior_weight) and prior_weight > 0):
        raise ValueError(f"prior_weight: expected a finite number > 0, got {prior_weight!r}")
    r = as_finite_array(residuals_m, "residuals_m").reshape(-1)
    return noise_from_residuals_checked(r, prior_m=prior_m, prior_weight=prior_weight,
                                        cap_m=cap_m)


def noise_from_residuals_checked(r: NDArray[np.float64], *, prior_m: float,
                                 prior_weight: float = NOISE_PRIOR_WEIGHT,
                                 cap_m: float | None = None
                                 ) -> float:
    """:func:`noise_from_residuals` on inputs already checked (``(K,)`` finite float residuals,
    ``prior_m`` and ``prior_weight`` positive): every judged fit of a search calls it."""
    if cap_m is not None:
        r = np.minimum(np.abs(r), cap_m)
    dof = max(2 * len(r) - 3, 0)
    ss = float((r**2).sum()) / 2.0 if dof else 0.0
    return float(np.sqrt((prior_weight * prior_m**2 + ss) / (prior_weight + dof)))


@dataclass
class NoiseEstimate:
    """The running estimate of one link's centre noise (m) over its accepted alignments.

    Attributes:
        prior_m: the noise assumed before any alignment (m).
        prior_weight: the prior's weight in degrees of freedom.
        sum_squares: accumulated ``sum(r^2) / 2`` of the accepted residuals (m^2); an
            alignment added by :meth:`add_robust` contributes ``dof * sigma^2`` instead.
        dof: accumulated degrees of freedom (``2K - 3`` per alignment).
    """

    prior_m: float = 0.1
    prior_weight: float = NOISE_PRIOR_WEIGHT
    sum_squares: float = 0.0
    dof: float = 0.0

    def __post_init__(self) -> None:
        check_positive("prior_m", self.prior_m)
        check_positive("prior_weight", self.prior_weight)

    def add(self, residuals_m: ArrayLike, cap_m: float | None = None) -> None:
        """Add one accepted alignment's ``(K,)`` inlier centre residuals (m)."""
        r = as_finite_array(residuals_m, "residuals_m").reshape(-1)
        if cap_m is not None:
            r = np.minimum(np.abs(r), cap_m)
        dof = 2 * len(r) - 3
        if dof > 0:
            self.sum_squares += float((r**2).sum()) / 2.0
            self.dof += dof

    def add_robust(self, residuals_m: ArrayLike) -> None:
        """Add one accepted alignment's ``(K,)`` centre residuals (m) through their median:
        the per-axis noise a Rayleigh of scale ``sqrt(2) * sigma`` (both centres noisy) has at
        that median, so that a few wrong associations do not inflate the estimate."""
        r = np.abs(as_finite_array(residuals_m, "residuals_m").reshape(-1))
        dof = 2 * len(r) - 3
        if dof > 0:
            sigma = float(np.median(r)) / (np.sqrt(2.0) * np.sqrt(2.0 * np.log(2.0)))
            self.sum_squares += dof * sigma**2
            self.dof += dof

    @property
    def noise_m(self) -> float:
        """Posterior mean per-axis centre noise (m)."""
        return float(np.sqrt((self.prior_weight * self.prior_m**2 + self.sum_squares)
                             / (self.prior_weight + self.dof)))


@dataclass
class MissRateEstimate:
    """The running estimate of one link's miss rate over its accepted alignments: the share
    of the boxes one agent should have seen (within the visibility radius) that it did not.

    Attributes:
        prior_rate: the rate assumed before any alignment, in (0, 1).
        prior_weight: the prior's weight in pseudo-boxes.
        visible: accumulated boxes that should have been seen.
        missed: accumulated boxes of those that were not.
    """

    prior_rate: float = 0.135
    prior_weight: float = 20.0
    visible: int = 0
    missed: int = 0

    def __post_init__(self) -> None:
        if not (isinstance(self.prior_rate, (int, float)) and 0.0 < self.prior_rate < 1.0):
            raise ValueError(f"prior_rate: expected a number in (0, 1), got {self.prior_rate!r}")
        check_positive("prior_weight", self.prior_weight)

    def add(self, visible: int, missed: int) -> None:
        """Add one accepted alignment's count of boxes that should have been seen
        (``visible``) and of those missed (``missed <= visible``)."""
        if isinstance(visible, bool) or isinstance(missed, bool) or not (
                isinstance(visible, (int, np.integer)) and isinstance(missed, (int, np.integer))
                and 0 <= missed <= visible):
            raise ValueError(f"visible, missed: expected integers 0 <= missed <= visible, got "
                             f"{visible!r}, {missed!r}")
        self.visible += int(visible)
        self.missed += int(missed)

    @property
    def rate(self) -> float:
        """Posterior mean miss rate."""
        return float((self.prior_weight * self.prior_rate + self.missed)
                     / (self.prior_weight + self.visible))


def miss_rate_level(rate: float, prior_rate: float, max_rate: float) -> float:
    """The miss rate to weigh unexplained boxes with, for an estimated ``rate``: rounded down
    to a multiple of :data:`MISS_RATE_STEP`, within ``[prior_rate, max_rate]``."""
    steps = np.floor(min(rate, max_rate) / MISS_RATE_STEP)
    return max(round(float(steps) * MISS_RATE_STEP, 2), prior_rate)
