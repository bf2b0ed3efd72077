"""``freealign align-bag``: a link's pose trajectory from a ROS 2 bag (docs/streams.md).

::

    freealign align-bag BAG --ego-topic T1 --collab-topic T2 --out DIR
                        [--ego-odom-topic T3 --collab-odom-topic T4] [--max-dt-s S]
                        [--centre-noise-m M] [--ignore-labels]

Reads the ``vision_msgs/msg/Detection3DArray`` messages of both topics
(:mod:`freealign.streams.rosbag`), pairs each ego message with the collaborator message
nearest in time (at most ``--max-dt-s`` away, default 0.05 s), and estimates
``T_ego_from_collab`` for each pair:

* without odometry, :func:`freealign.align` on each pair alone;
* with both odometry topics (``nav_msgs/msg/Odometry``), one
  :class:`freealign.temporal.LinkTracker` over the pairs in time order, each agent's motion
  between consecutive pairs ``T_prev_from_now`` taken from its odometry (interpolated at the
  detection stamps). The odometry's moving frame should be the detections' frame.

Writes, in ``DIR`` (created if needed):

* ``trajectory.tum``: one line per accepted pose, stamped with the ego message's time
  (:mod:`freealign.streams.tum`); rejected pairs have no line;
* ``pairs.jsonl``: one line per pair: both stamps, ``success``, ``reason_code``
  (:class:`freealign.ReasonCode`), ``reason``, ``n_matches``
  and the ``(3, 3)`` ``transform`` (the estimate also when rejected, as ``estimate``);
* ``summary.json``: the inputs, message counts, ``pairs``, ``accepted``, ``unpaired`` (ego
  messages with no collaborator message close enough) and ``reasons`` (reason code -> pairs).

Needs the ``[ros]`` extra (rosbags).
"""

from __future__ import annotations

import argparse
import collections
import json
from pathlib import Path
from typing import Any

import numpy as np

from freealign._text import jsonable
from freealign.align import AlignConfig, align
from freealign.cli._checks import check_output_dir, require_extra
from freealign.reasons import ReasonCode
from freealign.streams.rosbag import (
    Detections,
    Odometry,
    motion_between,
    pair_by_time,
    read_detections,
    read_odometry,
)
from freealign.streams.tum import write_tum
from freealign.temporal.link import LinkConfig, LinkTracker

__all__ = ["DEFAULT_MAX_DT_S", "add_parser", "align_bag", "run"]

DEFAULT_MAX_DT_S = 0.05
"""Largest ego/collaborator stamp difference of a pair (s): half a 10 Hz frame period."""


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Add ``align-bag`` to a ``freealign`` subparsers object (``run`` set to :func:`run`)."""
    p = subparsers.add_parser(
        "align-bag", help="T_ego_from_collab over a ROS 2 bag: TUM trajectory and summary",
        description="Align the vision_msgs/Detection3DArray messages of two topics of a ROS 2 "
                    "bag, pair by pair (or with the link tracker when both odometry topics "
                    "are given), and write the trajectory, the pairs and a summary.")
    p.add_argument("bag", type=Path, help="the rosbag2 folder")
    p.add_argument("--ego-topic", required=True, metavar="T1",
                   help="the ego's vision_msgs/Detection3DArray topic")
    p.add_argument("--collab-topic", required=True, metavar="T2",
                   help="the collaborator's vision_msgs/Detection3DArray topic")
    p.add_argument("--ego-odom-topic", default=None, metavar="T",
                   help="the ego's nav_msgs/Odometry topic (with --collab-odom-topic: track "
                        "the link)")
    p.add_argument("--collab-odom-topic", default=None, metavar="T",
                   help="the collaborator's nav_msgs/Odometry topic")
    p.add_argument("--out", required=True, type=Path, metavar="DIR",
                   help="folder for trajectory.tum, pairs.jsonl and summary.json")
    p.add_argument("--max-dt-s", type=float, default=DEFAULT_MAX_DT_S, metavar="S",
                   help=f"largest stamp difference of a pair (s, default {DEFAULT_MAX_DT_S})")
    p.add_argument("--centre-noise-m", type=float, default=AlignConfig().centre_noise_m,
                   help="expected box-centre noise (m); thresholds derive from it")
    p.add_argument("--ignore-labels", action="store_true",
                   help="match boxes regardless of class")
    p.set_defaults(run=run)


def _labels(d: Detections, ignore: bool) -> Any:
    return None if ignore else d.labels


def _pair_record(e: Detections, c: Detections, success: bool, reason: str, n_matches: int,
                 transform: np.ndarray, estimate: np.ndarray) -> dict[str, Any]:
    return {"ego_stamp_s": e.stamp_s, "collab_stamp_s": c.stamp_s, "success": bool(success),
            "reason_code": ReasonCode.of(reason).value, "reason": reason, "n_matches": int(n_matches), "transform": transform.tolist(),
            "estimate": estimate.tolist()}


def align_bag(ego: list[Detections], collab: list[Detections], *, max_dt_s: float,
              config: AlignConfig, ego_odometry: Odometry | None = None,
              collab_odometry: Odometry | None = None,
              ignore_labels: bool = False) -> list[dict[str, Any]]:
    """One record per time-paired message (see the module docstring): single-pair
    :func:`freealign.align` without odometry, a :class:`~freealign.temporal.LinkTracker` with
    both agents' odometry."""
    if (ego_odometry is None) != (collab_odometry is None):
        raise ValueError("expected the odometry of both agents or of neither")
    pairs = pair_by_time([d.stamp_s for d in ego], [d.stamp_s for d in collab], max_dt_s)
    records = []
    tracker = LinkTracker(LinkConfig(align=config)) if ego_odometry is not None else None
    previous: tuple[Detections, Detections] | None = None
    for i, j in pairs:
        e, c = ego[i], collab[j]
        if tracker is None:
            r = align(e.boxes, c.boxes, ego_labels=_labels(e, ignore_labels),
                      collab_labels=_labels(c, ignore_labels), ego_scores=e.scores,
                      collab_scores=c.scores, config=config)
            records.append(_pair_record(e, c, r.success, r.reason, r.n_matches, r.transform,
                                        r.estimate))
            continue
        ego_motion = collab_motion = None
        if previous is not None:
            ego_motion = motion_between(ego_odometry, previous[0].stamp_s, e.stamp_s)
            collab_motion = motion_between(collab_odometry, previous[1].stamp_s, c.stamp_s)
            # None (a stamp outside an odometry's span): the motion is unknown, the tracker
            # drops its hypotheses and starts afresh
        result = tracker.update(
            e.boxes, c.boxes, ego_motion=ego_motion, collab_motion=collab_motion,
            ego_labels=_labels(e, ignore_labels), collab_labels=_labels(c, ignore_labels),
            ego_scores=e.scores, collab_scores=c.scores, timestamp_s=e.stamp_s)
        n = result.evidence.n_matches if result.evidence is not None else 0
        records.append(_pair_record(e, c, result.success, result.reason, n, result.transform,
                                    result.estimate))
        previous = (e, c)
    return records


