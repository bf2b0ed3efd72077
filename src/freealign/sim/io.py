"""Write simulated frames in the V2X-Sim JSON Lines layout of the V2X-Sim export (docs/datasets.md) (one file per
scene, one frame per line), extended with timing and GNSS, readable by
:func:`freealign.datasets.load_v2xsim`.

Each line::

    {"scene": int, "frame": int, "time_s": float, "network": str, "agents": {id: {
        "T_global_from_agent": 4x4,                       # true pose
        "gt_boxes": [[x, y, z, l, w, h, yaw, class], ...],
        "pred_boxes": [[x, y, z, l, w, h, yaw], ...], "pred_scores": [...], "pred_labels": [...],
        "timestamp_s": float,                             # capture instant, agent's own clock
        "gnss_T_global_from_agent": 4x4,                  # reported pose (noise / attack)
        "own_box": [x, y, z, l, w, h, yaw],               # the vehicle itself (no RSU)
        "kind": "vehicle" | "rsu", "capture_time_s": float,   # capture instant, true time
        "latency_s": float, "gnss_spoofed": bool}}}

``time_s`` is the frame's true time (s); boxes are in the agent's frame (m, rad). The field
names ``time_s``, ``timestamp_s``, ``gnss_T_global_from_agent`` and ``own_box`` are the ones
the loaders read; ``network``, ``kind``, ``capture_time_s``, ``latency_s`` and ``gnss_spoofed`` are extra
truth for experiments.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

from freealign.sim.records import SimFrame

__all__ = ["frame_record", "scene_file_name", "write_scenes"]

BOX_DECIMALS = 4
"""Boxes are written to 0.1 mm / 1e-4 rad, like the V2X-Sim export."""
POSE_DECIMALS = 9


def _rows(a: np.ndarray, decimals: int) -> list:
    return np.round(np.asarray(a, dtype=np.float64), decimals).tolist()


def frame_record(sim_frame: SimFrame) -> dict[str, Any]:
    """The JSON object of one frame (see the module docstring)."""
    f = sim_frame.frame
    agents: dict[str, Any] = {}
    for aid, a in f.agents.items():
        t = sim_frame.truth[aid]
        gt = np.column_stack([a.gt_boxes, a.gt_labels]) if len(a.gt_boxes) else np.zeros((0, 8))
        agents[aid] = {
            "T_global_from_agent": _rows(a.T_global_from_agent, POSE_DECIMALS),
            "gt_boxes": _rows(gt, BOX_DECIMALS),
            "pred_boxes": _rows(a.boxes, BOX_DECIMALS),
            "pred_scores": _rows(a.scores, BOX_DECIMALS),
            "pred_labels": np.asarray(a.labels, dtype=np.int64).tolist(),
            "timestamp_s": round(float(t.timestamp_s), 6),
            "gnss_T_global_from_agent": _rows(t.gnss_T_global_from_agent, POSE_DECIMALS),
            "kind": t.kind,
            "capture_time_s": round(float(t.capture_time_s), 6),
            "latency_s": round(float(t.latency_s), 6),
            "gnss_spoofed": bool(t.gnss_spoofed),
        }
        if a.own_box is not None:
            agents[aid]["own_box"] = _rows(a.own_box, BOX_DECIMALS)
    return {"scene": int(f.scene), "frame": int(f.frame),
            "time_s": round(float(sim_frame.time_s), 6), "network": sim_frame.network,
            "agents": agents}


def scene_file_name(scene: int) -> str:
    """``scene_007.jsonl``: the file of one scene, as in the V2X-Sim export (docs/datasets.md)."""
    return f"scene_{int(scene):03d}.jsonl"


def write_scenes(frames: Iterable[SimFrame], out_dir: str | Path) -> Iterator[Path]:
    """Write ``frames`` to ``out_dir`` (created), one ``.jsonl`` per scene; yields each
    frame's file path after writing it (so a caller can show progress). Existing scene files
    of the same names are replaced.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    handle: IO[str] | None = None
    current: int | None = None
    path = out
    try:
        for sim_frame in frames:
            scene = sim_frame.frame.scene
            if scene != current:
                if handle is not None:
                    handle.close()
                path = out / scene_file_name(scene)
                handle = path.open("w")
                current = scene
            assert handle is not None
            handle.write(json.dumps(frame_record(sim_frame), separators=(",", ":")) + "\n")
            yield path
    finally:
        if handle is not None:
            handle.close()
