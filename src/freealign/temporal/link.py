"""Evidence over a link's stream: :class:`LinkTracker`, one per (ego, collaborator) link.

Agents exchange messages at sensor rate. Between two frames of a link the relative pose of the
two agents changes only by their own motion, which each knows from its odometry (the
collaborator sends its own with its message), so a pose hypothesis can be carried:
``T_egoNow_from_collabNow = inv(ego_motion) @ T_egoPrev_from_collabPrev @ collab_motion`` with
``*_motion = T_prev_from_now``. A link that shares 3-4 objects per frame becomes certain over a
few frames; a coincidence does not persist.

The tracker is multi-hypothesis, not lock-and-carry (a carried lock keeps positive evidence in a
scene of parked cars, whatever is true):

* **Hypotheses.** A small set of distinct poses per link. Each update adds the best ones of the
  single-frame search on the current frame (:func:`freealign.align.rank_hypotheses`: its
  finished hypotheses and its best-scored candidates) to the carried ones.
* **Window.** The last ``window_frames`` frames are kept (their pair tables and both agents'
  odometry to the present). Every hypothesis, new or carried, is moved into each of them with
  the odometry, re-associated there, refitted jointly over the window (one rigid transform for
  all frames: refinement absorbs odometry drift, and no frame gets its own freedom) and scored
  on the same frames: rivals compete on equal terms and nothing is stale.
* **Novelty.** Repeating an observation adds no information: a static coincidence seen 30
  times is still one coincidence, and parked cars seen again from a moving agent are the same
  cars. Every matched pair and every unexplained box of the window is moved into the present
  with the odometry; observations within ``same_object_m`` of each other are one object and
  count once (a matched object by the mean of its pairs' evidence). A moving object is
  followed from frame to frame (a box continues the track of its mutual nearest box of the
  previous frame within ``moving_step_m[1]``) and all its observations stand where the newest
  one is: cars that drive in the same lanes with the same spacing around two agents far apart
  match under a shift along the road on every frame, and counted anew each frame they would
  lock the link on it (``track_objects``).
* **Velocities.** What a track adds beyond its place is its velocity: under the true pose the
  collaborator's velocity of a car, turned by the pose, is the ego's velocity of it; under a
  coincidence of places the ego's car moves as any of its cars moves. A matched pair of
  tracks that both have a velocity, one of them moving, weighs the log likelihood ratio of
  the ego's velocity under the pose against the ego's own tracks' velocities
  (``velocity_evidence``): crossing traffic agreeing in velocity is strong evidence; a
  convoy, all of whose cars move alike, gets none; a pair whose velocities disagree loses at
  most ln(``velocity_outlier_share``).
* **The link's detectors.** Every accepted frame tells what the two detectors do: its matched
  pairs' residuals (the centre noise, ``calibrate_noise``) and the share of the still boxes
  either agent should have seen under the pose and missed (the miss rate,
  ``calibrate_miss_rate``). The next frames are searched and weighed at both, each within its
  bounds: a detector that misses more than the prior assumes does not have every box it
  misses count against the true pose at the prior's weight.
* **Sequential test.** A hypothesis's evidence is the largest sum, over the novel views of a
  suffix of the window that ends at the newest frame, of its per-view log-likelihood ratios
  (nats): a pose that became right recently (a collaborator that came into view, a
  relocalization) is not held back by the frames before, and a pose that stopped being right
  loses what the newest frames say against it. The best hypothesis is accepted when its
  evidence reaches ``min_evidence_nats`` and leads by ``min_margin_nats`` every hypothesis of
  the set, and every candidate of the current frame's search, whose transform differs
  (:class:`~freealign.acceptance.AcceptanceConfig` ``different_translation_m`` /
  ``different_rotation_deg``; the evidence of "no alignment", 0, is a rival too). Once
  accepted it stays so while it remains the best by ``keep_margin_nats``.
* **Confirmation.** A hypothesis whose evidence on the newest frame is below
  ``drop_evidence_nats`` is not reported that frame; after ``drop_after_frames`` such frames in
  a row it is dropped (with a reason, when it was the accepted pose).
* **Resets.** A non-finite or unknown (None after the first frame) motion, a motion farther than
  ``max_motion_m``, or a timestamp gap beyond ``max_gap_s`` (or back in time) drops every
  hypothesis and the window, and says why; the frame then starts the link afresh.
* **Lag.** A message that arrives late (clocks that disagree, a slow link) is paired with the
  ego's frame of its capture time by :meth:`LinkTracker.update_buffered`: the temporal search
  (:func:`freealign.temporal.search.align_temporal`) over the ego's buffer votes for the lag
  whenever the link is not accepted (and every ``full_search_every_frames`` frames while it
  is), the median of the last ``window_frames`` votes it could observe (moving common objects)
  picks the buffered frame, and the tracker runs on that frame; its pose is moved to the ego's
  present with the ego's odometry. Until the temporal search has aligned the link once, no
  pose is reported (the paired frame would be a guess, and moving objects seen at another time
  pull the pose off by their motion). Static common objects cannot tell the lag, and do not need
  to: the pose of the collaborator at its capture time is the same against any ego frame moved
  by the ego's odometry.
* **Cost.** Each frame's graphs and pair tables are built once. While a pose is accepted, the
  search is gated around it (``prior_gate_m``, :func:`freealign.align.prior_gate`), with a
  full search every ``full_search_every_frames`` frames that lets new rivals in.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import (
    as_boxes,
    as_per_box,
    check_positive,
    check_sequence,
    finite_float,
)
from freealign.acceptance import (
    AcceptanceConfig,
    match_llr_constants,
    match_log_likelihood_ratio,
    unexplained_log_likelihood_ratio,
)
from freealign.align import (
    AlignConfig,
    check_config,
    distinct_transforms,
    prior_gate,
    rank_hypotheses,
    transforms_differ,
)
from freealign.geometry import rigid_se2
from freealign.graph import graph_of_checked, half_turn_distance, wrap_half_turn
from freealign.kernel import active as active_kernel
from freealign.kernel import compiled as compiled_kernels
from freealign.mass import anchor_ranking, node_compatibility
from freealign.noise import MissRateEstimate, NoiseEstimate, miss_rate_level
from freealign.reasons import ReasonCode
from freealign.scoring import PairTables, matches_from_partner
from freealign.temporal.search import align_temporal, per_frame

__all__ = ["LinkConfig", "LinkEvidence", "LinkResult", "LinkTracker"]


@dataclass(frozen=True, kw_only=True)
class LinkConfig:
    """Configuration of :class:`LinkTracker`.

    ``min_margin_nats`` / ``keep_margin_nats`` were chosen on the V2X-Sim tune split only
    (scenes 1, 3, 4, 5, 8, 19; ``benchmarks/link_tracker.py --split tune``, 0.02 m / 0.05 deg
    of odometry drift per frame, 10,588 link-frames; ``benchmarks/stream_attacks.py --split
    tune``, 10,574 link-frames of foreign layouts; ``--min-margin-nats``, with
    ``calibrate_noise`` off). With moving objects followed as tracks (``track_objects``), recall
    of solvable link-frames / false accepts / foreign-layout accepts were 95.7 % / 0 / 68 at a
    margin of 12 nats, 95.3 % / 0 / 34 at 13, 94.6 % / 0 / 1 at 14 and 94.2 % / 0 / 0 at 15 (the
    default; the same with ``calibrate_noise`` on); counted per frame, 95.8 % / 15 / 9 at 15.
    With ``velocity_evidence`` (on, ``calibrate_noise`` on): 96.0 % / 24 / 46 at 12, 95.8 % /
    0 / 32 at 13, 94.9 % / 0 / 0 at 15, so the margin stays. The keep margin (6) barely
    mattered.

    Attributes:
        align: the single-frame search and its evidence model (:class:`~freealign.AlignConfig`).
        window_frames: frames the sequential test looks back over (the newest included).
        max_hypotheses: distinct pose hypotheses kept per link.
        new_hypotheses_per_frame: at most this many hypotheses enter from each frame's search.
        min_evidence_nats: smallest windowed evidence of an accepted pose (nats).
        min_margin_nats: smallest lead (nats) of the windowed evidence over the best rival
            whose transform differs.
        keep_margin_nats: an accepted pose stays accepted while it leads by this much (nats).
        drop_evidence_nats: newest-frame evidence (nats) below which a pose is not confirmed.
        drop_after_frames: unconfirmed frames in a row after which a pose is dropped.
        refine_rounds: re-association / joint refit rounds over the window.
        same_object_m: observations of a hypothesis's matched or unexplained boxes that lie
            within this distance (m) of each other across the window's frames (moved by the
            odometry into the present) are one object, counted once.
        max_gap_s: a timestamp gap longer than this (s) starts the link afresh.
        max_motion_m: an odometry step longer than this (m) is taken as corrupt (a relocalized
            or broken odometry) and starts the link afresh.
        full_search_every_frames: while a pose is accepted, every this-many-th frame runs the
            full search; the others search only near the accepted pose.
        prior_gate_m: the gate (m) of that search around the accepted pose.
        moving_step_m: ``(lo, hi)``: an object whose nearest object of the same agent's
            previous frame (moved by its odometry) lies ``lo`` to ``hi`` metres away moves
            (nearer: it stands still; farther: it is new). ``hi`` is also how far a box may be
            from its mutual nearest box of the previous frame and continue its track
            (``track_objects``).
        moving_match_rates: ``(present, stale)``: the share of moving objects in the common
            view (within both agents' detection ranges, the other agent's own body left out)
            that have a partner within ``2 * same_object_m`` under a present pose, and under a
            replayed message's pose, which only the still objects explain. Measured on the
            V2X-Sim tune split (``benchmarks/moving_rates.py``): 0.84 and 0.20 over 6,616 true
            and 677 replayed link-frames, 6 s old (per scene 0.75-0.91 and 0.12-0.27).
        calibrate_noise: the tracker searches and weighs each new frame at the link's centre
            noise (``LinkResult.noise_m``: the median residuals of the poses it accepted, with
            ``align.centre_noise_m`` as prior), within ``align.centre_noise_m`` and
            ``align.max_centre_noise_m``, rounded to the centimetre. More accepted frames from
            a detector noisier than ``align.centre_noise_m``, the same on V2X-Sim, whose
            detector is not (docs/temporal.md). Off: always at ``align.centre_noise_m``.
        calibrate_miss_rate: the tracker also weighs each new frame's unexplained boxes at the
            link's miss rate (``LinkResult.miss_rate``: the share of the boxes that either
            agent should have seen under the poses it accepted, within
            ``align.acceptance.visibility_radius_m``, and did not; with
            ``align.acceptance.miss_rate_true`` as prior, worth 20 boxes), within
            ``align.acceptance.miss_rate_true`` and ``max_miss_rate``, in steps of 0.05. For
            detectors that miss more than V2X-Sim's: occlusion, range, a roadside unit's view
            that a vehicle's sensor does not share. Off: always at ``miss_rate_true``.
        max_miss_rate: the largest miss rate the link may reach: below
            ``align.acceptance.miss_rate_chance``, so that a box the other agent should have
            seen always counts against a pose (at 0.5 against 0.69: -0.32 nats; set, not
            swept).
        track_objects: follow each agent's boxes from frame to frame (mutual nearest boxes
            within ``moving_step_m[1]``) and count a moving object once over the window, at
            its newest place. Off: each observation stands where it was seen, so a car that
            moved more than ``same_object_m`` since is a new object.
        velocity_evidence: with ``track_objects``, a matched pair whose tracks both have a
            velocity over the window (seen on two frames or more) and one of which moves
            (``moving_step_m[0]`` per frame or more) also weighs whether the collaborator's
            velocity, turned by the pose, agrees with the ego's: the log likelihood ratio of
            the ego's velocity given the collaborator's, under the pose against drawn from the
            ego's own tracks' velocities (a coincidence of places does not make velocities
            agree, unless every track moves alike). Heavy-tailed (``velocity_outlier_share``),
            so a wrong track link costs at most ln(share) nats. Off: velocities are ignored.
        velocity_floor_m: the velocity noise (m per frame) beyond the centre noise of the two
            track ends: accelerations and turns seen over different spans by the two agents
            (0.2: 1 m/s at 5 Hz; set, not swept).
        velocity_outlier_share: the share of true pairs whose velocities disagree (a wrong
            track link, a turn), the heavy tail of the velocity likelihood (set, not swept).
        stale_nats: a pose whose motion evidence over the window (the log likelihood ratio,
            present against stale, of the moving objects matched and unmatched) is below this
            is rejected as ``stale``. Off (``-inf``) by default: it costs recall where moving
            objects go unmatched on a true link (occlusion, range) and where a message is
            paired with an ego frame off in time (docs/temporal.md, *Stale messages*); opt in
            with e.g. ``-6``. The rates scale with the share of boxes the link's detectors
            report (``(1 - miss) / (1 - align.acceptance.miss_rate_true)`` at the link's miss
            rate, :attr:`calibrate_miss_rate`): a detector that misses more matches fewer
            moving objects on a present link and by chance alike.
        stale_keep_nats: once the motion evidence of a pose has reached ``-stale_nats`` (what
            moves agreed with it), it stays accepted while its motion evidence is above the
            lower of this and ``stale_nats``: a present link whose moving objects go unmatched
            for a while (occlusion, range) keeps its pose, while a replay, whose moving objects
            never agree, meets ``stale_nats`` throughout. Chosen on the tune split
            (docs/temporal.md): at ``stale_nats=-6``, recall 92.8 % with this at -6, 93.3 % at
            -12, 93.5 % at -20, replayed-stream false accepts 40 at each.
    """

    align: AlignConfig = field(default_factory=AlignConfig)
    window_frames: int = 8
    max_hypotheses: int = 8
    new_hypotheses_per_frame: int = 8
    min_evidence_nats: float = 6.0
    min_margin_nats: float = 15.0
    keep_margin_nats: float = 6.0
    drop_evidence_nats: float = -3.0
    drop_after_frames: int = 2
    refine_rounds: int = 1
    same_object_m: float = 1.0
    max_gap_s: float = 1.0
    max_motion_m: float = 100.0
    full_search_every_frames: int = 4
    prior_gate_m: float = 3.0
    moving_step_m: tuple[float, float] = (0.6, 4.0)
    moving_match_rates: tuple[float, float] = (0.84, 0.20)
    stale_nats: float = -np.inf
    stale_keep_nats: float = -20.0
    calibrate_noise: bool = True
    calibrate_miss_rate: bool = True
    max_miss_rate: float = 0.5
    track_objects: bool = True
    velocity_evidence: bool = True
    velocity_floor_m: float = 0.2
    velocity_outlier_share: float = 0.1

    def __post_init__(self) -> None:
        if not isinstance(self.align, AlignConfig):
            raise ValueError(f"align: expected AlignConfig, got {type(self.align).__name__}")  # noqa: TRY004 (bad input is ValueError)
        for name in ("window_frames", "max_hypotheses", "new_hypotheses_per_frame",
                     "drop_after_frames", "full_search_every_frames"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name}: expected an integer >= 1, got {value!r}")
        if (isinstance(self.refine_rounds, bool)
                or not isinstance(self.refine_rounds, (int, np.integer))
                or self.refine_rounds < 0):
            raise ValueError(f"refine_rounds: expected an integer >= 0, got "
                             f"{self.refine_rounds!r}")
        for name in ("min_evidence_nats", "min_margin_nats", "keep_margin_nats",
                     "drop_evidence_nats"):
            finite_float(getattr(self, name), name)
        for name in ("same_object_m", "max_gap_s", "max_motion_m", "prior_gate_m",
                     "velocity_floor_m"):
            check_positive(name, getattr(self, name))
        lo, hi = _pair(self.moving_step_m, "moving_step_m")
        if not 0 < lo < hi:
            raise ValueError(f"moving_step_m: expected 0 < lo < hi, got {self.moving_step_m!r}")
        present, stale = _pair(self.moving_match_rates, "moving_match_rates")
        if not 0 < stale < present < 1:
            raise ValueError("moving_match_rates: expected 0 < stale < present < 1, got "
                             f"{self.moving_match_rates!r}")
        for name in ("stale_nats", "stale_keep_nats"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and not isinstance(value, bool)
                    and value < np.inf):
                raise ValueError(f"{name}: expected a number < inf (-inf: off), got {value!r}")
        if not (isinstance(self.velocity_outlier_share, (int, float))
                and not isinstance(self.velocity_outlier_share, bool)
                and 0 < self.velocity_outlier_share < 1):
            raise ValueError(f"velocity_outlier_share: expected a number in (0, 1), got "
                             f"{self.velocity_outlier_share!r}")
        if not (isinstance(self.max_miss_rate, (int, float))
                and not isinstance(self.max_miss_rate, bool)
                and self.align.acceptance.miss_rate_true <= self.max_miss_rate
                < self.align.acceptance.miss_rate_chance):
            raise ValueError(f"max_miss_rate: expected a number in [align.acceptance."
                             f"miss_rate_true, align.acceptance.miss_rate_chance) = "
                             f"[{self.align.acceptance.miss_rate_true}, "
                             f"{self.align.acceptance.miss_rate_chance}), got "
                             f"{self.max_miss_rate!r}")
        for name in ("calibrate_noise", "calibrate_miss_rate", "track_objects",
                     "velocity_evidence"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: expected a bool, got {getattr(self, name)!r}")  # noqa: TRY004 (bad input is ValueError)
        if self.keep_margin_nats > self.min_margin_nats:
            raise ValueError(f"keep_margin_nats: expected <= min_margin_nats = "
                             f"{self.min_margin_nats}, got {self.keep_margin_nats}")


def _pair(value: object, name: str) -> tuple[float, float]:
    if (not isinstance(value, (tuple, list)) or len(value) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                       and np.isfinite(v) for v in value)):
        raise ValueError(f"{name}: expected two finite numbers, got {value!r}")
    return float(value[0]), float(value[1])


@dataclass(frozen=True)
class LinkEvidence:
    """What the sequential test looked at for the reported (best) hypothesis.

    Attributes:
        evidence_nats: its windowed evidence (nats).
        margin_nats: its lead over the best rival with a different transform (nats).
        frame_evidence_nats: its evidence on the newest frame alone (nats).
        n_matches: objects it matches in the newest frame.
        n_objects: distinct objects it matches in the frames its evidence counts.
        window_frames: frames in the window now.
        motion_nats: the motion evidence over the window (nats; ``LinkConfig.stale_nats``;
            0, like the two counts, while that test is off).
        n_moving: moving objects in the common view, summed over the window's frames.
        n_moving_matched: those of them with a partner under the pose.
    """

    evidence_nats: float
    margin_nats: float
    frame_evidence_nats: float
    n_matches: int
    n_objects: int
    window_frames: int
    motion_nats: float = 0.0
    n_moving: int = 0
    n_moving_matched: int = 0


@dataclass(frozen=True)
class LinkResult:
    """The outcome of one :meth:`LinkTracker.update`.

    Attributes:
        success: True when the reported pose passed the sequential test and may be fused.
        transform: ``(3, 3)`` SE(2) ``T_egoNow_from_collabNow``; the identity when ``success``
            is False.
        reason: ``"ok"``, or why nothing is reported (the test that failed, a reset, a drop).
        evidence: the numbers of the best hypothesis (None when there is none).
        frames_tracked: frames the best hypothesis has been carried (1 on the frame it
            entered; 0 when there is none).
        estimate: ``(3, 3)`` the best hypothesis, also when rejected (identity if none).
        n_hypotheses: hypotheses kept for the next frame.
        dropped: why the accepted pose, or every hypothesis, was dropped in this update (None
            when nothing was).
        noise_m: the link's centre noise (m) estimated from the residuals of every pose it
            accepted so far, with ``LinkConfig.align.centre_noise_m`` as prior
            (:class:`freealign.noise.NoiseEstimate`; kept across resets: it is the detectors').
        miss_rate: the link's miss rate estimated from every pose it accepted so far (the
            share of boxes that should have been seen and were not), with
            ``LinkConfig.align.acceptance.miss_rate_true`` as prior
            (:class:`freealign.noise.MissRateEstimate`; kept across resets).
        lag_frames: the message's age in ego frames that the tracker worked with: 0 for
            :meth:`LinkTracker.update`; for :meth:`LinkTracker.update_buffered`, the index of
            the buffered ego frame the message was paired with.
    """

    success: bool
    transform: NDArray[np.float64]
    reason: str
    evidence: LinkEvidence | None
    frames_tracked: int
    estimate: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))
    n_hypotheses: int = 0
    dropped: str | None = None
    noise_m: float = float("nan")
    lag_frames: int = 0
    miss_rate: float = float("nan")

    @property
    def reason_code(self) -> ReasonCode:
        """The stable code of :attr:`reason` (:meth:`freealign.reasons.ReasonCode.of`)."""
        return ReasonCode.of(self.reason)


@dataclass(eq=False)
class _View:
    """One frame of the window."""

    tables: PairTables
    ego_from: NDArray[np.float64]
    """``(3, 3)`` ``T_egoNow_from_egoThen``."""
    collab_from: NDArray[np.float64]
    """``(3, 3)`` ``T_collabNow_from_collabThen``."""
    ego_to: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))
    """``(3, 3)`` ``T_egoThen_from_egoNow``, the inverse of :attr:`ego_from`."""
    ego_moving: NDArray[np.bool_] | None = None
    """``(N,)`` the ego's boxes that moved since its previous frame
    (``LinkConfig.moving_step_m``); None on the window's first frame."""
    collab_moving: NDArray[np.bool_] | None = None
    """``(M,)`` the collaborator's, the same way."""
    ego_track: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """``(N,)`` the track of each ego box (:attr:`LinkConfig.track_objects`)."""
    collab_track: NDArray[np.int64] = field(
        default_factory=lambda: np.zeros(0, dtype=np.int64))
    """``(M,)`` the same for the collaborator's boxes."""


