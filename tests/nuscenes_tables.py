"""A tiny V2X-Sim 2.0 release in its nuScenes format, written by the tests.

The tables, their file names and every record's fields are those of the release
(``<root>/v2.0/*.json``: scene, sample, sample_data, ego_pose, calibrated_sensor, sensor,
sample_annotation, instance, category, attribute, visibility, log, map), laid out as V2X-Sim
lays them: one scene (``scene_5``) of two key-frame samples shared by three agents, each agent's
sensors told apart by the channel suffix (``LIDAR_TOP_id_0`` the roadside unit,
``LIDAR_TOP_id_1``, ``LIDAR_TOP_id_2`` vehicles; a camera channel and a non-key-frame sweep
that the loader must ignore), one ego pose per agent and sample data, and the annotations in
the global frame, shared by the agents. The values are small and planted:

==========  ==========================  =======================  ========================
agent       ego_pose (x, y, yaw)        calibrated_sensor        lidar in the world
==========  ==========================  =======================  ========================
0 (RSU)     (115, 70), 180 deg          (0, 0, 7), identity      (115, 70, 7), 180 deg
1           (100, 50), 30 deg           (0, 0, 1.9), identity    (100, 50, 1.9), 30 deg
2           (130, 40), -60 deg          (1, 0, 2), identity      (130.5, 39.134, 2), -60 deg
==========  ==========================  =======================  ========================

In the second sample vehicle 1 has moved 2 m along +x of the world. Nine cars, a pedestrian
and a bicycle stand around (115, 52); one more car stands at (400, 400), beyond every agent's
ground-truth range.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

VERSION = "v2.0"
SCENE_NAME = "scene_5"
T0_US = 1_640_000_000_000_000
PERIOD_US = 200_000
AGENTS = {  # agent id -> (ego pose x, y, yaw deg; sensor translation)
    0: ((115.0, 70.0, 180.0), (0.0, 0.0, 7.0)),
    1: ((100.0, 50.0, 30.0), (0.0, 0.0, 1.9)),
    2: ((130.0, 40.0, -60.0), (1.0, 0.0, 2.0)),
}
OBJECTS = [  # category, x, y, z, w, l, h, yaw deg (global)
    ("vehicle.car", 110.0, 45.0, 0.8, 1.9, 4.5, 1.6, 10.0),
    ("vehicle.car", 118.0, 60.0, 0.8, 2.0, 4.8, 1.5, 95.0),
    ("vehicle.car", 125.0, 52.0, 0.8, 1.8, 4.2, 1.5, -30.0),
    ("vehicle.car", 104.0, 62.0, 0.8, 1.9, 4.6, 1.6, 170.0),
    ("vehicle.emergency.police", 132.0, 58.0, 0.9, 2.0, 5.0, 1.7, 60.0),
    ("vehicle.car", 113.0, 30.0, 0.8, 1.9, 4.4, 1.5, -100.0),
    ("vehicle.truck", 140.0, 48.0, 1.5, 2.5, 8.0, 3.0, 5.0),
    ("vehicle.car", 96.0, 40.0, 0.8, 1.8, 4.3, 1.5, 45.0),
    ("vehicle.car", 121.0, 36.0, 0.8, 1.9, 4.7, 1.6, -150.0),
    ("human.pedestrian.adult", 108.0, 55.0, 0.9, 0.6, 0.7, 1.8, 0.0),
    ("vehicle.bicycle", 128.0, 44.0, 0.6, 0.8, 2.0, 1.1, 80.0),
    ("vehicle.car", 400.0, 400.0, 0.8, 1.9, 4.5, 1.6, 0.0),
]
MOVED_M = 2.0


def token(kind: str, *parts: object) -> str:
    """A 32-hex-digit token, as the release's, made from a name."""
    import hashlib

    return hashlib.md5("/".join([kind, *map(str, parts)]).encode()).hexdigest()


def quaternion_z(yaw_deg: float) -> list[float]:
    h = np.radians(yaw_deg) / 2.0
    return [float(np.cos(h)), 0.0, 0.0, float(np.sin(h))]


def ego_pose(agent: int, sample: int) -> tuple[float, float, float]:
    (x, y, yaw), _ = AGENTS[agent]
    return (x + (MOVED_M if agent == 1 and sample == 1 else 0.0), y, yaw)


