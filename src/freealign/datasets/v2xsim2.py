"""V2X-Sim 2.0 in its released nuScenes format (docs/datasets.md).

The release is a nuScenes table set (``<root>/<version>/*.json``, version ``v2.0`` for the full
release, ``v1.0-mini`` for the mini one) in which **all agents of a scene share its scenes and
samples**: one ``sample`` per keyframe (5 Hz) holds every agent's sensors, told apart by the
channel suffix, ``LIDAR_TOP_id_<k>`` for agent ``k`` (``0`` the roadside unit, ``1``... the
vehicles); each agent's ``sample_data`` has its own ``ego_pose`` and ``calibrated_sensor``.
The annotations (``sample_annotation``) belong to the sample, in the global frame, shared by
all agents.

Read per sample and agent (one :class:`~freealign.datasets.records.AgentFrame` per
``LIDAR_TOP_id_<k>`` key frame):

- ``T_global_from_agent`` = ``ego_pose @ calibrated_sensor`` of the agent's lidar sample data
  (nuScenes translations in metres, quaternions ``[w, x, y, z]``): lidar frame -> global frame,
  both right-handed, x forward, z up;
- ``timestamp_s``: the lidar sample data's ``timestamp`` (microseconds) / 1e6;
  :attr:`Frame.time_s` the sample's;
- ``gt_boxes``: the sample's annotations moved into the agent's lidar frame (centre
  ``translation``; ``size`` is nuScenes' ``[w, l, h]``, turned into ``l, w, h``; yaw the heading
  of the box's x axis projected onto the lidar's ground plane), those whose centre lies within
  ``gt_range_m`` of the lidar (ground distance); labels from the category name
  (:func:`freealign.datasets.labels.nuscenes_label`), ``gt_ids`` the instance's index in the
  ``instance`` table (the same object has the same id in every agent);
- ``boxes``: the agent's saved detections for this sample where a detections file is given
  (format below), else the ground truth (scores 1.0).

**Detections file** (JSON): ``{"<sample token>": {"<agent id>": {"boxes": [[x, y, z, l, w, h,
yaw], ...], "scores": [...], "labels": [...]}}}``, boxes in that agent's lidar frame
(``LIDAR_TOP_id_<agent id>``), conventions of docs/design.md section 2; ``scores`` (default 1.0)
and ``labels`` (default :data:`~freealign.datasets.labels.CAR`) optional. With a detections
file, an agent of a sample that the file does not list is left out of that frame (it has no
saved detections); a sample the file does not list at all is skipped.

The tables are read with the ``nuscenes-devkit`` when it is given (``source`` a
``nuscenes.nuscenes.NuScenes``: the loader uses its ``scene`` list and ``get``); from a folder
the loader reads the same tables itself (:class:`NuScenesTables`, the few lookups of the
devkit it needs), so the core install reads the release too.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from freealign._validation import as_boxes, as_per_box
from freealign.datasets._parse import (
    check_rotation,
    expect,
    from_rotation_translation,
    number_array,
    read_json,
    rigid_inverse,
)
from freealign.datasets.labels import CAR, nuscenes_label
from freealign.datasets.records import AgentFrame, Frame

__all__ = [
    "GT_RANGE_M",
    "LIDAR_CHANNEL",
    "NuScenesLike",
    "NuScenesTables",
    "load_v2xsim2",
    "quaternion_matrix",
    "read_detections_file",
]

GT_RANGE_M = 70.0
"""Ground-truth boxes kept per agent: centres within this ground distance (m) of its lidar.
V2X-Sim annotates every object of the scene in every sample; the detections the V2X-Sim export
(docs/datasets.md) holds reach about 70 m."""

LIDAR_CHANNEL = re.compile(r"^LIDAR_TOP_id_(\d+)$")
"""An agent's lidar channel; the group is the agent id."""

TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
          "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")
"""The tables of a nuScenes release (the devkit loads all of them)."""


class NuScenesLike(Protocol):
    """The part of ``nuscenes.nuscenes.NuScenes`` the loader uses: ``scene`` (the scene
    records), ``get(table, token)`` (a record, with the devkit's additions: a sample's
    ``data`` {channel: sample data token} and ``anns``, a sample data's ``channel``, an
    annotation's ``category_name``) and ``getind(table, token)`` (its position in the table)."""

    scene: list[dict[str, Any]]

    def get(self, table_name: str, token: str) -> dict[str, Any]: ...

    def getind(self, table_name: str, token: str) -> int: ...


