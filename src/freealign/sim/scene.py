"""One scene: a SUMO run, its agents, and per frame what each agent detects and reports."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from freealign.datasets import AgentFrame, Frame
from freealign.geometry import se2_inverse, se2_matrix, transform_boxes
from freealign.sim.agents import AgentSpec, agent_pose_4x4, choose_vehicles, place_rsu
from freealign.sim.clock import capture_offsets_s, clock_offsets_s, latencies_s
from freealign.sim.gnss import noisy_pose, spoofed_pose
from freealign.sim.network import prepare_network
from freealign.sim.objects import ObjectStates
from freealign.sim.parking import place_parked_cars
from freealign.sim.presets import SimConfig
from freealign.sim.records import AgentTruth, SimFrame
from freealign.sim.roads import Intersection, RoadMap
from freealign.sim.sensor import detect
from freealign.sim.traffic import TrafficSim

__all__ = ["SceneSetupError", "run_scene"]

log = logging.getLogger(__name__)


class SceneSetupError(RuntimeError):
    """The drawn scene cannot host the required agents (too few vehicles nearby)."""


def _pick_intersection(road_map: RoadMap, config: SimConfig,
                       rng: np.random.Generator) -> Intersection | None:
    inters = list(road_map.intersections)
    if not inters:
        return None
    if config.prefer_signalised and any(i.signalised for i in inters):
        inters = [i for i in inters if i.signalised]
    # prefer the middle of the network: traffic there comes from every side
    centres = np.array([i.centre for i in inters])
    middle = centres.mean(axis=0)
    d = np.linalg.norm(centres - middle, axis=1)
    w = np.exp(-d / max(150.0, float(np.median(d)) + 1e-9))
    return inters[int(rng.choice(len(inters), p=w / w.sum()))]


def _local_boxes(T_global_from_agent: NDArray[np.float64],
                 boxes: NDArray[np.float64]) -> NDArray[np.float64]:
    """Global ``(N, 7)`` boxes in the agent's frame (z relative to the sensor)."""
    yaw = float(np.arctan2(T_global_from_agent[1, 0], T_global_from_agent[0, 0]))
    T = se2_inverse(se2_matrix(T_global_from_agent[0, 3], T_global_from_agent[1, 3], yaw))
    out = transform_boxes(T, boxes) if len(boxes) else np.zeros((0, 7))
    out[:, 2] -= T_global_from_agent[2, 3]
    return out


def _in_limits(boxes: NDArray[np.float64], limits: tuple[float, float, float, float]
               ) -> NDArray[np.bool_]:
    x0, x1, y0, y1 = limits
    return (boxes[:, 0] >= x0) & (boxes[:, 0] <= x1) & (boxes[:, 1] >= y0) & (boxes[:, 1] <= y1)


def _choose_agents(sim: TrafficSim, config: SimConfig, intersection: Intersection | None,
                   centre: NDArray[np.float64], rng: np.random.Generator
                   ) -> tuple[list[AgentSpec], float]:
    """The scene's agents (roadside unit first) and the ground height under the unit (m)."""
    assert sim.road_map is not None
    specs: list[AgentSpec] = []
    anchor = centre
    ground_z = 0.0
    if config.with_rsu:
        if intersection is None:
            raise SceneSetupError("no intersection for a roadside unit")
        pose = place_rsu(intersection, sim.road_map, rng)
        height = float(rng.uniform(*config.rsu_height_m))
        specs.append(AgentSpec("0", "rsu", config.rsu_sensor, rsu_pose=pose,
                               mount_height_m=height))
        anchor = pose[:2]
    lo, hi = config.n_vehicle_agents
    wanted = int(rng.integers(lo, hi + 1))
    needed = lo if config.with_rsu else max(lo, 2)
    for attempt in range(8):
        states = sim.states()
        eligible = np.array([sim.vehicle_type(v).vehicle_class.connected for v in states.ids],
                            dtype=bool)
        if config.with_rsu and len(states):
            near = np.linalg.norm(states.boxes[:, :2] - anchor, axis=1) < 60.0
            if near.any():
                ground_z = float(np.median(states.boxes[near, 2] - states.boxes[near, 5] / 2))
        upcoming = {str(v): sim.upcoming_edges(str(v)) for v, ok in zip(states.ids, eligible,
                                                                         strict=True) if ok}
        chosen = choose_vehicles(states, eligible, anchor, wanted,
                                 radius_m=config.agent_radius_m,
                                 group_radius_m=config.group_radius_m, rng=rng,
                                 prefer_approaching=config.with_rsu,
                                 upcoming_edges=upcoming if config.group_radius_m else None)
        if len(chosen) >= needed:
            break
        sim.step_until(sim.time_s + 5.0)
        log.info("scene: %d of %d agent vehicles near the anchor (try %d); waiting 5 s",
                 len(chosen), needed, attempt + 1)
    else:
        raise SceneSetupError(f"only {len(chosen)} connected vehicles within "
                              f"{config.agent_radius_m} m, need {needed}")
    for k, vid in enumerate(chosen, start=1):
        specs.append(AgentSpec(str(k), "vehicle", config.vehicle_sensor, vehicle_id=vid,
                               mount_height_m=config.lidar_above_roof_m))
    return specs, ground_z


