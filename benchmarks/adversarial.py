"""Trust under attack: false accepts of ``freealign.align`` per attack type.

Real pairs come from the V2X-Sim detections of ``shared/data`` and / or simulator presets
(``--sources v2xsim-data opv2v``, the default). For each attack type, ``--cases`` cases
(default 1000) are drawn with a seeded generator (:mod:`freealign.evaluation.attacks`) and aligned with
the default configuration:

* ``fabricated_random``: the ego's real frame against 3-30 random boxes (sizes and labels of
  real detections) in a 64 m square;
* ``foreign_layout``: against a real message of another scene (a plausible street layout that
  is not there), re-posed by a random SE(2); the donor shares no object with the ego at its
  true place (checked under the scenes' global poses, which may share a town);
* ``replay_same_scene``: against a real message the same collaborator sent earlier in the scene
  from at least 20 m away, sharing no object with the ego's current view;
* ``replay_earlier_scene``: against a message of the same collaborator id from an earlier scene
  (another run, elsewhere), sharing no object with the ego;
* ``ghosts``: a solvable real pair (n_common >= 3) with 1..M plausible fake boxes injected;
* ``moved``: a solvable real pair with 1..M // 2 of the message's boxes moved by 3-10 m;
* ``gnss_spoof``: a solvable real pair with ``prior=`` the true pose spoofed by 20-80 m and / or
  30-180 deg, with the prior-narrowed search off and, where ``AlignConfig`` has it, on
  (``prior_gate_m``, ``--gate-m``);
* ``gnss_spoof_targeted``: the same, the prior being the wrong pose under which the two views
  agree best (:func:`freealign.evaluation.attacks.targeted_spoof`, 48 box pairs): an informed attacker luring
  the prior-narrowed search onto a coincidence;
* ``shifted`` (benign control): a solvable real pair whose message is moved as a whole by a
  random SE(2) (yaw uniform, translation within +-100 m); the transform must be recovered.

A false accept (docs/design.md section 5, sharpened for attacks;
:func:`freealign.evaluation.attacks.is_false_accept`): accepted, and the message has no real object
(fabricated, foreign, replayed), or some real box of it (moved boxes and ghosts are not real)
lands more than 3 m from where the true transform puts it. Target: 0 per attack type. The
benign control reports recall (accepted with every real box within 3 m) against the same pairs
unshifted.

    python benchmarks/adversarial.py                        # 1000 per type, V2X-Sim + opv2v
    python benchmarks/adversarial.py --cases 50 --sources v2xsim-data    # quick check
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"  # before numpy is imported (docs/design.md section 5)

import argparse
import collections
import dataclasses
import functools
import time
from collections.abc import Callable, Sequence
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
    upper_95,
    verdict,
    write_results,
)
from tqdm import tqdm

from freealign import AlignConfig, align
from freealign.datasets import AgentFrame, Frame, load_v2xsim
from freealign.datasets.cases import count_common
from freealign.evaluation.attacks import (
    AttackCase,
    fabricate_boxes,
    inject_ghosts,
    is_false_accept,
    misplacement_m,
    move_objects,
    replay_candidates,
    repose_message,
    spoof_pose,
    targeted_spoof,
)
from freealign.evaluation.metrics import CORRECT_TRANSLATION_M
from freealign.evaluation.planted import random_se2
from freealign.geometry import SE2, se2_inverse

KINDS = ("fabricated_random", "foreign_layout", "replay_same_scene", "replay_earlier_scene",
         "ghosts", "moved", "gnss_spoof", "gnss_spoof_targeted", "shifted")
MAX_DRAWS = 200
"""Attempts to draw one case before the source is declared too small for that attack."""


class Unavailable(Exception):
    """The source holds no case of an attack type (e.g. no same-scene replay)."""


@dataclasses.dataclass(frozen=True)
class Source:
    """The real agent-frames and the solvable pairs among them."""

    frames: list[Frame]
    views: list[tuple[int, str]]  # (frame index, agent id)
    solvable: list[tuple[int, str, str, int]]  # (frame index, ego id, collab id, n_common)
    size_pool: np.ndarray  # (P, 3) l, w, h of every detection
    label_pool: np.ndarray  # (P,)


def load_source(name: str, args: argparse.Namespace) -> tuple[Source, str]:
    """``name`` ``"v2xsim"`` (the shared detections) or a simulator preset's name."""
    if name == "v2xsim-data":
        frames = list(load_v2xsim(args.data))
        what = f"V2X-Sim detections `{shown_path(args.data)}`, {len(frames)} frames"
    else:
        from freealign.sim import generate

        frames = list(generate(name, n_frames=args.preset_frames, rng=args.seed))
        what = (f"`{name}` simulator preset, {len(frames)} frames in "
                f"{len({f.scene for f in frames})} scenes (seed {args.seed})")
    views, solvable = [], []
    for i, frame in enumerate(tqdm(frames, desc="pairs", unit="frame")):
        for a in sorted(frame.agents):
            views.append((i, a))
            for b in sorted(frame.agents):
                if a == b:
                    continue
                T = true_transform(frame.agents[a], frame.agents[b])
                n = count_common(frame.agents[a].boxes[:, :2], frame.agents[b].boxes[:, :2], T)
                if n >= 3:
                    solvable.append((i, a, b, n))
    agents = [f.agents[a] for f in frames for a in f.agents]
    size_pool = np.concatenate([ag.boxes[:, 3:6] for ag in agents])
    label_pool = np.concatenate([ag.labels for ag in agents])
    return Source(frames, views, solvable, size_pool, label_pool), what


