"""``freealign align`` on OpenCOOD corners and left-handed files; ``--json`` is
``AlignResult.to_dict`` with frame ids and a timestamp; a rejection exits 0, bad input 2."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from corners import corners_of

import freealign
from freealign import align
from freealign.cli.main import load_boxes_file, main
from freealign.evaluation.planted import make_layout, make_pair
from freealign.geometry import mirror_boxes, mirror_transform


def run(*argv: str) -> subprocess.CompletedProcess:
    """``python -m freealign ...`` in a fresh process, importing this copy of the package."""
    env = {**os.environ, "PYTHONPATH": str(Path(freealign.__file__).parents[1])}
    return subprocess.run([sys.executable, "-m", "freealign", *argv], capture_output=True,
                          text=True, check=False, env=env)


def _json(capsys, *argv: str) -> dict:
    assert main(["align", *argv, "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    return json.loads(out[0])


@pytest.fixture
def pair():
    return make_pair(12, 3, 3, 0.1, np.random.default_rng(4), ego_noise_m=0.1)


def test_corner_files_load_as_boxes(tmp_path, pair):
    ego = pair.ego_boxes
    np.save(tmp_path / "c.npy", corners_of(ego))
    (tmp_path / "c.json").write_text(json.dumps({"boxes": corners_of(ego).tolist(),
                                                 "labels": [1] * len(ego)}))
    for name in ("c.npy", "c.json"):
        boxes, _, _ = load_boxes_file(tmp_path / name)
        assert np.allclose(boxes, ego, atol=1e-9)
    assert load_boxes_file(tmp_path / "c.json")[1].tolist() == [1] * len(ego)


def test_json_is_to_dict_on_corners_with_frames_and_time(tmp_path, capsys, pair):
    np.save(tmp_path / "ego.npy", corners_of(pair.ego_boxes))
    (tmp_path / "collab.json").write_text(json.dumps(corners_of(pair.collab_boxes).tolist()))
    record = _json(capsys, str(tmp_path / "ego.npy"), str(tmp_path / "collab.json"),
                   "--ego-frame-id", "ego/lidar", "--collab-frame-id", "cav1/lidar",
                   "--timestamp", "12.5")
    want = align(pair.ego_boxes, pair.collab_boxes).to_dict(
        ego_frame_id="ego/lidar", collab_frame_id="cav1/lidar", timestamp=12.5)
    assert record.keys() == want.keys()
    assert record["success"] is True and record["reason_code"] == "ok"
    assert np.allclose(record["transform"], want["transform"], atol=1e-9)
    assert np.allclose(record["covariance"], want["covariance"], rtol=1e-6)
    assert np.allclose(record["transform_4x4"], want["transform_4x4"], atol=1e-9)
    assert (record["ego_frame_id"], record["collab_frame_id"], record["timestamp"]) == (
        "ego/lidar", "cav1/lidar", 12.5)


def test_left_handed_flag_prints_the_left_handed_transform(tmp_path, capsys, pair):
    np.save(tmp_path / "ego.npy", mirror_boxes(pair.ego_boxes))
    np.save(tmp_path / "collab.npy", mirror_boxes(pair.collab_boxes))
    right = align(pair.ego_boxes, pair.collab_boxes)
    record = _json(capsys, str(tmp_path / "ego.npy"), str(tmp_path / "collab.npy"),
                   "--left-handed")
    assert record["success"] is True and record["handedness"] == "left"
    assert np.allclose(record["transform"], mirror_transform(right.transform), atol=1e-9)
    assert record["y_m"] == pytest.approx(-right.transform[1, 2])
    assert main(["align", str(tmp_path / "ego.npy"), str(tmp_path / "collab.npy"),
                 "--left-handed", "--ego-frame-id", "map"]) == 0
    text = capsys.readouterr().out
    assert "reason:    ok [ok]" in text
    assert "T_ego_from_collab (left-handed frames, collab -> map):" in text
    assert "1-sigma:   x " in text


def test_a_rejection_exits_0_with_success_false(tmp_path):
    rng = np.random.default_rng(2)
    np.save(tmp_path / "a.npy", make_layout(12, rng, 60.0))
    np.save(tmp_path / "b.npy", make_layout(12, rng, 60.0))
    done = run("align", str(tmp_path / "a.npy"), str(tmp_path / "b.npy"), "--json")
    assert done.returncode == 0, done.stderr
    record = json.loads(done.stdout)
    assert record["success"] is False and record["reason_code"] not in ("ok", None)
    assert record["covariance"] is None and record["transform"] == np.eye(3).tolist()


@pytest.mark.parametrize(("name", "make", "extra", "message"), [
    ("bad.npy", lambda p: np.save(p, np.zeros((13, 8, 2))), [],
     "(N, 7) [x, y, z, l, w, h, yaw] or OpenCOOD corners of shape (N, 8, 3), got (13, 8, 2)"),
    ("bad.npy", lambda p: np.save(p, np.zeros((3, 8, 3))), [], "expected OpenCOOD corner order"),
    ("bad.json", lambda p: p.write_text(json.dumps([[[0, 0, 0]] * 8, [[0, 0, 0]] * 7])), [],
     "row 1 has 7 entries"),
    ("bad.json", lambda p: p.write_text(json.dumps([[[0, 0, 0]] * 7 + [[0, 0]]])), [],
     "row 0, corner 7: expected 3 numbers"),
    (None, None, ["--timestamp", "nan"], "--timestamp: expected a finite number"),
    (None, None, ["--timestamp", "noon"], "--timestamp: invalid float value"),
    (None, None, ["--ego-frame-id", ""], "--ego-frame-id: expected a non-empty frame id"),
])
def test_bad_input_exits_2(tmp_path, capsys, pair, name, make, extra, message):
    good = tmp_path / "good.npy"
    np.save(good, pair.ego_boxes)
    bad = good if name is None else tmp_path / name
    if make is not None:
        make(bad)
    assert main(["align", str(good), str(bad), "--json", *extra]) == 2
    captured = capsys.readouterr()
    assert message in captured.err and captured.out == ""


def test_bad_input_exits_2_in_a_fresh_process(tmp_path, pair):
    np.save(tmp_path / "good.npy", pair.ego_boxes)
    np.save(tmp_path / "bad.npy", np.zeros((13, 8, 2)))
    done = run("align", str(tmp_path / "good.npy"), str(tmp_path / "bad.npy"), "--json")
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.startswith("freealign align: error: ")
