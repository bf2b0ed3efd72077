"""The public aligner: ``align()`` recovers ``T_ego_from_collab`` from two agents' boxes."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cached_property, lru_cache
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import check_positive
from freealign.acceptance import AcceptanceConfig, Evidence, judge
from freealign.geometry import (
    boxes_or_corners,
    mirror_boxes,
    mirror_transform,
    se2_to_4x4,
    wrap_angle,
)
from freealign.graph import (
    SalientGraph,
    build_graph,
    half_turn_distance,
    matched_rows,
    wrap_half_turn,
)
from freealign.kernel import active as active_kernel
from freealign.kernel import compiled as compiled_kernels
from freealign.kernel import compiled_labels
from freealign.mass import (
    Candidates,
    Hypothesis,
    MassConfig,
    MassResult,
    anchor_ranking,
    node_compatibility,
    row_hash_weights,
)
from freealign.mass import search as mass_search
from freealign.noise import MissRateEstimate, miss_rate_level, noise_from_residuals_checked
from freealign.pose import FitMethod, RigidFit, fit_covariance, fit_rigid
from freealign.prior import PriorCheck, PriorCheckConfig, as_prior, check_prior
from freealign.reasons import ReasonCode
from freealign.scoring import (
    PairTables,
    Scored,
    association_limits,
    evidence_constants,
    matches_from_partner,
    partner_from_matches,
)

__all__ = [
    "AlignConfig",
    "AlignResult",
    "Ranked",
    "SearchMemo",
    "accepting_level",
    "align",
    "align_graphs",
    "check_config",
    "decoy_evidence",
    "distinct_transforms",
    "evidence_under",
    "mirrored",
    "prior_gate",
    "rank_hypotheses",
    "refined_alignment",
    "search_graph",
    "transforms_differ",
]


MAX_NOISE_STEPS = 8
"""The noise ladder (``AlignConfig.noise_step``) may have at most this many levels above the
first."""


@dataclass(frozen=True, kw_only=True)
class AlignConfig:
    """Configuration of :func:`align`. Thresholds in metres derive from ``centre_noise_m``.

    Attributes:
        centre_noise_m: expected per-axis standard deviation of a detected box centre (m), the
            first noise level tried. The edge tolerance of MASS is ``6 * centre_noise_m`` (a
            difference of two noisy distances has about twice one centre's noise; three
            standard deviations of it); the acceptance test's distances scale with it too.
        max_centre_noise_m: self-calibration of the centre noise: an alignment rejected at
            ``centre_noise_m`` (and at the heading level) is searched again at the noise
            ladder's levels (``noise_step``), the last at this noise (m), every tolerance and
            threshold that derives from the noise following it, and the headings widened as
            at the heading level; the result reports the level that answered
            (``AlignResult.noise_m``, ``AlignResult.heading_noise_deg``) and the noise its
            residuals show (``AlignResult.noise_estimate_m``). None, or a value not above
            ``centre_noise_m``: no such level.
        noise_step: the noise ladder: between ``centre_noise_m`` and ``max_centre_noise_m``,
            a level every ``noise_step`` times the noise of the one before (2: 0.1, 0.2 and
            0.4 m), tried in order; a step less than ``sqrt(noise_step)`` below
            ``max_centre_noise_m`` merges into it (3: 0.1 and 0.4 m), and at most
            :data:`MAX_NOISE_STEPS` levels follow the first. A detector between two levels is
            weighed too loosely at the upper one (each match's evidence diluted) and loses
            true matches at the lower one. None: ``max_centre_noise_m`` alone (the ladder's default was chosen on the
            tuning split, docs/trust.md).
        noise_step_decoy_share: a level of the ladder below ``max_centre_noise_m`` runs its
            decoy test at this share of ``acceptance.decoy_level``: it is one more look at a
            pair that shares nothing, weighed as the miss-rate level's
            (``miss_rate_decoy_share``).
        calibrate_heading: self-calibration of the heading noise (opt-in): an alignment
            rejected at the first level is searched again at the same centre noise with the
            headings widened, before the noise ladder (a detector whose yaws
            are several degrees off loses true matches to the first level's heading
            tolerance). It adds recall on such detectors and lets more pairs that share
            nothing pass (``docs/trust.md``, "Noise self-calibration"). Skipped when
            ``heading_tolerance_deg`` is None or ``heading_noise_factor`` is 1.
        heading_noise_factor: at the heading level and at the noise ladder's levels, the
            heading tolerance of the search and the heading spread and largest heading
            residual of the acceptance test are this many times wider (at most 45 deg). 3
            suited a detector whose yaws are several degrees off before the ladder's steps
            (more recall there, as many null pairs pass; less on clean yaws that need a later
            level: docs/trust.md).
        max_miss_rate: self-calibration of the miss rate: an alignment that a level rejects
            as ``ambiguous`` or ``like_decoy`` (the tests that compare hypotheses) is searched
            again at the miss rate that the first level's estimate shows (its
            ``AlignResult.miss_rate_estimate``), rounded down to a multiple of 0.05 and at most
            this, when that is above ``acceptance.miss_rate_true``. A detector that misses
            more than V2X-Sim's (occlusion, range, a roadside unit's view that a vehicle does
            not share) loses a right alignment's evidence to the boxes the other agent should
            have seen; the result reports the rate that answered (``AlignResult.miss_rate``).
            Below ``acceptance.miss_rate_chance``, so that such a box always counts against an
            alignment. None, or a value not above ``acceptance.miss_rate_true``: always at
            ``acceptance.miss_rate_true``.
        miss_rate_decoy_share: the miss-rate level's decoy test runs at this share of
            ``acceptance.decoy_level``. It is one more look at a pair the first rate rejected,
            which a pair that shares nothing gets too: at the full level, twice the null pairs
            of the tuning split's densest cells passed (docs/trust.md).
        distance_tolerance_m: overrides the derived edge tolerance (m).
        association_gate_m: re-association gate under the estimated transform (m); default
            ``10 * centre_noise_m`` within [1, 2] m (a wider gate reaches the neighbouring
            car of a parked row).
        heading_tolerance_deg: heading tolerance (deg, modulo 180) for elongated boxes; None
            ignores headings everywhere (distance-only search).
        max_size_ratio: boxes whose length or width differ by more than this factor never match;
            None disables the test.
        fit_method: ``"kabsch"`` (weighted least squares), ``"ransac"`` or ``"lmeds"``.
        max_refinements: re-association / refit rounds after the first fit.
        max_candidates: at most this many of the subgraphs MASS grew, the largest first, are
            scored by their evidence (bounds the batched scoring's time and memory).
        max_boxes: more boxes than this per agent raise ``ValueError`` (bounds time and memory).
        duplicate_fraction: an agent's boxes whose BEV centres lie closer than this fraction
            of the narrower one's width are one object detected twice (two real objects
            cannot overlap that much): the most confident is kept, the others are left out
            of the search (:meth:`freealign.graph.SalientGraph.distinct`); ``matches`` index
            the boxes given. In (0, 1); None keeps every box.
        mass: search parameters; its ``distance_tolerance_m`` and ``heading_tolerance_deg`` are
            replaced by the values above.
        acceptance: the safety thresholds.
        prior_check: thresholds of the verdict on a reported pose (``align(..., prior=)``).
        prior_gate_m: with a reported pose (``align(..., prior=)``), search first among the
            node pairs that the prior maps within this distance of each other (m): far fewer
            first anchors and candidates, so much faster. What that gated search accepts has
            passed every acceptance test among the candidates it saw; when it accepts nothing
            (a wrong or spoofed prior), the full search runs as without a prior (unless
            ``prior_fallback`` is False). None (the default): the prior is only checked,
            never used to search. Set it to a few sigma of the prior's error at the range of
            the boxes (translation plus range times the rotation error in rad). Only for an
            authenticated prior: the gated search measures its margin among the candidates
            inside the gate, so a pose an attacker picks to land on a coincidence of the two
            views can be accepted (``benchmarks/results/adversarial.md``: 54 of 1000 such
            spoofs on V2X-Sim with a 5 m gate, none without the gate).
        prior_fallback: with ``prior_gate_m``, whether a gated search that accepts nothing is
            followed by the full search (True) or the message is rejected (False: faster, but
            a spoofed prior then makes the collaborator unusable instead of being caught).
    """

    centre_noise_m: float = 0.1
    max_centre_noise_m: float | None = 0.4
    noise_step: float | None = 2.0
    noise_step_decoy_share: float = 1.0 / 3.0
    calibrate_heading: bool = False
    heading_noise_factor: float = 2.0
    max_miss_rate: float | None = 0.5
    miss_rate_decoy_share: float = 1.0 / 3.0
    distance_tolerance_m: float | None = None
    association_gate_m: float | None = None
    heading_tolerance_deg: float | None = 12.0
    max_size_ratio: float | None = 2.0
    fit_method: FitMethod = "kabsch"
    max_refinements: int = 3
    max_candidates: int = 128
    max_boxes: int = 512
    duplicate_fraction: float | None = 0.5
    mass: MassConfig = field(default_factory=MassConfig)
    acceptance: AcceptanceConfig = field(default_factory=AcceptanceConfig)
    prior_check: PriorCheckConfig = field(default_factory=PriorCheckConfig)
    prior_gate_m: float | None = None
    prior_fallback: bool = True

    def __post_init__(self) -> None:
        check_positive("centre_noise_m", self.centre_noise_m)
        check_positive("max_centre_noise_m", self.max_centre_noise_m, optional=True)
        check_positive("heading_noise_factor", self.heading_noise_factor)
        check_positive("noise_step", self.noise_step, optional=True)
        check_positive("noise_step_decoy_share", self.noise_step_decoy_share)
        if self.noise_step_decoy_share > 1.0:
            raise ValueError(f"noise_step_decoy_share: expected a share in (0, 1], got "
                             f"{self.noise_step_decoy_share!r}")
        if self.noise_step is not None and self.noise_step <= 1.0:
            raise ValueError(f"noise_step: expected None or > 1, got {self.noise_step}")
        if (self.noise_step is not None and self.max_centre_noise_m is not None
                and self.max_centre_noise_m > self.centre_noise_m
                and math.log(self.max_centre_noise_m / self.centre_noise_m)
                > MAX_NOISE_STEPS * math.log(self.noise_step)):
            raise ValueError(
                f"noise_step: {self.noise_step} from {self.centre_noise_m} m to "
                f"max_centre_noise_m = {self.max_centre_noise_m} m makes more than "
                f"{MAX_NOISE_STEPS} levels (each a full search of a rejected pair)")
        if not isinstance(self.calibrate_heading, bool):
            got = self.calibrate_heading
            raise ValueError(f"calibrate_heading: expected a bool, got {got!r}")  # noqa: TRY004 (docs/design.md: bad input is ValueError)
        if self.heading_noise_factor < 1.0:
            raise ValueError(f"heading_noise_factor: expected >= 1, got {self.heading_noise_factor}")
        check_positive("prior_gate_m", self.prior_gate_m, optional=True)
        check_positive("duplicate_fraction", self.duplicate_fraction, optional=True, upper=1.0)
        check_positive("max_miss_rate", self.max_miss_rate, optional=True,
                       upper=self.acceptance.miss_rate_chance)
        check_positive("miss_rate_decoy_share", self.miss_rate_decoy_share)
        if self.miss_rate_decoy_share > 1.0:
            raise ValueError(f"miss_rate_decoy_share: expected a share in (0, 1], got "
                             f"{self.miss_rate_decoy_share!r}")
        check_positive("distance_tolerance_m", self.distance_tolerance_m, optional=True)
        check_positive("association_gate_m", self.association_gate_m, optional=True)
        check_positive("heading_tolerance_deg", self.heading_tolerance_deg, optional=True,
                       upper=90.0)
        check_positive("max_size_ratio", self.max_size_ratio, optional=True)
        if self.max_size_ratio is not None and self.max_size_ratio < 1.0:
            raise ValueError(f"max_size_ratio: expected None or >= 1, got {self.max_size_ratio}")
        if self.max_boxes < 3:
            raise ValueError(f"max_boxes: expected >= 3, got {self.max_boxes}")
        if self.max_candidates < 1:
            raise ValueError(f"max_candidates: expected >= 1, got {self.max_candidates}")
        if self.max_refinements < 0:
            raise ValueError(f"max_refinements: expected >= 0, got {self.max_refinements}")
        if self.fit_method not in ("kabsch", "ransac", "lmeds"):
            raise ValueError(
                f"fit_method: expected 'kabsch', 'ransac' or 'lmeds', got {self.fit_method!r}"
            )

    @property
    def edge_tolerance_m(self) -> float:
        """The MASS edge tolerance in use (m)."""
        if self.distance_tolerance_m is not None:
            return self.distance_tolerance_m
        return 6.0 * self.centre_noise_m

    @property
    def gate_m(self) -> float:
        """The re-association gate in use (m)."""
        if self.association_gate_m is not None:
            return self.association_gate_m
        return min(max(1.0, 10.0 * self.centre_noise_m), 2.0)

    def levels(self) -> tuple[AlignConfig, ...]:
        """The configurations the self-calibration tries, in order, until one accepts: this
        one; the heading level (``calibrate_heading``: the same centre noise, the heading
        tolerance of the search and the heading noise of the evidence widened
        ``heading_noise_factor`` times); the noise ladder's steps (``noise_step``, the headings
        widened the same, the decoy test at ``noise_step_decoy_share`` of its level); the top
        level (``max_centre_noise_m``, the headings widened the same). Each derived level has
        no levels of its own."""
        return self._levels

    @cached_property
    def _levels(self) -> tuple[AlignConfig, ...]:
        # computed once per (frozen) configuration: every align() call asks for it
        f = self.heading_noise_factor
        acc = replace(self.acceptance,
                      heading_sigma_deg=self.acceptance.heading_sigma_deg * f,
                      max_heading_residual_deg=min(self.acceptance.max_heading_residual_deg * f,
                                                   45.0))
        heading = (None if self.heading_tolerance_deg is None
                   else min(self.heading_tolerance_deg * f, 45.0))
        wide = replace(self, max_centre_noise_m=None, noise_step=None, calibrate_heading=False,
                       heading_tolerance_deg=heading, acceptance=acc)
        levels = [self]
        if self.calibrate_heading and self.heading_tolerance_deg is not None and f > 1.0:
            levels.append(wide)
        ladder = self._noise_ladder()
        if ladder:
            *steps, top = ladder
            # a step below the top is one more look at a pair that shares nothing
            step = wide if acc.decoy_level is None else replace(wide, acceptance=replace(
                acc, decoy_level=acc.decoy_level * self.noise_step_decoy_share))
            levels += [replace(step, centre_noise_m=noise) for noise in steps]
            levels.append(replace(wide, centre_noise_m=top))
        return tuple(levels)

    def _noise_ladder(self) -> list[float]:
        # the noise levels (m) after the first: the steps of noise_step, each at least
        # sqrt(noise_step) below max_centre_noise_m (one closer merges into it), then that
        top = self.max_centre_noise_m
        if top is None or top <= self.centre_noise_m:
            return []
        ladder: list[float] = []
        if self.noise_step is not None:
            noise = self.centre_noise_m * self.noise_step
            while noise * math.sqrt(self.noise_step) <= top:
                ladder.append(noise)
                noise *= self.noise_step
        return [*ladder, top]

    def at_miss_rate(self, rate: float) -> AlignConfig | None:
        """This configuration weighing unexplained boxes at the miss rate an estimated
        ``rate`` asks for (:func:`freealign.noise.miss_rate_level` up to ``max_miss_rate``),
        its decoy test at ``miss_rate_decoy_share`` of the level, without a miss-rate level of
        its own; None when ``max_miss_rate`` is None, ``rate`` is nan or that rate is not above
        ``acceptance.miss_rate_true``."""
        if self.max_miss_rate is None or not math.isfinite(rate):
            return None
        rate = miss_rate_level(rate, self.acceptance.miss_rate_true, self.max_miss_rate)
        if rate <= self.acceptance.miss_rate_true:
            return None
        level = self._miss_levels.get(rate)
        if level is None:
            acc = self.acceptance
            decoy = (None if acc.decoy_level is None
                     else acc.decoy_level * self.miss_rate_decoy_share)
            level = replace(self, max_miss_rate=None,
                            acceptance=replace(acc, miss_rate_true=rate, decoy_level=decoy))
            self._miss_levels[rate] = level
        return level

    @cached_property
    def _miss_levels(self) -> dict[float, AlignConfig]:
        # the configurations at_miss_rate made, one per rate: each keeps its derived levels
        return {}

    def raised_by(self, nats: float) -> AlignConfig:
        """This configuration with its evidence thresholds (``acceptance.min_log_likelihood_ratio``
        and ``acceptance.min_margin``) raised by ``nats``: the temporal search's correction for
        the buffered frames. The same object for the same ``nats`` (configurations are frozen),
        so that its levels and search configurations are derived once."""
        level = self._raised.get(nats)
        if level is None:
            acc = self.acceptance
            level = replace(self, acceptance=replace(
                acc, min_log_likelihood_ratio=acc.min_log_likelihood_ratio + nats,
                min_margin=acc.min_margin + nats))
            self._raised[nats] = level
        return level

    @cached_property
    def _raised(self) -> dict[float, AlignConfig]:
        # the configurations raised_by made, one per raise
        return {}

    def mass_config(self) -> MassConfig:
        """The search configuration with this config's tolerances."""
        return self._mass_config

    @cached_property
    def _pose_evidence_arguments(self) -> tuple:
        # the scalar and constant arguments of the compiled evidence_under after the transform
        # (freealign._numba.pose_judgement), derived once per configuration: the size ratio and
        # whether it applies, the association's and the evidence's of PairTables at this level
        ratio = self.max_size_ratio
        heading = (None if self.heading_tolerance_deg is None
                   else np.radians(self.heading_tolerance_deg))
        return (1.0 if ratio is None else float(ratio), ratio is not None,
                *association_limits(self.gate_m, heading), int(self.max_refinements),
                *evidence_constants(self.gate_m, self.centre_noise_m, self.acceptance))

    @cached_property
    def _mass_config(self) -> MassConfig:
        return replace(self.mass, distance_tolerance_m=self.edge_tolerance_m,
                       heading_tolerance_deg=self.heading_tolerance_deg)


