"""V2X-Sim detections in the JSON Lines layout of the V2X-Sim export (docs/datasets.md) (one frame per line),
and the same layout as ``freealign simulate`` writes it.

Each line: ``{"scene": int, "frame": int, "agents": {id: {"T_global_from_agent": 4x4,
"gt_boxes": [[x, y, z, l, w, h, yaw, class], ...], "pred_boxes": [[x, y, z, l, w, h, yaw], ...],
"pred_scores": [...], "pred_labels": [...]}}}``, boxes in the agent's lidar frame.

Optional fields (written by the simulator; absent or ``null`` in the V2X-Sim export):

- per frame ``"time_s"``: simulation time of the frame (s) -> :attr:`Frame.time_s`;
- per agent ``"timestamp_s"``: the instant on the agent's own clock (s), clock offset included
  -> :attr:`AgentFrame.timestamp_s`;
- per agent ``"gnss_T_global_from_agent"``: ``(4, 4)`` pose the agent's GNSS reported (noise or
  attack included; a rigid transform) -> :attr:`AgentFrame.gnss_T_global_from_agent`;
- per agent ``"gt_ids"``: one integer object id per ground-truth box -> :attr:`AgentFrame.gt_ids`;
- per agent ``"own_box"``: ``[x, y, z, l, w, h, yaw]`` of the agent's own vehicle in its frame
  -> :attr:`AgentFrame.own_box`.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from freealign._validation import as_boxes, as_finite_array, as_per_box
from freealign.datasets._parse import rigid_4x4
from freealign.datasets.records import AgentFrame, Frame, agent_pairs

__all__ = ["AgentFrame", "Frame", "agent_pairs", "frame_to_record", "load_v2xsim"]

GNSS_ROTATION_ATOL = 1e-4
"""Tolerance on the orthonormality of a GNSS pose's rotation (written by a program, not by hand)."""


def _optional_seconds(record: dict[str, Any], key: str, where: str) -> float | None:
    value = record.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise ValueError(f"{where}: {key}: expected a finite number of seconds, got {value!r}")
    return float(value)


def _optional_gnss(record: dict[str, Any], where: str) -> NDArray[np.float64] | None:
    value = record.get("gnss_T_global_from_agent")
    if value is None:
        return None
    name = f"{where}: gnss_T_global_from_agent"
    return rigid_4x4(as_finite_array(value, name), name, GNSS_ROTATION_ATOL)


def _optional_ids(record: dict[str, Any], n: int, where: str) -> NDArray[np.int64] | None:
    value = record.get("gt_ids")
    if value is None:
        return None
    return as_per_box(value, n, f"{where}: gt_ids", int)


def _optional_own_box(record: dict[str, Any], where: str) -> NDArray[np.float64] | None:
    value = record.get("own_box")
    if value is None:
        return None
    row = as_finite_array(value, f"{where}: own_box")
    if row.shape != (7,):
        raise ValueError(f"{where}: own_box: expected [x, y, z, l, w, h, yaw], got shape "
                         f"{row.shape}")
    return as_boxes(row[None], f"{where}: own_box")[0]


def _agent(agent_id: str, record: object, where: str) -> AgentFrame:
    if not isinstance(record, dict):
        # ValueError, not TypeError: a malformed file is bad input (docs/design.md section 2)
        raise ValueError(  # noqa: TRY004
            f"{where}: expected a JSON object, got {type(record).__name__}"
        )
    try:
        T_raw = record["T_global_from_agent"]
        pred = record["pred_boxes"]
    except KeyError as exc:
        raise ValueError(f"{where}: missing field {exc.args[0]!r}") from exc
    T = as_finite_array(T_raw, f"{where}: T_global_from_agent")
    if T.shape != (4, 4):
        raise ValueError(f"{where}: T_global_from_agent: expected (4, 4), got {T.shape}")
    boxes = as_boxes(pred, f"{where}: pred_boxes")
    n = len(boxes)
    scores = record.get("pred_scores")
    labels = record.get("pred_labels")
    scores = as_per_box(np.ones(n) if scores is None else scores, n, f"{where}: pred_scores",
                        float)
    labels = as_per_box(np.zeros(n, dtype=np.int64) if labels is None else labels, n,
                        f"{where}: pred_labels", int)
    gt = as_finite_array(record.get("gt_boxes") or [], f"{where}: gt_boxes")
    if gt.size == 0:
        gt = np.zeros((0, 8))
    if gt.ndim != 2 or gt.shape[1] != 8:
        raise ValueError(
            f"{where}: gt_boxes: expected shape (G, 8) [x, y, z, l, w, h, yaw, class], "
            f"got {gt.shape}"
        )
    return AgentFrame(
        agent_id=agent_id,
        boxes=boxes,
        scores=scores,
        labels=labels,
        gt_boxes=as_boxes(gt[:, :7], f"{where}: gt_boxes"),
        gt_labels=as_per_box(gt[:, 7], len(gt), f"{where}: gt_boxes class", int),
        T_global_from_agent=T,
        timestamp_s=_optional_seconds(record, "timestamp_s", where),
        gnss_T_global_from_agent=_optional_gnss(record, where),
        gt_ids=_optional_ids(record, len(gt), where),
        own_box=_optional_own_box(record, where),
    )