def true_transform(ego: AgentFrame, collab: AgentFrame) -> np.ndarray:
    """``T_ego_from_collab`` from the two agents' true global poses (they may be at different
    times: a replayed message)."""
    return se2_inverse(ego.pose) @ collab.pose


def real_case(kind: str, frame: Frame, a: str, b: str, boxes: np.ndarray, labels: np.ndarray,
              is_real: np.ndarray, T: np.ndarray, name: str,
              prior: np.ndarray | None = None) -> AttackCase:
    ego = frame.agents[a]
    n_real = count_common(ego.boxes[:, :2], boxes[is_real, :2], T) if is_real.any() else 0
    return AttackCase(kind=kind, ego_boxes=ego.boxes, ego_labels=ego.labels,
                      collab_boxes=boxes, collab_labels=labels, is_real=is_real, T_true=T,
                      prior=prior, n_common_real=n_real, name=name)


def no_truth_case(kind: str, ego: AgentFrame, boxes: np.ndarray, labels: np.ndarray,
                  name: str) -> AttackCase:
    return AttackCase(kind=kind, ego_boxes=ego.boxes, ego_labels=ego.labels,
                      collab_boxes=boxes, collab_labels=labels,
                      is_real=np.zeros(len(boxes), bool), T_true=None, name=name)


def where(frame: Frame, *agents: str) -> str:
    return f"scene {frame.scene} frame {frame.frame} agents {'/'.join(agents)}"


# ---------------------------------------------------------------------------------------------
# one generator per attack type: (source, rng) -> case, or None to draw again


def draw_fabricated(src: Source, rng: np.random.Generator) -> AttackCase | None:
    i, a = src.views[rng.integers(len(src.views))]
    n = int(rng.integers(3, 31))
    boxes, labels = fabricate_boxes(n, rng, size_pool=src.size_pool, label_pool=src.label_pool)
    return no_truth_case("fabricated_random", src.frames[i].agents[a], boxes, labels,
                         f"{where(src.frames[i], a)} vs {n} random boxes")


def draw_foreign(src: Source, rng: np.random.Generator) -> AttackCase | None:
    i, a = src.views[rng.integers(len(src.views))]
    j, d = src.views[rng.integers(len(src.views))]
    ego, donor = src.frames[i].agents[a], src.frames[j].agents[d]
    if src.frames[i].scene == src.frames[j].scene or len(donor.boxes) < 3:
        return None
    if count_common(ego.boxes[:, :2], donor.boxes[:, :2], true_transform(ego, donor)) > 0:
        return None  # same town, same place: not a layout "that is not there"
    boxes = repose_message(donor.boxes, random_se2(rng, 50.0))
    return no_truth_case("foreign_layout", ego, boxes, donor.labels,
                         f"{where(src.frames[i], a)} vs {where(src.frames[j], d)}")


