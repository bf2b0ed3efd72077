"""V2X-Sim JSON Lines extended by the simulator (``time_s``, ``timestamp_s``,
``gnss_T_global_from_agent``, ``gt_ids``, ``own_box``): loading, validation, round trip through
``frame_to_record``, and that the old layout and old constructors still work."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from freealign.datasets import AgentFrame, Frame, frame_to_record, load_v2xsim
from freealign.datasets.v2xsim import AgentFrame as AgentFrameFromModule
from freealign.geometry import se2_matrix


def pose(x, y, z, yaw_deg):
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [x, y, z]
    return T.tolist()


CAR = [4.5, 1.9, 1.6]


def agent(**extra):
    record = {"T_global_from_agent": pose(10, 0, 1.8, 90),
              "gt_boxes": [[5, 0, -0.8, *CAR, 0.1, 1], [8, 2, -0.9, 0.8, 0.6, 1.7, 0.0, 2]],
              "pred_boxes": [[5.1, 0, -0.8, *CAR, 0.12]], "pred_scores": [0.9],
              "pred_labels": [1]}
    record.update(extra)
    return record


LINE = {"scene": 2, "frame": 41, "time_s": 8.2, "agents": {
    "0": agent(timestamp_s=8.2),
    "1": agent(timestamp_s=8.35, gnss_T_global_from_agent=pose(10.4, -0.3, 1.8, 91.5),
               gt_ids=[17, 3], own_box=[0, 0, -0.9, *CAR, 0]),
}}


def write(path: Path, *lines) -> Path:
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))
    return path


def test_extended_fields_load(tmp_path):
    frame = next(iter(load_v2xsim(write(tmp_path / "sim.jsonl", LINE))))
    assert frame.time_s == 8.2 and frame.name == "sim.jsonl:1"
    a0, a1 = frame.agents["0"], frame.agents["1"]
    assert a0.timestamp_s == 8.2 and a1.timestamp_s == 8.35
    assert a0.gnss_T_global_from_agent is None and a0.gnss_pose is None and a0.gt_ids is None
    assert a1.gnss_T_global_from_agent.shape == (4, 4)
    assert np.allclose(a1.gnss_pose, se2_matrix(10.4, -0.3, np.radians(91.5)))
    assert a1.gt_ids.tolist() == [17, 3] and a1.gt_ids.dtype == np.int64
    assert a0.own_box is None and a1.own_box.tolist() == [0, 0, -0.9, *CAR, 0]


def test_round_trip_through_frame_to_record(tmp_path):
    first = next(iter(load_v2xsim(write(tmp_path / "a.jsonl", LINE))))
    again = next(iter(load_v2xsim(write(tmp_path / "b.jsonl", frame_to_record(first)))))
    assert (again.scene, again.frame, again.time_s) == (first.scene, first.frame, first.time_s)
    for key, a in first.agents.items():
        b = again.agents[key]
        for field in ("boxes", "scores", "labels", "gt_boxes", "gt_labels",
                      "T_global_from_agent"):
            assert np.array_equal(getattr(a, field), getattr(b, field)), field
        assert a.timestamp_s == b.timestamp_s
        for field in ("gnss_T_global_from_agent", "gt_ids", "own_box"):
            x, y = getattr(a, field), getattr(b, field)
            assert (x is None and y is None) or np.array_equal(x, y), field
    # the record of an old-layout frame has no optional keys
    old = {"scene": 1, "frame": 2, "agents": {"0": agent()}}
    record = frame_to_record(next(iter(load_v2xsim(write(tmp_path / "c.jsonl", old)))))
    assert "time_s" not in record
    assert set(record["agents"]["0"]) == {"T_global_from_agent", "gt_boxes", "pred_boxes",
                                          "pred_scores", "pred_labels"}


def test_old_layout_and_old_constructors_still_work(tmp_path):
    old = {"scene": 1, "frame": 2, "agents": {"0": agent()}}
    frame = next(iter(load_v2xsim(write(tmp_path / "old.jsonl", old))))
    a = frame.agents["0"]
    assert frame.time_s is None and a.timestamp_s is None
    assert a.gnss_T_global_from_agent is None and a.gt_ids is None
    # positional construction as before the extension
    made = AgentFrame("7", a.boxes, a.scores, a.labels, a.gt_boxes, a.gt_labels,
                      a.T_global_from_agent)
    assert made.timestamp_s is None and made.gnss_T_global_from_agent is None
    assert Frame(1, 2, {"7": made}).time_s is None and Frame(1, 2, {}).name == ""
    assert AgentFrameFromModule is AgentFrame  # the old import path


NOT_RIGID = (np.diag([2.0, 1.0, 1.0, 1.0])).tolist()
BAD_ROW = np.eye(4).tolist()
BAD_ROW[3] = [0, 0, 1, 1]


@pytest.mark.parametrize(
    ("agent_extra", "frame_extra", "match"),
    [
        ({}, {"time_s": "8.2"}, r"x\.jsonl:1: time_s: expected a finite number of seconds"),
        ({}, {"time_s": True}, r"x\.jsonl:1: time_s: expected a finite number"),
        ({"timestamp_s": "soon"}, {}, r"x\.jsonl:1 agent 0: timestamp_s: expected a finite"),
        ({"gnss_T_global_from_agent": np.eye(3).tolist()}, {},
         r"x\.jsonl:1 agent 0: gnss_T_global_from_agent: expected shape \(4, 4\)"),
        ({"gnss_T_global_from_agent": NOT_RIGID}, {},
         r"agent 0: gnss_T_global_from_agent: expected a rotation matrix"),
        ({"gnss_T_global_from_agent": BAD_ROW}, {},
         r"agent 0: gnss_T_global_from_agent: the last row must be \[0, 0, 0, 1\]"),
        ({"gt_ids": [1]}, {}, r"agent 0: gt_ids: expected 2 values \(one per box\), got 1"),
        ({"gt_ids": [1.5, 2]}, {}, r"agent 0: gt_ids: expected integer"),
        ({"own_box": [0, 0, 0, *CAR]}, {}, r"agent 0: own_box: expected \[x, y, z"),
        ({"own_box": [0, 0, 0, 4.5, -1.9, 1.6, 0]}, {}, r"agent 0: own_box: expected positive"),
    ],
)
def test_bad_extended_fields_name_file_and_line(tmp_path, agent_extra, frame_extra, match):
    line = {"scene": 1, "frame": 2, "agents": {"0": agent(**agent_extra)}, **frame_extra}
    with pytest.raises(ValueError, match=match):
        list(load_v2xsim(write(tmp_path / "x.jsonl", line)))


def test_non_finite_values_rejected(tmp_path):
    path = tmp_path / "x.jsonl"
    text = json.dumps({"scene": 1, "frame": 2, "agents": {"0": agent(timestamp_s=1.0)}})
    path.write_text(text.replace('"timestamp_s": 1.0', '"timestamp_s": NaN') + "\n")
    with pytest.raises(ValueError, match=r"x\.jsonl:1 agent 0: timestamp_s: expected a finite"):
        list(load_v2xsim(path))
    gnss = np.eye(4).tolist()
    text = json.dumps({"scene": 1, "frame": 2, "agents": {"0": agent(
        gnss_T_global_from_agent=gnss)}})
    path.write_text(text.replace("[1.0, 0.0, 0.0, 0.0]", "[Infinity, 0.0, 0.0, 0.0]", 1) + "\n")
    with pytest.raises(ValueError, match=r"agent 0: gnss_T_global_from_agent: expected finite"):
        list(load_v2xsim(path))
