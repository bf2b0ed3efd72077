"""One :class:`~freealign.temporal.link.LinkTracker` per link, fed from odometry poses.

A system that receives messages from several collaborators, possibly over several scenes (or
drives), keeps one tracker per link: :class:`LinkStreams` creates it the first time it sees a
link's key and remembers both agents' odometry poses at that link's previous frame, so each
update gets the motions since then (:func:`odometry_motion`), whatever frames the link missed
in between; the timestamps let the tracker reset the link after a gap
(:attr:`~freealign.temporal.link.LinkConfig.max_gap_s`). A late message goes through
:meth:`LinkStreams.update_buffered`, with the ego's buffer of recent frames.

An odometry pose is ``T_origin_from_agent`` ``(3, 3)`` of one agent: its pose in any origin
that stays fixed for that agent (the two agents' origins need not be the same, only
differences of one agent's poses are used).
"""

from __future__ import annotations

from collections.abc import Hashable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import finite_float
from freealign.geometry import rigid_se2, se2_inverse
from freealign.temporal.link import LinkConfig, LinkResult, LinkTracker

__all__ = ["LinkStreams", "odometry_motion"]


def odometry_motion(pose_prev: ArrayLike, pose_now: ArrayLike) -> NDArray[np.float64]:
    """An agent's motion between two frames from its odometry poses.

    Args:
        pose_prev: ``(3, 3)`` SE(2) ``T_origin_from_agentPrev`` (or ``(4, 4)``, projected onto
            the ground plane).
        pose_now: ``(3, 3)`` ``T_origin_from_agentNow``, the same origin.

    Returns:
        ``(3, 3)`` ``T_agentPrev_from_agentNow = inv(pose_prev) @ pose_now``: where the agent is
        now, seen from where it was (the ``*_motion`` of
        :meth:`~freealign.temporal.link.LinkTracker.update`).

    Raises:
        ValueError: a pose that is not a rigid transform.
    """
    return se2_inverse(rigid_se2(pose_prev, "pose_prev")) @ rigid_se2(pose_now, "pose_now")


@dataclass
class _Stream:
    tracker: LinkTracker
    ego_pose: NDArray[np.float64]
    collab_pose: NDArray[np.float64]


