"""Training PCA-GM (:mod:`freealign.baselines.pcagm`) from scratch: planted pairs
(:func:`synthetic_pair`), pairs from the simulator (:func:`sim_pairs`), pygmtools' permutation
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
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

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
from freealign.geometry import se2_inverse, se2_matrix, transform_boxes

__all__ = ["SyntheticPair", "sim_pairs", "synthetic_pair", "synthetic_pairs", "train_pcagm"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SyntheticPair:
    """A planted pair with known truth.

    Attributes:
        ego_boxes, collab_boxes: ``(N, 7)`` / ``(M, 7)`` detections, each in its own frame.
        ego_labels, collab_labels: ``(N,)`` / ``(M,)`` classes (1 car, 2 other).
        T_ego_from_collab: ``(3, 3)`` true transform.
        true_matches: ``(K, 2)`` (ego index, collaborator index) of the same objects.
    """

    ego_boxes: NDArray[np.float64]
    collab_boxes: NDArray[np.float64]
    ego_labels: NDArray[np.int64]
    collab_labels: NDArray[np.int64]
    T_ego_from_collab: NDArray[np.float64]
    true_matches: NDArray[np.int64]


def _world(gen: np.random.Generator, extent_m: float) -> tuple[NDArray, NDArray]:
    """A world of boxes ``(W, 7)`` and labels ``(W,)``: random scatter or cars along a street
    grid (parked rows with repeated spacing, as in CARLA towns)."""
    if gen.random() < 0.5:
        n = int(gen.integers(30, 160))
        centres = gen.uniform(-extent_m / 2, extent_m / 2, size=(n, 2))
        yaw = gen.uniform(-np.pi, np.pi, n)
    else:
        spacing = gen.uniform(40.0, 90.0)
        lines = np.arange(-extent_m / 2, extent_m / 2, spacing) + gen.uniform(0, spacing)
        pts, yaws = [], []
        for axis in (0, 1):
            for line in lines:
                for lane in (-5.25, -1.75, 1.75, 5.25):
                    if gen.random() < 0.4:
                        continue
                    s = -extent_m / 2 + gen.uniform(0, 10)
                    while s < extent_m / 2:
                        s += gen.uniform(5.5, 7.0) if gen.random() < 0.6 else gen.uniform(8, 40)
                        p = (s, line + lane) if axis == 0 else (line + lane, s)
                        pts.append(p)
                        yaws.append(axis * np.pi / 2 + (np.pi if lane < 0 else 0.0))
        centres = np.array(pts).reshape(-1, 2)
        yaw = np.array(yaws) + gen.normal(0, 0.05, len(yaws))
        keep = gen.random(len(centres)) < gen.uniform(0.3, 0.9)
        centres, yaw = centres[keep], yaw[keep]
    n = len(centres)
    labels = np.where(gen.random(n) < 0.15, 2, 1).astype(np.int64)
    size = np.column_stack([gen.uniform(3.8, 5.2, n), gen.uniform(1.7, 2.1, n),
                            gen.uniform(1.4, 1.8, n)])
    other = labels == 2
    size[other] = np.column_stack([gen.uniform(0.5, 12.0, other.sum()),
                                   gen.uniform(0.5, 2.8, other.sum()),
                                   gen.uniform(1.0, 3.5, other.sum())])
    boxes = np.column_stack([centres, size[:, 2] / 2, size, yaw])
    return boxes, labels


def _observe(gen: np.random.Generator, world: NDArray, labels: NDArray, pose: NDArray,
             range_m: float, noise_m: float, max_boxes: int
             ) -> tuple[NDArray, NDArray, NDArray]:
    """What an agent at ``pose`` ``(3, 3)`` detects: boxes in its frame ``(N, 7)``, labels,
    and the world index of each (-1 for a false positive)."""
    local = transform_boxes(se2_inverse(pose), world)
    dist = np.hypot(local[:, 0], local[:, 1])
    p_detect = 0.97 - 0.35 * dist / range_m
    seen = np.flatnonzero((dist <= range_m) & (gen.random(len(world)) < p_detect))
    seen = seen[np.argsort(dist[seen])][:max_boxes]
    boxes = local[seen].copy()
    k = len(boxes)
    boxes[:, :2] += gen.normal(0.0, noise_m, (k, 2)) * (0.5 + dist[seen, None] / range_m)
    boxes[:, 3:6] *= np.exp(gen.normal(0.0, 0.04, (k, 3)))
    boxes[:, 6] += gen.normal(0.0, np.radians(2.0), k) + np.pi * (gen.random(k) < 0.1)
    n_false = int(gen.poisson(1.0))
    fp = np.zeros((n_false, 7))
    r, a = range_m * np.sqrt(gen.random(n_false)), gen.uniform(-np.pi, np.pi, n_false)
    fp[:, 0], fp[:, 1] = r * np.cos(a), r * np.sin(a)
    fp[:, 3:6] = np.column_stack([gen.uniform(3.5, 5.5, n_false), gen.uniform(1.6, 2.2, n_false),
                                  gen.uniform(1.3, 1.9, n_false)])
    fp[:, 2] = fp[:, 5] / 2
    fp[:, 6] = gen.uniform(-np.pi, np.pi, n_false)
    boxes = np.vstack([boxes, fp])[:max_boxes]
    lab = np.concatenate([labels[seen], np.ones(n_false, dtype=np.int64)])[:max_boxes]
    ids = np.concatenate([seen, -np.ones(n_false, dtype=np.int64)])[:max_boxes]
    perm = gen.permutation(len(boxes))
    return boxes[perm], lab[perm], ids[perm]


def synthetic_pair(rng: int | np.random.Generator | None = None, *, noise_m: float = 0.1,
                   max_boxes: int = 40) -> SyntheticPair:
    """One planted pair: a world of car-like boxes (random scatter or street rows), two agents
    5-80 m apart with random SE(2) poses, each detecting within 40-100 m with misses growing
    with distance, centre noise ``noise_m`` (m per axis, growing to 1.5x at the range), 4 %
    size noise, 2 deg yaw noise, 10 % yaw flips by pi, about one false positive per agent,
    at most ``max_boxes`` boxes per agent (the nearest)."""
    gen = as_generator(rng)
    world, labels = _world(gen, 240.0)
    ego_pose = se2_matrix(gen.uniform(-30, 30), gen.uniform(-30, 30), gen.uniform(-np.pi, np.pi))
    dist, bearing = gen.uniform(5.0, 80.0), gen.uniform(-np.pi, np.pi)
    collab_pose = se2_matrix(ego_pose[0, 2] + dist * np.cos(bearing),
                             ego_pose[1, 2] + dist * np.sin(bearing), gen.uniform(-np.pi, np.pi))
    a, la, ida = _observe(gen, world, labels, ego_pose, gen.uniform(40, 100), noise_m,
                          max_boxes)
    b, lb, idb = _observe(gen, world, labels, collab_pose, gen.uniform(40, 100), noise_m,
                          max_boxes)
    where_b = {int(w): j for j, w in enumerate(idb) if w >= 0}
    matches = np.array([(i, where_b[int(w)]) for i, w in enumerate(ida) if int(w) in where_b],
                       dtype=np.int64).reshape(-1, 2)
    return SyntheticPair(a, b, la, lb, se2_inverse(ego_pose) @ collab_pose, matches)


def synthetic_pairs(n_pairs: int, rng: int | np.random.Generator | None = None, **kwargs
                    ) -> Iterator[SyntheticPair]:
    """``n_pairs`` pairs of :func:`synthetic_pair` with at least 3 boxes per agent."""
    gen = as_generator(rng)
    made = 0
    while made < n_pairs:
        pair = synthetic_pair(gen, **kwargs)
        if len(pair.ego_boxes) >= 3 and len(pair.collab_boxes) >= 3:
            made += 1
            yield pair


def sim_pairs(presets: Sequence[str], n_frames: int, rng: int | np.random.Generator | None
              ) -> list[SyntheticPair]:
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
            out.append(SyntheticPair(a, b, case.ego_labels[ia], case.collab_labels[ib],
                                     case.T_true, m))
    return out


# --------------------------------------------------------------------------------------------
# training


def _batch(pairs: Sequence[SyntheticPair]):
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


def _matching_accuracy(network: Any, arch: PcaGmArchitecture, pairs: Iterable[SyntheticPair]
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

    Every step draws a fresh batch of :func:`synthetic_pair` pairs (and, with ``sim_presets``,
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
            pairs = list(synthetic_pairs(batch_size, gen))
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
    validation = list(synthetic_pairs(n_validation, seed + 1))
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
            "data": "freealign.baselines.pcagm_train.synthetic_pair (car-like boxes, random scatter or street "
                    "rows, random SE(2), range 40-100 m, misses, ~1 false positive per agent, "
                    "0.1 m centre noise), a fresh batch every step"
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
            "data": f"{n_validation} synthetic_pair pairs, seed {seed + 1}",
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

    torch.set_num_threads(1)  # the entry point's choice (DESIGN.md section 5: one thread)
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
