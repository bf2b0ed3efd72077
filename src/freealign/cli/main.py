"""``freealign`` command line: parse, call the library, print and plot.

Subcommands:

* ``freealign demo [--out scene.png] [--data FILE]`` aligns every ordered agent pair of the
  embedded V2X-Sim sample (or of a V2X-Sim ``.jsonl`` file / folder), prints a table against the
  truth and the docs/design.md section 5 summary, and draws the pair with the most matches (the
  picture needs matplotlib, ``pip install 'freealign[plot]'``; without it the table is printed
  and a line says the picture was not drawn).
* ``freealign align EGO COLLAB [--json] [--left-handed] [--ego-own-box ...]`` aligns two box
  files (``.json`` or ``.npy``, ``(N, 7)`` boxes or OpenCOOD ``(N, 8, 3)`` corners) and prints
  ``T_ego_from_collab`` (``--json``: :meth:`freealign.align.AlignResult.to_dict`). A rejected
  alignment is a result (``success: false``), exit status 0.
* ``freealign simulate``, ``freealign eval spatial`` / ``eval detection``, ``freealign train``,
  ``freealign align-bag``, ``freealign view``: :mod:`freealign.cli.simulate`,
  :mod:`freealign.cli.evaluate`, :mod:`freealign.cli.detection`, :mod:`freealign.cli.train`,
  :mod:`freealign.cli.bag`, :mod:`freealign.cli.view`.

Inputs, output paths and the extras a command needs are checked before its work starts.

Exit status:

* 0: done;
* 1: an internal error: the library failed on valid input (``RuntimeError``, e.g. the
  simulator crashed); the message on stderr reads ``freealign COMMAND: failed: ...``;
* 2: bad usage, an unreadable or malformed input, an output that cannot be written
  (``freealign COMMAND: error: ...``), or a missing extra (``freealign COMMAND needs ...: pip
  install 'freealign[EXTRA]'``).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from freealign._extras import EXTRAS, MODULE_EXTRAS, MissingExtraError, missing_extra
from freealign._text import fmt
from freealign._validation import BOX_COLUMNS, as_boxes, as_per_box
from freealign._version import __version__
from freealign.align import AlignConfig, AlignResult, align
from freealign.cli import bag as cli_bag
from freealign.cli import evaluate as cli_eval
from freealign.cli import live as cli_live
from freealign.cli import simulate as cli_simulate
from freealign.cli import train as cli_train
from freealign.cli import view as cli_view
from freealign.cli._checks import check_output_file, require_extra
from freealign.datasets.cases import PairCase, v2xsim_cases
from freealign.datasets.labels import CAR
from freealign.evaluation.metrics import PairOutcome, summarize_spatial
from freealign.geometry import boxes_or_corners, pose_error
from freealign.kernel import describe as describe_kernel
from freealign.own_box import with_own_box

__all__ = ["load_boxes_file", "main"]

log = logging.getLogger(__name__)


def load_boxes_file(
    path: str | Path,
) -> tuple[NDArray[np.float64], NDArray[np.int64] | None, NDArray[np.float64] | None]:
    """Read boxes from ``.json`` or ``.npy``, in the file's own frame.

    ``.json`` holds either a list of boxes or an object ``{"boxes": [...], "labels": [...],
    "scores": [...]}`` (labels and scores optional); each box is a row ``[x, y, z, l, w, h,
    yaw]`` or OpenCOOD's 8 corners ``[[x, y, z], ...]`` (every box of a file the same kind).
    ``.npy`` holds an ``(N, 7)`` or ``(N, 8, 3)`` float array. Corners are converted by
    :func:`freealign.geometry.boxes_from_corners` (docs/formats.md, "Boxes and corners").

    Returns:
        ``(boxes (N, 7), labels (N,) or None, scores (N,) or None)``.

    Raises:
        ValueError: unknown suffix, malformed content, wrong shapes or non-finite values.
        OSError: the file cannot be read.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    labels = scores = None
    if suffix == ".npy":
        data = _load_npy(path)
    elif suffix == ".json":
        try:
            content = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc.msg}, line {exc.lineno})") from exc
        except UnicodeDecodeError as exc:
            raise ValueError(f"{path}: not a UTF-8 text file ({exc.reason})") from exc
        if isinstance(content, dict):
            if "boxes" not in content:
                raise ValueError(f"{path}: expected a list of boxes or an object with a "
                                 f"'boxes' field, got an object with {sorted(content)}")
            data = content["boxes"]
            if not isinstance(data, list):  # malformed file content: ValueError, exit 2
                raise ValueError(  # noqa: TRY004
                    f"{path}: 'boxes' is {_json_type(data)}; expected a list of rows "
                    f"{BOX_COLUMNS} or of 8 corners [x, y, z]")
            labels, scores = content.get("labels"), content.get("scores")
            _check_json_numbers(labels, f"{path}: labels")
            _check_json_numbers(scores, f"{path}: scores")
        elif isinstance(content, list):
            data = content
        else:
            raise ValueError(f"{path}: expected a list of boxes or an object with a 'boxes' "
                             f"field, got {_json_type(content)}")
        _check_rows(data, path)
    else:
        raise ValueError(f"{path}: expected a .json or .npy file, got suffix {suffix!r}")
    boxes = as_boxes(boxes_or_corners(data, str(path)), str(path))
    n = len(boxes)
    return (boxes, as_per_box(labels, n, f"{path}: labels", int),
            as_per_box(scores, n, f"{path}: scores", float))


