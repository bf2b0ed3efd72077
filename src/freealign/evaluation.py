"""Run an aligner over many pairs with known truth and collect DESIGN.md section 5 outcomes."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from freealign.align import AlignResult
from freealign.datasets.v2xsim import agent_pairs, load_v2xsim
from freealign.metrics import PairOutcome, count_common, pose_error

__all__ = ["PairCase", "evaluate", "v2xsim_cases"]

Aligner = Callable[..., AlignResult]


@dataclass(frozen=True)
class PairCase:
    """One (ego, collaborator) pair with its truth.

    Attributes:
        ego_boxes, collab_boxes: ``(N, 7)`` / ``(M, 7)`` detections, each in its own frame.
        ego_labels, collab_labels, ego_scores, collab_scores: per-box arrays.
        T_true: ``(3, 3)`` true ``T_ego_from_collab``.
        n_common: one-to-one detection correspondences within 1 m under ``T_true``.
        name: where the pair comes from (scene, frame, agents).
    """

    ego_boxes: NDArray[np.float64]
    collab_boxes: NDArray[np.float64]
    ego_labels: NDArray[np.int64]
    collab_labels: NDArray[np.int64]
    ego_scores: NDArray[np.float64]
    collab_scores: NDArray[np.float64]
    T_true: NDArray[np.float64]
    n_common: int
    name: str


def v2xsim_cases(path: str | Path) -> Iterator[PairCase]:
    """Every ordered agent pair of every frame of the V2X-Sim JSON Lines at ``path``."""
    for frame in load_v2xsim(path):
        for ego, collab, T in agent_pairs(frame):
            yield PairCase(
                ego_boxes=ego.boxes, collab_boxes=collab.boxes,
                ego_labels=ego.labels, collab_labels=collab.labels,
                ego_scores=ego.scores, collab_scores=collab.scores,
                T_true=T,
                n_common=count_common(ego.boxes[:, :2], collab.boxes[:, :2], T),
                name=f"scene {frame.scene} frame {frame.frame} ego {ego.agent_id} "
                     f"collab {collab.agent_id}",
            )


def evaluate(aligner: Aligner, cases: Iterable[PairCase], *, progress: bool = True,
             **kwargs) -> list[PairOutcome]:
    """Call ``aligner(ego_boxes, collab_boxes, ego_labels=..., ...)`` on every case, timed
    (wall clock, ms)."""
    outcomes = []
    for case in tqdm(list(cases), disable=not progress, desc="pairs", unit="pair"):
        start = time.perf_counter()
        res = aligner(case.ego_boxes, case.collab_boxes, ego_labels=case.ego_labels,
                      collab_labels=case.collab_labels, ego_scores=case.ego_scores,
                      collab_scores=case.collab_scores, **kwargs)
        ms = (time.perf_counter() - start) * 1e3
        T = res.transform if res.success else res.estimate
        dt, dr = pose_error(T, case.T_true)
        outcomes.append(PairOutcome(n_common=case.n_common, accepted=res.success,
                                    translation_error_m=dt, rotation_error_deg=dr,
                                    time_ms=ms, reason=res.reason))
    return outcomes
