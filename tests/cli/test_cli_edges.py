"""The command line's edges: malformed box files, the exit status of an internal error, output
paths and extras checked before the work, ``freealign train`` never replacing the shipped
weights unasked, ``--set`` type errors, ``python -m freealign``."""

from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from freealign.cli.main import main
from freealign.gnn import weights_path

cli_main = importlib.import_module("freealign.cli.main")  # the module (``main`` is shadowed)

GOOD_ROWS = [[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0], [10.0, 3.0, 0.0, 4.5, 1.9, 1.6, 0.3],
             [-8.0, 12.0, 0.0, 4.2, 1.8, 1.5, 1.2], [20.0, -5.0, 0.0, 4.4, 1.9, 1.6, -0.7]]


def _align_error(capsys, tmp_path, name: str, write) -> str:
    """Run ``freealign align good BAD`` on a file ``name`` written by ``write(path)``; the
    exit status must be 2 with one line on stderr and nothing on stdout; return that line."""
    good = tmp_path / "good.json"
    good.write_text(json.dumps(GOOD_ROWS))
    bad = tmp_path / name
    write(bad)
    assert main(["align", str(good), str(bad)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith(f"freealign align: error: {bad}: ")
    return lines[0]


@pytest.mark.parametrize(
    ("name", "write", "message"),
    [
        ("empty.npy", lambda p: p.write_bytes(b""), "the file is empty or cut short"),
        ("cut.npy", lambda p: p.write_bytes(np.lib.format.magic(1, 0)), "not a numeric .npy"),
        ("text.npy", lambda p: p.write_text("garbage, not numpy\n"), "not a numeric .npy"),
        ("objects.npy", lambda p: np.save(p, np.array([{"x": 1}], dtype=object)),
         "not a numeric .npy"),
        ("strings.npy", lambda p: np.save(p, np.array([["1"] * 7])), "dtype <U1"),
        ("flags.npy", lambda p: np.save(p, np.ones((3, 7), dtype=bool)), "dtype bool"),
        ("archive.npy", lambda p: p.write_bytes(_npz_bytes()), "an .npz archive"),
    ],
)
def test_bad_npy_is_a_clear_error(tmp_path, capsys, name, write, message):
    assert message in _align_error(capsys, tmp_path, name, write)


def _npz_bytes() -> bytes:
    import io

    buffer = io.BytesIO()
    np.savez(buffer, boxes=np.ones((3, 7)))
    return buffer.getvalue()


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ({"boxes": None}, "'boxes' is null; expected a list of rows [x, y, z, l, w, h, yaw]"),
        ({"boxes": 3}, "'boxes' is a number; expected a list of rows"),
        ({"boxes": "[[1, 2]]"}, "'boxes' is a string; expected a list of rows"),
        (None, "expected a list of boxes or an object with a 'boxes' field, got null"),
    ],
)
def test_boxes_that_are_not_a_list_say_so(tmp_path, capsys, content, message):
    line = _align_error(capsys, tmp_path, "bad.json", lambda p: p.write_text(json.dumps(content)))
    assert message in line
    assert "NaN" not in line


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ([[True, 0, 0, 4, 2, 1.5, 0], *GOOD_ROWS], "row 0, column 0: expected a number, got true"),
        ([*GOOD_ROWS, [0, 0, 0, 4, 2, 1.5, False]], "row 4, column 6: expected a number, got false"),
        ([[0, 0, 0, "4", 2, 1.5, 0]], 'row 0, column 3: expected a number, got "4"'),
        ([[0, 0, 0, None, 2, 1.5, 0]], "row 0, column 3: expected a number, got null"),
        ({"boxes": GOOD_ROWS, "labels": [1, True, 1, 1]},
         "labels: entry 1: expected a number, got true"),
        ({"boxes": GOOD_ROWS, "scores": [0.5, 0.5, 0.5, False]},
         "scores: entry 3: expected a number, got false"),
        ({"boxes": GOOD_ROWS, "scores": 0.5}, "scores: expected a list with one number per box"),
    ],
)
def test_booleans_and_strings_are_not_numbers(tmp_path, capsys, content, message):
    assert message in _align_error(capsys, tmp_path, "bad.json",
                                   lambda p: p.write_text(json.dumps(content)))


