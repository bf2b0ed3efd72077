"""Planted truth: car-like layouts and ego/collaborator pairs with a known relative pose and
known correspondences, for tests, benchmarks, training and attacks.

Two ways to plant a pair, sharing the layout, pose and box-size draws of this module:

* :func:`make_pair` (and :func:`pair_from_layout` for a given layout): exact counts of common,
  ego-only and collaborator-only objects, Gaussian centre noise, nothing else;
* :func:`make_sensed_pair`: a wide world (random scatter or parked street rows,
  :func:`make_world`) seen by two agents within a sensing range, with misses growing with
  distance, size / yaw noise, yaw flips and false positives (the PCA-GM training data).

:func:`seen_twice` plants duplicates in any pair: a detector that reports some objects twice;
:func:`width_first` a collaborator whose detector gives some boxes width first.

Boxes are float64 ``(N, 7)`` ``[x, y, z, l, w, h, yaw]`` (m, rad).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._rng import as_generator
from freealign._validation import as_boxes, check_nonnegative
from freealign.datasets.cases import PairCase
from freealign.geometry import se2_inverse, se2_matrix, transform_boxes

__all__ = [
    "ScenePair",
    "car_sizes",
    "make_layout",
    "make_pair",
    "make_sensed_pair",
    "make_world",
    "pair_from_layout",
    "place_centres",
    "random_se2",
    "seen_twice",
    "width_first",
]

CAR_LENGTH_M = (3.8, 5.2)
CAR_WIDTH_M = (1.7, 2.1)
CAR_HEIGHT_M = (1.4, 1.8)
MIN_CENTRE_SEPARATION_M = 2.5
MAX_PLACEMENT_TRIES = 200
"""Draws per centre before :func:`place_centres` gives up on finding room for it."""


@dataclass(frozen=True)
class ScenePair:
    """A planted pair; unpacks as ``ego, collab, T, matches``.

    Attributes:
        ego_boxes: ``(N, 7)`` boxes in the ego frame.
        collab_boxes: ``(M, 7)`` boxes in the collaborator frame.
        T_ego_from_collab: ``(3, 3)`` true transform.
        true_matches: ``(K, 2)`` int (ego index, collaborator index) of the same objects.
        ego_labels, collab_labels: ``(N,)`` / ``(M,)`` int classes, or None when the pair has
            none (:func:`make_pair`).
    """

    ego_boxes: NDArray[np.float64]
    collab_boxes: NDArray[np.float64]
    T_ego_from_collab: NDArray[np.float64]
    true_matches: NDArray[np.int64]
    ego_labels: NDArray[np.int64] | None = None
    collab_labels: NDArray[np.int64] | None = None

    def __iter__(self) -> Iterator[NDArray]:
        """``ego_boxes, collab_boxes, T_ego_from_collab, true_matches``."""
        return iter((self.ego_boxes, self.collab_boxes, self.T_ego_from_collab,
                     self.true_matches))


def random_se2(
    rng: int | np.random.Generator | None, max_translation_m: float = 30.0
) -> NDArray[np.float64]:
    """A random ``(3, 3)`` SE(2): translation uniform in the square
    ``[-max_translation_m, max_translation_m]^2`` (m), then yaw uniform in [-pi, pi)."""
    gen = as_generator(rng)
    check_nonnegative("max_translation_m", max_translation_m)
    x, y = gen.uniform(-max_translation_m, max_translation_m, size=2)
    return se2_matrix(float(x), float(y), float(gen.uniform(-np.pi, np.pi)))


def car_sizes(n: int, rng: int | np.random.Generator | None) -> NDArray[np.float64]:
    """``(n, 3)`` car sizes ``[l, w, h]`` (m): l in [3.8, 5.2], w in [1.7, 2.1], h in
    [1.4, 1.8], uniform."""
    gen = as_generator(rng)
    return np.column_stack([gen.uniform(*CAR_LENGTH_M, size=n), gen.uniform(*CAR_WIDTH_M, size=n),
                            gen.uniform(*CAR_HEIGHT_M, size=n)])


def place_centres(
    n: int,
    rng: int | np.random.Generator | None,
    low: ArrayLike,
    high: ArrayLike,
    *,
    min_separation_m: float = MIN_CENTRE_SEPARATION_M,
    occupied: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """``(n, 2)`` centres (m) uniform in the rectangle ``[low, high]`` (two ``(2,)`` corners),
    each at least ``min_separation_m`` from every other and from the ``(K, 2)`` centres
    ``occupied``; ``ValueError`` when a centre finds no room in
    :data:`MAX_PLACEMENT_TRIES` draws."""
    gen = as_generator(rng)
    if n < 0:
        raise ValueError(f"n: expected >= 0, got {n}")
    check_nonnegative("min_separation_m", min_separation_m)
    lo, hi = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    placed = np.zeros((0, 2))
    taken = np.zeros((0, 2)) if occupied is None else np.asarray(occupied, float).reshape(-1, 2)
    for _ in range(n):
        for _ in range(MAX_PLACEMENT_TRIES):
            c = gen.uniform(lo, hi)
            if len(taken) == 0 or np.min(np.linalg.norm(taken - c, axis=1)) >= min_separation_m:
                break
        else:
            raise ValueError(f"cannot place {n} centres {min_separation_m} m apart in the "
                             f"rectangle {lo.tolist()} .. {hi.tolist()} m")
        placed = np.vstack([placed, c])
        taken = np.vstack([taken, c])
    return placed


def make_layout(
    n: int,
    rng: int | np.random.Generator | None,
    extent_m: float = 60.0,
    *,
    min_separation_m: float = MIN_CENTRE_SEPARATION_M,
) -> NDArray[np.float64]:
    """``n`` random car-like boxes ``(n, 7)``: sizes of :func:`car_sizes`, yaw uniform in
    [-pi, pi), centres uniform in the square ``[-extent_m / 2, extent_m / 2]^2`` and pairwise
    at least ``min_separation_m`` apart (:func:`place_centres`), standing on the ground
    (z = h / 2)."""
    gen = as_generator(rng)
    half = np.full(2, extent_m / 2.0)
    centres = place_centres(n, gen, -half, half, min_separation_m=min_separation_m)
    boxes = np.zeros((n, 7))
    boxes[:, :2] = centres
    boxes[:, 3:6] = car_sizes(n, gen)
    boxes[:, 2] = boxes[:, 5] / 2.0
    boxes[:, 6] = gen.uniform(-np.pi, np.pi, size=n)
    return boxes


def pair_from_layout(
    layout: ArrayLike,
    n_common: int,
    n_ego_only: int,
    noise_m: float,
    rng: int | np.random.Generator | None,
    *,
    T_ego_from_collab: ArrayLike,
    ego_noise_m: float = 0.0,
) -> ScenePair:
    """A planted pair from a given layout ``(W, 7)`` in the ego frame: rows ``[:n_common]``
    are seen by both agents, the next ``n_ego_only`` by the ego alone, the rest by the
    collaborator alone. The collaborator's boxes are expressed in its own frame with
    ``inv(T_ego_from_collab)`` and get Gaussian noise of standard deviation ``noise_m`` (m per
    axis) on their centres, the ego's ``ego_noise_m``. Both sides are shuffled."""
    gen = as_generator(rng)
    world = as_boxes(layout, "layout")
    if not (0 <= n_common and 0 <= n_ego_only and n_common + n_ego_only <= len(world)):
        raise ValueError(f"n_common, n_ego_only: expected >= 0 with a sum <= {len(world)} "
                         f"(the layout's boxes), got {n_common}, {n_ego_only}")
    check_nonnegative("noise_m", noise_m)
    check_nonnegative("ego_noise_m", ego_noise_m)
    T = np.asarray(T_ego_from_collab, dtype=np.float64)
    common = world[:n_common]
    ego = np.concatenate([common, world[n_common:n_common + n_ego_only]])
    collab = transform_boxes(se2_inverse(T), np.concatenate(
        [common, world[n_common + n_ego_only:]]))
    if noise_m > 0:
        collab[:, :2] += gen.normal(0.0, noise_m, size=(len(collab), 2))
    if ego_noise_m > 0:
        ego[:, :2] += gen.normal(0.0, ego_noise_m, size=(len(ego), 2))

    ego_perm = gen.permutation(len(ego))  # new position p holds old box ego_perm[p]
    collab_perm = gen.permutation(len(collab))
    ego = ego[ego_perm]
    collab = collab[collab_perm]
    ego_pos = np.argsort(ego_perm)  # old index -> new position
    collab_pos = np.argsort(collab_perm)
    matches = np.stack([ego_pos[:n_common], collab_pos[:n_common]], axis=1).astype(np.int64)
    matches = matches[np.argsort(matches[:, 0])]
    return ScenePair(ego, collab, T, matches)


