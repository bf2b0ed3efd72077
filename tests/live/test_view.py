"""The live view's state, HTTP server and command (freealign.live.view, freealign view).

The browser test is tests/live/test_view_browser.py; these need neither zenoh nor a browser,
except the command's run over Zenoh, which skips without the ``live`` extra.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

from freealign._extras import missing_extra
from freealign.cli.main import main
from freealign.live import topics
from freealign.live._zenoh import check_endpoint, free_port
from freealign.live.view import ViewServer, ViewState, ZenohFeed


class Clock:
    """A settable clock for the view's ages."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def _pose(**overrides):
    yaw = 0.5
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:2, 3] = [12.0, -3.5]
    fields = {"agent": "ego", "collaborator": "rsu_1", "seq": 7, "success": True,
              "reason_code": "ok", "reason": "ok", "transform_4x4": T, "covariance": None,
              "evidence": 25.0, "frames_tracked": 4, "lag_frames": 1, "clock_offset_s": 0.125,
              "capture_time_s": 10.0, "received_s": 10.2, "published_s": 10.21}
    return topics.encode_json(topics.pose_record(**(fields | overrides)))


def _fused(seq=3, n_own=2):
    return topics.encode_json(topics.fused_record(
        agent="ego", seq=seq, capture_time_s=0.1 * seq, own_boxes=np.ones((n_own, 7)),
        own_scores=np.full(n_own, 0.9), fused_boxes=np.ones((3, 7)), fused_scores=[1, 1, 1],
        collaborators={"rsu_1": np.zeros((1, 7))}))


def test_state_keeps_the_latest_update_of_each_link_and_measures_ages_on_its_clock():
    clock = Clock()
    state = ViewState("ego", clock=clock)
    assert state.feed(topics.poses_key("ego"), _pose(seq=1))
    clock.now = 101.0
    assert state.feed(topics.poses_key("ego"), _pose(seq=2))
    assert state.feed(topics.poses_key("ego"), _pose(
        collaborator="car-9", success=False, reason_code="ambiguous", reason="margin 3 < 9",
        transform_4x4=None, evidence=None, lag_frames=None, clock_offset_s=None))
    assert state.feed(topics.fused_key("ego"), _fused())
    clock.now = 102.5
    snap = state.snapshot()
    assert snap["version"] == 4 and state.version == 4
    assert snap["counts"] == {"poses": 3, "fused": 1, "malformed": 0}
    car, rsu = snap["links"]  # sorted by id
    assert (rsu["collaborator"], rsu["seq"], rsu["updates"]) == ("rsu_1", 2, 2)
    assert rsu["success"] and rsu["reason_code"] == "ok"
    assert (rsu["x_m"], rsu["y_m"]) == (12.0, -3.5)
    assert rsu["yaw_deg"] == pytest.approx(math.degrees(0.5))
    assert (rsu["clock_offset_s"], rsu["lag_frames"], rsu["frames_tracked"]) == (0.125, 1, 4)
    assert rsu["age_s"] == pytest.approx(1.5)
    assert not car["success"] and car["reason_code"] == "ambiguous"
    assert car["x_m"] is None and car["yaw_deg"] is None and car["clock_offset_s"] is None
    frame = snap["frame"]
    assert frame["seq"] == 3 and len(frame["own"]["boxes"]) == 2
    assert frame["collaborators"] == {"rsu_1": [[0.0] * 7]}
    assert frame["age_s"] == pytest.approx(1.5)
    json.dumps(snap, allow_nan=False)  # the page can read it


def _bad_pose(field, value):
    record = json.loads(_pose())
    record[field] = value
    return json.dumps(record).encode()


