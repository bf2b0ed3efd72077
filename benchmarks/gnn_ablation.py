"""The paper's ablation: anchor-based search on/off x GNN edge features on/off.

Four configurations of :func:`freealign.align` align the same ordered agent pairs, one after
the other on each pair (so the machine's load hits all alike):

* anchors on: the default MASS (``max_anchors=4``); anchors off: the single-anchor search
  (``MassConfig(max_anchors=1)``: the subgraph grows with every pair consistent with the first
  anchor alone, then the consistency pass);
* GNN on: ``MassConfig(feature_test=freealign.gnn.load_pretrained())``, the shipped EdgeGAT
  weights and their calibrated threshold; GNN off: distances and headings only.

Data: the ``opv2v`` and ``dair`` simulator presets on seeds never used in training (training
used seeds 0-2, validation 100-102), at several detection-noise levels (the presets' centre
noise of vehicles and roadside units multiplied by each ``--noise`` factor, the aligner's
``centre_noise_m`` scaled alike, 0.1 m x factor, for all four configurations); and the
V2X-Sim scenes of ``shared/data`` held out from training and calibration
(``freealign.evaluation.splits.V2XSIM_TEST_SCENES``). Metrics of docs/design.md section 5. Also measured:
the GNN's inference time per graph and ``align()``'s time with it on and off on the synthetic
pairs of ``benchmarks/speed.py``.

Usage::

    python benchmarks/gnn_ablation.py [--data PATH] [--opv2v-frames N] [--dair-frames N]
        [--noise 1 2 3] [--stride S] [--seed SEED] [--weights PATH]

Writes ``benchmarks/results/gnn_ablation.{json,md,png}`` with the machine record.
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before numpy is imported (docs/design.md section 5)

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
from _common import (
    DEFAULT_DATA,
    RESULTS_DIR,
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

from freealign.align import AlignConfig, align
from freealign.datasets.cases import PairCase, frame_cases
from freealign.evaluation.metrics import PairOutcome, summarize_spatial
from freealign.evaluation.splits import V2XSIM_TEST_SCENES
from freealign.geometry import pose_error
from freealign.gnn import load_pretrained
from freealign.graph import build_graph
from freealign.mass import MassConfig

CONFIGS = ("anchors + GNN", "anchors", "single anchor + GNN", "single anchor")
BASE_CENTRE_NOISE_M = {"opv2v": 0.045, "dair": 0.08}
"""The presets' centre noise at distance 0 (m), the x1 level (freealign.sim.presets)."""
ALIGN_TARGETS_MS = {40: 5.0, 80: 20.0, 160: 100.0}
"""The core issue's median ``align()`` time targets (ms) by boxes per agent."""
PAPER = ("paper, DAIR-V2X error rate: 1.38 % -> 0.46 % with anchors (GNN off -> on), "
         "31.39 % -> 9.59 % without")


def configs(centre_noise_m: float, feature_test) -> dict[str, AlignConfig]:
    def cfg(max_anchors: int, gnn: bool) -> AlignConfig:
        return AlignConfig(centre_noise_m=centre_noise_m,
                           mass=MassConfig(max_anchors=max_anchors,
                                           feature_test=feature_test if gnn else None))

    return {"anchors + GNN": cfg(4, True), "anchors": cfg(4, False),
            "single anchor + GNN": cfg(1, True), "single anchor": cfg(1, False)}


def run(cases: list[PairCase], cfgs: dict[str, AlignConfig], desc: str
        ) -> dict[str, list[PairOutcome]]:
    out: dict[str, list[PairOutcome]] = {name: [] for name in cfgs}
    for case in tqdm(cases, desc=desc, unit="pair"):
        for name, cfg in cfgs.items():
            start = time.perf_counter()
            res = align(case.ego_boxes, case.collab_boxes, ego_labels=case.ego_labels,
                        collab_labels=case.collab_labels, ego_scores=case.ego_scores,
                        collab_scores=case.collab_scores, config=cfg)
            ms = (time.perf_counter() - start) * 1e3
            dt, dr = pose_error(res.transform if res.success else res.estimate, case.T_true)
            out[name].append(PairOutcome(n_common=case.n_common, accepted=res.success,
                                         translation_error_m=dt, rotation_error_deg=dr,
                                         time_ms=ms, reason=res.reason))
    return out


def summary(summaries_by: dict[str, dict]) -> str:
    """GNN off -> on, with and without anchors: error rate and false accepts per data set."""
    rows = []
    for name, s in summaries_by.items():
        row = [name]
        for base in ("anchors", "single anchor"):
            off, on = s[base], s[f"{base} + GNN"]
            row += [f"{fmt_percent(off.error_rate, 2)} -> {fmt_percent(on.error_rate, 2)}",
                    f"{off.n_false_accepts} -> {on.n_false_accepts}"]
        rows.append(row)
    return ("\n## Summary: GNN off -> on\n\n" + markdown_table(
        ["data", "error rate, anchors", "false accepts, anchors", "error rate, single anchor",
         "false accepts, single anchor"], rows)
        + f"\n({PAPER}.)\n")


