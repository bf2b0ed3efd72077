"""V2X-Sim JSON Lines loader (freealign.datasets.v2xsim): a hand-made file, malformed input,
and, when present, the real export in ``shared/data``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from real_data import real_data_folder
from tolerances import ATOL

from freealign.datasets import agent_pairs, load_v2xsim
from freealign.datasets.cases import common_correspondences, count_common
from freealign.geometry import se2_from_4x4, se2_matrix, wrap_angle


def pose_4x4(x, y, z, yaw, pitch=0.0):
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    cp, sp = np.cos(pitch), np.sin(pitch)
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Ry
    T[:3, 3] = [x, y, z]
    return T.tolist()


# One car at global (10, 5), heading +x (yaw 0), seen by three agents:
#   agent "0" (roadside unit): at the origin, 7 m up        -> the car at (10, 5)
#   agent "1": at (10, 0), heading +y (yaw 90 deg)          -> the car at (5, 0), yaw -90 deg
#   agent "2": at (0, 5), heading -x (yaw 180 deg), pitched -> the car at (-10, 0), yaw 180 deg
CAR = [4.5, 1.9, 1.6]
FRAME_1 = {
    "scene": 3,
    "frame": 10,
    "agents": {
        "0": {
            "T_global_from_agent": pose_4x4(0, 0, 7, 0.0),
            "gt_boxes": [[10, 5, -6.2, *CAR, 0.0, 1], [-20, 3, -6.5, 0.8, 0.6, 1.7, 1.0, 2]],
            "pred_boxes": [[10.1, 5.0, -6.2, *CAR, 0.02]],
            "pred_scores": [0.9],
            "pred_labels": [1],
        },
        "1": {
            "T_global_from_agent": pose_4x4(10, 0, 0.8, np.pi / 2),
            "gt_boxes": [[5, 0, -0.8, *CAR, -np.pi / 2, 1]],
            "pred_boxes": [[5.0, 0.1, -0.8, *CAR, np.pi / 2], [30, 30, 0, 4, 2, 1.5, 0]],
            "pred_scores": [0.8, 0.3],
            "pred_labels": [1, 1],
        },
        "2": {
            "T_global_from_agent": pose_4x4(0, 5, 0.8, np.pi, pitch=0.02),
            "gt_boxes": [[-10, 0, -0.8, *CAR, np.pi, 1]],
            "pred_boxes": [],
            "pred_scores": [],
            "pred_labels": [],
        },
    },
}
FRAME_2 = {
    "scene": 3,
    "frame": 11,
    "agents": {
        "0": {
            "T_global_from_agent": pose_4x4(0, 0, 7, 0.0),
            "gt_boxes": [],
            "pred_boxes": [[1, 2, 0, 4, 2, 1.5, 0.5]],
        },
        "1": {
            "T_global_from_agent": pose_4x4(12, 0, 0.8, np.pi / 2),
            "gt_boxes": [[5, -2, -0.8, *CAR, -np.pi / 2, 1]],
            "pred_boxes": [[5, -2, -0.8, *CAR, -np.pi / 2]],
            "pred_scores": [0.7],
            "pred_labels": [1],
        },
    },
}


def write_jsonl(path: Path, lines) -> Path:
    path.write_text("".join((x if isinstance(x, str) else json.dumps(x)) + "\n" for x in lines))
    return path


@pytest.fixture
def tiny(tmp_path) -> Path:
    return write_jsonl(tmp_path / "tiny.jsonl", [FRAME_1, "", FRAME_2])


def test_load_tiny_file(tiny):
    frames = list(load_v2xsim(tiny))
    assert [(f.scene, f.frame) for f in frames] == [(3, 10), (3, 11)]
    assert sorted(frames[0].agents) == ["0", "1", "2"]
    assert sorted(frames[1].agents) == ["0", "1"]
    a0, a1, a2 = (frames[0].agents[k] for k in "012")
    assert a0.agent_id == "0"
    assert a0.boxes.shape == (1, 7) and a0.boxes.dtype == np.float64
    assert np.allclose(a0.boxes[0], [10.1, 5.0, -6.2, *CAR, 0.02])
    assert a0.scores.tolist() == [0.9] and a0.labels.tolist() == [1]
    assert a0.labels.dtype == np.int64
    assert np.allclose(a0.gt_boxes, [[10, 5, -6.2, *CAR, 0.0], [-20, 3, -6.5, 0.8, 0.6, 1.7, 1.0]])
    assert a0.gt_labels.tolist() == [1, 2] and a0.gt_labels.dtype == np.int64
    assert np.allclose(a0.T_global_from_agent, pose_4x4(0, 0, 7, 0.0))
    assert np.allclose(a0.pose, np.eye(3), atol=ATOL)
    assert np.allclose(a1.pose, se2_matrix(10, 0, np.pi / 2), atol=ATOL)
    assert np.allclose(a2.pose, se2_matrix(0, 5, np.pi), atol=ATOL)  # pitch does not leak
    assert a1.boxes.shape == (2, 7) and a1.scores.tolist() == [0.8, 0.3]
    assert a2.boxes.shape == (0, 7) and a2.scores.shape == (0,) and a2.labels.shape == (0,)
    # missing scores / labels default to ones / zeros; empty ground truth loads as (0, 7)
    b0 = frames[1].agents["0"]
    assert b0.scores.tolist() == [1.0] and b0.labels.tolist() == [0]
    assert b0.gt_boxes.shape == (0, 7) and b0.gt_labels.shape == (0,)


def test_load_folder_sorted(tmp_path):
    write_jsonl(tmp_path / "b.jsonl", [FRAME_2])
    write_jsonl(tmp_path / "a.jsonl", [FRAME_1])
    (tmp_path / "notes.txt").write_text("not data")
    assert [f.frame for f in load_v2xsim(tmp_path)] == [10, 11]
    assert [f.frame for f in load_v2xsim(str(tmp_path))] == [10, 11]


def test_agent_pairs_relative_pose_by_hand(tiny):
    frame = next(iter(load_v2xsim(tiny)))
    pairs = {(ego.agent_id, collab.agent_id): T for ego, collab, T in agent_pairs(frame)}
    assert list(pairs) == [("0", "1"), ("0", "2"), ("1", "0"), ("1", "2"), ("2", "0"),
                           ("2", "1")]
    # inv(T_0) @ T_1 projected to SE(2): agent 1's pose in agent 0's frame
    assert np.allclose(pairs["0", "1"], se2_matrix(10, 0, np.pi / 2), atol=1e-9)
    assert np.allclose(pairs["1", "0"], se2_matrix(0, 10, -np.pi / 2), atol=1e-9)
    # inv(T_1) @ T_2: rotation 180 - 90 = 90 deg; translation R(-90 deg) (-10, 5) = (5, 10)
    assert np.allclose(pairs["1", "2"], se2_matrix(5, 10, np.pi / 2), atol=1e-9)
    assert np.allclose(pairs["0", "2"], se2_matrix(0, 5, np.pi), atol=1e-9)
    # level agents: exactly inv(T_a) @ T_b projected to SE(2)
    T4 = {k: np.asarray(frame.agents[k].T_global_from_agent) for k in "012"}
    for a, b in [("0", "1"), ("1", "0")]:
        assert np.allclose(pairs[a, b], se2_from_4x4(np.linalg.inv(T4[a]) @ T4[b]), atol=1e-12)
    # agent 2 is pitched 0.02 rad and 6.2 m below agent 0: projecting the composed 4x4 would put
    # 6.2 sin(0.02) = 0.124 m of height into x; the ground-plane poses are composed instead
    assert np.allclose(pairs["2", "0"], se2_matrix(0, 5, np.pi), atol=1e-9)
    leaked = se2_from_4x4(np.linalg.inv(T4["2"]) @ T4["0"])
    assert leaked[0, 2] == pytest.approx(-6.2 * np.sin(0.02))
    for (a, b), T in pairs.items():
        assert np.allclose(T @ pairs[b, a], np.eye(3), atol=1e-9)  # T_a_from_b = inv(T_b_from_a)
    # the true pose maps each agent's view of the car onto the other's
    for ego, collab, T in agent_pairs(frame):
        g_ego, g_col = ego.gt_boxes, collab.gt_boxes
        assert count_common(g_ego[:, :2], g_col[:, :2], T) == 1
        i, j = common_correspondences(g_ego[:, :2], g_col[:, :2], T)[0]
        yaw = np.arctan2(T[1, 0], T[0, 0]) + g_col[j, 6]
        assert abs(wrap_angle(yaw - g_ego[i, 6])) < 1e-9


def test_agent_pairs_of_second_frame(tiny):
    frame = list(load_v2xsim(tiny))[1]
    (e, c, T), (e2, c2, T2) = agent_pairs(frame)
    assert (e.agent_id, c.agent_id, e2.agent_id, c2.agent_id) == ("0", "1", "1", "0")
    assert np.allclose(T, se2_matrix(12, 0, np.pi / 2), atol=1e-9)
    assert np.allclose(T2, se2_matrix(0, 12, -np.pi / 2), atol=1e-9)


@pytest.mark.parametrize(
    ("bad_line", "match"),
    [
        ('{"scene": 3, "frame": ', r"tiny\.jsonl:3: not valid JSON"),
        ("[1, 2, 3]", r"tiny\.jsonl:3: expected an object"),
        ('{"scene": 3, "frame": 4}', r"tiny\.jsonl:3: expected an object with .*'agents'"),
        ('{"frame": 4, "agents": {}}', r"tiny\.jsonl:3: missing field 'scene'"),
        ('{"scene": "x", "frame": 4, "agents": {}}', r"tiny\.jsonl:3: scene and frame"),
        ('{"scene": 3, "frame": 4, "agents": {"7": {"pred_boxes": []}}}',
         r"tiny\.jsonl:3 agent 7: missing field 'T_global_from_agent'"),
        ('{"scene": 3, "frame": 4, "agents": {"7": []}}', r"tiny\.jsonl:3 agent 7: expected a"),
    ],
)
def test_malformed_line_names_file_and_line(tmp_path, bad_line, match):
    path = write_jsonl(tmp_path / "tiny.jsonl", [FRAME_1, FRAME_2, bad_line])
    frames = load_v2xsim(path)
    assert next(frames).frame == 10  # the good lines before it still load
    assert next(frames).frame == 11
    with pytest.raises(ValueError, match=match):
        next(frames)


def _agent_line(**overrides) -> dict:
    agent = dict(FRAME_1["agents"]["1"])
    agent.update(overrides)
    return {"scene": 3, "frame": 4, "agents": {"1": agent}}


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"T_global_from_agent": np.eye(3).tolist()}, r"T_global_from_agent: expected \(4, 4\)"),
        ({"pred_boxes": [[0, 0, 0, 4, 2, 1.5]] * 2}, r"pred_boxes: expected shape \(N, 7\)"),
        ({"pred_boxes": [[0, 0, 0, 4, -2, 1.5, 0], [9, 9, 0, 4, 2, 1.5, 0]]},
         "pred_boxes: expected positive sizes"),
        ({"pred_scores": [0.8]}, r"pred_scores: expected 2 values \(one per box\), got 1"),
        ({"pred_labels": [1, 1, 1]}, r"pred_labels: expected 2 values \(one per box\), got 3"),
        ({"pred_labels": [1.5, 1]}, "pred_labels: expected integer class labels"),
        ({"gt_boxes": [[5, 0, -0.8, *CAR, 0.0]]}, r"gt_boxes: expected shape \(G, 8\)"),
        ({"gt_boxes": [[5, 0, -0.8, *CAR, 0.0, 1.5]]}, "gt_boxes class: expected integer"),
    ],
)
def test_malformed_agent_fields(tmp_path, overrides, match):
    path = write_jsonl(tmp_path / "tiny.jsonl", [_agent_line(**overrides)])
    with pytest.raises(ValueError, match=r"tiny\.jsonl:1 agent 1: " + match):
        list(load_v2xsim(path))


def test_nan_in_boxes_named(tmp_path):
    path = tmp_path / "tiny.jsonl"
    line = json.dumps(_agent_line(pred_boxes=[[0, 0, 0, 4, 2, 1.5, 0], [1, 1, 0, 4, 2, 1.5, 0]]))
    path.write_text(line.replace("[1, 1, 0", "[NaN, 1, 0") + "\n")
    with pytest.raises(ValueError, match=r"tiny\.jsonl:1 agent 1: pred_boxes: expected finite"):
        list(load_v2xsim(path))


def test_missing_path_raises(tmp_path):
    with pytest.raises(ValueError, match="expected a .jsonl file or a folder"):
        list(load_v2xsim(tmp_path / "nothing.jsonl"))
    with pytest.raises(ValueError, match="expected a .jsonl file or a folder"):
        list(load_v2xsim(tmp_path))  # a folder without .jsonl files


# --------------------------------------------------------------------------- the real export


@pytest.fixture(scope="module")
def real_frames():
    folder = real_data_folder()
    if not folder.is_dir() or not any(folder.glob("*.jsonl")):
        pytest.skip(f"V2X-Sim export not found at {folder} (set FREEALIGN_DATA to its folder)")
    return list(load_v2xsim(folder))


def test_real_data_loads(real_frames):
    assert len(real_frames) == 799
    assert sorted({f.scene for f in real_frames}) == [1, 3, 4, 5, 8, 19, 27, 28]
    for frame in real_frames:
        assert 3 <= len(frame.agents) <= 6
        for agent in frame.agents.values():
            assert agent.boxes.shape[1] == 7
            assert len(agent.scores) == len(agent.labels) == len(agent.boxes)
            assert len(agent.gt_labels) == len(agent.gt_boxes)
            assert set(agent.gt_labels.tolist()) <= {1, 2}


def test_real_data_true_pose_maps_ground_truth(real_frames):
    n_common, wrong_direction, size_gap, yaw_gap = [], [], [], []
    for frame in real_frames[::10]:
        for ego, collab, T in agent_pairs(frame):
            a, b = ego.gt_boxes, collab.gt_boxes
            matches = common_correspondences(a[:, :2], b[:, :2], T)
            n_common.append(len(matches))
            wrong_direction.append(count_common(a[:, :2], b[:, :2], np.linalg.inv(T)))
            if len(matches):
                i, j = matches[:, 0], matches[:, 1]
                size_gap.extend(np.abs(a[i, 3:5] - b[j, 3:5]).max(axis=1))
                yaw = np.arctan2(T[1, 0], T[0, 0]) + b[j, 6]
                yaw_gap.extend(np.abs(wrap_angle(2 * (yaw - a[i, 6]))) / 2)  # modulo pi
    n_common = np.array(n_common)
    assert len(n_common) > 1000
    assert np.mean(n_common > 0) > 0.7  # most pairs share objects under the true pose
    assert np.mean(n_common >= 3) > 0.6
    assert np.median(n_common) >= 5
    # the inverse pose is wrong and shows it
    assert np.mean(np.array(wrong_direction) >= 3) < np.mean(n_common >= 3) - 0.3
    # matched ground-truth boxes are the same objects: same size, same heading
    assert np.median(size_gap) < 0.05
    assert np.median(yaw_gap) < np.radians(2.0)


def _tilt(agent) -> float:
    """Largest |sin| of the agent's roll / pitch."""
    R = agent.T_global_from_agent[:3, :3]
    return float(max(np.abs(R[2, :2]).max(), np.abs(R[:2, 2]).max()))


