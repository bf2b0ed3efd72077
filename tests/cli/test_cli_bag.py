"""``freealign align-bag`` on a bag the tests write (tests/planted_bags.py): the trajectory
recovers the planted relative pose, pair by pair and with the link tracker; the summary and
the pairs file count what happened; bad usage exits 2."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rosbags", reason="needs the [ros] extra (rosbags)")

from planted_bags import COLLAB_DELAY_S, N_FRAMES, START_S, truth, write_link_bag

from freealign.cli.main import main
from freealign.geometry import pose_error
from freealign.streams.tum import read_tum

TRANSLATION_ATOL_M = 0.1  # 3 cm centre noise on 10+ common cars
ROTATION_ATOL_DEG = 0.3


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    return write_link_bag(tmp_path_factory.mktemp("bag") / "link")


def _check_trajectory(out: Path, min_accepted: int) -> dict:
    summary = json.loads((out / "summary.json").read_text())
    stamps, poses = read_tum(out / "trajectory.tum")
    assert len(stamps) == summary["accepted"] >= min_accepted
    for t, T in zip(stamps, poses, strict=True):
        T2 = np.array([[T[0, 0], T[0, 1], T[0, 3]], [T[1, 0], T[1, 1], T[1, 3]], [0, 0, 1]])
        dt, dr = pose_error(T2, truth(t))
        assert dt < TRANSLATION_ATOL_M and dr < ROTATION_ATOL_DEG, (t, dt, dr)
    pairs = [json.loads(line) for line in (out / "pairs.jsonl").read_text().splitlines()]
    assert len(pairs) == summary["pairs"] == N_FRAMES
    assert sum(p["success"] for p in pairs) == summary["accepted"]
    assert sum(summary["reasons"].values()) == summary["pairs"]
    for p in pairs:
        assert p["collab_stamp_s"] - p["ego_stamp_s"] == pytest.approx(COLLAB_DELAY_S, abs=1e-6)
    return summary


def test_pair_by_pair(bag, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["align-bag", str(bag), "--ego-topic", "/ego/detections",
                 "--collab-topic", "/collab/detections", "--out", str(out),
                 "--ignore-labels"]) == 0
    assert "8 pairs" in capsys.readouterr().out
    summary = _check_trajectory(out, N_FRAMES)
    assert summary["mode"] == "align" and summary["unpaired"] == 0
    assert summary["reasons"] == {"ok": N_FRAMES}
    assert summary["n_ego_messages"] == summary["n_collab_messages"] == N_FRAMES
    stamps, _ = read_tum(out / "trajectory.tum")
    np.testing.assert_allclose(stamps, START_S + 0.1 * np.arange(N_FRAMES), atol=1e-6)


def test_with_odometry_the_link_tracker(bag, tmp_path):
    out = tmp_path / "link"
    assert main(["align-bag", str(bag), "--ego-topic", "/ego/detections",
                 "--collab-topic", "/collab/detections", "--ego-odom-topic", "/ego/odom",
                 "--collab-odom-topic", "/collab/odom", "--out", str(out),
                 "--ignore-labels"]) == 0
    summary = _check_trajectory(out, N_FRAMES - 2)
    assert summary["mode"] == "link"


def test_tight_pairing_leaves_messages_unpaired(bag, tmp_path):
    out = tmp_path / "tight"
    assert main(["align-bag", str(bag), "--ego-topic", "/ego/detections",
                 "--collab-topic", "/collab/detections", "--out", str(out),
                 "--max-dt-s", "0.005"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pairs"] == 0 and summary["unpaired"] == N_FRAMES
    assert (out / "trajectory.tum").read_text().count("\n") == 1  # the comment line only


@pytest.mark.parametrize(("args", "message"), [
    (["--ego-odom-topic", "/ego/odom"], "give both or neither"),
    (["--max-dt-s", "-1"], "--max-dt-s"),
])
def test_bad_usage_exits_2(bag, tmp_path, capsys, args, message):
    code = main(["align-bag", str(bag), "--ego-topic", "/ego/detections", "--collab-topic",
                 "/collab/detections", "--out", str(tmp_path / "o"), *args])
    assert code == 2
    assert message in capsys.readouterr().err


def test_missing_topic_and_bag_exit_2(bag, tmp_path, capsys):
    assert main(["align-bag", str(bag), "--ego-topic", "/nope", "--collab-topic",
                 "/collab/detections", "--out", str(tmp_path / "o")]) == 2
    assert "no topic '/nope'" in capsys.readouterr().err
    assert main(["align-bag", str(tmp_path / "none"), "--ego-topic", "/a", "--collab-topic",
                 "/b", "--out", str(tmp_path / "o")]) == 2


def test_without_rosbags_exit_2_names_the_extra(bag, tmp_path, capsys, hide_modules):
    hide_modules("rosbags")
    assert main(["align-bag", str(bag), "--ego-topic", "/a", "--collab-topic", "/b",
                 "--out", str(tmp_path / "o")]) == 2
    assert "pip install 'freealign[ros]'" in capsys.readouterr().err
