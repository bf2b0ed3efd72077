"""Carrying an accepted relative pose forward between frames with both agents' odometry."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from freealign._validation import check_nonnegative
from freealign.align import AlignConfig, evidence_under, search_graph
from freealign.fusion.late import Detections
from freealign.geometry import se2_inverse

__all__ = ["PoseTracker"]


@dataclass(frozen=True)
class _Track:
    T_ego_from_collab: NDArray[np.float64]
    latency_s: float
    ego_pose: NDArray[np.float64]
    collab_pose: NDArray[np.float64]
    time_s: float


class PoseTracker:
    """Each (ego, collaborator) pair's last accepted FreeAlign pose, carried forward.

    Between two frames the relative pose of two agents changes only by their own motion, which
    each agent knows from its odometry (the collaborator sends its own with the message):
    ``T_egoNow_from_collabNow = T_egoNow_from_egoThen @ T_egoThen_from_collabThen @
    T_collabThen_from_collabNow``. A carried pose is used only when confirmed
    (:meth:`confirm`): re-associated with the current boxes
    (:func:`freealign.align.evidence_under`), at least ``min_matches`` of them agree and the
    refit stays within ``max_refine_shift_m``; otherwise the message is dropped. A pose expires
    ``max_age_s`` after the last acceptance. The latency estimate is carried unchanged (clock
    offsets drift slowly).

    Args:
        max_age_s: lifetime of an accepted pose (s).
        min_matches: boxes that must confirm a carried pose.
        max_refine_shift_m: a refit moving the collaborator's matched centroid farther than
            this (m) does not confirm the carried pose.
    """

    def __init__(self, max_age_s: float = 2.0, *, min_matches: int = 3,
                 max_refine_shift_m: float = 1.0):
        check_nonnegative("max_age_s", max_age_s)
        self.max_age_s = float(max_age_s)
        self.min_matches = int(min_matches)
        self.max_refine_shift_m = float(max_refine_shift_m)
        self._tracks: dict[tuple, _Track] = {}

    def update(self, key: tuple, T_ego_from_collab: NDArray[np.float64], latency_s: float,
               ego_pose: NDArray[np.float64], collab_pose: NDArray[np.float64],
               time_s: float) -> None:
        """Record an accepted ``(3, 3)`` pose with both agents' odometry poses at that time."""
        self._tracks[key] = _Track(np.asarray(T_ego_from_collab, dtype=np.float64),
                                   float(latency_s), ego_pose, collab_pose, float(time_s))

    def predict(self, key: tuple, ego_pose: NDArray[np.float64],
                collab_pose: NDArray[np.float64], time_s: float
                ) -> tuple[NDArray[np.float64], float] | None:
        """The carried ``(3, 3)`` ``T_ego_from_collab`` and latency (s), or None when the
        pair has no live track."""
        tr = self._tracks.get(key)
        if tr is None or time_s - tr.time_s > self.max_age_s + 1e-9 or time_s < tr.time_s:
            return None
        T = (se2_inverse(ego_pose) @ tr.ego_pose @ tr.T_ego_from_collab
             @ se2_inverse(tr.collab_pose) @ collab_pose)
        return T, tr.latency_s

    def confirm(self, T: NDArray[np.float64], ego_boxes: NDArray[np.float64],
                ego_labels: NDArray[np.int64], collab: Detections,
                config: AlignConfig, ego_scores: NDArray[np.float64] | None = None
                ) -> NDArray[np.float64] | None:
        """``T`` re-associated with the current boxes and refitted; None (the message is
        dropped) unless at least ``min_matches`` boxes agree and the refit moves the matched
        collaborator boxes' centroid by at most ``max_refine_shift_m``. ``ego_scores``: the
        ego boxes' confidences (of boxes seen twice the most confident is kept; the first
        without them)."""
        ga = search_graph(ego_boxes, config, labels=ego_labels, scores=ego_scores)
        gb = search_graph(collab.boxes, config, labels=collab.labels, scores=collab.scores)
        if ga.n_nodes < self.min_matches or gb.n_nodes < self.min_matches:
            return None
        T_ref, matches, _ = evidence_under(ga, gb, T, config)
        if len(matches) < self.min_matches:
            return None
        centroid = gb.centres[matches[:, 1]].mean(axis=0)
        shift = (T_ref[:2, :2] - T[:2, :2]) @ centroid + T_ref[:2, 2] - T[:2, 2]
        return T_ref if float(np.hypot(*shift)) <= self.max_refine_shift_m else None
