"""The ``freealign`` command line, run in-process: demo, align on files, errors, version."""

from __future__ import annotations

import json

import numpy as np
import pytest
from own_box_pairs import OWN, vehicles_that_see_each_other

from freealign import __version__, kernel
from freealign.cli.main import main
from freealign.datasets import demo_path, load_v2xsim
from freealign.geometry import pose_error, se2_inverse, se2_matrix, transform_boxes

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _planted(seed: int = 3):
    """Ego sees 14 cars; the collaborator sees 10 of them (shuffled) plus 3 the ego cannot."""
    rng = np.random.default_rng(seed)
    ego = np.zeros((14, 7))
    ego[:, :2] = rng.uniform(-35.0, 35.0, size=(14, 2))
    ego[:, 2] = -1.0
    ego[:, 3:6] = np.column_stack([rng.uniform(3.8, 5.2, 14), rng.uniform(1.7, 2.1, 14),
                                   np.full(14, 1.6)])
    ego[:, 6] = rng.uniform(-np.pi, np.pi, size=14)
    T_true = se2_matrix(18.0, -7.5, np.radians(35.0))
    far = ego[:3].copy()
    far[:, :2] = [[120.0, 80.0], [130.0, 60.0], [110.0, 95.0]]  # ego frame, far beyond its boxes
    seen = np.concatenate([ego[:10], far])
    order = rng.permutation(len(seen))
    collab = transform_boxes(se2_inverse(T_true), seen[order])
    truth_matches = {(int(order[k]), k) for k in range(len(order)) if order[k] < 10}
    return ego, collab, T_true, truth_matches


