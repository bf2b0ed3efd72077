"""OPV2V and V2XSet (OpenCOOD layout): ``split/scenario/cav_id/frame.yaml``.

Each CAV folder (V2XSet's roadside units have negative ids) holds one YAML file per frame, named
by the frame number (``000068.yaml``; files such as ``000068_additional.yaml`` are skipped), with,
in CARLA's **left-handed** world (x forward, y right, z up; metres, degrees):

- ``lidar_pose``: ``[x, y, z, roll, yaw, pitch]`` of the CAV's lidar;
- ``vehicles``: ``{actor id: {location [x, y, z], center [dx, dy, dz], extent [half l, half w,
  half h], angle [roll, yaw, pitch]}}``, the vehicles with at least one lidar point on them; the
  box centre is ``location + center`` (OpenCOOD adds the offset in world axes);
- optional ``true_ego_pos`` / ``predicted_ego_pos``: the vehicle's true pose and the pose its
  GNSS-based localization reported, same six numbers.

Everything is converted to right-handed frames (:mod:`freealign.datasets.carla`: y -> -y, yaw ->
-yaw, the same conjugation for poses and boxes). Per frame and CAV:

- ``boxes`` = ``gt_boxes``: the listed vehicles except the CAV itself, ``(N, 7)`` in the CAV's
  right-handed lidar frame; **OPV2V has no detections**, so the boxes to align are the ground
  truth (scores 1.0, labels :data:`~freealign.datasets.labels.CAR`: the datasets annotate
  vehicles only); ``gt_ids`` are the CARLA actor ids, the same vehicle having the same id in
  every CAV;
- ``T_global_from_agent``: ``(4, 4)`` right-handed pose of the lidar in the world;
- ``gnss_T_global_from_agent``: where both ego poses are given, the lidar pose the GNSS implies,
  ``predicted_ego_pos @ inv(true_ego_pos) @ lidar_pose`` (the lidar is rigidly mounted);
  otherwise None;
- ``timestamp_s`` (= :attr:`Frame.time_s`): frame number times the CARLA step. OPV2V frame
  numbers count CARLA's fixed simulation steps of 0.05 s (20 Hz) and the data are saved every
  second step (``000068``, ``000070``, ...: 10 Hz, 0.1 s apart), so ``timestamp_s =
  int(stem) * 0.05``; the step is read from the scenario's ``data_protocol.yaml``
  (``world.fixed_delta_seconds``) where that file gives it. All CAVs of a scenario share
  CARLA's clock.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freealign._validation import as_boxes
from freealign.datasets._parse import expect, number, number_array, rigid_inverse
from freealign.datasets._yaml import load_yaml
from freealign.datasets.carla import carla_box_in_frame, carla_pose_matrix
from freealign.datasets.labels import CAR
from freealign.datasets.records import AgentFrame, Frame

__all__ = ["OPV2V_STEP_S", "load_opv2v"]

logger = logging.getLogger(__name__)

OPV2V_STEP_S = 0.05
"""CARLA's fixed simulation step in OPV2V / V2XSet (s): the time of one frame-number unit."""

_FRAME_FILE = re.compile(r"^\d+\.yaml$")


def _frame_files(folder: Path) -> dict[str, Path]:
    return {p.stem: p for p in folder.iterdir() if p.is_file() and _FRAME_FILE.match(p.name)}


def _cav_folders(base: Path) -> list[Path]:
    """CAV folders (holding ``<frame>.yaml`` files) 1, 2 or 3 levels below ``base`` (``base`` is
    a scenario, a split or the dataset root): the shallowest level that has any."""
    for depth in (1, 2, 3):
        found = [p for p in base.glob("/".join(["*"] * depth))
                 if p.is_dir() and _frame_files(p)]
        if found:
            return sorted(found)
    return []


def _step_s(scenario: Path, where: str) -> float:
    """``world.fixed_delta_seconds`` of the scenario's ``data_protocol.yaml``, else 0.05 s."""
    protocol = scenario / "data_protocol.yaml"
    if not protocol.is_file():
        return OPV2V_STEP_S
    try:
        data = load_yaml(protocol, f"{where}/data_protocol.yaml")
        world = data.get("world") if isinstance(data, dict) else None
        value = world.get("fixed_delta_seconds") if isinstance(world, dict) else None
        if value is None:
            return OPV2V_STEP_S
        step = number(value, f"{where}/data_protocol.yaml: world.fixed_delta_seconds")
        if step <= 0:
            raise ValueError(f"{where}/data_protocol.yaml: fixed_delta_seconds must be > 0")
    except ValueError as exc:
        logger.warning("%s; using the OPV2V step of %.2f s", exc, OPV2V_STEP_S)
        return OPV2V_STEP_S
    return step


def _pose(data: dict[str, Any], key: str, where: str) -> NDArray[np.float64]:
    return carla_pose_matrix(
        number_array(data[key], f"{where}: {key} [x, y, z, roll, yaw, pitch]", (6,))
    )


