"""Time ``freealign.align`` against the authors' greedy search on synthetic pairs of growing size.

For every n in ``--sizes``, ``--pairs`` planted pairs with n car-like boxes per agent, ~60 % of
each agent's boxes common to both, 0.1 m per-axis centre noise on every detection and a random
SE(2) between the agents (fixed seeds). Each pair is timed ``--repeats`` times with
``freealign.align`` and, side by side on the same pair, ``freealign.baselines.classic.greedy_align``
(skipped above ``--greedy-max-n``). Reports median / p95 ms per call, recall, the fitted growth
exponent, and pass / miss against the targets. ``--worst-case`` adds one ``align`` call each on
512 boxes per side: two unrelated random layouts, and a dense regular parking-lot grid.

Every freealign measurement runs on both paths of the search (:mod:`freealign.kernel`: the
compiled numba kernels and the numpy reference), calls interleaved, side by side, and counts the
pairs where the two give different results (any is a bug). With the V2X-Sim data (``--data``,
default ``$FREEALIGN_DATA`` or ``../shared/data/v2xsim``; skipped with a message when absent)
it adds, on the held-out test split (scenes 27, 28):

* real pairs: ``--v2xsim-pairs`` ordered agent pairs (evenly strided), one ``align`` call each;
* the temporal search: ``TemporalAligner.align`` of a message against a 5-frame ego buffer
  (its graphs built when pushed) against one ``align`` of the same message on the ego's frame;
* ``LinkTracker.update`` along every link's frames;
* throughput: one ego and N collaborators (``--collaborators``), each sending its detections at
  10 Hz (random phases, seeded) for ``--stream-s`` seconds; the ego pushes its own frame at
  10 Hz too. One core serves every arrival in order (first come, first served): an ego frame is
  a ``push_ego`` (graph building), a message a ``TemporalAligner.align`` against the 5-frame
  buffer (the message's graph building included). Service times are measured, one arrival at a
  time; the queue is simulated on the arrival schedule: a message's *latency* is its finish
  time (start = max(arrival, the core free again), plus its service) minus its arrival, so it
  holds the wait behind earlier arrivals and its own processing. *Capacity* is the messages per
  second the core completes while busy (messages over the total service time, ego frames'
  included); the offered load is sustained when it is below capacity.

Times are wall-clock on a machine other sessions share: the load average is recorded with each
run (machine record) and the CPU time of this process is reported beside the wall time.

Usage::

    python benchmarks/speed.py [--sizes 10 20 40 80 160] [--pairs 20] [--repeats 3]
                               [--greedy-max-n 40] [--worst-case] [--data DIR]
                               [--v2xsim-pairs 1500] [--collaborators 2 4 8 16 32]
                               [--stream-s 3] [--no-v2xsim]
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before numpy is imported (docs/design.md section 5)

import argparse
import dataclasses
import multiprocessing
import resource
import subprocess
import sys
import time
import tracemalloc
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
from _common import (
    DEFAULT_DATA,
    fmt,
    fmt_percent,
    machine_info,
    machine_markdown,
    markdown_table,
    shown_path,
    verdict,
    write_results,
)
from numpy.typing import NDArray
from tqdm import tqdm

from freealign import AlignResult, LinkTracker, TemporalAligner, align, kernel
from freealign.baselines.classic import greedy_align
from freealign.datasets.cases import PairCase
from freealign.datasets.records import Frame
from freealign.datasets.v2xsim import load_v2xsim
from freealign.evaluation.metrics import CORRECT_TRANSLATION_M
from freealign.evaluation.planted import (
    MIN_CENTRE_SEPARATION_M,
    ScenePair,
    car_sizes,
    make_layout,
    make_pair,
    pair_from_layout,
    random_se2,
)
from freealign.evaluation.splits import V2XSIM_TEST_SCENES
from freealign.evaluation.splits import v2xsim_cases as split_cases
from freealign.geometry import pose_error, se2_inverse

# ---------------------------------------------------------------------------------------------
# planted scenes (freealign.evaluation.planted)

AREA_PER_OBJECT_M2 = 100.0
"""Scene density: the square holding a pair's objects grows with their number (m^2 each)."""
COMMON_FRACTION = 0.6
CENTRE_NOISE_M = 0.1
MAX_TRANSLATION_M = 30.0
BASE_SEED = 20240601
WORST_CASE_BOXES = 512


def extent_m(n_objects: int) -> float:
    """Side (m) of the square holding ``n_objects`` at one per ``AREA_PER_OBJECT_M2``."""
    return float(np.sqrt(AREA_PER_OBJECT_M2 * max(n_objects, 1)))


