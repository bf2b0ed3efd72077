"""Road geometry read from a loaded SUMO network: lanes, permissions, intersections.

Everything is read through libsumo once per scene, in SUMO's network frame (x east, y north, m).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from freealign.sim.network import import_libsumo

__all__ = ["Intersection", "Lane", "RoadMap", "read_road_map", "resample_polyline"]


@dataclass(frozen=True)
class Lane:
    """One lane: id, its edge, index (0 = rightmost), width (m), centreline ``(P, 2)`` (m), and
    the SUMO vehicle classes allowed on it."""

    lane_id: str
    edge_id: str
    index: int
    width_m: float
    shape: NDArray[np.float64]
    allowed: frozenset[str]
    internal: bool

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.shape, axis=0), axis=1).sum())


@dataclass(frozen=True)
class Intersection:
    """A junction where at least three roads that cars may use come in and three go out.

    Attributes:
        junction_id: SUMO junction id.
        centre: ``(2,)`` position (m).
        radius_m: distance from the centre to the farthest vertex of the junction's shape (m).
        approach_directions: ``(K,)`` directions (rad, CCW from +x) from the centre towards
            the roads that meet there.
        signalised: whether a traffic light controls it.
    """

    junction_id: str
    centre: NDArray[np.float64]
    radius_m: float
    approach_directions: NDArray[np.float64]
    signalised: bool


@dataclass(frozen=True)
class RoadMap:
    """The road network of one scene."""

    lanes: tuple[Lane, ...]
    intersections: tuple[Intersection, ...]

    def edges_allowing(self, vclass: str) -> list[str]:
        """Ids of normal (non-internal) edges with at least one lane that ``vclass`` may use."""
        seen: dict[str, None] = {}
        for lane in self.lanes:
            if not lane.internal and vclass in lane.allowed:
                seen.setdefault(lane.edge_id, None)
        return list(seen)

    def vehicle_lane_points(self, spacing_m: float = 1.0) -> NDArray[np.float64]:
        """``(P, 3)`` points ``[x, y, half lane width]`` sampled along every lane cars use,
        internal (junction) lanes included."""
        out = []
        for lane in self.lanes:
            if "passenger" not in lane.allowed:
                continue
            pts = resample_polyline(lane.shape, spacing_m)
            out.append(np.column_stack([pts, np.full(len(pts), lane.width_m / 2.0)]))
        return np.concatenate(out) if out else np.zeros((0, 3))


def resample_polyline(shape: NDArray[np.float64], spacing_m: float) -> NDArray[np.float64]:
    """Points every ``spacing_m`` along a polyline ``(P, 2)`` (endpoints included)."""
    seg = np.linalg.norm(np.diff(shape, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return shape[:1].copy()
    t = np.linspace(0.0, s[-1], max(2, int(np.ceil(s[-1] / spacing_m)) + 1))
    return np.column_stack([np.interp(t, s, shape[:, 0]), np.interp(t, s, shape[:, 1])])


def _allowed(lane_id: str) -> frozenset[str]:
    libsumo = import_libsumo()
    allowed = libsumo.lane.getAllowed(lane_id)
    if allowed:
        return frozenset(allowed)
    disallowed = set(libsumo.lane.getDisallowed(lane_id))
    everything = {"passenger", "delivery", "truck", "trailer", "bus", "motorcycle"}
    return frozenset(everything - disallowed)


def read_road_map() -> RoadMap:
    """Read lanes and intersections of the network libsumo has loaded."""
    libsumo = import_libsumo()
    lanes = []
    for lane_id in libsumo.lane.getIDList():
        edge_id = libsumo.lane.getEdgeID(lane_id)
        lanes.append(Lane(
            lane_id=lane_id,
            edge_id=edge_id,
            index=int(lane_id.rsplit("_", 1)[1]),
            width_m=float(libsumo.lane.getWidth(lane_id)),
            shape=np.asarray(libsumo.lane.getShape(lane_id), dtype=np.float64)[:, :2],
            allowed=_allowed(lane_id),
            internal=edge_id.startswith(":"),
        ))
    signalised: set[str] = set()
    for tls in libsumo.trafficlight.getIDList():
        for link_group in libsumo.trafficlight.getControlledLinks(tls):
            for incoming, _outgoing, _via in link_group:
                signalised.add(libsumo.edge.getToJunction(libsumo.lane.getEdgeID(incoming)))
    first_lane = {lane.edge_id: lane for lane in lanes if lane.index == 0}
    for_cars = {lane.edge_id for lane in lanes if "passenger" in lane.allowed}
    intersections = []
    for jid in libsumo.junction.getIDList():
        if jid.startswith(":"):
            continue
        incoming = [e for e in libsumo.junction.getIncomingEdges(jid) if e in for_cars
                    and not e.startswith(":")]
        outgoing = [e for e in libsumo.junction.getOutgoingEdges(jid) if e in for_cars
                    and not e.startswith(":")]
        if len(incoming) < 3 or len(outgoing) < 3:
            continue
        centre = np.asarray(libsumo.junction.getPosition(jid), dtype=np.float64)[:2]
        shape = np.asarray(libsumo.junction.getShape(jid), dtype=np.float64).reshape(-1, 2)
        radius = float(np.linalg.norm(shape - centre, axis=1).max()) if len(shape) else 5.0
        directions = []
        for e in incoming + outgoing:
            lane = first_lane.get(e)
            if lane is None:
                continue
            end = lane.shape[-1] if e in incoming else lane.shape[0]
            far = lane.shape[max(0, len(lane.shape) - 2)] if e in incoming else lane.shape[
                min(1, len(lane.shape) - 1)]
            v = far - end if np.linalg.norm(far - end) > 1e-6 else end - centre
            directions.append(np.arctan2(v[1], v[0]))
        intersections.append(Intersection(jid, centre, radius, np.asarray(directions),
                                          jid in signalised))
    return RoadMap(tuple(lanes), tuple(intersections))