def run_scene(config: SimConfig, scene_index: int, n_frames: int, rng: np.random.Generator,
              workdir: Path) -> list[SimFrame]:
    """Simulate ``n_frames`` frames of one scene.

    Independent generators drive the traffic, the layout (network, intersection, agents,
    parking), the detectors, GNSS and clocks, so changing a detector or GNSS parameter keeps
    the same traffic and agents.

    Returns:
        The frames (fewer than ``n_frames`` if the ego's vehicle leaves the network).

    Raises:
        SceneSetupError: the drawn scene cannot host the agents.
    """
    traffic_rng, layout_rng, sensor_rng, gnss_rng, clock_rng = rng.spawn(5)
    weights = np.asarray(config.network_weights or [1.0] * len(config.networks), dtype=float)
    network = config.networks[int(layout_rng.choice(len(config.networks),
                                                    p=weights / weights.sum()))]
    net_file = prepare_network(network, workdir, layout_rng)
    frames: list[SimFrame] = []
    with TrafficSim(net_file, config.traffic, traffic_rng) as sim:
        assert sim.road_map is not None
        intersection = _pick_intersection(sim.road_map, config, layout_rng)
        if intersection is not None:
            centre = intersection.centre
        else:
            lanes = [lane for lane in sim.road_map.lanes if "passenger" in lane.allowed]
            centre = lanes[int(layout_rng.integers(len(lanes)))].shape[0]
        sim.populate(centre)
        parked = place_parked_cars(sim.road_map, centre, config.traffic.region_radius_m,
                                   sim.types, config.parking, layout_rng)
        sim.step_until(config.traffic.warmup_s)
        specs, ground_z = _choose_agents(sim, config, intersection, centre, layout_rng)
        ids = [s.agent_id for s in specs]
        ego_id = "1"
        reference_id = "0" if config.with_rsu else ego_id
        offsets = clock_offsets_s(ids, config.clock, clock_rng)
        attacker = None
        if config.attack.mode != "none":
            candidates = [a for a in ids if a != ego_id]
            if config.attack.attacker is not None:
                if config.attack.attacker == ego_id or config.attack.attacker not in ids:
                    raise ValueError(f"attack.attacker: expected a non-ego agent of "
                                     f"{candidates}, got {config.attack.attacker!r}")
                attacker = config.attack.attacker
            elif candidates:
                attacker = candidates[int(layout_rng.integers(len(candidates)))]
        log.info("scene %d on %s: agents %s (%s), parked cars %d", scene_index, network, ids,
                 ", ".join(s.kind for s in specs), len(parked))
        t0 = sim.time_s
        avoid = np.zeros((0, 2))
        for f in range(n_frames):
            t = t0 + f * config.frame_period_s
            sim.step_until(t, avoid=avoid)
            states = ObjectStates.concat([sim.states(), dataclasses.replace(parked, time_s=t)])
            frame = _frame(config, specs, states, t, ground_z, scene_index, f, network,
                           ego_id, reference_id, offsets, attacker, sensor_rng, gnss_rng,
                           clock_rng)
            if frame is None:
                log.info("scene %d: the ego left the network after %d frames", scene_index, f)
                break
            frames.append(frame)
            avoid = np.array([af.T_global_from_agent[:2, 3]
                              for af in frame.frame.agents.values()])
    return frames


