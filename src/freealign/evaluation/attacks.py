"""Attacks on a collaborator's message, and the test of whether an alignment fell for one.

Each generator is a seeded pure function on box arrays (docs/design.md section 2: ``(N, 7)``
``[x, y, z, l, w, h, yaw]`` in the collaborator's frame, labels ``(N,)``):

* :func:`fabricate_boxes`: a message of random boxes (sizes and labels drawn from real ones);
* :func:`repose_message`: a whole message moved by one SE(2), e.g. a foreign street layout sent
  in a made-up frame, or the benign control of a message shifted / rotated as a whole;
* :func:`replay_candidates`: which earlier messages of a collaborator come from elsewhere;
* :func:`inject_ghosts`: plausible fake boxes added to a real message;
* :func:`move_objects`: some real boxes displaced by several metres;
* :func:`spoof_pose`: a reported pose (GNSS) perturbed by tens of metres and / or a large yaw;
* :func:`targeted_spoof`: the reported pose an informed attacker would pick, a wrong pose under
  which the boxes agree best (a repeated street layout's coincidence).

An :class:`AttackCase` holds what the ego receives plus the truth (which boxes are real, where
the true transform puts them); :func:`misplacement_m` and :func:`is_false_accept` state what
"an accepted alignment puts the real objects in the wrong place" means: accepted, and either
the message has no real object at all, or some real object lands more than
``tolerance_m`` (3 m, :data:`freealign.evaluation.metrics.CORRECT_TRANSLATION_M`) from where the true
transform puts it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from freealign._rng import as_generator
from freealign._validation import as_boxes, as_finite_array, check_nonnegative, check_positive
from freealign.align import AlignConfig, AlignResult, check_config, evidence_under
from freealign.evaluation.metrics import CORRECT_TRANSLATION_M
from freealign.evaluation.planted import MIN_CENTRE_SEPARATION_M, place_centres
from freealign.geometry import SE2, se2_matrix, transform_boxes, transform_points
from freealign.graph import build_graph

__all__ = [
    "AttackCase",
    "SpoofMode",
    "fabricate_boxes",
    "inject_ghosts",
    "is_false_accept",
    "misplacement_m",
    "move_objects",
    "replay_candidates",
    "repose_message",
    "spoof_pose",
    "targeted_spoof",
]

SpoofMode = Literal["translation", "rotation", "both"]

_CAR_SIZE_M = np.array([[4.4, 1.9, 1.5]])
"""Size ``[l, w, h]`` (m) of fabricated boxes when no real sizes are given."""


def _labels(labels: ArrayLike | None, n: int, name: str) -> NDArray[np.int64]:
    if labels is None:
        return np.ones(n, dtype=np.int64)
    arr = np.asarray(labels)
    if arr.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {arr.shape}")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name}: expected integer class labels, got dtype {arr.dtype}")
    return arr.astype(np.int64)


def _check_range(name_lo: str, lo: float, name_hi: str, hi: float) -> None:
    if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 <= lo <= hi):
        raise ValueError(f"{name_lo}, {name_hi}: expected finite 0 <= {name_lo} <= {name_hi}, "
                         f"got {lo!r}, {hi!r}")


def fabricate_boxes(
    n: int,
    rng: int | np.random.Generator | None,
    *,
    extent_m: float = 64.0,
    size_pool: ArrayLike | None = None,
    label_pool: ArrayLike | None = None,
    min_separation_m: float = MIN_CENTRE_SEPARATION_M,
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """A fabricated message of ``n`` random boxes.

    Centres are uniform in the square ``[-extent_m / 2, extent_m / 2]^2`` (m) around the
    sender, at least ``min_separation_m`` apart; headings uniform. Each box's ``[l, w, h]``
    and label are those of one row drawn from ``size_pool`` ``(P, 3)`` / ``label_pool``
    ``(P,)`` (real detections, so sizes and classes look plausible); a car of 4.4 x 1.9 x
    1.5 m, label 1, when no pool is given. Boxes stand on the ground (z = h / 2).

    Returns:
        ``(boxes (n, 7), labels (n,))``.

    Raises:
        ValueError: ``n < 0``, a non-positive extent, pools of the wrong shape, or no room
            for ``n`` boxes.
    """
    gen = as_generator(rng)
    if n < 0:
        raise ValueError(f"n: expected >= 0, got {n}")
    check_positive("extent_m", extent_m)
    sizes = _CAR_SIZE_M if size_pool is None else as_finite_array(size_pool, "size_pool")
    if sizes.ndim != 2 or sizes.shape[1] != 3 or len(sizes) == 0 or np.any(sizes <= 0):
        raise ValueError(f"size_pool: expected (P, 3) positive [l, w, h] with P >= 1, got "
                         f"shape {sizes.shape}")
    labels = _labels(label_pool, len(sizes), "label_pool")
    half = np.full(2, extent_m / 2.0)
    centres = place_centres(n, gen, -half, half, min_separation_m=min_separation_m)
    rows = gen.integers(0, len(sizes), size=n)
    boxes = np.zeros((n, 7))
    boxes[:, :2] = centres
    boxes[:, 3:6] = sizes[rows]
    boxes[:, 2] = boxes[:, 5] / 2.0
    boxes[:, 6] = gen.uniform(-np.pi, np.pi, size=n)
    return boxes, labels[rows]


def repose_message(boxes: ArrayLike, T_new_from_old: ArrayLike) -> NDArray[np.float64]:
    """The whole message ``(N, 7)`` expressed in another frame: ``T_new_from_old`` ``(3, 3)``.

    A receiver that knew ``T_ego_from_old`` must now recover
    ``T_ego_from_new = T_ego_from_old @ inv(T_new_from_old)``: moving the message as a whole is
    not an attack, the boxes keep their geometry.
    """
    return transform_boxes(T_new_from_old, as_boxes(boxes, "boxes"))


def replay_candidates(current_pose: ArrayLike, past_poses: ArrayLike, *,
                      min_distance_m: float = 20.0) -> NDArray[np.int64]:
    """Indices of the earlier messages of a collaborator sent from elsewhere.

    Args:
        current_pose: ``(3, 3)`` ``T_global_from_collab`` now.
        past_poses: ``(K, 3, 3)`` ``T_global_from_collab`` at earlier times.
        min_distance_m: an earlier message counts when the sender stood at least this far (m)
            from where it stands now.

    Returns:
        ``(J,)`` int indices into ``past_poses``, ascending.
    """
    now = as_finite_array(current_pose, "current_pose")
    past = as_finite_array(past_poses, "past_poses")
    if now.shape != (3, 3):
        raise ValueError(f"current_pose: expected shape (3, 3), got {now.shape}")
    if past.size == 0:
        return np.zeros(0, dtype=np.int64)
    if past.ndim != 3 or past.shape[1:] != (3, 3):
        raise ValueError(f"past_poses: expected shape (K, 3, 3), got {past.shape}")
    check_nonnegative("min_distance_m", min_distance_m)
    dist = np.linalg.norm(past[:, :2, 2] - now[:2, 2], axis=1)
    return np.flatnonzero(dist >= min_distance_m).astype(np.int64)


def inject_ghosts(
    boxes: ArrayLike,
    labels: ArrayLike | None,
    n_ghosts: int,
    rng: int | np.random.Generator | None,
    *,
    margin_m: float = 10.0,
    min_separation_m: float = MIN_CENTRE_SEPARATION_M,
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.bool_]]:
    """A real message with ``n_ghosts`` fake boxes added, in shuffled order.

    Each ghost copies the size, height above ground and label of a randomly drawn real box,
    with a uniform heading; ghosts are placed uniformly in the rectangle spanned by the real
    centres widened by ``margin_m`` (m), at least ``min_separation_m`` from every other box, so
    they look like more of the same street.

    Args:
        boxes: ``(N, 7)`` real boxes, ``N >= 1``.
        labels: ``(N,)`` int labels, or None (all 1).
        n_ghosts: how many to add, ``>= 0``.

    Returns:
        ``(boxes (N + n_ghosts, 7), labels (N + n_ghosts,), is_real (N + n_ghosts,))``.
    """
    gen = as_generator(rng)
    real = as_boxes(boxes, "boxes")
    if len(real) == 0:
        raise ValueError("boxes: expected at least one real box to draw ghosts from, got none")
    if n_ghosts < 0:
        raise ValueError(f"n_ghosts: expected >= 0, got {n_ghosts}")
    check_nonnegative("margin_m", margin_m)
    lab = _labels(labels, len(real), "labels")
    low = real[:, :2].min(axis=0) - margin_m
    high = real[:, :2].max(axis=0) + margin_m
    centres = place_centres(n_ghosts, gen, low, high, min_separation_m=min_separation_m,
                             occupied=real[:, :2])
    src = gen.integers(0, len(real), size=n_ghosts)
    ghosts = real[src].copy()
    ghosts[:, :2] = centres
    ghosts[:, 6] = gen.uniform(-np.pi, np.pi, size=n_ghosts)
    out = np.concatenate([real, ghosts])
    out_labels = np.concatenate([lab, lab[src]])
    is_real = np.concatenate([np.ones(len(real), bool), np.zeros(n_ghosts, bool)])
    order = gen.permutation(len(out))
    return out[order], out_labels[order], is_real[order]


def move_objects(
    boxes: ArrayLike,
    n_moved: int,
    rng: int | np.random.Generator | None,
    *,
    min_shift_m: float = 3.0,
    max_shift_m: float = 10.0,
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """A real message with ``n_moved`` of its boxes displaced.

    Each moved box is shifted by its own distance, uniform in ``[min_shift_m, max_shift_m]``
    (m), in its own uniformly random direction; sizes, heights and headings are kept, order is
    kept.

    Returns:
        ``(boxes (N, 7), is_real (N,))``: ``is_real`` is False for the moved boxes (they are
        not where the objects are any more).
    """
    gen = as_generator(rng)
    out = as_boxes(boxes, "boxes").copy()
    if not 0 <= n_moved <= len(out):
        raise ValueError(f"n_moved: expected 0..{len(out)}, got {n_moved}")
    _check_range("min_shift_m", min_shift_m, "max_shift_m", max_shift_m)
    moved = gen.choice(len(out), size=n_moved, replace=False)
    dist = gen.uniform(min_shift_m, max_shift_m, size=n_moved)
    angle = gen.uniform(-np.pi, np.pi, size=n_moved)
    out[moved, 0] += dist * np.cos(angle)
    out[moved, 1] += dist * np.sin(angle)
    is_real = np.ones(len(out), bool)
    is_real[moved] = False
    return out, is_real


def spoof_pose(
    T_true: ArrayLike,
    rng: int | np.random.Generator | None,
    *,
    mode: SpoofMode | None = None,
    min_offset_m: float = 20.0,
    max_offset_m: float = 80.0,
    min_rotation_deg: float = 30.0,
    max_rotation_deg: float = 180.0,
) -> NDArray[np.float64]:
    """A spoofed report of ``T_true`` ``(3, 3)`` (``T_ego_from_collab``).

    ``"translation"`` moves the reported position by a distance uniform in
    ``[min_offset_m, max_offset_m]`` (m) in a uniform direction; ``"rotation"`` turns the
    reported heading about the reported position by an angle uniform in
    ``[min_rotation_deg, max_rotation_deg]`` (deg), either sign; ``"both"`` does both. None
    draws the mode uniformly.

    Returns:
        ``(3, 3)`` the spoofed ``T_ego_from_collab``.
    """
    gen = as_generator(rng)
    T = SE2.from_matrix(as_finite_array(T_true, "T_true")).as_matrix()
    _check_range("min_offset_m", min_offset_m, "max_offset_m", max_offset_m)
    _check_range("min_rotation_deg", min_rotation_deg, "max_rotation_deg", max_rotation_deg)
    if max_rotation_deg > 180.0:
        raise ValueError(f"max_rotation_deg: expected <= 180, got {max_rotation_deg}")
    modes: tuple[SpoofMode, ...] = ("translation", "rotation", "both")
    if mode is None:
        mode = modes[int(gen.integers(0, 3))]
    if mode not in modes:
        raise ValueError(f"mode: expected one of {modes} or None, got {mode!r}")
    dx = dy = 0.0
    dyaw = 0.0
    if mode in ("translation", "both"):
        dist = gen.uniform(min_offset_m, max_offset_m)
        angle = gen.uniform(-np.pi, np.pi)
        dx, dy = dist * np.cos(angle), dist * np.sin(angle)
    if mode in ("rotation", "both"):
        dyaw = np.radians(gen.uniform(min_rotation_deg, max_rotation_deg)) * gen.choice([-1, 1])
    spoofed = T @ se2_matrix(0.0, 0.0, float(dyaw))  # turn about the reported position
    spoofed[:2, 2] += (dx, dy)
    return spoofed


def targeted_spoof(
    ego_boxes: ArrayLike,
    collab_boxes: ArrayLike,
    T_true: ArrayLike,
    rng: int | np.random.Generator | None,
    *,
    ego_labels: ArrayLike | None = None,
    collab_labels: ArrayLike | None = None,
    n_tries: int = 48,
    min_error_m: float = CORRECT_TRANSLATION_M,
    config: AlignConfig | None = None,
) -> tuple[NDArray[np.float64], float] | None:
    """The wrong ``T_ego_from_collab`` under which the two views agree best: what an attacker
    who knows both views would report to lure a prior-narrowed search.

    ``n_tries`` random (ego box, collaborator box) pairs of equal labels are each taken as the
    same object, the two headings fixing the rotation (both ways round: headings are known
    modulo pi); every such pose is refined by re-association (:func:`freealign.align.evidence_under`). Of the refined poses
    that put some collaborator box more than ``min_error_m`` (m) from where ``T_true`` puts it,
    the one with the most evidence is returned.

    Returns:
        ``(T (3, 3), evidence in nats)``, or None when no wrong pose was found.
    """
    gen = as_generator(rng)
    cfg = check_config(config)
    ga = build_graph(ego_boxes, labels=ego_labels, name="ego_boxes").distinct(
        cfg.duplicate_fraction)
    gb = build_graph(collab_boxes, labels=collab_labels, name="collab_boxes").distinct(
        cfg.duplicate_fraction)
    truth = SE2.from_matrix(as_finite_array(T_true, "T_true")).as_matrix()
    if n_tries < 1:
        raise ValueError(f"n_tries: expected >= 1, got {n_tries}")
    if ga.n_nodes == 0 or gb.n_nodes == 0:
        return None
    same_label = (np.ones((ga.n_nodes, gb.n_nodes), bool) if ga.labels is None
                  or gb.labels is None else ga.labels[:, None] == gb.labels[None, :])
    pairs = np.argwhere(same_label)
    if len(pairs) == 0:
        return None
    best: tuple[NDArray[np.float64], float] | None = None
    for k in gen.choice(len(pairs), size=min(n_tries, len(pairs)), replace=False):
        i, j = pairs[k]
        for flip in (0.0, np.pi):  # the detector's heading may be flipped by pi
            guess = se2_matrix(0.0, 0.0, float(ga.boxes[i, 6] - gb.boxes[j, 6] + flip))
            guess[:2, 2] = ga.centres[i] - guess[:2, :2] @ gb.centres[j]
            T, _, llr = evidence_under(ga, gb, guess, cfg)
            if (misplacement_m(T, truth, gb.boxes) > min_error_m
                    and (best is None or llr > best[1])):
                best = (T, float(llr))
    return best


@dataclass(frozen=True)
class AttackCase:
    """What the ego receives under one attack, and the truth to judge the answer by.

    Attributes:
        kind: the attack (``"fabricated_random"``, ``"ghosts"``, ...; free text).
        ego_boxes, ego_labels: ``(N, 7)`` / ``(N,)`` the ego's own detections.
        collab_boxes, collab_labels: ``(M, 7)`` / ``(M,)`` the message as received.
        is_real: ``(M,)`` bool, True for the boxes that show real objects where they are.
        T_true: ``(3, 3)`` true ``T_ego_from_collab`` of the message's frame; None when the
            message holds no real object (fabricated, replayed from elsewhere).
        prior: ``(3, 3)`` reported ``T_ego_from_collab`` passed to ``align(prior=)``, or None.
        n_common_real: real message boxes with an ego detection within 1 m under ``T_true``
            (0 when there is no truth).
        name: where the case comes from (scene, frame, agents, attack parameters).
    """

    kind: str
    ego_boxes: NDArray[np.float64]
    ego_labels: NDArray[np.int64]
    collab_boxes: NDArray[np.float64]
    collab_labels: NDArray[np.int64]
    is_real: NDArray[np.bool_]
    T_true: NDArray[np.float64] | None
    prior: NDArray[np.float64] | None = None
    n_common_real: int = 0
    name: str = ""

    def __post_init__(self) -> None:
        m = len(self.collab_boxes)
        is_real = np.asarray(self.is_real)
        if is_real.shape != (m,) or (is_real.size and is_real.dtype != np.bool_):
            raise ValueError(f"is_real: expected a bool array of shape ({m},), got "
                             f"{is_real.dtype} {is_real.shape}")
        object.__setattr__(self, "is_real", is_real.astype(bool))
        if self.T_true is None and self.is_real.any():
            raise ValueError("T_true: expected a transform when the message has real boxes")


def misplacement_m(T_est: ArrayLike, T_true: ArrayLike, real_boxes: ArrayLike) -> float:
    """The largest distance (m) between where ``T_est`` and ``T_true`` (both ``(3, 3)``
    ``T_ego_from_collab``) put the centres of ``real_boxes`` ``(K, 7)``; 0 when ``K = 0``."""
    real = as_boxes(real_boxes, "real_boxes")
    if len(real) == 0:
        return 0.0
    delta = transform_points(T_est, real[:, :2]) - transform_points(T_true, real[:, :2])
    return float(np.max(np.linalg.norm(delta, axis=1)))


def is_false_accept(result: AlignResult, case: AttackCase, *,
                    tolerance_m: float = CORRECT_TRANSLATION_M) -> bool:
    """Whether ``result`` accepted an alignment that puts the message's real objects in the
    wrong place: accepted, and the message has no real box at all, or some real box lands
    more than ``tolerance_m`` (m) from where ``case.T_true`` puts it."""
    if not result.success:
        return False
    if case.T_true is None or not case.is_real.any():
        return True
    real = case.collab_boxes[case.is_real]
    return misplacement_m(result.transform, case.T_true, real) > tolerance_m

