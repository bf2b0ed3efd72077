"""``freealign replay``: a simulated drive replayed through real ``freealign node`` processes.

The driver (this module, one process):

1. takes the frames of one drive: simulated (:func:`freealign.sim.simulate`, one scene of
   ``frames`` frames with ``agents`` agents) or read from a ``freealign simulate`` scene file;
   with an attack, a second scene (a different street) is the attacker's source;
2. starts one ``freealign node`` process per agent (``sys.executable -m freealign node``, the
   environment passed through) with its own clock offset, drawn from ``U(-X, X)`` ms, and waits
   until every node is connected;
3. feeds each node its agent's frames in real time at the preset's rate, on
   :func:`freealign.live.node.input_key` (the binary format, capture times on the node's
   misset clock, odometry from the agent's true poses relative to its first one, the GNSS pose
   where the frames have one). Feeding through a key keeps the node a plain process that could
   as well be fed by a sensor driver on the same machine;
4. is the network between the nodes: the nodes connect to the driver only (a star; gossip and
   multicast scouting are off, and a Zenoh peer does not forward, so a node hears the others
   only through the driver), and the driver relays each detections message a node publishes to
   all the others after a latency drawn from ``U(A, B)`` ms, or loses it with probability
   ``loss``, or corrupts it with probability ``malformed`` (truncated, bad magic, another
   version, a NaN box, oversized: every corruption is invalid, so each one must be counted as
   malformed by every receiving node);
5. collects the nodes' poses and fused detections, stops the nodes with SIGTERM and reads their
   counters, and scores (:func:`score`).

An attacker (``attack``) is one agent whose node is fed another scene's frames:
``"foreign-layout"`` another agent's detections and odometry from the other street,
``"replay"`` its own recording from the other scene (an old drive re-sent as new). Its messages
have no true pose in this scene: any accept of its link is a false accept.
"""

from __future__ import annotations

import heapq
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from freealign._validation import check_nonnegative
from freealign.datasets import Frame
from freealign.geometry import pose_error, se2_from_4x4, se2_inverse
from freealign.live._zenoh import publisher
from freealign.live.message import MAX_MESSAGE_BYTES, DetectionMessage, encode_message
from freealign.live.topics import decode_json, detections_key, fused_key, key_agent, poses_key

__all__ = ["ATTACKS", "ReplayConfig", "replay", "score"]

ATTACKS: tuple[str, ...] = ("foreign-layout", "replay")
"""The attacks :func:`replay` can stage."""

_CORRUPTIONS = ("truncate", "magic", "version", "nan", "oversized")