HEADER = ["configuration", "rot. err. deg mean / median", "transl. err. m mean / median",
          "error rate", "false accepts (all pairs)", "recall", "ms median / p95"]


def table(summaries: dict) -> str:
    rows = [[name,
             f"{fmt(s.rotation_error_deg_mean, 3)} / {fmt(s.rotation_error_deg_median, 3)}",
             f"{fmt(s.translation_error_m_mean, 3)} / {fmt(s.translation_error_m_median, 3)}",
             fmt_percent(s.error_rate, 2),
             f"{s.n_false_accepts} ({fmt_percent(s.false_accept_rate, 2)})",
             fmt_percent(s.recall, 2), f"{fmt(s.time_ms_median)} / {fmt(s.time_ms_p95)}"]
            for name, s in summaries.items()]
    return markdown_table(HEADER, rows)


def inference_time(test, sizes=(10, 20, 40, 80, 160), repeats: int = 100) -> dict[int, float]:
    """Median ms of ``test.edge_features`` on one graph of n synthetic boxes."""
    from speed import pair_for

    out = {}
    for n in sizes:
        g = build_graph(pair_for(n, 0).ego_boxes)
        for _ in range(20):
            test.edge_features(g)
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            test.edge_features(g)
            times.append(time.perf_counter() - t)
        out[n] = float(np.median(times) * 1e3)
    return out


def align_speed(test, sizes=(10, 20, 40, 80, 160), n_pairs: int = 20
                ) -> dict[int, dict[str, float]]:
    """Median ms of ``align()`` with the GNN off and on, alternating, on speed.py's pairs."""
    from speed import pair_for

    on = AlignConfig(mass=MassConfig(feature_test=test))
    out = {}
    for n in sizes:
        times: dict[str, list[float]] = {"off": [], "on": []}
        for k in range(n_pairs):
            pair = pair_for(n, k)
            for name, cfg in (("off", None), ("on", on)):
                t = time.perf_counter()
                align(pair.ego_boxes, pair.collab_boxes, config=cfg)
                times[name].append((time.perf_counter() - t) * 1e3)
        out[n] = {name: float(np.median(v)) for name, v in times.items()}
    return out


