"""The live view: a local web page of one agent's BEV and links, fed by its node's topics.

Three parts, usable alone (docs/view.md):

* :class:`ViewState` keeps what the page shows: the latest pose update of every link (from
  ``freealign/<agent>/poses``) and the latest fused frame (``freealign/<agent>/fused``). It
  checks every payload; a malformed one is counted and dropped, never raised.
* :class:`ViewServer` serves the page (package data ``freealign/live/static``), the state as
  JSON (``GET /state``) and its updates as Server-Sent Events (``GET /events``: one
  ``data:`` line with the state after each change, at most every ``min_interval_s``, and at
  least every ``heartbeat_s``), on the standard library's threading HTTP server.
* :class:`ZenohFeed` subscribes to the agent's two topics over Eclipse Zenoh (extra
  ``live``) and feeds a :class:`ViewState`; ``zenoh`` is imported only when it opens.

``freealign view --agent ID`` (:mod:`freealign.cli.view`) runs all three.
"""

from __future__ import annotations

import http.server
import importlib.resources
import logging
import math
import threading
import time
from collections.abc import Iterable, Mapping
from typing import Any, Self

from freealign.live._zenoh import check_endpoint, open_session
from freealign.live.topics import (
    check_agent_id,
    decode_json,
    encode_json,
    fused_key,
    key_agent,
    poses_key,
)

__all__ = ["STATIC_FILES", "ViewServer", "ViewState", "ZenohFeed"]

log = logging.getLogger(__name__)

STATIC_FILES: dict[str, tuple[str, str]] = {
    "/": ("view.html", "text/html; charset=utf-8"),
    "/view.html": ("view.html", "text/html; charset=utf-8"),
    "/view.js": ("view.js", "text/javascript; charset=utf-8"),
}
"""URL path -> (file of ``freealign/live/static``, content type) the server answers with."""

_MAX_BOXES = 10_000


class _Malformed(ValueError):
    """A payload field that cannot be shown."""


def _number(record: Mapping[str, Any], key: str, *, optional: bool = True) -> float | None:
    value = record[key]
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(
            value):
        raise _Malformed(f"{key}: expected a finite number{' or null' if optional else ''}, "
                         f"got {value!r}")
    return float(value)


def _integer(record: Mapping[str, Any], key: str, *, optional: bool = False) -> int | None:
    value = record[key]
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, int):
        raise _Malformed(f"{key}: expected an integer{' or null' if optional else ''}, "
                         f"got {value!r}")
    return value


def _text(record: Mapping[str, Any], key: str) -> str:
    value = record[key]
    if not isinstance(value, str):
        raise _Malformed(f"{key}: expected a string, got {value!r}")
    return value


def _pose_xy_yaw(value: object) -> tuple[float, float, float] | None:
    """``(x, y, yaw)`` of a ``(4, 4)`` ``T_ego_from_collab`` (None for null)."""
    if value is None:
        return None
    if not (isinstance(value, list) and len(value) == 4 and all(
            isinstance(row, list) and len(row) == 4 for row in value)):
        raise _Malformed("transform_4x4: expected null or 4 rows of 4 numbers")
    for row in value:
        for v in row:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise _Malformed(f"transform_4x4: expected finite numbers, got {v!r}")
    return float(value[0][3]), float(value[1][3]), math.atan2(value[1][0], value[0][0])


def _boxes(value: object, where: str) -> list[list[float]]:
    """``value`` as a list of rows of 7 finite numbers."""
    if not isinstance(value, list) or len(value) > _MAX_BOXES:
        raise _Malformed(f"{where}: expected a list of at most {_MAX_BOXES} boxes")
    for row in value:
        if not (isinstance(row, list) and len(row) == 7 and all(
                not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
                for v in row)):
            raise _Malformed(f"{where}: expected rows of 7 finite numbers, got {row!r:.80}")
    return value


def _scored(value: object, where: str) -> dict[str, list]:
    if not isinstance(value, dict) or "boxes" not in value or "scores" not in value:
        raise _Malformed(f"{where}: expected an object with boxes and scores")
    boxes = _boxes(value["boxes"], f"{where}.boxes")
    scores = value["scores"]
    if not isinstance(scores, list) or len(scores) != len(boxes):
        raise _Malformed(f"{where}.scores: expected one score per box ({len(boxes)})")
    for score in scores:
        if score is not None and (isinstance(score, bool) or not isinstance(
                score, (int, float)) or not math.isfinite(score)):
            raise _Malformed(f"{where}.scores: expected numbers or null, got {score!r:.80}")
    return {"boxes": boxes, "scores": scores}


