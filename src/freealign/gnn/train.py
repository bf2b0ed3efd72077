"""Training of the edge-feature network (``freealign train``).

Data: :func:`freealign.gnn.data.sim_training_pairs` on the presets (seed ``seed``) plus the
V2X-Sim training scenes (:func:`freealign.gnn.data.v2xsim_split`); validation on other
simulated scenes (seed ``seed + 100``) plus the V2X-Sim validation scene. Each step augments a
batch of pairs with centre noise, runs the network on both agents' graphs and minimises the
contrastive loss (:mod:`freealign.gnn.loss`) with Adam. After every epoch the threshold is
calibrated on the validation positives and the downstream metric (recall and false accepts of
``align`` with the feature test on, :func:`freealign.gnn.calibrate.downstream`) is measured;
the best epoch is kept, its threshold is then chosen among :attr:`TrainConfig.keep_choices`
by the same metric, and the weights (``.npz``, :mod:`freealign._weights`) and their record
(``.json``: data, command, seed, validation) are written. Deterministic for a seed at a given
torch thread count (``freealign train`` runs torch on one thread; :func:`train` leaves the
caller's thread settings alone).
"""

from __future__ import annotations

import copy
import json
import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from freealign._version import __version__
from freealign._weights import save_state
from freealign.align import AlignConfig
from freealign.evaluation.splits import V2XSIM_TEST_SCENES, V2XSIM_VALIDATION_SCENES
from freealign.gnn.calibrate import calibrate_threshold, downstream, edge_distances
from freealign.gnn.data import (
    TrainingPair,
    augment,
    pairs_from_cases,
    sim_training_pairs,
    v2xsim_split,
)
from freealign.gnn.features import feature_record
from freealign.gnn.loss import contrastive_loss, sample_edges
from freealign.gnn.model import GnnArchitecture, LearnedEdgeFeatures, batch_inputs