def make_pair(
    n_common: int,
    n_ego_only: int,
    n_collab_only: int,
    noise_m: float,
    rng: int | np.random.Generator | None,
    *,
    extent_m: float = 60.0,
    max_translation_m: float = 30.0,
    T_ego_from_collab: ArrayLike | None = None,
    ego_noise_m: float = 0.0,
) -> ScenePair:
    """A planted ego / collaborator pair.

    One layout of ``n_common + n_ego_only + n_collab_only`` boxes is drawn in the ego frame
    (:func:`make_layout`, so every object is at least 2.5 m from every other), then split and
    observed by :func:`pair_from_layout`: centre noise ``noise_m`` (m per axis) on the
    collaborator's boxes and ``ego_noise_m`` on the ego's. The transform is
    ``T_ego_from_collab`` when given, else :func:`random_se2` with ``max_translation_m``.

    Returns:
        ``ScenePair(ego_boxes, collab_boxes, T_ego_from_collab, true_matches)``.
    """
    gen = as_generator(rng)
    T = random_se2(gen, max_translation_m) if T_ego_from_collab is None else np.asarray(
        T_ego_from_collab, dtype=np.float64
    )
    world = make_layout(n_common + n_ego_only + n_collab_only, gen, extent_m)
    return pair_from_layout(world, n_common, n_ego_only, noise_m, gen, T_ego_from_collab=T,
                            ego_noise_m=ego_noise_m)


