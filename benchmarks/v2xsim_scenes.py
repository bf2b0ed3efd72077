"""Single-frame ``freealign.align`` per V2X-Sim scene, each scene named with its split.

``python benchmarks/v2xsim_scenes.py [--data DIR] [--set KEY=VALUE ...] [--name NAME]``: for
every scene of the V2X-Sim export
(docs/datasets.md), every ordered agent pair, default settings, labels and scores passed:
pairs, solvable pairs (n_common >= 3), recall of solvable, false accepts over all pairs (the
docs/design.md section 5 definition) and how many of them are poses more than 3 m wrong; the
worst scene of each split last. ``--set`` changes an :class:`freealign.AlignConfig` field as
in ``trust.py`` (``--set max_miss_rate=None``: without the miss-rate level). Writes
``results/v2xsim_scenes.json`` and ``.md`` (``--name``: under that name).
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before numpy is imported (docs/design.md section 5)

import argparse
from pathlib import Path

from _common import (
    DEFAULT_DATA,
    fmt_percent,
    machine_info,
    machine_markdown,
    markdown_table,
    shown_path,
    write_results,
)
from tqdm import tqdm
from trust import config_from

from freealign import AlignConfig, align
from freealign.datasets.cases import v2xsim_cases
from freealign.evaluation.metrics import CORRECT_TRANSLATION_M
from freealign.evaluation.splits import V2XSIM_SCENES, V2XSIM_TEST_SCENES
from freealign.geometry import pose_error


def scene_row(path: Path, config: AlignConfig) -> dict:
    n = solvable = correct = false_accepts = wrong = 0
    for c in v2xsim_cases(path):
        r = align(c.ego_boxes, c.collab_boxes, ego_labels=c.ego_labels,
                  collab_labels=c.collab_labels, ego_scores=c.ego_scores,
                  collab_scores=c.collab_scores, config=config)
        dt = pose_error(r.transform, c.T_true)[0]
        ok = c.n_common >= 3
        n += 1
        solvable += ok
        correct += r.success and ok and dt <= CORRECT_TRANSLATION_M
        false_accepts += r.success and (dt > CORRECT_TRANSLATION_M or not ok)
        wrong += r.success and dt > CORRECT_TRANSLATION_M
    return {"pairs": n, "solvable": solvable, "recall": correct / max(solvable, 1),
            "false_accepts": false_accepts, "wrong": wrong}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                        help="an AlignConfig field, as in trust.py; repeatable")
    parser.add_argument("--name", default="v2xsim_scenes", help="results file stem")
    args = parser.parse_args()
    config, applied = config_from(args.sets)
    rows = {}
    for scene in tqdm(V2XSIM_SCENES, desc="scenes", unit="scene"):
        rows[scene] = scene_row(args.data / f"scene_{scene:03d}.jsonl", config)
    split = {s: "test" if s in V2XSIM_TEST_SCENES else "tune" for s in rows}
    table = [[s, split[s], r["pairs"], r["solvable"], fmt_percent(r["recall"]),
              f"{r['false_accepts']} ({fmt_percent(r['false_accepts'] / r['pairs'], 2)})",
              r["wrong"]] for s, r in rows.items()]
    lines = [markdown_table(["scene", "split", "pairs", "solvable", "recall of solvable",
                             "false accepts / all pairs", "of which > 3 m wrong"], table)]
    for name in ("tune", "test"):
        mine = [s for s in rows if split[s] == name]
        low = min(mine, key=lambda s: rows[s]["recall"])
        high = max(mine, key=lambda s: rows[s]["false_accepts"] / rows[s]["pairs"])
        lines.append(f"worst {name} scene: lowest recall {low} "
                     f"({fmt_percent(rows[low]['recall'])}), most false accepts {high} "
                     f"({rows[high]['false_accepts']})  ")
    info = machine_info()
    text = (f"# Single-frame align per V2X-Sim scene\n{machine_markdown(info)}\n"
            f"Data `{shown_path(args.data)}`; `AlignConfig` overrides {applied or 'none'}.\n\n"
            + "\n".join(lines) + "\n")
    write_results(args.name, {"machine": info, "overrides": applied,
                              "scenes": {str(k): v for k, v in rows.items()}}, text)


if __name__ == "__main__":
    main()