class ViewState:
    """What the live view of ``agent`` shows, fed payload by payload; thread-safe.

    Args:
        agent: the agent whose topics are shown.
        clock: seconds on the view's own clock (default :func:`time.time`); the ages shown
            are measured on it, so no clock of the agents enters them.

    Raises:
        ValueError: an invalid agent id.
    """

    def __init__(self, agent: str, *, clock: Any = time.time) -> None:
        self.agent = check_agent_id(agent)
        self._clock = clock
        self._changed = threading.Condition()
        self._version = 0
        self._links: dict[str, dict[str, Any]] = {}
        self._frame: dict[str, Any] | None = None
        self._counts = {"poses": 0, "fused": 0, "malformed": 0}
        self._last_error: str | None = None

    @property
    def version(self) -> int:
        """The number of payloads accepted so far (every accepted payload changes the state)."""
        with self._changed:
            return self._version

    @property
    def malformed(self) -> int:
        """The number of payloads dropped as malformed."""
        with self._changed:
            return self._counts["malformed"]

    def feed(self, key: str, payload: bytes | bytearray | memoryview) -> bool:
        """Take one payload received on ``key``.

        Returns:
            True when it changed the state; False when it was malformed (counted in
            :attr:`malformed`, the reason kept as the snapshot's ``last_error``): not JSON of
            the topic's kind (:func:`freealign.live.topics.decode_json`), a field of the wrong
            type, a key other than this agent's ``poses`` / ``fused``, or a record of another
            agent.
        """
        try:
            agent, kind = key_agent(key)
            if agent != self.agent or kind not in ("poses", "fused"):
                raise _Malformed(f"key {key!r} is not freealign/{self.agent}/poses or /fused")
            record = decode_json(payload, kind)
            if record["agent"] != self.agent:
                raise _Malformed(f"agent {record['agent']!r} on {key!r}")
            entry = self._link(record) if kind == "poses" else self._fused(record)
        except (ValueError, TypeError, OverflowError, RecursionError) as error:  # never raised
            with self._changed:
                self._counts["malformed"] += 1
                self._last_error = f"{key}: {error}"
            log.debug("dropped a malformed payload on %s: %s", key, error)
            return False
        with self._changed:
            received = float(self._clock())
            entry["received_s"] = received
            if kind == "poses":
                previous = self._links.get(entry["collaborator"])
                entry["updates"] = 1 + (previous["updates"] if previous else 0)
                self._links[entry["collaborator"]] = entry
            else:
                self._frame = entry
            self._counts[kind] += 1
            self._version += 1
            self._changed.notify_all()
        return True

    @staticmethod
    def _link(record: Mapping[str, Any]) -> dict[str, Any]:
        collaborator = record["collaborator"]
        try:
            check_agent_id(collaborator)
        except ValueError as error:
            raise _Malformed(f"collaborator: {error}") from None
        success = record["success"]
        if not isinstance(success, bool):
            raise _Malformed(f"success: expected true or false, got {success!r}")
        pose = _pose_xy_yaw(record["transform_4x4"])
        return {"collaborator": collaborator, "success": success,
                "reason_code": _text(record, "reason_code"), "reason": _text(record, "reason"),
                "seq": _integer(record, "seq"),
                "x_m": None if pose is None else pose[0],
                "y_m": None if pose is None else pose[1],
                "yaw_deg": None if pose is None else math.degrees(pose[2]),
                "evidence": _number(record, "evidence"),
                "frames_tracked": _integer(record, "frames_tracked"),
                "lag_frames": _integer(record, "lag_frames", optional=True),
                "clock_offset_s": _number(record, "clock_offset_s"),
                "capture_time_s": _number(record, "capture_time_s", optional=False)}

    @staticmethod
    def _fused(record: Mapping[str, Any]) -> dict[str, Any]:
        collaborators = record["collaborators"]
        if not isinstance(collaborators, dict):
            raise _Malformed("collaborators: expected an object of id -> boxes")
        aligned = {}
        for collaborator, boxes in collaborators.items():
            try:
                check_agent_id(collaborator)
            except ValueError as error:
                raise _Malformed(f"collaborators: {error}") from None
            aligned[collaborator] = _boxes(boxes, f"collaborators[{collaborator!r}]")
        return {"seq": _integer(record, "seq"),
                "capture_time_s": _number(record, "capture_time_s", optional=False),
                "own": _scored(record["own"], "own"), "fused": _scored(record["fused"], "fused"),
                "collaborators": aligned}

    def snapshot(self) -> dict[str, Any]:
        """The state as the page reads it (JSON-ready).

        Returns:
            ``agent``; ``version`` (payloads accepted); ``now_s`` (the view's clock);
            ``counts`` (``poses``, ``fused``, ``malformed``); ``last_error`` (the last malformed
            payload's reason, or None); ``links``: one object per collaborator, sorted by id,
            with the pose update's fields (``success``, ``reason_code``, ``reason``, ``seq``,
            ``evidence``, ``frames_tracked``, ``lag_frames``, ``clock_offset_s``,
            ``capture_time_s``), the pose as ``x_m``, ``y_m``, ``yaw_deg`` (None when the
            update carries no transform), ``updates`` (updates received), ``received_s`` and
            ``age_s`` on the view's clock; ``frame``: None before the first fused frame, else
            ``seq``, ``capture_time_s``, ``own`` and ``fused`` (``boxes`` rows of 7,
            ``scores``), ``collaborators`` (id -> aligned boxes), ``received_s``, ``age_s``.
        """
        with self._changed:
            now = float(self._clock())
            links = [dict(self._links[c], age_s=now - self._links[c]["received_s"])
                     for c in sorted(self._links)]
            frame = None if self._frame is None else dict(
                self._frame, age_s=now - self._frame["received_s"])
            return {"agent": self.agent, "version": self._version, "now_s": now,
                    "counts": dict(self._counts), "last_error": self._last_error,
                    "links": links, "frame": frame}

    def wait(self, version: int, timeout: float) -> int:
        """Block until :attr:`version` differs from ``version`` or ``timeout`` s pass.

        Returns:
            The version now.
        """
        with self._changed:
            self._changed.wait_for(lambda: self._version != version, timeout=timeout)
            return self._version

    def _wake(self) -> None:
        with self._changed:
            self._changed.notify_all()


