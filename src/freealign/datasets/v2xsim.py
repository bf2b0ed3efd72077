"""V2X-Sim detections in the JSON Lines layout of ``shared/data/v2xsim`` (one frame per line).

Each line: ``{"scene": int, "frame": int, "agents": {id: {"T_global_from_agent": 4x4,
"gt_boxes": [[x, y, z, l, w, h, yaw, class], ...], "pred_boxes": [[x, y, z, l, w, h, yaw], ...],
"pred_scores": [...], "pred_labels": [...]}}}``, boxes in the agent's lidar frame.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from freealign._validation import as_boxes, as_finite_array, as_per_box
from freealign.geometry import se2_from_4x4, se2_inverse

__all__ = ["AgentFrame", "Frame", "agent_pairs", "load_v2xsim"]


@dataclass(frozen=True)
class AgentFrame:
    """One agent's view of one frame.

    Attributes:
        agent_id: the agent's id in the file (``"0"`` is V2X-Sim's roadside unit).
        boxes: detections ``(N, 7)`` in the agent's frame.
        scores: detection confidences ``(N,)``.
        labels: detector class ids ``(N,)``.
        gt_boxes: ground truth ``(G, 7)`` in the agent's frame.
        gt_labels: ground-truth classes ``(G,)`` (1 car, 2 other).
        T_global_from_agent: ``(4, 4)`` pose of the agent in the scene's global frame.
    """

    agent_id: str
    boxes: NDArray[np.float64]
    scores: NDArray[np.float64]
    labels: NDArray[np.int64]
    gt_boxes: NDArray[np.float64]
    gt_labels: NDArray[np.int64]
    T_global_from_agent: NDArray[np.float64]

    @property
    def pose(self) -> NDArray[np.float64]:
        """``(3, 3)`` SE(2) ``T_global_from_agent`` projected onto the ground plane."""
        return se2_from_4x4(self.T_global_from_agent)


@dataclass(frozen=True)
class Frame:
    """All agents of one frame (captured at the same instant)."""

    scene: int
    frame: int
    agents: dict[str, AgentFrame]


def _agent(agent_id: str, record: object, where: str) -> AgentFrame:
    if not isinstance(record, dict):
        # ValueError, not TypeError: a malformed file is bad input (DESIGN.md section 2)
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
    )


def load_v2xsim(path: str | Path) -> Iterator[Frame]:
    """Yield the frames of one ``.jsonl`` file, or of every ``*.jsonl`` in a folder (sorted).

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
                if not line.strip():
                    continue
                where = f"{file.name}:{number}"
                try:
                    record = json.loads(line)
                except json.JSONDecodeError as exc:
                    raise ValueError(f"{where}: not valid JSON ({exc.msg})") from exc
                if not isinstance(record, dict) or not isinstance(record.get("agents"), dict):
                    raise ValueError(  # noqa: TRY004 (bad input is a ValueError, DESIGN.md)
                        f"{where}: expected an object with 'scene', 'frame' and an 'agents' "
                        "object"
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
                yield Frame(scene, frame, agents)


def agent_pairs(frame: Frame) -> Iterator[tuple[AgentFrame, AgentFrame, NDArray[np.float64]]]:
    """Every ordered pair (ego, collaborator) of distinct agents, with the true
    ``(3, 3)`` ``T_ego_from_collab``.

    Each agent's pose is projected onto the ground plane first (:attr:`AgentFrame.pose`), then
    ``T_ego_from_collab = inv(ego.pose) @ collab.pose``. For level agents this equals
    ``inv(T_global_from_agent[ego]) @ T_global_from_agent[collab]`` projected to SE(2); where an
    agent is pitched or rolled (up to ~11 deg in V2X-Sim) projecting the composed 4x4 instead
    would leak the agents' height difference times the sine of the tilt into the planar
    translation (up to ~1.9 m between a 7 m roadside unit and a pitched car), and
    ``T_a_from_b`` would no longer be the inverse of ``T_b_from_a``.
    """
    ids = sorted(frame.agents)
    for a in ids:
        for b in ids:
            if a == b:
                continue
            ego, collab = frame.agents[a], frame.agents[b]
            yield ego, collab, se2_inverse(ego.pose) @ collab.pose