def _json_type(value: object) -> str:
    names = {type(None): "null", bool: "a boolean", str: "a string", dict: "an object",
             list: "a list", int: "a number", float: "a number"}
    return names.get(type(value), type(value).__name__)


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _check_rows(data: list, path: Path) -> None:
    """Every row a list of 7 JSON numbers (``true`` / ``false`` are not numbers), or every row
    a list of 8 corners of 3 numbers each (the first row says which)."""
    corners = bool(data) and isinstance(data[0], list) and bool(data[0]) and isinstance(
        data[0][0], list)
    for k, row in enumerate(data):
        if corners:
            if not isinstance(row, list) or len(row) != 8:
                got = f"{len(row)} entries" if isinstance(row, list) else _json_type(row)
                raise ValueError(f"{path}: expected boxes of 8 corners [x, y, z] (row 0 is "
                                 f"one), row {k} has {got}")
            for c, corner in enumerate(row):
                if not isinstance(corner, list) or len(corner) != 3:
                    got = f"{len(corner)} values" if isinstance(corner, list) else _json_type(
                        corner)
                    raise ValueError(f"{path}: row {k}, corner {c}: expected 3 numbers "
                                     f"[x, y, z], got {got}")
                _check_numbers(corner, f"{path}: row {k}, corner {c}")
            continue
        if not isinstance(row, list) or len(row) != 7:
            got = f"{len(row)} values" if isinstance(row, list) else _json_type(row)
            raise ValueError(f"{path}: expected rows of 7 numbers {BOX_COLUMNS}, row {k} has "
                             f"{got}")
        _check_numbers(row, f"{path}: row {k}")


def _check_numbers(values: list, where: str) -> None:
    for column, value in enumerate(values):
        if not _is_number(value):
            raise ValueError(f"{where}, column {column}: expected a number, got "
                             f"{json.dumps(value)}")


def _check_json_numbers(values: object, name: str) -> None:
    """``values`` (labels or scores, optional) a list of JSON numbers."""
    if values is None:
        return
    if not isinstance(values, list):  # malformed file content: ValueError, exit 2
        raise ValueError(  # noqa: TRY004
            f"{name}: expected a list with one number per box, got {_json_type(values)}")
    for k, value in enumerate(values):
        if not _is_number(value):
            raise ValueError(f"{name}: entry {k}: expected a number, got {json.dumps(value)}")


def _load_npy(path: Path) -> NDArray[np.float64]:
    """A numeric ``.npy`` array (never unpickled)."""
    try:
        data = np.load(path, allow_pickle=False)
    except (ValueError, EOFError) as exc:
        reason = "the file is empty or cut short" if isinstance(exc, EOFError) else str(exc)
        raise ValueError(f"{path}: not a numeric .npy array of shape (N, 7) or (N, 8, 3) "
                         f"({reason})") from exc
    if not isinstance(data, np.ndarray):  # malformed file content: ValueError, exit 2
        raise ValueError(  # noqa: TRY004
            f"{path}: an .npz archive, expected a .npy array of shape (N, 7) or (N, 8, 3)")
    if data.dtype.kind not in "iuf":
        raise ValueError(f"{path}: expected a numeric array of shape (N, 7) or (N, 8, 3), got "
                         f"dtype {data.dtype}")
    return data


