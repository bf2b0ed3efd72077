"""``freealign node``: one agent of the live runtime, over Eclipse Zenoh (extra ``live``).

A node is one process per agent. It

* takes its own sensor frames (:class:`~freealign.live.message.DetectionMessage`, the binary
  format) on ``freealign/<agent>/input`` (:func:`input_key`; a sensor driver or the replay puts
  them there) or from :meth:`LiveNode.feed`, keeps the last ``buffer_frames`` of them and
  republishes each on ``freealign/<agent>/detections`` (the input's own bytes are re-encoded:
  only a valid frame of its own agent goes out);
* subscribes to ``freealign/*/detections``; every other agent id it hears becomes a link, with
  its own :class:`~freealign.temporal.link.LinkTracker` (created on first sight, so a restarted
  node rebuilds its links from the stream; a sender whose sequence numbers start again is a new
  link);
* feeds each collaborator message to its link's tracker with the buffer
  (:meth:`~freealign.temporal.link.LinkTracker.update_buffered`: the temporal search pairs a
  late message with the buffered own frame of its capture time) and both agents' odometry
  motions, from the odometry poses the messages carry, so a lost message costs nothing but its
  frame; it publishes one :func:`~freealign.live.topics.pose_record` per update on
  ``freealign/<agent>/poses`` (with one field beyond the contract: ``ego_seq``, the sequence
  number of the own frame the pose is relative to);
* on each own frame, publishes one :func:`~freealign.live.topics.fused_record` on
  ``freealign/<agent>/fused``: its boxes merged (:func:`freealign.fusion.late.late_fuse`) with
  the latest accepted message of each link (at most ``max_pose_age_s`` old, and none once the
  tracker dropped or reset the link's pose), moved into the current frame by the accepted pose
  and the own odometry, and by the boxes' velocities (short
  tracks over the link's consecutive messages) times the message's age.

**Clock offset** of a link (collaborator clock minus own clock): when the tracker accepts, it
paired the message with the buffered own frame ``lag_frames`` back; both were captured at the
same instant (to within half a period), so the offset is the message's capture time minus
that frame's capture time. It is reported on accepted updates only (None otherwise).

**Threads.** The Zenoh callbacks only decode and validate (a malformed, oversized, NaN-holding
or wrong-version payload is dropped and counted by cause, :class:`~freealign.live.message.
MessageError`) and append to a bounded queue (``queue_size``; when full the oldest entry is
dropped and counted); one worker thread runs the trackers and publishes. An exception in the
worker is logged and counted, never fatal. :meth:`LiveNode.stop` (the CLI calls it on SIGINT /
SIGTERM) stops the worker, undeclares everything and closes the session.

**Clock.** A node's clock is the host's ``time.time()`` plus ``clock_offset_s`` (0 but in a
replay, which gives every node its own misset clock); ``received_s`` / ``published_s`` are on
it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Self

import numpy as np
from numpy.typing import NDArray

from freealign._validation import check_positive
from freealign.fusion.late import (
    CollabMessage,
    Detections,
    FusionConfig,
    collaborator_velocities,
    compensate_latency,
    late_fuse,
    rotate_velocities,
)
from freealign.geometry import se2_to_4x4, transform_boxes, transform_points
from freealign.live.message import DetectionMessage, MessageError, decode_message, encode_message
from freealign.live.topics import (
    check_agent_id,
    detections_key,
    encode_json,
    fused_key,
    fused_record,
    key_agent,
    pose_record,
    poses_key,
)
from freealign.pose import fit_covariance
from freealign.reasons import ReasonCode
from freealign.temporal.link import LinkConfig, LinkResult, LinkTracker

__all__ = ["COUNTERS", "LiveNode", "NodeConfig", "NodeCore", "input_key", "warm_up"]

log = logging.getLogger(__name__)

COUNTERS: tuple[str, ...] = (
    "own_frames", "detections_published", "messages_received", "malformed_dropped",
    "queue_dropped", "superseded_dropped", "stale_dropped", "foreign_input_dropped", "own_echo_ignored",
    "no_own_frame_dropped", "links_created", "links_restarted", "poses_published",
    "poses_accepted", "fused_published", "worker_errors")
"""The counters a node keeps (:meth:`LiveNode.counters`), all starting at 0:

