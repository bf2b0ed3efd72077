"""The stream table: :class:`freealign.LinkTracker` on every link of the V2X-Sim scenes of a split.

Splits, by scene (never by frame or pair): ``tune`` = scenes 1, 3, 4, 5, 8, 19 (the
tracker's thresholds were chosen on these), ``test`` = scenes 27, 28 (reported once, never tuned
on). Every ordered agent pair of a scene is one link; its stream is the scene's frames (about
100, 0.2 s apart) in which both agents appear. Each agent's odometry between its frames of the
link is ``inv(T_global_from_agent[prev]) @ T_global_from_agent[now]`` projected to SE(2), with a
random-walk drift added: per frame and agent, Gaussian noise of ``--drift-m`` per axis and
``--drift-deg`` in yaw (defaults 0.02 m, 0.05 deg; drawn once per agent and frame, seeded), so
both links of an agent see the same odometry. Boxes, labels and scores are the scene's
detections; timestamps are frame number x 0.2 s.

Reported (docs/design.md section 5 definitions): link-frames, *solvable* ones (n_common >= 3 under
the truth, :func:`freealign.datasets.cases.count_common`), *recall* = solvable link-frames the
tracker accepted with a translation error <= 3 m, *false accepts* = link-frames accepted with a
translation error > 3 m (over all link-frames), *first correct accept* = frames from the start
of each run of solvable frames to the tracker's first correct accept in it (0: on that frame;
runs never accepted are counted apart), the median translation error of correct accepts, and
the time of one ``update`` against one ``freealign.align`` on the same frame (median and 95th
percentile; the single-frame aligner's own recall and false accepts beside it), and the worst
scene's recall and false accepts (every scene's in the JSON). Targets (issue
11): recall >= 98 % of solvable link-frames, false accepts <= 0.05 % of link-frames, first
correct accept <= 2 frames (median), update median <= one align.

    python benchmarks/link_tracker.py                 # the test split (report once)
    python benchmarks/link_tracker.py --split tune
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before numpy is imported (docs/design.md section 5)

import argparse
import itertools
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from _common import (
    DEFAULT_DATA,
    fmt,
    fmt_percent,
    machine_info,
    machine_markdown,
    markdown_table,
    shown_path,
    verdict,
    write_results,
)

from freealign import LinkConfig, LinkTracker, align
from freealign.datasets import Frame, load_v2xsim
from freealign.datasets.cases import count_common
from freealign.evaluation.metrics import CORRECT_TRANSLATION_M
from freealign.geometry import pose_error, se2_from_4x4, se2_inverse, se2_matrix

SPLITS = {"tune": (1, 3, 4, 5, 8, 19), "test": (27, 28)}
PERIOD_S = 0.2


@dataclass
class LinkFrame:
    """One frame of one link: what the tracker said, the truth, the times."""

    scene: int
    link: str
    n_common: int
    accepted: bool
    error_m: float
    update_s: float
    align_accepted: bool | None
    align_error_m: float
    align_s: float


def scene_frames(data: Path, scene: int) -> list[Frame]:
    frames = list(load_v2xsim(data / f"scene_{scene:03d}.jsonl"))
    return sorted(frames, key=lambda f: f.frame)


def noisy_odometry(frames: list[Frame], drift_m: float, drift_deg: float, seed: int
                   ) -> dict[str, dict[int, np.ndarray]]:
    """agent -> frame number -> ``(3, 3)`` odometry pose (any origin): the true poses' steps
    with a random-walk drift, drawn once per agent and frame."""
    gen = np.random.default_rng(seed)
    poses: dict[str, dict[int, np.ndarray]] = {}
    last: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for f in frames:
        for aid in sorted(f.agents):
            true = f.agents[aid].T_global_from_agent
            noise = se2_matrix(*gen.normal(0.0, drift_m, 2), np.radians(gen.normal(0, drift_deg)))
            if aid not in last:
                odo = np.eye(3)
            else:
                prev_true, prev_odo = last[aid]
                odo = prev_odo @ se2_from_4x4(np.linalg.inv(prev_true) @ true) @ noise
            last[aid] = (true, odo)
            poses.setdefault(aid, {})[f.frame] = odo
    return poses


def run_link(frames: list[Frame], ego_id: str, collab_id: str,
             odometry: dict[str, dict[int, np.ndarray]], config: LinkConfig,
             with_align: bool) -> list[LinkFrame]:
    """The tracker (and, with ``with_align``, the single-frame aligner) over one link."""
    tracker = LinkTracker(config)
    out: list[LinkFrame] = []
    prev: int | None = None
    scene = frames[0].scene
    for f in frames:
        if ego_id not in f.agents or collab_id not in f.agents:
            continue
        e, c = f.agents[ego_id], f.agents[collab_id]
        T_true = se2_inverse(e.pose) @ c.pose
        n_common = count_common(e.boxes[:, :2], c.boxes[:, :2], T_true)
        if prev is None:
            m_e = m_c = None
        else:
            m_e = se2_inverse(odometry[ego_id][prev]) @ odometry[ego_id][f.frame]
            m_c = se2_inverse(odometry[collab_id][prev]) @ odometry[collab_id][f.frame]
        t0 = time.perf_counter()
        res = tracker.update(e.boxes, c.boxes, ego_motion=m_e, collab_motion=m_c,
                             ego_labels=e.labels, collab_labels=c.labels,
                             ego_scores=e.scores, collab_scores=c.scores,
                             timestamp_s=f.frame * PERIOD_S)
        dt = time.perf_counter() - t0
        a_ok, a_err, a_dt = None, float("nan"), float("nan")
        if with_align:
            t0 = time.perf_counter()
            single = align(e.boxes, c.boxes, ego_labels=e.labels, collab_labels=c.labels,
                           ego_scores=e.scores, collab_scores=c.scores)
            a_dt = time.perf_counter() - t0
            a_ok = single.success
            a_err = pose_error(single.transform, T_true)[0] if single.success else float("nan")
        err = pose_error(res.transform, T_true)[0] if res.success else float("nan")
        out.append(LinkFrame(scene, f"{scene}:{ego_id}->{collab_id}", n_common, res.success,
                             err, dt, a_ok, a_err, a_dt))
        prev = f.frame
    return out


def run_split(data: Path, scenes: tuple[int, ...], config: LinkConfig, *, drift_m: float,
              drift_deg: float, seed: int, with_align: bool) -> list[LinkFrame]:
    rows: list[LinkFrame] = []
    for scene in scenes:
        frames = scene_frames(data, scene)
        odometry = noisy_odometry(frames, drift_m, drift_deg, seed + scene)
        agents = sorted({a for f in frames for a in f.agents})
        for ego_id, collab_id in itertools.permutations(agents, 2):
            rows += run_link(frames, ego_id, collab_id, odometry, config, with_align)
    return rows


def first_accepts(rows: list[LinkFrame]) -> tuple[list[int], int]:
    """Frames from the start of each run of solvable link-frames to the first correct accept
    in it, and the number of runs never accepted correctly."""
    delays: list[int] = []
    never = 0
    for _, group in itertools.groupby(rows, key=lambda r: r.link):
        run_start: int | None = None
        found = False
        for k, r in enumerate(group):
            if r.n_common >= 3:
                if run_start is None:
                    run_start, found = k, False
                if not found and r.accepted and r.error_m <= CORRECT_TRANSLATION_M:
                    delays.append(k - run_start)
                    found = True
            else:
                if run_start is not None and not found:
                    never += 1
                run_start = None
        if run_start is not None and not found:
            never += 1
    return delays, never


def per_scene(rows: list[LinkFrame]) -> dict[int, dict]:
    """Scene -> its solvable link-frames, recall of them and false accepts."""
    out = {}
    for scene in sorted({r.scene for r in rows}):
        mine = [r for r in rows if r.scene == scene]
        solvable = [r for r in mine if r.n_common >= 3]
        correct = sum(r.accepted and r.error_m <= CORRECT_TRANSLATION_M for r in solvable)
        out[scene] = {"solvable": len(solvable),
                      "recall": correct / len(solvable) if solvable else float("nan"),
                      "false_accepts": sum(r.accepted and r.error_m > CORRECT_TRANSLATION_M
                                           for r in mine)}
    return out


def summarize(rows: list[LinkFrame]) -> dict:
    solvable = np.array([r.n_common >= 3 for r in rows])
    accepted = np.array([r.accepted for r in rows])
    err = np.array([r.error_m for r in rows])
    correct = accepted & (err <= CORRECT_TRANSLATION_M)
    wrong = accepted & (err > CORRECT_TRANSLATION_M)
    delays, never = first_accepts(rows)
    upd = np.array([r.update_s for r in rows]) * 1e3
    out = {
        "link_frames": len(rows), "links": len({r.link for r in rows}),
        "solvable": int(solvable.sum()),
        "recall": float(correct[solvable].mean()) if solvable.any() else float("nan"),
        "false_accepts": int(wrong.sum()), "false_accept_rate": float(wrong.mean()),
        "false_accept_links": sorted({r.link for r, w in zip(rows, wrong, strict=True) if w}),
        "correct_accepts_unsolvable": int((correct & ~solvable).sum()),
        "median_error_m": float(np.median(err[correct])) if correct.any() else float("nan"),
        "first_accept_median_frames": float(np.median(delays)) if delays else float("nan"),
        "first_accept_p90_frames": float(np.percentile(delays, 90)) if delays else float("nan"),
        "solvable_runs": len(delays) + never, "runs_never_accepted": never,
        "update_median_ms": float(np.median(upd)), "update_p95_ms": float(np.percentile(upd, 95)),
        "per_scene": per_scene(rows),
    }
    if rows and rows[0].align_accepted is not None:
        a_acc = np.array([bool(r.align_accepted) for r in rows])
        a_err = np.array([r.align_error_m for r in rows])
        a_t = np.array([r.align_s for r in rows]) * 1e3
        out.update({
            "align_recall": float((a_acc & (a_err <= CORRECT_TRANSLATION_M))[solvable].mean()),
            "align_false_accepts": int((a_acc & (a_err > CORRECT_TRANSLATION_M)).sum()),
            "align_median_ms": float(np.median(a_t)), "align_p95_ms": float(np.percentile(a_t, 95)),
        })
        out["update_over_align_median"] = out["update_median_ms"] / out["align_median_ms"]
    return out


def config_dict(cfg: LinkConfig) -> dict:
    return {k: getattr(cfg, k) for k in cfg.__dataclass_fields__ if k != "align"}


def report(split: str, scenes: tuple[int, ...], s: dict, cfg: LinkConfig, args) -> str:
    scenes_with_solvable = [kv for kv in s["per_scene"].items() if kv[1]["solvable"]]
    worst_recall = min(scenes_with_solvable, key=lambda kv: kv[1]["recall"])
    worst_fa = max(s["per_scene"].items(), key=lambda kv: kv[1]["false_accepts"])
    rows = [
        ["links / link-frames", f"{s['links']} / {s['link_frames']}", ""],
        ["solvable link-frames (n_common >= 3)", s["solvable"], ""],
        ["recall of solvable (tracker)", fmt_percent(s["recall"], 2),
         f">= 98 %: {verdict(s['recall'] >= 0.98)}"],
        ["recall of solvable (single-frame align)", fmt_percent(s.get("align_recall"), 2), ""],
        ["false accepts / link-frames (tracker)",
         f"{s['false_accepts']} ({fmt_percent(s['false_accept_rate'], 3)})",
         f"<= 0.05 %: {verdict(s['false_accept_rate'] <= 0.0005)}"],
        ["false accepts (single-frame align)", s.get("align_false_accepts", "–"), ""],
        ["worst scene: recall / false accepts",
         (f"{fmt_percent(worst_recall[1]['recall'], 2)} (scene {worst_recall[0]}) / "
          f"{worst_fa[1]['false_accepts']} (scene {worst_fa[0]})"), ""],
        ["correct accepts on unsolvable link-frames (carried)", s["correct_accepts_unsolvable"],
         ""],
        ["median translation error of correct accepts", fmt(s["median_error_m"], 3, " m"), ""],
        ["first correct accept, median / p90 (frames after a solvable run starts)",
         f"{fmt(s['first_accept_median_frames'], 0)} / {fmt(s['first_accept_p90_frames'], 0)}",
         f"<= 2: {verdict(s['first_accept_median_frames'] <= 2)}"],
        ["solvable runs never accepted", f"{s['runs_never_accepted']} of {s['solvable_runs']}",
         ""],
        ["update median / p95", f"{fmt(s['update_median_ms'])} / {fmt(s['update_p95_ms'])} ms",
         ""],
    ]
    if "align_median_ms" in s:
        rows.append(["align() median / p95, same frames",
                     f"{fmt(s['align_median_ms'])} / {fmt(s['align_p95_ms'])} ms",
                     (f"update <= 1 align: {verdict(s['update_over_align_median'] <= 1.0)} "
                     f"({s['update_over_align_median']:.2f}x)")])
    cfg_text = ", ".join(f"{k}={v}" for k, v in config_dict(cfg).items())
    return (f"# LinkTracker on V2X-Sim streams, split `{split}` (scenes "
            f"{', '.join(map(str, scenes))})\n\n" + machine_markdown(machine_info())
            + f"\nData: `{shown_path(args.data)}`; odometry drift {args.drift_m} m per axis and "
            f"{args.drift_deg} deg per frame (random walk, seed {args.seed}); timestamps frame "
            f"x {PERIOD_S} s.  \nConfig: {cfg_text}\n\n"
            + markdown_table(["", "measured", "target"], rows)
            + ("\nLinks with a false accept: " + ", ".join(s["false_accept_links"]) + "\n"
               if s["false_accept_links"] else ""))


def add_variant_arguments(parser: argparse.ArgumentParser) -> None:
    """The tracker settings a variant run may change (:func:`variant_config`), and its results
    file's name."""
    parser.add_argument("--stale-nats", type=float, default=LinkConfig.stale_nats,
                        help="LinkConfig.stale_nats, the motion test's threshold (default -inf: "
                             "off; results file suffix _stale)")
    parser.add_argument("--stale-keep-nats", type=float, default=LinkConfig.stale_keep_nats,
                        help="LinkConfig.stale_keep_nats, the motion test's bar for an accepted "
                             "pose that what moves once agreed with (default -20; results file "
                             "suffix _keep)")
    parser.add_argument("--fixed-noise", action="store_true",
                        help="LinkConfig.calibrate_noise off: the tracker works at "
                             "align.centre_noise_m (results file suffix _fixed)")
    parser.add_argument("--fixed-miss-rate", action="store_true",
                        help="LinkConfig.calibrate_miss_rate off: the tracker weighs unexplained "
                             "boxes at align.acceptance.miss_rate_true (results file suffix "
                             "_fixedmiss)")
    parser.add_argument("--min-margin-nats", type=float, default=LinkConfig.min_margin_nats,
                        help="LinkConfig.min_margin_nats")
    parser.add_argument("--no-track-objects", dest="track_objects", action="store_false",
                        help="LinkConfig.track_objects off: each observation counts where it "
                             "was seen")
    parser.add_argument("--no-velocity-evidence", dest="velocity_evidence",
                        action="store_false",
                        help="LinkConfig.velocity_evidence off: matched tracks' velocities are "
                             "not weighed")
    parser.add_argument("--name", help="results file name (default: from the split and flags)")


