"""SUMO traffic through libsumo: vehicle types, seeded random routes, stepping, states.

One :class:`TrafficSim` is one SUMO run. libsumo holds a single simulation per process (a
second one while another is open raises ``RuntimeError``), and starting it again in the same
process after ``close`` can crash SUMO 1.28 at random: :func:`freealign.sim.simulate` runs every
scene in a fresh child process.

Vehicles drive long random routes within ``region_radius_m`` of the scene centre: from an
origin through ``route_legs - 1`` random waypoints to a destination in the outer part of the
region, so that they circulate around the agents for minutes and, when they finish, leave the
network far from them. Vehicles that leave are replaced by new ones inserted at least
``insert_clearance_m`` from every agent. (Rerouting running vehicles with TraCI
``changeTarget`` instead crashed SUMO 1.28 in some scenes.)
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Self

import numpy as np
from numpy.typing import NDArray

from freealign.sim.conversion import centre_from_front_bumper
from freealign.sim.network import import_libsumo
from freealign.sim.objects import ObjectStates
from freealign.sim.roads import RoadMap, read_road_map
from freealign.sim.vehicles import DEFAULT_MIX, VehicleClass, VehicleType, sample_vehicle_types

__all__ = ["TrafficConfig", "TrafficSim"]

log = logging.getLogger(__name__)

@dataclass(frozen=True, kw_only=True)
class TrafficConfig:
    """Traffic of one scene.

    Attributes:
        vehicles_per_lane_km: moving vehicles per km of car lane inside the region.
        max_vehicles: upper bound on the moving vehicles.
        region_radius_m: routes start and end on edges within this distance (m) of the scene
            centre.
        warmup_s: simulated time (s) before the first frame, for traffic to spread.
        step_length_s: SUMO step (s).
        mix: the vehicle classes and their shares.
        variants_per_class: sampled size variants (SUMO types) per class.
        route_legs: shortest-path legs per route (origin, waypoints, destination).
        top_up_interval_s: how often (s) vehicles that left are replaced.
        insert_clearance_m: replacements are inserted at least this far (m) from every agent.
    """

    vehicles_per_lane_km: float = 12.0
    max_vehicles: int = 400
    region_radius_m: float = 350.0
    warmup_s: float = 40.0
    step_length_s: float = 0.1
    mix: tuple[VehicleClass, ...] = field(default=DEFAULT_MIX)
    variants_per_class: int = 3
    route_legs: int = 5
    top_up_interval_s: float = 1.0
    insert_clearance_m: float = 120.0


class TrafficSim:
    """A running SUMO simulation (use as a context manager; closing ends the libsumo run).

    Args:
        net_file: the ``.net.xml`` to load.
        config: traffic parameters.
        rng: seeds SUMO and draws types, routes and departures.
    """

    def __init__(self, net_file: Path, config: TrafficConfig, rng: np.random.Generator):
        self.net_file = Path(net_file)
        self.config = config
        self.rng = rng
        self._sumo = import_libsumo()
        self._subscribed = (self._sumo.VAR_POSITION3D, self._sumo.VAR_ANGLE,
                            self._sumo.VAR_SPEED)
        self.types: list[VehicleType] = []
        self._type_p = np.zeros(0)
        self._vehicle_type: dict[str, VehicleType] = {}
        self._counter = 0
        self._origins: dict[str, list[str]] = {}
        self._destinations: list[str] = []
        self._target_count = 0
        self._next_top_up_s = 0.0
        self._far: list[str] = []
        self._edge_xy: dict[str, NDArray[np.float64]] = {}
        self.road_map: RoadMap | None = None
        self._open = False

    # -- lifecycle ---------------------------------------------------------------------------
    def __enter__(self) -> Self:
        if self._sumo.simulation.isLoaded():
            raise RuntimeError("a libsumo simulation is already running in this process; "
                               "freealign.sim runs one scene at a time")
        seed = int(self.rng.integers(0, 2**31 - 1))
        self._sumo.start([
            "sumo", "--net-file", str(self.net_file), "--step-length",
            str(self.config.step_length_s), "--seed", str(seed), "--no-step-log", "true",
            "--no-warnings", "true", "--duration-log.disable", "true",
            "--collision.action", "warn", "--time-to-teleport", "60",
            "--ignore-junction-blocker", "15", "--ignore-route-errors", "true",
            "--default.action-step-length", "0.5"])
        self._open = True
        self.types, self._type_p = sample_vehicle_types(
            self.rng, self.config.mix, self.config.variants_per_class)
        for vt in self.types:
            self._sumo.vehicletype.copy("DEFAULT_VEHTYPE", vt.type_id)
            self._sumo.vehicletype.setVehicleClass(vt.type_id, vt.vehicle_class.sumo_vclass)
            self._sumo.vehicletype.setLength(vt.type_id, vt.length_m)
            self._sumo.vehicletype.setWidth(vt.type_id, vt.width_m)
            self._sumo.vehicletype.setHeight(vt.type_id, vt.height_m)
            self._sumo.vehicletype.setMaxSpeed(vt.type_id, vt.vehicle_class.max_speed_mps)
            self._sumo.vehicletype.setSpeedFactor(vt.type_id, float(self.rng.uniform(0.85, 1.1)))
        self.road_map = read_road_map()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._open:
            self._sumo.close()
            self._open = False

    # -- demand ------------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return float(self._sumo.simulation.getTime())

    def populate(self, centre: NDArray[np.float64]) -> int:
        """Restrict routes to the region around ``centre`` ``(2,)`` (m) and insert the
        vehicles (they enter over the first seconds). Returns the target vehicle count."""
        assert self.road_map is not None
        radius = self.config.region_radius_m
        near: dict[str, float] = {}
        for lane in self.road_map.lanes:
            if lane.internal or "passenger" not in lane.allowed:
                continue
            mid = lane.shape[len(lane.shape) // 2]
            if np.linalg.norm(mid - centre) <= radius:
                near[lane.edge_id] = near.get(lane.edge_id, 0.0) + lane.length_m
        if not near:
            raise RuntimeError(f"{self.net_file.name}: no car lane within {radius} m of "
                               f"{centre.tolist()}")
        self._destinations = sorted(near)
        for lane in self.road_map.lanes:
            if lane.edge_id in near and lane.index == 0:
                self._edge_xy[lane.edge_id] = lane.shape
        distance = {e: float(np.linalg.norm(self._edge_xy[e].mean(axis=0) - centre))
                    for e in self._destinations if e in self._edge_xy}
        ranked = sorted(distance, key=distance.__getitem__)
        self._far = ranked[int(0.6 * len(ranked)):] or ranked
        by_class: dict[str, set[str]] = {}
        for lane in self.road_map.lanes:
            if lane.edge_id in near:
                for vclass in lane.allowed:
                    by_class.setdefault(vclass, set()).add(lane.edge_id)
        self._origins = {k: sorted(v) for k, v in by_class.items()}
        lane_km = sum(near.values()) / 1000.0
        self._target_count = int(min(self.config.max_vehicles,
                                     round(self.config.vehicles_per_lane_km * lane_km)))
        added = sum(self._add_vehicle(depart_pos="random_free") for _ in
                    range(self._target_count))
        log.info("%s: %d vehicles on %.1f lane-km (%d added)", self.net_file.name,
                 self._target_count, lane_km, added)
        return self._target_count

    def _add_vehicle(self, depart_pos: str = "random_free",
                     avoid: NDArray[np.float64] | None = None) -> bool:
        vt = self.types[int(self.rng.choice(len(self.types), p=self._type_p))]
        origins = self._origins.get(vt.vehicle_class.sumo_vclass)
        if not origins:
            return False
        for _ in range(8):
            start = origins[int(self.rng.integers(len(origins)))]
            if avoid is not None and len(avoid) and not self._far_from(start, avoid):
                continue
            edges = self._long_route(start, vt.type_id)
            if edges is None:
                continue
            vid = f"veh{self._counter}"
            self._counter += 1
            self._sumo.route.add(f"route_{vid}", edges)
            self._sumo.vehicle.add(vid, f"route_{vid}", typeID=vt.type_id, depart="now",
                                departLane="best", departPos=depart_pos, departSpeed="max")
            self._sumo.vehicle.subscribe(vid, self._subscribed)
            self._vehicle_type[vid] = vt
            return True
        return False

    def _long_route(self, start: str, type_id: str) -> list[str] | None:
        """Edges from ``start`` through random waypoints to a far destination, or None."""
        legs = max(1, self.config.route_legs)
        stops = [self._destinations[int(self.rng.integers(len(self._destinations)))]
                 for _ in range(legs - 1)]
        stops.append(self._far[int(self.rng.integers(len(self._far)))])
        edges = [start]
        for stop in stops:
            if stop == edges[-1]:
                continue
            leg = self._sumo.simulation.findRoute(edges[-1], stop, type_id).edges
            if len(leg) < 2:
                continue
            edges.extend(leg[1:])
        return edges if len(edges) >= 2 else None

    def _far_from(self, edge_id: str, avoid: NDArray[np.float64]) -> bool:
        shape = self._edge_xy.get(edge_id)
        if shape is None:
            shape = np.asarray(self._sumo.lane.getShape(f"{edge_id}_0"), dtype=np.float64)[:, :2]
        d = np.linalg.norm(shape[:, None, :] - avoid[None, :, :], axis=2)
        return bool(d.min() >= self.config.insert_clearance_m)

    def _top_up(self, avoid: NDArray[np.float64] | None) -> None:
        missing = self._target_count - self._sumo.vehicle.getIDCount() - len(
            self._sumo.simulation.getPendingVehicles())
        for _ in range(max(0, missing)):
            self._add_vehicle(depart_pos="base", avoid=avoid)

    # -- stepping ----------------------------------------------------------------------------
    def step_until(self, time_s: float, avoid: NDArray[np.float64] | None = None) -> None:
        """Advance to simulation time ``time_s`` (s); ``avoid`` ``(A, 2)`` are positions (m)
        near which no vehicle is inserted (the agents)."""
        eps = 1e-6
        while self.time_s + eps < time_s:
            self._sumo.simulationStep()
            if self.time_s + eps >= self._next_top_up_s:
                self._top_up(avoid)
                self._next_top_up_s = self.time_s + self.config.top_up_interval_s

    def states(self) -> ObjectStates:
        """Every vehicle in the network now (geometric centres, see :class:`ObjectStates`)."""
        results = self._sumo.vehicle.getAllSubscriptionResults()
        # pending (not yet inserted) vehicles report invalid values: keep the running ones
        ids = [vid for vid in self._sumo.vehicle.getIDList() if vid in results]
        n = len(ids)
        pos = np.zeros((n, 3))
        angle = np.zeros(n)
        speed = np.zeros(n)
        size = np.zeros((n, 3))
        labels = np.zeros(n, dtype=np.int64)
        for k, vid in enumerate(ids):
            r = results[vid]
            pos[k] = r[self._sumo.VAR_POSITION3D]
            angle[k] = r[self._sumo.VAR_ANGLE]
            speed[k] = r[self._sumo.VAR_SPEED]
            vt = self._vehicle_type[vid]
            size[k] = (vt.length_m, vt.width_m, vt.height_m)
            labels[k] = vt.vehicle_class.label
        centres, yaw = centre_from_front_bumper(pos[:, :2], angle, size[:, 0])
        boxes = np.column_stack([centres, pos[:, 2] + size[:, 2] / 2.0, size, yaw]).reshape(-1, 7)
        velocities = speed[:, None] * np.column_stack([np.cos(yaw), np.sin(yaw)])
        return ObjectStates(np.asarray(ids, dtype=np.str_), boxes, labels,
                            velocities.reshape(-1, 2), self.time_s)

    def upcoming_edges(self, vehicle_id: str, n: int = 6) -> list[str]:
        """The next ``n`` edges of a running vehicle's route (its current edge first)."""
        route = self._sumo.vehicle.getRoute(vehicle_id)
        k = self._sumo.vehicle.getRouteIndex(vehicle_id)
        return list(route[max(k, 0): max(k, 0) + n])

    def vehicle_type(self, vehicle_id: str) -> VehicleType:
        """The sampled type of a vehicle this simulation inserted."""
        return self._vehicle_type[vehicle_id]
