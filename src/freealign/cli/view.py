"""``freealign view``: serve the live view of one agent (docs/view.md).

::

    freealign view --agent ID [--listen ENDPOINT ...] [--connect ENDPOINT ...]
                   [--host 127.0.0.1] [--port 8000]

Subscribes to ``freealign/<ID>/poses`` and ``freealign/<ID>/fused`` over Zenoh (peer mode on
the given endpoints, multicast scouting off: at least one ``--listen`` or ``--connect``) and
serves the page at ``http://HOST:PORT/`` (:mod:`freealign.live.view`) until interrupted
(Ctrl-C or SIGTERM, exit status 0). It prints one line with the page's address when it is
ready; ``--port 0`` takes a free port. Needs the ``[live]`` extra (eclipse-zenoh).
"""

from __future__ import annotations

import argparse
import signal
import threading

from freealign.cli._checks import require_extra
from freealign.live._zenoh import check_endpoint
from freealign.live.topics import check_agent_id
from freealign.live.view import ViewServer, ViewState, ZenohFeed

__all__ = ["add_parser", "run"]


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Add ``view`` to a ``freealign`` subparsers object (``run`` set to :func:`run`)."""
    p = subparsers.add_parser(
        "view", help="serve a live web page of an agent's BEV and links (Zenoh topics)",
        description="Subscribe to an agent's poses and fused topics over Zenoh and serve a "
                    "web page that draws its bird's-eye view and its links, updating live.")
    p.add_argument("--agent", required=True, metavar="ID", help="the agent to show")
    p.add_argument("--listen", nargs="+", action="extend", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoints to listen on, e.g. tcp/127.0.0.1:7448")
    p.add_argument("--connect", nargs="+", action="extend", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoints to connect to (the node's), e.g. tcp/127.0.0.1:7447")
    p.add_argument("--host", default="127.0.0.1",
                   help="address the page is served on (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8000,
                   help="TCP port of the page (default 8000; 0: any free port)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace, stop: threading.Event | None = None) -> int:
    """Serve the view of ``args.agent`` until Ctrl-C, SIGTERM or ``stop`` is set.

    Raises:
        ValueError: a bad agent id, endpoint or port (named by its option).
        OSError: the page's address cannot be bound.
        MissingExtraError: eclipse-zenoh is not installed.
    """
    try:
        agent = check_agent_id(args.agent)
    except ValueError as error:
        raise ValueError(f"--{error}") from None
    listen = [check_endpoint(e, "--listen") for e in args.listen]
    connect = [check_endpoint(e, "--connect") for e in args.connect]
    if not listen and not connect:
        raise ValueError("--listen / --connect: give at least one Zenoh endpoint (multicast "
                         "scouting is off, so nothing finds the view otherwise)")
    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port: expected 0 to 65535, got {args.port}")
    require_extra("view", "live")
    stop = threading.Event() if stop is None else stop
    state = ViewState(agent)
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set()) if main_thread else None
    try:
        _serve(state, args.host, args.port, listen, connect, stop)
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
    print(f"freealign view: stopped ({state.snapshot()['counts']['poses']} pose updates, "
          f"{state.malformed} malformed payloads)", flush=True)
    return 0


def _serve(state: ViewState, host: str, port: int, listen: list[str], connect: list[str],
           stop: threading.Event) -> None:
    with ViewServer(state, host=host, port=port) as server, ZenohFeed(
            state, listen=listen, connect=connect):
        endpoints = ", ".join([f"listen {e}" for e in listen] + [f"connect {e}" for e in connect])
        print(f"freealign view: agent {state.agent} at {server.url} (zenoh: {endpoints}); "
              f"Ctrl-C stops", flush=True)
        try:
            while not stop.wait(0.5):
                pass
        except KeyboardInterrupt:
            pass
