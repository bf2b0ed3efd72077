"""``freealign replay`` on loopback: a short simulated drive through 3 real node processes with
misset clocks, latency, loss and corrupted messages, and an attacker that no node accepts."""

from __future__ import annotations

import json

import pytest

from freealign.cli import main
from freealign.live.replay import ReplayConfig

pytest.importorskip("zenoh", reason="needs Eclipse Zenoh: pip install 'freealign[live]'")
pytest.importorskip("libsumo", reason="needs the simulator: pip install 'freealign[sim]'")

FRAMES = 16


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Two simulated opv2v scenes of FRAMES frames with 3 agents each (the second one is the
    attacker's foreign street)."""
    from freealign.sim import simulate
    from freealign.sim.io import write_scenes

    out = tmp_path_factory.mktemp("scenes")
    frames = simulate("opv2v", n_frames=2 * FRAMES, rng=3, frames_per_scene=FRAMES,
                      n_vehicle_agents=(3, 3), comm_range_m=None)
    list(write_scenes(frames, out))
    return out


def _replay(tmp_path, scenes, *extra):
    out = tmp_path / "report.json"
    assert main(["replay", "--preset", "opv2v", "--agents", "3", "--frames", str(FRAMES),
                 "--scenes", str(scenes), "--seed", "1", "--clock-offset-ms", "200",
                 "--latency-ms", "50-150", "--json", str(out), "--no-progress", *extra]) == 0
    return json.loads(out.read_text())


def _recorded(calls: list[str], name: str, real):
    """``real``, appending ``name`` to ``calls`` on each call."""
    def wrapper(*args, **kwargs):
        calls.append(name)
        return real(*args, **kwargs)
    return wrapper


def test_replay_scores_three_nodes_under_loss_latency_and_garbage(tmp_path, scenes, capsys,
                                                                  monkeypatch):
    from freealign.live import node, replay

    calls: list[str] = []  # the driver fills numba's cache before its nodes start
    for module, name in ((node, "warm_up"), (replay, "_start_nodes")):
        monkeypatch.setattr(module, name, _recorded(calls, name, getattr(module, name)))
    r = _replay(tmp_path, scenes, "--loss", "0.1", "--malformed", "0.1")
    assert calls == ["warm_up", "_start_nodes"]
    assert "recall=" in capsys.readouterr().out
    assert r["transport"] == "zenoh" and r["nodes"] == 3 and r["node_crashes"] == 0
    assert r["messages_sent"] + r["messages_lost"] == r["messages_seen"] == 3 * FRAMES
    assert r["malformed_sent"] > 0
    assert r["malformed_dropped"] == r["malformed_expected"] == 2 * r["malformed_sent"]
    assert r["messages_received"] == 2 * (r["messages_sent"] - r["malformed_sent"])
    assert r["worker_errors"] == 0 and r["false_accepts"] == 0
    assert 0 < r["solvable_link_frames"] <= r["link_frames"] <= 6 * FRAMES
    assert 0.3 <= r["recall"] <= 1.0
    assert 0 < r["pose_latency_ms_p50"] <= r["pose_latency_ms_p99"] < 5000
    assert 0 <= r["ap50_live"] <= 1 and 0 <= r["ap50_offline"] <= 1
    assert r["fused_published"] == 3 * FRAMES
    assert set(r["clock_offsets_ms"]) == set(r["agents"])
    assert all(abs(v) <= 200 for v in r["clock_offsets_ms"].values())


def test_replay_attacker_is_never_accepted(tmp_path, scenes):
    r = _replay(tmp_path, scenes, "--attack", "foreign-layout")
    assert r["attacker"] in r["agents"] and r["node_crashes"] == 0
    assert r["attacker_accepts"] == 0 and r["false_accepts"] == 0
    assert r["correct_accepts"] > 0  # the two honest agents still align
    # only the two honest agents' links are scored: the attacker's node, fed another street,
    # is no one's ego and no one's solvable collaborator
    assert 0 < r["solvable_link_frames"] <= r["link_frames"] <= 2 * FRAMES


@pytest.mark.parametrize(("field", "value"), [
    ("preset", "carla"), ("agents", 1), ("frames", 1), ("clock_offset_ms", -1.0),
    ("latency_ms", (20.0, 10.0)), ("loss", 1.5), ("malformed", float("nan")),
    ("attack", "spoof"), ("slowdown", 0.5)])
def test_replay_config_names_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        ReplayConfig(**({"preset": "opv2v"} | {field: value}))


def test_replay_cli_rejects_a_bad_latency_range(tmp_path, capsys):
    assert main(["replay", "--preset", "opv2v", "--latency-ms", "fast", "--json",
                 str(tmp_path / "r.json")]) == 2
    assert "--latency-ms" in capsys.readouterr().err