MALFORMED = [
    ("poses", b"\xff\xfe"),
    ("poses", b"[1, 2]"),
    ("poses", b'{"version": 2}'),
    ("poses", b"[" * 100_000),
    ("poses", _bad_pose("success", "yes")),
    ("poses", _bad_pose("transform_4x4", [[1, 0], [0, 1]])),
    ("poses", _bad_pose("transform_4x4", [["a"] * 4] * 4)),
    ("poses", _bad_pose("seq", 1.5)),
    ("poses", _bad_pose("lag_frames", "3")),
    ("poses", _bad_pose("clock_offset_s", 10 ** 400)),
    ("poses", _bad_pose("collaborator", "a/b")),
    ("poses", _bad_pose("agent", "other")),
    ("poses", _fused()),
    ("fused", _pose()),
    ("fused", json.dumps(json.loads(_fused()) | {"own": {"boxes": [[1, 2]], "scores": [1]}})
     .encode()),
    ("fused", json.dumps(json.loads(_fused()) | {"own": {"boxes": [], "scores": [[1]]}})
     .encode()),
    ("fused", json.dumps(json.loads(_fused()) | {"collaborators": [1]}).encode()),
    ("fused", json.dumps(json.loads(_fused()) | {"collaborators": {"x": [[0] * 6]}}).encode()),
]


@pytest.mark.parametrize(("kind", "payload"), MALFORMED)
def test_a_malformed_payload_is_counted_and_dropped(kind, payload):
    state = ViewState("ego")
    state.feed(topics.poses_key("ego"), _pose())
    before = state.snapshot()
    assert not state.feed(f"freealign/ego/{kind}", payload)
    after = state.snapshot()
    assert state.malformed == 1 and after["counts"]["malformed"] == 1
    assert after["last_error"].startswith(f"freealign/ego/{kind}: ")
    assert after["links"][0]["seq"] == before["links"][0]["seq"] and after["version"] == 1
    assert after["frame"] is None


@pytest.mark.parametrize("key", ["freealign/other/poses", "freealign/ego/detections",
                                 "freealign/ego/poses/x", "elsewhere"])
def test_payloads_on_other_keys_are_malformed(key):
    state = ViewState("ego")
    assert not state.feed(key, _pose())
    assert state.malformed == 1 and state.snapshot()["links"] == []


def test_bad_arguments_name_themselves():
    with pytest.raises(ValueError, match="agent"):
        ViewState("a/b")
    state = ViewState("ego")
    with pytest.raises(ValueError, match="port"):
        ViewServer(state, port=70000)
    with pytest.raises(ValueError, match="host"):
        ViewServer(state, host="")
    with pytest.raises(ValueError, match="heartbeat_s"):
        ViewServer(state, port=0, heartbeat_s=0)
    with pytest.raises(TypeError, match="state"):
        ViewServer("ego", port=0)
    with pytest.raises(ValueError, match="--connect: expected a Zenoh endpoint"):
        check_endpoint("127.0.0.1:7447", "--connect")
    assert check_endpoint("tcp/127.0.0.1:7447", "x") == "tcp/127.0.0.1:7447"
    with pytest.raises(ValueError, match="at least one endpoint"):
        ZenohFeed(state)
    with pytest.raises(ValueError, match="listen"):
        ZenohFeed(state, listen=["nowhere"])


def _get(url, timeout=5.0):
    with urllib.request.urlopen(url, timeout=timeout) as response:
        return response.status, response.headers["Content-Type"], response.read()


