"""A small DAIR-V2X-C cooperative release, written by the tests in the real folder layout.

Files, names and keys are the release's (``cooperative-vehicle-infrastructure/``):
``cooperative/data_info.json`` (``infrastructure_image_path``, ``infrastructure_pointcloud_path``,
``vehicle_image_path``, ``vehicle_pointcloud_path``, ``cooperative_label_path``,
``system_error_offset {delta_x, delta_y}``), ``vehicle-side/data_info.json`` and
``infrastructure-side/data_info.json`` (paths, timestamps in microseconds as strings,
``batch_id``, ``batch_start_id``, ``batch_end_id``, ``intersection_loc``), the calibrations
(``calib/lidar_to_novatel`` nested under ``transform``, ``calib/novatel_to_world``,
``calib/virtuallidar_to_world`` with ``relative_error``; 3 x 1 column translations) and the
label lists (``type``, ``truncated_state``, ``occluded_state``, ``alpha``, ``2d_box``,
``3d_dimensions {h, w, l}``, ``3d_location {x, y, z}``, ``rotation``), some numbers as strings.

Planted: twelve cars parked around a crossing (nine more around the far vehicle); the infrastructure's virtual lidar at
:data:`INFRA_LIDAR` (x, y, z, yaw deg in the world), whose calibration file is off by the
pair's ``system_error_offset`` (the calibration plus the offset is the truth, as DAIR-V2X's
tools apply it). Pairs:

0. vehicle ``015344`` at :data:`VEHICLE_LIDAR_0` with infrastructure ``000009``: both see the
   cars within 45 m; the vehicle side also lists :data:`N_ZERO_SIZE` zero-size objects;
1. vehicle ``015345`` 600 m away with infrastructure ``000010``: they share nothing;
2. vehicle ``015346`` at :data:`VEHICLE_LIDAR_2` with infrastructure ``000011``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from freealign.evaluation.planted import make_layout
from freealign.geometry import se2_inverse, se2_matrix, transform_boxes

ROOT_NAME = "cooperative-vehicle-infrastructure"
INFRA_LIDAR = (2650.0, 1720.0, 6.5, 135.0)
OFFSETS = [(1.25, -0.8), (0.0, 0.0), (-2.0, 0.5)]
VEHICLE_LIDAR_0 = (2630.0, 1700.0, 1.8, 40.0)
VEHICLE_LIDAR_1 = (3230.0, 1700.0, 1.8, 0.0)
VEHICLE_LIDAR_2 = (2665.0, 1690.0, 1.8, 100.0)
VEHICLE_IDS = ["015344", "015345", "015346"]
INFRA_IDS = ["000009", "000010", "000011"]
N_ZERO_SIZE = 2
RANGE_M = 45.0
LIDAR_HEIGHT_ABOVE_NOVATEL_M = 0.3


def _rz(deg: float) -> list[list[float]]:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]


def _column(x: float, y: float, z: float) -> list[list[float]]:
    return [[x], [y], [z]]


def world_cars() -> np.ndarray:
    """Twelve cars around the crossing and nine more around the far vehicle of pair 1."""
    near = make_layout(12, 21, extent_m=70.0)
    near[:, :2] += [2645.0, 1705.0]
    far = make_layout(9, 22, extent_m=50.0)
    far[:, :2] += VEHICLE_LIDAR_1[:2]
    boxes = np.vstack([near, far])
    boxes[:, 2] = 0.8
    return boxes


def _write(root: Path, rel: str, data) -> None:
    path = root / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


def _label(box: np.ndarray, kind: str = "Car", as_strings: bool = False) -> dict:
    x, y, z, length, width, height, yaw = (float(v) for v in box)
    fmt = (lambda v: f"{v:.6f}") if as_strings else (lambda v: round(v, 6))
    return {"type": kind, "truncated_state": 0, "occluded_state": 1, "alpha": 0.0,
            "2d_box": {"xmin": 0.0, "ymin": 0.0, "xmax": 0.0, "ymax": 0.0},
            "3d_dimensions": {"h": fmt(height), "w": fmt(width), "l": fmt(length)},
            "3d_location": {"x": fmt(x), "y": fmt(y), "z": fmt(z)}, "rotation": fmt(yaw)}


def _seen(pose: tuple[float, float, float, float], cars: np.ndarray) -> np.ndarray:
    x, y, z, yaw = pose
    local = transform_boxes(se2_inverse(se2_matrix(x, y, np.radians(yaw))), cars)
    local[:, 2] = cars[:, 2] - z
    return local[np.linalg.norm(local[:, :2], axis=1) <= RANGE_M]


def T_true_vehicle_from_infra(pair: int) -> np.ndarray:
    """``(3, 3)`` the planted ``T_vehicle_from_infrastructure`` of a pair."""
    v = [VEHICLE_LIDAR_0, VEHICLE_LIDAR_1, VEHICLE_LIDAR_2][pair]
    x, y, _, yaw = INFRA_LIDAR
    return (se2_inverse(se2_matrix(v[0], v[1], np.radians(v[3])))
            @ se2_matrix(x, y, np.radians(yaw)))


def write_release(parent: Path) -> Path:
    """Write the release under ``parent``; returns ``parent / ROOT_NAME``."""
    root = parent / ROOT_NAME
    cars = world_cars()
    cooperative, vehicle_info, infra_info = [], [], []
    for k, (vid, iid) in enumerate(zip(VEHICLE_IDS, INFRA_IDS, strict=True)):
        v = [VEHICLE_LIDAR_0, VEHICLE_LIDAR_1, VEHICLE_LIDAR_2][k]
        dx, dy = OFFSETS[k]
        stamp_v = 1626155124981700 + 100_000 * k
        stamp_i = stamp_v - 12_300
        cooperative.append({
            "infrastructure_image_path": f"infrastructure-side/image/{iid}.jpg",
            "infrastructure_pointcloud_path": f"infrastructure-side/velodyne/{iid}.pcd",
            "vehicle_image_path": f"vehicle-side/image/{vid}.jpg",
            "vehicle_pointcloud_path": f"vehicle-side/velodyne/{vid}.pcd",
            "cooperative_label_path": f"cooperative/label_world/{vid}.json",
            "system_error_offset": {"delta_x": dx, "delta_y": dy}})
        vehicle_info.append({
            "image_path": f"image/{vid}.jpg", "image_timestamp": str(stamp_v + 40_000),
            "pointcloud_path": f"velodyne/{vid}.pcd", "pointcloud_timestamp": str(stamp_v),
            "calib_camera_intrinsic_path": f"calib/camera_intrinsic/{vid}.json",
            "calib_lidar_to_camera_path": f"calib/lidar_to_camera/{vid}.json",
            "calib_lidar_to_novatel_path": f"calib/lidar_to_novatel/{vid}.json",
            "calib_novatel_to_world_path": f"calib/novatel_to_world/{vid}.json",
            "label_camera_std_path": f"label/camera/{vid}.json",
            "label_lidar_std_path": f"label/lidar/{vid}.json",
            "batch_start_id": VEHICLE_IDS[0], "batch_end_id": VEHICLE_IDS[-1],
            "intersection_loc": "yizhuang10", "batch_id": "34"})
        infra_info.append({
            "image_path": f"image/{iid}.jpg", "image_timestamp": str(stamp_i + 30_000),
            "pointcloud_path": f"velodyne/{iid}.pcd", "pointcloud_timestamp": str(stamp_i),
            "label_lidar_std_path": f"label/virtuallidar/{iid}.json",
            "label_camera_std_path": f"label/camera/{iid}.json",
            "calib_virtuallidar_to_world_path": f"calib/virtuallidar_to_world/{iid}.json",
            "calib_camera_intrinsic_path": f"calib/camera_intrinsic/{iid}.json",
            "batch_start_id": INFRA_IDS[0], "batch_end_id": INFRA_IDS[-1],
            "intersection_loc": "yizhuang10", "batch_id": "34"})
        # vehicle: novatel at the lidar's x, y and yaw, the lidar 0.3 m above it
        _write(root, f"vehicle-side/calib/novatel_to_world/{vid}.json", {
            "translation": _column(v[0], v[1], v[2] - LIDAR_HEIGHT_ABOVE_NOVATEL_M),
            "rotation": _rz(v[3])})
        _write(root, f"vehicle-side/calib/lidar_to_novatel/{vid}.json", {
            "transform": {"translation": _column(0.0, 0.0, LIDAR_HEIGHT_ABOVE_NOVATEL_M),
                          "rotation": _rz(0.0)}})
        x, y, z, yaw = INFRA_LIDAR
        _write(root, f"infrastructure-side/calib/virtuallidar_to_world/{iid}.json", {
            "rotation": _rz(yaw), "translation": _column(x - dx, y - dy, z),
            "relative_error": {"delta_x": "", "delta_y": ""}})
        vehicle_boxes = _seen(v, cars)
        labels = [_label(b, as_strings=(n % 2 == 0)) for n, b in enumerate(vehicle_boxes)]
        if k == 0:
            zero = np.array([5.0, 3.0, -1.0, 0.0, 0.0, 0.0, 0.0])
            labels += [_label(zero, "Pedestrian")] * N_ZERO_SIZE
        _write(root, f"vehicle-side/label/lidar/{vid}.json", labels)
        _write(root, f"infrastructure-side/label/virtuallidar/{iid}.json",
               [_label(b) for b in _seen(INFRA_LIDAR, cars)])
    _write(root, "cooperative/data_info.json", cooperative)
    _write(root, "vehicle-side/data_info.json", vehicle_info)
    _write(root, "infrastructure-side/data_info.json", infra_info)
    return root
