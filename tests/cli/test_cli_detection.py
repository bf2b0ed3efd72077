"""``freealign eval detection`` and ``freealign demo --fusion``."""

from __future__ import annotations

import json

import pytest

from freealign.cli.main import main
from freealign.fusion.systems import SYSTEMS


def test_eval_detection_prints_table_and_writes_json(tmp_path, capsys) -> None:
    pytest.importorskip("libsumo", reason="needs the simulator: pip install 'freealign[sim]'")
    out = tmp_path / "det.json"
    code = main(["eval", "detection", "--preset", "dair", "--frames", "8", "--noise-std", "4",
                 "--attack", "--json", str(out), "--no-progress"])
    assert code == 0
    text = capsys.readouterr().out
    for name in SYSTEMS:
        assert name in text
    assert "AP@0.3" in text and "AP@0.7" in text
    data = json.loads(out.read_text())
    assert set(data["systems"]) == set(SYSTEMS)
    for row in data["systems"].values():
        assert set(row) == {"ap30", "ap50", "ap70"}
        assert all(v is None or 0.0 <= v <= 1.0 for v in row.values())
    assert data["config"]["preset"] == "dair"
    assert data["config"]["noise_std"] == 4.0 and data["config"]["attack"] == "offset"
    assert data["counts"]["spoofed"] > 0
    assert 0 <= data["counts"]["link_wrong"] <= data["counts"]["link_accepted"]
    assert "link trackers accepted" in text


def test_clock_deviation_makes_messages_late(tmp_path, capsys) -> None:
    pytest.importorskip("libsumo", reason="needs the simulator: pip install 'freealign[sim]'")
    out = tmp_path / "clock.json"
    code = main(["eval", "detection", "--preset", "dair", "--frames", "7",
                 "--clock-deviation-ms", "200", "--json", str(out), "--no-progress"])
    assert code == 0
    data = json.loads(out.read_text())
    assert data["config"]["latency_frames"] == 4  # 400 ms at 10 Hz by default
    assert data["config"]["clock_deviation_s"] == pytest.approx(0.2)
    assert "late_freealign_timestamp" in data["systems"]


def test_bad_arguments_exit_2(capsys) -> None:
    assert main(["eval", "detection", "--preset", "dair", "--frames", "0"]) == 2
    assert "--frames" in capsys.readouterr().err
    assert main(["eval", "detection", "--preset", "nowhere"]) == 2
    assert main(["eval", "detection", "--preset", "dair", "--attack", "jam"]) == 2


def test_demo_fusion_draws_picture(tmp_path, capsys) -> None:
    pytest.importorskip("matplotlib", reason="draws: pip install 'freealign[plot]'")
    out = tmp_path / "fusion.png"
    assert main(["demo", "--fusion", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert out.is_file() and out.stat().st_size > 10_000
    for name in ("single", "late_gnss", "late_freealign", "late_true_pose"):
        assert name in text


def test_fusion_plot_layers() -> None:
    pytest.importorskip("matplotlib", reason="draws: pip install 'freealign[plot]'")
    import numpy as np

    from freealign.plotting.fusion import FusionPanel, plot_fusion

    boxes = np.array([[0.0, 0, 0, 4, 2, 1.5, 0], [10.0, 0, 0, 4, 2, 1.5, 1.0]])
    fig = plot_fusion([FusionPanel("ego", boxes[:1], boxes),
                       FusionPanel("fused", boxes, boxes, np.array([0, 1]))])
    gids = [[c.get_gid() for c in ax.collections] for ax in fig.axes]
    assert gids == [["gt", "own"], ["gt", "own", "collab"]]
    with pytest.raises(ValueError, match="source"):
        plot_fusion([FusionPanel("bad", boxes, boxes, np.array([0]))])
