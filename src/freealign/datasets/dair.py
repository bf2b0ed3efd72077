"""DAIR-V2X-C (cooperative vehicle-infrastructure), in its released folder layout.

Read, relative to ``root`` (``cooperative-vehicle-infrastructure/``), ids being the stems of the
point-cloud paths (``vehicle-side/velodyne/015344.pcd`` -> ``015344``):

- ``cooperative/data_info.json``: a list of pairs ``{vehicle_pointcloud_path,
  infrastructure_pointcloud_path, ..., system_error_offset {delta_x, delta_y}}``;
- ``vehicle-side/label/lidar/<vid>.json``, ``infrastructure-side/label/virtuallidar/<iid>.json``:
  lists of ``{type, 3d_dimensions {h, w, l}, 3d_location {x, y, z}, rotation}`` in each side's
  (virtual) lidar frame (right-handed, x forward, z up; the location is the box centre,
  ``rotation`` the yaw in radians counter-clockwise from +x);
- ``vehicle-side/calib/lidar_to_novatel/<vid>.json`` and ``.../novatel_to_world/<vid>.json``,
  ``infrastructure-side/calib/virtuallidar_to_world/<iid>.json``: ``rotation`` (3, 3) and
  ``translation`` (3, 1), possibly nested under ``transform``;
- optional ``cooperative/calib/lidar_i2v/<vid>.json`` (``T_vehicle_lidar_from_infra_lidar``) and
  ``vehicle-side/data_info.json`` / ``infrastructure-side/data_info.json``
  (``pointcloud_timestamp`` in microseconds, ``batch_id``).

Numbers may be strings (``"1.23"``). Objects with a zero length, width or height are skipped,
as DAIR-V2X's own ``Label`` does (181 of the 1,601 vehicle-side objects of the example release
have a zero size; ``counts`` of :func:`load_dair_v2x` says how many were skipped); ``type`` -> label by :func:`freealign.datasets.labels.dair_label`.

Poses. ``T_global_from_agent`` of the vehicle is ``novatel_to_world @ lidar_to_novatel``; that of
the infrastructure is ``virtuallidar_to_world`` with the pair's ``system_error_offset`` added to
its x and y translation. This is what DAIR-V2X's own tools do (``calib_i2v.py`` and
``Coord_transformation``: the offset is added to the infrastructure's lidar-to-world
translation before going into the vehicle frame); it corrects the systematic error between the
two sides' world poses, and the relative pose is the same as subtracting the offset from the
vehicle's world position instead. Where a pair has no usable ``system_error_offset`` (missing or
``""``), the infrastructure calibration's own ``relative_error {delta_x, delta_y}`` is used when
it has numbers, else no offset. Where ``virtuallidar_to_world`` is missing but ``lidar_i2v`` is
there, the infrastructure pose is ``T_global_from_vehicle @ lidar_i2v``; where both are there,
a disagreement of more than 0.05 m or 0.1 deg is logged as a warning (the world calibrations
stay the truth). DAIR-V2X's world poses come from RTK/INS and calibration themselves; there is
no separate GNSS reading, so ``gnss_T_global_from_agent`` is None.

Times. ``timestamp_s`` of each agent is its ``pointcloud_timestamp`` (microseconds, both sides on
GPS time) / 1e6, from the pair's own ``vehicle_pointcloud_timestamp`` /
``infrastructure_pointcloud_timestamp`` where it has them, else from the side's
``data_info.json``; None where neither has it. :attr:`Frame.time_s` is None: the two sides are
separate sweeps, not one instant.

DAIR-V2X-C has no detections in these files: ``boxes`` = ``gt_boxes`` (scores 1.0).
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Iterator
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freealign._validation import as_boxes
from freealign.datasets._parse import (
    check_rotation,
    expect,
    from_rotation_translation,
    number,
    number_array,
    read_json,
    rigid_inverse,
)
from freealign.datasets.labels import dair_label
from freealign.datasets.records import AgentFrame, Frame

__all__ = ["I2V_TOLERANCE_DEG", "I2V_TOLERANCE_M", "load_dair_v2x"]

logger = logging.getLogger(__name__)

# Largest disagreement between ``lidar_i2v`` and the world calibrations that passes silently.
I2V_TOLERANCE_M = 0.05
I2V_TOLERANCE_DEG = 0.1


def _calib(root: Path, rel: str) -> tuple[NDArray[np.float64], dict[str, Any]]:
    """``(4, 4)`` transform of one calibration file (``rotation``, ``translation``, optionally
    under ``transform``), and the file's top-level object."""
    raw = expect(read_json(root / rel, rel), dict, rel,
                 "an object with 'rotation' and 'translation'")
    data = raw["transform"] if isinstance(raw.get("transform"), dict) else raw
    try:
        rotation, translation = data["rotation"], data["translation"]
    except KeyError as exc:
        raise ValueError(f"{rel}: missing field {exc.args[0]!r}") from exc
    R = check_rotation(number_array(rotation, f"{rel}: rotation", (3, 3)), f"{rel}: rotation")
    t = number_array(translation, f"{rel}: translation", (3,))
    return from_rotation_translation(R, t), raw


