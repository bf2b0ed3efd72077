"""Spatial matching accuracy on V2X-Sim: docs/design.md section 5 metrics, several methods side
by side.

Every ordered agent pair of every frame of the V2X-Sim JSON Lines (``--stride S`` keeps every S-th
pair) is aligned by each method in ``--methods``, all on the same pairs, each call timed the same
way (``freealign.evaluation.spatial.evaluate``):

* ``freealign``: :func:`freealign.align` with its default configuration;
* ``oracle``: :func:`freealign.baselines.classic.oracle_align` on the true correspondences under the true
  pose (:func:`~freealign.baselines.classic.true_correspondences`, computed outside the timed call);
* ``icp``: :func:`freealign.baselines.classic.icp_align` from the identity;
* ``greedy``: :func:`freealign.baselines.classic.greedy_align`, the authors' released search.

Usage::

    python benchmarks/v2xsim_accuracy.py [--data PATH] [--methods freealign oracle icp greedy]
                                         [--stride S] [--jobs J]
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before numpy is imported (docs/design.md section 5)

import argparse
import collections
import dataclasses
import functools
import multiprocessing
from collections.abc import Callable, Sequence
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
from tqdm import tqdm

from freealign import AlignResult, align
from freealign.baselines.classic import greedy_align, icp_align, oracle_align, true_correspondences
from freealign.datasets.cases import PairCase, v2xsim_cases
from freealign.evaluation.metrics import PairOutcome, SpatialSummary, summarize_spatial
from freealign.evaluation.spatial import evaluate

METHODS = ("freealign", "oracle", "icp", "greedy")
BINS = (("0", 0, 0), ("1", 1, 1), ("2", 2, 2), ("3", 3, 3), ("4", 4, 4), ("5", 5, 5),
        ("6-9", 6, 9), (">=10", 10, None))
"""n_common bins (label, lowest, highest or None) of the histogram and the recall breakdown."""

TARGET_RECALL = 0.97
TARGET_FALSE_ACCEPT_RATE = 0.002
TARGET_ERROR_RATIO = 1.1
TARGET_TIME_MS = 2.0

# ---------------------------------------------------------------------------------------------
# running


def aligner_for(method: str, case: PairCase) -> Callable[..., AlignResult]:
    """The method as an aligner with :func:`freealign.align`'s call shape; the oracle is bound
    to the case's true correspondences."""
    if method == "oracle":
        matches = true_correspondences(case.ego_boxes, case.collab_boxes, case.T_true)
        return functools.partial(oracle_align, true_matches=matches)
    return {"freealign": align, "icp": icp_align, "greedy": greedy_align}[method]


def run_case(task: tuple[Sequence[str], PairCase]) -> dict[str, PairOutcome]:
    """Every method on one case, each call timed by ``evaluate`` (in the worker process)."""
    methods, case = task
    return {m: evaluate(aligner_for(m, case), [case], progress=False)[0] for m in methods}


def run_all(cases: list[PairCase], methods: Sequence[str], jobs: int
            ) -> dict[str, list[PairOutcome]]:
    """Outcomes per method, in case order. One untimed warm-up call per method and process."""
    tasks = [(tuple(methods), case) for case in cases]
    bar = functools.partial(tqdm, total=len(tasks), desc="pairs", unit="pair", smoothing=0.05)
    if jobs == 1:
        run_case(tasks[0])
        results = [run_case(t) for t in bar(tasks)]
    else:
        with multiprocessing.Pool(jobs, initializer=run_case, initargs=(tasks[0],)) as pool:
            results = list(bar(pool.imap(run_case, tasks, chunksize=4)))
    return {m: [r[m] for r in results] for m in methods}


# ---------------------------------------------------------------------------------------------
# analysis


def in_bin(n_common: int, low: int, high: int | None) -> bool:
    return n_common >= low and (high is None or n_common <= high)


def breakdown(outcomes: list[PairOutcome]) -> list[dict]:
    """Per n_common bin: pairs, correct, false accepts, rejected and recall (solvable bins)."""
    rows = []
    for label, low, high in BINS:
        sub = [o for o in outcomes if in_bin(o.n_common, low, high)]
        n_correct = sum(o.correct for o in sub)
        rows.append({
            "n_common": label,
            "n_pairs": len(sub),
            "n_correct": n_correct,
            "n_false_accepts": sum(o.false_accept for o in sub),
            "n_rejected": sum(not o.accepted for o in sub),
            "recall": n_correct / len(sub) if sub and low >= 3 else None,
        })
    return rows