def test_the_server_serves_the_page_the_state_and_a_stream_of_updates():
    state = ViewState("ego")
    with ViewServer(state, port=0, min_interval_s=0.01, heartbeat_s=0.2) as server:
        assert server.url == f"http://127.0.0.1:{server.port}/"
        status, kind, page = _get(server.url)
        assert status == 200 and kind.startswith("text/html") and b"view.js" in page
        status, kind, script = _get(server.url + "view.js")
        assert kind.startswith("text/javascript") and b"freealignView" in script
        with pytest.raises(urllib.error.HTTPError) as info:
            _get(server.url + "nothing")
        assert info.value.code == 404
        assert json.loads(_get(server.url + "state")[2])["links"] == []

        stream = urllib.request.urlopen(server.url + "events", timeout=5.0)
        events = []

        def read() -> None:
            for line in stream:
                if line.startswith(b"data: "):
                    events.append(json.loads(line[6:]))
                    if events[-1]["version"] >= 2:
                        return

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        deadline = time.monotonic() + 5
        while not events and time.monotonic() < deadline:
            time.sleep(0.01)
        state.feed(topics.poses_key("ego"), _pose(seq=1))
        state.feed(topics.fused_key("ego"), _fused())
        reader.join(5)
        assert events and events[0]["version"] == 0
        assert events[-1]["version"] == 2 and events[-1]["links"][0]["seq"] == 1
        assert events[-1]["frame"]["fused"]["scores"] == [1.0, 1.0, 1.0]
        stream.close()
    with pytest.raises(urllib.error.URLError):
        _get(server.url, timeout=1.0)


def test_the_stream_repeats_the_state_when_nothing_changes():
    state = ViewState("ego")
    with ViewServer(state, port=0, heartbeat_s=0.1) as server, urllib.request.urlopen(
            server.url + "events", timeout=5.0) as stream:
        start = time.monotonic()
        seen = 0
        for line in stream:
            seen += line.startswith(b"data: ")
            if seen == 3:
                break
        assert time.monotonic() - start < 2.0


def test_view_command_checks_its_arguments_before_it_starts(capsys):
    assert main(["view", "--agent", "ego"]) == 2
    assert "--listen / --connect" in capsys.readouterr().err
    assert main(["view", "--agent", "e/x", "--connect", "tcp/127.0.0.1:1"]) == 2
    assert "--agent" in capsys.readouterr().err
    assert main(["view", "--agent", "ego", "--connect", "localhost:7447"]) == 2
    assert "--connect: expected a Zenoh endpoint" in capsys.readouterr().err
    assert main(["view", "--agent", "ego", "--listen", "tcp/127.0.0.1:1", "--port",
                 "-1"]) == 2
    assert "--port" in capsys.readouterr().err


def test_view_command_names_the_extra_it_needs(hide_modules, capsys):
    hide_modules("zenoh")
    assert main(["view", "--agent", "ego", "--connect", "tcp/127.0.0.1:1", "--port", "0"]) == 2
    assert capsys.readouterr().err.strip() == ("freealign view needs eclipse-zenoh: pip "
                                               "install 'freealign[live]'")


@pytest.mark.skipif(missing_extra("live") is not None and os.environ.get(
    "FREEALIGN_EXPECT_EXTRAS") != "all", reason="the live view needs freealign[live] (zenoh)")
def test_view_command_serves_what_a_publisher_sends_and_stops_on_sigterm():
    from freealign.live._zenoh import open_session

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    process = subprocess.Popen(
        [sys.executable, "-m", "freealign", "view", "--agent", "ego", "--listen", endpoint,
         "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env=os.environ | {"PYTHONPATH": os.pathsep.join(sys.path)})
    try:
        line = process.stdout.readline()
        assert line.startswith("freealign view: agent ego at http://127.0.0.1:"), (
            line, process.stderr.read() if process.poll() is not None else "")
        url = line.split(" at ", 1)[1].split(" ", 1)[0]
        session = open_session([], [endpoint])
        try:
            publisher = session.declare_publisher(topics.poses_key("ego"))
            deadline = time.monotonic() + 10
            links = []
            while not links and time.monotonic() < deadline:
                publisher.put(_pose())
                publisher.put(b"not json")
                time.sleep(0.1)
                links = json.loads(_get(url + "state")[2])["links"]
        finally:
            session.close()
        assert links and links[0]["collaborator"] == "rsu_1"
        process.send_signal(signal.SIGTERM)
        out, err = process.communicate(timeout=10)
        assert process.returncode == 0, err
        assert "freealign view: stopped (" in out and "malformed payloads)" in out
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
