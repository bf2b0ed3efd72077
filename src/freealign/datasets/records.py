"""The record every loader yields: one :class:`Frame` of several :class:`AgentFrame`.

Conventions (docs/design.md section 2): boxes ``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` in the
agent's own sensor frame (right-handed, x forward, z up; metres, radians counter-clockwise
from +x); poses ``(4, 4)`` ``T_global_from_agent`` mapping agent coordinates into the scene's
global frame; times in seconds.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from freealign.geometry import se2_from_4x4, se2_inverse

__all__ = ["AgentFrame", "Frame", "agent_pairs"]


@dataclass(frozen=True)
class AgentFrame:
    """One agent's view of one frame.

    Attributes:
        agent_id: the agent's id in the dataset (V2X-Sim: ``"0"`` is the roadside unit; OPV2V:
            the CAV's folder name, negative for V2XSet's roadside units; DAIR-V2X-C:
            ``"vehicle"`` and ``"infrastructure"``).
        boxes: the boxes to align, ``(N, 7)`` in the agent's frame: detections where the dataset
            has them (V2X-Sim, the simulator), the ground truth where it has none (OPV2V,
            DAIR-V2X-C).
        scores: confidences ``(N,)`` (1.0 for ground truth).
        labels: class ids ``(N,)`` (:mod:`freealign.datasets.labels`).
        gt_boxes: ground truth ``(G, 7)`` in the agent's frame.
        gt_labels: ground-truth classes ``(G,)``.
        T_global_from_agent: ``(4, 4)`` true pose of the agent in the scene's global frame.
        timestamp_s: when the agent sensed this frame, on the agent's own clock (s); None where
            the data has no timestamps.
        gnss_T_global_from_agent: ``(4, 4)`` pose the agent's own localization (GNSS) reported,
            noise and attacks included; None where the data has none.
        gt_ids: ``(G,)`` object ids of the ground truth, the same object having the same id in
            every agent of the scene (OPV2V: CARLA actor ids); None where the data has none.
        own_box: ``(7,)`` the agent's own vehicle in its own frame, the box it can send with
            its detections (:func:`freealign.with_own_box`); None for a roadside unit and where
            the data has none (V2X-Sim's detector reports each vehicle's own box among its
            detections).
    """

    agent_id: str
    boxes: NDArray[np.float64]
    scores: NDArray[np.float64]
    labels: NDArray[np.int64]
    gt_boxes: NDArray[np.float64]
    gt_labels: NDArray[np.int64]
    T_global_from_agent: NDArray[np.float64]
    timestamp_s: float | None = None
    gnss_T_global_from_agent: NDArray[np.float64] | None = None
    gt_ids: NDArray[np.int64] | None = None
    own_box: NDArray[np.float64] | None = None

    @property
    def pose(self) -> NDArray[np.float64]:
        """``(3, 3)`` SE(2) ``T_global_from_agent`` projected onto the ground plane."""
        return se2_from_4x4(self.T_global_from_agent)

    @property
    def gnss_pose(self) -> NDArray[np.float64] | None:
        """``(3, 3)`` SE(2) of :attr:`gnss_T_global_from_agent`, or None where there is none."""
        if self.gnss_T_global_from_agent is None:
            return None
        return se2_from_4x4(self.gnss_T_global_from_agent)


@dataclass(frozen=True)
class Frame:
    """All agents of one frame.

    Attributes:
        scene: the scene (sequence) number.
        frame: the frame number within the dataset's own numbering.
        agents: agent id -> :class:`AgentFrame`.
        time_s: the instant the frame shows on the scene's reference clock (simulation time, s);
            None where the dataset has no common clock. Each agent's own reading is
            :attr:`AgentFrame.timestamp_s`.
        name: where the frame came from, for messages (file and line, scenario folder...).
    """

    scene: int
    frame: int
    agents: dict[str, AgentFrame]
    time_s: float | None = None
    name: str = ""


def agent_pairs(frame: Frame) -> Iterator[tuple[AgentFrame, AgentFrame, NDArray[np.float64]]]:
    """Every ordered pair (ego, collaborator) of distinct agents, with the true
    ``(3, 3)`` ``T_ego_from_collab``.

    Each agent's pose is projected onto the ground plane first (:attr:`AgentFrame.pose`), then
    ``T_ego_from_collab = inv(ego.pose) @ collab.pose``. For level agents this equals
    ``inv(T_global_from_agent[ego]) @ T_global_from_agent[collab]`` projected to SE(2); where an
    agent is pitched or rolled (up to ~11 deg in V2X-Sim) projecting the composed 4x4 instead
    would leak the agents' height difference times the sine of the tilt into the planar
    translation (up to ~1.9 m between a 7 m roadside unit and a pitched car), and
    ``T_a_from_b`` would no longer be the inverse of ``T_b_from_a``.
    """
    ids = sorted(frame.agents)
    for a in ids:
        for b in ids:
            if a == b:
                continue
            ego, collab = frame.agents[a], frame.agents[b]
            yield ego, collab, se2_inverse(ego.pose) @ collab.pose
