"""``freealign eval spatial`` on a tiny V2X-Sim-layout JSON Lines file written here."""

from __future__ import annotations

import argparse
import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from freealign._extras import MissingExtraError
from freealign.cli import evaluate as cli_eval
from freealign.cli.main import main
from freealign.datasets import load_v2xsim
from freealign.evaluation.planted import make_layout
from freealign.geometry import se2_inverse, se2_matrix, se2_to_4x4, transform_boxes

SUMMARY_KEYS = {"n_pairs", "n_solvable", "n_correct", "n_false_accepts",
                "n_false_accepts_solvable", "n_rejected_solvable", "recall", "error_rate",
                "false_accept_rate", "rotation_error_deg_mean", "rotation_error_deg_median",
                "translation_error_m_mean", "translation_error_m_median", "time_ms_median",
                "time_ms_p95"}
TIME_KEYS = {"time_ms_median", "time_ms_p95"}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="freealign")
    sub = parser.add_subparsers(dest="command", required=True)
    cli_eval.add_parser(sub)
    return parser


def _run(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    return args.run(args)


def write_tiny_v2xsim(path: Path, n_frames: int = 2, seed: int = 7) -> Path:
    """``n_frames`` frames of 3 agents in the V2X-Sim JSON Lines layout: agents 1 and 2 see
    most of one world, agent 3 is 300 m away and shares nothing."""
    rng = np.random.default_rng(seed)
    lines = []
    for frame in range(n_frames):
        world = make_layout(14, rng, extent_m=50.0)
        poses = {"1": se2_matrix(0.0, 0.0, 0.3), "2": se2_matrix(8.0, -5.0, 2.0),
                 "3": se2_matrix(300.0, 40.0, -1.0)}
        far = make_layout(8, rng, extent_m=40.0)
        far[:, 0] += 300.0
        far[:, 1] += 40.0
        agents = {}
        for aid, pose in poses.items():
            seen = far if aid == "3" else world[rng.permutation(14)[:11]]
            local = transform_boxes(se2_inverse(pose), seen)
            local[:, :2] += rng.normal(0, 0.05, (len(local), 2))
            agents[aid] = {
                "T_global_from_agent": se2_to_4x4(pose).tolist(),
                "gt_boxes": [[*b, 1] for b in local.tolist()],
                "pred_boxes": local.tolist(),
                "pred_scores": [0.9] * len(local),
                "pred_labels": [1] * len(local),
            }
        lines.append(json.dumps({"scene": 1, "frame": frame, "agents": agents}))
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def tiny(tmp_path: Path) -> Path:
    return write_tiny_v2xsim(tmp_path / "tiny.jsonl")


def test_table_and_json(tiny, tmp_path, capsys):
    pytest.importorskip("pygmtools", reason="pip install 'freealign[baselines]'")
    out = tmp_path / "out.json"
    status = _run(["eval", "spatial", "--data", str(tiny), "--method", "freealign", "oracle",
                   "--method", "icp", "rrwm", "--json", str(out), "--no-progress"])
    assert status == 0
    text = capsys.readouterr().out
    assert "12 ordered agent pairs" in text
    for word in ("method", "recall", "false acc. (all)", "error rate", "ms med/p95",
                 "n_common histogram", "freealign", "oracle", "icp", "rrwm", ">=10"):
        assert word in text
    record = json.loads(out.read_text())
    assert {"settings", "methods", "n_pairs", "n_solvable", "summaries",
            "n_common_histogram", "by_n_common", "rejection_reasons_solvable"} <= set(record)
    assert record["methods"] == ["freealign", "oracle", "icp", "rrwm"]
    assert record["n_pairs"] == 12
    assert record["n_solvable"] == 4  # agents 1 <-> 2, both directions, two frames
    for m in record["methods"]:
        assert set(record["summaries"][m]) == SUMMARY_KEYS
        assert sum(r["n_pairs"] for r in record["by_n_common"][m]) == 12
    assert record["summaries"]["oracle"]["recall"] == 1.0
    assert record["summaries"]["freealign"]["recall"] == 1.0
    assert record["summaries"]["freealign"]["n_false_accepts"] == 0
    assert sum(record["n_common_histogram"].values()) == 12
    assert record["settings"]["stride"] == 1


def test_jobs_two_gives_the_numbers_of_jobs_one(tiny, tmp_path):
    pytest.importorskip("pygmtools", reason="pip install 'freealign[baselines]'")
    outs = []
    for jobs in (1, 2):
        out = tmp_path / f"jobs{jobs}.json"
        assert _run(["eval", "spatial", "--data", str(tiny), "--method", "freealign", "sm",
                     "greedy", "--jobs", str(jobs), "--json", str(out), "--no-progress"]) == 0
        outs.append(json.loads(out.read_text()))
    one, two = outs
    for m in one["methods"]:
        a = {k: v for k, v in one["summaries"][m].items() if k not in TIME_KEYS}
        b = {k: v for k, v in two["summaries"][m].items() if k not in TIME_KEYS}
        assert a == b
    assert one["by_n_common"] == two["by_n_common"]
    assert one["settings"]["jobs"] == 1 and two["settings"]["jobs"] == 2


def test_frames_stride_and_plot(tiny, tmp_path, capsys):
    pytest.importorskip("matplotlib", reason="draws: pip install 'freealign[plot]'")
    plot = tmp_path / "bins.png"
    assert _run(["eval", "spatial", "--data", str(tiny), "--frames", "1", "--stride", "2",
                 "--plot", str(plot), "--no-progress"]) == 0
    assert "3 ordered agent pairs" in capsys.readouterr().out
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_source_is_required_and_exclusive(tiny):
    with pytest.raises(SystemExit):
        _parser().parse_args(["eval", "spatial"])
    with pytest.raises(SystemExit):
        _parser().parse_args(["eval", "spatial", "--data", str(tiny), "--preset", "dair"])
    with pytest.raises(SystemExit):
        _parser().parse_args(["eval", "spatial", "--data", str(tiny), "--method", "magic"])


def test_bad_values_raise_value_error(tiny, tmp_path):
    with pytest.raises(ValueError, match="--stride"):
        _run(["eval", "spatial", "--data", str(tiny), "--stride", "0"])
    with pytest.raises(ValueError, match="--jobs"):
        _run(["eval", "spatial", "--data", str(tiny), "--jobs", "0"])
    with pytest.raises(ValueError):
        _run(["eval", "spatial", "--data", str(tmp_path / "missing")])


def test_preset_without_simulator_names_the_extra(hide_modules, capsys):
    hide_modules("libsumo")
    assert main(["eval", "spatial", "--preset", "opv2v", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("freealign eval spatial --preset opv2v needs the simulator (SUMO): "
                   "pip install 'freealign[sim]'")
    with pytest.raises(MissingExtraError, match=r"--preset opv2v needs the simulator"):
        cli_eval.load_cases(preset="opv2v")


def test_graph_matching_methods_without_pygmtools_name_the_extra(hide_modules, tiny, capsys):
    hide_modules("pygmtools")
    for method in ("rrwm", "pcagm"):
        assert main(["eval", "spatial", "--data", str(tiny), "--method", "freealign", method,
                     "--no-progress"]) == 2
        captured = capsys.readouterr()
        assert captured.out == ""  # nothing was aligned
        assert captured.err.strip() == (
            f"freealign eval spatial --method {method} needs the graph-matching baselines "
            "(pygmtools, torch): pip install 'freealign[baselines]'")


def test_outputs_are_checked_before_the_work(tiny, tmp_path, capsys):
    missing = tmp_path / "no" / "such" / "folder"
    for option in ("--json", "--plot"):
        assert main(["eval", "spatial", "--data", str(tiny), option, str(missing / "x"),
                     "--no-progress"]) == 2
        captured = capsys.readouterr()
        assert captured.out == ""
        assert f"{option}: the folder {missing} of {missing / 'x'} does not exist" in captured.err


def test_no_thread_warning_when_the_data_is_missing(tmp_path, monkeypatch, capsys, caplog):
    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    assert main(["eval", "spatial", "--data", str(tmp_path / "missing.jsonl")]) == 2
    captured = capsys.readouterr()
    assert "OMP_NUM_THREADS" not in captured.err + caplog.text
    assert "missing.jsonl" in captured.err


def test_preset_uses_the_simulator_interface(monkeypatch, tiny, capsys):
    """A stand-in for ``freealign.sim.generate`` (test only): the command asks it for
    ``--frames`` frames with ``--seed`` and evaluates what it yields. The command checks
    that the simulator is installed before it starts, so this needs the ``sim`` extra."""
    pytest.importorskip("libsumo")
    calls = {}

    def generate(preset, *, n_frames, rng=None, **overrides):
        calls.update(preset=preset, n_frames=n_frames, rng=rng)
        return iter(list(load_v2xsim(tiny))[:n_frames])

    monkeypatch.setitem(sys.modules, "freealign.sim", types.SimpleNamespace(generate=generate))
    assert _run(["eval", "spatial", "--preset", "dair", "--frames", "1", "--seed", "4",
                 "--no-progress"]) == 0
    assert calls == {"preset": "dair", "n_frames": 1, "rng": 4}
    assert "6 ordered agent pairs from preset dair seed 4" in capsys.readouterr().out