def _align_case(case: PairCase, config: AlignConfig) -> tuple[AlignResult, PairOutcome]:
    start = time.perf_counter()
    result = align(case.ego_boxes, case.collab_boxes, ego_labels=case.ego_labels,
                   collab_labels=case.collab_labels, ego_scores=case.ego_scores,
                   collab_scores=case.collab_scores, config=config)
    ms = (time.perf_counter() - start) * 1e3
    T = result.transform if result.success else result.estimate
    dt, dr = pose_error(T, case.T_true)
    outcome = PairOutcome(n_common=case.n_common, accepted=result.success,
                          translation_error_m=dt, rotation_error_deg=dr, time_ms=ms,
                          reason=result.reason)
    return result, outcome


def _cmd_demo(args: argparse.Namespace) -> int:
    from freealign.datasets import demo_path

    out = check_output_file(args.out, "--out")
    source = Path(args.data) if args.data is not None else demo_path()
    if args.data is not None and not source.exists():
        raise ValueError(f"--data: {source} does not exist")
    if args.fusion:
        require_extra("demo --fusion", "plot")
        from freealign.cli.detection import demo_fusion

        return demo_fusion(source, out, noise_std=args.fusion_noise_std)
    config = AlignConfig(centre_noise_m=args.centre_noise_m)
    cases = list(v2xsim_cases(source))
    if not cases:
        raise ValueError(f"{source}: no frame with two or more agents")
    header = (f"{'scene':>5} {'frame':>5} {'ego':>4} {'collab':>6} {'common':>6} {'ok':>3} "
              f"{'matches':>7} {'err_m':>7} {'err_deg':>7} {'ms':>6}  reason")
    print(f"{len(cases)} ordered agent pairs from {source}")
    print(header)
    results: list[AlignResult] = []
    outcomes: list[PairOutcome] = []
    for case in cases:
        result, outcome = _align_case(case, config)
        results.append(result)
        outcomes.append(outcome)
        scene, frame, ego, collab = case.name.split()[1::2]
        dt = outcome.translation_error_m if outcome.accepted else math.nan
        dr = outcome.rotation_error_deg if outcome.accepted else math.nan
        print(f"{scene:>5} {frame:>5} {ego:>4} {collab:>6} {case.n_common:>6} "
              f"{'yes' if result.success else 'no':>3} {result.n_matches:>7} "
              f"{fmt(dt, 3):>7} {fmt(dr, 3):>7} {outcome.time_ms:>6.1f}  {result.reason}")
    s = summarize_spatial(outcomes)
    n_accepted = sum(o.accepted for o in outcomes)
    print(f"summary: {s.n_pairs} pairs, {s.n_solvable} solvable (n_common >= 3), "
          f"{n_accepted} accepted, {s.n_correct} correct (error <= 3 m), "
          f"{s.n_false_accepts} false accepts; recall {fmt(s.recall, 3)}, "
          f"error rate {fmt(s.error_rate, 3)}")
    print(f"correct pairs: translation error median {fmt(s.translation_error_m_median, 3)} m, "
          f"rotation error median {fmt(s.rotation_error_deg_median, 3)} deg; time per pair "
          f"median {fmt(s.time_ms_median, 1)} ms, p95 {fmt(s.time_ms_p95, 1)} ms")

    accepted = [k for k, r in enumerate(results) if r.success]
    pool = accepted if accepted else list(range(len(results)))
    best = max(pool, key=lambda k: results[k].n_matches)
    case = cases[best]
    if missing_extra("plot") is not None:
        print(f"picture: not drawn: {MissingExtraError('freealign demo', 'plot')}")
        return 0
    from freealign.plotting.scene import save_alignment_plot

    out = save_alignment_plot(out, case.ego_boxes, case.collab_boxes, results[best],
                              T_true=case.T_true, title=case.name)
    print(f"picture: {case.name} ({results[best].n_matches} matches) -> {out}")
    return 0


