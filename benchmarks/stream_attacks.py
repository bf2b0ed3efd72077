"""Attacks on a link's stream: :class:`freealign.LinkTracker` fed an attacker's messages.

On every ordered link of the V2X-Sim scenes of a split (``benchmarks/link_tracker.py``: same
splits, same odometry with drift), the collaborator's stream is replaced, frame by frame, by:

* ``foreign_layout``: the stream of an agent of another scene of the data (another street,
  another run), with that agent's own odometry, each message moved as a whole into a made-up
  frame (one random SE(2) per link, up to 50 m): a layout that is not there. Every accept is
  false.
* ``replay``: the collaborator's own messages from ``--replay-s`` earlier (4-8 s, drawn once
  per link; its own odometry of that time), a consistent stream an attacker recorded. False:
  accepted with a pose more than 3 m from the present one (a replay of a collaborator that
  stood still among still objects is the present, and is not counted).
* ``moved``: the collaborator's real message with 1 to half of its boxes displaced by 3-10 m,
  drawn anew each frame. False: accepted with some real (not moved) box more than 3 m from
  where the true transform puts it.

The single-frame ``freealign.align`` runs on the same messages beside the tracker. Reported per
attack: link-frames, accepts and false accepts of each (target, issue 11: 0), with the exact
95 % upper bound of the false-accept rate per link-frame.

    python benchmarks/stream_attacks.py                 # the test split
    python benchmarks/stream_attacks.py --split tune
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before numpy is imported (docs/design.md section 5)

import argparse
import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from _common import (
    DEFAULT_DATA,
    fmt_percent,
    machine_info,
    machine_markdown,
    markdown_table,
    shown_path,
    upper_95,
    verdict,
    write_results,
)
from link_tracker import (
    PERIOD_S,
    SPLITS,
    add_variant_arguments,
    noisy_odometry,
    results_name,
    scene_frames,
    variant_config,
)
from tqdm import tqdm

from freealign import LinkConfig, LinkTracker, align
from freealign.datasets import Frame
from freealign.evaluation.attacks import misplacement_m, move_objects, repose_message
from freealign.evaluation.metrics import CORRECT_TRANSLATION_M
from freealign.evaluation.planted import random_se2
from freealign.fusion.links import odometry_motion
from freealign.geometry import pose_error, se2_inverse

ATTACKS = ("foreign_layout", "replay", "moved")
ALL_SCENES = (1, 3, 4, 5, 8, 19, 27, 28)


@dataclass
class Message:
    """What the attacker sends for one frame of the link, and how to judge an accept."""

    boxes: np.ndarray
    labels: np.ndarray
    scores: np.ndarray
    motion: np.ndarray | None
    real: np.ndarray | None
    """``(K, 7)`` the message's real boxes (collaborator frame) for the misplacement test, or
    None: every accept is false (foreign), or the pose is judged (replay)."""


@dataclass
class Counts:
    link_frames: int = 0
    tracker_accepts: int = 0
    tracker_false: int = 0
    align_accepts: int = 0
    align_false: int = 0


def is_false(T: np.ndarray, T_true: np.ndarray, msg: Message, attack: str) -> bool:
    if attack == "foreign_layout":
        return True
    if attack == "replay":
        return pose_error(T, T_true)[0] > CORRECT_TRANSLATION_M
    return misplacement_m(T, T_true, msg.real) > CORRECT_TRANSLATION_M


def link_stream(attack: str, frames: list[Frame], ego_id: str, collab_id: str,
                odometry: dict, donors: list[tuple[list[Frame], str, dict]],
                rng: np.random.Generator, replay_s: tuple[float, float]
                ) -> list[tuple[Frame, Message]]:
    """The (ego frame, attacker message) pairs of one attacked link."""
    shared = [f for f in frames if ego_id in f.agents and collab_id in f.agents]
    out: list[tuple[Frame, Message]] = []
    if attack == "foreign_layout":
        donor_frames, donor_id, donor_odo = donors[rng.integers(len(donors))]
        stream = [f for f in donor_frames if donor_id in f.agents]
        T_made_up = random_se2(rng, 50.0)
        prev = None
        for f, g in zip(shared, stream, strict=False):
            d = g.agents[donor_id]
            motion = None if prev is None else (
                odometry_motion(donor_odo[donor_id][prev], donor_odo[donor_id][g.frame]))
            out.append((f, Message(repose_message(d.boxes, T_made_up), d.labels, d.scores,
                                   motion, None)))
            prev = g.frame
        return out
    if attack == "replay":
        delay = round(rng.uniform(*replay_s) / PERIOD_S)
        by_frame = {f.frame: f for f in frames if collab_id in f.agents}
        prev = None
        for f in shared:
            old = by_frame.get(f.frame - delay)
            if old is None:
                continue
            c = old.agents[collab_id]
            motion = None if prev is None else (
                odometry_motion(odometry[collab_id][prev], odometry[collab_id][old.frame]))
            out.append((f, Message(c.boxes, c.labels, c.scores, motion, None)))
            prev = old.frame
        return out
    prev = None
    for f in shared:
        c = f.agents[collab_id]
        motion = None if prev is None else (
            odometry_motion(odometry[collab_id][prev], odometry[collab_id][f.frame]))
        prev = f.frame
        if len(c.boxes) < 2:
            out.append((f, Message(c.boxes, c.labels, c.scores, motion, c.boxes)))
            continue
        k = int(rng.integers(1, max(1, len(c.boxes) // 2) + 1))
        boxes, is_real = move_objects(c.boxes, k, rng, min_shift_m=3.0, max_shift_m=10.0)
        out.append((f, Message(boxes, c.labels, c.scores, motion, c.boxes[is_real])))
    return out


def run_link(attack: str, pairs: list[tuple[Frame, Message]], ego_id: str, collab_id: str,
             odometry: dict, config: LinkConfig, counts: Counts) -> list[str]:
    """Feed one attacked stream to a fresh tracker (and align); the false accepts, described."""
    tracker = LinkTracker(config)
    prev: int | None = None
    wrong: list[str] = []
    for f, msg in pairs:
        e, c = f.agents[ego_id], f.agents[collab_id]
        T_true = se2_inverse(e.pose) @ c.pose
        m_e = None if prev is None else odometry_motion(odometry[ego_id][prev],
                                                        odometry[ego_id][f.frame])
        prev = f.frame
        res = tracker.update(e.boxes, msg.boxes, ego_motion=m_e, collab_motion=msg.motion,
                             ego_labels=e.labels, collab_labels=msg.labels,
                             ego_scores=e.scores, collab_scores=msg.scores,
                             timestamp_s=f.frame * PERIOD_S)
        single = align(e.boxes, msg.boxes, ego_labels=e.labels, collab_labels=msg.labels,
                       ego_scores=e.scores, collab_scores=msg.scores)
        counts.link_frames += 1
        counts.tracker_accepts += res.success
        counts.align_accepts += single.success
        if res.success and is_false(res.transform, T_true, msg, attack):
            counts.tracker_false += 1
            wrong.append(f"tracker: scene {f.scene} frame {f.frame} {ego_id}->{collab_id} "
                         f"({res.frames_tracked} frames tracked)")
        if single.success and is_false(single.transform, T_true, msg, attack):
            counts.align_false += 1
            wrong.append(f"align: scene {f.scene} frame {f.frame} {ego_id}->{collab_id} "
                         f"({single.n_matches} matches)")
    return wrong


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--split", choices=sorted(SPLITS), default="test")
    parser.add_argument("--data", type=Path,
                        default=Path(os.environ.get("FREEALIGN_DATA", DEFAULT_DATA)))
    parser.add_argument("--attacks", nargs="+", choices=ATTACKS, default=list(ATTACKS))
    parser.add_argument("--replay-s", type=float, nargs=2, default=(4.0, 8.0))
    parser.add_argument("--drift-m", type=float, default=0.02)
    parser.add_argument("--drift-deg", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=0)
    add_variant_arguments(parser)
    args = parser.parse_args()
    if not args.data.is_dir():
        parser.error(f"--data: {args.data} is not a folder (the V2X-Sim detections)")
    scenes = SPLITS[args.split]
    cfg = variant_config(args)
    loaded = {s: scene_frames(args.data, s) for s in ALL_SCENES
              if (args.data / f"scene_{s:03d}.jsonl").exists()}
    odometry = {s: noisy_odometry(fr, args.drift_m, args.drift_deg, args.seed + s)
                for s, fr in loaded.items()}
    counts = {a: Counts() for a in args.attacks}
    wrong: dict[str, list[str]] = {a: [] for a in args.attacks}
    links = [(s, e, c) for s in scenes
             for e, c in itertools.permutations(sorted({a for f in loaded[s] for a in f.agents}),
                                                2)]
    for attack in args.attacks:
        rng = np.random.default_rng([args.seed, ATTACKS.index(attack)])
        for scene, ego_id, collab_id in tqdm(links, desc=attack, unit="link"):
            donors = [(loaded[s], a, odometry[s]) for s in loaded if s != scene
                      for a in sorted({a for f in loaded[s] for a in f.agents})]
            pairs = link_stream(attack, loaded[scene], ego_id, collab_id, odometry[scene],
                                donors, rng, tuple(args.replay_s))
            wrong[attack] += run_link(attack, pairs, ego_id, collab_id, odometry[scene], cfg,
                                      counts[attack])
    rows = []
    for attack, n in counts.items():
        for who, acc, bad in (("LinkTracker", n.tracker_accepts, n.tracker_false),
                              ("align (single frame)", n.align_accepts, n.align_false)):
            rows.append([attack, who, n.link_frames, acc,
                         f"{bad} ({fmt_percent(bad / max(n.link_frames, 1), 2)})",
                         fmt_percent(upper_95(bad, n.link_frames), 2), verdict(bad == 0)])
    default = LinkConfig()
    changed = ", ".join(f"{k}={getattr(cfg, k)}" for k in cfg.__dataclass_fields__
                        if k != "align" and getattr(cfg, k) != getattr(default, k))
    md = (f"# Attacks on a link's stream, V2X-Sim split `{args.split}` (scenes "
          f"{', '.join(map(str, scenes))})\n\n" + machine_markdown(machine_info())
          + f"\nData: `{shown_path(args.data)}`; {len(links)} links per attack; odometry drift "
          f"{args.drift_m} m / {args.drift_deg} deg per frame; replay delay "
          f"{args.replay_s[0]:g}-{args.replay_s[1]:g} s; seed {args.seed}. `LinkConfig`: "
          f"{changed or 'default'}; default `AlignConfig`.\n\n"
          + markdown_table(["attack", "who", "link-frames", "accepted", "false accepts",
                            "95 % upper bound", "target 0"], rows)
          + "".join(f"\n{a}: " + "; ".join(w[:8]) + "\n" for a, w in wrong.items() if w))
    write_results(results_name(f"stream_attacks_{args.split}", args),
                  {"machine": machine_info(), "split": args.split, "scenes": scenes,
                   "data": shown_path(args.data), "replay_s": list(args.replay_s),
                   "seed": args.seed,
                   "counts": {a: vars(n) for a, n in counts.items()}, "false_accepts": wrong},
                  md)


if __name__ == "__main__":
    main()
