"""``freealign eval spatial``: several methods side by side on the same pairs, docs/design.md
section 5.

::

    freealign eval spatial (--data PATH [--dataset D] | --preset P) [--method M [M ...]]
                           [--frames N] [--stride S] [--jobs J] [--seed SEED] [--json OUT.json]
                           [--plot OUT.png] [--no-progress]
                           [--detections FILE] [--nuscenes-version V]

``--data`` reads a dataset in the layout ``--dataset`` names (:data:`DATASETS`, docs/datasets.md):
``v2xsim`` (default) V2X-Sim JSON Lines (a ``.jsonl`` file or a folder of them, the layout of
the V2X-Sim export and of what ``freealign simulate`` writes); ``v2x-sim-2`` the V2X-Sim 2.0
release in its nuScenes format (``--nuscenes-version``, default ``v2.0``; the ground truth, or
the detections saved in ``--detections FILE``); ``dair-v2x-c`` the
``cooperative-vehicle-infrastructure`` folder of DAIR-V2X-C (its ``cooperative/data_info.json``;
the labels skipped for a zero size are counted in the output); ``opv2v`` / ``v2xset`` an
OPV2V / V2XSet folder (OpenCOOD YAML). ``--preset`` generates frames
with ``freealign.sim.generate`` (``opv2v``, ``dair``, ``v2xsim``; seeded by ``--seed``). Every
ordered agent pair of the first ``--frames`` frames, every ``--stride``-th of them, is aligned by
each ``--method`` (names of :data:`freealign.evaluation.spatial.METHODS`); the table printed has
recall, false accepts over all pairs and over solvable ones, the error rate, rotation /
translation errors over correct pairs (mean / median), the time per call (median / 95th
percentile, measured in the process that ran it) and the ``n_common`` histogram with recall
and false accepts per bin. ``--jobs`` spreads pairs over processes; ``--json`` writes the
numbers, ``--plot`` a PNG of recall and false-accept rate per ``n_common`` bin. Pairs that
share no object (``n_common = 0``: agents too far apart, or looking away) are reported as their
own category with how many each method accepted (false accepts) and rejected (right); like
every unsolvable pair they do not enter recall or the error rate.

Extras: ``--preset`` needs the simulator (``pip install 'freealign[sim]'``), the graph-matching
methods and PCA-GM ``freealign[baselines]``, ``--plot`` matplotlib (``freealign[plot]``). The
arguments, the data, the output paths and the extras are checked before the first pair is
aligned; the methods that use torch run it on one thread.

The command line wires this module in with :func:`add_parser`; :func:`run` does the work.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import itertools
import json
import logging
import os
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path

from freealign._extras import require
from freealign._text import fmt, is_missing, jsonable
from freealign.cli._checks import check_output_file, require_extra
from freealign.datasets.cases import PairCase, frame_cases
from freealign.evaluation.metrics import PairOutcome, SpatialSummary, summarize_spatial
from freealign.evaluation.spatial import (
    METHOD_MODULES,
    METHODS,
    N_COMMON_BINS,
    by_n_common,
    evaluate_methods,
    require_method,
)

__all__ = ["DATASETS", "add_parser", "dataset_frames", "load_cases", "plot_by_n_common",
           "report", "run"]

log = logging.getLogger(__name__)

DATASETS = ("v2xsim", "v2x-sim-2", "dair-v2x-c", "opv2v", "v2xset")
"""Layouts ``--data`` reads (``--dataset``): V2X-Sim JSON Lines, V2X-Sim 2.0 (nuScenes
format), DAIR-V2X-C, OPV2V, V2XSet (docs/datasets.md)."""

PRESETS = ("opv2v", "dair", "v2xsim")
"""Presets of ``freealign.sim`` named in the help (the simulator validates the name)."""
DEFAULT_PRESET_FRAMES = 20


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Add ``eval`` (with its ``spatial`` subcommand) to a ``freealign`` subparsers object.

    The parsed namespace has ``run`` set to :func:`run`, ``command == "eval"`` and
    ``eval_command == "spatial"``.
    """
    ev = subparsers.add_parser("eval", help="evaluate methods on pairs with known truth")
    sub = ev.add_subparsers(dest="eval_command", required=True, metavar="WHAT")
    sp = sub.add_parser(
        "spatial", help="spatial matching: recall, false accepts, errors, time (docs/design.md 5)",
        description="Run methods side by side on the same agent pairs and print the "
                    "docs/design.md section 5 table.")
    source = sp.add_mutually_exclusive_group(required=True)
    source.add_argument("--data", type=Path, default=None,
                        help="a dataset in the layout of --dataset (default: V2X-Sim JSON "
                             "Lines, a .jsonl file or a folder of them)")
    source.add_argument("--preset", default=None, metavar="P",
                        help=f"generate frames with freealign.sim ({', '.join(PRESETS)})")
    sp.add_argument("--dataset", choices=DATASETS, default="v2xsim",
                    help="the layout of --data (default: v2xsim, JSON Lines)")
    sp.add_argument("--detections", type=Path, default=None, metavar="FILE",
                    help="with --dataset v2x-sim-2: saved detections per sample and agent "
                         "(default: the ground truth)")
    sp.add_argument("--nuscenes-version", default="v2.0", metavar="V",
                    help="with --dataset v2x-sim-2: the table folder (default: v2.0)")
    sp.add_argument("--method", dest="methods", nargs="+", action="extend", choices=METHODS,
                    metavar="M", default=None,
                    help=f"methods to compare, any of {', '.join(METHODS)} "
                         "(repeatable; default: freealign)")
    sp.add_argument("--frames", type=int, default=None, metavar="N",
                    help="use the first N frames (with --preset: generate N, default "
                         f"{DEFAULT_PRESET_FRAMES})")
    sp.add_argument("--stride", type=int, default=1, metavar="S",
                    help="keep every S-th ordered agent pair (default: 1, all)")
    sp.add_argument("--jobs", type=int, default=1, metavar="J",
                    help="worker processes over pairs (default: 1)")
    sp.add_argument("--seed", type=int, default=0, help="seed of --preset (default: 0)")
    sp.add_argument("--json", type=Path, default=None, metavar="OUT",
                    help="write the numbers as JSON")
    sp.add_argument("--plot", type=Path, default=None, metavar="OUT.png",
                    help="write recall and false-accept rate per n_common bin as a PNG")
    sp.add_argument("--no-progress", action="store_true", help="no progress bar")
    sp.set_defaults(run=run)
    from freealign.cli import detection as cli_detection

    cli_detection.add_parser(sub)