def error_ratio(numerator: list[PairOutcome], denominator: list[PairOutcome]) -> dict:
    """Median translation error of one method over another's: each over its own correct pairs
    (the section-5 definition), and over the pairs both got right."""
    both = [(a.translation_error_m, b.translation_error_m)
            for a, b in zip(numerator, denominator, strict=True) if a.correct and b.correct]
    own = (summarize_spatial(numerator).translation_error_m_median
           / summarize_spatial(denominator).translation_error_m_median)
    paired = (float(np.median([a for a, _ in both]) / np.median([b for _, b in both]))
              if both else float("nan"))
    return {"own_correct_pairs": own, "pairs_both_correct": paired, "n_both_correct": len(both)}


def rejection_reasons(outcomes: list[PairOutcome]) -> dict[str, int]:
    """Why solvable pairs were rejected: counts of the reason up to its first colon."""
    counts = collections.Counter(o.reason.split(":", 1)[0] for o in outcomes
                                 if o.solvable and not o.accepted)
    return dict(counts.most_common())


def false_accepts(outcomes: list[PairOutcome], cases: list[PairCase]) -> list[dict]:
    return [{"name": c.name, "n_common": o.n_common, "translation_error_m": o.translation_error_m,
             "rotation_error_deg": o.rotation_error_deg}
            for o, c in zip(outcomes, cases, strict=True) if o.false_accept]


# ---------------------------------------------------------------------------------------------
# report


def summary_row(method: str, s: SpatialSummary) -> list[str]:
    return [
        method, s.n_pairs, s.n_solvable, fmt_percent(s.recall),
        f"{s.n_false_accepts} ({fmt_percent(s.false_accept_rate, 2)})",
        s.n_false_accepts_solvable, fmt_percent(s.error_rate),
        f"{fmt(s.rotation_error_deg_mean, 3)} / {fmt(s.rotation_error_deg_median, 3)}",
        f"{fmt(s.translation_error_m_mean, 3)} / {fmt(s.translation_error_m_median, 3)}",
        f"{fmt(s.time_ms_median)} / {fmt(s.time_ms_p95)}",
    ]


def targets(summaries: dict[str, SpatialSummary], ratio: dict | None) -> list[dict]:
    s = summaries.get("freealign")

    def target(name: str, measured: float | None, ok: bool | None, shown: str) -> dict:
        return {"target": name, "measured": measured, "ok": ok, "shown": shown}

    if s is None:
        return []
    r = None if ratio is None else ratio["own_correct_pairs"]
    return [
        target(f"recall >= {TARGET_RECALL:.0%} of solvable", s.recall,
               s.recall >= TARGET_RECALL, fmt_percent(s.recall, 2)),
        target(f"false accepts <= {TARGET_FALSE_ACCEPT_RATE:.1%} of all pairs",
               s.false_accept_rate, s.false_accept_rate <= TARGET_FALSE_ACCEPT_RATE,
               fmt_percent(s.false_accept_rate, 3)),
        target(f"median translation error <= {TARGET_ERROR_RATIO}x the oracle's", r,
               None if r is None or not np.isfinite(r) else r <= TARGET_ERROR_RATIO,
               "oracle not run" if r is None else
               f"{fmt(r, 3)}x (paired: {fmt(ratio['pairs_both_correct'], 3)}x)"),
        target(f"median time <= {TARGET_TIME_MS:g} ms", s.time_ms_median,
               s.time_ms_median <= TARGET_TIME_MS, fmt(s.time_ms_median, 2, " ms")),
    ]


