"""``freealign eval detection``: the collaborative perception systems side by side, AP@0.3/0.5/0.7.

::

    freealign eval detection --preset P [--noise-std S] [--attack [MODE]]
                             [--clock-deviation-ms D] [--latency-ms L] [--frames N]
                             [--seed SEED] [--fusion nms|wbf] [--json OUT] [--no-progress]

Frames are simulated with ``freealign.sim.simulate`` (``opv2v``, ``dair``, ``v2xsim``); every
agent takes its turn as the ego and the systems of :mod:`freealign.fusion.systems` fuse the others'
messages. ``--noise-std`` sets the reported-pose noise (m for x and y, deg for yaw);
``--attack`` makes one agent per scene spoof its reported pose (``offset``, the default, or
``ego_pose``); ``--clock-deviation-ms`` makes messages ``--latency-ms`` old (default 400 ms
when a deviation is given) and the timestamps' latency wrong by the deviation. The table has
AP@0.3 / 0.5 / 0.7 per system; ``--json`` writes ``{"systems": {name: {"ap30", "ap50",
"ap70"}}, "config": {...}, "counts": {...}}``. Needs the simulator (``pip install
'freealign[sim]'``); ``--json`` and the extra are checked before anything is simulated.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from pathlib import Path

from freealign.cli._checks import check_output_file, require_extra
from freealign.fusion.late import FusionConfig
from freealign.fusion.systems import ExperimentConfig, SystemsReport, run_systems

__all__ = ["add_parser", "format_table", "report_json", "run"]

DEFAULT_FRAMES = 100
DEFAULT_LATE_MS = 400.0


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Add ``detection`` to the ``eval`` subcommands (``subparsers`` of ``freealign eval``)."""
    dp = subparsers.add_parser(
        "detection", help="detection AP of the fusion systems under pose noise, attack, "
                          "clock deviation",
        description="Single agent, late fusion with GNSS / FreeAlign / the true pose, and a "
                    "CoAlign-style refinement, side by side on the same simulated frames.")
    dp.add_argument("--preset", required=True, metavar="P",
                    help="freealign.sim preset (opv2v, dair, v2xsim)")
    dp.add_argument("--noise-std", type=float, default=0.0, metavar="S",
                    help="reported-pose noise sigma: m (x, y) and deg (yaw) (default 0)")
    dp.add_argument("--attack", nargs="?", const="offset", default="none",
                    choices=("none", "offset", "ego_pose"), metavar="MODE",
                    help="one agent per scene spoofs its reported pose: offset (default when "
                         "given) or ego_pose")
    dp.add_argument("--clock-deviation-ms", type=float, default=None, metavar="D",
                    help="the timestamps' latency is off by D ms (messages are --latency-ms old)")
    dp.add_argument("--latency-ms", type=float, default=None, metavar="L",
                    help="age of every message (ms, rounded to whole frames; default 0, or "
                         f"{DEFAULT_LATE_MS:g} with --clock-deviation-ms)")
    dp.add_argument("--frames", type=int, default=DEFAULT_FRAMES, metavar="N",
                    help=f"frames to simulate (default {DEFAULT_FRAMES})")
    dp.add_argument("--seed", type=int, default=0, help="seed of the frames and poses")
    dp.add_argument("--fusion", choices=("nms", "wbf"), default="nms",
                    help="merge boxes by BEV NMS or score-weighted box fusion (default nms)")
    dp.add_argument("--json", type=Path, default=None, metavar="OUT", help="write JSON")
    dp.add_argument("--no-progress", action="store_true", help="no progress bar")
    dp.set_defaults(run=run)


