"""Calibration: the decoy test's stated level against the rate observed on pairs that share nothing.

The decoy test (:mod:`freealign.acceptance`) states a level: a pair whose two views share no
object passes it with probability at most ``decoy_level``. This script checks the statement
on the named split. For every simulator grid cell and for V2X-Sim it builds *null pairs*: the
ego view of one pair against the collaborator view of a pair from another scene (so that no
object can be common, whatever the street layout), and for each it computes the decoy test's
p-value (:func:`freealign.acceptance.decoy_p_value`) with the other acceptance tests set
aside: the search and its evidence as ``align`` computes them, the decoy searched on every
pair, the smallest p-value over the searches ``align`` makes (noise and miss-rate levels).
The observed rate at a stated level ``a`` is the share of null pairs with ``p <= a``; a
calibrated test has observed <= stated. A second table gives the whole acceptance test at
each stated level: the share of null pairs ``align`` accepts with ``decoy_level = a`` and
every other test at its default (any accept of a null pair is a false accept).

Usage::

    python benchmarks/calibration.py [--split test|tune] [--pairs-per-cell N] [--cells NAME ...]
                                     [--v2xsim-pairs N] [--levels A1 A2 ...] [--data PATH]
                                     [--no-v2xsim] [--set KEY=VALUE ...] [--name NAME]

``--set`` changes an :class:`freealign.AlignConfig` field as in ``trust.py``. Writes
``results/calibration_<split>.json``, ``.md`` and ``.png`` (``--name``: under that name).
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before numpy is imported (docs/design.md section 5)

import argparse
import dataclasses
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from _common import (
    DEFAULT_DATA,
    RESULTS_DIR,
    draw_rates,
    fmt_percent,
    machine_info,
    machine_markdown,
    markdown_table,
    shown_path,
    upper_95,
    write_results,
)
from tqdm import tqdm
from trust import V2XSIM_ROW, config_from, grid_cases

from freealign import AlignConfig
from freealign.acceptance import decoy_p_value
from freealign.datasets.cases import PairCase
from freealign.evaluation.grid import GRID, grid_cells
from freealign.evaluation.splits import v2xsim_cases
from freealign.graph import build_graph
from freealign.reasons import ReasonCode

ALIGN = sys.modules["freealign.align"]  # the module (``freealign.align`` is also the function)
LEVELS = (0.4, 0.25, 0.2, 0.15, 0.1, 0.03, 0.01, 0.003, 0.001)
"""Stated levels of the table and the curve (0.15: the default decoy level)."""


def scene_of(case: PairCase) -> str:
    """The scene of a case: its name up to `` frame `` (``"scene 3"`` for V2X-Sim,
    ``"base grid seed 1000 scene 0"`` for a simulator cell)."""
    return case.name.split(" frame ")[0]


def null_pairs(cases: Sequence[PairCase], n: int) -> list[tuple[PairCase, PairCase]]:
    """Up to ``n`` (ego source, collaborator source) pairs from different scenes: case k's ego
    view against the collaborator view of the first later case (cyclically) of another scene."""
    out: list[tuple[PairCase, PairCase]] = []
    m = len(cases)
    if m == 0:
        return out
    shift = max(m // 2, 1)
    for k in range(m):
        for d in range(m):
            other = cases[(k + shift + d) % m]
            if scene_of(other) != scene_of(cases[k]):
                out.append((cases[k], other))
                break
        if len(out) >= n:
            break
    return out


@dataclass(frozen=True)
class NullRecord:
    """One null pair's verdicts at every search ``align`` makes (its noise levels, each
    followed by its miss-rate level where ``align`` would search one; in its order)."""

    p_values: tuple[float, ...]
    """The decoy test's p-value per search (1 where the search finds fewer than
    ``min_matches`` matches)."""
    others_pass: tuple[bool, ...]
    """Whether every other acceptance test passes per search."""
    shares: tuple[float, ...]
    """The share of the stated level each search's decoy test runs at (1; a step of the noise
    ladder runs at ``AlignConfig.noise_step_decoy_share``, a miss-rate level at
    ``AlignConfig.miss_rate_decoy_share`` of its level's)."""
    default_accepted: bool
    """Whether the default ``align`` accepts the pair (a cross-check of :meth:`accepted`)."""

    def decoy_passes(self, level: float) -> bool:
        """The decoy test alone at ``level``, at any of the searches."""
        return any(p <= level * share for p, share in zip(self.p_values, self.shares,
                                                          strict=True))

    def accepted(self, level: float) -> bool:
        """The whole test with ``decoy_level=level``: ``align`` accepts at the first search
        whose tests all pass."""
        return any(ok and p <= level * share for ok, p, share in zip(
            self.others_pass, self.p_values, self.shares, strict=True))