def _preset_frames(preset: str, n_frames: int, seed: int) -> Iterator:
    require(f"--preset {preset}", "sim")
    from freealign.sim import generate

    return generate(preset, n_frames=n_frames, rng=seed)


def dataset_frames(dataset: str, data: str | Path, *, detections: str | Path | None = None,
                   nuscenes_version: str = "v2.0",
                   counts: collections.Counter[str] | None = None) -> Iterator:
    """The frames of ``data`` in the layout ``dataset`` (one of :data:`DATASETS`).

    ``counts``, where given, receives what the loader counted (DAIR-V2X-C: labels and
    zero-size labels per side, :func:`freealign.datasets.load_dair_v2x`).

    Raises:
        ValueError: an unknown layout, ``detections`` with another layout than ``v2x-sim-2``,
            unreadable data.
    """
    from freealign.datasets import load_dair_v2x, load_opv2v, load_v2xsim, load_v2xsim2

    if dataset not in DATASETS:
        raise ValueError(f"--dataset: expected one of {', '.join(DATASETS)}, got {dataset!r}")
    if detections is not None and dataset != "v2x-sim-2":
        raise ValueError(f"--detections: only with --dataset v2x-sim-2, got --dataset {dataset}")
    if dataset == "v2xsim":
        return load_v2xsim(data)
    if dataset == "v2x-sim-2":
        return load_v2xsim2(data, version=nuscenes_version, detections=detections)
    if dataset == "dair-v2x-c":
        return load_dair_v2x(data, counts=counts)
    return load_opv2v(data)


