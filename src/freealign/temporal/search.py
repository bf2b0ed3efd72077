"""Clock offset from the ego's frame buffer (FreeAlign, docs/design.md section 1 step 5).

The ego keeps its last frames ``t, t - tau, ..., t - l tau`` (or at their own timestamps) with
odometry. A collaborator's message was sensed at an unknown time. MASS runs between the message
and the newest buffered frame that aligns (the others are searched in turn only while none
does); if no buffered frame yields an accepted alignment, the message is discarded, for safety.
Each of the ``L`` frames is one more chance for a coincidental alignment, so every frame's
evidence thresholds (``min_log_likelihood_ratio``, ``min_margin``) are raised by ``ln L`` nats:
a message risks a wrong accept no more than one :func:`freealign.align` does.

Then the lag. Beyond the paper, the ego's own buffered frames are associated into short
tracks (:mod:`freealign.temporal.tracks`), and the matched frame's objects, moved along their
velocities, are fitted to the message jointly with the pose (:mod:`freealign.temporal.subframe`).
The accepted pose is moved into every other buffered frame with the odometry and refined there,
without a search: its evidence there, at the first level, is the frame-level evidence, and a
frame is taken only if its refinement passes at the level that accepted the pose
(:func:`freealign.align.refined_alignment`: the absolute tests on the refined pose, the margin
and decoy evidence of the search that accepted it). When the objects' relative motion
constrains the offset (its standard deviation at most a quarter period), the frame nearest to
it is taken and fitted again; the lag counts as observable unless the frame-level evidence
rules that frame out. When it constrains the offset only weakly (at most
``MOTION_DECIDES_STD_S``), the frame nearest to it is taken too, and the lag is not called
observable on that alone. Otherwise the frame with the most evidence is taken, as in the
paper.
``clock_offset_s`` is the matched frame's time plus the fitted offset, combined,
precision-weighted, with the prior that the message lies within that frame's period (zero
mean, ``period / sqrt(12)``);
``clock_offset_std_s`` is its standard deviation, and ``lag`` the frame nearest to it.

Each buffered frame is aligned in its own frame (the salient-object graph is SE(2)-invariant, so
it is built once per frame) and the result is moved into the current ego frame with the
odometry: ``T_egoNow_from_collab = T_egoNow_from_egoK @ T_egoK_from_collab``.

A scene whose common objects all stand still (or all move together) carries no timing
information: every buffered frame then aligns about equally well, and the result says the lag
is not observable (``lag_observable=False``, ``clock_offset_std_s = inf``) instead of guessing;
the pose is still usable. Under a weak motion constraint, or a strong one that another
frame's evidence overrules, the lag is not observable either, and ``clock_offset_std_s`` is
the spread of the buffered frames about the estimate: the message could be any of them.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import as_finite_array, check_sequence, finite_float
from freealign.acceptance import Evidence
from freealign.align import (
    AlignConfig,
    AlignResult,
    accepting_level,
    align_graphs,
    check_config,
    evidence_under,
    refined_alignment,
    search_graph,
)
from freealign.geometry import SE2
from freealign.graph import SalientGraph, matched_rows
from freealign.prior import PriorCheck, as_prior, check_prior
from freealign.temporal.subframe import SubframeFit, refine_subframe
from freealign.temporal.tracks import (
    Motion,
    TrackFrames,
    frame_times,
    motion_checked,
    track_frames_checked,
)

__all__ = ["TemporalAligner", "TemporalResult", "align_temporal"]

LAG_MARGIN_NATS = 3.0
"""The best frame must lead every other buffered frame by this much evidence (nats) for the
lag to count as observable."""

OBSERVABLE_STD_PERIODS = 0.25
"""A sub-frame offset whose standard deviation is at most this fraction of the frame period
makes the lag observable (it names one frame at about 2 sigma)."""

MOTION_DECIDES_STD_S = 0.05
"""Where the sub-frame offset does not make the lag observable but its standard deviation is
at most this (s), the frame nearest to it is the matched frame, not the frame with the most
evidence; the lag is observable only if the fit there is tight and the frame-level evidence
does not rule that frame out (as when the motion constrains it). The frame-level evidence
follows which ego frame detected more of the common objects; a weak motion constraint names
the frame better. Chosen on tuning data only (``benchmarks/temporal.py``, the 10 Hz presets
at seed 1 and V2X-Sim's tuning scenes): moving cases' sync accuracy dair 67.3 -> 72.5 %,
opv2v 76.3 -> 81.0 %; at 1 or 2 periods instead of 50 ms V2X-Sim's fell 86.0 -> 81.5 / 78.9
%, at 0.1 s to 84.6 %. An absolute time, so its reach depends on the frame rate: at 5 Hz and
slower (V2X-Sim) a quarter period is 50 ms or more and the rule never applies; at 10 Hz it
reaches half a period; at 20 Hz and faster (not measured) a period or more."""

MAX_SPEED_MPS = 20.0
"""Tracks of the ego's own frames allow objects up to this speed (m/s) at their first step."""

MAX_TRACK_RMSE_M = 0.5
"""A velocity enters the sub-frame fit only from a track of at least 3 boxes that stays within
this RMS distance (m) of a straight line (a track that jumped between objects does not)."""


@dataclass(frozen=True)
class TemporalResult:
    """The outcome of :func:`align_temporal`.

    Attributes:
        success: True when some buffered frame gave an alignment that passed every test.
        transform: ``(3, 3)`` ``T_egoNow_from_collab``; the identity when ``success`` is False.
        lag: the message's age in frames: the buffer index nearest to ``clock_offset_s``
            (0 = now); -1 when rejected.
        clock_offset_s: capture time of the collaborator's message relative to now (s, <= 0
            up to the sub-frame refinement): the matched frame's time plus the sub-frame
            offset (combined with the prior that the message lies within that frame's period)
            where the objects' relative motion constrains it, else the matched frame's time;
            NaN when rejected.
        lag_observable: False when another buffered frame aligns almost as well and the
            objects' relative motion does not fix the offset either (static common objects),
            or when the motion names a frame that another frame's evidence beats by
            ``LAG_MARGIN_NATS``: the lag is then a guess, the pose is not.
        matches: ``(K, 2)`` (index into ``matched_frame``'s boxes, collaborator index).
        score: MASS discrepancy of the chosen subgraph (lower is better).
        reason: ``"ok"``, or why the message was discarded (each frame's reason).
        evidence: the acceptance evidence of the chosen frame.
        lag_evidence: ``(L,)`` evidence (nats) of the alignment moved into each buffered
            frame and refined there; NaN when nothing aligned.
        clock_offset_std_s: one standard deviation of ``clock_offset_s`` (s): from the
            sub-frame fit when it fixes the lag; ``period / sqrt(12)`` (one frame's
            quantization) when only the frame-level evidence fixes the lag; when
            ``lag_observable`` is False and the objects' motion constrains the offset (weakly,
            or overruled by another frame's evidence), the spread of the buffered frames about
            ``clock_offset_s`` (the message could be any of them); inf when nothing constrains
            the offset; NaN when rejected.
        prior_check: the verdict on a reported pose passed as ``prior`` (None without one).
        matched_frame: the buffered frame the message was aligned with (``matches`` index its
            boxes): the frame whose search accepted, or another frame where that pose, moved
            and refined, passed; the same as ``lag`` unless the frame ``lag`` names did not
            pass, or the sub-frame offset points past it; -1 when rejected.
    """

    success: bool
    transform: NDArray[np.float64]
    lag: int
    clock_offset_s: float
    lag_observable: bool
    matches: NDArray[np.int64]
    score: float
    reason: str
    evidence: Evidence | None = None
    lag_evidence: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    clock_offset_std_s: float = float("nan")
    prior_check: PriorCheck | None = None
    matched_frame: int = -1


def _check_period(period_s: object) -> float:
    value = finite_float(period_s, "period_s")
    if value <= 0:
        raise ValueError(f"period_s: expected a finite number > 0, got {period_s!r}")
    return value


def _check_odometry(ego_odometry: Sequence[ArrayLike], n: int) -> list[NDArray[np.float64]]:
    check_sequence(ego_odometry, "ego_odometry")
    if len(ego_odometry) != n:
        raise ValueError(f"ego_odometry: expected {n} transforms (one per buffered frame), "
                         f"got {len(ego_odometry)}")
    out = []
    for k, T in enumerate(ego_odometry):
        M = as_finite_array(T, f"ego_odometry[{k}]")
        M = SE2.from_matrix(M).as_matrix()
        out.append(M)
    if n and not np.allclose(out[0], np.eye(3), atol=1e-6):
        raise ValueError(f"ego_odometry[0]: expected the identity (the current frame), got "
                         f"{out[0].tolist()}")
    return out


def per_frame(values: Sequence[ArrayLike | None] | None, n: int, name: str) -> list:
    """``values`` as a list of ``n`` per-frame entries (``n`` Nones when None); ``ValueError``
    naming ``name`` for another length."""
    if values is None:
        return [None] * n
    check_sequence(values, name)
    if len(values) != n:
        raise ValueError(f"{name}: expected {n} entries (one per buffered frame), got "
                         f"{len(values)}")
    return list(values)


class _EgoFrames:
    """The ego's buffered frames (newest first: graphs, odometry ``T_now_from_k``, times in s)
    and what every message's search derives from them alone, computed once: a streaming
    aligner keeps them for every message until its next push."""

    def __init__(self, graphs: list[SalientGraph], odometry: list[NDArray[np.float64]],
                 times: NDArray[np.float64]):
        self.graphs, self.odometry, self.times = graphs, odometry, times
        steps = np.abs(np.diff(times))
        self.period = float(steps.mean()) if len(times) > 1 else 0.0
        # the tracks' gate: the distance a car moves in the longest step between frames
        self.track_gate_m = max(2.0, MAX_SPEED_MPS * float(steps.max())) if len(times) > 1 \
            else 2.0
        self.motions: dict[int, Motion] = {}

    @cached_property
    def track_frames(self) -> TrackFrames:
        """The frames in the newest one's axes, as the tracks read them (the buffer's boxes,
        labels and odometry were checked when it was built)."""
        return track_frames_checked([g.boxes for g in self.graphs], self.odometry,
                                    [g.labels for g in self.graphs])

    def motion(self, k: int) -> Motion:
        """The short tracks of frame ``k``'s boxes over the buffer."""
        if k not in self.motions:
            self.motions[k] = motion_checked(self.track_frames, self.times, self.track_gate_m, k)
        return self.motions[k]


class _Buffer:
    """The buffered frames, the message, and each frame's alignment, computed once."""

    def __init__(self, ego: _EgoFrames, gb: SalientGraph, cfg: AlignConfig,
                 prior: NDArray | None):
        self.ego, self.gb, self.prior = ego, gb, prior
        self.cfg = _corrected(cfg, len(ego.graphs))
        self.results: dict[int, AlignResult] = {}
        # after evidence(first): the accepted frame, its pose moved into each frame, and the
        # frames judged on it
        self.first = -1
        self.moved: list[NDArray[np.float64]] = []
        self.refined: dict[int, AlignResult] = {}

    def __len__(self) -> int:
        return len(self.ego.graphs)

    def aligned(self, k: int) -> AlignResult:
        """The full alignment of the message with frame ``k``."""
        if k not in self.results:
            prior_k = (None if self.prior is None
                       else np.linalg.inv(self.ego.odometry[k]) @ self.prior)
            self.results[k] = align_graphs(self.ego.graphs[k], self.gb, self.cfg, prior=prior_k)
        return self.results[k]

    def judged(self, k: int) -> AlignResult:
        """After :meth:`evidence`: the accepted frame's alignment for that frame, and for any
        other the accepted pose moved there and refined, judged at the level that accepted it
        with its margin and decoy evidence (:func:`freealign.align.refined_alignment`)."""
        if self.first < 0:
            raise RuntimeError("_Buffer.judged: call evidence(first) first")
        if k == self.first:
            return self.results[k]
        if k not in self.refined:
            accepted = self.results[self.first]
            self.refined[k] = refined_alignment(
                self.ego.graphs[k], self.gb, self.moved[k], accepting_level(self.cfg, accepted),
                accepted)
        return self.refined[k]

    def subframe(self, k: int) -> SubframeFit | None:
        """The joint pose / sub-frame offset fit against frame ``k`` (which aligned); None for
        a buffer of one frame."""
        if len(self) < 2:
            return None
        motion = self.ego.motion(k)
        result = self.judged(k) if self.first >= 0 else self.results[k]
        trusted = (motion.track_length >= 3) & (motion.track_rmse_m <= MAX_TRACK_RMSE_M)
        velocities = np.where(trusted[:, None], motion.velocities, np.nan)
        return refine_subframe(motion.positions, velocities, self.gb.centres,
                               result.matches, result.transform, gate_m=self.cfg.gate_m,
                               sigma_floor_m=self.cfg.centre_noise_m,
                               ego_labels=self.ego.graphs[k].labels,
                               collab_labels=self.gb.labels)[0]

    def constrains(self, fit: SubframeFit | None) -> bool:
        return fit is not None and fit.std_s <= OBSERVABLE_STD_PERIODS * self.ego.period

    def evidence(self, first: int) -> NDArray[np.float64]:
        """``(L,)`` evidence (nats) of frame ``first``'s accepted pose moved into every frame
        with the odometry and refined there (no search), at the buffer's first level; the
        moved poses are kept for :meth:`judged`."""
        self.first, self.refined = first, {}
        T_now = self.ego.odometry[first] @ self.results[first].transform
        self.moved = [inverse @ T_now for inverse in self.ego.track_frames.inverses]
        return np.array([evidence_under(g, self.gb, T, self.cfg)[2]
                         for g, T in zip(self.ego.graphs, self.moved)])


def _corrected(cfg: AlignConfig, n_frames: int) -> AlignConfig:
    """``cfg`` with its evidence thresholds raised by ``ln(n_frames)`` nats: each buffered
    frame is one more chance for a coincidental alignment, and the correction (Bonferroni on
    likelihood ratios) keeps a message's risk of one at that of a single :func:`align`.
    The same configuration object for the same ``cfg`` and ``n_frames``
    (:meth:`AlignConfig.raised_by`), so that its levels are derived once, not per message."""
    return cfg if n_frames < 2 else cfg.raised_by(float(np.log(n_frames)))


def _search(ego: _EgoFrames, gb: SalientGraph, cfg: AlignConfig, prior: NDArray | None
            ) -> TemporalResult:
    """Full alignment on the newest frame that accepts, its pose moved into every other frame
    and refined there; then the lag: from the objects' motion when it constrains the offset
    (the nearest frame, if its refined pose passes; also when it constrains it only weakly,
    within ``MOTION_DECIDES_STD_S``), else from the frame-level evidence; then the sub-frame
    offset.
    ``ego``: the buffered frames, with what they derive alone (their tracks), filled as it is
    computed (kept by a streaming caller while its buffer stays the same). The result's
    ``matches`` name the rows of the boxes given (of the matched frame)."""
    buf = _Buffer(ego, gb, cfg, prior)
    times, odometry = ego.times, ego.odometry
    n = len(buf)
    first = next((k for k in range(n) if buf.aligned(k).success), -1)
    if first < 0:
        reasons = "; ".join(f"lag {k}: {r.reason}" for k, r in buf.results.items())
        return TemporalResult(success=False, transform=np.eye(3), lag=-1,
                              clock_offset_s=float("nan"), lag_observable=False,
                              matches=np.zeros((0, 2), dtype=np.int64), score=float("inf"),
                              reason=f"no_frame_aligns: {reasons}",
                              lag_evidence=np.full(n, np.nan))
    fit = buf.subframe(first)
    evidence = buf.evidence(first)

    def ruled_out(k: int) -> bool:
        # another frame's evidence beats frame k's by LAG_MARGIN_NATS: where the motion and
        # the evidence disagree, neither names the right frame reliably
        return bool(evidence[k] < evidence.max() - LAG_MARGIN_NATS)

    best = first
    if buf.constrains(fit):
        # the objects' relative motion fixes the offset: the nearest frame's refined pose
        nearest = _named_frame(times, first, fit)
        if nearest != first and buf.judged(nearest).success:
            refit = buf.subframe(nearest)
            if np.isfinite(refit.std_s):
                best, fit = nearest, refit
        # observable unless the frame-level evidence rules that frame out
        observable = not ruled_out(best)
    else:
        best = int(np.argmax(evidence))
        by_motion = fit is not None and fit.std_s <= MOTION_DECIDES_STD_S
        if by_motion:
            # a weak motion constraint names the frame better than the frame-level evidence
            best = _named_frame(times, first, fit)
        if not buf.judged(best).success:
            best, by_motion = first, False
        others = np.delete(evidence, best)
        observable = bool(len(others) == 0 or evidence[best] - others.max() >= LAG_MARGIN_NATS)
        if best != first:
            fit = buf.subframe(best)
        if fit is not None and np.isfinite(fit.std_s):
            # a weak motion constraint: the evidence lead may come from common motion that
            # the refined pose absorbed, so the motion decides; a frame the motion chose is
            # judged as in the strong case (the frame-level evidence may rule it out)
            observable = buf.constrains(fit) and not (by_motion and ruled_out(best))
    r = buf.judged(best)
    T_k, offset, std = r.transform, float(times[best]), float("inf")
    if fit is not None and np.isfinite(fit.std_s):
        # also when the fit points at a neighbouring frame that did not align: on the presets
        # and V2X-Sim the matched frame is then more often right than the fit
        delta, std = _shrunk(fit, ego.period / np.sqrt(12.0))
        T_k, offset = fit.transform, float(times[best]) + delta
        if not observable:
            # the shrinkage assumed the matched frame; a weak or overruled constraint does not
            # fix it
            std = _buffer_spread(times, offset, ego.period)
    elif observable and n > 1:
        std = ego.period / np.sqrt(12.0)
    lag = int(np.argmin(np.abs(times - offset)))
    return TemporalResult(success=True, transform=odometry[best] @ T_k, lag=lag,
                          clock_offset_s=offset, lag_observable=observable,
                          matches=matched_rows(r.matches, ego.graphs[best], gb), score=r.score,
                          reason="ok", evidence=r.evidence,
                          lag_evidence=evidence, clock_offset_std_s=std, matched_frame=best)


def _named_frame(times: NDArray[np.float64], first: int, fit: SubframeFit) -> int:
    """The buffered frame (index into ``times``, s) nearest the capture time that ``fit``, the
    sub-frame fit against frame ``first``, gives."""
    return int(np.argmin(np.abs(times - times[first] - fit.delta_s)))


def _buffer_spread(times: NDArray[np.float64], offset_s: float, period_s: float) -> float:
    """The standard deviation (s) of a message's capture time that could be any of the
    buffered frames ``times`` ``(L,)`` (s), each with one period's quantization: the RMS
    distance of the frames from ``offset_s`` with ``period_s**2 / 12`` added."""
    return float(np.sqrt(np.mean((times - offset_s) ** 2) + period_s**2 / 12.0))


def _shrunk(fit: SubframeFit, within_std_s: float) -> tuple[float, float]:
    """The sub-frame offset and its standard deviation (s) combined with the prior that the
    message lies within its matched frame's period (zero mean, ``within_std_s``, the standard
    deviation of a uniform distribution over one period): the precision-weighted mean."""
    weight = within_std_s**2 / (within_std_s**2 + fit.std_s**2)
    return weight * fit.delta_s, float(np.sqrt(weight) * fit.std_s)


def _with_prior_check(result: TemporalResult, prior: NDArray | None, cfg: AlignConfig
                      ) -> TemporalResult:
    if prior is None:
        return result
    return replace(result, prior_check=check_prior(result.success, result.transform, prior,
                                                   cfg.prior_check))


def align_temporal(
    ego_history: Sequence[ArrayLike],
    collab_boxes: ArrayLike,
    ego_odometry: Sequence[ArrayLike],
    *,
    period_s: float = 0.1,
    ego_labels_history: Sequence[ArrayLike | None] | None = None,
    ego_scores_history: Sequence[ArrayLike | None] | None = None,
    collab_labels: ArrayLike | None = None,
    collab_scores: ArrayLike | None = None,
    config: AlignConfig | None = None,
    ego_times_s: ArrayLike | None = None,
    prior: ArrayLike | None = None,
) -> TemporalResult:
    """Align a collaborator's message against the ego's buffered frames; estimate the lag.

    Args:
        ego_history: ``L`` arrays ``(N_k, 7)``, newest first (index 0 = the current frame),
            each in the ego's frame at its own time.
        collab_boxes: ``(M, 7)`` in the collaborator's frame.
        ego_odometry: ``L`` transforms ``T_egoNow_from_egoK`` (``(3, 3)`` or ``(4, 4)``),
            index 0 the identity.
        period_s: time between buffered frames (s); ignored when ``ego_times_s`` is given.
        ego_labels_history, ego_scores_history: optional per-frame labels / scores.
        collab_labels, collab_scores: optional ``(M,)`` labels / scores.
        config: :class:`~freealign.align.AlignConfig` used for every frame.
        ego_times_s: optional ``(L,)`` timestamps of the buffered frames (s, the ego's own
            clock, strictly decreasing), for frames that are not evenly spaced;
            ``clock_offset_s`` is then relative to ``ego_times_s[0]``.
        prior: optional reported ``T_egoNow_from_collab`` (``(3, 3)`` or ``(4, 4)``), checked
            as in :func:`freealign.align` (``prior_check``) and, with
            ``config.prior_gate_m``, used to narrow each frame's search.

    Returns:
        :class:`TemporalResult`.

    Raises:
        ValueError: empty history, odometry of the wrong length or not rigid, index 0 not the
            identity, non-positive period, or any bad box array (as :func:`freealign.align`).
    """
    check_sequence(ego_history, "ego_history")
    if not len(ego_history):
        raise ValueError("ego_history: expected at least the current frame, got none")
    period_s = _check_period(period_s)
    cfg = check_config(config)
    n = len(ego_history)
    odometry = _check_odometry(ego_odometry, n)
    if ego_times_s is None:
        times = frame_times(n, period_s, None)
    else:
        times = frame_times(n, None, ego_times_s)
        times = times - times[0]
    reported = None if prior is None else as_prior(prior)
    labels = per_frame(ego_labels_history, n, "ego_labels_history")
    scores = per_frame(ego_scores_history, n, "ego_scores_history")
    ego_graphs = [search_graph(b, cfg, labels=lab, scores=sc, name=f"ego_history[{k}]")
                  for k, (b, lab, sc) in enumerate(zip(ego_history, labels, scores))]
    gb = search_graph(collab_boxes, cfg, labels=collab_labels, scores=collab_scores,
                      name="collab_boxes")
    return _with_prior_check(_search(_EgoFrames(ego_graphs, odometry, times), gb, cfg, reported),
                             reported, cfg)


class TemporalAligner:
    """Streaming form of :func:`align_temporal` for use at sensor rate.

    The ego pushes each new frame with its odometry; each frame's graph is built once, when it
    is pushed, and reused for every collaborator message while it stays in the buffer.

    Args:
        buffer_size: frames kept (the current one included), ``l + 1``.
        period_s: time between frames (s), used while any buffered frame was pushed
            without a timestamp.
        config: alignment configuration.
    """

    def __init__(self, *, buffer_size: int = 5, period_s: float = 0.1,
                 config: AlignConfig | None = None):
        if buffer_size < 1:
            raise ValueError(f"buffer_size: expected >= 1, got {buffer_size}")
        self.config = check_config(config)
        self._ego: _EgoFrames | None = None  # what the buffer derives alone, until the next push
        self.period_s = period_s
        self._graphs: deque[SalientGraph] = deque(maxlen=buffer_size)
        self._poses: deque[NDArray[np.float64]] = deque(maxlen=buffer_size)
        self._times: deque[float | None] = deque(maxlen=buffer_size)

    @property
    def period_s(self) -> float:
        """Time between frames (s), used while any buffered frame was pushed without a
        timestamp; setting it applies from the next message on."""
        return self._period_s

    @period_s.setter
    def period_s(self, value: float) -> None:
        self._period_s = _check_period(value)
        self._ego = None

    def __len__(self) -> int:
        return len(self._graphs)

    def push_ego(self, boxes: ArrayLike, T_prev_from_now: ArrayLike | None = None, *,
                 labels: ArrayLike | None = None, scores: ArrayLike | None = None,
                 timestamp_s: float | None = None) -> None:
        """Add the ego's newest frame.

        Args:
            boxes: ``(N, 7)`` in the ego's current frame.
            T_prev_from_now: odometry ``T_egoPrev_from_egoNow`` (``(3, 3)`` or ``(4, 4)``):
                the new frame's pose in the previous frame; ignored (and may be None) for the
                first frame.
            labels, scores: optional ``(N,)``.
            timestamp_s: optional capture time of the frame (s, the ego's own clock), later
                than the previous frame's; used when every buffered frame has one.
        """
        if timestamp_s is not None:
            if not np.isfinite(timestamp_s):
                raise ValueError(f"timestamp_s: expected a finite number, got {timestamp_s!r}")
            if self._times and self._times[-1] is not None and timestamp_s <= self._times[-1]:
                raise ValueError(f"timestamp_s: expected later than the previous frame's "
                                 f"{self._times[-1]}, got {timestamp_s}")
        graph = search_graph(boxes, self.config, labels=labels, scores=scores, name="boxes")
        if self._graphs:
            if T_prev_from_now is None:
                raise ValueError("T_prev_from_now: expected the odometry since the previous "
                                 "frame, got None")
            step = SE2.from_matrix(as_finite_array(T_prev_from_now, "T_prev_from_now"))
            # poses are kept as T_first_from_k in the frame of the oldest retained origin
            pose = self._poses[-1] @ step.as_matrix()
        else:
            pose = np.eye(3)
        self._graphs.append(graph)
        self._poses.append(pose)
        self._times.append(None if timestamp_s is None else float(timestamp_s))
        self._ego = None

    def align(self, collab_boxes: ArrayLike, *, labels: ArrayLike | None = None,
              scores: ArrayLike | None = None, prior: ArrayLike | None = None
              ) -> TemporalResult:
        """Align one collaborator message against the buffer (newest frame = lag 0); ``prior``
        as in :func:`align_temporal`."""
        if not self._graphs:
            raise ValueError("no ego frame pushed yet: call push_ego first")
        gb = search_graph(collab_boxes, self.config, labels=labels, scores=scores,
                          name="collab_boxes")
        reported = None if prior is None else as_prior(prior)
        return _with_prior_check(_search(self._ego_frames(), gb, self.config, reported),
                                 reported, self.config)

    def _ego_frames(self) -> _EgoFrames:
        """The buffer newest first, odometry ``T_now_from_k`` and times relative to the
        newest frame (s), derived once per push."""
        if self._ego is None:
            now_inv = np.linalg.inv(self._poses[-1])
            odometry = [now_inv @ pose for pose in list(self._poses)[::-1]]
            odometry[0] = np.eye(3)
            stamps = list(self._times)[::-1]
            if any(t is None for t in stamps):
                times = frame_times(len(stamps), self.period_s, None)
            else:
                times = np.asarray(stamps) - stamps[0]
            self._ego = _EgoFrames(list(self._graphs)[::-1], odometry, times)
        return self._ego