def _offset(value: Any, where: str) -> tuple[float, float] | None:
    """``(delta_x, delta_y)`` (m), or None where the field is missing or empty (``""``)."""
    if value is None or value == "":
        return None
    expect(value, dict, where, "an object {delta_x, delta_y}")
    dx, dy = value.get("delta_x", ""), value.get("delta_y", "")
    if dx == "" and dy == "":
        return None
    return (number(dx if dx != "" else 0.0, f"{where}.delta_x"),
            number(dy if dy != "" else 0.0, f"{where}.delta_y"))


def _boxes(root: Path, rel: str) -> tuple[NDArray[np.float64], NDArray[np.int64], int]:
    """``(N, 7)`` boxes and ``(N,)`` labels of one label file, and how many of its objects
    were skipped for a zero size."""
    data = expect(read_json(root / rel, rel), list, rel, "a list of objects")
    rows, labels, skipped = [], [], 0
    for i, obj in enumerate(data):
        where = f"{rel}: object {i}"
        expect(obj, dict, where, "an object")
        try:
            size, loc, yaw, kind = (obj["3d_dimensions"], obj["3d_location"], obj["rotation"],
                                    obj["type"])
            lwh = [number(size[k], f"{where}: 3d_dimensions.{k}") for k in "lwh"]
            xyz = [number(loc[k], f"{where}: 3d_location.{k}") for k in "xyz"]
        except (KeyError, TypeError) as exc:
            raise ValueError(f"{where}: expected 'type', '3d_dimensions' {{h, w, l}}, "
                             f"'3d_location' {{x, y, z}} and 'rotation' ({exc!r})") from exc
        if any(v < 0.0 for v in lwh):
            raise ValueError(f"{where}: 3d_dimensions: expected sizes >= 0, got l, w, h = {lwh}")
        if any(v == 0.0 for v in lwh):
            skipped += 1
            continue  # DAIR-V2X's own Label skips degenerate boxes
        expect(kind, str, f"{where}: type", "a string")
        yaw = number(yaw, f"{where}: rotation")
        rows.append([*xyz, *lwh, (yaw + np.pi) % (2.0 * np.pi) - np.pi])
        labels.append(dair_label(kind))
    boxes = as_boxes(np.array(rows) if rows else np.zeros((0, 7)), rel)
    return boxes, np.array(labels, dtype=np.int64), skipped


def _frame_id(entry: dict[str, Any], side: str, where: str) -> str:
    for key in (f"{side}_pointcloud_path", f"{side}_image_path"):
        value = entry.get(key)
        if isinstance(value, str) and value:
            return PurePosixPath(value).stem
    raise ValueError(f"{where}: missing field '{side}_pointcloud_path'")


def _side_info(root: Path, side: str) -> dict[str, dict[str, Any]]:
    """``vehicle-side/data_info.json`` (or infrastructure) by frame id; empty where absent."""
    rel = f"{side}-side/data_info.json"
    if not (root / rel).is_file():
        return {}
    data = expect(read_json(root / rel, rel), list, rel, "a list of frames")
    out = {}
    for item in data:
        path = item.get("pointcloud_path") if isinstance(item, dict) else None
        if isinstance(path, str):
            out[PurePosixPath(path).stem] = item
    return out


def _timestamp_s(value: Any, where: str) -> float | None:
    if value is None or value == "":
        return None
    return number(value, where) / 1e6


def _check_i2v(T_i2v: NDArray[np.float64], T_vehicle: NDArray[np.float64],
               T_infra: NDArray[np.float64], rel: str) -> None:
    D = rigid_inverse(T_i2v) @ rigid_inverse(T_vehicle) @ T_infra
    dt = float(np.linalg.norm(D[:3, 3]))
    dr = float(np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))
    if dt > I2V_TOLERANCE_M or dr > I2V_TOLERANCE_DEG:
        logger.warning("%s disagrees with the world calibrations by %.3f m, %.3f deg; "
                       "using the world calibrations", rel, dt, dr)