def load_cases(*, data: str | Path | None = None, preset: str | None = None,
               frames: int | None = None, stride: int = 1, seed: int = 0,
               dataset: str = "v2xsim", detections: str | Path | None = None,
               nuscenes_version: str = "v2.0",
               counts: collections.Counter[str] | None = None) -> list[PairCase]:
    """The pairs of ``data`` (in the layout ``dataset``, :func:`dataset_frames`) or of
    ``preset`` (``freealign.sim``): every ordered agent pair of the first ``frames`` frames,
    every ``stride``-th pair.

    Raises:
        ValueError: neither or both sources, bad counts, unreadable data.
        MissingExtraError: ``preset`` without the simulator installed.
    """
    if (data is None) == (preset is None):
        raise ValueError("expected exactly one of --data and --preset")
    for name, value in (("--frames", frames), ("--stride", stride)):
        if value is not None and value < 1:
            raise ValueError(f"{name}: expected an integer >= 1, got {value}")
    source: Iterable
    if data is not None:
        source = dataset_frames(dataset, data, detections=detections,
                                nuscenes_version=nuscenes_version, counts=counts)
        if frames is not None:
            source = itertools.islice(source, frames)
    else:
        source = _preset_frames(str(preset), frames or DEFAULT_PRESET_FRAMES, seed)
    cases = list(frame_cases(source))[::stride]
    if not cases:
        where = data if data is not None else f"preset {preset}"
        raise ValueError(f"{where}: no frame with two or more agents")
    return cases


# --------------------------------------------------------------------------------------------
# report


def _fmt(x: float | None, digits: int = 2) -> str:
    return fmt(x, digits, missing="-")


def _pct(x: float | None, digits: int = 1) -> str:
    return "-" if is_missing(x) else f"{100.0 * x:.{digits}f}%"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(len(str(c)) for c in col) for col in zip(header, *rows, strict=True)]
    lines = ["  ".join(str(c).rjust(w) if k else str(c).ljust(w)
                       for k, (c, w) in enumerate(zip(row, widths, strict=True)))
             for row in [header, *rows]]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def summary_table(summaries: dict[str, SpatialSummary]) -> str:
    """The section-5 table, one row per method, as text."""
    header = ["method", "pairs", "solvable", "recall", "false acc. (all)", "false acc. (solv.)",
              "error rate", "rot. deg mean/med", "transl. m mean/med", "ms med/p95"]
    rows = [[m, str(s.n_pairs), str(s.n_solvable), _pct(s.recall),
             f"{s.n_false_accepts} ({_pct(s.false_accept_rate, 2)})",
             str(s.n_false_accepts_solvable), _pct(s.error_rate),
             f"{_fmt(s.rotation_error_deg_mean, 3)}/{_fmt(s.rotation_error_deg_median, 3)}",
             f"{_fmt(s.translation_error_m_mean, 3)}/{_fmt(s.translation_error_m_median, 3)}",
             f"{_fmt(s.time_ms_median, 1)}/{_fmt(s.time_ms_p95, 1)}"]
            for m, s in summaries.items()]
    return _table(header, rows)


def histogram_table(bins: dict[str, list[dict]], n_pairs: int) -> str:
    """The ``n_common`` histogram with recall and false accepts per bin and method, as text."""
    methods = list(bins)
    header = ["n_common", "pairs", "share"]
    for m in methods:
        header += [f"{m} recall", f"{m} FA"]
    rows = []
    for k, (label, _, _) in enumerate(N_COMMON_BINS):
        count = bins[methods[0]][k]["n_pairs"]
        row = [label, str(count), _pct(count / n_pairs if n_pairs else None)]
        for m in methods:
            row += [_pct(bins[m][k]["recall"]), str(bins[m][k]["n_false_accepts"])]
        rows.append(row)
    return _table(header, rows)