def null_record(ego: PairCase, collab: PairCase, config: AlignConfig) -> NullRecord:
    """The verdicts of one null pair (:class:`NullRecord`)."""
    ga = build_graph(ego.ego_boxes, scores=ego.ego_scores,
                     labels=ego.ego_labels).distinct(config.duplicate_fraction)
    gb = build_graph(collab.collab_boxes, scores=collab.collab_scores,
                     labels=collab.collab_labels).distinct(config.duplicate_fraction)
    accepted = ALIGN.align_graphs(ga, gb, config).success  # align() on the graphs built above
    p_values, others, shares = [], [], []

    def verdicts(level: AlignConfig, share: float = 1.0) -> ALIGN.AlignResult:
        # one search align makes, with the decoy test set aside
        plain = dataclasses.replace(level, max_centre_noise_m=None, calibrate_heading=False,
                                    max_miss_rate=None,
                                    acceptance=dataclasses.replace(level.acceptance,
                                                                   decoy_level=None))
        result = ALIGN.align_graphs(ga, gb, plain)
        others.append(bool(result.success))
        shares.append(share)
        if result.evidence is None or result.evidence.n_matches < level.acceptance.min_matches:
            p_values.append(1.0)
            return result
        best, scale = ALIGN.decoy_evidence(ga, gb, level)
        evidence = dataclasses.replace(result.evidence, decoy_log_likelihood_ratio=best,
                                       decoy_scale_nats=scale)
        p_values.append(decoy_p_value(evidence, level.acceptance))
        return result

    first = None
    full = config.acceptance.decoy_level

    def share(level: AlignConfig) -> float:
        # the share of the stated level a search's decoy test runs at: a step of the noise
        # ladder and a miss-rate level run at a share of the configuration's
        return 1.0 if full is None else level.acceptance.decoy_level / full

    for level in config.levels():
        result = verdicts(level, share(level))
        first = result if first is None else first
        # as align_graphs does: a miss-rate level after a rejection by a comparative test
        # (with the decoy set aside, a pass here is "ok" or "like_decoy" there)
        if result.success or result.reason_code == ReasonCode.AMBIGUOUS:
            missing = level.at_miss_rate(first.miss_rate_estimate)
            if missing is not None:
                verdicts(missing, share(missing))
    return NullRecord(tuple(p_values), tuple(others), tuple(shares), accepted)