class LinkStreams:
    """A :class:`~freealign.temporal.link.LinkTracker` per link key, created on first sight.

    Each link's frames must come in time order; links are independent of each other (one link's
    frames may interleave with another's).

    Args:
        config: the trackers' :class:`~freealign.temporal.link.LinkConfig`; None for the
            defaults.

    Raises:
        ValueError: ``config`` is not a :class:`~freealign.temporal.link.LinkConfig` or None.
    """

    def __init__(self, config: LinkConfig | None = None):
        cfg = LinkConfig() if config is None else config
        if not isinstance(cfg, LinkConfig):
            raise ValueError(f"config: expected LinkConfig or None, got {type(cfg).__name__}")  # noqa: TRY004 (bad input is ValueError)
        self.config = cfg
        self._streams: dict[Hashable, _Stream] = {}

    def __len__(self) -> int:
        """Links seen so far."""
        return len(self._streams)

    def __contains__(self, key: object) -> bool:
        return key in self._streams

    def __iter__(self) -> Iterator[Hashable]:
        """The links seen so far, in the order they were first seen."""
        return iter(list(self._streams))

    def keys(self) -> list[Hashable]:
        """The links seen so far, in the order they were first seen."""
        return list(self._streams)

    def tracker(self, key: Hashable) -> LinkTracker:
        """The tracker of link ``key``; ``KeyError`` if it was never updated."""
        return self._streams[key].tracker

    def update(
        self,
        key: Hashable,
        ego_boxes: ArrayLike,
        collab_boxes: ArrayLike,
        *,
        ego_pose: ArrayLike,
        collab_pose: ArrayLike,
        timestamp_s: float,
        ego_labels: ArrayLike | None = None,
        collab_labels: ArrayLike | None = None,
        ego_scores: ArrayLike | None = None,
        collab_scores: ArrayLike | None = None,
    ) -> LinkResult:
        """Feed link ``key`` its next frame.

        Args:
            key: the link (any hashable, e.g. ``(scene, ego id, collaborator id)``).
            ego_boxes: ``(N, 7)`` the ego's boxes now, in its frame (m, rad).
            collab_boxes: ``(M, 7)`` the collaborator's, in its frame, sensed at the same time.
            ego_pose: ``(3, 3)`` (or ``(4, 4)``) the ego's odometry pose now,
                ``T_egoOrigin_from_egoNow``.
            collab_pose: the collaborator's, ``T_collabOrigin_from_collabNow``.
            timestamp_s: the frame's time (s).
            ego_labels, collab_labels, ego_scores, collab_scores: as
                :meth:`~freealign.temporal.link.LinkTracker.update`.

        Returns:
            the tracker's :class:`~freealign.temporal.link.LinkResult`: ``transform`` is
            ``T_egoNow_from_collabNow`` when ``success``.

        Raises:
            ValueError: a pose that is not a rigid transform, a non-finite ``timestamp_s``, or
                what :meth:`~freealign.temporal.link.LinkTracker.update` raises.
        """
        E = rigid_se2(ego_pose, "ego_pose")
        C = rigid_se2(collab_pose, "collab_pose")
        time_s = finite_float(timestamp_s, "timestamp_s")
        stream, ego_motion, collab_motion = self._stream(key, E, C)
        result = stream.tracker.update(
            ego_boxes, collab_boxes, ego_motion=ego_motion, collab_motion=collab_motion,
            ego_labels=ego_labels, collab_labels=collab_labels, ego_scores=ego_scores,
            collab_scores=collab_scores, timestamp_s=time_s)
        stream.ego_pose, stream.collab_pose = E, C
        self._streams[key] = stream
        return result

    def update_buffered(
        self,
        key: Hashable,
        ego_history: Sequence[ArrayLike],
        collab_boxes: ArrayLike,
        *,
        ego_odometry: Sequence[ArrayLike],
        ego_pose: ArrayLike,
        collab_pose: ArrayLike,
        period_s: float,
        timestamp_s: float,
        ego_labels_history: Sequence[ArrayLike | None] | None = None,
        collab_labels: ArrayLike | None = None,
    ) -> LinkResult:
        """Feed link ``key`` a message that may be late
        (:meth:`~freealign.temporal.link.LinkTracker.update_buffered`: the tracker pairs it
        with the ego's buffered frame of its capture time).

        Args:
            key: the link.
            ego_history: ``L`` arrays ``(N_k, 7)``, the ego's recent frames, newest first.
            collab_boxes: ``(M, 7)`` the collaborator's boxes at its capture time, in its frame
                then.
            ego_odometry: ``L`` transforms ``(3, 3)`` ``T_egoNow_from_egoK``, index 0 the
                identity.
            ego_pose: ``(3, 3)`` the ego's odometry pose now (index 0 of ``ego_history``).
            collab_pose: ``(3, 3)`` the collaborator's odometry pose at its capture time.
            period_s: time between buffered frames (s).
            timestamp_s: the message's time (s).
            ego_labels_history, collab_labels: optional labels.

        Returns:
            the tracker's :class:`~freealign.temporal.link.LinkResult`: ``transform`` is
            ``T_egoNow_from_collabCapture`` when ``success``, ``lag_frames`` the buffered frame
            the message was paired with.

        Raises:
            ValueError: as :meth:`update` and
                :meth:`~freealign.temporal.link.LinkTracker.update_buffered`.
        """
        E = rigid_se2(ego_pose, "ego_pose")
        C = rigid_se2(collab_pose, "collab_pose")
        time_s = finite_float(timestamp_s, "timestamp_s")
        stream, ego_motion, collab_motion = self._stream(key, E, C)
        result = stream.tracker.update_buffered(
            ego_history, collab_boxes, ego_odometry=ego_odometry, ego_motion=ego_motion,
            collab_motion=collab_motion, period_s=period_s,
            ego_labels_history=ego_labels_history, collab_labels=collab_labels,
            timestamp_s=time_s)
        stream.ego_pose, stream.collab_pose = E, C
        self._streams[key] = stream
        return result

    def _stream(self, key: Hashable, E: NDArray[np.float64], C: NDArray[np.float64]
                ) -> tuple[_Stream, NDArray[np.float64] | None, NDArray[np.float64] | None]:
        """The link's stream (a new one on first sight) and both motions since its previous
        frame (None on the first)."""
        stream = self._streams.get(key)
        if stream is None:
            return _Stream(LinkTracker(self.config), E, C), None, None
        return stream, odometry_motion(stream.ego_pose, E), odometry_motion(stream.collab_pose, C)
