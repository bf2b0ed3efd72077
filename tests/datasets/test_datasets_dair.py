"""DAIR-V2X-C loader (freealign.datasets.dair) on a small fixture written to the released
layout: two cooperative pairs, string numbers, a nested ``transform``, both sources of the
system error offset, timestamps, and the known quirks as clear errors."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from freealign.datasets import agent_pairs, load_dair_v2x
from freealign.datasets.labels import CAR, CYCLIST, OTHER, PEDESTRIAN, dair_label
from freealign.geometry import se2_matrix, transform_boxes, wrap_angle


def rz(deg: float) -> list[list[float]]:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]


def strings(value):
    """Every number as a string, as some DAIR-V2X files write them."""
    if isinstance(value, list):
        return [strings(v) for v in value]
    return repr(float(value))


def write(root: Path, rel: str, data) -> Path:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


def obj(kind, x, y, z, l, w, h, yaw):
    return {"type": kind, "occluded_state": 0, "truncated_state": 0, "alpha": 0.0,
            "2d_box": {"xmin": 0, "ymin": 0, "xmax": 1, "ymax": 1},
            "3d_dimensions": {"h": h, "w": w, "l": l},
            "3d_location": {"x": x, "y": y, "z": z}, "rotation": yaw}


# World (right-handed, metres). Vehicle: novatel at (100, 200, 10) yaw 90 deg, lidar 1 m ahead
# and 1.5 m above the novatel -> lidar at (100, 201, 11.5), yaw 90. Infrastructure virtual
# lidar at (110, 230, 6) yaw 180, plus the system error offset (1.5, -2.0) -> (111.5, 228, 6).
# A car in the world at (105, 215, 0.8) heading 10 deg:
#   vehicle lidar:  R(-90) (5, 14) = (14, -5), z 0.8 - 11.5, yaw 10 - 90 = -80 deg
#   infrastructure: R(-180) (-6.5, -13) = (6.5, 13), z 0.8 - 6, yaw 10 - 180 = -170 deg
CAR_V = [14.0, -5.0, -10.7, 4.5, 1.9, 1.6, np.radians(-80)]
CAR_I = [6.5, 13.0, -5.2, 4.5, 1.9, 1.6, np.radians(-170)]


@pytest.fixture
def dair(tmp_path) -> Path:
    root = tmp_path / "cooperative-vehicle-infrastructure"
    write(root, "cooperative/data_info.json", [
        {"infrastructure_image_path": "infrastructure-side/image/000020.jpg",
         "infrastructure_pointcloud_path": "infrastructure-side/velodyne/000020.pcd",
         "vehicle_image_path": "vehicle-side/image/000010.jpg",
         "vehicle_pointcloud_path": "vehicle-side/velodyne/000010.pcd",
         "cooperative_label_path": "cooperative/label_world/000010.json",
         "system_error_offset": {"delta_x": "1.5", "delta_y": -2.0}},
        {"infrastructure_pointcloud_path": "infrastructure-side/velodyne/000021.pcd",
         "vehicle_pointcloud_path": "vehicle-side/velodyne/000011.pcd",
         "system_error_offset": "",
         "vehicle_pointcloud_timestamp": "1626155125081700"},
    ])
    write(root, "vehicle-side/data_info.json", [
        {"pointcloud_path": "velodyne/000010.pcd", "pointcloud_timestamp": "1626155124981700",
         "batch_id": "7"},
        {"pointcloud_path": "velodyne/000011.pcd", "pointcloud_timestamp": "1", "batch_id": "7"},
    ])
    write(root, "infrastructure-side/data_info.json", [
        {"pointcloud_path": "velodyne/000020.pcd", "pointcloud_timestamp": 1626155124990000},
    ])
    for vid in ("000010", "000011"):
        write(root, f"vehicle-side/calib/novatel_to_world/{vid}.json",
              {"rotation": rz(90), "translation": [[100.0], [200.0], [10.0]]})
        write(root, f"vehicle-side/calib/lidar_to_novatel/{vid}.json",  # nested, strings
              {"transform": {"rotation": strings(rz(0)),
                             "translation": strings([[1.0], [0.0], [1.5]])}})
    write(root, "infrastructure-side/calib/virtuallidar_to_world/000020.json",
          {"rotation": strings(rz(180)), "translation": strings([[110.0], [230.0], [6.0]]),
           "relative_error": {"delta_x": "", "delta_y": ""}})
    # second pair: no offset in data_info, the calibration's relative_error instead
    write(root, "infrastructure-side/calib/virtuallidar_to_world/000021.json",
          {"rotation": rz(180), "translation": [110.0, 230.0, 6.0],
           "relative_error": {"delta_x": 1.5, "delta_y": "-2.0"}})
    labels_v = [obj("Car", *map(str, CAR_V)),
                obj("Pedestrian", 3.0, 1.0, -11.0, 0.5, 0.6, 1.7, 0.0),
                obj("Car", 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0)]  # degenerate: skipped
    labels_i = [obj("Car", *CAR_I), obj("Motorcyclist", 1, 2, -5, 1.8, 0.8, 1.5, "0.3"),
                obj("Trafficcone", 4, 4, -5.5, 0.3, 0.3, 0.6, 0)]
    for vid, iid in (("000010", "000020"), ("000011", "000021")):
        write(root, f"vehicle-side/label/lidar/{vid}.json", labels_v)
        write(root, f"infrastructure-side/label/virtuallidar/{iid}.json", labels_i)
    return root


def test_two_frames_agents_labels(dair):
    frames = list(load_dair_v2x(dair))
    assert [(f.scene, f.frame) for f in frames] == [(7, 10), (7, 11)]
    assert frames[0].name == "cooperative/data_info.json[0]: vehicle 000010, infrastructure 000020"
    assert all(f.time_s is None for f in frames)
    for f in frames:
        assert sorted(f.agents) == ["infrastructure", "vehicle"]
        v, i = f.agents["vehicle"], f.agents["infrastructure"]
        assert v.labels.tolist() == [CAR, PEDESTRIAN]  # the zero-size box is skipped
        assert i.labels.tolist() == [CAR, CYCLIST, OTHER]
        assert np.allclose(v.boxes[0], CAR_V) and np.allclose(i.boxes[0], CAR_I)
        assert i.boxes[1, 6] == pytest.approx(0.3)  # string rotation
        assert np.array_equal(v.boxes, v.gt_boxes) and v.scores.tolist() == [1.0, 1.0]
        assert v.gnss_T_global_from_agent is None and v.gt_ids is None


def test_poses_and_system_error_offset_by_hand(dair):
    for frame in load_dair_v2x(dair):  # offset from data_info (pair 0), from the calib (pair 1)
        v, i = frame.agents["vehicle"], frame.agents["infrastructure"]
        assert np.allclose(v.T_global_from_agent[:3, 3], [100, 201, 11.5])
        assert np.allclose(v.T_global_from_agent[:3, :3], rz(90))
        assert np.allclose(i.T_global_from_agent[:3, 3], [111.5, 228, 6])  # offset added
        assert np.allclose(i.T_global_from_agent[:3, :3], rz(180))
        pairs = {(e.agent_id, c.agent_id): T for e, c, T in agent_pairs(frame)}
        # vehicle <- infrastructure: rotation 90 deg, translation R(-90) (11.5, 27) = (27, -11.5)
        assert np.allclose(pairs["vehicle", "infrastructure"], se2_matrix(27, -11.5, np.pi / 2),
                           atol=1e-9)
        # and the car seen from the infrastructure lands on the vehicle's view of it
        moved = transform_boxes(pairs["vehicle", "infrastructure"], i.gt_boxes[:1])
        assert np.allclose(moved[0, :2], v.gt_boxes[0, :2], atol=1e-9)
        assert abs(wrap_angle(moved[0, 6] - v.gt_boxes[0, 6])) < 1e-9


def test_timestamps_microseconds(dair):
    f0, f1 = load_dair_v2x(dair)
    assert f0.agents["vehicle"].timestamp_s == pytest.approx(1626155124.9817, abs=1e-6)
    assert f0.agents["infrastructure"].timestamp_s == pytest.approx(1626155124.99, abs=1e-6)
    # the pair's own field wins over the side's data_info; infra 000021 has no timestamp
    assert f1.agents["vehicle"].timestamp_s == pytest.approx(1626155125.0817, abs=1e-6)
    assert f1.agents["infrastructure"].timestamp_s is None


def test_without_side_data_info(dair):
    (dair / "vehicle-side/data_info.json").unlink()
    (dair / "infrastructure-side/data_info.json").unlink()
    f0, f1 = load_dair_v2x(dair)
    assert f0.scene == -1 and f0.agents["vehicle"].timestamp_s is None
    assert f1.agents["vehicle"].timestamp_s == pytest.approx(1626155125.0817, abs=1e-6)


def test_lidar_i2v_fallback_and_consistency_check(dair, caplog):
    truth = next(iter(load_dair_v2x(dair))).agents["infrastructure"].T_global_from_agent
    T_i2v = np.linalg.inv(np.array([[0, -1, 0, 100], [1, 0, 0, 201], [0, 0, 1, 11.5],
                                    [0, 0, 0, 1.0]])) @ truth
    write(dair, "cooperative/calib/lidar_i2v/000010.json",
          {"rotation": T_i2v[:3, :3].tolist(), "translation": T_i2v[:3, 3:].tolist()})
    with caplog.at_level(logging.WARNING, logger="freealign.datasets.dair"):
        next(iter(load_dair_v2x(dair)))
    assert caplog.text == ""  # consistent: silent
    # world calibration of the infrastructure missing: the pairwise calibration is used
    (dair / "infrastructure-side/calib/virtuallidar_to_world/000020.json").unlink()
    infra = next(iter(load_dair_v2x(dair))).agents["infrastructure"]
    assert np.allclose(infra.T_global_from_agent, truth, atol=1e-9)
    # both present but disagreeing by 0.5 m: a warning, the world calibration stays the truth
    write(dair, "infrastructure-side/calib/virtuallidar_to_world/000020.json",
          {"rotation": rz(180), "translation": [110.0, 230.5, 6.0]})
    with caplog.at_level(logging.WARNING, logger="freealign.datasets.dair"):
        infra = next(iter(load_dair_v2x(dair))).agents["infrastructure"]
    assert "lidar_i2v/000010.json disagrees" in caplog.text
    assert np.allclose(infra.T_global_from_agent[:3, 3], [111.5, 228.5, 6])


def test_dair_label_mapping():
    assert [dair_label(t) for t in ("Car", "van", " TRUCK ", "Bus")] == [CAR] * 4
    assert dair_label("Pedestrian") == PEDESTRIAN
    assert [dair_label(t) for t in ("Cyclist", "Tricyclist", "Motorcyclist", "Barrowlist")] == [
        CYCLIST] * 4
    assert [dair_label(t) for t in ("Trafficcone", "PedestrianIgnore", "Unknown_movable")] == [
        OTHER] * 3


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda r: (r / "cooperative/data_info.json").unlink(),
         r"cooperative/data_info\.json: file not found"),
        (lambda r: write(r, "cooperative/data_info.json", '[{"a": 1,}]'),
         r"cooperative/data_info\.json:1: not valid JSON"),
        (lambda r: write(r, "cooperative/data_info.json", {"a": 1}),
         r"cooperative/data_info\.json: expected a list of pairs, got dict"),
        (lambda r: write(r, "cooperative/data_info.json", [{"system_error_offset": ""}]),
         r"data_info\.json\[0\]: missing field 'vehicle_pointcloud_path'"),
        (lambda r: (r / "vehicle-side/label/lidar/000010.json").unlink(),
         r"vehicle-side/label/lidar/000010\.json: file not found"),
        (lambda r: (r / "vehicle-side/calib/lidar_to_novatel/000010.json").unlink(),
         r"vehicle-side/calib/lidar_to_novatel/000010\.json: file not found"),
        (lambda r: (r / "infrastructure-side/calib/virtuallidar_to_world/000020.json").unlink(),
         r"virtuallidar_to_world/000020\.json: file not found \(nor cooperative/calib/lidar_i2v"),
        (lambda r: write(r, "vehicle-side/calib/novatel_to_world/000010.json",
                         {"rotation": (2 * np.eye(3)).tolist(), "translation": [0, 0, 0]}),
         r"novatel_to_world/000010\.json: rotation: expected a rotation matrix"),
        (lambda r: write(r, "vehicle-side/calib/novatel_to_world/000010.json",
                         {"rotation": np.eye(3).tolist(), "translation": ["1", "x", "2"]}),
         r"novatel_to_world/000010\.json: translation: expected a number, got the string 'x'"),
        (lambda r: write(r, "vehicle-side/calib/novatel_to_world/000010.json",
                         {"rotation": np.eye(3).tolist()}),
         r"novatel_to_world/000010\.json: missing field 'translation'"),
        (lambda r: write(r, "vehicle-side/label/lidar/000010.json",
                         [obj("Car", 1, 2, 0, 4, -2, 1.5, 0)]),
         r"lidar/000010\.json: object 0: 3d_dimensions: expected sizes >= 0"),
        (lambda r: write(r, "vehicle-side/label/lidar/000010.json", [{"type": "Car"}]),
         r"lidar/000010\.json: object 0: expected 'type', '3d_dimensions'"),
        (lambda r: write(r, "vehicle-side/label/lidar/000010.json",
                         [obj("Car", 1, 2, "NaN", 4, 2, 1.5, 0)]),
         r"object 0: 3d_location\.z: expected a finite number"),
        (lambda r: write(r, "cooperative/data_info.json", [
            {"vehicle_pointcloud_path": "vehicle-side/velodyne/000010.pcd",
             "infrastructure_pointcloud_path": "infrastructure-side/velodyne/000020.pcd",
             "system_error_offset": {"delta_x": "one", "delta_y": 0}}]),
         r"data_info\.json\[0\]: system_error_offset\.delta_x: expected a number"),
    ],
)
def test_quirks_raise_clear_errors(dair, edit, match):
    edit(dair)
    with pytest.raises(ValueError, match=match):
        list(load_dair_v2x(dair))


def test_not_a_folder(tmp_path):
    with pytest.raises(ValueError, match="not a folder"):
        list(load_dair_v2x(tmp_path / "missing"))
