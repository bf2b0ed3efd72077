"""Acceptance: the safety gate between a found alignment and a caller who will fuse with it.

The search always finds *something*; this module decides whether it may be trusted. Evidence,
computed under the estimated transform after re-association:

* ``n_matches``: size of the associated common subgraph;
* ``rmse_m``: inlier root mean square residual of the matched centres;
* ``noise_m``: the centre noise ``sigma`` (m) the evidence was weighed with;
* ``heading_residual_deg``: median wrapped (mod 180 deg) heading disagreement of matched boxes
  whose headings are reliable;
* ``log_likelihood_ratio``: the sum over matched pairs of log p(pair | same object) /
  p(pair | chance coincidence) from the position residual, the heading residual and the size
  difference (nats, higher is better), each term clipped below at ``min_match_llr``;
* ``n_unexplained``: boxes within ``visibility_radius_m`` of the *other* agent that it did not
  detect; a right alignment leaves few (occlusion, misses), a wrong one places the other agent's
  whole scene where it sees nothing. Each adds log(miss_rate_true / miss_rate_chance) nats to
  ``log_likelihood_ratio``;
* ``margin``: ``log_likelihood_ratio`` minus that of the best hypothesis whose transform is
  *different* (an ambiguous layout, e.g. a repeated pattern or a mirror image, has a small margin).
* ``decoy_log_likelihood_ratio`` and ``decoy_scale_nats``: what the same search finds on a
  *decoy* of the pair, the collaborator's view mirrored (``y -> -y``, ``yaw -> -yaw``).
  Mirroring keeps every distance between the collaborator's boxes, so the decoy offers the
  search as much structure as the real view (a parking lot stays a parking lot), but no rigid
  transform maps a mirrored layout onto the true one: what the search finds there is what this
  pair's layouts offer by coincidence. ``decoy_log_likelihood_ratio`` is the best evidence it
  finds, ``decoy_scale_nats`` the spread of the tail it comes from (from the spacings of the
  best few distinct decoy candidates, ``beta = mean(j * (d_j - d_{j+1}))``, the estimator of an
  exponential tail's scale; at least ``min_decoy_scale_nats``, which also stands in when the decoy
  has fewer than three distinct candidates). When a pair shares no object,
  the real best and the decoy's best are two draws from one tail, so their difference over the
  scale is about logistic: the decoy test accepts when
  ``(log_likelihood_ratio - max(decoy, 0)) / scale >= ln((1 - level) / level)``, which passes a
  pair that shares nothing with probability at most ``decoy_level``, whatever its layout
  (repetitive ones included), and independently of the other tests.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from freealign._validation import check_positive

__all__ = [
    "AcceptanceConfig",
    "Evidence",
    "decoy_lead_threshold",
    "decoy_p_value",
    "judge",
    "match_llr_constants",
    "match_log_likelihood_ratio",
    "unexplained_log_likelihood_ratio",
]


@dataclass(frozen=True, kw_only=True)
class AcceptanceConfig:
    """Thresholds and noise models of the acceptance test. Distances are in units of the
    centre noise ``sigma`` in use (:attr:`freealign.AlignConfig.centre_noise_m`, or the level
    the self-calibration chose), so that they follow the detector.

    Attributes:
        min_matches: fewest associated common objects.
        max_rmse_noise: largest inlier RMSE, in units of ``sigma``.
        max_heading_residual_deg: largest median heading disagreement (deg, modulo 180).
        min_log_likelihood_ratio: smallest total evidence (nats).
        min_margin: smallest lead in evidence (nats) over the best candidate alignment with a
            different transform; on V2X-Sim this is the test that separates right alignments
            from coincidences of repeated street layouts.
        position_sigma_noise: per-axis spread of a true match's centre residual, in units of
            ``sigma`` (both boxes are noisy, and the fit leaves some of it).
        heading_sigma_deg: spread of a true match's heading residual (deg).
        heading_outlier_rate: share of true matches whose heading is wrong whatever its
            noise (a detector's bad yaw): a heavy tail, uniform over [0, pi/2).
        size_difference_true_m, size_difference_chance_m: mean of |dl| + |dw| + |dh| (m) for
            the same object seen twice, and for two unrelated objects.
        visibility_radius_m: a box within this distance (m) of the other agent should be seen
            by it ...
        miss_rate_true: ... and is missed (occluded, not detected) at this rate when the
            alignment is right ...
        miss_rate_chance: ... and at this rate when the alignment is a coincidence.
        min_match_llr: each pair's evidence is clipped below at this (nats), so that one
            outlier does not veto an otherwise strong match.
        different_translation_m: two transforms differ when they move the matched objects'
            centroid apart by more than this (m) ...
        different_rotation_deg: ... or differ in rotation by more than this (deg).
        decoy_level: the stated rate (per pair that shares no object) at which the decoy test
            lets such a pair through (see the module docstring); None turns the decoy test off.
            0.15 is the largest level at which the whole acceptance test accepted at most 1e-3
            of the tuning split's null pairs (``benchmarks/calibration.py --split tune``: 6 of
            6,600 on the sensor grid, 0 of 1,000 on V2X-Sim; 14 and 1 at 0.25).
        decoy_pool: how many of the decoy's best distinct candidates estimate its tail.
        min_decoy_scale_nats: the smallest tail scale the decoy test uses (nats).
    """

    min_matches: int = 3
    max_rmse_noise: float = 5.0
    max_heading_residual_deg: float = 10.0
    min_log_likelihood_ratio: float = 6.0
    min_margin: float = 9.0
    position_sigma_noise: float = 2.0
    heading_sigma_deg: float = 3.0
    heading_outlier_rate: float = 0.05
    size_difference_true_m: float = 0.3
    size_difference_chance_m: float = 1.3
    min_match_llr: float = -3.0
    visibility_radius_m: float = 30.0
    miss_rate_true: float = 0.135
    miss_rate_chance: float = 0.69
    different_translation_m: float = 2.0
    different_rotation_deg: float = 5.0
    decoy_level: float | None = 0.15
    decoy_pool: int = 8
    min_decoy_scale_nats: float = 1.0

    def __post_init__(self) -> None:
        if self.min_matches < 3:
            raise ValueError(
                f"min_matches: expected >= 3 (two points fix any rigid fit), got {self.min_matches}"
            )
        for name in ("max_rmse_noise", "max_heading_residual_deg",
                     "position_sigma_noise", "heading_sigma_deg", "size_difference_true_m",
                     "size_difference_chance_m", "different_translation_m",
                     "visibility_radius_m", "miss_rate_true", "miss_rate_chance",
                     "different_rotation_deg"):
            check_positive(name, getattr(self, name))
        for name in ("min_log_likelihood_ratio", "min_margin", "min_match_llr"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"{name}: expected a finite number, got {getattr(self, name)}")
        check_positive("min_decoy_scale_nats", self.min_decoy_scale_nats)
        level = self.decoy_level
        if level is not None and (isinstance(level, bool) or not 0.0 < level < 0.5):
            raise ValueError(f"decoy_level: expected None or a number in (0, 0.5), got {level!r}")
        if isinstance(self.decoy_pool, bool) or self.decoy_pool < 3:
            raise ValueError(f"decoy_pool: expected an integer >= 3, got {self.decoy_pool!r}")
        if not 0.0 <= self.heading_outlier_rate < 1.0:
            raise ValueError("heading_outlier_rate: expected a number in [0, 1), got "
                             f"{self.heading_outlier_rate}")
        if not self.miss_rate_true < self.miss_rate_chance < 1.0:
            raise ValueError(
                f"miss_rate_true, miss_rate_chance: expected 0 < true < chance < 1, got "
                f"{self.miss_rate_true}, {self.miss_rate_chance}"
            )


def match_log_likelihood_ratio(
    residual_m: NDArray[np.float64], heading_residual_rad: NDArray[np.float64],
    size_difference_m: NDArray[np.float64], gate_m: float, noise_m: float,
    cfg: AcceptanceConfig,
) -> NDArray[np.float64]:
    """Per matched pair ``(K,)``: log p(observations | same object) / p(... | coincidence), nats.

    Args:
        residual_m: ``(K,)`` centre distance under the estimate (m); a true match is a 2D
            Gaussian of per-axis ``position_sigma_noise * noise_m``, a coincidence uniform over
            the gate disk.
        heading_residual_rad: ``(K,)`` heading disagreement modulo pi (rad), NaN where a heading
            is not reliable (no heading term); true: half-normal with a uniform share
            ``heading_outlier_rate``, coincidence: uniform on [0, pi/2).
        size_difference_m: ``(K,)`` |dl| + |dw| + |dh| (m); exponential under both hypotheses.
        gate_m: the association gate (m).
        noise_m: the centre noise ``sigma`` in use (m).
    """
    k = match_llr_constants(gate_m, noise_m, cfg)
    llr = k[0] - residual_m**2 / k[1]
    eps = cfg.heading_outlier_rate
    with np.errstate(invalid="ignore"):
        ratio = k[2] * np.exp(-heading_residual_rad**2 / k[3])
        head = np.log((1.0 - eps) * ratio + eps)
    llr = llr + np.where(np.isnan(heading_residual_rad), 0.0, head)
    llr = llr + k[4] - size_difference_m * k[5]
    return np.maximum(llr, cfg.min_match_llr)


def match_llr_constants(gate_m: float | NDArray[np.float64], noise_m: float | NDArray[np.float64],
                        cfg: AcceptanceConfig) -> tuple:
    """The constants of :func:`match_log_likelihood_ratio` (nats, m^2, rad^2), computed once
    for both paths of :mod:`freealign.kernel`: the position term's log normaliser and
    ``2 sigma^2`` (scalars, or ``(K,)`` for per-pair ``gate_m`` / ``noise_m``), the heading
    density's peak ratio and ``2 sigma_h^2``, the size term's log ratio and its rate
    difference (1/m)."""
    s2 = (cfg.position_sigma_noise * noise_m) ** 2
    sh = np.radians(cfg.heading_sigma_deg)
    t, c = cfg.size_difference_true_m, cfg.size_difference_chance_m
    return (np.log(gate_m**2 / (2.0 * s2)), 2.0 * s2,
            float(np.pi / (np.sqrt(2.0 * np.pi) * sh)), float(2.0 * sh**2),
            float(np.log(c / t)), 1.0 / t - 1.0 / c)


def unexplained_log_likelihood_ratio(n_unexplained: int | NDArray[np.int64],
                                     cfg: AcceptanceConfig) -> float | NDArray[np.float64]:
    """Evidence (nats, <= 0) of ``n_unexplained`` boxes (scalar or array) the other agent
    should have seen but did not."""
    return n_unexplained * float(np.log(cfg.miss_rate_true / cfg.miss_rate_chance))


@dataclass(frozen=True)
class Evidence:
    """What the acceptance test looked at (see the module docstring for each field)."""

    n_matches: int
    rmse_m: float
    heading_residual_deg: float
    n_unexplained: int
    log_likelihood_ratio: float
    margin: float
    noise_m: float
    decoy_log_likelihood_ratio: float = float("nan")
    decoy_scale_nats: float = float("nan")


def judge(evidence: Evidence, cfg: AcceptanceConfig) -> str:
    """``"ok"``, or the name of the first test that failed, with its numbers."""
    e = evidence
    if e.n_matches < cfg.min_matches:
        return f"too_few_matches: {e.n_matches} < {cfg.min_matches}"
    max_rmse_m = cfg.max_rmse_noise * e.noise_m
    if e.rmse_m > max_rmse_m:
        return (f"high_residual: rmse {e.rmse_m:.3f} m > {max_rmse_m:.3g} m "
                f"({cfg.max_rmse_noise:g} x {e.noise_m:.3g} m noise)")
    if e.heading_residual_deg > cfg.max_heading_residual_deg:
        return (f"inconsistent_headings: {e.heading_residual_deg:.1f} deg > "
                f"{cfg.max_heading_residual_deg} deg")
    if e.log_likelihood_ratio < cfg.min_log_likelihood_ratio:
        return (f"weak_evidence: {e.log_likelihood_ratio:.1f} nats < "
                f"{cfg.min_log_likelihood_ratio}")
    if e.margin < cfg.min_margin:
        return f"ambiguous: margin {e.margin:.1f} nats < {cfg.min_margin} over a different transform"
    if cfg.decoy_level is not None and decoy_p_value(e, cfg) > cfg.decoy_level:
        lead, scale = _decoy_lead(e, cfg)
        return (f"like_decoy: lead {lead:.1f} nats over the mirrored decoy < "
                f"{decoy_lead_threshold(cfg) * scale:.1f} ({scale:.1f}-nat tail, "
                f"level {cfg.decoy_level:g})")
    return "ok"


def decoy_lead_threshold(cfg: AcceptanceConfig) -> float:
    """The lead over the decoy, in units of its tail scale, that ``decoy_level`` asks for
    (``ln((1 - level) / level)``; inf when the decoy test is off)."""
    if cfg.decoy_level is None:
        return float("inf")
    return float(np.log((1.0 - cfg.decoy_level) / cfg.decoy_level))


def decoy_p_value(evidence: Evidence, cfg: AcceptanceConfig) -> float:
    """The decoy test's p-value: under the logistic model of the module docstring, the
    probability that a pair sharing no object leads its decoy by as much as ``evidence`` does,
    ``1 / (1 + exp(lead / scale))``. The decoy test passes when it is at most
    ``cfg.decoy_level``; nan when the decoy was not searched."""
    if np.isnan(evidence.decoy_log_likelihood_ratio):
        return float("nan")
    lead, scale = _decoy_lead(evidence, cfg)
    return float(1.0 / (1.0 + np.exp(np.clip(lead / scale, -700.0, 700.0))))


def _decoy_lead(evidence: Evidence, cfg: AcceptanceConfig) -> tuple[float, float]:
    """The lead (nats) of the evidence over the decoy's best (0 at least), and the tail scale
    the decoy test uses (nats): the decoy's, at least ``min_decoy_scale_nats`` (which also
    stands in when the decoy had too few candidates to measure one)."""
    lead = evidence.log_likelihood_ratio - max(evidence.decoy_log_likelihood_ratio, 0.0)
    scale = evidence.decoy_scale_nats
    floor = cfg.min_decoy_scale_nats
    return lead, floor if np.isnan(scale) else max(scale, floor)