def run(args: argparse.Namespace) -> int:
    """Run ``freealign align-bag`` for a parsed namespace; print one summary line; return 0.

    Raises:
        ValueError: bad arguments, an unreadable bag, a missing topic (exit status 2).
        MissingExtraError: rosbags is not installed.
    """
    require_extra("align-bag", "ros")
    if (args.ego_odom_topic is None) != (args.collab_odom_topic is None):
        raise ValueError("--ego-odom-topic and --collab-odom-topic: give both or neither")
    if not (np.isfinite(args.max_dt_s) and args.max_dt_s >= 0):
        raise ValueError(f"--max-dt-s: expected a number >= 0, got {args.max_dt_s}")
    out = check_output_dir(args.out, "--out")
    config = AlignConfig(centre_noise_m=args.centre_noise_m)
    ego = read_detections(args.bag, args.ego_topic)
    collab = read_detections(args.bag, args.collab_topic)
    ego_odom = collab_odom = None
    if args.ego_odom_topic is not None:
        ego_odom = read_odometry(args.bag, args.ego_odom_topic)
        collab_odom = read_odometry(args.bag, args.collab_odom_topic)
    records = align_bag(ego, collab, max_dt_s=args.max_dt_s, config=config,
                        ego_odometry=ego_odom, collab_odometry=collab_odom,
                        ignore_labels=args.ignore_labels)
    out.mkdir(parents=True, exist_ok=True)
    accepted = [r for r in records if r["success"]]
    write_tum(out / "trajectory.tum", [r["ego_stamp_s"] for r in accepted],
              [np.array(r["transform"]) for r in accepted],
              comment=f"T_ego_from_collab: {args.collab_topic} in the frame of "
                      f"{args.ego_topic}; timestamp tx ty tz qx qy qz qw")
    with (out / "pairs.jsonl").open("w") as handle:
        for r in records:
            handle.write(json.dumps(jsonable(r), allow_nan=False) + "\n")
    reasons = collections.Counter(r["reason_code"] for r in records)
    summary = jsonable({
        "bag": str(args.bag), "ego_topic": args.ego_topic, "collab_topic": args.collab_topic,
        "ego_odom_topic": args.ego_odom_topic, "collab_odom_topic": args.collab_odom_topic,
        "mode": "link" if ego_odom is not None else "align",
        "max_dt_s": args.max_dt_s, "centre_noise_m": args.centre_noise_m,
        "n_ego_messages": len(ego), "n_collab_messages": len(collab),
        "pairs": len(records), "accepted": len(accepted),
        "unpaired": len(ego) - len(records),
        "reasons": dict(reasons.most_common()),
        "trajectory": "trajectory.tum", "pairs_file": "pairs.jsonl",
    })
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    print(f"{len(records)} pairs ({len(ego) - len(records)} ego messages unpaired), "
          f"{len(accepted)} accepted ({summary['mode']}); wrote {out / 'trajectory.tum'}, "
          f"{out / 'pairs.jsonl'}, {out / 'summary.json'}")
    return 0