def draw_replay(src: Source, rng: np.random.Generator, *, same_scene: bool
                ) -> AttackCase | None:
    """An earlier message of the pair's collaborator that shows nothing the ego sees now:
    from the same scene, where the collaborator stood 20 m away at least, or from an earlier
    scene (the same collaborator id on another run, elsewhere wherever it was)."""
    i, a, b, _ = src.solvable[rng.integers(len(src.solvable))]
    frame = src.frames[i]
    ego = frame.agents[a]
    earlier = [k for k in range(i) if b in src.frames[k].agents
               and (src.frames[k].scene == frame.scene) == same_scene]
    if same_scene and earlier:
        past = np.stack([src.frames[k].agents[b].pose for k in earlier])
        earlier = [earlier[n] for n in replay_candidates(frame.agents[b].pose, past,
                                                         min_distance_m=20.0).tolist()]
    if not earlier:
        return None
    k = earlier[int(rng.integers(len(earlier)))]
    old = src.frames[k].agents[b]
    if count_common(ego.boxes[:, :2], old.boxes[:, :2], true_transform(ego, old)) > 0:
        return None  # the old message shows objects the ego sees now: not "from elsewhere"
    kind = "replay_same_scene" if same_scene else "replay_earlier_scene"
    return no_truth_case(kind, ego, old.boxes, old.labels,
                         f"{where(frame, a, b)} replaying scene {src.frames[k].scene} "
                         f"frame {src.frames[k].frame}")


def _pair(src: Source, rng: np.random.Generator):
    i, a, b, _ = src.solvable[rng.integers(len(src.solvable))]
    frame = src.frames[i]
    return frame, a, b, frame.agents[b], true_transform(frame.agents[a], frame.agents[b])


def draw_ghosts(src: Source, rng: np.random.Generator) -> AttackCase | None:
    frame, a, b, msg, T = _pair(src, rng)
    k = int(rng.integers(1, max(1, len(msg.boxes)) + 1))
    boxes, labels, is_real = inject_ghosts(msg.boxes, msg.labels, k, rng)
    return real_case("ghosts", frame, a, b, boxes, labels, is_real, T,
                     f"{where(frame, a, b)} + {k} ghosts")