def test_real_data_true_pose_for_tilted_agents(real_frames):
    """Where an agent is pitched or rolled, the ground-plane relative pose still maps the
    collaborator's ground truth onto the ego's about as well as the best rigid fit can."""
    residual_m, n_pairs = [], 0
    for frame in real_frames:
        if max(_tilt(a) for a in frame.agents.values()) < 0.02:
            continue
        for ego, collab, T in agent_pairs(frame):
            assert np.allclose(T[:2, :2] @ T[:2, :2].T, np.eye(2), atol=1e-9)
            if max(_tilt(ego), _tilt(collab)) < 0.02:
                continue
            n_pairs += 1
            a, b = ego.gt_boxes[:, :2], collab.gt_boxes[:, :2]
            m = common_correspondences(a, b, T, radius_m=2.0)
            if len(m) >= 3:
                moved = b[m[:, 1]] @ T[:2, :2].T + T[:2, 2]
                residual_m.append(np.linalg.norm(moved - a[m[:, 0]], axis=1).mean())
    if n_pairs == 0:
        pytest.skip("no tilted agent in this copy of the data")
    residual_m = np.array(residual_m)
    assert len(residual_m) > 100
    # composing the 4x4 first gives 0.28 m at the 90th percentile and 1.2 m at worst here
    assert np.percentile(residual_m, 90) < 0.15
    assert residual_m.max() < 0.6
