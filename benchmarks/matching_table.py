"""The paper's matching table: FreeAlign vs ICP, greedy and graph-matching / learned matchers.

On ``shared/data/v2xsim`` (real detector output) and, when ``freealign.sim`` is installed, on
the simulator presets ``opv2v`` and ``dair``, every method of ``--methods`` aligns the same
ordered agent pairs (``freealign.evaluation.spatial.evaluate_methods``, each call timed in the process
that runs it). Reported per data set and method, with the docs/design.md section 5 definitions:
rotation error (deg) and translation error (m), mean and median over correct pairs; the error
rate ((false accepts + rejections) on solvable pairs / solvable pairs, the paper's metric made
honest); and, which the paper leaves out, false accepts over all pairs and the time per call.

Methods: ``freealign`` (:func:`freealign.align`), ``oracle`` (rigid fit on the true
correspondences, a bound), ``icp`` (from the identity), ``greedy`` (the authors' released
search), ``rrwm`` / ``ipfp`` / ``sm`` (:mod:`freealign.baselines.graph_matching`, pygmtools on a
distance-consistency affinity, Hungarian, RANSAC, >= 3 inliers within 1 m) and ``pcagm``
(:mod:`freealign.baselines.pcagm`, PCA-GM trained from scratch, same discretisation and fit).

Usage::

    python benchmarks/matching_table.py [--data PATH] [--presets opv2v dair]
        [--preset-frames N] [--methods ...] [--stride S] [--frames N] [--jobs J] [--seed SEED]

Writes ``benchmarks/results/matching_table.{json,md}`` with the machine record.
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before numpy is imported (docs/design.md section 5)

import argparse
import collections
import dataclasses
import importlib
import itertools
from pathlib import Path

from _common import (
    DEFAULT_DATA,
    fmt,
    fmt_percent,
    machine_info,
    machine_markdown,
    markdown_table,
    shown_path,
    write_results,
)

from freealign.datasets import load_v2xsim
from freealign.datasets.cases import PairCase, frame_cases
from freealign.evaluation.metrics import PairOutcome, SpatialSummary, summarize_spatial
from freealign.evaluation.spatial import METHODS, N_COMMON_BINS, by_n_common, evaluate_methods

DEFAULT_PRESETS = ("opv2v", "dair")
PAPER = {
    # the paper's matching table (rotation deg, translation m, error rate), FreeAlign rows
    "opv2v": "paper, FreeAlign on OPV2V: 0.017 deg / 0.266 m / 0.56 % error rate",
    "dair": "paper, FreeAlign on DAIR-V2X: 0.015 deg / 0.318 m / 0.46 % error rate",
}



def sim_available() -> bool:
    """Whether ``freealign.sim.generate`` can be imported."""
    try:
        module = importlib.import_module("freealign.sim")
    except ImportError:
        return False
    return hasattr(module, "generate")


def dataset_cases(args: argparse.Namespace) -> dict[str, tuple[str, list[PairCase]]]:
    """Data set name -> (description, pairs)."""
    out: dict[str, tuple[str, list[PairCase]]] = {}
    frames = load_v2xsim(args.data)
    if args.frames is not None:
        frames = itertools.islice(frames, args.frames)
    cases = list(frame_cases(frames))[::args.stride]
    out["v2xsim"] = (f"`{shown_path(args.data)}` (V2X-Sim detector output), stride "
                     f"{args.stride}" + (f", first {args.frames} frames" if args.frames else ""),
                     cases)
    if args.presets and not sim_available():
        print("freealign.sim is not installed: skipping presets " + ", ".join(args.presets))
        return out
    for preset in args.presets:
        from freealign.sim import generate

        n = args.preset_frames if args.frames is None else min(args.frames, args.preset_frames)
        cases = list(frame_cases(generate(preset, n_frames=n, rng=args.seed)))[::args.stride]
        description = (f"`freealign.sim` preset `{preset}`, {n} frames, seed {args.seed}, "
                       f"stride {args.stride}")
        out[preset] = (description, cases)
    return out


def summary_row(method: str, s: SpatialSummary) -> list[str]:
    return [
        method,
        f"{fmt(s.rotation_error_deg_mean, 3)} / {fmt(s.rotation_error_deg_median, 3)}",
        f"{fmt(s.translation_error_m_mean, 3)} / {fmt(s.translation_error_m_median, 3)}",
        fmt_percent(s.error_rate), fmt_percent(s.recall),
        f"{s.n_false_accepts} ({fmt_percent(s.false_accept_rate, 2)})",
        str(s.n_false_accepts_solvable),
        f"{fmt(s.time_ms_median)} / {fmt(s.time_ms_p95)}",
    ]


HEADER = ["method", "rot. err. deg mean / median", "transl. err. m mean / median",
          "error rate", "recall", "false accepts (all pairs)", "false accepts (solvable)",
          "ms median / p95"]


def section(name: str, description: str, cases: list[PairCase],
            outcomes: dict[str, list[PairOutcome]]) -> tuple[dict, str]:
    summaries = {m: summarize_spatial(o) for m, o in outcomes.items()}
    bins = {m: by_n_common(o) for m, o in outcomes.items()}
    histogram = collections.Counter(c.n_common for c in cases)
    n_solvable = sum(c.n_common >= 3 for c in cases)
    md = [(f"\n## {name}\n\n{description}: {len(cases)} ordered agent pairs, {n_solvable} "
           "solvable (n_common >= 3).\n\n"),
          markdown_table(HEADER, [summary_row(m, s) for m, s in summaries.items()])]
    if name in PAPER:
        md.append(f"\n({PAPER[name]}; its error rate counts rejections as non-errors.)\n")
    header = ["n_common", "pairs"] + [f"{m} recall / FA" for m in outcomes]
    rows = []
    for k, (label, _, _) in enumerate(N_COMMON_BINS):
        row = [label, bins[next(iter(bins))][k]["n_pairs"]]
        row += [f"{fmt_percent(bins[m][k]['recall'])} / {bins[m][k]['n_false_accepts']}"
                for m in outcomes]
        rows.append(row)
    md += ["\nBy n_common (recall / false accepts per bin):\n\n", markdown_table(header, rows)]
    data = {
        "description": description,
        "n_pairs": len(cases),
        "n_solvable": n_solvable,
        "summaries": {m: dataclasses.asdict(s) for m, s in summaries.items()},
        "n_common_histogram": {str(k): histogram[k] for k in sorted(histogram)},
        "by_n_common": bins,
    }
    return data, "".join(md)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path,
                        default=Path(os.environ.get("FREEALIGN_DATA", DEFAULT_DATA)),
                        help="a V2X-Sim .jsonl file or folder (default: $FREEALIGN_DATA, else "
                             f"{DEFAULT_DATA})")
    parser.add_argument("--presets", nargs="*", default=list(DEFAULT_PRESETS),
                        help="freealign.sim presets (default: opv2v dair; skipped when the "
                             "simulator is not installed)")
    parser.add_argument("--preset-frames", type=int, default=200,
                        help="frames generated per preset (default: 200)")
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS),
                        help="methods to run (default: all)")
    parser.add_argument("--stride", type=int, default=1,
                        help="keep every S-th ordered agent pair (default: 1, all)")
    parser.add_argument("--frames", type=int, default=None,
                        help="use at most N frames per data set (smoke runs)")
    parser.add_argument("--jobs", type=int, default=1,
                        help="worker processes over pairs (default: 1; more on a small machine "
                             "makes the times worse)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the presets")
    args = parser.parse_args(argv)
    if args.stride < 1 or args.jobs < 1 or args.preset_frames < 1 or (
            args.frames is not None and args.frames < 1):
        parser.error("--stride, --jobs, --frames and --preset-frames must be >= 1")
    methods = list(dict.fromkeys(args.methods))
    info = machine_info()
    try:
        datasets = dataset_cases(args)
    except ValueError as exc:
        parser.error(str(exc))
    md = ["# Matching table (docs/design.md section 5 metrics)\n", machine_markdown(info),
          (f"\nMethods side by side on the same pairs, --jobs {args.jobs}. Errors over correct "
           "pairs (accepted, translation error <= 3 m); error rate = (false accepts + "
           "rejected) on solvable pairs / solvable pairs; false accepts over all pairs include "
           "accepted unsolvable pairs; times per call, in the process that ran it.\n")]
    data = {"machine": info,
            "settings": {"data": shown_path(args.data), "presets": args.presets,
                         "preset_frames": args.preset_frames, "stride": args.stride,
                         "frames": args.frames, "jobs": args.jobs, "seed": args.seed,
                         "methods": methods, "sim_available": sim_available()},
            "datasets": {}}
    for name, (description, cases) in datasets.items():
        if not cases:
            md.append(f"\n## {name}\n\nno agent pairs.\n")
            continue
        print(f"{name}: {len(cases)} pairs")
        outcomes = evaluate_methods(cases, methods, jobs=args.jobs)
        data["datasets"][name], text = section(name, description, cases, outcomes)
        md.append(text)
    write_results("matching_table", data, "".join(md))


if __name__ == "__main__":
    main()
