"""Ground-truth objects of one instant in the global frame, and their extrapolation in time."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["ObjectStates"]


@dataclass(frozen=True)
class ObjectStates:
    """Every road user (and parked car) at one instant, SUMO network frame = global frame.

    Attributes:
        ids: ``(N,)`` object ids (SUMO vehicle ids; ``"parked_k"`` for parked cars).
        boxes: ``(N, 7)`` ``[x, y, z, l, w, h, yaw]``: geometric centre (m; z is the centre's
            height above the network's z = 0), sizes (m), yaw (rad, CCW from +x).
        labels: ``(N,)`` ground-truth classes (1 vehicle, 2 two-wheeler).
        velocities: ``(N, 2)`` planar velocity (m/s).
        time_s: simulation time of the state (s).
    """

    ids: NDArray[np.str_]
    boxes: NDArray[np.float64]
    labels: NDArray[np.int64]
    velocities: NDArray[np.float64]
    time_s: float

    def __len__(self) -> int:
        return len(self.ids)

    def at(self, time_s: float) -> ObjectStates:
        """The states moved to ``time_s`` at constant velocity (for offsets of a few ms)."""
        dt = float(time_s) - self.time_s
        if dt == 0.0:
            return self
        boxes = self.boxes.copy()
        boxes[:, :2] += self.velocities * dt
        return ObjectStates(self.ids, boxes, self.labels, self.velocities, float(time_s))

    def index(self, object_id: str) -> int | None:
        """Row of ``object_id``, or None when it is not present."""
        hit = np.flatnonzero(self.ids == object_id)
        return int(hit[0]) if len(hit) else None

    @staticmethod
    def concat(parts: list[ObjectStates]) -> ObjectStates:
        """Rows of several state sets of the same instant."""
        return ObjectStates(
            np.concatenate([p.ids for p in parts]).astype(np.str_),
            np.concatenate([p.boxes for p in parts]).reshape(-1, 7),
            np.concatenate([p.labels for p in parts]).astype(np.int64),
            np.concatenate([p.velocities for p in parts]).reshape(-1, 2),
            parts[0].time_s,
        )
