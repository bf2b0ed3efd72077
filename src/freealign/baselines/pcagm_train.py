"""Training PCA-GM (:mod:`freealign.baselines.pcagm`) from scratch: planted pairs
(:func:`freealign.evaluation.planted.make_sensed_pair`), pairs from the simulator (:func:`sim_pairs`), pygmtools' permutation
loss, and the record written beside the weights.

``python -m freealign.baselines.pcagm_train --out PATH.npz`` trains and writes new weights (the
shipped ones only with ``--overwrite-shipped``); it runs torch on one thread.
"""

from __future__ import annotations

import json
import logging
import time
import warnings
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from freealign._rng import as_generator
from freealign._weights import save_state
from freealign.baselines.pcagm import (
    N_FEATURES,
    PcaGmArchitecture,
    _build_network,
    _feature_record,
    _forward,
    _load,
    adjacency,
    match_scores,
    node_features,
    pcagm_align,
    weights_path,
)
from freealign.evaluation.planted import ScenePair, make_sensed_pair

__all__ = ["sensed_pairs", "sim_pairs", "train_pcagm"]

log = logging.getLogger(__name__)


def sensed_pairs(n_pairs: int, rng: int | np.random.Generator | None = None, **kwargs
                 ) -> Iterator[ScenePair]:
    """``n_pairs`` pairs of :func:`freealign.evaluation.planted.make_sensed_pair` (``kwargs``
    are its options) with at least 3 boxes per agent."""
    gen = as_generator(rng)
    made = 0
    while made < n_pairs:
        pair = make_sensed_pair(gen, **kwargs)
        if len(pair.ego_boxes) >= 3 and len(pair.collab_boxes) >= 3:
            made += 1
            yield pair


def sim_pairs(presets: Sequence[str], n_frames: int, rng: int | np.random.Generator | None
              ) -> list[ScenePair]:
    """Training pairs from ``freealign.sim.generate`` (every ordered agent pair of
    ``n_frames`` frames per preset, true matches within 1 m under the true pose).

    Raises:
        MissingExtraError: the simulator (``pip install 'freealign[sim]'``) is not installed.
    """
    from freealign.sim import generate, require_simulator

    require_simulator("PCA-GM training on simulated pairs")
    from freealign.baselines.classic import true_correspondences
    from freealign.datasets.cases import frame_cases

    gen = as_generator(rng)
    out = []
    for preset in presets:
        for case in frame_cases(generate(preset, n_frames=n_frames, rng=gen)):
            if len(case.ego_boxes) < 3 or len(case.collab_boxes) < 3:
                continue
            ia = np.argsort(np.hypot(*case.ego_boxes[:, :2].T), kind="stable")[:40]
            ib = np.argsort(np.hypot(*case.collab_boxes[:, :2].T), kind="stable")[:40]
            a, b = case.ego_boxes[ia], case.collab_boxes[ib]
            m = true_correspondences(a, b, case.T_true)
            out.append(ScenePair(a, b, case.T_true, m, case.ego_labels[ia],
                                 case.collab_labels[ib]))
    return out


# --------------------------------------------------------------------------------------------
# training


def _batch(pairs: Sequence[ScenePair]):
    import torch

    n1 = max(len(p.ego_boxes) for p in pairs)
    n2 = max(len(p.collab_boxes) for p in pairs)
    b = len(pairs)
    F1 = np.zeros((b, n1, N_FEATURES), np.float32)
    F2 = np.zeros((b, n2, N_FEATURES), np.float32)
    A1 = np.zeros((b, n1, n1), np.float32)
    A2 = np.zeros((b, n2, n2), np.float32)
    G = np.zeros((b, n1, n2), np.float32)
    for k, p in enumerate(pairs):
        na, nb = len(p.ego_boxes), len(p.collab_boxes)
        F1[k, :na] = node_features(p.ego_boxes)
        F2[k, :nb] = node_features(p.collab_boxes)
        A1[k, :na, :na] = adjacency(p.ego_boxes)
        A2[k, :nb, :nb] = adjacency(p.collab_boxes)
        G[k, p.true_matches[:, 0], p.true_matches[:, 1]] = 1.0
    sizes1 = torch.tensor([len(p.ego_boxes) for p in pairs])
    sizes2 = torch.tensor([len(p.collab_boxes) for p in pairs])
    return (torch.from_numpy(F1), torch.from_numpy(F2), torch.from_numpy(A1),
            torch.from_numpy(A2), sizes1, sizes2, torch.from_numpy(G))