def _poses(root: Path, entry: dict[str, Any], vid: str, iid: str, where: str
           ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """True ``T_global_from_agent`` of the vehicle and the infrastructure lidars."""
    T_vehicle = (_calib(root, f"vehicle-side/calib/novatel_to_world/{vid}.json")[0]
                 @ _calib(root, f"vehicle-side/calib/lidar_to_novatel/{vid}.json")[0])
    infra_rel = f"infrastructure-side/calib/virtuallidar_to_world/{iid}.json"
    i2v_rel = f"cooperative/calib/lidar_i2v/{vid}.json"
    T_i2v = _calib(root, i2v_rel)[0] if (root / i2v_rel).is_file() else None
    if not (root / infra_rel).is_file():
        if T_i2v is None:
            raise ValueError(f"{infra_rel}: file not found (nor {i2v_rel})")
        return T_vehicle, T_vehicle @ T_i2v
    T_infra, raw = _calib(root, infra_rel)
    offset = _offset(entry.get("system_error_offset"), f"{where}: system_error_offset")
    if offset is None:
        offset = _offset(raw.get("relative_error"), f"{infra_rel}: relative_error")
    if offset is not None:
        T_infra[0, 3] += offset[0]
        T_infra[1, 3] += offset[1]
    if T_i2v is not None:
        _check_i2v(T_i2v, T_vehicle, T_infra, i2v_rel)
    return T_vehicle, T_infra


def _agent(root: Path, agent_id: str, label_rel: str, T: NDArray[np.float64],
           timestamp_s: float | None, counts: Counter[str] | None,
           counted: set[str]) -> AgentFrame:
    boxes, labels, skipped = _boxes(root, label_rel)
    if counts is not None and label_rel not in counted:
        counted.add(label_rel)
        counts[f"{agent_id} labels"] += len(boxes) + skipped
        counts[f"{agent_id} zero-size labels"] += skipped
    return AgentFrame(
        agent_id=agent_id,
        boxes=boxes,
        scores=np.ones(len(boxes)),
        labels=labels,
        gt_boxes=boxes.copy(),
        gt_labels=labels.copy(),
        T_global_from_agent=T,
        timestamp_s=timestamp_s,
    )


def _scene(info: dict[str, Any]) -> int:
    try:
        return int(info.get("batch_id", -1))
    except (TypeError, ValueError):
        return -1


def load_dair_v2x(root: str | Path, *, counts: Counter[str] | None = None) -> Iterator[Frame]:
    """Yield one :class:`Frame` per entry of ``cooperative/data_info.json``, in file order.

    Agents ``"vehicle"`` and ``"infrastructure"`` (module docstring for boxes, poses, times).
    ``frame`` is the vehicle frame id as an integer, ``scene`` the vehicle's ``batch_id`` from
    ``vehicle-side/data_info.json`` (-1 where unknown), ``name``
    ``"cooperative/data_info.json[<i>]: vehicle <vid>, infrastructure <iid>"``.

    Args:
        root: the ``cooperative-vehicle-infrastructure`` folder.
        counts: where given, counts the objects of every label file read (each file once,
            however many pairs use it): ``"<agent> labels"`` all of them, ``"<agent> zero-size
            labels"`` those skipped for a zero length, width or height (``<agent>`` is
            ``vehicle`` or ``infrastructure``).

    Raises:
        ValueError: a file is missing or malformed, a number is not a number, a rotation is not
            a rotation; the message names the file (and the entry or object).
    """
    root = Path(root)
    info_rel = "cooperative/data_info.json"
    if not root.is_dir():
        raise ValueError(f"expected the DAIR-V2X-C folder, got {str(root)!r} (not a folder)")
    entries = expect(read_json(root / info_rel, info_rel), list, info_rel, "a list of pairs")
    vehicle_info, infra_info = _side_info(root, "vehicle"), _side_info(root, "infrastructure")
    counted: set[str] = set()
    for i, entry in enumerate(entries):
        where = f"{info_rel}[{i}]"
        expect(entry, dict, where, "an object")
        vid, iid = _frame_id(entry, "vehicle", where), _frame_id(entry, "infrastructure", where)
        try:
            frame = int(vid)
        except ValueError:
            raise ValueError(f"{where}: expected a numeric vehicle frame id, got {vid!r}") from None
        T_vehicle, T_infra = _poses(root, entry, vid, iid, where)
        v_info, i_info = vehicle_info.get(vid, {}), infra_info.get(iid, {})
        v_time = _timestamp_s(entry.get("vehicle_pointcloud_timestamp",
                                        v_info.get("pointcloud_timestamp")),
                              f"{where}: vehicle pointcloud_timestamp")
        i_time = _timestamp_s(entry.get("infrastructure_pointcloud_timestamp",
                                        i_info.get("pointcloud_timestamp")),
                              f"{where}: infrastructure pointcloud_timestamp")
        agents = {
            "vehicle": _agent(root, "vehicle", f"vehicle-side/label/lidar/{vid}.json",
                              T_vehicle, v_time, counts, counted),
            "infrastructure": _agent(root, "infrastructure",
                                     f"infrastructure-side/label/virtuallidar/{iid}.json",
                                     T_infra, i_time, counts, counted),
        }
        yield Frame(_scene(v_info), frame, agents,
                    name=f"{where}: vehicle {vid}, infrastructure {iid}")
