"""OPV2V / V2XSet loader (freealign.datasets.opv2v) on small fixtures written to the OpenCOOD
layout ``split/scenario/cav_id/frame.yaml``, with poses and boxes computed by hand."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import yaml

import freealign
from freealign.datasets import agent_pairs, load_opv2v
from freealign.datasets.labels import CAR
from freealign.geometry import se2_matrix, transform_boxes, wrap_angle

SCENARIO = "2021_08_16_22_26_54"
COS30, SIN30 = np.cos(np.radians(30)), np.sin(np.radians(30))

# CARLA world (left-handed, degrees). CAV 641 at (10, 5) yaw 30, CAV 650 at (30, 5) yaw -90.
LIDAR_641 = [10.0, 5.0, 1.9, 0.0, 30.0, 0.0]
LIDAR_650 = [30.0, 5.0, 1.9, 0.0, -90.0, 0.0]
CAR_EXTENT = [2.25, 1.0, 0.75]


def vehicle(x, y, yaw, z=0.0):
    return {"angle": [0.0, yaw, 0.0], "center": [0.0, 0.0, 0.75], "extent": CAR_EXTENT,
            "location": [x, y, z], "speed": 0.0}


# object 700 at CARLA (20, 10) yaw 60; more parked cars so that align() has a pattern to match
OBJECTS = {700: vehicle(20, 10, 60), 701: vehicle(18, -6, 0), 702: vehicle(26, 16, 90),
           703: vehicle(35, -3, 180), 704: vehicle(14, 20, 45), 705: vehicle(40, 12, -30),
           706: vehicle(22, 28, 10)}


def cav_record(lidar, others, **extra):
    record = {"lidar_pose": lidar, "ego_speed": 12.5, "vehicles": dict(others)}
    record.update(extra)
    return record


def write_yaml(path: Path, record) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(record if isinstance(record, str) else yaml.safe_dump(record))
    return path


@pytest.fixture
def opv2v(tmp_path) -> Path:
    """train/<scenario>/{641, 650}/{000068, 000070}.yaml; each CAV lists itself (to be dropped),
    the other CAV and the parked cars; 650 moves 1 m along CARLA -y between the frames."""
    scenario = tmp_path / "train" / SCENARIO
    write_yaml(scenario / "data_protocol.yaml", {"world": {"fixed_delta_seconds": 0.05}})
    for stem, dy in (("000068", 0.0), ("000070", -1.0)):
        lidar_650 = [LIDAR_650[0], LIDAR_650[1] + dy, *LIDAR_650[2:]]
        cav_641 = {641: vehicle(10, 5, 30), 650: vehicle(30, 5 + dy, -90)}
        write_yaml(scenario / "641" / f"{stem}.yaml", cav_record(
            LIDAR_641, {**cav_641, **OBJECTS},
            true_ego_pos=[10.0, 5.0, 0.0, 0.0, 30.0, 0.0],
            predicted_ego_pos=[11.0, 5.0, 0.0, 0.0, -328.0, 0.0]))  # -328 = 32 deg
        write_yaml(scenario / "650" / f"{stem}.yaml",
                   cav_record(lidar_650, {**cav_641, **OBJECTS}))
        (scenario / "641" / f"{stem}.pcd").write_text("not read")
    write_yaml(scenario / "641" / "000068_additional.yaml", "not: [a frame")
    return tmp_path


def test_frames_agents_times(opv2v):
    frames = list(load_opv2v(opv2v, "train"))
    assert [(f.scene, f.frame) for f in frames] == [(0, 68), (0, 70)]
    assert [f.name for f in frames] == [f"train/{SCENARIO}/000068", f"train/{SCENARIO}/000070"]
    # frame numbers count CARLA steps of 0.05 s: 68 -> 3.40 s, 70 -> 3.50 s (10 Hz)
    assert [f.time_s for f in frames] == pytest.approx([3.4, 3.5])
    for f in frames:
        assert list(f.agents) == ["641", "650"]
        for a in f.agents.values():
            assert a.timestamp_s == f.time_s
    # the same frames from the dataset root (all splits), the split or the scenario folder
    for root, split in ((opv2v, None), (opv2v / "train", None), (opv2v / "train" / SCENARIO,
                                                                 None)):
        assert [f.frame for f in load_opv2v(root, split)] == [68, 70]


def test_boxes_in_cav_frame_by_hand(opv2v):
    a641 = next(iter(load_opv2v(opv2v, "train"))).agents["641"]
    ids = a641.gt_ids.tolist()
    assert 641 not in ids and 650 in ids and 700 in ids  # itself excluded, the other CAV kept
    assert len(ids) == len(a641.boxes) == len(OBJECTS) + 1
    assert a641.boxes.dtype == np.float64 and a641.boxes.shape[1] == 7
    assert np.array_equal(a641.boxes, a641.gt_boxes)
    assert a641.labels.tolist() == [CAR] * len(ids) and a641.scores.tolist() == [1.0] * len(ids)
    # object 700 at CARLA (20, 10) yaw 60 from the lidar at CARLA (10, 5, 1.9) yaw 30:
    # right-handed (10 cos30 + 5 sin30, -(-10 sin30 + 5 cos30)) = (11.160, 0.670), yaw -30 deg
    box = a641.boxes[ids.index(700)]
    expected = [10 * COS30 + 5 * SIN30, 10 * SIN30 - 5 * COS30, 0.75 - 1.9, 4.5, 2.0, 1.5,
                np.radians(-30)]
    assert np.allclose(box, expected, atol=1e-9)
    # the lidar pose itself: right-handed (10, -5, 1.9), yaw -30 deg
    T = a641.T_global_from_agent
    assert np.allclose(T[:3, 3], [10, -5, 1.9])
    assert np.arctan2(T[1, 0], T[0, 0]) == pytest.approx(np.radians(-30))


def test_true_relative_pose_by_hand_and_consistent_with_boxes(opv2v):
    frame = next(iter(load_opv2v(opv2v, "train")))
    pairs = {(e.agent_id, c.agent_id): (e, c, T) for e, c, T in agent_pairs(frame)}
    # 641 right-handed at (10, -5) yaw -30; 650 at (30, -5) yaw +90:
    # translation R(+30 deg) (20, 0) = (20 cos30, 20 sin30), rotation 90 - (-30) = 120 deg
    ego, collab, T = pairs["641", "650"]
    assert np.allclose(T, se2_matrix(20 * COS30, 20 * SIN30, np.radians(120)), atol=1e-9)
    # the same object, seen by both CAVs, lands on itself under the true pose
    for ego, collab, T in pairs.values():
        common = sorted(set(ego.gt_ids.tolist()) & set(collab.gt_ids.tolist()))
        assert len(common) == len(OBJECTS)
        i = [ego.gt_ids.tolist().index(k) for k in common]
        j = [collab.gt_ids.tolist().index(k) for k in common]
        moved = transform_boxes(T, collab.gt_boxes[j])
        assert np.allclose(moved[:, :2], ego.gt_boxes[i, :2], atol=1e-9)
        assert np.allclose(wrap_angle(moved[:, 6] - ego.gt_boxes[i, 6]), 0.0, atol=1e-9)


def test_align_recovers_the_true_pose_on_the_fixture(opv2v):
    frame = list(load_opv2v(opv2v, "train"))[1]
    ego, collab, T = next(agent_pairs(frame))
    res = freealign.align(ego.boxes, collab.boxes, ego_labels=ego.labels,
                          collab_labels=collab.labels)
    assert res.success, res.reason
    assert np.allclose(res.transform, T, atol=1e-3)


def test_gnss_pose_from_predicted_ego_pos(opv2v):
    frame = next(iter(load_opv2v(opv2v, "train")))
    a641, a650 = frame.agents["641"], frame.agents["650"]
    assert a650.gnss_T_global_from_agent is None and a650.gnss_pose is None  # no ego poses
    # GNSS put the vehicle 1 m further along CARLA x and turned 2 deg (-328 = 32 deg); the
    # lidar sits above the vehicle's origin, so its GNSS pose is (11, -5, 1.9) yaw -32 deg
    G = a641.gnss_T_global_from_agent
    assert np.allclose(G[:3, 3], [11, -5, 1.9], atol=1e-9)
    assert np.allclose(a641.gnss_pose, se2_matrix(11, -5, np.radians(-32)), atol=1e-9)


def test_step_from_data_protocol_and_override(opv2v):
    protocol = opv2v / "train" / SCENARIO / "data_protocol.yaml"
    write_yaml(protocol, {"world": {"fixed_delta_seconds": 0.1, "sync_mode": True}})
    assert [f.time_s for f in load_opv2v(opv2v)] == pytest.approx([6.8, 7.0])
    assert [f.time_s for f in load_opv2v(opv2v, step_s=0.5)] == pytest.approx([34.0, 35.0])
    protocol.unlink()  # no protocol: the OPV2V step of 0.05 s
    assert [f.time_s for f in load_opv2v(opv2v)] == pytest.approx([3.4, 3.5])


def test_unreadable_protocol_warns_and_uses_default(opv2v, caplog):
    write_yaml(opv2v / "train" / SCENARIO / "data_protocol.yaml",
               "world: !!python/object:opencda.Config {}\n")
    with caplog.at_level(logging.WARNING, logger="freealign.datasets.opv2v"):
        frames = list(load_opv2v(opv2v))
    assert [f.time_s for f in frames] == pytest.approx([3.4, 3.5])
    assert "data_protocol.yaml" in caplog.text and "0.05" in caplog.text


NUMPY_SCALAR = """!!python/object/apply:numpy.core.multiarray.scalar
- !!python/object/apply:numpy.dtype
  args: [f8, false, true]
  state: !!python/tuple [3, <, null, null, null, -1, -1, 0]
