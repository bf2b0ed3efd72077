"""V2X-Sim 2.0 in its nuScenes format (freealign.datasets.v2xsim2) on the tiny release of
tests/nuscenes_tables.py: agents from the ``LIDAR_TOP_id_<k>`` channels of shared samples,
poses from ego_pose @ calibrated_sensor, relative poses against hand-computed ones, boxes in
each lidar frame, saved detections, and the same frames through the nuscenes-devkit."""

from __future__ import annotations

import json

import numpy as np
import pytest
from nuscenes_tables import MOVED_M, OBJECTS, SCENE_NAME, T0_US, VERSION, write_release

from freealign import align
from freealign.datasets import agent_pairs, load_v2xsim2
from freealign.datasets.cases import frame_cases
from freealign.datasets.labels import CAR, CYCLIST, OTHER, PEDESTRIAN, nuscenes_label
from freealign.datasets.v2xsim2 import NuScenesTables, read_detections_file
from freealign.geometry import pose_error, se2_matrix, transform_boxes

ATOL = 1e-9


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    return write_release(tmp_path_factory.mktemp("v2xsim2") / "V2X-Sim-2.0")


def _pairs(frame):
    return {(e.agent_id, c.agent_id): T for e, c, T in agent_pairs(frame)}


def test_frames_agents_and_times(release):
    frames = list(load_v2xsim2(release))
    assert [(f.scene, f.frame) for f in frames] == [(5, 0), (5, 1)]
    assert frames[0].name.startswith(f"{SCENE_NAME} sample 0 (")
    for k, f in enumerate(frames):
        assert sorted(f.agents) == ["0", "1", "2"]  # the camera channel is no agent
        assert f.time_s == pytest.approx((T0_US + k * 200_000) / 1e6)
        for a in f.agents.values():
            assert a.timestamp_s == f.time_s  # the key frame, not the sweep between


def test_lidar_poses_by_hand(release):
    agents = next(load_v2xsim2(release)).agents
    # agent 2: ego pose (130, 40) yaw -60 deg, lidar 1 m ahead and 2 m up
    T = agents["2"].T_global_from_agent
    np.testing.assert_allclose(T[:3, 3], [130.5, 40.0 - np.sqrt(3) / 2, 2.0], atol=ATOL)
    np.testing.assert_allclose(T[:2, :2], se2_matrix(0, 0, np.radians(-60))[:2, :2], atol=ATOL)
    np.testing.assert_allclose(agents["0"].T_global_from_agent[:3, 3], [115.0, 70.0, 7.0],
                               atol=ATOL)


def test_relative_poses_equal_the_hand_computed_ones(release):
    first, second = (_pairs(f) for f in load_v2xsim2(release))
    # T_1_from_2: lidar 2 at (130.5, 39.1340) yaw -60, lidar 1 at (100, 50) yaw 30:
    # (30.5, -10.8660) turned by -30 deg -> (20.9808, -24.6603), yaw -90 deg
    np.testing.assert_allclose(first["1", "2"], [[0, 1, 20.980762], [-1, 0, -24.660254],
                                                 [0, 0, 1]], atol=1e-6)
    # T_0_from_1: RSU at (115, 70) yaw 180: (-15, -20) turned by 180 deg -> (15, 20), yaw -150
    c, s = np.cos(np.radians(-150)), np.sin(np.radians(-150))
    np.testing.assert_allclose(first["0", "1"], [[c, -s, 15.0], [s, c, 20.0], [0, 0, 1]],
                               atol=1e-9)
    np.testing.assert_allclose(first["2", "1"] @ first["1", "2"], np.eye(3), atol=1e-12)
    # sample 1: vehicle 1 moved 2 m along the world's +x, which the RSU (yaw 180) sees as -x
    np.testing.assert_allclose(second["0", "1"][:2, 2], [15.0 - MOVED_M, 20.0], atol=1e-9)


def test_ground_truth_in_each_lidar_frame(release):
    agents = next(load_v2xsim2(release)).agents
    a1 = agents["1"]
    assert len(a1.gt_boxes) == len(OBJECTS) - 1  # the car at (400, 400) is beyond 70 m
    # the first car: world (110, 45, 0.8), w 1.9, l 4.5, h 1.6, yaw 10 deg; lidar 1 at
    # (100, 50, 1.9) yaw 30: (10, -5) turned by -30 deg
    x = 10 * np.cos(np.radians(30)) - 5 * np.sin(np.radians(30))
    y = -10 * np.sin(np.radians(30)) - 5 * np.cos(np.radians(30))
    np.testing.assert_allclose(a1.gt_boxes[0], [x, y, 0.8 - 1.9, 4.5, 1.9, 1.6,
                                                np.radians(-20)], atol=1e-9)
    labels = dict(zip(a1.gt_ids.tolist(), a1.gt_labels.tolist(), strict=True))
    assert labels[0] == CAR and labels[4] == CAR and labels[6] == CAR
    assert labels[9] == PEDESTRIAN and labels[10] == CYCLIST
    np.testing.assert_array_equal(a1.boxes, a1.gt_boxes)
    assert np.all(a1.scores == 1.0)
    # the same object has the same id in every agent, and sits where the poses put it
    a2 = agents["2"]
    T_1_from_2 = _pairs(next(load_v2xsim2(release)))["1", "2"]
    k1, k2 = list(a1.gt_ids).index(3), list(a2.gt_ids).index(3)
    np.testing.assert_allclose(transform_boxes(T_1_from_2, a2.gt_boxes[k2:k2 + 1])[0, :2],
                               a1.gt_boxes[k1, :2], atol=1e-9)