__all__ = ["TrainConfig", "train"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """Training settings (recorded with the weights).

    Attributes:
        presets: simulator presets to train on (empty: none).
        sim_frames: frames generated per preset for training (validation: a third of it).
        sim_stride: keep every this-many simulated pairs.
        v2xsim_stride: keep every this-many V2X-Sim training pairs (consecutive frames are
            near copies).
        epochs: passes over the training pairs.
        batch_size: pairs per optimiser step.
        learning_rate: Adam's initial learning rate (cosine decay over all steps).
        margin: gamma of the contrastive loss.
        hard_fraction: share of hard negatives (:func:`freealign.gnn.loss.sample_edges`).
        max_centre_noise_m: augmentation centre noise bound (m).
        keep: share of validation positives under the threshold during training.
        keep_choices: thresholds tried at the end (shares of positives kept).
        max_validation_pairs: validation pairs of the downstream metric (evenly spaced).
        seed: seeds torch, the sampling and the simulated scenes.
        architecture: the network's shape.
    """

    presets: tuple[str, ...] = ("opv2v", "dair", "v2xsim")
    sim_frames: int = 300
    sim_stride: int = 2
    v2xsim_stride: int = 4
    epochs: int = 12
    batch_size: int = 16
    learning_rate: float = 3e-3
    margin: float = 1.0
    hard_fraction: float = 0.5
    max_centre_noise_m: float = 0.15
    keep: float = 0.95
    keep_choices: tuple[float, ...] = (0.8, 0.9, 0.95, 0.98, 0.99)
    max_validation_pairs: int = 600
    seed: int = 0
    architecture: GnnArchitecture = field(default_factory=GnnArchitecture)

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "sim_stride", "v2xsim_stride",
                     "max_validation_pairs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if self.sim_frames < 0:
            raise ValueError(f"sim_frames: expected >= 0, got {self.sim_frames}")
        if not self.keep_choices or not all(0 < k <= 1 for k in (self.keep, *self.keep_choices)):
            raise ValueError("keep, keep_choices: expected shares in (0, 1]")


def _spaced(pairs: list[TrainingPair], limit: int) -> list[TrainingPair]:
    if len(pairs) <= limit:
        return pairs
    return [pairs[int(k)] for k in np.linspace(0, len(pairs) - 1, limit).round()]


def _datasets(cfg: TrainConfig, data_dir: Path | None
              ) -> tuple[list[TrainingPair], list[TrainingPair], dict]:
    train_pairs: list[TrainingPair] = []
    validation: list[TrainingPair] = []
    info: dict = {}
    if cfg.presets and cfg.sim_frames > 0:
        train_pairs += sim_training_pairs(cfg.presets, cfg.sim_frames, cfg.seed,
                                          stride=cfg.sim_stride)
        val_frames = max(10, cfg.sim_frames // 3)
        validation += sim_training_pairs(cfg.presets, val_frames, cfg.seed + 100)
        info["sim"] = {"presets": list(cfg.presets), "train_frames": cfg.sim_frames,
                       "train_seeds": [cfg.seed + k for k in range(len(cfg.presets))],
                       "validation_frames": val_frames,
                       "validation_seeds": [cfg.seed + 100 + k for k in range(len(cfg.presets))]}
    if data_dir is not None:
        split = v2xsim_split(data_dir)
        train_pairs += pairs_from_cases(split["train"], source="v2xsim",
                                        stride=cfg.v2xsim_stride)
        validation += pairs_from_cases(split["validation"], source="v2xsim", min_common=0,
                                       stride=2)
        info["v2xsim"] = {"validation_scenes": list(V2XSIM_VALIDATION_SCENES),
                          "held_out_scenes": list(V2XSIM_TEST_SCENES),
                          "train_stride": cfg.v2xsim_stride, "validation_stride": 2}
    if not train_pairs:
        raise ValueError("no training pairs: give simulator presets with sim_frames > 0, or a "
                         "V2X-Sim data folder")
    if not validation:
        raise ValueError("no validation pairs")
    info["n_train_pairs"] = len(train_pairs)
    info["n_validation_pairs"] = len(validation)
    return train_pairs, validation, info


def train(out: str | Path, *, config: TrainConfig | None = None,
          data_dir: str | Path | None = None, checkpoint_dir: str | Path | None = None,
          command: str = "", progress: bool = True) -> dict:
    """Train the edge-feature network, write ``out`` (``.npz`` weights, numpy arrays of the
    ``state_dict``) and ``out`` with the suffix ``.json`` (the record), and return the record.

    Args:
        out: weights file to write (its folder is created).
        config: :class:`TrainConfig` (defaults otherwise).
        data_dir: folder of V2X-Sim ``scene_*.jsonl`` (None: simulator only).
        checkpoint_dir: where each epoch's weights and optimiser state go (torch ``.pt``
            files; None: nowhere).
        command: how this was run (recorded).
        progress: show tqdm bars.

    Raises:
        ValueError: ``out`` is not an ``.npz`` path, no training or validation pairs, bad
            settings.
    """
    import torch

    from freealign.gnn.network import build_network

    out = Path(out)
    if out.suffix != ".npz":
        raise ValueError(f"out: expected a .npz weights file, got {out}")
    cfg = config if config is not None else TrainConfig()
    torch.manual_seed(cfg.seed)
    gen = np.random.default_rng(cfg.seed)
    start = time.perf_counter()
    train_pairs, validation, data_info = _datasets(cfg, None if data_dir is None
                                                   else Path(data_dir))
    val_metric = _spaced(validation, cfg.max_validation_pairs)
    val_positives = [p for p in validation if p.n_common >= 3]
    align_cfg = AlignConfig()
    baseline = downstream(val_metric, align_cfg, None)
    log.info("validation without the GNN: %s", baseline)
    network = build_network(cfg.architecture)
    optimiser = torch.optim.Adam(network.parameters(), lr=cfg.learning_rate)
    steps_per_epoch = (len(train_pairs) + cfg.batch_size - 1) // cfg.batch_size
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(
        optimiser, T_max=cfg.epochs * steps_per_epoch)
    history = []
    best: tuple[float, int, dict, float] | None = None
    for epoch in range(cfg.epochs):
        network.train()
        order = gen.permutation(len(train_pairs))
        losses = []
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{cfg.epochs}",
                   unit="step", disable=not progress)
        for step in bar:
            batch = [augment(train_pairs[k], gen, max_centre_noise_m=cfg.max_centre_noise_m)
                     for k in order[step * cfg.batch_size:(step + 1) * cfg.batch_size]]
            W_a = network(*[torch.from_numpy(x) for x in batch_inputs([p.ego for p in batch])])
            W_b = network(*[torch.from_numpy(x)
                            for x in batch_inputs([p.collab for p in batch])])
            samples = sample_edges([p.matches for p in batch], [p.ego.distance for p in batch],
                                   [p.collab.distance for p in batch], gen,
                                   hard_fraction=cfg.hard_fraction)
            loss, _ = contrastive_loss(W_a, W_b, samples, cfg.margin)
            optimiser.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(network.parameters(), 5.0)
            optimiser.step()
            schedule.step()
            losses.append(float(loss.detach()))
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}")
        network.eval()
        test = LearnedEdgeFeatures.from_network(network, 1.0)
        positive, negative = edge_distances(test, val_positives)
        threshold = calibrate_threshold(positive, cfg.keep)
        result = downstream(val_metric, align_cfg, test.with_threshold(threshold))
        entry = {"epoch": epoch + 1, "loss_mean": float(np.mean(losses)),
                 "threshold": threshold,
                 "hard_negatives_rejected": float((negative > threshold).mean())
                 if len(negative) else None,
                 "recall": result.recall, "n_correct": result.n_correct,
                 "n_false_accepts": result.n_false_accepts}
        history.append(entry)
        log.info("epoch %d: %s", epoch + 1, entry)
        state = copy.deepcopy(network.state_dict())
        if best is None or result.score() >= best[0]:
            best = (result.score(), epoch + 1, state, threshold)
        if checkpoint_dir is not None:
            ckpt = Path(checkpoint_dir)
            ckpt.mkdir(parents=True, exist_ok=True)
            torch.save({"epoch": epoch + 1, "model": state,
                        "optimiser": optimiser.state_dict(), "validation": entry},
                       ckpt / f"epoch_{epoch + 1:03d}.pt")
    assert best is not None
    network.load_state_dict(best[2])
    network.eval()
    test = LearnedEdgeFeatures.from_network(network, 1.0)
    positive, negative = edge_distances(test, val_positives)
    choices = []
    for keep in cfg.keep_choices:
        threshold = calibrate_threshold(positive, keep)
        res = downstream(val_metric, align_cfg, test.with_threshold(threshold))
        choices.append({"keep": keep, "threshold": threshold,
                        "hard_negatives_rejected": float((negative > threshold).mean())
                        if len(negative) else None,
                        "recall": res.recall, "n_correct": res.n_correct,
                        "n_false_accepts": res.n_false_accepts, "score": res.score()})
    chosen = max(choices, key=lambda c: (c["score"], c["keep"]))
    record = {
        "architecture": asdict(cfg.architecture),
        "features": feature_record(),
        "threshold": chosen["threshold"],
        "training": {
            "config": {k: (list(v) if isinstance(v, tuple) else v)
                       for k, v in asdict(cfg).items() if k != "architecture"},
            "data": data_info,
            "loss": "contrastive (freealign.gnn.loss): squared L2 on corresponding edges, "
                    f"hinge^2 beyond margin {cfg.margin} on one negative per positive, "
                    f"{cfg.hard_fraction:.0%} of them length-compatible within 1 m",
            "augmentation": f"centre noise N(0, s^2), s ~ U(0, {cfg.max_centre_noise_m}) m "
                            "per agent",
            "command": command, "seed": cfg.seed,
            "seconds": round(time.perf_counter() - start, 1),
            "torch": torch.__version__, "freealign": __version__,
        },
        "validation": {
            "metric": "downstream: align() with the feature test on "
                      f"{len(val_metric)} validation pairs (docs/design.md section 5), score = "
                      "correct - 10 x false accepts",
            "without_gnn": {"recall": baseline.recall, "n_correct": baseline.n_correct,
                            "n_false_accepts": baseline.n_false_accepts,
                            "n_solvable": baseline.n_solvable, "n_pairs": baseline.n_pairs},
            "history": history,
            "best_epoch": best[1],
            "threshold_choices": choices,
            "chosen": chosen,
        },
    }
    save_state(out, {k: v.detach().cpu().numpy() for k, v in network.state_dict().items()})
    out.with_suffix(".json").write_text(json.dumps(record, indent=2) + "\n")
    from freealign.gnn import _load

    _load.cache_clear()
    return record
