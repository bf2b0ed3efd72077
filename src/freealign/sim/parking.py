"""Parked cars: static rows along the right kerb of some streets (as in CARLA's towns).

Rows use the scene's own vehicle types, so a street holds several cars of identical size, the
repeated patterns that make alignment hard in V2X-Sim.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from freealign.geometry import bev_iou
from freealign.sim.objects import ObjectStates
from freealign.sim.roads import Lane, RoadMap, resample_polyline
from freealign.sim.vehicles import VehicleType

__all__ = ["ParkingConfig", "place_parked_cars"]


@dataclass(frozen=True, kw_only=True)
class ParkingConfig:
    """Attributes:
        edge_fraction: fraction of the region's streets with a parking row on the right kerb.
        occupancy: fraction of the row's slots taken.
        kerb_gap_m: gap (m) between the lane's edge and the parked car.
        junction_clearance_m: no parking this close (m) to either end of a street.
        min_street_length_m: shorter streets get no row.
    """

    edge_fraction: float = 0.0
    occupancy: float = 0.6
    kerb_gap_m: float = 0.3
    junction_clearance_m: float = 12.0
    min_street_length_m: float = 40.0

    def __post_init__(self) -> None:
        for name in ("edge_fraction", "occupancy"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name}: expected a fraction in [0, 1], got "
                                 f"{getattr(self, name)!r}")


def place_parked_cars(
    road_map: RoadMap,
    centre: np.ndarray,
    radius_m: float,
    types: list[VehicleType],
    config: ParkingConfig,
    rng: np.random.Generator,
    time_s: float = 0.0,
) -> ObjectStates:
    """Static parked cars within ``radius_m`` (m) of ``centre`` ``(2,)``.

    Only types whose class may be a connected car, plus vans, park. A car is kept only if it
    stays clear of every car lane (its footprint does not reach a lane's half width) and of
    the other parked cars.

    Returns:
        :class:`ObjectStates` with ids ``"parked_k"``, zero velocity, ground at z = 0.
    """
    empty = ObjectStates(np.zeros(0, dtype=np.str_), np.zeros((0, 7)),
                         np.zeros(0, dtype=np.int64), np.zeros((0, 2)), time_s)
    parkers = [t for t in types if t.vehicle_class.connected or t.vehicle_class.name == "van"]
    if config.edge_fraction <= 0 or not parkers:
        return empty
    rightmost: dict[str, Lane] = {}
    for lane in road_map.lanes:
        if lane.internal or "passenger" not in lane.allowed:
            continue
        best = rightmost.get(lane.edge_id)
        if best is None or lane.index < best.index:
            rightmost[lane.edge_id] = lane
    boxes, labels = [], []
    for edge_id in sorted(rightmost):
        lane = rightmost[edge_id]
        if lane.length_m < config.min_street_length_m:
            continue
        mid = lane.shape[len(lane.shape) // 2]
        if np.linalg.norm(mid - centre) > radius_m or rng.random() >= config.edge_fraction:
            continue
        pts = resample_polyline(lane.shape, 0.25)
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        s_at = np.concatenate([[0.0], np.cumsum(seg)])
        s = config.junction_clearance_m
        while True:
            vt = parkers[int(rng.integers(len(parkers)))]
            if s + vt.length_m > s_at[-1] - config.junction_clearance_m:
                break
            if rng.random() < config.occupancy:
                k = int(np.searchsorted(s_at, s + vt.length_m / 2.0))
                k = min(max(k, 1), len(pts) - 1)
                tangent = pts[k] - pts[k - 1]
                tangent /= max(np.linalg.norm(tangent), 1e-9)
                right = np.array([tangent[1], -tangent[0]])
                offset = lane.width_m / 2.0 + config.kerb_gap_m + vt.width_m / 2.0
                xy = pts[k] + right * offset
                boxes.append([xy[0], xy[1], vt.height_m / 2.0, vt.length_m, vt.width_m,
                              vt.height_m, np.arctan2(tangent[1], tangent[0])])
                labels.append(vt.vehicle_class.label)
            s += vt.length_m + rng.uniform(0.6, 2.0)
    if not boxes:
        return empty
    B = np.asarray(boxes)
    lanes = road_map.vehicle_lane_points(spacing_m=1.0)
    keep = np.ones(len(B), dtype=bool)
    if len(lanes):
        tree = cKDTree(lanes[:, :2])
        reach = B[:, 4] / 2.0 + lanes[:, 2].max()
        for i, hits in enumerate(tree.query_ball_point(B[:, :2], reach)):
            if hits:
                gap = np.linalg.norm(lanes[hits, :2] - B[i, :2], axis=1) - lanes[hits, 2]
                keep[i] = bool(gap.min() > B[i, 4] / 2.0)
    # drop cars overlapping an earlier parked car (streets meeting at an angle)
    overlap = bev_iou(B, B) > 0.0
    for i in range(len(B)):
        if keep[i]:
            later = np.flatnonzero(overlap[i, i + 1:]) + i + 1
            keep[later] = False
    B, L = B[keep], np.asarray(labels, dtype=np.int64)[keep]
    ids = np.asarray([f"parked_{k}" for k in range(len(B))], dtype=np.str_)
    return ObjectStates(ids, B, L, np.zeros((len(B), 2)), time_s)