class NuScenesTables:
    """The tables of a nuScenes-format release read from ``<root>/<version>/<table>.json``,
    with the lookups of the devkit the loader needs (:class:`NuScenesLike`).

    As the devkit does, each key-frame sample data is listed in its sample's ``data`` under its
    sensor's channel, each sample data gets ``channel``, each annotation is listed in its
    sample's ``anns`` and gets its category's name as ``category_name``.

    Raises:
        ValueError: a table is missing or malformed, a token refers to nothing.
    """

    def __init__(self, root: str | Path, version: str = "v2.0"):
        self.root = Path(root)
        self.version = version
        folder = self.root / version
        if not folder.is_dir():
            raise ValueError(f"expected the nuScenes tables in {str(folder)!r} (not a folder)")
        self._tables: dict[str, list[dict[str, Any]]] = {}
        self._index: dict[str, dict[str, int]] = {}
        for name in TABLES:
            rel = f"{version}/{name}.json"
            records = expect(read_json(self.root / rel, rel), list, rel, "a list of records")
            index = {}
            for k, record in enumerate(records):
                expect(record, dict, f"{rel}[{k}]", "an object")
                index[expect(record.get("token"), str, f"{rel}[{k}]: token", "a string")] = k
            self._tables[name], self._index[name] = records, index
        self._reverse_index()

    @property
    def scene(self) -> list[dict[str, Any]]:
        """The scene records, in file order."""
        return self._tables["scene"]

    def getind(self, table_name: str, token: str) -> int:
        """Position of ``token`` in ``table_name``."""
        try:
            return self._index[table_name][token]
        except KeyError:
            raise ValueError(f"{self.version}/{table_name}.json: no record with token "
                             f"{token!r}") from None

    def get(self, table_name: str, token: str) -> dict[str, Any]:
        """The record of ``token`` in ``table_name``."""
        return self._tables[table_name][self.getind(table_name, token)]

    def _field(self, record: dict[str, Any], key: str, table: str) -> Any:
        try:
            return record[key]
        except KeyError:
            raise ValueError(f"{self.version}/{table}.json: record {record.get('token')!r} has "
                             f"no field {key!r}") from None

    def _reverse_index(self) -> None:
        for sample in self._tables["sample"]:
            sample["data"], sample["anns"] = {}, []
        for sd in self._tables["sample_data"]:
            cs = self.get("calibrated_sensor",
                          self._field(sd, "calibrated_sensor_token", "sample_data"))
            sensor = self.get("sensor", self._field(cs, "sensor_token", "calibrated_sensor"))
            sd["channel"] = self._field(sensor, "channel", "sensor")
            if self._field(sd, "is_key_frame", "sample_data"):
                sample = self.get("sample", self._field(sd, "sample_token", "sample_data"))
                sample["data"][sd["channel"]] = sd["token"]
        for ann in self._tables["sample_annotation"]:
            instance = self.get("instance",
                                self._field(ann, "instance_token", "sample_annotation"))
            category = self.get("category", self._field(instance, "category_token", "instance"))
            ann["category_name"] = self._field(category, "name", "category")
            self.get("sample", self._field(ann, "sample_token", "sample_annotation"))[
                "anns"].append(ann["token"])


def quaternion_matrix(q: Any, where: str) -> NDArray[np.float64]:
    """``(3, 3)`` rotation of a nuScenes quaternion ``[w, x, y, z]`` (normalised)."""
    w, x, y, z = number_array(q, where, (4,))
    n = np.sqrt(w * w + x * x + y * y + z * z)
    if not n > 0:
        raise ValueError(f"{where}: expected a non-zero quaternion [w, x, y, z], got {q!r}")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _pose(record: dict[str, Any], where: str) -> NDArray[np.float64]:
    """``(4, 4)`` of a record with ``translation`` ``[x, y, z]`` and ``rotation`` ``[w, x, y, z]``."""
    try:
        t, q = record["translation"], record["rotation"]
    except KeyError as exc:
        raise ValueError(f"{where}: missing field {exc.args[0]!r}") from exc
    R = check_rotation(quaternion_matrix(q, f"{where}: rotation"), f"{where}: rotation")
    return from_rotation_translation(R, number_array(t, f"{where}: translation", (3,)))


def read_detections_file(path: str | Path) -> dict[str, dict[str, tuple[NDArray, NDArray, NDArray]]]:
    """The detections file of the module docstring: sample token -> agent id -> ``(boxes
    (N, 7), scores (N,), labels (N,))``.

    Raises:
        ValueError: not that layout; the message names the sample and agent.
    """
    path = Path(path)
    data = expect(read_json(path, str(path)), dict, str(path),
                  "an object {sample token: {agent id: {boxes, scores, labels}}}")
    out: dict[str, dict[str, tuple[NDArray, NDArray, NDArray]]] = {}
    for token, agents in data.items():
        where = f"{path}: sample {token}"
        expect(agents, dict, where, "an object {agent id: {boxes, scores, labels}}")
        out[token] = {}
        for agent_id, record in agents.items():
            at = f"{where} agent {agent_id}"
            expect(record, dict, at, "an object {boxes, scores, labels}")
            if "boxes" not in record:
                raise ValueError(f"{at}: missing field 'boxes'")
            boxes = as_boxes(record["boxes"], f"{at}: boxes")
            n = len(boxes)
            scores = as_per_box(record.get("scores", np.ones(n)), n, f"{at}: scores", float)
            labels = as_per_box(record.get("labels", np.full(n, CAR)), n, f"{at}: labels", int)
            out[token][str(agent_id)] = (boxes, scores, labels)
    return out


