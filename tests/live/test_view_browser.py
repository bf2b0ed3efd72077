"""The live view in a real browser: playwright for Python driving Debian's chromium.

A view (state, Zenoh feed listening on a free port, HTTP server on another) shows agent
``ego``; a *source* connected to the view's endpoint publishes on ``freealign/ego/poses`` and
``/fused`` until the test ends. The ``source`` fixture is parametrised: a synthetic publisher,
and two real ``freealign node`` processes fed a drive (the page shows the node's own link); a
source factory takes the view's Zenoh endpoint and returns a :class:`Source`.

Chromium is ``$FREEALIGN_CHROMIUM`` or the first of ``chromium`` / ``chromium-browser`` on
PATH (CI's full stage installs Debian's with apt; playwright's own download is never used).
Without playwright, zenoh or chromium the test skips, except under
``FREEALIGN_EXPECT_EXTRAS=all``, where it fails: the full stage must run it.
``FREEALIGN_VIEW_SCREENSHOT=PATH`` saves a screenshot of the page (docs/view.png).
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
import pytest

from freealign._extras import missing_extra
from freealign.live import topics
from freealign.live._zenoh import free_port
from freealign.live.view import ViewServer, ViewState, ZenohFeed

AGENT = "ego"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync"]


def _unavailable(reason: str) -> None:
    """Skip, or fail where CI's full stage says every test must run."""
    if os.environ.get("FREEALIGN_EXPECT_EXTRAS") == "all":
        pytest.fail(f"{reason}, and FREEALIGN_EXPECT_EXTRAS=all: the browser test must run")
    pytest.skip(reason)


def chromium_path() -> str | None:
    """``$FREEALIGN_CHROMIUM``, else ``chromium`` or ``chromium-browser`` on PATH."""
    named = os.environ.get("FREEALIGN_CHROMIUM")
    if named:
        return shutil.which(named)
    return shutil.which("chromium") or shutil.which("chromium-browser")


@dataclass
class Source:
    """Something publishing on the view's topics.

    Attributes:
        expected: collaborator -> (verdict ``"accepted"`` / ``"rejected"``, reason code) the
            page must show.
        close: stops it.
        own_boxes: the number of own boxes per frame (None when it varies).
        aligned: collaborator -> aligned boxes per frame (for the accepted links it knows).
        malformed: whether it sends malformed payloads too (the page must count them).
    """

    expected: dict[str, tuple[str, str]]
    close: Callable[[], None]
    own_boxes: int | None = None
    aligned: dict[str, int] = field(default_factory=dict)
    malformed: bool = False


