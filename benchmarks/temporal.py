"""Lag recovery from the ego's frame buffer on simulated scenes, and its cost.

For every frame t >= 4 of a ``freealign.sim`` preset, the ego (agent "1") holds its frames
t, t-1, ..., t-4 with the true odometry; each other agent's message is taken from frame t - k,
k drawn uniformly in 0..4 (seeded). Reported: pairs, solvable (n_common >= 3 at the message's
frame), accepted, correct (accepted and translation error <= 3 m), sync accuracy (correct lag
among correct solvable cases whose lag is observable, and among all correct ones), false
accepts, and the time of one ``align_temporal`` call against one ``align`` on the matched frame,
side by side. A 5-frame search targets <= 3x one ``align()``.

    python benchmarks/temporal.py --preset opv2v --frames 200
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before numpy is imported (DESIGN.md section 5)

import argparse
import time

import numpy as np
from _common import machine_info, machine_markdown, markdown_table, write_results
from tqdm import tqdm

from freealign import align, align_temporal
from freealign.geometry import se2_from_4x4, se2_inverse
from freealign.metrics import count_common, pose_error

BUFFER = 5
EGO = "1"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="opv2v", help="freealign.sim preset (default opv2v)")
    parser.add_argument("--frames", type=int, default=200, help="frames to simulate")
    parser.add_argument("--seed", type=int, default=0, help="seed of the scenes and the lags")
    args = parser.parse_args(argv)
    from freealign.sim import generate

    frames = list(generate(args.preset, n_frames=args.frames, rng=args.seed))
    rng = np.random.default_rng(args.seed)
    period = None
    rows = []
    for t in tqdm(range(BUFFER - 1, len(frames)), desc="frames", unit="frame"):
        window = frames[t - BUFFER + 1:t + 1][::-1]
        if len({f.scene for f in window}) != 1 or any(EGO not in f.agents for f in window):
            continue
        if period is None and window[0].time_s is not None and window[1].time_s is not None:
            period = window[0].time_s - window[1].time_s
        poses = [se2_from_4x4(f.agents[EGO].T_global_from_agent) for f in window]
        odometry = [se2_inverse(poses[0]) @ P for P in poses]
        history = [f.agents[EGO].boxes for f in window]
        for aid in sorted(window[0].agents):
            if aid == EGO or any(aid not in f.agents for f in window):
                continue
            k = int(rng.integers(0, BUFFER))
            message = window[k].agents[aid]
            T_true = se2_inverse(poses[0]) @ se2_from_4x4(message.T_global_from_agent)
            T_k = se2_inverse(poses[k]) @ se2_from_4x4(message.T_global_from_agent)
            n_common = count_common(history[k][:, :2], message.boxes[:, :2], T_k)
            start = time.perf_counter()
            res = align_temporal(history, message.boxes, odometry, period_s=period or 0.1,
                                 ego_labels_history=[f.agents[EGO].labels for f in window],
                                 collab_labels=message.labels)
            ms_temporal = (time.perf_counter() - start) * 1e3
            start = time.perf_counter()
            align(history[k], message.boxes, ego_labels=window[k].agents[EGO].labels,
                  collab_labels=message.labels)
            ms_single = (time.perf_counter() - start) * 1e3
            dt = pose_error(res.transform, T_true)[0] if res.success else float("inf")
            rows.append({"k": k, "n_common": n_common, "accepted": res.success, "lag": res.lag,
                         "observable": res.lag_observable, "error_m": dt,
                         "ms_temporal": ms_temporal, "ms_single": ms_single})
    solvable = [r for r in rows if r["n_common"] >= 3]
    correct = [r for r in rows if r["accepted"] and r["error_m"] <= 3.0 and r["n_common"] >= 3]
    observable = [r for r in correct if r["observable"]]
    false_accepts = [r for r in rows if r["accepted"] and not (r["error_m"] <= 3.0
                                                               and r["n_common"] >= 3)]
    wrong_pose = [r for r in rows if r["accepted"] and r["error_m"] > 3.0]
    ratio = [r["ms_temporal"] / r["ms_single"] for r in rows]

    def share(part, whole):
        return f"{100.0 * part / whole:.1f} %" if whole else "–"

    table = markdown_table(
        ["measure", "value"],
        [["cases (ego, message)", str(len(rows))],
         ["solvable (n_common >= 3 at the message frame)", str(len(solvable))],
         ["recall (correct / solvable)", share(len(correct), len(solvable))],
         ["false accepts (all cases; DESIGN.md section 5: wrong, or accepted unsolvable)",
          f"{len(false_accepts)} ({share(len(false_accepts), len(rows))})"],
         ["... of which the pose is more than 3 m wrong", str(len(wrong_pose))],
         ["correct cases with an observable lag", share(len(observable), len(correct))],
         ["sync accuracy, observable correct cases",
          share(sum(r["lag"] == r["k"] for r in observable), len(observable))],
         ["sync accuracy, all correct cases",
          share(sum(r["lag"] == r["k"] for r in correct), len(correct))],
         ["align_temporal ms median / p95",
          f"{np.median([r['ms_temporal'] for r in rows]):.2f} / "
          f"{np.percentile([r['ms_temporal'] for r in rows], 95):.2f}" if rows else "–"],
         ["align ms median (the message's own frame)",
          f"{np.median([r['ms_single'] for r in rows]):.2f}" if rows else "–"],
         ["cost ratio, median of per-case ratios (target <= 3x)",
          f"{np.median(ratio):.2f}x" if rows else "–"]])
    info = machine_info()
    text = (f"# Temporal alignment on the `{args.preset}` preset\n{machine_markdown(info)}\n"
            f"{args.frames} frames, seed {args.seed}, buffer {BUFFER} frames, period "
            f"{period} s; message lag k uniform in 0..{BUFFER - 1}.\n\n{table}\n")
    write_results("temporal", {"machine": info, "settings": vars(args), "rows": rows}, text)


if __name__ == "__main__":
    main()
