"""Detection AP of the collaborative perception systems under pose noise, localization attack
and clock deviation, side by side on the same simulated frames.

Three experiments on one set of frames of a ``freealign.sim`` preset (every agent in turn the
ego, every other agent a collaborator; AP@0.3 / 0.5 / 0.7 in the ego frame over the preset's
range, detections ranked over the whole run):

1. pose noise: the reported poses carry Gaussian noise sigma in {0, 0.5, 1, 2, 4, 8} (m for x
   and y, deg for yaw, on every agent, CoAlign's noise model), messages synchronous;
2. localization attack: one agent per scene spoofs its pose (``offset``: +25 m, -15 m, 30 deg;
   ``ego_pose``: replays the ego's), on top of 0.2 m / 0.2 deg noise;
3. clock deviation: every message is 400 ms old; the timestamps' latency is off by
   {0, 100, 200, 300} ms; compensated with the true pose and the deviated latency, with
   FreeAlign's pose and the deviated latency, and with FreeAlign's own lag estimate; plus the
   same frames without compensation.

Targets (the issue): with FreeAlign, AP@0.5 at sigma = 8 within 0.02 of the true-pose upper
bound and above single-agent; under attack likewise.

    python benchmarks/detection.py --preset opv2v --frames 200
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before numpy is imported (docs/design.md section 5)

import argparse
import time
from pathlib import Path

import numpy as np
from _common import (
    RESULTS_DIR,
    fmt,
    machine_info,
    machine_markdown,
    markdown_table,
    verdict,
    write_results,
)

from freealign.align import AlignConfig
from freealign.fusion.systems import SYSTEMS, ExperimentConfig, SystemsReport, run_systems
from freealign.temporal.link import LinkConfig

SIGMAS = (0.0, 0.5, 1.0, 2.0, 4.0, 8.0)
ATTACKS = ("none", "offset", "ego_pose")
DEVIATIONS_MS = (0.0, 100.0, 200.0, 300.0)
LATENCY_MS = 400.0
ATTACK_NOISE = 0.2
TOLERANCE = 0.02
CLOCK_SYSTEMS = ("single", "late_true_pose", "late_freealign_timestamp", "late_freealign",
                 "late_freealign_frame")
COLOURS = {"single": "tab:blue", "late_gnss": "tab:orange", "late_freealign": "tab:green",
           "late_freealign_frame": "tab:cyan", "late_freealign_tracked": "tab:red", "late_true_pose": "tab:purple",
           "coalign_like": "tab:brown", "late_freealign_timestamp": "tab:olive"}


def _counts(rep: SystemsReport) -> dict:
    return {"cases": rep.n_cases, "messages": rep.n_messages,
            "freealign_accepted": rep.n_freealign_accepted,
            "freealign_wrong": rep.n_freealign_wrong, "link_accepted": rep.n_link_accepted,
            "link_wrong": rep.n_link_wrong, "tracked_used": rep.n_tracked_used,
            "tracked_wrong": rep.n_tracked_wrong,
            "coalign_refined": rep.n_coalign_refined, "spoofed": rep.n_spoofed,
            "freealign_latency_correct": rep.freealign_latency_correct,
            "link_latency_correct": rep.link_latency_correct,
            "ground_truth": next(iter(rep.ap.values())).n_gt}


def _target(rep: SystemsReport, system: str = "late_freealign") -> dict:
    t = rep.table()
    fa, upper, single = t[system]["ap50"], t["late_true_pose"]["ap50"], t["single"]["ap50"]
    return {"system": system, "ap50": fa, "upper_bound_ap50": upper, "single_ap50": single,
            "gap_to_upper": upper - fa, "met": bool(upper - fa <= TOLERANCE and fa > single)}


def _plot(path: Path, noise: dict[float, SystemsReport], clock: dict[float, SystemsReport],
          stale: SystemsReport, title: str) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(15, 4.4), layout="constrained")
    axes = fig.subplots(1, 3)
    for ax, key in zip(axes[:2], ("ap30", "ap50"), strict=True):
        for name in SYSTEMS:
            ax.plot(SIGMAS, [noise[s].table()[name][key] for s in SIGMAS], marker="o",
                    label=name, color=COLOURS[name])
        ax.set_xscale("symlog", linthresh=0.5)
        ax.set_xticks(SIGMAS, [f"{s:g}" for s in SIGMAS])
        ax.set_xlabel("pose noise sigma (m and deg)")
        ax.set_ylabel(f"AP@0.{key[2]}")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize="small")
    ax = axes[2]
    for name in CLOCK_SYSTEMS:
        ax.plot(DEVIATIONS_MS, [clock[d].table()[name]["ap50"] for d in DEVIATIONS_MS],
                marker="o", label=name, color=COLOURS[name])
    ax.axhline(stale.table()["late_true_pose"]["ap50"], color="grey", ls="--",
               label="true pose, not compensated")
    ax.set_xlabel(f"clock deviation (ms), messages {LATENCY_MS:g} ms old")
    ax.set_ylabel("AP@0.5")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    fig.suptitle(title)
    fig.savefig(path, dpi=110)


def _ap_rows(reports: dict, label, systems) -> list[list[str]]:
    rows = []
    for key, rep in reports.items():
        t = rep.table()
        rows.append([label(key), *[f"{fmt(t[s]['ap30'], 3)} / {fmt(t[s]['ap50'], 3)} / "
                                   f"{fmt(t[s]['ap70'], 3)}" for s in systems]])
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="opv2v", help="freealign.sim preset (default opv2v)")
    parser.add_argument("--frames", type=int, default=200, help="frames to simulate")
    parser.add_argument("--frames-per-scene", type=int, default=50,
                        help="frames per SUMO scene (default 50: more scenes, more variety)")
    parser.add_argument("--seed", type=int, default=0, help="seed of scenes and poses")
    parser.add_argument("--centre-noise-m", type=float, default=None,
                        help="FreeAlign's AlignConfig.centre_noise_m (default: its default)")
    parser.add_argument("--name", default=None, help="results name (default detection[_P])")
    parser.add_argument("--fixed-noise", action="store_true",
                        help="the link trackers work at align.centre_noise_m "
                             "(LinkConfig.calibrate_noise off)")
    parser.add_argument("--fixed-miss-rate", action="store_true",
                        help="the link trackers weigh unexplained boxes at "
                             "align.acceptance.miss_rate_true (LinkConfig.calibrate_miss_rate "
                             "off)")
    parser.add_argument("--stale-nats", type=float, default=LinkConfig.stale_nats,
                        help="the link trackers' motion test (LinkConfig.stale_nats; default "
                             "off)")
    parser.add_argument("--stale-keep-nats", type=float, default=LinkConfig.stale_keep_nats,
                        help="the motion test's bar for an accepted pose that what moves once "
                             "agreed with (LinkConfig.stale_keep_nats)")
    parser.add_argument("--send-own-box", action="store_true",
                        help="every vehicle sends its own box with its detections "
                             "(ExperimentConfig.send_own_box; results name _own)")
    args = parser.parse_args(argv)
    from freealign.sim import make_config, simulate

    sim_cfg = make_config(args.preset, frames_per_scene=args.frames_per_scene)
    frames = list(simulate(sim_cfg, n_frames=args.frames, rng=args.seed))
    period, limits = sim_cfg.frame_period_s, sim_cfg.gt_limits_m
    seconds: dict[str, float] = {}

    align_cfg = (AlignConfig() if args.centre_noise_m is None
                 else AlignConfig(centre_noise_m=args.centre_noise_m))

    link_cfg = LinkConfig(align=align_cfg, calibrate_noise=not args.fixed_noise,
                          calibrate_miss_rate=not args.fixed_miss_rate,
                          stale_nats=args.stale_nats, stale_keep_nats=args.stale_keep_nats)

    def run(label: str, **kw) -> SystemsReport:
        start = time.perf_counter()
        rep = run_systems(frames, ExperimentConfig(align=align_cfg, link=link_cfg,
                                                   send_own_box=args.send_own_box, **kw),
                          period_s=period,
                          limits_m=limits,
                          rng=args.seed, progress=True)
        seconds[label] = time.perf_counter() - start
        return rep

    noise = {s: run(f"noise {s:g}", noise_std=s) for s in SIGMAS}
    attack = {a: run(f"attack {a}", noise_std=ATTACK_NOISE, attack=a) for a in ATTACKS}
    lat = round(LATENCY_MS / 1e3 / period)
    clock = {d: run(f"clock {d:g}", latency_frames=lat, clock_deviation_s=d / 1e3,
                    buffer_size=max(5, lat + 1), only=CLOCK_SYSTEMS) for d in DEVIATIONS_MS}
    stale = run("clock, no compensation", latency_frames=lat, track_frames=1,
                buffer_size=max(5, lat + 1), only=("single", "late_true_pose"))

    targets = {"noise_sigma_8": _target(noise[8.0]),
               "attack_offset": _target(attack["offset"]),
               "attack_ego_pose": _target(attack["ego_pose"]),
               "frame_noise_sigma_8": _target(noise[8.0], "late_freealign_frame"),
               "frame_attack_offset": _target(attack["offset"], "late_freealign_frame"),
               "tracked_noise_sigma_8": _target(noise[8.0], "late_freealign_tracked"),
               "tracked_attack_offset": _target(attack["offset"], "late_freealign_tracked")}
    name = args.name or (("detection" if args.preset == "opv2v" else f"detection_{args.preset}")
                         + ("_own" if args.send_own_box else ""))
    png = RESULTS_DIR / f"{name}.png"
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    _plot(png, noise, clock, stale, f"{args.preset}: {args.frames} frames, seed {args.seed}")

    info = machine_info()
    header = ["sigma", *SYSTEMS]
    sys_note = ("cells: AP@0.3 / AP@0.5 / AP@0.7. `late_freealign`: FreeAlign's pose from "
                "one LinkTracker per (scene, ego, collaborator) link fed the link's frames with "
                "both agents' odometry, a message dropped unless its link is accepted on that "
                "frame; `late_freealign_frame`: FreeAlign frame by frame, "
                "every rejected message dropped; `late_freealign_tracked`: also a pair's last "
                "accepted pose carried forward up to 2 s with both agents' odometry, where at "
                "least 3 current boxes confirm it; `coalign_like`: the reported poses refined "
                "by the agent-object pose graph (1.5 m association).")
    c0 = _counts(noise[0.0])
    lines = [
        f"# Detection AP of the collaborative systems on the `{args.preset}` preset\n",
        machine_markdown(info),
        f"\n{args.frames} frames ({args.frames_per_scene} per scene), seed {args.seed}; "
        f"{c0['cases']} (frame, ego) cases, {c0['messages']} messages, {c0['ground_truth']} "
        f"ground-truth boxes in range {list(limits)} m; BEV NMS at IoU 0.15 per class; "
        f"FreeAlign's centre_noise_m {align_cfg.centre_noise_m:g} m. "
        f"The link trackers (`late_freealign`) accepted {c0['link_accepted']} messages, "
        f"{c0['link_wrong']} of them more than 3 m wrong; "
        f"FreeAlign frame by frame accepted {c0['freealign_accepted']} messages, "
        f"{c0['freealign_wrong']} of them more than 3 m wrong; with the pose tracker "
        f"{c0['tracked_used']} were fused, {c0['tracked_wrong']} more than 3 m wrong. "
        f"Run time per experiment (s): "
        + ", ".join(f"{k} {v:.0f}" for k, v in seconds.items()) + ".\n",
        "\n## AP vs pose noise\n\n" + sys_note + "\n\n",
        markdown_table(header, _ap_rows(noise, lambda s: f"{s:g}", SYSTEMS)),
        f"\n![AP vs noise]({png.name})\n",
        f"\n## Localization attack (noise {ATTACK_NOISE} m / deg)\n\n",
        markdown_table(["attack", *SYSTEMS], _ap_rows(attack, str, SYSTEMS)),
        ("\nspoofed messages: " + ", ".join(f"{a} {attack[a].n_spoofed}" for a in ATTACKS)
         + "\n"),
        (f"\n## Clock deviation (messages {LATENCY_MS:g} ms old)\n\n"
         "`late_true_pose` and `late_freealign_timestamp` (FreeAlign's per-frame pose) "
         "compensate with the timestamps' latency (true + deviation); `late_freealign` with "
         "the lag of its link tracker (`LinkTracker.update_buffered`: the buffered ego frame "
         "the temporal search votes for; right for "
         f"{fmt(100 * clock[0.0].link_latency_correct, 1)} % of the messages it fused), "
         "`late_freealign_frame` with the per-frame temporal search's own (right for "
         f"{fmt(100 * clock[0.0].freealign_latency_correct, 1)} % of its accepted "
         "messages). Without compensation (true pose): AP "
         f"{fmt(stale.table()['late_true_pose']['ap30'], 3)} / "
         f"{fmt(stale.table()['late_true_pose']['ap50'], 3)} / "
         f"{fmt(stale.table()['late_true_pose']['ap70'], 3)}; synchronous messages (true "
         f"pose): {fmt(noise[0.0].table()['late_true_pose']['ap50'], 3)} AP@0.5.\n\n"),
        markdown_table(["deviation ms", *CLOCK_SYSTEMS],
                       _ap_rows(clock, lambda d: f"{d:g}", CLOCK_SYSTEMS)),
        "\n## Targets\n\n",
        markdown_table(
            ["case", "system", "AP@0.5", "true pose AP@0.5", "gap", "single AP@0.5",
             "verdict (gap <= 0.02 and > single)"],
            [[k, v["system"], fmt(v["ap50"], 3), fmt(v["upper_bound_ap50"], 3),
              fmt(v["gap_to_upper"], 3), fmt(v["single_ap50"], 3), verdict(v["met"])]
             for k, v in targets.items()]),
    ]
    data = {
        "machine": info, "settings": vars(args), "limits_m": list(limits),
        "seconds": seconds, "targets": targets,
        "noise": {f"{s:g}": {"ap": noise[s].table(), "counts": _counts(noise[s])}
                  for s in SIGMAS},
        "attack": {a: {"ap": attack[a].table(), "counts": _counts(attack[a])} for a in ATTACKS},
        "clock": {f"{d:g}": {"ap": clock[d].table(), "counts": _counts(clock[d])}
                  for d in DEVIATIONS_MS},
        "clock_no_compensation": {"ap": stale.table(), "counts": _counts(stale)},
    }
    write_results(name, data, "".join(lines))
    print(f"wrote {png.relative_to(RESULTS_DIR.parent.parent)}")
    if not all(np.isfinite(v["ap50"]) for v in targets.values()):
        print("warning: some AP is undefined (no ground truth)")


if __name__ == "__main__":
    main()
