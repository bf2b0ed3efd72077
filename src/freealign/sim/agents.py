"""Agents: connected vehicles riding on SUMO vehicles, and roadside units on poles.

An agent's frame is its sensor's frame: x forward, y left, z up, origin at the lidar. A vehicle's
lidar sits above the geometric centre of its box, ``lidar_above_roof_m`` over the roof; a roadside
unit stands at a corner of an intersection, ``mount_height_m`` (5-7 m) above the road, facing
the intersection's centre.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from freealign.geometry import wrap_angle
from freealign.sim.objects import ObjectStates
from freealign.sim.roads import Intersection, RoadMap
from freealign.sim.sensor import SensorModel

__all__ = ["AgentKind", "AgentSpec", "agent_pose_4x4", "choose_vehicles", "place_rsu"]

AgentKind = Literal["vehicle", "rsu"]


@dataclass(frozen=True)
class AgentSpec:
    """One agent of a scene.

    Attributes:
        agent_id: id in the written files (``"0"`` a roadside unit, ``"1"``.. vehicles; ``"1"``
            is the ego).
        kind: ``"vehicle"`` or ``"rsu"``.
        sensor: its detector model.
        vehicle_id: the SUMO vehicle it rides on (vehicles only).
        rsu_pose: ``(3,)`` ``[x, y, yaw]`` (m, rad) of a roadside unit.
        mount_height_m: a roadside unit's sensor height above the road (m); for a vehicle, the
            lidar's height above the roof (m).
    """

    agent_id: str
    kind: AgentKind
    sensor: SensorModel
    vehicle_id: str | None = None
    rsu_pose: NDArray[np.float64] | None = None
    mount_height_m: float = 0.3


def place_rsu(intersection: Intersection, road_map: RoadMap,
              rng: np.random.Generator) -> NDArray[np.float64]:
    """``(3,)`` ``[x, y, yaw]`` of a pole at a corner of ``intersection``, clear of every car
    lane, facing the intersection's centre.

    Corners are the bisectors of consecutive approach directions; the widest gaps first, then
    farther out until the pole is at least 1.5 m beyond any lane's half width.
    """
    directions = np.sort(wrap_angle(intersection.approach_directions)) if len(
        intersection.approach_directions) else np.array([0.0])
    gaps = np.diff(np.concatenate([directions, directions[:1] + 2 * np.pi]))
    bisectors = directions + gaps / 2.0
    order = np.argsort(-gaps + rng.uniform(0.0, 0.3, len(gaps)))
    lanes = road_map.vehicle_lane_points(spacing_m=1.0)
    tree = cKDTree(lanes[:, :2]) if len(lanes) else None
    half = float(lanes[:, 2].max()) if len(lanes) else 2.0
    for extra in (3.0, 5.0, 8.0, 12.0, 16.0):
        for k in order:
            a = bisectors[k]
            xy = intersection.centre + (intersection.radius_m + extra) * np.array(
                [np.cos(a), np.sin(a)])
            if tree is not None:
                hits = tree.query_ball_point(xy, half + 1.5)
                gaps = np.linalg.norm(lanes[hits, :2] - xy, axis=1) - lanes[hits, 2]
                if len(hits) and gaps.min() < 1.5:
                    continue
            to_centre = intersection.centre - xy
            return np.array([xy[0], xy[1], np.arctan2(to_centre[1], to_centre[0])])
    a = bisectors[order[0]]
    xy = intersection.centre + (intersection.radius_m + 3.0) * np.array([np.cos(a), np.sin(a)])
    return np.array([xy[0], xy[1], a + np.pi])


def choose_vehicles(
    states: ObjectStates,
    eligible: NDArray[np.bool_],
    anchor: NDArray[np.float64],
    n: int,
    *,
    radius_m: float,
    group_radius_m: float | None,
    rng: np.random.Generator,
    prefer_approaching: bool = False,
    upcoming_edges: Mapping[str, Sequence[str]] | None = None,
) -> list[str]:
    """Pick up to ``n`` vehicles to carry agents.

    The first (the ego) is drawn among eligible vehicles within ``radius_m`` (m) of ``anchor``
    ``(2,)`` (the scene's intersection, or a roadside unit), weighted x3 when it drives towards
    the anchor and ``prefer_approaching``; the others among eligible vehicles within
    ``group_radius_m`` of the ego (of the anchor when None), weighted by ``1 + 10 * s`` where
    ``s`` is the fraction of the ego's ``upcoming_edges`` (vehicle id -> next edges of its
    route) that lie on theirs too, so that companions tend to travel with the ego.

    Returns:
        SUMO vehicle ids, ego first; fewer than ``n`` where too few qualify, empty if none.
    """
    xy = states.boxes[:, :2]
    d_anchor = np.linalg.norm(xy - anchor, axis=1)
    pool = np.flatnonzero(eligible & (d_anchor <= radius_m))
    if len(pool) == 0 or n < 1:
        return []
    weights = np.ones(len(pool))
    if prefer_approaching:
        towards = np.einsum("ij,ij->i", states.velocities[pool], anchor - xy[pool]) > 0
        weights = np.where(towards, 3.0, 1.0)
    ego = int(pool[rng.choice(len(pool), p=weights / weights.sum())])
    centre = xy[ego] if group_radius_m is not None else anchor
    limit = group_radius_m if group_radius_m is not None else radius_m
    others = np.flatnonzero(eligible & (np.linalg.norm(xy - centre, axis=1) <= limit))
    others = others[others != ego]
    ego_id = str(states.ids[ego])
    weights = np.ones(len(others))
    if upcoming_edges is not None and upcoming_edges.get(ego_id):
        ahead = set(upcoming_edges[ego_id])
        for i, k in enumerate(others):
            theirs = set(upcoming_edges.get(str(states.ids[k]), ()))
            weights[i] += 10.0 * len(ahead & theirs) / len(ahead)
    picked: list[int] = []
    if len(others):
        count = min(n - 1, len(others))
        picked = list(rng.choice(others, size=count, replace=False, p=weights / weights.sum()))
    return [ego_id] + [str(states.ids[k]) for k in picked]


def agent_pose_4x4(x: float, y: float, z: float, yaw: float) -> NDArray[np.float64]:
    """``(4, 4)`` ``T_global_from_agent`` of a level sensor at ``(x, y, z)`` (m) heading ``yaw``
    (rad, CCW from +x)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0, x], [s, c, 0.0, y], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]])