def test_internal_error_is_not_reported_as_bad_input(tmp_path, capsys, monkeypatch):
    good = tmp_path / "good.json"
    good.write_text(json.dumps(GOOD_ROWS))

    def broken(*args, **kwargs):
        raise RuntimeError("the search ran out of candidates")

    monkeypatch.setattr(cli_main, "align", broken)
    assert main(["align", str(good), str(good)]) == 1
    err = capsys.readouterr().err.strip()
    assert err == "freealign align: failed: the search ran out of candidates"
    assert "Exit status:" in cli_main.__doc__ and "* 1: an internal error" in cli_main.__doc__


def test_missing_module_of_an_extra_names_the_extra(tmp_path, capsys, monkeypatch):
    good = tmp_path / "good.json"
    good.write_text(json.dumps(GOOD_ROWS))

    def needs(name):
        def call(*args, **kwargs):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return call

    monkeypatch.setattr(cli_main, "align", needs("pygmtools"))
    assert main(["align", str(good), str(good)]) == 2
    assert capsys.readouterr().err.strip() == (
        "freealign align needs the graph-matching baselines (pygmtools, torch): "
        "pip install 'freealign[baselines]'")
    monkeypatch.setattr(cli_main, "align", needs("not_an_extra"))
    with pytest.raises(ModuleNotFoundError):  # a broken install is not hidden
        main(["align", str(good), str(good)])


def test_demo_out_is_checked_before_the_work(tmp_path, capsys):
    cases = [
        (tmp_path / "missing" / "scene.png", "does not exist"),
        (tmp_path, "is a folder, expected a file to write"),
    ]
    (tmp_path / "a_file").write_text("")
    cases.append((tmp_path / "a_file" / "scene.png", "is a file, expected the folder"))
    for out, message in cases:
        assert main(["demo", "--out", str(out)]) == 2
        captured = capsys.readouterr()
        assert captured.out == ""  # nothing aligned, no table
        assert captured.err.startswith("freealign demo: error: --out: ")
        assert message in captured.err
    assert main(["demo", "--data", str(tmp_path / "none.jsonl"),
                 "--out", str(tmp_path / "p.png")]) == 2
    assert "--data" in capsys.readouterr().err


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write into a read-only folder")
def test_demo_out_in_a_read_only_folder(tmp_path, capsys):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        assert main(["demo", "--out", str(folder / "scene.png")]) == 2
        assert "is not writable" in capsys.readouterr().err
    finally:
        folder.chmod(0o700)