@dataclass(frozen=True, kw_only=True)
class ReplayConfig:
    """One replay.

    Attributes:
        preset: ``"opv2v"``, ``"dair"`` or ``"v2xsim"`` (the frame rate and sensor models).
        agents: nodes, one per agent (>= 2).
        frames: frames of the drive (>= 2).
        seed: seed of the simulation, the clocks and the network.
        clock_offset_ms: each node's clock is off by ``U(-X, X)`` ms.
        latency_ms: ``(A, B)``, the relay latency per message, ``U(A, B)`` ms.
        loss: share of relayed messages lost.
        malformed: share of relayed messages corrupted.
        attack: None or one of :data:`ATTACKS`.
        slowdown: replay ``slowdown`` times slower than real time (>= 1): frames are fed every
            ``slowdown`` periods and relay latencies stretched as much, while capture times
            keep the drive's own timeline; the pose latency stays wall-clock processing time.
            1 is real time; more shows what the nodes compute when the CPU cannot keep up.
        start_timeout_s: how long the nodes may take to start and connect (s).
        drain_s: how long the driver keeps collecting after the last frame (s).

    Raises:
        ValueError: a bad value (named).
    """

    preset: str
    agents: int = 3
    frames: int = 50
    seed: int = 0
    clock_offset_ms: float = 0.0
    latency_ms: tuple[float, float] = (0.0, 0.0)
    loss: float = 0.0
    malformed: float = 0.0
    attack: str | None = None
    slowdown: float = 1.0
    start_timeout_s: float = 60.0
    drain_s: float = 1.0

    def __post_init__(self) -> None:
        from freealign.sim.presets import PRESETS

        if self.preset not in PRESETS:
            raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {self.preset!r}")
        for name, low in (("agents", 2), ("frames", 2)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
        check_nonnegative("clock_offset_ms", self.clock_offset_ms)
        lo, hi = self.latency_ms
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
            raise ValueError(f"latency_ms: expected 0 <= A <= B, got {self.latency_ms}")
        for name in ("loss", "malformed"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0 <= value <= 1):
                raise ValueError(f"{name}: expected a share in [0, 1], got {value!r}")
        if self.loss + self.malformed > 1:
            raise ValueError(f"loss + malformed: expected <= 1, got {self.loss + self.malformed}")
        if self.attack is not None and self.attack not in ATTACKS:
            raise ValueError(f"attack: expected None or one of {list(ATTACKS)}, got "
                             f"{self.attack!r}")
        if not (math.isfinite(self.slowdown) and self.slowdown >= 1):
            raise ValueError(f"slowdown: expected a number >= 1, got {self.slowdown!r}")
        check_nonnegative("start_timeout_s", self.start_timeout_s)
        check_nonnegative("drain_s", self.drain_s)

    @property
    def period_s(self) -> float:
        """The preset's frame period (s)."""
        from freealign.sim.presets import PRESETS

        return PRESETS[self.preset].frame_period_s


def _drive(config: ReplayConfig, scenes: str | Path | None) -> tuple[list[Frame],
                                                                    list[Frame] | None]:
    """The drive's frames (every one with the same ``agents`` agents) and, with an attack, the
    other scene's frames the attacker sends."""
    n_scenes = 2 if config.attack else 1
    if scenes is not None:
        from freealign.datasets.v2xsim import load_v2xsim

        runs: dict[int, list[Frame]] = {}
        for f in load_v2xsim(scenes):
            runs.setdefault(f.scene, []).append(f)
        runs_list = [r[:config.frames] for r in runs.values()]
    else:
        from freealign.sim import make_config, simulate
        from freealign.sim.presets import PRESETS

        rsu = PRESETS[config.preset].with_rsu
        n_vehicles = config.agents - int(rsu)
        if n_vehicles < 1:
            raise ValueError(f"agents: preset {config.preset!r} needs >= 2 (a vehicle and "
                             f"its roadside unit), got {config.agents}")
        # every agent stays in the drive (no communication range): a node per agent throughout
        overrides: dict[str, Any] = {"frames_per_scene": config.frames,
                                     "n_vehicle_agents": (n_vehicles, n_vehicles),
                                     "comm_range_m": None}
        make_config(config.preset, **overrides)
        frames = [s.frame for s in simulate(config.preset, n_frames=n_scenes * config.frames,
                                            rng=config.seed, **overrides)]
        runs_list = [[f for f in frames if f.scene == s] for s in sorted({f.scene
                                                                         for f in frames})]
    if len(runs_list) < n_scenes:
        raise ValueError(f"scenes: expected {n_scenes} scene(s) (the attack needs a second "
                         f"one), got {len(runs_list)}")
    drive = runs_list[0]
    common = sorted(set.intersection(*(set(f.agents) for f in drive)))
    if len(drive) < config.frames or len(common) < config.agents:
        raise ValueError(f"scenes: the drive has {len(drive)} frames and {len(common)} agents "
                         f"present throughout, expected {config.frames} and {config.agents}")
    keep = common[:config.agents]
    drive = [replace(f, agents={a: f.agents[a] for a in keep}) for f in drive]
    other = runs_list[1] if config.attack else None
    if other is not None and len(other) < config.frames:
        raise ValueError(f"scenes: the attacker's scene has {len(other)} frames, expected "
                         f"{config.frames}")
    return drive, other


def _agent_stream(frames: Sequence[Frame], agent: str, sender: str, seqs: int, period_s: float,
                  offset_s: float, t0: float) -> list[DetectionMessage]:
    """The messages of ``agent``'s frames sent as ``sender``: odometry from its true poses
    relative to its first, capture times on its misset clock (``t0`` + k periods + offset)."""
    poses = [se2_from_4x4(f.agents[agent].T_global_from_agent) for f in frames[:seqs]]
    origin = se2_inverse(poses[0])
    out = []
    for k, f in enumerate(frames[:seqs]):
        a = f.agents[agent]
        odo = origin @ poses[k]
        motion = np.eye(3) if k == 0 else se2_inverse(origin @ poses[k - 1]) @ odo
        gnss = (None if a.gnss_T_global_from_agent is None
                else se2_from_4x4(a.gnss_T_global_from_agent))
        scores = np.clip(np.asarray(a.scores, dtype=np.float64), 0.0, 1.0)
        out.append(DetectionMessage(agent=sender, seq=k, capture_time_s=t0 + k * period_s
                                    + offset_s, boxes=a.boxes, labels=a.labels, scores=scores,
                                    motion=motion, odometry_pose=odo, gnss_pose=gnss))
    return out


def _corrupt(data: bytes, kind: str, gen: np.random.Generator) -> bytes:
    """An invalid copy of a valid message (the corruption ``kind``)."""
    raw = bytearray(data)
    if kind == "truncate":
        return bytes(raw[:int(gen.integers(0, len(raw)))])
    if kind == "magic":
        raw[0:4] = b"XXXX"
    elif kind == "version":
        raw[4] = 99
    elif kind == "nan":
        n = int.from_bytes(raw[24:28], "little")
        if n == 0:
            raw[16:24] = np.float64(np.nan).tobytes()
        else:
            raw[len(raw) - n * 36:len(raw) - n * 36 + 4] = np.float32(np.nan).tobytes()
    else:
        return bytes(raw) + b"\0" * (MAX_MESSAGE_BYTES + 1 - len(raw))
    return bytes(raw)


class _Relay:
    """The network between the nodes: latency, loss and corruption per message."""

    def __init__(self, session: Any, config: ReplayConfig, gen: np.random.Generator) -> None:
        self.session, self.config, self.gen = session, config, gen
        self.heap: list[tuple[float, int, str, bytes]] = []
        self.cond = threading.Condition()
        self.stopped = False
        self.counts = {"messages_seen": 0, "messages_sent": 0, "messages_lost": 0,
                       "malformed_sent": 0}
        self.sent: dict[tuple[str, int], str] = {}
        self.publishers: dict[str, Any] = {}
        self._n = 0
        self.thread = threading.Thread(target=self._run, name="freealign-relay", daemon=True)
        self.thread.start()

    def on_detections(self, sample: Any) -> None:
        try:
            agent, _ = key_agent(str(sample.key_expr))
        except ValueError:
            return
        data = sample.payload.to_bytes()
        seq = int.from_bytes(data[8:16], "little") if len(data) >= 16 else -1
        cfg = self.config
        with self.cond:
            self.counts["messages_seen"] += 1
            u = float(self.gen.random())
            if u < cfg.loss:
                self.counts["messages_lost"] += 1
                self.sent[(agent, seq)] = "lost"
                return
            if u < cfg.loss + cfg.malformed:
                kind = _CORRUPTIONS[int(self.gen.integers(len(_CORRUPTIONS)))]
                data = _corrupt(data, kind, self.gen)
                self.counts["malformed_sent"] += 1
                self.sent[(agent, seq)] = "malformed"
            else:
                self.sent[(agent, seq)] = "ok"
            lo, hi = cfg.latency_ms
            due = time.monotonic() + float(self.gen.uniform(lo, hi)) / 1e3 * cfg.slowdown
            self._n += 1
            heapq.heappush(self.heap, (due, self._n, agent, data))
            self.cond.notify()

    def _run(self) -> None:
        while True:
            with self.cond:
                while not self.stopped and (not self.heap
                                            or self.heap[0][0] > time.monotonic()):
                    wait = None if not self.heap else self.heap[0][0] - time.monotonic()
                    self.cond.wait(0.05 if wait is None else max(0.0, min(wait, 0.05)))
                if self.stopped:
                    return
                _, _, agent, data = heapq.heappop(self.heap)
                self.counts["messages_sent"] += 1
            if agent not in self.publishers:
                self.publishers[agent] = publisher(self.session, detections_key(agent))
            self.publishers[agent].put(data)

    def stop(self) -> None:
        with self.cond:
            self.stopped = True
            self.cond.notify()
        self.thread.join(5.0)


def _start_nodes(agents: list[str], offsets_s: dict[str, float], endpoint: str,
                 period_s: float, workdir: Path) -> dict[str, subprocess.Popen]:
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")
    # the nodes import the same freealign sources as this driver (src/freealign/live/here)
    source = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = os.pathsep.join([source, *filter(None, [env.get("PYTHONPATH")])])
    procs = {}
    for a in agents:
        cmd = [sys.executable, "-m", "freealign", "node", "--agent", a, "--connect", endpoint,
               "--period-ms", repr(period_s * 1e3), "--clock-offset-ms",
               repr(offsets_s[a] * 1e3), "--stats", str(workdir / f"{a}.json")]
        procs[a] = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE,
                                    stderr=(workdir / f"{a}.log").open("w"), text=True)
    return procs


