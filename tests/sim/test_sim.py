"""freealign.sim on SUMO: conversions, sensor model, timing, GNSS, presets, determinism, CLI.

SUMO (eclipse-sumo, libsumo, sumolib) is the ``sim`` extra: without it this module is skipped
(a core-only install); CI's full stage checks that it is installed there
(``tests/package/test_extras.py``), so the skip cannot hide a broken full install.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

libsumo = pytest.importorskip("libsumo",
                              reason="needs the simulator: pip install 'freealign[sim]'")
pytest.importorskip("sumolib", reason="needs the simulator: pip install 'freealign[sim]'")

import freealign
from freealign.datasets import agent_pairs, load_v2xsim
from freealign.datasets.cases import count_common
from freealign.geometry import pose_error
from freealign.sim import (
    AttackConfig,
    GnssConfig,
    SensorModel,
    generate,
    make_config,
    simulate,
)
from freealign.sim.agents import choose_vehicles, place_rsu
from freealign.sim.clock import ClockConfig, capture_offsets_s
from freealign.sim.conversion import centre_from_front_bumper, navigation_angle_to_yaw
from freealign.sim.gnss import noisy_pose, spoofed_pose
from freealign.sim.network import GAME_NETWORKS, prepare_network, sumo_binary, sumo_home
from freealign.sim.objects import ObjectStates
from freealign.sim.occlusion import footprint_distance, visible_fraction
from freealign.sim.roads import Intersection, Lane, RoadMap
from freealign.sim.sensor import detect, in_field_of_view

# Tolerances, in one place.
CALIBRATION_FACTOR = 1.3   # simulated detector statistics within this factor of V2X-Sim's
ALIGN_TRANSLATION_M = 1.0  # a recovered pose within 1 m / 2 deg of the truth counts as right
ALIGN_ROTATION_DEG = 2.0
ALIGN_MIN_RATE = {"v2xsim": 0.7, "opv2v": 0.8, "dair": 0.55}
"""Share of pairs with n_common >= 6 whose true pose align() recovers ("most pairs"). On the
noisier dair detections the acceptance test, tuned on V2X-Sim, rejects about a fifth of these
pairs as ambiguous although its estimate is right. The decoy test at its default level (0.15)
rejects a few more (v2xsim preset: 12 of 60, against 8 at 0.25; dair 5 of 52 against 2):
layouts that are nearly their own mirror image (a row of cars along a straight road) look like
their decoy, the price of holding the false-accept rate on pairs that share nothing."""


def _car(x: float, y: float, yaw: float = 0.0, z: float = -1.15, length: float = 4.5,
         width: float = 1.8, height: float = 1.5) -> list[float]:
    return [x, y, z, length, width, height, yaw]


# --- conversions -------------------------------------------------------------------------------

def test_navigation_angle_to_yaw_hand_computed():
    yaw = navigation_angle_to_yaw([0.0, 90.0, 180.0, 270.0, 45.0])
    np.testing.assert_allclose(yaw, [np.pi / 2, 0.0, -np.pi / 2, -np.pi, np.pi / 4], atol=1e-12)


def test_front_bumper_to_centre_hand_computed():
    front = [[10.0, 5.0], [10.0, 5.0], [0.0, 0.0]]
    centres, yaw = centre_from_front_bumper(front, [90.0, 0.0, 225.0], [4.0, 4.0, 2.0 * np.sqrt(2)])
    # east: 2 m behind in -x; north: 2 m behind in -y; south-west (225 deg): behind is +x +y
    np.testing.assert_allclose(centres, [[8.0, 5.0], [10.0, 3.0], [1.0, 1.0]], atol=1e-12)
    np.testing.assert_allclose(yaw, [0.0, np.pi / 2, np.radians(-135.0)], atol=1e-12)


def _sumo_reports_front_bumper(workdir: str) -> tuple[list[float], list[float], float, float]:
    """On a generated grid, a car on a straight lane: its TraCI position against the lane
    point at its lane position (front bumper) and half a length back (centre)."""
    from freealign.sim.conversion import centre_from_front_bumper as convert

    net = prepare_network("grid", Path(workdir), np.random.default_rng(0))
    libsumo.start(["sumo", "-n", str(net), "--no-step-log", "true", "--no-warnings", "true"])
    try:
        edge = next(e for e in libsumo.edge.getIDList()
                    if not e.startswith(":") and libsumo.lane.getLength(f"{e}_0") > 60.0)
        libsumo.vehicletype.copy("DEFAULT_VEHTYPE", "long")
        libsumo.vehicletype.setLength("long", 10.0)
        libsumo.route.add("r", [edge])
        libsumo.vehicle.add("v", "r", typeID="long", departPos="30", departSpeed="0")
        libsumo.simulationStep()
        libsumo.vehicle.setSpeed("v", 0.0)
        libsumo.simulationStep()
        pos = libsumo.vehicle.getPosition("v")
        angle = libsumo.vehicle.getAngle("v")
        lane_pos = libsumo.vehicle.getLanePosition("v")
        shape = np.asarray(libsumo.lane.getShape(f"{edge}_0"))
        direction = (shape[-1] - shape[0]) / np.linalg.norm(shape[-1] - shape[0])
        front = shape[0] + lane_pos * direction
        centre, yaw = convert([pos], [angle], [10.0])
        expected_centre = front - 5.0 * direction
        return (list(np.asarray(pos) - front), list(centre[0] - expected_centre),
                float(yaw[0]), float(np.arctan2(direction[1], direction[0])))
    finally:
        libsumo.close()


def test_sumo_reports_front_bumper_and_navigation_angle(tmp_path):
    # the only libsumo run in this process (freealign.sim runs its scenes in child processes)
    to_front, to_centre, yaw, lane_yaw = _sumo_reports_front_bumper(str(tmp_path))
    assert np.hypot(*to_front) < 0.05
    assert np.hypot(*to_centre) < 0.05
    assert abs(np.angle(np.exp(1j * (yaw - lane_yaw)))) < 1e-3


# --- occlusion, field of view, detector noise ---------------------------------------------------

def test_box_directly_behind_another_is_hidden_offset_is_not():
    boxes = np.array([_car(10.0, 0.0), _car(20.0, 0.0), _car(20.0, 6.0)])
    vis = visible_fraction(boxes)
    assert vis[0] == 1.0 and vis[2] == 1.0
    assert vis[1] == 0.0


def test_high_sensor_sees_over_cars_but_not_over_a_truck():
    # a roadside unit 6 m up: ground boxes have z = h/2 - 6
    low = np.array([_car(10.0, 0.0, z=0.75 - 6.0), _car(20.0, 0.0, z=0.75 - 6.0)])
    assert visible_fraction(low)[1] == 1.0
    truck = np.array([_car(18.0, 0.0, z=2.0 - 6.0, length=9.0, width=2.5, height=4.0),
                      _car(22.0, 0.0, z=0.75 - 6.0)])
    assert visible_fraction(truck)[1] == 0.0


def test_partial_occlusion_is_partial():
    boxes = np.array([_car(10.0, 0.9, yaw=0.0), _car(20.0, 0.0, yaw=np.pi / 2)])
    vis = visible_fraction(boxes, n_rays=24)
    assert 0.0 < vis[1] < 1.0


def test_footprint_distance():
    d = footprint_distance(np.array([_car(10.0, 0.0), _car(0.0, 0.0), _car(0.0, 5.0)]))
    np.testing.assert_allclose(d, [10.0 - 2.25, 0.0, 5.0 - 0.9])


def test_range_and_field_of_view():
    model = SensorModel(range_m=50.0, bev_limits_m=None, fov_deg=90.0)
    pts = np.array([[30.0, 0.0], [30.0, 29.0], [30.0, 31.0], [-10.0, 0.0], [49.0, 0.0],
                    [51.0, 0.0]])
    assert in_field_of_view(pts, model).tolist() == [True, True, False, False, True, False]
    square = SensorModel(bev_limits_m=(-32.0, 32.0, -32.0, 32.0))
    assert in_field_of_view([[31.0, 31.0], [33.0, 0.0]], square).tolist() == [True, False]


def test_detect_never_reports_objects_outside_the_field_of_view():
    model = SensorModel(fov_deg=90.0, bev_limits_m=None, false_positives_per_frame=0.0,
                        recall_max=1.0)
    boxes = np.array([_car(20.0, 0.0), _car(-20.0, 0.0), _car(0.0, 20.0), _car(0.0, -20.0)])
    rng = np.random.default_rng(0)
    for _ in range(50):
        det = detect(boxes, np.ones(4, dtype=np.int64), model, rng)
        assert set(det.source.tolist()) <= {0}


def _spread_boxes(rng: np.random.Generator, n: int = 400) -> np.ndarray:
    """Cars on a jittered grid covering V2X-Sim's 64 m x 64 m detector area, none occluded
    by much (the sensor sits high)."""
    xy = rng.uniform(-31.0, 31.0, (n, 2))
    xy = xy[np.hypot(xy[:, 0], xy[:, 1]) > 4.0]
    boxes = np.array([_car(x, y, yaw=rng.uniform(-np.pi, np.pi), z=0.75 - 30.0) for x, y in xy])
    return boxes


def test_default_detector_noise_is_calibrated_to_v2xsim():
    rng = np.random.default_rng(1)
    model = SensorModel()
    errors, heading, flips, fp_scores, tp_scores = [], [], [], [], []
    for _ in range(10):
        boxes = _spread_boxes(rng)
        det = detect(boxes, np.ones(len(boxes), dtype=np.int64), model, rng)
        tp = det.source >= 0
        truth = boxes[det.source[tp]]
        errors.append(np.hypot(*(det.boxes[tp, :2] - truth[:, :2]).T))
        dyaw = np.angle(np.exp(1j * (det.boxes[tp, 6] - truth[:, 6])))
        flips.append(np.abs(dyaw) > np.pi / 2)
        heading.append(np.degrees(np.abs(np.angle(np.exp(2j * dyaw)) / 2)))
        fp_scores.append(det.scores[~tp])
        tp_scores.append(det.scores[tp])
    e, h = np.concatenate(errors), np.concatenate(heading)
    f = CALIBRATION_FACTOR
    assert 0.08 / f <= np.median(e) <= 0.08 * f
    assert 0.14 / f <= np.percentile(e, 90) <= 0.14 * f
    assert 1.4 / f <= np.median(h) <= 1.4 * f
    assert 5.6 / f <= np.percentile(h, 95) <= 5.6 * f
    assert 0.005 <= np.concatenate(flips).mean() <= 0.04
    assert np.median(np.concatenate(fp_scores)) < np.median(np.concatenate(tp_scores))


def test_noise_grows_with_distance():
    rng = np.random.default_rng(2)
    model = SensorModel(bev_limits_m=None, range_m=120.0, false_positives_per_frame=0.0,
                        score_logit_slope_per_m=0.0)
    errors = {}
    for x in (10.0, 100.0):
        boxes = np.array([_car(x, 0.0, z=-30.0)])
        out = []
        for _ in range(2000):
            det = detect(boxes, [1], model, rng)
            if len(det.boxes):
                out.append(np.hypot(*(det.boxes[0, :2] - boxes[0, :2])))
        errors[x] = np.median(out)
    expected = model.centre_sigma_m(100.0) / model.centre_sigma_m(10.0)
    assert errors[100.0] / errors[10.0] == pytest.approx(expected, rel=0.15)


def test_detect_validates_input():
    with pytest.raises(ValueError, match="labels"):
        detect(np.array([_car(5.0, 0.0)]), [1, 1], SensorModel(), np.random.default_rng(0))
    with pytest.raises(ValueError, match="fov_deg"):
        SensorModel(fov_deg=0.0)


# --- GNSS, attack, clocks ----------------------------------------------------------------------

def _pose(x: float, y: float, yaw: float, z: float = 1.9) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, z], [0, 0, 0, 1.0]])


def test_gnss_noise_statistics():
    rng = np.random.default_rng(3)
    cfg = GnssConfig(pos_std_m=0.5, rot_std_deg=2.0)
    T = _pose(100.0, -50.0, 0.7)
    draws = np.array([noisy_pose(T, cfg, rng) for _ in range(4000)])
    dx, dy = draws[:, 0, 3] - 100.0, draws[:, 1, 3] + 50.0
    dyaw = np.degrees(np.angle(np.exp(1j * (np.arctan2(draws[:, 1, 0], draws[:, 0, 0]) - 0.7))))
    for values, std in ((dx, 0.5), (dy, 0.5), (dyaw, 2.0)):
        assert abs(values.mean()) < 0.1 * std
        assert abs(values.std() / std - 1.0) < 0.06
    np.testing.assert_allclose(draws[:, 2, 3], 1.9)          # z untouched
    np.testing.assert_allclose(draws[:, 2, :3], [[0, 0, 1]] * len(draws), atol=1e-12)


def test_attacks():
    ego = _pose(10.0, 0.0, 0.0)
    me = _pose(40.0, 5.0, 1.0)
    np.testing.assert_array_equal(spoofed_pose(me, ego, AttackConfig(mode="ego_pose")), ego)
    off = spoofed_pose(me, ego, AttackConfig(mode="offset", offset_m=(25.0, -15.0),
                                             offset_yaw_deg=30.0))
    np.testing.assert_allclose(off[:2, 3], [65.0, -10.0])
    assert np.isclose(np.arctan2(off[1, 0], off[0, 0]), 1.0 + np.radians(30.0))
    np.testing.assert_array_equal(spoofed_pose(me, ego, AttackConfig()), me)
    with pytest.raises(ValueError, match="mode"):
        AttackConfig(mode="jam")  # type: ignore[arg-type]


def test_dair_capture_offsets_match_measured_asynchrony():
    cfg = make_config("dair").clock
    rng = np.random.default_rng(4)
    d = np.array([capture_offsets_s(["0", "1"], "0", cfg, rng)["1"] for _ in range(20000)])
    assert abs(d.mean() * 1e3 - (-0.4)) < 0.5
    assert abs(d.std() * 1e3 - 17.5) < 0.8
    assert d.min() >= -0.0305 and d.max() <= 0.0297
    assert capture_offsets_s(["0", "1"], "0", cfg, rng)["0"] == 0.0
    with pytest.raises(ValueError, match="latency"):
        ClockConfig(latency_mean_s=-1.0)


# --- agents ------------------------------------------------------------------------------------

def test_rsu_stands_clear_of_lanes_facing_the_centre():
    # a plus-shaped intersection: four roads along the axes, lanes 3.2 m wide
    lanes = []
    for k, (dx, dy) in enumerate([(1, 0), (-1, 0), (0, 1), (0, -1)]):
        shape = np.array([[dx * 8.0, dy * 8.0], [dx * 100.0, dy * 100.0]])
        lanes.append(Lane(f"e{k}_0", f"e{k}", 0, 3.2, shape, frozenset({"passenger"}), False))
    inter = Intersection("j", np.zeros(2), 8.0, np.array([0.0, np.pi, np.pi / 2, -np.pi / 2]),
                         True)
    pose = place_rsu(inter, RoadMap(tuple(lanes), (inter,)), np.random.default_rng(0))
    assert min(abs(pose[0]), abs(pose[1])) > 1.6 + 1.5   # off every road axis
    to_centre = np.arctan2(-pose[1], -pose[0])
    assert abs(np.angle(np.exp(1j * (pose[2] - to_centre)))) < 1e-9


def test_companions_prefer_shared_routes():
    ids = np.array(["ego", "same", "other"])
    boxes = np.array([_car(0, 0), _car(10, 0), _car(0, 10)], dtype=float)
    states = ObjectStates(ids, boxes, np.ones(3, dtype=np.int64), np.zeros((3, 2)), 0.0)
    routes = {"ego": ["a", "b", "c"], "same": ["a", "b", "c"], "other": ["x", "y"]}
    eligible = np.array([True, True, True])
    picks = [choose_vehicles(states, eligible & (ids != "x"), np.zeros(2), 2, radius_m=1.0,
                             group_radius_m=50.0, rng=np.random.default_rng(s),
                             upcoming_edges=routes)[1] for s in range(200)]
    assert picks.count("same") > 150


# --- networks ----------------------------------------------------------------------------------

def test_sumo_install_and_networks(tmp_path):
    assert (sumo_home() / "tools" / "game").is_dir()
    assert sumo_binary("netgenerate").is_file()
    for name in GAME_NETWORKS:
        net = prepare_network(name, tmp_path, np.random.default_rng(0))
        assert net.is_file()
    # the player-driven programs (phases of 1000+ s) are rebuilt as fixed-time ones
    from freealign.sim.network import MAX_FIXED_PHASE_S, _longest_phase_s

    for name in ("bs3d", "A10KW"):
        net = prepare_network(name, tmp_path, np.random.default_rng(0))
        assert net.parent == tmp_path
        assert _longest_phase_s(net) <= MAX_FIXED_PHASE_S
    with pytest.raises(ValueError, match="network"):
        prepare_network("atlantis", tmp_path, np.random.default_rng(0))


# --- presets, end to end ------------------------------------------------------------------------

PRESET_RUNS = {"v2xsim": (40, 7), "opv2v": (60, 3), "dair": (120, 1)}
"""frames and seed per preset for the end-to-end tests."""


@pytest.fixture(scope="module")
def preset_frames():
    # two scenes per preset: two networks, two sets of agents
    return {name: list(simulate(name, n_frames=n, rng=seed, frames_per_scene=n // 2))
            for name, (n, seed) in PRESET_RUNS.items()}


def _assert_own_box_is_the_vehicle_the_others_see(frame, aid, gt_limits_m):
    """A vehicle's own box, moved into each other agent's frame, is one of that agent's
    ground-truth boxes (within 1 m: the agents' captures are up to 30 ms apart)."""
    own = frame.agents[aid].own_box
    assert own.shape == (7,) and np.all(own[3:6] > 0)
    assert np.hypot(own[0], own[1]) < 1e-6  # the simulator's sensor sits above its centre
    x0, x1, y0, y1 = gt_limits_m
    for bid, b in frame.agents.items():
        if bid == aid:
            continue
        T = np.linalg.inv(b.T_global_from_agent) @ frame.agents[aid].T_global_from_agent
        x, y = (T @ np.r_[own[:3], 1.0])[:2]
        if x0 + 2 < x < x1 - 2 and y0 + 2 < y < y1 - 2:
            d = np.hypot(b.gt_boxes[:, 0] - x, b.gt_boxes[:, 1] - y)
            k = int(np.argmin(d))
            assert d[k] < 1.0
            np.testing.assert_allclose(b.gt_boxes[k, 3:6], own[3:6], atol=1e-6)


@pytest.mark.parametrize("preset", sorted(PRESET_RUNS))
def test_preset_frames_follow_conventions(preset, preset_frames):
    frames = preset_frames[preset]
    cfg = make_config(preset)
    assert len(frames) == PRESET_RUNS[preset][0]
    for sf in frames:
        f = sf.frame
        assert "1" in f.agents                      # the ego is always there
        assert set(f.agents) == set(sf.truth)
        kinds = {sf.truth[a].kind for a in f.agents}
        assert ("rsu" in kinds) == (cfg.with_rsu and "0" in f.agents)
        n_vehicles = sum(sf.truth[a].kind == "vehicle" for a in f.agents)
        assert n_vehicles <= cfg.n_vehicle_agents[1]
        for aid, a in f.agents.items():
            assert a.boxes.shape[1] == 7 and len(a.scores) == len(a.boxes) == len(a.labels)
            assert np.all(a.boxes[:, 3:6] > 0) and np.all(np.abs(a.boxes[:, 6]) <= np.pi)
            assert np.all((a.scores > 0) & (a.scores < 1))
            assert set(np.unique(a.gt_labels)) <= {1, 2}
            x0, x1, y0, y1 = cfg.gt_limits_m
            assert np.all((a.gt_boxes[:, 0] >= x0) & (a.gt_boxes[:, 0] <= x1))
            assert np.all((a.gt_boxes[:, 1] >= y0) & (a.gt_boxes[:, 1] <= y1))
            T = a.T_global_from_agent
            np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
            if sf.truth[aid].kind == "rsu":
                assert cfg.rsu_height_m[0] - 0.5 <= T[2, 3] <= cfg.rsu_height_m[1] + 0.5
                assert a.own_box is None
            else:
                _assert_own_box_is_the_vehicle_the_others_see(f, aid, cfg.gt_limits_m)
            if cfg.comm_range_m is not None:
                ego = f.agents["1"].T_global_from_agent
                assert np.linalg.norm(T[:2, 3] - ego[:2, 3]) <= cfg.comm_range_m + 1e-6
    times = [sf.time_s for sf in frames if sf.frame.scene == frames[0].frame.scene]
    np.testing.assert_allclose(np.diff(times), cfg.frame_period_s, atol=1e-6)


@pytest.mark.parametrize("preset", sorted(PRESET_RUNS))
def test_preset_alignment_recovers_true_pose(preset, preset_frames):
    # dair's detections are noisier: tell the aligner so
    config = freealign.AlignConfig(centre_noise_m=0.2 if preset == "dair" else 0.1)
    outcomes, false_accepts = [], 0
    for sf in preset_frames[preset]:
        for ego, collab, T_true in agent_pairs(sf.frame):
            if len(outcomes) >= 60 or count_common(ego.boxes[:, :2], collab.boxes[:, :2],
                                                   T_true) < 6:
                continue
            res = freealign.align(ego.boxes, collab.boxes, ego_labels=ego.labels,
                                  collab_labels=collab.labels, config=config)
            dt, dr = pose_error(res.transform, T_true)
            outcomes.append(res.success and dt <= ALIGN_TRANSLATION_M
                            and dr <= ALIGN_ROTATION_DEG)
            false_accepts += res.success and dt > 3.0
    assert len(outcomes) >= 10, f"{preset}: too few pairs share 6 detections"
    assert np.mean(outcomes) >= ALIGN_MIN_RATE[preset], (preset, np.mean(outcomes),
                                                         len(outcomes))
    assert false_accepts <= 1


def test_v2xsim_detection_counts_resemble_v2xsim(preset_frames):
    counts = [len(a.boxes) for sf in preset_frames["v2xsim"] for a in sf.frame.agents.values()]
    assert 8.0 <= np.mean(counts) <= 25.0          # V2X-Sim: mean 15, 3-31
    assert max(counts) <= 60


def test_dair_timing_and_gnss(preset_frames):
    cfg = make_config("dair")
    for sf in preset_frames["dair"]:
        for aid, truth in sf.truth.items():
            offset = truth.capture_time_s - sf.time_s
            if truth.kind == "rsu":
                assert offset == 0.0
            else:
                assert -0.0305 <= offset <= 0.0297
            assert truth.timestamp_s == pytest.approx(truth.capture_time_s)  # no clock offset
            assert 0.0 <= truth.latency_s <= cfg.clock.latency_mean_s + cfg.clock.latency_jitter_s
            T = sf.frame.agents[aid].T_global_from_agent
            assert np.linalg.norm(truth.gnss_T_global_from_agent[:2, 3] - T[:2, 3]) < 1.5
            assert not truth.gnss_spoofed


def test_generate_is_deterministic_and_sensor_changes_keep_the_traffic():
    a = list(generate("dair", n_frames=12, rng=11, frames_per_scene=6))
    b = list(generate("dair", n_frames=12, rng=11, frames_per_scene=6))
    c = list(generate("dair", n_frames=12, rng=11, frames_per_scene=6,
                      vehicle_sensor__centre_noise_m=0.3))
    assert [f.scene for f in a] == [0] * 6 + [1] * 6
    for fa, fb, fc in zip(a, b, c, strict=True):
        assert fa.agents.keys() == fb.agents.keys() == fc.agents.keys()
        for k in fa.agents:
            for field in ("boxes", "scores", "labels", "gt_boxes", "T_global_from_agent"):
                np.testing.assert_array_equal(getattr(fa.agents[k], field),
                                              getattr(fb.agents[k], field))
            np.testing.assert_array_equal(fa.agents[k].gt_boxes, fc.agents[k].gt_boxes)
    assert any(not np.array_equal(fa.agents["1"].boxes, fc.agents["1"].boxes)
               for fa, fc in zip(a, c, strict=True))


def test_clock_offsets_and_attack_in_a_scene():
    frames = list(simulate("v2xsim", n_frames=10, rng=5, clock__clock_offset_std_s=0.2,
                           attack__mode="offset", gnss__pos_std_m=0.0,
                           gnss__rot_std_deg=0.0))
    offsets = {}
    spoofed = set()
    for sf in frames:
        for aid, t in sf.truth.items():
            offsets.setdefault(aid, set()).add(round(t.clock_offset_s, 9))
            T = sf.frame.agents[aid].T_global_from_agent
            G = t.gnss_T_global_from_agent
            if t.gnss_spoofed:
                spoofed.add(aid)
                np.testing.assert_allclose(G[:2, 3] - T[:2, 3], (25.0, -15.0), atol=1e-6)
            else:
                np.testing.assert_allclose(G, T, atol=1e-9)
    assert len(spoofed) == 1 and "1" not in spoofed
    assert all(len(v) == 1 for v in offsets.values())       # constant within a scene
    assert len({next(iter(v)) for v in offsets.values()}) == len(offsets)


def test_bad_options_are_value_errors():
    with pytest.raises(ValueError, match="preset"):
        make_config("kitti")
    with pytest.raises(ValueError, match="unknown option"):
        make_config("opv2v", comm_rang_m=3)
    with pytest.raises(ValueError, match="unknown option"):
        make_config("opv2v", vehicle_sensor__noise=3)
    with pytest.raises(ValueError, match="frame_rate_hz"):
        make_config("opv2v", frame_rate_hz=7.0)
    with pytest.raises(ValueError, match="n_frames"):
        next(generate("opv2v", n_frames=-1))
    assert make_config("opv2v", n_vehicle_agents=[3, 3]).n_vehicle_agents == (3, 3)


# --- CLI ---------------------------------------------------------------------------------------

def _cli(argv: list[str]) -> int:
    from freealign.cli.main import main

    return main(argv)


def test_simulate_cli_writes_files_load_v2xsim_reads(tmp_path, capsys):
    out = tmp_path / "scenes"
    rc = _cli(["simulate", "--preset", "v2xsim", "--frames", "12", "--out", str(out),
               "--seed", "3", "--set", "frames_per_scene=5", "--no-progress"])
    assert rc == 0
    files = sorted(out.glob("*.jsonl"))
    assert [f.name for f in files] == ["scene_000.jsonl", "scene_001.jsonl", "scene_002.jsonl"]
    frames = list(load_v2xsim(out))
    assert len(frames) == 12
    assert all("0" in f.agents and "1" in f.agents for f in frames)
    record = json.loads(files[0].read_text().splitlines()[0])
    assert isinstance(record["time_s"], float)
    for agent in record["agents"].values():
        assert {"T_global_from_agent", "gt_boxes", "pred_boxes", "pred_scores", "pred_labels",
                "timestamp_s", "gnss_T_global_from_agent"} <= set(agent)
        assert ("own_box" in agent) == (agent["kind"] == "vehicle")
        assert np.asarray(agent["gnss_T_global_from_agent"]).shape == (4, 4)
        assert all(len(row) == 8 for row in agent["gt_boxes"])
    # the files hold what simulate() yields for the same seed
    direct = list(generate("v2xsim", n_frames=12, rng=3, frames_per_scene=5))
    for f_file, f_sim in zip(frames, direct, strict=True):
        for k, a in f_sim.agents.items():
            np.testing.assert_allclose(f_file.agents[k].boxes, a.boxes, atol=1e-4)
            np.testing.assert_allclose(f_file.agents[k].T_global_from_agent,
                                       a.T_global_from_agent, atol=1e-8)
            if a.own_box is None:
                assert f_file.agents[k].own_box is None
            else:
                np.testing.assert_allclose(f_file.agents[k].own_box, a.own_box, atol=1e-4)
    assert "wrote 12 frames" in capsys.readouterr().out


def test_simulate_cli_rejects_bad_options(tmp_path, capsys):
    rc = _cli(["simulate", "--preset", "opv2v", "--frames", "3", "--out", str(tmp_path),
               "--set", "nonsense=1", "--no-progress"])
    assert rc == 2
    assert "unknown option" in capsys.readouterr().err


def test_generated_frames_carry_timestamps_and_gnss_poses():
    """generate() yields the same records as simulate -> write -> load_v2xsim: clocks and GNSS."""
    frames = list(generate("dair", n_frames=2, rng=0))
    assert frames
    for frame in frames:
        assert frame.time_s is not None
        for agent in frame.agents.values():
            assert agent.timestamp_s is not None and np.isfinite(agent.timestamp_s)
            assert agent.gnss_T_global_from_agent is not None
            assert agent.gnss_T_global_from_agent.shape == (4, 4)