- !!binary |
  AAAAAAAAJEA="""  # float64 10.0, as yaml.dump wrote numpy scalars with numpy 1.x


def test_yaml_quirks_numpy_scalars_tuples_exponents(tmp_path):
    text = f"""lidar_pose:
- {NUMPY_SCALAR.replace(chr(10), chr(10) + '  ')}
- 5.0
- 1.9
- 0
- 30
- 0
ego_speed: {yaml.dump(np.float32(3.5)).strip().replace(chr(10), chr(10) + '  ')}
vehicles:
  700:
    angle: !!python/tuple [0, 60, 0]
    center: [0, 0, 7.5e-01]
    extent: [2.25, 1.0, 75e-2]
    location: [20, 10, 0]
"""
    write_yaml(tmp_path / "s" / "641" / "000068.yaml", text)
    agent = next(iter(load_opv2v(tmp_path / "s"))).agents["641"]
    expected = [10 * COS30 + 5 * SIN30, 10 * SIN30 - 5 * COS30, 0.75 - 1.9, 4.5, 2.0, 1.5,
                np.radians(-30)]
    assert np.allclose(agent.boxes[0], expected, atol=1e-9)


def test_v2xset_roadside_unit(tmp_path):
    scenario = tmp_path / "test" / SCENARIO
    write_yaml(scenario / "-1" / "000100.yaml", cav_record([0, 0, 5.0, 0, 0, 0], OBJECTS))
    write_yaml(scenario / "641" / "000100.yaml", cav_record(LIDAR_641, OBJECTS))
    write_yaml(scenario / "641" / "000102.yaml", cav_record(LIDAR_641, OBJECTS))
    frames = list(load_opv2v(tmp_path))
    assert [sorted(f.agents) for f in frames] == [["-1", "641"], ["641"]]
    rsu = frames[0].agents["-1"]
    assert rsu.gnss_T_global_from_agent is None and len(rsu.boxes) == len(OBJECTS)
    assert np.allclose(rsu.T_global_from_agent[:3, 3], [0, 0, 5])
    assert frames[0].name == f"test/{SCENARIO}/000100"


@pytest.mark.parametrize(
    ("record", "match"),
    [
        ({"vehicles": {}}, r"641/000068\.yaml: missing field 'lidar_pose'"),
        ({"lidar_pose": [1, 2, 3, 4, 5]}, r"641/000068\.yaml: lidar_pose .*expected shape \(6,\)"),
        ({"lidar_pose": [1, 2, 3, 4, 5, "north"]}, r"lidar_pose .*got the string 'north'"),
        (cav_record(LIDAR_641, {7: {**vehicle(1, 2, 0), "extent": [2, -1, 1]}}),
         r"vehicles\[7\]: extent: expected positive half sizes"),
        (cav_record(LIDAR_641, {7: {"location": [1, 2, 0]}}), r"vehicles\[7\]: missing field"),
        (cav_record(LIDAR_641, {7: [1, 2, 3]}), r"vehicles\[7\]: expected a mapping"),
        ({"lidar_pose": LIDAR_641, "vehicles": [1, 2]}, r"vehicles: expected a mapping"),
        ("- just\n- a list\n", r"000068\.yaml: expected a YAML mapping"),
        ("lidar_pose: [1, 2\nvehicles: {}\n", r"000068\.yaml:2: not readable YAML"),
        ("lidar_pose: !!python/object/apply:os.getcwd []\n",
         r"000068\.yaml:1: .*refusing the Python-specific tag !!python/object/apply:os\.getcwd"),
    ],
)
def test_malformed_files_name_the_file(tmp_path, record, match):
    write_yaml(tmp_path / "train" / SCENARIO / "641" / "000068.yaml", record)
    with pytest.raises(ValueError, match=match) as info:
        list(load_opv2v(tmp_path, "train"))
    assert f"train/{SCENARIO}/641/000068.yaml" in str(info.value)


def test_missing_folders(tmp_path):
    with pytest.raises(ValueError, match="not a folder"):
        list(load_opv2v(tmp_path, "validate"))
    (tmp_path / "train" / SCENARIO / "641").mkdir(parents=True)
    with pytest.raises(ValueError, match="no OPV2V frame files"):
        list(load_opv2v(tmp_path))
    with pytest.raises(ValueError, match="step_s"):
        list(load_opv2v(tmp_path, step_s=0.0))