@dataclass(eq=False)
class _Hypothesis:
    T: NDArray[np.float64]
    age: int = 1
    unconfirmed: int = 0
    present: bool = False
    """Its motion evidence has once reached ``-stale_nats``: what moves agreed with it."""


@dataclass(frozen=True)
class _Scores:
    """The window's verdict on K hypotheses."""

    T: NDArray[np.float64]
    """``(K, 3, 3)`` refitted transforms (now)."""
    evidence: NDArray[np.float64]
    """``(K,)`` windowed evidence (nats)."""
    frame_evidence: NDArray[np.float64]
    """``(K,)`` evidence on the newest frame (nats)."""
    n_matches: NDArray[np.int64]
    """``(K,)`` matches in the newest frame."""
    n_objects: NDArray[np.int64]
    """``(K,)`` distinct objects it matches in the frames its evidence counts."""
    partner: NDArray[np.int64]
    """``(K, n)`` the newest frame's association under each (collaborator box per ego box,
    -1: none)."""


def _motion(value: ArrayLike | None, name: str) -> NDArray[np.float64] | None | str:
    """``value`` as a ``(3, 3)`` SE(2) matrix; None stays None; a non-finite one is the string
    that says so. ``ValueError`` for a wrong shape or a non-rigid matrix."""
    if value is None:
        return None
    try:
        M = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a (3, 3) or (4, 4) transform, got "
                         f"{type(value).__name__}") from exc
    if M.shape not in ((3, 3), (4, 4)):
        raise ValueError(f"{name}: expected a (3, 3) SE(2) matrix or a (4, 4) transform, got "
                         f"shape {M.shape}")
    if not np.all(np.isfinite(M)):
        return f"{name} is not finite"
    return rigid_se2(M, name)


