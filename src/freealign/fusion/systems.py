"""Collaborative perception systems side by side on the same simulated frames.

Every agent of a frame takes its turn as the ego; every other agent sends it a message (its
detections, possibly ``latency`` frames old) and a reported pose. The systems differ only in the
transform (and the latency) they fuse the message with:

* ``single``: the ego's own detections;
* ``late_gnss``: the reported (GNSS) poses, noisy or spoofed (:mod:`freealign.sim.gnss`);
* ``late_freealign``: FreeAlign's pose from the link's stream: one
  :class:`~freealign.temporal.link.LinkTracker` per link (scene, ego id, collaborator id),
  created on first sight (:class:`~freealign.fusion.links.LinkStreams`) and fed the link's
  frames in time order with both agents' odometry motions since its previous frame (from the
  odometry poses the cases carry) and the frame's time, so that a gap resets the link; a
  message whose link is not accepted on this frame is dropped. With latency
  (``latency_frames > 0``) each message goes to
  :meth:`~freealign.temporal.link.LinkTracker.update_buffered` with the ego's buffer: the
  tracker pairs it with the buffered ego frame the temporal search votes for, and its
  ``lag_frames`` is the latency the message is compensated with;
* ``late_freealign_frame``: FreeAlign's estimate from the boxes, frame by frame
  (:func:`freealign.align`; with latency, :func:`freealign.align_temporal` over the ego's
  buffer, whose clock offset also gives the latency); every rejected message is dropped;
* ``late_freealign_tracked``: ``late_freealign_frame``, and a rejected message is fused with the pair's last
  accepted pose, at most ``max_track_age_s`` old, carried forward with both agents' odometry
  (:class:`PoseTracker`: the relative pose of two agents changes only by their own motion),
  only where that pose, re-associated with the current boxes, is confirmed by at least 3 of
  them (otherwise the message is dropped too);
* ``late_true_pose``: the true relative pose (the upper bound);
* ``coalign_like``: the reported poses refined by the CoAlign-style pose graph
  (:func:`freealign.baselines.coalign.coalign_refine`);
* ``late_freealign_timestamp`` (only when messages are late): FreeAlign's per-frame pose, the
  timestamps' latency.

Latency compensation (:mod:`freealign.fusion.late`) moves each message's boxes by their velocity,
from short tracks over the collaborator's own recent frames (its odometry: its true poses), times
the latency a system believes: the timestamps' (true latency plus ``clock_deviation_s``) for
every system but FreeAlign's own. Fused boxes are evaluated by AP in the ego frame against the
ego's ground truth within the preset's range (:mod:`freealign.evaluation.detection`).
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from freealign._rng import as_generator
from freealign._validation import check_nonnegative
from freealign.align import AlignConfig, align
from freealign.baselines.coalign import CoAlignConfig, coalign_refine
from freealign.datasets import AgentFrame, Frame
from freealign.evaluation.detection import IOU_THRESHOLDS, APAccumulator, APResult
from freealign.evaluation.metrics import CORRECT_TRANSLATION_M
from freealign.evaluation.splits import sending_own_box
from freealign.fusion.late import (
    CollabMessage,
    Detections,
    FusionConfig,
    FusionResult,
    collaborator_velocities,
    late_fuse,
)
from freealign.fusion.links import LinkStreams
from freealign.fusion.pose_tracker import PoseTracker
from freealign.geometry import pose_error, se2_from_4x4, se2_inverse
from freealign.sim.gnss import AttackConfig, GnssConfig, noisy_pose, spoofed_pose
from freealign.sim.records import SimFrame
from freealign.temporal.link import LinkConfig, LinkResult
from freealign.temporal.search import align_temporal

__all__ = [
    "SYSTEMS",
    "CollabInput",
    "EgoCase",
    "ExperimentConfig",
    "FrameFusion",
    "SystemsReport",
    "build_cases",
    "fuse_frame",
    "link_key",
    "link_results",
    "run_case",
    "run_systems",
]

log = logging.getLogger(__name__)

SYSTEMS: tuple[str, ...] = ("single", "late_gnss", "late_freealign", "late_freealign_frame",
                            "late_freealign_tracked", "late_true_pose", "coalign_like")
"""The systems of every experiment; ``late_freealign_timestamp`` joins them when messages are
late."""

AttackMode = Literal["none", "ego_pose", "offset"]


@dataclass(frozen=True, kw_only=True)
class ExperimentConfig:
    """One experiment.

    Attributes:
        noise_std: reported-pose noise: x and y standard deviation (m) and yaw standard
            deviation (deg), both this value (the paper's sigma), on every agent.
        attack: ``"none"``, ``"offset"`` (one attacker per scene shifts its reported pose by
            (25, -15) m and 30 deg) or ``"ego_pose"`` (it replays the ego's pose).
        latency_frames: messages are this many frames old (true latency = frames x period).
        clock_deviation_s: error of the latency the timestamps give (s): believed latency =
            true latency + deviation.
        buffer_size: ego frames FreeAlign searches for the lag (>= latency_frames + 1).
        track_frames: collaborator frames its velocity tracks use at most (fewer at the
            start of a scene; 1 disables latency compensation).
        static_speed_mps: tracked speeds below this (m/s) are taken as tracking noise and the
            object as static (a 3-5 frame track of boxes with 0.1-0.3 m centre noise has about
            0.5-1 m/s of velocity noise; moving a parked car by it costs IoU).
        max_track_age_s: how long (s) :class:`PoseTracker` carries a pair's last accepted
            FreeAlign pose forward; 0 disables it.
        fusion: how boxes are merged.
        align: FreeAlign's configuration.
        link: the link trackers' configuration of ``late_freealign``; None: the defaults
            with ``align`` as their single-frame search (:attr:`link_config`).
        coalign: the CoAlign-style baseline's configuration.
        only: run just these systems (names of :data:`SYSTEMS` or
            ``late_freealign_timestamp``); None runs them all.
        send_own_box: every vehicle agent sends its own box with its detections
            (:func:`freealign.with_own_box`): the collaborators' messages carry it (fused, by
            every system, as the detection of that vehicle it is), and the ego aligns with its
            own box among its boxes (:attr:`EgoCase.ego_history`); the ego's fused detections
            (:attr:`EgoCase.ego`) stay without it (it is not in its own ground truth).
    """

    noise_std: float = 0.0
    attack: AttackMode = "none"
    latency_frames: int = 0
    clock_deviation_s: float = 0.0
    buffer_size: int = 5
    track_frames: int = 5
    static_speed_mps: float = 1.0
    max_track_age_s: float = 2.0
    fusion: FusionConfig = field(default_factory=FusionConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    link: LinkConfig | None = None
    coalign: CoAlignConfig = field(default_factory=CoAlignConfig)
    only: tuple[str, ...] | None = None
    send_own_box: bool = False

    def __post_init__(self) -> None:
        known = (*SYSTEMS, "late_freealign_timestamp")
        if self.only is not None and (not self.only or any(n not in known for n in self.only)):
            raise ValueError(f"only: expected None or names from {list(known)}, got "
                             f"{self.only!r}")
        check_nonnegative("noise_std", self.noise_std)
        if self.attack not in ("none", "ego_pose", "offset"):
            raise ValueError(f"attack: expected 'none', 'ego_pose' or 'offset', got "
                             f"{self.attack!r}")
        if self.latency_frames < 0:
            raise ValueError(f"latency_frames: expected >= 0, got {self.latency_frames}")
        if not np.isfinite(self.clock_deviation_s):
            raise ValueError(f"clock_deviation_s: expected a finite number (s), got "
                             f"{self.clock_deviation_s!r}")
        if self.buffer_size < self.latency_frames + 1:
            raise ValueError(f"buffer_size: expected >= latency_frames + 1 = "
                             f"{self.latency_frames + 1}, got {self.buffer_size}")
        check_nonnegative("max_track_age_s", self.max_track_age_s)
        check_nonnegative("static_speed_mps", self.static_speed_mps)
        if self.track_frames < 1:
            raise ValueError(f"track_frames: expected >= 1, got {self.track_frames}")
        if self.link is not None and not isinstance(self.link, LinkConfig):
            raise ValueError(
                f"link: expected LinkConfig or None, got {type(self.link).__name__}")

    @property
    def link_config(self) -> LinkConfig:
        """The configuration of ``late_freealign``'s link trackers (``link``, or the defaults
        searching with ``align``)."""
        return LinkConfig(align=self.align) if self.link is None else self.link

    @property
    def systems(self) -> tuple[str, ...]:
        """The systems this experiment compares (``only``, or all of them)."""
        every = SYSTEMS + (("late_freealign_timestamp",) if self.latency_frames > 0 else ())
        return every if self.only is None else tuple(n for n in every if n in self.only)


@dataclass(frozen=True)
class CollabInput:
    """One collaborator's message to one ego, with the truth around it.

    Attributes:
        agent_id: the collaborator.
        detections: its boxes when sensed, in its own frame then.
        T_true: ``(3, 3)`` true ``T_egoNow_from_collabThen``.
        T_reported: ``(3, 3)`` the same from the reported poses.
        spoofed: whether its reported pose is an attack.
        latency_s: true age of the message (s).
        reported_latency_s: the age its timestamp tells (s).
        velocities_mps: ``(N, 2)`` velocities of its boxes from its own tracks (m/s, its
            frame; NaN where untracked), or None without tracks.
        odometry_pose: ``(3, 3)`` its own odometry pose when sensed,
            ``T_origin_from_collabThen`` (any origin fixed for the agent, here the simulator's
            global frame: only differences between its frames are used, by
            :class:`PoseTracker` and :class:`~freealign.fusion.links.LinkStreams`).
    """

    agent_id: str
    detections: Detections
    T_true: NDArray[np.float64]
    T_reported: NDArray[np.float64]
    spoofed: bool
    latency_s: float
    reported_latency_s: float
    velocities_mps: NDArray[np.float64] | None
    odometry_pose: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))


@dataclass(frozen=True)
class EgoCase:
    """One ego in one frame: its detections, ground truth, buffer, and its messages.

    Attributes:
        name: scene / frame / ego, for messages.
        ego_id: the ego agent.
        ego: its current detections (what it fuses).
        gt_boxes: ``(G, 7)`` its ground truth (the preset's range).
        ego_history: the boxes it aligns with in its last ``buffer_size`` frames, newest
            first: its detections, and its own box with
            :attr:`ExperimentConfig.send_own_box`.
        ego_labels_history: their labels.
        ego_scores_history: their confidences (None: not known; boxes seen twice then keep
            the first, :attr:`freealign.AlignConfig.duplicate_fraction`).
        ego_odometry: ``(3, 3)`` ``T_egoNow_from_egoK`` per buffered frame.
        period_s: frame period (s).
        collabs: the messages.
        scene: the scene it belongs to.
        time_s: the frame's time (s).
        odometry_pose: ``(3, 3)`` the ego's own odometry pose now, ``T_origin_from_egoNow``
            (see :attr:`CollabInput.odometry_pose`).
    """

    name: str
    ego_id: str
    ego: Detections
    gt_boxes: NDArray[np.float64]
    ego_history: list[NDArray[np.float64]]
    ego_labels_history: list[NDArray[np.int64]]
    ego_odometry: list[NDArray[np.float64]]
    period_s: float
    collabs: list[CollabInput]
    scene: int = 0
    time_s: float = 0.0
    odometry_pose: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))
    ego_scores_history: list[NDArray[np.float64]] | None = None


@dataclass(frozen=True)
class CaseOutcome:
    """What the systems did with one :class:`EgoCase`.

    Attributes:
        fused: system -> fused detections in the ego frame.
        freealign_accepted: per message, whether FreeAlign accepted it in this frame
            (``late_freealign_frame``).
        freealign_wrong: per message, accepted by FreeAlign with a translation error > 3 m.
        link_accepted: per message, whether ``late_freealign`` fused it (its link accepted on
            this frame; with latency, as ``freealign_accepted``).
        link_wrong: per message, fused by ``late_freealign`` with a translation error > 3 m.
        tracked_used: per message, whether ``late_freealign_tracked`` fused it (accepted, or
            carried by the tracker and confirmed).
        tracked_wrong: per message, fused by ``late_freealign_tracked`` with a translation
            error > 3 m.
        coalign_refined: per message, whether the pose graph moved its pose.
        freealign_latency_s: per message, FreeAlign's latency estimate (NaN when rejected).
        link_latency_s: per message, the latency ``late_freealign`` fused it with (its link
            tracker's lag; NaN when dropped).
    """

    fused: dict[str, FusionResult]
    freealign_accepted: list[bool]
    freealign_wrong: list[bool]
    link_accepted: list[bool]
    link_wrong: list[bool]
    tracked_used: list[bool]
    tracked_wrong: list[bool]
    coalign_refined: list[bool]
    freealign_latency_s: list[float]
    link_latency_s: list[float] = field(default_factory=list)


@dataclass(frozen=True)
class SystemsReport:
    """AP of every system over an experiment, and what FreeAlign and CoAlign did.

    Attributes:
        ap: system -> :class:`APResult` (AP@0.3 / 0.5 / 0.7).
        n_cases: (frame, ego) cases evaluated.
        n_messages: messages received.
        n_freealign_accepted: messages FreeAlign accepted in their own frame
            (``late_freealign_frame``).
        n_freealign_wrong: accepted by FreeAlign with a translation error > 3 m.
        n_link_accepted: messages ``late_freealign`` fused (their link accepted on that
            frame).
        n_link_wrong: fused by ``late_freealign`` with a translation error > 3 m.
        n_tracked_used: messages ``late_freealign_tracked`` fused (accepted, or tracked and
            confirmed; the others were dropped).
        n_tracked_wrong: fused by ``late_freealign_tracked`` with a translation error > 3 m.
        n_coalign_refined: messages whose pose the pose graph refined.
        n_spoofed: messages with a spoofed reported pose.
        freealign_latency_correct: fraction of accepted late messages whose latency FreeAlign
            got right within half a period (NaN when there were none).
        link_latency_correct: the same for the messages ``late_freealign`` fused.
        config: the experiment.
    """

    ap: dict[str, APResult]
    n_cases: int
    n_messages: int
    n_freealign_accepted: int
    n_freealign_wrong: int
    n_link_accepted: int
    n_link_wrong: int
    n_tracked_used: int
    n_tracked_wrong: int
    n_coalign_refined: int
    n_spoofed: int
    freealign_latency_correct: float
    config: ExperimentConfig
    link_latency_correct: float = float("nan")

    def table(self) -> dict[str, dict[str, float]]:
        """``{system: {"ap30": .., "ap50": .., "ap70": ..}}``."""
        return {name: r.as_dict() for name, r in self.ap.items()}


def _scene_runs(frames: Sequence[SimFrame]) -> list[list[SimFrame]]:
    runs: list[list[SimFrame]] = []
    for f in frames:
        if runs and runs[-1][-1].frame.scene == f.frame.scene:
            runs[-1].append(f)
        else:
            runs.append([f])
    return runs


def build_cases(frames: Sequence[SimFrame], config: ExperimentConfig, *, period_s: float,
                rng: int | np.random.Generator | None = None) -> Iterator[EgoCase]:
    """Every (frame, ego) case of ``frames`` (:class:`freealign.sim.SimFrame`, in order) with
    enough history in its scene for the experiment's buffer and latency.

    Reported poses: each agent's true pose with GNSS noise of ``config.noise_std`` (drawn once
    per agent and frame, :func:`freealign.sim.gnss.noisy_pose`); under an attack, one agent per
    scene (drawn at random) spoofs its pose to every other ego
    (:func:`freealign.sim.gnss.spoofed_pose`).
    """
    gen = as_generator(rng)
    gnss = GnssConfig(pos_std_m=config.noise_std, rot_std_deg=config.noise_std)
    attack = AttackConfig(mode=config.attack)
    k_lat = config.latency_frames
    need = max(config.buffer_size - 1, k_lat)
    for run in _scene_runs(frames):
        agents_seen = sorted({a for f in run for a in f.frame.agents})
        attacker = (agents_seen[int(gen.integers(len(agents_seen)))]
                    if config.attack != "none" and agents_seen else None)
        report = _ReportedPoses(run, gnss, gen)
        for t in range(need, len(run)):
            frame = run[t].frame
            for ego_id in sorted(frame.agents):
                buffer = [run[t - j].frame.agents.get(ego_id) for j in range(config.buffer_size)]
                if any(b is None for b in buffer):
                    continue
                case = _case(run, t, ego_id, buffer, config, report, attacker, attack, period_s)
                if case is not None:
                    yield case


class _ReportedPoses:
    """The ``(4, 4)`` GNSS pose each agent reports in each frame of one scene, drawn once
    (every ego sees the same report)."""

    def __init__(self, run: list[SimFrame], gnss: GnssConfig, gen: np.random.Generator):
        self.run, self.gnss, self.gen = run, gnss, gen
        self._poses: dict[tuple[int, str], NDArray[np.float64]] = {}

    def __call__(self, t: int, agent_id: str) -> NDArray[np.float64]:
        key = (t, agent_id)
        if key not in self._poses:
            true = self.run[t].frame.agents[agent_id].T_global_from_agent
            self._poses[key] = noisy_pose(true, self.gnss, self.gen)
        return self._poses[key]


def _case(run: list[SimFrame], t: int, ego_id: str, buffer: list[AgentFrame],
          config: ExperimentConfig, report: _ReportedPoses, attacker: str | None,
          attack: AttackConfig, period_s: float) -> EgoCase | None:
    """The case of ``ego_id`` at frame ``t`` of one scene, None without collaborators."""
    k_lat = config.latency_frames
    ego = buffer[0]
    sent_buffer = [sending_own_box(b) for b in buffer] if config.send_own_box else buffer
    ego_poses = [se2_from_4x4(b.T_global_from_agent) for b in buffer]
    odometry = [se2_inverse(ego_poses[0]) @ P for P in ego_poses]
    ego_rep_4x4 = report(t, ego_id)
    ego_rep = se2_from_4x4(ego_rep_4x4)
    collabs = []
    for aid in sorted(run[t].frame.agents):
        if aid == ego_id:
            continue
        track = []
        for j in range(min(config.track_frames, t - k_lat + 1)):
            agent = run[t - k_lat - j].frame.agents.get(aid)
            if agent is None:
                break
            track.append(sending_own_box(agent) if config.send_own_box else agent)
        if not track:
            continue
        msg = track[0]
        rep = report(t - k_lat, aid)
        spoofed = attacker == aid
        if spoofed:
            rep = spoofed_pose(rep, ego_rep_4x4, attack)
        velocities = None
        if len(track) >= 2:
            poses = [se2_from_4x4(a.T_global_from_agent) for a in track]
            odo = [se2_inverse(poses[0]) @ P for P in poses]
            velocities = collaborator_velocities([a.boxes for a in track], odo,
                                                 period_s=period_s,
                                                 labels_history=[a.labels for a in track])
            slow = np.linalg.norm(velocities, axis=1) < config.static_speed_mps
            velocities[slow] = 0.0
        latency = k_lat * period_s
        collabs.append(CollabInput(
            agent_id=aid,
            detections=Detections.create(msg.boxes, msg.scores, msg.labels),
            T_true=se2_inverse(ego_poses[0]) @ se2_from_4x4(msg.T_global_from_agent),
            T_reported=se2_inverse(ego_rep) @ se2_from_4x4(rep),
            spoofed=spoofed, latency_s=latency,
            reported_latency_s=latency + config.clock_deviation_s,
            velocities_mps=velocities, odometry_pose=se2_from_4x4(msg.T_global_from_agent)))
    if not collabs:
        return None
    f = run[t].frame
    return EgoCase(
        name=f"scene {f.scene} frame {f.frame} ego {ego_id}", ego_id=ego_id,
        ego=Detections.create(ego.boxes, ego.scores, ego.labels), gt_boxes=ego.gt_boxes,
        ego_history=[b.boxes for b in sent_buffer],
        ego_labels_history=[b.labels for b in sent_buffer],
        ego_scores_history=[b.scores for b in sent_buffer],
        ego_odometry=odometry, period_s=period_s, collabs=collabs, scene=f.scene,
        time_s=float(t * period_s if run[t].time_s is None else run[t].time_s),
        odometry_pose=ego_poses[0])


def _message(c: CollabInput, T: NDArray[np.float64] | None, latency_s: float) -> CollabMessage:
    return CollabMessage(c.detections, T, c.velocities_mps, float(latency_s))


def _scores(case: EgoCase, k: int) -> NDArray[np.float64] | None:
    """The confidences of the ego's ``k``-th buffered frame, None when not known."""
    return None if case.ego_scores_history is None else case.ego_scores_history[k]


def _freealign(case: EgoCase, config: ExperimentConfig, tracker: PoseTracker | None
               ) -> tuple[list, list, list, list]:
    """FreeAlign's per-frame transforms and latencies (None / NaN when rejected), and the
    same with the tracker's carried poses filled in."""
    late = config.latency_frames > 0
    fa_T: list[NDArray[np.float64] | None] = []
    fa_latency: list[float] = []
    for c in case.collabs:
        if late:
            res = align_temporal(case.ego_history, c.detections.boxes, case.ego_odometry,
                                 period_s=case.period_s, config=config.align,
                                 ego_labels_history=case.ego_labels_history,
                                 ego_scores_history=case.ego_scores_history,
                                 collab_labels=c.detections.labels,
                                 collab_scores=c.detections.scores)
            fa_T.append(res.transform if res.success else None)
            fa_latency.append(-res.clock_offset_s if res.success else float("nan"))
        else:
            res = align(case.ego_history[0], c.detections.boxes,
                        ego_labels=case.ego_labels_history[0],
                        ego_scores=_scores(case, 0), collab_labels=c.detections.labels,
                        collab_scores=c.detections.scores, config=config.align,
                        prior=c.T_reported)
            fa_T.append(res.transform if res.success else None)
            fa_latency.append(0.0 if res.success else float("nan"))
    tracked_T, tracked_latency = list(fa_T), list(fa_latency)
    if tracker is None:
        return fa_T, fa_latency, tracked_T, tracked_latency
    for k, c in enumerate(case.collabs):
        key = (case.scene, case.ego_id, c.agent_id)
        if fa_T[k] is not None:
            tracker.update(key, fa_T[k], fa_latency[k], case.odometry_pose, c.odometry_pose,
                           case.time_s)
            continue
        carried = tracker.predict(key, case.odometry_pose, c.odometry_pose, case.time_s)
        if carried is None:
            continue
        T, latency = carried
        lag = round(latency / case.period_s) if late else 0
        lag = min(max(lag, 0), len(case.ego_history) - 1)
        T_k = se2_inverse(case.ego_odometry[lag]) @ T
        T_k = tracker.confirm(T_k, case.ego_history[lag], case.ego_labels_history[lag],
                              c.detections, config.align, ego_scores=_scores(case, lag))
        if T_k is not None:
            tracked_T[k], tracked_latency[k] = case.ego_odometry[lag] @ T_k, latency
    return fa_T, fa_latency, tracked_T, tracked_latency


def link_key(case: EgoCase, collab: CollabInput) -> tuple[int, str, str]:
    """The link of one message: ``(scene, ego id, collaborator id)``."""
    return (case.scene, case.ego_id, collab.agent_id)


def link_results(case: EgoCase, links: LinkStreams, *, late: bool = False
                 ) -> list[LinkResult]:
    """Each message of ``case`` fed to its link's tracker (``links``, updated in place): the
    ego's boxes now (with ``late``, its buffer ``ego_history`` and ``ego_odometry``, for
    :meth:`~freealign.fusion.links.LinkStreams.update_buffered`) and the collaborator's, both
    agents' odometry poses (the motions since the link's previous frame are taken from them)
    and the time (with ``late``, the message's timestamp: the case's time less the reported
    latency)."""
    if late:
        return [links.update_buffered(
            link_key(case, c), case.ego_history, c.detections.boxes,
            ego_odometry=case.ego_odometry, ego_pose=case.odometry_pose,
            collab_pose=c.odometry_pose, period_s=case.period_s,
            timestamp_s=case.time_s - c.reported_latency_s,
            ego_labels_history=case.ego_labels_history, collab_labels=c.detections.labels)
            for c in case.collabs]
    return [links.update(link_key(case, c), case.ego_history[0], c.detections.boxes,
                         ego_pose=case.odometry_pose, collab_pose=c.odometry_pose,
                         timestamp_s=case.time_s, ego_labels=case.ego_labels_history[0],
                         collab_labels=c.detections.labels)
            for c in case.collabs]


def run_case(case: EgoCase, config: ExperimentConfig,
             tracker: PoseTracker | None = None,
             links: LinkStreams | None = None) -> CaseOutcome:
    """Run the systems of ``config`` on one case; ``tracker`` (updated in place) carries
    FreeAlign's accepted poses between the cases of a sequence, given in time order, and
    ``links`` (updated in place; None: fresh ones, every link starting on this case) holds
    ``late_freealign``'s link trackers."""
    wanted = set(config.systems)
    n = len(case.collabs)
    late = config.latency_frames > 0
    fa_T: list = [None] * n
    fa_latency = [float("nan")] * n
    tracked_T, tracked_latency = list(fa_T), list(fa_latency)
    if wanted & {"late_freealign_frame", "late_freealign_tracked", "late_freealign_timestamp"}:
        fa_T, fa_latency, tracked_T, tracked_latency = _freealign(case, config, tracker)
    link_T, link_latency = list(fa_T), list(fa_latency)
    if "late_freealign" in wanted:
        results = link_results(case, LinkStreams(config.link_config) if links is None
                               else links, late=late)
        link_T = [r.transform if r.success else None for r in results]
        link_latency = [r.lag_frames * case.period_s if r.success else float("nan")
                        for r in results]
    refined = np.zeros(n, dtype=bool)
    messages: dict[str, list[CollabMessage]] = {
        "single": [],
        "late_gnss": [_message(c, c.T_reported, c.reported_latency_s) for c in case.collabs],
        "late_freealign": [_message(c, T, lat) for c, T, lat in
                           zip(case.collabs, link_T, link_latency, strict=True)],
        "late_freealign_frame": [_message(c, T, lat) for c, T, lat in
                                 zip(case.collabs, fa_T, fa_latency, strict=True)],
        "late_freealign_tracked": [_message(c, T, lat) for c, T, lat in
                                   zip(case.collabs, tracked_T, tracked_latency, strict=True)],
        "late_true_pose": [_message(c, c.T_true, c.reported_latency_s) for c in case.collabs],
        "late_freealign_timestamp": [_message(c, T, c.reported_latency_s) for c, T in
                                     zip(case.collabs, fa_T, strict=True)],
    }
    if "coalign_like" in wanted:
        graph = coalign_refine([case.ego.boxes, *[c.detections.boxes for c in case.collabs]],
                               [np.eye(3), *[c.T_reported for c in case.collabs]],
                               config=config.coalign)
        refined = graph.refined[1:]
        messages["coalign_like"] = [_message(c, graph.transforms[k + 1], c.reported_latency_s)
                                    for k, c in enumerate(case.collabs)]
    fused = {name: late_fuse(case.ego, messages[name], config.fusion)
             for name in config.systems}
    def wrong(transforms: list) -> list[bool]:
        return [T is not None and pose_error(T, c.T_true)[0] > CORRECT_TRANSLATION_M
                for T, c in zip(transforms, case.collabs, strict=True)]

    return CaseOutcome(fused=fused, freealign_accepted=[T is not None for T in fa_T],
                       freealign_wrong=wrong(fa_T),
                       link_accepted=[T is not None for T in link_T], link_wrong=wrong(link_T),
                       tracked_used=[T is not None for T in tracked_T],
                       tracked_wrong=wrong(tracked_T), coalign_refined=[bool(r) for r in refined],
                       freealign_latency_s=fa_latency, link_latency_s=link_latency)


def run_systems(frames: Sequence[SimFrame], config: ExperimentConfig, *, period_s: float,
                limits_m: Sequence[float] | None,
                iou_thresholds: Sequence[float] = IOU_THRESHOLDS,
                rng: int | np.random.Generator | None = None,
                progress: bool = True) -> SystemsReport:
    """Every system of ``config`` on every case of ``frames`` (:func:`build_cases`), AP over
    all of them.

    Args:
        frames: simulated frames in order (``freealign.sim.simulate``).
        config: the experiment.
        period_s: the preset's frame period (s).
        limits_m: evaluation range ``(x_min, x_max, y_min, y_max)`` (m, ego frame).
        iou_thresholds: AP thresholds.
        rng: seed of the reported poses and the attacker.
        progress: show a progress bar.
    """
    acc = {name: APAccumulator(iou_thresholds, limits_m) for name in config.systems}
    n_cases = n_msgs = n_acc = n_wrong = n_used = n_used_wrong = n_ref = n_spoof = 0
    n_link = n_link_wrong = 0
    lat_ok: list[bool] = []
    link_lat_ok: list[bool] = []
    tracker = PoseTracker(config.max_track_age_s) if config.max_track_age_s > 0 else None
    links = LinkStreams(config.link_config)
    cases = build_cases(frames, config, period_s=period_s, rng=rng)
    for case in tqdm(cases, desc="cases", unit="case", disable=not progress):
        out = run_case(case, config, tracker, links)
        for name, res in out.fused.items():
            acc[name].add(res.detections.boxes, res.detections.scores, case.gt_boxes)
        n_cases += 1
        n_msgs += len(case.collabs)
        n_acc += sum(out.freealign_accepted)
        n_wrong += sum(out.freealign_wrong)
        n_link += sum(out.link_accepted)
        n_link_wrong += sum(out.link_wrong)
        n_used += sum(out.tracked_used)
        n_used_wrong += sum(out.tracked_wrong)
        n_ref += sum(out.coalign_refined)
        n_spoof += sum(c.spoofed for c in case.collabs)
        if config.latency_frames > 0:
            lat_ok += [abs(lat - c.latency_s) <= period_s / 2
                       for lat, c in zip(out.freealign_latency_s, case.collabs, strict=True)
                       if np.isfinite(lat)]
            link_lat_ok += [abs(lat - c.latency_s) <= period_s / 2
                            for lat, c in zip(out.link_latency_s, case.collabs, strict=True)
                            if np.isfinite(lat)]
    return SystemsReport(
        ap={name: a.result() for name, a in acc.items()}, n_cases=n_cases, n_messages=n_msgs,
        n_freealign_accepted=n_acc, n_freealign_wrong=n_wrong, n_link_accepted=n_link,
        n_link_wrong=n_link_wrong, n_tracked_used=n_used,
        n_tracked_wrong=n_used_wrong, n_coalign_refined=n_ref, n_spoofed=n_spoof,
        freealign_latency_correct=float(np.mean(lat_ok)) if lat_ok else float("nan"),
        config=config,
        link_latency_correct=float(np.mean(link_lat_ok)) if link_lat_ok else float("nan"))


@dataclass(frozen=True)
class FrameFusion:
    """The systems on one frame of any dataset (no history: no latency, no tracker).

    Attributes:
        ego_id: the ego.
        fused: ``single``, ``late_gnss``, ``late_freealign``, ``late_true_pose`` -> fused
            detections in the ego frame.
        accepted: collaborator id -> whether FreeAlign accepted its message.
        T_true: collaborator id -> ``(3, 3)`` true ``T_ego_from_collab``.
        T_reported: collaborator id -> the noisy reported one.
    """

    ego_id: str
    fused: dict[str, FusionResult]
    accepted: dict[str, bool]
    T_true: dict[str, NDArray[np.float64]]
    T_reported: dict[str, NDArray[np.float64]]


def fuse_frame(frame: Frame, ego_id: str, *, noise_std: float = 2.0,
               rng: int | np.random.Generator | None = None,
               align_config: AlignConfig | None = None,
               fusion: FusionConfig | None = None) -> FrameFusion:
    """Late fusion of every other agent of ``frame`` into ``ego_id``'s frame, by GNSS poses
    with noise ``noise_std`` (m and deg, :func:`freealign.sim.gnss.noisy_pose` on every
    agent), by FreeAlign and by the true pose (see the module docstring)."""
    if ego_id not in frame.agents:
        raise ValueError(f"ego_id: expected one of {sorted(frame.agents)}, got {ego_id!r}")
    gen = as_generator(rng)
    gnss = GnssConfig(pos_std_m=noise_std, rot_std_deg=noise_std)
    ego = frame.agents[ego_id]
    ego_det = Detections.create(ego.boxes, ego.scores, ego.labels)
    ego_rep = se2_from_4x4(noisy_pose(ego.T_global_from_agent, gnss, gen))
    messages: dict[str, list[CollabMessage]] = {"late_gnss": [], "late_freealign": [],
                                                "late_true_pose": []}
    accepted, T_true, T_rep = {}, {}, {}
    for aid in sorted(frame.agents):
        if aid == ego_id:
            continue
        c = frame.agents[aid]
        det = Detections.create(c.boxes, c.scores, c.labels)
        T_true[aid] = se2_inverse(ego.pose) @ c.pose
        T_rep[aid] = se2_inverse(ego_rep) @ se2_from_4x4(
            noisy_pose(c.T_global_from_agent, gnss, gen))
        res = align(ego.boxes, c.boxes, ego_labels=ego.labels, collab_labels=c.labels,
                    config=align_config, prior=T_rep[aid])
        accepted[aid] = res.success
        messages["late_gnss"].append(CollabMessage(det, T_rep[aid]))
        messages["late_freealign"].append(CollabMessage(det, res.transform if res.success
                                                        else None))
        messages["late_true_pose"].append(CollabMessage(det, T_true[aid]))
    fused = {"single": late_fuse(ego_det, [], fusion)}
    fused.update({name: late_fuse(ego_det, msgs, fusion) for name, msgs in messages.items()})
    return FrameFusion(ego_id, fused, accepted, T_true, T_rep)