@dataclass(frozen=True)
class AlignResult:
    """The outcome of :func:`align`.

    Attributes:
        success: True when the alignment passed every acceptance test and may be trusted.
        transform: ``(3, 3)`` SE(2) ``T_ego_from_collab``; the identity when ``success`` is False.
        matches: ``(K, 2)`` int (ego index, collaborator index) of the common subgraph, after
            re-association under the estimate (kept, for diagnosis, when rejected).
        score: MASS discrepancy eps of the chosen subgraph; lower is better (inf if none).
        reason: ``"ok"``, or which test failed and why.
        evidence: the numbers the acceptance test looked at (None when it never ran).
        estimate: the ``(3, 3)`` transform that was estimated, also when rejected (identity if
            none); use ``transform`` for anything that fuses.
        prior_check: the verdict on the reported pose passed as ``prior`` (None without one).
        prior_gated: True when the result came from the prior-gated search
            (``AlignConfig.prior_gate_m``), False when from the full search.
        noise_m: the centre-noise level (m) whose search answered (one of
            ``AlignConfig.levels()``).
        heading_noise_deg: the heading spread of a true match (deg) that level's evidence
            was weighed with (``AcceptanceConfig.heading_sigma_deg``, widened at the heading
            and noise levels).
        noise_estimate_m: the per-axis centre noise (m) estimated from the matched pairs'
            residuals, with the level in use as prior (:func:`freealign.noise.noise_from_residuals`);
            nan when there are fewer than two matches.
        miss_rate: the miss rate the answering level weighed unexplained boxes with
            (``AcceptanceConfig.miss_rate_true``, or the level of
            ``AlignConfig.max_miss_rate``).
        miss_rate_estimate: the share of the boxes either agent should have seen under
            ``estimate`` (within ``AcceptanceConfig.visibility_radius_m`` of the other) and
            did not match, as a posterior mean with the rate in use (``miss_rate``) as prior
            worth 20 boxes (:class:`freealign.noise.MissRateEstimate`); nan without an
            estimate.
        collab_centres: ``(K, 2)`` the collaborator's box centres (m, its frame) of
            ``matches``, the points the final fit moved (empty when there was no fit).
        left_handed: True when the boxes were given in left-handed frames
            (``align(..., left_handed=True)``): ``transform``, ``estimate``,
            ``collab_centres`` and :attr:`covariance` are then in those frames.
    """

    success: bool
    transform: NDArray[np.float64]
    matches: NDArray[np.int64]
    score: float
    reason: str
    evidence: Evidence | None = None
    estimate: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))
    prior_check: PriorCheck | None = None
    prior_gated: bool = False
    noise_m: float = float("nan")
    heading_noise_deg: float = float("nan")
    noise_estimate_m: float = float("nan")
    miss_rate: float = float("nan")
    miss_rate_estimate: float = float("nan")
    collab_centres: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    left_handed: bool = False

    @property
    def n_matches(self) -> int:
        return int(self.matches.shape[0])

    @property
    def reason_code(self) -> ReasonCode:
        """The stable code of :attr:`reason` (:meth:`freealign.reasons.ReasonCode.of`)."""
        return ReasonCode.of(self.reason)

    @property
    def covariance(self) -> NDArray[np.float64]:
        """``(3, 3)`` covariance of ``estimate``'s ``(x [m], y [m], yaw [rad])``, from the
        information matrix of the final fit over the matched pairs
        (:func:`freealign.pose.fit_covariance`) with the centre noise ``noise_estimate_m``
        (``noise_m`` where that is nan); all nan without a fit (fewer than two matches)."""
        noise = self.noise_estimate_m if math.isfinite(self.noise_estimate_m) else self.noise_m
        if len(self.collab_centres) < 2 or not (math.isfinite(noise) and noise > 0):
            return np.full((3, 3), np.nan)
        try:
            return fit_covariance(self.collab_centres, self.estimate, noise)
        except ValueError:  # the matched centres coincide: the yaw is unobservable
            return np.full((3, 3), np.nan)

    def to_dict(self, *, ego_frame_id: str | None = None, collab_frame_id: str | None = None,
                timestamp: float | None = None) -> dict[str, Any]:
        """A JSON-ready record (plain numbers and lists; nan / inf become None).

        Keys: ``success``, ``reason_code``, ``reason``, ``transform`` (3x3
        ``T_ego_from_collab``, the identity when rejected), ``transform_4x4`` (the same lifted
        to 4x4, rotation about z, no height offset), ``covariance`` (3x3 over ``x [m], y [m],
        yaw [rad]``; None when rejected or without a fit, as from a baseline), ``x_m``,
        ``y_m``, ``yaw_deg``, ``handedness`` (``"right"`` or ``"left"``, the frames everything
        is expressed in), ``n_matches``, ``matches``, ``score``, ``noise_m``,
        ``heading_noise_deg``, ``noise_estimate_m``, ``miss_rate``, ``miss_rate_estimate``,
        ``prior_check`` (None without a prior),
        and ``ego_frame_id``, ``collab_frame_id``, ``timestamp`` (s) when given
        (docs/formats.md, "Pose out").

        Raises:
            ValueError: a frame id that is not a non-empty string, or a timestamp that is not
                a finite number.
        """
        T = np.asarray(self.transform, dtype=np.float64)
        cov = self.covariance
        record: dict[str, Any] = {
            "success": bool(self.success),
            "reason_code": self.reason_code.value,
            "reason": self.reason,
            "transform": T.tolist(),
            "transform_4x4": se2_to_4x4(T).tolist(),
            "covariance": cov.tolist() if self.success and np.isfinite(cov).all() else None,
            "x_m": float(T[0, 2]),
            "y_m": float(T[1, 2]),
            "yaw_deg": float(np.degrees(np.arctan2(T[1, 0], T[0, 0]))),
            "handedness": "left" if self.left_handed else "right",
            "n_matches": self.n_matches,
            "matches": np.asarray(self.matches, dtype=np.int64).reshape(-1, 2).tolist(),
            "score": _json_number(self.score),
            "noise_m": _json_number(self.noise_m),
            "heading_noise_deg": _json_number(self.heading_noise_deg),
            "noise_estimate_m": _json_number(self.noise_estimate_m),
            "miss_rate": _json_number(self.miss_rate),
            "miss_rate_estimate": _json_number(self.miss_rate_estimate),
            "prior_check": None if self.prior_check is None else {
                "verdict": self.prior_check.verdict,
                "translation_error_m": _json_number(self.prior_check.translation_error_m),
                "rotation_error_deg": _json_number(self.prior_check.rotation_error_deg)},
        }
        for key, frame_id in (("ego_frame_id", ego_frame_id),
                              ("collab_frame_id", collab_frame_id)):
            if frame_id is not None:
                if not isinstance(frame_id, str) or not frame_id:
                    raise ValueError(f"{key}: expected a non-empty string, got {frame_id!r}")
                record[key] = frame_id
        if timestamp is not None:
            if isinstance(timestamp, bool) or not isinstance(timestamp, (int, float)) or (
                    not math.isfinite(timestamp)):
                raise ValueError(f"timestamp: expected a finite number (s), got {timestamp!r}")
            record["timestamp"] = float(timestamp)
        return record