def _wait_ready(procs: dict[str, subprocess.Popen], session: Any, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    for a, p in procs.items():
        line = ""
        while "ready" not in line:
            line = p.stdout.readline() if p.stdout else ""
            if (not line and p.poll() is not None) or time.monotonic() > deadline:
                raise RuntimeError(f"node {a} did not start (exit status {p.poll()})")
    while len(list(session.info.peers_zid())) < len(procs):
        if time.monotonic() > deadline:
            raise RuntimeError(f"only {len(list(session.info.peers_zid()))} of {len(procs)} "
                               f"nodes connected within {timeout_s} s")
        time.sleep(0.05)
    time.sleep(0.5)  # the nodes' subscriptions reach the driver after the connection


def _stop_nodes(procs: dict[str, subprocess.Popen], workdir: Path) -> tuple[dict, dict]:
    codes, counters = {}, {}
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for a, p in procs.items():
        try:
            p.wait(15.0)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
        codes[a] = p.returncode
        if p.stdout:
            p.stdout.close()
        stats = workdir / f"{a}.json"
        counters[a] = json.loads(stats.read_text()) if stats.exists() else None
    return codes, counters


def replay(config: ReplayConfig, *, scenes: str | Path | None = None,
           progress: bool = True) -> dict[str, Any]:
    """Run one replay (module docstring) and return its report (:func:`score`'s keys and the
    run's own: ``transport``, ``nodes``, ``node_crashes``, ``messages_sent``...).

    Args:
        config: the replay.
        scenes: a ``freealign simulate`` scene file (``.jsonl``) to replay instead of
            simulating.
        progress: a progress bar on stderr.

    Raises:
        ValueError: a drive without enough frames or agents.
        RuntimeError: the nodes did not start or connect.
        MissingExtraError: ``zenoh`` (or, to simulate, SUMO) is not installed.
    """
    from tqdm import tqdm

    from freealign.live._zenoh import free_port, open_session, zenoh_module
    from freealign.live.node import NodeConfig, input_key, warm_up

    zenoh = zenoh_module("freealign replay")
    drive, other = _drive(config, scenes)
    agents = sorted(drive[0].agents)
    gen = np.random.default_rng(config.seed)
    offsets_s = {a: float(gen.uniform(-1, 1)) * config.clock_offset_ms / 1e3 for a in agents}
    attacker = agents[-1] if config.attack else None
    period_s = config.period_s
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session([endpoint], [], feature="freealign replay")
    poses: list[dict] = []
    fused: list[dict] = []
    lock = threading.Lock()

    def collect(store: list, kind: str) -> Any:
        def on_sample(sample: Any) -> None:
            try:
                record = decode_json(sample.payload.to_bytes(), kind)
            except ValueError:
                return
            with lock:
                store.append(record)
        return on_sample

    relay = _Relay(session, config, np.random.default_rng([config.seed, 1]))
    subs = [session.declare_subscriber(detections_key("*"), relay.on_detections,
                                       allowed_origin=zenoh.Locality.REMOTE),
            session.declare_subscriber(poses_key("*"), collect(poses, "poses")),
            session.declare_subscriber(fused_key("*"), collect(fused, "fused"))]
    # the search's compiled kernels, compiled here on a machine's first run (numba's cache):
    # N nodes compiling at once would share the CPU for tens of seconds and could miss
    # start_timeout_s; after this they only load the cache
    warm_up(NodeConfig(agent=agents[0], period_s=period_s))
    start = time.perf_counter()
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="freealign-replay-") as tmp:
        workdir = Path(tmp)
        procs = _start_nodes(agents, offsets_s, endpoint, period_s, workdir)
        try:
            _wait_ready(procs, session, config.start_timeout_s)
            t0 = time.time() + 0.2
            streams = {}
            for a in agents:
                if a == attacker:
                    donors = sorted(other[0].agents)
                    donor = (a if a in donors else donors[0]) if config.attack == "replay" else (
                        next(d for d in donors if d != a) if len(donors) > 1 else donors[0])
                    src = other
                else:
                    donor, src = a, drive
                streams[a] = _agent_stream(src, donor, a, config.frames, period_s,
                                           offsets_s[a], t0)
            pubs = {a: publisher(session, input_key(a)) for a in agents}
            late_ms = []
            for k in tqdm(range(config.frames), desc=f"replay {config.agents} agents",
                          unit="frame", disable=not progress, file=sys.stderr):
                due = t0 + k * period_s * config.slowdown
                time.sleep(max(0.0, due - time.time()))
                late_ms.append((time.time() - due) * 1e3)
                for a in agents:
                    pubs[a].put(encode_message(streams[a][k]))
            time.sleep(config.drain_s + config.latency_ms[1] / 1e3 * config.slowdown)
            crashed_early = [a for a, p in procs.items() if p.poll() is not None]
        finally:
            codes, counters = _stop_nodes(procs, workdir)
            relay.stop()
            for s in subs:
                s.undeclare()
            session.close()
    wall_s = time.perf_counter() - start
    report: dict[str, Any] = {
        "transport": "zenoh", "preset": config.preset, "agents": agents,
        "frames": config.frames, "seed": config.seed, "period_s": period_s,
        "clock_offset_ms": config.clock_offset_ms,
        "clock_offsets_ms": {a: offsets_s[a] * 1e3 for a in agents},
        "latency_ms": list(config.latency_ms), "loss": config.loss,
        "malformed": config.malformed, "attack": config.attack, "attacker": attacker,
        "slowdown": config.slowdown,
        "nodes": len(agents),
        "node_crashes": sum(1 for a in agents if codes[a] != 0 or a in crashed_early),
        "node_exit_codes": codes, **relay.counts,
        "feed_late_ms_max": float(max(late_ms)) if late_ms else float("nan"),
    }
    valid = [c for c in counters.values() if c]
    for key in ("messages_received", "malformed_dropped", "queue_dropped",
                "superseded_dropped", "stale_dropped",
                "no_own_frame_dropped", "worker_errors", "links_created", "poses_published",
                "fused_published"):
        report[key] = int(sum(c[key] for c in valid))
    report["malformed_expected"] = relay.counts["malformed_sent"] * (len(agents) - 1)
    report |= score(drive, poses, fused, delivered=relay.sent, attacker=attacker,
                    offsets_s=offsets_s, config=config)
    report["wall_s"] = wall_s
    report["load_average_before"] = list(load_before)
    report["load_average_after"] = list(os.getloadavg())
    report["node_counters"] = counters
    return report


