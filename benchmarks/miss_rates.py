"""How often a detector misses a box the other agent sees near it: the rate behind the link
tracker's miss-rate calibration (``LinkConfig.calibrate_miss_rate``), under the true pose.

For every (frame, ego) case of a simulator preset (the cases of ``detection.py``: seed, frames
and frames per scene alike) and every ordered agent pair of the V2X-Sim scenes of a split
(``link_tracker.py``'s splits): each agent's boxes within the visibility radius
(``AcceptanceConfig.visibility_radius_m``, 30 m) of the other agent, moved by the true pose, are
boxes the other should have seen; those with no box of the other agent within 1 m are missed.
Reported per source: boxes counted, the share missed, and the worst scene's share. The prior
the tracker starts from is ``AcceptanceConfig.miss_rate_true`` (0.135).

    python benchmarks/miss_rates.py                     # dair and opv2v presets, V2X-Sim tune
    python benchmarks/miss_rates.py --split test
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before numpy is imported (docs/design.md section 5)

import argparse
import itertools
from collections import defaultdict
from pathlib import Path

import numpy as np
from _common import DEFAULT_DATA, machine_info, machine_markdown, markdown_table, write_results
from link_tracker import SPLITS, scene_frames

from freealign.acceptance import AcceptanceConfig
from freealign.geometry import se2_inverse, transform_points

MATCH_M = 1.0


def missed(a: np.ndarray, b: np.ndarray, T_a_from_b: np.ndarray, radius_m: float
           ) -> tuple[int, int]:
    """Boxes ``(n, 2)`` of each agent within ``radius_m`` of the other (true pose
    ``T_a_from_b``) and, of those, the ones with no box of the other within ``MATCH_M``."""
    b_in_a = transform_points(T_a_from_b, b)
    visible = missed_n = 0
    for mine, theirs, other_at in ((a, b_in_a, T_a_from_b[:2, 2]), (b_in_a, a, np.zeros(2))):
        near = np.linalg.norm(mine - other_at, axis=1) < radius_m
        visible += int(near.sum())
        if near.any():
            if len(theirs):
                d = np.linalg.norm(mine[near][:, None] - theirs[None], axis=2).min(axis=1)
                missed_n += int((d > MATCH_M).sum())
            else:
                missed_n += int(near.sum())
    return visible, missed_n


def preset_counts(preset: str, frames: int, frames_per_scene: int, seed: int, radius_m: float
                  ) -> dict[int, list[int]]:
    from freealign.fusion.systems import ExperimentConfig, build_cases
    from freealign.sim import make_config, simulate

    cfg = make_config(preset, frames_per_scene=frames_per_scene)
    sim = list(simulate(cfg, n_frames=frames, rng=seed))
    counts: dict[int, list[int]] = defaultdict(lambda: [0, 0])
    for case in build_cases(sim, ExperimentConfig(), period_s=cfg.frame_period_s, rng=seed):
        for c in case.collabs:
            v, m = missed(case.ego.boxes[:, :2], c.detections.boxes[:, :2], c.T_true, radius_m)
            counts[case.scene][0] += v
            counts[case.scene][1] += m
    return counts


def v2xsim_counts(data: Path, scenes: tuple[int, ...], radius_m: float) -> dict[int, list[int]]:
    counts: dict[int, list[int]] = defaultdict(lambda: [0, 0])
    for scene in scenes:
        for f in scene_frames(data, scene):
            for ego_id, collab_id in itertools.permutations(sorted(f.agents), 2):
                e, c = f.agents[ego_id], f.agents[collab_id]
                v, m = missed(e.boxes[:, :2], c.boxes[:, :2], se2_inverse(e.pose) @ c.pose,
                              radius_m)
                counts[scene][0] += v
                counts[scene][1] += m
    return counts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--presets", nargs="*", default=["dair", "opv2v"])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--frames-per-scene", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--split", choices=sorted(SPLITS), default="tune")
    parser.add_argument("--data", type=Path,
                        default=Path(os.environ.get("FREEALIGN_DATA", DEFAULT_DATA)))
    args = parser.parse_args()
    radius = AcceptanceConfig().visibility_radius_m
    sources = {f"{p} preset (seed {args.seed})": preset_counts(
        p, args.frames, args.frames_per_scene, args.seed, radius) for p in args.presets}
    if args.data.is_dir():
        sources[f"V2X-Sim {args.split} split"] = v2xsim_counts(args.data, SPLITS[args.split],
                                                               radius)
    rows, summary = [], {}
    for name, counts in sources.items():
        visible = sum(v for v, _ in counts.values())
        miss = sum(m for _, m in counts.values())
        per_scene = {s: m / v for s, (v, m) in counts.items() if v}
        worst = max(per_scene, key=per_scene.get) if per_scene else None
        summary[name] = {"visible": visible, "missed": miss,
                         "rate": miss / visible if visible else float("nan"),
                         "per_scene": per_scene}
        rows.append([name, visible, f"{miss / visible:.3f}" if visible else "–",
                     f"{per_scene[worst]:.3f} (scene {worst})" if worst is not None else "–"])
    md = (f"# Miss rates under the true pose\n\n{machine_markdown(machine_info())}\n\n"
          f"Boxes of either agent within {radius:g} m of the other, missed: no box of the "
          f"other within {MATCH_M:g} m. Prior of the link tracker: "
          f"{AcceptanceConfig().miss_rate_true}.\n\n"
          + markdown_table(["source", "boxes", "missed share", "worst scene"], rows) + "\n")
    write_results(f"miss_rates_{args.split}", {"machine": machine_info(), "radius_m": radius,
                                               "match_m": MATCH_M, "sources": summary}, md)


if __name__ == "__main__":
    main()