def report(args: argparse.Namespace, info: dict, cases: list[PairCase],
           outcomes: dict[str, list[PairOutcome]]) -> tuple[dict, str]:
    methods = list(outcomes)
    summaries = {m: summarize_spatial(o) for m, o in outcomes.items()}
    ratio = (error_ratio(outcomes["freealign"], outcomes["oracle"])
             if {"freealign", "oracle"} <= set(methods) else None)
    bins = {m: breakdown(o) for m, o in outcomes.items()}
    checks = targets(summaries, ratio)
    histogram = collections.Counter(c.n_common for c in cases)

    md = ["# V2X-Sim spatial matching (docs/design.md section 5)\n", machine_markdown(info),
          (f"\nData: `{shown_path(args.data)}`, stride {args.stride} ({len(cases)} ordered agent pairs), "
           f"--jobs {args.jobs}. Solvable: n_common >= 3. Errors over correct pairs (accepted, "
           "translation error <= 3 m); times over all pairs, per call.\n\n"),
          markdown_table(["method", "pairs", "solvable", "recall", "false accepts (all pairs)",
                          "false accepts (solvable)", "error rate", "rot. err. deg mean / median",
                          "transl. err. m mean / median", "ms median / p95"],
                         [summary_row(m, summaries[m]) for m in methods])]
    if ratio is not None:
        md.append(f"\nfreealign / oracle median translation error: "
                  f"{fmt(ratio['own_correct_pairs'], 3)}x (each over its own correct pairs), "
                  f"{fmt(ratio['pairs_both_correct'], 3)}x (over the {ratio['n_both_correct']} "
                  "pairs both got right).\n")
    header = ["n_common", "pairs", "share"]
    for m in methods:
        header += [f"{m} recall", f"{m} false acc."]
    rows = []
    for k, (label, _, _) in enumerate(BINS):
        row = [label, bins[methods[0]][k]["n_pairs"],
               fmt_percent(bins[methods[0]][k]["n_pairs"] / len(cases))]
        for m in methods:
            row += [fmt_percent(bins[m][k]["recall"]), bins[m][k]["n_false_accepts"]]
        rows.append(row)
    md += ["\nBy n_common (the histogram of the pairs, and recall / false accepts per bin):\n\n",
           markdown_table(header, rows)]
    if checks:
        md += ["\nTargets (freealign):\n\n",
               markdown_table(["target", "measured", "verdict"],
                              [[t["target"], t["shown"], verdict(t["ok"])] for t in checks])]
    reasons = {m: rejection_reasons(o) for m, o in outcomes.items()}
    if reasons.get("freealign"):
        md += ["\nWhy freealign rejected solvable pairs:\n\n",
               markdown_table(["reason", "pairs"], list(reasons["freealign"].items()))]
    data = {
        "machine": info,
        "settings": {"data": shown_path(args.data), "stride": args.stride, "jobs": args.jobs,
                     "methods": methods, "n_pairs": len(cases)},
        "summaries": {m: dataclasses.asdict(s) for m, s in summaries.items()},
        "freealign_over_oracle_translation_error": ratio,
        "n_common_histogram": {str(k): histogram[k] for k in sorted(histogram)},
        "by_n_common": bins,
        "targets": [{k: v for k, v in t.items() if k != "shown"} for t in checks],
        "rejection_reasons_solvable": reasons,
        "false_accepts": {m: false_accepts(o, cases) for m, o in outcomes.items()},
    }
    return data, "".join(md)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path,
                        default=Path(os.environ.get("FREEALIGN_DATA", DEFAULT_DATA)),
                        help="a V2X-Sim .jsonl file or folder (default: $FREEALIGN_DATA, else "
                             f"{DEFAULT_DATA})")
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS),
                        help="methods to run (default: all)")
    parser.add_argument("--stride", type=int, default=1,
                        help="keep every S-th ordered agent pair (default: 1, all)")
    parser.add_argument("--jobs", type=int, default=1,
                        help="worker processes over pairs (default: 1; more on a small machine "
                             "makes the times worse)")
    args = parser.parse_args(argv)
    if args.stride < 1 or args.jobs < 1:
        parser.error("--stride and --jobs must be >= 1")
    args.methods = list(dict.fromkeys(args.methods))
    info = machine_info()
    try:
        cases = list(tqdm(v2xsim_cases(args.data), desc="loading", unit="pair"))[::args.stride]
    except ValueError as exc:
        parser.error(str(exc))
    if not cases:
        parser.error(f"no agent pairs in {args.data}")
    outcomes = run_all(cases, args.methods, args.jobs)
    data, md = report(args, info, cases, outcomes)
    write_results("v2xsim_accuracy", data, md)


if __name__ == "__main__":
    main()