def experiment_from_args(args: argparse.Namespace, period_s: float) -> ExperimentConfig:
    """The :class:`ExperimentConfig` of parsed arguments for a preset of period ``period_s``."""
    deviation_ms = 0.0 if args.clock_deviation_ms is None else float(args.clock_deviation_ms)
    latency_ms = args.latency_ms
    if latency_ms is None:
        latency_ms = DEFAULT_LATE_MS if args.clock_deviation_ms is not None else 0.0
    if not (math.isfinite(latency_ms) and latency_ms >= 0):
        raise ValueError(f"--latency-ms: expected a number >= 0, got {latency_ms}")
    frames = round(latency_ms / 1e3 / period_s)
    return ExperimentConfig(noise_std=float(args.noise_std), attack=args.attack,
                            latency_frames=frames, clock_deviation_s=deviation_ms / 1e3,
                            buffer_size=max(5, frames + 1),
                            fusion=FusionConfig(method=args.fusion))


def format_table(report: SystemsReport) -> str:
    """The AP table as text, one row per system."""
    table = report.table()
    keys = list(next(iter(table.values())))
    header = ["system", *[f"AP@{int(k[2:]) / 100:g}" for k in keys], "detections"]
    rows = [[name, *[("-" if not math.isfinite(v) else f"{v:.3f}") for v in row.values()],
             str(report.ap[name].n_detections)] for name, row in table.items()]
    widths = [max(len(str(r[k])) for r in [header, *rows]) for k in range(len(header))]
    lines = ["  ".join(str(c).ljust(w) if k == 0 else str(c).rjust(w)
                       for k, (c, w) in enumerate(zip(r, widths, strict=True)))
             for r in [header, *rows]]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def report_json(report: SystemsReport, settings: dict) -> dict:
    """``{"systems": {...}, "config": {...}, "counts": {...}}``; NaN becomes None."""
    def clean(v: float) -> float | None:
        return v if math.isfinite(v) else None

    cfg = dataclasses.asdict(report.config)
    return {
        "systems": {name: {k: clean(v) for k, v in row.items()}
                    for name, row in report.table().items()},
        "config": {**settings, **cfg},
        "counts": {"cases": report.n_cases, "messages": report.n_messages,
                   "freealign_accepted": report.n_freealign_accepted,
                   "freealign_wrong": report.n_freealign_wrong,
                   "link_accepted": report.n_link_accepted,
                   "link_wrong": report.n_link_wrong,
                   "tracked_used": report.n_tracked_used,
                   "tracked_wrong": report.n_tracked_wrong,
                   "coalign_refined": report.n_coalign_refined, "spoofed": report.n_spoofed,
                   "ground_truth": report.ap["single"].n_gt,
                   "freealign_latency_correct": clean(report.freealign_latency_correct)},
    }


def run(args: argparse.Namespace) -> int:
    """Run ``freealign eval detection``; print the table; return 0.

    Raises:
        ValueError: bad arguments (exit status 2 from the command line).
    """
    from freealign.sim import make_config, simulate

    if args.frames < 1:
        raise ValueError(f"--frames: expected an integer >= 1, got {args.frames}")
    sim_cfg = make_config(args.preset)
    experiment = experiment_from_args(args, sim_cfg.frame_period_s)
    if args.json is not None:
        check_output_file(args.json, "--json")
    require_extra("eval detection", "sim")
    frames = list(simulate(sim_cfg, n_frames=args.frames, rng=args.seed))
    report = run_systems(frames, experiment, period_s=sim_cfg.frame_period_s,
                         limits_m=sim_cfg.gt_limits_m, rng=args.seed,
                         progress=not args.no_progress)
    if report.n_cases == 0:
        raise ValueError(f"preset {args.preset}: no (frame, ego) case with a collaborator and "
                         f"{experiment.buffer_size} frames of history in {args.frames} frames")
    print(f"preset {args.preset}, {args.frames} frames (seed {args.seed}): {report.n_cases} "
          f"(frame, ego) cases, {report.n_messages} messages, "
          f"{report.ap['single'].n_gt} ground-truth boxes; noise sigma {args.noise_std:g}, "
          f"attack {args.attack}, latency {experiment.latency_frames} frames, clock deviation "
          f"{experiment.clock_deviation_s * 1e3:g} ms")
    print(format_table(report))
    print(f"FreeAlign's link trackers accepted {report.n_link_accepted} messages, "
          f"{report.n_link_wrong} of them more than 3 m wrong; frame by frame it accepted "
          f"{report.n_freealign_accepted} messages, "
          f"{report.n_freealign_wrong} of them more than 3 m wrong; with the pose tracker "
          f"{report.n_tracked_used} were fused, {report.n_tracked_wrong} more than 3 m wrong; "
          f"the CoAlign-style refinement moved {report.n_coalign_refined}; "
          f"{report.n_spoofed} spoofed")
    if args.json is not None:
        settings = {"preset": args.preset, "frames": args.frames, "seed": args.seed,
                    "limits_m": list(sim_cfg.gt_limits_m), "period_s": sim_cfg.frame_period_s}
        args.json.write_text(json.dumps(report_json(report, settings), indent=2,
                                        allow_nan=False) + "\n")
        print(f"wrote {args.json}")
    return 0