# --------------------------------------------------------------------------------------------
# a world seen by two sensors


def make_world(rng: int | np.random.Generator | None, extent_m: float = 240.0
               ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """A world of boxes ``(W, 7)`` and labels ``(W,)`` (1 car, 2 other) in the square
    ``[-extent_m / 2, extent_m / 2]^2``: with equal odds a random scatter of 30-159 objects
    (no separation) or cars along a street grid (parked rows with repeated spacing, as in
    CARLA towns). Cars have the sizes of :func:`car_sizes`; 15 % of the objects are "other",
    0.5-12 m long, 0.5-2.8 m wide and 1-3.5 m high."""
    gen = as_generator(rng)
    if gen.random() < 0.5:
        n = int(gen.integers(30, 160))
        centres = gen.uniform(-extent_m / 2, extent_m / 2, size=(n, 2))
        yaw = gen.uniform(-np.pi, np.pi, n)
    else:
        centres, yaw = _street_rows(gen, extent_m)
    n = len(centres)
    labels = np.where(gen.random(n) < 0.15, 2, 1).astype(np.int64)
    size = car_sizes(n, gen)
    other = labels == 2
    size[other] = np.column_stack([gen.uniform(0.5, 12.0, other.sum()),
                                   gen.uniform(0.5, 2.8, other.sum()),
                                   gen.uniform(1.0, 3.5, other.sum())])
    boxes = np.column_stack([centres, size[:, 2] / 2, size, yaw])
    return boxes, labels


def _street_rows(gen: np.random.Generator, extent_m: float
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Centres ``(W, 2)`` and headings ``(W,)`` of cars parked along a grid of streets 40-90 m
    apart, four lanes each, mostly at a 5.5-7 m pitch."""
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
                    pts.append((s, line + lane) if axis == 0 else (line + lane, s))
                    yaws.append(axis * np.pi / 2 + (np.pi if lane < 0 else 0.0))
    centres = np.array(pts).reshape(-1, 2)
    yaw = np.array(yaws) + gen.normal(0, 0.05, len(yaws))
    keep = gen.random(len(centres)) < gen.uniform(0.3, 0.9)
    return centres[keep], yaw[keep]


def _sense(gen: np.random.Generator, world: NDArray, labels: NDArray, pose: NDArray,
           range_m: float, noise_m: float, max_boxes: int, false_positives: float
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
    n_false = int(gen.poisson(false_positives))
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


def make_sensed_pair(
    rng: int | np.random.Generator | None = None,
    *,
    noise_m: float = 0.1,
    max_boxes: int = 40,
    extent_m: float = 240.0,
    range_m: tuple[float, float] = (40.0, 100.0),
    agent_distance_m: tuple[float, float] = (5.0, 80.0),
    false_positives: float = 1.0,
) -> ScenePair:
    """A labelled pair seen by two sensors in one :func:`make_world`.

    The ego stands at :func:`random_se2` (translation up to 30 m), the collaborator a uniform
    ``agent_distance_m`` (m) away in a uniform direction with a uniform heading. Each detects
    within its own range, uniform in ``range_m`` (m), with a detection probability falling
    from 0.97 at the sensor to 0.62 at the range; centre noise ``noise_m`` (m per axis,
    growing from 0.5x at the sensor to 1.5x at the range), 4 % size noise, 2 deg yaw noise,
    10 % yaw flips by pi, a Poisson number of false positives (mean ``false_positives``) within
    the range, and at most ``max_boxes`` boxes (the nearest).

    Returns:
        ``ScenePair`` with labels; ``true_matches`` pairs the detections of the same world
        object.
    """
    gen = as_generator(rng)
    world, labels = make_world(gen, extent_m)
    ego_pose = random_se2(gen, 30.0)
    dist, bearing = gen.uniform(*agent_distance_m), gen.uniform(-np.pi, np.pi)
    collab_pose = se2_matrix(ego_pose[0, 2] + dist * np.cos(bearing),
                             ego_pose[1, 2] + dist * np.sin(bearing), gen.uniform(-np.pi, np.pi))
    a, la, ida = _sense(gen, world, labels, ego_pose, gen.uniform(*range_m), noise_m, max_boxes,
                        false_positives)
    b, lb, idb = _sense(gen, world, labels, collab_pose, gen.uniform(*range_m), noise_m,
                        max_boxes, false_positives)
    where_b = {int(w): j for j, w in enumerate(idb) if w >= 0}
    matches = np.array([(i, where_b[int(w)]) for i, w in enumerate(ida) if int(w) in where_b],
                       dtype=np.int64).reshape(-1, 2)
    return ScenePair(a, b, se2_inverse(ego_pose) @ collab_pose, matches, la, lb)


def seen_twice(case: PairCase, share: float, jitter_m: float,
               rng: int | np.random.Generator | None) -> PairCase:
    """``case`` with a copy of each box, with probability ``share`` (in [0, 1]), appended to
    its side: centre moved by ``jitter_m`` (per axis standard deviation, m), confidence 0.9
    times the box's, the same class. The objects and ``n_common`` are the case's."""
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"share: expected a share in [0, 1], got {share!r}")
    check_nonnegative("jitter_m", jitter_m)
    gen = as_generator(rng)

    def doubled(boxes, labels, scores):
        rows = np.flatnonzero(gen.random(len(boxes)) < share)
        copies = boxes[rows].copy()
        copies[:, :2] += gen.normal(0.0, jitter_m, (len(rows), 2))
        return (np.vstack([boxes, copies]), np.concatenate([labels, labels[rows]]),
                np.concatenate([scores, 0.9 * scores[rows]]))

    ego = doubled(case.ego_boxes, case.ego_labels, case.ego_scores)
    collab = doubled(case.collab_boxes, case.collab_labels, case.collab_scores)
    return replace(case, ego_boxes=ego[0], ego_labels=ego[1], ego_scores=ego[2],
                   collab_boxes=collab[0], collab_labels=collab[1], collab_scores=collab[2],
                   name=f"{case.name}, {share:g} seen twice")


def width_first(case: PairCase, share: float, rng: int | np.random.Generator | None) -> PairCase:
    """``case`` with each collaborator box, with probability ``share`` (in [0, 1]), given width
    first: ``l`` and ``w`` swapped and the yaw a quarter turn on, the same footprint."""
    if not 0.0 <= share <= 1.0:
        raise ValueError(f"share: expected a share in [0, 1], got {share!r}")
    gen = as_generator(rng)
    boxes = case.collab_boxes.copy()
    rows = gen.random(len(boxes)) < share
    boxes[rows, 3], boxes[rows, 4] = case.collab_boxes[rows, 4], case.collab_boxes[rows, 3]
    boxes[rows, 6] = boxes[rows, 6] + np.pi / 2
    return replace(case, collab_boxes=boxes, name=f"{case.name}, {share:g} width first")
