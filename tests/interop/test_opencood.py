"""OpenCOOD / HEAL pose correction (freealign.interop.opencood): OpenCOOD's pose algebra by
hand, a hand-computed scene, and a fixture in OPV2V's yaml layout with HEAL's noise step,
checked against the right-handed OPV2V loader."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import yaml

from freealign import AlignConfig, ReasonCode
from freealign.datasets import load_opv2v
from freealign.geometry import (
    boxes_from_corners,
    mirror_boxes,
    mirror_transform,
    se2_from_4x4,
    wrap_angle,
)
from freealign.interop.opencood import (
    correct_base_data,
    correct_lidar_poses,
    lidar_poses_from_base_data,
    transformation_matrix,
    with_corrected_poses,
    x_to_world,
)

C30, S30 = float(np.cos(np.radians(30.0))), float(np.sin(np.radians(30.0)))
EGO = [100.0, 50.0, 1.9, 0.0, 30.0, 0.0]
# the CAV 10 m ahead of the ego along the ego's x axis, turned 90 deg (CARLA: clockwise)
CAV = [100.0 + 10.0 * C30, 50.0 + 10.0 * S30, 1.9, 0.0, 120.0, 0.0]


def create_bbx(extent) -> np.ndarray:
    """``(8, 3)`` corners of a CARLA bounding box in the object's frame, OpenCOOD's order
    (``box_utils.create_bbx``): half sizes with the signs of ``boxes_to_corners_3d``."""
    e = np.asarray(extent, dtype=np.float64)
    return np.array([[1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, -1],
                     [1, -1, 1], [1, 1, 1], [-1, 1, 1], [-1, -1, 1]]) * e


def corners_in_lidar(vehicle: dict, lidar_pose) -> np.ndarray:
    """A listed vehicle's ``(8, 3)`` corners in a lidar frame as OpenCOOD's
    ``project_world_objects`` computes them: object pose ``location + center`` with its angle,
    ``x1_to_x2(object_pose, lidar_pose)`` applied to the box corners."""
    location = np.add(vehicle["location"], vehicle["center"])
    object_pose = [*location, *vehicle["angle"]]
    T = np.linalg.inv(x_to_world(lidar_pose)) @ x_to_world(object_pose)
    bbx = create_bbx(vehicle["extent"])
    return bbx @ T[:3, :3].T + T[:3, 3]


def vehicle(x, y, yaw, length=4.5, width=1.9):
    return {"location": [x, y, 0.0], "center": [0.0, 0.0, 0.75], "angle": [0.0, yaw, 0.0],
            "extent": [length / 2, width / 2, 0.75], "speed": 0.0}


PARKED = {700 + k: vehicle(x, y, yaw, length) for k, (x, y, yaw, length) in enumerate([
    (112.0, 44.0, 30.0, 4.4), (95.0, 62.0, 120.0, 4.9), (120.0, 63.0, 30.0, 3.9),
    (104.0, 71.0, -60.0, 4.6), (126.0, 50.0, 75.0, 5.1), (90.0, 45.0, 10.0, 4.2),
    (117.0, 75.0, 160.0, 4.7), (131.0, 66.0, -20.0, 4.0), (99.0, 36.0, 95.0, 4.8),
])}


def scene_corners(lidar_pose, vehicles, skip=None) -> np.ndarray:
    return np.stack([corners_in_lidar(v, lidar_pose) for k, v in vehicles.items() if k != skip])


def test_x_to_world_and_x1_to_x2_by_hand():
    assert np.allclose(x_to_world(EGO), [[C30, -S30, 0, 100], [S30, C30, 0, 50],
                                         [0, 0, 1, 1.9], [0, 0, 0, 1]])
    # the CAV's pose in the ego frame: 10 m ahead, its x axis along the ego's +y (to the right
    # in CARLA's left-handed frame)
    assert np.allclose(transformation_matrix(CAV, EGO), [[0, -1, 0, 10], [1, 0, 0, 0],
                                                         [0, 0, 1, 0], [0, 0, 0, 1]], atol=1e-9)
    # a point 5 m ahead of the CAV is 10 m ahead of the ego and 5 m to its right
    assert np.allclose(transformation_matrix(CAV, EGO) @ [5, 0, 0, 1], [10, 5, 0, 1])
    # pitch raises the nose: the local x axis points up; rotations stay proper
    pitched = x_to_world([0, 0, 0, 0, 0, 90])
    assert np.allclose(pitched[:3, 0], [0, 0, 1], atol=1e-12)
    R = x_to_world([1, 2, 3, 7.0, -40.0, 12.0])[:3, :3]
    assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="^lidar_pose: expected 6 numbers"):
        x_to_world([1, 2, 3])


def test_hand_computed_scene_corrects_the_cav_to_its_true_pose():
    vehicles = {**PARKED, "ego": vehicle(*EGO[:2], EGO[4]), "cav": vehicle(*CAV[:2], CAV[4])}
    corners = {"ego": scene_corners(EGO, vehicles, skip="ego"),
               "cav": scene_corners(CAV, vehicles, skip="cav")}
    noisy = np.add(CAV, [1.5, -2.0, 0.3, 0.5, 4.0, -0.4])
    correction = correct_lidar_poses({"ego": EGO, "cav": noisy}, corners, "ego")
    assert correction.rejected == {} and correction.corrected == ["cav"]
    got = correction.lidar_poses["cav"]
    assert np.allclose(got[[0, 1]], CAV[:2], atol=1e-6)
    assert got[4] == pytest.approx(120.0, abs=1e-6)
    assert np.array_equal(got[[2, 3, 5]], noisy[[2, 3, 5]])  # z, roll, pitch kept
    assert np.array_equal(correction.lidar_poses["ego"], EGO)
    result = correction.results["cav"]
    assert result.left_handed and np.allclose(result.transform, [[0, -1, 10], [1, 0, 0],
                                                                 [0, 0, 1]], atol=1e-6)
    assert result.prior_check.verdict == "consistent"  # 2.5 m, 4 deg off
    # OpenCOOD's matrix from the corrected poses: planar part exact; the noisy roll and pitch
    # that the corrected pose keeps tilt it slightly
    T = correction.transformation_matrix("cav")
    assert np.allclose(se2_from_4x4(T), [[0, -1, 10], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    with pytest.raises(ValueError, match="^cav_id: "):
        correction.transformation_matrix("nobody")


def test_noisy_detections_land_within_the_noise():
    rng = np.random.default_rng(3)
    vehicles = {**PARKED, "ego": vehicle(*EGO[:2], EGO[4]), "cav": vehicle(*CAV[:2], CAV[4])}
    corners = {}
    for cav, pose in (("ego", EGO), ("cav", CAV)):
        c = scene_corners(pose, vehicles, skip=cav)
        corners[cav] = c + np.concatenate([rng.normal(0, 0.1, (len(c), 1, 2)),
                                           np.zeros((len(c), 1, 1))], axis=2)
    noisy = np.add(CAV, [-3.0, 2.0, 0.0, 0.0, -6.0, 0.0])
    got = correct_lidar_poses({"ego": EGO, "cav": noisy}, corners, "ego").lidar_poses["cav"]
    assert np.hypot(*(got[:2] - CAV[:2])) < 0.2
    assert abs(wrap_angle(np.radians(got[4] - CAV[4]))) < np.radians(0.5)


# ---------------------------------------------------------------- OPV2V / HEAL layout fixture

SCENARIO = "2021_08_22_21_41_24"
LIDARS = {"641": EGO, "650": CAV, "662": [400.0, -300.0, 1.9, 0.0, -45.0, 0.0]}
FAR = {800 + k: vehicle(400.0 + dx, -300.0 + dy, yaw) for k, (dx, dy, yaw) in enumerate(
    [(8.0, 3.0, 0.0), (-6.0, 9.0, 90.0), (12.0, -7.0, 45.0), (-10.0, -4.0, 170.0)])}


def opv2v_yaml(cav: str) -> str:
    """One CAV's ``000068.yaml`` as OPV2V writes it (the fields the correction and the loader
    read, and a few they do not): ``lidar_pose``, ``true_ego_pos`` (the vehicle, 1.9 m below
    the lidar), ``ego_speed``, and the vehicles it sees, itself included."""
    lidar = LIDARS[cav]
    own = {int(c): vehicle(*LIDARS[c][:2], LIDARS[c][4]) for c in LIDARS}
    seen = FAR if cav == "662" else PARKED
    record = {"lidar_pose": list(lidar), "true_ego_pos": [*lidar[:2], 0.0, *lidar[3:]],
              "ego_speed": 11.3,
              "vehicles": {**seen, **{k: v for k, v in own.items()  # itself, the CAVs near it
                                      if str(k) == cav or "662" not in (cav, str(k))}}}
    return yaml.safe_dump(record)


def base_data_dict(rng) -> tuple[dict, dict]:
    """OpenCOOD's ``base_data_dict`` for the fixture, after HEAL's ``add_noise_data_dict``
    (``lidar_pose_clean`` kept, x, y and yaw of every CAV but the ego perturbed), and the
    detected corners of each CAV in its own (clean) lidar frame, itself excluded."""
    data, corners = {}, {}
    for cav in LIDARS:
        params = yaml.safe_load(opv2v_yaml(cav))
        params["lidar_pose_clean"] = copy.deepcopy(params["lidar_pose"])
        if cav != "641":
            noise = np.zeros(6)
            noise[[0, 1, 4]] = rng.normal(0.0, [2.0, 2.0, 3.0])
            params["lidar_pose"] = list(np.add(params["lidar_pose"], noise))
        data[cav] = {"ego": cav == "641", "params": params, "lidar_np": object()}
        corners[cav] = np.stack([corners_in_lidar(v, params["lidar_pose_clean"])
                                 for k, v in params["vehicles"].items() if str(k) != cav])
    return data, corners


def test_opv2v_layout_scene_is_corrected_and_the_far_cav_rejected():
    data, corners = base_data_dict(np.random.default_rng(9))
    before = copy.deepcopy({c: e["params"] for c, e in data.items()})
    corrected, correction = correct_base_data(data, corners)
    assert correction.ego_id == "641" and correction.corrected == ["650"]
    assert correction.rejected == {"662": correction.results["662"].reason_code}
    assert correction.rejected["662"] is not ReasonCode.OK
    clean = data["650"]["params"]["lidar_pose_clean"]
    got = corrected["650"]["params"]["lidar_pose"]
    assert np.allclose(np.array(got)[[0, 1, 4]], np.array(clean)[[0, 1, 4]], atol=1e-6)
    assert corrected["641"]["params"]["lidar_pose"] == EGO
    assert corrected["662"]["params"]["lidar_pose"] == data["662"]["params"]["lidar_pose"]
    # the input is untouched; the copies share everything but params
    assert {c: e["params"] for c, e in data.items()} == before
    assert corrected["650"]["lidar_np"] is data["650"]["lidar_np"]
    assert corrected["650"]["params"]["true_ego_pos"] == data["650"]["params"]["true_ego_pos"]
    # OpenCOOD's transformation_matrix from the corrected poses is the clean one
    clean_T = transformation_matrix(clean, EGO)
    assert np.allclose(correction.transformation_matrix("650"), clean_T, atol=1e-6)


def test_the_left_handed_correction_agrees_with_the_right_handed_opv2v_loader(tmp_path):
    data, corners = base_data_dict(np.random.default_rng(9))
    for cav in LIDARS:
        path = tmp_path / "test" / SCENARIO / cav / "000068.yaml"
        path.parent.mkdir(parents=True)
        path.write_text(opv2v_yaml(cav))
    frame = next(load_opv2v(tmp_path))
    correction = correct_base_data(data, corners)[1]
    for cav in LIDARS:
        # the same vehicles: the loader's right-handed boxes are the mirrored corner boxes
        mine, loaded = mirror_boxes(boxes_from_corners(corners[cav])), frame.agents[cav].boxes
        assert np.allclose(mine[:, :6], loaded[:, :6], atol=1e-9)
        assert np.allclose(wrap_angle(mine[:, 6] - loaded[:, 6]), 0.0, atol=1e-9)
    T_world_from = {c: a.T_global_from_agent for c, a in frame.agents.items()}
    loader_T = np.linalg.inv(T_world_from["641"]) @ T_world_from["650"]
    assert np.allclose(mirror_transform(correction.transformation_matrix("650")), loader_T,
                       atol=1e-6)
    assert np.allclose(correction.results["650"].transform,
                       mirror_transform(loader_T)[[0, 1, 3]][:, [0, 1, 3]], atol=1e-6)


def test_bad_scenes_raise_naming_what_is_wrong():
    data, corners = base_data_dict(np.random.default_rng(1))
    with pytest.raises(ValueError, match=r"^corners: no entry for CAVs \['662'\]"):
        correct_base_data(data, {k: v for k, v in corners.items() if k != "662"})
    two_egos = {**data, "650": {**data["650"], "ego": True}}
    with pytest.raises(ValueError, match="exactly one CAV with 'ego': True"):
        lidar_poses_from_base_data(two_egos)
    with pytest.raises(ValueError, match=r"^base_data_dict\['641'\]: expected a mapping"):
        lidar_poses_from_base_data({"641": {"ego": True}})
    poses, ego = lidar_poses_from_base_data(data)
    with pytest.raises(ValueError, match="^ego_id: "):
        correct_lidar_poses(poses, corners, "999")
    with pytest.raises(ValueError, match=r"^lidar_poses\['650'\]: expected 6 numbers"):
        correct_lidar_poses({**poses, "650": [1.0, 2.0]}, corners, ego)
    with pytest.raises(ValueError, match=r"^CAV '650' \(ego '641'\): collab_boxes: "):
        correct_lidar_poses(poses, {**corners, "650": np.zeros((3, 8, 2))}, ego)
    correction = correct_lidar_poses(poses, corners, ego,
                                     config=AlignConfig(centre_noise_m=0.2))
    with pytest.raises(ValueError, match="^correction: has no pose for CAV 'x'"):
        with_corrected_poses({**data, "x": data["650"]}, correction)
    # a CAV that detected nothing is rejected, not an error
    empty = correct_lidar_poses(poses, {**corners, "650": np.zeros((0, 8, 3))}, ego)
    assert empty.rejected["650"] is ReasonCode.TOO_FEW_BOXES
    assert np.array_equal(empty.lidar_poses["650"], poses["650"])