def _static(name: str) -> bytes:
    return importlib.resources.files("freealign.live").joinpath("static", name).read_bytes()


class _Handler(http.server.BaseHTTPRequestHandler):
    server: _HTTPServer
    protocol_version = "HTTP/1.1"

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("%s %s", self.address_string(), format % args)

    def _send(self, status: int, body: bytes, content_type: str) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def do_GET(self) -> None:
        path = self.path.split("?", 1)[0]
        if path in STATIC_FILES:
            name, content_type = STATIC_FILES[path]
            self._send(200, self.server.files[name], content_type)
        elif path == "/state":
            self._send(200, encode_json(self.server.state.snapshot()),
                       "application/json; charset=utf-8")
        elif path == "/events":
            self._events()
        else:
            self._send(404, b"not found\n", "text/plain; charset=utf-8")

    def _events(self) -> None:
        server = self.server
        self.close_connection = True
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("Connection", "close")
        self.end_headers()
        version = -1
        try:
            self.wfile.write(b"retry: 1000\n\n")
            while not server.stopping.is_set():
                snapshot = server.state.snapshot()
                version = snapshot["version"]
                self.wfile.write(b"data: " + encode_json(snapshot) + b"\n\n")
                self.wfile.flush()
                server.stopping.wait(server.min_interval_s)
                version = server.state.wait(version, server.heartbeat_s)
        except (BrokenPipeError, ConnectionResetError):
            log.debug("an event stream closed")


class _HTTPServer(http.server.ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self, address: tuple[str, int], state: ViewState, files: dict[str, bytes],
                 min_interval_s: float, heartbeat_s: float) -> None:
        self.state = state
        self.files = files
        self.min_interval_s = min_interval_s
        self.heartbeat_s = heartbeat_s
        self.stopping = threading.Event()
        super().__init__(address, _Handler)


