"""Time ``freealign.align`` against the authors' greedy search on synthetic pairs of growing size.

For every n in ``--sizes``, ``--pairs`` planted pairs with n car-like boxes per agent, ~60 % of
each agent's boxes common to both, 0.1 m per-axis centre noise on every detection and a random
SE(2) between the agents (fixed seeds). Each pair is timed ``--repeats`` times with
``freealign.align`` and, side by side on the same pair, ``freealign.baselines.classic.greedy_align``
(skipped above ``--greedy-max-n``). Reports median / p95 ms per call, recall, the fitted growth
exponent, and pass / miss against the targets. ``--worst-case`` adds one ``align`` call each on
512 boxes per side: two unrelated random layouts, and a dense regular parking-lot grid.

Usage::

    python benchmarks/speed.py [--sizes 10 20 40 80 160] [--pairs 20] [--repeats 3]
                               [--greedy-max-n 40] [--worst-case]
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before numpy is imported (docs/design.md section 5)

import argparse
import dataclasses
import multiprocessing
import resource
import time
import tracemalloc
from collections.abc import Callable

import numpy as np
from _common import (
    fmt,
    fmt_percent,
    machine_info,
    machine_markdown,
    markdown_table,
    verdict,
    write_results,
)
from numpy.typing import NDArray
from tqdm import tqdm

from freealign import AlignResult, align
from freealign.baselines.classic import greedy_align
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
from freealign.geometry import pose_error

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

METHODS: dict[str, Callable[..., AlignResult]] = {"freealign": align, "greedy": greedy_align}


def timed(method: Callable[..., AlignResult], pair: ScenePair) -> tuple[float, AlignResult]:
    start = time.perf_counter()
    result = method(pair.ego_boxes, pair.collab_boxes)
    return (time.perf_counter() - start) * 1e3, result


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
    total = sum(n_pairs * repeats * (2 if n <= greedy_max_n else 1) for n in sizes)
    with tqdm(total=total, desc="calls", unit="call") as bar:
        for n in sizes:
            names = [m for m in METHODS if m != "greedy" or n <= greedy_max_n]
            times: dict[str, list[float]] = {m: [] for m in names}
            n_correct = dict.fromkeys(names, 0)
            n_accepted = dict.fromkeys(names, 0)
            bar.set_postfix(n=n, refresh=False)
            for k in range(n_pairs):
                pair = pair_for(n, k)
                for r in range(repeats):
                    for name in names if r % 2 == 0 else names[::-1]:
                        ms, result = timed(METHODS[name], pair)
                        times[name].append(ms)
                        if r == 0:
                            n_correct[name] += correct(result, pair)
                            n_accepted[name] += result.success
                        bar.update()
            row: dict = {"n": n, "n_pairs": n_pairs, "n_calls": n_pairs * repeats}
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


def worst_case(kind: str) -> dict:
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
    for kind in tqdm(["random", "grid"], desc="worst case", unit="case"):
        with ctx.Pool(1) as pool:
            out.append(pool.apply(worst_case, (kind,)))
    return out


# ---------------------------------------------------------------------------------------------
# report

TARGETS_MS = {40: 5.0, 80: 20.0, 160: 100.0}
TARGET_EXPONENT = 3.0
GROWTH_MIN_LARGEST_N = 80
"""The growth target is judged only when sizes reach this far (small n is mostly overhead)."""


def report(args: argparse.Namespace, info: dict, rows: list[dict],
           worst: list[dict] | None) -> tuple[dict, str]:
    exponents = {name: growth(rows, name) for name in METHODS}
    table = []
    for r in rows:
        fa, gr = r["freealign"], r["greedy"]
        cells = [r["n"], r["n_calls"], fmt(fa["time_ms_median"]), fmt(fa["time_ms_p95"]),
                 fmt_percent(fa["recall"])]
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
          markdown_table(["n", "calls", "freealign median ms", "freealign p95 ms",
                          "freealign recall", "greedy median ms", "greedy p95 ms",
                          "greedy recall", "greedy / freealign (median)"], table)]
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
    md += ["\nTargets (freealign):\n\n",
           markdown_table(["target", "measured", "verdict"],
                          [[t["target"], fmt(t["measured"]), verdict(t["ok"])]
                           for t in targets])]
    if worst is not None:
        md += [(f"\nWorst case: one align call, {WORST_CASE_BOXES} boxes per side, each in a "
                "fresh process (peak traced memory from a second, traced call):\n\n"),
               markdown_table(
                   ["case", "time ms", "tracemalloc peak MiB", "maxrss MiB (before -> after)",
                    "success", "reason", "matches", "transl. err. m"],
                   [[w["case"], fmt(w["time_ms"], 0), fmt(w["tracemalloc_peak_mib"], 1),
                     f"{w['maxrss_before_mib']:.0f} -> {w['maxrss_after_mib']:.0f}",
                     w["success"], w["reason"], w["n_matches"],
                     fmt(w["estimate_translation_error_m"], 3)] for w in worst])]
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
    args = parser.parse_args(argv)
    if min(args.sizes) < 3 or args.pairs < 1 or args.repeats < 1:
        parser.error("sizes must be >= 3, --pairs and --repeats >= 1")
    args.sizes = sorted(set(args.sizes))
    info = machine_info()
    rows = run_sizes(args.sizes, args.pairs, args.repeats, args.greedy_max_n)
    worst = run_worst_cases() if args.worst_case else None
    data, md = report(args, info, rows, worst)
    write_results("speed", data, md)


if __name__ == "__main__":
    main()
