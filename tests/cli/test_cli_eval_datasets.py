"""``freealign eval spatial --dataset ...`` end to end on fixtures written in the releases'
own layouts: DAIR-V2X-C (tests/dair_release.py: system_error_offset, zero-size labels, a pair
that shares nothing), V2X-Sim 2.0 in its nuScenes format (tests/nuscenes_tables.py, ground
truth and saved detections) and V2XSet (tests/opencood_release.py, a roadside unit)."""

from __future__ import annotations

import collections
import json

import numpy as np
from dair_release import INFRA_IDS, INFRA_LIDAR, N_ZERO_SIZE, OFFSETS, T_true_vehicle_from_infra
from dair_release import write_release as write_dair
from nuscenes_tables import write_release as write_v2xsim2
from opencood_release import write_scenario

from freealign.cli.main import main
from freealign.datasets import agent_pairs, load_dair_v2x, load_v2xsim2

ERROR_ATOL_M = 1e-3  # ground truth on both sides: the fit is exact up to rounding


def _eval(capsys, tmp_path, *args):
    out = tmp_path / "eval.json"
    assert main(["eval", "spatial", *args, "--json", str(out), "--no-progress"]) == 0
    return json.loads(out.read_text()), capsys.readouterr().out


def test_dair_v2x_c_end_to_end(tmp_path, capsys):
    root = write_dair(tmp_path)
    record, text = _eval(capsys, tmp_path, "--dataset", "dair-v2x-c", "--data", str(root))
    assert record["settings"]["dataset"] == "dair-v2x-c"
    assert record["n_pairs"] == 6 and record["n_solvable"] == 4
    assert record["dataset_counts"]["vehicle zero-size labels"] == N_ZERO_SIZE
    assert record["dataset_counts"]["infrastructure zero-size labels"] == 0
    assert f"skipped for a zero size: {N_ZERO_SIZE}" in text
    nothing = record["share_nothing"]
    assert nothing == {"pairs": 2, "accepted": {"freealign": 0}, "rejected": {"freealign": 2}}
    assert "pairs that share no object (n_common = 0): 2; freealign: 2 rejected" in text
    summary = record["summaries"]["freealign"]
    assert summary["recall"] == 1.0 and summary["n_false_accepts"] == 0
    assert summary["error_rate"] == 0.0  # the pairs that share nothing are not errors
    assert summary["translation_error_m_mean"] < ERROR_ATOL_M


def test_dair_system_error_offset_is_added_to_the_infrastructure(tmp_path):
    """The truth the loader gives is the planted one, which the calibration file alone misses
    by the pair's system_error_offset."""
    root = write_dair(tmp_path)
    counts: collections.Counter[str] = collections.Counter()
    frames = list(load_dair_v2x(root, counts=counts))
    for k in (0, 2):
        T = {(e.agent_id, c.agent_id): T for e, c, T in agent_pairs(frames[k])}
        T_vi = T["vehicle", "infrastructure"]
        np.testing.assert_allclose(T_vi, T_true_vehicle_from_infra(k), atol=1e-9)
        # the calibration file holds the world position minus the offset; the loader adds it
        calib = json.loads((root / "infrastructure-side/calib/virtuallidar_to_world"
                            / f"{INFRA_IDS[k]}.json").read_text())
        file_xy = np.array(calib["translation"])[:2, 0]
        infra_xy = frames[k].agents["infrastructure"].T_global_from_agent[:2, 3]
        np.testing.assert_allclose(infra_xy, file_xy + OFFSETS[k], atol=1e-9)
        np.testing.assert_allclose(infra_xy, INFRA_LIDAR[:2], atol=1e-9)
    assert counts["vehicle labels"] == counts["vehicle zero-size labels"] + sum(
        len(f.agents["vehicle"].boxes) for f in frames)


def test_v2x_sim_2_ground_truth_and_saved_detections(tmp_path, capsys):
    root = write_v2xsim2(tmp_path / "V2X-Sim-2.0")
    record, _ = _eval(capsys, tmp_path, "--dataset", "v2x-sim-2", "--data", str(root))
    assert record["n_pairs"] == 12 and record["summaries"]["freealign"]["recall"] == 1.0
    frame = next(load_v2xsim2(root))
    sample = frame.name.split("(")[1].rstrip(")")
    rng = np.random.default_rng(4)
    saved = {}
    for agent in ("1", "2"):
        boxes = frame.agents[agent].gt_boxes.copy()
        boxes[:, :2] += rng.normal(0.0, 0.05, size=(len(boxes), 2))
        saved[agent] = {"boxes": boxes.tolist(), "scores": [0.7] * len(boxes),
                        "labels": frame.agents[agent].gt_labels.tolist()}
    path = tmp_path / "detections.json"
    path.write_text(json.dumps({sample: saved}))
    record, _ = _eval(capsys, tmp_path, "--dataset", "v2x-sim-2", "--data", str(root),
                      "--detections", str(path))
    assert record["n_pairs"] == 2 and record["settings"]["detections"] == str(path)
    summary = record["summaries"]["freealign"]
    assert summary["recall"] == 1.0 and summary["translation_error_m_mean"] < 0.1


def test_v2xset_with_its_roadside_unit(tmp_path, capsys):
    root = write_scenario(tmp_path / "V2XSet")
    record, _ = _eval(capsys, tmp_path, "--dataset", "v2xset", "--data", str(root))
    assert record["n_pairs"] == 12 and record["n_solvable"] == 12
    summary = record["summaries"]["freealign"]
    assert summary["recall"] == 1.0 and summary["translation_error_m_mean"] < ERROR_ATOL_M


def test_bad_dataset_arguments_exit_2(tmp_path, capsys):
    root = write_dair(tmp_path)
    assert main(["eval", "spatial", "--dataset", "dair-v2x-c", "--data", str(root),
                 "--detections", str(tmp_path / "d.json"), "--no-progress"]) == 2
    assert "--detections: only with --dataset v2x-sim-2" in capsys.readouterr().err
    assert main(["eval", "spatial", "--dataset", "v2x-sim-2", "--data",
                 str(tmp_path / "absent"), "--no-progress"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["eval", "spatial", "--dataset", "nope", "--data", str(root)]) == 2