def report(cases: Sequence[PairCase], outcomes: dict[str, list[PairOutcome]],
           settings: dict) -> dict:
    """The numbers of one run: ``settings``, ``methods``, ``n_pairs``, ``n_solvable``,
    ``summaries`` (method -> :class:`~freealign.evaluation.metrics.SpatialSummary` fields),
    ``n_common_histogram`` (n_common -> pairs), ``by_n_common`` (method -> rows of
    :func:`~freealign.evaluation.spatial.by_n_common`) and ``rejection_reasons_solvable`` (method ->
    reason up to its first colon -> pairs) and ``share_nothing`` (the pairs with ``n_common =
    0``: ``pairs``, and per method how many were ``accepted``, false accepts, and
    ``rejected``). NaN / inf are None."""
    histogram = collections.Counter(c.n_common for c in cases)
    disjoint = [k for k, c in enumerate(cases) if c.n_common == 0]
    summaries = {m: summarize_spatial(o) for m, o in outcomes.items()}
    reasons = {m: dict(collections.Counter(o.reason.split(":", 1)[0] for o in outs
                                           if o.solvable and not o.accepted).most_common())
               for m, outs in outcomes.items()}
    return jsonable({
        "settings": settings,
        "methods": list(outcomes),
        "n_pairs": len(cases),
        "n_solvable": sum(c.n_common >= 3 for c in cases),
        "summaries": {m: dataclasses.asdict(s) for m, s in summaries.items()},
        "n_common_histogram": {str(k): histogram[k] for k in sorted(histogram)},
        "by_n_common": {m: by_n_common(o) for m, o in outcomes.items()},
        "rejection_reasons_solvable": reasons,
        "share_nothing": {
            "pairs": len(disjoint),
            "accepted": {m: sum(outs[k].accepted for k in disjoint) for m, outs in
                         outcomes.items()},
            "rejected": {m: sum(not outs[k].accepted for k in disjoint) for m, outs in
                         outcomes.items()},
        },
    })


def plot_by_n_common(path: str | Path, bins: dict[str, list[dict]], title: str = "") -> Path:
    """Write a PNG: recall (solvable bins) and false-accept rate (all bins) per ``n_common``
    bin, one bar per method (``matplotlib.figure.Figure``, no GUI)."""
    import numpy as np
    from matplotlib.figure import Figure

    methods = list(bins)
    labels = [label for label, _, _ in N_COMMON_BINS]
    counts = [row["n_pairs"] for row in bins[methods[0]]]
    fig = Figure(figsize=(11, 4.2), layout="constrained")
    axes = fig.subplots(1, 2)
    x = np.arange(len(labels))
    width = 0.8 / len(methods)
    for k, m in enumerate(methods):
        recall = [np.nan if r["recall"] is None else 100 * r["recall"] for r in bins[m]]
        far = [np.nan if r["false_accept_rate"] is None else 100 * r["false_accept_rate"]
               for r in bins[m]]
        offset = (k - (len(methods) - 1) / 2) * width
        axes[0].bar(x + offset, recall, width, label=m)
        axes[1].bar(x + offset, far, width, label=m)
    tick = [f"{lab}\n({c})" for lab, c in zip(labels, counts, strict=True)]
    for ax, name in zip(axes, ("recall (% of pairs in the bin)",
                               "false accepts (% of pairs in the bin)"), strict=True):
        ax.set_xticks(x, tick)
        ax.set_xlabel("n_common (pairs)")
        ax.set_ylabel(name)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylim(0, 105)
    axes[1].legend(fontsize="small")
    if title:
        fig.suptitle(title)
    path = Path(path)
    fig.savefig(path, dpi=110)
    return path


