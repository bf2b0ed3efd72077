"""``freealign train``: train the EdgeGAT edge-feature network and write its weights.

``freealign train --out weights.npz [--preset P ...] [--data DIR] [--epochs E] [--seed S]``
trains on the simulator presets plus the V2X-Sim scenes of ``--data`` (validation split by
scene, see :mod:`freealign.gnn.data`) and writes ``weights.npz`` and ``weights.json`` (the
record: data, command, seed, validation). The shipped weights of the package are replaced only
with ``--overwrite-shipped`` (then ``--out`` may be left out). Needs torch (``pip install
'freealign[train]'``) and, for the presets, the simulator (``freealign[sim]``); torch runs on
one thread. The arguments, the output paths and the extras are checked before training starts.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path

from freealign.cli._checks import check_output_dir, require_extra

__all__ = ["add_parser", "run"]

DEFAULT_PRESETS = ("opv2v", "dair", "v2xsim")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Add ``train`` to a ``freealign`` subparsers object (``run`` set to :func:`run`)."""
    from freealign.gnn.train import TrainConfig

    defaults = TrainConfig()
    tr = subparsers.add_parser(
        "train", help="train the GNN edge features (EdgeGAT, contrastive loss)",
        description="Train the EdgeGAT edge-feature network on simulated pairs and V2X-Sim "
                    "scenes, calibrate its threshold on validation scenes, write the weights "
                    "and their record.")
    tr.add_argument("--out", type=Path, default=None,
                    help="weights file to write (.npz; the record goes beside it as .json; "
                         "required unless --overwrite-shipped)")
    tr.add_argument("--overwrite-shipped", action="store_true",
                    help="allow writing the package's shipped weights (the default --out then)")
    tr.add_argument("--preset", dest="presets", nargs="*", default=None, metavar="P",
                    help=f"simulator presets to train on (default: {' '.join(DEFAULT_PRESETS)};"
                         " none: V2X-Sim only)")
    tr.add_argument("--data", type=Path, default=None,
                    help="folder of V2X-Sim scene_*.jsonl (default: simulator only)")
    tr.add_argument("--sim-frames", type=int, default=defaults.sim_frames, metavar="N",
                    help=f"frames per preset (default: {defaults.sim_frames})")
    tr.add_argument("--epochs", type=int, default=defaults.epochs, metavar="E",
                    help=f"passes over the training pairs (default: {defaults.epochs})")
    tr.add_argument("--seed", type=int, default=defaults.seed, metavar="S",
                    help=f"seed of torch, sampling and simulated scenes (default: {defaults.seed})")
    tr.add_argument("--checkpoints", type=Path, default=None, metavar="DIR",
                    help="write each epoch's weights and optimiser state here")
    tr.add_argument("--no-progress", action="store_true", help="no progress bars")
    tr.set_defaults(run=run)


def output_path(out: Path | None, overwrite_shipped: bool) -> Path:
    """The weights file ``freealign train`` writes: ``out``, or the shipped weights with
    ``overwrite_shipped``.

    Raises:
        ValueError: no ``out`` without ``overwrite_shipped``; ``out`` inside the package's
            weights folder without ``overwrite_shipped``; not an ``.npz`` path; a folder.
    """
    from freealign.gnn import weights_path

    shipped = weights_path()
    if out is None:
        if not overwrite_shipped:
            raise ValueError("--out: expected the weights file to write (.npz); the shipped "
                             "weights are replaced only with --overwrite-shipped")
        return shipped
    out = Path(out)
    if out.suffix != ".npz":
        raise ValueError(f"--out: expected a .npz file, got {out}")
    if out.is_dir():
        raise ValueError(f"--out: {out} is a folder, expected a file to write")
    if out.resolve().parent == shipped.resolve().parent and not overwrite_shipped:
        raise ValueError(f"--out: {out} is in the package's shipped weights folder; pass "
                         "--overwrite-shipped to replace them")
    check_output_dir(out.parent, "--out")
    return out


def run(args: argparse.Namespace) -> int:
    """Train with the parsed arguments, print the validation summary; exit status 0.

    Raises:
        ValueError: bad arguments or output paths (exit status 2 from the command line).
        MissingExtraError: torch, or the simulator for the presets, is not installed.
    """
    from freealign.gnn.train import TrainConfig, train

    presets = DEFAULT_PRESETS if args.presets is None else tuple(args.presets)
    config = TrainConfig(presets=presets, sim_frames=args.sim_frames, epochs=args.epochs,
                         seed=args.seed)
    out = output_path(args.out, args.overwrite_shipped)
    if args.checkpoints is not None:
        check_output_dir(args.checkpoints, "--checkpoints")
    if args.data is not None and not args.data.is_dir():
        raise ValueError(f"--data: expected a folder of V2X-Sim scene_*.jsonl, got {args.data}")
    require_extra("train", "train")
    if config.presets and config.sim_frames > 0:
        require_extra("train on simulator presets", "sim")
    import torch

    torch.set_num_threads(1)  # the entry point's choice (docs/design.md section 5: one thread)
    argv = sys.argv[1:] if sys.argv and Path(sys.argv[0]).name == "freealign" else []
    command = recorded_command(argv)
    record = train(out, config=config, data_dir=args.data, checkpoint_dir=args.checkpoints,
                   command=command, progress=not args.no_progress)
    val = record["validation"]
    print(f"wrote {out} and {Path(out).with_suffix('.json')} "
          f"({record['training']['seconds']:.0f} s)")
    print(json.dumps({"without_gnn": val["without_gnn"], "with_gnn": val["chosen"],
                      "best_epoch": val["best_epoch"]}, indent=2))
    return 0


PATH_OPTIONS = ("--data", "--out", "--checkpoints")
"""Options whose value is a path on the machine that trained: the record names the option."""


def recorded_command(argv: Sequence[str]) -> str:
    """The command line as the weights' record keeps it: paths (:data:`PATH_OPTIONS`) become
    the option's name (``--data DATA``), since they mean nothing on another machine."""
    out = []
    for k, arg in enumerate(argv):
        previous = argv[k - 1] if k else ""
        if previous in PATH_OPTIONS:
            out.append(previous.lstrip("-").upper())
        elif arg.startswith(PATH_OPTIONS) and "=" in arg:
            name = arg.split("=", 1)[0]
            out.append(f"{name}={name.lstrip('-').upper()}")
        else:
            out.append(shlex.quote(arg))
    return "freealign " + " ".join(out) if out else "freealign train"

