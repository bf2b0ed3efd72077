"""Opening Zenoh sessions the way the live runtime uses them (extra ``live``).

Every session is a peer (no router, no broker) with explicit endpoints: it listens on
``listen`` and connects to ``connect``; multicast scouting and gossip are off, so a session
talks only to the endpoints it was given (nothing is discovered behind the user's back, and a
node behind the replay driver's relay hears the others only through it). ``zenoh`` is imported
here, when a session opens, never by ``import freealign``.
"""

from __future__ import annotations

import json
import re
import socket
from collections.abc import Sequence
from typing import Any

from freealign._extras import require

__all__ = ["check_endpoint", "free_port", "open_session", "publisher", "zenoh_module"]

_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream)/\S+$")


def check_endpoint(endpoint: object, name: str) -> str:
    """``endpoint`` if it looks like a Zenoh locator (``tcp/HOST:PORT``, ``udp/...``...).

    Raises:
        ValueError: anything else (the message names ``name``).
    """
    if not isinstance(endpoint, str) or not _ENDPOINT.match(endpoint):
        raise ValueError(f"{name}: expected a Zenoh endpoint such as tcp/127.0.0.1:7447, got "
                         f"{endpoint!r}")
    return endpoint


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that was free a moment ago (bind to port 0, read, close)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def zenoh_module(feature: str) -> Any:
    """The imported ``zenoh`` package.

    Raises:
        MissingExtraError: it is not installed (``pip install 'freealign[live]'``).
    """
    require(feature, "live")
    import zenoh

    return zenoh


def open_session(listen: Sequence[str] = (), connect: Sequence[str] = (), *,
                 feature: str = "the live runtime") -> Any:
    """A Zenoh peer session listening on ``listen`` and connected to ``connect``.

    Args:
        listen: endpoints to listen on (``tcp/127.0.0.1:7447``); empty: none.
        connect: endpoints of other peers to connect to; the session keeps retrying those
            that are not up yet.
        feature: what opens it, for the missing-extra message.

    Raises:
        ValueError: an endpoint that is not a Zenoh locator.
        MissingExtraError: ``zenoh`` is not installed.
    """
    listen = [check_endpoint(e, "listen") for e in listen]
    connect = [check_endpoint(e, "connect") for e in connect]
    zenoh = zenoh_module(feature)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    return zenoh.open(conf)


def publisher(session: Any, key: str) -> Any:
    """A publisher on ``key`` that waits for buffer space instead of dropping a message
    (Zenoh's default for publications is to drop when the outgoing queue is full): the live
    runtime's loss is the replay's own, counted, never the transport's silently."""
    zenoh = zenoh_module("the live runtime")
    return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