* ``own_frames``: own frames taken from the input; ``detections_published``: republished;
* ``messages_received``: valid collaborator messages queued; ``malformed_dropped``: payloads
  that failed validation (input or detections; by cause in ``malformed_by_kind``);
* ``queue_dropped``: oldest entries pushed out of a full queue; ``superseded_dropped``: a
  queued collaborator message skipped because a newer one of the same link is queued (under
  load the worker works on each link's newest message);
* ``stale_dropped``: a collaborator message not newer than the link's last one;
* ``foreign_input_dropped``: an input frame of another agent id; ``own_echo_ignored``: its own
  detections heard back;
* ``no_own_frame_dropped``: a collaborator message before the node had an own frame;
* ``links_created`` / ``links_restarted``: links made on first sight / when a sender's sequence
  numbers started again;
* ``poses_published`` / ``poses_accepted``: pose records / those with ``success``;
* ``fused_published``: fused records; ``worker_errors``: exceptions caught in the worker.
"""


def _inv(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """Inverse of a ``(3, 3)`` SE(2) matrix already validated (decoded messages are)."""
    out = np.eye(3)
    out[:2, :2] = T[:2, :2].T
    out[:2, 2] = -T[:2, :2].T @ T[:2, 2]
    return out


def input_key(agent: str) -> str:
    """``freealign/<agent>/input``: where a node takes its own sensor frames (binary format)."""
    return f"freealign/{check_agent_id(agent)}/input"


@dataclass(frozen=True, kw_only=True)
class NodeConfig:
    """One node.

    Attributes:
        agent: its agent id.
        listen: Zenoh endpoints it listens on (``tcp/0.0.0.0:7447``).
        connect: endpoints of the peers it connects to.
        period_s: its sensor's frame period (s).
        buffer_frames: own frames kept for the temporal search (the largest lag it can
            pair is ``buffer_frames - 1`` frames).
        queue_size: capacity of each of its two queues (own frames, collaborator messages).
        track_frames: consecutive messages of a link its velocity tracks use (1: none).
        static_speed_mps: tracked speeds below this (m/s) are taken as 0.
        max_pose_age_s: an accepted message older than this (s, own clock) is not fused.
        clock_offset_s: added to the host clock to give the node's clock (s).
        link: the link trackers' configuration.
        fusion: how fused boxes are merged.

    Raises:
        ValueError: a bad id, endpoint or value (named).
    """

    agent: str
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    period_s: float = 0.1
    buffer_frames: int = 5
    queue_size: int = 64
    track_frames: int = 3
    static_speed_mps: float = 1.0
    max_pose_age_s: float = 1.0
    clock_offset_s: float = 0.0
    link: LinkConfig = field(default_factory=LinkConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)

    def __post_init__(self) -> None:
        from freealign.live._zenoh import check_endpoint

        check_agent_id(self.agent)
        object.__setattr__(self, "listen", tuple(check_endpoint(e, "listen")
                                                 for e in self.listen))
        object.__setattr__(self, "connect", tuple(check_endpoint(e, "connect")
                                                  for e in self.connect))
        check_positive("period_s", self.period_s)
        check_positive("max_pose_age_s", self.max_pose_age_s)
        for name, low in (("buffer_frames", 1), ("queue_size", 1), ("track_frames", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
        if not math.isfinite(self.clock_offset_s):
            raise ValueError(f"clock_offset_s: expected a finite number (s), got "
                             f"{self.clock_offset_s!r}")
        if not isinstance(self.link, LinkConfig):
            raise ValueError(f"link: expected a LinkConfig, got {type(self.link).__name__}")  # noqa: TRY004
        if not isinstance(self.fusion, FusionConfig):
            raise ValueError(f"fusion: expected a FusionConfig, got {type(self.fusion).__name__}")  # noqa: TRY004


@dataclass
class _Link:
    tracker: LinkTracker
    last_seq: int
    last_capture_s: float
    ego_pose: NDArray[np.float64] | None = None
    collab_pose: NDArray[np.float64] | None = None
    history: deque = field(default_factory=deque)
    accepted: tuple[DetectionMessage, NDArray[np.float64], NDArray[np.float64], float,
                    NDArray[np.float64] | None] | None = None
    """(message, T_egoThen_from_collabCapture, ego odometry pose then, clock offset s, its
    boxes' velocities or None) of the latest accepted update."""


class NodeCore:
    """A node's state and computation, without the transport (what the worker thread runs).

    Args:
        config: the node.
    """

    def __init__(self, config: NodeConfig) -> None:
        if not isinstance(config, NodeConfig):
            raise ValueError(f"config: expected a NodeConfig, got {type(config).__name__}")  # noqa: TRY004
        self.config = config
        self.own: deque[DetectionMessage] = deque(maxlen=config.buffer_frames)
        self.links: dict[str, _Link] = {}
        self.counts: dict[str, int] = dict.fromkeys(COUNTERS, 0)

    def own_frame(self, msg: DetectionMessage) -> dict[str, Any] | None:
        """Take one own frame into the buffer: its fused record, or None when the frame is
        not this agent's or not newer than the last."""
        if msg.agent != self.config.agent:
            self.counts["foreign_input_dropped"] += 1
            return None
        if self.own and msg.capture_time_s <= self.own[0].capture_time_s:
            self.counts["stale_dropped"] += 1
            return None
        self.own.appendleft(msg)
        self.counts["own_frames"] += 1
        return self.fused(msg)

    def fused(self, now: DetectionMessage) -> dict[str, Any]:
        """The fused record of own frame ``now`` (the newest in the buffer)."""
        cfg = self.config
        ego = Detections(now.boxes, now.scores, now.labels)
        messages, names = [], []
        for agent, link in self.links.items():
            if link.accepted is None:
                continue
            msg, T_then, ego_pose_then, offset_s, velocities = link.accepted
            age_s = now.capture_time_s - (msg.capture_time_s - offset_s)
            if not 0.0 <= age_s <= cfg.max_pose_age_s:
                continue
            T_now = _inv(now.odometry_pose) @ ego_pose_then @ T_then
            messages.append(CollabMessage(Detections(msg.boxes, msg.scores, msg.labels), T_now,
                                          velocities, age_s))
            names.append(agent)
        result = late_fuse(ego, messages, cfg.fusion)
        collaborators = {}
        for name, m in zip(names, messages, strict=True):
            boxes = transform_boxes(m.T_ego_from_collab, m.detections.boxes)
            if m.velocities_mps is not None and len(boxes):
                boxes = compensate_latency(
                    boxes, rotate_velocities(m.T_ego_from_collab, m.velocities_mps), m.latency_s)
            collaborators[name] = boxes
        return fused_record(agent=cfg.agent, seq=now.seq, capture_time_s=now.capture_time_s,
                            own_boxes=now.boxes, own_scores=now.scores,
                            fused_boxes=result.detections.boxes,
                            fused_scores=result.detections.scores, collaborators=collaborators)

    def track_velocities(self, agent: str) -> None:
        """Estimate the velocities of the boxes of link ``agent``'s latest accepted message
        (once; the worker calls it after publishing the pose, off the pose's latency)."""
        link = self.links.get(agent)
        if link is None or link.accepted is None or link.accepted[4] is not None:
            return
        v = self._velocities(link, link.accepted[0])
        if v is not None:
            link.accepted = (*link.accepted[:4], v)

    def _velocities(self, link: _Link, msg: DetectionMessage) -> NDArray[np.float64] | None:
        """Velocities of ``msg``'s boxes from the link's consecutive messages up to it."""
        run = []
        for past in link.history:  # newest first
            if past.seq != msg.seq - len(run):
                break
            run.append(past)
        if len(run) < 2 or self.config.track_frames < 2:
            return None
        odo = [_inv(run[0].odometry_pose) @ p.odometry_pose for p in run]
        v = collaborator_velocities([p.boxes for p in run], odo, period_s=self.config.period_s,
                                    labels_history=[p.labels for p in run])
        v[np.linalg.norm(v, axis=1) < self.config.static_speed_mps] = 0.0
        return v

    def collab(self, msg: DetectionMessage, received_s: float, clock: Any) -> dict | None:
        """Feed one collaborator message to its link; the pose record (None when dropped).

        ``clock()`` gives the node's time (s) when the record is stamped ``published_s``.
        """
        cfg = self.config
        link = self.links.get(msg.agent)
        if link is not None and msg.capture_time_s <= link.last_capture_s:
            self.counts["stale_dropped"] += 1
            return None
        if link is not None and msg.seq <= link.last_seq:
            self.counts["links_restarted"] += 1
            link = None
        if not self.own:
            self.counts["no_own_frame_dropped"] += 1
            return None
        if link is None:
            link = _Link(LinkTracker(cfg.link), msg.seq, msg.capture_time_s,
                         history=deque(maxlen=cfg.track_frames))
            if msg.agent not in self.links:
                self.counts["links_created"] += 1
            self.links[msg.agent] = link
        frames = list(self.own)
        P0 = frames[0].odometry_pose
        odometry = [_inv(P0) @ f.odometry_pose for f in frames]
        odometry[0] = np.eye(3)
        res = link.tracker.update_buffered(
            [f.boxes for f in frames], msg.boxes, ego_odometry=odometry,
            ego_motion=None if link.ego_pose is None else _inv(link.ego_pose) @ P0,
            collab_motion=(None if link.collab_pose is None
                           else _inv(link.collab_pose) @ msg.odometry_pose),
            period_s=cfg.period_s, ego_labels_history=[f.labels for f in frames],
            ego_scores_history=[f.scores for f in frames], collab_labels=msg.labels,
            collab_scores=msg.scores, timestamp_s=msg.capture_time_s)
        link.ego_pose, link.collab_pose = P0, msg.odometry_pose
        link.last_seq, link.last_capture_s = msg.seq, msg.capture_time_s
        link.history.appendleft(msg)
        k = min(res.lag_frames, len(frames) - 1)
        offset_s = msg.capture_time_s - frames[k].capture_time_s if res.success else None
        covariance = self._covariance(res, msg, frames[k], odometry[k]) if res.success else None
        if res.success:
            link.accepted = (msg, res.transform, P0, offset_s, None)
            self.counts["poses_accepted"] += 1
        elif res.dropped is not None:  # the tracker withdrew its pose: fuse nothing of it
            link.accepted = None
        published_s = clock()
        try:
            code = ReasonCode.of(res.reason).value
        except ValueError:
            code = ReasonCode.ERROR.value
        record = pose_record(
            agent=cfg.agent, collaborator=msg.agent, seq=msg.seq, success=res.success,
            reason_code=code, reason=res.reason,
            transform_4x4=se2_to_4x4(res.transform) if res.success else None,
            covariance=covariance,
            evidence=None if res.evidence is None else res.evidence.evidence_nats,
            frames_tracked=res.frames_tracked, lag_frames=k, clock_offset_s=offset_s,
            capture_time_s=msg.capture_time_s, received_s=received_s, published_s=published_s)
        record["ego_seq"] = frames[0].seq
        self.counts["poses_published"] += 1
        return record

    def _covariance(self, res: LinkResult, msg: DetectionMessage, frame: DetectionMessage,
                    odometry_k: NDArray[np.float64]) -> NDArray[np.float64] | None:
        """``(3, 3)`` covariance of the accepted pose over ``x, y [m], yaw [rad]``: the rigid
        fit's (:func:`freealign.pose.fit_covariance`) over the collaborator boxes that land
        within 2 m of a box of the paired own frame, at the link's centre noise."""
        T_k = _inv(odometry_k) @ res.transform  # T_egoK_from_collab
        if not len(msg.boxes) or not len(frame.boxes):
            return None
        moved = transform_points(T_k, msg.boxes[:, :2])
        d = np.linalg.norm(moved[:, None, :] - frame.boxes[None, :, :2], axis=2)
        src = msg.boxes[d.min(axis=1) <= 2.0, :2]
        noise = res.noise_m if math.isfinite(res.noise_m) else self.config.link.align.centre_noise_m
        try:
            cov = fit_covariance(src, T_k, noise)
        except ValueError:
            return None
        J = np.eye(3)
        J[:2, :2] = odometry_k[:2, :2]
        return J @ cov @ J.T


def warm_up(config: NodeConfig) -> None:
    """Run one link through a throwaway tracker on a planted pair (two buffered frames), so
    that the search's compiled kernels are loaded (``freealign.kernel``; from numba's cache,
    or compiled on a first run) before the first real message waits on them."""
    from freealign.evaluation.planted import make_pair

    pair = make_pair(8, 4, 4, 0.05, 0)
    tracker = LinkTracker(config.link)
    for _ in range(2):
        tracker.update_buffered([pair.ego_boxes, pair.ego_boxes], pair.collab_boxes,
                                ego_odometry=[np.eye(3), np.eye(3)], ego_motion=np.eye(3),
                                collab_motion=np.eye(3), period_s=config.period_s)


class LiveNode:
    """A running node: a Zenoh session, its subscriptions, queues and worker thread.

    Args:
        config: the node.

    Use :meth:`start` then :meth:`stop` (or ``with LiveNode(cfg) as node:``).
    """

    def __init__(self, config: NodeConfig) -> None:
        self.core = NodeCore(config)
        self.config = config
        self._own_q: deque[DetectionMessage] = deque(maxlen=config.queue_size)
        self._collab_q: deque[tuple[DetectionMessage, float]] = deque(maxlen=config.queue_size)
        self._wake = threading.Condition()
        self._lock = threading.Lock()
        self._input_lock = threading.Lock()
        self._last_input_s = -math.inf
        self._stop = threading.Event()
        self._counts: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self.malformed_by_kind: dict[str, int] = {}
        self._session: Any = None
        self._declared: list[Any] = []
        self._pubs: dict[str, Any] = {}
        self._worker: threading.Thread | None = None

    def now_s(self) -> float:
        """The node's clock (s): host time plus ``clock_offset_s``."""
        return time.time() + self.config.clock_offset_s

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        """Warm the search up (:func:`warm_up`), open the session, declare the publishers and
        subscribers, start the worker.

        Raises:
            MissingExtraError: ``zenoh`` is not installed.
        """
        from freealign.live._zenoh import open_session, publisher

        cfg = self.config
        warm_up(cfg)
        self._session = open_session(cfg.listen, cfg.connect, feature="freealign node")
        s = self._session
        self._pubs = {"detections": publisher(s, detections_key(cfg.agent)),
                      "poses": publisher(s, poses_key(cfg.agent)),
                      "fused": publisher(s, fused_key(cfg.agent))}
        self._declared = [
            s.declare_subscriber(detections_key("*"), self._on_detections),
            s.declare_subscriber(input_key(cfg.agent), self._on_input)]
        self._worker = threading.Thread(target=self._run, name=f"freealign-node-{cfg.agent}",
                                        daemon=True)
        self._worker.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the worker, undeclare the subscriptions and publishers, close the session."""
        self._stop.set()
        with self._wake:
            self._wake.notify_all()
        if self._worker is not None:
            self._worker.join(timeout_s)
            self._worker = None
        for entity in [*self._declared, *self._pubs.values()]:
            try:
                entity.undeclare()
            except Exception:  # a closing session may already have dropped it
                log.debug("undeclare failed", exc_info=True)
        self._declared, self._pubs = [], {}
        if self._session is not None:
            self._session.close()
            self._session = None

    def counters(self) -> dict[str, Any]:
        """A snapshot of :data:`COUNTERS` plus ``malformed_by_kind`` and ``links``."""
        with self._lock:
            out: dict[str, Any] = {k: self._counts[k] + self.core.counts[k] for k in COUNTERS}
            out["malformed_by_kind"] = dict(self.malformed_by_kind)
        out["links"] = sorted(self.core.links)
        return out

    def _count(self, name: str, kind: str | None = None) -> None:
        with self._lock:
            self._counts[name] += 1
            if kind is not None:
                self.malformed_by_kind[kind] = self.malformed_by_kind.get(kind, 0) + 1

    def _decode(self, sample: Any) -> DetectionMessage | None:
        try:
            return decode_message(sample.payload.to_bytes())
        except MessageError as error:
            self._count("malformed_dropped", error.kind)
            return None

    def _push(self, queue: deque, item: Any) -> None:
        with self._wake:
            if len(queue) == queue.maxlen:
                self._count("queue_dropped")
            queue.append(item)
            self._wake.notify()

    def feed(self, msg: DetectionMessage) -> None:
        """Take one own sensor frame (as a put on :func:`input_key` does): republish it on the
        detections key at once and queue it for the worker (buffer and fused record)."""
        if not isinstance(msg, DetectionMessage):
            raise ValueError(f"msg: expected a DetectionMessage, got {type(msg).__name__}")  # noqa: TRY004
        with self._input_lock:
            if msg.agent != self.config.agent:
                self._count("foreign_input_dropped")
                return
            if msg.capture_time_s <= self._last_input_s:
                self._count("stale_dropped")
                return
            self._last_input_s = msg.capture_time_s
            self._put("detections", encode_message(msg))
            self._count("detections_published")
        self._push(self._own_q, msg)

    def _on_input(self, sample: Any) -> None:
        msg = self._decode(sample)
        if msg is not None:
            self.feed(msg)

    def _on_detections(self, sample: Any) -> None:
        received_s = self.now_s()
        try:
            agent, _ = key_agent(str(sample.key_expr))
        except ValueError:
            self._count("malformed_dropped", "key")
            return
        if agent == self.config.agent:
            self._count("own_echo_ignored")
            return
        msg = self._decode(sample)
        if msg is None:
            return
        if msg.agent != agent:
            self._count("malformed_dropped", "agent")
            return
        self._count("messages_received")
        self._push(self._collab_q, (msg, received_s))

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._wake:
                if not self._own_q and not self._collab_q:
                    self._wake.wait(0.1)
                own = self._own_q.popleft() if self._own_q else None
                collab = self._collab_q.popleft() if own is None and self._collab_q else None
                if collab is not None and any(m.agent == collab[0].agent
                                              for m, _ in self._collab_q):
                    self._count("superseded_dropped")
                    continue
            try:
                if own is not None:
                    record = self.core.own_frame(own)
                    if record is not None:
                        self._put("fused", encode_json(record))
                        self.core.counts["fused_published"] += 1
                elif collab is not None:
                    record = self.core.collab(collab[0], collab[1], self.now_s)
                    if record is not None:
                        self._put("poses", encode_json(record))
                        self.core.track_velocities(collab[0].agent)
            except Exception:  # a bug on one message must not take the node down
                log.exception("node %s: worker error", self.config.agent)
                self._count("worker_errors")

    def _put(self, kind: str, payload: bytes) -> None:
        pub = self._pubs.get(kind)
        if pub is not None:
            pub.put(payload)
