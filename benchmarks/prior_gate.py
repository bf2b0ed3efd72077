"""GNSS integration: what a reported pose buys (prior-gated search) and what a spoofed one costs.

Three settings of ``freealign.align`` on the same pairs, timed side by side (calls interleaved):

* ``full``: no prior (the default search);
* ``gated``: ``AlignConfig(prior_gate_m=G)`` with the reported pose as ``prior`` (the gated
  search, the full search as fallback when the gated one accepts nothing);
* ``gated, no fallback``: the same with ``prior_fallback=False``.

Reported poses: the true ``T_ego_from_collab`` composed with CoAlign-style GNSS noise on each
agent (``N(0, 0.2 m)`` per axis and ``N(0, 0.2 deg)`` yaw, so about 0.28 m / 0.28 deg relative),
or spoofed: shifted 20-80 m in a random direction and rotated by up to 180 deg. Inputs: the
V2X-Sim pairs (every ``--stride``-th) and synthetic pairs of ``--sizes`` boxes per agent (as in
``speed.py``). Reported per setting: recall, false accepts (docs/design.md section 5), median / p95
ms, and the median per-pair speed-up over ``full``.

    python benchmarks/prior_gate.py --stride 4 --sizes 40 80 160
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before numpy is imported (docs/design.md section 5)

import argparse
import time
from pathlib import Path

import numpy as np
from _common import (
    DEFAULT_DATA,
    machine_info,
    machine_markdown,
    markdown_table,
    shown_path,
    write_results,
)
from speed import pair_for
from tqdm import tqdm

from freealign import AlignConfig, align
from freealign.datasets.cases import PairCase, count_common, v2xsim_cases
from freealign.geometry import pose_error, se2_matrix

GNSS_POS_STD_M = 0.2
GNSS_ROT_STD_DEG = 0.2
SPOOF_M = (20.0, 80.0)


def reported_pose(T_true: np.ndarray, rng: np.random.Generator, spoofed: bool) -> np.ndarray:
    """GNSS noise on both agents (relative: sqrt(2) of one), or a spoofed pose."""
    rel = np.sqrt(2.0)
    noise = se2_matrix(*(rng.normal(0.0, GNSS_POS_STD_M * rel, 2)),
                       np.radians(rng.normal(0.0, GNSS_ROT_STD_DEG * rel)))
    T = T_true @ noise
    if spoofed:
        angle = rng.uniform(-np.pi, np.pi)
        shift = rng.uniform(*SPOOF_M) * np.array([np.cos(angle), np.sin(angle)])
        T = se2_matrix(shift[0], shift[1], rng.uniform(-np.pi, np.pi)) @ T
    return T


def synthetic_cases(sizes: list[int], n_pairs: int) -> list[PairCase]:
    cases = []
    for n in sizes:
        for i in range(n_pairs):
            p = pair_for(n, i)
            ones = np.ones(n)
            zeros = np.zeros(n, dtype=np.int64)
            cases.append(PairCase(p.ego_boxes, p.collab_boxes, zeros, zeros, ones, ones,
                                  p.T_ego_from_collab,
                                  count_common(p.ego_boxes[:, :2], p.collab_boxes[:, :2],
                                               p.T_ego_from_collab), f"synthetic n={n} #{i}"))
    return cases


def run(cases: list[PairCase], gate_m: float, seed: int, spoofed: bool) -> list[dict]:
    settings = {
        "full": (AlignConfig(), False),
        "gated": (AlignConfig(prior_gate_m=gate_m), True),
        "gated, no fallback": (AlignConfig(prior_gate_m=gate_m, prior_fallback=False), True),
    }
    rng = np.random.default_rng(seed)
    rows = []
    for i, case in enumerate(tqdm(cases, desc="spoofed" if spoofed else "gnss", unit="pair")):
        prior = reported_pose(case.T_true, rng, spoofed)
        order = list(settings) if i % 2 == 0 else list(settings)[::-1]
        row = {"case": case.name, "n_common": case.n_common, "n": len(case.ego_boxes)}
        for name in order:
            cfg, with_prior = settings[name]
            start = time.perf_counter()
            res = align(case.ego_boxes, case.collab_boxes, ego_labels=case.ego_labels,
                        collab_labels=case.collab_labels, config=cfg,
                        prior=prior if with_prior else None)
            ms = (time.perf_counter() - start) * 1e3
            err = pose_error(res.transform, case.T_true)[0] if res.success else float("inf")
            row[name] = {"ms": ms, "accepted": res.success, "error_m": err,
                         "gated": res.prior_gated}
        rows.append(row)
    return rows


def table(rows: list[dict]) -> str:
    names = ["full", "gated", "gated, no fallback"]
    solvable = [r for r in rows if r["n_common"] >= 3]
    out = []
    for name in names:
        correct = sum(r[name]["accepted"] and r[name]["error_m"] <= 3.0 for r in solvable)
        fa = sum(r[name]["accepted"] and not (r[name]["error_m"] <= 3.0 and r["n_common"] >= 3)
                 for r in rows)
        wrong = sum(r[name]["accepted"] and r[name]["error_m"] > 3.0 for r in rows)
        ms = [r[name]["ms"] for r in rows]
        speedup = [r["full"]["ms"] / r[name]["ms"] for r in rows]
        out.append([name, f"{100.0 * correct / max(1, len(solvable)):.1f} %",
                    f"{fa} ({100.0 * fa / max(1, len(rows)):.2f} %)", str(wrong),
                    f"{np.median(ms):.2f} / {np.percentile(ms, 95):.2f}",
                    f"{np.median(speedup):.2f}x"])
    return markdown_table(["setting", "recall", "false accepts", "poses > 3 m wrong",
                           "ms median / p95", "speed-up vs full (median per pair)"], out)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA,
                        help=f"V2X-Sim jsonl folder (default {shown_path(DEFAULT_DATA)})")
    parser.add_argument("--stride", type=int, default=4, help="every n-th V2X-Sim pair")
    parser.add_argument("--sizes", type=int, nargs="*", default=[40, 80, 160],
                        help="synthetic pair sizes (boxes per agent)")
    parser.add_argument("--pairs", type=int, default=20, help="synthetic pairs per size")
    parser.add_argument("--gate", type=float, default=3.0, help="prior_gate_m (m)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    sources: dict[str, list[PairCase]] = {}
    if args.data.exists():
        sources["V2X-Sim"] = list(v2xsim_cases(args.data))[::args.stride]
    for n in args.sizes:
        sources[f"synthetic n={n}"] = synthetic_cases([n], args.pairs)
    results: dict[str, dict[str, list[dict]]] = {}
    text = ""
    for source, cases in sources.items():
        results[source] = {}
        for spoofed in (False, True):
            kind = "spoofed prior (20-80 m, any rotation)" if spoofed else "GNSS-noise prior"
            rows = run(cases, args.gate, args.seed, spoofed)
            results[source][kind] = rows
            text += f"\n## {source}: {kind}, {len(rows)} pairs\n\n{table(rows)}"
    info = machine_info()
    header = (f"# Prior-gated search (GNSS) and spoofed priors\n{machine_markdown(info)}\n"
              f"Gate {args.gate} m; GNSS noise {GNSS_POS_STD_M} m / {GNSS_ROT_STD_DEG} deg per "
              f"agent; V2X-Sim every {args.stride}. pair of `{shown_path(args.data)}`; "
              f"{args.pairs} synthetic pairs per size.\n")
    write_results("prior_gate", {"machine": info, "settings": {
        k: shown_path(v) if isinstance(v, Path) else str(v) for k, v in vars(args).items()},
                                 "results": results}, header + text)


if __name__ == "__main__":
    main()
