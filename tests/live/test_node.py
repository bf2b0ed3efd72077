"""The live node (freealign.live.node): its core on a synthetic drive, the callback paths
(malformed, oversized, NaN, wrong version: dropped and counted; full queues drop the oldest),
and ``freealign node`` processes on loopback (explicit endpoints, no multicast): poses and
fused records, a restarted node rebuilding its link, SIGINT / SIGTERM shutting down cleanly."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace

import numpy as np
import pytest
from live_drive import PERIOD_S, drive, start_node

from freealign._extras import missing_extra
from freealign.geometry import pose_error, se2_from_4x4, se2_inverse
from freealign.live import message as m
from freealign.live._zenoh import free_port, open_session, publisher
from freealign.live.node import COUNTERS, LiveNode, NodeConfig, NodeCore, input_key
from freealign.live.topics import decode_json, detections_key, fused_key, poses_key


def test_core_tracks_a_late_link_and_reports_its_clock_offset():
    offsets = {"a": 0.0, "b": 0.137}
    world = drive(14, offsets_s=offsets)
    core = NodeCore(NodeConfig(agent="a"))
    assert core.collab(world["b"][0][0], 0.0, lambda: 0.0) is None
    assert core.counts["no_own_frame_dropped"] == 1
    records = []
    for k in range(14):
        core.own_frame(world["a"][0][k])
        if k >= 1:  # b's message of frame k - 1 arrives after a's frame k
            records.append(core.collab(world["b"][0][k - 1], 0.0, lambda: 1.0))
    assert core.counts["links_created"] == 1 and list(core.links) == ["b"]
    accepted = [r for r in records if r["success"]]
    assert len(accepted) >= 8
    for r in accepted:
        T_true = se2_inverse(world["a"][1][r["ego_seq"]]) @ world["b"][1][r["seq"]]
        assert pose_error(se2_from_4x4(np.array(r["transform_4x4"])), T_true)[0] < 0.5
        assert 0 <= r["lag_frames"] < 5
        assert r["clock_offset_s"] == pytest.approx(
            r["capture_time_s"] - world["a"][0][r["ego_seq"] - r["lag_frames"]].capture_time_s)
        assert np.shape(r["covariance"]) == (3, 3)
        assert r["reason_code"] == "ok" and r["published_s"] == 1.0
    # the moving objects tell the lag (1 frame): the offset is exact once it is found
    assert accepted[-1]["lag_frames"] == 1
    assert accepted[-1]["clock_offset_s"] == pytest.approx(0.137, abs=1e-6)
    fused = core.fused(world["a"][0][13])
    assert set(fused["collaborators"]) == {"b"}
    assert len(fused["fused"]["boxes"]) >= len(world["a"][0][13].boxes)
    # a 5 s gap resets the link: its old pose is no longer fused
    late = replace(world["b"][0][12], seq=40, capture_time_s=world["b"][0][12].capture_time_s + 5)
    reset = core.collab(late, 0.0, lambda: 2.0)
    assert not reset["success"]
    assert core.fused(world["a"][0][13])["collaborators"] == {}


def test_core_drops_stale_messages_and_restarts_a_link_whose_sender_restarted():
    world = drive(6)
    core = NodeCore(NodeConfig(agent="a"))
    for k in range(3):
        core.own_frame(world["a"][0][k])
    assert core.own_frame(world["a"][0][1]) is None  # not newer than the newest own frame
    b = world["b"][0]
    assert core.collab(b[2], 0.0, lambda: 0.0) is not None
    assert core.collab(b[1], 0.0, lambda: 0.0) is None
    assert core.counts["stale_dropped"] == 2
    restarted = m.DetectionMessage(agent="b", seq=0, capture_time_s=b[5].capture_time_s,
                                   boxes=b[5].boxes, labels=b[5].labels, scores=b[5].scores)
    assert core.collab(restarted, 0.0, lambda: 0.0)["frames_tracked"] <= 1
    assert core.counts["links_restarted"] == 1 and core.counts["links_created"] == 1
    foreign = m.DetectionMessage(agent="b", seq=9, capture_time_s=200.0, boxes=b[0].boxes,
                                 labels=b[0].labels, scores=b[0].scores)
    assert core.own_frame(foreign) is None and core.counts["foreign_input_dropped"] == 1


class _Payload:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class _Sample:
    def __init__(self, key: str, data: bytes) -> None:
        self.key_expr, self.payload = key, _Payload(data)


def test_callbacks_drop_and_count_malformed_payloads_and_queue_overflow():
    node = LiveNode(NodeConfig(agent="a", queue_size=3))  # not started: nothing drains
    good = m.encode_message(drive(1)["b"][0][0])
    bad = {"truncated": good[:-3], "magic": b"ZZZZ" + good[4:],
           "version": good[:4] + b"\x07" + good[5:], "oversized": good + b"\0" * m.MAX_MESSAGE_BYTES,
           "not_finite": good[:16] + np.float64(np.inf).tobytes() + good[24:]}
    for data in bad.values():
        node._on_detections(_Sample(detections_key("b"), data))
    node._on_detections(_Sample("freealign/b/other", good))
    node._on_detections(_Sample(detections_key("c"), good))  # b's message on c's key
    node._on_detections(_Sample(detections_key("a"), good))  # its own key: an echo
    for _ in range(5):
        node._on_detections(_Sample(detections_key("b"), good))
    counts = node.counters()
    assert counts["malformed_dropped"] == 7
    assert counts["malformed_by_kind"] == dict.fromkeys(bad, 1) | {"key": 1, "agent": 1}
    assert counts["own_echo_ignored"] == 1
    assert counts["messages_received"] == 5 and counts["queue_dropped"] == 2
    assert len(node._collab_q) == 3
    with pytest.raises(ValueError, match="msg"):
        node.feed(b"not a message")
    assert set(COUNTERS) <= set(counts)


@pytest.mark.parametrize(("field", "value"), [
    ("agent", "a b"), ("listen", ("localhost:7447",)), ("connect", ("tcp",)), ("period_s", 0.0),
    ("buffer_frames", 0), ("queue_size", 1.5), ("clock_offset_s", float("nan")),
    ("link", None), ("fusion", "nms")])
def test_node_config_names_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        NodeConfig(**({"agent": "a"} | {field: value}))



def _wait(condition, timeout_s: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return False


@pytest.mark.skipif(missing_extra("live") is not None,
                    reason="needs Eclipse Zenoh: pip install 'freealign[live]'")
def test_two_node_processes_track_each_other_survive_garbage_and_stop_cleanly(tmp_path):
    ports = [free_port() for _ in range(3)]
    ep = [f"tcp/127.0.0.1:{p}" for p in ports]
    a = start_node("a", ep[0], [], tmp_path / "a.json")
    b = start_node("b", ep[1], [ep[0]], tmp_path / "b.json")
    session = open_session([ep[2]], ep[:2])
    poses, fused, lock = [], [], threading.Lock()

    def collect(store, kind):
        def on_sample(sample):
            with lock:
                store.append(decode_json(sample.payload.to_bytes(), kind))
        return on_sample

    subs = [session.declare_subscriber(poses_key("*"), collect(poses, "poses")),
            session.declare_subscriber(fused_key("*"), collect(fused, "fused"))]
    try:
        assert _wait(lambda: len(list(session.info.peers_zid())) == 2)
        time.sleep(0.5)
        world = drive(30)
        garbage = [b"", b"FADT", b"\xff" * 100, b"\0" * (m.MAX_MESSAGE_BYTES + 10)]
        # publishers that wait for buffer space: a plain put may be dropped on a busy machine,
        # and the counts below are exact
        inputs = {agent: publisher(session, input_key(agent)) for agent in ("a", "b")}
        noise = publisher(session, detections_key("b"))
        for k in range(30):
            for agent in ("a", "b"):
                inputs[agent].put(m.encode_message(world[agent][0][k]))
            if k < 8:
                noise.put(garbage[k % 4])  # a hears this, b ignores
            if k == 15:  # b restarts: its new process rebuilds the link from the stream
                b.send_signal(signal.SIGINT)
                assert b.wait(10) == 0
                first = json.loads((tmp_path / "b.json").read_text())
                assert _wait(lambda: len(list(session.info.peers_zid())) == 1)
                b = start_node("b", ep[1], [ep[0]], tmp_path / "b.json")
                assert _wait(lambda: len(list(session.info.peers_zid())) == 2)
                time.sleep(0.3)
            time.sleep(PERIOD_S)
        assert _wait(lambda: any(r["agent"] == "b" and r["seq"] >= 28 for r in poses))
    finally:
        a.send_signal(signal.SIGTERM)
        b.send_signal(signal.SIGTERM)
        codes = (a.wait(10), b.wait(10))
        for s in subs:
            s.undeclare()
        session.close()
    assert codes == (0, 0)
    stats_a = json.loads((tmp_path / "a.json").read_text())
    stats_b = json.loads((tmp_path / "b.json").read_text())
    assert stats_a["malformed_dropped"] == 8 and stats_a["worker_errors"] == 0
    assert stats_a["own_frames"] == 30 and stats_a["links"] == ["b"]
    assert first["links_created"] == 1 and stats_b["links_created"] == 1
    assert stats_b["own_frames"] >= 8 and stats_b["own_echo_ignored"] == stats_b["own_frames"]
    with lock:
        for agent in ("a", "b"):
            ok = [r for r in poses if r["agent"] == agent and r["success"]]
            assert ok, f"{agent} accepted nothing"
            for r in ok:
                other = "b" if agent == "a" else "a"
                T_true = se2_inverse(world[agent][1][r["ego_seq"]]) @ world[other][1][r["seq"]]
                assert pose_error(se2_from_4x4(np.array(r["transform_4x4"])), T_true)[0] < 0.5
        assert {r["agent"] for r in fused} == {"a", "b"}
        assert any(r["agent"] == "b" and r["seq"] > 15 and r["collaborators"] for r in fused)


@pytest.mark.parametrize("command", [["node", "--agent", "a"],
                                     ["replay", "--preset", "opv2v", "--json", "r.json"]])
def test_commands_name_the_live_extra_when_zenoh_is_missing(command, hide_modules, capsys,
                                                            tmp_path, monkeypatch):
    from freealign.cli import main

    monkeypatch.chdir(tmp_path)
    hide_modules("zenoh")
    assert main(command) == 2
    assert "pip install 'freealign[live]'" in capsys.readouterr().err
    assert not (tmp_path / "r.json").exists()


@pytest.mark.skipif(missing_extra("fast") is not None, reason="needs numba: freealign[fast]")
def test_warm_up_loads_the_search_kernel_before_the_first_message():
    """In a fresh process: the node's warm-up is what first imports the compiled kernels."""
    code = ("import sys\n"
            "from freealign.live.node import NodeConfig, warm_up\n"
            "before = 'numba' in sys.modules\n"
            "warm_up(NodeConfig(agent='a'))\n"
            "print(before, 'numba' in sys.modules)\n")
    env = dict(os.environ, OMP_NUM_THREADS="1", FREEALIGN_KERNEL="auto",
               PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120, check=True)
    assert out.stdout.split() == ["False", "True"], out.stderr
