"""``freealign simulate``: write simulated scenes as V2X-Sim-style JSON Lines.

``freealign simulate --preset P --frames N --out DIR [--seed S] [--set KEY=VALUE ...]``
simulates ``N`` frames of preset ``P`` (``opv2v``, ``dair``, ``v2xsim``) and writes one
``scene_XXX.jsonl`` per scene into ``DIR`` (layout: :mod:`freealign.sim.io`), with a progress
bar on stderr. ``--set`` overrides configuration fields (``--set comm_range_m=50
--set gnss__pos_std_m=1.0 --set attack__mode=offset``); values are parsed as JSON where they
can be, else taken as strings, and must have the field's type (:mod:`freealign.sim.presets`).
Needs the simulator (``pip install 'freealign[sim]'``); options and the output folder are
checked before anything is simulated.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path
from typing import Any

from freealign.cli._checks import check_output_dir, require_extra

__all__ = ["add_parser", "parse_overrides", "run"]

log = logging.getLogger(__name__)


def parse_overrides(items: list[str] | None) -> dict[str, Any]:
    """``["key=value", ...]`` to a dict; values parsed as JSON when possible.

    Raises:
        ValueError: an item without ``=``.
    """
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set: expected KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = json.loads(raw)
        except json.JSONDecodeError:
            out[key.strip()] = raw
    return out


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``simulate`` on a ``subparsers`` object of the ``freealign`` parser."""
    from freealign.sim import PRESETS

    p = subparsers.add_parser(
        "simulate", help="simulate scenes on SUMO and write them as JSON Lines",
        description="Simulate collaborative-perception scenes (SUMO traffic, calibrated "
                    "detector model) and write them in the V2X-Sim JSON Lines layout, with "
                    "timestamps and GNSS poses.")
    p.add_argument("--preset", required=True, choices=sorted(PRESETS), help="scene preset")
    p.add_argument("--frames", type=int, required=True, help="number of frames to write")
    p.add_argument("--out", required=True, help="output folder (created)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.add_argument("--set", dest="overrides", action="append", metavar="KEY=VALUE",
                   help="override a configuration field (repeatable; nested with __)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Run ``freealign simulate``; returns the exit status 0.

    Raises:
        ValueError: bad options or output folder (exit status 2 from the command line).
        MissingExtraError: the simulator is not installed (exit status 2).
    """
    from tqdm import tqdm

    from freealign.sim import make_config, simulate
    from freealign.sim.io import write_scenes

    if args.frames < 0:
        raise ValueError(f"--frames: expected >= 0, got {args.frames}")
    overrides = parse_overrides(args.overrides)
    make_config(args.preset, **overrides)  # fail on bad options before simulating
    check_output_dir(args.out, "--out")
    require_extra("simulate", "sim")
    start = time.perf_counter()
    files: set[Path] = set()
    frames = simulate(args.preset, n_frames=args.frames, rng=args.seed, **overrides)
    bar = tqdm(total=args.frames, unit="frame", desc=f"simulate {args.preset}",
               disable=args.no_progress, file=sys.stderr)
    with bar:
        for path in write_scenes(frames, args.out):
            files.add(path)
            bar.update(1)
    seconds = time.perf_counter() - start
    print(f"wrote {args.frames} frames in {len(files)} scene files to {args.out} "
          f"({seconds:.1f} s)")
    return 0
