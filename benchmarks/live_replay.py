"""The live runtime's targets (issue 14): ``freealign replay`` runs through real node processes.

One opv2v drive of ``--frames`` frames with 4 agents (and a second scene, the attackers'
foreign street) is simulated once; every run replays it (its first N agents) with clocks off by
up to 200 ms, 50-150 ms relay latency, 10 % loss and 2 % corrupted messages:

* ``target``: 4 agents in real time;
* ``scale``: 2 and 3 agents in real time (how many this machine keeps up with);
* ``slow``: 4 agents at ``--slowdown`` times slower than real time (what the nodes compute when
  the CPU suffices; the pose latency stays processing time);
* ``attack``: 4 agents, the last one a foreign-layout or a replay attacker, at ``--slowdown``.

Targets: 0 node crashes, every corrupted message counted and dropped, 0 false accepts, recall
>= 0.90 of solvable link-frames, pose latency p99 <= 100 ms; no node accepts an attacker.
Writes ``results/live_replay.json`` and ``.md``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import tempfile
from pathlib import Path

from _common import fmt, machine_info, machine_markdown, markdown_table, verdict, write_results

from freealign.live.replay import ReplayConfig, replay

RUNS = ("target", "scale", "slow", "attack")
CONDITIONS = {"clock_offset_ms": 200.0, "latency_ms": (50.0, 150.0), "loss": 0.1,
              "malformed": 0.02}


def _meets(r: dict) -> dict[str, bool]:
    return {"crashes": r["node_crashes"] == 0,
            "malformed": r["malformed_dropped"] == r["malformed_expected"],
            "false_accepts": r["false_accepts"] == 0, "recall": r["recall"] >= 0.90,
            "latency": r["pose_latency_ms_p99"] <= 100.0,
            "attacker": r["attacker_accepts"] == 0}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--slowdown", type=float, default=4.0)
    parser.add_argument("--runs", default=",".join(RUNS),
                        help=f"comma-separated subset of {','.join(RUNS)}")
    args = parser.parse_args()
    wanted = args.runs.split(",")
    from freealign.sim import simulate
    from freealign.sim.io import write_scenes

    plan = []
    if "target" in wanted:
        plan.append(("target: 4 agents, real time", 4, 1.0, None))
    if "scale" in wanted:
        plan += [(f"scale: {n} agents, real time", n, 1.0, None) for n in (2, 3)]
    if "slow" in wanted:
        plan.append((f"4 agents, {args.slowdown:g}x slower", 4, args.slowdown, None))
    if "attack" in wanted:
        plan += [(f"{a} attacker, 4 agents, {args.slowdown:g}x slower", 4, args.slowdown, a)
                 for a in ("foreign-layout", "replay")]
    results = []
    with tempfile.TemporaryDirectory(prefix="freealign-live-bench-") as tmp:
        frames = simulate("opv2v", n_frames=2 * args.frames, rng=args.seed,
                          frames_per_scene=args.frames, n_vehicle_agents=(4, 4),
                          comm_range_m=None)
        list(write_scenes(frames, tmp))
        for name, agents, slowdown, attack in plan:
            config = ReplayConfig(preset="opv2v", agents=agents, frames=args.frames,
                                  seed=args.seed, attack=attack, slowdown=slowdown,
                                  **CONDITIONS)
            report = replay(config, scenes=Path(tmp), progress=True)
            report["run"] = name
            report["meets"] = _meets(report)
            results.append(report)
    rows = [[r["run"], r["node_crashes"], f"{r['malformed_dropped']} / {r['malformed_expected']}",
             f"{r['correct_accepts']} / {r['solvable_link_frames']}", fmt(r["recall"], 3),
             r["false_accepts"], r["attacker_accepts"] if r["attacker"] else "-",
             fmt(r["pose_latency_ms_p50"], 1), fmt(r["pose_latency_ms_p99"], 1),
             r["superseded_dropped"], fmt(r["ap50_live"], 3), fmt(r["ap50_offline"], 3),
             " ".join(fmt(x, 2) for x in r["load_average_before"])] for r in results]
    table = markdown_table(
        ["run", "crashes", "malformed dropped / sent x receivers", "correct / solvable",
         "recall", "false accepts", "attacker accepts", "latency p50 ms", "latency p99 ms",
         "superseded", "AP50 live", "AP50 offline", "load before"], rows)
    lines = ["# Live replay (issue 14 targets)", "",
             (f"opv2v, {args.frames} frames at 10 Hz, clocks off by up to 200 ms, 50-150 ms "
             "latency, 10 % loss, 2 % corrupted messages; nodes are `freealign node` "
             "processes on Zenoh (loopback, explicit endpoints)."), "", table, "",
             "Targets per run: " + "; ".join(
                 f"{r['run']}: " + ", ".join(f"{k} {verdict(v)}" for k, v in r["meets"].items())
                 for r in results), ""]
    wrong = [(r["run"], w) for r in results for w in r["false_accept_records"]]
    if wrong:
        lines += ["False accepts: " + "; ".join(
            f"{run}: {w['agent']} <- {w['collaborator']} message {w['seq']} on own frame "
            f"{w['ego_seq']}, {w['error_m']:.1f} m off (lag {w['lag_frames']} frames, "
            f"{w['frames_tracked']} frames tracked)" for run, w in wrong), ""]
    lines.append(machine_markdown(machine_info()))
    write_results("live_replay", {"machine": machine_info(), "runs": results},
                  "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