def parking_lot(n: int, gen: np.random.Generator) -> NDArray[np.float64]:
    """``n`` cars in a dense regular grid of slots 2.6 m wide and 5.5 m deep, parked nose-in or
    nose-out (headings pi/2 or -pi/2): the most self-similar layout there is."""
    cols = int(np.ceil(np.sqrt(2.0 * n)))
    ij = np.array([(k % cols, k // cols) for k in range(n)], dtype=np.float64)
    boxes = np.zeros((n, 7))
    boxes[:, :2] = ij * [2.6, 5.5]
    boxes[:, :2] -= boxes[:, :2].mean(axis=0)
    boxes[:, 3:6] = car_sizes(n, gen)
    boxes[:, 2] = boxes[:, 5] / 2.0
    boxes[:, 6] = np.where(gen.random(n) < 0.5, np.pi / 2, -np.pi / 2)
    return boxes


def planted_pair(n: int, gen: np.random.Generator) -> ScenePair:
    """n boxes per agent, ``round(COMMON_FRACTION * n)`` of them seen by both, ``CENTRE_NOISE_M``
    per-axis noise on every detection's centre."""
    n_common = round(COMMON_FRACTION * n)
    return make_pair(n_common, n - n_common, n - n_common, CENTRE_NOISE_M, gen,
                     extent_m=extent_m(2 * n - n_common), max_translation_m=MAX_TRANSLATION_M,
                     ego_noise_m=CENTRE_NOISE_M)


def pair_for(n: int, index: int) -> ScenePair:
    """The ``index``-th pair of size ``n``: the same whatever other sizes run."""
    return planted_pair(n, np.random.default_rng([BASE_SEED, n, index]))


# ---------------------------------------------------------------------------------------------
# timing

PATHS = tuple(p for p in ("numba", "numpy") if p == "numpy" or kernel._have_numba())
"""The search paths timed side by side (:mod:`freealign.kernel`), the compiled one first."""


def on_path(path: str, fn: Callable) -> Callable:
    """``fn`` run on search path ``path``."""
    def run(*args, **kwargs):
        with kernel.use(path):
            return fn(*args, **kwargs)
    return run


METHODS: dict[str, Callable[..., AlignResult]] = {
    **{("freealign" if p == PATHS[0] else f"freealign_{p}"): on_path(p, align) for p in PATHS},
    "greedy": greedy_align}
"""``freealign``: the default path (compiled where numba is installed); ``freealign_numpy``:
the numpy reference beside it."""


def timed(method: Callable[..., AlignResult], pair: ScenePair) -> tuple[float, AlignResult]:
    start = time.perf_counter()
    result = method(pair.ego_boxes, pair.collab_boxes)
    return (time.perf_counter() - start) * 1e3, result


def same_result(a: AlignResult, b: AlignResult) -> bool:
    """The two paths agree: verdict, reason, score, matches, and transforms within 1e-9."""
    return (a.success == b.success and a.reason == b.reason and a.score == b.score
            and np.array_equal(a.matches, b.matches)
            and bool(np.abs(a.estimate - b.estimate).max() <= 1e-9))


def correct(result: AlignResult, pair: ScenePair) -> bool:
    """Accepted and translation error <= 3 m (docs/design.md section 5)."""
    return result.success and pose_error(result.transform, pair.T_ego_from_collab)[0] <= (
        CORRECT_TRANSLATION_M)


def run_sizes(sizes: list[int], n_pairs: int, repeats: int, greedy_max_n: int) -> list[dict]:
    """Every method on the same pairs, calls interleaved (the order alternating per repeat) so
    that load on the machine hits both alike."""
    warm = planted_pair(10, np.random.default_rng([BASE_SEED, 0]))  # untimed warm-up
    for method in METHODS.values():
        timed(method, warm)
    rows = []
    total = sum(n_pairs * repeats * (len(METHODS) - (n > greedy_max_n)) for n in sizes)
    with tqdm(total=total, desc="calls", unit="call") as bar:
        for n in sizes:
            names = [m for m in METHODS if m != "greedy" or n <= greedy_max_n]
            times: dict[str, list[float]] = {m: [] for m in names}
            n_correct = dict.fromkeys(names, 0)
            n_accepted = dict.fromkeys(names, 0)
            n_differ = 0
            bar.set_postfix(n=n, refresh=False)
            for k in range(n_pairs):
                pair = pair_for(n, k)
                for r in range(repeats):
                    first: dict[str, AlignResult] = {}
                    for name in names if r % 2 == 0 else names[::-1]:
                        ms, result = timed(METHODS[name], pair)
                        times[name].append(ms)
                        if r == 0:
                            first[name] = result
                            n_correct[name] += correct(result, pair)
                            n_accepted[name] += result.success
                        bar.update()
                    if r == 0 and "freealign_numpy" in first:
                        n_differ += not same_result(first["freealign"], first["freealign_numpy"])
            row: dict = {"n": n, "n_pairs": n_pairs, "n_calls": n_pairs * repeats,
                         "n_paths_differ": n_differ}
            for name in METHODS:
                if name not in names:
                    row[name] = None
                    continue
                t = np.array(times[name])
                row[name] = {
                    "time_ms_median": float(np.median(t)),
                    "time_ms_p95": float(np.percentile(t, 95)),
                    "time_ms_min": float(t.min()),
                    "recall": n_correct[name] / n_pairs,
                    "n_correct": n_correct[name],
                    "n_false_accepts": n_accepted[name] - n_correct[name],
                }
            rows.append(row)
    return rows


def growth(rows: list[dict], name: str) -> dict | None:
    """Log-log slope of median time against n: a least-squares fit over all sizes run, and the
    slope between the two largest sizes."""
    pts = [(r["n"], r[name]["time_ms_median"]) for r in rows if r[name] is not None]
    if len(pts) < 2:
        return None
    n, t = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return {"fitted_exponent": float(np.polyfit(n, t, 1)[0]),
            "last_interval_exponent": float((t[-1] - t[-2]) / (n[-1] - n[-2])),
            "sizes": [p[0] for p in pts]}


# ---------------------------------------------------------------------------------------------
# worst case: 512 boxes per side, one call each, in a fresh process (clean peak RSS)


def _maxrss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def worst_case(kind: str, path: str = "numpy") -> dict:
    """One ``align`` call on 512 boxes per side on search path ``path``, after an untimed
    warm-up call on a small pair (numba's import and cached code load there)."""
    warm = planted_pair(10, np.random.default_rng([BASE_SEED, 0]))
    with kernel.use(path):
        align(warm.ego_boxes, warm.collab_boxes)
        out = _worst_case(kind)
    return {**out, "path": path}


def _worst_case(kind: str) -> dict:
    gen = np.random.default_rng([BASE_SEED, WORST_CASE_BOXES, 0 if kind == "random" else 1])
    if kind == "random":
        side = extent_m(WORST_CASE_BOXES)
        pair = ScenePair(make_layout(WORST_CASE_BOXES, gen, side),
                         make_layout(WORST_CASE_BOXES, gen, side),
                         random_se2(gen, MAX_TRANSLATION_M), np.zeros((0, 2), dtype=np.int64))
    else:
        lot = parking_lot(WORST_CASE_BOXES, gen)
        pair = pair_from_layout(lot, len(lot), 0, CENTRE_NOISE_M, gen,
                                T_ego_from_collab=random_se2(gen, MAX_TRANSLATION_M),
                                ego_noise_m=CENTRE_NOISE_M)
    rss_before = _maxrss_mib()
    ms, result = timed(align, pair)
    rss_after = _maxrss_mib()
    tracemalloc.start()  # a second call, traced: tracing slows it, so it is not the timed one
    align(pair.ego_boxes, pair.collab_boxes)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    dt, dr = pose_error(result.estimate, pair.T_ego_from_collab)
    return {
        "case": kind,
        "n_ego": len(pair.ego_boxes),
        "n_collab": len(pair.collab_boxes),
        "time_ms": ms,
        "tracemalloc_peak_mib": peak / 2**20,
        "maxrss_before_mib": rss_before,
        "maxrss_after_mib": rss_after,
        "success": result.success,
        "reason": result.reason,
        "n_matches": result.n_matches,
        "evidence": None if result.evidence is None else dataclasses.asdict(result.evidence),
        "estimate_translation_error_m": dt if kind == "grid" else None,
        "estimate_rotation_error_deg": dr if kind == "grid" else None,
    }


def run_worst_cases() -> list[dict]:
    ctx = multiprocessing.get_context("spawn")
    out = []
    jobs = [(kind, path) for kind in ("random", "grid") for path in PATHS]
    for kind, path in tqdm(jobs, desc="worst case", unit="case"):
        with ctx.Pool(1) as pool:
            out.append(pool.apply(worst_case, (kind, path)))
    return out


# ---------------------------------------------------------------------------------------------
# V2X-Sim, held-out test split: real pairs, temporal search, link tracker, throughput

BUFFER_FRAMES = 5
RATE_HZ = 10.0
STREAM_SEED = 20241217


def stats_ms(seconds: list[float]) -> dict:
    """Median, p95, p99 and mean (ms) of durations in seconds."""
    t = np.asarray(seconds, dtype=np.float64) * 1e3
    return {"n": len(t), "median_ms": float(np.median(t)), "p95_ms": float(np.percentile(t, 95)),
            "p99_ms": float(np.percentile(t, 99)), "mean_ms": float(t.mean())}


@contextmanager
def clocks(wall: list[float], cpu: list[float]) -> Iterator[None]:
    """Append the enclosed code's wall-clock and process CPU time (s)."""
    w, c = time.perf_counter(), time.process_time()
    yield
    cpu.append(time.process_time() - c)
    wall.append(time.perf_counter() - w)


def align_case(c: PairCase) -> AlignResult:
    """``align`` on one pair case, its labels and scores passed."""
    return align(c.ego_boxes, c.collab_boxes, ego_labels=c.ego_labels,
                 collab_labels=c.collab_labels, ego_scores=c.ego_scores,
                 collab_scores=c.collab_scores)


def run_v2xsim_pairs(data: Path, n_pairs: int) -> dict:
    """One ``align`` per path on every S-th ordered agent pair of the test split."""
    cases = list(split_cases("v2xsim-test", data))
    cases = cases[::max(1, len(cases) // n_pairs)][:n_pairs]
    for path in PATHS:  # untimed warm-up
        with kernel.use(path):
            align(cases[0].ego_boxes, cases[0].collab_boxes)
    wall = {p: [] for p in PATHS}
    cpu = {p: [] for p in PATHS}
    counts = {p: {"accepted": 0, "correct": 0, "false_accepts": 0} for p in PATHS}
    n_differ = 0
    first_results: list[AlignResult] = []
    for i, c in enumerate(tqdm(cases, desc="v2xsim pairs", unit="pair")):
        got = {}
        for path in PATHS if i % 2 == 0 else PATHS[::-1]:
            with kernel.use(path), clocks(wall[path], cpu[path]):
                got[path] = align_case(c)
            r = got[path]
            right = (r.success and c.n_common >= 3
                     and pose_error(r.transform, c.T_true)[0] <= CORRECT_TRANSLATION_M)
            counts[path]["accepted"] += r.success
            counts[path]["correct"] += right
            counts[path]["false_accepts"] += r.success and not right
        n_differ += len(PATHS) > 1 and not same_result(*got.values())
        first_results.append(got[PATHS[0]])
    alone = None
    if len(PATHS) > 1:
        # the first path again over the same pairs, with no call of the other between (the
        # other path's calls may evict its caches; a later pass, so the drift is not cancelled)
        alone_wall: list[float] = []
        alone_cpu: list[float] = []
        n_same = 0
        with kernel.use(PATHS[0]):
            for c, before in tqdm(zip(cases, first_results, strict=True), total=len(cases),
                                  desc=f"v2xsim pairs, {PATHS[0]} alone", unit="pair"):
                with clocks(alone_wall, alone_cpu):
                    r = align_case(c)
                n_same += same_result(r, before)
        alone = {"path": PATHS[0], "wall": stats_ms(alone_wall), "cpu": stats_ms(alone_cpu),
                 "n_same": n_same}
    return {"n_pairs": len(cases), "n_solvable": sum(c.n_common >= 3 for c in cases),
            "n_paths_differ": n_differ,
            "paths": {p: {"wall": stats_ms(wall[p]), "cpu": stats_ms(cpu[p]), **counts[p]}
                      for p in PATHS},
            "alone": alone}


def test_frames(data: Path) -> list[list[Frame]]:
    """The frames of each test-split scene, in order."""
    return [list(load_v2xsim(data / f"scene_{s:03d}.jsonl")) for s in V2XSIM_TEST_SCENES]


def motion(prev: Frame, now: Frame, agent: str) -> np.ndarray:
    """``T_prev_from_now`` (3, 3) of ``agent`` between two frames."""
    return se2_inverse(prev.agents[agent].pose) @ now.agents[agent].pose


def run_temporal(scenes: list[list[Frame]], n_cases: int) -> dict:
    """``TemporalAligner.align`` against a 5-frame buffer vs one ``align`` on the message's
    own ego frame, the same messages, per path. Each ego agent streams its scene; at every
    frame from the fifth on, one other agent's message (in turn) of a lag drawn in 0..4.
    Per message, each path makes both calls on an aligner of its own (a fresh buffer: its
    tracks are computed by its first message), the paths in turn; which of its two calls
    comes first alternates from message to message, so that each kind of call follows the
    other path's calls (whose work may evict this path's caches) equally often. Then the first
    path alone again over the same messages, each on a fresh aligner, with no call of the
    other between (``alone``)."""
    gen = np.random.default_rng(STREAM_SEED)
    jobs = []
    for frames in scenes:
        for ego in frames[0].agents:
            others = [a for a in frames[0].agents if a != ego]
            for t in range(BUFFER_FRAMES - 1, len(frames)):
                jobs.append((frames, ego, others[t % len(others)], t, int(gen.integers(5))))
    jobs = jobs[::max(1, len(jobs) // n_cases)][:n_cases]
    wall = {p: {"temporal": [], "align": []} for p in PATHS}
    cpu = {p: {"temporal": [], "align": []} for p in PATHS}
    n_differ = 0
    first_results = []
    messages = []
    for i, (frames, ego, collab, t, lag) in enumerate(tqdm(jobs, desc="temporal", unit="msg")):
        msg = frames[t - lag].agents[collab]
        own = frames[t - lag].agents[ego]
        messages.append((frames, ego, t, msg, own))
        got = {}
        for path in PATHS:
            aligner = _buffer(frames, ego, t)
            with kernel.use(path):
                got[path] = _temporal_and_align(aligner, msg, own, wall[path], cpu[path],
                                                temporal_first=i % 2 == 0)
        first_results.append(got[PATHS[0]])
        if len(PATHS) > 1:
            n_differ += not _same_temporal(*got.values())
    out = {"n_messages": len(jobs), "n_paths_differ": n_differ, "paths": {}}
    for p in PATHS:
        out["paths"][p] = _ratios(wall[p], cpu[p])
    if len(PATHS) > 1:
        alone_wall = {"temporal": [], "align": []}
        alone_cpu = {"temporal": [], "align": []}
        n_same = 0
        with kernel.use(PATHS[0]):
            for i, ((frames, ego, t, msg, own), before) in enumerate(tqdm(
                    zip(messages, first_results, strict=True), total=len(messages),
                    desc=f"temporal, {PATHS[0]} alone", unit="msg")):
                r = _temporal_and_align(_buffer(frames, ego, t), msg, own, alone_wall,
                                        alone_cpu, temporal_first=i % 2 == 0)
                n_same += _same_temporal(r, before)
        out["alone"] = {"path": PATHS[0], **_ratios(alone_wall, alone_cpu), "n_same": n_same}
    return out


def _buffer(frames: list[Frame], ego: str, t: int) -> TemporalAligner:
    """A fresh aligner holding the ego's frames ``t - 4 .. t`` with their odometry."""
    aligner = TemporalAligner(buffer_size=BUFFER_FRAMES)
    for j in range(t - BUFFER_FRAMES + 1, t + 1):
        a = frames[j].agents[ego]
        step = None if j == t - BUFFER_FRAMES + 1 else motion(frames[j - 1], frames[j], ego)
        aligner.push_ego(a.boxes, step, labels=a.labels, scores=a.scores)
    return aligner


def _temporal_and_align(aligner: TemporalAligner, msg, own, wall: dict, cpu: dict,
                        temporal_first: bool):
    """Time ``aligner.align`` of the message and one ``align`` of it on its own ego frame, in
    that order or the other; the temporal result."""
    def temporal():
        with clocks(wall["temporal"], cpu["temporal"]):
            return aligner.align(msg.boxes, labels=msg.labels, scores=msg.scores)

    def single():
        with clocks(wall["align"], cpu["align"]):
            align(own.boxes, msg.boxes, ego_labels=own.labels, collab_labels=msg.labels,
                  ego_scores=own.scores, collab_scores=msg.scores)

    if temporal_first:
        result = temporal()
        single()
    else:
        single()
        result = temporal()
    return result


def _same_temporal(a, b) -> bool:
    return (a.success == b.success and a.lag == b.lag and a.reason == b.reason
            and bool(np.abs(a.transform - b.transform).max() <= 1e-9))


def _ratios(wall: dict, cpu: dict) -> dict:
    tw, aw = stats_ms(wall["temporal"]), stats_ms(wall["align"])
    return {"temporal_wall": tw, "align_wall": aw, "temporal_cpu": stats_ms(cpu["temporal"]),
            "align_cpu": stats_ms(cpu["align"]), "ratio_median": tw["median_ms"] / aw["median_ms"],
            "ratio_mean": tw["mean_ms"] / aw["mean_ms"]}


def run_link_tracker(scenes: list[list[Frame]], n_links: int, n_frames: int) -> dict:
    """``LinkTracker.update`` along ``n_frames`` consecutive frames of ``n_links`` links
    (ordered agent pairs, spread over the scenes), per path."""
    links = [(frames, ego, collab) for frames in scenes for ego in frames[0].agents
             for collab in frames[0].agents if collab != ego]
    links = links[::max(1, len(links) // n_links)][:n_links]
    wall = {p: [] for p in PATHS}
    cpu = {p: [] for p in PATHS}
    n_differ = n_updates = 0
    first_results = []
    for i, (frames, ego, collab) in enumerate(tqdm(links, desc="link tracker", unit="link")):
        trackers = {p: LinkTracker() for p in PATHS}
        for t in range(min(n_frames, len(frames))):
            got = {}
            # the paths in turn, the first one first on every other link
            for path in PATHS if i % 2 == 0 else PATHS[::-1]:
                with kernel.use(path):
                    got[path] = _link_update(trackers[path], frames, ego, collab, t,
                                             wall[path], cpu[path])
            n_updates += 1
            first_results.append(got[PATHS[0]])
            if len(PATHS) > 1:
                n_differ += not _same_link(*got.values())
    out = {"n_links": len(links), "n_updates": n_updates, "n_paths_differ": n_differ,
           "paths": {p: {"wall": stats_ms(wall[p]), "cpu": stats_ms(cpu[p])} for p in PATHS}}
    if len(PATHS) > 1:
        # the first path alone again along the same links, no call of the other between
        alone_wall: list[float] = []
        alone_cpu: list[float] = []
        n_same = 0
        before = iter(first_results)
        with kernel.use(PATHS[0]):
            for frames, ego, collab in tqdm(links, desc=f"link tracker, {PATHS[0]} alone",
                                            unit="link"):
                tracker = LinkTracker()
                for t in range(min(n_frames, len(frames))):
                    r = _link_update(tracker, frames, ego, collab, t, alone_wall, alone_cpu)
                    n_same += _same_link(r, next(before))
        out["alone"] = {"path": PATHS[0], "wall": stats_ms(alone_wall),
                        "cpu": stats_ms(alone_cpu), "n_same": n_same}
    return out


def _link_update(tracker: LinkTracker, frames: list[Frame], ego: str, collab: str, t: int,
                 wall: list[float], cpu: list[float]):
    """Time ``tracker.update`` on frame ``t`` of the link (ego, collab); its result."""
    e, c = frames[t].agents[ego], frames[t].agents[collab]
    me = None if t == 0 else motion(frames[t - 1], frames[t], ego)
    mc = None if t == 0 else motion(frames[t - 1], frames[t], collab)
    with clocks(wall, cpu):
        return tracker.update(e.boxes, c.boxes, ego_motion=me, collab_motion=mc,
                              ego_labels=e.labels, collab_labels=c.labels,
                              ego_scores=e.scores, collab_scores=c.scores)


def _same_link(a, b) -> bool:
    return (a.success == b.success and a.reason == b.reason
            and bool(np.abs(a.estimate - b.estimate).max() <= 1e-9))


def run_throughput(frames: list[Frame], n_collaborators: int, stream_s: float,
                   path: str) -> dict:
    """One ego and ``n_collaborators`` collaborators sending at ``RATE_HZ`` for ``stream_s``
    seconds, served by one core in arrival order (see the module docstring)."""
    agents = list(frames[0].agents)
    ego, others = agents[0], agents[1:]
    gen = np.random.default_rng([STREAM_SEED, n_collaborators])
    phases = gen.uniform(0.0, 1.0 / RATE_HZ, size=n_collaborators)
    n_ticks = round(stream_s * RATE_HZ)
    events = [(k / RATE_HZ, -1, k) for k in range(n_ticks)]  # the ego's frames, phase 0
    events += [(k / RATE_HZ + phases[i], i, k) for i in range(n_collaborators)
               for k in range(n_ticks)]
    events.sort()
    aligner = TemporalAligner(buffer_size=BUFFER_FRAMES)
    service, service_cpu, n_accepted = [], [], 0
    with kernel.use(path):
        for _, who, k in events:
            frame = frames[k % len(frames)]
            t0, c0 = time.perf_counter(), time.process_time()
            if who < 0:
                a = frame.agents[ego]
                step = None if not len(aligner) else motion(frames[(k - 1) % len(frames)],
                                                            frame, ego)
                if step is not None and k % len(frames) == 0:
                    aligner = TemporalAligner(buffer_size=BUFFER_FRAMES)  # the scene restarts
                    step = None
                aligner.push_ego(a.boxes, step, labels=a.labels, scores=a.scores)
            else:
                a = frame.agents[others[who % len(others)]]
                n_accepted += aligner.align(a.boxes, labels=a.labels, scores=a.scores).success
            service_cpu.append(time.process_time() - c0)
            service.append(time.perf_counter() - t0)
    is_msg = np.array([who >= 0 for _, who, _ in events])
    n_msgs = int(is_msg.sum())
    offered = n_collaborators * RATE_HZ
    out = {"n_collaborators": n_collaborators, "path": path, "n_messages": n_msgs,
           "offered_msgs_per_s": offered,
           "service_msg": stats_ms(np.asarray(service)[is_msg].tolist()),
           "service_ego_frame": stats_ms(np.asarray(service)[~is_msg].tolist()),
           "accepted_fraction": n_accepted / n_msgs}
    for clock, times in (("", service), ("cpu_", service_cpu)):
        free_at, latency = 0.0, []
        for (arrival, who, _), took in zip(events, times, strict=True):
            free_at = max(arrival, free_at) + took
            if who >= 0:
                latency.append(free_at - arrival)
        capacity = n_msgs / sum(times)
        lat = stats_ms(latency)
        out |= {f"{clock}capacity_msgs_per_s": capacity, f"{clock}utilisation": offered / capacity,
                f"{clock}sustained_msgs_per_s": min(offered, capacity),
                f"{clock}latency_p50_ms": lat["median_ms"],
                f"{clock}latency_p99_ms": lat["p99_ms"],
                f"{clock}latency_max_ms": float(max(latency) * 1e3)}
    return out


def run_v2xsim(args: argparse.Namespace) -> dict | None:
    """Every V2X-Sim measurement, or None (with a message) when the data is absent."""
    data = Path(args.data)
    missing = [s for s in V2XSIM_TEST_SCENES if not (data / f"scene_{s:03d}.jsonl").is_file()]
    if missing:
        print(f"V2X-Sim measurements skipped: {data} lacks the test scenes {missing} "
              "(--data or $FREEALIGN_DATA)", file=sys.stderr)
        return None
    scenes = test_frames(data)
    return {
        "data": shown_path(data),
        "pairs": run_v2xsim_pairs(data, args.v2xsim_pairs),
        "temporal": run_temporal(scenes, args.temporal_messages),
        "link_tracker": run_link_tracker(scenes, args.links, args.link_frames),
        "throughput": [run_throughput(scenes[0], n, args.stream_s, path)
                       for n in tqdm(args.collaborators, desc="throughput", unit="N")
                       for path in PATHS],
    }


def import_seconds() -> float:
    """Median of three fresh ``import freealign`` (s), in subprocesses."""
    code = "import time; t = time.perf_counter(); import freealign; print(time.perf_counter() - t)"
    runs = [float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                                 check=True).stdout) for _ in range(3)]
    return float(np.median(runs))


# ---------------------------------------------------------------------------------------------
# report

TARGETS_MS = {40: 2.0, 80: 6.0, 160: 25.0}
WORST_CASE_TARGET_MS = 300.0
WORST_CASE_TARGET_MIB = 100.0
V2XSIM_TARGET_MEDIAN_MS = 1.0
V2XSIM_TARGET_P95_MS = 3.0
TEMPORAL_TARGET_RATIO = 2.0
LINK_TARGET_MEDIAN_MS = 1.0
THROUGHPUT_TARGET = (8, 50.0)
"""8 collaborators at 10 Hz: p99 latency <= 50 ms."""
TARGET_EXPONENT = 3.0
GROWTH_MIN_LARGEST_N = 80
"""The growth target is judged only when sizes reach this far (small n is mostly overhead)."""


def report_v2xsim(v: dict, targets: list[dict]) -> list[str]:
    """The V2X-Sim sections of the Markdown; appends their targets."""
    pairs, temporal, link = v["pairs"], v["temporal"], v["link_tracker"]
    a = pairs.get("alone")  # the first path alone, after the alternating pass
    scenes = ", ".join(map(str, V2XSIM_TEST_SCENES))
    md = [f"\n## V2X-Sim, held-out test split (scenes {scenes}; `{v['data']}`)\n\n",
          (f"Real pairs: {pairs['n_pairs']} ordered agent pairs (every S-th), "
           f"{pairs['n_solvable']} solvable (>= 3 common detections), one `align` call each per "
           "path, labels and scores passed; wall-clock and CPU time of this process. Results "
           f"differ between the paths on {pairs['n_paths_differ']} pairs.\n\n"),
          markdown_table(
              ["path", "median ms", "p95 ms", "CPU median ms", "CPU p95 ms", "accepted",
               "correct", "false accepts"],
              [[p, fmt(r["wall"]["median_ms"]), fmt(r["wall"]["p95_ms"]),
                fmt(r["cpu"]["median_ms"]), fmt(r["cpu"]["p95_ms"]), r["accepted"],
                r["correct"], r["false_accepts"]] for p, r in pairs["paths"].items()]
              + ([[f"{a['path']}, alone", fmt(a["wall"]["median_ms"]), fmt(a["wall"]["p95_ms"]),
                   fmt(a["cpu"]["median_ms"]), fmt(a["cpu"]["p95_ms"]), "–", "–", "–"]]
                 if a else []))]
    if a:
        md.append(f"\nThe paths alternate call by call, so that the machine's drift falls on both; "
                  f"`{a['path']}, alone` is a later pass over the same pairs with no call of "
                  "the other path between (what a program that runs one path sees), whose "
                  "results are those of the alternating pass on "
                  f"{a['n_same']} of {pairs['n_pairs']} pairs. Being later, it does not cancel "
                  "the drift: it tells whether the alternation slows the path only over "
                  "several runs. The targets are judged on the alternating row.\n")
    best = pairs["paths"][PATHS[0]]["wall"]
    targets.append({"target": f"V2X-Sim pairs median <= {V2XSIM_TARGET_MEDIAN_MS:g} ms",
                    "measured": best["median_ms"],
                    "ok": best["median_ms"] <= V2XSIM_TARGET_MEDIAN_MS})
    targets.append({"target": f"V2X-Sim pairs p95 <= {V2XSIM_TARGET_P95_MS:g} ms",
                    "measured": best["p95_ms"], "ok": best["p95_ms"] <= V2XSIM_TARGET_P95_MS})
    ta = temporal.get("alone")
    md += [(f"\nTemporal search: {temporal['n_messages']} messages, `TemporalAligner.align` "
            f"against a {BUFFER_FRAMES}-frame ego buffer (graphs built when pushed; the "
            "message's graph inside the call) vs one `align` of the same message on its own "
            f"ego frame; results differ between the paths on {temporal['n_paths_differ']}. "
            "Per message each path makes both calls on an aligner of its own (a fresh "
            "buffer, whose tracks the call computes), the paths in turn, and which of a path's "
            "two calls comes first alternates from message to message (each kind of call "
            "follows the other path's equally often)."
            + (f" `{ta['path']}, alone` is a later pass over the same messages, each on a fresh "
               "aligner, with no call of the other path between, whose results are those of the "
               "alternating pass on "
               f"{ta['n_same']} of {temporal['n_messages']}; the target is judged on the "
               "alternating row." if ta else "") + "\n\n"),
           markdown_table(
               ["path", "temporal median ms", "temporal p95 ms", "align median ms",
                "align p95 ms", "ratio of medians", "ratio of means"],
               [[p, fmt(r["temporal_wall"]["median_ms"]), fmt(r["temporal_wall"]["p95_ms"]),
                 fmt(r["align_wall"]["median_ms"]), fmt(r["align_wall"]["p95_ms"]),
                 fmt(r["ratio_median"]) + "x", fmt(r["ratio_mean"]) + "x"]
                for p, r in [*temporal["paths"].items(),
                             *([(f"{ta['path']}, alone", ta)] if ta else [])]])]
    ratio = temporal["paths"][PATHS[0]]["ratio_median"]
    targets.append({"target": f"temporal search ({BUFFER_FRAMES} frames) <= "
                              f"{TEMPORAL_TARGET_RATIO:g}x one align (medians)",
                    "measured": ratio, "ok": ratio <= TEMPORAL_TARGET_RATIO})
    la = link.get("alone")
    md += [(f"\n`LinkTracker.update`: {link['n_updates']} updates along {link['n_links']} "
            "links (ordered agent pairs, consecutive frames, true odometry; graph building "
            f"inside the call); results differ between the paths on {link['n_paths_differ']}. "
            "The paths update in turn, the first one first on every other link."
            + (f" `{la['path']}, alone` is a later pass along the same links with no call of "
               "the other path between, whose results are those of the alternating pass on "
               f"{la['n_same']} of {link['n_updates']} updates; the target is judged on the "
               "alternating row." if la else "") + "\n\n"),
           markdown_table(["path", "median ms", "p95 ms", "CPU median ms"],
                          [[p, fmt(r["wall"]["median_ms"]), fmt(r["wall"]["p95_ms"]),
                            fmt(r["cpu"]["median_ms"])]
                           for p, r in [*link["paths"].items(),
                                        *([(f"{la['path']}, alone", la)] if la else [])]])]
    lt = link["paths"][PATHS[0]]["wall"]["median_ms"]
    targets.append({"target": f"LinkTracker.update median <= {LINK_TARGET_MEDIAN_MS:g} ms",
                    "measured": lt, "ok": lt <= LINK_TARGET_MEDIAN_MS})
    md += [(f"\nThroughput: one ego (scene {V2XSIM_TEST_SCENES[0]}, agent 0) and N "
            f"collaborators (its other agents in turn) each sending at {RATE_HZ:g} Hz, random "
            f"phases, the ego pushing its frame at {RATE_HZ:g} Hz, {BUFFER_FRAMES}-frame buffer; "
            "one core serves every arrival in order. Latency = finish - arrival (wait behind "
            "earlier arrivals + graph building + temporal search), on the simulated arrival "
            "schedule with measured service times; capacity = messages completed per second "
            "of busy time (ego frames' work included); sustained = min(offered, capacity). "
            "The queue is simulated twice: with the measured wall-clock service times (what "
            "the target is judged on) and with their CPU time (what a core of its own would "
            "take; the difference is the load of other processes).\n\n"),
           markdown_table(
               ["N", "path", "offered msg/s", "capacity msg/s", "sustained msg/s",
                "utilisation", "latency p50 ms", "latency p99 ms", "service median ms",
                "CPU: capacity msg/s", "CPU: latency p50 / p99 ms"],
               [[r["n_collaborators"], r["path"], fmt(r["offered_msgs_per_s"], 0),
                 fmt(r["capacity_msgs_per_s"], 0), fmt(r["sustained_msgs_per_s"], 0),
                 fmt(r["utilisation"]), fmt(r["latency_p50_ms"], 1), fmt(r["latency_p99_ms"], 1),
                 fmt(r["service_msg"]["median_ms"]), fmt(r["cpu_capacity_msgs_per_s"], 0),
                 f"{fmt(r['cpu_latency_p50_ms'], 1)} / {fmt(r['cpu_latency_p99_ms'], 1)}"]
                for r in v["throughput"]])]
    n_target, p99_target = THROUGHPUT_TARGET
    row = next((r for r in v["throughput"] if r["n_collaborators"] == n_target
                and r["path"] == PATHS[0]), None)
    targets.append({"target": f"{n_target} collaborators at {RATE_HZ:g} Hz: p99 latency <= "
                              f"{p99_target:g} ms",
                    "measured": None if row is None else row["latency_p99_ms"],
                    "ok": None if row is None else row["latency_p99_ms"] <= p99_target})
    return md


def report(args: argparse.Namespace, info: dict, rows: list[dict],
           worst: list[dict] | None, v2xsim: dict | None = None,
           import_s: float | None = None) -> tuple[dict, str]:
    exponents = {name: growth(rows, name) for name in METHODS}
    table = []
    reference = "freealign_numpy" in METHODS
    for r in rows:
        fa, gr = r["freealign"], r["greedy"]
        cells = [r["n"], r["n_calls"], fmt(fa["time_ms_median"]), fmt(fa["time_ms_p95"]),
                 fmt_percent(fa["recall"])]
        if reference:
            ref = r["freealign_numpy"]
            cells += [fmt(ref["time_ms_median"]), fmt(ref["time_ms_p95"]),
                      fmt(ref["time_ms_median"] / fa["time_ms_median"], 1) + "x",
                      r["n_paths_differ"]]
        if gr is None:
            cells += ["skipped"] * 3 + ["–"]
        else:
            cells += [fmt(gr["time_ms_median"]), fmt(gr["time_ms_p95"]),
                      fmt_percent(gr["recall"]),
                      fmt(gr["time_ms_median"] / fa["time_ms_median"], 1) + "x"]
        table.append(cells)
    md = ["# Speed: freealign.align vs the authors' greedy search\n", machine_markdown(info),
          (f"\n{args.pairs} pairs per size x {args.repeats} timed calls each; n boxes per agent, "
           f"{COMMON_FRACTION:.0%} common, {CENTRE_NOISE_M} m per-axis centre noise on every "
           f"detection, one object per {AREA_PER_OBJECT_M2:.0f} m^2, random SE(2). Recall = "
           f"accepted and translation error <= {CORRECT_TRANSLATION_M:.0f} m, over the pairs."
           "\n\n"),
          f"freealign runs on the `{PATHS[0]}` path of the search "
          f"(`freealign.kernel`: {kernel.describe() if PATHS[0] == 'numpy' else PATHS[0]})"
          + ("; the numpy reference is timed beside it on the same pairs, and *differ* counts "
             "the pairs where the two paths' results differ (verdict, reason, matches, or "
             "transform beyond 1e-9)" if reference else "") + ".\n\n",
          markdown_table(["n", "calls", "freealign median ms", "freealign p95 ms",
                          "freealign recall"]
                         + (["numpy median ms", "numpy p95 ms", "numpy / freealign", "differ"]
                            if reference else [])
                         + ["greedy median ms", "greedy p95 ms", "greedy recall",
                            "greedy / freealign (median)"], table)]
    growth_rows = [[name, fmt(g["fitted_exponent"]), fmt(g["last_interval_exponent"]),
                    ", ".join(map(str, g["sizes"]))]
                   for name, g in exponents.items() if g is not None]
    if growth_rows:
        md += ["\nGrowth of the median time, t ~ n^k:\n\n",
               markdown_table(["method", "fitted k (all sizes)", "k between the two largest",
                               "sizes"], growth_rows)]
    by_n = {r["n"]: r["freealign"]["time_ms_median"] for r in rows}
    targets = []
    for n, limit in TARGETS_MS.items():
        got = by_n.get(n)
        targets.append({"target": f"n={n} median <= {limit:g} ms", "measured": got,
                        "ok": None if got is None else got <= limit})
    k = exponents["freealign"]
    judged = k is not None and max(k["sizes"]) >= GROWTH_MIN_LARGEST_N
    targets.append({"target": f"growth <= ~n^{TARGET_EXPONENT:g} (fitted k, sizes up to "
                              f">= {GROWTH_MIN_LARGEST_N})",
                    "measured": None if k is None else k["fitted_exponent"],
                    "ok": k["fitted_exponent"] <= TARGET_EXPONENT if judged else None})
    if worst is not None:
        for w in worst:
            w["peak_mib"] = max(w["tracemalloc_peak_mib"],
                                w["maxrss_after_mib"] - w["maxrss_before_mib"])
        on_default = [w for w in worst if w["path"] == PATHS[0]]
        targets.append({"target": f"{WORST_CASE_BOXES} boxes <= {WORST_CASE_TARGET_MS:g} ms "
                                  "(slowest case)",
                        "measured": max(w["time_ms"] for w in on_default),
                        "ok": max(w["time_ms"] for w in on_default) <= WORST_CASE_TARGET_MS})
        targets.append({"target": f"{WORST_CASE_BOXES} boxes <= {WORST_CASE_TARGET_MIB:g} MiB "
                                  "peak (largest case)",
                        "measured": max(w["peak_mib"] for w in on_default),
                        "ok": max(w["peak_mib"] for w in on_default) <= WORST_CASE_TARGET_MIB})
        md += [(f"\nWorst case: one align call, {WORST_CASE_BOXES} boxes per side, each in a "
                "fresh process after an untimed warm-up call (peak traced memory from a second, "
                "traced call; tracemalloc does not see numba's own allocations, so *peak* is "
                "the larger of it and the growth of the peak RSS over the timed call):\n\n"),
               markdown_table(
                   ["case", "path", "time ms", "tracemalloc peak MiB",
                    "maxrss MiB (before -> after)", "peak MiB", "success", "reason", "matches",
                    "transl. err. m"],
                   [[w["case"], w["path"], fmt(w["time_ms"], 0),
                     fmt(w["tracemalloc_peak_mib"], 1),
                     f"{w['maxrss_before_mib']:.0f} -> {w['maxrss_after_mib']:.0f}",
                     fmt(w["peak_mib"], 1), w["success"], w["reason"], w["n_matches"],
                     fmt(w["estimate_translation_error_m"], 3)] for w in worst])]
    if v2xsim is not None:
        md += report_v2xsim(v2xsim, targets)
    if import_s is not None:
        targets.append({"target": "import freealign <= 0.5 s (median of 3 fresh processes)",
                        "measured": import_s, "ok": import_s <= 0.5})
    md += [(f"\nTargets (freealign on the `{PATHS[0]}` path; ms on this machine, under the load "
           "recorded above):\n\n"),
           markdown_table(["target", "measured", "verdict"],
                          [[t["target"], fmt(t["measured"]), verdict(t["ok"])]
                           for t in targets])]
    data = {
        "machine": info,
        "settings": {"sizes": args.sizes, "pairs": args.pairs, "repeats": args.repeats,
                     "greedy_max_n": args.greedy_max_n, "common_fraction": COMMON_FRACTION,
                     "centre_noise_m": CENTRE_NOISE_M, "area_per_object_m2": AREA_PER_OBJECT_M2,
                     "min_separation_m": MIN_CENTRE_SEPARATION_M, "base_seed": BASE_SEED},
        "sizes": rows,
        "growth": exponents,
        "targets": targets,
        "worst_case": worst,
        "kernel": {"paths": list(PATHS), "default": kernel.describe()},
        "v2xsim": v2xsim,
        "import_s": import_s,
    }
    return data, "".join(md)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[10, 20, 40, 80, 160],
                        help="boxes per agent (default: 10 20 40 80 160)")
    parser.add_argument("--pairs", type=int, default=20,
                        help="distinct planted pairs per size (default: 20)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="timed calls per pair and method (default: 3)")
    parser.add_argument("--greedy-max-n", type=int, default=40,
                        help="skip greedy above this size, it grows ~n^4-5 (default: 40)")
    parser.add_argument("--worst-case", action="store_true",
                        help=f"also time one align call on {WORST_CASE_BOXES} boxes per side")
    parser.add_argument("--data", default=os.environ.get("FREEALIGN_DATA", str(DEFAULT_DATA)),
                        help="the V2X-Sim folder (default: $FREEALIGN_DATA, else "
                             f"{shown_path(DEFAULT_DATA)})")
    parser.add_argument("--no-v2xsim", action="store_true",
                        help="skip the V2X-Sim measurements")
    parser.add_argument("--v2xsim-pairs", type=int, default=1500,
                        help="test-split pairs timed (default: 1500)")
    parser.add_argument("--temporal-messages", type=int, default=300,
                        help="messages of the temporal-search timing (default: 300)")
    parser.add_argument("--links", type=int, default=20,
                        help="links of the LinkTracker timing (default: 20)")
    parser.add_argument("--link-frames", type=int, default=30,
                        help="frames per link of the LinkTracker timing (default: 30)")
    parser.add_argument("--collaborators", type=int, nargs="+", default=[2, 4, 8, 16, 32],
                        help="collaborator counts of the throughput test (default: 2 4 8 16 32)")
    parser.add_argument("--stream-s", type=float, default=3.0,
                        help="seconds of simulated stream per throughput run (default: 3)")
    args = parser.parse_args(argv)
    if min(args.sizes) < 3 or args.pairs < 1 or args.repeats < 1:
        parser.error("sizes must be >= 3, --pairs and --repeats >= 1")
    if (min(args.v2xsim_pairs, args.temporal_messages, args.links, args.link_frames,
            *args.collaborators) < 1 or args.stream_s <= 0):
        parser.error("the V2X-Sim counts must be >= 1 and --stream-s > 0")
    args.sizes = sorted(set(args.sizes))
    info = machine_info()
    info["search_kernel"] = kernel.describe()
    rows = run_sizes(args.sizes, args.pairs, args.repeats, args.greedy_max_n)
    worst = run_worst_cases() if args.worst_case else None
    v2xsim = None if args.no_v2xsim else run_v2xsim(args)
    data, md = report(args, info, rows, worst, v2xsim, import_seconds())
    write_results("speed", data, md)


if __name__ == "__main__":
    main()
