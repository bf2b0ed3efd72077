"""Training pairs for the edge-feature network: simulator presets and V2X-Sim, split by scene.

A :class:`TrainingPair` is one ordered agent pair with its true correspondences (one-to-one
within 1 m under the true transform, :func:`freealign.datasets.cases.common_correspondences`). Pairs
come from ``freealign.sim.generate`` (one seed for training, another for validation, others
for benchmarks) and from the V2X-Sim scenes of the V2X-Sim export (docs/datasets.md) split by scene as
:mod:`freealign.evaluation.splits` fixes it (validation on
:data:`~freealign.evaluation.splits.V2XSIM_VALIDATION_SCENES`, the
:data:`~freealign.evaluation.splits.V2XSIM_TEST_SCENES` held out; every other scene trains).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from freealign._rng import as_generator
from freealign.datasets.cases import PairCase, common_correspondences, frame_cases
from freealign.evaluation.splits import V2XSIM_TEST_SCENES, V2XSIM_VALIDATION_SCENES
from freealign.graph import SalientGraph, build_graph

__all__ = [
    "MAX_TRAINING_BOXES",
    "TrainingPair",
    "augment",
    "pairs_from_cases",
    "sim_training_pairs",
    "v2xsim_split",
]

log = logging.getLogger(__name__)

MAX_TRAINING_BOXES = 48
"""Training pairs keep each agent's nearest boxes up to this many (bounds the padding)."""


@dataclass(frozen=True)
class TrainingPair:
    """One ordered agent pair with its truth.

    Attributes:
        ego, collab: the two agents' salient-object graphs (each in its own frame).
        matches: ``(K, 2)`` int true correspondences (ego index, collaborator index).
        T_true: ``(3, 3)`` true ``T_ego_from_collab``.
        source: where the pair comes from (data set, scene, frame, agents).
    """

    ego: SalientGraph
    collab: SalientGraph
    matches: NDArray[np.int64]
    T_true: NDArray[np.float64]
    source: str

    @property
    def n_common(self) -> int:
        return int(self.matches.shape[0])


def _nearest(boxes: NDArray[np.float64], limit: int) -> NDArray[np.int64]:
    return np.sort(np.argsort(np.hypot(boxes[:, 0], boxes[:, 1]), kind="stable")[:limit])


def pairs_from_cases(cases: Iterable[PairCase], *, source: str, min_common: int = 3,
                     max_boxes: int = MAX_TRAINING_BOXES, stride: int = 1
                     ) -> list[TrainingPair]:
    """Training pairs of every ``stride``-th case with at least ``min_common`` true
    correspondences among each agent's ``max_boxes`` nearest boxes."""
    out = []
    for k, case in enumerate(cases):
        if k % stride:
            continue
        ia, ib = _nearest(case.ego_boxes, max_boxes), _nearest(case.collab_boxes, max_boxes)
        if len(ia) < 3 or len(ib) < 3:
            continue
        ga = build_graph(case.ego_boxes[ia], scores=case.ego_scores[ia],
                         labels=case.ego_labels[ia])
        gb = build_graph(case.collab_boxes[ib], scores=case.collab_scores[ib],
                         labels=case.collab_labels[ib])
        matches = common_correspondences(ga.centres, gb.centres, case.T_true)
        if len(matches) >= min_common:
            out.append(TrainingPair(ga, gb, matches, case.T_true, f"{source} {case.name}"))
    return out


def sim_training_pairs(presets: Sequence[str], n_frames: int, seed: int, *, stride: int = 1,
                       **overrides) -> list[TrainingPair]:
    """Pairs from ``freealign.sim.generate(preset, n_frames=n_frames, rng=seed + k)`` for the
    k-th preset (``overrides`` go to the simulator)."""
    from freealign.sim import generate

    out: list[TrainingPair] = []
    for k, preset in enumerate(presets):
        frames = generate(preset, n_frames=n_frames, rng=seed + k, **overrides)
        pairs = pairs_from_cases(frame_cases(frames), source=f"sim {preset} seed {seed + k}",
                                 stride=stride)
        log.info("sim %s: %d pairs", preset, len(pairs))
        out += pairs
    return out


def v2xsim_split(path: str | Path) -> dict[str, list[PairCase]]:
    """The V2X-Sim cases at ``path`` (a folder of ``scene_*.jsonl``) split by scene:
    ``{"train": ..., "validation": ..., "test": ...}``."""
    from freealign.datasets import load_v2xsim

    split: dict[str, list[PairCase]] = {"train": [], "validation": [], "test": []}
    for frame in load_v2xsim(path):
        part = ("validation" if frame.scene in V2XSIM_VALIDATION_SCENES
                else "test" if frame.scene in V2XSIM_TEST_SCENES else "train")
        split[part] += list(frame_cases([frame]))
    return split


def augment(pair: TrainingPair, rng: int | np.random.Generator | None, *,
            max_centre_noise_m: float = 0.15) -> TrainingPair:
    """``pair`` with extra Gaussian centre noise on both agents (per-axis standard deviation
    drawn uniformly in ``[0, max_centre_noise_m]`` per agent); the truth is kept."""
    gen = as_generator(rng)

    def jitter(g: SalientGraph) -> SalientGraph:
        boxes = g.boxes.copy()
        sigma = gen.uniform(0.0, max_centre_noise_m)
        boxes[:, :2] += gen.normal(0.0, sigma, size=(len(boxes), 2))
        return build_graph(boxes, scores=g.scores, labels=g.labels)

    return replace(pair, ego=jitter(pair.ego), collab=jitter(pair.collab))
