"""A small V2XSet scenario (OpenCOOD layout, which OPV2V shares), written by the tests.

``<split>/<scenario>/<cav id>/<frame>.yaml`` with the keys the release's files have:
``camera0``...``camera3`` (``cords``, ``extrinsic``, ``intrinsic``), ``ego_speed``,
``lidar_pose``, ``plan_trajectory``, ``predicted_ego_pos``, ``true_ego_pos`` and ``vehicles``
(CARLA actor id -> ``angle``, ``center``, ``extent``, ``location``, ``speed``); a roadside unit
under a negative id (``-1``, V2XSet) without the driving keys; ``data_protocol.yaml`` beside
the CAV folders; ``.pcd`` and ``_camera<k>.png`` files beside each yaml (not read). Values in
CARLA's left-handed world (x forward, y right, degrees).

Planted: fourteen parked cars (actor ids 2000...) around (40, 30); CAVs 641 at
:data:`LIDAR_641`, 650 at :data:`LIDAR_650`, the roadside unit at :data:`LIDAR_RSU`; frames
``000068`` and ``000070``; each CAV lists every car within 60 m and the other CAV.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from freealign.evaluation.planted import make_layout

SCENARIO = "2021_08_22_21_41_24"
SPLIT = "test"
LIDAR_641 = [20.0, 20.0, 1.9, 0.0, 35.0, 0.0]
LIDAR_650 = [62.0, 38.0, 1.9, 0.0, -150.0, 0.0]
LIDAR_RSU = [40.0, 50.0, 6.0, 0.0, -90.0, 0.0]
FRAMES = ("000068", "000070")
RANGE_M = 60.0


def _cars() -> dict[int, dict]:
    boxes = make_layout(14, 31, extent_m=60.0)
    cars = {}
    for k, (x, y, _, length, width, height, yaw) in enumerate(boxes):
        cars[2000 + k] = {"angle": [0.0, float(np.degrees(yaw)), 0.0],
                          "center": [0.0, 0.0, float(height / 2)],
                          "extent": [float(length / 2), float(width / 2), float(height / 2)],
                          "location": [float(x + 40.0), float(y + 30.0), 0.0],
                          "speed": 0.0}
    return cars


def _camera(k: int, lidar: list[float]) -> dict:
    extrinsic = np.eye(4)
    extrinsic[0, 3] = 0.5 * k
    return {"cords": [lidar[0] + 1.0, lidar[1], lidar[2] - 0.3, 0.0, lidar[4] + 90.0 * k, 0.0],
            "extrinsic": extrinsic.tolist(),
            "intrinsic": [[400.0, 0.0, 400.0], [0.0, 400.0, 300.0], [0.0, 0.0, 1.0]]}


def _near(lidar: list[float], vehicles: dict[int, dict]) -> dict[int, dict]:
    return {k: v for k, v in vehicles.items()
            if np.hypot(v["location"][0] - lidar[0], v["location"][1] - lidar[1]) <= RANGE_M}


def _cav_self(lidar: list[float]) -> dict:
    return {"angle": [0.0, lidar[4], 0.0], "center": [0.0, 0.0, 0.75],
            "extent": [2.4, 1.05, 0.75], "location": [lidar[0], lidar[1], 0.0], "speed": 8.0}


def write_scenario(root: Path) -> Path:
    """Write the scenario under ``root`` (``root/<split>/<scenario>/...``); returns ``root``."""
    scenario = root / SPLIT / SCENARIO
    scenario.mkdir(parents=True, exist_ok=True)
    (scenario / "data_protocol.yaml").write_text(yaml.safe_dump(
        {"world": {"town": "Town05", "seed": 11, "weather": {"sun_altitude_angle": 15},
                   "client_port": 2000, "sync_mode": True, "fixed_delta_seconds": 0.05}}))
    cars = _cars()
    cavs = {641: LIDAR_641, 650: LIDAR_650}
    for stem in FRAMES:
        everything = {**cars, **{k: _cav_self(p) for k, p in cavs.items()}}
        for cav_id, lidar in [*cavs.items(), (-1, LIDAR_RSU)]:
            record: dict = {f"camera{k}": _camera(k, lidar) for k in range(4)}
            record["lidar_pose"] = lidar
            record["vehicles"] = _near(lidar, everything)
            if cav_id > 0:
                record["ego_speed"] = 8.0
                record["plan_trajectory"] = [[lidar[0] + 5.0 * s, lidar[1], 8.0]
                                             for s in range(1, 4)]
                record["true_ego_pos"] = [lidar[0], lidar[1], 0.0, 0.0, lidar[4], 0.0]
                record["predicted_ego_pos"] = [lidar[0] + 0.4, lidar[1] - 0.3, 0.0, 0.0,
                                               lidar[4] + 0.5, 0.0]
            folder = scenario / str(cav_id)
            folder.mkdir(exist_ok=True)
            (folder / f"{stem}.yaml").write_text(yaml.safe_dump(record))
            (folder / f"{stem}.pcd").write_bytes(b"")
            for k in range(4):
                (folder / f"{stem}_camera{k}.png").write_bytes(b"")
    return root
