"""The synchronization table: lag and clock offset from the ego's frame buffer, and its cost.

For every frame t >= 4 of a ``freealign.sim`` preset (or of the V2X-Sim scenes with ``--data``:
the test split's by default, ``--split tune`` for tuning work),
the ego holds its frames t, t-1, ..., t-4 with the true odometry and its own frame timestamps;
each other agent's message is taken from frame t - k, k drawn uniformly in 0..4 (seeded).

Truth: the message's capture time minus the ego's current capture time (the simulator's clocks:
capture jitter included; V2X-Sim: -k * 0.2 s). A case *carries timing information* ("moving")
when at least one of its common detections belongs to an object that moves (> 1 m/s, from the
ego's ground truth in consecutive frames).

Reported, docs/design.md section 5: cases, solvable (n_common >= 3 at the message's frame), recall,
false accepts (accepted and wrong, or accepted unsolvable) and the poses more than 3 m wrong;
*sync accuracy* = correct lag among accepted solvable cases (all, and moving ones); mean
|delta t| (ms) of ``clock_offset_s`` with the sub-frame estimate and of the matched frame's time
alone; how often ``clock_offset_std_s`` covers the error (within two standard deviations,
95 % if calibrated; cases with a correct pose, by ``lag_observable``); and the time of one
``align_temporal`` call against one ``align`` on the message's own frame, side by side
(target <= 3x). Targets: sync >= 95 % on moving cases, mean |delta t| <= 10 ms
with the sub-frame estimate, false accepts <= 0.5 % of all cases.

    python benchmarks/temporal.py --preset opv2v --frames 300
    python benchmarks/temporal.py --preset dair --frames 300
    python benchmarks/temporal.py --data ../shared/data/v2xsim --stride 3
    python benchmarks/temporal.py --data ../shared/data/v2xsim --stride 3 --split tune
    python benchmarks/temporal.py --preset opv2v --set max_miss_rate=None --name temporal_opv2v_off
    python benchmarks/temporal.py --preset opv2v --send-own-box   # results/temporal_opv2v_own.*
    python benchmarks/temporal.py --preset dair --frames 600 --seed 1 --motion-decides-std-s 0 \
        --name temporal_dair_seed1_off   # the tuning record of MOTION_DECIDES_STD_S

``--set KEY=VALUE`` changes an :class:`freealign.AlignConfig` field for both searches, as in
``trust.py``; ``--motion-decides-std-s S`` the temporal search's ``MOTION_DECIDES_STD_S`` (0:
the frame with the most evidence wherever the motion does not make the lag observable).
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before numpy is imported (docs/design.md section 5)

import argparse
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from itertools import groupby
from pathlib import Path

import numpy as np
from _common import (
    DEFAULT_DATA,
    RESULTS_DIR,
    machine_info,
    machine_markdown,
    markdown_table,
    shown_path,
    write_results,
)
from tqdm import tqdm
from trust import config_from

from freealign import AlignConfig, align, align_temporal
from freealign.datasets import AgentFrame
from freealign.datasets.cases import common_correspondences, count_common
from freealign.evaluation.splits import sending_own_box, v2xsim_files
from freealign.geometry import pose_error, se2_from_4x4, se2_inverse
from freealign.temporal import search as temporal_search
from freealign.temporal.tracks import associate_frames

BUFFER = 5
MOVING_MPS = 1.0
V2XSIM_PERIOD_S = 0.2


@dataclass(frozen=True)
class Window:
    """``BUFFER`` consecutive frames of one scene, newest first, with capture times (s)."""

    agents: list[dict[str, AgentFrame]]
    capture_s: list[dict[str, float]]
    period_s: float
    name: str


def sim_windows(preset: str, n_frames: int, seed: int, send_own_box: bool = False
                ) -> Iterator[Window]:
    """The windows of a simulated preset; ``send_own_box``: every vehicle agent's boxes
    (the ego's buffered frames and the messages) carry its own box
    (:func:`freealign.evaluation.splits.sending_own_box`)."""
    from freealign.sim import simulate

    frames = list(simulate(preset, n_frames=n_frames, rng=seed))
    for t in range(BUFFER - 1, len(frames)):
        w = frames[t - BUFFER + 1:t + 1][::-1]
        if len({f.frame.scene for f in w}) != 1:
            continue
        agents = [f.frame.agents for f in w]
        if send_own_box:
            agents = [{a: sending_own_box(v) for a, v in frame.items()} for frame in agents]
        yield Window(agents,
                     [{a: tr.capture_time_s for a, tr in f.truth.items()} for f in w],
                     period_s=round(w[0].time_s - w[1].time_s, 6),
                     name=f"{preset} scene {w[0].frame.scene} frame {w[0].frame.frame}")


def data_windows(files: Sequence[Path], stride: int) -> Iterator[Window]:
    """The windows of the V2X-Sim scene ``files``, every ``stride``-th."""
    from freealign.datasets import load_v2xsim

    frames = [f for path in files for f in load_v2xsim(path)]
    for _, group in groupby(frames, key=lambda f: f.scene):
        scene = sorted(group, key=lambda f: f.frame)
        for t in range(BUFFER - 1, len(scene), stride):
            w = scene[t - BUFFER + 1:t + 1][::-1]
            if w[0].frame - w[-1].frame != BUFFER - 1:
                continue
            yield Window([f.agents for f in w],
                         [dict.fromkeys(f.agents, -k * V2XSIM_PERIOD_S) for k, f in enumerate(w)],
                         period_s=V2XSIM_PERIOD_S, name=f"v2xsim scene {w[0].scene} "
                                                        f"frame {w[0].frame}")


def _moving_gt(ego: list[AgentFrame], k: int, period_s: float) -> np.ndarray:
    """``(G,)`` whether each ground-truth object of ego frame k moves faster than MOVING_MPS."""
    j = k - 1 if k > 0 else k + 1
    Pk = se2_from_4x4(ego[k].T_global_from_agent)
    Pj = se2_from_4x4(ego[j].T_global_from_agent)
    gk = ego[k].gt_boxes[:, :2] @ Pk[:2, :2].T + Pk[:2, 2]
    gj = ego[j].gt_boxes[:, :2] @ Pj[:2, :2].T + Pj[:2, 2]
    gate = 40.0 * period_s
    pairs = associate_frames(gk, gj, gate_m=gate, labels_a=ego[k].gt_labels,
                             labels_b=ego[j].gt_labels)
    speed = np.zeros(len(gk))
    speed[pairs[:, 0]] = np.linalg.norm(gk[pairs[:, 0]] - gj[pairs[:, 1]], axis=1) / period_s
    return speed > MOVING_MPS


def _has_moving_common(ego: list[AgentFrame], k: int, message: AgentFrame, T_k: np.ndarray,
                       period_s: float) -> bool:
    common = common_correspondences(ego[k].boxes[:, :2], message.boxes[:, :2], T_k)
    if len(common) == 0 or len(ego[k].gt_boxes) == 0:
        return False
    moving = _moving_gt(ego, k, period_s)
    det = ego[k].boxes[common[:, 0], :2]
    d = np.linalg.norm(det[:, None] - ego[k].gt_boxes[None, :, :2], axis=-1)
    nearest = d.argmin(axis=1)
    return bool((moving[nearest] & (d.min(axis=1) <= 1.0)).any())


def run_window(w: Window, ego_id: str, rng: np.random.Generator,
               config: AlignConfig | None = None) -> list[dict]:
    ego = [a[ego_id] for a in w.agents]
    poses = [se2_from_4x4(a.T_global_from_agent) for a in ego]
    odometry = [se2_inverse(poses[0]) @ P for P in poses]
    ego_times = np.array([c[ego_id] for c in w.capture_s])
    history = [a.boxes for a in ego]
    rows = []
    for aid in sorted(w.agents[0]):
        if aid == ego_id or any(aid not in a for a in w.agents):
            continue
        k = int(rng.integers(0, BUFFER))
        message = w.agents[k][aid]
        T_true = se2_inverse(poses[0]) @ se2_from_4x4(message.T_global_from_agent)
        T_k = se2_inverse(poses[k]) @ se2_from_4x4(message.T_global_from_agent)
        n_common = count_common(history[k][:, :2], message.boxes[:, :2], T_k)
        true_dt = w.capture_s[k][aid] - ego_times[0]
        start = time.perf_counter()
        res = align_temporal(history, message.boxes, odometry, period_s=w.period_s,
                             ego_times_s=ego_times, ego_labels_history=[a.labels for a in ego],
                             collab_labels=message.labels, config=config)
        ms_temporal = (time.perf_counter() - start) * 1e3
        start = time.perf_counter()
        single = align(history[k], message.boxes, ego_labels=ego[k].labels,
                       collab_labels=message.labels, config=config)
        ms_single = (time.perf_counter() - start) * 1e3
        error_m = pose_error(res.transform, T_true)[0] if res.success else float("inf")
        rows.append({
            "case": f"{w.name} ego {ego_id} collab {aid}", "k": k, "n_common": n_common,
            "moving": _has_moving_common(ego, k, message, T_k, w.period_s),
            "true_dt_s": true_dt, "accepted": res.success, "lag": res.lag, "matched_frame": res.matched_frame,
            "observable": res.lag_observable, "offset_s": res.clock_offset_s,
            "offset_std_s": res.clock_offset_std_s,
            "frame_offset_s": float(ego_times[res.matched_frame] - ego_times[0]) if res.success else None,
            "single_correct": bool(single.success and pose_error(single.transform, T_k)[0] <= 3.0),
            "error_m": error_m, "ms_temporal": ms_temporal, "ms_single": ms_single})
    return rows


def _share(part: int, whole: int) -> str:
    return f"{100.0 * part / whole:.1f} % ({part}/{whole})" if whole else "–"


def _mean_ms(values: list[float]) -> str:
    return f"{1e3 * float(np.mean(values)):.1f}" if values else "–"


def _covered(subset: list[dict]) -> str:
    """The share of ``subset`` whose clock-offset error is within two reported standard
    deviations (95 % for a calibrated Gaussian)."""
    inside = sum(abs(r["offset_s"] - r["true_dt_s"]) <= 2.0 * r["offset_std_s"] for r in subset)
    return _share(inside, len(subset))


def _worst_scene(rows: list[dict]) -> str:
    """The scene of lowest recall and the scene of lowest sync accuracy on moving cases, each
    with its rate (scenes with solvable cases; "–" for a run of one scene)."""
    scenes = sorted({r["case"].split(" frame ")[0] for r in rows})
    if len(scenes) < 2:
        return "– (one scene)"
    recall, sync = {}, {}
    for scene in scenes:
        solvable = [r for r in rows if r["case"].startswith(scene + " ") and r["n_common"] >= 3]
        right = [r for r in solvable if r["accepted"] and r["error_m"] <= 3.0]
        moving = [r for r in right if r["moving"]]
        if solvable:
            recall[scene] = (len(right) / len(solvable), len(right), len(solvable))
        if moving:
            sync[scene] = (np.mean([r["lag"] == r["k"] for r in moving]),
                           sum(r["lag"] == r["k"] for r in moving), len(moving))
    parts = []
    for rates in (recall, sync):
        scene = min(rates, key=lambda name: rates[name][0])
        parts.append(f"{scene.split()[-1]}: {_share(*rates[scene][1:])}")
    return " / ".join(parts)


def summary_table(rows: list[dict]) -> str:
    solvable = [r for r in rows if r["n_common"] >= 3]
    acc_solv = [r for r in solvable if r["accepted"]]
    correct = [r for r in acc_solv if r["error_m"] <= 3.0]
    false_accepts = [r for r in rows if r["accepted"] and not (r["error_m"] <= 3.0
                                                               and r["n_common"] >= 3)]
    wrong = [r for r in rows if r["accepted"] and r["error_m"] > 3.0]
    moving = [r for r in acc_solv if r["moving"]]
    observable = [r for r in acc_solv if r["observable"]]
    ratio = [r["ms_temporal"] / r["ms_single"] for r in rows]
    obs_correct = [r for r in correct if r["observable"]]
    unobs_finite = [r for r in correct if not r["observable"] and np.isfinite(r["offset_std_s"])]

    both = [(r["accepted"] and r["error_m"] <= 3.0, r["single_correct"]) for r in solvable]

    def dt_err(subset, key):
        return [abs(r[key] - r["true_dt_s"]) for r in subset]

    return markdown_table(["measure", "value"], [
        ["cases (ego, message)", str(len(rows))],
        ["solvable (n_common >= 3 at the message frame)", str(len(solvable))],
        ["... carrying timing information (a moving common object)",
         _share(sum(r["moving"] for r in solvable), len(solvable))],
        ["recall (correct / solvable)", _share(len(correct), len(solvable))],
        [("... single-frame `align` with the message's own frame (told the lag; thresholds "
          "not raised by ln L)"),
         _share(sum(r["single_correct"] for r in solvable), len(solvable))],
        ["... solvable cases only the temporal search / only `align` / neither gets right",
         " / ".join(str(sum(pair == want for pair in both))
                    for want in ((True, False), (False, True), (False, False)))],
        ["worst scene: recall / sync accuracy, moving", _worst_scene(rows)],
        ["false accepts (all cases: wrong, or accepted unsolvable)",
         _share(len(false_accepts), len(rows))],
        ["... of which the pose is more than 3 m wrong", str(len(wrong))],
        ["sync accuracy: correct lag, accepted solvable cases",
         _share(sum(r["lag"] == r["k"] for r in acc_solv), len(acc_solv))],
        ["sync accuracy, moving cases (target >= 95 %)",
         _share(sum(r["lag"] == r["k"] for r in moving), len(moving))],
        ["sync accuracy, cases flagged observable",
         _share(sum(r["lag"] == r["k"] for r in observable), len(observable))],
        ["accepted solvable cases flagged observable", _share(len(observable), len(acc_solv))],
        ["mean abs dt ms, sub-frame estimate, accepted solvable",
         _mean_ms(dt_err(acc_solv, "offset_s"))],
        ["mean abs dt ms, sub-frame estimate, moving (target <= 10 ms)",
         _mean_ms(dt_err(moving, "offset_s"))],
        ["mean abs dt ms, matched frame's time only, moving",
         _mean_ms(dt_err(moving, "frame_offset_s"))],
        ["mean abs dt ms, sub-frame estimate, flagged observable",
         _mean_ms(dt_err(observable, "offset_s"))],
        ["clock_offset_std_s covers the error (abs dt <= 2 std), correct, observable",
         _covered(obs_correct)],
        ["... correct, not observable, finite std", _covered(unobs_finite)],
        ["... correct, not observable, infinite std (nothing constrains the offset)",
         str(sum(not np.isfinite(r["offset_std_s"]) for r in correct if not r["observable"]))],
        ["align_temporal ms median / p95",
         f"{np.median([r['ms_temporal'] for r in rows]):.2f} / "
         f"{np.percentile([r['ms_temporal'] for r in rows], 95):.2f}" if rows else "–"],
        ["align ms median (the message's own frame)",
         f"{np.median([r['ms_single'] for r in rows]):.2f}" if rows else "–"],
        ["cost ratio, median / mean of per-case ratios (target <= 3x)",
         f"{np.median(ratio):.2f}x / {np.mean(ratio):.2f}x" if rows else "–"],
    ])


def timing_plot(rows: list[dict], path: Path, title: str) -> None:
    """Two panels over the accepted solvable cases whose common objects move: the clock-offset
    error (ms) of the estimate, observable and not, beside the matched frame's time alone; and
    the sync accuracy per true lag, with the share flagged observable."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    moving = [r for r in rows if r["accepted"] and r["n_common"] >= 3 and r["moving"]]
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))
    bins = np.linspace(-450.0, 450.0, 91)
    for subset, label in (([r for r in moving if r["observable"]], "estimate, observable"),
                          ([r for r in moving if not r["observable"]],
                           "estimate, not observable")):
        left.hist(np.clip([(r["offset_s"] - r["true_dt_s"]) * 1e3 for r in subset], -450, 450),
                  bins=bins, alpha=0.6, label=f"{label} ({len(subset)})")
    left.hist(np.clip([(r["frame_offset_s"] - r["true_dt_s"]) * 1e3 for r in moving], -450,
                      450), bins=bins, histtype="step", color="k",
              label="matched frame's time alone")
    left.set_xlabel("clock offset error, ms (clipped at +-450)")
    left.set_ylabel("accepted solvable cases, a common object moving")
    left.legend(fontsize=7)
    lags = sorted({r["k"] for r in rows})
    right_share = [np.mean([r["lag"] == k for r in moving if r["k"] == k] or [np.nan])
                   for k in lags]
    flagged = [np.mean([r["observable"] for r in moving if r["k"] == k] or [np.nan])
               for k in lags]
    x = np.arange(len(lags))
    right.bar(x - 0.2, right_share, 0.4, label="lag right")
    right.bar(x + 0.2, flagged, 0.4, label="flagged observable")
    right.axhline(0.95, color="k", ls=":", lw=1, label="target 95 %")
    right.set_xticks(x, [str(k) for k in lags])
    right.set_xlabel("true lag (frames)")
    right.set_ylim(0, 1.05)
    right.legend(fontsize=7, loc="lower left")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--preset", help="freealign.sim preset (default opv2v)")
    source.add_argument("--data", type=Path, nargs="?", const=DEFAULT_DATA,
                        help=f"V2X-Sim jsonl folder (default {shown_path(DEFAULT_DATA)})")
    parser.add_argument("--split", choices=("test", "tune"), default="test",
                        help="with --data: the V2X-Sim scenes (freealign.evaluation.splits; "
                             "default test)")
    parser.add_argument("--send-own-box", action="store_true",
                        help="with --preset: each vehicle agent's boxes carry its own box "
                             "(freealign.with_own_box), as in trust.py")
    parser.add_argument("--frames", type=int, default=300, help="frames to simulate")
    parser.add_argument("--stride", type=int, default=1, help="V2X-Sim: every n-th window")
    parser.add_argument("--seed", type=int, default=0, help="seed of the scenes and the lags")
    parser.add_argument("--name", default=None, help="results file stem")
    parser.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                        help="an AlignConfig field for both searches, as in trust.py "
                             "(e.g. max_miss_rate=None); repeatable")
    parser.add_argument("--motion-decides-std-s", type=float, default=None, metavar="S",
                        help="the temporal search's MOTION_DECIDES_STD_S (default "
                             f"{temporal_search.MOTION_DECIDES_STD_S:g} s; 0: the frame with the most "
                             "evidence wherever the motion does not make the lag observable, "
                             "the rule before it)")
    args = parser.parse_args(argv)
    config, applied = config_from(args.sets)
    if args.motion_decides_std_s is not None:
        temporal_search.MOTION_DECIDES_STD_S = args.motion_decides_std_s
    if args.data is None and args.split != "test":
        parser.error("--split: only with --data (the presets have no split)")
    if args.data is not None and args.send_own_box:
        parser.error("--send-own-box: only with --preset (V2X-Sim's detector reports its "
                     "vehicles' own boxes already)")
    if args.data is not None:
        try:
            files = v2xsim_files(f"v2xsim-{args.split}", args.data)
        except ValueError as exc:
            parser.error(str(exc))
    if args.data is None and args.preset is None:
        args.preset = "opv2v"
    if args.data is not None:
        windows = data_windows(files, args.stride)
        source_text = (f"V2X-Sim `{args.split}` scenes "
                       f"{', '.join(str(int(f.stem.split('_')[1])) for f in files)} in "
                       f"`{shown_path(args.data)}`, every {args.stride}. window")
        stem = args.name or ("temporal_v2xsim" if args.split == "test"
                             else f"temporal_v2xsim_{args.split}")
    else:
        windows = sim_windows(args.preset, args.frames, args.seed, args.send_own_box)
        source_text = (f"`{args.preset}` preset, {args.frames} frames, seed {args.seed}"
                       + (", each vehicle sending its own box" if args.send_own_box else ""))
        stem = args.name or f"temporal_{args.preset}" + ("_own" if args.send_own_box else "")
    rng = np.random.default_rng(args.seed)
    rows: list[dict] = []
    for w in tqdm(list(windows), desc="windows", unit="window"):
        egos = sorted(w.agents[0]) if args.data is not None else ["1"]
        for ego_id in egos:
            if all(ego_id in a for a in w.agents):
                rows.extend(run_window(w, ego_id, rng, config))
    info = machine_info()
    text = (f"# Temporal alignment: {source_text}\n{machine_markdown(info)}\n"
            f"Buffer {BUFFER} frames; message lag k uniform in 0..{BUFFER - 1}; "
            f"`AlignConfig` overrides {applied or 'none'}; the temporal search's "
            f"`MOTION_DECIDES_STD_S` {temporal_search.MOTION_DECIDES_STD_S:g} s.\n\n"
            f"{summary_table(rows)}\n")
    text += f"\n![timing]({stem}.png)\n"
    write_results(stem, {"machine": info, "settings": {
        k: shown_path(v) if isinstance(v, Path) else str(v) for k, v in vars(args).items()},
                         "rows": rows}, text)
    timing_plot(rows, RESULTS_DIR / f"{stem}.png", f"Temporal alignment: {source_text}")


if __name__ == "__main__":
    main()
