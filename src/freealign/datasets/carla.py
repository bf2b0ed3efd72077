"""CARLA's left-handed world to the right-handed frames of docs/design.md section 2.

CARLA (Unreal Engine) uses a left-handed frame: x forward, **y right**, z up; angles in degrees,
``yaw`` turning +x towards +y (clockwise seen from above), ``pitch`` raising the nose, ``roll``
about x. A pose ``[x, y, z, roll, yaw, pitch]`` (OPV2V's order) gives the matrix of CARLA's
``Transform.get_matrix()`` (OpenCOOD ``x_to_world``), which maps the actor's local left-handed
coordinates into the left-handed world.

Mirroring y, ``S = diag(1, -1, 1)``, turns both the world and every local frame into right-handed
frames with x forward, y left, z up: a point ``p`` becomes ``S p`` and a transform ``M`` becomes
``S M S`` (still a proper rigid transform, since ``det(S)^2 = 1``). For a level pose this is
``(x, -y, z)`` and ``yaw -> -yaw``; with roll and pitch the same conjugation stays exact, for
agent poses and object boxes alike, so relative poses computed in either convention agree
(``S A S @ S B S = S (A B) S``).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._validation import as_finite_array

__all__ = ["MIRROR_Y", "carla_box_in_frame", "carla_pose_matrix", "carla_pose_matrix_left",
           "left_to_right_handed"]

MIRROR_Y = np.diag([1.0, -1.0, 1.0, 1.0])
"""``(4, 4)`` ``S``: flips y, between CARLA's left-handed frames and right-handed ones."""


def carla_pose_matrix_left(pose: ArrayLike) -> NDArray[np.float64]:
    """``(4, 4)`` left-handed CARLA matrix of ``pose`` = ``[x, y, z, roll, yaw, pitch]`` (m, deg),
    mapping the actor's local CARLA coordinates into CARLA's world (``Transform.get_matrix``)."""
    p = as_finite_array(pose, "pose")
    if p.shape != (6,):
        raise ValueError(f"pose: expected 6 values [x, y, z, roll, yaw, pitch], got {p.shape}")
    x, y, z = p[:3]
    roll, yaw, pitch = np.radians(p[3:])
    cr, sr = np.cos(roll), np.sin(roll)
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    return np.array([
        [cp * cy, cy * sp * sr - sy * cr, -cy * sp * cr - sy * sr, x],
        [sy * cp, sy * sp * sr + cy * cr, -sy * sp * cr + cy * sr, y],
        [sp, -cp * sr, cp * cr, z],
        [0.0, 0.0, 0.0, 1.0],
    ])


def left_to_right_handed(T_left: ArrayLike) -> NDArray[np.float64]:
    """``S @ T @ S``: a ``(4, 4)`` transform between left-handed frames, expressed between the
    matching right-handed frames (its own inverse: applying it twice gives ``T`` back)."""
    T = as_finite_array(T_left, "transform")
    if T.shape != (4, 4):
        raise ValueError(f"transform: expected shape (4, 4), got {T.shape}")
    return MIRROR_Y @ T @ MIRROR_Y


def carla_pose_matrix(pose: ArrayLike) -> NDArray[np.float64]:
    """Right-handed ``(4, 4)`` ``T_world_from_local`` of a CARLA pose
    ``[x, y, z, roll, yaw, pitch]`` (m, deg). A level pose gives translation ``(x, -y, z)`` and
    yaw ``-yaw``."""
    return left_to_right_handed(carla_pose_matrix_left(pose))


def carla_box_in_frame(T_frame_from_world: NDArray[np.float64], location: ArrayLike,
                       center: ArrayLike, extent: ArrayLike, angle: ArrayLike
                       ) -> NDArray[np.float64]:
    """One CARLA object as a ``(7,)`` box ``[x, y, z, l, w, h, yaw]`` in a right-handed frame.

    Args:
        T_frame_from_world: ``(4, 4)`` right-handed, e.g. ``inv(carla_pose_matrix(lidar_pose))``.
        location: ``(3,)`` CARLA world position of the actor (m).
        center: ``(3,)`` offset added to ``location`` to reach the box centre, in CARLA world
            axes as OpenCOOD adds it (m).
        extent: ``(3,)`` half length, half width, half height (m).
        angle: ``(3,)`` ``[roll, yaw, pitch]`` of the actor (deg).

    The yaw is that of the box's x axis projected onto the frame's ground plane (radians,
    counter-clockwise from +x, wrapped to ``[-pi, pi)``); sizes are twice the extents.
    """
    loc = as_finite_array(location, "location")
    off = as_finite_array(center, "center")
    ext = as_finite_array(extent, "extent")
    ang = as_finite_array(angle, "angle")
    T_world_from_box = carla_pose_matrix(np.concatenate([loc + off, ang]))
    T = T_frame_from_world @ T_world_from_box
    yaw = np.arctan2(T[1, 0], T[0, 0])
    yaw = (yaw + np.pi) % (2.0 * np.pi) - np.pi
    return np.array([T[0, 3], T[1, 3], T[2, 3], *(2.0 * ext), yaw])