def _gt(tables: NuScenesLike, sample: dict[str, Any], T_agent_from_global: NDArray[np.float64],
        gt_range_m: float | None, where: str
        ) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.int64]]:
    rows, labels, ids = [], [], []
    for token in sample["anns"]:
        ann = tables.get("sample_annotation", token)
        at = f"{where}: sample_annotation {token}"
        w, length, h = number_array(ann.get("size"), f"{at}: size [w, l, h]", (3,))
        T = T_agent_from_global @ _pose(ann, at)
        x, y, z = T[:3, 3]
        if gt_range_m is not None and np.hypot(x, y) > gt_range_m:
            continue
        yaw = float(np.arctan2(T[1, 0], T[0, 0]))
        rows.append([x, y, z, length, w, h, yaw])
        labels.append(nuscenes_label(str(ann["category_name"])))
        ids.append(tables.getind("instance", ann["instance_token"]))
    boxes = as_boxes(np.array(rows) if rows else np.zeros((0, 7)), f"{where}: annotations")
    return boxes, np.array(labels, dtype=np.int64), np.array(ids, dtype=np.int64)


def _scene_number(scene: dict[str, Any], index: int) -> int:
    match = re.search(r"(\d+)$", str(scene.get("name", "")))
    return int(match.group(1)) if match else index


def _agents(sample: dict[str, Any]) -> list[tuple[str, str]]:
    """``(agent id, lidar sample data token)`` of a sample, by agent id."""
    found = []
    for channel, token in sample["data"].items():
        match = LIDAR_CHANNEL.match(channel)
        if match:
            found.append((int(match.group(1)), token))
    return [(str(k), token) for k, token in sorted(found)]


def load_v2xsim2(source: str | Path | NuScenesLike, *, version: str = "v2.0",
                 detections: str | Path | None = None,
                 gt_range_m: float | None = GT_RANGE_M) -> Iterator[Frame]:
    """Yield one :class:`Frame` per sample of a V2X-Sim 2.0 release, scene by scene (scene
    table order), samples in time order (module docstring for boxes, poses and times).

    Args:
        source: the release root (holding ``<version>/``), or a loaded
            ``nuscenes.nuscenes.NuScenes`` of it.
        version: the table folder (``"v2.0"``, ``"v1.0-mini"``); only with a root path.
        detections: the detections file (module docstring); None: the ground truth.
        gt_range_m: ground distance (m) of the ground truth kept per agent; None keeps every
            annotation of the sample.

    Each frame has ``scene`` = the number ending the scene's name (``"scene_5"`` -> 5; its
    position in the scene table where the name ends in none), ``frame`` = the sample's position
    in the scene (0 first), ``name`` = ``"<scene name> sample <k> (<sample token>)"``.

    Raises:
        ValueError: a missing or malformed table, a broken sample chain, a malformed
            detections file.
    """
    if gt_range_m is not None and not (np.isfinite(gt_range_m) and gt_range_m > 0):
        raise ValueError(f"gt_range_m: expected None or a number > 0, got {gt_range_m!r}")
    tables: NuScenesLike = (NuScenesTables(source, version)
                            if isinstance(source, (str, Path)) else source)
    saved = read_detections_file(detections) if detections is not None else None
    for index, scene in enumerate(tables.scene):
        token, k, seen = scene.get("first_sample_token", ""), 0, set()
        while token:
            if token in seen:
                raise ValueError(f"scene {scene.get('name')!r}: the sample chain loops at "
                                 f"{token!r}")
            seen.add(token)
            sample = tables.get("sample", token)
            frame = _frame(tables, scene, index, k, sample, saved, gt_range_m)
            if frame is not None:
                yield frame
            token, k = sample.get("next", ""), k + 1


def _frame(tables: NuScenesLike, scene: dict[str, Any], index: int, k: int,
           sample: dict[str, Any], saved: dict | None, gt_range_m: float | None
           ) -> Frame | None:
    name = f"{scene.get('name', index)} sample {k} ({sample['token']})"
    if saved is not None and sample["token"] not in saved:
        return None
    agents = {}
    for agent_id, sd_token in _agents(sample):
        if saved is not None and agent_id not in saved[sample["token"]]:
            continue
        sd = tables.get("sample_data", sd_token)
        where = f"{name}: agent {agent_id}"
        T = (_pose(tables.get("ego_pose", sd["ego_pose_token"]), f"{where}: ego_pose")
             @ _pose(tables.get("calibrated_sensor", sd["calibrated_sensor_token"]),
                     f"{where}: calibrated_sensor"))
        gt, gt_labels, gt_ids = _gt(tables, sample, rigid_inverse(T), gt_range_m, where)
        if saved is not None:
            boxes, scores, labels = saved[sample["token"]][agent_id]
        else:
            boxes, scores, labels = gt.copy(), np.ones(len(gt)), gt_labels.copy()
        agents[agent_id] = AgentFrame(
            agent_id=agent_id, boxes=boxes, scores=scores, labels=labels, gt_boxes=gt,
            gt_labels=gt_labels, T_global_from_agent=T,
            timestamp_s=float(sd["timestamp"]) / 1e6, gt_ids=gt_ids)
    return Frame(_scene_number(scene, index), k, agents,
                 time_s=float(sample["timestamp"]) / 1e6, name=name)