def calibration_plot(levels: Sequence[float], observed: dict[str, tuple[list, list]],
                     n_pairs: dict[str, int], path: Path, split: str,
                     pooled: tuple[list, list, int] | None = None) -> None:
    """Observed rate against stated level, one line per cell (and ``pooled``: the grid's two
    rates and its number of null pairs, thick), log-log with the diagonal: the decoy test alone
    (left) and the whole test (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(13, 5.5), sharey=True)
    floor = 0.5 / max(*n_pairs.values(), pooled[2] if pooled is not None else 1)
    xs = np.asarray(levels, dtype=float)
    titles = ("the decoy test alone", "the whole acceptance test")
    for panel, (ax, title) in enumerate(zip(axes, titles, strict=True)):
        rates = {name: r[panel] for name, r in observed.items()}
        draw_rates(ax, levels, rates, floor, highlight=V2XSIM_ROW, stated=True)
        if pooled is not None:
            ax.plot(xs, np.maximum(np.asarray(pooled[panel], dtype=float), floor),
                    color="crimson", lw=2.6, marker="s", ms=4, zorder=4,
                    label="grid, all cells pooled")
        ax.set_xlabel("stated level (decoy_level)")
        ax.set_title(f"{title}, {split} split")
    axes[0].set_ylabel("observed share of null pairs passing (0 drawn at the dotted floor)")
    handles, labels = axes[1].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=7, loc="center left", bbox_to_anchor=(0.80, 0.5))
    fig.tight_layout(rect=(0.0, 0.0, 0.80, 1.0))
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--split", choices=("test", "tune"), default="test",
                        help="the simulator and V2X-Sim split (default: test)")
    parser.add_argument("--cells", nargs="+", default=None, metavar="NAME",
                        help=f"grid cells (default: all {len(GRID)})")
    parser.add_argument("--pairs-per-cell", type=int, default=300,
                        help="null pairs per grid cell (default: 300)")
    parser.add_argument("--v2xsim-pairs", type=int, default=1000,
                        help="null pairs for V2X-Sim (default: 1000)")
    parser.add_argument("--levels", type=float, nargs="+", default=list(LEVELS),
                        help="stated levels of the table and the curve")
    parser.add_argument("--data", type=Path,
                        default=Path(os.environ.get("FREEALIGN_DATA", DEFAULT_DATA)),
                        help=f"the V2X-Sim folder (default: $FREEALIGN_DATA, else {DEFAULT_DATA})")
    parser.add_argument("--no-v2xsim", action="store_true", help="leave out the V2X-Sim row")
    parser.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                        help="an AlignConfig field, nested with dots (repeatable)")
    parser.add_argument("--send-own-box", action="store_true",
                        help="each simulated vehicle sends its own box with its detections "
                             "(freealign.with_own_box), as in trust.py")
    parser.add_argument("--name", default=None,
                        help="results file name (default: calibration_<split>, _own with "
                             "--send-own-box)")
    args = parser.parse_args(argv)
    if args.pairs_per_cell < 1:
        parser.error("--pairs-per-cell must be >= 1")
    if any(not 0.0 < a < 0.5 for a in args.levels):
        parser.error("--levels: every level must lie in (0, 0.5)")
    try:
        cells = grid_cells(args.cells)
        config, applied = config_from(args.sets)
    except ValueError as exc:
        parser.error(str(exc))
    levels = sorted(args.levels, reverse=True)
    default_level = config.acceptance.decoy_level
    sim_split, v2x_split = f"sim-{args.split}", f"v2xsim-{args.split}"
    info = machine_info()

    # twice the pairs: enough scenes that every ego view has a collaborator view of another
    sources, scenes, _ = grid_cases(sim_split, cells, 2 * args.pairs_per_cell, args.send_own_box)
    if not args.no_v2xsim:
        try:
            sources[V2XSIM_ROW] = list(v2xsim_cases(v2x_split, args.data))
        except ValueError as exc:
            parser.error(str(exc))
    split_of = {n: (v2x_split if n == V2XSIM_ROW else sim_split) for n in sources}
    results: dict[str, dict] = {}
    for name, cases in sources.items():
        pairs = null_pairs(cases, args.v2xsim_pairs if name == V2XSIM_ROW
                           else args.pairs_per_cell)
        records = [null_record(ego, collab, config)
                   for ego, collab in tqdm(pairs, desc=name, unit="pair", mininterval=5)]
        n = len(records)
        decoy = [sum(r.decoy_passes(a) for r in records) for a in levels]
        whole = [sum(r.accepted(a) for r in records) for a in levels]
        results[name] = {
            "split": split_of[name], "n_null_pairs": n,
            "n_passing": decoy, "observed": [k / n if n else math.nan for k in decoy],
            "n_accepted": whole, "accepted": [k / n if n else math.nan for k in whole],
            "default_align_accepts": sum(r.default_accepted for r in records),
            "default_mismatches": sum(r.default_accepted != r.accepted(default_level)
                                      for r in records)}

    grid = [r for n, r in results.items() if n != V2XSIM_ROW]
    n_grid = sum(r["n_null_pairs"] for r in grid)
    pooled: dict = {"split": sim_split, "n_null_pairs": n_grid}
    for key, rate in (("n_passing", "observed"), ("n_accepted", "accepted")):
        counts = [sum(r[key][k] for r in grid) for k in range(len(levels))]
        pooled[key] = counts
        pooled[rate] = [k / n_grid if n_grid else math.nan for k in counts]
        pooled[f"{rate}_upper_95"] = [upper_95(k, n_grid) for k in counts]
    pooled["default_align_accepts"] = sum(r["default_align_accepts"] for r in grid)
    pooled["default_mismatches"] = sum(r["default_mismatches"] for r in grid)

    def over(rec: dict, rate: str) -> float:
        return max((o / a for o, a in zip(rec[rate], levels, strict=True) if math.isfinite(o)),
                   default=0.0)

    def table(key: str, rate: str) -> str:
        header = ["split", "cell", "null pairs"] + [f"stated {a:g}" for a in levels]
        rows = [[r["split"], n, r["n_null_pairs"]]
                + [f"{k} ({fmt_percent(o, 2)})" for k, o in zip(r[key], r[rate], strict=True)]
                for n, r in results.items()]
        rows.append([sim_split, "**all cells pooled**", n_grid]
                    + [f"{k} ({fmt_percent(o, 2)}; <= {fmt_percent(u, 2)})"
                       for k, o, u in zip(pooled[key], pooled[rate], pooled[f"{rate}_upper_95"],
                                          strict=True)])
        return markdown_table(header, rows)

    worst = {rate: max(results, key=lambda n, rate=rate: over(results[n], rate))
             for rate in ("observed", "accepted")}
    where = ("V2X-Sim not run" if args.no_v2xsim
             else f"V2X-Sim `{v2x_split}` (`{shown_path(args.data)}`)")
    mismatches = sum(r["default_mismatches"] for r in results.values())
    md = [f"# Decoy-test calibration on the {args.split} split\n", machine_markdown(info),
          (f"\nNull pairs: the ego view of one pair against the collaborator view of a pair of "
          f"another scene, {args.pairs_per_cell} per cell at most; simulator `{sim_split}` "
          f"({len(scenes)} scenes), {where}. Labels and scores passed"
          + (f"; `AlignConfig` overrides {applied}" if applied else "")
          + ("; each simulated vehicle sends its own box (`--send-own-box`)" if args.send_own_box
             else "")
          + ". Each entry: null pairs "
          "that pass (share in brackets); calibrated means at most the stated level. Pooled "
          "rows: `<=` is the one-sided 95 % upper bound (Clopper-Pearson) on the rate.\n"),
          ("\n## The decoy test alone\n\nThe smallest decoy p-value over `align`'s noise "
          "levels at most the stated level.\n\n"), table("n_passing", "observed"),
          (f"\nWorst cell: **{worst['observed']}** "
          f"({over(results[worst['observed']], 'observed'):.2f}x the stated level at its worst "
          "level).\n"),
          ("\n## The whole acceptance test\n\n`align` with `decoy_level` = the stated level "
          "and every other test at its default: accepted at some level. (Cross-check: "
          f"at the default {default_level:g} this differs from the default `align` on "
          f"{mismatches} null pairs.)\n\n"), table("n_accepted", "accepted"),
          (f"\nWorst cell: **{worst['accepted']}** "
          f"({over(results[worst['accepted']], 'accepted'):.2f}x the stated level at its worst "
          "level).\n")]
    name = args.name or f"calibration_{args.split}" + ("_own" if args.send_own_box else "")
    png = RESULTS_DIR / f"{name}.png"
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    calibration_plot(levels, {n: (r["observed"], r["accepted"]) for n, r in results.items()},
                     {n: r["n_null_pairs"] for n, r in results.items()}, png, args.split,
                     pooled=(pooled["observed"], pooled["accepted"], n_grid))
    md.append(f"\n![calibration]({png.name})\n")
    data = {"machine": info,
            "settings": {"split": args.split, "pairs_per_cell": args.pairs_per_cell,
                         "levels": levels, "config_overrides": applied,
                         "send_own_box": args.send_own_box,
                         "data": None if args.no_v2xsim else shown_path(args.data),
                         "scenes": [dataclasses.asdict(s) for s in scenes]},
            "results": results, "pooled_grid": pooled, "worst": worst}
    write_results(name, data, "".join(md))


if __name__ == "__main__":
    main()