def _png_1x1() -> bytes:
    """A 1 x 1 grey PNG (the devkit opens the map's mask file when it loads the tables)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    header = struct.pack(">IIBBBBB", 1, 1, 8, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
            + chunk(b"IDAT", zlib.compress(b"\x00\x80")) + chunk(b"IEND", b""))


def write_release(root: Path, n_samples: int = 2) -> Path:
    """Write the release under ``root`` (``root/v2.0/*.json``); returns ``root``."""
    log = token("log", 0)
    scene = token("scene", 0)
    samples = [token("sample", k) for k in range(n_samples)]
    categories = sorted({c for c, *_ in OBJECTS})
    tables: dict[str, list[dict]] = {name: [] for name in (
        "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
        "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")}
    tables["log"].append({"token": log, "logfile": "", "vehicle": "", "date_captured": "",
                          "location": "Town05"})
    tables["map"].append({"token": token("map", 0), "log_tokens": [log], "category": "",
                          "filename": "maps/map.png"})
    tables["scene"].append({"token": scene, "log_token": log, "nbr_samples": n_samples,
                            "first_sample_token": samples[0], "last_sample_token": samples[-1],
                            "name": SCENE_NAME, "description": ""})
    tables["visibility"].append({"token": "1", "level": "v0-40", "description": ""})
    tables["attribute"].append({"token": token("attribute", 0), "name": "vehicle.moving",
                                "description": ""})
    for k, s in enumerate(samples):
        tables["sample"].append({"token": s, "timestamp": T0_US + k * PERIOD_US,
                                 "prev": samples[k - 1] if k else "",
                                 "next": samples[k + 1] if k + 1 < n_samples else "",
                                 "scene_token": scene})
    for name in categories:
        tables["category"].append({"token": token("category", name), "name": name,
                                   "description": ""})
    channels = [(f"LIDAR_TOP_id_{a}", a, "lidar") for a in AGENTS] + [("CAM_FRONT_id_1", 1,
                                                                       "camera")]
    sd_tokens: dict[tuple[str, int], str] = {}
    for channel, agent, modality in channels:
        sensor = token("sensor", channel)
        tables["sensor"].append({"token": sensor, "channel": channel, "modality": modality})
        cs = token("calibrated_sensor", channel)
        _, t_sensor = AGENTS[agent]
        tables["calibrated_sensor"].append({
            "token": cs, "sensor_token": sensor,
            "translation": list(t_sensor) if modality == "lidar" else [1.5, 0.0, 1.6],
            "rotation": [1.0, 0.0, 0.0, 0.0] if modality == "lidar" else [0.5, -0.5, 0.5, -0.5],
            "camera_intrinsic": [] if modality == "lidar" else [[400.0, 0.0, 400.0],
                                                                [0.0, 400.0, 300.0],
                                                                [0.0, 0.0, 1.0]]})
        frames = [(k, True) for k in range(n_samples)]
        if channel == "LIDAR_TOP_id_1":
            frames.append((0, False))  # a sweep between key frames
        chain = [token("sample_data", channel, k, key) for k, key in frames]
        for n, (k, key) in enumerate(frames):
            x, y, yaw = ego_pose(agent, k)
            stamp = T0_US + k * PERIOD_US + (PERIOD_US // 2 if not key else 0)
            pose = token("ego_pose", channel, k, key)
            tables["ego_pose"].append({"token": pose, "timestamp": stamp,
                                       "rotation": quaternion_z(yaw),
                                       "translation": [x, y, 0.0]})
            suffix = "pcd.bin" if modality == "lidar" else "png"
            folder = "samples" if key else "sweeps"
            tables["sample_data"].append({
                "token": chain[n], "sample_token": samples[k], "ego_pose_token": pose,
                "calibrated_sensor_token": cs, "timestamp": stamp,
                "fileformat": "pcd" if modality == "lidar" else "png",
                "is_key_frame": key, "height": 0 if modality == "lidar" else 600,
                "width": 0 if modality == "lidar" else 800,
                "filename": f"{folder}/{channel}/{SCENE_NAME}_{k:06d}.{suffix}",
                "prev": chain[n - 1] if n else "", "next": chain[n + 1] if n + 1 < len(chain)
                else ""})
            sd_tokens[(channel, k)] = chain[n]
    for i, (category, x, y, z, w, length, h, yaw) in enumerate(OBJECTS):
        anns = [token("sample_annotation", i, k) for k in range(n_samples)]
        tables["instance"].append({"token": token("instance", i),
                                   "category_token": token("category", category),
                                   "nbr_annotations": n_samples,
                                   "first_annotation_token": anns[0],
                                   "last_annotation_token": anns[-1]})
        for k, ann in enumerate(anns):
            tables["sample_annotation"].append({
                "token": ann, "sample_token": samples[k], "instance_token": token("instance", i),
                "visibility_token": "1", "attribute_tokens": [],
                "translation": [x, y, z], "size": [w, length, h],
                "rotation": quaternion_z(yaw), "prev": anns[k - 1] if k else "",
                "next": anns[k + 1] if k + 1 < n_samples else "",
                "num_lidar_pts": 120, "num_radar_pts": 0})
    (root / "maps").mkdir(parents=True, exist_ok=True)
    (root / "maps" / "map.png").write_bytes(_png_1x1())
    folder = root / VERSION
    folder.mkdir(parents=True, exist_ok=True)
    for name, records in tables.items():
        (folder / f"{name}.json").write_text(json.dumps(records, indent=0))
    return root