def _cmd_align(args: argparse.Namespace) -> int:
    ego, ego_labels, ego_scores = load_boxes_file(args.ego)
    collab, collab_labels, collab_scores = load_boxes_file(args.collab)
    if args.ego_labels is not None:
        ego_labels = as_per_box(args.ego_labels, len(ego), "--ego-labels", int)
    if args.collab_labels is not None:
        collab_labels = as_per_box(args.collab_labels, len(collab), "--collab-labels", int)
    if args.ignore_labels:
        ego_labels = collab_labels = None
    n_ego, n_collab = len(ego), len(collab)
    if args.ego_own_box is not None:
        ego, ego_labels, ego_scores = with_own_box(ego, args.ego_own_box, labels=ego_labels,
                                                   scores=ego_scores, own_label=CAR)
    if args.collab_own_box is not None:
        collab, collab_labels, collab_scores = with_own_box(
            collab, args.collab_own_box, labels=collab_labels, scores=collab_scores,
            own_label=CAR)
    if args.timestamp is not None and not math.isfinite(args.timestamp):
        raise ValueError(f"--timestamp: expected a finite number (s), got {args.timestamp}")
    for flag, frame_id in (("--ego-frame-id", args.ego_frame_id),
                           ("--collab-frame-id", args.collab_frame_id)):
        if frame_id is not None and not frame_id:
            raise ValueError(f"{flag}: expected a non-empty frame id")
    result = align(ego, collab, ego_labels=ego_labels, collab_labels=collab_labels,
                   ego_scores=ego_scores, collab_scores=collab_scores,
                   config=AlignConfig(centre_noise_m=args.centre_noise_m),
                   left_handed=args.left_handed)
    record = result.to_dict(ego_frame_id=args.ego_frame_id,
                            collab_frame_id=args.collab_frame_id, timestamp=args.timestamp)
    # where each own box sits among the boxes matched: the index after the file's boxes, or
    # None where a detection of the file already covers it
    own = {side: (n if total > n else None)
           for side, given, n, total in (("ego", args.ego_own_box, n_ego, len(ego)),
                                         ("collab", args.collab_own_box, n_collab, len(collab)))
           if given is not None}
    record.update({f"{side}_own_box_index": k for side, k in own.items()})
    if args.json:
        print(json.dumps(record))
        return 0
    print(f"success:   {record['success']}")
    print(f"reason:    {record['reason']} [{record['reason_code']}]")
    print(f"n_matches: {record['n_matches']}")
    print(f"score:     {fmt(result.score, 4)} (MASS discrepancy, lower is better)")
    if math.isfinite(result.noise_m):
        print(f"level:     centre noise {result.noise_m:g} m, heading "
              f"{result.heading_noise_deg:g} deg, miss rate {result.miss_rate:g} (the matches "
              f"show {fmt(result.noise_estimate_m, 3)} m and a miss rate of "
              f"{fmt(result.miss_rate_estimate, 2)})")
    frames = f"{record['handedness']}-handed frames"
    if "ego_frame_id" in record or "collab_frame_id" in record:
        frames += (f", {record.get('collab_frame_id', 'collab')} -> "
                   f"{record.get('ego_frame_id', 'ego')}")
    if "timestamp" in record:
        frames += f", t = {record['timestamp']:.6f} s"
    print(f"T_ego_from_collab ({frames}):"
          + ("" if result.success else " (identity: not trusted)"))
    for row in record["transform"]:
        print("  [" + " ".join(f"{v:12.6f}" for v in row) + " ]")
    print(f"x = {record['x_m']:.3f} m, y = {record['y_m']:.3f} m, "
          f"yaw = {record['yaw_deg']:.3f} deg")
    if record["covariance"] is not None:
        sd = np.sqrt(np.diag(np.array(record["covariance"], dtype=np.float64)))
        print(f"1-sigma:   x {fmt(sd[0], 3)} m, y {fmt(sd[1], 3)} m, "
              f"yaw {fmt(np.degrees(sd[2]), 3)} deg (from the fit's information matrix)")
    pairs = " ".join(f"({i}, {j})" for i, j in record["matches"])
    print(f"matches (ego, collab): {pairs if pairs else '-'}")
    if own:
        print("own boxes: " + ", ".join(
            f"{side} {k} is its own box" if k is not None
            else f"{side}: a detection already covers its own box (not added)"
            for side, k in own.items()))
    return 0


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="freealign",
        description="Relative pose between two agents from the objects both detect.")
    parser.add_argument("--version", action="version",
                        version=f"freealign {__version__} (search kernel: {describe_kernel()})")
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    demo = sub.add_parser("demo", help="align the embedded V2X-Sim sample and draw one pair")
    demo.add_argument("--out", default="scene.png",
                      help="picture of the pair with the most matches (default: scene.png)")
    demo.add_argument("--data", default=None,
                      help="a V2X-Sim .jsonl file or folder instead of the embedded sample")
    demo.add_argument("--centre-noise-m", type=float, default=AlignConfig().centre_noise_m,
                      help="expected box-centre noise (m); thresholds derive from it")
    demo.add_argument("--fusion", action="store_true",
                      help="draw the fusion picture instead: ego view, a collaborator's view, "
                           "boxes fused by noisy GNSS and by FreeAlign, with ground truth")
    demo.add_argument("--fusion-noise-std", type=float, default=2.0, metavar="S",
                      help="GNSS noise sigma (m and deg) of the --fusion picture (default 2)")
    demo.set_defaults(run=_cmd_demo)

    al = sub.add_parser("align", help="align two box files, print T_ego_from_collab")
    al.add_argument("ego", help="ego boxes: .json or .npy, rows [x, y, z, l, w, h, yaw] or "
                                "OpenCOOD corners (N, 8, 3)")
    al.add_argument("collab", help="collaborator boxes, same formats")
    al.add_argument("--json", action="store_true",
                    help="print one JSON object (AlignResult.to_dict; docs/formats.md)")
    al.add_argument("--left-handed", action="store_true",
                    help="both files are in left-handed frames (x forward, y right: CARLA, "
                         "OpenCOOD); the transform is printed in those frames")
    al.add_argument("--ego-frame-id", default=None, metavar="ID",
                    help="name of the ego frame, copied into the output")
    al.add_argument("--collab-frame-id", default=None, metavar="ID",
                    help="name of the collaborator frame, copied into the output")
    al.add_argument("--timestamp", type=float, default=None, metavar="S",
                    help="time of the boxes (s), copied into the output")
    al.add_argument("--ego-labels", type=int, nargs="+", metavar="LABEL", default=None,
                    help="integer class per ego box (overrides labels in the file)")
    al.add_argument("--collab-labels", type=int, nargs="+", metavar="LABEL", default=None,
                    help="integer class per collaborator box (overrides labels in the file)")
    al.add_argument("--ignore-labels", action="store_true",
                    help="match boxes regardless of class")
    al.add_argument("--centre-noise-m", type=float, default=AlignConfig().centre_noise_m,
                    help="expected box-centre noise (m); thresholds derive from it")
    for side in ("ego", "collab"):
        al.add_argument(f"--{side}-own-box", type=float, nargs=7, default=None,
                        metavar=("X", "Y", "Z", "L", "W", "H", "YAW"),
                        help=f"the {side} vehicle's own box in its file's frame, centred on "
                             "the vehicle, added after its boxes unless one of class 1 (car) "
                             "lies within 1 m (freealign.with_own_box; label 1)")
    al.set_defaults(run=_cmd_align)

    cli_simulate.add_parser(sub)
    cli_eval.add_parser(sub)
    cli_train.add_parser(sub)
    cli_bag.add_parser(sub)
    cli_live.add_parsers(sub)
    cli_view.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``freealign`` command line with ``argv`` (``sys.argv[1:]`` when None).

    Returns:
        The exit status (module docstring): 0 on success, 1 when the library failed on valid
        input, 2 for bad usage, unreadable / malformed input, an output that cannot be written
        or a missing extra.
    """
    parser = _build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, usage errors
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    command = args.command
    try:
        return int(args.run(args))
    except MissingExtraError as exc:
        print(exc, file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        extra = MODULE_EXTRAS.get((exc.name or "").partition(".")[0])
        if extra is None:
            raise
        if extra == "train" and command != "train":
            extra = "baselines"
        print(f"freealign {command} needs {EXTRAS[extra][0]}: pip install "
              f"'freealign[{extra}]'", file=sys.stderr)
        return 2
    except (ValueError, OSError) as exc:
        print(f"freealign {command}: error: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:
        print(f"freealign {command}: failed: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