def _frame(line: str, where: str) -> Frame:
    try:
        record = json.loads(line)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{where}: not valid JSON ({exc.msg})") from exc
    if not isinstance(record, dict) or not isinstance(record.get("agents"), dict):
        raise ValueError(  # noqa: TRY004 (bad input is a ValueError, docs/design.md)
            f"{where}: expected an object with 'scene', 'frame' and an 'agents' object"
        )
    try:
        scene, frame = int(record["scene"]), int(record["frame"])
    except KeyError as exc:
        raise ValueError(f"{where}: missing field {exc.args[0]!r}") from exc
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: scene and frame must be integers") from exc
    agents = {
        str(key): _agent(str(key), value, f"{where} agent {key}")
        for key, value in record["agents"].items()
    }
    return Frame(scene, frame, agents, time_s=_optional_seconds(record, "time_s", where),
                 name=where)


def load_v2xsim(path: str | Path) -> Iterator[Frame]:
    """Yield the frames of one ``.jsonl`` file, or of every ``*.jsonl`` in a folder (sorted).

    :attr:`Frame.name` is ``"<file name>:<line>"``.

    Raises:
        ValueError: the path holds no ``.jsonl`` file, or a line is malformed (the message names
            the file and line).
    """
    path = Path(path)
    files = sorted(path.glob("*.jsonl")) if path.is_dir() else [path]
    if not files or not all(f.is_file() for f in files):
        raise ValueError(f"expected a .jsonl file or a folder of them, got {str(path)!r}")
    for file in files:
        with file.open() as handle:
            for number, line in enumerate(handle, start=1):
                if line.strip():
                    yield _frame(line, f"{file.name}:{number}")


def _rows(array: NDArray[np.generic] | None) -> list[Any] | None:
    return None if array is None else np.asarray(array).tolist()


def frame_to_record(frame: Frame) -> dict[str, Any]:
    """The JSON-serialisable line of ``frame`` in this module's layout (the inverse of
    :func:`load_v2xsim` for one line): ``boxes`` -> ``pred_boxes``, ground truth with its
    class as the 8th column, and the optional fields where they are set."""
    agents: dict[str, Any] = {}
    for agent_id, a in frame.agents.items():
        gt = np.column_stack([a.gt_boxes, a.gt_labels]) if len(a.gt_boxes) else np.zeros((0, 8))
        record: dict[str, Any] = {
            "T_global_from_agent": _rows(a.T_global_from_agent),
            "gt_boxes": _rows(gt),
            "pred_boxes": _rows(a.boxes),
            "pred_scores": _rows(a.scores),
            "pred_labels": _rows(a.labels),
        }
        if a.timestamp_s is not None:
            record["timestamp_s"] = float(a.timestamp_s)
        if a.gnss_T_global_from_agent is not None:
            record["gnss_T_global_from_agent"] = _rows(a.gnss_T_global_from_agent)
        if a.gt_ids is not None:
            record["gt_ids"] = _rows(a.gt_ids)
        if a.own_box is not None:
            record["own_box"] = _rows(a.own_box)
        agents[agent_id] = record
    out: dict[str, Any] = {"scene": int(frame.scene), "frame": int(frame.frame)}
    if frame.time_s is not None:
        out["time_s"] = float(frame.time_s)
    out["agents"] = agents
    return out