def plot(noise_rows: dict[str, dict[float, dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(noise_rows), figsize=(5.5 * len(noise_rows), 7.5),
                             squeeze=False)
    styles = {"anchors + GNN": ("C0", "-"), "anchors": ("C0", "--"),
              "single anchor + GNN": ("C3", "-"), "single anchor": ("C3", "--")}
    for col, (preset, levels) in enumerate(noise_rows.items()):
        xs = sorted(levels)
        noise = [BASE_CENTRE_NOISE_M[preset] * x for x in xs]
        for name, (colour, style) in styles.items():
            axes[0, col].plot(noise, [100.0 * levels[x][name]["error_rate"] for x in xs],
                              style, color=colour, marker="o", label=name)
            axes[1, col].plot(noise, [levels[x][name]["n_false_accepts"] for x in xs],
                              style, color=colour, marker="o", label=name)
        axes[0, col].set_ylabel("error rate (%)")
        axes[1, col].set_ylabel("false accepts (pairs)")
        axes[0, col].set_title(f"preset {preset}")
        for ax in axes[:, col]:
            ax.set_xlabel("detector centre noise at 0 m (m, per axis)")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path,
                        default=Path(os.environ.get("FREEALIGN_DATA", DEFAULT_DATA)))
    parser.add_argument("--opv2v-frames", type=int, default=200)
    parser.add_argument("--dair-frames", type=int, default=300)
    parser.add_argument("--noise", type=float, nargs="+", default=[1.0, 2.0, 3.0],
                        help="detection-noise factors (default: 1 2 3)")
    parser.add_argument("--stride", type=int, default=2,
                        help="keep every S-th held-out V2X-Sim pair (default: 2)")
    parser.add_argument("--weights", type=Path, default=None,
                        help="GNN weights (.npz with its .json; default: the shipped ones)")
    parser.add_argument("--seed", type=int, default=1000,
                        help="seed of the presets (default 1000; training used 0-2, 100-102)")
    args = parser.parse_args(argv)
    from freealign.datasets import load_v2xsim
    from freealign.sim import generate

    test = load_pretrained(args.weights)
    info = machine_info()
    data: dict = {"machine": info,
                  "settings": {**vars(args), "data": shown_path(args.data),
                               "weights": None if args.weights is None
                               else shown_path(args.weights)},
                  "gnn": {"threshold": test.threshold,
                          "training_command": test.record["training"]["command"],
                          "seed": test.record["training"]["seed"]},
                  "datasets": {}}
    md = ["# Ablation: anchor-based search x GNN edge features\n", machine_markdown(info),
          ("\nSame pairs for the four configurations (see the script's docstring). Error rate = "
           "(false accepts + rejected) on solvable pairs / solvable pairs; false accepts over "
           "all pairs; errors over correct pairs; times per call.\n")]
    summaries_by: dict[str, dict] = {}
    md_summary_at = len(md)
    noise_rows: dict[str, dict[float, dict]] = {}
    frames = {"opv2v": args.opv2v_frames, "dair": args.dair_frames}
    for preset in ("dair", "opv2v"):
        noise_rows[preset] = {}
        for factor in args.noise:
            base = BASE_CENTRE_NOISE_M[preset]
            overrides = {"vehicle_sensor__centre_noise_m": base * factor,
                         "rsu_sensor__centre_noise_m": base * factor}
            cases = list(frame_cases(generate(preset, n_frames=frames[preset], rng=args.seed,
                                              **overrides)))
            name = f"{preset} noise x{factor:g}"
            outcomes = run(cases, configs(0.1 * factor, test), name)
            summaries = {k: summarize_spatial(v) for k, v in outcomes.items()}
            summaries_by[name] = summaries
            noise_rows[preset][factor] = {k: dataclasses.asdict(s) for k, s in summaries.items()}
            n_solvable = sum(c.n_common >= 3 for c in cases)
            md.append(f"\n## {name}\n\n`freealign.sim` preset `{preset}`, {frames[preset]} "
                      f"frames, seed {args.seed}, detector centre noise {base * factor:.3f} m "
                      f"at 0 m (x{factor:g}), aligner centre_noise_m {0.1 * factor:.2f}: "
                      f"{len(cases)} ordered pairs, {n_solvable} solvable.\n\n")
            md.append(table(summaries))
            data["datasets"][name] = {"n_pairs": len(cases), "n_solvable": n_solvable,
                                      "summaries": noise_rows[preset][factor]}
    frames_v2x = [f for f in load_v2xsim(args.data) if f.scene in V2XSIM_TEST_SCENES]
    cases = list(frame_cases(frames_v2x))[::args.stride]
    outcomes = run(cases, configs(0.1, test), "v2xsim held out")
    summaries = {k: summarize_spatial(v) for k, v in outcomes.items()}
    summaries_by["V2X-Sim held-out scenes"] = summaries
    n_solvable = sum(c.n_common >= 3 for c in cases)
    md.append(f"\n## V2X-Sim, held-out scenes {list(V2XSIM_TEST_SCENES)}\n\n"
              f"`{shown_path(args.data)}` scenes {list(V2XSIM_TEST_SCENES)} (never used in "
              f"training or calibration), stride {args.stride}: {len(cases)} ordered pairs, "
              f"{n_solvable} solvable.\n\n")
    md.append(table(summaries))
    data["datasets"]["v2xsim held out"] = {
        "n_pairs": len(cases), "n_solvable": n_solvable,
        "summaries": {k: dataclasses.asdict(s) for k, s in summaries.items()}}

    md.insert(md_summary_at, summary(summaries_by))
    inference = inference_time(test)
    speed = align_speed(test)
    data["inference_ms_median"] = inference
    data["align_ms_median"] = speed
    md.append("\n## Cost\n\nGNN inference per graph (numpy, one thread, median of 100), and "
              "`align()` median ms with the GNN off / on (20 synthetic pairs of "
              "`benchmarks/speed.py` per size, 60 % common boxes, 0.1 m noise):\n\n")
    md.append(markdown_table(
        ["boxes per agent", "GNN inference ms", "align ms, GNN off", "align ms, GNN on",
         "on / off"],
        [[n, fmt(inference[n], 3), fmt(speed[n]["off"]), fmt(speed[n]["on"]),
          fmt(speed[n]["on"] / speed[n]["off"])] for n in inference]))
    md.append(f"\nTargets: GNN inference <= 1 ms per graph of 40 nodes: "
              f"{verdict(inference[40] <= 1.0)} ({inference[40]:.3f} ms). The core issue's "
              "`align()` targets with the GNN on (measured here, on a shared machine): "
              + "; ".join(f"n = {n} <= {limit:g} ms {verdict(speed[n]['on'] <= limit)} "
                          f"({speed[n]['on']:.1f} ms; GNN off {speed[n]['off']:.1f} ms)"
                          for n, limit in ALIGN_TARGETS_MS.items() if n in speed) + ".\n")
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    png = RESULTS_DIR / "gnn_ablation.png"
    plot(noise_rows, png)
    md.append(f"\n![error rate vs noise]({png.name})\n")
    write_results("gnn_ablation", data, "".join(md))


if __name__ == "__main__":
    main()
