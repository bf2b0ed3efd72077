"""A reported relative pose (GNSS / RTK, or a collaborator's claim) checked against FreeAlign.

The prior is never trusted: :func:`freealign.align` estimates the pose from the boxes alone,
and only then compares the prior with the estimate to say whether the reported localization is
consistent, unreliable, or looks attacked (spoofed).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from freealign._validation import as_finite_array, check_positive
from freealign.geometry import SE2, pose_error

__all__ = ["PriorCheck", "PriorCheckConfig", "as_prior", "check_prior"]


@dataclass(frozen=True, kw_only=True)
class PriorCheckConfig:
    """Thresholds of the verdict on a reported pose.

    Attributes:
        consistent_m, consistent_deg: a prior within both of the estimate is ``consistent``
            (about 3 sigma of GNSS noise).
        attacked_m, attacked_deg: a prior beyond either is ``attacked``; in between it is
            ``unreliable``.
    """

    consistent_m: float = 3.0
    consistent_deg: float = 5.0
    attacked_m: float = 10.0
    attacked_deg: float = 20.0

    def __post_init__(self) -> None:
        for name in ("consistent_m", "consistent_deg", "attacked_m", "attacked_deg"):
            check_positive(name, getattr(self, name))
        if self.attacked_m < self.consistent_m or self.attacked_deg < self.consistent_deg:
            raise ValueError("attacked_m / attacked_deg: expected >= consistent_m / "
                             f"consistent_deg, got {self}")


@dataclass(frozen=True)
class PriorCheck:
    """The verdict on a reported ``T_ego_from_collab``.

    Attributes:
        verdict: ``"consistent"``, ``"unreliable"``, ``"attacked"``, or ``"unverified"`` when
            the alignment was rejected (nothing to compare with).
        translation_error_m: distance between the prior's and the estimate's translations (m);
            NaN when unverified.
        rotation_error_deg: absolute wrapped yaw difference (deg); NaN when unverified.
    """

    verdict: str
    translation_error_m: float
    rotation_error_deg: float


def as_prior(prior: ArrayLike) -> np.ndarray:
    """A reported pose as a ``(3, 3)`` SE(2) matrix (``(3, 3)`` or ``(4, 4)`` accepted)."""
    M = as_finite_array(prior, "prior")
    if M.shape not in ((3, 3), (4, 4)):
        raise ValueError(f"prior: expected a (3, 3) or (4, 4) transform, got shape {M.shape}")
    return SE2.from_matrix(M).as_matrix()


def check_prior(success: bool, estimate: ArrayLike, prior: ArrayLike,
                config: PriorCheckConfig | None = None) -> PriorCheck:
    """Compare a reported pose with FreeAlign's estimate (only meaningful when accepted)."""
    cfg = config if config is not None else PriorCheckConfig()
    P = as_prior(prior)
    if not success:
        return PriorCheck("unverified", float("nan"), float("nan"))
    dt, dr = pose_error(P, np.asarray(estimate, dtype=np.float64))
    if dt <= cfg.consistent_m and dr <= cfg.consistent_deg:
        verdict = "consistent"
    elif dt > cfg.attacked_m or dr > cfg.attacked_deg:
        verdict = "attacked"
    else:
        verdict = "unreliable"
    return PriorCheck(verdict, dt, dr)