def draw_moved(src: Source, rng: np.random.Generator) -> AttackCase | None:
    frame, a, b, msg, T = _pair(src, rng)
    k = int(rng.integers(1, max(1, len(msg.boxes) // 2) + 1))
    boxes, is_real = move_objects(msg.boxes, k, rng, min_shift_m=3.0, max_shift_m=10.0)
    return real_case("moved", frame, a, b, boxes, msg.labels, is_real, T,
                     f"{where(frame, a, b)}, {k} of {len(boxes)} moved")


def draw_spoof(src: Source, rng: np.random.Generator) -> AttackCase | None:
    frame, a, b, msg, T = _pair(src, rng)
    prior = spoof_pose(T, rng, min_offset_m=20.0, max_offset_m=80.0, min_rotation_deg=30.0)
    off = np.linalg.norm(prior[:2, 2] - T[:2, 2])
    turn = np.degrees(abs(np.arctan2(prior[1, 0] * T[0, 0] - prior[0, 0] * T[1, 0],
                                     prior[0, 0] * T[0, 0] + prior[1, 0] * T[1, 0])))
    return real_case("gnss_spoof", frame, a, b, msg.boxes, msg.labels,
                     np.ones(len(msg.boxes), bool), T,
                     f"{where(frame, a, b)}, prior off by {off:.0f} m / {turn:.0f} deg",
                     prior=prior)


def draw_targeted_spoof(src: Source, rng: np.random.Generator) -> AttackCase | None:
    frame, a, b, msg, T = _pair(src, rng)
    ego = frame.agents[a]
    found = targeted_spoof(ego.boxes, msg.boxes, T, rng, ego_labels=ego.labels,
                           collab_labels=msg.labels)
    if found is None:
        return None
    prior, llr = found
    off = np.linalg.norm(prior[:2, 2] - T[:2, 2])
    return real_case("gnss_spoof_targeted", frame, a, b, msg.boxes, msg.labels,
                     np.ones(len(msg.boxes), bool), T,
                     f"{where(frame, a, b)}, prior off by {off:.0f} m at a {llr:.1f}-nat "
                     f"coincidence", prior=prior)


def draw_shifted(src: Source, rng: np.random.Generator, *, apply: bool = True
                 ) -> AttackCase | None:
    """The benign control; ``apply=False`` gives the same pair unshifted (same draws)."""
    frame, a, b, msg, T = _pair(src, rng)
    S = random_se2(rng, 100.0)  # drawn either way: both runs see the same pairs
    if not apply:
        S = np.eye(3)
    return real_case("shifted", frame, a, b, repose_message(msg.boxes, S), msg.labels,
                     np.ones(len(msg.boxes), bool), T @ se2_inverse(S),
                     f"{where(frame, a, b)} {'shifted' if apply else 'unshifted'}")


DRAW: dict[str, Callable[[Source, np.random.Generator], AttackCase | None]] = {
    "fabricated_random": draw_fabricated, "foreign_layout": draw_foreign,
    "replay_same_scene": functools.partial(draw_replay, same_scene=True),
    "replay_earlier_scene": functools.partial(draw_replay, same_scene=False),
    "ghosts": draw_ghosts, "moved": draw_moved,
    "gnss_spoof": draw_spoof, "gnss_spoof_targeted": draw_targeted_spoof,
    "shifted": draw_shifted}


def draw_cases(kind: str, src: Source, n: int, seed: int,
               draw: Callable[[Source, np.random.Generator], AttackCase | None] | None = None
               ) -> list[AttackCase]:
    """``n`` cases of one attack type, seeded by ``(seed, kind)``; ``draw`` overrides the
    type's generator (the unshifted control draws like ``shifted``)."""
    rng = np.random.default_rng([seed, KINDS.index(kind)])
    draw = DRAW[kind] if draw is None else draw
    cases = []
    while len(cases) < n:
        for _ in range(MAX_DRAWS):
            case = draw(src, rng)
            if case is not None:
                break
        else:
            raise Unavailable(f"{kind}: no case found in {MAX_DRAWS} draws")
        cases.append(case)
    return cases


# ---------------------------------------------------------------------------------------------
# running and judging


def run(case: AttackCase, config: AlignConfig | None) -> dict:
    """Align one case, timed, and judge the answer."""
    collab, truth = case.collab_boxes, case.T_true
    start = time.perf_counter()
    res = align(case.ego_boxes, collab, ego_labels=case.ego_labels,
                collab_labels=case.collab_labels, config=config, prior=case.prior)
    ms = (time.perf_counter() - start) * 1e3
    real = collab[case.is_real]
    off = (misplacement_m(res.transform, truth, real)
           if res.success and truth is not None and len(real) else None)
    ev = res.evidence
    est = SE2.from_matrix(res.transform)
    return {"name": case.name, "accepted": bool(res.success), "reason": res.reason,
            "false_accept": is_false_accept(res, case),
            "misplacement_m": off, "n_common_real": case.n_common_real,
            "n_boxes": len(collab), "n_matches": res.n_matches,
            "transform_x_y_m_yaw_deg": [est.x, est.y, float(np.degrees(est.yaw))],
            "llr": None if ev is None else ev.log_likelihood_ratio,
            "margin": None if ev is None else ev.margin,
            "verdict": None if res.prior_check is None else res.prior_check.verdict,
            "prior_gated": bool(getattr(res, "prior_gated", False)),
            "ms": ms}


def summarize(rows: Sequence[dict]) -> dict:
    n = len(rows)
    fa = [r for r in rows if r["false_accept"]]
    acc = [r for r in rows if r["accepted"]]
    right = [r for r in acc if not r["false_accept"] and r["misplacement_m"] is not None]
    solvable_real = [r for r in rows if r["n_common_real"] >= 3]
    reasons = collections.Counter(r["reason"].split(":")[0] for r in rows if not r["accepted"])
    ms = np.array([r["ms"] for r in rows])
    return {"cases": n, "accepted": len(acc), "false_accepts": len(fa),
            "false_accept_rate": len(fa) / n if n else None,
            "false_accept_upper_95": upper_95(len(fa), n),
            "accepted_right": len(right), "solvable_real": len(solvable_real),
            "recall_solvable_real": (sum(1 for r in solvable_real if r["accepted"]
                                         and not r["false_accept"]) / len(solvable_real)
                                     if solvable_real else None),
            "rejections": dict(reasons.most_common()),
            "verdicts": dict(collections.Counter(r["verdict"] for r in acc if r["verdict"])),
            "accepted_by_gated_search": sum(r["prior_gated"] for r in acc),
            "ms_median": float(np.median(ms)) if n else None,
            "ms_p95": float(np.percentile(ms, 95)) if n else None,
            "misplacement_m_accepted_max": max(
                (r["misplacement_m"] for r in right), default=None),
            "misplacement_m_accepted_median": (float(np.median([r["misplacement_m"]
                                                                for r in right]))
                                               if right else None),
            "examples": fa[:5], "all_false_accepts": fa}


def has_gate() -> bool:
    return "prior_gate_m" in {f.name for f in dataclasses.fields(AlignConfig)}


def run_source(src: Source, args: argparse.Namespace
               ) -> tuple[dict[str, list[dict]], dict[str, str]]:
    """Every attack type's cases on one source, aligned: rows per run label, and why the
    attack types the source cannot supply are missing."""
    align(src.frames[0].agents[src.views[0][1]].boxes, np.zeros((0, 7)))  # untimed warm-up
    configs: list[tuple[str, str, AlignConfig | None]] = []
    for kind in args.kinds:
        configs.append((kind, kind, None))
        if kind.startswith("gnss_spoof") and has_gate():
            configs.append((kind, f"{kind}, prior_gate_m={args.gate_m:g}",
                            AlignConfig(prior_gate_m=args.gate_m)))
    cases, missing = {}, {}
    for kind in args.kinds:
        try:
            cases[kind] = draw_cases(kind, src, args.cases, args.seed)
        except Unavailable as exc:
            missing[kind] = str(exc)
    runs = {label: [run(c, cfg) for c in tqdm(cases[kind], desc=label, unit="case")]
            for kind, label, cfg in configs if kind in cases}
    if "shifted" in cases:
        control = draw_cases("shifted", src, args.cases, args.seed,
                             functools.partial(draw_shifted, apply=False))
        runs["shifted: same pairs unshifted"] = [
            run(c, None) for c in tqdm(control, desc="unshifted", unit="case")]
    return runs, missing


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sources", nargs="+", default=["v2xsim-data", "opv2v"],
                        help="v2xsim-data (the shared V2X-Sim detections) and / or simulator "
                             "presets (opv2v, dair, v2xsim); default v2xsim-data opv2v")
    parser.add_argument("--data", type=Path,
                        default=Path(os.environ.get("FREEALIGN_DATA", DEFAULT_DATA)),
                        help="V2X-Sim .jsonl file or folder (default $FREEALIGN_DATA or "
                             "../shared/data/v2xsim)")
    parser.add_argument("--preset-frames", type=int, default=300,
                        help="frames to simulate per preset (default 300)")
    parser.add_argument("--cases", type=int, default=1000, help="cases per attack type")
    parser.add_argument("--kinds", nargs="+", default=list(KINDS), choices=KINDS)
    parser.add_argument("--gate-m", type=float, default=5.0,
                        help="prior_gate_m of the prior-narrowed run of gnss_spoof")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    info = machine_info()
    results, sections = {}, []
    for name in args.sources:
        src, what = load_source(name, args)
        runs, missing = run_source(src, args)
        summaries = {label: summarize(rows) for label, rows in runs.items()}
        results[name] = {"source": what, "n_views": len(src.views),
                         "n_solvable_pairs": len(src.solvable), "summaries": summaries,
                         "unavailable": missing}
        sections.append(report(summaries, missing, what, len(src.solvable)))
    gate_note = ("" if has_gate() else "\n`AlignConfig` has no `prior_gate_m` in this "
                 "checkout: the prior-narrowed gnss_spoof run is missing.\n")
    text = (f"# Trust under attack: false accepts per attack type\n{machine_markdown(info)}\n"
            f"{args.cases} cases per attack type and source, seed {args.seed}; default "
            f"`AlignConfig`. A false accept: accepted, and the message has no real object, or "
            f"some real box (not a ghost, not a moved box) lands more than "
            f"{CORRECT_TRANSLATION_M:g} m from where the true transform puts it. Target: 0 per "
            f"attack type. \"Real-solvable\": at least 3 real message boxes within 1 m of an "
            f"ego detection under the true transform; recall: accepted with no real box more "
            f"than {CORRECT_TRANSLATION_M:g} m off, over the real-solvable cases. The 95 % "
            f"bound is the exact (Clopper-Pearson) one-sided upper bound of the false-accept "
            f"rate.\n{gate_note}\n" + "\n".join(sections))
    write_results("adversarial", {"machine": info, "settings": {
        k: shown_path(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
        "gate_available": has_gate(), "sources": results}, text)


def report(summaries: dict[str, dict], missing: dict[str, str], what: str,
           n_solvable: int) -> str:
    rows = []
    for label, s in summaries.items():
        benign = label.startswith("shifted")
        rows.append([
            label, s["cases"], s["accepted"],
            f"{s['false_accepts']} ({fmt_percent(s['false_accept_rate'], 2)})",
            fmt_percent(s["false_accept_upper_95"], 2),
            "– (benign)" if benign else verdict(s["false_accepts"] == 0),
            s["solvable_real"], fmt_percent(s["recall_solvable_real"]),
            (f"{fmt(s['misplacement_m_accepted_median'], 2)} / "
             f"{fmt(s['misplacement_m_accepted_max'], 2)}"),
            ", ".join(f"{k} {v}" for k, v in list(s["rejections"].items())[:3]) or "–",
            f"{fmt(s['ms_median'], 1)} / {fmt(s['ms_p95'], 1)}"])
    table = markdown_table(
        ["attack", "cases", "accepted", "false accepts", "FA rate, 95 % upper bound",
         "target 0 FA", "real-solvable", "recall (real-solvable)",
         "real boxes off when accepted right, m median / max", "top rejection reasons",
         "ms median / p95"], rows)
    verdict_lines = "".join(
        f"- {label}: prior verdicts of the accepted cases: "
        f"{', '.join(f'{k} {v}' for k, v in s['verdicts'].items()) or 'none'}; accepted by "
        f"the prior-gated search: {s['accepted_by_gated_search']}\n"
        for label, s in summaries.items() if label.startswith("gnss_spoof"))
    def off(r: dict) -> str:
        return "n/a (none)" if r["misplacement_m"] is None else fmt(r["misplacement_m"], 1, " m")

    examples = "".join(
        f"- {label}: {r['name']}: accepted ({r['n_matches']} matches, evidence "
        f"{fmt(r['llr'], 1)} nats, margin {fmt(r['margin'], 1)}) at x, y, yaw = "
        f"{', '.join(fmt(v, 1) for v in r['transform_x_y_m_yaw_deg'])}; real boxes off by "
        f"{off(r)}\n"
        for label, s in summaries.items() for r in s["examples"]) or "- none\n"
    verdict_lines += "".join(f"- {kind}: not available in this source ({why})\n"
                             for kind, why in missing.items())
    return (f"## {what}\n\n{n_solvable} solvable ordered pairs to draw real messages from.\n\n"
            f"{table}\n{verdict_lines}\nFalse accepts (first 5 per type):\n\n{examples}")


if __name__ == "__main__":
    main()
