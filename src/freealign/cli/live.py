"""``freealign node`` and ``freealign replay``: the live runtime over Eclipse Zenoh (docs/live.md)."""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
import time
from pathlib import Path

from freealign.cli._checks import check_output_file, require_extra

__all__ = ["add_parsers", "run_node", "run_replay"]


def add_parsers(subparsers: argparse._SubParsersAction) -> None:
    """Register ``node`` and ``replay`` on a ``subparsers`` object of the ``freealign`` parser."""
    node = subparsers.add_parser(
        "node", help="run one agent of the live runtime (Zenoh peer)",
        description="One agent: publishes its detections, tracks a link per collaborator it "
                    "hears, publishes poses and fused detections (docs/live.md). Stops on "
                    "SIGINT / SIGTERM.")
    node.add_argument("--agent", required=True, help="agent id (letters, digits, _ and -)")
    node.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                      help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    node.add_argument("--connect", nargs="+", action="extend", default=[], metavar="ENDPOINT",
                      help="endpoints of peers to connect to (repeatable)")
    node.add_argument("--period-ms", type=float, default=100.0,
                      help="the sensor's frame period (ms, default 100)")
    node.add_argument("--buffer-frames", type=int, default=5,
                      help="own frames kept for the temporal search (default 5)")
    node.add_argument("--queue-size", type=int, default=64,
                      help="capacity of each input queue; the oldest entry is dropped when "
                           "full (default 64)")
    node.add_argument("--clock-offset-ms", type=float, default=0.0,
                      help="add this to the host clock (ms; a replay sets it)")
    node.add_argument("--duration-s", type=float, default=None,
                      help="stop after this many seconds (default: run until a signal)")
    node.add_argument("--stats", default=None, metavar="FILE",
                      help="write the node's counters as JSON here when it stops")
    node.set_defaults(run=run_node)

    from freealign.live.replay import ATTACKS
    from freealign.sim.presets import PRESETS

    rep = subparsers.add_parser(
        "replay", help="simulate a drive and replay it through N live nodes in real time",
        description="Simulate a drive (SUMO) or read one (--scenes), start one `freealign "
                    "node` process per agent, feed each its frames in real time with its own "
                    "clock offset, relay their detections with latency, loss and corruption, "
                    "collect poses and fused detections and score them (docs/live.md).")
    rep.add_argument("--preset", required=True, choices=sorted(PRESETS), help="scene preset")
    rep.add_argument("--agents", type=int, default=3, help="agents (nodes; default 3)")
    rep.add_argument("--frames", type=int, default=50, help="frames to replay (default 50)")
    rep.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    rep.add_argument("--scenes", default=None, metavar="FILE",
                     help="replay this scene file (`freealign simulate` output, .jsonl) "
                          "instead of simulating")
    rep.add_argument("--clock-offset-ms", type=float, default=0.0, metavar="X",
                     help="each node's clock is off by a draw from U(-X, X) ms")
    rep.add_argument("--latency-ms", default="0-0", metavar="A-B",
                     help="relay latency per message, uniform in [A, B] ms (default 0-0)")
    rep.add_argument("--loss", type=float, default=0.0, metavar="P",
                     help="share of relayed messages lost (default 0)")
    rep.add_argument("--malformed", type=float, default=0.0, metavar="Q",
                     help="share of relayed messages corrupted (default 0)")
    rep.add_argument("--attack", choices=ATTACKS, default=None,
                     help="one agent sends a foreign street layout or replays its own old "
                          "messages")
    rep.add_argument("--slowdown", type=float, default=1.0, metavar="S",
                     help="replay S times slower than real time (default 1: real time)")
    rep.add_argument("--json", required=True, metavar="OUT", help="the JSON report")
    rep.add_argument("--no-progress", action="store_true", help="no progress bar")
    rep.set_defaults(run=run_replay)


def run_node(args: argparse.Namespace) -> int:
    """Run ``freealign node`` until SIGINT / SIGTERM (or ``--duration-s``); exit status 0."""
    require_extra("node", "live")
    from freealign.live.node import LiveNode, NodeConfig

    if args.duration_s is not None and not (math.isfinite(args.duration_s)
                                            and args.duration_s > 0):
        raise ValueError(f"--duration-s: expected a positive number, got {args.duration_s}")
    stats = None if args.stats is None else check_output_file(args.stats, "--stats")
    if not (math.isfinite(args.period_ms) and args.period_ms > 0):
        raise ValueError(f"--period-ms: expected a positive number, got {args.period_ms}")
    config = NodeConfig(agent=args.agent, listen=tuple(args.listen),
                        connect=tuple(args.connect), period_s=args.period_ms / 1e3,
                        buffer_frames=args.buffer_frames, queue_size=args.queue_size,
                        clock_offset_s=args.clock_offset_ms / 1e3)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    node = LiveNode(config)
    try:
        node.start()
        print(f"freealign node {config.agent}: ready", flush=True)
        deadline = None if args.duration_s is None else time.monotonic() + args.duration_s
        while not stop.wait(0.2):
            if deadline is not None and time.monotonic() >= deadline:
                break
    finally:
        node.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    counters = node.counters()
    if stats is not None:
        Path(stats).write_text(json.dumps(counters, indent=1) + "\n", encoding="utf-8")
    print(f"freealign node {config.agent}: stopped {json.dumps(counters)}", flush=True)
    return 0


def run_replay(args: argparse.Namespace) -> int:
    """Run ``freealign replay``; exit status 0, the report written to ``--json``."""
    require_extra("replay", "live")
    from freealign.live.replay import ReplayConfig, replay

    out = check_output_file(args.json, "--json")
    lo, sep, hi = str(args.latency_ms).partition("-")
    try:
        latency = (float(lo), float(hi if sep else lo))
    except ValueError:
        raise ValueError(f"--latency-ms: expected A-B in ms, got {args.latency_ms!r}") from None
    config = ReplayConfig(preset=args.preset, agents=args.agents, frames=args.frames,
                          seed=args.seed, clock_offset_ms=args.clock_offset_ms,
                          latency_ms=latency, loss=args.loss, malformed=args.malformed,
                          attack=args.attack, slowdown=args.slowdown)
    report = replay(config, scenes=args.scenes, progress=not args.no_progress)
    Path(out).write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    keys = ("nodes", "node_crashes", "messages_sent", "messages_received", "malformed_dropped",
            "solvable_link_frames", "recall", "false_accepts", "pose_latency_ms_p99",
            "ap50_live", "ap50_offline")
    print(" ".join(f"{k}={report.get(k)}" for k in keys))
    print(f"report -> {out}", file=sys.stderr)
    return 0
