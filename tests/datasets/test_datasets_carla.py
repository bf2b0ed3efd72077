"""CARLA left-handed -> right-handed conversion (freealign.datasets.carla), against poses and
boxes computed by hand."""

from __future__ import annotations

import numpy as np
import pytest

from freealign.datasets._parse import rigid_inverse
from freealign.datasets.carla import (
    MIRROR_Y,
    carla_box_in_frame,
    carla_pose_matrix,
    carla_pose_matrix_left,
    left_to_right_handed,
)

COS30, SIN30 = np.cos(np.radians(30)), np.sin(np.radians(30))


def rz(deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_level_pose_by_hand():
    # CARLA (10, 5, 0), yaw 30 deg (turning +x towards CARLA's +y, i.e. to the right)
    T = carla_pose_matrix([10, 5, 0, 0, 30, 0])
    assert np.allclose(T[:3, 3], [10, -5, 0])  # y -> -y
    assert np.allclose(T[:3, :3], rz(-30))  # yaw -> -yaw, counter-clockwise from +x
    assert np.allclose(T[3], [0, 0, 0, 1])


def test_object_in_cav_frame_by_hand():
    """A CAV at CARLA (10, 5, 0) yaw 30 deg sees a car at CARLA (20, 10) yaw 60 deg.

    Left-handed: offset (10, 5) turned by -30 deg = (10 cos30 + 5 sin30, -10 sin30 + 5 cos30)
    = (11.160, -0.670), i.e. 0.670 m to the CAV's left (CARLA y points right). Right-handed
    (y left): (11.160, +0.670); the car turns 30 deg further right: yaw -30 deg.
    """
    T_lidar_from_world = rigid_inverse(carla_pose_matrix([10, 5, 0, 0, 30, 0]))
    box = carla_box_in_frame(T_lidar_from_world, location=[20, 10, 0], center=[0, 0, 0.7],
                             extent=[2.25, 1.0, 0.75], angle=[0, 60, 0])
    x = 10 * COS30 + 5 * SIN30
    y = -(-10 * SIN30 + 5 * COS30)
    assert x == pytest.approx(11.160254, abs=1e-6) and y == pytest.approx(0.669873, abs=1e-6)
    assert np.allclose(box, [x, y, 0.7, 4.5, 2.0, 1.5, np.radians(-30)], atol=1e-12)


def test_centre_offset_is_added_in_world_axes():
    # OpenCOOD adds `center` to `location` before rotating. Seen from above with CARLA's x east,
    # y points south; a CAV at the origin with yaw 90 faces south, so an offset of CARLA +x
    # (east) lies 1 m to its left: right-handed y = +1 (an offset in the box's own axes would
    # put it 1 m ahead instead)
    T = rigid_inverse(carla_pose_matrix([0, 0, 0, 0, 90, 0]))
    box = carla_box_in_frame(T, [0, 0, 0], [1, 0, 0], [1, 1, 1], [0, 90, 0])
    assert np.allclose(box[:3], [0, 1, 0], atol=1e-12)
    assert box[6] == pytest.approx(0.0, abs=1e-12)


def test_pitch_and_roll_keep_their_physical_meaning():
    # CARLA pitch +90: the nose points up, in both conventions
    T = carla_pose_matrix([0, 0, 0, 0, 0, 90])
    assert np.allclose(T[:3, 0], [0, 0, 1], atol=1e-12)
    # CARLA roll +90 about x: CARLA's right axis (+y) points down
    left = carla_pose_matrix_left([0, 0, 0, 90, 0, 0])
    assert np.allclose(left[:3, 1], [0, 0, -1], atol=1e-12)
    # ... so in the right-handed frame the left axis (+y) points up
    T = carla_pose_matrix([0, 0, 0, 90, 0, 0])
    assert np.allclose(T[:3, 1], [0, 0, 1], atol=1e-12)


def test_conjugation_round_trip_and_consistency(rng):
    poses = np.column_stack([rng.uniform(-200, 200, (20, 3)), rng.uniform(-180, 180, (20, 3))])
    for a, b in zip(poses[:10], poses[10:], strict=True):
        La, Lb = carla_pose_matrix_left(a), carla_pose_matrix_left(b)
        Ra, Rb = carla_pose_matrix(a), carla_pose_matrix(b)
        for R in (Ra, Rb):  # proper rigid transforms
            assert np.allclose(R[:3, :3].T @ R[:3, :3], np.eye(3), atol=1e-12)
            assert np.linalg.det(R[:3, :3]) == pytest.approx(1.0)
        assert np.allclose(left_to_right_handed(left_to_right_handed(La)), La)  # involution
        # relative poses agree: convert(inv(La) Lb) == inv(Ra) Rb
        assert np.allclose(left_to_right_handed(np.linalg.inv(La) @ Lb),
                           rigid_inverse(Ra) @ Rb, atol=1e-9)
        # a point: right-handed world of the mirrored local point = mirrored left world point
        q = rng.normal(size=3)
        p_left = La[:3, :3] @ q + La[:3, 3]
        p_right = Ra[:3, :3] @ (MIRROR_Y[:3, :3] @ q) + Ra[:3, 3]
        assert np.allclose(p_right, MIRROR_Y[:3, :3] @ p_left, atol=1e-9)


def test_bad_pose_shape():
    with pytest.raises(ValueError, match=r"expected 6 values \[x, y, z, roll, yaw, pitch\]"):
        carla_pose_matrix([1, 2, 3, 4, 5])
    with pytest.raises(ValueError, match="expected finite"):
        carla_pose_matrix([1, 2, 3, 4, 5, np.nan])