def variant_config(args: argparse.Namespace) -> LinkConfig:
    """The :class:`LinkConfig` of the arguments of :func:`add_variant_arguments`."""
    return LinkConfig(stale_nats=args.stale_nats, stale_keep_nats=args.stale_keep_nats,
                      calibrate_noise=not args.fixed_noise,
                      min_margin_nats=args.min_margin_nats, track_objects=args.track_objects,
                      velocity_evidence=args.velocity_evidence,
                      calibrate_miss_rate=not args.fixed_miss_rate)


def results_name(stem: str, args: argparse.Namespace) -> str:
    """``--name``, or ``stem`` with the suffixes of the variant's flags."""
    return args.name or (stem + ("" if args.stale_nats == LinkConfig.stale_nats else "_stale")
                         + ("" if args.stale_keep_nats == LinkConfig.stale_keep_nats else "_keep")
                         + ("_fixed" if args.fixed_noise else "")
                         + ("_fixedmiss" if args.fixed_miss_rate else ""))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--split", choices=sorted(SPLITS), default="test")
    parser.add_argument("--data", type=Path,
                        default=Path(os.environ.get("FREEALIGN_DATA", DEFAULT_DATA)))
    parser.add_argument("--drift-m", type=float, default=0.02)
    parser.add_argument("--drift-deg", type=float, default=0.05)
    parser.add_argument("--seed", type=int, default=0)
    add_variant_arguments(parser)
    args = parser.parse_args()
    scenes = SPLITS[args.split]
    cfg = variant_config(args)
    rows = run_split(args.data, scenes, cfg, drift_m=args.drift_m, drift_deg=args.drift_deg,
                     seed=args.seed, with_align=True)
    s = summarize(rows)
    write_results(results_name(f"link_tracker_{args.split}", args),
                  {"machine": machine_info(), "split": args.split, "scenes": scenes,
                   "data": shown_path(args.data), "drift_m": args.drift_m,
                   "drift_deg": args.drift_deg, "seed": args.seed,
                   "config": config_dict(cfg), "summary": s},
                  report(args.split, scenes, s, cfg, args))


if __name__ == "__main__":
    main()
