"""Planted truth: car-like layouts and ego/collaborator pairs with a known relative pose and
known correspondences, for tests, benchmarks, training and attacks.

Boxes are float64 ``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` (m, rad).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from freealign._rng import as_generator
from freealign.geometry import se2_inverse, se2_matrix, transform_boxes

__all__ = [
    "ScenePair",
    "make_layout",
    "make_pair",
    "random_se2",
]

CAR_LENGTH_M = (3.8, 5.2)
CAR_WIDTH_M = (1.7, 2.1)
CAR_HEIGHT_M = (1.4, 1.8)
MIN_CENTRE_SEPARATION_M = 2.5


class ScenePair(NamedTuple):
    """A planted pair; unpacks as ``ego, collab, T, matches``.

    Attributes:
        ego_boxes: ``(N, 7)`` boxes in the ego frame.
        collab_boxes: ``(M, 7)`` boxes in the collaborator frame.
        T_ego_from_collab: ``(3, 3)`` true transform.
        true_matches: ``(K, 2)`` int (ego index, collaborator index), sorted by ego index.
    """

    ego_boxes: NDArray[np.float64]
    collab_boxes: NDArray[np.float64]
    T_ego_from_collab: NDArray[np.float64]
    true_matches: NDArray[np.int64]


def make_layout(
    n: int,
    rng: int | np.random.Generator | None,
    extent_m: float = 60.0,
    *,
    min_separation_m: float = MIN_CENTRE_SEPARATION_M,
) -> NDArray[np.float64]:
    """``n`` random car-like boxes ``(n, 7)``: l in [3.8, 5.2] m, w in [1.7, 2.1] m,
    h in [1.4, 1.8] m, yaw uniform in [-pi, pi), centres uniform in the square
    ``[-extent_m / 2, extent_m / 2]^2`` and pairwise at least ``min_separation_m`` apart,
    standing on the ground (z = h / 2)."""
    gen = as_generator(rng)
    if n < 0:
        raise ValueError(f"n: expected >= 0, got {n}")
    centres = np.zeros((0, 2))
    tries = 0
    while len(centres) < n:
        tries += 1
        if tries > 200 * (n + 10):
            raise ValueError(
                f"cannot place {n} centres {min_separation_m} m apart in {extent_m} m square"
            )
        c = gen.uniform(-extent_m / 2, extent_m / 2, size=2)
        if len(centres) == 0 or np.min(np.linalg.norm(centres - c, axis=1)) >= min_separation_m:
            centres = np.vstack([centres, c])
    boxes = np.zeros((n, 7))
    boxes[:, :2] = centres
    boxes[:, 3] = gen.uniform(*CAR_LENGTH_M, size=n)
    boxes[:, 4] = gen.uniform(*CAR_WIDTH_M, size=n)
    boxes[:, 5] = gen.uniform(*CAR_HEIGHT_M, size=n)
    boxes[:, 2] = boxes[:, 5] / 2.0
    boxes[:, 6] = gen.uniform(-np.pi, np.pi, size=n)
    return boxes


def random_se2(
    rng: int | np.random.Generator | None, max_translation_m: float = 30.0
) -> NDArray[np.float64]:
    """A random ``(3, 3)`` SE(2): yaw uniform in [-pi, pi), translation uniform in a square."""
    gen = as_generator(rng)
    x, y = gen.uniform(-max_translation_m, max_translation_m, size=2)
    return se2_matrix(float(x), float(y), float(gen.uniform(-np.pi, np.pi)))


def make_pair(
    n_common: int,
    n_ego_only: int,
    n_collab_only: int,
    noise_m: float,
    rng: int | np.random.Generator | None,
    *,
    extent_m: float = 60.0,
    max_translation_m: float = 30.0,
    T_ego_from_collab: NDArray[np.float64] | None = None,
) -> ScenePair:
    """A planted ego / collaborator pair.

    One layout of ``n_common + n_ego_only + n_collab_only`` boxes is drawn in the ego frame
    (:func:`make_layout`, so every object is at least 2.5 m from every other). The ego sees the
    common and ego-only boxes; the collaborator sees the common and collaborator-only boxes,
    expressed in its own frame with ``inv(T_ego_from_collab)`` and with Gaussian noise of
    standard deviation ``noise_m`` per axis on its centres. Both sides are shuffled.

    Returns:
        ``ScenePair(ego_boxes, collab_boxes, T_ego_from_collab, true_matches)``.
    """
    gen = as_generator(rng)
    T = random_se2(gen, max_translation_m) if T_ego_from_collab is None else np.asarray(
        T_ego_from_collab, dtype=np.float64
    )
    world = make_layout(n_common + n_ego_only + n_collab_only, gen, extent_m)
    common = world[:n_common]
    ego_only = world[n_common:n_common + n_ego_only]
    collab_only = world[n_common + n_ego_only:]

    ego = np.concatenate([common, ego_only])
    collab = transform_boxes(se2_inverse(T), np.concatenate([common, collab_only]))
    if noise_m > 0:
        collab[:, :2] += gen.normal(0.0, noise_m, size=(len(collab), 2))

    ego_perm = gen.permutation(len(ego))  # new position p holds old box ego_perm[p]
    collab_perm = gen.permutation(len(collab))
    ego = ego[ego_perm]
    collab = collab[collab_perm]
    ego_pos = np.argsort(ego_perm)  # old index -> new position
    collab_pos = np.argsort(collab_perm)
    matches = np.stack([ego_pos[:n_common], collab_pos[:n_common]], axis=1).astype(np.int64)
    matches = matches[np.argsort(matches[:, 0])]
    return ScenePair(ego, collab, T, matches)