def test_range_and_pair_cases(release):
    everything = next(load_v2xsim2(release, gt_range_m=None)).agents["1"]
    assert len(everything.gt_boxes) == len(OBJECTS)
    cases = list(frame_cases(load_v2xsim2(release)))
    assert len(cases) == 2 * 6
    assert all(c.n_common == len(OBJECTS) - 1 for c in cases)
    with pytest.raises(ValueError, match="gt_range_m"):
        next(load_v2xsim2(release, gt_range_m=-1.0))


def test_align_recovers_the_pose_on_the_ground_truth(release):
    case = next(c for c in frame_cases(load_v2xsim2(release)) if "ego 1 collab 2" in c.name)
    r = align(case.ego_boxes, case.collab_boxes, ego_labels=case.ego_labels,
              collab_labels=case.collab_labels)
    assert r.success, r.reason
    dt, dr = pose_error(r.transform, case.T_true)
    assert dt < 1e-6 and dr < 1e-6


def test_saved_detections_replace_the_ground_truth(release, tmp_path):
    frames = list(load_v2xsim2(release))
    sample = frames[0].name.split("(")[1].rstrip(")")
    gt1 = frames[0].agents["1"].gt_boxes
    noisy = gt1[:6].copy()
    noisy[:, :2] += 0.05
    path = tmp_path / "detections.json"
    path.write_text(json.dumps({sample: {
        "1": {"boxes": noisy.tolist(), "scores": [0.5] * 6, "labels": [CAR] * 6},
        "2": {"boxes": frames[0].agents["2"].gt_boxes[:4].tolist()},
    }}))
    loaded = list(load_v2xsim2(release, detections=path))
    assert len(loaded) == 1  # sample 1 has no saved detections
    agents = loaded[0].agents
    assert sorted(agents) == ["1", "2"]  # the RSU has none saved for sample 0
    np.testing.assert_allclose(agents["1"].boxes, noisy)
    assert np.all(agents["1"].scores == 0.5) and np.all(agents["2"].labels == CAR)
    np.testing.assert_array_equal(agents["1"].gt_boxes, gt1)


@pytest.mark.parametrize(("content", "match"), [
    ([], "expected an object"),
    ({"s": {"1": {"scores": []}}}, "sample s agent 1: missing field 'boxes'"),
    ({"s": {"1": {"boxes": [[0, 0, 0, 1, 1]]}}}, r"sample s agent 1: boxes"),
    ({"s": {"1": {"boxes": [[0, 0, 0, 1, 1, 1, 0]], "scores": [1, 2]}}}, "scores"),
])
def test_malformed_detections_file(tmp_path, content, match):
    path = tmp_path / "d.json"
    path.write_text(json.dumps(content))
    with pytest.raises(ValueError, match=match):
        read_detections_file(path)


def test_missing_or_broken_tables(release, tmp_path):
    with pytest.raises(ValueError, match="not a folder"):
        NuScenesTables(tmp_path, VERSION)
    broken = write_release(tmp_path / "broken")
    (broken / VERSION / "ego_pose.json").write_text("[]")
    with pytest.raises(ValueError, match="ego_pose.json: no record with token"):
        list(load_v2xsim2(broken))
    (broken / VERSION / "sensor.json").unlink()
    with pytest.raises(ValueError, match="sensor.json: file not found"):
        NuScenesTables(broken, VERSION)


def test_category_labels():
    assert nuscenes_label("vehicle.car") == CAR
    assert nuscenes_label("vehicle.bus.rigid") == CAR
    assert nuscenes_label("vehicle.motorcycle") == CYCLIST
    assert nuscenes_label("human.pedestrian.child") == PEDESTRIAN
    assert nuscenes_label("movable_object.trafficcone") == OTHER


def test_the_devkit_reads_the_same_frames(release):
    nuscenes = pytest.importorskip("nuscenes.nuscenes",
                                   reason="the nuscenes-devkit is not installed")
    nusc = nuscenes.NuScenes(version=VERSION, dataroot=str(release), verbose=False)
    ours, theirs = list(load_v2xsim2(release)), list(load_v2xsim2(nusc))
    assert [(f.scene, f.frame, f.name, f.time_s) for f in ours] == \
        [(f.scene, f.frame, f.name, f.time_s) for f in theirs]
    for a, b in zip(ours, theirs, strict=True):
        assert sorted(a.agents) == sorted(b.agents)
        for k in a.agents:
            x, y = a.agents[k], b.agents[k]
            np.testing.assert_array_equal(x.T_global_from_agent, y.T_global_from_agent)
            np.testing.assert_array_equal(x.gt_boxes, y.gt_boxes)
            np.testing.assert_array_equal(x.gt_ids, y.gt_ids)
    # and the devkit's own transform chain agrees with ours for one annotation
    sample = nusc.get("sample", nusc.scene[0]["first_sample_token"])
    _, boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP_id_1"])
    box = next(b for b in boxes if b.token == sample["anns"][0])
    np.testing.assert_allclose(box.center, ours[0].agents["1"].gt_boxes[0, :3], atol=1e-9)