def test_demo_without_matplotlib_prints_the_table_and_names_the_extra(
        tmp_path, capsys, hide_modules):
    hide_modules("matplotlib")
    out = tmp_path / "scene.png"
    assert main(["demo", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert any(line.startswith("summary: ") for line in lines)
    assert lines[-1] == ("picture: not drawn: freealign demo needs matplotlib: "
                         "pip install 'freealign[plot]'")
    assert not out.exists()
    assert main(["demo", "--fusion", "--out", str(out)]) == 2
    assert capsys.readouterr().err.strip() == (
        "freealign demo --fusion needs matplotlib: pip install 'freealign[plot]'")


def test_train_never_replaces_the_shipped_weights_unasked(tmp_path, capsys):
    shipped = weights_path()
    before = shipped.read_bytes()
    (tmp_path / "folder.npz").mkdir()
    refusals = [
        ([], ("--out: expected the weights file to write (.npz); the shipped weights are "
              "replaced only with --overwrite-shipped")),
        (["--out", str(shipped)], ("is in the package's shipped weights folder; pass "
                                   "--overwrite-shipped")),
        (["--out", str(shipped.with_name("other.npz"))], "shipped weights folder"),
        (["--out", str(tmp_path / "w.pt")], "--out: expected a .npz file"),
        (["--out", str(tmp_path / "folder.npz")], "is a folder"),
        (["--out", str(tmp_path / "w.npz"), "--data", str(tmp_path / "none")], "--data"),
        (["--out", str(tmp_path / "w.npz"), "--epochs", "0"], "epochs"),
    ]
    for argv, message in refusals:
        assert main(["train", *argv, "--no-progress"]) == 2, argv
        captured = capsys.readouterr()
        assert captured.out == ""
        assert captured.err.startswith("freealign train: error: ")
        assert message in captured.err, captured.err
    assert shipped.read_bytes() == before
    assert not (tmp_path / "w.npz").exists()


def test_train_without_torch_names_the_extra(tmp_path, capsys, hide_modules):
    hide_modules("torch")
    assert main(["train", "--out", str(tmp_path / "w.npz"), "--no-progress"]) == 2
    assert capsys.readouterr().err.strip() == (
        "freealign train needs torch: pip install 'freealign[train]'")


def test_simulate_without_sumo_names_the_extra(tmp_path, capsys, hide_modules):
    hide_modules("libsumo", "sumolib", "sumo")
    assert main(["simulate", "--preset", "opv2v", "--frames", "1", "--out",
                 str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err.strip() == (
        "freealign simulate needs the simulator (SUMO): pip install 'freealign[sim]'")
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("comm_range_m=abc", "opv2v: option 'comm_range_m': expected float | None, got 'abc'"),
        ("gnss__pos_std_m=abc", "opv2v.gnss: option 'pos_std_m': expected float, got 'abc'"),
        ("with_rsu=1", "opv2v: option 'with_rsu': expected bool, got 1"),
        ("frames_per_scene=true", "option 'frames_per_scene': expected int, got True"),
        ("attack__mode=loud", "option 'mode': expected one of 'none', 'ego_pose', 'offset'"),
        ("traffic=3", "option 'traffic' holds settings; set its fields with traffic__FIELD"),
    ],
)
def test_set_with_a_wrong_type_is_one_clear_line(tmp_path, capsys, override, message):
    assert main(["simulate", "--preset", "opv2v", "--frames", "1", "--out",
                 str(tmp_path / "out"), "--set", override]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and "numpy" not in captured.err and "ufunc" not in captured.err
    assert lines[0].startswith("freealign simulate: error: ")
    assert message in lines[0]


def test_the_parser_builds_without_any_extra():
    code = ("import sys\n"
            "for m in ('libsumo', 'sumolib', 'sumo', 'torch', 'pygmtools', 'matplotlib'):\n"
            "    sys.modules[m] = None\n"
            "import freealign.sim\n"
            "from freealign.cli import main\n"
            "for argv in (['--help'], ['simulate', '--help'], ['train', '--help'],\n"
            "             ['eval', 'spatial', '--help'], ['eval', 'detection', '--help']):\n"
            "    assert main(argv) == 0, argv\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    assert "usage: freealign" in done.stdout


def test_python_dash_m_freealign(tmp_path):
    done = subprocess.run([sys.executable, "-m", "freealign", "--help"], capture_output=True,
                          text=True, check=False)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("usage: freealign")
    good = tmp_path / "good.json"
    good.write_text(json.dumps(GOOD_ROWS))
    done = subprocess.run([sys.executable, "-m", "freealign", "align", str(good), str(good),
                           "--json"], capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["n_matches"] >= 0
    done = subprocess.run([sys.executable, "-m", "freealign", "align", str(tmp_path / "no.json"),
                           str(good)], capture_output=True, text=True, check=False)
    assert done.returncode == 2 and "no.json" in done.stderr


def test_the_training_record_names_no_local_path():
    from freealign.cli.train import recorded_command

    assert recorded_command(["-v", "train", "--data", "../shared/data/v2xsim", "--out",
                             "/tmp/gnn.npz", "--steps", "3"]) == (
        "freealign -v train --data DATA --out OUT --steps 3")
    assert recorded_command(["train", "--checkpoints=/x/y"]) == (
        "freealign train --checkpoints=CHECKPOINTS")
