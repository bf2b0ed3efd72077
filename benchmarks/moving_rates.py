"""The rates behind the link tracker's motion test, and the collaborator's-own-box cue, measured.

On every ordered agent pair of the V2X-Sim scenes of a split (``link_tracker.py``'s splits) and
every frame where the two share >= 3 detections under the pose in question:

* *present*: the collaborator's message of this frame under the true pose;
* *replayed*: its message from ``--replay-frames`` earlier (30: 6 s) under the pose that
  explains its still objects (the collaborator's pose then), kept where that pose is more than
  3 m from the present one.

Moving boxes are flagged as :class:`freealign.LinkConfig` flags them (nearest box of the same
agent's previous frame, moved by the true poses, 0.6-4 m away); those in the common view (within
both agents' detection ranges, more than 3 m from the other agent) count, and *matched* ones
have a partner within 2 m (``2 * same_object_m``). Reported: the share matched under present
and replayed poses (``LinkConfig.moving_match_rates`` were set from the tune split's), and how
often the ego has a box within 2.5 m of where the pose puts the collaborator, and the
collaborator one where it puts the ego, when that point is within the other's range.

    python benchmarks/moving_rates.py --split tune
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before numpy is imported (docs/design.md section 5)

import argparse
import itertools
from pathlib import Path

import numpy as np
from _common import DEFAULT_DATA, machine_info, machine_markdown, markdown_table, write_results
from link_tracker import SPLITS, scene_frames

from freealign.datasets.cases import count_common
from freealign.geometry import se2_inverse, transform_points

STEP_M = (0.6, 4.0)
MATCH_M = 2.0
OWN_BODY_M = 3.0
SEEN_M = 2.5


def moving(agent_prev, agent) -> np.ndarray:
    """``(N,)`` the boxes of ``agent`` that moved since ``agent_prev`` (world frame)."""
    now = transform_points(agent.pose, agent.boxes[:, :2])
    if agent_prev is None or not len(agent_prev.boxes) or not len(now):
        return np.zeros(len(now), bool)
    prev = transform_points(agent_prev.pose, agent_prev.boxes[:, :2])
    d = np.linalg.norm(now[:, None] - prev[None], axis=2).min(axis=1)
    return (d >= STEP_M[0]) & (d < STEP_M[1])


def pair_counts(e, e_prev, c, c_prev, T: np.ndarray) -> tuple[int, int, bool | None, bool | None]:
    """Moving boxes in the common view, those matched, and whether each agent has a box where
    ``T`` puts the other (None when that point is out of its range)."""
    ce, cc = e.boxes[:, :2], transform_points(T, c.boxes[:, :2])
    r_e = float(np.linalg.norm(ce, axis=1).max())
    r_c = float(np.linalg.norm(c.boxes[:, :2], axis=1).max())
    to_col, to_ego = np.linalg.norm(ce - T[:2, 2], axis=1), np.linalg.norm(cc, axis=1)
    e_in = moving(e_prev, e) & (to_col < r_c) & (to_col > OWN_BODY_M)
    c_in = moving(c_prev, c) & (to_ego < r_e) & (to_ego > OWN_BODY_M)
    near = np.linalg.norm(ce[:, None] - cc[None], axis=2) < MATCH_M
    matched = int(near[e_in].any(axis=1).sum() + near[:, c_in].any(axis=0).sum())
    p_c, p_e = T[:2, 2], se2_inverse(T)[:2, 2]
    sees_c = (bool((np.linalg.norm(ce - p_c, axis=1) < SEEN_M).any())
              if np.linalg.norm(p_c) < r_e else None)
    sees_e = (bool((np.linalg.norm(c.boxes[:, :2] - p_e, axis=1) < SEEN_M).any())
              if np.linalg.norm(p_e) < r_c else None)
    return int(e_in.sum() + c_in.sum()), matched, sees_c, sees_e


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--split", choices=sorted(SPLITS), default="tune")
    parser.add_argument("--data", type=Path,
                        default=Path(os.environ.get("FREEALIGN_DATA", DEFAULT_DATA)))
    parser.add_argument("--replay-frames", type=int, default=30)
    args = parser.parse_args()
    rows: dict[str, list[tuple]] = {"present": [], "replayed": []}
    per_scene: dict[tuple[str, int], list[int]] = {}
    for scene in SPLITS[args.split]:
        frames = scene_frames(args.data, scene)
        by_frame = {f.frame: f for f in frames}
        agents = sorted({a for f in frames for a in f.agents})
        for e_id, c_id in itertools.permutations(agents, 2):
            for f in frames:
                p = by_frame.get(f.frame - 1)
                if p is None or e_id not in p.agents or not {e_id, c_id} <= set(f.agents):
                    continue
                for kind, delay in (("present", 0), ("replayed", args.replay_frames)):
                    old, old_prev = by_frame.get(f.frame - delay), by_frame.get(f.frame - delay - 1)
                    if (old is None or old_prev is None or c_id not in old.agents
                            or c_id not in old_prev.agents):
                        continue
                    e, c = f.agents[e_id], old.agents[c_id]
                    T = se2_inverse(e.pose) @ c.pose
                    now = se2_inverse(e.pose) @ f.agents[c_id].pose
                    if kind == "replayed" and np.hypot(*(now - T)[:2, 2]) <= 3.0:
                        continue
                    if count_common(e.boxes[:, :2], c.boxes[:, :2], T) < 3:
                        continue
                    counts = pair_counts(e, p.agents[e_id], c, old_prev.agents[c_id], T)
                    rows[kind].append(counts)
                    tally = per_scene.setdefault((kind, scene), [0, 0])
                    tally[0] += counts[0]
                    tally[1] += counts[1]
    summary = {}
    table = []
    for kind, r in rows.items():
        n_mov = sum(x[0] for x in r)
        n_match = sum(x[1] for x in r)
        seen_c = [x[2] for x in r if x[2] is not None]
        seen_e = [x[3] for x in r if x[3] is not None]
        shares = {s: m / n for (k, s), (n, m) in per_scene.items() if k == kind and n}
        summary[kind] = {"link_frames": len(r), "moving": n_mov, "matched": n_match,
                         "match_rate": n_match / n_mov if n_mov else None,
                         "match_rate_by_scene": shares,
                         "ego_sees_collaborator": float(np.mean(seen_c)) if seen_c else None,
                         "collaborator_sees_ego": float(np.mean(seen_e)) if seen_e else None}
        lo = min(shares, key=shares.get) if shares else None
        table.append([kind, len(r), n_mov, f"{summary[kind]['match_rate']:.3f}",
                      f"{shares[lo]:.3f} (scene {lo})" if lo is not None else "–",
                      f"{max(shares.values()):.3f}" if shares else "–",
                      f"{summary[kind]['ego_sees_collaborator']:.2f} of {len(seen_c)}",
                      f"{summary[kind]['collaborator_sees_ego']:.2f} of {len(seen_e)}"])
    md = (f"# Moving boxes and own boxes, V2X-Sim split `{args.split}`\n\n"
          + machine_markdown(machine_info())
          + f"\nReplayed messages are {args.replay_frames} frames old.\n\n"
          + markdown_table(["pose", "link-frames", "moving boxes in common view",
                            "share matched", "lowest scene", "highest scene",
                            "ego has a box at the collaborator",
                            "collaborator has a box at the ego"], table))
    write_results(f"moving_rates_{args.split}",
                  {"machine": machine_info(), "split": args.split,
                   "replay_frames": args.replay_frames,
                   "summary": {k: {**v, "match_rate_by_scene": {str(s): x for s, x in
                                                                v["match_rate_by_scene"].items()}}
                               for k, v in summary.items()}}, md)


if __name__ == "__main__":
    main()