def _align_json(capsys, ego_path, collab_path, *extra):
    assert main(["align", str(ego_path), str(collab_path), "--json", *extra]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    return json.loads(out[0], parse_constant=_strict)  # no NaN / Infinity: plain JSON


def _strict(constant: str):
    raise AssertionError(f"--json printed the non-standard constant {constant}")


def test_align_json_recovers_planted_transform(tmp_path, capsys):
    ego, collab, T_true, truth_matches = _planted()
    (tmp_path / "ego.json").write_text(json.dumps(ego.tolist()))
    (tmp_path / "collab.json").write_text(json.dumps({"boxes": collab.tolist(),
                                                      "labels": [1] * len(collab)}))
    record = _align_json(capsys, tmp_path / "ego.json", tmp_path / "collab.json")
    assert record["success"] is True and record["reason"] == "ok"
    dt, dr = pose_error(np.array(record["transform"]), T_true)
    assert dt < 1e-6 and dr < 1e-6
    assert record["x_m"] == pytest.approx(18.0, abs=1e-6)
    assert record["y_m"] == pytest.approx(-7.5, abs=1e-6)
    assert record["yaw_deg"] == pytest.approx(35.0, abs=1e-6)
    assert {tuple(m) for m in record["matches"]} == truth_matches
    assert record["n_matches"] == 10
    assert record["score"] is None or np.isfinite(record["score"])


def test_align_npy_and_text_output(tmp_path, capsys):
    ego, collab, T_true, _ = _planted(seed=5)
    np.save(tmp_path / "ego.npy", ego)
    np.save(tmp_path / "collab.npy", collab)
    record = _align_json(capsys, tmp_path / "ego.npy", tmp_path / "collab.npy")
    assert record["success"] is True
    dt, dr = pose_error(np.array(record["transform"]), T_true)
    assert dt < 1e-6 and dr < 1e-6

    assert main(["align", str(tmp_path / "ego.npy"), str(tmp_path / "collab.npy")]) == 0
    text = capsys.readouterr().out
    assert "success:   True" in text
    assert "level:     centre noise 0.1 m, heading 3 deg, miss rate 0.135 (the matches show" in text
    assert "x = 18.000 m, y = -7.500 m, yaw = 35.000 deg" in text
    assert "matches (ego, collab): (" in text


def test_align_own_box_options(tmp_path, capsys):
    # two vehicles that see each other and share two parked cars: too few without their own
    # boxes, four correspondences with them
    ego, collab, T_true = vehicles_that_see_each_other(0, n_shared=2)
    np.save(tmp_path / "ego.npy", ego)
    np.save(tmp_path / "collab.npy", collab)
    plain = _align_json(capsys, tmp_path / "ego.npy", tmp_path / "collab.npy")
    assert plain["success"] is False
    own = [str(v) for v in OWN]
    record = _align_json(capsys, tmp_path / "ego.npy", tmp_path / "collab.npy",
                         "--ego-own-box", *own, "--collab-own-box", *own)
    assert record["success"] is True
    assert pose_error(np.array(record["transform"]), T_true)[0] < 0.2
    assert [len(ego), len(collab) - 1] in record["matches"]  # collab's detection of the ego
    assert [len(ego) - 1, len(collab)] in record["matches"]  # the ego's detection of collab
    assert record["ego_own_box_index"] == len(ego)
    assert record["collab_own_box_index"] == len(collab)
    # a file whose last box is the vehicle itself: nothing added, the index says so
    np.save(tmp_path / "reported.npy", np.vstack([ego, OWN]))
    covered = _align_json(capsys, tmp_path / "reported.npy", tmp_path / "collab.npy",
                          "--ego-own-box", *own)
    assert covered["ego_own_box_index"] is None and "collab_own_box_index" not in covered
    assert main(["align", str(tmp_path / "ego.npy"), str(tmp_path / "collab.npy"),
                 "--ego-own-box", *own]) == 0
    assert f"own boxes: ego {len(ego)} is its own box" in capsys.readouterr().out
    assert main(["align", str(tmp_path / "reported.npy"), str(tmp_path / "collab.npy"),
                 "--ego-own-box", *own]) == 0
    assert "ego: a detection already covers its own box (not added)" in capsys.readouterr().out
    assert main(["align", str(tmp_path / "ego.npy"), str(tmp_path / "collab.npy"),
                 "--ego-own-box", "1", "2"]) == 2
    assert "--ego-own-box: expected 7 arguments" in capsys.readouterr().err
    assert main(["align", str(tmp_path / "ego.npy"), str(tmp_path / "collab.npy"),
                 "--ego-own-box", *own[:3], "-4.5", *own[4:]]) == 2
    assert "own_box" in capsys.readouterr().err


def test_align_rejects_unrelated_layouts(tmp_path, capsys):
    ego, _, _, _ = _planted(seed=1)
    other, _, _, _ = _planted(seed=2)
    np.save(tmp_path / "a.npy", ego)
    np.save(tmp_path / "b.npy", other)
    record = _align_json(capsys, tmp_path / "a.npy", tmp_path / "b.npy")
    assert record["success"] is False and record["reason"] != "ok"
    assert record["transform"] == np.eye(3).tolist()


def test_align_too_few_boxes_gives_null_score(tmp_path, capsys):
    ego, collab, _, _ = _planted()
    np.save(tmp_path / "ego.npy", ego)
    np.save(tmp_path / "two.npy", collab[:2])
    record = _align_json(capsys, tmp_path / "ego.npy", tmp_path / "two.npy")
    assert record["success"] is False and record["reason"].startswith("too_few_boxes")
    assert record["score"] is None and record["matches"] == []


def test_align_labels_option_and_its_length_check(tmp_path, capsys):
    ego, collab, _, _ = _planted()
    np.save(tmp_path / "ego.npy", ego)
    np.save(tmp_path / "collab.npy", collab)
    labels = ["1"] * len(ego)
    record = _align_json(capsys, tmp_path / "ego.npy", tmp_path / "collab.npy",
                         "--ego-labels", *labels, "--collab-labels", *(["1"] * len(collab)))
    assert record["success"] is True
    rc = main(["align", str(tmp_path / "ego.npy"), str(tmp_path / "collab.npy"),
               "--ego-labels", "1", "2"])
    assert rc == 2
    assert "--ego-labels" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("rows.json", "[[1, 2, 3, 4, 5]]", "row 0 has 5 values"),
        ("wide.npy", None, "(N, 7)"),
        ("ragged.json", "[[0, 0, 0, 4, 2, 1.5, 0], [1, 2]]", "row 1 has 2 values"),
        ("broken.json", "[[0, 0, 0, 4, 2", "not valid JSON"),
        ("object.json", '{"box": []}', "'boxes'"),
        ("nan.json", "[[0, 0, 0, 4, 2, 1.5, NaN]]", "finite"),
        ("sizes.json", "[[0, 0, 0, -4, 2, 1.5, 0]]", "positive sizes"),
        ("boxes.txt", "0 0 0 4 2 1.5 0", ".json or .npy"),
        ("junk.npy", "not an npy file", ".npy array"),
    ],
)
def test_malformed_file_exits_2(tmp_path, capsys, name, content, message):
    good = tmp_path / "good.json"
    good.write_text(json.dumps(_planted()[0].tolist()))
    bad = tmp_path / name
    if content is None:
        np.save(bad, np.ones((4, 5)))
    else:
        bad.write_text(content)
    assert main(["align", str(good), str(bad)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith("freealign align: error: ")
    assert message in captured.err


def test_missing_file_exits_2(tmp_path, capsys):
    assert main(["align", str(tmp_path / "none.json"), str(tmp_path / "none.json")]) == 2
    assert "none.json" in capsys.readouterr().err


def test_demo_prints_table_summary_and_writes_png(tmp_path, capsys):
    pytest.importorskip("matplotlib", reason="draws: pip install 'freealign[plot]'")
    frames = list(load_v2xsim(demo_path()))
    n_pairs = sum(len(f.agents) * (len(f.agents) - 1) for f in frames)
    out = tmp_path / "scene.png"
    assert main(["demo", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    assert lines[0].startswith(f"{n_pairs} ordered agent pairs")
    rows = [line for line in lines if line.split()[:1] and line.split()[0].isdigit()
            and not line.startswith(f"{n_pairs} ")]
    assert len(rows) == n_pairs
    summary = next(line for line in lines if line.startswith("summary: "))
    assert summary.startswith(f"summary: {n_pairs} pairs")
    assert "0 false accepts" in summary
    n_correct = int(summary.split(" accepted, ")[1].split(" correct")[0])
    assert n_correct >= n_pairs // 2
    assert "no_common_subgraph" in text or "too_few" in text  # the pairs that share nothing
    data = out.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 10_000
    assert f"-> {out}" in lines[-1]


def test_demo_with_data_file(tmp_path, capsys):
    pytest.importorskip("matplotlib", reason="draws: pip install 'freealign[plot]'")
    first = demo_path().read_text().splitlines()[0]
    data = tmp_path / "one.jsonl"
    data.write_text(first + "\n")
    n = len(json.loads(first)["agents"])
    assert main(["demo", "--data", str(data), "--out", str(tmp_path / "p.png")]) == 0
    assert f"summary: {n * (n - 1)} pairs" in capsys.readouterr().out
    assert (tmp_path / "p.png").stat().st_size > 0


def test_demo_with_bad_data_exits_2(tmp_path, capsys):
    data = tmp_path / "bad.jsonl"
    data.write_text("{not json\n")
    assert main(["demo", "--data", str(data), "--out", str(tmp_path / "p.png")]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    assert not (tmp_path / "p.png").exists()


def test_version_and_usage(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == (f"freealign {__version__} "
                                               f"(search kernel: {kernel.describe()})")
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().err


def test_demo_path_is_packaged_and_loads():
    path = demo_path()
    assert path.is_file() and path.name == "demo.jsonl"
    assert path.stat().st_size < 300_000
    frames = list(load_v2xsim(path))
    assert 3 <= len(frames) <= 5
    for frame in frames:
        assert len(frame.agents) >= 2
        for agent in frame.agents.values():
            assert agent.boxes.shape[1] == 7 and agent.T_global_from_agent.shape == (4, 4)