def _vehicle_box(vehicle: Any, T_lidar_from_world: NDArray[np.float64], where: str
                 ) -> NDArray[np.float64]:
    expect(vehicle, dict, where, "a mapping")
    try:
        location, extent, angle = vehicle["location"], vehicle["extent"], vehicle["angle"]
    except KeyError as exc:
        raise ValueError(f"{where}: missing field {exc.args[0]!r}") from exc
    center = vehicle.get("center", [0.0, 0.0, 0.0])
    ext = number_array(extent, f"{where}: extent", (3,))
    if np.any(ext <= 0):
        raise ValueError(f"{where}: extent: expected positive half sizes, got {ext.tolist()}")
    return carla_box_in_frame(
        T_lidar_from_world,
        number_array(location, f"{where}: location", (3,)),
        number_array(center, f"{where}: center", (3,)),
        ext,
        number_array(angle, f"{where}: angle [roll, yaw, pitch]", (3,)),
    )


def _actor_ids(keys: list[Any]) -> NDArray[np.int64] | None:
    try:
        return np.array([int(k) for k in keys], dtype=np.int64)
    except (TypeError, ValueError):
        return None


def _cav_agent(path: Path, cav_id: str, where: str, time_s: float) -> AgentFrame:
    data = expect(load_yaml(path, where), dict, where, "a YAML mapping")
    if "lidar_pose" not in data:
        raise ValueError(f"{where}: missing field 'lidar_pose'")
    T_world_from_lidar = _pose(data, "lidar_pose", where)
    T_lidar_from_world = rigid_inverse(T_world_from_lidar)
    vehicles = expect(data.get("vehicles") or {}, dict, f"{where}: vehicles",
                      "a mapping of actor id -> vehicle")
    keys = [k for k in vehicles if str(k) != cav_id]
    rows = [_vehicle_box(vehicles[k], T_lidar_from_world, f"{where}: vehicles[{k}]")
            for k in keys]
    boxes = as_boxes(np.array(rows) if rows else np.zeros((0, 7)), f"{where}: vehicles")
    gnss = None
    if data.get("predicted_ego_pos") is not None and data.get("true_ego_pos") is not None:
        gnss = (_pose(data, "predicted_ego_pos", where)
                @ rigid_inverse(_pose(data, "true_ego_pos", where)) @ T_world_from_lidar)
    n = len(boxes)
    return AgentFrame(
        agent_id=cav_id,
        boxes=boxes,
        scores=np.ones(n),
        labels=np.full(n, CAR, dtype=np.int64),
        gt_boxes=boxes.copy(),
        gt_labels=np.full(n, CAR, dtype=np.int64),
        T_global_from_agent=T_world_from_lidar,
        timestamp_s=time_s,
        gnss_T_global_from_agent=gnss,
        gt_ids=_actor_ids(keys),
    )


def _agent_order(cav_id: str) -> tuple[int, int | str]:
    try:
        return (0, int(cav_id))
    except ValueError:
        return (1, cav_id)


def load_opv2v(root: str | Path, split: str | None = None, *,
               step_s: float | None = None) -> Iterator[Frame]:
    """Yield the frames of an OPV2V / V2XSet folder, scenario by scenario, in frame order.

    Args:
        root: the dataset root (holding ``train``, ``validate``, ``test``...), one split folder,
            or one scenario folder.
        split: a split folder under ``root`` (``"train"``...); None loads whatever ``root``
            holds.
        step_s: seconds per frame-number unit; None reads the scenario's
            ``data_protocol.yaml`` and falls back to :data:`OPV2V_STEP_S` (0.05 s).

    Each yielded :class:`Frame` has ``scene`` = the scenario's position in sorted order (over
    all splits loaded), ``frame`` = the frame number, ``name`` = ``"<split>/<scenario>/<frame>"``
    relative to ``root``, and one agent per CAV folder holding that frame (module docstring).

    Raises:
        ValueError: no frame files under the folder, or a file is malformed (the message names
            the file, and the line where the YAML parser knows it).
    """
    root = Path(root)
    base = root / split if split is not None else root
    if not base.is_dir():
        raise ValueError(f"expected an OPV2V folder, got {str(base)!r} (not a folder)")
    if step_s is not None and not (np.isfinite(step_s) and step_s > 0):
        raise ValueError(f"step_s: expected None or a finite number > 0, got {step_s!r}")
    scenarios: dict[Path, list[Path]] = {}
    for cav in _cav_folders(base):
        scenarios.setdefault(cav.parent, []).append(cav)
    if not scenarios:
        raise ValueError(f"no OPV2V frame files (<scenario>/<cav id>/<frame>.yaml) under "
                         f"{str(base)!r}")
    for scene, scenario in enumerate(sorted(scenarios)):
        rel = scenario.relative_to(root).as_posix() if scenario != root else root.name
        step = step_s if step_s is not None else _step_s(scenario, rel)
        files = {cav.name: _frame_files(cav) for cav in scenarios[scenario]}
        cav_ids = sorted(files, key=_agent_order)
        for stem in sorted({s for f in files.values() for s in f}, key=int):
            time_s = int(stem) * step
            agents = {
                cav_id: _cav_agent(files[cav_id][stem], cav_id, f"{rel}/{cav_id}/{stem}.yaml",
                                   time_s)
                for cav_id in cav_ids if stem in files[cav_id]
            }
            yield Frame(scene, int(stem), agents, time_s=time_s, name=f"{rel}/{stem}")