def _scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A street scene in the ego's frame: own boxes, the collaborator's aligned boxes, fused."""
    rng = np.random.default_rng(14)
    centres = [(8, 3.5), (15, -3.2), (22, 3.4), (28, -3.1), (-7, -3.4), (-15, 3.6), (4, -9),
               (18, 10)]
    own = np.array([[x, y, 0.8, 4.5, 1.9, 1.6, rng.normal(0, 0.05) + (
        math.pi / 2 if abs(y) > 9 else 0)] for x, y in centres])
    seen = own[[0, 1, 2, 3, 7]].copy()
    seen[:, :2] += rng.normal(0, 0.25, (len(seen), 2))
    theirs = np.array([[38, 3.4, 0.8, 4.4, 1.8, 1.5, 0.02], [43, -3.2, 0.8, 4.6, 1.9, 1.6, 0.0],
                       [31, 9, 0.8, 0.8, 0.8, 1.7, 0.0]])
    aligned = np.vstack([seen, theirs])
    fused = np.vstack([own, theirs])
    return own, aligned, fused


def synthetic_source(endpoint: str) -> Source:
    """Publishes, 20 times a second until closed: a pose update of an accepted link
    (``rsu_1``, its pose moving) and of a rejected one (``car_2``, ``ambiguous``), a fused
    frame; and every second a malformed payload."""
    from freealign.live._zenoh import open_session

    own, aligned, fused = _scene()
    session = open_session([], [endpoint])
    poses = session.declare_publisher(topics.poses_key(AGENT))
    frames = session.declare_publisher(topics.fused_key(AGENT))
    stop = threading.Event()

    def publish() -> None:
        seq = 0
        while not stop.is_set():
            if seq % 20 == 0:
                poses.put(b"{not json")
            t = 0.05 * seq
            yaw = math.pi + 0.05 * math.sin(t)
            T = np.eye(4)
            T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
            T[:2, 3] = [36.0 - 0.5 * t, 0.3 * math.sin(t)]
            poses.put(topics.encode_json(topics.pose_record(
                agent=AGENT, collaborator="rsu_1", seq=seq, success=True, reason_code="ok",
                reason="ok", transform_4x4=T, covariance=np.diag([0.01, 0.01, 1e-4]),
                evidence=40.0 + seq % 7, frames_tracked=seq + 1, lag_frames=1,
                clock_offset_s=0.132, capture_time_s=t + 0.132, received_s=t + 0.2,
                published_s=t + 0.21)))
            poses.put(topics.encode_json(topics.pose_record(
                agent=AGENT, collaborator="car_2", seq=seq, success=False,
                reason_code="ambiguous", reason="ambiguous: margin 4.1 nats < 9.0",
                transform_4x4=None, covariance=None, evidence=7.5, frames_tracked=0,
                lag_frames=None, clock_offset_s=None, capture_time_s=t, received_s=t + 0.2,
                published_s=t + 0.21)))
            frames.put(topics.encode_json(topics.fused_record(
                agent=AGENT, seq=seq, capture_time_s=t, own_boxes=own,
                own_scores=np.full(len(own), 0.9), fused_boxes=fused,
                fused_scores=np.full(len(fused), 0.8), collaborators={"rsu_1": aligned})))
            seq += 1
            stop.wait(0.05)

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()

    def close() -> None:
        stop.set()
        thread.join()
        session.close()

    return Source(expected={"rsu_1": ("accepted", "ok"), "car_2": ("rejected", "ambiguous")},
                  close=close, own_boxes=len(own), aligned={"rsu_1": len(aligned)},
                  malformed=True)


def node_source(endpoint: str) -> Source:
    """Two real ``freealign node`` processes, ``ego`` (connected to the view) and ``car_1``
    (connected to ``ego``), fed a synthetic drive at 10 Hz on their input keys until closed:
    the page shows ``ego``'s link to ``car_1`` as the node publishes it."""
    from live_drive import PERIOD_S, drive, start_node

    from freealign.live._zenoh import open_session
    from freealign.live.message import encode_message
    from freealign.live.node import input_key

    ep_ego, ep_car, ep_feed = (f"tcp/127.0.0.1:{free_port()}" for _ in range(3))
    nodes = [start_node(AGENT, ep_ego, [endpoint])]
    nodes.append(start_node("car_1", ep_car, [ep_ego]))
    feed = open_session([ep_feed], [ep_ego, ep_car])
    world = drive(120, agents=(AGENT, "car_1"))
    stop = threading.Event()

    def publish() -> None:
        for k in range(120):
            if stop.is_set():
                return
            for agent in (AGENT, "car_1"):
                feed.put(input_key(agent), encode_message(world[agent][0][k]))
            stop.wait(PERIOD_S)

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()

    def close() -> None:
        stop.set()
        thread.join()
        feed.close()
        for proc in nodes:
            proc.send_signal(signal.SIGTERM)
        assert [proc.wait(10) for proc in nodes] == [0, 0]

    return Source(expected={"car_1": ("accepted", "ok")}, close=close)


SOURCES: dict[str, Callable[[str], Source]] = {"synthetic": synthetic_source,
                                               "nodes": node_source}