class ViewServer:
    """The page, ``/state`` and ``/events`` of a :class:`ViewState` over HTTP.

    The socket is bound here (``port=0`` takes a free port, :attr:`port` tells which);
    :meth:`start` serves it on a background thread, :meth:`close` stops it. A context manager
    starts and closes it.

    Args:
        state: what to show.
        host: the address to listen on (default ``127.0.0.1``: this machine only).
        port: the TCP port (default 8000; 0: any free one).
        min_interval_s: the shortest time between two events of one stream (s).
        heartbeat_s: the longest (s): the state is sent again when nothing changed, so the
            ages on the page keep counting.

    Raises:
        ValueError: a bad argument (named).
        TypeError: ``state`` is not a :class:`ViewState`.
        OSError: the address cannot be bound (in use, not this machine's).
    """

    def __init__(self, state: ViewState, *, host: str = "127.0.0.1", port: int = 8000,
                 min_interval_s: float = 0.1, heartbeat_s: float = 1.0) -> None:
        if not isinstance(state, ViewState):
            raise TypeError(f"state: expected a ViewState, got {type(state).__name__}")
        if not isinstance(host, str) or not host:
            raise ValueError(f"host: expected a host name or address, got {host!r}")
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"port: expected an integer in [0, 65535], got {port!r}")
        for name, value in (("min_interval_s", min_interval_s), ("heartbeat_s", heartbeat_s)):
            if not (isinstance(value, (int, float)) and 0 < value < math.inf):
                raise ValueError(f"{name}: expected a positive number of seconds, got {value!r}")
        files = {name: _static(name) for name, _ in STATIC_FILES.values()}
        self.state = state
        self._httpd = _HTTPServer((host, port), state, files, float(min_interval_s),
                                  float(heartbeat_s))
        self._thread: threading.Thread | None = None

    @property
    def host(self) -> str:
        """The address the server listens on."""
        return str(self._httpd.server_address[0])

    @property
    def port(self) -> int:
        """The TCP port the server listens on."""
        return int(self._httpd.server_address[1])

    @property
    def url(self) -> str:
        """The page's address, ``http://HOST:PORT/``."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def start(self) -> Self:
        """Serve on a daemon thread (once); returns the server."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._httpd.serve_forever,
                                            name="freealign-view-http", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """End the event streams, stop serving and release the socket."""
        self._httpd.stopping.set()
        self.state._wake()
        if self._thread is not None:
            self._httpd.shutdown()
            self._thread.join()
            self._thread = None
        self._httpd.server_close()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


class ZenohFeed:
    """Subscribes to ``freealign/<agent>/poses`` and ``/fused`` and feeds ``state``.

    Args:
        state: the state to feed (its agent names the topics).
        listen: endpoints this session listens on (``tcp/127.0.0.1:7448``).
        connect: endpoints it connects to (the node's). At least one endpoint in all:
            multicast scouting is off, so nothing else finds the session.

    Raises:
        ValueError: no endpoint, or one that is not ``<protocol>/<address>``.
        TypeError: ``state`` is not a :class:`ViewState`.
        MissingExtraError: ``zenoh`` is not installed (extra ``live``).
    """

    def __init__(self, state: ViewState, *, listen: Iterable[str] = (),
                 connect: Iterable[str] = ()) -> None:
        if not isinstance(state, ViewState):
            raise TypeError(f"state: expected a ViewState, got {type(state).__name__}")
        listen = [check_endpoint(e, "listen") for e in listen]
        connect = [check_endpoint(e, "connect") for e in connect]
        if not listen and not connect:
            raise ValueError("listen / connect: expected at least one endpoint (multicast "
                             "scouting is off)")
        self.state = state
        self._session = open_session(listen, connect, feature="the live view")
        self._subscribers = []
        try:
            for key in (poses_key(state.agent), fused_key(state.agent)):
                self._subscribers.append(self._session.declare_subscriber(key, self._receive))
        except BaseException:
            self._session.close()
            raise

    def _receive(self, sample: Any) -> None:
        self.state.feed(str(sample.key_expr), sample.payload.to_bytes())

    def close(self) -> None:
        """Undeclare the subscribers and close the session."""
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self._subscribers = []
        self._session.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
