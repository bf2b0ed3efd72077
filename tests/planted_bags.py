"""Small ROS 2 bags written with rosbags for the stream tests: a planted link.

The world holds 14 parked cars. The ego drives along +x at 5 m/s from the origin; the
collaborator stands at (32, 9) facing -80 deg. Both publish ``Detection3DArray`` at 10 Hz (the
collaborator 10 ms after the ego) with every car within 70 m, centres perturbed by 3 cm, and
``nav_msgs/Odometry`` at 20 Hz. The truth at an ego stamp t is
``T_ego_from_collab(t) = inv(T_world_from_ego(t)) @ T_world_from_collab``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from freealign.evaluation.planted import make_layout
from freealign.geometry import se2_inverse, se2_matrix, transform_boxes
from freealign.streams.rosbag import (
    DETECTIONS_TYPE,
    ODOMETRY_TYPE,
    detection_array_message,
    make_typestore,
    odometry_message,
)

START_S = 1_700_000_000.0
N_FRAMES = 8
PERIOD_S = 0.1
COLLAB_DELAY_S = 0.01
SPEED_MPS = 5.0
T_WORLD_FROM_COLLAB = se2_matrix(32.0, 9.0, np.radians(-80.0))
RANGE_M = 70.0


def world() -> np.ndarray:
    boxes = make_layout(14, 5, extent_m=60.0)
    boxes[:, 0] += 15.0
    return boxes


def T_world_from_ego(t_s: float) -> np.ndarray:
    return se2_matrix(SPEED_MPS * (t_s - START_S), 0.0, 0.0)


def truth(t_s: float) -> np.ndarray:
    return se2_inverse(T_world_from_ego(t_s)) @ T_WORLD_FROM_COLLAB


def _seen(T_world_from_agent: np.ndarray, boxes: np.ndarray, rng) -> np.ndarray:
    local = transform_boxes(se2_inverse(T_world_from_agent), boxes)
    local = local[np.linalg.norm(local[:, :2], axis=1) <= RANGE_M]
    local[:, :2] += rng.normal(0.0, 0.03, size=(len(local), 2))
    return local[rng.permutation(len(local))]


def write_link_bag(path: Path, *, odometry: bool = True, msgdef: str | None = None) -> Path:
    """The planted link as a rosbag2 folder at ``path``: topics ``/ego/detections``,
    ``/collab/detections`` and (``odometry``) ``/ego/odom``, ``/collab/odom``. ``msgdef``
    replaces the stored definition of the ego detections (to plant another layout)."""
    from rosbags.rosbag2 import Writer

    store = make_typestore()
    rng = np.random.default_rng(11)
    boxes = world()
    with Writer(path, version=8) as writer:
        extra = {"msgdef": msgdef, "rihs01": "RIHS01_" + "0" * 64} if msgdef is not None else {}
        ego = writer.add_connection("/ego/detections", DETECTIONS_TYPE, typestore=store,
                                    **extra)
        collab = writer.add_connection("/collab/detections", DETECTIONS_TYPE, typestore=store)
        messages = []
        for k in range(N_FRAMES):
            t = START_S + k * PERIOD_S
            e = _seen(T_world_from_ego(t), boxes, rng)
            c = _seen(T_WORLD_FROM_COLLAB, boxes, rng)
            messages.append((t, ego, detection_array_message(
                store, t, "ego/lidar", e, labels=[1] * len(e), scores=[0.9] * len(e))))
            messages.append((t + COLLAB_DELAY_S, collab, detection_array_message(
                store, t + COLLAB_DELAY_S, "collab/lidar", c)))
        if odometry:
            ego_odom = writer.add_connection("/ego/odom", ODOMETRY_TYPE, typestore=store)
            collab_odom = writer.add_connection("/collab/odom", ODOMETRY_TYPE, typestore=store)
            for k in range(2 * N_FRAMES + 2):
                t = START_S + k * PERIOD_S / 2 - PERIOD_S / 2
                messages.append((t, ego_odom, odometry_message(
                    store, t, "ego/odom", "ego/lidar",
                    se2_inverse(T_world_from_ego(START_S - PERIOD_S)) @ T_world_from_ego(t))))
                messages.append((t, collab_odom, odometry_message(
                    store, t, "collab/odom", "collab/lidar", se2_matrix(-3.0, 4.0, 1.0))))
        for t, connection, message in sorted(messages, key=lambda m: m[0]):
            writer.write(connection, round(t * 1e9),
                         store.serialize_cdr(message, connection.msgtype))
    return path