"""Source name -> factory taking the view's Zenoh endpoint."""


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    """A headless chromium under playwright."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _unavailable("playwright is not installed (it comes with freealign[test])")
    executable = chromium_path()
    if executable is None:
        _unavailable("no chromium: apt-get install chromium, or set FREEALIGN_CHROMIUM")
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        yield browser
        browser.close()


@dataclass
class View:
    """A running view of :data:`AGENT`."""

    state: ViewState
    server: ViewServer
    endpoint: str


@pytest.fixture
def view() -> Iterator[View]:
    if missing_extra("live") is not None:
        _unavailable("the live view needs freealign[live] (zenoh)")
    state = ViewState(AGENT)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with ZenohFeed(state, listen=[endpoint]), ViewServer(state, port=0) as server:
        yield View(state, server, endpoint)


@pytest.fixture(params=sorted(SOURCES))
def source(request: pytest.FixtureRequest, view: View) -> Iterator[Source]:
    published = SOURCES[request.param](view.endpoint)
    yield published
    published.close()


def _cell(page, collaborator: str, field: str) -> str:
    return page.locator(f'#links tr[data-collaborator="{collaborator}"] td.{field}').inner_text()


def test_the_page_shows_the_links_and_the_bev_and_updates(browser, view, source):
    page = browser.new_page(viewport={"width": 1100, "height": 640})
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    try:
        page.goto(view.server.url)
        ids = sorted(source.expected)
        page.wait_for_function(
            "ids => { const s = window.freealignView.snapshot; return s && s.frame && "
            "ids.every(id => s.links.some(l => l.collaborator === id)); }", arg=ids,
            timeout=15_000)
        assert page.inner_text("#agent") == AGENT
        rows = page.locator("#links tbody tr")
        assert sorted(rows.nth(k).get_attribute("data-collaborator")
                      for k in range(rows.count())) == ids
        for collaborator, (verdict, reason_code) in source.expected.items():
            assert _cell(page, collaborator, "verdict") == verdict
            assert _cell(page, collaborator, "reason_code") == reason_code
            assert float(_cell(page, collaborator, "age_s")) < 3.0
        accepted = [c for c, (verdict, _) in source.expected.items() if verdict == "accepted"]
        rejected = [c for c, (verdict, _) in source.expected.items() if verdict == "rejected"]
        for collaborator in rejected:
            assert _cell(page, collaborator, "x_m") == "–"
        first = {c: (_cell(page, c, "seq"), _cell(page, c, "x_m")) for c in accepted}
        updates = page.evaluate("window.freealignView.updates")
        page.wait_for_function(f"window.freealignView.updates >= {updates + 3}",
                               timeout=10_000)
        for collaborator in accepted:
            seq, x = _cell(page, collaborator, "seq"), _cell(page, collaborator, "x_m")
            assert int(seq) > int(first[collaborator][0])
            assert x != first[collaborator][1], "the pose did not change on the page"
        assert "live" in page.inner_text("#status")

        drawn = page.evaluate("window.freealignView.drawn")
        assert page.evaluate("window.freealignView.drawnBoxes") > 0
        if source.own_boxes is not None:
            assert drawn["own"] == source.own_boxes
        for collaborator, n in source.aligned.items():
            assert drawn["collaborators"][collaborator] == n
        assert drawn["fused"] > 0
        # the pixels: the fused boxes' green and each aligned collaborator's colour are drawn
        colours = page.evaluate("""ids => {
            const c = document.getElementById("bev");
            const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
            const rgb = (hex) => [1, 3, 5].map((k) => parseInt(hex.slice(k, k + 2), 16));
            const near = (k, [r, g, b]) => Math.abs(d[k] - r) + Math.abs(d[k + 1] - g) +
                Math.abs(d[k + 2] - b) < 60;
            const counts = {green: 0};
            const wanted = ids.map((id) => [id, rgb(window.freealignView.colours[id])]);
            for (const [id] of wanted) counts[id] = 0;
            for (let k = 0; k < d.length; k += 4) {
                if (d[k + 1] > d[k] + 40 && d[k + 1] > d[k + 2] + 40) counts.green += 1;
                for (const [id, colour] of wanted) if (near(k, colour)) counts[id] += 1;
            }
            return counts;
        }""", list(source.aligned))
        assert colours["green"] > 200, colours
        assert all(colours[c] > 50 for c in source.aligned), colours
        # one evaluation reads the snapshot and the status it rendered: a snapshot arriving
        # between two reads would update the status after the counts were read
        counts, status = page.evaluate("() => [window.freealignView.snapshot.counts, "
                                       "document.getElementById('status').innerText]")
        assert f"{counts['malformed']} malformed payloads" in status
        if source.malformed:
            assert counts["malformed"] >= 1 and view.state.malformed >= 1
        screenshot = os.environ.get("FREEALIGN_VIEW_SCREENSHOT")
        if screenshot:
            page.screenshot(path=screenshot, full_page=True)
        assert errors == []
    finally:
        page.close()