def _quantile_ms(values: list[float], q: float) -> float:
    return float(np.quantile(values, q) * 1e3) if values else float("nan")


def score(drive: Sequence[Frame], poses: Sequence[dict], fused: Sequence[dict], *,
          delivered: dict[tuple[str, int], str], attacker: str | None,
          offsets_s: dict[str, float], config: ReplayConfig) -> dict[str, Any]:
    """Score what the nodes published against the drive's truth (docs/design.md definitions).

    A *link-frame* is (ego, collaborator, frame) of two honest agents (not the attacker)
    whose message the relay delivered intact;
    it is *solvable* when the two agents share >= 3 objects under the truth at that frame
    (:func:`freealign.datasets.cases.count_common`); an accepted pose is *correct* when its
    translation error against the true ``T_egoFrame_from_collabCapture`` (the ego frame
    ``ego_seq`` it names) is <= 3 m, else a *false accept*; every accept of the attacker's link
    is a false accept (each honest one is listed in ``false_accept_records``: ego, collaborator,
    frames, error, lag, frames tracked). ``recall`` = solvable link-frames with a correct accept / solvable
    link-frames. Pose latency: ``published_s - received_s`` of every pose record. AP@0.5 of
    the fused records (``ap50_live``) against each ego's ground truth within the preset's
    range, over the frames the offline system scores (from ``buffer - 1`` on; a missing
    fused record counts as no detections), and of the offline ``late_freealign`` system on the
    same (honest) frames (``ap50_offline``, :func:`freealign.fusion.systems.run_systems`).
    """
    from freealign.datasets.cases import count_common
    from freealign.evaluation.detection import IOU_THRESHOLDS, APAccumulator
    from freealign.evaluation.metrics import CORRECT_TRANSLATION_M
    from freealign.sim.presets import PRESETS

    agents = sorted(drive[0].agents)
    n = len(drive)
    pose = {a: [se2_from_4x4(f.agents[a].T_global_from_agent) for f in drive] for a in agents}
    solvable: dict[tuple[str, str, int], bool] = {}
    honest = [a for a in agents if a != attacker]
    for e in honest:  # the attacker's own node is fed another street: none of its links count
        for c in honest:
            if c == e:
                continue
            for s in range(n):
                if delivered.get((c, s)) != "ok":
                    continue
                ea, ca = drive[s].agents[e], drive[s].agents[c]
                T = se2_inverse(pose[e][s]) @ pose[c][s]
                solvable[(e, c, s)] = count_common(ea.boxes[:, :2], ca.boxes[:, :2], T) >= 3
    correct: set[tuple[str, str, int]] = set()
    false_accepts = attacker_accepts = 0
    wrong: list[dict[str, Any]] = []
    latencies: list[float] = []
    offset_errors: list[float] = []
    for r in poses:
        latencies.append(float(r["published_s"]) - float(r["received_s"]))
        if not r["success"]:
            continue
        e, c, s, q = r["agent"], r["collaborator"], int(r["seq"]), int(r.get("ego_seq", -1))
        if c == attacker or e == attacker:
            attacker_accepts += c == attacker
            false_accepts += c == attacker
            continue
        T_est = np.asarray(r["transform_4x4"], dtype=np.float64)
        T_true = se2_inverse(pose[e][q]) @ pose[c][s]
        err, _ = pose_error(se2_from_4x4(T_est), T_true)
        if err <= CORRECT_TRANSLATION_M:
            correct.add((e, c, s))
        else:
            false_accepts += 1
            wrong.append({"agent": e, "collaborator": c, "seq": s, "ego_seq": q,
                          "error_m": float(err), "lag_frames": r.get("lag_frames"),
                          "frames_tracked": r.get("frames_tracked"),
                          "published_s": float(r["published_s"])})
        if r["clock_offset_s"] is not None:
            true_offset = offsets_s[c] - offsets_s[e]
            offset_errors.append(abs(float(r["clock_offset_s"]) - true_offset))
    n_solvable = sum(solvable.values())
    n_correct = sum(1 for key, ok in solvable.items() if ok and key in correct)
    limits = PRESETS[config.preset].gt_limits_m
    first = 4
    live = APAccumulator(IOU_THRESHOLDS, limits)
    by_frame = {(r["agent"], int(r["seq"])): r for r in fused}
    for e in honest:
        for s in range(first, n):
            r = by_frame.get((e, s))
            gt = drive[s].agents[e].gt_boxes
            if r is None:
                live.add(np.zeros((0, 7)), np.zeros(0), gt)
            else:
                live.add(np.asarray(r["fused"]["boxes"], dtype=np.float64).reshape(-1, 7),
                         np.asarray(r["fused"]["scores"], dtype=np.float64), gt)
    offline = _offline_ap(drive, honest, config, limits)
    return {
        "link_frames": len(solvable), "solvable_link_frames": n_solvable,
        "correct_accepts": n_correct,
        "recall": n_correct / n_solvable if n_solvable else float("nan"),
        "false_accepts": false_accepts, "attacker_accepts": attacker_accepts,
        "false_accept_records": wrong,
        "pose_records": len(poses),
        "pose_latency_ms_p50": _quantile_ms(latencies, 0.5),
        "pose_latency_ms_p99": _quantile_ms(latencies, 0.99),
        "pose_latency_ms_max": _quantile_ms(latencies, 1.0),
        "clock_offset_error_ms_p50": _quantile_ms(offset_errors, 0.5),
        "clock_offset_error_ms_p90": _quantile_ms(offset_errors, 0.9),
        "fused_frames": len(fused),
        "ap50_live": live.result().ap[0.5],
        "ap50_offline": offline,
    }


def _offline_ap(drive: Sequence[Frame], agents: list[str], config: ReplayConfig,
                limits: tuple[float, float, float, float]) -> float:
    """AP@0.5 of the offline ``late_freealign`` system on the drive's honest agents."""
    from freealign.fusion.systems import ExperimentConfig, run_systems
    from freealign.sim.records import SimFrame

    frames = [SimFrame(frame=replace(f, agents={a: f.agents[a] for a in agents}),
                       time_s=k * config.period_s, network="", truth={})
              for k, f in enumerate(drive)]
    if len(agents) < 2:
        return float("nan")
    report = run_systems(frames, ExperimentConfig(only=("late_freealign",)),
                         period_s=config.period_s, limits_m=limits, rng=config.seed,
                         progress=False)
    return float(report.ap["late_freealign"].ap[0.5])
