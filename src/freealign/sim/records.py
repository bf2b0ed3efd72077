"""What the simulator returns beyond :class:`freealign.datasets.Frame`: per-agent timing and
reported poses (the truth that the written files carry as extra fields)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from freealign.datasets import Frame

__all__ = ["AgentTruth", "SimFrame"]


@dataclass(frozen=True)
class AgentTruth:
    """Timing and localization of one agent in one frame.

    Attributes:
        agent_id: the agent's id.
        kind: ``"vehicle"`` or ``"rsu"``.
        capture_time_s: true (simulation) time at which its sensor captured the frame (s).
        timestamp_s: the same instant on the agent's own clock (s).
        latency_s: delay from capture until its message reaches the others (s).
        gnss_T_global_from_agent: ``(4, 4)`` pose the agent reports (GNSS with noise, or the
            attacker's spoofed pose).
        gnss_spoofed: whether ``gnss_T_global_from_agent`` is an attack.
        vehicle_id: the SUMO vehicle carrying it (None for a roadside unit).
    """

    agent_id: str
    kind: str
    capture_time_s: float
    timestamp_s: float
    latency_s: float
    gnss_T_global_from_agent: NDArray[np.float64]
    gnss_spoofed: bool
    vehicle_id: str | None

    @property
    def clock_offset_s(self) -> float:
        """The agent's clock minus true time (s)."""
        return self.timestamp_s - self.capture_time_s


@dataclass(frozen=True)
class SimFrame:
    """One simulated frame: the loader-compatible :class:`Frame` plus the truth around it.

    Attributes:
        frame: detections, ground truth and true poses per agent.
        time_s: true time of the frame (s, simulation clock).
        network: the road network's name.
        truth: per agent id, its :class:`AgentTruth`.
    """

    frame: Frame
    time_s: float
    network: str
    truth: dict[str, AgentTruth]