def demo_fusion(source: Path, out: Path, *, noise_std: float = 2.0, seed: int = 0) -> int:
    """``freealign demo --fusion``: fuse every agent of the V2X-Sim frames at ``source`` into
    each ego by noisy GNSS poses (``noise_std``, m and deg), FreeAlign and the true pose; print
    AP@0.5 per system over all (frame, ego) cases and draw the case where FreeAlign accepted
    the most collaborators to ``out``."""
    import numpy as np

    from freealign.datasets import load_v2xsim
    from freealign.evaluation.detection import APAccumulator
    from freealign.fusion.systems import fuse_frame
    from freealign.geometry import SE2
    from freealign.plotting.fusion import FusionPanel, save_fusion_plot

    frames = [f for f in load_v2xsim(source) if len(f.agents) >= 2]
    if not frames:
        raise ValueError(f"{source}: no frame with two or more agents")
    rng = np.random.default_rng(seed)
    acc: dict[str, APAccumulator] = {}
    best = None
    for frame in frames:
        for ego_id in sorted(frame.agents):
            ff = fuse_frame(frame, ego_id, noise_std=noise_std, rng=rng)
            gt = frame.agents[ego_id].gt_boxes
            for name, res in ff.fused.items():
                acc.setdefault(name, APAccumulator((0.5,))).add(
                    res.detections.boxes, res.detections.scores, gt)
            key = (sum(ff.accepted.values()), len(gt))
            if best is None or key > best[0]:
                best = (key, frame, ff)
    print(f"{len(frames)} frames of {source}: every agent as the ego, the others fused; GNSS "
          f"noise sigma {noise_std:g} m / deg")
    for name, a in acc.items():
        r = a.result()
        print(f"  {name:16s} AP@0.5 {r.ap[0.5]:.3f}  ({r.n_detections} boxes, {r.n_gt} truths)")
    _, frame, ff = best
    ego = frame.agents[ff.ego_id]
    collab_id = max((a for a in ff.accepted if ff.accepted[a]),
                    key=lambda a: len(frame.agents[a].boxes), default=min(ff.accepted))
    collab = frame.agents[collab_id]
    positions = np.array([[0.0, 0.0, 0.0]] + [
        [SE2.from_matrix(T).x, SE2.from_matrix(T).y, SE2.from_matrix(T).yaw]
        for T in ff.T_true.values()])

    def fused_panel(name: str, title: str) -> FusionPanel:
        res = ff.fused[name]
        return FusionPanel(title, res.detections.boxes, ego.gt_boxes, res.source, positions)

    n_ok = sum(ff.accepted.values())
    panels = [
        FusionPanel(f"ego {ff.ego_id}: own view", ego.boxes, ego.gt_boxes),
        FusionPanel(f"collaborator {collab_id}: own view", collab.boxes, collab.gt_boxes),
        fused_panel("late_gnss", f"fused by GNSS (sigma {noise_std:g} m / deg)"),
        fused_panel("late_freealign", f"fused by FreeAlign ({n_ok}/{len(ff.accepted)} "
                                      "messages accepted)"),
    ]
    path = save_fusion_plot(out, panels, title=f"scene {frame.scene} frame {frame.frame}")
    print(f"picture: scene {frame.scene} frame {frame.frame} ego {ff.ego_id} -> {path}")
    return 0