def _frame(config: SimConfig, specs: list[AgentSpec], states: ObjectStates, t: float,
           ground_z: float, scene_index: int, index: int, network: str, ego_id: str,
           reference_id: str, offsets: dict[str, float], attacker: str | None,
           sensor_rng: np.random.Generator, gnss_rng: np.random.Generator,
           clock_rng: np.random.Generator) -> SimFrame | None:
    ids = [s.agent_id for s in specs]
    capture = capture_offsets_s(ids, reference_id, config.clock, clock_rng)
    latency = latencies_s(ids, config.clock, clock_rng)
    placed: dict[str, tuple[AgentSpec, NDArray[np.float64], ObjectStates, NDArray[np.bool_],
                            NDArray[np.float64] | None]] = {}
    for spec in specs:
        st = states.at(t + capture[spec.agent_id])
        others = np.ones(len(st), dtype=bool)
        own = None
        if spec.kind == "vehicle":
            row = st.index(spec.vehicle_id or "")
            if row is None:
                continue
            box = st.boxes[row]
            z = box[2] + box[5] / 2.0 + spec.mount_height_m
            T = agent_pose_4x4(box[0], box[1], z, box[6])
            others[row] = False
            own = _local_boxes(T, st.boxes[row:row + 1])[0]
        else:
            assert spec.rsu_pose is not None
            x, y, yaw = spec.rsu_pose
            T = agent_pose_4x4(x, y, ground_z + spec.mount_height_m, yaw)
        placed[spec.agent_id] = (spec, T, st, others, own)
    if ego_id not in placed:
        return None
    ego_xy = placed[ego_id][1][:2, 3]
    agents: dict[str, AgentFrame] = {}
    truth: dict[str, AgentTruth] = {}
    reported: dict[str, NDArray[np.float64]] = {}
    for aid, (spec, T, st, others, own) in placed.items():
        if (config.comm_range_m is not None and aid != ego_id
                and np.linalg.norm(T[:2, 3] - ego_xy) > config.comm_range_m):
            continue
        local = _local_boxes(T, st.boxes[others])
        labels = st.labels[others]
        gt = _in_limits(local, config.gt_limits_m)
        sensed = np.hypot(local[:, 0], local[:, 1]) <= spec.sensor.range_m + 10.0
        det = detect(local[sensed], labels[sensed], spec.sensor, sensor_rng)
        agents[aid] = AgentFrame(agent_id=aid, boxes=det.boxes, scores=det.scores,
                                 labels=det.labels, gt_boxes=local[gt], gt_labels=labels[gt],
                                 T_global_from_agent=T, own_box=own)
        noisy = spec.kind == "vehicle" or config.gnss.include_rsu
        reported[aid] = noisy_pose(T, config.gnss, gnss_rng) if noisy else T.copy()
    for aid in agents:
        spec = placed[aid][0]
        spoofed = aid == attacker
        pose = spoofed_pose(reported[aid], reported[ego_id], config.attack) if spoofed else (
            reported[aid])
        capture_time = t + capture[aid]
        truth[aid] = AgentTruth(agent_id=aid, kind=spec.kind, capture_time_s=capture_time,
                                timestamp_s=capture_time + offsets[aid], latency_s=latency[aid],
                                gnss_T_global_from_agent=pose, gnss_spoofed=spoofed,
                                vehicle_id=spec.vehicle_id)
    agents = {aid: dataclasses.replace(frame_agent, timestamp_s=truth[aid].timestamp_s,
                                       gnss_T_global_from_agent=truth[aid].gnss_T_global_from_agent)
              for aid, frame_agent in agents.items()}
    return SimFrame(Frame(scene_index, index, agents, time_s=t), t, network, truth)