def _inverse(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """Inverse of one ``(3, 3)`` or a stack ``(K, 3, 3)`` of SE(2) matrices."""
    R = np.swapaxes(T[..., :2, :2], -1, -2)
    out = np.zeros_like(T)
    out[..., :2, :2] = R
    out[..., :2, 2] = -np.einsum("...ij,...j->...i", R, T[..., :2, 2])
    out[..., 2, 2] = 1.0
    return out


_OWN_BODY_M = 3.0
"""Boxes within this distance (m) of where the pose puts the other agent are its own body,
which its own message never holds: the motion test leaves them out."""


def _moving(now: NDArray[np.float64], prev: NDArray[np.float64], step_m: tuple[float, float]
            ) -> NDArray[np.bool_]:
    """``(N,)`` True for the points ``now`` ``(N, 2)`` whose nearest point of ``prev``
    ``(P, 2)`` (the same agent's previous frame, in the same frame) lies ``step_m``
    ``(lo, hi)`` metres away (nearer: still; farther: new)."""
    if not len(now) or not len(prev):
        return np.zeros(len(now), dtype=bool)
    nearest = np.linalg.norm(now[:, None] - prev[None], axis=2).min(axis=1)
    return (nearest >= step_m[0]) & (nearest < step_m[1])


def _apply(T: NDArray[np.float64], points: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(n, 2)`` points moved by ``T`` ``(3, 3)``."""
    return points @ T[:2, :2].T + T[:2, 2]


@dataclass(frozen=True)
class _WindowTerms:
    """The evidence of K hypotheses on every frame of the window, term by term. The boxes of
    all frames are concatenated, oldest frame first: ego boxes ``N`` in all, collaborator
    boxes ``M``."""

    n_frames: int
    """F, the frames of the window."""
    k: NDArray[np.int64]
    """``(P,)`` the hypothesis of each matched pair."""
    u: NDArray[np.int64]
    """``(P,)`` its ego box (index into the concatenated ego boxes)."""
    v: NDArray[np.int64]
    """``(P,)`` its collaborator box (index into the concatenated collaborator boxes)."""
    frame: NDArray[np.int64]
    """``(P,)`` its frame (0: the oldest)."""
    pair_llr: NDArray[np.float64]
    """``(P,)`` its evidence (nats)."""
    ego_frame: NDArray[np.int64]
    """``(N,)`` the frame of each ego box."""
    collab_frame: NDArray[np.int64]
    """``(M,)`` the frame of each collaborator box."""
    ego_unexplained: NDArray[np.bool_]
    """``(K, N)`` ego boxes the collaborator should have seen, unmatched."""
    collab_unexplained: NDArray[np.bool_]
    """``(K, M)`` the same for the collaborator's boxes."""

    def newest(self, K: int, cfg: AcceptanceConfig) -> tuple[NDArray[np.float64],
                                                           NDArray[np.int64]]:
        """``(K,)`` the newest frame's evidence (nats), as
        :meth:`~freealign.scoring.PairTables.log_likelihood_ratio` weighs it, and ``(K,)`` its
        matches."""
        last = self.n_frames - 1
        sel = self.frame == last
        n_unexplained = (self.ego_unexplained[:, self.ego_frame == last].sum(axis=1)
                         + self.collab_unexplained[:, self.collab_frame == last].sum(axis=1))
        return (np.bincount(self.k[sel], weights=self.pair_llr[sel], minlength=K)
                + unexplained_log_likelihood_ratio(n_unexplained, cfg),
                np.bincount(self.k[sel], minlength=K))


def _window_terms(views: list[_View], T_then: NDArray[np.float64],
                  partners: list[NDArray[np.int64]]) -> _WindowTerms:
    """The terms of :meth:`~freealign.scoring.PairTables.log_likelihood_ratio` on every view:
    ``T_then`` ``(F, K, 3, 3)`` the hypotheses in each view's frames, ``partners`` the F
    ``(K, n_f)`` associations under them."""
    acc = views[-1].tables.acceptance
    n = np.array([v.tables.ga.n_nodes for v in views])
    m = np.array([v.tables.gb.n_nodes for v in views])
    off_b = np.concatenate([[0], np.cumsum(m)[:-1]])
    off_t = np.concatenate([[0], np.cumsum(n * m)[:-1]])
    frames = np.arange(len(views))
    ego_frame, collab_frame = np.repeat(frames, n), np.repeat(frames, m)
    ca = np.concatenate([v.tables.ga.centres for v in views])
    cb = np.concatenate([v.tables.gb.centres for v in views])
    partner = np.concatenate(partners, axis=1)
    k, u = np.nonzero(partner >= 0)
    f = ego_frame[u]
    v_local = partner[k, u]
    v = off_b[f] + v_local
    pair = off_t[f] + (u - (np.cumsum(n) - n)[f]) * m[f] + v_local
    Tk = T_then[f, k]
    res_x = ca[u, 0] - (Tk[:, 0, 0] * cb[v, 0] + Tk[:, 0, 1] * cb[v, 1] + Tk[:, 0, 2])
    res_y = ca[u, 1] - (Tk[:, 1, 0] * cb[v, 0] + Tk[:, 1, 1] * cb[v, 1] + Tk[:, 1, 2])
    theta = wrap_half_turn(np.arctan2(Tk[:, 1, 0], Tk[:, 0, 0]))
    yaw = np.concatenate([v.tables.yaw_diff.ravel() for v in views])[pair]
    reliable = np.concatenate([v.tables.pair_reliable.ravel() for v in views])[pair]
    size = np.concatenate([v.tables.size_diff.ravel() for v in views])[pair]
    gate = np.array([v.tables.gate_m for v in views])[f]
    noise = np.array([v.tables.noise_m for v in views])[f]
    heading = np.where(reliable, half_turn_distance(yaw, theta), np.nan)
    pair_llr = match_log_likelihood_ratio(np.sqrt(res_x**2 + res_y**2), heading, size, gate,
                                          noise, acc)
    radius2 = acc.visibility_radius_m**2
    origin = T_then[:, :, :2, 2]
    near_a = ((ca[None] - np.swapaxes(origin[ego_frame], 0, 1)) ** 2).sum(axis=2) < radius2
    Tb = np.swapaxes(T_then[collab_frame], 0, 1)
    mx = Tb[:, :, 0, 0] * cb[:, 0] + Tb[:, :, 0, 1] * cb[:, 1] + Tb[:, :, 0, 2]
    my = Tb[:, :, 1, 0] * cb[:, 0] + Tb[:, :, 1, 1] * cb[:, 1] + Tb[:, :, 1, 2]
    matched_b = np.zeros(mx.shape, dtype=bool)
    matched_b[k, v] = True
    return _WindowTerms(len(views), k, u, v, f, pair_llr, ego_frame, collab_frame,
                        near_a & (partner < 0), (mx**2 + my**2 < radius2) & ~matched_b)


def _link_tracks(prev: NDArray[np.float64], prev_track: NDArray[np.int64],
                 now: NDArray[np.float64], link_m: float, next_id: int
                 ) -> tuple[NDArray[np.int64], int]:
    """Track ids ``(n,)`` of the boxes ``now`` ``(n, 2)``: a box continues the track of its
    mutual nearest box of ``prev`` ``(p, 2)`` (moved into the same frame) when they lie within
    ``link_m`` (m); the others start new tracks, numbered from ``next_id``. Returns the ids and
    the next free id."""
    if active_kernel() == "numba":
        track, next_id = compiled_kernels().link_tracks(
            np.ascontiguousarray(prev, dtype=np.float64), prev_track.astype(np.int64),
            np.ascontiguousarray(now, dtype=np.float64), float(link_m**2), int(next_id))
        return track, int(next_id)
    track = np.full(len(now), -1, dtype=np.int64)
    if len(now) and len(prev):
        d2 = ((now[:, None, :] - prev[None, :, :]) ** 2).sum(axis=2)
        to_prev = np.argmin(d2, axis=1)
        rows = np.arange(len(now))
        linked = (np.argmin(d2, axis=0)[to_prev] == rows) & (d2[rows, to_prev] <= link_m**2)
        track[linked] = prev_track[to_prev[linked]]
    new = track < 0
    track[new] = next_id + np.arange(int(new.sum()))
    return track, next_id + int(new.sum())


def _leaders(points: NDArray[np.float64], radius2: float) -> tuple[NDArray[np.int64], int]:
    """Cluster ids ``(P,)`` of ``(P, 2)`` points and their number: each point joins the first
    point (in order) within ``sqrt(radius2)`` (m) of it."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64), 0
    if active_kernel() == "numba":
        return compiled_kernels().leaders(np.ascontiguousarray(points, dtype=np.float64),
                                          float(radius2))
    d2 = ((points[:, None, :] - points[None, :, :]) ** 2).sum(axis=2)
    first = np.argmax(d2 <= radius2, axis=1)
    _, ids = np.unique(first, return_inverse=True)
    return ids.astype(np.int64), int(ids.max()) + 1


def _side_terms(hyp: NDArray[np.int64], frame: NDArray[np.int64], pts: NDArray[np.float64],
                llr: NDArray[np.float64], matched: NDArray[np.bool_], K: int, F: int,
                radius2: float, miss: float, with_llr: bool, totals: NDArray[np.float64],
                objects: NDArray[np.int64]) -> None:
    """One side's terms of :func:`_object_evidence`, added into ``totals`` ``(K, F)`` (and,
    ``with_llr``, the matched objects into ``objects``); the numpy reference of
    :func:`freealign._numba.object_evidence`. Observations ``(P,)``: hypothesis, frame, point
    ``(P, 2)``, pair evidence, matched."""
    for j in range(K):
        sel = hyp == j
        if not sel.any():
            continue
        c, n_c = _leaders(pts[sel], radius2)
        fr, m = frame[sel], matched[sel]
        n_match = np.zeros((n_c, F))
        n_any = np.zeros((n_c, F))
        np.add.at(n_match, (c, fr), m)
        np.add.at(n_any, (c, fr), 1.0)
        n_match = np.cumsum(n_match[:, ::-1], axis=1)[:, ::-1]
        n_any = np.cumsum(n_any[:, ::-1], axis=1)[:, ::-1]
        totals[j] += miss * ((n_match == 0) & (n_any > 0)).sum(axis=0)
        if with_llr:
            s_llr = np.zeros((n_c, F))
            np.add.at(s_llr, (c, fr), llr[sel] * m)
            s_llr = np.cumsum(s_llr[:, ::-1], axis=1)[:, ::-1]
            has = n_match > 0
            totals[j] += np.where(has, s_llr / np.maximum(n_match, 1.0), 0.0).sum(axis=0)
            objects[j] = has.sum(axis=0)


@dataclass(frozen=True)
class _SideTracks:
    """One agent's boxes over the window: every view's, concatenated oldest view first (N in
    all), moved into the agent's present frame by its odometry, and their tracks (U)."""

    places: NDArray[np.float64]
    """``(N, 2)`` where each box stands for the evidence (m): with
    :attr:`LinkConfig.track_objects`, where the newest box of its track is; else where it
    was seen."""
    track: NDArray[np.int64]
    """``(N,)`` each box's track, 0 to U - 1 (each box its own without ``track_objects``)."""
    velocity: NDArray[np.float64]
    """``(U, 2)`` each track's velocity (m per frame): from its oldest to its newest box."""
    span: NDArray[np.int64]
    """``(U,)`` the frames between them (0: seen once, no velocity)."""

    def moving(self, step_m: float) -> NDArray[np.bool_]:
        """``(U,)`` the tracks that move ``step_m`` (m) per frame or more."""
        return (self.span > 0) & (np.linalg.norm(self.velocity, axis=1) >= step_m)


def _side_tracks(views: list[_View], side: str, track: bool) -> _SideTracks:
    """The :class:`_SideTracks` of ``side`` ("ego" or "collab"); ``track``:
    :attr:`LinkConfig.track_objects`."""
    if active_kernel() == "numba":
        ego = side == "ego"
        centres = [v.tables.ga.centres if ego else v.tables.gb.centres for v in views]
        ids = np.concatenate([v.ego_track if ego else v.collab_track for v in views]
                             ) if track else np.zeros(0, dtype=np.int64)
        return _SideTracks(*compiled_kernels().side_tracks(
            np.concatenate(centres), np.cumsum([0] + [len(c) for c in centres]),
            np.stack([v.ego_from if ego else v.collab_from for v in views]),
            ids.astype(np.int64), bool(track)))
    now = np.concatenate([_apply(v.ego_from, v.tables.ga.centres) if side == "ego"
                          else _apply(v.collab_from, v.tables.gb.centres) for v in views])
    if not track or not len(now):
        return _SideTracks(now, np.arange(len(now)), np.zeros((len(now), 2)),
                           np.zeros(len(now), dtype=np.int64))
    ids = np.concatenate([v.ego_track if side == "ego" else v.collab_track for v in views])
    frame = np.repeat(np.arange(len(views)), [v.tables.ga.n_nodes if side == "ego"
                                              else v.tables.gb.n_nodes for v in views])
    # oldest view first and one box per track and view: a track's first box in a stable sort
    # by track is its oldest, its last its newest
    order = np.argsort(ids, kind="stable")
    starts = np.flatnonzero(np.r_[True, ids[order][1:] != ids[order][:-1]])
    lengths = np.diff(np.r_[starts, len(order)])
    oldest, newest = order[starts], order[starts + lengths - 1]
    inverse = np.empty(len(ids), dtype=np.int64)
    inverse[order] = np.repeat(np.arange(len(starts)), lengths)
    span = frame[newest] - frame[oldest]
    velocity = (now[newest] - now[oldest]) / np.maximum(span, 1)[:, None]
    return _SideTracks(now[newest][inverse], inverse, velocity, span)


def _velocity_evidence(terms: _WindowTerms, ego: _SideTracks, collab: _SideTracks,
                       T: NDArray[np.float64], noise_m: float, cfg: LinkConfig
                       ) -> NDArray[np.float64]:
    """``(P,)`` the velocity evidence (nats) of each matched pair of ``terms`` under its
    hypothesis ``T`` ``(K, 3, 3)`` (now) (:attr:`LinkConfig.velocity_evidence`): the log
    likelihood ratio of the ego track's velocity given the collaborator track's, turned by
    the pose, against the ego's velocities over its own tracks, with ``noise_m`` (m) the centre
    noise of a track's ends. 0 where a track has no velocity or neither moves."""
    out = np.zeros(len(terms.k))
    if not len(terms.k):
        return out
    if active_kernel() == "numba":
        return compiled_kernels().velocity_evidence(
            terms.k, terms.u, terms.v, np.ascontiguousarray(T, dtype=np.float64), ego.track,
            ego.velocity, ego.span, collab.track, collab.velocity, collab.span,
            float(cfg.moving_step_m[0]), float(noise_m), float(cfg.velocity_floor_m),
            float(cfg.velocity_outlier_share))
    te, tc = ego.track[terms.u], collab.track[terms.v]
    mine = ego.velocity[te]
    turned = np.einsum("pij,pj->pi", T[terms.k, :2, :2], collab.velocity[tc])
    lo = cfg.moving_step_m[0]
    use = ((ego.span[te] > 0) & (collab.span[tc] > 0)
           & (ego.moving(lo)[te] | collab.moving(lo)[tc]))
    if not use.any():
        return out
    var = (2.0 * noise_m**2 / np.maximum(ego.span[te[use]], 1) ** 2
           + 2.0 * noise_m**2 / np.maximum(collab.span[tc[use]], 1) ** 2
           + cfg.velocity_floor_m**2)
    # the ego's tracks that have a velocity, each once: what an ego velocity drawn by chance is
    pool = ego.velocity[ego.span > 0]
    mine, turned = mine[use], turned[use]

    def density(d2: NDArray[np.float64], var: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.exp(-0.5 * d2 / var) / (2.0 * np.pi * var)

    under_pose = density(((mine - turned) ** 2).sum(axis=1), var)
    by_chance = density(((mine[:, None] - pool[None]) ** 2).sum(axis=2), var[:, None]).mean(axis=1)
    share = cfg.velocity_outlier_share
    out[use] = np.log((1.0 - share) * under_pose / by_chance + share)
    return out


def _object_evidence(terms: _WindowTerms, sides: dict[str, _SideTracks], K: int,
                     cfg: LinkConfig, pair_llr: NDArray[np.float64],
                     acceptance: AcceptanceConfig
                     ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Windowed evidence ``(K,)`` (nats) of each hypothesis and the distinct objects it matches
    ``(K,)``.

    Every observation (a matched pair, an unexplained box) of each frame is moved into the
    present with the odometry, to where the newest observation of its box's track is (with
    :attr:`LinkConfig.track_objects`; else to where it was); observations of one place
    (``same_object_m``) are one object. An object counts once: a matched one by the mean
    evidence of its pairs, an unexplained one (never matched in the frames counted) by one
    unexplained box's evidence. The evidence is the largest such sum over the suffixes of the
    window (oldest frame first) that end now. ``sides``: the ego's and the collaborator's
    :class:`_SideTracks` ("ego", "collab"); ``pair_llr`` ``(P,)`` the matched pairs' evidence
    (nats); ``acceptance`` weighs an unexplained box (the newest frame's, at the link's miss
    rate)."""
    F = terms.n_frames
    miss = float(unexplained_log_likelihood_ratio(1, acceptance))
    totals = np.zeros((K, F))
    objects = np.zeros((K, F), dtype=np.int64)
    compiled = active_kernel() == "numba"
    for side in ("ego", "collab"):
        places = sides[side].places
        box, box_frame, unexplained = ((terms.u, terms.ego_frame, terms.ego_unexplained)
                                       if side == "ego" else
                                       (terms.v, terms.collab_frame, terms.collab_unexplained))
        if compiled:
            compiled_kernels().side_object_evidence(
                terms.k, terms.frame, box, box_frame, unexplained,
                np.ascontiguousarray(places, dtype=np.float64),
                np.ascontiguousarray(pair_llr, dtype=np.float64), K, F,
                float(cfg.same_object_m**2), miss, side == "ego", totals, objects)
            continue
        ku, bu = np.nonzero(unexplained)
        frame = np.concatenate([terms.frame, box_frame[bu]])
        matched = np.arange(len(frame)) < len(terms.k)
        # newest frame first, its matched pairs before its unexplained boxes: an object's
        # leader is its newest view
        order = np.argsort((F - 1 - frame) * 2 + ~matched, kind="stable")
        _side_terms(np.concatenate([terms.k, ku])[order], frame[order],
                   np.ascontiguousarray(places[np.concatenate([box, bu])][order]),
                   np.concatenate([pair_llr, np.zeros(len(ku))])[order], matched[order],
                   K, F, float(cfg.same_object_m**2), miss, side == "ego", totals, objects)
    best = np.argmax(totals, axis=1)
    rows = np.arange(K)
    return totals[rows, best], objects[rows, best]


def _joint_fit(hyp: NDArray[np.int64], src: NDArray[np.float64], dst: NDArray[np.float64],
               T: NDArray[np.float64]) -> NDArray[np.float64]:
    """``(K, 3, 3)`` least-squares rigid fits, one per hypothesis, of the pooled pairs
    ``src`` -> ``dst`` ``(P, 2)`` (collaborator-now and ego-now points) of hypothesis ``hyp``
    ``(P,)``; ``T[k]`` is kept where hypothesis k has fewer than 3 pairs."""
    K = len(T)
    n = np.bincount(hyp, minlength=K).astype(np.float64)
    safe = np.maximum(n, 1.0)
    ca = np.stack([np.bincount(hyp, src[:, i], K) for i in (0, 1)], axis=1) / safe[:, None]
    cb = np.stack([np.bincount(hyp, dst[:, i], K) for i in (0, 1)], axis=1) / safe[:, None]
    a, b = src - ca[hyp], dst - cb[hyp]
    theta = np.arctan2(np.bincount(hyp, a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0], K),
                       np.bincount(hyp, a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1], K))
    c, s = np.cos(theta), np.sin(theta)
    fit = np.zeros_like(T)
    fit[:, 0, 0], fit[:, 0, 1], fit[:, 1, 0], fit[:, 1, 1] = c, -s, s, c
    fit[:, 0, 2] = cb[:, 0] - (c * ca[:, 0] - s * ca[:, 1])
    fit[:, 1, 2] = cb[:, 1] - (s * ca[:, 0] + c * ca[:, 1])
    fit[:, 2, 2] = 1.0
    return np.where((n >= 3)[:, None, None], fit, T)


def _window_compiled(views: list[_View], T: NDArray[np.float64], rounds: int
                     ) -> tuple[NDArray[np.float64], list[NDArray[np.int64]], _WindowTerms]:
    """The refit, association and evidence terms of :meth:`LinkTracker._score` on the
    compiled kernels (:func:`freealign._numba.window_refit`, ``window_terms``): the refitted
    ``T`` ``(K, 3, 3)``, each view's partners ``(K, n_f)`` and :func:`_window_terms`."""
    kernels = compiled_kernels()
    tables = [v.tables for v in views]
    n_off = np.cumsum([0] + [t.ga.n_nodes for t in tables])
    m_off = np.cumsum([0] + [t.gb.n_nodes for t in tables])
    t_off = np.cumsum([0] + [t.ga.n_nodes * t.gb.n_nodes for t in tables])
    ego_to = np.stack([v.ego_to for v in views])
    collab_from = np.stack([v.collab_from for v in views])
    args = (np.concatenate([t.ga.centres for t in tables]),
            np.concatenate([t.gb.centres for t in tables]), n_off, m_off)
    per_view = [t.association_arguments for t in tables]
    node_ok, reliable, yaw_diff = (np.concatenate([a[i].ravel() for a in per_view])
                                   for i in range(3))
    tables_args = (node_ok, reliable, yaw_diff, t_off, *(np.array([a[i] for a in per_view])
                                                         for i in range(3, 6)))
    T = np.ascontiguousarray(T, dtype=np.float64)
    if rounds:
        ego_from = np.stack([v.ego_from for v in views])
        for _ in range(rounds):
            T = kernels.window_refit(T, ego_to, collab_from, ego_from, *args, *tables_args)
    T_then = kernels.window_transforms(ego_to, T, collab_from)
    partner = kernels.window_associate(*args, T_then, *tables_args)
    acc = tables[-1].acceptance
    consts = np.array([match_llr_constants(t.gate_m, t.noise_m, acc) for t in tables])
    k, u, v, frame, llr, ego_frame, ego_unexplained, collab_unexplained = kernels.window_terms(
        *args, T_then, partner, reliable, yaw_diff,
        np.concatenate([t.size_diff.ravel() for t in tables]), t_off, consts,
        float(acc.heading_outlier_rate), float(acc.min_match_llr),
        float(acc.visibility_radius_m**2))
    collab_frame = np.repeat(np.arange(len(views)), np.diff(m_off))
    terms = _WindowTerms(len(views), k, u, v, frame, llr, ego_frame, collab_frame,
                         ego_unexplained, collab_unexplained)
    return T, [partner[:, n_off[f]:n_off[f + 1]] for f in range(len(views))], terms


class LinkTracker:
    """The pose of one (ego, collaborator) link from the stream of its frames (see the module
    docstring for the method).

    Args:
        config: :class:`LinkConfig`; None for the defaults.

    Raises:
        ValueError: ``config`` is not a :class:`LinkConfig` or None.
    """

    def __init__(self, config: LinkConfig | None = None):
        cfg = LinkConfig() if config is None else config
        if not isinstance(cfg, LinkConfig):
            raise ValueError(f"config: expected LinkConfig or None, got {type(cfg).__name__}")  # noqa: TRY004 (bad input is ValueError)
        check_config(cfg.align)
        self.config = cfg
        self._views: deque[_View] = deque(maxlen=cfg.window_frames)
        self._noise = NoiseEstimate(prior_m=cfg.align.centre_noise_m)
        self._misses = MissRateEstimate(prior_rate=cfg.align.acceptance.miss_rate_true)
        self._working: dict[tuple[float, float], AlignConfig] = {
            (cfg.align.centre_noise_m, cfg.align.acceptance.miss_rate_true): cfg.align}
        # the lag vote's temporal search weighs misses at the prior, without align's
        # miss-rate level, and does not climb the noise ladder's steps (its first level and
        # max_centre_noise_m only): the link learns its own rate and noise
        # (calibrate_miss_rate, calibrate_noise), and the extra searches of every buffered
        # frame cost a live node its real time
        self._vote_align = replace(cfg.align, max_miss_rate=None, noise_step=None)
        self._hypotheses: list[_Hypothesis] = []
        self._accepted: _Hypothesis | None = None
        self._last_time_s: float | None = None
        self._frames_since_full = 0
        self._started = False
        self._lag_votes: deque[int] = deque(maxlen=cfg.window_frames)
        self._lag_guess: int | None = None
        """The buffered frame of the last successful temporal search; None before one."""
        self._used_from_now: NDArray[np.float64] | None = None
        self._updates_since_vote = 0
        self._next_track = 0

    @property
    def n_hypotheses(self) -> int:
        """Pose hypotheses held now."""
        return len(self._hypotheses)

    @property
    def lag_frames(self) -> int:
        """The lag (ego frames) :meth:`update_buffered` pairs messages with now: the median of
        the temporal search's recent observable votes; before the first, the buffered frame its
        last successful search chose (0 before any)."""
        if self._lag_votes:
            return int(np.median(self._lag_votes))
        return 0 if self._lag_guess is None else self._lag_guess

    def reset(self) -> None:
        """Forget every hypothesis, the window and the lag votes (the next update starts the
        link afresh)."""
        self._views.clear()
        self._hypotheses = []
        self._accepted = None
        self._frames_since_full = 0
        self._started = False
        self._lag_votes.clear()
        self._lag_guess = None
        self._used_from_now = None
        self._updates_since_vote = 0

    def update_buffered(
        self,
        ego_history: Sequence[ArrayLike],
        collab_boxes: ArrayLike,
        *,
        ego_odometry: Sequence[ArrayLike],
        ego_motion: ArrayLike | None,
        collab_motion: ArrayLike | None,
        period_s: float = 0.1,
        ego_labels_history: Sequence[ArrayLike | None] | None = None,
        ego_scores_history: Sequence[ArrayLike | None] | None = None,
        collab_labels: ArrayLike | None = None,
        collab_scores: ArrayLike | None = None,
        timestamp_s: float | None = None,
    ) -> LinkResult:
        """:meth:`update` for a message that may be late: pair it with the ego's buffered frame
        of its capture time (module docstring, *Lag*). The temporal search that votes for the
        lag runs at ``config.align`` without its miss-rate level and noise ladder steps
        (``max_miss_rate=None``, ``noise_step=None``): the link learns its own rate and noise.

        Args:
            ego_history: ``L`` arrays ``(N_k, 7)``, the ego's recent frames, newest first (as
                :func:`~freealign.temporal.search.align_temporal` takes them).
            collab_boxes: ``(M, 7)`` in the collaborator's frame at its capture time.
            ego_odometry: ``L`` transforms ``T_egoNow_from_egoK``, index 0 the identity.
            ego_motion: ``T_egoPrev_from_egoNow``, the ego's motion between the current frames
                (index 0) of this call and of the previous one; None on the first.
            collab_motion: ``T_collabPrev_from_collabNow`` between the capture times of the
                previous message and this one (the collaborator sends it).
            period_s: time between buffered frames (s).
            ego_labels_history, ego_scores_history: optional per-frame labels / scores.
            collab_labels, collab_scores: optional ``(M,)`` labels / scores.
            timestamp_s: the message's time (s), as in :meth:`update`.

        Returns:
            :class:`LinkResult` whose ``transform`` (and ``estimate``) is
            ``T_egoNow_from_collabCapture`` (the ego now, index 0 of ``ego_history``) and whose
            ``lag_frames`` is the buffered frame the message was paired with.

        Raises:
            ValueError: as :func:`~freealign.temporal.search.align_temporal` and
                :meth:`update`.
        """
        cfg = self.config
        check_sequence(ego_history, "ego_history")
        n = len(ego_history)
        if n == 0:
            raise ValueError("ego_history: expected at least the current frame, got none")
        check_sequence(ego_odometry, "ego_odometry")
        if len(ego_odometry) != n:
            raise ValueError(f"ego_odometry: expected {n} transforms (one per buffered frame), "
                             f"got {len(ego_odometry)}")
        odometry = [_motion(T, f"ego_odometry[{k}]") for k, T in enumerate(ego_odometry)]
        bad = next((T for T in odometry if not isinstance(T, np.ndarray)), None)
        if bad is not None:
            self.reset()
            what = bad or "ego_odometry has a None entry"
            return self._nothing(f"reset: {what}", f"reset: {what}")
        if not np.allclose(odometry[0], np.eye(3), atol=1e-6):
            raise ValueError(f"ego_odometry[0]: expected the identity (the current frame), got "
                             f"{odometry[0].tolist()}")
        M_ego = _motion(ego_motion, "ego_motion")
        labels = per_frame(ego_labels_history, n, "ego_labels_history")
        scores = per_frame(ego_scores_history, n, "ego_scores_history")
        vote = (not self._lag_votes or self._accepted is None
                or self._updates_since_vote + 1 >= cfg.full_search_every_frames)
        if vote and n > 1:
            self._updates_since_vote = 0
            temporal = align_temporal(ego_history, collab_boxes, odometry, period_s=period_s,
                                      ego_labels_history=labels, ego_scores_history=scores,
                                      collab_labels=collab_labels, collab_scores=collab_scores,
                                      config=self._vote_align)
            if temporal.success:
                # the lag is known (observable: a vote) or barely matters (static objects:
                # the search's best frame is kept as a guess until a vote comes)
                self._lag_guess = int(temporal.lag)
                if temporal.lag_observable:
                    self._lag_votes.append(int(temporal.lag))
        else:
            self._updates_since_vote += 1
        k = min(self.lag_frames, n - 1)
        used_from_now = _inverse(odometry[k])  # T_egoK_from_egoNow
        # the ego's motion between the frames the tracker works on (this call's and the last's);
        # an unknown or broken ego_motion goes to update() as it came, which resets the link
        motion = (self._used_from_now @ M_ego @ odometry[k]
                  if isinstance(M_ego, np.ndarray) and self._used_from_now is not None
                  else ego_motion)
        res = self.update(ego_history[k], collab_boxes, ego_motion=motion,
                          collab_motion=collab_motion,
                          ego_labels=labels[k], collab_labels=collab_labels,
                          ego_scores=scores[k],
                          collab_scores=collab_scores, timestamp_s=timestamp_s)
        self._used_from_now = used_from_now
        now = odometry[k]
        if res.success and self._lag_guess is None and n > 1:
            # no buffered frame has aligned yet: the frame paired with the message is a guess,
            # and moving objects seen at another time pull the pose off by their motion
            return replace(res, success=False, transform=np.eye(3), estimate=now @ res.estimate,
                           lag_frames=k, reason="unconfirmed: the message's lag is not known "
                           "yet (no buffered ego frame has aligned with the link)")
        return replace(res, transform=now @ res.transform if res.success else np.eye(3),
                       estimate=now @ res.estimate, lag_frames=k)

    def update(
        self,
        ego_boxes: ArrayLike,
        collab_boxes: ArrayLike,
        *,
        ego_motion: ArrayLike | None,
        collab_motion: ArrayLike | None,
        ego_labels: ArrayLike | None = None,
        collab_labels: ArrayLike | None = None,
        ego_scores: ArrayLike | None = None,
        collab_scores: ArrayLike | None = None,
        timestamp_s: float | None = None,
    ) -> LinkResult:
        """Take the link's next frame and say whether its pose can be trusted now.

        Args:
            ego_boxes: ``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` in the ego's frame now (m, rad).
            collab_boxes: ``(M, 7)`` in the collaborator's frame now.
            ego_motion: the ego's odometry since its previous frame of the link,
                ``T_egoPrev_from_egoNow`` (``(3, 3)`` or ``(4, 4)``); None (or the identity) on
                the first frame. None on a later frame means the motion is unknown: every
                hypothesis is dropped.
            collab_motion: the collaborator's, ``T_collabPrev_from_collabNow``, the same way.
            ego_labels, collab_labels: optional ``(N,)`` / ``(M,)`` integer classes.
            ego_scores, collab_scores: optional ``(N,)`` / ``(M,)`` confidences.
            timestamp_s: the frame's time (s), optional; a gap beyond ``max_gap_s`` or a step
                back in time starts the link afresh.

        Returns:
            :class:`LinkResult`.

        Raises:
            ValueError: malformed boxes, labels or scores of the wrong length, a motion that is
                not a ``(3, 3)`` / ``(4, 4)`` rigid transform, a non-finite timestamp.
        """
        cfg = self.config
        acfg = cfg.align
        B_ego = as_boxes(ego_boxes, "ego_boxes", max_boxes=acfg.max_boxes)
        B_col = as_boxes(collab_boxes, "collab_boxes", max_boxes=acfg.max_boxes)
        # checked above and here: the graphs are built without checking them again; each
        # object once (a box seen twice would count as one the other agent missed)
        ga = graph_of_checked(
            B_ego, labels=as_per_box(ego_labels, len(B_ego), "ego_labels", int),
            scores=as_per_box(ego_scores, len(B_ego), "ego_scores", float),
        ).distinct(acfg.duplicate_fraction)
        gb = graph_of_checked(
            B_col, labels=as_per_box(collab_labels, len(B_col), "collab_labels", int),
            scores=as_per_box(collab_scores, len(B_col), "collab_scores", float),
        ).distinct(acfg.duplicate_fraction)
        M_ego = _motion(ego_motion, "ego_motion")
        M_col = _motion(collab_motion, "collab_motion")
        time_s = None if timestamp_s is None else finite_float(timestamp_s, "timestamp_s")

        dropped = self._check_continuity(M_ego, M_col, time_s)
        if dropped is not None:
            self.reset()
        self._last_time_s = time_s if time_s is not None else self._last_time_s
        first = not self._started
        self._started = True
        E = np.eye(3) if first or not isinstance(M_ego, np.ndarray) else M_ego
        C = np.eye(3) if first or not isinstance(M_col, np.ndarray) else M_col

        node_ok = node_compatibility(ga, gb, max_size_ratio=acfg.max_size_ratio)
        work = self._working_config()
        tables = PairTables(ga, gb, node_ok, gate_m=work.gate_m, noise_m=work.centre_noise_m,
                            heading_tolerance_deg=work.heading_tolerance_deg,
                            acceptance=work.acceptance)
        self._advance(tables, E, C)

        new, rival_T, rival_llr = self._search(ga, gb, node_ok, tables, work)
        pool = self._hypotheses + [_Hypothesis(T) for T in new]
        if not pool:
            return self._nothing("no_hypothesis: the search found no common subgraph", dropped)
        scores, sides = self._score(np.stack([h.T for h in pool]))
        for h, T in zip(pool, scores.T, strict=True):
            h.T = T
        keep = self._deduplicate(pool, scores)
        pool = [pool[k] for k in keep]
        scores = _Scores(*(getattr(scores, f)[keep] for f in
                           ("T", "evidence", "frame_evidence", "n_matches", "n_objects",
                            "partner")))

        for h, e in zip(pool, scores.frame_evidence, strict=True):
            h.unconfirmed = h.unconfirmed + 1 if e < cfg.drop_evidence_nats else 0
        alive = [k for k, h in enumerate(pool) if h.unconfirmed < cfg.drop_after_frames]
        if self._accepted is not None and self._accepted not in [pool[k] for k in alive]:
            dropped = dropped or (
                f"dropped: the accepted pose's evidence was below {cfg.drop_evidence_nats} "
                f"nats on {cfg.drop_after_frames} frames in a row"
                if self._accepted in pool else "dropped: the accepted pose left the set")
            self._accepted = None
        order = sorted(alive, key=lambda k: -scores.evidence[k])[:cfg.max_hypotheses]
        self._hypotheses = [pool[k] for k in order]
        for h in self._hypotheses:
            h.age += 1
        if not order:
            return self._nothing("no_hypothesis: every hypothesis was dropped", dropped)
        return self._decide(pool, scores, sides, order, rival_T, rival_llr, dropped)

    def _check_continuity(self, M_ego: NDArray | None | str, M_col: NDArray | None | str,
                          time_s: float | None) -> str | None:
        """Why the link must start afresh now, or None."""
        if not self._started:
            return None
        for name, M in (("ego_motion", M_ego), ("collab_motion", M_col)):
            if isinstance(M, str):
                return f"reset: {M}"
            if M is None:
                return f"reset: {name} is unknown (None after the first frame)"
            step = float(np.hypot(M[0, 2], M[1, 2]))
            if step > self.config.max_motion_m:
                return (f"reset: {name} moves {step:.0f} m > max_motion_m = "
                        f"{self.config.max_motion_m:g}")
        if time_s is not None and self._last_time_s is not None:
            gap = time_s - self._last_time_s
            if gap < 0:
                return f"reset: timestamp_s went back by {-gap:.3f} s"
            if gap > self.config.max_gap_s:
                return f"reset: gap of {gap:.2f} s > max_gap_s = {self.config.max_gap_s:g}"
        return None

    def _advance(self, tables: PairTables, E: NDArray, C: NDArray) -> None:
        """Carry the window and the hypotheses into the new frame and add it."""
        E_inv, C_inv = _inverse(E), _inverse(C)
        for v in self._views:
            v.ego_from = E_inv @ v.ego_from
            v.ego_to = v.ego_to @ E
            v.collab_from = C_inv @ v.collab_from
        for h in self._hypotheses:
            h.T = E_inv @ h.T @ C
        view = _View(tables, np.eye(3), np.eye(3))
        cfg = self.config
        if self._views and (cfg.track_objects or cfg.stale_nats > -np.inf):
            prev = self._views[-1]  # its boxes in the new frame, each agent's own odometry
            ego_before = _apply(prev.ego_from, prev.tables.ga.centres)
            collab_before = _apply(prev.collab_from, prev.tables.gb.centres)
        else:
            prev, ego_before, collab_before = None, np.zeros((0, 2)), np.zeros((0, 2))
        if cfg.track_objects:
            view.ego_track, self._next_track = _link_tracks(
                ego_before, view.ego_track if prev is None else prev.ego_track,
                tables.ga.centres, cfg.moving_step_m[1], self._next_track)
            view.collab_track, self._next_track = _link_tracks(
                collab_before, view.collab_track if prev is None else prev.collab_track,
                tables.gb.centres, cfg.moving_step_m[1], self._next_track)
        if prev is not None and cfg.stale_nats > -np.inf:
            view.ego_moving = _moving(tables.ga.centres, ego_before, cfg.moving_step_m)
            view.collab_moving = _moving(tables.gb.centres, collab_before, cfg.moving_step_m)
        self._views.append(view)

    def _motion_evidence(self, T: NDArray[np.float64]) -> tuple[float, int, int]:
        """The motion evidence (nats) of the pose ``T`` (now) over the window, with the moving
        objects in the common view and those matched (:attr:`LinkConfig.stale_nats`). The
        match rates (:attr:`LinkConfig.moving_match_rates`, measured at
        ``align.acceptance.miss_rate_true``) scale with the share of boxes the link's detectors
        report: ``(1 - miss) / (1 - miss_rate_true)`` at the link's miss rate."""
        cfg = self.config
        reported = ((1.0 - self._views[-1].tables.acceptance.miss_rate_true)
                    / (1.0 - cfg.align.acceptance.miss_rate_true))
        present, stale = (rate * reported for rate in cfg.moving_match_rates)
        n_moving = n_matched = 0
        for v in self._views:
            if v.ego_moving is None or v.collab_moving is None:
                continue
            ego, col = v.tables.ga.centres, v.tables.gb.centres
            if not len(ego) or not len(col):
                continue
            T_then = v.ego_to @ T @ v.collab_from
            moved = _apply(T_then, col)
            ego_range = float(np.linalg.norm(ego, axis=1).max())
            col_range = float(np.linalg.norm(col, axis=1).max())
            to_col = np.linalg.norm(ego - T_then[:2, 2], axis=1)
            to_ego = np.linalg.norm(moved, axis=1)
            ego_in = v.ego_moving & (to_col < col_range) & (to_col > _OWN_BODY_M)
            col_in = v.collab_moving & (to_ego < ego_range) & (to_ego > _OWN_BODY_M)
            near = np.linalg.norm(ego[:, None] - moved[None], axis=2) < 2.0 * cfg.same_object_m
            n_moving += int(ego_in.sum() + col_in.sum())
            n_matched += int(near[ego_in].any(axis=1).sum() + near[:, col_in].any(axis=0).sum())
        nats = (n_matched * np.log(present / stale)
                + (n_moving - n_matched) * np.log((1 - present) / (1 - stale)))
        return float(nats), n_moving, n_matched

    def _working_config(self) -> AlignConfig:
        """The single-frame configuration at the link's centre noise
        (:attr:`LinkConfig.calibrate_noise`, one per centimetre) and miss rate
        (:attr:`LinkConfig.calibrate_miss_rate`, one per 0.05)."""
        cfg = self.config
        acfg = cfg.align
        noise, miss = acfg.centre_noise_m, acfg.acceptance.miss_rate_true
        if cfg.calibrate_noise:
            top = max(acfg.max_centre_noise_m or 0.0, acfg.centre_noise_m)
            noise = max(round(min(self._noise.noise_m, top), 2), acfg.centre_noise_m)
        if cfg.calibrate_miss_rate:
            miss = miss_rate_level(self._misses.rate, acfg.acceptance.miss_rate_true,
                                   cfg.max_miss_rate)
        work = self._working.get((noise, miss))
        if work is None:
            work = replace(acfg, centre_noise_m=noise,
                           max_centre_noise_m=None if cfg.calibrate_noise
                           else acfg.max_centre_noise_m,
                           acceptance=replace(acfg.acceptance, miss_rate_true=miss))
            self._working[(noise, miss)] = work
        return work

    def _search(self, ga, gb, node_ok: NDArray[np.bool_], tables: PairTables,
                acfg: AlignConfig) -> tuple[list[NDArray], NDArray, NDArray]:
        """New hypotheses from the current frame's search at ``acfg``, and its candidates
        (transforms ``(R, 3, 3)`` and evidence ``(R,)``) as single-frame rivals."""
        cfg = self.config
        empty = (np.zeros((0, 3, 3)), np.zeros(0))
        if ga.n_nodes < 3 or gb.n_nodes < 3:
            return [], *empty
        gated = (self._accepted is not None
                 and self._frames_since_full + 1 < cfg.full_search_every_frames)
        if gated:
            self._frames_since_full += 1
            allowed = node_ok & prior_gate(ga, gb, self._accepted.T, cfg.prior_gate_m)
        else:
            self._frames_since_full = 0
            allowed = node_ok
        ranking = anchor_ranking(ga, gb, acfg.mass_config())
        ranked = rank_hypotheses(ga, gb, allowed, acfg, ranking, tables)
        if ranked is None:
            return [], *empty
        cand = ranked.candidates
        finite = np.isfinite(cand.log_likelihood_ratio)
        rival_T, rival_llr = cand.transforms[finite], cand.log_likelihood_ratio[finite]
        proposals = np.concatenate([ranked.scored.transforms,
                                    rival_T[np.argsort(-rival_llr, kind="stable")]])
        centroid = gb.centres.mean(axis=0)
        chosen = distinct_transforms(proposals, np.arange(len(proposals)), centroid,
                                     acfg.acceptance, cfg.new_hypotheses_per_frame)
        return [proposals[k] for k in chosen], rival_T, rival_llr

    def _score(self, T: NDArray[np.float64]) -> tuple[_Scores, dict[str, _SideTracks]]:
        """Refit ``T`` ``(K, 3, 3)`` jointly over the window and score it on every frame."""
        cfg = self.config
        views = list(self._views)
        K = len(T)
        if active_kernel() == "numba":
            T, partners, terms = _window_compiled(views, T, cfg.refine_rounds)
        else:
            for _ in range(cfg.refine_rounds):
                hyp, src, dst = [], [], []
                for v in views:
                    T_then = v.ego_to @ T @ v.collab_from
                    partner = v.tables.associate(T_then)
                    k, u = np.nonzero(partner >= 0)
                    hyp.append(k)
                    dst.append(_apply(v.ego_from, v.tables.ga.centres[u]))
                    src.append(_apply(v.collab_from, v.tables.gb.centres[partner[k, u]]))
                T = _joint_fit(np.concatenate(hyp), np.concatenate(src), np.concatenate(dst),
                               T)
            T_then = np.stack([v.ego_to @ T @ v.collab_from for v in views])
            partners = [v.tables.associate(T_f) for v, T_f in zip(views, T_then, strict=True)]
            terms = _window_terms(views, T_then, partners)
        sides = {side: _side_tracks(views, side, cfg.track_objects) for side in ("ego", "collab")}
        pair_llr = terms.pair_llr
        if cfg.track_objects and cfg.velocity_evidence:
            pair_llr = pair_llr + _velocity_evidence(terms, sides["ego"], sides["collab"], T,
                                                     views[-1].tables.noise_m, cfg)
        acceptance = views[-1].tables.acceptance
        evidence, n_objects = _object_evidence(terms, sides, K, cfg, pair_llr, acceptance)
        frame_evidence, n_matches = terms.newest(K, acceptance)
        return _Scores(T, evidence, frame_evidence, n_matches, n_objects, partners[-1]), sides

    def _deduplicate(self, pool: list[_Hypothesis], scores: _Scores) -> list[int]:
        """Indices of ``pool`` to keep: of hypotheses whose transforms do not differ, the one of
        highest windowed evidence survives and inherits the oldest one's age and state."""
        acc = self.config.align.acceptance
        centroid = self._views[-1].tables.gb.centres.mean(axis=0) if (
            self._views[-1].tables.gb.n_nodes) else np.zeros(2)
        differ = transforms_differ(scores.T, scores.T, centroid, acc)
        keep: list[int] = []
        for k in np.argsort(-scores.evidence, kind="stable"):
            same = [j for j in keep if not differ[j, k]]
            if not same:
                keep.append(int(k))
                continue
            winner, loser = pool[same[0]], pool[int(k)]
            winner.age = max(winner.age, loser.age)
            winner.present = winner.present or loser.present
            if loser is self._accepted:
                self._accepted = winner
        return keep

    def _decide(self, pool: list[_Hypothesis], scores: _Scores,
                sides: dict[str, _SideTracks], order: list[int], rival_T: NDArray,
                rival_llr: NDArray, dropped: str | None) -> LinkResult:
        cfg = self.config
        acc = cfg.align.acceptance
        b = order[0]
        best = pool[b]
        T = scores.T[b]
        centroid = self._views[-1].tables.gb.centres.mean(axis=0) if (
            self._views[-1].tables.gb.n_nodes) else np.zeros(2)
        others = [k for k in range(len(pool)) if k != b]
        rivals = [0.0]
        if others:
            differ = transforms_differ(scores.T[others], T, centroid, acc)
            rivals += scores.evidence[others][differ].tolist()
        if len(rival_T):
            rivals += rival_llr[transforms_differ(rival_T, T, centroid, acc)].tolist()
        margin = float(scores.evidence[b] - max(rivals))
        motion_nats, n_moving, n_moving_matched = (
            self._motion_evidence(T) if cfg.stale_nats > -np.inf else (0.0, 0, 0))
        evidence = LinkEvidence(
            evidence_nats=float(scores.evidence[b]), margin_nats=margin,
            frame_evidence_nats=float(scores.frame_evidence[b]),
            n_matches=int(scores.n_matches[b]), n_objects=int(scores.n_objects[b]),
            window_frames=len(self._views), motion_nats=motion_nats, n_moving=n_moving,
            n_moving_matched=n_moving_matched)
        was_accepted = best is self._accepted
        need = cfg.keep_margin_nats if was_accepted else cfg.min_margin_nats
        if motion_nats >= -cfg.stale_nats:
            best.present = True
        stale_bar = (min(cfg.stale_keep_nats, cfg.stale_nats) if was_accepted and best.present
                     else cfg.stale_nats)
        if evidence.evidence_nats < cfg.min_evidence_nats:
            reason = (f"weak_evidence: {evidence.evidence_nats:.1f} nats < "
                      f"{cfg.min_evidence_nats:g} over the window")
        elif margin < need:
            reason = (f"ambiguous: margin {margin:.1f} nats < {need:g} over a different "
                      "transform")
        elif evidence.frame_evidence_nats < cfg.drop_evidence_nats:
            reason = (f"unconfirmed: evidence on the newest frame "
                      f"{evidence.frame_evidence_nats:.1f} nats < {cfg.drop_evidence_nats:g}")
        elif motion_nats < stale_bar:
            reason = (f"stale: {n_moving_matched} of {n_moving} moving objects in the common "
                      f"view agree over the window (motion evidence {motion_nats:.1f} nats < "
                      f"{stale_bar:g}); a replayed or long-delayed message?")
        else:
            reason = "ok"
        success = reason == "ok"
        if self._accepted is not None and not (success and was_accepted):
            if was_accepted and reason.startswith("unconfirmed"):
                pass  # pending: confirmed again on the next frame, or dropped
            else:
                dropped = dropped or ("dropped: a different pose overtook the accepted one"
                                      if success or not was_accepted
                                      else f"dropped: the accepted pose fails the test ({reason})")
                self._accepted = None
        if success:
            self._accepted = best
            self._calibrate(T, scores.partner[b], sides)
        elif dropped is not None:
            reason = f"{dropped}; {reason}"
        return LinkResult(success=success, transform=T.copy() if success else np.eye(3),
                          reason=reason, evidence=evidence, frames_tracked=best.age - 1,
                          estimate=T.copy(), n_hypotheses=len(self._hypotheses),
                          dropped=dropped, noise_m=self._noise.noise_m,
                          miss_rate=self._misses.rate)

    def _calibrate(self, T: NDArray[np.float64], partner: NDArray[np.int64],
                   sides: dict[str, _SideTracks]) -> None:
        """What the accepted pose ``T`` leaves on the newest frame (``partner`` ``(n,)``, its
        association there): its centre residuals, into the link's noise, and the boxes either
        agent should have seen under it and missed, into its miss rate. Boxes whose track
        moves (``sides``, this update's tracks) are left out of the rate: a replayed message's
        pose leaves the moving objects unexplained, and counted as misses they would lower
        the bar for it."""
        tables = self._views[-1].tables
        matches = matches_from_partner(partner)
        if len(matches):
            moved = _apply(T, tables.gb.centres[matches[:, 1]])
            self._noise.add_robust(np.linalg.norm(moved - tables.ga.centres[matches[:, 0]],
                                                  axis=1))
        lo = self.config.moving_step_m[0]
        ego, collab = sides["ego"], sides["collab"]
        # the newest view's boxes are the last of each side's concatenation
        ego_moving = ego.moving(lo)[ego.track[len(ego.track) - tables.ga.n_nodes:]]
        collab_moving = collab.moving(lo)[collab.track[len(collab.track) - tables.gb.n_nodes:]]
        ego_visible, collab_visible = (near[0] for near in tables.visible(T[None]))
        ego_visible &= ~ego_moving
        collab_visible &= ~collab_moving
        collab_matched = np.zeros(tables.gb.n_nodes, dtype=bool)
        collab_matched[matches[:, 1]] = True
        self._misses.add(int(ego_visible.sum() + collab_visible.sum()),
                         int((ego_visible & (partner < 0)).sum()
                             + (collab_visible & ~collab_matched).sum()))

    def _nothing(self, reason: str, dropped: str | None) -> LinkResult:
        self._accepted = None
        self._hypotheses = []
        return LinkResult(success=False, transform=np.eye(3), reason=dropped or reason,
                          evidence=None, frames_tracked=0, n_hypotheses=0, dropped=dropped,
                          noise_m=self._noise.noise_m, miss_rate=self._misses.rate)