def _matching_accuracy(network: Any, arch: PcaGmArchitecture, pairs: Iterable[ScenePair]
                       ) -> float:
    """Share of true matches that Hungarian on the network's output assigns correctly."""
    import pygmtools

    hit = total = 0
    for p in pairs:
        if len(p.true_matches) == 0:
            continue
        X = pygmtools.hungarian(match_scores(network, arch, p.ego_boxes, p.collab_boxes),
                                backend="numpy")
        hit += int(X[p.true_matches[:, 0], p.true_matches[:, 1]].sum())
        total += len(p.true_matches)
    return hit / total if total else float("nan")


def train_pcagm(
    out: str | Path,
    *,
    n_steps: int = 1500,
    batch_size: int = 8,
    learning_rate: float = 3e-3,
    max_grad_norm: float | None = 1.0,
    n_validation: int = 200,
    sim_presets: Sequence[str] = (),
    sim_frames: int = 0,
    architecture: PcaGmArchitecture | None = None,
    seed: int = 0,
    command: str = "",
    max_seconds: float | None = None,
) -> dict:
    """Train PCA-GM from scratch with pygmtools' permutation loss and write ``out`` (``.npz``
    weights, :mod:`freealign._weights`) and the record ``out`` with suffix ``.json``.

    Every step draws a fresh batch of :func:`sensed_pairs` (and, with ``sim_presets``,
    pairs from ``freealign.sim.generate`` are mixed in one batch in four). Adam with a cosine
    learning-rate decay. Validation: held-out synthetic pairs (seed ``seed + 1``): matching
    accuracy of Hungarian on the network's output, and recall / false accepts of
    :func:`pcagm_align` on the pairs with at least 3 common objects.

    Args:
        out: weights file to write (its folder is created).
        n_steps: optimiser steps.
        batch_size: pairs per step.
        learning_rate: Adam's initial learning rate.
        max_grad_norm: gradients are clipped to this norm (None: not clipped).
        n_validation: validation pairs.
        sim_presets, sim_frames: simulator presets and frames per preset to add (0: none).
        architecture: network shape; the default :class:`PcaGmArchitecture` otherwise.
        seed: seeds torch and the data.
        command: how this was run (recorded).
        max_seconds: stop early after this much training time.

    Returns:
        The record written to the ``.json`` file.
    """
    import pygmtools
    import torch

    out = Path(out)
    if out.suffix != ".npz":
        raise ValueError(f"out: expected a .npz weights file, got {out}")
    arch = architecture if architecture is not None else PcaGmArchitecture()
    torch.manual_seed(seed)
    gen = np.random.default_rng(seed)
    network = _build_network(arch)
    network.train()
    optimiser = torch.optim.Adam(network.parameters(), lr=learning_rate)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, T_max=n_steps)
    use_sim = bool(sim_presets) and sim_frames > 0
    sim = sim_pairs(sim_presets, sim_frames, seed + 1000) if use_sim else []
    start = time.perf_counter()
    losses: list[float] = []
    step = 0
    for step in range(n_steps):
        if sim and step % 4 == 3:
            pairs = [sim[int(k)] for k in gen.integers(0, len(sim), batch_size)]
        else:
            pairs = list(sensed_pairs(batch_size, gen))
        F1, F2, A1, A2, n1, n2, G = _batch(pairs)
        X = _forward(network, arch, F1, F2, A1, A2, n1, n2)
        with warnings.catch_warnings():  # pygmtools indexes with a list (deprecated in torch)
            warnings.simplefilter("ignore", UserWarning)
            loss = pygmtools.utils.permutation_loss(X.clamp(0.0, 1.0), G, n1, n2,
                                                    backend="pytorch")
        optimiser.zero_grad()
        loss.backward()
        if max_grad_norm is not None:
            torch.nn.utils.clip_grad_norm_(network.parameters(), max_grad_norm)
        optimiser.step()
        schedule.step()
        losses.append(float(loss.detach()))
        if step % 100 == 0:
            log.info("step %d loss %.4f (%.0f s)", step, losses[-1],
                     time.perf_counter() - start)
        if max_seconds is not None and time.perf_counter() - start > max_seconds:
            break
    train_s = time.perf_counter() - start
    network.eval()
    validation = list(sensed_pairs(n_validation, seed + 1))
    accuracy = _matching_accuracy(network, arch, validation)
    sim_validation = (sim_pairs(sim_presets, max(5, sim_frames // 5), seed + 2000)
                      if sim else [])
    sim_accuracy = _matching_accuracy(network, arch, sim_validation) if sim else None
    save_state(out, {k: v.detach().cpu().numpy() for k, v in network.state_dict().items()})
    out.with_suffix(".json").write_text(json.dumps({"architecture": asdict(arch)}) + "\n")
    _load.cache_clear()
    solvable = [p for p in validation if len(p.true_matches) >= 3]
    n_ok = n_fa = 0
    from freealign.evaluation.metrics import CORRECT_TRANSLATION_M
    from freealign.geometry import pose_error

    for p in validation:
        res = pcagm_align(p.ego_boxes, p.collab_boxes, ego_labels=p.ego_labels,
                          collab_labels=p.collab_labels, weights=out)
        if not res.success:
            continue
        dt, _ = pose_error(res.transform, p.T_ego_from_collab)
        if dt <= CORRECT_TRANSLATION_M and len(p.true_matches) >= 3:
            n_ok += 1
        else:
            n_fa += 1
    record = {
        "architecture": asdict(arch),
        "features": _feature_record(),
        "training": {
            "data": "freealign.evaluation.planted.make_sensed_pair (car-like boxes, random "
                    "scatter or street rows, random SE(2), range 40-100 m, misses, ~1 false "
                    "positive per agent, 0.1 m centre noise), a fresh batch every step"
                    + (f"; freealign.sim presets {list(sim_presets)} x {sim_frames} frames, "
                       f"seed {seed + 1000} ({len(sim)} pairs), one batch in four"
                       if sim else ""),
            "loss": "pygmtools.utils.permutation_loss",
            "optimiser": f"Adam lr {learning_rate}, cosine decay over {n_steps} steps, "
                         f"gradient norm clipped to {max_grad_norm}",
            "steps_done": step + 1, "batch_size": batch_size, "seed": seed,
            "train_seconds": round(train_s, 1),
            "final_loss_mean_last_100": float(np.mean(losses[-100:])) if losses else None,
            "command": command,
            "torch": torch.__version__, "pygmtools": pygmtools.__version__,
        },
        "validation": {
            "data": f"{n_validation} make_sensed_pair pairs, seed {seed + 1}",
            "matching_accuracy": accuracy,
            "n_solvable": len(solvable),
            "recall": n_ok / len(solvable) if solvable else None,
            "n_false_accepts": n_fa,
            "sim": None if not sim else {
                "data": f"freealign.sim presets {list(sim_presets)} x "
                        f"{max(5, sim_frames // 5)} frames, seed {seed + 2000} "
                        f"({len(sim_validation)} pairs)",
                "matching_accuracy": sim_accuracy},
        },
    }
    out.with_suffix(".json").write_text(json.dumps(record, indent=2) + "\n")
    _load.cache_clear()
    return record


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m freealign.baselines.pcagm_train (--out PATH.npz | --overwrite-shipped)
    [--steps N] [--seed S] [--sim-frames N]``: train and write the weights (the shipped
    ``freealign/weights/pcagm.npz`` only with ``--overwrite-shipped``)."""
    import argparse
    import shlex
    import sys

    parser = argparse.ArgumentParser(prog="python -m freealign.baselines.pcagm_train",
                                     description="Train PCA-GM from scratch on simulated pairs.")
    parser.add_argument("--out", type=Path, default=None,
                        help="weights file to write (.npz; required unless --overwrite-shipped)")
    parser.add_argument("--overwrite-shipped", action="store_true",
                        help="allow replacing the shipped weights (the default --out then)")
    parser.add_argument("--steps", type=int, default=6000)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--learning-rate", type=float, default=3e-3)
    parser.add_argument("--max-grad-norm", type=float, default=1.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--validation", type=int, default=300)
    parser.add_argument("--sim-presets", nargs="*", default=["opv2v", "dair", "v2xsim"])
    parser.add_argument("--sim-frames", type=int, default=0,
                        help="frames per simulator preset to mix in (default 0: synthetic only)")
    args = parser.parse_args(argv)
    shipped = weights_path()
    if args.out is None and not args.overwrite_shipped:
        parser.error("--out: expected the weights file to write (.npz); the shipped weights "
                     "are replaced only with --overwrite-shipped")
    out = shipped if args.out is None else args.out
    if out.resolve().parent == shipped.resolve().parent and not args.overwrite_shipped:
        parser.error(f"--out: {out} is in the package's shipped weights folder; pass "
                     "--overwrite-shipped to replace them")
    import torch

    torch.set_num_threads(1)  # the entry point's choice (docs/design.md section 5: one thread)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    command = "python -m freealign.baselines.pcagm_train " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv))
    record = train_pcagm(out, n_steps=args.steps, batch_size=args.batch_size,
                         learning_rate=args.learning_rate, max_grad_norm=args.max_grad_norm,
                         n_validation=args.validation,
                         sim_presets=args.sim_presets, sim_frames=args.sim_frames,
                         seed=args.seed, command=command)
    log.info("trained in %.0f s; validation %s", record["training"]["train_seconds"],
             record["validation"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
