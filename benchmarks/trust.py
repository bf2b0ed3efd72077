"""Trust on a named split: single-frame ``freealign.align`` over every sensor-grid cell and V2X-Sim.

The splits and the grid are fixed in the package (:mod:`freealign.evaluation.splits`,
:mod:`freealign.evaluation.grid`); every table names its split. For ``--split test`` (the
default) the simulator cells run on the ``sim-test`` scenes (road networks and seeds no tuning
sees) and the V2X-Sim row on ``v2xsim-test`` (scenes 27, 28, every pair); ``--split tune`` runs
``sim-tune`` and ``v2xsim-tune`` for tuning work. Each simulator scene is simulated once; each
cell draws its own detections from the same truth and keeps its first ``--pairs-per-cell``
ordered agent pairs (scenes are added until every cell has that many).

:func:`freealign.align` runs with its default configuration, class labels and scores passed,
changed only by ``--set key=value`` (fields of :class:`freealign.AlignConfig`, nested with dots:
``--set acceptance.min_margin=12``). Metrics of docs/design.md section 5
(:mod:`freealign.evaluation.metrics`): solvable = ``n_common >= 3``; recall = solvable pairs
accepted within 3 m of the truth over solvable pairs; false accepts = accepted pairs more than
3 m off (or not solvable) over all pairs; the translation error is the median over correct
accepts.

``--sweep key=v1,v2,...`` runs the whole benchmark once per value of one configuration key
(any key ``--set`` takes) and prints the observed false-accept rate per value and cell: a
calibration curve (stated level against observed rate) for a key that states a false-accept
level, drawn to ``results/trust_calibration.png``.

Usage::

    python benchmarks/trust.py [--split test|tune] [--cells NAME ...] [--pairs-per-cell N]
                               [--jobs J] [--set KEY=VALUE ...] [--sweep KEY=V1,V2,...]
                               [--data PATH] [--no-v2xsim] [--seen-twice SHARE:JITTER_M]
                               [--width-first SHARE] [--name NAME]

Writes ``results/trust_<split>.json`` and ``results/trust_<split>.md`` (``_own`` with
``--send-own-box``, ``_seen_twice`` with ``--seen-twice``, ``_width_first`` with
``--width-first``; ``--name``: under that name instead,
and a sweep's curve to ``results/<name>_calibration.png``).
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before numpy is imported (docs/design.md section 5)

import argparse
import ast
import collections
import dataclasses
import time
from collections.abc import Sequence
from multiprocessing import Pool
from pathlib import Path
from typing import Any

import numpy as np
from _common import (
    DEFAULT_DATA,
    RESULTS_DIR,
    draw_rates,
    fmt,
    fmt_percent,
    machine_info,
    machine_markdown,
    markdown_table,
    shown_path,
    write_results,
)
from tqdm import tqdm

from freealign import AlignConfig, align
from freealign.datasets.cases import PairCase
from freealign.evaluation.grid import GRID, GridCell, grid_cells
from freealign.evaluation.metrics import (
    CORRECT_TRANSLATION_M,
    PairOutcome,
    SpatialSummary,
    summarize_spatial,
)
from freealign.evaluation.planted import seen_twice, width_first
from freealign.evaluation.spatial import evaluate
from freealign.evaluation.splits import (
    SimScene,
    cell_cases,
    sim_scenes,
    simulate_truth,
    v2xsim_cases,
)

V2XSIM_ROW = "v2xsim"
"""The label of the V2X-Sim row among the cells."""
MAX_SCENES = 400
"""Simulator scenes at most (a cell that keeps no pairs would otherwise never fill)."""

# ---------------------------------------------------------------------------------------------
# configuration overrides


def parse_value(text: str) -> Any:
    """A Python literal (number, bool, None, tuple...) or else the text itself."""
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def with_override(obj: Any, key: str, value: Any) -> Any:
    """``obj`` (a dataclass) with the dotted field ``key`` set to ``value``.

    Raises:
        ValueError: an unknown field, or a value the configuration rejects.
    """
    head, _, rest = key.partition(".")
    names = {f.name for f in dataclasses.fields(obj)}
    if head not in names:
        raise ValueError(f"{key!r}: {type(obj).__name__} has no field {head!r}; expected one of "
                         f"{sorted(names)}")
    current = getattr(obj, head)
    if rest:
        if not dataclasses.is_dataclass(current):
            raise ValueError(f"{key!r}: {head!r} has no fields")
        value = with_override(current, rest, value)
    elif isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    try:
        return dataclasses.replace(obj, **{head: value})
    except TypeError as exc:
        raise ValueError(f"{key!r}: {exc}") from exc


def split_assignment(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise ValueError(f"expected KEY=VALUE, got {text!r}")
    return key.strip(), value.strip()


def split_pair(text: str) -> tuple[str, str]:
    """``"A:B"`` as ``("A", "B")``; ``ValueError`` otherwise."""
    parts = text.split(":")
    if len(parts) != 2:
        raise ValueError(f"expected SHARE:JITTER_M, got {text!r}")
    return parts[0], parts[1]


def config_from(sets: Sequence[str]) -> tuple[AlignConfig, dict[str, Any]]:
    """The default :class:`AlignConfig` with every ``KEY=VALUE`` of ``sets`` applied."""
    config, applied = AlignConfig(), {}
    for text in sets:
        key, value = split_assignment(text)
        applied[key] = parse_value(value)
        config = with_override(config, key, applied[key])
    return config, applied


# ---------------------------------------------------------------------------------------------
# cases


def grid_cases(split: str, cells: Sequence[GridCell], pairs_per_cell: int,
               send_own_box: bool = False
               ) -> tuple[dict[str, list[PairCase]], list[SimScene], float]:
    """The first ``pairs_per_cell`` cases of every cell on the scenes of ``split``, the scenes
    simulated, and the simulation time (s); ``send_own_box``: each vehicle sends its own box
    (:func:`freealign.evaluation.splits.cell_cases`)."""
    cases: dict[str, list[PairCase]] = {c.name: [] for c in cells}
    scenes: list[SimScene] = []
    sim_s = 0.0
    bar = tqdm(desc=f"{split} scenes", unit="scene")
    while any(len(v) < pairs_per_cell for v in cases.values()):
        if len(scenes) >= MAX_SCENES:
            short = {k: len(v) for k, v in cases.items() if len(v) < pairs_per_cell}
            raise RuntimeError(f"{MAX_SCENES} scenes did not fill the cells {short}")
        (scene,) = sim_scenes(split, 1, start=len(scenes))
        start = time.perf_counter()
        frames = simulate_truth(scene)
        sim_s += time.perf_counter() - start
        scenes.append(scene)
        for cell in cells:
            need = pairs_per_cell - len(cases[cell.name])
            if need > 0:
                cases[cell.name] += list(cell_cases(frames, cell, scene=scene,
                                                    send_own_box=send_own_box))[:need]
        bar.update(1)
        bar.set_postfix(fewest=min(len(v) for v in cases.values()))
    bar.close()
    return cases, scenes, sim_s


# ---------------------------------------------------------------------------------------------
# running

_CONFIG: AlignConfig | None = None


def _init(config: AlignConfig, warm_up: PairCase) -> None:
    global _CONFIG
    _CONFIG = config
    evaluate(align, [warm_up], progress=False, config=config)


def _run_one(case: PairCase) -> PairOutcome:
    return evaluate(align, [case], progress=False, config=_CONFIG)[0]


def run(cases: dict[str, list[PairCase]], config: AlignConfig, jobs: int, desc: str
        ) -> dict[str, list[PairOutcome]]:
    """Outcomes per cell (in case order), each call timed in its process; one untimed warm-up
    call per process."""
    flat = [(name, case) for name, group in cases.items() for case in group]
    bar = tqdm(total=len(flat), desc=desc, unit="pair", smoothing=0.05)
    if jobs == 1:
        _init(config, flat[0][1])
        outcomes = []
        for _, case in flat:
            outcomes.append(_run_one(case))
            bar.update(1)
    else:
        with Pool(jobs, initializer=_init, initargs=(config, flat[0][1])) as pool:
            outcomes = []
            for outcome in pool.imap(_run_one, [c for _, c in flat], chunksize=8):
                outcomes.append(outcome)
                bar.update(1)
    bar.close()
    out: dict[str, list[PairOutcome]] = {name: [] for name in cases}
    for (name, _), outcome in zip(flat, outcomes, strict=True):
        out[name].append(outcome)
    return out


# ---------------------------------------------------------------------------------------------
# report


def rejection_reasons(outcomes: Sequence[PairOutcome]) -> dict[str, int]:
    """Why solvable pairs were rejected: counts of the reason up to its first colon."""
    counts = collections.Counter(o.reason.split(":", 1)[0] for o in outcomes
                                 if o.solvable and not o.accepted)
    return dict(counts.most_common())


def cell_record(outcomes: Sequence[PairOutcome], cases: Sequence[PairCase]) -> dict:
    s = summarize_spatial(outcomes)
    return {
        "summary": dataclasses.asdict(s),
        "n_common_median": float(np.median([c.n_common for c in cases])),
        "align_time_s": float(sum(o.time_ms for o in outcomes) / 1e3),
        "rejection_reasons_solvable": rejection_reasons(outcomes),
        "false_accepts": [{"name": c.name, "n_common": o.n_common,
                           "translation_error_m": o.translation_error_m}
                          for o, c in zip(outcomes, cases, strict=True) if o.false_accept],
    }


def table_row(split: str, name: str, rec: dict) -> list[str]:
    s = SpatialSummary(**rec["summary"])
    reasons = ", ".join(f"{k} {v}" for k, v in list(rec["rejection_reasons_solvable"].items())[:3])
    return [split, name, s.n_pairs, s.n_solvable, fmt(rec["n_common_median"], 0),
            fmt_percent(s.recall), f"{s.n_false_accepts} ({fmt_percent(s.false_accept_rate, 2)})",
            sum(f["translation_error_m"] > CORRECT_TRANSLATION_M for f in rec["false_accepts"]),
            fmt(s.translation_error_m_median, 3), fmt(s.time_ms_median, 1),
            fmt(rec["align_time_s"], 1), reasons or "–"]


HEADER = ["split", "cell", "pairs", "solvable", "median n_common", "recall of solvable",
          "false accepts / all pairs", "of which > 3 m wrong", "median transl. err. m (correct)", "ms median",
          "align s", "rejected solvable: top reasons"]


def worst(records: dict[str, dict]) -> dict:
    """The cells of lowest recall and of highest false-accept rate (None: no solvable pair /
    no false accept anywhere)."""
    def key(name: str, field: str) -> float:
        x = records[name]["summary"][field]
        return float("nan") if x is None else x

    names = [n for n in records if np.isfinite(key(n, "recall"))]
    low = min(names, key=lambda n: key(n, "recall")) if names else None
    high = max(records, key=lambda n: key(n, "false_accept_rate"))
    if not records[high]["summary"]["n_false_accepts"]:
        high = None
    return {"lowest_recall": low, "highest_false_accept_rate": high}


def calibration_plot(key: str, values: list[Any], rates: dict[str, list[float]],
                     n_pairs: dict[str, int], path: Path) -> None:
    """Observed false-accept rate against the swept value, one line per cell."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
    xs = np.array(values, dtype=float) if numeric else np.arange(len(values), dtype=float)
    fig, ax = plt.subplots(figsize=(7.5, 5.5))
    stated_levels = numeric and all(0.0 < v <= 1.0 for v in values)
    draw_rates(ax, xs, rates, 0.5 / max(n_pairs.values()), highlight=V2XSIM_ROW,
               stated=stated_levels)
    if not numeric:
        ax.set_xticks(xs, [str(v) for v in values])
    ax.set_xlabel(f"{key} (stated)" if stated_levels else key)
    ax.set_ylabel("observed false accepts / all pairs (0 drawn at the dotted floor)")
    ax.set_title(f"Calibration: {key}")
    ax.legend(fontsize=6, ncol=2, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--split", choices=("test", "tune"), default="test",
                        help="the simulator and V2X-Sim split to run (default: test)")
    parser.add_argument("--cells", nargs="+", default=None, metavar="NAME",
                        help=f"grid cells to run (default: all {len(GRID)})")
    parser.add_argument("--pairs-per-cell", type=int, default=500,
                        help="ordered agent pairs per simulator cell (default: 500)")
    parser.add_argument("--jobs", type=int, default=1,
                        help="worker processes over pairs (default: 1; more makes the times "
                             "worse on a small machine)")
    parser.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                        help="an AlignConfig field, nested with dots (repeatable)")
    parser.add_argument("--sweep", default=None, metavar="KEY=V1,V2,...",
                        help="run once per value of one AlignConfig key; prints the observed "
                             "false-accept rate per value and cell and draws "
                             "results/trust_calibration.png")
    parser.add_argument("--data", type=Path,
                        default=Path(os.environ.get("FREEALIGN_DATA", DEFAULT_DATA)),
                        help="the V2X-Sim folder (default: $FREEALIGN_DATA, else "
                             f"{DEFAULT_DATA})")
    parser.add_argument("--no-v2xsim", action="store_true", help="leave out the V2X-Sim row")
    parser.add_argument("--send-own-box", action="store_true",
                        help="each simulated vehicle sends its own box with its detections "
                             "(freealign.with_own_box; V2X-Sim's detector reports them already)")
    parser.add_argument("--seen-twice", default=None, metavar="SHARE:JITTER_M",
                        help="a detector that reports objects twice: every case gets a copy "
                             "of each box with probability SHARE, JITTER_M (m) off "
                             "(freealign.evaluation.planted.seen_twice, seeded by the case)")
    parser.add_argument("--width-first", type=float, default=None, metavar="SHARE",
                        help="a collaborator whose detector gives boxes width first: each of "
                             "its boxes with probability SHARE has l and w swapped, the yaw a "
                             "quarter turn on (freealign.evaluation.planted.width_first)")
    parser.add_argument("--name", default=None,
                        help="results file name (default: trust_<split>, _own with --send-own-box)")
    args = parser.parse_args(argv)
    if args.pairs_per_cell < 1 or args.jobs < 1:
        parser.error("--pairs-per-cell and --jobs must be >= 1")
    try:
        config, applied = config_from(args.sets)
        cells = grid_cells(args.cells)
        sweep_key, sweep_values = None, []
        if args.sweep is not None:
            sweep_key, text = split_assignment(args.sweep)
            sweep_values = [parse_value(v.strip()) for v in text.split(",") if v.strip()]
            if not sweep_values:
                raise ValueError(f"--sweep: no values in {args.sweep!r}")
            sweep_configs = [with_override(config, sweep_key, v) for v in sweep_values]
        twice = None if args.seen_twice is None else tuple(
            float(v) for v in split_pair(args.seen_twice))
        if args.width_first is not None and not 0.0 <= args.width_first <= 1.0:
            raise ValueError(f"--width-first: expected a share in [0, 1], got {args.width_first}")
        if twice is not None and not (0.0 <= twice[0] <= 1.0 and twice[1] >= 0.0):
            raise ValueError(f"--seen-twice: expected a share in [0, 1] and a jitter >= 0 m, "
                             f"got {args.seen_twice!r}")
    except ValueError as exc:
        parser.error(str(exc))
    sim_split, v2x_split = f"sim-{args.split}", f"v2xsim-{args.split}"
    info = machine_info()

    cases, scenes, sim_s = grid_cases(sim_split, cells, args.pairs_per_cell, args.send_own_box)
    if not args.no_v2xsim:
        try:
            cases[V2XSIM_ROW] = list(tqdm(v2xsim_cases(v2x_split, args.data),
                                          desc=f"loading {v2x_split}", unit="pair"))
        except ValueError as exc:
            parser.error(str(exc))
    if twice is not None:
        cases = {name: [seen_twice(c, *twice, k) for k, c in enumerate(group)]
                 for name, group in cases.items()}
    if args.width_first is not None:
        cases = {name: [width_first(c, args.width_first, k) for k, c in enumerate(group)]
                 for name, group in cases.items()}
    split_of = {name: (v2x_split if name == V2XSIM_ROW else sim_split) for name in cases}

    outcomes = run(cases, config, args.jobs, "align")
    records = {name: cell_record(outcomes[name], cases[name]) for name in cases}
    grid_records = {k: v for k, v in records.items() if k != V2XSIM_ROW}
    worst_cells = worst(grid_records)

    calibration = None
    if sweep_key is not None:
        calibration = {"key": sweep_key, "values": sweep_values, "cells": {}}
        per_value = [run(cases, c, args.jobs, f"sweep {sweep_key}={v}")
                     for c, v in zip(sweep_configs, sweep_values, strict=True)]
        for name in cases:
            sums = [summarize_spatial(pv[name]) for pv in per_value]
            calibration["cells"][name] = {
                "n_pairs": len(cases[name]),
                "n_false_accepts": [s.n_false_accepts for s in sums],
                "false_accept_rate": [s.false_accept_rate for s in sums],
                "recall": [s.recall for s in sums],
            }

    md = [f"# Trust on the {args.split} split: single-frame align, sensor grid and V2X-Sim\n",
          machine_markdown(info),
          f"\nSplits: simulator `{sim_split}` ({len(scenes)} scenes: "
          + ", ".join(f"{s.network}/{s.seed}" for s in scenes)
          + f"; simulated in {sim_s:.0f} s), "
          + ("V2X-Sim not run" if args.no_v2xsim
             else f"V2X-Sim `{v2x_split}` (`{shown_path(args.data)}`, every pair)")
          + ". `freealign.align` defaults, labels and scores passed"
          + ("; each simulated vehicle sends its own box (`--send-own-box`)" if args.send_own_box
             else "")
          + (f"; a copy of each box with probability {twice[0]:g}, {twice[1]:g} m off, on "
             "both sides (`--seen-twice`)" if twice is not None else "")
          + (f"; each collaborator box with probability {args.width_first:g} given width "
             "first (`--width-first`)" if args.width_first is not None else "")
          + (f", overrides {applied}" if applied else "")
          + f"; --jobs {args.jobs}. Solvable: n_common >= 3. Recall: solvable pairs accepted "
          "within 3 m / solvable. False accepts: accepted more than 3 m off (or unsolvable) / "
          "all pairs. Translation error: median over correct accepts. ms: per call; align s: "
          "all calls of the cell.\n\n",
          markdown_table(HEADER, [table_row(split_of[n], n, records[n]) for n in records])]
    low, high = worst_cells["lowest_recall"], worst_cells["highest_false_accept_rate"]
    md.append(f"\nWorst cell of `{sim_split}`: lowest recall "
              + (f"**{low}** ({fmt_percent(grid_records[low]['summary']['recall'])})"
                 if low is not None else "none (no solvable pairs)")
              + "; highest false-accept rate "
              + (f"**{high}** ({grid_records[high]['summary']['n_false_accepts']}, "
                 f"{fmt_percent(grid_records[high]['summary']['false_accept_rate'], 2)})"
                 if high is not None else "none (no cell has a false accept)") + ".\n")
    md.append("\nCells (changes from the base detector, `freealign.evaluation.grid`):\n\n")
    md.append(markdown_table(["cell", "changes", "agent pairs"],
                             [[c.name, ", ".join(f"{k}={v}" for k, v in c.changes.items()) or
                               "–", c.agents] for c in cells]))
    if calibration is not None:
        header = ["split", "cell", "pairs"] + [f"{sweep_key}={v}" for v in sweep_values]
        rows = [[split_of[n], n, c["n_pairs"]]
                + [f"{k} ({fmt_percent(r, 2)}), recall {fmt_percent(q)}"
                   for k, r, q in zip(c["n_false_accepts"], c["false_accept_rate"], c["recall"],
                                      strict=True)]
                for n, c in calibration["cells"].items()]
        md += [f"\nCalibration: observed false accepts / all pairs per value of `{sweep_key}`\n\n",
               markdown_table(header, rows)]
        # the default runs share one curve (the noise ladder's); a named run draws its own
        png = RESULTS_DIR / (f"{args.name}_calibration.png" if args.name
                             else "trust_calibration.png")
        RESULTS_DIR.mkdir(parents=True, exist_ok=True)
        calibration_plot(sweep_key, sweep_values,
                         {n: c["false_accept_rate"] for n, c in calibration["cells"].items()},
                         {n: c["n_pairs"] for n, c in calibration["cells"].items()}, png)
        md.append(f"\n![calibration]({png.name})\n")
    data = {
        "machine": info,
        "settings": {"split": args.split, "sim_split": sim_split,
                     "v2xsim_split": None if args.no_v2xsim else v2x_split,
                     "data": None if args.no_v2xsim else shown_path(args.data),
                     "pairs_per_cell": args.pairs_per_cell, "jobs": args.jobs,
                     "config_overrides": applied, "send_own_box": args.send_own_box,
                     "seen_twice": None if twice is None else {"share": twice[0],
                                                               "jitter_m": twice[1]},
                     "width_first": args.width_first,
                     "scenes": [dataclasses.asdict(s) for s in scenes],
                     "simulation_time_s": sim_s},
        "cells": {c.name: {"changes": c.changes, "agents": c.agents} for c in cells},
        "results": {n: {"split": split_of[n], **r} for n, r in records.items()},
        "worst": worst_cells,
        "calibration": calibration,
    }
    name = args.name or (f"trust_{args.split}" + ("_own" if args.send_own_box else "")
                         + ("_seen_twice" if twice is not None else "")
                         + ("_width_first" if args.width_first is not None else ""))
    write_results(name, data, "".join(md))


if __name__ == "__main__":
    main()