def run(args: argparse.Namespace) -> int:
    """Run ``freealign eval ...`` for a namespace parsed by the parser of :func:`add_parser`;
    print the tables; return the exit status (0).

    Raises:
        ValueError: bad arguments or data (the command line reports them, exit status 2).
        OSError: an output cannot be written.
    """
    if getattr(args, "eval_command", None) != "spatial":
        raise ValueError(f"eval: expected the subcommand 'spatial', got "
                         f"{getattr(args, 'eval_command', None)!r}")
    methods = list(dict.fromkeys(args.methods or ["freealign"]))
    if args.jobs < 1:
        raise ValueError(f"--jobs: expected an integer >= 1, got {args.jobs}")
    if args.json is not None:
        check_output_file(args.json, "--json")
    if args.plot is not None:
        check_output_file(args.plot, "--plot")
        require_extra("eval spatial --plot", "plot")
    for m in methods:
        require_method(m, f"freealign eval spatial --method {m}")
    if args.preset is not None:
        require_extra(f"eval spatial --preset {args.preset}", "sim")
    if args.data is not None and not args.data.exists():
        raise ValueError(f"--data: {args.data} does not exist")
    counts: collections.Counter[str] = collections.Counter()
    cases = load_cases(data=args.data, preset=args.preset, frames=args.frames,
                       stride=args.stride, seed=args.seed, dataset=args.dataset,
                       detections=args.detections, nuscenes_version=args.nuscenes_version,
                       counts=counts)
    if any("torch" in METHOD_MODULES.get(m, ()) for m in methods):
        import torch

        torch.set_num_threads(1)  # the entry point's choice (docs/design.md section 5: one thread)
    if os.environ.get("OMP_NUM_THREADS") != "1":
        log.warning("OMP_NUM_THREADS is not 1: numpy's BLAS was loaded with several threads, "
                    "so times are not the single-thread times of docs/design.md section 5; run "
                    "as OMP_NUM_THREADS=1 freealign eval ...")
    source = (f"{args.data} ({args.dataset})" if args.data is not None
              else f"preset {args.preset} seed {args.seed}")
    print(f"{len(cases)} ordered agent pairs from {source} "
          f"({sum(c.n_common >= 3 for c in cases)} solvable: n_common >= 3; "
          f"{sum(c.n_common == 0 for c in cases)} share no object); "
          f"methods: {', '.join(methods)}; --jobs {args.jobs}", flush=True)
    for side in ("vehicle", "infrastructure"):
        if counts[f"{side} labels"]:
            print(f"{side}-side labels: {counts[f'{side} labels']}, skipped for a zero size: "
                  f"{counts[f'{side} zero-size labels']}")
    outcomes = evaluate_methods(cases, methods, jobs=args.jobs, progress=not args.no_progress)
    settings = {"data": None if args.data is None else str(args.data),
                "dataset": args.dataset if args.data is not None else None,
                "detections": None if args.detections is None else str(args.detections),
                "preset": args.preset,
                "seed": args.seed if args.preset is not None else None,
                "frames": args.frames, "stride": args.stride, "jobs": args.jobs}
    record = report(cases, outcomes, settings)
    record["dataset_counts"] = dict(sorted(counts.items()))
    summaries = {m: summarize_spatial(o) for m, o in outcomes.items()}
    print()
    print(summary_table(summaries))
    print("\nrecall = correct / solvable; false accepts: accepted with translation error > 3 m "
          "or on an unsolvable pair; error rate = (false accepts + rejections) on solvable / "
          "solvable; errors over correct pairs; ms per call.\n")
    print("n_common histogram, recall and false accepts (FA) per bin:")
    print(histogram_table(record["by_n_common"], len(cases)))
    nothing = record["share_nothing"]
    if nothing["pairs"]:
        print(f"\npairs that share no object (n_common = 0): {nothing['pairs']}; "
              + "; ".join(f"{m}: {nothing['rejected'][m]} rejected, {nothing['accepted'][m]} "
                          f"accepted (false accepts)" for m in methods))
    if args.json is not None:
        args.json.write_text(json.dumps(record, indent=2, allow_nan=False) + "\n")
        print(f"\nwrote {args.json}")
    if args.plot is not None:
        out = plot_by_n_common(args.plot, record["by_n_common"], title=f"{source}, "
                               f"{len(cases)} pairs")
        print(f"wrote {out}")
    return 0