def _json_number(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def _mirror_result(result: AlignResult) -> AlignResult:
    """``result`` (right-handed) expressed in the mirrored, left-handed frames."""
    centres = result.collab_centres * np.array([1.0, -1.0])
    return replace(result, transform=mirror_transform(result.transform),
                   estimate=mirror_transform(result.estimate), collab_centres=centres,
                   left_handed=True)


def _rejected(reason: str, matches: NDArray | None = None, score: float = float("inf"),
              evidence: Evidence | None = None, estimate: NDArray | None = None,
              noise_m: float = float("nan"), noise_estimate_m: float = float("nan"),
              collab_centres: NDArray | None = None,
              heading_noise_deg: float = float("nan"), miss_rate: float = float("nan"),
              miss_rate_estimate: float = float("nan")) -> AlignResult:
    return AlignResult(
        success=False,
        transform=np.eye(3),
        matches=np.zeros((0, 2), dtype=np.int64) if matches is None else matches,
        score=score,
        reason=reason,
        evidence=evidence,
        estimate=np.eye(3) if estimate is None else estimate,
        noise_m=noise_m,
        heading_noise_deg=heading_noise_deg,
        noise_estimate_m=noise_estimate_m,
        miss_rate=miss_rate,
        miss_rate_estimate=miss_rate_estimate,
        collab_centres=np.zeros((0, 2)) if collab_centres is None else collab_centres,
    )


def _tables(ga: SalientGraph, gb: SalientGraph, node_ok: NDArray[np.bool_], cfg: AlignConfig,
            like: PairTables | None = None) -> PairTables:
    return PairTables(ga, gb, node_ok, gate_m=cfg.gate_m, noise_m=cfg.centre_noise_m,
                      heading_tolerance_deg=cfg.heading_tolerance_deg, acceptance=cfg.acceptance,
                      like=like)


class SearchMemo:
    """What one alignment's searches share, computed once: the anchor rankings by graph pair
    and the parameters they read, the expansions by graph pair, allowed node pairs and search
    configuration (equal configurations share them: a miss-rate level re-judges its own
    level's search, and its decoy's), and the per node-pair tables of each graph pair
    (:class:`~freealign.scoring.PairTables`' ``like``).
    Kept for one alignment only: it holds the graphs and masks it was given (so that their
    ids, its keys, stay theirs); a search configuration that cannot be hashed (a feature test
    without a hash) is searched every time."""

    def __init__(self) -> None:
        self._rankings: dict[tuple, tuple] = {}
        self._grown: dict[tuple, tuple] = {}
        self._tables: dict[tuple, PairTables] = {}

    def ranking(self, ga: SalientGraph, gb: SalientGraph, cfg: MassConfig
                ) -> NDArray[np.float32]:
        """:func:`~freealign.mass.anchor_ranking` of ``ga`` and ``gb`` under ``cfg`` (it reads
        the distance and heading tolerances and the descriptor's reach only)."""
        key = (id(ga), id(gb), cfg.distance_tolerance_m, cfg.heading_tolerance_deg,
               cfg.max_descriptor_distance_m)
        if key not in self._rankings:
            self._rankings[key] = (ga, gb, anchor_ranking(ga, gb, cfg))
        return self._rankings[key][-1]

    def search(self, ga: SalientGraph, gb: SalientGraph, node_ok: NDArray[np.bool_],
               cfg: MassConfig) -> MassResult | None:
        """:func:`~freealign.mass.search` over ``node_ok`` with :meth:`ranking`."""
        key = self._key(ga, gb, cfg, node_ok)
        if key is None:
            return mass_search(ga, gb, node_ok, cfg, self.ranking(ga, gb, cfg))
        if key not in self._grown:
            self._grown[key] = (ga, gb, node_ok,
                                mass_search(ga, gb, node_ok, cfg, self.ranking(ga, gb, cfg)))
        return self._grown[key][-1]

    def tables(self, ga: SalientGraph, gb: SalientGraph, node_ok: NDArray[np.bool_],
               cfg: AlignConfig) -> PairTables:
        """The :class:`~freealign.scoring.PairTables` of ``cfg``'s level, their per node-pair
        arrays shared with the graph pair's first tables."""
        first = self._tables.get((id(ga), id(gb)))
        tables = _tables(ga, gb, node_ok, cfg, like=first)
        if first is None:
            self._tables[id(ga), id(gb)] = tables
        return tables

    @staticmethod
    def _key(ga: SalientGraph, gb: SalientGraph, cfg: MassConfig, node_ok: NDArray[np.bool_]
             ) -> tuple | None:
        try:
            hash(cfg)
        except TypeError:
            return None
        return id(ga), id(gb), id(node_ok), cfg


def _fit(tables: PairTables, matches: NDArray[np.int64], cfg: AlignConfig) -> RigidFit:
    src = tables.gb.centres[matches[:, 1]]
    dst = tables.ga.centres[matches[:, 0]]
    method = cfg.fit_method if len(matches) >= 3 else "kabsch"
    return fit_rigid(src, dst, method=method, inlier_threshold_m=cfg.gate_m, check_inputs=False)


def _refine(tables: PairTables, matches: NDArray[np.int64], cfg: AlignConfig
            ) -> tuple[RigidFit, NDArray[np.int64]]:
    """Fit, then re-associate all boxes under the estimate and refit, until stable: the last
    fit and its inlier matches ``(r, 2)``."""
    if cfg.fit_method == "kabsch" and active_kernel() == "numba":
        T, rmse, fit_matches = compiled_kernels().refine(
            tables.ga.centres, tables.gb.centres, np.ascontiguousarray(matches, dtype=np.int64),
            *tables.association_arguments, cfg.max_refinements)
        return RigidFit(T, np.ones(len(fit_matches), dtype=bool), float(rmse)), fit_matches
    fit = _fit(tables, matches, cfg)
    fit_matches = matches[fit.inliers]
    for _ in range(cfg.max_refinements):
        new = matches_from_partner(tables.associate(fit.transform[None])[0])
        if len(new) < 2:
            break
        same = np.array_equal(new, fit_matches[np.argsort(fit_matches[:, 0])])
        fit = _fit(tables, new, cfg)
        fit_matches = new[fit.inliers]
        if same:
            break
    return fit, fit_matches


def _llr(tables: PairTables, T: NDArray, matches: NDArray[np.int64]) -> float:
    """Evidence (nats) of one transform ``(3, 3)`` with the given matches ``(r, 2)``."""
    partner = partner_from_matches(matches, tables.ga.n_nodes)
    return float(tables.log_likelihood_ratio(T[None], partner)[0])


def _evidence(tables: PairTables, T: NDArray, matches: NDArray[np.int64], rmse: float,
              llr: float, margin: float) -> Evidence:
    u, v = matches[:, 0], matches[:, 1]
    rel = tables.pair_reliable[u, v]
    theta = np.arctan2(T[1, 0], T[0, 0])
    partner = partner_from_matches(matches, tables.ga.n_nodes)
    return _fit_evidence(
        len(matches), rmse, half_turn_distance(tables.yaw_diff[u[rel], v[rel]],
                                               wrap_half_turn(theta)),
        int(tables.n_unexplained(T[None], partner)[0]), llr, margin, tables.noise_m)


def _fit_evidence(n_matches: int, rmse: float, heading_residuals: NDArray[np.float64],
                  n_unexplained: int, llr: float, margin: float, noise_m: float) -> Evidence:
    """The :class:`~freealign.acceptance.Evidence` of a fit of ``n_matches`` pairs: their RMSE
    (m), the heading residuals ``(r,)`` of the pairs whose headings are both reliable (rad;
    the evidence keeps their median, in degrees, 0 when there are none), the boxes left
    unexplained, the evidence and the margin (nats), at centre noise ``noise_m`` (m)."""
    heading = 0.0
    if len(heading_residuals):
        res = np.sort(heading_residuals)
        # np.median without its overhead: the middle value, or the mean of the middle two
        half = len(res) // 2
        middle = res[half] if len(res) % 2 else (res[half - 1] + res[half]) / 2
        heading = float(np.degrees(middle))
    return Evidence(n_matches=n_matches, rmse_m=rmse, heading_residual_deg=heading,
                    n_unexplained=n_unexplained, log_likelihood_ratio=llr, margin=margin,
                    noise_m=noise_m)


@dataclass(frozen=True)
class Ranked:
    """The search's outcome before the decision: finished hypotheses ranked by evidence.

    Attributes:
        hypotheses: the finished common subgraphs, best first (highest evidence under their
            own fit, then lowest MASS discrepancy).
        scored: their fits and evidence, in that order.
        candidates: the fits and evidence of every distinct candidate MASS grew (at most
            ``max_candidates``, the largest), evidence ``-inf`` for those of fewer than two
            pairs: the rivals of the margin test.
    """

    hypotheses: list[Hypothesis]
    scored: Scored
    candidates: Scored


def rank_hypotheses(ga: SalientGraph, gb: SalientGraph, node_ok: NDArray[np.bool_],
                    cfg: AlignConfig, ranking: NDArray[np.float32] | None = None,
                    tables: PairTables | None = None, memo: SearchMemo | None = None
                    ) -> Ranked | None:
    """MASS over the node pairs ``node_ok`` ``(n, m)`` allows, its candidates ranked by their
    evidence and the best ``cfg.mass.max_hypotheses`` finished and ranked again (the search of
    :func:`align`). None when no two node pairs agree or no subgraph survives the
    consistency pass. ``ranking``: MASS's :func:`~freealign.mass.anchor_ranking`, when known;
    ``memo``: the alignment's searches so far (the expansion and the tables are taken from
    it, or made and kept there; ``ranking`` is then not used)."""
    grown = (mass_search(ga, gb, node_ok, cfg.mass_config(), ranking) if memo is None
             else memo.search(ga, gb, node_ok, cfg.mass_config()))
    if grown is None:
        return None
    if tables is None:
        tables = (_tables(ga, gb, node_ok, cfg) if memo is None
                  else memo.tables(ga, gb, node_ok, cfg))
    if grown.edges.features is None and active_kernel() == "numba":
        return _rank_compiled(grown, tables, cfg)
    if not (grown.candidates.size >= 2).any():
        return None
    candidates = grown.candidates.unique().largest(cfg.max_candidates)
    scored = _scored_candidates(tables, candidates)
    hypotheses = MassResult(candidates, grown.edges).hypotheses(scored.log_likelihood_ratio,
                                                                cfg.mass.max_hypotheses)
    if not hypotheses:
        return None
    h_scored = tables.score(np.concatenate([partner_from_matches(h.matches, ga.n_nodes)
                                            for h in hypotheses]))
    order = np.lexsort((np.array([h.score for h in hypotheses]), -h_scored.log_likelihood_ratio))
    return Ranked([hypotheses[k] for k in order],
                  Scored(h_scored.transforms[order], h_scored.partner[order],
                         h_scored.log_likelihood_ratio[order]), scored)


def _rank_compiled(grown: MassResult, tables: PairTables, cfg: AlignConfig) -> Ranked | None:
    """:func:`rank_hypotheses` after the expansion on the compiled kernel
    (:func:`freealign._numba.rank_grown`): the same ranking as the numpy code."""
    c = grown.candidates
    finish = grown.finish_arguments
    (T, partner, llr, pairs, offsets, totals, n_anchors, h_T, h_partner,
     h_llr) = compiled_kernels().rank_grown(
        c.partner, c.anchors_a, c.anchors_b, c.n_anchor, c.discrepancy,
        row_hash_weights(c.partner.shape[1]), cfg.max_candidates, cfg.mass.max_hypotheses,
        *finish, tables.ga.centres, tables.gb.centres, *tables.score_arguments)
    if not len(h_llr):
        return None
    exponent = grown.edges.cfg.size_exponent
    hypotheses = [Hypothesis(matches=pairs[lo:hi], n_anchors=int(na),
                             score=float(total) / 2.0 / (hi - lo)**exponent)
                  for lo, hi, total, na in zip(offsets[:-1].tolist(), offsets[1:].tolist(),
                                               totals.tolist(), n_anchors.tolist())]
    order = np.lexsort((np.array([h.score for h in hypotheses]), -h_llr))
    return Ranked([hypotheses[k] for k in order], Scored(h_T[order], h_partner[order],
                                                         h_llr[order]), Scored(T, partner, llr))


def _scored_candidates(tables: PairTables, candidates: Candidates) -> Scored:
    scored = tables.score(candidates.partner)
    llr = np.where(candidates.size >= 2, scored.log_likelihood_ratio, -np.inf)
    return Scored(scored.transforms, scored.partner, llr)


def transforms_differ(Ts: NDArray, T: NDArray, centroid: NDArray, cfg: AcceptanceConfig
             ) -> NDArray[np.bool_]:
    """``(K,)``: whether each of ``Ts`` ``(K, 3, 3)`` moves ``centroid`` (m) away from where
    ``T`` ``(3, 3)`` puts it, or rotates differently, beyond the limits; ``(K, L)`` against
    each of a stack ``T`` ``(L, 3, 3)``."""
    if active_kernel() == "numba":
        kernel = (compiled_kernels().transforms_differ if T.ndim == 2
                  else compiled_kernels().transforms_differ_all)
        return kernel(np.ascontiguousarray(Ts, dtype=np.float64),
                      np.ascontiguousarray(T, dtype=np.float64), float(centroid[0]),
                      float(centroid[1]), float(cfg.different_translation_m**2),
                      float(cfg.different_rotation_deg))
    A = Ts if T.ndim == 2 else Ts[:, None]
    shift = (np.einsum("...ij,j->...i", A[..., :2, :2] - T[..., :2, :2], centroid)
             + A[..., :2, 2] - T[..., :2, 2])
    cos = np.clip(A[..., 0, 0] * T[..., 0, 0] + A[..., 1, 0] * T[..., 1, 0], -1.0, 1.0)
    return ((shift**2).sum(axis=-1) > cfg.different_translation_m**2) | (
        np.degrees(np.arccos(cos)) > cfg.different_rotation_deg)


def distinct_transforms(T: NDArray, order: NDArray[np.int64], centroid: NDArray,
                        cfg: AcceptanceConfig, limit: int) -> list[int]:
    """Up to ``limit`` indices into ``T`` ``(K, 3, 3)``, taken in ``order``: each one whose
    transform differs (:func:`transforms_differ`, about ``centroid``, m) from every one taken
    before it. Each taken transform removes the later ones it does not differ from (the test
    is symmetric), so the next one left differs from all taken.

    Raises:
        IndexError: ``order`` holds an index outside ``[0, K)``.
    """
    order = np.asarray(order, dtype=np.int64)
    if len(order) and (order.min() < 0 or order.max() >= len(T)):
        raise IndexError(f"order: expected indices in [0, {len(T)}), got {order.min()} to "
                         f"{order.max()}")
    if limit <= 0:
        return []
    if active_kernel() == "numba":
        return compiled_kernels().distinct_transforms(
            np.ascontiguousarray(T, dtype=np.float64), order, float(centroid[0]),
            float(centroid[1]), float(cfg.different_translation_m**2),
            float(cfg.different_rotation_deg), int(limit)).tolist()
    kept: list[int] = []
    while len(order) and len(kept) < limit:
        kept.append(int(order[0]))
        order = order[1:][transforms_differ(T[order[1:]], T[order[0]], centroid, cfg)]
    return kept


def align(
    ego_boxes: ArrayLike,
    collab_boxes: ArrayLike,
    *,
    ego_scores: ArrayLike | None = None,
    collab_scores: ArrayLike | None = None,
    ego_labels: ArrayLike | None = None,
    collab_labels: ArrayLike | None = None,
    config: AlignConfig | None = None,
    prior: ArrayLike | None = None,
    left_handed: bool = False,
) -> AlignResult:
    """Align a collaborator's detections to the ego's: estimate ``T_ego_from_collab``.

    Args:
        ego_boxes: ``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` in the ego's frame (m, rad), or
            OpenCOOD corners ``(N, 8, 3)`` (m; order of
            :data:`freealign.geometry.OPENCOOD_CORNER_SIGNS`).
        collab_boxes: ``(M, 7)`` or ``(M, 8, 3)`` in the collaborator's frame.
        ego_scores, collab_scores: optional ``(N,)`` / ``(M,)`` confidences (kept in the graph).
        ego_labels, collab_labels: optional ``(N,)`` / ``(M,)`` integer classes; when both are
            given, boxes of different classes never match.
        config: :class:`AlignConfig`; the defaults are tuned on V2X-Sim detections.
        prior: an optional reported ``T_ego_from_collab`` (``(3, 3)`` or ``(4, 4)``, e.g. from
            GNSS). The result's ``prior_check`` says whether it is consistent with the
            estimate, unreliable, or looks attacked. It is never trusted: by default it is
            only checked; with ``config.prior_gate_m`` it narrows a first, fast search, and
            the full search runs whenever that one accepts nothing.
        left_handed: True when both agents' frames are left-handed (x forward, y right, as
            CARLA and OpenCOOD): the boxes (and ``prior``) are mirrored ``y -> -y``,
            ``yaw -> -yaw`` into right-handed frames, aligned, and the result mirrored back,
            so that ``transform``, ``estimate`` and ``covariance`` are in the left-handed
            frames given (docs/formats.md, "Frames and handedness").

    Returns:
        :class:`AlignResult`. ``success=False`` with a ``reason`` when no alignment can be
        trusted (fewer than 3 boxes on a side, no common subgraph, or a failed acceptance test).

    Raises:
        ValueError: boxes not ``(N, 7)`` or ``(N, 8, 3)``, NaN/inf, non-positive sizes, more
            than ``config.max_boxes`` boxes, or scores / labels of the wrong length.
    """
    cfg = check_config(config)
    if not isinstance(left_handed, (bool, np.bool_)):
        raise ValueError(f"left_handed: expected a bool, got {left_handed!r}")  # noqa: TRY004 (bad input is ValueError)
    reported = None if prior is None else as_prior(prior)
    ego = boxes_or_corners(ego_boxes, "ego_boxes")
    collab = boxes_or_corners(collab_boxes, "collab_boxes")
    if left_handed:
        ego, collab = mirror_boxes(ego, "ego_boxes"), mirror_boxes(collab, "collab_boxes")
        reported = None if reported is None else mirror_transform(reported, "prior")
    ga = search_graph(ego, cfg, labels=ego_labels, scores=ego_scores, name="ego_boxes")
    gb = search_graph(collab, cfg, labels=collab_labels, scores=collab_scores,
                      name="collab_boxes")
    result = align_graphs(ga, gb, cfg, prior=reported)
    rows = matched_rows(result.matches, ga, gb)
    if rows is not result.matches:  # a box seen twice was left out
        result = replace(result, matches=rows)
    if reported is not None:
        result = replace(result, prior_check=check_prior(result.success, result.transform,
                                                         reported, cfg.prior_check))
    return _mirror_result(result) if left_handed else result


def search_graph(boxes: ArrayLike, cfg: AlignConfig, *, labels: ArrayLike | None = None,
                 scores: ArrayLike | None = None, name: str = "boxes") -> SalientGraph:
    """The graph an alignment at ``cfg`` searches: :func:`freealign.graph.build_graph` of
    ``boxes`` ``(N, 7)`` (at most ``cfg.max_boxes``; ``ValueError`` naming ``name``), each
    object once (:meth:`SalientGraph.distinct` at ``cfg.duplicate_fraction``)."""
    return build_graph(boxes, labels=labels, scores=scores, max_boxes=cfg.max_boxes,
                       name=name).distinct(cfg.duplicate_fraction)


def _count(graph: SalientGraph) -> str:
    """A graph's node count for a message: the boxes, or the objects where boxes seen twice
    were merged (:meth:`SalientGraph.distinct`)."""
    return (f"{graph.n_nodes}" if graph.index is None
            else f"{graph.n_nodes} objects (boxes seen twice count once)")


_COMPARATIVE = (ReasonCode.AMBIGUOUS, ReasonCode.LIKE_DECOY)
"""The rejections a miss-rate level may turn (:attr:`AlignConfig.max_miss_rate`)."""


@lru_cache(maxsize=1)
def _default_config() -> AlignConfig:
    """One default configuration for every call without one (it is frozen; its derived
    levels and search configuration are then computed once)."""
    return AlignConfig()


def check_config(config: AlignConfig | None) -> AlignConfig:
    """``config``, or the default configuration when None; ``ValueError`` for anything else."""
    cfg = config if config is not None else _default_config()
    if not isinstance(cfg, AlignConfig):
        raise ValueError(f"config: expected AlignConfig or None, got {type(cfg).__name__}")  # noqa: TRY004 (docs/design.md: bad input is ValueError)
    return cfg


def align_graphs(ga: SalientGraph, gb: SalientGraph, cfg: AlignConfig,
                 prior: NDArray[np.float64] | None = None) -> AlignResult:
    """:func:`align` on graphs already built (each agent's graph can be built once and reused
    for many alignments: a streaming ego keeps its frames' graphs). ``prior``: a ``(3, 3)``
    reported ``T_ego_from_collab``, used only with ``cfg.prior_gate_m`` (the gated search);
    the caller checks it (:func:`freealign.prior.check_prior`)."""
    if ga.n_nodes < 3 or gb.n_nodes < 3:
        return _rejected(f"too_few_boxes: ego has {_count(ga)}, collaborator {_count(gb)}; "
                         "need at least 3 each")
    node_ok = node_compatibility(ga, gb, max_size_ratio=cfg.max_size_ratio)
    # a miss-rate level's search and its decoy's are its level's: each is made once
    memo = SearchMemo()
    first = None
    for level in cfg.levels():
        result = _align_level(ga, gb, node_ok, level, prior, memo)
        if result.success:
            return result
        first = result if first is None else first
        # a miss-rate level may turn only the comparative tests (the rate changes how hypotheses
        # that leave different numbers of boxes unexplained compare, not the absolute bars),
        # at the rate of the first level's estimate (a wider level's coincidences, explaining
        # few boxes, would excuse themselves)
        missing = (level.at_miss_rate(first.miss_rate_estimate)
                   if result.reason_code in _COMPARATIVE else None)
        if missing is not None:
            result = _align_level(ga, gb, node_ok, missing, prior, memo)
            if result.success:
                return result
    return first


def _align_level(ga: SalientGraph, gb: SalientGraph, node_ok: NDArray[np.bool_],
                 cfg: AlignConfig, prior: NDArray[np.float64] | None, memo: SearchMemo
                 ) -> AlignResult:
    """One noise level: the prior-gated search when asked for, else (or after it) the full
    search (their expansions taken from ``memo`` or kept there; one anchor ranking serves
    both, it does not depend on the allowed pairs)."""
    if prior is not None and cfg.prior_gate_m is not None:
        gated = node_ok & prior_gate(ga, gb, prior, cfg.prior_gate_m)
        result = _search(ga, gb, gated, cfg, memo, compatible=node_ok)
        if result.success or not cfg.prior_fallback:
            return replace(result, prior_gated=True)
    return _search(ga, gb, node_ok, cfg, memo)


def prior_gate(ga: SalientGraph, gb: SalientGraph, T_prior: NDArray, gate_m: float
               ) -> NDArray[np.bool_]:
    """``(n, m)``: node pairs (ego i, collaborator j) that ``T_prior`` (``T_ego_from_collab``,
    ``(3, 3)``) maps within ``gate_m`` (m) of each other."""
    moved = gb.centres @ T_prior[:2, :2].T + T_prior[:2, 2]
    d2 = ((ga.centres[:, None, :] - moved[None, :, :]) ** 2).sum(axis=-1)
    return d2 <= gate_m**2


def _search(ga: SalientGraph, gb: SalientGraph, node_ok: NDArray[np.bool_], cfg: AlignConfig,
            memo: SearchMemo, compatible: NDArray[np.bool_] | None = None) -> AlignResult:
    """The search (:func:`rank_hypotheses`) over the node pairs ``node_ok`` allows, then
    :func:`_decide`; ``compatible``: the pair's :func:`~freealign.mass.node_compatibility`
    when ``node_ok`` is narrower (the decoy's search is never gated)."""
    tables = memo.tables(ga, gb, node_ok, cfg)
    ranked = rank_hypotheses(ga, gb, node_ok, cfg, tables=tables, memo=memo)
    if ranked is None:
        return _rejected("no_common_subgraph: no subgraph of two or more agreeing node pairs")
    rivals = None
    mass_cfg = cfg.mass_config()
    if mass_cfg.feature_test is not None:
        # the learned-feature test prunes candidates: the margin is measured against the
        # candidates grown without it too, so that pruning cannot hide a rival
        plain = memo.search(ga, gb, node_ok, replace(mass_cfg, feature_test=None))
        if plain is not None:
            rivals = _scored_candidates(tables, plain.candidates.unique().largest(
                cfg.max_candidates))
    result = _decide(tables, ranked, cfg, rivals)
    if not result.success or cfg.acceptance.decoy_level is None:
        return result
    best, scale = decoy_evidence(ga, gb, cfg, node_ok if compatible is None else compatible,
                                 memo)
    evidence = replace(result.evidence, decoy_log_likelihood_ratio=best, decoy_scale_nats=scale)
    reason = judge(evidence, cfg.acceptance)
    if reason != "ok":
        return replace(result, success=False, transform=np.eye(3), reason=reason,
                       evidence=evidence)
    return replace(result, evidence=evidence)


def mirrored(graph: SalientGraph) -> SalientGraph:
    """The graph of ``graph``'s boxes mirrored (``y -> -y``, ``yaw -> -yaw``): the same
    distances, the opposite handedness; built once per graph (:attr:`SalientGraph.mirror`)."""
    return graph.mirror


def decoy_evidence(ga: SalientGraph, gb: SalientGraph, cfg: AlignConfig,
                   node_ok: NDArray[np.bool_] | None = None, memo: SearchMemo | None = None
                   ) -> tuple[float, float]:
    """The best evidence (nats, 0 when nothing is found) the search finds between ``ga`` and
    the mirrored ``gb``, and the scale of the tail it comes from (nats; nan with fewer than
    three distinct decoy candidates): the decoy of the acceptance test
    (:mod:`freealign.acceptance`). ``node_ok``: :func:`~freealign.mass.node_compatibility` of
    ``ga`` and ``gb``, when known (mirroring changes no label or size, so it is the decoy's);
    ``memo``: the alignment's searches (:func:`rank_hypotheses`)."""
    decoy = mirrored(gb)
    if node_ok is None:
        node_ok = node_compatibility(ga, decoy, max_size_ratio=cfg.max_size_ratio)
    ranked = rank_hypotheses(ga, decoy, node_ok, cfg, memo=memo)
    if ranked is None:
        return 0.0, float("nan")
    T = np.concatenate([ranked.scored.transforms, ranked.candidates.transforms])
    llr = np.concatenate([ranked.scored.log_likelihood_ratio,
                          ranked.candidates.log_likelihood_ratio])
    top = _distinct_best(T, llr, decoy.centres.mean(axis=0), cfg.acceptance)
    if len(top) < 3:
        return float(max(top[0], 0.0)), float("nan")
    j = np.arange(1, len(top))
    return float(max(top[0], 0.0)), float((j * (top[:-1] - top[1:])).mean())


def _distinct_best(T: NDArray, llr: NDArray, centroid: NDArray, cfg: AcceptanceConfig
                   ) -> NDArray[np.float64]:
    """The evidence, highest first, of up to ``cfg.decoy_pool`` transforms of ``T``
    ``(K, 3, 3)`` that differ from each other (:func:`transforms_differ`)."""
    order = np.argsort(-llr, kind="stable")
    kept = distinct_transforms(T, order[np.isfinite(llr[order])], centroid, cfg, cfg.decoy_pool)
    return llr[kept] if kept else np.zeros(1)


def evidence_under(ga: SalientGraph, gb: SalientGraph, T_init: ArrayLike, cfg: AlignConfig
                   ) -> tuple[NDArray[np.float64], NDArray[np.int64], float]:
    """Re-associate and refine from a known ``(3, 3)`` ``T_ego_from_collab`` (no search): the
    refined transform, the matches and their evidence (nats, higher is better)."""
    T = np.asarray(T_init, dtype=np.float64)
    if cfg.fit_method == "kabsch" and active_kernel() == "numba":
        T, matches, llr = compiled_kernels().pose_judgement(
            ga.centres, gb.centres, ga.boxes, gb.boxes, *compiled_labels(ga.labels, gb.labels),
            ga.heading_reliable, gb.heading_reliable, T, *cfg._pose_evidence_arguments)[:3]
        return T, matches, float(llr)
    node_ok = node_compatibility(ga, gb, max_size_ratio=cfg.max_size_ratio)
    tables = _tables(ga, gb, node_ok, cfg)
    matches = matches_from_partner(tables.associate(T[None])[0])
    if len(matches) >= 2:
        fit, matches = _refine(tables, matches, cfg)
        T = fit.transform
    return T, matches, _llr(tables, T, matches)


def accepting_level(cfg: AlignConfig, result: AlignResult) -> AlignConfig:
    """The configuration among ``cfg``'s levels (:meth:`AlignConfig.levels`, and the miss-rate
    levels they made) whose search gave ``result``: the one with its centre noise, heading
    noise and miss rate. ``cfg`` must be the configuration object the search ran with (the
    miss-rate levels are the ones it made, :meth:`AlignConfig.at_miss_rate`).

    Raises:
        ValueError: no level of ``cfg`` gives ``result``'s noise, heading noise and miss rate.
    """
    for level in cfg.levels():
        for candidate in (level, *level._miss_levels.values()):
            if (candidate.centre_noise_m == result.noise_m
                    and candidate.acceptance.heading_sigma_deg == result.heading_noise_deg
                    and candidate.acceptance.miss_rate_true == result.miss_rate):
                return candidate
    raise ValueError(
        f"result: no level of cfg searched at noise {result.noise_m} m, heading noise "
        f"{result.heading_noise_deg} deg and miss rate {result.miss_rate} (is cfg the "
        f"configuration object the search ran with?)")


def refined_alignment(ga: SalientGraph, gb: SalientGraph, T_init: ArrayLike, cfg: AlignConfig,
                      accepted: AlignResult) -> AlignResult:
    """``accepted`` (an accepted alignment of ``gb`` with another view of the same scene, e.g.
    another ego frame of a buffer) moved to ``T_init`` (``(3, 3)`` ``T_ego_from_collab`` in
    ``ga``'s frame), refined there by re-association (no search), and judged at ``cfg``
    (the level that accepted it, :func:`accepting_level`).

    The refined pose's own matches, residuals, headings and evidence face every absolute test
    of ``cfg.acceptance``; the tests that compare it with rivals keep ``accepted``'s margin
    and decoy evidence, because a refinement searches no rivals: the pose is the one
    ``accepted`` chose, moved. A refinement that ends on a different transform (beyond
    ``different_translation_m`` / ``different_rotation_deg`` of ``T_init`` at the matched
    objects) is another hypothesis, and is rejected as ``ambiguous``. ``score`` is
    ``accepted``'s; ``estimate`` the refined pose, also when rejected; the noise and
    miss-rate estimates are this view's."""
    if accepted.evidence is None or not accepted.success:
        raise ValueError("accepted: expected an accepted alignment with its evidence")
    T_start = np.asarray(T_init, dtype=np.float64)
    T, matches, evidence, n_visible = _refinement(ga, gb, T_start, cfg,
                                                  accepted.evidence.margin)
    if evidence is None:
        return _rejected(f"too_few_matches: {len(matches)} < {cfg.acceptance.min_matches}",
                         matches=matches, score=accepted.score, estimate=T_start,
                         noise_m=cfg.centre_noise_m,
                         heading_noise_deg=cfg.acceptance.heading_sigma_deg,
                         miss_rate=cfg.acceptance.miss_rate_true)
    evidence = replace(evidence,
                       decoy_log_likelihood_ratio=accepted.evidence.decoy_log_likelihood_ratio,
                       decoy_scale_nats=accepted.evidence.decoy_scale_nats)
    reason = judge(evidence, cfg.acceptance)
    centroid = gb.centres[matches[:, 1]].mean(axis=0)
    if reason == "ok" and transforms_differ(T[None], T_start, centroid, cfg.acceptance)[0]:
        shift, turn = _pose_change(T_start, T, centroid)
        reason = (f"ambiguous: the refinement moved {shift:.1f} m / {turn:.1f} deg from the "
                  "accepted pose, a different transform")
    return _judged(ga, gb, T, matches, evidence, reason, accepted.score, cfg, n_visible)


def _refinement(ga: SalientGraph, gb: SalientGraph, T_start: NDArray[np.float64],
                cfg: AlignConfig, margin: float
                ) -> tuple[NDArray[np.float64], NDArray[np.int64], Evidence | None, int]:
    """:func:`refined_alignment`'s refinement from ``T_start`` ``(3, 3)`` and what it is
    judged on: the refined transform ``(3, 3)``, its matches ``(r, 2)``, its evidence (with
    ``margin``; None under two matches, when nothing is refined) and the boxes either agent
    should have seen under it. On the numba path with the Kabsch fit, one compiled call
    (:func:`freealign._numba.pose_judgement`)."""
    if cfg.fit_method == "kabsch" and active_kernel() == "numba":
        T, matches, llr, rmse, headings, n_unexplained, n_visible = \
            compiled_kernels().pose_judgement(
                ga.centres, gb.centres, ga.boxes, gb.boxes,
                *compiled_labels(ga.labels, gb.labels), ga.heading_reliable,
                gb.heading_reliable, T_start, *cfg._pose_evidence_arguments)
        if len(matches) < 2:
            return T_start, matches, None, 0
        return T, matches, _fit_evidence(len(matches), float(rmse), headings,
                                         int(n_unexplained), float(llr), margin,
                                         cfg.centre_noise_m), int(n_visible)
    node_ok = node_compatibility(ga, gb, max_size_ratio=cfg.max_size_ratio)
    tables = _tables(ga, gb, node_ok, cfg)
    matches = matches_from_partner(tables.associate(T_start[None])[0])
    if len(matches) >= 2:
        fit, matches = _refine(tables, matches, cfg)
    if len(matches) < 2:
        return T_start, matches, None, 0
    T = fit.transform
    return (T, matches, _evidence(tables, T, matches, fit.rmse_m, llr=_llr(tables, T, matches),
                                  margin=margin), tables.n_visible(T))


def _pose_change(T_a: NDArray, T_b: NDArray, centroid: NDArray) -> tuple[float, float]:
    """How far (m) ``T_b`` moves ``centroid`` from where ``T_a`` puts it, and the rotation
    between them (deg)."""
    shift = (T_b[:2, :2] - T_a[:2, :2]) @ centroid + T_b[:2, 2] - T_a[:2, 2]
    turn = wrap_angle(np.arctan2(T_b[1, 0], T_b[0, 0]) - np.arctan2(T_a[1, 0], T_a[0, 0]))
    return float(np.hypot(*shift)), float(np.degrees(abs(turn)))


def _decide(tables: PairTables, ranked: Ranked, cfg: AlignConfig,
            rivals: Scored | None = None) -> AlignResult:
    """Refine the best hypothesis and judge it; the margin is measured against every other
    candidate and hypothesis whose transform differs, and against ``rivals`` when given."""
    best = ranked.hypotheses[0]
    fit, matches = _refine(tables, best.matches, cfg)
    T = fit.transform
    if len(matches) < 2:
        return _rejected("no_common_subgraph: the best subgraph does not survive the fit",
                         score=best.score, estimate=T)
    best_llr = _llr(tables, T, matches)
    centroid = tables.gb.centres[matches[:, 1]].mean(axis=0)
    others = [s for s in (ranked.candidates, ranked.scored, rivals) if s is not None]
    rival_llr = np.concatenate(
        [s.log_likelihood_ratio[transforms_differ(s.transforms, T, centroid, cfg.acceptance)]
         for s in others] + [[0.0]])
    evidence = _evidence(tables, T, matches, fit.rmse_m, llr=best_llr,
                         margin=best_llr - float(rival_llr.max()))
    return _judged(tables.ga, tables.gb, T, matches, evidence, judge(evidence, cfg.acceptance),
                   best.score, cfg, tables.n_visible(T))


def _judged(ga: SalientGraph, gb: SalientGraph, T: NDArray, matches: NDArray[np.int64],
            evidence: Evidence, reason: str, score: float, cfg: AlignConfig, n_visible: int
            ) -> AlignResult:
    """The result of a judged fit ``T`` (``(3, 3)``, fitted SE(2)) of ``gb`` onto ``ga`` with
    its matches ``(r, 2)``, ``r >= 2``: accepted when ``reason`` is ``"ok"``, with the noise
    its residuals show and the miss rate its unexplained boxes show among the ``n_visible``
    boxes either agent should have seen under it
    (:meth:`~freealign.scoring.PairTables.n_visible`)."""
    centres = gb.centres[matches[:, 1]]
    moved = centres @ T[:2, :2].T + T[:2, 2]
    residuals = np.linalg.norm(moved - ga.centres[matches[:, 0]], axis=1)
    noise = noise_from_residuals_checked(residuals, prior_m=cfg.centre_noise_m, cap_m=cfg.gate_m)
    misses = MissRateEstimate(prior_rate=cfg.acceptance.miss_rate_true)
    misses.add(n_visible, evidence.n_unexplained)
    fields = {"matches": matches, "score": score, "evidence": evidence, "estimate": T,
              "noise_m": cfg.centre_noise_m, "noise_estimate_m": noise,
              "collab_centres": centres, "heading_noise_deg": cfg.acceptance.heading_sigma_deg,
              "miss_rate": cfg.acceptance.miss_rate_true, "miss_rate_estimate": misses.rate}
    if reason != "ok":
        return _rejected(reason, **fields)
    return AlignResult(success=True, transform=T, reason="ok", **fields)
